"""Time-varying navigation function (paper eqs. 6-7) on the scenario's star world.

Construction (Rimon & Koditschek; Li & Tanner for squircles and moving goals):

* **Star world.** Every boundary of the free space is the level set ``n_i = 1``
  of a gauge ``n_i`` (a positively homogeneous "norm" of degree one centred at
  ``q_i``): a 3D squircle for boxes (the 2D squircle of x and y, nested with z),
  a squircle of the radial and vertical coordinate for cylinders, the Euclidean
  norm for spheres, and a squircle for the workspace box (the geofence). Boxes
  and cylinders are inflated and the geofence is shrunk by ``clearance_m``
  (its floor raised by ``floor_clearance_m``);
  the squircle parameter ``s`` < 1 rounds corners, and the inflation is sized
  to cover the real solid. An inflated obstacle that reaches the shrunk
  geofence (a box standing on the ground) is merged with it: its face is
  pushed through the boundary, so that no tunnel opens beneath it (the theory's
  "obstacles in the interior" is given up along the junction only).
* **Obstacle functions.** ``β̂_i = n_i² − 1`` for obstacles and
  ``β_0 = 1 − n_0²`` for the workspace: positive in free space, zero on the
  boundary. The obstacle function of eq. (7) is the product of the workspace
  function and the obstacles' sphere-world functions (below).
* **Star-to-sphere diffeomorphism** ``h``. The radial rescaling
  ``T_i(x) = q_i + ρ_i n_i(x) (x − q_i)/‖x − q_i‖`` maps the level sets of ``n_i``
  onto spheres about ``q_i``: ``T_i`` carries obstacle ``i`` onto the ball of
  radius ``ρ_i``, its inscribed radius (so no free point is inside it), and
  ``‖T_i − q_i‖² − ρ_i² = ρ_i² β̂_i``. The maps are blended by analytic switches
  ``σ_i = γ β̄_i / (γ β̄_i + λ_sq β̂_i)`` with ``γ = ‖x − g‖²`` and
  ``β̄_i = Π_{j≠i} β̂_j/(1 + β̂_j)``:  ``h(x) = x + Σ_i σ_i (T_i(x) − x)``.
  The capped factors ``β̂/(1 + β̂)`` (≈ β̂ near obstacle j, ≈ 1 far from it) keep
  Rimon-Koditschek's property that all other switches vanish on the boundary
  of obstacle i, but let the width of each switch depend on its own obstacle
  only; with the raw product the width changes by orders of magnitude across
  the workspace (it is the product of the distances to all other obstacles) and
  no single λ_sq suits the whole world. Since ``γ(g) = 0``, ``h(g) = g``: the
  moving goal is a fixed point, so ``φ(x, g) = φ̃(h(x), g)``.
  The geofence is not mapped: a box is convex, and mapping a flat 20 × 20 × 10 m
  box onto a ball moves points near the floor by metres, which folds ``h``
  where that map and an obstacle's overlap (next to boxes standing on the
  ground). Its squircle function enters the product as it is.
* **Navigation function (eq. 7)**
  ``φ = J / (J^κ + λ β)^{1/κ}``, ``J = ‖h(x) − g‖²`` (eq. 6),
  ``β = β_0(x) Π_i (‖h(x) − q_i‖² − ρ_i²)``. ``φ = 1`` on every boundary,
  ``φ < 1`` inside and ``φ = 0`` only at the goal.

Numerics. Lengths are normalised by the shrunk geofence's half-diagonal
(15 m for the paper's world, as in the authors' code). Products of β's, ``J^κ``
and λ are handled as logarithms (``log φ = −softplus(log λβ − κ log J)/κ``),
the switches as logistic functions of a log-ratio, and the gradient as
``∇φ = (φ/J) w (∇J − J ∇β / (κ β))`` with ``w = λβ/(J^κ + λβ)``, so nothing
overflows or underflows for κ up to 50 and λ up to 1e300. The descent
direction is computed from the bracket alone, so it stays accurate where
``∇φ`` itself underflows. The sphere-world factors are evaluated as
``ρ_i² β̂_i + 2 (T_i − q_i)·δ_i + ‖δ_i‖²`` with ``δ_i = h − T_i`` summed without
cancellation, which keeps ``φ = 1`` exact on the boundaries. The gradient is
analytic: the chain rule through ``h`` with its Jacobian
``Dh = I + Σ σ_i (DT_i − I) + Σ (T_i − x) ∇σ_iᵀ``, applied to the sphere-world gradient
as a product of vectors (``Dhᵀ u``) without forming the 3 × 3 matrices.

Evaluation. φ, its gradient, the clearances and the retraction run as numba kernels,
point by point over a batch (``@numba.njit(cache=True)``: compiled on first use, then
loaded from ``__pycache__``). A planner cycle evaluates a few dozen points against a
handful of obstacles, where numpy's per-call overhead, not arithmetic, set the cost.

Every function takes positions in the ENU world frame in metres, arrays of
shape ``(..., 3)``; position and goal broadcast against each other.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from protocol.world import Box, Cylinder, Scenario, Sphere

__all__ = [
    "DEFAULT_CLEARANCE_M",
    "DEFAULT_FLOOR_CLEARANCE_M",
    "DEFAULT_SQUIRCLE_S",
    "NavEval",
    "NavigationFunction",
]

DEFAULT_CLEARANCE_M = 0.5
"""Inflation of obstacles (and shrinking of the geofence), m: the SITL airframe's body radius (0.35 m)
plus 0.15 m for tracking error."""
DEFAULT_FLOOR_CLEARANCE_M = 0.2
"""Raise of the floor, m: below the formation height above a ground target (h = 0.5 m)."""
DEFAULT_SQUIRCLE_S = 0.99
"""Squircle parameter s in (0, 1) of boxes and cylinders: 1 is a sharp box. 0.99 rounds the
corners over a few percent of the box size (the authors' 0.9999 over a fraction of a percent),
so the gradient field turns smoothly at the 3 cm steps of a 100 Hz, 3 m/s planner; the
inflation is sized so that the rounded squircle still keeps ``clearance_m`` from the corners."""

_BOUNDARY_GAP_M = 0.05
"""An inflated obstacle face closer than this to the shrunk geofence is merged with it."""
_MERGE_DEPTH_M = 0.3
"""How far a merged face is pushed beyond the shrunk geofence, m."""
_WORKSPACE_S = 0.9999
"""The geofence squircle is sharper than the obstacles' (the authors' value): with s = 0.99 it
would cut 0.6 m of free space off every vertical edge of a 20 m geofence."""
_TINY = 1e-300
_KIND_BOX, _KIND_CYL, _KIND_SPH = 0, 1, 2


@dataclass(frozen=True)
class NavEval:
    """Everything the planner needs at a batch of points (shapes ``(P,)`` / ``(P, 3)``).

    Attributes
    ----------
    phi : ndarray
        φ(x, g) in [0, 1] (1 outside the free space).
    log_phi : ndarray
        log φ (≤ 0, −inf at the goal); accurate where φ rounds to 1.
    gradient_enu : ndarray
        ∇φ in 1/m, ENU (NaN outside the free space).
    descent_enu : ndarray
        −∇φ/‖∇φ‖, unit, ENU (computed without the vanishing scalar factors, so it is
        accurate even where ∇φ underflows); zero at the goal and outside the free space.
    free : ndarray of bool
        The point is strictly inside the (inflated) free space and h mapped it into the
        sphere world's free space.
    clearance_m : ndarray (P, M)
        Conservative distance to each inflated boundary (index 0 the geofence), m; see
        ``NavigationFunction.clearance``.
    clearance_grad : ndarray (P, M, 3)
        Its gradient (dimensionless), ENU.
    """

    phi: NDArray[np.float64]
    log_phi: NDArray[np.float64]
    gradient_enu: NDArray[np.float64]
    descent_enu: NDArray[np.float64]
    free: NDArray[np.bool_]
    clearance_m: NDArray[np.float64]
    clearance_grad: NDArray[np.float64]


def _squircle_sq(U: NDArray, V: NDArray, s: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """Squared squircle gauge ``m`` of (u, v) from U = u², V = v², and ∂m/∂U, ∂m/∂V.

    ``m = (U + V + sqrt((U − V)² + 4 (1 − s²) U V)) / 2`` is the Fernandez-Guasti squircle
    written so that no cancellation occurs; ``m = 1`` is the unit squircle.
    """
    c = 4.0 * (1.0 - s * s)
    diff = U - V
    D = np.sqrt(diff * diff + c * U * V)
    safe = np.where(D > 0.0, D, 1.0)
    rU = np.where(D > 0.0, (diff + 0.5 * c * V) / safe, 0.0)
    rV = np.where(D > 0.0, (-diff + 0.5 * c * U) / safe, 0.0)
    return 0.5 * (U + V + D), 0.5 * (1.0 + rU), 0.5 * (1.0 + rV)


@numba.njit(cache=True, nogil=True)
def _retract_kernel(pts: NDArray, origin: NDArray, q: NDArray, a: NDArray, kind: NDArray, s: NDArray,
                    k_c: NDArray, scale: float, margin_m: float, iterations: int) -> None:  # pragma: no cover
    """``NavigationFunction.retract`` in place on ``pts`` (P, 3), ENU, m.

    Newton steps on the most violated clearance until every clearance is at least ``margin_m``.
    """
    M = q.shape[0]
    for p in range(pts.shape[0]):
        for _ in range(iterations):
            x0, x1, x2 = (pts[p, 0] - origin[0]) / scale, (pts[p, 1] - origin[1]) / scale, \
                (pts[p, 2] - origin[2]) / scale
            worst_c, w0, w1, w2 = np.inf, 0.0, 0.0, 0.0
            for i in range(M):
                m, g0, g1, g2 = _gauge_one(x0, x1, x2, q[i], a[i], kind[i], s[i])
                ci, c0, c1, c2 = _clearance_one(m, g0, g1, g2, k_c[i], scale)
                if ci < worst_c:
                    worst_c, w0, w1, w2 = ci, c0, c1, c2
            short = margin_m - worst_c
            if not short > 0.0:
                break
            step = short / max(w0 * w0 + w1 * w1 + w2 * w2, _TINY)
            pts[p, 0] += step * w0
            pts[p, 1] += step * w1
            pts[p, 2] += step * w2


@numba.njit(cache=True)
def _gauge_one(x0: float, x1: float, x2: float, q: NDArray, a: NDArray, kind: int,
               s: float) -> tuple[float, float, float, float]:  # pragma: no cover - compiled
    """Squared gauge m of the normalised point (x0, x1, x2) in one squircle / sphere, and ∇m.

    Boxes nest the 2D squircle of (x, y) with z, cylinders the radial coordinate with z
    (``_squircle_sq``); spheres are Euclidean.
    """
    y0, y1, y2 = (x0 - q[0]) / a[0], (x1 - q[1]) / a[1], (x2 - q[2]) / a[2]
    Y0, Y1, Y2 = y0 * y0, y1 * y1, y2 * y2
    if kind == _KIND_SPH:
        return Y0 + Y1 + Y2, 2 * y0 / a[0], 2 * y1 / a[1], 2 * y2 / a[2]
    cs = 4.0 * (1.0 - s * s)
    if kind == _KIND_BOX:
        m1, r1u, r1v = _squircle_one(Y0, Y1, cs)
    else:
        m1, r1u, r1v = Y0 + Y1, 1.0, 1.0
    m3, dU, dV = _squircle_one(m1, Y2, cs)
    return m3, dU * r1u * 2 * y0 / a[0], dU * r1v * 2 * y1 / a[1], dV * 2 * y2 / a[2]


@numba.njit(cache=True)
def _clearance_one(m: float, g0: float, g1: float, g2: float, k_c: float,
                   scale: float) -> tuple[float, float, float, float]:  # pragma: no cover - compiled
    """Clearance ``k_c (√m − 1)`` (m) from a squared gauge and its gradient (``clearance``)."""
    n = math.sqrt(max(m, _TINY))
    kn, n2 = k_c / scale, 2 * n
    return k_c * (n - 1.0), kn * g0 / n2, kn * g1 / n2, kn * g2 / n2


@numba.njit(cache=True)
def _squircle_one(U: float, V: float, c: float) -> tuple[float, float, float]:  # pragma: no cover
    """``_squircle_sq`` for one pair, with ``c = 4 (1 − s²)``."""
    diff = U - V
    D = math.sqrt(diff * diff + c * U * V)
    if D > 0.0:
        rU, rV = (diff + 0.5 * c * V) / D, (-diff + 0.5 * c * U) / D
        return 0.5 * (U + V + D), 0.5 * (1.0 + rU), 0.5 * (1.0 + rV)
    return 0.5 * (U + V + D), 0.5, 0.5


class NavigationFunction:
    """φ(x, g) of eq. (7) composed with the star-to-sphere map, on a scenario's world.

    Parameters
    ----------
    world : Scenario
        Workspace (geofence box, the outer boundary) and obstacles (Box, Cylinder, Sphere).
    kappa : float
        κ ≥ 1 of eq. (7).
    lam : float
        λ > 0 of eq. (7), weight of the sphere-world obstacle function.
    lam_sq : float
        λ_sq > 0 of the analytic switches of the star-to-sphere map.
    clearance_m : float
        Obstacles are inflated and the geofence shrunk by this much (m, ≥ 0).
    squircle_s : float
        Squircle parameter s in (0, 1).

    Raises
    ------
    ValueError
        A parameter out of range, or an (inflated) obstacle that leaves the
        (shrunk) workspace or overlaps another one: the world is not a star world.
    """

    def __init__(self, world: Scenario, kappa: float, lam: float, lam_sq: float, *,
                 clearance_m: float = DEFAULT_CLEARANCE_M,
                 floor_clearance_m: float = DEFAULT_FLOOR_CLEARANCE_M,
                 squircle_s: float = DEFAULT_SQUIRCLE_S) -> None:
        for name, val, ok in (("kappa", kappa, kappa >= 1.0), ("lam", lam, lam > 0.0),
                              ("lam_sq", lam_sq, lam_sq > 0.0),
                              ("clearance_m", clearance_m, clearance_m >= 0.0),
                              ("floor_clearance_m", floor_clearance_m, floor_clearance_m >= 0.0),
                              ("squircle_s", squircle_s, 0.0 < squircle_s < 1.0)):
            if not (math.isfinite(val) and ok):
                raise ValueError(f"NavigationFunction: {name} = {val!r} is out of range")
        self.kappa = float(kappa)
        self.lam = float(lam)
        self.lam_sq = float(lam_sq)
        self.clearance_m = float(clearance_m)
        self.floor_clearance_m = float(floor_clearance_m)
        self.squircle_s = float(squircle_s)
        self.world = world
        shrink_min = np.array([clearance_m, clearance_m, floor_clearance_m])
        ws_min = np.asarray(world.workspace.min, float) + shrink_min
        ws_max = np.asarray(world.workspace.max, float) - clearance_m
        if np.any(ws_max <= ws_min):
            raise ValueError(f"NavigationFunction: clearance_m = {clearance_m} leaves no free workspace")
        c0 = (ws_min + ws_max) / 2
        a0 = (ws_max - ws_min) / 2
        self._origin = c0
        self._scale = float(np.linalg.norm(a0))
        L = self._scale
        centres, halves, kinds, names = [c0], [a0], [_KIND_BOX], ["workspace"]
        for i, ob in enumerate(world.obstacles):
            centre = np.asarray(ob.center, float)
            if isinstance(ob, Box):
                half, kind = np.asarray(ob.size, float) / 2, _KIND_BOX
            elif isinstance(ob, Cylinder):
                half, kind = np.array([ob.radius, ob.radius, ob.height / 2]), _KIND_CYL
            elif isinstance(ob, Sphere):
                half, kind = np.full(3, float(ob.radius)), _KIND_SPH
            else:
                raise ValueError(f"NavigationFunction: obstacles[{i}] of unknown kind {type(ob).__name__}")
            # An obstacle standing on the ground (all of the paper's boxes) reaches the shrunk
            # floor once inflated. A sliver between them would open a tunnel under every box
            # in the star world, which flow lines take. Instead the obstacle is merged with
            # the boundary: its face is pushed through it. (Mirroring it about the floor, to
            # put its star centre there, squeezes the image of a tall box's sides onto a
            # small cap of its sphere and creates spurious minima beside it.) Spheres keep
            # their shape only unmerged, cylinders only along their axis.
            lo, hi = centre - half, centre + half
            mergeable = np.array([kind == _KIND_BOX] * 2 + [kind != _KIND_SPH])
            low = mergeable & (lo - clearance_m < ws_min + _BOUNDARY_GAP_M)
            high = mergeable & (hi + clearance_m > ws_max - _BOUNDARY_GAP_M)
            if np.any(~mergeable & ((lo - clearance_m < ws_min + _BOUNDARY_GAP_M)
                                    | (hi + clearance_m > ws_max - _BOUNDARY_GAP_M))):
                raise ValueError(f"NavigationFunction: obstacles[{i}] ({type(ob).__name__.lower()}) comes "
                                 f"within {clearance_m} m of the geofence and cannot be merged with it")
            lo = np.where(low, ws_min - _MERGE_DEPTH_M, lo)
            hi = np.where(high, ws_max + _MERGE_DEPTH_M, hi)
            centres.append((lo + hi) / 2)
            halves.append(self._cover((hi - lo) / 2, kind))
            kinds.append(kind)
            names.append(f"obstacles[{i}]")
        self._names = names
        q = (np.array(centres) - c0) / L
        a = np.array(halves) / L
        self._q = q
        self._a = a
        self._kind = np.array(kinds)
        self._rho = a.min(axis=1)
        self._amin_m = a.min(axis=1) * L
        self._sign = np.ones(len(kinds))
        self._sign[0] = -1.0
        self._k_c = self._sign * self._amin_m            # clearance c_i = k_c,i (n_i − 1), m
        self._s = np.full(len(kinds), self.squircle_s)
        self._s[0] = _WORKSPACE_S
        self._check_star_world()

    def _max_gauge_sq(self, pts: NDArray, cover: NDArray, kind: int) -> float:
        """Largest squared gauge of points ``pts`` (n, 3) (offsets from the centre) in squircle ``cover``."""
        y2 = (pts / cover) ** 2
        s = np.asarray(self.squircle_s)
        m1 = _squircle_sq(y2[:, 0], y2[:, 1], s)[0] if kind == _KIND_BOX else y2[:, 0] + y2[:, 1]
        return float(np.max(_squircle_sq(m1, y2[:, 2], s)[0]))

    def _cover(self, half: NDArray, kind: int) -> NDArray:
        """Half-sizes of a squircle that keeps ``clearance_m`` (Euclidean) from the solid ``half``.

        A squircle with s < 1 cuts the corners of its box, by more the larger the box: grow
        it (by bisection on an additive margin, so tall boxes are not over-inflated on top)
        until the points at ``clearance_m`` from the solid's corner (box) or rim (cylinder),
        in every direction of the outer octant, lie inside it.
        """
        cover = half + self.clearance_m
        if kind == _KIND_SPH:
            return cover
        t = np.linspace(0.0, np.pi / 2, 7)
        d = np.stack(np.meshgrid(t, t), -1).reshape(-1, 2)
        dirs = np.stack([np.cos(d[:, 0]) * np.cos(d[:, 1]), np.sin(d[:, 0]) * np.cos(d[:, 1]),
                         np.sin(d[:, 1])], -1)
        corner = half.copy()
        if kind == _KIND_CYL:
            corner[:2] = half[0] / math.sqrt(2)
            dirs[:, :2] = dirs[:, :2].sum(axis=1, keepdims=True) / 2
        pts = corner + self.clearance_m * dirs
        if self._max_gauge_sq(pts, cover, kind) <= 1.0:
            return cover
        lo, hi = 0.0, float(half.max()) + self.clearance_m
        for _ in range(60):
            mid = (lo + hi) / 2
            lo, hi = (lo, mid) if self._max_gauge_sq(pts, cover + mid, kind) <= 1.0 else (mid, hi)
        return cover + hi

    def _check_star_world(self) -> None:
        q, a = self._q, self._a
        for i in range(1, len(q)):
            if np.any(np.abs(q[i] - q[0]) >= a[0]):
                raise ValueError(f"NavigationFunction: the centre of {self._names[i]} lies outside the "
                                 f"geofence shrunk by {self.clearance_m} m")
            for j in range(1, i):
                if np.all(np.abs(q[i] - q[j]) < a[i] + a[j]):
                    raise ValueError(
                        f"NavigationFunction: {self._names[i]} and {self._names[j]} overlap after "
                        f"inflation by {self.clearance_m} m; merge them into one obstacle")

    # -- geometry ---------------------------------------------------------------------------

    def _normalise(self, x: ArrayLike, g: ArrayLike) -> tuple[NDArray, NDArray, tuple[int, ...]]:
        x = np.asarray(x, dtype=float)
        g = np.asarray(g, dtype=float)
        if x.shape[-1:] != (3,) or g.shape[-1:] != (3,):
            raise ValueError(f"positions must have shape (..., 3); got {x.shape} and {g.shape}")
        if x.shape != g.shape:
            x, g = np.broadcast_arrays(x, g)
        shape = x.shape[:-1]
        xn = (x.reshape(-1, 3) - self._origin) / self._scale
        gn = (g.reshape(-1, 3) - self._origin) / self._scale
        if not (np.all(np.isfinite(xn)) and np.all(np.isfinite(gn))):
            raise ValueError("positions must be finite")
        return xn, gn, shape

    def clearance(self, x: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Conservative distance (m) from points (..., 3) to each inflated boundary, and its gradient.

        ``c_i = a_min,i (n_i − 1)`` for obstacles and ``a_min,0 (1 − n_0)`` for the workspace,
        with ``a_min`` the smallest half-size: exact along the shortest axis, smaller than the
        Euclidean distance along the others (so a barrier on it is conservative), positive in
        free space. Returns ``(c (..., M), ∇c (..., M, 3))`` with index 0 the workspace.
        Used by ``gcs.core.safety`` as control-barrier functions.
        """
        xn, _, shape = self._normalise(x, x)
        c, gc = self._evaluate(xn, xn)[5:]
        return c.reshape(shape + c.shape[1:]), gc.reshape(shape + gc.shape[1:])

    def retract(self, x: ArrayLike, margin_m: float = 0.05, iterations: int = 8) -> NDArray[np.float64]:
        """Points (..., 3) moved into the free space, at least ``margin_m`` inside every inflated boundary.

        Points already there are returned unchanged; the others move along the gradient of
        their most violated barrier (Newton steps on the conservative clearance, so each step
        overshoots rather than falls short). A goal the formation places inside an obstacle's
        margin thus becomes the nearest admissible point instead of a point the vehicle is
        pressed against the barrier towards.
        """
        xa = np.array(x, dtype=float)
        shape = xa.shape
        pts = np.ascontiguousarray(xa.reshape(-1, 3))
        if not np.isfinite(pts).all():
            raise ValueError("positions must be finite")
        _retract_kernel(pts, self._origin, self._q, self._a, self._kind, self._s, self._k_c,
                        self._scale, float(margin_m), int(iterations))
        return pts.reshape(shape)

    # -- the navigation function ----------------------------------------------------------------

    def evaluate(self, x: ArrayLike, g: ArrayLike) -> NavEval:
        """φ, log φ, ∇φ and the unit descent direction at points ``x`` for goals ``g`` (ENU, m)."""
        xn, gn, shape = self._normalise(x, g)
        out = self._evaluate(xn, gn)
        return NavEval(*(a.reshape(shape + a.shape[1:]) for a in out))

    def value(self, x: ArrayLike, g: ArrayLike) -> NDArray[np.float64]:
        """φ(x, g) in [0, 1]; 1 on and outside the boundaries, 0 only at the goal."""
        return self.evaluate(x, g).phi

    def log_value(self, x: ArrayLike, g: ArrayLike) -> NDArray[np.float64]:
        """Log φ(x, g) (≤ 0), accurate where φ is within 1e-16 of 1."""
        return self.evaluate(x, g).log_phi

    def gradient(self, x: ArrayLike, g: ArrayLike) -> NDArray[np.float64]:
        """∇_x φ(x, g) in 1/m, ENU, shape (..., 3); NaN outside the free space."""
        return self.evaluate(x, g).gradient_enu

    def _evaluate(self, x: NDArray, g: NDArray) -> tuple[NDArray, ...]:
        P, M = len(x), len(self._q)
        phi, log_phi, free = np.empty(P), np.empty(P), np.empty(P, bool)
        grad, descent = np.empty((P, 3)), np.empty((P, 3))
        c, gc = np.empty((P, M)), np.empty((P, M, 3))
        _evaluate_kernel(np.ascontiguousarray(x), np.ascontiguousarray(g), self._q, self._a, self._kind,
                         self._s, self._sign, self._rho, self._k_c, self._scale, self.kappa,
                         math.log(self.lam), math.log(self.lam_sq), phi, log_phi, grad, descent, free, c, gc,
                         np.empty((10, M)), np.empty((8, M, 3)))
        return phi, log_phi, grad, descent, free, c, gc


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _evaluate_kernel(x: NDArray, g: NDArray, q: NDArray, a: NDArray, kind: NDArray, s: NDArray,
                     sign: NDArray, rho: NDArray, k_c: NDArray, scale: float, kappa: float, log_lam: float,
                     log_lam_sq: float, phi: NDArray, log_phi: NDArray, grad: NDArray, descent: NDArray,
                     free: NDArray, c_all: NDArray, gc_all: NDArray, work: NDArray,
                     work3: NDArray) -> None:  # pragma: no cover - compiled
    """φ, log φ, ∇φ (1/m), descent, free, clearance and ∇clearance at points ``x`` for goals ``g``.

    ``x`` are normalised points. The results are written into the arrays passed (the kernel
    allocates nothing, which keeps its compilation short); ``work`` (10, M) and ``work3``
    (8, M, 3) are scratch space.

    The equations of the module docstring, point by point (index 0 the workspace, 1.. the
    obstacles mapped onto spheres by h); see ``NavigationFunction.evaluate``.
    """
    P, M = x.shape[0], q.shape[0]
    K = M - 1
    m, beta, ls, sig, oms, dist, n, bt, lb = (work[0], work[1], work[2], work[3], work[4], work[5], work[6],
                                              work[7], work[8])
    gm, d, G, Gs = work3[0], work3[1], work3[2], work3[3]
    Tx, Tq, e, gn = work3[4], work3[5], work3[6], work3[7]
    for p in range(P):
        x0, x1, x2 = x[p, 0], x[p, 1], x[p, 2]
        ok = True
        for i in range(M):
            d[i, 0], d[i, 1], d[i, 2] = x0 - q[i, 0], x1 - q[i, 1], x2 - q[i, 2]
            m[i], gm[i, 0], gm[i, 1], gm[i, 2] = _gauge_one(x0, x1, x2, q[i], a[i], kind[i], s[i])
            c_all[p, i], gc_all[p, i, 0], gc_all[p, i, 1], gc_all[p, i, 2] = _clearance_one(
                m[i], gm[i, 0], gm[i, 1], gm[i, 2], k_c[i], scale)
            ok &= sign[i] * (m[i] - 1.0) > 0.0
        # Workspace: its star-world function enters the product directly.
        beta0 = max(sign[0] * (m[0] - 1.0), 0.0)
        xg0, xg1, xg2 = x0 - g[p, 0], x1 - g[p, 1], x2 - g[p, 2]
        gamma = xg0 * xg0 + xg1 * xg1 + xg2 * xg2
        lgam = math.log(max(gamma, _TINY))
        LS = 0.0
        for j in range(K):
            beta[j] = sign[j + 1] * (m[j + 1] - 1.0)
            lb[j] = math.log(max(beta[j], _TINY))
            ls[j] = lb[j] - math.log1p(max(beta[j], 0.0))      # log of the capped factor β/(1 + β)
            LS += ls[j]
        # Analytic switches σ_j = 1 / (1 + exp(r_j)), r_j = log(λ_sq β_j / (γ β̄_j)).
        Ss0 = Ss1 = Ss2 = 0.0
        h0, h1, h2 = x0, x1, x2
        for j in range(K):
            r = log_lam_sq + lb[j] - lgam - (LS - ls[j])
            sig[j] = _expit(-r)
            oms[j] = _expit(r)
            bpos = beta[j] if beta[j] > 0.0 else 1.0
            cap = 1.0 + max(beta[j], 0.0)
            for k in range(3):
                G[j, k] = gm[j + 1, k] / bpos
                Gs[j, k] = G[j, k] / cap
            Ss0, Ss1, Ss2 = Ss0 + Gs[j, 0], Ss1 + Gs[j, 1], Ss2 + Gs[j, 2]
            # Radial map T_j onto the sphere of radius ρ_j.
            dd = d[j + 1]
            dist[j] = max(math.sqrt(dd[0] * dd[0] + dd[1] * dd[1] + dd[2] * dd[2]), _TINY)
            n[j] = math.sqrt(max(m[j + 1], 0.0))
            rn = rho[j + 1] * n[j]
            n2 = 2 * max(n[j], _TINY)
            for k in range(3):
                e[j, k] = dd[k] / dist[j]
                T = q[j + 1, k] + rn * e[j, k]
                gn[j, k] = gm[j + 1, k] / n2
                Tx[j, k] = T - x[p, k]
                Tq[j, k] = T - q[j + 1, k]
        for j in range(K):
            h0, h1, h2 = h0 + sig[j] * Tx[j, 0], h1 + sig[j] * Tx[j, 1], h2 + sig[j] * Tx[j, 2]
        llb = log_lam + math.log(max(beta0, _TINY))
        sGt0 = sGt1 = sGt2 = 0.0
        for j in range(K):
            # δ_j = h − T_j = (1 − σ_j)(x − T_j) + Σ_{i≠j} σ_i (T_i − x), without cancellation.
            dl0, dl1, dl2 = -oms[j] * Tx[j, 0], -oms[j] * Tx[j, 1], -oms[j] * Tx[j, 2]
            o0 = o1 = o2 = 0.0
            for i in range(K):
                if i != j:
                    o0, o1, o2 = o0 + sig[i] * Tx[i, 0], o1 + sig[i] * Tx[i, 1], o2 + sig[i] * Tx[i, 2]
            dl0, dl1, dl2 = dl0 + o0, dl1 + o1, dl2 + o2
            rj = rho[j + 1]
            bt[j] = (rj * rj * beta[j] + 2 * (Tq[j, 0] * dl0 + Tq[j, 1] * dl1 + Tq[j, 2] * dl2)
                     + (dl0 * dl0 + dl1 * dl1 + dl2 * dl2))
            ok &= bt[j] > 0.0
            btp = bt[j] if bt[j] > 0.0 else 1.0
            sGt0 += 2 * (h0 - q[j + 1, 0]) / btp
            sGt1 += 2 * (h1 - q[j + 1, 1]) / btp
            sGt2 += 2 * (h2 - q[j + 1, 2]) / btp
            llb += math.log(max(bt[j], _TINY))
        yg0, yg1, yg2 = h0 - g[p, 0], h1 - g[p, 1], h2 - g[p, 2]
        J = yg0 * yg0 + yg1 * yg1 + yg2 * yg2
        lJ = math.log(J) if J > 0.0 else -np.inf
        sarg = llb - kappa * lJ
        lphi = -_logaddexp(0.0, sarg) / kappa
        w = _expit(sarg)
        phi_over_J = math.exp(-_logaddexp(kappa * lJ, llb) / kappa)
        Jk = J / kappa
        uy0, uy1, uy2 = 2 * yg0 - Jk * sGt0, 2 * yg1 - Jk * sGt1, 2 * yg2 - Jk * sGt2
        # Dhᵀ u_y with Dh = I + Σ σ_j (DT_j − I) + Σ (T_j − x) ∇σ_jᵀ, without forming matrices.
        gam = max(gamma, _TINY)
        Gam0, Gam1, Gam2 = 2 * xg0 / gam, 2 * xg1 / gam, 2 * xg2 / gam
        sd0 = sd1 = sd2 = 0.0
        gs0 = gs1 = gs2 = 0.0
        for j in range(K):
            eu = e[j, 0] * uy0 + e[j, 1] * uy1 + e[j, 2] * uy2
            nd = n[j] / dist[j]
            rj = rho[j + 1]
            sd0 += sig[j] * (rj * (gn[j, 0] * eu + nd * (uy0 - e[j, 0] * eu)) - uy0)
            sd1 += sig[j] * (rj * (gn[j, 1] * eu + nd * (uy1 - e[j, 1] * eu)) - uy1)
            sd2 += sig[j] * (rj * (gn[j, 2] * eu + nd * (uy2 - e[j, 2] * eu)) - uy2)
            csig = sig[j] * oms[j]
            txu = Tx[j, 0] * uy0 + Tx[j, 1] * uy1 + Tx[j, 2] * uy2
            gs0 += -csig * (G[j, 0] - Gam0 - (Ss0 - Gs[j, 0])) * txu
            gs1 += -csig * (G[j, 1] - Gam1 - (Ss1 - Gs[j, 1])) * txu
            gs2 += -csig * (G[j, 2] - Gam2 - (Ss2 - Gs[j, 2])) * txu
        b0 = beta0 if beta0 > 0.0 else 1.0
        ux0 = uy0 + sd0 + gs0 - Jk * (-gm[0, 0] / b0)
        ux1 = uy1 + sd1 + gs1 - Jk * (-gm[0, 1] / b0)
        ux2 = uy2 + sd2 + gs2 - Jk * (-gm[0, 2] / b0)
        un = math.sqrt(ux0 * ux0 + ux1 * ux1 + ux2 * ux2)
        free[p] = ok
        if ok:
            phi[p], log_phi[p] = math.exp(lphi), lphi
            f = phi_over_J * w
            grad[p, 0], grad[p, 1], grad[p, 2] = f * ux0 / scale, f * ux1 / scale, f * ux2 / scale
            if un > 0.0:
                descent[p, 0], descent[p, 1], descent[p, 2] = -ux0 / un, -ux1 / un, -ux2 / un
            else:
                descent[p, 0] = descent[p, 1] = descent[p, 2] = 0.0
        else:
            phi[p], log_phi[p] = 1.0, 0.0
            grad[p, 0] = grad[p, 1] = grad[p, 2] = np.nan
            descent[p, 0] = descent[p, 1] = descent[p, 2] = 0.0


@numba.njit(cache=True)
def _expit(v: float) -> float:  # pragma: no cover - compiled
    """The logistic function ``1 / (1 + exp(−v))`` (as scipy.special.expit computes it)."""
    return 1.0 / (1.0 + math.exp(-v))


@numba.njit(cache=True)
def _logaddexp(u: float, v: float) -> float:  # pragma: no cover - compiled
    """``log(exp(u) + exp(v))`` without overflow (as numpy.logaddexp computes it)."""
    if u == v:
        return u + math.log(2.0)
    t = u - v
    if t > 0.0:
        return u + math.log1p(math.exp(-t))
    return v + math.log1p(math.exp(t))
