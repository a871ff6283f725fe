"""The SITL autopilot's offboard control: every setpoint form PX4 flies, checked, kept and flown.

``OffboardControl`` takes SET_POSITION_TARGET_LOCAL_NED, SET_POSITION_TARGET_GLOBAL_INT
and SET_ATTITUDE_TARGET (its handlers sit in the message table of
``sitl_sim.autopilot.commands``), keeps the latest valid setpoint of any kind with its
arrival time (``_offboard``: what the mode machine's OFFBOARD entry and offboard-loss
failsafe read) and, in OFFBOARD, turns it into the tick's ``SimSetpoint`` (``_guidance``,
ahead of the mode machine's in ``sitl_sim.autopilot.Autopilot``).

Notes
-----
MAVLink contract implemented here (PX4 v1.14/v1.15). The messages are decoded, and
refused, as PX4's receiver does (``protocol.mavlink.offboard``: LOCAL_NED with each
component on its own, BODY_NED, GLOBAL_INT and GLOBAL_RELATIVE_ALT_INT, attitude or body
rates with a thrust; the offset frames refused, as PX4 refuses them). Then:

- A refused setpoint gets a STATUSTEXT (rate-limited per cause), is counted in
  ``counters.setpoints_refused``, is not flown and does not keep the stream alive.
- Every kind is a setpoint stream: OFFBOARD is entered only while one streams (the
  last valid setpoint at most ``COM_OF_LOSS_T`` old, ``sitl_sim.autopilot.commands``),
  and the silence of any kind is the offboard-loss failsafe (``sitl_sim.autopilot.modes``).
- Position forms (ENU, m, m/s, m/s²): a position outside the geofence is clamped
  0.3 m inside it and the feed-forward along a clamped axis dropped; acceleration
  feed-forward is clamped to 2 g, the yaw rate to 200 deg/s (``MC_YAWRATE_MAX``), the
  speeds to ``MPC_XY_VEL_MAX``, ``MPC_Z_VEL_MAX_UP`` and ``MPC_Z_VEL_MAX_DN``. An axis
  driven by velocity or acceleration that would cross the fence within 0.5 s is held at
  the fence instead. A bare position step (all three components, no velocity or
  acceleration) is flown as a speed- and acceleration-limited trajectory (the mode
  machine's ``_follow``); everything else passes through. A yaw rate without a yaw
  turns the heading at that rate, as on PX4: the yaw reference integrates it from the
  heading the turn began at, and the rate is fed forward. An axis with nothing to fly
  holds zero velocity.
- Attitude forms: flown by the onboard controller's attitude loop alone, the position
  loop skipped (``LockstepSim.set_attitude_setpoints``). The thrust, clamped to 0..1,
  is flown as ``thrust / MPC_THR_HOVER`` weights of the vehicle along its body z:
  linear, ``MPC_THR_HOVER`` (0.5, PX4's default) is the weight, 1 is twice it at the
  default (the rotors' limit still applies). An attitude's yaw-rate feed-forward is
  turned into the desired body frame. Attitude setpoints are not checked against the
  geofence, as PX4 does not check them; the uploaded fence's breach failsafe
  (``GF_ACTION``, ``sitl_sim.autopilot.auto_mission``) acts on them as on any flight,
  and the Hold, Return or Land it enters flies the position path again.

Frames: ENU world, FLU body, SI inside; the wire's frames are converted in
``protocol.mavlink.offboard``.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np

from protocol.frames import quat_to_rotmat, wrap_pi
from protocol.mavlink import (
    AttitudeTarget,
    PositionTarget,
    SetpointError,
    attitude_target_from_msg,
    position_target_from_global_int,
    position_target_from_local_ned,
)
from sitl_sim.autopilot.base import (
    AutopilotBase,
    AutopilotConfig,
    FloatArray,
    SimAttitude,
    SimSetpoint,
    VehicleSnapshot,
    tuple3,
)
from sitl_sim.autopilot.modes import OFFBOARD, Goal, Offboard
from sitl_sim.params import ParamSet

__all__ = ["ACC_FF_MAX_M_S2", "YAW_RATE_MAX_RAD_S", "OffboardControl"]

ACC_FF_MAX_M_S2 = 2.0 * 9.81
"""Largest acceleration feed-forward flown (m/s²); larger ones are scaled down to it."""
YAW_RATE_MAX_RAD_S = math.radians(200.0)
"""Largest yaw rate flown (rad/s), PX4's ``MC_YAWRATE_MAX`` default."""

_FENCE_LOOKAHEAD_S = 0.5
_NAN3 = (math.nan, math.nan, math.nan)


class OffboardControl(AutopilotBase):
    """Offboard setpoints of every kind, checked, kept and flown (see the module docstring).

    Mixed in before the mode machine, whose state annotated here it reads and whose
    trajectory (``_follow``) it uses for position steps.
    """

    mode: tuple[int, int]
    armed: bool
    _offboard: Offboard
    _hold_yaw: float
    _ref: FloatArray | None
    _ref_vel: FloatArray | None

    def __init__(self, config: AutopilotConfig, params: ParamSet | None = None) -> None:
        super().__init__(config, params)
        self._sp_cache: tuple[PositionTarget, float, SimSetpoint] | None = None
        self._yaw_ref: float | None = None
        o = config.origin
        self._origin_lla = (o.lat_deg, o.lon_deg, o.alt_m)
        self._box_lo = tuple(float(c) for c in self._fence_lo)
        self._box_hi = tuple(float(c) for c in self._fence_hi)

    # ------------------------------------------------------------------ the messages

    def _on_position_target_local_ned(self, msg: Any, now: float) -> list[Any]:
        self.counters.setpoints += 1
        R = np.eye(3) if self._state is None else self._state.R_enu_flu
        try:
            target = position_target_from_local_ned(msg, R)
        except SetpointError as exc:
            return self._refuse(exc)
        self._take_position(target, now)
        return []

    def _on_position_target_global_int(self, msg: Any, now: float) -> list[Any]:
        self.counters.setpoints += 1
        try:
            target = position_target_from_global_int(msg, self._origin_lla, self._home_lla[2])
        except SetpointError as exc:
            return self._refuse(exc)
        self._take_position(target, now)
        return []

    def _on_attitude_target(self, msg: Any, now: float) -> list[Any]:
        self.counters.setpoints += 1
        try:
            target = attitude_target_from_msg(msg)
        except SetpointError as exc:
            return self._refuse(exc)
        if not 0.0 <= target.thrust <= 1.0:
            self.counters.setpoints_clamped += 1
            self._notice("att-thrust", f"SET_ATTITUDE_TARGET thrust {target.thrust:g} clamped to 0..1")
            target = replace(target, thrust=min(max(target.thrust, 0.0), 1.0))
        if abs(target.yaw_rate_enu) > YAW_RATE_MAX_RAD_S:
            self.counters.setpoints_clamped += 1
            self._notice("sp-yawrate", "Setpoint yaw rate clamped to 200 deg/s")
            target = replace(target, yaw_rate_enu=math.copysign(YAW_RATE_MAX_RAD_S, target.yaw_rate_enu))
        self._offboard = Offboard(target, now)
        return []

    def _refuse(self, exc: SetpointError) -> list[Any]:
        self.counters.setpoints_refused += 1
        self._notice(exc.key, str(exc))
        return []

    def _take_position(self, t: PositionTarget, now: float) -> None:
        """Clamp ``t`` to the geofence and the limits, and keep it as the offboard setpoint."""
        # Component by component, without arrays: a vehicle takes these at 100 Hz from each stream.
        pos, vel, acc = list(t.pos_enu), list(t.vel_enu), list(t.acc_enu)
        cut = False
        for ax in range(3):
            p = pos[ax]
            c = min(max(p, self._box_lo[ax]), self._box_hi[ax])   # NaN stays NaN: not used
            if c != p and not math.isnan(p):
                # Feed-forward along a clamped axis would carry the vehicle past the clamp: drop it.
                pos[ax] = c
                vel[ax] = vel[ax] if math.isnan(vel[ax]) else 0.0
                acc[ax] = acc[ax] if math.isnan(acc[ax]) else 0.0
                cut = True
        if cut:
            self.counters.setpoints_clamped += 1
            self._notice("sp-fence", "Geofence: position setpoint clamped into the fence")
        a = math.hypot(*(0.0 if math.isnan(c) else c for c in acc))
        if a > ACC_FF_MAX_M_S2:
            self.counters.setpoints_clamped += 1
            self._notice("sp-acc", f"Setpoint acceleration clamped to {ACC_FF_MAX_M_S2:g} m/s^2")
            acc = [c * (ACC_FF_MAX_M_S2 / a) for c in acc]
        rate = t.yaw_rate_enu
        if abs(rate) > YAW_RATE_MAX_RAD_S:
            self.counters.setpoints_clamped += 1
            self._notice("sp-yawrate", "Setpoint yaw rate clamped to 200 deg/s")
            rate = math.copysign(YAW_RATE_MAX_RAD_S, rate)
        yaw = t.yaw_enu if math.isnan(t.yaw_enu) else float(wrap_pi(t.yaw_enu))
        self._offboard = Offboard(PositionTarget(tuple3(pos), tuple3(vel), tuple3(acc), yaw, rate), now)

    # ------------------------------------------------------------------ guidance

    def _guidance(self, s: VehicleSnapshot, dt: float) -> SimSetpoint:
        sp = self._offboard.setpoint
        if self.armed and self.mode == OFFBOARD and sp is not None:
            if isinstance(sp, AttitudeTarget):
                self._ref = self._ref_vel = None
                self._yaw_ref = None
                return self._attitude_setpoint(sp)
            return self._position_setpoint(sp, s, dt)
        self._yaw_ref = None
        return super()._guidance(s, dt)  # type: ignore[misc]

    def _attitude_setpoint(self, sp: AttitudeTarget) -> SimSetpoint:
        weights = sp.thrust / self._p("MPC_THR_HOVER")
        if sp.q_enu_flu is None:
            att = SimAttitude(None, sp.rates_flu, weights)
        else:
            rates = (0.0, 0.0, 0.0)
            if not math.isnan(sp.yaw_rate_enu):
                # A yaw rate about the world's up axis, as the body rates of the desired attitude.
                rates = tuple3(quat_to_rotmat(sp.q_enu_flu)[2] * sp.yaw_rate_enu)
            att = SimAttitude(sp.q_enu_flu, rates, weights)
        return SimSetpoint(_NAN3, _NAN3, _NAN3, math.nan, 0.0, attitude=att)

    def _position_setpoint(self, sp: PositionTarget, s: VehicleSnapshot, dt: float) -> SimSetpoint:
        turning = math.isnan(sp.yaw_enu) and not math.isnan(sp.yaw_rate_enu)
        full_pos = not any(map(math.isnan, sp.pos_enu))
        if not (full_pos and (sp.uses_velocity or sp.uses_acceleration)) or turning:
            self._sp_cache = None
            return self._position_setpoint_now(sp, s, dt)
        # A position with feed-forward (what the GCS streams) does not depend on the vehicle's
        # state: worked out once per setpoint, not once per tick.
        self._ref = self._ref_vel = None
        self._yaw_ref = None
        cache = self._sp_cache
        if cache is None or cache[0] is not sp or cache[1] != self._hold_yaw:
            cache = self._sp_cache = (sp, self._hold_yaw, self._position_setpoint_now(sp, s, dt))
        return cache[2]

    def _position_setpoint_now(self, sp: PositionTarget, s: VehicleSnapshot, dt: float) -> SimSetpoint:
        nan = math.nan
        pos, vel, acc = np.array(sp.pos_enu), np.array(sp.vel_enu), np.array(sp.acc_enu)
        if sp.uses_velocity:
            vxy_max = self._p("MPC_XY_VEL_MAX")
            nxy = math.hypot(*(0.0 if math.isnan(c) else float(c) for c in vel[:2]))
            if nxy > vxy_max:
                vel[:2] *= vxy_max / nxy
            vel[2] = min(max(vel[2], -self._p("MPC_Z_VEL_MAX_DN")), self._p("MPC_Z_VEL_MAX_UP"))
        if not np.isnan(pos).any() and not sp.uses_velocity and not sp.uses_acceleration:
            # A bare position is a step: fly it as a trajectory. Setpoints with feed-forward
            # already are one (the GCS streams them) and pass through untouched.
            goal = Goal(pos, self._p("MPC_XY_CRUISE"), self._p("MPC_Z_VEL_MAX_UP"), nan)
            pos, vel, acc = self._follow(goal, s, dt)  # type: ignore[attr-defined]
        else:
            self._ref = self._ref_vel = None
        # Keep velocity- and acceleration-driven axes from carrying the vehicle through the fence.
        p_now = np.asarray(s.pos_enu, dtype=float)
        for ax in range(3):
            if not math.isnan(pos[ax]):
                continue
            if not math.isnan(vel[ax]):
                v = float(vel[ax])
            elif not math.isnan(acc[ax]):
                v = float(s.vel_enu[ax])
            else:
                continue
            ahead = p_now[ax] + v * _FENCE_LOOKAHEAD_S
            if (ahead > self._fence_max[ax] and v > 0) or (ahead < self._fence_min[ax] and v < 0 and ax != 2):
                pos[ax] = self._clamp_fence(self._fence_max if v > 0 else self._fence_min)[ax]
                vel[ax] = 0.0
                acc[ax] = nan
                self.counters.setpoints_clamped += 1
                self._notice("fence-vel", f"Geofence: velocity setpoint stopped at the {'xyz'[ax]} fence")
        rate = 0.0 if math.isnan(sp.yaw_rate_enu) else sp.yaw_rate_enu
        if not math.isnan(sp.yaw_enu):
            yaw = sp.yaw_enu
            self._yaw_ref = None
        elif not math.isnan(sp.yaw_rate_enu):
            if self._yaw_ref is None:
                R = s.R_enu_flu
                self._yaw_ref = math.atan2(float(R[1, 0]), float(R[0, 0]))
            else:
                self._yaw_ref = float(wrap_pi(self._yaw_ref + rate * dt))
            yaw = self._yaw_ref
        else:
            yaw = self._hold_yaw
            self._yaw_ref = None
        return SimSetpoint(tuple3(pos), tuple3(vel), tuple3(acc), float(yaw), float(rate))
