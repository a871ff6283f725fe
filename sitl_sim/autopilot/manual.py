"""Position and Altitude modes flown from MANUAL_CONTROL sticks, and the loss of those sticks.

``ManualFlight`` is mixed into ``sitl_sim.autopilot.Autopilot`` before the mode
machine, whose transitions, failsafe record and fence it uses. The stick shaping is
pure: ``stick_shape`` (PX4's deadzone and expo), ``stick_velocity_xy``,
``stick_climb_rate`` and ``stick_yaw_rate`` turn the sticks into what the pilot asks.

Notes
-----
MAVLink contract implemented here (PX4 v1.14, ``mavlink_receiver`` MANUAL_CONTROL, the
manual flight tasks and the RC-loss failsafe):

- MANUAL_CONTROL addressed to the vehicle (``target`` its sysid or 0) counts as stick
  input when ``COM_RC_IN_MODE`` accepts a MAVLink joystick (1, 2 or 3; the simulated
  vehicles have no RC receiver, so 0 and 4 mean no stick input). Axes as PX4 maps them:
  x pitch (forward +), y roll (right +), r yaw (clockwise +), each -1000..1000, and z
  throttle 0..1000 with 500 the centre (climb rate 0); INT16_MAX marks an axis unused
  (centred). A message with an axis outside its range is refused: it does not count as
  input and is reported once a second in STATUSTEXT.
- DO_SET_MODE to POSCTL or ALTCTL is accepted only while sticks arrive (the last at
  most ``COM_RC_LOSS_T`` s old); otherwise DENIED, "Mode POSCTL denied: no RC".
- Sticks are shaped by the deadzone ``MPC_HOLD_DZ`` and the expo ``MPC_XY_MAN_EXPO``,
  ``MPC_Z_MAN_EXPO``, ``MPC_YAW_EXPO``. Throttle asks for a climb rate up to
  ``MPC_Z_VEL_MAX_UP`` / ``MPC_Z_VEL_MAX_DN``, slowed near the ground as PX4's ground
  slowdown (``MPC_TKO_SPEED`` / ``MPC_LAND_SPEED`` below ``MPC_LAND_ALT2``, linear up to
  ``MPC_LAND_ALT1``), the yaw stick a yaw rate up to ``MPC_MAN_Y_MAX`` deg/s; centred,
  the altitude and heading are held.
- POSCTL: the pitch/roll sticks ask for a horizontal velocity up to ``MPC_VEL_MANUAL``
  in the vehicle's heading frame, reached at ``MPC_ACC_HOR``; centred, the vehicle
  brakes and holds its position. ALTCTL: the sticks tilt the vehicle (up to
  ``MPC_MAN_TILT_MAX``), an acceleration ``g tan(tilt)``; centred, the vehicle levels
  and keeps its velocity (no position hold). In both, the reference brakes before the
  geofence and never leaves it; on the ground the horizontal sticks do nothing.
- Sticks silent for ``COM_RC_LOSS_T`` s in POSCTL or ALTCTL: the manual-control-loss
  failsafe. The vehicle holds (Hold) and after ``COM_FAIL_ACT_T`` s runs ``NAV_RCL_ACT``
  (1 stay in Hold, 2 Return, 3 Land); sticks back before that return it to the mode it
  was in. ``NAV_RCL_ACT`` 0 disables the failsafe: the sticks count as centred.
- HEARTBEAT in these modes (and the orbit, main mode POSCTL) carries
  ``MAV_MODE_FLAG_MANUAL_INPUT_ENABLED``, and POSCTL ``GUIDED_ENABLED``, as PX4's.

Units SI (rad, rad/s inside; PX4's degrees in the parameters); ENU world, yaw from east
counter-clockwise (a clockwise stick is a negative rate). The contract in short:
docs/architecture.md, MAVLink contract (manual control).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from protocol.frames import wrap_pi
from protocol.mavlink import Px4MainMode, mavlink
from sitl_sim.autopilot.base import (
    AutopilotBase,
    AutopilotConfig,
    FloatArray,
    SimSetpoint,
    VehicleSnapshot,
    tuple3,
)
from sitl_sim.autopilot.modes import HOLD, Failsafe
from sitl_sim.params import PARAM_TYPE_INT32, PARAM_TYPE_REAL32, ParamSet, ParamSpec

__all__ = [
    "ALTCTL",
    "MANUAL_MODES",
    "MANUAL_PARAM_SPECS",
    "POSCTL",
    "ManualFlight",
    "Sticks",
    "stick_climb_rate",
    "stick_shape",
    "stick_velocity_xy",
    "stick_yaw_rate",
]

M = mavlink

POSCTL = (Px4MainMode.POSCTL, 0)
ALTCTL = (Px4MainMode.ALTCTL, 0)
MANUAL_MODES = (POSCTL, ALTCTL)
"""The modes flown from MANUAL_CONTROL sticks."""

_F, _I = PARAM_TYPE_REAL32, PARAM_TYPE_INT32
MANUAL_PARAM_SPECS = (
    ParamSpec("COM_RC_LOSS_T", _F, 0.5, 0.0, 35.0,
              "s of stick silence before the manual-control-loss failsafe"),
    ParamSpec("NAV_RCL_ACT", _I, 2, 0, 3, "manual-control-loss action: 0 none, 1 Hold, 2 Return, 3 Land"),
    ParamSpec("MPC_VEL_MANUAL", _F, 10.0, 0.5, 20.0, "m/s horizontal speed at full stick in POSCTL"),
    ParamSpec("MPC_MAN_Y_MAX", _F, 150.0, 0.0, 400.0, "deg/s yaw rate at full yaw stick"),
    ParamSpec("MPC_MAN_TILT_MAX", _F, 35.0, 0.0, 90.0, "deg tilt at full stick in ALTCTL"),
    ParamSpec("MPC_HOLD_DZ", _F, 0.1, 0.0, 1.0, "stick deadzone (share of full stick)"),
    ParamSpec("MPC_LAND_ALT1", _F, 10.0, 0.0, 122.0,
              "m above ground below which the stick climb and descent slow"),
    ParamSpec("MPC_LAND_ALT2", _F, 5.0, 0.0, 122.0,
              "m above ground below which they are MPC_TKO_SPEED and MPC_LAND_SPEED"),
    ParamSpec("MPC_XY_MAN_EXPO", _F, 0.6, 0.0, 1.0, "expo of the horizontal sticks (0 linear, 1 cubic)"),
    ParamSpec("MPC_Z_MAN_EXPO", _F, 0.6, 0.0, 1.0, "expo of the throttle stick"),
    ParamSpec("MPC_YAW_EXPO", _F, 0.6, 0.0, 1.0, "expo of the yaw stick"),
)
"""The parameters of stick input and its loss, PX4's names and defaults."""

_AXIS_UNUSED = 0x7FFF
_JOYSTICK_MODES = (1, 2, 3)
_GRAVITY_M_S2 = 9.81
_RC_LOST = "manual control lost"

_Result = tuple[int, str | None, list[Any]]


@dataclass(frozen=True)
class Sticks:
    """One MANUAL_CONTROL, normalised, and the vehicle time it arrived (s).

    Pitch, roll and yaw in -1..1 (forward, right, clockwise +), throttle in -1..1 (0 the centre).
    """

    pitch: float
    roll: float
    throttle: float
    yaw: float
    t: float


CENTRED = Sticks(0.0, 0.0, 0.0, 0.0, -math.inf)


def stick_shape(value: float, expo: float, deadzone: float) -> float:
    """PX4's ``expo_deadzone``: the deadzone cut out and rescaled, then ``(1-e) x + e x³``."""
    x = min(max(value, -1.0), 1.0)
    dz = min(max(deadzone, 0.0), 0.99)
    x = 0.0 if abs(x) <= dz else math.copysign((abs(x) - dz) / (1.0 - dz), x)
    e = min(max(expo, 0.0), 1.0)
    return (1.0 - e) * x + e * x * x * x


def stick_velocity_xy(pitch: float, roll: float, yaw_rad: float, speed_max_m_s: float,
                      expo: float, deadzone: float) -> FloatArray:
    """Horizontal velocity (2,) m/s ENU the pitch/roll sticks ask for at heading ``yaw_rad``.

    Forward along the heading, right 90° clockwise of it; the stick vector is shaped,
    limited to length 1 and scaled by ``speed_max_m_s``.
    """
    f, r = stick_shape(pitch, expo, deadzone), stick_shape(roll, expo, deadzone)
    n = math.hypot(f, r)
    if n > 1.0:
        f, r = f / n, r / n
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return speed_max_m_s * np.array([f * c + r * s, f * s - r * c])


def stick_climb_rate(throttle: float, up_max_m_s: float, down_max_m_s: float, expo: float,
                     deadzone: float) -> float:
    """Climb rate m/s (up +) of the throttle stick (-1..1, 0 centred)."""
    t = stick_shape(throttle, expo, deadzone)
    return t * (up_max_m_s if t > 0 else down_max_m_s)


def stick_yaw_rate(yaw_stick: float, max_deg_s: float, expo: float, deadzone: float) -> float:
    """Yaw rate rad/s, ENU (counter-clockwise +), of the yaw stick (clockwise +)."""
    return -math.radians(max_deg_s) * stick_shape(yaw_stick, expo, deadzone)


@dataclass
class ManualRef:
    """The reference the sticks fly: position, velocity (ENU m, m/s) and heading (rad)."""

    pos: FloatArray
    vel: FloatArray
    yaw: float


class ManualFlight(AutopilotBase):
    """MANUAL_CONTROL, POSCTL and ALTCTL, the manual-control-loss failsafe (module docstring).

    Uses the mode machine's attributes and transitions annotated here.
    """

    mode: tuple[int, int]
    armed: bool
    _on_ground: bool
    _failsafe: Failsafe | None
    _set_mode: Callable[[tuple[int, int], str], None]
    _enter_hold: Callable[..., None]
    _enter_rtl: Callable[[str], None]
    _enter_land: Callable[..., None]

    def __init__(self, config: AutopilotConfig, params: ParamSet | None = None) -> None:
        super().__init__(config, params)
        self._sticks = CENTRED
        self._man_ref: ManualRef | None = None
        self._man_lost_noted = False
        self._man_mode_before_loss: tuple[int, int] | None = None

    # ------------------------------------------------------------------ stick input

    def _on_manual_control(self, msg: Any, now: float) -> list[Any]:
        if msg.target not in (0, self.cfg.sysid):
            self.counters.foreign += 1
            return []
        if self.params.get_int("COM_RC_IN_MODE") not in _JOYSTICK_MODES:
            self.counters.ignored += 1
            return []
        axes = {"x": msg.x, "y": msg.y, "z": msg.z, "r": msg.r}
        for name, v in axes.items():
            if v != _AXIS_UNUSED and not -1000 <= v <= 1000:
                self._notice("manual-range", f"Manual control refused: {name} {v} outside -1000..1000")
                return []

        def axis(v: int, centre: float = 0.0) -> float:
            return centre if v == _AXIS_UNUSED else v / 1000.0

        # PX4 reads the throttle in 0..1000 (500 the centre) and clamps what lies below.
        throttle = max(-1.0, axis(msg.z, 0.5) * 2.0 - 1.0)
        self._sticks = Sticks(axis(msg.x), axis(msg.y), throttle, axis(msg.r), now)
        self._man_lost_noted = False
        return []

    def _sticks_fresh(self) -> bool:
        return (self.params.get_int("COM_RC_IN_MODE") in _JOYSTICK_MODES
                and self._now - self._sticks.t <= self._p("COM_RC_LOSS_T"))

    def _stick_yaw_rate(self) -> float:
        """The yaw rate the yaw stick asks for, rad/s ENU (0 without fresh sticks)."""
        if not self._sticks_fresh():
            return 0.0
        return stick_yaw_rate(self._sticks.yaw, self._p("MPC_MAN_Y_MAX"), self._p("MPC_YAW_EXPO"),
                              self._p("MPC_HOLD_DZ"))

    def _enter_manual(self, mode: tuple[int, int]) -> _Result:
        """DO_SET_MODE to POSCTL or ALTCTL: only while sticks arrive."""
        if not self._sticks_fresh():
            name = "POSCTL" if mode == POSCTL else "ALTCTL"
            return M.MAV_RESULT_DENIED, f"Mode {name} denied: no RC", []
        self._start_manual(mode, "set mode")
        return M.MAV_RESULT_ACCEPTED, None, []

    def _start_manual(self, mode: tuple[int, int], reason: str) -> None:
        self._set_mode(mode, reason)
        s = self._state
        vel = np.zeros(3) if s is None else np.array(s.vel_enu, dtype=float)
        self._man_ref = ManualRef(self._pos_now(), vel, self._yaw_now())

    # ------------------------------------------------------------------ the loss of the sticks

    def _check_failsafe(self, now: float, s: VehicleSnapshot) -> None:
        fs = self._failsafe
        if fs is not None and fs.reason == _RC_LOST and self.mode == HOLD:
            back = self._man_mode_before_loss
            if self._sticks_fresh() and back is not None:
                self._failsafe = None
                self._start_manual(back, "manual control regained")
                self.notify(f"Manual control regained at t={now:.3f} s", M.MAV_SEVERITY_INFO)
            elif now >= fs.t_action:
                self._failsafe = None
                self._rc_loss_action(now)
        elif self.mode in MANUAL_MODES and self.armed and not self._sticks_fresh():
            self._rc_lost(now)
        super()._check_failsafe(now, s)  # type: ignore[misc]

    def _rc_lost(self, now: float) -> None:
        action = self.params.get_int("NAV_RCL_ACT")
        limit = self._p("COM_RC_LOSS_T")
        if action == 0:
            if not self._man_lost_noted:
                self._man_lost_noted = True
                self.notify(f"Manual control lost at t={now:.3f} s (NAV_RCL_ACT disabled): sticks centred",
                            M.MAV_SEVERITY_WARNING)
            return
        self.counters.failsafes += 1
        self._man_mode_before_loss = self.mode
        self._failsafe = Failsafe(_RC_LOST, now, now + self._p("COM_FAIL_ACT_T"))
        self._enter_hold("failsafe")
        self.notify(f"Failsafe: manual control lost, Hold at t={now:.3f} s, last input "
                    f"t={self._sticks.t:.3f} s (COM_RC_LOSS_T {limit:g} s)", M.MAV_SEVERITY_CRITICAL)

    def _rc_loss_action(self, now: float) -> None:
        action = self.params.get_int("NAV_RCL_ACT")
        if not self.armed or self._on_ground or action == 1:
            return
        if action == 2:
            self._enter_rtl("failsafe action")
            self.notify(f"Failsafe: returning at t={now:.3f} s (NAV_RCL_ACT Return)", M.MAV_SEVERITY_CRITICAL)
        else:
            self._enter_land("failsafe action")
            self.notify(f"Failsafe: landing at t={now:.3f} s (NAV_RCL_ACT Land)", M.MAV_SEVERITY_CRITICAL)

    # ------------------------------------------------------------------ flying the sticks

    def _guidance(self, s: VehicleSnapshot, dt: float) -> SimSetpoint:
        if self.armed and self.mode in MANUAL_MODES and self._man_ref is not None:
            return self._manual_guidance(self._man_ref, s, dt)
        return super()._guidance(s, dt)  # type: ignore[misc]

    def _manual_guidance(self, ref: ManualRef, s: VehicleSnapshot, dt: float) -> SimSetpoint:
        st = self._sticks if self._sticks_fresh() else CENTRED
        dz = self._p("MPC_HOLD_DZ")
        rate = stick_yaw_rate(st.yaw, self._p("MPC_MAN_Y_MAX"), self._p("MPC_YAW_EXPO"), dz)
        ref.yaw = float(wrap_pi(ref.yaw + rate * dt))
        a_up, a_dn = self._p("MPC_ACC_UP_MAX"), self._p("MPC_ACC_DOWN_MAX")
        up, down = self._near_ground_limits(float(s.pos_enu[2]))
        vz = stick_climb_rate(st.throttle, up, down, self._p("MPC_Z_MAN_EXPO"), dz)
        az = float(np.clip(vz - ref.vel[2], -a_dn * dt, a_up * dt))
        grounded = self._on_ground and vz <= 0.0
        v_before = ref.vel.copy()
        a_xy = self._p("MPC_ACC_HOR")
        v_max = self._p("MPC_VEL_MANUAL")
        expo = self._p("MPC_XY_MAN_EXPO")
        if grounded:
            ref.pos[:2] = s.pos_enu[:2]
            ref.vel[:2] = 0.0
        elif self.mode == POSCTL:
            want = stick_velocity_xy(st.pitch, st.roll, ref.yaw, v_max, expo, dz)
            dv = want - ref.vel[:2]
            n = float(np.hypot(dv[0], dv[1]))
            if n > a_xy * dt:
                dv *= a_xy * dt / n
            ref.vel[:2] += dv
        else:
            ref.pos[:2] = s.pos_enu[:2]
            tilt = math.radians(self._p("MPC_MAN_TILT_MAX"))
            f = stick_shape(st.pitch, expo, dz)
            r = stick_shape(st.roll, expo, dz)
            c, sn = math.cos(ref.yaw), math.sin(ref.yaw)
            tilt_acc = _GRAVITY_M_S2 * np.array([math.tan(tilt * f), math.tan(tilt * r)]) @ np.array(
                [[c, sn], [sn, -c]])
            # No velocity held: the reference starts from the vehicle's own velocity each tick.
            v_before[:2] = s.vel_enu[:2]
            ref.vel[:2] = v_before[:2] + tilt_acc * dt
            sp = float(np.hypot(*ref.vel[:2]))
            if sp > v_max:
                ref.vel[:2] *= v_max / sp
        ref.vel[2] += az
        self._brake_at_fence(ref, a_xy, a_dn)
        acc = (ref.vel - v_before) / dt if dt > 0 else np.zeros(3)
        ref.pos += ref.vel * dt
        clamped = self._clamp_fence(ref.pos)
        hit = clamped != ref.pos
        ref.pos = clamped
        ref.vel[hit] = 0.0
        acc[hit] = 0.0
        pos = ref.pos.copy()
        if self.mode == ALTCTL:
            pos[:2] = math.nan
        return SimSetpoint(tuple3(pos), tuple3(ref.vel), tuple3(acc), ref.yaw, rate)

    def _near_ground_limits(self, height_m: float) -> tuple[float, float]:
        """Climb and descent speed limits (m/s) at ``height_m`` above the (flat) ground.

        PX4's ground slowdown: ``MPC_TKO_SPEED`` / ``MPC_LAND_SPEED`` below ``MPC_LAND_ALT2``,
        the full ``MPC_Z_VEL_MAX_UP`` / ``_DN`` above ``MPC_LAND_ALT1``, linear between.
        """
        lo, hi = self._p("MPC_LAND_ALT2"), self._p("MPC_LAND_ALT1")
        k = 1.0 if hi <= lo else min(max((height_m - lo) / (hi - lo), 0.0), 1.0)
        up_max, dn_max = self._p("MPC_Z_VEL_MAX_UP"), self._p("MPC_Z_VEL_MAX_DN")
        up = min(self._p("MPC_TKO_SPEED"), up_max) + k * (up_max - min(self._p("MPC_TKO_SPEED"), up_max))
        down = min(self._p("MPC_LAND_SPEED"), dn_max) + k * (dn_max - min(self._p("MPC_LAND_SPEED"), dn_max))
        return up, down

    def _brake_at_fence(self, ref: ManualRef, a_xy: float, a_z: float) -> None:
        """Cap the reference's speed toward the fence (a margin inside) to what can stop before it."""
        a = (a_xy, a_xy, a_z)
        lo, hi = self._fence_lo, self._fence_hi
        for ax in range(3):
            v = float(ref.vel[ax])
            if v > 0:
                ref.vel[ax] = min(v, math.sqrt(2.0 * a[ax] * max(float(hi[ax] - ref.pos[ax]), 0.0)))
            elif v < 0 and ax != 2:
                ref.vel[ax] = max(v, -math.sqrt(2.0 * a[ax] * max(float(ref.pos[ax] - lo[ax]), 0.0)))

    def _heartbeat(self) -> Any:
        hb = super()._heartbeat()  # type: ignore[misc]
        if self.mode[0] in (Px4MainMode.POSCTL, Px4MainMode.ALTCTL):
            hb.base_mode |= M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
            if self.mode[0] == Px4MainMode.POSCTL:
                hb.base_mode |= M.MAV_MODE_FLAG_GUIDED_ENABLED
        return hb
