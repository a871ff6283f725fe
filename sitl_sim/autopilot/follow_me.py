"""Follow-Me: FOLLOW_TARGET in, AUTO.FOLLOW_TARGET flown, as PX4's multicopter follow-target flies it.

``FollowTargetFlight`` is mixed into ``sitl_sim.autopilot.Autopilot`` before the mode
machine, whose transitions and fence it uses. The parts are pure functions:
``TargetEstimate`` with ``estimate_step`` and ``predict`` (the smoothed target),
``follow_direction`` and ``step_angle`` (where around the target to be, and how fast
to get there), ``follow_goal`` (the point to fly to) and ``track_step`` (the smooth
reference that chases it).

Notes
-----
MAVLink contract implemented here (PX4 v1.14, ``FlightTaskAutoFollowTarget``, its
``TargetEstimator`` and ``mavlink_receiver`` FOLLOW_TARGET):

- FOLLOW_TARGET (lat/lon degE7, alt m AMSL, vel NED m/s; any sender, as PX4) updates the
  target estimate whatever the mode; the time of arrival is the sample's time (MAVSDK
  sends ``timestamp`` 0). A latitude or longitude off the globe, or a non-finite
  altitude, is refused (a STATUSTEXT once a second); a non-finite velocity counts as
  unknown. The estimate is an alpha-beta filter whose gain is ``1 - FLW_TGT_RS``
  (PX4's responsiveness: lower is more responsive), carried forward at its velocity.
- AUTO.FOLLOW_TARGET is entered by DO_SET_MODE (MAVSDK's ``follow_me.start()``; the
  HEARTBEAT says AUTO sub mode 8, MAVSDK's FOLLOW_ME) while flying, else
  TEMPORARILY_REJECTED. Without a target, or with one silent for 2.5 s, the vehicle
  brakes and holds, as in Hold, and says "Follow target: no target, holding".
- The vehicle keeps ``FLW_TGT_DST`` m horizontally from the target at ``FLW_TGT_FA``
  degrees from the target's course (0 in front, clockwise positive, 180 behind; the
  course is the estimate's velocity, kept while the target is slower than 0.3 m/s),
  moving around the target at most at ``FLW_TGT_MAX_VEL`` m/s when that angle changes.
  Altitude by ``FLW_TGT_ALT_M``: 0 ``FLW_TGT_HT`` above home, 1 above the ground (flat
  here), 2 above the target. More than 3 m off that altitude it first climbs or
  descends there, as PX4. The goal is clamped into the geofence; the reference chases
  it with the target's velocity as feed-forward, limited by ``MPC_ACC_HOR``,
  ``MPC_XY_VEL_MAX`` and the vertical limits. The vehicle faces the target, its yaw
  slewed at ``MPC_YAWRAUTO_MAX``.
- MAVSDK's follow_me plugin reads and writes ``FLW_TGT_HT``, ``FLW_TGT_DST``,
  ``FLW_TGT_FA``, ``FLW_TGT_RS``, ``FLW_TGT_ALT_M`` and ``FLW_TGT_MAX_VEL``: all here
  with PX4's defaults and ranges.

Units SI; geodetic on the wire, ENU world inside (through ``protocol.frames``). The
contract in short: docs/architecture.md, MAVLink contract (Follow-Me).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from protocol.frames import geodetic_to_ned, ned_to_enu, wrap_pi
from protocol.mavlink import Px4AutoSubMode, Px4MainMode, mavlink
from sitl_sim.autopilot.base import (
    AutopilotBase,
    AutopilotConfig,
    FloatArray,
    SimSetpoint,
    VehicleSnapshot,
    tuple3,
)
from sitl_sim.autopilot.modes import Goal
from sitl_sim.autopilot.orbit import slew_yaw
from sitl_sim.params import PARAM_TYPE_INT32, PARAM_TYPE_REAL32, ParamSet, ParamSpec

__all__ = [
    "FOLLOW_PARAM_SPECS",
    "FOLLOW_TARGET",
    "FollowTargetFlight",
    "TargetEstimate",
    "estimate_step",
    "follow_direction",
    "follow_goal",
    "predict",
    "step_angle",
    "track_step",
]

M = mavlink

FOLLOW_TARGET = (Px4MainMode.AUTO, Px4AutoSubMode.FOLLOW_TARGET)

_F, _I = PARAM_TYPE_REAL32, PARAM_TYPE_INT32
FOLLOW_PARAM_SPECS = (
    ParamSpec("FLW_TGT_ALT_M", _I, 0, 0, 2,
              "follow altitude: 0 above home, 1 above the ground, 2 above the target"),
    ParamSpec("FLW_TGT_DST", _F, 8.0, 1.0, 100.0, "m: horizontal distance kept from the target"),
    ParamSpec("FLW_TGT_FA", _F, 180.0, -180.0, 180.0,
              "deg from the target's course, clockwise (0 in front, 90 right, 180 behind)"),
    ParamSpec("FLW_TGT_HT", _F, 8.0, 8.0, 100.0, "m: follow height (above home, ground or target)"),
    ParamSpec("FLW_TGT_MAX_VEL", _F, 5.0, 0.0, 20.0, "m/s: fastest move around the target to a new angle"),
    ParamSpec("FLW_TGT_RS", _F, 0.1, 0.0, 1.0, "target filter: 0 follows every sample, 1 the most smoothing"),
)
"""The parameters of Follow-Me, PX4's names, defaults and ranges."""

TARGET_TIMEOUT_S = 2.5
"""A target silent this long is lost (MAVSDK repeats the last location every second)."""

_COURSE_MIN_SPEED_M_S = 0.3
_ALT_ACCEPT_M = 3.0
_GAIN_MIN = 0.05
_TRACK_OMEGA_RAD_S = 2.0
_ANGLE_TAU_S = 0.3
_YAW_MIN_DISTANCE_M = 1.0
_YAW_RATE_FF_MAX = math.radians(90.0)

_Result = tuple[int, str | None, list[Any]]


@dataclass(frozen=True)
class TargetEstimate:
    """The smoothed target: position (3,) m and velocity (3,) m/s ENU at vehicle time ``t`` s."""

    pos: FloatArray
    vel: FloatArray
    t: float


def predict(est: TargetEstimate, t: float) -> FloatArray:
    """The estimate's position carried forward to ``t`` at its velocity (never backwards)."""
    return est.pos + est.vel * max(t - est.t, 0.0)


def estimate_step(est: TargetEstimate | None, pos: ArrayLike, vel: ArrayLike | None, t: float,
                  responsiveness: float) -> TargetEstimate:
    """Fold one target sample (position, velocity or None, at ``t``) into the estimate.

    Alpha-beta filter: gain ``alpha = 1 - responsiveness`` (at least 0.05) on the
    position innovation, ``beta = alpha² / (2 - alpha)`` on the velocity; a measured
    velocity is blended in with ``alpha``. The first sample starts the estimate.
    """
    z = np.asarray(pos, dtype=float)
    zv = None if vel is None else np.asarray(vel, dtype=float)
    if est is None:
        return TargetEstimate(z.copy(), np.zeros(3) if zv is None else zv.copy(), t)
    alpha = min(max(1.0 - responsiveness, _GAIN_MIN), 1.0)
    beta = alpha * alpha / (2.0 - alpha)
    dt = t - est.t
    if dt < 0:
        return est
    pred = est.pos + est.vel * dt
    innov = z - pred
    p = pred + alpha * innov
    v = est.vel + (beta / dt) * innov if dt > 1e-3 else est.vel.copy()
    if zv is not None:
        v = (1.0 - alpha) * v + alpha * zv
    return TargetEstimate(p, v, t)


def follow_direction(course_rad: float, follow_angle_deg: float) -> float:
    """World angle (rad, ENU) from the target to where the vehicle should be.

    ``follow_angle_deg`` is PX4's FLW_TGT_FA: from the course, clockwise seen from above.
    """
    return float(wrap_pi(course_rad - math.radians(follow_angle_deg)))


def step_angle(angle_rad: float, target_rad: float, max_rate_rad_s: float, dt: float,
               tau_s: float = 0.0) -> tuple[float, float]:
    """``angle_rad`` turned the short way toward ``target_rad``: (angle, rate rad/s).

    A first-order lag of time constant ``tau_s`` (0: none), its rate at most
    ``max_rate_rad_s``. The lag spreads the steps of a target heard at a few hertz
    over several ticks, so the rate fed forward has no spikes.
    """
    d = float(wrap_pi(target_rad - angle_rad))
    if tau_s > 0:
        d *= min(dt / tau_s, 1.0)
    step = min(max(d, -max_rate_rad_s * dt), max_rate_rad_s * dt)
    return float(wrap_pi(angle_rad + step)), (step / dt if dt > 0 else 0.0)


def follow_goal(target_pos: ArrayLike, target_vel: ArrayLike, angle_rad: float, angle_rate_rad_s: float,
                distance_m: float, z_m: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Goal position, velocity and acceleration (each (3,), ENU) ``distance_m`` from the target.

    The goal lies along ``angle_rad`` from the target and turns about it at
    ``angle_rate_rad_s``. Its velocity is the target's plus that turn; its acceleration
    that of a target turning at the same rate (its course turns the follow direction)
    plus the turn's centripetal part.
    """
    tp, tv = np.asarray(target_pos, dtype=float), np.asarray(target_vel, dtype=float)
    u = np.array([math.cos(angle_rad), math.sin(angle_rad)])
    t = np.array([-u[1], u[0]])
    w = angle_rate_rad_s
    p = np.array([tp[0] + distance_m * u[0], tp[1] + distance_m * u[1], z_m])
    v = np.array([tv[0] + distance_m * w * t[0], tv[1] + distance_m * w * t[1], 0.0])
    a = np.array([-w * tv[1] - distance_m * w * w * u[0], w * tv[0] - distance_m * w * w * u[1], 0.0])
    return p, v, a


def track_step(pos: ArrayLike, vel: ArrayLike, goal_pos: ArrayLike, goal_vel: ArrayLike, goal_acc: ArrayLike,
               dt: float, acc_max: ArrayLike, vel_max: ArrayLike, omega_rad_s: float = _TRACK_OMEGA_RAD_S
               ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """One step of a reference chasing a moving goal: (position, velocity, acceleration), each (3,).

    The goal's acceleration plus a critically damped second-order pull (natural frequency
    ``omega_rad_s``) on the position and velocity errors. ``acc_max`` and ``vel_max`` are
    (horizontal, up, down) limits: the horizontal ones on the length of the horizontal vector.
    """
    p, v = np.asarray(pos, dtype=float), np.asarray(vel, dtype=float)
    am, vm = np.asarray(acc_max, dtype=float), np.asarray(vel_max, dtype=float)
    w = omega_rad_s
    a = (np.asarray(goal_acc, dtype=float) + w * w * (np.asarray(goal_pos, dtype=float) - p)
         + 2.0 * w * (np.asarray(goal_vel, dtype=float) - v))
    n = float(np.hypot(a[0], a[1]))
    if n > am[0]:
        a[:2] *= am[0] / n
    a[2] = float(np.clip(a[2], -am[2], am[1]))
    v_new = v + a * dt
    n = float(np.hypot(v_new[0], v_new[1]))
    if n > vm[0]:
        v_new[:2] *= vm[0] / n
    v_new[2] = float(np.clip(v_new[2], -vm[2], vm[1]))
    a = (v_new - v) / dt if dt > 0 else np.zeros(3)
    return p + 0.5 * (v + v_new) * dt, v_new, a


@dataclass
class FollowState:
    """What AUTO.FOLLOW_TARGET carries from tick to tick: reference, angles (rad ENU), yaw."""

    pos: FloatArray
    vel: FloatArray
    angle: float | None = None
    course: float | None = None
    yaw: float = math.nan
    bearing: float = math.nan
    hold: Goal | None = None


class FollowTargetFlight(AutopilotBase):
    """FOLLOW_TARGET and AUTO.FOLLOW_TARGET (see the module docstring).

    Uses the mode machine's attributes and transitions annotated here.
    """

    mode: tuple[int, int]
    armed: bool
    _on_ground: bool
    _ref: FloatArray | None
    _ref_vel: FloatArray | None
    _set_mode: Callable[[tuple[int, int], str], None]
    _brake_goal: Callable[[], FloatArray]
    _follow: Callable[[Goal, VehicleSnapshot, float], tuple[FloatArray, FloatArray, FloatArray]]

    def __init__(self, config: AutopilotConfig, params: ParamSet | None = None) -> None:
        super().__init__(config, params)
        self.target: TargetEstimate | None = None
        """The smoothed estimate of the last target the vehicle was told of (None: none yet)."""
        self._target_t = -math.inf
        self._follow_state: FollowState | None = None

    def _on_follow_target(self, msg: Any, now: float) -> list[Any]:
        lat, lon, alt = msg.lat / 1e7, msg.lon / 1e7, float(msg.alt)
        if not (abs(lat) <= 90.0 and abs(lon) <= 180.0 and math.isfinite(alt)):
            self._notice("follow-bad", f"Follow target refused: position {lat:g}, {lon:g}, {alt:g} m invalid")
            return []
        o = self.cfg.origin
        pos = ned_to_enu(geodetic_to_ned((lat, lon, alt), o.lat_deg, o.lon_deg, o.alt_m))
        v_ned = [float(c) for c in msg.vel]
        vel = ned_to_enu(v_ned) if all(math.isfinite(c) for c in v_ned) else None
        self.target = estimate_step(self.target, pos, vel, now, self._p("FLW_TGT_RS"))
        self._target_t = now
        return []

    def _enter_follow(self) -> _Result:
        """DO_SET_MODE to AUTO.FOLLOW_TARGET: only while flying."""
        if not self.armed or self._on_ground:
            return M.MAV_RESULT_TEMPORARILY_REJECTED, "Follow target denied: not flying", []
        self._set_mode(FOLLOW_TARGET, "set mode")
        s = self._state
        vel = np.zeros(3) if s is None else np.array(s.vel_enu, dtype=float)
        self._follow_state = FollowState(self._pos_now(), vel, yaw=self._yaw_now())
        return M.MAV_RESULT_ACCEPTED, None, []

    def _guidance(self, s: VehicleSnapshot, dt: float) -> SimSetpoint:
        if self.armed and self.mode == FOLLOW_TARGET and self._follow_state is not None:
            return self._follow_guidance(self._follow_state, s, dt)
        return super()._guidance(s, dt)  # type: ignore[misc]

    def _follow_guidance(self, fs: FollowState, s: VehicleSnapshot, dt: float) -> SimSetpoint:
        pos = np.asarray(s.pos_enu, dtype=float)
        est = self.target
        if est is None or self._now - self._target_t > TARGET_TIMEOUT_S:
            self._notice("follow-none", "Follow target: no target, holding", M.MAV_SEVERITY_WARNING)
            if fs.hold is None:
                # Hold where the vehicle can stop, on the mode machine's trajectory, as Hold does.
                self._ref = self._ref_vel = None
                fs.hold = Goal(self._brake_goal(), self._p("MPC_XY_CRUISE"), self._p("MPC_Z_VEL_MAX_UP"),
                               fs.yaw)
            ref, vel, acc = self._follow(fs.hold, s, dt)
            fs.pos, fs.vel = ref, vel
            fs.angle = None
            return SimSetpoint(tuple3(ref), tuple3(vel), tuple3(acc), fs.yaw)
        fs.hold = None
        tp = predict(est, self._now)
        tv = est.vel
        if math.hypot(tv[0], tv[1]) >= _COURSE_MIN_SPEED_M_S:
            fs.course = math.atan2(tv[1], tv[0])
        dist = self._p("FLW_TGT_DST")
        if fs.angle is None:
            # Until the target's course is known, stay on the side of it the vehicle is on.
            fs.angle = math.atan2(pos[1] - tp[1], pos[0] - tp[0])
        rate = 0.0
        if fs.course is not None:
            want = follow_direction(fs.course, self._p("FLW_TGT_FA"))
            fs.angle, rate = step_angle(fs.angle, want, self._p("FLW_TGT_MAX_VEL") / dist, dt, _ANGLE_TAU_S)
        alt_mode = self.params.get_int("FLW_TGT_ALT_M")
        height = self._p("FLW_TGT_HT")
        z = (self._home[2] if alt_mode == 0 else 0.0 if alt_mode == 1 else float(tp[2])) + height
        goal_p, goal_v, goal_a = follow_goal(tp, tv, fs.angle, rate, dist, z)
        if abs(z - pos[2]) > _ALT_ACCEPT_M:
            # PX4 reaches the follow altitude before it moves horizontally.
            goal_p[:2], goal_v[:2], goal_a[:2] = fs.pos[:2], 0.0, 0.0
        clamped = self._clamp_fence(goal_p)
        cut = clamped != goal_p
        if np.any(cut):
            self._notice("follow-fence", "Follow target: goal clamped into the geofence")
            goal_v[cut], goal_a[cut] = 0.0, 0.0
        acc_max = (self._p("MPC_ACC_HOR"), self._p("MPC_ACC_UP_MAX"), self._p("MPC_ACC_DOWN_MAX"))
        vel_max = (self._p("MPC_XY_VEL_MAX"), self._p("MPC_Z_VEL_MAX_UP"), self._p("MPC_Z_VEL_MAX_DN"))
        fs.pos, fs.vel, acc = track_step(fs.pos, fs.vel, clamped, goal_v, goal_a, dt, acc_max, vel_max)
        fs.pos = self._clamp_fence(fs.pos)
        to_t = tp[:2] - pos[:2]
        want, want_rate = fs.yaw, 0.0
        if math.hypot(to_t[0], to_t[1]) > _YAW_MIN_DISTANCE_M:
            bearing = math.atan2(to_t[1], to_t[0])
            if math.isfinite(fs.bearing) and dt > 0:
                # The bearing's rate as feed-forward, clamped: a jump (the first look at the target)
                # is not a fast turn.
                turn = float(wrap_pi(bearing - fs.bearing)) / dt
                want_rate = min(max(turn, -_YAW_RATE_FF_MAX), _YAW_RATE_FF_MAX)
            fs.bearing = want = bearing
        fs.yaw, rate = slew_yaw(fs.yaw, want, want_rate, math.radians(self._p("MPC_YAWRAUTO_MAX")), dt)
        return SimSetpoint(tuple3(fs.pos), tuple3(fs.vel), tuple3(acc), fs.yaw, rate)
