r"""Detection-optimal formation around a moving target: the convex restriction QP of eq. (4).

Decision variables are the offsets :math:`o_i = x_i - x_t` (ENU, m) of the N vehicles from
the target. Each cycle solves

.. math::
    \min_o \sum_i w_i \|o_i\|^2 \quad (4a) \qquad\text{s.t.}\quad
    a_{ij}^T (o_i - o_j) \ge d_1\ (4b),\quad b_i^T o_i \ge d_2\ (4c),\quad o_{iz} \ge h\ (4d),

with unit directions :math:`a_{ij}, b_i` taken from the previous solution :math:`\hat o`
(:math:`a_{ij} = (\hat o_i - \hat o_j)/\|\cdot\|`, :math:`b_i = \hat o_i/\|\hat o_i\|`). Because
:math:`a^T v \le \|v\|` for a unit a, every QP-feasible point satisfies the true, non-convex
separation constraints (3d)(3e): the QP is a convex *restriction*. A feasible previous solution
is feasible for it, and any other linearisation point (distinct points off the target) becomes
feasible when scaled up and lifted, so it never becomes infeasible.

Weighting (the design of this module)
-------------------------------------
"The most sensitive sensor weighted higher" leaves the weights open, and fixed weights (the
authors' code used 0.8/0.1/0.1) land far from the nonlinear optimum once the altitude floor
binds. Here the weights are the gradient of the true objective, refreshed every solve:

.. math:: w_i = \frac{\partial \log \mathrm{PMD_{bound}}}{\partial \|o_i\|^2}\Big|_{\hat o}
          = \beta T\,(1 - \hat\mu_i^{\,p-1})\,\frac{\chi a}{\beta(2\chi + \|\hat o_i\|^2)^2} > 0,

from :func:`gcs.core.detection.log_pmd_gradient_sq_distance` (envelope theorem on (3b)), normalised
to max 1 (the minimiser does not depend on scale). Then (4a) is the first-order model of
:math:`\log\mathrm{PMD_{bound}}` in the squared distances, and its gradient
:math:`2 w_i o_i` equals the true gradient at :math:`\hat o`. At a fixed point of the cycle
(:math:`o = \hat o`) the linearised constraints have the true constraints' values and
gradients, so the QP's KKT conditions *are* the KKT conditions of the nonlinear problem (3)
with (4d): the formation converges to a stationary point of the nonlinear problem -- a
sequential convex programme that costs one warm QP per cycle. The detector closest to the
target gets the largest weight (the (mu - 1)^2 factor), which is the paper's structure made
quantitative. While the deadline is infeasible for the current formation the PMD bound is flat
at 1; the weights are then the gradient of the information deficit ``-log(alpha) - F(1)``.
The converged QP's PMD bound matches the nlopt optimum's (``gcs.core.reference``); the
comparison over team sizes, deadlines and floors is in docs/benchmarks.md.

First solution
--------------
With no previous solution the paper's QP had no directions and returned a poor triangle. Here
a deterministic greedy packing supplies them (:func:`initial_formation`): vehicle 0 at the
closest allowed point (``max(d2, h)`` straight above the target), then each next vehicle at the
closest candidate point (a fixed Fibonacci-sphere grid of directions times a geometric grid of
radii) that keeps ``d1`` from those already placed and above the floor; ties go either to the
candidate nearest the vehicles already placed (a compact patch) or to the first in grid order.
From each of the two packings the QP is iterated (sequential convex steps, at most
``cold_iterations``) until the formation stops moving, and the lower PMD bound wins (the
compact patch is the optimum's topology with a floor, where the plain order is not). Later
cycles do one warm-started step each; with ``prev_positions`` (a team change) one step from
those.

Degenerate geometry and failures
--------------------------------
A linearisation point whose vehicles coincide, or that puts a vehicle on the target, has no
direction; it is nudged deterministically towards the greedy packing until every direction is
defined. A solver failure (not solved, or a solution violating a constraint by more than
``1e-6`` m) returns the last feasible formation moved with the target and ``fallback=True``;
non-finite input does the same. ``solve`` never raises.

Obstacles
---------
The QP of the paper knows no obstacles, so around a target that passes close to one it puts
goals where no vehicle can go. With ``obstacles`` every goal :math:`x_t + o_i` keeps at least
:math:`c` = ``obstacle_clearance_m`` from every obstacle, by rows of the same kind as (4b)(4c).
For vehicle i let :math:`p_i` be the point of an obstacle K nearest to its linearisation point
:math:`q_i = x_t + \hat o_i` and :math:`n_i` the outward unit normal there; the row is

.. math:: n_i^T (x_t + o_i - p_i) \ge c \quad\Longleftrightarrow\quad
          n_i^T o_i \ge c + n_i^T (p_i - x_t).

It is a supporting half-space: K is convex and :math:`p_i` is the projection of :math:`q_i`
onto K (or, for :math:`q_i` on or inside K, a point of its nearest face with that face's
normal), so :math:`n_i^T (k - p_i) \le 0` for every :math:`k \in K`. For any y meeting the row
and any :math:`k \in K`, :math:`\|y - k\| \ge n_i^T (y - k) = n_i^T (y - p_i) + n_i^T (p_i - k)
\ge c`: every point allowed by the row is at least c from K, so the QP stays a restriction of
the true constraint. A linearisation point inside the clearance, or inside the obstacle, still
gives a direction (the nearest face's normal: the row pushes the goal out through that face).
Boxes and cylinders are treated as prisms without a bottom face (a convex superset, so still a
restriction), which keeps a goal from being pushed out underneath a solid standing on the
ground. Each vehicle has rows for its two nearest obstacles; one farther than
``obstacle_range_m`` from the linearisation point leaves its row inactive (lower bound -inf).
Two rows per vehicle keep the sparsity fixed, so obstacles change only values in the warm
workspace (``l`` every cycle, ``Ax`` when a normal moved). In the paper's world the boxes'
footprints are at least 5.0 m apart, so no point is within the clearance of two boxes, and two
rows cover the gaps between neighbours (with one, a goal sliding along one box into the other's
clearance would be caught only by the check below); the two rows are kept in obstacle order,
so a swap of nearest and second-nearest does not swap rows. A goal that still lands inside the clearance of
an obstacle it had no row for is re-linearised where it landed (at most four extra steps, else
fallback). The distance is 1-Lipschitz, so a goal that moved by less than the distance of its
nearest row-less obstacle at the linearisation point (minus c) is certified clear without
evaluating the distance again: the usual cycle costs one nearest-surface query.
The obstacle rows do not pass through the origin of offset space, so the scaling below does
not meet them: OSQP gets them tightened by 1 mm (more than its residual plus what the
scaling moves them), and the final check is against the untightened bound. When the
restriction is infeasible (for example a target inside an obstacle's clearance with a vehicle
linearised between it and the obstacle) the result is the last feasible formation moved with
the target, ``fallback=True`` and OSQP's status (which also says when that held formation
reaches into an obstacle's clearance). A formation that spans several boxes has a restricted
optimum that moves with the target, so each cycle is a new QP rather than a repeat of the last
one: the warm cycles among obstacles are solved by an active-set method (next section).

Two QP methods
--------------
OSQP (ADMM, a first-order method) repeats a QP that has not changed at almost no cost, which is
the steady state without obstacles. Among obstacles each cycle's QP is new, and ADMM then takes
hundreds of iterations where the active set of the last cycle is nearly the one of this cycle:
DAQP (a dual active-set method, exact to its tolerance) started from that set (``sense`` =
active at the lower bound for the rows whose multiplier was negative) needs one or two changes
of it. With ``active_set`` (a ground station's ``planner.formation_qp = "active-set"``) the warm
steps are DAQP's, on a dense copy of A (the rows' values placed through the CSC order), and the
cold solves stay OSQP's: the inexact ADMM iterates from the packings end at formations whose
PMD bound is as good as or better than the exact steps' (bench/bench_formation.py, second table,
measures both methods on the same path; figures in docs/benchmarks.md). A working set that no
longer fits (DAQP's cycling or overdetermined exit) is dropped and the step solved from none.
OSQP stays the default: the two methods' formations are equally good but not the same, and a
converging crowd flies the ones of the active set lower (docs/benchmarks.md, "Formation update").

Margins earned in flight
------------------------
A ground station that earns its tracking margins (``gcs.core.safety.TrackingBound``) moves d1,
d2 and the obstacle clearance a few millimetres at a time: ``set_distances`` changes the lower
bounds in the warm workspace, and the next warm step starts from the last solution, so the
goals move on continuously; the greedy packings are built again only when a cold solve needs
them.

The OSQP workspace is set up once (fixed sparsity) and updated in place each cycle:
``Px`` (weights), ``Ax`` (directions) -- only when they moved by more than ``refresh_tol``,
since any unit directions give a valid restriction and an unchanged matrix needs no
refactorisation -- and a warm start from the previous primal/dual solution. OSQP
meets constraints only to its tolerance; because (4b)-(4d) are homogeneous in the offsets, the
solution is scaled by ``max(l / Ax) >= 1`` afterwards, which satisfies every linearised -- and
hence every true -- constraint to rounding error, at a cost of O(eps) in the objective.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass
from typing import Protocol

import daqp
import numpy as np
import osqp
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from gcs.core.detection import DetectionModel, fast_bound
from protocol.world import Box, Cylinder, Obstacle, Sphere

__all__ = ["FormationResult", "FormationService", "FormationSolver", "SolvedFormation", "initial_formation"]

log = logging.getLogger(__name__)

_TOL_M = 1e-6
# OSQP adapts its step size rho every this many iterations. Its default (0) times the setup
# and adapts by the clock, so the same QP could give another formation on a busier machine
# (measured: a 10-vehicle goal set 1.445 m or 1.515 m apart); a fixed count keeps it repeatable.
_RHO_INTERVAL = 25
_DEGENERATE_M = 1e-6
_ON_SURFACE_M = 1e-9
_OBSTACLE_ROWS = 2
_OBSTACLE_MARGIN_M = 1e-3
_RELINEARISE = 4
_DEFAULT_RANGE_BEYOND_CLEARANCE_M = 2.0
# DAQP's working-set flags (its constants.h): a constraint active at its lower bound.
_DAQP_ACTIVE_LOWER = 1 | 2
_DAQP_INF = 1e30
_ACTIVE_DUAL = 1e-9
_DAQP_EXIT = {1: "solved", 2: "solved (soft)", -1: "primal infeasible", -2: "cycling", -3: "unbounded",
              -4: "maximum iterations reached", -5: "nonconvex", -6: "overdetermined working set"}
_UP = np.array([0.0, 0.0, 1.0])

_Converged = tuple[float, NDArray[np.float64], NDArray[np.float64], NDArray[np.float64] | None,
                   NDArray[np.float64] | None, float]
"""A packing iterated to convergence: log PMD bound, offsets, weights, solver primal and dual, p."""


@dataclass(frozen=True)
class FormationResult:
    """One formation update.

    Attributes
    ----------
    positions_enu : ndarray (N, 3)
        Goal positions, absolute ENU (m).
    offsets : ndarray (N, 3)
        Goals relative to the target, ENU (m).
    weights : ndarray (N,)
        Weights w_i of (4a) used in this solve (max 1).
    status : str
        ``"solved"``, or why the fallback was used.
    solve_ms : float
        Wall time of this update (ms).
    pmd_bound : float
        PMD bound of the formation held for the deadline (1 if infeasible).
    fallback : bool
        True when the result is the last feasible formation, not a new solution.
    d1_m, d2_m : float
        The separations (3d) and (3e) the formation was designed at (m): d1, d2 plus the
        tracking margins of the solve that made it (for a fallback, the held formation's).
    """

    positions_enu: NDArray[np.float64]
    offsets: NDArray[np.float64]
    weights: NDArray[np.float64]
    status: str
    solve_ms: float
    pmd_bound: float
    fallback: bool
    d1_m: float
    d2_m: float


def _fibonacci_directions(k: int) -> NDArray[np.float64]:
    """K unit vectors spread over the sphere, starting at +z (straight up), deterministic."""
    i = np.arange(k)
    z = 1.0 - 2.0 * i / (k - 1)
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def initial_formation(n: int, d1_m: float, d2_m: float, h_m: float | None,
                      compact: bool = True) -> NDArray[np.float64]:
    """Deterministic greedy packing of the N vehicles' offsets, shape (N, 3), ENU, m.

    One vehicle goes as close as allowed, then each next one at the closest candidate point
    keeping ``d1_m`` from the others (m, ENU); with ``compact``, ties go to the candidate nearest
    the vehicles placed after the first.

    Feasible for (3d), (3e) and the floor by construction (candidates are on a grid, so spacing
    is slightly above the minimum); used as the first linearisation point of the QP.
    """
    r0 = max(d2_m, h_m or 0.0, 1e-3)
    dirs = _fibonacci_directions(800)
    r_max = r0 + (d1_m + r0) * (2.0 + 1.5 * n ** (1 / 3))
    radii = r0 * 1.015 ** np.arange(int(math.log(r_max / r0) / math.log(1.015)) + 2)
    cand = (radii[:, None, None] * dirs[None, :, :]).reshape(-1, 3)
    if h_m is not None:
        cand = cand[cand[:, 2] >= h_m - 1e-12]
    radius = np.linalg.norm(cand, axis=1)
    out = np.zeros((n, 3))
    ok = np.ones(len(cand), dtype=bool)
    for i in range(n):
        idx = np.flatnonzero(ok)
        if idx.size == 0:
            # Candidate grid exhausted (very large N): extend straight up, which is always clear.
            out[i] = out[i - 1] + (0.0, 0.0, d1_m * 1.01)
            continue
        # Among the (near-)closest candidates take the one nearest the vehicles already placed
        # (after the first): the packing grows as one compact patch, the optimum's structure.
        near = idx[radius[idx] <= radius[idx[0]] * (1 + 1e-9)]
        if compact and i > 1:
            centre = out[1:i].mean(axis=0)
            near = near[[int(np.argmin(np.linalg.norm(cand[near] - centre, axis=1)))]]
        out[i] = cand[near[0]]
        ok &= np.einsum("ij,ij->i", cand - out[i], cand - out[i]) >= d1_m**2
    return out


def _outside_plus_inside(e: NDArray[np.float64]) -> NDArray[np.float64]:
    """Signed distance from per-axis excesses ``e`` (..., k) over a convex solid's extents."""
    out = np.maximum(e, 0.0)
    return np.sqrt(np.einsum("...k,...k->...", out, out)) + np.minimum(e.max(axis=-1), 0.0)


class _ObstacleGeometry:
    """The scenario's convex obstacles as arrays, for nearest-surface queries (ENU, m).

    Boxes and cylinders are taken as prisms without a bottom face (extended downwards without
    bound). That is a convex superset of each solid, so a point ``c`` clear of it is ``c`` clear
    of the solid too, and exact for the solids the scenario format describes (standing on the
    ground: nothing flies beneath them); it also keeps the bottom face from ever being offered as
    the way out of an obstacle.
    """

    def __init__(self, obstacles: Sequence[Obstacle]) -> None:
        boxes = [o for o in obstacles if isinstance(o, Box)]
        cyls = [o for o in obstacles if isinstance(o, Cylinder)]
        spheres = [o for o in obstacles if isinstance(o, Sphere)]
        self.box_c = np.array([o.center for o in boxes], dtype=float).reshape(-1, 3)
        self.box_h = np.array([o.size for o in boxes], dtype=float).reshape(-1, 3) / 2.0
        self.cyl_c = np.array([o.center for o in cyls], dtype=float).reshape(-1, 3)
        self.cyl_r = np.array([o.radius for o in cyls], dtype=float)
        self.cyl_h = np.array([o.height for o in cyls], dtype=float) / 2.0
        self.sph_c = np.array([o.center for o in spheres], dtype=float).reshape(-1, 3)
        self.sph_r = np.array([o.radius for o in spheres], dtype=float)
        self.count = len(boxes) + len(cyls) + len(spheres)
        self._kinds = [k for k, items in (("box", boxes), ("cylinder", cyls), ("sphere", spheres)) if items]

    def nearest(self, q: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Signed distance and outward unit normal of every obstacle to every point of ``q``.

        ``q`` is (N, 3), ENU, m; the distance is (N, M) in m and the normal (N, M, 3); the
        nearest surface point is ``q - dist * normal``.

        Outside an obstacle the normal points from its projection onto the solid to ``q`` (the
        gradient of the distance); on or inside the solid it is the nearest face's outward
        normal. Either way the obstacle lies in ``{y : n . (y - p) <= 0}`` (a supporting
        half-space at the surface point p).
        """
        parts = []
        if len(self.box_c):
            d = q[:, None, :] - self.box_c[None]
            sign = np.where(d >= 0.0, 1.0, -1.0)
            sign[..., 2] = 1.0  # no bottom face: the way out is up
            e = d * sign - self.box_h[None]
            parts.append((e, sign))
        if len(self.cyl_c):
            d = q[:, None, :] - self.cyl_c[None]
            r = np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2)
            # On the axis the radial direction is undefined; +x is as good as any (deterministic).
            off_axis = r > _ON_SURFACE_M
            safe_r = np.where(off_axis, r, 1.0)
            radial = np.stack([np.where(off_axis, d[..., 0] / safe_r, 1.0), d[..., 1] / safe_r], axis=-1)
            # Axis 0 is the radial direction, axis 1 up; expanded to 3D below.
            parts.append((np.stack([r - self.cyl_r[None], d[..., 2] - self.cyl_h[None]], axis=-1), radial))
        if len(self.sph_c):
            d = q[:, None, :] - self.sph_c[None]
            r = np.sqrt(np.einsum("nmk,nmk->nm", d, d))
            # At the centre every direction is a way out; up is deterministic.
            off_centre = r > _ON_SURFACE_M
            normal = np.where(off_centre[..., None], d / np.where(off_centre, r, 1.0)[..., None], _UP)
            parts.append((r - self.sph_r[None], normal))
        dists, normals = [], []
        for kind, (e, aux) in zip(self._kinds, parts, strict=True):
            if kind == "sphere":
                dists.append(e)
                normals.append(aux)
                continue
            pos = np.maximum(e, 0.0)
            out = np.sqrt(np.einsum("...k,...k->...", pos, pos))
            inside = out < _ON_SURFACE_M
            # Inside: the face of the largest (least negative) excess; outside: the gradient.
            face = e == e.max(axis=-1, keepdims=True)
            face &= np.cumsum(face, axis=-1) == 1  # ties: the first axis, deterministic
            g = np.where(inside[..., None], face.astype(float), pos / np.where(inside, 1.0, out)[..., None])
            if kind == "box":
                normals.append(g * aux)
            else:
                normals.append(np.concatenate([g[..., :1] * aux, g[..., 1:]], axis=-1))
            dists.append(out + np.minimum(e.max(axis=-1), 0.0))
        return np.concatenate(dists, axis=1), np.concatenate(normals, axis=1)

    def distance(self, q: NDArray[np.float64]) -> NDArray[np.float64]:
        """Signed distance (N, M) of every point of ``q`` (N, 3) ENU m to every obstacle (m)."""
        parts = []
        if len(self.box_c):
            d = q[:, None, :] - self.box_c[None]
            e = np.abs(d)
            e[..., 2] = d[..., 2]  # no bottom face
            e -= self.box_h[None]
            parts.append(_outside_plus_inside(e))
        if len(self.cyl_c):
            d = q[:, None, :] - self.cyl_c[None]
            e = np.stack([np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2) - self.cyl_r[None],
                          d[..., 2] - self.cyl_h[None]], axis=-1)
            parts.append(_outside_plus_inside(e))
        if len(self.sph_c):
            d = q[:, None, :] - self.sph_c[None]
            parts.append(np.sqrt(np.einsum("nmk,nmk->nm", d, d)) - self.sph_r[None])
        return np.concatenate(parts, axis=1)


class FormationSolver:
    """Eq. (4) solved each cycle with a warm OSQP workspace or, among obstacles, DAQP (module docstring).

    Parameters
    ----------
    n : int
        Number of vehicles (>= 1).
    d1_m : float
        Minimum vehicle-vehicle distance (m), >= 0 (4b).
    d2_m : float
        Minimum vehicle-target distance (m), > 0 (4c).
    h_m : float or None
        Minimum height above the target (m) (4d); None for no floor.
    model : DetectionModel
        Detector/source model for the weights and the PMD bound.
    deadline_s : float
        Decision deadline T (s) the formation is optimised for, > 0.
    cold_iterations : int
        Sequential QP steps of the first solve (and after ``reset``).
    polish : bool
        OSQP solution polishing (active-set refinement). Off by default: feasibility does not
        need it (see the scaling step), and it costs more than the solve in steady state.
    eps : float
        OSQP absolute and relative tolerance.
    refresh_tol : float
        Directions (and relative weights) that changed by less than this since they were last
        pushed to OSQP are not pushed again (no refactorisation); 0 pushes every cycle.
    max_iter : int
        OSQP iteration limit per solve; reaching it counts as a solver failure (fallback).
    obstacles : sequence of protocol.world.Obstacle
        Convex obstacles (Box, Cylinder, Sphere; ENU m, boxes and cylinders standing on the
        ground) every goal keeps ``obstacle_clearance_m`` from (see "Obstacles" in the module
        docstring). Empty: eq. (4) exactly as without obstacles.
    obstacle_clearance_m : float
        Smallest distance (m) from any goal to any obstacle's surface, >= 0.
    obstacle_range_m : float or None
        An obstacle farther than this (m) from a vehicle's linearisation point leaves its row
        inactive; None is ``obstacle_clearance_m + 2`` m. Must be >= ``obstacle_clearance_m``.
    active_set : bool
        Solve the warm steps with DAQP, a dual active-set method started from the last step's
        active set, instead of OSQP (see "Two QP methods" in the module docstring); worth it
        among obstacles.
    """

    def __init__(self, n: int, d1_m: float, d2_m: float, h_m: float | None,
                 model: DetectionModel, deadline_s: float, *, cold_iterations: int = 200,
                 polish: bool = False, max_iter: int = 20000, eps: float = 1e-5,
                 refresh_tol: float = 1e-6, obstacles: Sequence[Obstacle] = (),
                 obstacle_clearance_m: float = 0.0, obstacle_range_m: float | None = None,
                 active_set: bool = False) -> None:
        if not (isinstance(n, int | np.integer) and n >= 1):
            raise ValueError(f"number of vehicles must be an integer >= 1, got {n!r}")
        for name, value in (("d1_m", d1_m), ("d2_m", d2_m), ("deadline_s", deadline_s)):
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if d2_m <= 0:
            raise ValueError(f"d2_m must be > 0 (a direction to the target is needed), got {d2_m!r}")
        if deadline_s <= 0:
            raise ValueError(f"deadline_s must be > 0, got {deadline_s!r}")
        if h_m is not None and not (isinstance(h_m, int | float) and math.isfinite(h_m) and h_m >= 0):
            raise ValueError(f"h_m must be None or a finite number >= 0, got {h_m!r}")
        if not isinstance(model, DetectionModel):
            raise ValueError(f"model must be a DetectionModel, got {type(model).__name__}")
        self.n = int(n)
        self.d1_m, self.d2_m, self.h_m = float(d1_m), float(d2_m), h_m
        self.model, self.deadline_s = model, float(deadline_s)
        self.cold_iterations = int(cold_iterations)
        self._polish = bool(polish)
        if not (isinstance(max_iter, int) and max_iter >= 1):
            raise ValueError(f"max_iter must be an integer >= 1, got {max_iter!r}")
        self._max_iter = max_iter
        if not (isinstance(eps, float) and 0 < eps < 1):
            raise ValueError(f"eps must be a float in (0, 1), got {eps!r}")
        self._eps = eps
        if not (isinstance(refresh_tol, int | float) and 0 <= refresh_tol < 1):
            raise ValueError(f"refresh_tol must be in [0, 1), got {refresh_tol!r}")
        self._refresh_tol = float(refresh_tol)
        self._setup_obstacles(obstacles, obstacle_clearance_m, obstacle_range_m)
        if not isinstance(active_set, bool):
            raise ValueError(f"active_set must be True or False, got {active_set!r}")
        self.active_set = active_set
        self._ones = np.ones(self.n)
        self._exposure = model.beta_cps * self.deadline_s
        # The greedy packings (initial_formation): built here, as a solver pickled to a worker
        # process carries them (its first solve there is not the slower for them), and again
        # only when needed after ``set_distances``.
        self._packings: list[NDArray[np.float64]] | None = None
        self._packings = self._templates
        self._iu, self._ju = np.triu_indices(self.n, 1)
        self._build_structure()
        self._solver: osqp.OSQP | None = None
        self._cold = False
        self.reset()

    @property
    def _templates(self) -> list[NDArray[np.float64]]:
        """The two greedy packings (compact first) for the distances now, built on first use."""
        if self._packings is None:
            self._packings = [initial_formation(self.n, self.d1_m, self.d2_m, self.h_m, compact=c)
                              for c in (True, False)]
        return self._packings

    @property
    def _template(self) -> NDArray[np.float64]:
        return self._templates[0]

    @property
    def _last_feasible(self) -> NDArray[np.float64]:
        """The last feasible offsets (N, 3), m; the packing before any solve."""
        return self._template.copy() if self._last_feasible_offsets is None else self._last_feasible_offsets

    @_last_feasible.setter
    def _last_feasible(self, value: NDArray[np.float64]) -> None:
        self._last_feasible_offsets = value
        self._feasible_d = (self.d1_m, self.d2_m)

    def set_distances(self, d1_m: float, d2_m: float, obstacle_clearance_m: float | None = None) -> None:
        """Design for other separations (m) from the next solve on, keeping the warm workspace.

        A ground station whose team earns its tracking margin in flight (``gcs.core.safety``) moves
        d1 and d2 (4b)(4c) and the obstacle clearance by a few millimetres at a time; each solve
        after this is one warm step from the last solution, so the goals move on continuously.
        The last feasible formation (the fallback) is scaled up by the largest growth of d1 and
        d2, which keeps it feasible for (4b)-(4d) (homogeneous in the offsets); an
        ``obstacle_range_m`` left at its default follows the clearance.

        Raises
        ------
        ValueError
            For distances the constructor would refuse.
        """
        for name, value in (("d1_m", d1_m), ("d2_m", d2_m)):
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if d2_m <= 0:
            raise ValueError(f"d2_m must be > 0 (a direction to the target is needed), got {d2_m!r}")
        clearance = self.obstacle_clearance_m if obstacle_clearance_m is None else obstacle_clearance_m
        if not (isinstance(clearance, int | float) and math.isfinite(clearance) and clearance >= 0):
            raise ValueError(f"obstacle_clearance_m must be a finite number >= 0, got {clearance!r}")
        grow = max(d1_m / self.d1_m if self.d1_m > 0 else 1.0, d2_m / self.d2_m, 1.0)
        if self._last_feasible_offsets is not None and grow > 1.0:
            self._last_feasible_offsets = self._last_feasible_offsets * grow
            self._feasible_d = (self._feasible_d[0] * grow, self._feasible_d[1] * grow)
        if self._range_is_default:
            self.obstacle_range_m = float(clearance) + _DEFAULT_RANGE_BEYOND_CLEARANCE_M
        elif self.obstacle_range_m < clearance:
            raise ValueError(f"obstacle_clearance_m = {clearance!r} is above obstacle_range_m "
                             f"= {self.obstacle_range_m!r}")
        self.d1_m, self.d2_m, self.obstacle_clearance_m = float(d1_m), float(d2_m), float(clearance)
        m, n = self._iu.size, self.n
        for arr in (self._l, self._l_check):
            arr[:m] = self.d1_m
            arr[m:m + n] = self.d2_m
        base = self._n_base_rows
        self._l_pos[:base] = self._l[:base] > 0
        self._l_dirty = True
        self._packings = None

    def _setup_obstacles(self, obstacles: Sequence[Obstacle], clearance_m: float,
                         range_m: float | None) -> None:
        try:
            items = list(obstacles)
        except TypeError:
            raise ValueError(f"obstacles must be a sequence of Box/Cylinder/Sphere, "
                             f"got {obstacles!r}") from None
        for i, o in enumerate(items):
            if not isinstance(o, Box | Cylinder | Sphere):
                raise ValueError(f"obstacles[{i}] must be a Box, Cylinder or Sphere, got {type(o).__name__}")
            if not all(math.isfinite(c) for c in o.center):
                raise ValueError(f"obstacles[{i}].center must be finite, got {o.center!r}")
        if not (isinstance(clearance_m, int | float) and math.isfinite(clearance_m) and clearance_m >= 0):
            raise ValueError(f"obstacle_clearance_m must be a finite number >= 0, got {clearance_m!r}")
        self._range_is_default = range_m is None
        if range_m is None:
            range_m = clearance_m + _DEFAULT_RANGE_BEYOND_CLEARANCE_M
        if not (isinstance(range_m, int | float) and math.isfinite(range_m) and range_m >= clearance_m):
            raise ValueError(f"obstacle_range_m must be a finite number >= obstacle_clearance_m "
                             f"({clearance_m!r}), got {range_m!r}")
        self.obstacle_clearance_m = float(clearance_m)
        self.obstacle_range_m = float(range_m)
        self._geom = _ObstacleGeometry(items) if items else None
        self._k_obs = min(_OBSTACLE_ROWS, len(items))

    # ------------------------------------------------------------------ structure

    def _build_structure(self) -> None:
        n, m = self.n, self._iu.size
        cols3 = np.arange(3)
        rows = [np.repeat(np.arange(m), 3), np.repeat(np.arange(m), 3),
                m + np.repeat(np.arange(n), 3)]
        cols = [(3 * self._iu[:, None] + cols3).ravel(), (3 * self._ju[:, None] + cols3).ravel(),
                (3 * np.arange(n)[:, None] + cols3).ravel()]
        lower = [np.full(m, self.d1_m), np.full(n, self.d2_m)]
        if self.h_m is not None:
            rows.append(m + n + np.arange(n))
            cols.append(3 * np.arange(n) + 2)
            lower.append(np.full(n, float(self.h_m)))
        self._n_base_rows = m + n + (n if self.h_m is not None else 0)
        if self._k_obs:
            # Row (i, slot) of vehicle i's slot-th nearest obstacle: n^T o_i >= l (three entries).
            k = self._k_obs
            rows.append(self._n_base_rows + np.repeat(np.arange(n * k), 3))
            cols.append((3 * np.repeat(np.arange(n), k)[:, None] + cols3).ravel())
            lower.append(np.full(n * k, -np.inf))
        r, c = np.concatenate(rows), np.concatenate(cols)
        self._n_rows = int(r.max()) + 1 if r.size else 0
        # Map the value order we compute (COO) onto OSQP's CSC order once; updates reuse it.
        marker = sp.csc_matrix((np.arange(1, r.size + 1, dtype=float), (r, c)),
                               shape=(self._n_rows, 3 * n))
        marker.sort_indices()
        self._A_indices, self._A_indptr = marker.indices.copy(), marker.indptr.copy()
        self._coo_to_csc = marker.data.astype(np.int64) - 1
        # Where each CSC entry lies in a dense row-major copy of A (the active-set method's).
        csc_cols = np.repeat(np.arange(3 * n), np.diff(self._A_indptr))
        self._csc_flat = self._A_indices.astype(np.int64) * (3 * n) + csc_cols
        self._l = np.concatenate(lower)
        # Only the rows through the origin of offset space may be met by scaling (see _qp_step).
        self._l_pos = self._l > 0
        self._l_check = self._l.copy()
        self._obs_normals = np.tile(np.array([0.0, 0.0, 1.0]), (self.n, self._k_obs, 1))
        self._rows_at: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None
        self._vehicle_index = np.arange(self.n)[:, None]
        self._certificate: tuple[NDArray[np.float64],
                                 tuple[NDArray[np.float64], NDArray[np.float64]]] | None = None
        self._u = np.full(self._n_rows, np.inf)
        self._l_dirty = False  # lower bounds changed (set_distances) and not yet pushed to OSQP
        # Small problems: a dense copy of A makes the feasibility product cheaper than scipy's.
        self._small = self._n_rows * 3 * n <= 4096
        self._A_dense: NDArray[np.float64] | None = None
        self._sense = np.zeros(self._n_rows, dtype=np.intc)
        self._last_step: NDArray[np.float64] | None = None

    def _directions(self, lin: NDArray[np.float64]) -> NDArray[np.float64] | None:
        """Ax values (CSC order) of (4b)(4c)(4d) linearised at ``lin``; None if a direction is undefined."""
        diff = lin[self._iu] - lin[self._ju]
        nd = np.sqrt(np.einsum("ij,ij->i", diff, diff))
        nb = np.sqrt(np.einsum("ij,ij->i", lin, lin))
        if (nd.size and nd.min() < _DEGENERATE_M) or nb.min() < _DEGENERATE_M:
            return None
        a = (diff / nd[:, None]).ravel()
        parts = [a, -a, (lin / nb[:, None]).ravel()]
        if self.h_m is not None:
            parts.append(self._ones)
        if self._k_obs:
            parts.append(self._obs_normals.ravel())
        return np.concatenate(parts)[self._coo_to_csc]

    def _obstacle_rows(self, lin: NDArray[np.float64], target: NDArray[np.float64]) -> None:
        """Supporting half-spaces of the nearest obstacles of each goal ``target + lin``.

        Sets the normals (for Ax) and the lower bounds of the obstacle rows.
        """
        assert self._geom is not None
        dist, normal = self._geom.nearest(target + lin)
        order = np.argsort(dist, axis=1, kind="stable")
        rows = self._vehicle_index
        idx = np.sort(order[:, :self._k_obs], axis=1)  # slots in obstacle order: fewer swaps
        d, nrm = dist[rows, idx], normal[rows, idx]
        active = d <= self.obstacle_range_m
        # An inactive row keeps the normal OSQP already has: no refactorisation for it.
        self._obs_normals = np.where(active[..., None], nrm, self._obs_normals)
        # With the surface point p = x_t + lin - d n: c + n.(p - x_t) = c - d + n.lin.
        rhs = self.obstacle_clearance_m - d + np.einsum("ikc,ic->ik", nrm, lin)
        l_obs = np.where(active, rhs, -np.inf).ravel()
        base = self._n_base_rows
        self._l_check[base:] = l_obs
        self._l[base:] = l_obs + _OBSTACLE_MARGIN_M
        # Distance from each linearisation point to the nearest obstacle without an active row.
        unrowed = np.where(active, np.inf, d).min(axis=1)
        if dist.shape[1] > self._k_obs:
            unrowed = np.minimum(unrowed, dist[rows[:, 0], order[:, self._k_obs]])
        self._rows_at = (lin, unrowed)

    def _clearance_deficit(self, target: NDArray[np.float64], o: NDArray[np.float64]) -> float:
        """How far (m) the closest goal ``target + o`` is inside the obstacle clearance (<= 0: clear)."""
        if self._geom is None:
            return -math.inf
        cert = self._certificate
        if cert is not None and cert[0] is o:
            # o met the rows of the obstacles that had one (checked in _qp_step); the distance
            # is 1-Lipschitz, so the others are at least their distance at the linearisation
            # point less how far the goal moved. Clear if that is enough: no distance evaluation.
            lin, unrowed = cert[1]
            moved = np.sqrt(np.einsum("ij,ij->i", o - lin, o - lin))
            if float((unrowed - moved).min()) >= self.obstacle_clearance_m:
                return -math.inf
        return self.obstacle_clearance_m - float(self._geom.distance(target + o).min())

    def _weights(self, lin: NDArray[np.float64]) -> tuple[NDArray[np.float64], float, float]:
        """Gradient weights at ``lin`` and its (p, log PMD bound)."""
        s = np.einsum("ij,ij->i", lin, lin)
        m = self.model
        ratio = m.chi_m2 * m.a / (m.beta_cps * (2.0 * m.chi_m2 + s))
        log_mu = np.log1p(ratio)
        p, log_pmd = fast_bound(log_mu, self._exposure, m.alpha, self._p)
        dmu_ds = ratio / (2.0 * m.chi_m2 + s)
        # Infeasible deadline: descend the information deficit instead (d F(1)/d mu = w log mu).
        g = log_mu * dmu_ds if math.isnan(p) else -np.expm1((p - 1.0) * log_mu) * dmu_ds
        top = float(g.max())
        g = np.maximum(g, 1e-12 * top + 1e-300)
        return g / top, p, log_pmd

    def _repair(self, lin: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Nudge a degenerate linearisation point until every direction a_ij, b_i is defined.

        A point is degenerate when vehicles coincide or a vehicle is on the target; it is moved
        along the greedy packing, and returned with its Ax values.
        """
        out = lin.copy()
        scale = max(self.d1_m, self.d2_m)
        unit = self._template / np.linalg.norm(self._template, axis=1, keepdims=True)
        for k in range(60):
            bad_t = np.linalg.norm(out, axis=1) < _DEGENERATE_M
            bad_p = np.linalg.norm(out[self._iu] - out[self._ju], axis=1) < _DEGENERATE_M
            involved = bad_t.copy()
            involved[self._iu[bad_p]] = True
            involved[self._ju[bad_p]] = True
            out[involved] += 1e-3 * scale * 2.0**k * unit[involved]
            Ax = self._directions(out)
            if Ax is not None:
                return out, Ax
        out = self._template.copy()
        Ax = self._directions(out)
        assert Ax is not None  # the packing has distinct points away from the target
        return out, Ax

    def _violation(self, o: NDArray[np.float64]) -> float:
        """Largest violation (m) of the true constraints (3d)(3e)(4d) by offsets ``o``."""
        worst = float(np.max(self.d2_m - np.linalg.norm(o, axis=1)))
        if self.n > 1:
            worst = max(worst, float(np.max(self.d1_m - np.linalg.norm(o[self._iu] - o[self._ju], axis=1))))
        if self.h_m is not None:
            worst = max(worst, float(np.max(self.h_m - o[:, 2])))
        return worst

    # ------------------------------------------------------------------ solving

    def reset(self) -> None:
        """Forget the previous solution; the next solve starts from the greedy packing."""
        self._last: NDArray[np.float64] | None = None
        self._last_feasible_offsets: NDArray[np.float64] | None = None
        self._feasible_d = (self.d1_m, self.d2_m)  # what the held offsets were designed at, m
        self._last_target: NDArray[np.float64] | None = None
        self._p = 1.0
        self._weights_at: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None
        self._x: NDArray[np.float64] | None = None
        self._y: NDArray[np.float64] | None = None
        self._last_step = None

    def _qp_step(self, lin: NDArray[np.float64], target: NDArray[np.float64]
                 ) -> tuple[NDArray[np.float64] | None, str, NDArray[np.float64]]:
        if self._geom is not None:
            self._obstacle_rows(lin, target)
        Ax = self._directions(lin)
        if Ax is None:
            lin, Ax = self._repair(lin)
            if self._geom is not None:
                self._obstacle_rows(lin, target)
                Ax = self._directions(lin)
                assert Ax is not None  # the repaired point has every direction
        cached = self._weights_at
        if cached is not None and cached[0] is lin:
            weights = cached[1]
        else:
            weights, p, _ = self._weights(lin)
            if not math.isnan(p):
                self._p = p
        Px = 2.0 * np.repeat(weights, 3)
        if self.active_set and not self._cold:
            return self._finish_step(self._active_set_step(Px, Ax), weights)
        if self._solver is None:
            self._solver = osqp.OSQP()
            P = sp.diags(Px, format="csc")
            self._A = sp.csc_matrix((Ax, self._A_indices, self._A_indptr), shape=(self._n_rows, 3 * self.n))
            self._solver.setup(P, np.zeros(3 * self.n), self._A.copy(), self._l, self._u,
                               verbose=False, eps_abs=self._eps, eps_rel=self._eps,
                               polishing=self._polish, polish_refine_iter=4, max_iter=self._max_iter,
                               warm_starting=True, adaptive_rho_interval=_RHO_INTERVAL)
            self._Px = Px
            self._A_dense = self._A.toarray() if self._small else None
        elif (float(abs(Ax - self._A.data).max()) > self._refresh_tol
              or float(abs(Px - self._Px).max()) > self._refresh_tol * float(Px.max())):
            # Any unit directions give a valid restriction, so directions and weights that moved
            # less than refresh_tol are kept: a converged formation then costs no refactorisation.
            self._solver.update(Px=Px, Ax=Ax)
            self._A.data = Ax
            self._Px = Px
            if self._small:
                self._A_dense = self._A.toarray()
        if self._geom is not None or self._l_dirty:
            self._solver.update(l=self._l)
        self._l_dirty = False
        if lin is not self._last_step:
            # OSQP warm-starts from its own last iterate; only a new linearisation point needs
            # an explicit start.
            self._solver.warm_start(x=lin.ravel() if self._x is None else self._x, y=self._y)
        self._last_step = None
        res = self._solver.solve(raise_error=False)
        status = str(res.info.status)
        if res.x is None or res.info.status_val not in (1, 2) or not np.isfinite(res.x).all():
            return None, status, weights
        self._x, self._y = res.x, res.y
        return self._finish_step((res.x, status), weights)

    def _active_set_step(self, Px: NDArray[np.float64], Ax: NDArray[np.float64]
                         ) -> tuple[NDArray[np.float64] | None, str]:
        """One QP of the cycle by DAQP, started from the last step's active set; (x or None, status)."""
        if self._A_dense is None:
            self._A_dense = np.zeros((self._n_rows, 3 * self.n))
        self._A_dense.flat[self._csc_flat] = Ax
        lower = np.maximum(self._l, -_DAQP_INF)
        upper = np.full(self._n_rows, _DAQP_INF)
        sense = self._sense
        sense[:] = 0
        if self._y is not None:
            # The rows that held at the last step: negative multipliers (DAQP's sign, and OSQP's
            # after a cold solve); OSQP's near-zero ones on slack rows are left out.
            y = self._y
            held = (y < -_ACTIVE_DUAL * max(1.0, float(-y.min(initial=0.0)))) & np.isfinite(self._l)
            sense[held] = _DAQP_ACTIVE_LOWER
        H = np.diag(Px)
        f = np.zeros(3 * self.n)
        x, _, flag, info = daqp.solve(H, f, self._A_dense, upper, lower, sense, iter_limit=self._max_iter)
        if flag in (-2, -6) and self._y is not None:
            # A working set that no longer fits the rows (they moved): start from none.
            sense[:] = 0
            x, _, flag, info = daqp.solve(H, f, self._A_dense, upper, lower, sense,
                                          iter_limit=self._max_iter)
        status = _DAQP_EXIT.get(int(flag), f"DAQP exit {flag}")
        if flag != 1 or not np.isfinite(x).all():
            return None, status
        self._x, self._y = x, np.asarray(info["lam"], dtype=float)
        return x, status

    def _finish_step(self, solved: tuple[NDArray[np.float64] | None, str], weights: NDArray[np.float64]
                     ) -> tuple[NDArray[np.float64] | None, str, NDArray[np.float64]]:
        """Scale a step's solution onto its constraints and check it (both QP methods)."""
        x, status = solved
        if x is None:
            return None, status, weights
        # Both methods meet the linear constraints only to a tolerance. (4b)-(4d) are homogeneous
        # in o, so scaling o by max(l / Ax) >= 1 meets every one with l > 0 exactly, and with them
        # the true separations (a^T v <= |v|); the scale is 1 + O(eps), a negligible change of
        # (4a). Obstacle rows are not homogeneous: they were tightened by _OBSTACLE_MARGIN_M, which
        # covers the solver's residual, what the 1 + O(eps) scaling moves them and a normal not
        # pushed to OSQP (moved < refresh_tol), and are checked against their untightened bound.
        lhs = self._A_dense @ x if self._A_dense is not None else self._A @ x
        lhs_pos = lhs[self._l_pos]
        if (lhs_pos > 0).all():
            scale = max(1.0, float((self._l[self._l_pos] / lhs_pos).max(initial=1.0)))
            x, lhs = x * scale, lhs * scale
        violation = float((self._l_check - lhs).max())
        if violation > _TOL_M:
            return None, f"{status}, constraint violated by {violation:.2e} m", weights
        step = x.reshape(self.n, 3)
        self._last_step = step
        if self._geom is not None:
            self._certificate = (step, self._rows_at)
        return step, "solved", weights

    def solve(self, target_pos_enu: ArrayLike, prev_positions: ArrayLike | None = None) -> FormationResult:
        """One formation update for the target at ``target_pos_enu`` (3,) ENU m.

        Parameters
        ----------
        target_pos_enu : array_like (3,)
            Target position, ENU (m).
        prev_positions : array_like (N, 3) or None
            Absolute ENU positions to linearise (4b)(4c) about instead of the previous solution
            (for example the previous goals after a re-plan); None uses the solver's own.

        Returns
        -------
        FormationResult
            Never raises: failures give the last feasible formation with ``fallback=True``.
        """
        t0 = time.perf_counter()
        try:
            return self._solve(target_pos_enu, prev_positions, t0)
        except Exception as exc:  # the loop must keep flying; report and hold the last formation
            log.exception("formation solve failed")
            return self._fallback(target_pos_enu, f"error: {exc}", t0)

    def _fallback(self, target_pos_enu: ArrayLike, status: str, t0: float) -> FormationResult:
        try:
            target = np.asarray(target_pos_enu, dtype=float).reshape(3)
        except (ValueError, TypeError):
            target = np.full(3, np.nan)
        if not np.all(np.isfinite(target)):
            target = self._last_target if self._last_target is not None else np.zeros(3)
        offsets = self._last_feasible.copy()
        d1, d2 = (self._feasible_d if self._last_feasible_offsets is not None else (self.d1_m, self.d2_m))
        weights, _, log_pmd = self._weights(offsets)
        deficit = self._clearance_deficit(target, offsets)
        if deficit > _TOL_M:
            # Moved with the target, the held formation can reach into an obstacle's clearance;
            # the station has to know that it is not a safe goal set.
            status = f"{status}; the held formation is {deficit:.3g} m inside the obstacle clearance"
        return FormationResult(
            positions_enu=target + offsets, offsets=offsets, weights=weights, status=status,
            solve_ms=1e3 * (time.perf_counter() - t0), pmd_bound=math.exp(log_pmd), fallback=True,
            d1_m=d1, d2_m=d2,
        )

    def _solve(self, target_pos_enu: ArrayLike, prev_positions: ArrayLike | None,
               t0: float) -> FormationResult:
        target = np.asarray(target_pos_enu, dtype=float)
        if target.shape != (3,) or not np.isfinite(target).all():
            return self._fallback(target_pos_enu, f"bad input: target {target_pos_enu!r}", t0)
        if prev_positions is not None:
            prev = np.asarray(prev_positions, dtype=float)
            if prev.shape != (self.n, 3) or not np.all(np.isfinite(prev)):
                return self._fallback(target, f"bad input: prev_positions shape {prev.shape}", t0)
            lin, iterations = prev - target, 1
        elif self._last is None:
            return self._cold_solve(target, t0)
        else:
            lin, iterations = self._last, 1
        o, status, weights = self._iterate(lin, iterations, target)
        return self._finish(target, o, status, weights, t0)

    def _iterate(self, lin: NDArray[np.float64], iterations: int, target: NDArray[np.float64]
                 ) -> tuple[NDArray[np.float64] | None, str, NDArray[np.float64]]:
        o: NDArray[np.float64] | None = None
        weights = np.ones(self.n)
        status = "solved"
        for _ in range(iterations):
            step, step_status, weights = self._qp_step(lin, target)
            if step is None:
                status = step_status
                break
            status = step_status
            moved = float(np.max(np.abs(step - lin))) if iterations > 1 else 0.0
            o = lin = step
            if moved < 1e-7:
                break
        if o is None:
            return None, status, weights
        # The rows bound the distance to the obstacles nearest the linearisation point only; a
        # goal that moved into another's clearance (out of range, or third-nearest) is
        # re-linearised where it landed, which gives that obstacle a row.
        for _ in range(_RELINEARISE):
            if self._clearance_deficit(target, o) <= _TOL_M:
                return o, "solved", weights
            step, step_status, weights = self._qp_step(o, target)
            if step is None:
                return None, step_status, weights
            o = step
        deficit = self._clearance_deficit(target, o)
        if deficit > _TOL_M:
            return None, f"a goal is {deficit:.3g} m inside the obstacle clearance", weights
        return o, "solved", weights

    def _cold_solve(self, target: NDArray[np.float64], t0: float) -> FormationResult:
        """First solve: iterate from each deterministic packing, keep the lowest PMD bound."""
        self._cold = True  # iterated by OSQP whatever the warm steps' method ("Two QP methods")
        try:
            best, status = self._best_packing(target)
        finally:
            self._cold = False
        if best is None:
            return self._finish(target, None, status, np.ones(self.n), t0)
        _, o, weights, self._x, self._y, self._p = best
        return self._finish(target, o, "solved", weights, t0)

    def _best_packing(self, target: NDArray[np.float64]) -> tuple[_Converged | None, str]:
        """Each packing iterated to convergence; the one of lowest PMD bound (None: none) and a status."""
        best: _Converged | None = None
        status = "solved"
        for template in self._templates:
            self._x = self._y = None
            self._p = 1.0
            self._weights_at = None
            o, status, weights = self._iterate(template, max(1, self.cold_iterations), target)
            if o is None:
                continue
            _, p, log_pmd = self._weights(o)
            if best is None or log_pmd < best[0] - 1e-12:
                best = (log_pmd, o, weights, self._x, self._y, p)
        return best, status

    def _finish(self, target: NDArray[np.float64], o: NDArray[np.float64] | None, status: str,
                weights: NDArray[np.float64], t0: float) -> FormationResult:
        if o is None:
            log.warning("formation QP failed (%s); holding the last feasible formation", status)
            self._last_target = target
            return self._fallback(target, f"fallback: {status}", t0)
        self._last = o
        self._last_feasible = o
        self._last_target = target
        next_weights, p, log_pmd = self._weights(o)
        self._weights_at = (o, next_weights)
        if not math.isnan(p):
            self._p = p
        return FormationResult(
            positions_enu=target + o, offsets=o.copy(), weights=weights, status=status,
            solve_ms=1e3 * (time.perf_counter() - t0), pmd_bound=math.exp(log_pmd), fallback=False,
            d1_m=self.d1_m, d2_m=self.d2_m,
        )


@dataclass(frozen=True)
class SolvedFormation:
    """A finished request of a ``FormationService``.

    Attributes
    ----------
    key : Hashable
        The key the request was submitted with.
    result : FormationResult
        The solve's result (``result.solve_ms`` says how long it took).
    target_pos_enu : ndarray, shape (3,)
        The target position (ENU, m) it was solved for.
    seq : int
        The service's count of finished solves (a new one has a new ``seq``).
    started_s : float
        When the solve started, on the service's own clock (s).
    """

    key: Hashable
    result: FormationResult
    target_pos_enu: NDArray[np.float64]
    seq: int
    started_s: float


class FormationService(Protocol):
    """Solves formations (eq. 4) beside the loop: submit without waiting, take the newest result.

    The loop body (``gcs.core.station``) takes one of these instead of solving inline;
    ``gcs.service.formation_worker.FormationWorker`` is the one ``gcs serve`` uses.
    """

    def submit(self, key: Hashable, solver: FormationSolver | Callable[[], FormationSolver],
               target_pos_enu: NDArray[np.float64],
               prev_positions: NDArray[np.float64] | None = None) -> None:
        """Ask for ``solver.solve(target_pos_enu, prev_positions)``; replaces a request not yet started."""
        ...

    def cancel(self) -> None:
        """Drop the request not yet started, if any."""
        ...

    def latest(self, key: Hashable) -> SolvedFormation | None:
        """The newest finished solve for ``key``, or None."""
        ...
