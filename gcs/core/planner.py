"""Per-vehicle reference generator: desired velocity (eq. 8), position, acceleration.

Each cycle (100 Hz in ``gcs serve``) the planner of one vehicle

1. evaluates the navigation function φ (eq. 7, ``gcs.core.navigation``) at its
   reference position ``x_d`` for the assigned goal ``g`` (eq. 5) -- retracted
   into the free space if it lies inside an obstacle's margin,
2. forms the desired velocity of eq. (8),
   ``v_nav = −erf(k_φ ‖x_d − g‖) v_max ∇φ/‖∇φ‖``, blended with the goal's velocity
   (beyond the paper): ``v = v_nav + (1 − erf(k_φ ‖x_d − g‖)) v_g``. Far from the
   goal this is eq. (8); at the goal it is exactly ``v_g``, so a vehicle in
   formation moves with the target instead of lagging behind it (eq. 8 alone
   is zero at the goal and needs a standing error ‖x − g‖ ≈ v_g / (1.13 k_φ v_max)
   to keep up); near it the error decays at a rate of at least
   ``1.13 k_φ (v_max − ‖v_g‖)``. The speed is bounded by v_max. The goal is taken
   where it is at the start of the step (``g − v_g dt``; the caller gives it for the end).
3. passes it through the safety filter (``gcs.core.safety``): the other vehicles
   (separation d1, reciprocal barriers), the inflated obstacles and geofence,
   and a floor at ``min_altitude_m`` (beyond the paper, whose navigation
   function's floor is the geofence's, raised by ``floor_clearance_m``); its
   tie-break (``keep_right``) fades near the goal with eq. (8)'s erf,
4. smooths it into a velocity reference with a bounded acceleration,
   ``a = clip((v_safe − v_d)/τ + (1 − erf(k_φ ‖x_d − g‖)) a_g, a_max)``, ``v_d ← v_d + a dt``,
   ``x_d ← x_d + v_d dt + a dt²/2``, with the goal's acceleration ``a_g`` fed forward
   (beyond the paper: a formation about a turning target has goals that accelerate, and
   without it the reference trails them by some ``τ ‖a_g‖ / (1.13 k_φ v_max)``). The
   acceleration set-point is the exact derivative of the velocity reference (no finite
   differences of measured signals), continuous where ``v_safe`` is, and ‖a‖ ≤ a_max.

``TargetEstimate`` is the target as the formation and the planners take it: its track's
position smoothed (noise on the track is noise on every goal), its course, turn rate and the
lagged course a formation held in the target's frame turns with; ``formation_goals`` gives the
goals of offsets turning about the target, with their velocities and accelerations (the ``v_g``
and ``a_g`` above).

The reference starts at the vehicle's measured state and is re-anchored there
if the vehicle falls more than ``reanchor_m`` behind it (a gust, a saturated
motor), so it never runs away from a vehicle that cannot follow.

``Planner`` wraps one vehicle (validated inputs, its own reference state).
``reference_step`` is the same cycle vectorised over a batch of references; with
``gcs.core.safety.fleet_vehicle_rows`` it steps a whole fleet in one call, which is
the fast way for large teams (see ``bench/bench_navigation.py``).

Positions m, velocities m/s, accelerations m/s², yaw rad, all ENU.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields

import msgspec
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import erf

from gcs.core.navigation import (
    DEFAULT_CLEARANCE_M,
    DEFAULT_FLOOR_CLEARANCE_M,
    DEFAULT_SQUIRCLE_S,
    NavigationFunction,
)
from gcs.core.safety import barrier_rows, fleet_vehicle_rows, project_velocity, vehicle_rows
from protocol.world import Scenario

__all__ = [
    "FleetPlanner",
    "Planner",
    "PlannerOutput",
    "PlannerParams",
    "ReferenceState",
    "TargetEstimate",
    "TargetState",
    "desired_velocity",
    "formation_goals",
    "reference_step",
    "rotate_z",
]


_BARRIER_MARGIN_M = 0.02
"""Static barriers hold the reference this far outside the inflated obstacles and geofence, m."""

_UP = np.array([0.0, 0.0, 1.0])
"""Gradient of the floor barrier ``z − min_altitude_m`` (ENU)."""

_STATIC_BRAKING_SHARE = 0.9
"""Share of a_max the static barriers may ask for at v_max (the default alpha_static)."""


def _finite_positive(x: object) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool) and math.isfinite(x) and x > 0


@dataclass(frozen=True)
class PlannerParams:
    """Planner parameters; defaults from the paper's range and the authors' code.

    Attributes
    ----------
    kappa : float
        κ of eq. (7), ≥ 1 (50 in the authors' code for 8 obstacles).
    lam : float
        λ of eq. (7), > 0 (1e16 there).
    lam_sq : float
        λ_sq of the star-to-sphere switches, > 0. The authors' 4e5 belongs to their
        unnormalised switch products; with the capped products of ``gcs.core.navigation``
        1.0 gives switches some decimetres wide (see its docstring).
    k_phi : float
        Gain of the erf slow-down of eq. (8), 1/m.
    v_max : float
        Speed bound of eq. (8), m/s.
    a_max : float
        Bound on the acceleration set-point, m/s².
    tau_s : float
        Time constant of the velocity smoothing, s.
    d1_m : float
        Inter-vehicle separation kept by the safety filter, m (eq. 3d).
    alpha_vehicle : float
        Barrier rate for other vehicles, 1/s: a pair may close at ``alpha_vehicle h`` at a gap
        ``h`` beyond d1, each vehicle taking half. 1.0: what the filter commands reaches the
        vehicles only through the velocity smoothing (``tau_s``) and their tracking lag, and a
        faster rate (2.0) lets a crowd of 25-50 converging vehicles close pairs 0.1-0.2 m inside
        d1 with every row met (lockstep runs of 25, 30, 40 and 50 vehicles).
    alpha_target : float
        Barrier rate of the row keeping d2 from the target, 1/s (the vehicle takes all of it:
        the target does not give way). One vehicle against a smooth target path is not the
        crowd's chain of lags, so it keeps the rate the vehicle rows had.
    alpha_static : float or None
        Barrier rate for obstacles and geofence, 1/s. None: ``0.9 a_max / v_max`` (1.5 at the
        defaults). Approaching at v_max, the barrier asks for up to ``alpha_static v_max`` of
        braking; above ``a_max`` the clipped acceleration carries the reference into the
        inflated obstacle (seen with 3.0: references 0.07-0.18 m inside, then contacts).
    keep_right : float
        Tangential tie-break gain of the safety filter (0 disables it).
    clearance_m : float
        Inflation of obstacles / shrinking of the geofence's walls and ceiling in φ, m.
    floor_clearance_m : float
        Raise of the floor in φ, m.
    squircle_s : float
        Squircle parameter of boxes and cylinders, in (0, 1).
    reanchor_m : float
        Reference re-anchored at the vehicle when it is farther than this, m.
    yaw_enu : float
        Heading set-point, rad, ENU (the paper holds a constant heading).
    min_altitude_m : float
        Floor of the reference, m (ENU z), ≥ 0: one more static barrier row per vehicle,
        ``v_z ≥ −alpha_static (z − min_altitude_m − 0.02)``, at the reference like the other
        static rows. 0 (the default): no row, the floor is φ's (``floor_clearance_m``). A ground
        station passes its altitude floor plus the vehicles' tracking margin: in a crowd the
        inter-vehicle rows press the lower vehicles down onto whatever floor there is, and the
        vehicles sink up to ~0.17 m below their references there (lockstep, 20-50 vehicles with
        the floor at 0.3 + 0.15 m: lowest 0.30-0.35 m; without the row 0.11-0.22 m). The planners
        never land a vehicle (the autopilot's land command does, from where it hovered after
        take-off), so the row never stands in the way of a landing.
    """

    kappa: float = 50.0
    lam: float = 1e16
    lam_sq: float = 1.0
    k_phi: float = 1.0
    v_max: float = 3.0
    a_max: float = 5.0
    tau_s: float = 0.15
    d1_m: float = 1.5
    alpha_vehicle: float = 1.0
    alpha_target: float = 2.0
    alpha_static: float | None = None
    keep_right: float = 0.5
    clearance_m: float = DEFAULT_CLEARANCE_M
    floor_clearance_m: float = DEFAULT_FLOOR_CLEARANCE_M
    squircle_s: float = DEFAULT_SQUIRCLE_S
    reanchor_m: float = 1.0
    yaw_enu: float = 0.0
    min_altitude_m: float = 0.0

    def __post_init__(self) -> None:
        if self.alpha_static is None and _finite_positive(self.a_max) and _finite_positive(self.v_max):
            object.__setattr__(self, "alpha_static", _STATIC_BRAKING_SHARE * self.a_max / self.v_max)
        rules = {
            "kappa": self.kappa >= 1.0, "lam": self.lam > 0.0, "lam_sq": self.lam_sq > 0.0,
            "k_phi": self.k_phi > 0.0, "v_max": self.v_max > 0.0, "a_max": self.a_max > 0.0,
            "tau_s": self.tau_s > 0.0, "d1_m": self.d1_m >= 0.0, "alpha_vehicle": self.alpha_vehicle > 0.0,
            "alpha_target": self.alpha_target > 0.0,
            "alpha_static": self.alpha_static is not None and self.alpha_static > 0.0,
            "keep_right": self.keep_right >= 0.0, "clearance_m": self.clearance_m >= 0.0,
            "floor_clearance_m": self.floor_clearance_m >= 0.0,
            "squircle_s": 0.0 < self.squircle_s < 1.0, "reanchor_m": self.reanchor_m > 0.0,
            "yaw_enu": True, "min_altitude_m": self.min_altitude_m >= 0.0,
        }
        for f in fields(self):
            val = getattr(self, f.name)
            if isinstance(val, bool) or not isinstance(val, numbers.Real) or not math.isfinite(val):
                raise ValueError(f"PlannerParams: {f.name} = {val!r}: must be a finite number")
            if not rules[f.name]:
                raise ValueError(f"PlannerParams: {f.name} = {val!r} is out of range")

    @classmethod
    def from_mapping(cls, values: Mapping[str, float]) -> PlannerParams:
        """Parameters from a deployment-config mapping (e.g. its ``[planner]`` section and v_max).

        Raises ValueError naming an unknown key, so a typo never falls back to a default silently.
        """
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"PlannerParams: unknown parameter(s) {', '.join(unknown)}; "
                             f"known: {', '.join(sorted(known))}")
        converted = {}
        for key, value in values.items():
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise ValueError(f"PlannerParams: {key} = {value!r}: must be a finite number")
            converted[key] = float(value)
        return cls(**converted)


class PlannerOutput(msgspec.Struct, frozen=True):
    """One set-point (ENU): position m, velocity m/s, acceleration m/s², yaw rad, and φ there.

    A frozen struct, not a dataclass: a fleet's cycle makes one per vehicle, and a frozen
    dataclass's constructor costs several times as much (docs/benchmarks.md).
    """

    pos_enu: NDArray[np.float64]
    vel_enu: NDArray[np.float64]
    acc_enu: NDArray[np.float64]
    yaw_enu: float
    phi: float


def desired_velocity(descent_enu: ArrayLike, dist_to_goal_m: ArrayLike, goal_vel_enu: ArrayLike,
                     k_phi: float, v_max: float) -> NDArray[np.float64]:
    """Eq. (8) with goal-velocity feed-forward, vectorised over points.

    ``v = erf(k_φ d) v_max (−∇φ/‖∇φ‖) + (1 − erf(k_φ d)) v_g``, scaled down to ‖v‖ ≤ v_max.

    Parameters
    ----------
    descent_enu : (..., 3) unit descent direction −∇φ/‖∇φ‖ (``NavEval.descent_enu``).
    dist_to_goal_m : (...,) ‖x − g‖, m.
    goal_vel_enu : (..., 3) goal velocity, m/s.
    k_phi : 1/m.  v_max : m/s.
    """
    s = erf(k_phi * np.asarray(dist_to_goal_m, float))[..., None]
    v = s * v_max * np.asarray(descent_enu, float) + (1.0 - s) * np.asarray(goal_vel_enu, float)
    speed = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.where(speed > v_max, v * (v_max / np.maximum(speed, 1e-300)), v)


@dataclass(frozen=True)
class ReferenceState:
    """References of a batch of vehicles: position m (P, 3) and velocity m/s (P, 3), ENU."""

    pos_enu: NDArray[np.float64]
    vel_enu: NDArray[np.float64]


def reference_step(nav: NavigationFunction, params: PlannerParams, ref: ReferenceState, dt: float,
                   goal_enu: ArrayLike, goal_vel_enu: ArrayLike,
                   vehicle_A: ArrayLike | None = None, vehicle_b: ArrayLike | None = None,
                   goal_acc_enu: ArrayLike | None = None, *, _filtered: NDArray[np.float64] | None = None,
                   ) -> tuple[ReferenceState, NDArray[np.float64], NDArray[np.float64]]:
    """One planner cycle for a batch of P independent references (steps 1-4 above).

    Parameters
    ----------
    nav : the navigation function of the world.
    params : gains and bounds.
    ref : references at the start of the step.
    dt : step, s.
    goal_enu, goal_vel_enu : (P, 3) goals m at the end of the step and their velocities m/s.
    vehicle_A, vehicle_b : (P, K, 3), (P, K) inter-vehicle barrier rows, each in its neighbour's
        frame (``gcs.core.safety.fleet_vehicle_rows`` with where the references are heading), or None when
        no other vehicle is near.
    goal_acc_enu : (P, 3) the goals' accelerations, m/s², or None (zero). Fed forward into the
        smoothing with the weight ``1 − erf(k_φ ‖x_d − g‖)`` the goal's velocity has in eq. (8)
        (step 4: ``a = (v_safe − v_d)/τ + (1 − erf) a_g``): the velocity reference then follows a
        turning goal velocity without the lag ``τ a_g`` that, at the erf gain ``1.13 k_φ v_max``,
        left the reference some ``τ ‖a_g‖ / (1.13 k_φ v_max)`` off a circling goal (4 cm behind
        and outside a goal at 1.1 m/s²; tests/test_planner.py).

    Returns
    -------
    (new references, acceleration set-points (P, 3) m/s², φ at the references (P,))
    """
    p = params
    x, v = ref.pos_enu, ref.vel_enu
    # A goal inside an obstacle's margin (the formation does not know the obstacles) is
    # replaced by the nearest admissible point, so that φ has its minimum there instead of
    # the vehicle being pressed into the barrier (and slid along it into its neighbours).
    # The goals are for the end of the step and the reference is at its start: the nominal is
    # formed against where each goal is now (a goal moving at 1.8 m/s was otherwise trailed by
    # 1.8 cm at 100 Hz).
    goal_now = np.asarray(goal_enu, float) - np.asarray(goal_vel_enu, float) * dt
    goal = nav.retract(goal_now, _GOAL_MARGIN_M)
    ev = nav.evaluate(x, goal)
    dist = np.linalg.norm(x - goal, axis=-1)
    v_nom = desired_velocity(ev.descent_enu, dist, goal_vel_enu, p.k_phi, p.v_max)
    # Outside the inflated free space φ has no gradient; the static barriers (negative
    # there) alone push the reference back out.
    v_nom = np.where(ev.free[:, None], v_nom, 0.0)
    # The barrier's rest point is _BARRIER_MARGIN_M outside the inflated boundary: from inside,
    # c -> margin crosses c = 0 in finite time instead of creeping up to it for ever.
    A_s, b_s = barrier_rows(ev.clearance_m - _BARRIER_MARGIN_M, ev.clearance_grad, p.alpha_static,
                            _barrier_range(p))
    if p.min_altitude_m > 0.0:
        A_f, b_f = barrier_rows(x[:, 2:3] - p.min_altitude_m - _BARRIER_MARGIN_M,
                                np.broadcast_to(_UP, (len(x), 1, 3)), p.alpha_static, _barrier_range(p))
        A_s, b_s = np.concatenate([A_s, A_f], axis=1), np.concatenate([b_s, b_f], axis=1)
    n_veh = 0
    if vehicle_A is not None and vehicle_b is not None:
        A_v = np.asarray(vehicle_A, float).reshape(len(x), -1, 3)
        b_v = np.asarray(vehicle_b, float).reshape(len(x), -1)
        n_veh = b_v.shape[1]
        A_s, b_s = np.concatenate([A_v, A_s], axis=1), np.concatenate([b_v, b_s], axis=1)
    # The tie-break is for encounters on the way (head-on pairs); at the goal it only pushed a
    # member sideways off it, round its neighbours (lockstep: the top detector of a formation
    # held 0.18 m off its goal). It fades with the same erf as eq. (8)'s navigation term.
    safe = project_velocity(v_nom, A_s, b_s, p.v_max, keep_right=p.keep_right * erf(p.k_phi * dist),
                            n_reciprocal=n_veh)
    acc = (safe.vel_enu - v) / p.tau_s
    if goal_acc_enu is not None:
        acc = acc + (1.0 - erf(p.k_phi * dist))[:, None] * np.where(ev.free[:, None], goal_acc_enu, 0.0)
    amag = np.linalg.norm(acc, axis=-1, keepdims=True)
    scale = np.where(amag > p.a_max, p.a_max / np.maximum(amag, 1e-300), 1.0)
    acc = acc * scale
    new = ReferenceState(x + v * dt + 0.5 * acc * dt * dt, v + acc * dt)
    if _filtered is not None:
        # Where the new reference is heading by the filter's output alone: its velocity plus tau
        # times its acceleration, both without the goal's acceleration and clipped as it is (a
        # clipped reference gets there later).
        _filtered[...] = v + scale * (safe.vel_enu - v) * (1.0 + dt / p.tau_s)
    return new, acc, ev.phi


_GOAL_MARGIN_M = 0.05
"""How far inside the inflated free space a retracted goal is placed, m."""


def _barrier_range(p: PlannerParams) -> float:
    """Distance (m) beyond which a static barrier cannot become active.

    There ``α c > 2 v_max``: the speed after the tie-break shift stays below 2 v_max, and
    ‖∇c‖ ≤ 1.
    """
    return 2.0 * p.v_max / p.alpha_static


def _neighbour_range(p: PlannerParams) -> float:
    """Distance (m) beyond which a neighbour leaves its barrier inactive.

    There ``(α/2) h`` exceeds the largest speed towards the neighbour, the nominal's after the
    tie-break (≤ 1.5 v_max); the frame's share of a row only ever loosens it
    (``gcs.core.safety.vehicle_rows``).
    """
    return p.d1_m + 3.0 * p.v_max / p.alpha_vehicle


def _vec3(name: str, value: ArrayLike) -> NDArray[np.float64]:
    a = np.asarray(value, dtype=float)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"Planner.step: {name} must be 3 finite numbers; got {value!r}")
    return a


class Planner:
    """The navigation-function planner of one vehicle, stepped at the control rate.

    Parameters
    ----------
    world : Scenario
        The known world (geofence and obstacles), ``protocol.world.load_scenario``.
    params : PlannerParams
        Gains and bounds.
    navigation : NavigationFunction, optional
        Share one (it is immutable) between the planners of a fleet; built from
        ``world`` and ``params`` when omitted.
    """

    def __init__(self, world: Scenario, params: PlannerParams | None = None, *,
                 navigation: NavigationFunction | None = None) -> None:
        self.params = params if params is not None else PlannerParams()
        self.navigation = navigation if navigation is not None else _navigation(world, self.params)
        _compile(self.navigation, self.params)
        self._ref: ReferenceState | None = None

    def reset(self) -> None:
        """Forget the reference; the next step starts from the measured state."""
        self._ref = None

    def step(self, dt: float, pos_enu: ArrayLike, vel_enu: ArrayLike, goal_enu: ArrayLike,
             goal_vel_enu: ArrayLike, others_pos_enu: ArrayLike,
             others_vel_enu: ArrayLike | None = None,
             target: tuple[ArrayLike, ArrayLike, float] | None = None) -> PlannerOutput:
        """Advance the reference by ``dt`` s and return the set-point for the vehicle.

        Parameters
        ----------
        dt : step, s, in (0, 1].
        pos_enu, vel_enu : (3,) measured position m and velocity m/s of this vehicle.
        goal_enu, goal_vel_enu : (3,) its goal (eq. 5) m and the goal's velocity m/s.
        others_pos_enu : (M, 3) positions of the other vehicles, m (M may be 0).
        others_vel_enu : (M, 3) where their references are heading, m/s: each one's reference
            velocity plus ``tau_s`` times its acceleration (``PlannerOutput.vel_enu + tau_s
            acc_enu``; the frames of the reciprocal rows, ``gcs.core.safety``, as ``FleetPlanner``
            takes them); None: the goal's velocity for all of them.
        target : (pos_enu, vel_enu, d2) to keep d2 from, or None (see ``FleetPlanner.step``).

        Raises
        ------
        ValueError
            ``dt`` outside (0, 1] or a non-finite / wrongly shaped vector.
        """
        ok = isinstance(dt, numbers.Real) and not isinstance(dt, bool) and math.isfinite(dt)
        if not (ok and 0.0 < dt <= 1.0):
            raise ValueError(f"Planner.step: dt = {dt!r} s must be in (0, 1]")
        p = self.params
        pos = _vec3("pos_enu", pos_enu)
        vel = _vec3("vel_enu", vel_enu)
        goal = _vec3("goal_enu", goal_enu)
        goal_vel = _vec3("goal_vel_enu", goal_vel_enu)
        others = np.asarray(others_pos_enu, dtype=float)
        if others.size == 0:
            others = np.zeros((0, 3))
        if others.ndim != 2 or others.shape[1] != 3 or not np.all(np.isfinite(others)):
            raise ValueError("Planner.step: others_pos_enu must be finite with shape (M, 3); "
                             f"got shape {others.shape}")
        ref = _anchor(self._ref, pos[None], vel[None], p)
        frames = goal_vel if others_vel_enu is None else np.asarray(others_vel_enu, float).reshape(-1, 3)
        if frames.ndim == 2 and (frames.shape != others.shape or not np.all(np.isfinite(frames))):
            raise ValueError(f"Planner.step: others_vel_enu must be finite with shape {others.shape}; "
                             f"got shape {frames.shape}")
        A_v, b_v = vehicle_rows(pos, others, p.d1_m, p.alpha_vehicle, _neighbour_range(p), frames)
        A_v, b_v = A_v[None], b_v[None]
        if target is not None:
            A_t, b_t = _target_rows(pos[None], target, p)
            A_v, b_v = np.concatenate([A_v, A_t], axis=1), np.concatenate([b_v, b_t], axis=1)
        ref, acc, phi = reference_step(self.navigation, p, ref, dt, goal[None], goal_vel[None], A_v, b_v)
        self._ref = ref
        return PlannerOutput(ref.pos_enu[0].copy(), ref.vel_enu[0].copy(), acc[0], float(p.yaw_enu),
                             float(phi[0]))


def _target_rows(pos: NDArray[np.float64], target: tuple[ArrayLike, ArrayLike, float],
                 p: PlannerParams, lag: tuple[NDArray[np.float64], float] | None = None,
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """One barrier row per vehicle keeping ``d2`` from the moving target (see ``FleetPlanner.step``).

    ``lag``: each vehicle's reference less its position (P, 3) m and the floor d2 (m) its inward
    part is added to; the row of vehicle i keeps ``max(d2, floor + max(0, −u_i · e_i))``, ``u_i``
    the unit vector from the target to the vehicle. None: ``d2`` for all.
    """
    tp, tv, d2 = np.asarray(target[0], float), np.asarray(target[1], float), float(target[2])
    if tp.shape != (3,) or tv.shape != (3,) or not (np.all(np.isfinite(tp)) and np.all(np.isfinite(tv))
                                                    and math.isfinite(d2) and d2 >= 0.0):
        raise ValueError(f"Planner.step: target must be finite (pos (3,), vel (3,), d2 >= 0); "
                         f"got {target!r}")
    d = pos - tp
    dist = np.linalg.norm(d, axis=1)
    keep = np.full(len(pos), d2)
    if lag is not None:
        inward = -np.einsum("kj,kj->k", d, lag[0]) / np.maximum(dist, 1e-300)
        keep = np.maximum(d2, lag[1] + np.maximum(inward, 0.0))
    near = (dist > 0.0) & (dist < keep + 5.0 * p.v_max / p.alpha_target)
    u = np.where(near[:, None], d / np.where(near, dist, 1.0)[:, None], 0.0)
    b = np.where(near, -p.alpha_target * (dist - keep) + u @ tv, -np.inf)
    return u[:, None, :], b[:, None]


def _compile(nav: NavigationFunction, p: PlannerParams) -> None:
    """One cycle of two dummy references, to build the compiled kernels at construction.

    The kernels of ``gcs.core.navigation`` and ``gcs.core.safety`` are built (or loaded from
    numba's cache) then, not in the first control cycle (a cold build takes seconds).
    """
    centre = (np.asarray(nav.world.workspace.min, float) + np.asarray(nav.world.workspace.max, float)) / 2
    x = centre + np.array([[0.0, 0.0, 0.0], [p.d1_m, 0.0, 0.0]])
    zero = np.zeros((2, 3))
    A, b = fleet_vehicle_rows(x, p.d1_m, p.alpha_vehicle, _neighbour_range(p), zero)
    reference_step(nav, p, ReferenceState(x, zero), 0.01, x[::-1], zero, A, b)


def _navigation(world: Scenario, p: PlannerParams) -> NavigationFunction:
    """The navigation function the parameters describe, for ``world``."""
    return NavigationFunction(world, p.kappa, p.lam, p.lam_sq, clearance_m=p.clearance_m,
                              floor_clearance_m=p.floor_clearance_m, squircle_s=p.squircle_s)


def _anchor(ref: ReferenceState | None, pos: NDArray[np.float64], vel: NDArray[np.float64],
            p: PlannerParams) -> ReferenceState:
    """References (P, 3), each restarted at its vehicle's measured state when missing or too far.

    A reference is too far when more than ``reanchor_m`` away; the restart velocity is capped
    at v_max.
    """
    speed = np.linalg.norm(vel, axis=-1, keepdims=True)
    start_vel = np.where(speed > p.v_max, vel * (p.v_max / np.maximum(speed, 1e-300)), vel)
    if ref is None:
        return ReferenceState(pos.copy(), start_vel)
    far = (np.linalg.norm(ref.pos_enu - pos, axis=-1) > p.reanchor_m)[:, None]
    return ReferenceState(np.where(far, pos, ref.pos_enu), np.where(far, start_vel, ref.vel_enu))


class FleetPlanner:
    """The planners of a whole team in one vectorised cycle.

    The same references, re-anchoring and set-points as one :class:`Planner` per vehicle, but
    the navigation function, the safety filter and the smoothing run once over the (P, 3)
    batch (:func:`reference_step` with :func:`gcs.core.safety.fleet_vehicle_rows`): cheaper than
    the per-vehicle loop from three vehicles on, and what lets fifty fit in a 10 ms cycle
    (bench/bench_navigation.py; docs/benchmarks.md).
    References are kept per vehicle id, so a team that changes keeps its members' references.
    """

    def __init__(self, world: Scenario, params: PlannerParams | None = None, *,
                 navigation: NavigationFunction | None = None) -> None:
        self.params = params if params is not None else PlannerParams()
        self.navigation = navigation if navigation is not None else _navigation(world, self.params)
        _compile(self.navigation, self.params)
        # Each vehicle's reference (3, 3): position, velocity, where it is heading (rows). Those of
        # the last batch stay in its one array (``_batch``: its ids and (P, 3, 3)) until another
        # batch comes, so that a team stepped tick after tick is not taken apart by id every tick.
        self._refs: dict[int, NDArray[np.float64]] = {}
        self._batch: tuple[tuple[int, ...], NDArray[np.float64]] | None = None

    def reset(self, ids: Sequence[int] | None = None) -> None:
        """Forget the references of ``ids`` (all when None); they restart from the measured state."""
        self._unbatch()
        for i in list(self._refs) if ids is None else ids:
            self._refs.pop(i, None)

    def _unbatch(self) -> None:
        if self._batch is not None:
            self._refs.update(zip(*self._batch, strict=True))
            self._batch = None

    def _stored(self, ids: tuple[int, ...]) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
        """Indices into ``ids`` of the members with a reference, and their references (k, 3, 3)."""
        if self._batch is not None and self._batch[0] == ids:
            return np.arange(len(ids)), self._batch[1]
        self._unbatch()
        known = [k for k, i in enumerate(ids) if i in self._refs]
        return np.array(known, dtype=np.intp), np.array([self._refs[ids[k]] for k in known]).reshape(-1, 3, 3)

    def step(self, dt: float, ids: Sequence[int], pos_enu: ArrayLike, vel_enu: ArrayLike,
             goal_enu: ArrayLike, goal_vel_enu: ArrayLike,
             others_pos_enu: ArrayLike | None = None,
             target: tuple[ArrayLike, ArrayLike, float] | None = None, *,
             goal_acc_enu: ArrayLike | None = None, d1_m: float | None = None,
             lag_floor_m: tuple[float, float] | None = None) -> list[PlannerOutput]:
        """Advance the references of vehicles ``ids`` by ``dt`` s; one set-point per id, in order.

        Parameters
        ----------
        dt : step, s, in (0, 1].
        ids : (P,) vehicle ids (e.g. sysids), unique.
        pos_enu, vel_enu : (P, 3) measured positions m and velocities m/s.
        goal_enu, goal_vel_enu : (P, 3) goals m and their velocities m/s.
        others_pos_enu : (M, 3) vehicles outside the batch to keep d1 from (not stepped), m.
        target : (pos_enu (3,) m, vel_enu (3,) m/s, d2 m), or None. Each vehicle keeps d2 from
            the target (eq. 3e) by one more barrier row, ``u · (v − v_t) ≥ −α_t (‖p − p_t‖ − d2)``,
            taken in full: the target does not give way. Goals (eq. 4c) are at least d2 from it,
            so the row holds at the goal.
        goal_acc_enu : (P, 3) the goals' accelerations, m/s², or None (zero; ``reference_step``).
        d1_m : separation (m) the vehicle rows keep this step instead of ``params.d1_m`` (a ground
            station passes d1 plus the tracking error its team has shown, ``gcs.core.safety``); None:
            ``params.d1_m``. Its neighbour range stays the one of ``params.d1_m`` or more.
        lag_floor_m : (d1, d2) in m, the separations the vehicles themselves must keep (eq. 3d,
            3e, without margins), or None. Each member's tracking lag ``ℓ_i`` (the distance from
            its measured position to its reference carried to the instant, at most ``reanchor_m``;
            0 for a member (re-)anchored at its vehicle) then widens the rows: the pair (i, j)
            keeps ``max(d1_m, d1 + ℓ_i + ℓ_j)`` and vehicle i keeps ``max(d2_target, d2 + ℓ_i^t)``
            from the target, ``ℓ_i^t`` the part of the lag towards the target (``gcs.core.safety``
            says why). A vehicle closes its lag whatever its reference does, so measured
            positions that far apart still leave d1 (d2) once the lags are closed; the margins
            ``d1_m − d1`` cover the errors a team has shown, the lags the one it has now.
            Vehicles outside the batch have none. None: ``d1_m`` and the target's d2 alone.

        Raises
        ------
        ValueError
            ``dt`` outside (0, 1], repeated ids, or non-finite / wrongly shaped arrays.
        """
        ok = isinstance(dt, numbers.Real) and not isinstance(dt, bool) and math.isfinite(dt)
        if not (ok and 0.0 < dt <= 1.0):
            raise ValueError(f"FleetPlanner.step: dt = {dt!r} s must be in (0, 1]")
        n = len(ids)
        if len(set(ids)) != n:
            raise ValueError(f"FleetPlanner.step: ids {list(ids)} repeat")
        arrays = {}
        extra = () if goal_acc_enu is None else (("goal_acc_enu", goal_acc_enu),)
        for name, value in (("pos_enu", pos_enu), ("vel_enu", vel_enu), ("goal_enu", goal_enu),
                            ("goal_vel_enu", goal_vel_enu), *extra):
            a = np.asarray(value, dtype=float)
            if a.shape != (n, 3) or not np.all(np.isfinite(a)):
                raise ValueError(f"FleetPlanner.step: {name} must be finite with shape ({n}, 3); "
                                 f"got shape {a.shape}")
            arrays[name] = a
        others = np.zeros((0, 3)) if others_pos_enu is None else np.asarray(others_pos_enu, float)
        others = others.reshape(-1, 3)
        if not np.all(np.isfinite(others)):
            raise ValueError("FleetPlanner.step: others_pos_enu must be finite")
        if d1_m is not None and not (isinstance(d1_m, numbers.Real) and math.isfinite(d1_m) and d1_m >= 0.0):
            raise ValueError(f"FleetPlanner.step: d1_m = {d1_m!r} must be a finite number >= 0")
        if lag_floor_m is not None and not (
                len(lag_floor_m) == 2 and all(isinstance(d, numbers.Real) and not isinstance(d, bool)
                                              and math.isfinite(d) and d >= 0.0 for d in lag_floor_m)):
            raise ValueError(f"FleetPlanner.step: lag_floor_m = {lag_floor_m!r} must be two finite "
                             "numbers >= 0")
        if n == 0:
            return []
        p = self.params
        sep = p.d1_m if d1_m is None else float(d1_m)
        pos, vel = arrays["pos_enu"], arrays["vel_enu"]
        ref = _anchor(None, pos, vel, p)
        # Where each reference is heading, r + tau a (the filter's last output, up to the a_max
        # clip); a reference (re-)anchored at its vehicle heads for the vehicle's velocity.
        heading = ref.vel_enu.copy()
        known, stored = self._stored(tuple(ids))
        lag_vec = np.zeros((n, 3))
        if known.size:
            # Members that have a reference within reanchor_m of their vehicle keep it; the
            # others (new, or left behind) start from their measured state.
            keep = np.linalg.norm(stored[:, 0] - pos[known], axis=1) <= p.reanchor_m
            known, stored = known[keep], stored[keep]
            ref.pos_enu[known], ref.vel_enu[known], heading[known] = stored[:, 0], stored[:, 1], stored[:, 2]
            if lag_floor_m is not None:
                # Each vehicle's lag: its reference (the last one carried to now along its velocity,
                # the instant ``pos`` is for) less its position, at most reanchor_m long. The
                # vehicle closes it whatever the filter asks of the reference.
                lag_vec[known] = stored[:, 0] + stored[:, 1] * dt - pos[known]
        lag = np.linalg.norm(lag_vec, axis=1)
        lag_vec *= (np.minimum(lag, p.reanchor_m) / np.maximum(lag, 1e-300))[:, None]
        lag = np.minimum(lag, p.reanchor_m)
        everyone = np.concatenate([pos, others])
        # Each neighbour's row in the frame of where its reference is heading: the frame of its
        # reference velocity itself lags its filter by tau, so a vehicle following a braking one
        # closed on it at (its deceleration) x tau. Vehicles outside the batch are taken as
        # holding still (and tracking them: no lag).
        frames = np.concatenate([heading, np.zeros_like(others)])
        floor_d1 = sep if lag_floor_m is None else float(lag_floor_m[0])
        reach = max(0.0, sep - p.d1_m, floor_d1 + 2.0 * float(lag.max(initial=0.0)) - p.d1_m)
        A_v, b_v = fleet_vehicle_rows(everyone, sep, p.alpha_vehicle, _neighbour_range(p) + reach, frames,
                                      lag_m=np.concatenate([lag, np.zeros(len(others))]), lag_base_m=floor_d1)
        A_v, b_v = (A_v[:n], b_v[:n]) if len(everyone) > 1 else (None, None)
        if target is not None:
            A_t, b_t = _target_rows(pos, target, p,
                                    None if lag_floor_m is None else (lag_vec, float(lag_floor_m[1])))
            A_v = A_t if A_v is None else np.concatenate([A_v, A_t], axis=1)
            b_v = b_t if b_v is None else np.concatenate([b_v, b_t], axis=1)
        # Where each reference is heading: ``v + tau a`` by the safety filter's output alone
        # (``_filtered``; the same when the goals have no acceleration). With the goal's
        # acceleration fed forward ``v + tau a`` ran ``tau a_g`` ahead of the filter's output, and a
        # member closing on a turning neighbour was held to that prediction (lockstep: the top
        # detector of a circling formation 9 cm off its goal).
        heading_out = np.empty((n, 3))
        ref, acc, phi = reference_step(self.navigation, p, ref, dt, arrays["goal_enu"],
                                       arrays["goal_vel_enu"], A_v, b_v, arrays.get("goal_acc_enu"),
                                       _filtered=heading_out)
        # A fresh array: the stored references and the set-points share no memory.
        self._batch = (tuple(ids), np.stack([ref.pos_enu, ref.vel_enu, heading_out], axis=1))
        yaw = float(p.yaw_enu)
        return [PlannerOutput(x_k, v_k, a_k, yaw, phi_k)
                for x_k, v_k, a_k, phi_k in zip(ref.pos_enu, ref.vel_enu, acc, phi.tolist(), strict=True)]


def rotate_z(vectors: ArrayLike, angle_rad: float) -> NDArray[np.float64]:
    """``vectors`` (..., 3) turned by ``angle_rad`` (rad, counter-clockwise seen from above) about +z, ENU."""
    v = np.asarray(vectors, dtype=float)
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    out = v.copy()
    out[..., 0] = c * v[..., 0] - s * v[..., 1]
    out[..., 1] = s * v[..., 0] + c * v[..., 1]
    return out


class TargetState(msgspec.Struct, frozen=True):
    """The target as the formation and the planners take it (``TargetEstimate.state``), ENU.

    Attributes
    ----------
    pos_enu : ndarray (3,)
        Position carried to the instant asked for, m.
    vel_enu : ndarray (3,)
        Velocity, m/s.
    acc_enu : ndarray (3,)
        Acceleration of a turn at constant speed, ``ω e_z × v``, m/s².
    heading_rad : float
        Change of the course over ground since the first sample, rad counter-clockwise,
        accumulated without wrapping (a circle adds 2π), frozen while the target is slower than
        the estimate's ``min_speed_m_s``.
    turn_rate_rad_s : float
        dψ/dt, rad/s, low-passed.
    frame_heading_rad : float
        The heading a formation held in the target's frame turns with: ``heading_rad`` through a
        first-order lag of ``frame_tau_s``, rad.
    frame_turn_rate_rad_s : float
        Its rate (its change over the last sample), rad/s: continuous where the target's turn
        rate steps.
    """

    pos_enu: NDArray[np.float64]
    vel_enu: NDArray[np.float64]
    acc_enu: NDArray[np.float64]
    heading_rad: float
    turn_rate_rad_s: float
    frame_heading_rad: float = 0.0
    frame_turn_rate_rad_s: float = 0.0


class TargetEstimate:
    """The target's track smoothed for the goals, with its heading and turn rate (beyond the paper).

    The goals are the target plus the formation's offsets, so noise on the track's position is
    noise on every goal: at 100 Hz the campaigns' 0.05 m of track noise moved each goal some 7 cm
    from tick to tick, the erf gain of eq. (8) turned that into velocity steps and the velocity
    smoothing into acceleration set-points of about 1 m/s² rms, which the vehicles' attitude
    cannot follow (lockstep: a tracking error of 2.3 cm median against 1.3 cm without the noise;
    docs/benchmarks.md). Each sample here is predicted with the track's own velocity and then
    corrected, ``p ← p + v Δt``, ``p ← p + (1 − e^{−Δt/τ}) (z − p)`` (an alpha filter on the
    position; the velocity is taken as the tracker gives it): without lag for a target whose
    velocity the tracker knows, and the position noise cut by about ``sqrt(Δt / 2τ)``.

    Parameters
    ----------
    tau_s : float
        Time constant τ of the position correction, s (>= 0; 0 takes each sample as it is).
    turn_tau_s : float
        Time constant of the turn rate's low-pass, s (> 0).
    min_speed_m_s : float
        Below this speed the heading is frozen and the turn rate decays (the course of a slow
        target is noise), m/s (> 0).
    max_extrapolation_s : float
        The state is carried at most this far past the last sample, s (a stale track).
    reset_m : float
        A sample this far (m) from the prediction restarts the estimate there (a new track).
    frame_tau_s : float
        Lag (s, > 0) of the formation's frame behind the target's course. A formation turning
        with the course itself got the target's turn-rate steps as steps of its outer members'
        goal velocities (ω × o: 1.6 m/s at 1.5 m when the paper's target goes from -0.43 to
        0.65 rad/s), and its members 0.2-0.3 m off their goals (lockstep).
    """

    def __init__(self, tau_s: float = 0.3, *, turn_tau_s: float = 0.3, min_speed_m_s: float = 0.3,
                 max_extrapolation_s: float = 0.5, reset_m: float = 2.0, frame_tau_s: float = 1.0) -> None:
        for name, value, ok in (("tau_s", tau_s, tau_s >= 0.0), ("turn_tau_s", turn_tau_s, turn_tau_s > 0.0),
                                ("frame_tau_s", frame_tau_s, frame_tau_s > 0.0),
                                ("min_speed_m_s", min_speed_m_s, min_speed_m_s > 0.0),
                                ("max_extrapolation_s", max_extrapolation_s, max_extrapolation_s >= 0.0),
                                ("reset_m", reset_m, reset_m > 0.0)):
            if not (isinstance(value, numbers.Real) and math.isfinite(value) and ok):
                raise ValueError(f"TargetEstimate: {name} = {value!r} is out of range")
        self.tau_s, self.turn_tau_s = float(tau_s), float(turn_tau_s)
        self.min_speed_m_s = float(min_speed_m_s)
        self.max_extrapolation_s, self.reset_m = float(max_extrapolation_s), float(reset_m)
        self.frame_tau_s = float(frame_tau_s)
        self._frame = 0.0
        self._frame_rate = 0.0
        self._t: float | None = None
        self._pos = np.zeros(3)
        self._vel = np.zeros(3)
        self._course: float | None = None
        self._heading = 0.0
        self._turn = 0.0

    @property
    def ready(self) -> bool:
        """Whether a sample has come."""
        return self._t is not None

    def update(self, t: float, pos_enu: ArrayLike, vel_enu: ArrayLike) -> None:
        """One track sample at ``t`` (s): position m and velocity m/s, ENU.

        Samples older than the last one and non-finite ones are ignored.
        """
        z = np.asarray(pos_enu, dtype=float).reshape(3)
        v = np.asarray(vel_enu, dtype=float).reshape(3)
        if not (math.isfinite(t) and np.all(np.isfinite(z)) and np.all(np.isfinite(v))):
            return
        if self._t is None or t <= self._t:
            if self._t is None:
                self._t, self._pos, self._vel = float(t), z.copy(), v.copy()
                self._course = self._course_of(v)
            return
        dt = t - self._t
        pred = self._pos + self._vel * dt
        if float(np.linalg.norm(z - pred)) > self.reset_m or self.tau_s == 0.0:
            self._pos = z.copy()
        else:
            self._pos = pred + (1.0 - math.exp(-dt / self.tau_s)) * (z - pred)
        course = self._course_of(v)
        rate = 0.0
        if course is not None and self._course is not None:
            turn = (course - self._course + math.pi) % (2.0 * math.pi) - math.pi
            self._heading += turn
            rate = turn / dt
        self._turn += (1.0 - math.exp(-dt / self.turn_tau_s)) * (rate - self._turn)
        step = (1.0 - math.exp(-dt / self.frame_tau_s)) * (self._heading - self._frame)
        self._frame += step
        self._frame_rate = step / dt
        if course is not None:
            self._course = course
        self._t, self._vel = float(t), v.copy()

    def _course_of(self, v: NDArray[np.float64]) -> float | None:
        return math.atan2(v[1], v[0]) if math.hypot(v[0], v[1]) >= self.min_speed_m_s else None

    def state(self, t: float) -> TargetState | None:
        """The target at ``t`` (s), carried forward from the last sample; None before any."""
        if self._t is None:
            return None
        ahead = min(max(t - self._t, 0.0), self.max_extrapolation_s)
        w = self._turn
        acc = np.array([-w * self._vel[1], w * self._vel[0], 0.0])
        w_frame = self._frame_rate
        return TargetState(self._pos + self._vel * ahead, self._vel.copy(), acc,
                           self._heading + w * ahead, w, self._frame + w_frame * ahead, w_frame)


def formation_goals(target: TargetState, offsets_enu: ArrayLike, turn_rate_rad_s: float,
                    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Goals of offsets turning about the target at ``turn_rate_rad_s``: positions, velocities, accelerations.

    ``g_i = x_t + o_i``, ``ġ_i = v_t + ω e_z × o_i``, ``g̈_i = a_t + ω e_z × (ω e_z × o_i)`` (ENU; m,
    m/s, m/s²; ``offsets_enu`` (N, 3) m as they are now, ω in rad/s: the target's turn rate for a
    formation held in the target's frame, 0 for one fixed in ENU). The angular acceleration is
    left out (the turn rate's changes are steps of the target's own).
    """
    o = np.asarray(offsets_enu, dtype=float).reshape(-1, 3)
    w = float(turn_rate_rad_s)
    spin = np.column_stack([-w * o[:, 1], w * o[:, 0], np.zeros(len(o))])
    return (target.pos_enu + o, target.vel_enu + spin,
            target.acc_enu + np.column_stack([-w * spin[:, 1], w * spin[:, 0], np.zeros(len(o))]))

