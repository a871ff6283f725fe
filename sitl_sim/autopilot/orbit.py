"""Orbit: MAV_CMD_DO_ORBIT and the circle flown, as PX4's multicopter orbit flies it.

``OrbitFlight`` is mixed into ``sitl_sim.autopilot.Autopilot`` before the mode
machine, whose transitions (``_set_mode``), reference (``_follow``) and fence it
uses. The geometry is pure: ``sanitize_orbit`` (PX4's limits on radius and speed),
``orbit_reference`` (the point, velocity and acceleration on the circle nearest the
vehicle) and ``orbit_yaw`` (the heading of each ``ORBIT_YAW_BEHAVIOUR``).

Notes
-----
MAVLink contract implemented here (PX4 v1.14, ``FlightTaskOrbit`` and commander):

- DO_ORBIT (COMMAND_LONG, or COMMAND_INT with the centre in degE7): param1 radius m,
  its sign the direction (positive clockwise seen from above; NaN: keep the current
  orbit's, else 1 m clockwise), param2 tangential speed m/s (NaN: keep, else 1 m/s;
  negative reverses the direction, as PX4 multiplies the two), param3
  ``ORBIT_YAW_BEHAVIOUR`` (NaN: keep, else HOLD_FRONT_TO_CIRCLE_CENTER), param5/6 the
  centre's latitude/longitude deg and param7 its altitude m AMSL (NaN: the current
  orbit's, else where the vehicle is). COMMAND_INT's z is AMSL in every global frame,
  as PX4 reads it (MAVSDK's ``do_orbit`` sends AMSL in GLOBAL_RELATIVE_ALT).
- The radius is clamped into 1 m .. ``MC_ORBIT_RAD_MAX``, the speed to 10 m/s (and
  ``MPC_XY_VEL_MAX``), then lowered until the centripetal acceleration ``v²/r`` is
  below 2 m/s², as PX4 sanitizes them (a STATUSTEXT says when). Answered ACCEPTED;
  TEMPORARILY_REJECTED when not flying; DENIED when the circle leaves the geofence
  (the scenario's box, a margin inside, and the uploaded fence), for a non-finite
  radius or speed, a yaw behaviour other than 0..4 or a centre off the globe (MAVSDK
  sends a NaN centre as INT32_MIN).
- The vehicle reports PX4's orbit mode: HEARTBEAT main mode POSCTL, sub mode 1
  (``POSCTL.ORBIT``; MAVSDK shows POSCTL). DO_SET_MODE to it orbits the current
  position at 1 m and 1 m/s, PX4's defaults.
- It first flies to the nearest point of the circle on the mode machine's speed- and
  acceleration-limited trajectory (``MPC_XY_CRUISE``), facing the centre, then circles
  with the speed ramped at ``MPC_ACC_HOR``: position on the circle, tangential velocity
  and centripetal acceleration as feed-forward, the centre's altitude held. Pushed more
  than 2 m off the circle it approaches it again.
- Yaw: 0 front to the centre, 1 the heading when the command came, 2 uncontrolled
  (held), 3 front along the tangent, 4 from the MANUAL_CONTROL yaw stick (held
  without one); with the orbit's angular rate as feed-forward where the heading turns,
  and slewed at ``MPC_YAWRAUTO_MAX`` as PX4's (an orbit turning faster leaves the
  heading behind).
- ORBIT_EXECUTION_STATUS at 2 Hz while in the mode: the signed radius (positive
  clockwise), MAV_FRAME_GLOBAL, the centre as degE7 and its altitude m AMSL.

Units SI; inside, ENU world (counter-clockwise positive, as seen from above). The
contract in short: docs/architecture.md, MAVLink contract (orbit).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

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
from sitl_sim.autopilot.modes import Goal
from sitl_sim.params import PARAM_TYPE_REAL32, ParamSet, ParamSpec

__all__ = [
    "ORBIT",
    "ORBIT_PARAM_SPECS",
    "OrbitFlight",
    "OrbitState",
    "orbit_reference",
    "orbit_yaw",
    "sanitize_orbit",
    "slew_yaw",
]

M = mavlink

ORBIT = (Px4MainMode.POSCTL, 1)
"""PX4's orbit: main mode POSCTL, sub mode ORBIT (``PX4_CUSTOM_SUB_MODE_POSCTL_ORBIT``)."""

ORBIT_PARAM_SPECS = (
    ParamSpec("MC_ORBIT_RAD_MAX", PARAM_TYPE_REAL32, 1000.0, 1.0, 10000.0, "m: largest orbit radius"),
)
"""The parameters of orbits, PX4's names."""

RADIUS_MIN_M = 1.0
SPEED_MAX_M_S = 10.0
CENTRIPETAL_MAX_M_S2 = 2.0
_STATUS_PERIOD_S = 0.5
_ON_CIRCLE_M = 0.3
_OFF_CIRCLE_M = 2.0
_CIRCLE_SAMPLES = 72
_DEFAULT_SPEED_M_S = 1.0
_RADIAL_GAIN_1_S = 1.0

_Result = tuple[int, str | None, list[Any]]


def sanitize_orbit(radius_m: float, speed_m_s: float, radius_max_m: float,
                   speed_max_m_s: float = SPEED_MAX_M_S,
                   centripetal_max_m_s2: float = CENTRIPETAL_MAX_M_S2) -> tuple[float, float]:
    """PX4's orbit limits: (radius m, signed speed m/s) clamped, the speed lowered first.

    The radius goes into ``[1, radius_max_m]``, the speed's magnitude to ``speed_max_m_s``
    and then to ``sqrt(a r)`` so that ``v²/r`` stays below ``centripetal_max_m_s2``: a small
    radius flown slowly is the safe combination. The speed keeps its sign.
    """
    r = min(max(abs(radius_m), RADIUS_MIN_M), max(radius_max_m, RADIUS_MIN_M))
    v = min(abs(speed_m_s), speed_max_m_s, math.sqrt(centripetal_max_m_s2 * r))
    return r, math.copysign(v, speed_m_s)


def _radial_unit(pos_xy: ArrayLike, center_xy: ArrayLike, fallback_rad: float) -> FloatArray:
    d = np.asarray(pos_xy, dtype=float)[:2] - np.asarray(center_xy, dtype=float)[:2]
    n = float(np.hypot(d[0], d[1]))
    if n < 1e-6:
        return np.array([math.cos(fallback_rad), math.sin(fallback_rad)])
    return d / n


def orbit_reference(pos_xy: ArrayLike, center_xy: ArrayLike, radius_m: float, speed_ccw_m_s: float,
                    accel_tangential_m_s2: float = 0.0, fallback_rad: float = 0.0
                    ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Point, velocity and acceleration (each (2,), ENU) on the circle, nearest ``pos_xy``.

    ``speed_ccw_m_s`` is the tangential speed, positive counter-clockwise seen from
    above, plus PX4's radial correction (1/s times the distance off the circle, back
    toward it); the acceleration is the centripetal ``-v²/r`` plus
    ``accel_tangential_m_s2`` along the motion. At the centre itself the point lies
    along ``fallback_rad``.
    """
    c = np.asarray(center_xy, dtype=float)[:2]
    u = _radial_unit(pos_xy, c, fallback_rad)
    t = np.array([-u[1], u[0]])
    v = speed_ccw_m_s
    off = float(np.hypot(*(np.asarray(pos_xy, dtype=float)[:2] - c))) - radius_m
    # PX4's radial correction: a velocity back to the circle, 1/s times the distance off it.
    return (c + radius_m * u, v * t - _RADIAL_GAIN_1_S * off * u,
            -(v * v / radius_m) * u + accel_tangential_m_s2 * t)


def orbit_yaw(behaviour: int, pos_xy: ArrayLike, center_xy: ArrayLike, radius_m: float,
              speed_ccw_m_s: float, initial_yaw_rad: float) -> tuple[float, float]:
    """(yaw rad, yaw-rate feed-forward rad/s), ENU, of ``ORBIT_YAW_BEHAVIOUR`` ``behaviour``.

    NaN yaw: not controlled (held). RC_CONTROLLED (4) is the caller's (the yaw stick);
    here it is held too.
    """
    u = _radial_unit(pos_xy, center_xy, 0.0)
    rate = speed_ccw_m_s / radius_m
    if behaviour == M.ORBIT_YAW_BEHAVIOUR_HOLD_INITIAL_HEADING:
        return initial_yaw_rad, 0.0
    if behaviour in (M.ORBIT_YAW_BEHAVIOUR_UNCONTROLLED, M.ORBIT_YAW_BEHAVIOUR_RC_CONTROLLED):
        return math.nan, 0.0
    if behaviour == M.ORBIT_YAW_BEHAVIOUR_HOLD_FRONT_TANGENT_TO_CIRCLE:
        s = 1.0 if speed_ccw_m_s >= 0 else -1.0
        return math.atan2(s * u[0], -s * u[1]), rate
    return math.atan2(-u[1], -u[0]), rate


def slew_yaw(yaw_sp: float, target: float, rate_ff: float, max_rate: float, dt: float) -> tuple[float, float]:
    """The yaw setpoint moved toward ``target`` at most ``max_rate·dt``: (yaw, rate feed-forward), rad.

    While it keeps up the feed-forward is ``rate_ff`` (the target's own rate), while it
    slews it is the slew rate. PX4 slews the auto modes' yaw at ``MPC_YAWRAUTO_MAX``: a yaw
    step the rotors cannot follow would otherwise saturate them (their yaw moment is weak)
    and cost thrust control. A NaN target (yaw not controlled) passes through.
    """
    if math.isnan(target) or math.isnan(yaw_sp):
        return target, rate_ff
    d = float(wrap_pi(target - yaw_sp))
    lim = max_rate * dt
    if abs(d) <= lim:
        return target, rate_ff
    step = math.copysign(lim, d)
    return float(wrap_pi(yaw_sp + step)), (step / dt if dt > 0 else 0.0)


@dataclass
class OrbitState:
    """The orbit being flown: centre (ENU m), radius m, target and current speed (m/s, ccw +)."""

    center: FloatArray
    radius: float
    speed_ccw: float
    yaw_behaviour: int
    initial_yaw: float
    circling: bool = False
    speed_now: float = 0.0
    yaw_ref: float = math.nan
    yaw_sp: float = math.nan


class OrbitFlight(AutopilotBase):
    """DO_ORBIT, the orbit mode and ORBIT_EXECUTION_STATUS (see the module docstring).

    Uses the mode machine's and command handlers' attributes annotated here.
    """

    mode: tuple[int, int]
    armed: bool
    _on_ground: bool
    _goal: Goal | None
    _set_mode: Callable[[tuple[int, int], str], None]
    _follow: Callable[[Goal, VehicleSnapshot, float], tuple[FloatArray, FloatArray, FloatArray]]
    _at_goal: Callable[[Goal], bool]
    _goal_from_global: Callable[[float, float, float], FloatArray]
    _stick_yaw_rate: Callable[[], float]

    def __init__(self, config: AutopilotConfig, params: ParamSet | None = None) -> None:
        super().__init__(config, params)
        self._orbit: OrbitState | None = None
        self._orbit_status_due = 0.0

    # ------------------------------------------------------------------ entering the orbit

    def _cmd_orbit(self, p: list[float]) -> _Result:
        if not self.armed or self._on_ground:
            return M.MAV_RESULT_TEMPORARILY_REJECTED, "Orbit denied: not flying", []
        if math.isinf(p[0]) or math.isinf(p[1]):
            return M.MAV_RESULT_DENIED, f"Orbit denied: radius {p[0]:g} / speed {p[1]:g} not finite", []
        beh = p[2]
        if math.isfinite(beh) and (beh != int(beh) or not 0 <= beh <= M.ORBIT_YAW_BEHAVIOUR_RC_CONTROLLED):
            return M.MAV_RESULT_DENIED, f"Orbit denied: yaw behaviour {beh:g} not in 0..4", []
        if math.isinf(beh):
            return M.MAV_RESULT_DENIED, "Orbit denied: yaw behaviour not finite", []
        lat_bad = not math.isnan(p[4]) and not abs(p[4]) <= 90.0
        if lat_bad or (not math.isnan(p[5]) and not abs(p[5]) <= 180.0):
            return M.MAV_RESULT_DENIED, f"Orbit denied: centre {p[4]:g}, {p[5]:g} off the globe", []
        if math.isinf(p[6]):
            return M.MAV_RESULT_DENIED, "Orbit denied: altitude not finite", []
        cur = self._orbit if self.mode == ORBIT else None
        # Direction clockwise (MAVLink) is negative counter-clockwise speed (ENU).
        clockwise = p[0] > 0 if math.isfinite(p[0]) else (cur is None or cur.speed_ccw <= 0)
        radius = abs(p[0]) if math.isfinite(p[0]) else (RADIUS_MIN_M if cur is None else cur.radius)
        speed = p[1] if math.isfinite(p[1]) else (_DEFAULT_SPEED_M_S if cur is None else abs(cur.speed_ccw))
        r, v_cw = sanitize_orbit(radius, speed if clockwise else -speed, self._p("MC_ORBIT_RAD_MAX"),
                                 min(SPEED_MAX_M_S, self._p("MPC_XY_VEL_MAX")))
        if r != radius or abs(v_cw) != abs(speed):
            self._notice("orbit-clamp", f"Orbit: radius {radius:g} m, speed {speed:g} m/s limited to "
                         f"{r:g} m, {abs(v_cw):g} m/s")
        center = self._pos_now() if cur is None else cur.center.copy()
        given = self._goal_from_global(p[4], p[5], p[6])
        if math.isfinite(p[4]) and math.isfinite(p[5]):
            center[:2] = given[:2]
        if math.isfinite(p[6]):
            center[2] = given[2]
        if not self._circle_inside(center, r):
            return M.MAV_RESULT_DENIED, f"Orbit denied: circle of {r:g} m outside geofence", []
        yaw_beh = int(beh) if math.isfinite(beh) else (
            M.ORBIT_YAW_BEHAVIOUR_HOLD_FRONT_TO_CIRCLE_CENTER if cur is None else cur.yaw_behaviour)
        self._start_orbit(OrbitState(center, r, -v_cw, yaw_beh, self._yaw_now()), "orbit command")
        return M.MAV_RESULT_ACCEPTED, None, []

    def _enter_orbit_mode(self) -> _Result:
        """DO_SET_MODE to the orbit mode: PX4's default orbit (1 m, 1 m/s) about where the vehicle is."""
        if not self.armed or self._on_ground:
            return M.MAV_RESULT_TEMPORARILY_REJECTED, "Orbit denied: not flying", []
        r, v_cw = sanitize_orbit(RADIUS_MIN_M, _DEFAULT_SPEED_M_S, self._p("MC_ORBIT_RAD_MAX"))
        center = self._pos_now()
        if not self._circle_inside(center, r):
            return M.MAV_RESULT_DENIED, f"Orbit denied: circle of {r:g} m outside geofence", []
        self._start_orbit(OrbitState(center, r, -v_cw, M.ORBIT_YAW_BEHAVIOUR_HOLD_FRONT_TO_CIRCLE_CENTER,
                                     self._yaw_now()), "set mode")
        return M.MAV_RESULT_ACCEPTED, None, []

    def _start_orbit(self, st: OrbitState, reason: str) -> None:
        prev = self._orbit if self.mode == ORBIT else None
        self._set_mode(ORBIT, reason)
        st.yaw_ref = st.yaw_sp = self._yaw_now()
        if prev is not None and prev.circling and self._on_circle(st, tolerance=_OFF_CIRCLE_M):
            st.circling, st.speed_now = True, prev.speed_now
        self._orbit = st
        self._orbit_status_due = self._now

    def _circle_inside(self, center: FloatArray, r: float) -> bool:
        if not np.all(np.isfinite(center)):
            return False
        lo, hi = self._fence_lo, self._fence_hi
        if not (np.all(center[:2] - r >= lo[:2]) and np.all(center[:2] + r <= hi[:2])
                and lo[2] <= center[2] <= hi[2]):
            return False
        a = np.linspace(0.0, 2.0 * math.pi, _CIRCLE_SAMPLES, endpoint=False)
        pts = np.stack([center[0] + r * np.cos(a), center[1] + r * np.sin(a), np.full_like(a, center[2])], 1)
        return all(self._inside_fence(q) for q in pts)

    def _on_circle(self, st: OrbitState, tolerance: float) -> bool:
        pos = self._pos_now()
        d = math.hypot(*(pos[:2] - st.center[:2]))
        return abs(d - st.radius) <= tolerance and abs(float(pos[2] - st.center[2])) <= tolerance

    # ------------------------------------------------------------------ flying it

    def _guidance(self, s: VehicleSnapshot, dt: float) -> SimSetpoint:
        if self.armed and self.mode == ORBIT and self._orbit is not None:
            return self._orbit_guidance(self._orbit, s, dt)
        return super()._guidance(s, dt)  # type: ignore[misc]

    def _orbit_guidance(self, st: OrbitState, s: VehicleSnapshot, dt: float) -> SimSetpoint:
        self._orbit_status(st)
        pos = np.asarray(s.pos_enu, dtype=float)
        if st.circling and not self._on_circle(st, tolerance=_OFF_CIRCLE_M):
            st.circling, st.speed_now = False, 0.0
            self._goal = None
        if not st.circling:
            return self._orbit_approach(st, s, dt)
        a = self._p("MPC_ACC_HOR")
        dv = float(np.clip(st.speed_ccw - st.speed_now, -a * dt, a * dt))
        st.speed_now += dv
        p_xy, v_xy, a_xy = orbit_reference(pos[:2], st.center[:2], st.radius, st.speed_now,
                                           dv / dt if dt > 0 else 0.0, self._yaw_now())
        yaw, rate = orbit_yaw(st.yaw_behaviour, pos[:2], st.center[:2], st.radius, st.speed_now,
                              st.initial_yaw)
        if st.yaw_behaviour == M.ORBIT_YAW_BEHAVIOUR_RC_CONTROLLED:
            rate = self._stick_yaw_rate()
            st.yaw_ref = float(wrap_pi(st.yaw_ref + rate * dt))
            yaw = st.yaw_ref
        yaw, rate = self._orbit_slew(st, yaw, rate, dt)
        return SimSetpoint((float(p_xy[0]), float(p_xy[1]), float(st.center[2])),
                           (float(v_xy[0]), float(v_xy[1]), 0.0), (float(a_xy[0]), float(a_xy[1]), 0.0),
                           yaw, rate)

    def _orbit_approach(self, st: OrbitState, s: VehicleSnapshot, dt: float) -> SimSetpoint:
        if self._goal is None:
            # The nearest point of the circle, at the centre's altitude, facing the centre.
            p_xy, _, _ = orbit_reference(s.pos_enu[:2], st.center[:2], st.radius, 0.0, 0.0, self._yaw_now())
            to_c = st.center[:2] - p_xy
            self._goal = Goal(np.array([p_xy[0], p_xy[1], st.center[2]]), self._p("MPC_XY_CRUISE"),
                              self._p("MPC_Z_VEL_MAX_UP"), math.atan2(to_c[1], to_c[0]))
        goal = self._goal
        ref, vel, acc = self._follow(goal, s, dt)
        yaw, rate = self._orbit_slew(st, goal.yaw_enu, 0.0, dt)
        if self._at_goal(goal) and math.dist(s.pos_enu, goal.pos_enu) <= _ON_CIRCLE_M:
            st.circling, st.speed_now = True, 0.0
            self._goal = None
        return SimSetpoint(tuple3(ref), tuple3(vel), tuple3(acc), yaw, rate)

    def _orbit_slew(self, st: OrbitState, yaw: float, rate: float, dt: float) -> tuple[float, float]:
        if math.isnan(st.yaw_sp):
            st.yaw_sp = self._yaw_now()
        yaw, rate = slew_yaw(st.yaw_sp, yaw, rate, math.radians(self._p("MPC_YAWRAUTO_MAX")), dt)
        st.yaw_sp = self._yaw_now() if math.isnan(yaw) else yaw
        return yaw, rate

    def _orbit_status(self, st: OrbitState) -> None:
        if self._now < self._orbit_status_due:
            return
        self._orbit_status_due = max(self._orbit_status_due + _STATUS_PERIOD_S, self._now)
        lat, lon, alt = self.cfg.origin.geodetic(st.center)
        # PX4 reports the radius signed by the direction: positive clockwise.
        radius = st.radius if st.speed_ccw <= 0 else -st.radius
        self._outbox.append(M.MAVLink_orbit_execution_status_message(
            int(self._now * 1e6), radius, M.MAV_FRAME_GLOBAL, round(float(lat) * 1e7),
            round(float(lon) * 1e7), float(alt)))

