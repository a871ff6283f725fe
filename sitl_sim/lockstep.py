"""Lockstep simulation: N quadrotors, the target and the detectors on one simulated clock.

No sockets and no wall clock: ``LockstepSim.step(dt)`` advances the true state by
``dt`` simulated seconds. Each physics step (``physics_hz``, RK4, ``sitl_sim.dynamics``)
integrates all N vehicles at once; every ``physics_hz / control_hz`` steps the onboard
geometric controller (eq. 10, ``sitl_sim.controller``) recomputes thrust and moments
from the held setpoints (``set_setpoints``), or its attitude loop alone those of vehicles
given an attitude or body rates and a collective thrust (``set_attitude_setpoints``).
Detector counts (eq. 1) are integrated at physics rate and closed into batches at
``batch_hz``; each rotor makes the share ``set_rotor_effectiveness`` gives it of the thrust
the mixer commands (1 healthy: injected motor failures, which the controller is not told
of); vehicle–obstacle and geofence contacts are checked at ``contact_hz`` (an obstacle
contact is reported when it starts and, with its deepest penetration sampled at that rate,
when it ends) and hard touch-downs at physics rate.

The physics and control steps, the contact checks and the setpoint bookkeeping run in
compiled loops (``sitl_sim.kernels``, the same code behind ``QuadDynamics`` and
``GeometricController``): one ``step(dt)`` is one compiled call, and Python takes over
only where a count batch closes (the Poisson draws) or a contact is reported.

ENU world, FLU body, SI throughout. Tests, benchmarks and Monte-Carlo runs use this
directly; ``sitl_sim.node`` runs it against the wall clock behind MAVLink endpoints.

Clocks: one. A vehicle's time since boot, its Unix clock and the tracker's clock are
all the simulated time (Unix minus boot is 0), so the count batches' ``t0``/``t1``
and the target track's ``t`` are simulated seconds and need no mapping to the ground
station's clock. ``sitl_sim.node`` gives the vehicles a Unix clock of their own.

Setpoint derivatives. The controller feeds forward the reference jerk and snap (for
the commanded body rate Ω_d and its derivative, eq. 10) and the yaw acceleration.
``set_setpoints`` takes jerk and snap explicitly (``jerk_enu``/``snap_enu``, for
references known in closed form); when they are not given they are zero, as over
MAVLink (SET_POSITION_TARGET_LOCAL_NED carries neither and PX4 feeds neither forward).
The yaw acceleration is always zero. Differencing them from a setpoint stream instead
turns every acceleration step of a planner into a moment the rotors cannot make.
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from protocol.topics import CountBatch, TargetTrack
from protocol.world import MIN_SPAWN_SEPARATION_M, Box, Cylinder, Obstacle, Scenario, Sphere
from sitl_sim import kernels
from sitl_sim.airframe import Airframe, load_airframe
from sitl_sim.detectors import DetectorBank, DetectorModel, snr_mu
from sitl_sim.dynamics import QuadDynamics, make_state, yaw_of
from sitl_sim.target import TargetPath

__all__ = ["Contact", "DetectorModel", "LockstepSim", "ObstacleField", "SimConfig", "resolve_spawns"]

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

_GRID_SPACING_M = 1.6
_GRID_MARGIN_M = 0.7
_CONTACT_HYSTERESIS_M = 0.05
_LANDED_SPEED_M_S = 0.1
_LANDED_THRUST_FRACTION = 0.95
# the attitude and body-rate part of a reference row (sitl_sim.kernels)
_REF_KIND, _REF_Q, _REF_W, _REF_THRUST = 18, 19, 23, 26
_KIND_ATTITUDE, _KIND_RATES = 1.0, 2.0


def _setpoint_array(a: ArrayLike | None, name: str, like: FloatArray) -> FloatArray:
    """``a`` broadcast to the shape of ``like`` as a C-ordered float array (``like`` itself when None)."""
    if a is None:
        return like
    shape = like.shape
    if (isinstance(a, np.ndarray) and a.shape == shape and a.dtype == np.float64 and a.flags.c_contiguous
            and a.flags.writeable):
        return a
    v = np.empty(shape)
    try:
        v[...] = a
    except (ValueError, TypeError):
        raise ValueError(f"{name}: shape {np.shape(a)} does not fit {shape}") from None
    return v


@functools.cache
def _firefly() -> Airframe:
    return load_airframe("firefly")


@dataclass(frozen=True)
class Contact:
    """A contact event: vehicle ``sysid`` touched an obstacle, left the geofence or hit the ground hard.

    t: simulated s. pos_enu: m, where the vehicle was at ``t``. kind:

    - ``"obstacle"``: the body (``body_radius_m`` about the position) entered an obstacle;
      ``depth_m`` is how far inside it was at first touch;
    - ``"obstacle_left"``: that contact ended (the body 5 cm clear again); ``depth_m`` is the
      deepest penetration over the whole contact, the number that says whether a real
      vehicle would have crashed, and ``detail`` gives the obstacle and the contact's duration;
    - ``"geofence"``: the vehicle left the workspace; ``"ground_hard"``: it touched down faster
      than ``SimConfig.hard_landing_m_s``. ``depth_m`` is 0 for both.
    """

    t: float
    sysid: int
    kind: str
    pos_enu: tuple[float, float, float]
    detail: str
    depth_m: float = 0.0


@dataclass(frozen=True)
class SimConfig:
    """Everything a ``LockstepSim`` needs; validated on construction (``ValueError`` naming the field).

    ``spawns_enu`` None: the scenario's spawn points, extended by a deterministic grid
    (>= 1.5 m apart, clear of obstacles) when N exceeds them. ``contact_hz`` is how
    often obstacle/geofence contact is checked; a touch-down faster than
    ``hard_landing_m_s`` is a ``ground_hard`` contact. ``target_t0_s`` shifts the target's
    path time, so that processes started at different moments share one target.
    """

    n_vehicles: int
    scenario: Scenario
    airframe: Airframe = field(default_factory=_firefly)
    detector: DetectorModel = field(default_factory=DetectorModel)
    physics_hz: float = 500.0
    control_hz: float = 250.0
    seed: int = 0
    first_sysid: int = 1
    spawns_enu: tuple[tuple[float, float, float], ...] | None = None
    contact_hz: float = 50.0
    hard_landing_m_s: float = 1.5
    target_t0_s: float = 0.0
    """Time (s) the target has already travelled along its path when the simulation starts."""

    def __post_init__(self) -> None:
        def fail(key: str, rule: str) -> None:
            raise ValueError(f"SimConfig.{key} = {getattr(self, key)!r}: {rule}")

        if not isinstance(self.n_vehicles, int) or self.n_vehicles < 1:
            fail("n_vehicles", "must be an int >= 1")
        last = self.first_sysid + self.n_vehicles - 1
        if not isinstance(self.first_sysid, int) or self.first_sysid < 1 or last > 255:
            fail("first_sysid", f"sysids first_sysid .. {last} must lie in 1..255")
        if not (math.isfinite(self.physics_hz) and self.physics_hz >= 500.0):
            fail("physics_hz", "must be >= 500 Hz")
        if not (math.isfinite(self.control_hz) and 250.0 <= self.control_hz <= self.physics_hz):
            fail("control_hz", "must be >= 250 Hz and <= physics_hz")
        for key, hz in (("control_hz", self.control_hz), ("detector.batch_hz", self.detector.batch_hz)):
            ratio = self.physics_hz / hz
            if abs(ratio - round(ratio)) > 1e-9 * ratio:
                raise ValueError(f"SimConfig.{key} = {hz!r}: physics_hz ({self.physics_hz}) must be a "
                                 "whole multiple of it")
        if not (math.isfinite(self.contact_hz) and 0 < self.contact_hz <= self.physics_hz):
            fail("contact_hz", "must be in (0, physics_hz]")
        if not (math.isfinite(self.target_t0_s) and self.target_t0_s >= 0):
            fail("target_t0_s", "must be finite and >= 0")
        if not (math.isfinite(self.hard_landing_m_s) and self.hard_landing_m_s > 0):
            fail("hard_landing_m_s", "must be finite and > 0")


def resolve_spawns(scenario: Scenario, n: int, spawns_enu: ArrayLike | None = None,
                   clearance_m: float = 0.35) -> FloatArray:
    """Spawn points (n, 3) ENU m: given ones validated, or the scenario's extended by a grid.

    The grid has 1.6 m spacing, keeps 0.7 m inside the geofence and ``clearance_m``
    + 0.3 m from every obstacle, and is taken nearest-first to the scenario's spawn
    centroid (the workspace centre when there are none), ties broken by x then y, so
    the same scenario and n always give the same points. Raises ``ValueError`` when
    the points break a rule or the world has no room for n vehicles.
    """
    ws = scenario.workspace
    if spawns_enu is not None:
        pts = np.asarray(spawns_enu, dtype=float)
        if pts.shape != (n, 3) or not np.all(np.isfinite(pts)):
            raise ValueError(f"spawns_enu: need {n} finite (x, y, z) points, got shape {pts.shape}")
        for i, p in enumerate(pts):
            if not ws.contains(p):
                raise ValueError(f"spawns_enu[{i}] = {p.tolist()}: outside the workspace {ws.min}..{ws.max}")
            if scenario.obstacle_distance(p) <= 0.0:
                raise ValueError(f"spawns_enu[{i}] = {p.tolist()}: inside an obstacle")
        d = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.eye(n) * 1e9
        if n > 1 and d.min() < MIN_SPAWN_SEPARATION_M - 1e-9:
            i, j = np.unravel_index(np.argmin(d), d.shape)
            raise ValueError(f"spawns_enu[{i}] and [{j}] are {d[i, j]:.2f} m apart; need at least "
                             f"{MIN_SPAWN_SEPARATION_M} m")
        return pts
    given = [np.asarray(s, dtype=float) for s in scenario.spawns[:n]]
    if len(given) == n:
        return np.array(given).reshape(n, 3)
    lo = np.asarray(ws.min[:2]) + _GRID_MARGIN_M
    hi = np.asarray(ws.max[:2]) - _GRID_MARGIN_M
    xs = np.arange(lo[0], hi[0] + 1e-9, _GRID_SPACING_M)
    ys = np.arange(lo[1], hi[1] + 1e-9, _GRID_SPACING_M)
    centre = (np.mean(given, axis=0) if given else
              np.array([(ws.min[0] + ws.max[0]) / 2, (ws.min[1] + ws.max[1]) / 2, 0.0]))
    # A window of the grid about the centre, doubled until the nearest-first choice ends
    # inside the disc it surely holds: the same points as from the whole grid, without
    # building the whole grid of a kilometre-sized world.
    half = _GRID_SPACING_M * (math.isqrt(n) + 3)
    while True:
        wx = xs[np.abs(xs - centre[0]) <= half]
        wy = ys[np.abs(ys - centre[1]) <= half]
        whole = len(wx) == len(xs) and len(wy) == len(ys)
        chosen, reach = _grid_choice(scenario, given, n, wx, wy, centre, clearance_m)
        if whole or (len(chosen) == n and reach <= half):
            break
        half *= 2.0
    if len(chosen) < n:
        raise ValueError(f"scenario {scenario.name!r} has room for only {len(chosen)} vehicles "
                         f"{MIN_SPAWN_SEPARATION_M} m apart, not {n}")
    return np.array(chosen)


def _grid_choice(scenario: Scenario, given: list[FloatArray], n: int, xs: FloatArray, ys: FloatArray,
                 centre: FloatArray, clearance_m: float) -> tuple[list[FloatArray], float]:
    """``given`` extended nearest-first to ``centre`` from the grid ``xs`` x ``ys`` (ENU m).

    Returns the points (at most n) and the largest centre distance of a grid point taken
    (0 when none was).
    """
    ws = scenario.workspace
    chosen = list(given)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    cand = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, max(ws.min[2], 0.0))], axis=1)
    clear = np.full(len(cand), np.inf)
    for z in (0.1, 0.5, 1.5):
        clear = np.minimum(clear, scenario.obstacle_distance(cand + np.array([0.0, 0.0, z])))
    cand = cand[clear > clearance_m + 0.3]
    dist = np.round(np.linalg.norm(cand[:, :2] - centre[:2], axis=1), 9)
    order = np.lexsort((cand[:, 1], cand[:, 0], dist))
    reach = 0.0
    for j in order:
        if len(chosen) == n:
            break
        c = cand[j]
        if all(np.linalg.norm(c - p) >= MIN_SPAWN_SEPARATION_M for p in chosen):
            chosen.append(c)
            reach = float(dist[j])
    return chosen, reach


class ObstacleField:
    """Signed distances from N points to K obstacles at once, (N, K) m (< 0 inside).

    The same distances as ``protocol.world.signed_distance``, evaluated for every
    obstacle in a few whole-array operations (the contact check runs at ``contact_hz``).
    Boxes and vertical cylinders are the box-SDF of their half-extents; spheres the
    distance to the centre minus the radius. Columns follow the scenario's order.
    """

    def __init__(self, obstacles: list[Obstacle]) -> None:
        self.obstacles = list(obstacles)
        rows = np.zeros((len(self.obstacles), kernels.OBSTACLE_DIM))
        for k, o in enumerate(self.obstacles):
            rows[k, 1:4] = o.center
            if isinstance(o, Box):
                rows[k, 4:7] = np.asarray(o.size, float) / 2
            elif isinstance(o, Cylinder):
                rows[k, 0], rows[k, 4], rows[k, 5] = 1.0, o.radius, o.height / 2
            elif isinstance(o, Sphere):
                rows[k, 0], rows[k, 4] = 2.0, o.radius
            else:
                raise ValueError(f"obstacles[{k}]: unknown obstacle type {type(o).__name__}")
        self.rows = rows
        """(K, 7) the obstacles as ``sitl_sim.kernels`` reads them."""

    def distances(self, points: FloatArray) -> FloatArray:
        """(N, K) signed distances, m, from ``points`` (N, 3) ENU."""
        pts = kernels.carray(np.reshape(points, (-1, 3)))
        out = np.empty((len(pts), len(self.obstacles)))
        kernels.obstacle_distances(pts, self.rows, out)
        return out


class LockstepSim:
    """N vehicles, the target and the detectors, stepped on a simulated clock (see the module doc)."""

    def __init__(self, cfg: SimConfig) -> None:
        self.cfg = cfg
        n = self.n = cfg.n_vehicles
        self.sysids = np.arange(cfg.first_sysid, cfg.first_sysid + n)
        self._h = 1.0 / cfg.physics_hz
        self._ctrl_every = round(cfg.physics_hz / cfg.control_hz)
        self._batch_every = round(cfg.physics_hz / cfg.detector.batch_hz)
        self._contact_every = max(1, round(cfg.physics_hz / cfg.contact_hz))
        self._k = 0
        self._dyn = QuadDynamics(cfg.airframe)
        self._weight = cfg.airframe.weight_n
        # Vehicle k stands at spawn (first_sysid - 1 + k): single-vehicle processes run side by
        # side (``sitl-sim --vehicles 1 --sysid K``) take distinct spawn points.
        skip = 0 if cfg.spawns_enu is not None else cfg.first_sysid - 1
        self.spawns_enu = resolve_spawns(cfg.scenario, skip + n, cfg.spawns_enu,
                                         cfg.airframe.body_radius_m)[skip:]
        self._X = make_state(self.spawns_enu)
        self._rotor_cmd = np.zeros((n, 4))
        self._rotor_eff = np.ones((n, 4))
        self._armed = np.zeros(n, dtype=bool)
        self._acc = np.zeros((n, 3))
        self._on_ground = self.spawns_enu[:, 2] <= 0.0

        # the held setpoints, one reference row per vehicle (layout: sitl_sim.kernels)
        self._ref = np.zeros((n, kernels.REF_DIM))
        self._ref[:, 0:3] = self.spawns_enu
        self._sp_given = np.zeros(n, dtype=bool)
        self._sp_yaw_hold = np.zeros(n, dtype=bool)
        self._all_rows = np.arange(n)
        self._fill_cache: dict[int, tuple[FloatArray, FloatArray, FloatArray, FloatArray]] = {}

        det_seq, track_seq = np.random.SeedSequence(cfg.seed).spawn(2)
        self._track_rng = np.random.default_rng(track_seq)
        self._target = TargetPath(cfg.scenario.target)
        self._target_t0 = cfg.target_t0_s
        self._det = DetectorBank(self.sysids, cfg.detector, np.random.default_rng(det_seq))
        self._det.reset_rate(self._target_d2(0.0))
        self._pos_buf = np.empty((self._batch_every, n, 3))
        self._tgt_cache: tuple[int, FloatArray] = (0, np.empty((0, 2)))
        self._batches: list[CountBatch] = []
        self._contacts: list[Contact] = []
        self._in_obstacle = np.zeros(n, dtype=bool)
        self._deepest = np.zeros((n, 2))
        self._contact_t0 = np.zeros(n)
        self._outside = np.zeros(n, dtype=bool)
        self._events = np.zeros((n, kernels.EV_DIM))
        self._obstacles = ObstacleField(cfg.scenario.obstacles)
        self._ws_min = np.asarray(cfg.scenario.workspace.min, float)
        self._ws_max = np.asarray(cfg.scenario.workspace.max, float)
        self._ws = np.concatenate([self._ws_min, self._ws_max])
        # Compile (first process on a clean checkout) or load from the cache now, with zero work,
        # so that a networked node pays it before its links open rather than in its first tick.
        self.step(0.0)
        self.set_setpoints(self._ref[:0, 0:3].copy(), idx=self._all_rows[:0])

    # ------------------------------------------------------------------ state views

    def _view(self, a: FloatArray) -> FloatArray:
        v = a.view()
        v.flags.writeable = False
        return v

    @property
    def t(self) -> float:
        """Simulated seconds since start."""
        return self._k * self._h

    @property
    def pos_enu(self) -> FloatArray:
        """(N, 3) position, m."""
        return self._view(self._X[:, 0:3])

    @property
    def vel_enu(self) -> FloatArray:
        """(N, 3) velocity, m/s."""
        return self._view(self._X[:, 3:6])

    @property
    def acc_enu(self) -> FloatArray:
        """(N, 3) acceleration over the last physics step, m/s²."""
        return self._view(self._acc)

    @property
    def R_enu_flu(self) -> FloatArray:  # noqa: N802 (the pinned interface's name)
        """(N, 3, 3) attitude: body FLU to world ENU."""
        return self._view(self._X[:, 6:15].reshape(self.n, 3, 3))

    @property
    def omega_flu(self) -> FloatArray:
        """(N, 3) body rates, rad/s."""
        return self._view(self._X[:, 15:18])

    @property
    def yaw_enu(self) -> FloatArray:
        """(N,) heading of body x, rad, ENU (from east, counter-clockwise)."""
        return yaw_of(self.R_enu_flu)

    @property
    def thrust_n(self) -> FloatArray:
        """(N,) total rotor thrust now, N."""
        return self._dyn.wrench(self._X)[:, 0]

    @property
    def landed(self) -> NDArray[np.bool_]:
        """(N,) resting on the ground: z = 0, still, and thrust below 95 % of the weight (or disarmed)."""
        still = np.linalg.norm(self._X[:, 3:6], axis=1) < _LANDED_SPEED_M_S
        low = (self.thrust_n < _LANDED_THRUST_FRACTION * self._weight) | ~self._armed
        return self._on_ground & still & low

    @property
    def armed(self) -> NDArray[np.bool_]:
        """(N,) motors armed."""
        return self._view(self._armed)

    # ------------------------------------------------------------------ inputs

    def _rows(self, idx: object) -> NDArray[np.intp]:
        if idx is None:
            return np.arange(self.n)
        try:
            return np.atleast_1d(np.arange(self.n)[idx])  # type: ignore[index]
        except (IndexError, TypeError):
            raise ValueError(f"vehicle index {idx!r} does not select rows of {self.n} vehicles") from None

    def set_armed(self, idx: object, armed: bool) -> None:
        """Arm or disarm vehicles ``idx`` (index, indices, slice, mask or None for all).

        Disarmed vehicles produce zero thrust at once. Arming a vehicle that never got a
        setpoint makes it hold where it is.
        """
        rows = self._rows(idx)
        if armed:
            fresh = rows[~self._sp_given[rows]]
            self._ref[fresh, 0:3] = self._X[fresh, 0:3]
            self._ref[fresh, 15] = self.yaw_enu[fresh]
        else:
            self._rotor_cmd[rows] = 0.0
            self._X[np.ix_(rows, range(18, 22))] = 0.0
        self._armed[rows] = bool(armed)

    def set_rotor_effectiveness(self, idx: object, effectiveness: ArrayLike) -> None:
        """Set the share of its commanded thrust each rotor of vehicles ``idx`` makes (1 healthy, 0 stopped).

        ``effectiveness`` is (k, 4) or (4,) for all rows, in the airframe's rotor order
        (``sitl_sim.airframe``), each in [0, 1]. The controller and mixer are not told: a
        vehicle with a weak or stopped rotor flies on commands meant for a healthy one, as a
        real one does until its autopilot reacts. Raises ``ValueError`` for values outside
        [0, 1] (NaN included) or shapes that do not fit.
        """
        rows = self._rows(idx)
        try:
            eff = np.broadcast_to(np.asarray(effectiveness, dtype=float), (len(rows), 4))
        except (ValueError, TypeError):
            raise ValueError(f"effectiveness: shape {np.shape(effectiveness)} does not fit "
                             f"({len(rows)}, 4)") from None
        if not np.all((eff >= 0.0) & (eff <= 1.0)):
            raise ValueError(f"effectiveness {eff.tolist()}: each rotor's must lie in [0, 1]")
        self._rotor_eff[rows] = eff

    @property
    def rotor_effectiveness(self) -> FloatArray:
        """(N, 4) the share of its commanded thrust each rotor makes (``set_rotor_effectiveness``)."""
        return self._view(self._rotor_eff)

    def set_setpoints(self, pos_enu: ArrayLike | None, vel_enu: ArrayLike | None = None,
                      acc_enu: ArrayLike | None = None, yaw_enu: ArrayLike | None = None,
                      yaw_rate_enu: ArrayLike | None = None, idx: object = None,
                      jerk_enu: ArrayLike | None = None, snap_enu: ArrayLike | None = None) -> None:
        """Set the setpoints of vehicles ``idx`` (all when None); held until the next call.

        Parameters
        ----------
        pos_enu, vel_enu, acc_enu : (k, 3) m, m/s, m/s² ENU (or (3,) for all rows). NaN in a
            position component: that axis is velocity-controlled; NaN velocity: 0, except on
            an axis with a NaN position and an acceleration, which is acceleration-controlled
            (no velocity loop); NaN acceleration: no feed-forward. None: all NaN.
        yaw_enu : (k,) rad, ENU. NaN or None: hold the heading the vehicle had when the first
            of a run of NaN yaws arrived.
        yaw_rate_enu : (k,) rad/s about ENU up. NaN or None: 0.
        jerk_enu, snap_enu : (k, 3) optional reference derivatives (m/s³, m/s⁴), fed forward;
            None or NaN: 0 (module docstring).

        These rows fly the position path (eq. 10 in full), whatever ``set_attitude_setpoints``
        gave them before. Raises ``ValueError`` for infinite values or shapes that do not fit.
        """
        rows = self._all_rows if idx is None else np.ascontiguousarray(self._rows(idx))
        k = len(rows)
        nan3, zero3, nan1, zero1 = self._fills(k)
        args = (_setpoint_array(pos_enu, "pos_enu", nan3), _setpoint_array(vel_enu, "vel_enu", zero3),
                _setpoint_array(acc_enu, "acc_enu", zero3), _setpoint_array(yaw_enu, "yaw_enu", nan1),
                _setpoint_array(yaw_rate_enu, "yaw_rate_enu", zero1),
                _setpoint_array(jerk_enu, "jerk_enu", zero3), _setpoint_array(snap_enu, "snap_enu", zero3))
        bad = kernels.update_setpoints(self._ref, self._sp_yaw_hold, self._sp_given, rows, self._X, *args)
        if bad >= 0:
            names = ("pos_enu", "vel_enu", "acc_enu", "yaw_enu", "yaw_rate_enu", "jerk_enu", "snap_enu")
            raise ValueError(f"{names[bad]}: infinite values are not a setpoint")

    def set_attitude_setpoints(self, q_enu_flu: ArrayLike, rates_flu: ArrayLike, thrust_n: ArrayLike,
                               idx: object = None) -> None:
        """Fly vehicles ``idx`` (all when None) on the attitude loop alone; held until the next call.

        The position loop of eq. (10) is skipped for them (``sitl_sim.kernels._attitude_row``)
        until ``set_setpoints`` gives them a position-path setpoint again.

        Parameters
        ----------
        q_enu_flu : (k, 4) desired attitude (w, x, y, z; FLU body to ENU world), normalised
            here. A row of NaN: no attitude, the vehicle flies ``rates_flu``.
        rates_flu : (k, 3) rad/s, in the desired body frame: the feed-forward of an attitude,
            or the body rates flown without one. NaN: 0.
        thrust_n : (k,) collective thrust along body z, N (>= 0).

        Raises ``ValueError`` for a quaternion of zero length or with some but not all
        components NaN, infinite values, a negative or non-finite thrust, or shapes that do
        not fit.
        """
        rows = self._all_rows if idx is None else np.atleast_1d(self._rows(idx))
        k = len(rows)
        q = _setpoint_array(q_enu_flu, "q_enu_flu", np.empty((k, 4)))
        w = _setpoint_array(rates_flu, "rates_flu", np.empty((k, 3)))
        f = _setpoint_array(thrust_n, "thrust_n", np.empty(k))
        none = np.isnan(q).all(axis=1)
        norm = np.linalg.norm(np.where(none[:, None], 1.0, q), axis=1)
        if not (np.isfinite(norm).all() and (norm > 0.0).all()):
            raise ValueError("q_enu_flu: each row must be a finite quaternion of non-zero length, or NaN")
        if np.isinf(w).any():
            raise ValueError("rates_flu: infinite values are not a setpoint")
        if not (np.isfinite(f).all() and (f >= 0.0).all()):
            raise ValueError("thrust_n: must be finite and >= 0")
        ref = self._ref
        ref[rows, _REF_KIND] = np.where(none, _KIND_RATES, _KIND_ATTITUDE)
        ref[rows, _REF_Q:_REF_Q + 4] = np.where(none[:, None], (1.0, 0.0, 0.0, 0.0), q / norm[:, None])
        ref[rows, _REF_W:_REF_W + 3] = np.nan_to_num(w, nan=0.0)
        ref[rows, _REF_THRUST] = f
        self._sp_given[rows] = True

    def _fills(self, k: int) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """(k, 3) NaN, (k, 3) zero, (k,) NaN, (k,) zero arrays standing in for absent setpoints.

        Cached (the kernels only read them): the 100 Hz setpoint stream allocates nothing for them.
        """
        f = self._fill_cache.get(k)
        if f is None:
            f = (np.full((k, 3), np.nan), np.zeros((k, 3)), np.full(k, np.nan), np.zeros(k))
            self._fill_cache[k] = f
        return f

    def reset_state(self, idx: object, pos_enu: ArrayLike, vel_enu: ArrayLike | None = None,
                    R_enu_flu: ArrayLike | None = None, omega_flu: ArrayLike | None = None) -> None:
        """Put vehicles ``idx`` into a given true state (initial conditions for tests and Monte Carlo).

        Armed vehicles get rotor thrusts balancing their weight, disarmed ones none; the
        acceleration estimate is cleared. Positions must be finite and inside the workspace.
        """
        rows = self._rows(idx)
        k = len(rows)
        pos = np.broadcast_to(np.asarray(pos_enu, dtype=float), (k, 3))
        if not np.all(np.isfinite(pos)) or not all(self.cfg.scenario.workspace.contains(p) for p in pos):
            raise ValueError(f"reset_state: pos_enu {pos.tolist()} must be finite and inside the workspace")
        R = np.broadcast_to(np.eye(3) if R_enu_flu is None else np.asarray(R_enu_flu, float), (k, 3, 3))
        vel = None if vel_enu is None else np.broadcast_to(vel_enu, (k, 3))
        omega = None if omega_flu is None else np.broadcast_to(omega_flu, (k, 3))
        X = make_state(pos, vel_enu=vel, R_enu_flu=R, omega_flu=omega)
        X[:, 18:22] = np.where(self._armed[rows, None], self._weight / 4.0, 0.0)
        self._X[rows] = X
        self._acc[rows] = 0.0
        self._on_ground[rows] = X[:, 2] <= 0.0
        self._rotor_cmd[rows] = X[:, 18:22]

    # ------------------------------------------------------------------ stepping

    def step(self, dt: float) -> None:
        """Advance by ``dt`` simulated s, rounded to a whole number of physics steps.

        The physics steps run in compiled code (``sitl_sim.kernels.advance``); Python takes
        over only where a count batch closes or a contact happens.
        """
        if not (math.isfinite(dt) and dt >= 0):
            raise ValueError(f"step: dt = {dt!r} must be finite and >= 0")
        left = round(dt * self.cfg.physics_hz)
        # New arrays: views handed out before (pos_enu, ...) keep showing the state they showed.
        self._X = self._X.copy()
        self._acc = self._acc.copy()
        self._on_ground = self._on_ground.copy()
        af = self.cfg.airframe
        while True:
            done, event = kernels.advance(
                self._X, self._acc, self._on_ground, self._rotor_cmd, self._armed, self._ref,
                self._dyn.params, self._k, left, self._ctrl_every, self._batch_every, self._contact_every,
                self._h, self._pos_buf, self._obstacles.rows, af.body_radius_m, self._ws,
                _CONTACT_HYSTERESIS_M, self.cfg.hard_landing_m_s, self._in_obstacle, self._deepest,
                self._outside, self._events, self._rotor_eff)
            self._k += done
            left -= done
            if done and self._k % self._batch_every == 0:
                self._close_batch()
            if event:
                self._report_events()
            if left <= 0:
                break

    def _target_d2(self, t: float) -> FloatArray:
        tx, ty = self._target.position_xy(t + self._target_t0)
        p = self._X[:, 0:3] - (tx, ty, 0.0)
        return np.einsum("ij,ij->i", p, p)

    def _close_batch(self) -> None:
        # the detector trapezoid over the batch's true trajectory, sampled at every physics step
        k0 = self._k - self._batch_every
        d = self._pos_buf.copy()
        d[:, :, 0:2] -= self._target_xy(k0 + 1, self._batch_every)[:, None, :]
        self._det.accumulate_samples(np.einsum("kni,kni->kn", d, d), self._h)
        self._batches.extend(self._det.close_batch(k0 * self._h, self.t))

    def _target_xy(self, k: int, count: int) -> FloatArray:
        """Target (x, y) at the ends of physics steps k .. k + count - 1, (count, 2) m.

        Evaluated for a second of steps at a time (the path is a pure function of time).
        """
        k_first, xy = self._tgt_cache
        if not (k_first <= k and k + count <= k_first + len(xy)):
            k_first = k
            ks = k + np.arange(max(count, round(self.cfg.physics_hz)))
            xy = self._target.positions_xy(ks * self._h + self._target_t0)
            self._tgt_cache = (k_first, xy)
        return xy[k - k_first:k - k_first + count]

    def _report_events(self) -> None:
        ev = self._events
        for i in np.flatnonzero(ev[:, 0] > 0.0):
            self._contact(i, "ground_hard", f"touch-down at {ev[i, 0]:.2f} m/s "
                          f"(hard above {self.cfg.hard_landing_m_s} m/s)")
        for i in np.flatnonzero(ev[:, 4] >= 0.0):
            j = int(ev[i, 4])
            self._contact(i, "obstacle_left", f"{self._obstacle_name(j)}: left after "
                          f"{self.t - self._contact_t0[i]:.2f} s, deepest {ev[i, 5]:.3f} m inside",
                          depth_m=float(ev[i, 5]))
        for i in np.flatnonzero(ev[:, 1] >= 0.0):
            j = int(ev[i, 1])
            self._contact_t0[i] = self.t
            self._contact(i, "obstacle", f"{self._obstacle_name(j)}: body {ev[i, 2]:.3f} m inside",
                          depth_m=float(ev[i, 2]))
        for i in np.flatnonzero(ev[:, 3] > 0.0):
            lo, hi = tuple(self._ws_min.tolist()), tuple(self._ws_max.tolist())
            self._contact(i, "geofence", f"outside the workspace {lo}..{hi}")

    def _obstacle_name(self, j: int) -> str:
        o = self._obstacles.obstacles[j]
        return f"obstacles[{j}] ({type(o).__name__.lower()} at {list(o.center)})"

    def _contact(self, i: int, kind: str, detail: str, depth_m: float = 0.0) -> None:
        p = self._X[i, 0:3]
        c = Contact(t=self.t, sysid=int(self.sysids[i]), kind=kind,
                    pos_enu=(float(p[0]), float(p[1]), float(p[2])), detail=detail, depth_m=depth_m)
        log.warning("contact: vehicle %d %s at t=%.3f s, pos_enu=(%.2f, %.2f, %.2f): %s",
                    c.sysid, kind, c.t, *c.pos_enu, detail)
        self._contacts.append(c)

    # ------------------------------------------------------------------ outputs

    def target_state(self) -> tuple[FloatArray, FloatArray]:
        """True target position (3,) m and velocity (3,) m/s, ENU, at ``t`` (z = 0)."""
        return self._target.state(self.t + self._target_t0)

    def target_track(self, rng: np.random.Generator | None = None) -> TargetTrack:
        """The target track at ``t``, with the scenario's Gaussian noise on x and y."""
        pos, vel = self.target_state()
        g = self._track_rng if rng is None else rng
        spec = self.cfg.scenario.target
        if spec.noise_pos_m > 0:
            pos[:2] += g.normal(0.0, spec.noise_pos_m, 2)
        if spec.noise_vel_m_s > 0:
            vel[:2] += g.normal(0.0, spec.noise_vel_m_s, 2)
        return TargetTrack(t=self.t, pos_enu=tuple(map(float, pos)), vel_enu=tuple(map(float, vel)))

    def pop_count_batches(self) -> list[CountBatch]:
        """Count batches completed since the last call, in time order (t0/t1 in simulated s)."""
        out, self._batches = self._batches, []
        return out

    def pop_contacts(self) -> list[Contact]:
        """Contact events since the last call, in time order."""
        out, self._contacts = self._contacts, []
        return out

    def mu(self) -> FloatArray:
        """(N,) SNR μ_i = 1 + ν_i/β (eq. 2c) now; 1 everywhere with the source absent (cold)."""
        if not self.cfg.detector.hot:
            return np.ones(self.n)
        return snr_mu(self._target_d2(self.t), self.cfg.detector)
