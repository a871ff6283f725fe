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

Every function takes positions in the ENU world frame in metres, arrays of
shape ``(..., 3)``; position and goal broadcast against each other.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import expit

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
        self._box = np.flatnonzero(self._kind == _KIND_BOX)
        self._cyl = np.flatnonzero(self._kind == _KIND_CYL)
        self._sph = np.flatnonzero(self._kind == _KIND_SPH)
        self._offdiag = 1.0 - np.eye(len(kinds) - 1)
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

    def _gauges(self, xn: NDArray) -> tuple[NDArray, NDArray, NDArray]:
        """Squared gauges m (P, M), ∇m (P, M, 3) in normalised units, and d = x − q_i (P, M, 3)."""
        d = xn[:, None, :] - self._q[None]
        y = d / self._a[None]
        Y2 = y * y
        P, M = d.shape[:2]
        m = np.empty((P, M))
        gy = np.empty((P, M, 3))
        if self._box.size:
            b = self._box
            yb, Yb = y[:, b], Y2[:, b]
            m1, d1u, d1v = _squircle_sq(Yb[..., 0], Yb[..., 1], self._s[b])
            m3, dU, dV = _squircle_sq(m1, Yb[..., 2], self._s[b])
            m[:, b] = m3
            gy[:, b, 0] = dU * d1u * 2 * yb[..., 0]
            gy[:, b, 1] = dU * d1v * 2 * yb[..., 1]
            gy[:, b, 2] = dV * 2 * yb[..., 2]
        if self._cyl.size:
            c = self._cyl
            yc, Yc = y[:, c], Y2[:, c]
            m3, dU, dV = _squircle_sq(Yc[..., 0] + Yc[..., 1], Yc[..., 2], self._s[c])
            m[:, c] = m3
            gy[:, c, 0] = dU * 2 * yc[..., 0]
            gy[:, c, 1] = dU * 2 * yc[..., 1]
            gy[:, c, 2] = dV * 2 * yc[..., 2]
        if self._sph.size:
            p = self._sph
            m[:, p] = Y2[:, p].sum(axis=-1)
            gy[:, p] = 2 * y[:, p]
        return m, gy / self._a[None], d

    def _normalise(self, x: ArrayLike, g: ArrayLike) -> tuple[NDArray, NDArray, tuple[int, ...]]:
        x = np.asarray(x, dtype=float)
        g = np.asarray(g, dtype=float)
        if x.shape[-1:] != (3,) or g.shape[-1:] != (3,):
            raise ValueError(f"positions must have shape (..., 3); got {x.shape} and {g.shape}")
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
        Used by ``gcs.safety`` as control-barrier functions.
        """
        xn, _, shape = self._normalise(x, x)
        m, gm, _ = self._gauges(xn)
        c, gc = self._clearance(m, gm)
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
        pts = xa.reshape(-1, 3)
        for _ in range(iterations):
            c, gc = self.clearance(pts)
            worst = np.argmin(c, axis=1)
            rows = np.arange(len(pts))
            short = margin_m - c[rows, worst]
            if not np.any(short > 0.0):
                break
            g = gc[rows, worst]
            n2 = np.maximum(np.einsum("pk,pk->p", g, g), _TINY)
            pts = pts + np.where(short > 0.0, short / n2, 0.0)[:, None] * g
        return pts.reshape(shape)

    def _clearance(self, m: NDArray, gm: NDArray) -> tuple[NDArray, NDArray]:
        n = np.sqrt(np.maximum(m, _TINY))
        k = self._sign * self._amin_m
        return k * (n - 1.0), (k / self._scale)[None, :, None] * gm / (2 * n[..., None])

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
        """log φ(x, g) (≤ 0), accurate where φ is within 1e-16 of 1."""
        return self.evaluate(x, g).log_phi

    def gradient(self, x: ArrayLike, g: ArrayLike) -> NDArray[np.float64]:
        """∇_x φ(x, g) in 1/m, ENU, shape (..., 3); NaN outside the free space."""
        return self.evaluate(x, g).gradient_enu

    def _evaluate(self, x: NDArray, g: NDArray) -> tuple[NDArray, ...]:
        kappa = self.kappa
        m_all, gm_all, d = self._gauges(x)
        m, gm = m_all, gm_all
        beta_all = self._sign * (m - 1.0)                    # star-world β_i / ρ_i², (P, M)
        free = np.all(beta_all > 0.0, axis=1)
        # Workspace (index 0): its star-world function enters the product directly.
        beta0 = np.maximum(beta_all[:, 0], 0.0)
        gbeta0 = -gm[:, 0]
        # Obstacles (1..M-1): mapped onto spheres by h.
        rho, q, d, m, gm = self._rho[1:], self._q[1:], d[:, 1:], m[:, 1:], gm[:, 1:]
        beta = beta_all[:, 1:]
        lb = np.log(np.maximum(beta, _TINY))
        ls = lb - np.log1p(np.maximum(beta, 0.0))            # log of the capped factor β/(1 + β)
        LS = ls.sum(axis=1, keepdims=True)
        xg = x - g
        gamma = np.einsum("pk,pk->p", xg, xg)
        lgam = np.log(np.maximum(gamma, _TINY))[:, None]
        # Analytic switches σ_i = 1 / (1 + exp(r_i)), r_i = log(λ_sq β_i / (γ β̄_i)).
        r = math.log(self.lam_sq) + lb - lgam - (LS - ls)
        sigma = expit(-r)
        one_minus_sigma = expit(r)
        csig = sigma * one_minus_sigma
        G = gm / np.where(beta > 0.0, beta, 1.0)[..., None]
        Gs = G / (1.0 + np.maximum(beta, 0.0))[..., None]
        Ss = Gs.sum(axis=1, keepdims=True)
        Gam = (2 * xg / np.maximum(gamma, _TINY)[:, None])[:, None, :]
        grad_sigma = -csig[..., None] * (G - Gam - (Ss - Gs))  # (P, K, 3)
        # Radial maps T_i and their Jacobians.
        dist = np.maximum(np.sqrt(np.einsum("pmk,pmk->pm", d, d)), _TINY)
        e = d / dist[..., None]
        n = np.sqrt(np.maximum(m, 0.0))
        T = q[None] + (rho * n)[..., None] * e
        gn = gm / (2 * np.maximum(n, _TINY))[..., None]
        Tx = T - x[:, None, :]
        h = x + np.einsum("pm,pmk->pk", sigma, Tx)
        # δ_i = h − T_i = (1 − σ_i)(x − T_i) + Σ_{j≠i} σ_j (T_j − x), without cancellation.
        delta = (-one_minus_sigma)[..., None] * Tx + np.einsum("im,pm,pmk->pik", self._offdiag, sigma, Tx)
        Tq = T - q[None]
        bt = rho**2 * beta + 2 * np.einsum("pmk,pmk->pm", Tq, delta) + np.einsum("pmk,pmk->pm", delta, delta)
        free &= np.all(bt > 0.0, axis=1)
        Gt = 2 * (h[:, None, :] - q[None]) / np.where(bt > 0.0, bt, 1.0)[..., None]
        yg = h - g
        J = np.einsum("pk,pk->p", yg, yg)
        with np.errstate(divide="ignore"):
            lJ = np.log(J)
        llb = (math.log(self.lam) + np.log(np.maximum(beta0, _TINY))
               + np.log(np.maximum(bt, _TINY)).sum(axis=1))
        sarg = llb - kappa * lJ
        log_phi = -np.logaddexp(0.0, sarg) / kappa
        w = expit(sarg)
        phi_over_J = np.exp(-np.logaddexp(kappa * lJ, llb) / kappa)
        u_y = 2 * yg - (J / kappa)[:, None] * Gt.sum(axis=1)
        G0 = gbeta0 / np.where(beta0 > 0.0, beta0, 1.0)[:, None]
        # Dhᵀ u_y with Dh = I + Σ σ_i (DT_i − I) + Σ (T_i − x) ∇σ_iᵀ and
        # DT_i = ρ_i (e_i ∇n_iᵀ + (n_i/‖x − q_i‖)(I − e_i e_iᵀ)), without forming matrices.
        eu = np.einsum("pmk,pk->pm", e, u_y)
        DTu = rho[None, :, None] * (gn * eu[..., None]
                                    + (n / dist)[..., None] * (u_y[:, None, :] - e * eu[..., None]))
        u_x = (u_y + np.einsum("pm,pmk->pk", sigma, DTu - u_y[:, None, :])
               + np.einsum("pmk,pm->pk", grad_sigma, np.einsum("pmk,pk->pm", Tx, u_y))
               - (J / kappa)[:, None] * G0)
        grad = (phi_over_J * w)[:, None] * u_x / self._scale
        un = np.linalg.norm(u_x, axis=1)
        descent = np.where((un > 0.0)[:, None], -u_x / np.where(un > 0.0, un, 1.0)[:, None], 0.0)
        phi = np.where(free, np.exp(log_phi), 1.0)
        log_phi = np.where(free, log_phi, 0.0)
        grad = np.where(free[:, None], grad, np.nan)
        descent = np.where(free[:, None], descent, 0.0)
        return (phi, log_phi, grad, descent, free, *self._clearance(m_all, gm_all))
