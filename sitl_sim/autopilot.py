"""A PX4-like autopilot for one simulated vehicle: modes, commands, parameters, offboard, telemetry.

Pure: ``Autopilot.handle(msg, now_s)`` turns one received MAVLink message into
the replies for the link it came on; ``Autopilot.tick(now_s, state)`` advances
the state machine and returns the telemetry due for every link, the commanded
arm state and the setpoint for ``LockstepSim``. No sockets, no clocks: ``now_s``
is the vehicle's time since boot (s), which is also what ``time_boot_ms`` on the
wire reports.

Behaviour, as PX4 (what MAVSDK, MAVProxy and pymavlink scripts rely on):

- HEARTBEAT from compid 1, ``MAV_AUTOPILOT_PX4``, ``MAV_TYPE_QUADROTOR``,
  PX4 custom modes (``CUSTOM_MODE_ENABLED`` always set, honest armed bit).
- Modes AUTO.LOITER (Hold, the boot mode; entered in flight, the vehicle brakes
  to where it can stop), AUTO.TAKEOFF (climb to ``MIS_TAKEOFF_ALT`` above home
  at ``MPC_TKO_SPEED``, then Hold), AUTO.LAND (descend at ``MPC_LAND_SPEED``),
  AUTO.RTL (home at the current altitude, then Land), DO_REPOSITION (Hold at a
  new point) and OFFBOARD. Modes that need RC or a mission are refused.
  Auto-disarm ``COM_DISARM_LAND`` s after touchdown, or ``COM_DISARM_PRFLT`` s
  after arming without taking off.
- Goals (takeoff, Hold, reposition, RTL, a bare offboard position step) are
  flown as trajectories: the reference is speed- and acceleration-limited
  (``MPC_XY_CRUISE``, ``MPC_ACC_HOR``, ...) and carries velocity and
  acceleration feed-forward, so the geometric controller tracks it instead of
  overshooting a jump. Offboard setpoints that bring their own velocity or
  acceleration (a planner's trajectory, as ``gcs serve`` streams) pass through
  unchanged.
- OFFBOARD is entered only while SET_POSITION_TARGET_LOCAL_NED setpoints stream
  (the last valid one at most ``COM_OF_LOSS_T`` s old). When the stream has been
  silent longer than ``COM_OF_LOSS_T`` the vehicle fails safe to Hold, then
  after ``COM_FAIL_ACT_T`` s runs ``COM_OBL_ACT`` (0 Land, 1 stay in Hold). The
  STATUSTEXT announcing it carries both times (vehicle clock).
- Setpoints: non-finite values, FORCE and frames other than LOCAL_NED are
  refused (not flown, and they do not keep the stream alive); positions outside
  the geofence are clamped into it, ``_FENCE_MARGIN_M`` inside; velocity
  components that would carry the vehicle through the geofence within
  ``_FENCE_LOOKAHEAD_S`` are replaced by holding at the fence; speeds,
  acceleration feed-forward and yaw rate are clamped to limits. Discrete goals
  (takeoff altitude, land point, DO_REPOSITION) outside the geofence are
  refused with DENIED.
- Commands: COMMAND_LONG and COMMAND_INT answered by COMMAND_ACK; NaN
  parameters mean "unset / keep current", as PX4 (MAVSDK sends NaN in unused
  parameters); unknown commands get UNSUPPORTED; messages addressed to another
  system or component are ignored without an answer.
- Parameters: the fixed typed set of ``sitl_sim.params`` (PARAM_REQUEST_LIST,
  PARAM_REQUEST_READ by name or index, PARAM_SET echoed by PARAM_VALUE; a
  refused set echoes the unchanged value and explains in STATUSTEXT).
- Telemetry at PX4-like rates, changeable with SET_MESSAGE_INTERVAL;
  REQUEST_MESSAGE, GET_HOME_POSITION, REQUEST_AUTOPILOT_CAPABILITIES and
  GET_MESSAGE_INTERVAL answered after their ACK.

Frames: inside ENU world / FLU body (``pos_enu``, ``R_enu_flu``); every NED/FRD
quantity on the wire goes through ``protocol.frames`` / ``protocol.mavlink``.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from protocol.frames import (
    enu_to_ned,
    flu_to_frd,
    geodetic_to_ned,
    ned_to_enu,
    ned_to_geodetic,
    quat_enu_flu_to_ned_frd,
    quat_to_euler,
    rotmat_to_quat,
    wrap_pi,
    yaw_enu_to_ned,
    yaw_ned_to_enu,
)
from protocol.mavlink import Px4AutoSubMode, Px4MainMode, Setpoint, mavlink, px4_mode_name, setpoint_from_msg
from protocol.world import Origin, Scenario, Workspace
from sitl_sim.params import ParamSet, ParamSetError, default_specs

FloatArray = NDArray[np.float64]

__all__ = [
    "FORCE_MAGIC",
    "STREAM_DEFAULT_HZ",
    "Autopilot",
    "AutopilotConfig",
    "LogLine",
    "SimSetpoint",
    "TickOutput",
    "VehicleSnapshot",
]

M = mavlink
FORCE_MAGIC = 21196
"""COMPONENT_ARM_DISARM param2 that forces arming/disarming past the checks (MAVLink spec)."""

_HOLD = (Px4MainMode.AUTO, Px4AutoSubMode.LOITER)
_TAKEOFF = (Px4MainMode.AUTO, Px4AutoSubMode.TAKEOFF)
_LAND = (Px4MainMode.AUTO, Px4AutoSubMode.LAND)
_RTL = (Px4MainMode.AUTO, Px4AutoSubMode.RTL)
_OFFBOARD = (Px4MainMode.OFFBOARD, 0)
_RC_MODES = {Px4MainMode.MANUAL, Px4MainMode.ALTCTL, Px4MainMode.POSCTL, Px4MainMode.ACRO,
             Px4MainMode.STABILIZED, Px4MainMode.RATTITUDE}

STREAM_DEFAULT_HZ: dict[int, float] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 2.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 30.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 20.0,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
    M.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
}
"""Default telemetry rates (Hz) per message id, close to PX4's onboard/normal link profiles."""

_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0

_ON_REQUEST_ONLY = {M.MAVLINK_MSG_ID_AUTOPILOT_VERSION}

_SENSORS = (
    M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL | M.MAV_SYS_STATUS_SENSOR_3D_MAG
    | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | M.MAV_SYS_STATUS_SENSOR_GPS
    | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | M.MAV_SYS_STATUS_GEOFENCE | M.MAV_SYS_STATUS_AHRS | M.MAV_SYS_STATUS_SENSOR_BATTERY
    | M.MAV_SYS_STATUS_PREARM_CHECK
)

_CAPABILITIES = (
    M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)
_FLIGHT_SW_VERSION = (1 << 24) | (14 << 16) | (0 << 8) | 255  # reported as PX4 v1.14.0 release

_LANDED_Z_M = 0.05
_LANDED_SPEED_M_S = 0.1
_AIRBORNE_Z_M = 0.3
_FENCE_LOOKAHEAD_S = 0.5
_DECEL_SHARE = 0.8
_SNAP_M = 0.005
_SNAP_M_S = 0.05
_FENCE_MARGIN_M = 0.3
_ACC_FF_MAX_M_S2 = 2.0 * 9.81
_YAW_RATE_MAX_RAD_S = math.radians(200.0)  # PX4's MC_YAWRATE_MAX default
_SETTLED_SPEED_M_S = 0.2
_RTL_ARRIVED_M = 0.3
_NOTICE_MIN_INTERVAL_S = 1.0
_STATUSTEXT_CHUNK = 50
_MODE_LOG_LEN = 1000


# --------------------------------------------------------------------------- data in and out


@dataclass(frozen=True)
class VehicleSnapshot:
    """The true state of one vehicle as the autopilot's estimator would see it (ENU/FLU, SI)."""

    pos_enu: NDArray[np.float64]
    vel_enu: NDArray[np.float64]
    R_enu_flu: NDArray[np.float64]
    omega_flu: NDArray[np.float64]
    landed: bool


@dataclass(frozen=True)
class SimSetpoint:
    """A setpoint for ``LockstepSim.set_setpoints`` (ENU, SI), with its NaN conventions.

    NaN in a ``pos_enu`` component: that axis' position error is not used; NaN
    velocity: zero target velocity; NaN acceleration: no feed-forward; NaN yaw:
    hold the current yaw.
    """

    pos_enu: tuple[float, float, float]
    vel_enu: tuple[float, float, float]
    acc_enu: tuple[float, float, float]
    yaw_enu: float
    yaw_rate_enu: float = 0.0


class TickOutput(NamedTuple):
    """What ``Autopilot.tick`` returns: messages for every link, arm state, setpoint."""

    messages: list[Any]
    armed: bool
    setpoint: SimSetpoint


@dataclass(frozen=True)
class LogLine:
    """A line for the node's log: vehicle time (s), MAV_SEVERITY, text."""

    t: float
    severity: int
    text: str


@dataclass(frozen=True)
class AutopilotConfig:
    """Static configuration of one vehicle's autopilot.

    ``home_enu`` is the spawn point (ENU m, fleet frame); ``workspace`` the
    geofence; ``origin`` the fleet frame's geodetic origin (LOCAL_POSITION_NED
    zero, GLOBAL_POSITION_INT derived from it).
    """

    sysid: int
    workspace: Workspace
    origin: Origin
    home_enu: tuple[float, float, float]
    compid: int = 1
    takeoff_alt_m: float = 2.5

    def __post_init__(self) -> None:
        if not 1 <= self.sysid <= 254:
            raise ValueError(f"sysid {self.sysid} outside 1..254")
        if not all(math.isfinite(c) for c in self.home_enu):
            raise ValueError(f"home_enu {self.home_enu} must be finite")

    @classmethod
    def from_scenario(cls, scenario: Scenario, sysid: int, home_enu: Sequence[float]) -> AutopilotConfig:
        h = tuple(float(c) for c in home_enu)
        return cls(sysid=sysid, workspace=scenario.workspace, origin=scenario.origin,
                   home_enu=(h[0], h[1], h[2]))


@dataclass
class _Offboard:
    """The latest valid offboard setpoint and when it arrived (vehicle time, s)."""

    setpoint: Setpoint | None = None
    t: float = -math.inf


@dataclass
class _Failsafe:
    reason: str
    t_trigger: float
    t_action: float


@dataclass
class _Goal:
    """A point the vehicle is flown to by a speed-limited reference (Takeoff, Hold goto, RTL)."""

    pos_enu: NDArray[np.float64]
    speed_xy: float
    speed_z: float
    yaw_enu: float


@dataclass
class _Counters:
    commands: int = 0
    commands_unsupported: int = 0
    commands_denied: int = 0
    foreign: int = 0
    ignored: int = 0
    setpoints: int = 0
    setpoints_refused: int = 0
    setpoints_clamped: int = 0
    params_unknown: int = 0
    params_refused: int = 0
    failsafes: int = 0
    by_type: dict[str, int] = field(default_factory=dict)


# --------------------------------------------------------------------------- the autopilot


class Autopilot:
    """PX4-like autopilot state machine of one vehicle (see the module docstring)."""

    def __init__(self, config: AutopilotConfig, params: ParamSet | None = None) -> None:
        self.cfg = config
        self.params = params if params is not None else ParamSet(
            default_specs(config.sysid, config.takeoff_alt_m))
        self.mode: tuple[int, int] = _HOLD
        self.armed = False
        self.counters = _Counters()
        self.mode_log: deque[tuple[float, str, str]] = deque(maxlen=_MODE_LOG_LEN)
        """(vehicle time s, mode name, reason) of every mode change."""
        self._now = 0.0
        self._home = np.array(config.home_enu, dtype=float)
        lla = ned_to_geodetic(enu_to_ned(self._home), config.origin.lat_deg, config.origin.lon_deg,
                              config.origin.alt_m)
        self._home_lla = (float(lla[0]), float(lla[1]), float(lla[2]))
        self._fence_min = np.array(config.workspace.min, dtype=float)
        self._fence_max = np.array(config.workspace.max, dtype=float)
        self._fence_lo = self._fence_min + np.array([_FENCE_MARGIN_M, _FENCE_MARGIN_M, 0.0])
        self._fence_hi = self._fence_max - _FENCE_MARGIN_M
        self._sp_cache: tuple[Setpoint, float, SimSetpoint] | None = None
        self._offboard = _Offboard()
        self._failsafe: _Failsafe | None = None
        self._goal: _Goal | None = None
        self._ref: FloatArray | None = None
        self._ref_vel: FloatArray | None = None
        self._hold_pos = self._home.copy()
        self._hold_yaw = math.nan
        self._land_xy: NDArray[np.float64] | None = None
        self._has_flown = False
        self._ground_since: float | None = None
        self._armed_since: float | None = None
        self._last_tick: float | None = None
        self._state: VehicleSnapshot | None = None
        self._on_ground = True
        self._interval: dict[int, float] = {k: 1.0 / hz for k, hz in STREAM_DEFAULT_HZ.items()}
        # Each vehicle's streams start at a phase of their own (golden-ratio spread by sysid), as
        # vehicles booted at different times do: in step, a fleet's telemetry arrives in bursts of
        # every vehicle at once (50 vehicles: ~250 messages in one 10 ms tick, none in the next).
        self._phase = (config.sysid * _GOLDEN) % 1.0
        self._due: dict[int, float] = {k: self._phase * iv for k, iv in self._interval.items()}
        self._outbox: list[Any] = []
        self._log: list[LogLine] = []
        self._last_notice: dict[str, float] = {}
        self._text_id = 0
        self._att_cache: tuple[float, FloatArray, FloatArray] | None = None

    # ------------------------------------------------------------------ public

    @property
    def sysid(self) -> int:
        return self.cfg.sysid

    @property
    def mode_name(self) -> str:
        return px4_mode_name(*self.mode)

    @property
    def failsafe_active(self) -> bool:
        return self._failsafe is not None

    def notify(self, text: str, severity: int = M.MAV_SEVERITY_INFO, now_s: float | None = None) -> None:
        """Queue a STATUSTEXT for every link (sent by the next ``tick``) and a log line."""
        t = self._now if now_s is None else now_s
        self._log.append(LogLine(t, severity, text))
        self._text_id = self._text_id % 0xFFFF + 1
        self._outbox.extend(_statustext(text, severity, chunk_id=self._text_id))

    def pop_log(self) -> list[LogLine]:
        """Log lines (everything also sent as STATUSTEXT) since the last call."""
        out, self._log = self._log, []
        return out

    def handle(self, msg: Any, now_s: float) -> list[Any]:
        """Process one received message; returns the replies for the link it arrived on."""
        self._now = now_s
        mtype = msg.get_type()
        handler = _HANDLERS.get(mtype)
        if handler is None:
            self.counters.ignored += 1
            self.counters.by_type[mtype] = self.counters.by_type.get(mtype, 0) + 1
            return []
        if not self._for_me(msg):
            self.counters.foreign += 1
            return []
        return handler(self, msg, now_s)

    def tick(self, now_s: float, state: VehicleSnapshot) -> TickOutput:
        """Advance modes, timers and failsafes to ``now_s``; telemetry, arm state and setpoint."""
        dt = 0.0 if self._last_tick is None else max(0.0, now_s - self._last_tick)
        self._last_tick = now_s
        self._now = now_s
        self._state = state
        self._update_ground(state, now_s)
        self._check_failsafe(now_s, state)
        self._auto_disarm(now_s)
        sp = self._guidance(state, dt)
        msgs, self._outbox = self._outbox, []
        msgs.extend(self._telemetry(now_s, state))
        return TickOutput(msgs, self.armed, sp)

    # ------------------------------------------------------------------ helpers

    def _for_me(self, msg: Any) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.cfg.sysid) and tc in (0, self.cfg.compid)

    def _notice(self, key: str, text: str, severity: int = M.MAV_SEVERITY_WARNING) -> None:
        """A rate-limited ``notify``: floods of bad input must not flood STATUSTEXT.

        ``key`` must come from a small fixed set (never from wire data), so the
        table of last notices stays bounded whatever arrives.
        """
        last = self._last_notice.get(key, -math.inf)
        if self._now - last >= _NOTICE_MIN_INTERVAL_S:
            self._last_notice[key] = self._now
            self.notify(text, severity)

    def _p(self, name: str) -> float:
        return self.params[name]

    def _yaw_now(self) -> float:
        if self._state is None:
            return 0.0
        R = self._state.R_enu_flu
        return math.atan2(float(R[1, 0]), float(R[0, 0]))

    def _pos_now(self) -> NDArray[np.float64]:
        return self._home.copy() if self._state is None else np.array(self._state.pos_enu, dtype=float)

    def _inside_fence(self, p: NDArray[np.float64]) -> bool:
        return bool(np.all(p >= self._fence_min) and np.all(p <= self._fence_max))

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
        self._land_xy = pos[:2].copy() if mode == _LAND else None

    def _enter_hold(self, reason: str, goal: _Goal | None = None) -> None:
        """Hold at ``goal``, or where the vehicle can stop from its current velocity."""
        brake = self._brake_goal()
        self._set_mode(_HOLD, reason)
        if goal is None and self.armed and not self._on_ground:
            goal = _Goal(brake, self._p("MPC_XY_CRUISE"), self._p("MPC_Z_VEL_MAX_UP"), self._yaw_now())
        self._goal = goal

    def _enter_takeoff(self, alt_enu: float, xy: NDArray[np.float64] | None, yaw: float, reason: str) -> None:
        self._set_mode(_TAKEOFF, reason)
        pos = self._pos_now()
        target = np.array([*(pos[:2] if xy is None else xy), alt_enu])
        self._goal = _Goal(target, speed_xy=self._p("MPC_XY_VEL_MAX"), speed_z=self._p("MPC_TKO_SPEED"),
                           yaw_enu=self._hold_yaw if math.isnan(yaw) else yaw)

    def _enter_land(self, reason: str, xy: NDArray[np.float64] | None = None) -> None:
        self._set_mode(_LAND, reason)
        if xy is not None:
            self._land_xy = np.asarray(xy, dtype=float)

    def _enter_rtl(self, reason: str) -> None:
        self._set_mode(_RTL, reason)
        pos = self._pos_now()
        z = max(float(pos[2]), float(self._home[2]) + self._p("MIS_TAKEOFF_ALT"))
        z = min(z, float(self._fence_max[2]))
        self._goal = _Goal(np.array([self._home[0], self._home[1], z]), self._p("MPC_XY_CRUISE"),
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
        if self.mode == _OFFBOARD:
            silence = now - self._offboard.t
            limit = self._p("COM_OF_LOSS_T")
            if silence > limit:
                self.counters.failsafes += 1
                self._failsafe = _Failsafe("offboard lost", now, now + self._p("COM_FAIL_ACT_T"))
                self._enter_hold("failsafe")
                self.notify(f"Failsafe: offboard lost, Hold at t={now:.3f} s, last setpoint "
                            f"t={self._offboard.t:.3f} s (COM_OF_LOSS_T {limit:g} s)",
                            M.MAV_SEVERITY_CRITICAL)
        fs = self._failsafe
        if fs is not None and self.mode == _HOLD and now >= fs.t_action:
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
                if self.mode in (_LAND, _RTL):
                    self._set_mode(_HOLD, "landed")
        else:
            limit = self._p("COM_DISARM_PRFLT")
            if limit > 0 and now - max(self._ground_since, self._armed_since or now) >= limit:
                self._arm(False, "auto-disarm, no takeoff")

    def _follow(self, goal: _Goal, s: VehicleSnapshot, dt: float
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

    def _at_goal(self, goal: _Goal) -> bool:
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

    def _clamp_fence(self, p: FloatArray) -> FloatArray:
        """``p`` clamped into the geofence shrunk by ``_FENCE_MARGIN_M`` (not at the ground)."""
        return np.minimum(np.maximum(p, self._fence_lo), self._fence_hi)

    def _guidance(self, s: VehicleSnapshot, dt: float) -> SimSetpoint:
        nan3 = (math.nan, math.nan, math.nan)
        pos_now = np.asarray(s.pos_enu, dtype=float)
        if not self.armed:
            return SimSetpoint(_t3(pos_now), (0.0, 0.0, 0.0), nan3, math.nan)
        if self.mode == _OFFBOARD and self._offboard.setpoint is not None:
            return self._offboard_setpoint(self._offboard.setpoint, s, dt)
        if self.mode == _LAND:
            xy = self._land_xy if self._land_xy is not None else pos_now[:2]
            return SimSetpoint((float(xy[0]), float(xy[1]), math.nan), (0.0, 0.0, -self._p("MPC_LAND_SPEED")),
                               nan3, self._hold_yaw)
        if self.mode in (_TAKEOFF, _RTL, _HOLD) and self._goal is not None:
            goal = self._goal
            ref, vel, acc = self._follow(goal, s, dt)
            settled = (abs(float(pos_now[2]) - goal.pos_enu[2]) <= self._p("NAV_MC_ALT_RAD")
                       and abs(float(s.vel_enu[2])) <= _SETTLED_SPEED_M_S)
            if self.mode == _TAKEOFF and self._at_goal(goal) and settled:
                ref_state = (self._ref, self._ref_vel)
                self._enter_hold("takeoff complete", goal)
                self._ref, self._ref_vel = ref_state
            elif (self.mode == _RTL and self._at_goal(goal)
                  and float(np.linalg.norm(pos_now - goal.pos_enu)) <= _RTL_ARRIVED_M):
                self._enter_land("RTL at home", xy=goal.pos_enu[:2])
            return SimSetpoint(_t3(ref), _t3(vel), _t3(acc), goal.yaw_enu)
        return SimSetpoint(_t3(self._hold_pos), (0.0, 0.0, 0.0), nan3, self._hold_yaw)

    def _offboard_setpoint(self, sp: Setpoint, s: VehicleSnapshot, dt: float) -> SimSetpoint:
        if sp.pos_enu is None or (sp.vel_enu is None and sp.acc_enu is None):
            return self._offboard_setpoint_now(sp, s, dt)
        # A position with feed-forward (what the GCS streams) does not depend on the vehicle's
        # state: worked out once per setpoint, not once per tick (50 vehicles: 5000 ticks/s).
        self._ref = self._ref_vel = None
        cache = self._sp_cache
        if cache is None or cache[0] is not sp or cache[1] != self._hold_yaw:
            cache = self._sp_cache = (sp, self._hold_yaw, self._offboard_setpoint_now(sp, s, dt))
        return cache[2]

    def _offboard_setpoint_now(self, sp: Setpoint, s: VehicleSnapshot, dt: float) -> SimSetpoint:
        nan = math.nan
        pos = np.array(sp.pos_enu if sp.pos_enu is not None else (nan, nan, nan), dtype=float)
        vel = np.array(sp.vel_enu if sp.vel_enu is not None else (nan, nan, nan), dtype=float)
        acc = np.array(sp.acc_enu if sp.acc_enu is not None else (nan, nan, nan), dtype=float)
        vxy_max = self._p("MPC_XY_VEL_MAX")
        if sp.vel_enu is not None:
            nxy = float(np.hypot(vel[0], vel[1]))
            if nxy > vxy_max:
                vel[:2] *= vxy_max / nxy
            vel[2] = float(np.clip(vel[2], -self._p("MPC_Z_VEL_MAX_DN"), self._p("MPC_Z_VEL_MAX_UP")))
        if sp.pos_enu is not None and sp.vel_enu is None and sp.acc_enu is None:
            # A bare position is a step: fly it as a trajectory. Setpoints with feed-forward
            # already are one (the GCS streams them) and pass through untouched.
            goal = _Goal(pos, self._p("MPC_XY_CRUISE"), self._p("MPC_Z_VEL_MAX_UP"), nan)
            pos, vel, acc = self._follow(goal, s, dt)
        else:
            self._ref = self._ref_vel = None
        # Keep velocity-driven axes from carrying the vehicle through the fence.
        p_now = np.asarray(s.pos_enu, dtype=float)
        for ax in range(3):
            if not math.isnan(pos[ax]) or math.isnan(vel[ax]):
                continue
            ahead = p_now[ax] + vel[ax] * _FENCE_LOOKAHEAD_S
            lo, hi = self._fence_min[ax], self._fence_max[ax]
            if (ahead > hi and vel[ax] > 0) or (ahead < lo and vel[ax] < 0 and ax != 2):
                pos[ax] = self._clamp_fence(np.where(vel > 0, self._fence_max, self._fence_min))[ax]
                vel[ax] = 0.0
                acc[ax] = nan
                self.counters.setpoints_clamped += 1
                self._notice("fence-vel", f"Geofence: velocity setpoint stopped at the {'xyz'[ax]} fence")
        yaw = self._hold_yaw if sp.yaw_enu is None else sp.yaw_enu
        rate = 0.0 if sp.yaw_rate_enu is None else sp.yaw_rate_enu
        if sp.yaw_rate_enu is not None and sp.yaw_enu is None:
            yaw = nan
        return SimSetpoint(_t3(pos), _t3(vel), _t3(acc), float(yaw), float(rate))

    # ------------------------------------------------------------------ telemetry

    def _telemetry(self, now: float, s: VehicleSnapshot) -> list[Any]:
        out = []
        for mid, interval in self._interval.items():
            if not math.isfinite(interval) or now < self._due[mid]:
                continue
            nxt = self._due[mid] + interval
            self._due[mid] = nxt if nxt > now else now + interval
            out.append(self._build(mid, now, s))
        return out

    def _build(self, mid: int, now: float, s: VehicleSnapshot | None) -> Any:
        tb = int(now * 1000) & 0xFFFFFFFF
        if mid == M.MAVLINK_MSG_ID_HEARTBEAT:
            return self._heartbeat()
        if mid == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            uid = 0x5241_4453_0000_0000 | self.cfg.sysid
            return M.MAVLink_autopilot_version_message(
                _CAPABILITIES, _FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, uid,
                [0] * 18)
        if mid == M.MAVLINK_MSG_ID_HOME_POSITION:
            h_ned = enu_to_ned(self._home)
            lat, lon, alt = self._home_lla
            return M.MAVLink_home_position_message(
                round(lat * 1e7), round(lon * 1e7), round(alt * 1000),
                float(h_ned[0]), float(h_ned[1]), float(h_ned[2]), [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                int(now * 1e6))
        if mid == M.MAVLINK_MSG_ID_SYS_STATUS:
            health = _SENSORS if self._prearm_ok() else _SENSORS & ~M.MAV_SYS_STATUS_PREARM_CHECK
            return M.MAVLink_sys_status_message(_SENSORS, _SENSORS, health, 100, 16200, -1, 100,
                                                0, 0, 0, 0, 0, 0, 0, 0, 0)
        if mid == M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return M.MAVLink_extended_sys_state_message(M.MAV_VTOL_STATE_UNDEFINED, self._landed_state())
        if s is None:
            s = self._state if self._state is not None else VehicleSnapshot(
                self._home, np.zeros(3), np.eye(3), np.zeros(3), True)
        if mid == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            p, v = enu_to_ned(s.pos_enu), enu_to_ned(s.vel_enu)
            return M.MAVLink_local_position_ned_message(tb, *map(float, p), *map(float, v))
        q_ned, w_frd = self._attitude_ned(now, s)
        if mid == M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            return M.MAVLink_attitude_quaternion_message(tb, *map(float, q_ned), *map(float, w_frd),
                                                         [0.0, 0.0, 0.0, 0.0])
        if mid == M.MAVLINK_MSG_ID_ATTITUDE:
            rpy = quat_to_euler(q_ned)
            return M.MAVLink_attitude_message(tb, *map(float, rpy), *map(float, w_frd))
        if mid == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            p_ned = enu_to_ned(s.pos_enu)
            v_ned = enu_to_ned(s.vel_enu)
            o = self.cfg.origin
            lat, lon, alt = ned_to_geodetic(p_ned, o.lat_deg, o.lon_deg, o.alt_m)
            hdg = math.degrees(float(yaw_enu_to_ned(self._yaw_now()))) % 360.0
            return M.MAVLink_global_position_int_message(
                tb, round(float(lat) * 1e7), round(float(lon) * 1e7), round(float(alt) * 1000),
                round((float(alt) - self._home_lla[2]) * 1000),
                *(int(np.clip(round(c * 100), -32768, 32767)) for c in v_ned), int(hdg * 100) % 36000)
        raise KeyError(mid)

    def _attitude_ned(self, now: float, s: VehicleSnapshot) -> tuple[FloatArray, FloatArray]:
        """Attitude quaternion (FRD -> NED) and body rates (FRD), computed once per tick."""
        if self._att_cache is None or self._att_cache[0] != now:
            q = quat_enu_flu_to_ned_frd(rotmat_to_quat(s.R_enu_flu))
            self._att_cache = (now, q, flu_to_frd(s.omega_flu))
        return self._att_cache[1], self._att_cache[2]

    def _heartbeat(self) -> Any:
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.mode[0] in (Px4MainMode.AUTO, Px4MainMode.OFFBOARD):
            base |= M.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.mode[0] == Px4MainMode.AUTO:
            base |= M.MAV_MODE_FLAG_AUTO_ENABLED
        if self.armed:
            base |= M.MAV_MODE_FLAG_SAFETY_ARMED
        if self._failsafe is not None:
            status = M.MAV_STATE_CRITICAL
        else:
            status = M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY
        custom = (self.mode[0] << 16) | (self.mode[1] << 24)
        return M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, base, custom, status, 3)

    def _landed_state(self) -> int:
        if self._on_ground and not (self.armed and self.mode == _TAKEOFF):
            return M.MAV_LANDED_STATE_ON_GROUND
        if self.mode == _TAKEOFF:
            return M.MAV_LANDED_STATE_TAKEOFF
        if self.mode == _LAND:
            return M.MAV_LANDED_STATE_LANDING
        return M.MAV_LANDED_STATE_IN_AIR

    def _prearm_ok(self) -> bool:
        return self._inside_fence(self._pos_now()) and self.mode != _LAND

    # ------------------------------------------------------------------ message handlers

    def _on_command_long(self, msg: Any, now: float) -> list[Any]:
        p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        return self._command(msg, msg.command, [float(x) for x in p], now)

    def _on_command_int(self, msg: Any, now: float) -> list[Any]:
        # COMMAND_INT carries lat/lon as degE7 integers (0 and INT32_MAX mean "unset") and z by frame.
        def deg(v: int) -> float:
            return math.nan if v in (0, 0x7FFFFFFF) else v / 1e7

        z = float(msg.z)
        if msg.frame in (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            z = z + self._home_lla[2]
        elif msg.frame not in (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT, M.MAV_FRAME_MISSION) and (
                msg.command in (M.MAV_CMD_DO_REPOSITION, M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_NAV_LAND)):
            return [self._ack(msg, msg.command, M.MAV_RESULT_DENIED,
                              f"COMMAND_INT {msg.command}: frame {msg.frame} not supported")]
        p = [float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4),
             deg(msg.x), deg(msg.y), z]
        return self._command(msg, msg.command, p, now)

    def _ack(self, msg: Any, command: int, result: int, why: str | None = None) -> Any:
        if result != M.MAV_RESULT_ACCEPTED:
            self.counters.commands_denied += result != M.MAV_RESULT_UNSUPPORTED
            if why:
                self._notice(f"cmd{command}:{result}", why)
        return M.MAVLink_command_ack_message(command, result, 0, 0, msg.get_srcSystem(),
                                             msg.get_srcComponent())

    def _command(self, msg: Any, cmd: int, p: list[float], now: float) -> list[Any]:
        self.counters.commands += 1
        handler = _COMMANDS.get(cmd)
        if handler is None:
            self.counters.commands_unsupported += 1
            return [self._ack(msg, cmd, M.MAV_RESULT_UNSUPPORTED)]
        result, why, extra = handler(self, p)
        return [self._ack(msg, cmd, result, why), *extra]

    # each command handler returns (MAV_RESULT, reason if refused, messages to send after the ACK)

    def _cmd_arm(self, p: list[float]) -> tuple[int, str | None, list[Any]]:
        force = p[1] == FORCE_MAGIC
        if p[0] not in (0.0, 1.0):
            return M.MAV_RESULT_DENIED, f"Arm/disarm: param1 {p[0]} is neither 0 nor 1", []
        if p[0] == 1.0:
            if self.armed:
                return M.MAV_RESULT_ACCEPTED, None, []
            if not force:
                if not self._on_ground:
                    return M.MAV_RESULT_DENIED, "Arming denied: not landed", []
                if self.mode == _LAND:
                    return M.MAV_RESULT_DENIED, "Arming denied: in Land mode", []
                if not self._inside_fence(self._pos_now()):
                    return M.MAV_RESULT_DENIED, "Arming denied: outside geofence", []
                if self.mode == _OFFBOARD and self._now - self._offboard.t > self._p("COM_OF_LOSS_T"):
                    return M.MAV_RESULT_DENIED, "Arming denied: no offboard signal", []
            self._arm(True, "command")
            return M.MAV_RESULT_ACCEPTED, None, []
        if not self.armed:
            return M.MAV_RESULT_ACCEPTED, None, []
        if not self._on_ground and not force:
            return M.MAV_RESULT_DENIED, "Disarming denied: not landed", []
        self._arm(False, "command")
        return M.MAV_RESULT_ACCEPTED, None, []

    def _goal_from_global(self, lat: float, lon: float, alt: float) -> NDArray[np.float64]:
        """ENU goal from optional (NaN: keep current) lat/lon deg and AMSL altitude m; NaN if invalid."""
        pos = self._pos_now()
        o = self.cfg.origin
        if not (math.isnan(lat) or math.isnan(lon)):
            if not (abs(lat) <= 90.0 and abs(lon) <= 180.0):
                return np.full(3, math.nan)  # callers refuse a non-finite goal
            ned = geodetic_to_ned((lat, lon, o.alt_m), o.lat_deg, o.lon_deg, o.alt_m)
            pos[:2] = ned_to_enu(ned)[:2]
        if not math.isnan(alt):
            pos[2] = alt - o.alt_m
        return pos

    def _cmd_takeoff(self, p: list[float]) -> tuple[int, str | None, list[Any]]:
        if not self._on_ground and self.mode == _TAKEOFF:
            return M.MAV_RESULT_ACCEPTED, None, []
        alt = p[6] if not math.isnan(p[6]) else self._home_lla[2] + self._p("MIS_TAKEOFF_ALT")
        goal = self._goal_from_global(p[4], p[5], alt)
        if not self._inside_fence(goal):
            return M.MAV_RESULT_DENIED, "Takeoff denied: target outside geofence", []
        yaw = math.nan if not math.isfinite(p[3]) else float(yaw_ned_to_enu(math.radians(p[3])))
        self._enter_takeoff(float(goal[2]), goal[:2], yaw, "takeoff command")
        return M.MAV_RESULT_ACCEPTED, None, []

    def _cmd_land(self, p: list[float]) -> tuple[int, str | None, list[Any]]:
        goal = self._goal_from_global(p[4], p[5], math.nan)
        if not np.all(np.isfinite(goal[:2])) or not self._inside_fence(np.array([goal[0], goal[1], 0.0])):
            return M.MAV_RESULT_DENIED, "Land denied: landing point outside geofence", []
        self._enter_land("land command", xy=goal[:2])
        return M.MAV_RESULT_ACCEPTED, None, []

    def _cmd_rtl(self, p: list[float]) -> tuple[int, str | None, list[Any]]:
        if not self.armed or self._on_ground:
            return M.MAV_RESULT_DENIED, "RTL denied: not flying", []
        self._enter_rtl("RTL command")
        return M.MAV_RESULT_ACCEPTED, None, []

    def _cmd_reposition(self, p: list[float]) -> tuple[int, str | None, list[Any]]:
        if not self.armed or self._on_ground:
            return M.MAV_RESULT_TEMPORARILY_REJECTED, "Reposition denied: not flying", []
        goal = self._goal_from_global(p[4], p[5], p[6])
        if not np.all(np.isfinite(goal)) or not self._inside_fence(goal):
            return M.MAV_RESULT_DENIED, "Reposition denied: target outside geofence", []
        speed = p[0] if math.isfinite(p[0]) and p[0] > 0 else self._p("MPC_XY_CRUISE")
        yaw = self._yaw_now() if not math.isfinite(p[3]) else float(yaw_ned_to_enu(math.radians(p[3])))
        self._enter_hold("reposition", _Goal(goal, min(speed, self._p("MPC_XY_VEL_MAX")),
                                             self._p("MPC_Z_VEL_MAX_UP"), yaw))
        return M.MAV_RESULT_ACCEPTED, None, []

    def _cmd_set_mode(self, p: list[float]) -> tuple[int, str | None, list[Any]]:
        if not all(math.isfinite(x) for x in p[:3]):
            return M.MAV_RESULT_DENIED, "Set mode: base/main/sub mode must be given", []
        base, main, sub = int(p[0]), int(p[1]), int(p[2])
        if not base & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return M.MAV_RESULT_DENIED, "Set mode: only PX4 custom modes are supported", []
        mode = (main, sub if main == Px4MainMode.AUTO else 0)
        if mode == self.mode:
            return M.MAV_RESULT_ACCEPTED, None, []
        if main in _RC_MODES:
            return M.MAV_RESULT_DENIED, f"Mode {px4_mode_name(main, sub)} denied: no RC", []
        if mode == _HOLD:
            self._enter_hold("set mode")
        elif mode == _OFFBOARD:
            if self._now - self._offboard.t > self._p("COM_OF_LOSS_T") or self._offboard.setpoint is None:
                return M.MAV_RESULT_TEMPORARILY_REJECTED, "Offboard denied: no setpoint stream", []
            self._set_mode(_OFFBOARD, "set mode")
        elif mode == _TAKEOFF:
            return self._cmd_takeoff([math.nan] * 7)
        elif mode == _LAND:
            self._enter_land("set mode")
        elif mode == _RTL:
            return self._cmd_rtl(p)
        else:
            return M.MAV_RESULT_DENIED, f"Mode {px4_mode_name(main, sub)} not available", []
        return M.MAV_RESULT_ACCEPTED, None, []

    def _stream_id(self, value: float) -> int | None:
        """A message id from a command parameter: an integer in 0..65535 (MESSAGE_INTERVAL), else None."""
        if not math.isfinite(value) or value != int(value) or not 0 <= value <= 0xFFFF:
            return None
        return int(value)

    def _cmd_request_message(self, p: list[float]) -> tuple[int, str | None, list[Any]]:
        mid = self._stream_id(p[0])
        if mid is None or (mid not in self._interval and mid not in _ON_REQUEST_ONLY):
            return M.MAV_RESULT_DENIED, f"Request message: id {p[0]} not supported", []
        return M.MAV_RESULT_ACCEPTED, None, [self._build(mid, self._now, None)]

    def _cmd_set_interval(self, p: list[float]) -> tuple[int, str | None, list[Any]]:
        mid = self._stream_id(p[0])
        if mid is None or mid not in self._interval:
            return M.MAV_RESULT_DENIED, f"Message interval: id {p[0]} is not a stream", []
        us = p[1]
        if not math.isfinite(us) or us < -1:
            return M.MAV_RESULT_DENIED, f"Message interval: {us} us invalid", []
        if us == -1:
            self._interval[mid] = math.inf
        elif us == 0:
            self._interval[mid] = 1.0 / STREAM_DEFAULT_HZ[mid]
        else:
            self._interval[mid] = us / 1e6
        # The vehicle's phase, but the first message within a second (a slow or stopped stream).
        self._due[mid] = self._now + self._phase * min(self._interval[mid], 1.0)
        return M.MAV_RESULT_ACCEPTED, None, []

    def _cmd_get_interval(self, p: list[float]) -> tuple[int, str | None, list[Any]]:
        mid = self._stream_id(p[0])
        if mid is None:
            return M.MAV_RESULT_DENIED, "Get message interval: id missing", []
        iv = self._interval.get(mid)
        us = 0 if iv is None else (-1 if not math.isfinite(iv) else round(iv * 1e6))
        return M.MAV_RESULT_ACCEPTED, None, [M.MAVLink_message_interval_message(mid, us)]

    def _cmd_home(self, p: list[float]) -> tuple[int, str | None, list[Any]]:
        return M.MAV_RESULT_ACCEPTED, None, [self._build(M.MAVLINK_MSG_ID_HOME_POSITION, self._now, None)]

    def _cmd_capabilities(self, p: list[float]) -> tuple[int, str | None, list[Any]]:
        if p[0] != 1.0:
            return M.MAV_RESULT_ACCEPTED, None, []
        return M.MAV_RESULT_ACCEPTED, None, [self._build(M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, self._now, None)]

    def _on_setpoint(self, msg: Any, now: float) -> list[Any]:
        self.counters.setpoints += 1
        try:
            sp = setpoint_from_msg(msg)
        except ValueError as exc:
            self.counters.setpoints_refused += 1
            self._notice("sp-frame", f"Setpoint refused: {exc}")
            return []
        if not sp.is_finite():
            self.counters.setpoints_refused += 1
            self._notice("sp-nonfinite", "Setpoint refused: non-finite value")
            return []
        if sp.pos_enu is None and sp.vel_enu is None and sp.acc_enu is None:
            self.counters.setpoints_refused += 1
            self._notice("sp-empty", "Setpoint refused: type_mask ignores position, velocity, acceleration")
            return []
        if sp.pos_enu is not None:
            p = np.array(sp.pos_enu)
            c = self._clamp_fence(p)
            cut = c != p
            if cut.any():
                # Feed-forward along a clamped axis would carry the vehicle past the clamp: drop it.
                self.counters.setpoints_clamped += 1
                self._notice("sp-fence", "Geofence: position setpoint clamped into the fence")
                vel = None if sp.vel_enu is None else _t3(np.where(cut, 0.0, sp.vel_enu))
                acc = None if sp.acc_enu is None else _t3(np.where(cut, 0.0, sp.acc_enu))
                sp = Setpoint(_t3(c), vel, acc, sp.yaw_enu, sp.yaw_rate_enu)
        if sp.acc_enu is not None and math.hypot(*sp.acc_enu) > _ACC_FF_MAX_M_S2:
            self.counters.setpoints_clamped += 1
            k = _ACC_FF_MAX_M_S2 / math.hypot(*sp.acc_enu)
            self._notice("sp-acc", f"Setpoint acceleration clamped to {_ACC_FF_MAX_M_S2:g} m/s^2")
            acc = _t3([c * k for c in sp.acc_enu])
            sp = Setpoint(sp.pos_enu, sp.vel_enu, acc, sp.yaw_enu, sp.yaw_rate_enu)
        if sp.yaw_rate_enu is not None and abs(sp.yaw_rate_enu) > _YAW_RATE_MAX_RAD_S:
            self.counters.setpoints_clamped += 1
            self._notice("sp-yawrate", "Setpoint yaw rate clamped to 200 deg/s")
            sp = Setpoint(sp.pos_enu, sp.vel_enu, sp.acc_enu, sp.yaw_enu,
                          math.copysign(_YAW_RATE_MAX_RAD_S, sp.yaw_rate_enu))
        if sp.yaw_enu is not None:
            sp = Setpoint(sp.pos_enu, sp.vel_enu, sp.acc_enu, float(wrap_pi(sp.yaw_enu)), sp.yaw_rate_enu)
        self._offboard = _Offboard(sp, now)
        return []

    def _param_value(self, name_or_index: str | int) -> Any:
        pid, value, ptype, count, index = self.params.wire(name_or_index)
        return M.MAVLink_param_value_message(pid.encode(), value, ptype, count, index)

    def _on_param_list(self, msg: Any, now: float) -> list[Any]:
        return [self._param_value(k) for k in range(len(self.params))]

    def _on_param_read(self, msg: Any, now: float) -> list[Any]:
        name = _param_name(msg.param_id)
        try:
            if msg.param_index >= 0:
                return [self._param_value(int(msg.param_index))]
            return [self._param_value(name)]
        except (KeyError, IndexError):
            self.counters.params_unknown += 1
            return []

    def _on_param_set(self, msg: Any, now: float) -> list[Any]:
        name = _param_name(msg.param_id)
        if name not in self.params:
            self.counters.params_unknown += 1
            self._notice("param-unknown", f"Param set refused: unknown parameter {name}")
            return []
        try:
            self.params.set_from_wire(name, float(msg.param_value), int(msg.param_type))
        except ParamSetError as exc:
            self.counters.params_refused += 1
            self._notice(f"param-refused:{self.params.index(name)}", f"Param set refused: {exc}")
        return [self._param_value(name)]


def _t3(a: Any) -> tuple[float, float, float]:
    return float(a[0]), float(a[1]), float(a[2])


def _param_name(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).rstrip("\0")


def _statustext(text: str, severity: int, chunk_id: int) -> list[Any]:
    """STATUSTEXT messages for ``text``; beyond 50 bytes it is chunked (MAVLink 2 ``id``/``chunk_seq``)."""
    data = text.encode("ascii", "replace")
    if len(data) <= _STATUSTEXT_CHUNK:
        return [M.MAVLink_statustext_message(severity, data, 0, 0)]
    cid = chunk_id
    chunks = [data[k:k + _STATUSTEXT_CHUNK] for k in range(0, len(data), _STATUSTEXT_CHUNK)]
    if len(chunks[-1]) == _STATUSTEXT_CHUNK:
        chunks.append(b"")
    return [M.MAVLink_statustext_message(severity, c, cid, k) for k, c in enumerate(chunks)]


_HANDLERS = {
    "COMMAND_LONG": Autopilot._on_command_long,
    "COMMAND_INT": Autopilot._on_command_int,
    "SET_POSITION_TARGET_LOCAL_NED": Autopilot._on_setpoint,
    "PARAM_REQUEST_LIST": Autopilot._on_param_list,
    "PARAM_REQUEST_READ": Autopilot._on_param_read,
    "PARAM_SET": Autopilot._on_param_set,
}

_COMMANDS = {
    M.MAV_CMD_COMPONENT_ARM_DISARM: Autopilot._cmd_arm,
    M.MAV_CMD_NAV_TAKEOFF: Autopilot._cmd_takeoff,
    M.MAV_CMD_NAV_LAND: Autopilot._cmd_land,
    M.MAV_CMD_NAV_RETURN_TO_LAUNCH: Autopilot._cmd_rtl,
    M.MAV_CMD_DO_REPOSITION: Autopilot._cmd_reposition,
    M.MAV_CMD_DO_SET_MODE: Autopilot._cmd_set_mode,
    M.MAV_CMD_REQUEST_MESSAGE: Autopilot._cmd_request_message,
    M.MAV_CMD_SET_MESSAGE_INTERVAL: Autopilot._cmd_set_interval,
    M.MAV_CMD_GET_MESSAGE_INTERVAL: Autopilot._cmd_get_interval,
    M.MAV_CMD_GET_HOME_POSITION: Autopilot._cmd_home,
    M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: Autopilot._cmd_capabilities,
}
