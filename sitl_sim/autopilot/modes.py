"""The SITL autopilot's mode state machine: PX4 modes, arming, transitions, failsafes, guidance.

``ModeMachine`` holds the flight mode, the arm state and what each mode flies,
and advances them once per tick (``_update_ground``, ``_check_failsafe``,
``_auto_disarm``, ``_guidance``, called by ``Autopilot.tick``). The command
handlers (``sitl_sim.autopilot.commands``) request its transitions; the
telemetry (``sitl_sim.autopilot.telemetry``) reports its state.

Notes
-----
PX4 behaviour implemented here (what MAVSDK, MAVProxy and pymavlink scripts rely on):

- Modes AUTO.LOITER (Hold, the boot mode; entered in flight, the vehicle brakes
  to where it can stop), AUTO.TAKEOFF (climb to ``MIS_TAKEOFF_ALT`` above home
  at ``MPC_TKO_SPEED``, then Hold), AUTO.LAND (descend at ``MPC_LAND_SPEED``),
  AUTO.RTL (home at the current altitude, then Land; ``auto_mission``
  picks the closest rally point instead when there is one), DO_REPOSITION (Hold at a
  new point) and OFFBOARD.
- Auto-disarm ``COM_DISARM_LAND`` s after touchdown, or ``COM_DISARM_PRFLT`` s
  after arming without taking off.
- Goals (takeoff, Hold, reposition, RTL, a bare offboard position step) are
  flown as trajectories (``_follow``): the reference is speed- and
  acceleration-limited (``MPC_XY_CRUISE``, ``MPC_ACC_HOR``, ...) and carries
  velocity and acceleration feed-forward, so the geometric controller tracks it
  instead of overshooting a jump.
- OFFBOARD is flown only while offboard setpoints stream, of any kind
  (``sitl_sim.autopilot.offboard`` flies them). When the stream has been silent
  longer than ``COM_OF_LOSS_T`` the vehicle fails safe to Hold, then after
  ``COM_FAIL_ACT_T`` s runs ``COM_OBL_ACT`` (0 Land, 1 stay in Hold). The
  STATUSTEXT announcing it carries both times (vehicle clock).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from protocol.mavlink import (
    AttitudeTarget,
    PositionTarget,
    Px4AutoSubMode,
    Px4MainMode,
    mavlink,
    px4_mode_name,
)
from sitl_sim.autopilot.base import (
    AutopilotBase,
    AutopilotConfig,
    FloatArray,
    SimSetpoint,
    VehicleSnapshot,
    tuple3,
)
from sitl_sim.params import ParamSet

__all__ = [
    "HOLD",
    "LAND",
    "OFFBOARD",
    "RC_MODES",
    "RTL",
    "TAKEOFF",
    "Failsafe",
    "Goal",
    "ModeMachine",
    "Offboard",
]

M = mavlink

HOLD = (Px4MainMode.AUTO, Px4AutoSubMode.LOITER)
TAKEOFF = (Px4MainMode.AUTO, Px4AutoSubMode.TAKEOFF)
LAND = (Px4MainMode.AUTO, Px4AutoSubMode.LAND)
RTL = (Px4MainMode.AUTO, Px4AutoSubMode.RTL)
OFFBOARD = (Px4MainMode.OFFBOARD, 0)
RC_MODES = {Px4MainMode.MANUAL, Px4MainMode.ALTCTL, Px4MainMode.POSCTL, Px4MainMode.ACRO,
            Px4MainMode.STABILIZED, Px4MainMode.RATTITUDE}
"""PX4 main modes flown from RC sticks: the simulated vehicles have no RC, so these are refused."""

_LANDED_Z_M = 0.05
_LANDED_SPEED_M_S = 0.1
_AIRBORNE_Z_M = 0.3
_DECEL_SHARE = 0.8
_SNAP_M = 0.005
_SNAP_M_S = 0.05
_SETTLED_SPEED_M_S = 0.2
_RTL_ARRIVED_M = 0.3
_MODE_LOG_LEN = 1000


@dataclass
class Offboard:
    """The latest valid offboard setpoint, of any kind, and when it arrived (vehicle time, s)."""

    setpoint: PositionTarget | AttitudeTarget | None = None
    t: float = -math.inf


@dataclass
class Failsafe:
    """An active failsafe: why, when it triggered and when its action runs (vehicle time, s)."""

    reason: str
    t_trigger: float
    t_action: float


@dataclass
class Goal:
    """A point the vehicle is flown to by a speed-limited reference (Takeoff, Hold goto, RTL)."""

    pos_enu: NDArray[np.float64]
    speed_xy: float
    speed_z: float
    yaw_enu: float


class ModeMachine(AutopilotBase):
    """PX4 modes, arming, failsafes and the setpoint each mode flies (see the module docstring)."""

    def __init__(self, config: AutopilotConfig, params: ParamSet | None = None) -> None:
        super().__init__(config, params)
        self.mode: tuple[int, int] = HOLD
        self.armed = False
        self.mode_log: deque[tuple[float, str, str]] = deque(maxlen=_MODE_LOG_LEN)
        """(vehicle time s, mode name, reason) of every mode change."""
        self._offboard = Offboard()
        self._failsafe: Failsafe | None = None
        self._goal: Goal | None = None
        self._ref: FloatArray | None = None
        self._ref_vel: FloatArray | None = None
        self._hold_pos = self._home.copy()
        self._hold_yaw = math.nan
        self._land_xy: NDArray[np.float64] | None = None
        self._has_flown = False
        self._ground_since: float | None = None
        self._armed_since: float | None = None
        self._on_ground = True

    @property
    def mode_name(self) -> str:
        """Name of the current PX4 mode (``"OFFBOARD"``, ``"AUTO.LOITER"``...)."""
        return px4_mode_name(*self.mode)

    @property
    def failsafe_active(self) -> bool:
        """True while a failsafe is active (triggered and not yet cleared)."""
        return self._failsafe is not None

    # ------------------------------------------------------------------ transitions

    def _set_mode(self, mode: tuple[int, int], reason: str) -> None:
        if mode != self.mode:
            self.mode = (int(mode[0]), int(mode[1]))
            self.mode_log.append((self._now, self.mode_name, reason))
        self._failsafe = None if reason != "failsafe" else self._failsafe
        self._goal = None
        self._ref = self._ref_vel = None
        pos = self._pos_now()
        self._hold_pos = pos
        self._hold_yaw = self._yaw_now()
        self._land_xy = pos[:2].copy() if mode == LAND else None

    def _enter_hold(self, reason: str, goal: Goal | None = None) -> None:
        """Hold at ``goal``, or where the vehicle can stop from its current velocity."""
        brake = self._brake_goal()
        self._set_mode(HOLD, reason)
        if goal is None and self.armed and not self._on_ground:
            goal = Goal(brake, self._p("MPC_XY_CRUISE"), self._p("MPC_Z_VEL_MAX_UP"), self._yaw_now())
        self._goal = goal

    def _enter_takeoff(self, alt_enu: float, xy: NDArray[np.float64] | None, yaw: float, reason: str) -> None:
        self._set_mode(TAKEOFF, reason)
        pos = self._pos_now()
        target = np.array([*(pos[:2] if xy is None else xy), alt_enu])
        self._goal = Goal(target, speed_xy=self._p("MPC_XY_VEL_MAX"), speed_z=self._p("MPC_TKO_SPEED"),
                          yaw_enu=self._hold_yaw if math.isnan(yaw) else yaw)

    def _enter_land(self, reason: str, xy: NDArray[np.float64] | None = None) -> None:
        self._set_mode(LAND, reason)
        if xy is not None:
            self._land_xy = np.asarray(xy, dtype=float)

    def _enter_rtl(self, reason: str) -> None:
        self._set_mode(RTL, reason)
        pos = self._pos_now()
        z = max(float(pos[2]), float(self._home[2]) + self._p("MIS_TAKEOFF_ALT"))
        z = min(z, float(self._fence_max[2]))
        self._goal = Goal(np.array([self._home[0], self._home[1], z]), self._p("MPC_XY_CRUISE"),
                          self._p("MPC_Z_VEL_MAX_UP"), self._hold_yaw)

    def _arm(self, armed: bool, reason: str) -> None:
        if armed == self.armed:
            return
        self.armed = armed
        self._armed_since = self._now if armed else None
        self._has_flown = False
        self.mode_log.append((self._now, "ARMED" if armed else "DISARMED", reason))
        if armed:
            self._hold_pos = self._pos_now()
            self._hold_yaw = self._yaw_now()
        self.notify(f"{'Armed' if armed else 'Disarmed'} by {reason}", M.MAV_SEVERITY_INFO)

    # ------------------------------------------------------------------ tick parts

    def _update_ground(self, s: VehicleSnapshot, now: float) -> None:
        pos, vel = s.pos_enu, s.vel_enu
        ground = bool(s.landed) or (
            float(pos[2]) <= _LANDED_Z_M and math.hypot(*vel) <= _LANDED_SPEED_M_S)
        if float(pos[2]) > _AIRBORNE_Z_M and self.armed:
            self._has_flown = True
        if ground and not self._on_ground:
            self._ground_since = now
        elif not ground:
            self._ground_since = None
        elif self._ground_since is None:
            self._ground_since = now
        self._on_ground = ground

    def _check_failsafe(self, now: float, s: VehicleSnapshot) -> None:
        if self.mode == OFFBOARD:
            silence = now - self._offboard.t
            limit = self._p("COM_OF_LOSS_T")
            if silence > limit:
                self.counters.failsafes += 1
                self._failsafe = Failsafe("offboard lost", now, now + self._p("COM_FAIL_ACT_T"))
                self._enter_hold("failsafe")
                self.notify(f"Failsafe: offboard lost, Hold at t={now:.3f} s, last setpoint "
                            f"t={self._offboard.t:.3f} s (COM_OF_LOSS_T {limit:g} s)",
                            M.MAV_SEVERITY_CRITICAL)
        fs = self._failsafe
        if fs is not None and self.mode == HOLD and now >= fs.t_action:
            self._failsafe = None
            if self.params.get_int("COM_OBL_ACT") == 0 and self.armed and not self._on_ground:
                self._enter_land("failsafe action")
                self.notify(f"Failsafe: landing at t={now:.3f} s (COM_OBL_ACT Land)", M.MAV_SEVERITY_CRITICAL)

    def _auto_disarm(self, now: float) -> None:
        if not self.armed or not self._on_ground or self._ground_since is None:
            return
        on_ground_s = now - self._ground_since
        if self._has_flown:
            limit = self._p("COM_DISARM_LAND")
            if limit > 0 and on_ground_s >= limit:
                self._arm(False, "auto-disarm after landing")
                if self.mode in (LAND, RTL):
                    self._set_mode(HOLD, "landed")
        else:
            limit = self._p("COM_DISARM_PRFLT")
            if limit > 0 and now - max(self._ground_since, self._armed_since or now) >= limit:
                self._arm(False, "auto-disarm, no takeoff")

    # ------------------------------------------------------------------ guidance

    def _follow(self, goal: Goal, s: VehicleSnapshot, dt: float
                ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Advance the reference toward ``goal``: its (position, velocity, acceleration), ENU.

        Speed-limited (the goal's speeds), acceleration-limited (``MPC_ACC_HOR``;
        vertically the smaller of ``MPC_ACC_UP_MAX`` and ``MPC_ACC_DOWN_MAX``) and
        slowing down as ``v <= sqrt(2 a d)`` on the last stretch, so a position step
        becomes a trajectory the controller can track with feed-forward instead of
        a jump it overshoots. Starts from the vehicle's own position and velocity.
        """
        if self._ref is None or self._ref_vel is None:
            self._ref = np.array(s.pos_enu, dtype=float)
            self._ref_vel = np.array(s.vel_enu, dtype=float)
        ref, v = self._ref, self._ref_vel
        a_xy = self._p("MPC_ACC_HOR")
        a_z = min(self._p("MPC_ACC_UP_MAX"), self._p("MPC_ACC_DOWN_MAX"))
        d = goal.pos_enu - ref
        v_des = np.zeros(3)
        dxy = float(np.hypot(d[0], d[1]))
        if dxy > 1e-9:
            v_des[:2] = d[:2] / dxy * min(goal.speed_xy, math.sqrt(2.0 * _DECEL_SHARE * a_xy * dxy))
        dz = float(d[2])
        if abs(dz) > 1e-9:
            v_des[2] = math.copysign(min(goal.speed_z, math.sqrt(2.0 * _DECEL_SHARE * a_z * abs(dz))), dz)
        if dt <= 0:
            return ref.copy(), v.copy(), np.zeros(3)
        dv = v_des - v
        nxy = float(np.hypot(dv[0], dv[1]))
        if nxy > a_xy * dt:
            dv[:2] *= a_xy * dt / nxy
        dv[2] = float(np.clip(dv[2], -a_z * dt, a_z * dt))
        v_new = v + dv
        ref_new = ref + 0.5 * (v + v_new) * dt
        acc = dv / dt
        if math.dist(goal.pos_enu, ref_new) < _SNAP_M and math.hypot(*v_new) < _SNAP_M_S:
            ref_new, v_new, acc = goal.pos_enu.copy(), np.zeros(3), np.zeros(3)
        self._ref, self._ref_vel = ref_new, v_new
        return ref_new.copy(), v_new.copy(), acc

    def _at_goal(self, goal: Goal) -> bool:
        if self._ref is None or self._ref_vel is None:
            return False
        return bool(np.array_equal(self._ref, goal.pos_enu)) and not self._ref_vel.any()

    def _brake_goal(self) -> FloatArray:
        """Where the vehicle stops from its current velocity at the acceleration limits (inside the fence)."""
        if self._state is None:
            return self._pos_now()
        p = np.array(self._state.pos_enu, dtype=float)
        v = np.array(self._state.vel_enu, dtype=float)
        a_z = min(self._p("MPC_ACC_UP_MAX"), self._p("MPC_ACC_DOWN_MAX"))
        a = np.array([self._p("MPC_ACC_HOR"), self._p("MPC_ACC_HOR"), a_z])
        stop = p + v * np.abs(v) / (2.0 * _DECEL_SHARE * a)
        return self._clamp_fence(stop)

    def _guidance(self, s: VehicleSnapshot, dt: float) -> SimSetpoint:
        nan3 = (math.nan, math.nan, math.nan)
        pos_now = np.asarray(s.pos_enu, dtype=float)
        if not self.armed:
            return SimSetpoint(tuple3(pos_now), (0.0, 0.0, 0.0), nan3, math.nan)
        if self.mode == LAND:
            xy = self._land_xy if self._land_xy is not None else pos_now[:2]
            return SimSetpoint((float(xy[0]), float(xy[1]), math.nan), (0.0, 0.0, -self._p("MPC_LAND_SPEED")),
                               nan3, self._hold_yaw)
        if self.mode in (TAKEOFF, RTL, HOLD) and self._goal is not None:
            goal = self._goal
            ref, vel, acc = self._follow(goal, s, dt)
            settled = (abs(float(pos_now[2]) - goal.pos_enu[2]) <= self._p("NAV_MC_ALT_RAD")
                       and abs(float(s.vel_enu[2])) <= _SETTLED_SPEED_M_S)
            if self.mode == TAKEOFF and self._at_goal(goal) and settled:
                ref_state = (self._ref, self._ref_vel)
                self._enter_hold("takeoff complete", goal)
                self._ref, self._ref_vel = ref_state
            elif (self.mode == RTL and self._at_goal(goal)
                  and float(np.linalg.norm(pos_now - goal.pos_enu)) <= _RTL_ARRIVED_M):
                self._enter_land("RTL at home", xy=goal.pos_enu[:2])
            return SimSetpoint(tuple3(ref), tuple3(vel), tuple3(acc), goal.yaw_enu)
        return SimSetpoint(tuple3(self._hold_pos), (0.0, 0.0, 0.0), nan3, self._hold_yaw)
