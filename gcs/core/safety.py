"""Minimally invasive safety filter on a vehicle's commanded velocity (beyond the paper).

In the paper the navigation functions ignore the other vehicles, and two of them
came closer than d1 while approaching the target. Here every vehicle's planner
passes its desired velocity (eq. 8) through this filter, which returns the
velocity closest to it (least squares) that satisfies a set of control-barrier
half-spaces ``a_k · v ≥ b_k``:

* **Other vehicles, reciprocal.** With ``h_j = ‖p − p_j‖ − d1`` the pair stays
  apart if ``ḣ_j = u_j · (v − v_j) ≥ −α h_j`` (``u_j`` the unit vector from j to
  this vehicle). The neighbour's next velocity is not known, so each vehicle
  takes half, in the frame moving with what the neighbour was last commanded
  (where its reference velocity is heading, ``r_j = v_d,j + τ a_j``, the output of
  its filter up to the acceleration bound: the reference velocity itself lags that
  by the smoothing's τ, and a vehicle following a braking one closed on it at the
  deceleration times τ), but only where that frame lets it follow:
  ``u_j · v ≥ −(α/2) h_j + min(u_j · r_j, 0)``. A neighbour moving away
  (``u_j · r_j < 0``) may be followed at its speed -- without that a formation
  moving at the target's speed would be held back -- and a neighbour that is stuck
  (boxed in by an obstacle) stops the one closing on it. A neighbour coming
  closer (``u_j · r_j > 0``) is *not* fled from: keeping clear of a vehicle ahead
  is the follower's duty, by its own row about this vehicle (which it takes in
  this vehicle's frame). Fleeing too -- the full ``u_j · r_j`` -- made the rows
  of a crowd jointly infeasible: with fifty vehicles converging on the target,
  one whose way was blocked (by an obstacle, the floor, the vehicle ahead) was
  asked both to stop and to run ahead of the ones behind at their speed, and
  Hildreth's compromise let pairs close to 0.8 m (``d1`` = 1.5 m). Now every
  vehicle row has ``b ≤ 0`` while ``h_j ≥ 0``, so holding still satisfies them
  all. Where the neighbours' references are not known (a lone ``Planner``), the
  goal's velocity stands in for them.
* **Static boundaries.** A barrier ``c_i`` (a conservative distance to an
  inflated obstacle or to the shrunk geofence, ``NavigationFunction.clearance``)
  gives ``∇c_i · v ≥ −α_s c_i``. The navigation function alone keeps its flow
  lines out of the obstacles only in continuous time; with κ = 50 its
  repulsive layer is centimetres thin, thinner than one 100 Hz step at 3 m/s,
  and the acceleration bound of the planner would carry the reference through it.

Why a filter and not moving obstacles in φ: a moving obstacle would have to be
a sphere of radius d1 around every neighbour in the navigation function,
changing the topology of the free space at 100 Hz (goals of a formation sit
exactly d1 apart, on each other's boundaries, where φ is not defined), and the
neighbours' spheres would overlap the static obstacles whenever a neighbour
flies close to one, so the world would stop being a valid sphere world. The
filter leaves φ and its convergence untouched whenever no constraint is
active, its correction is the smallest possible, it is a projection on a
convex polyhedron (solved by Hildreth's dual coordinate ascent, compiled with
numba: a formation of fifty vehicles packed d1 apart keeps dozens of conflicting
rows per vehicle engaged, and their sweeps cost tens of milliseconds per cycle
in Python), and its feasibility is known: the polyhedron contains v = 0 whenever
the vehicle is outside every barrier and the target's row does not push (every
row then has ``b ≤ 0``), so holding still is always a way out.
A tangential "keep right" term (a turn about +z) breaks the symmetric
dead-locks of head-on encounters without loosening any constraint.

All vectors ENU, metres and m/s; arrays in, arrays out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "SafetyResult",
    "barrier_rows",
    "fleet_vehicle_rows",
    "project_velocity",
    "vehicle_rows",
]

@dataclass(frozen=True)
class SafetyResult:
    """Output of the filter.

    Attributes
    ----------
    vel_enu : ndarray (..., 3)
        Filtered velocity, m/s, ENU, with ‖v‖ ≤ v_max.
    active : ndarray of int (...)
        Number of constraints active (multiplier > 0) at the solution.
    residual_m_s : ndarray (...)
        Largest constraint violation left, m/s (0 when the constraints are jointly
        feasible; > 0 only when the vehicle is already inside a barrier and boxed in).
    """

    vel_enu: NDArray[np.float64]
    active: NDArray[np.int_]
    residual_m_s: NDArray[np.float64]


def vehicle_rows(pos_enu: ArrayLike, others_pos_enu: ArrayLike, d_min_m: float, alpha: float,
                 range_m: float, frame_vel_enu: ArrayLike | None = None,
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Reciprocal barrier rows ``u_j · v ≥ −(α/2)(‖p − p_j‖ − d_min) + min(u_j · v_f, 0)`` within range.

    Parameters
    ----------
    pos_enu : (3,) own position, m.
    others_pos_enu : (M, 3) other vehicles' positions, m (M may be 0).
    d_min_m : separation to keep (d1 of eq. 3d), m.
    alpha : barrier rate α, 1/s.
    range_m : neighbours farther than this are ignored, m.
    frame_vel_enu : (3,) or (M, 3) velocity ``v_f`` of the frame in which each neighbour is
        assumed to hold still, m/s: one for all (the goal's velocity, the target's, common
        to a formation) or one per neighbour (where its reference is heading); None: the ground
        frame. Only the part of it moving away from this vehicle enters (``min(u_j · v_f, 0)``,
        see the module docstring): without it a formation moving at the target's speed would
        be held back (the trailing vehicle may not close on the leader, which "might be standing
        still", and would lag by ``2 ‖v_f‖/α`` metres); a neighbour coming closer is not fled from.

    Returns
    -------
    A : (K, 3) unit rows; b : (K,) m/s.
    """
    p = np.asarray(pos_enu, float)
    o = np.asarray(others_pos_enu, float).reshape(-1, 3)
    d = p - o
    dist = np.linalg.norm(d, axis=1)
    near = (dist < range_m) & (dist > 0.0)
    u = d[near] / dist[near, None]
    b = -0.5 * alpha * (dist[near] - d_min_m)
    if frame_vel_enu is not None:
        fv = np.asarray(frame_vel_enu, float)
        toward = u @ fv if fv.ndim == 1 else np.einsum("kj,kj->k", u, fv.reshape(-1, 3)[near])
        b = b + np.minimum(toward, 0.0)
    return u, b


def fleet_vehicle_rows(pos_enu: ArrayLike, d_min_m: float, alpha: float, range_m: float,
                       frame_vel_enu: ArrayLike | None = None,
                       ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``vehicle_rows`` for a whole fleet at once, for a batched planner cycle.

    Parameters
    ----------
    pos_enu : (N, 3) positions of all vehicles, m.
    frame_vel_enu : (N, 3) velocity of each vehicle's frame, m/s, or None (the ground frame):
        the row of vehicle i about vehicle j is taken in *j's* frame (where its reference is
        heading), where j moves away from i (``vehicle_rows``).

    Returns
    -------
    A : (N, N − 1, 3); b : (N, N − 1). Row j of vehicle i is about the j-th other vehicle;
    pairs farther than ``range_m`` (or coincident) are inactive rows (zero, ``b = −inf``).
    """
    p = np.ascontiguousarray(np.asarray(pos_enu, float).reshape(-1, 3))
    frames = (np.zeros((0, 3)) if frame_vel_enu is None
              else np.ascontiguousarray(np.asarray(frame_vel_enu, float).reshape(len(p), 3)))
    n = len(p)
    A, b = np.zeros((n, max(n - 1, 0), 3)), np.full((n, max(n - 1, 0)), -np.inf)
    _fleet_rows_kernel(p, float(d_min_m), float(alpha), float(range_m), frames, A, b)
    return A, b


@numba.njit(cache=True, nogil=True)
def _fleet_rows_kernel(p: NDArray, d_min_m: float, alpha: float, range_m: float, frames: NDArray,
                       A: NDArray, b: NDArray) -> None:  # pragma: no cover - compiled
    """``fleet_vehicle_rows`` written into ``A`` (zeros) and ``b`` (−inf).

    No frame velocities are used when ``frames`` has no rows.
    """
    n, m = A.shape[0], A.shape[1]
    for i in range(n):
        for k in range(m):
            j = k if k < i else k + 1
            d0, d1, d2 = p[i, 0] - p[j, 0], p[i, 1] - p[j, 1], p[i, 2] - p[j, 2]
            dist = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            if dist < range_m and dist > 0.0:
                u0, u1, u2 = d0 / dist, d1 / dist, d2 / dist
                A[i, k, 0], A[i, k, 1], A[i, k, 2] = u0, u1, u2
                bk = -0.5 * alpha * (dist - d_min_m)
                if frames.shape[0] > 0:
                    bk = bk + min(u0 * frames[j, 0] + u1 * frames[j, 1] + u2 * frames[j, 2], 0.0)
                b[i, k] = bk


def barrier_rows(c: ArrayLike, grad_c: ArrayLike, alpha: float,
                 range_m: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Rows ``∇c_i · v ≥ −α c_i`` for static barriers ``c_i`` (m), batched over leading axes.

    ``c`` is (..., K) and ``grad_c`` (..., K, 3). Barriers farther than ``range_m`` become
    inactive rows (zero row, ``b = −inf``) so that batches keep one shape.
    """
    c = np.asarray(c, float)
    g = np.asarray(grad_c, float)
    near = c < range_m
    return np.where(near[..., None], g, 0.0), np.where(near, -alpha * c, -np.inf)


def project_velocity(vel_nom_enu: ArrayLike, A: ArrayLike, b: ArrayLike, v_max: float, *,
                     keep_right: float = 0.0, n_reciprocal: int = 0, max_sweeps: int = 100,
                     tol: float = 1e-9) -> SafetyResult:
    """The velocity nearest to ``vel_nom_enu`` with ``A v ≥ b`` and ‖v‖ ≤ v_max; batched.

    Parameters
    ----------
    vel_nom_enu : (..., 3) nominal velocity, m/s.
    A, b : (..., K, 3), (..., K) constraint rows; a zero row with ``b = −inf`` is inactive.
        The first ``n_reciprocal`` rows are other vehicles, the rest static barriers.
    v_max : speed bound, m/s. Scaling towards 0 keeps every row with b ≤ 0 satisfied.
    keep_right : gain of the tangential tie-break. Each active row adds
        ``keep_right μ_k t_k`` to the nominal, ``t_k = e_z × a_k``: for other vehicles
        always this way round (both vehicles of a pair then turn the same way about
        each other), for static barriers signed along the nominal's own tangential
        component (so it never opposes the way the navigation function slides round
        an obstacle, and only chooses at a saddle). The projection is then solved
        again from the shifted nominal, so no constraint is loosened.
        If the rows conflict (they cannot all hold: a vehicle already inside a barrier,
        or fleeing the target), Hildreth's sweeps end in a compromise that violates each
        a little (``residual_m_s`` > 0): giving the static rows precedence instead let a
        squeezed vehicle fly into its neighbour, and scaling the velocity down until the
        rows with ``b ≤ 0`` hold (braking) let the vehicles behind, which follow it in the
        frame of where its reference is heading, run into it (lockstep, 30 and 40 vehicles:
        pairs 0.06 m closer).
    max_sweeps, tol : Hildreth iteration limit and tolerance (m/s).

    Returns
    -------
    SafetyResult with arrays of the batch shape (``vel_enu`` (..., 3)).

    Notes
    -----
    Hildreth's dual coordinate ascent for min ½‖v − v0‖² s.t. A v ≥ b: ``v = v0 + Aᵀ μ``,
    ``μ ≥ 0``; each sweep takes the rows in order, ``μ_k ← max(0, μ_k + (b_k − a_k · v)/‖a_k‖²)``,
    ``v ← v + Δμ_k a_k``, until no multiplier moves by more than ``tol`` (as a velocity,
    ``|Δμ_k| ‖a_k‖``) in a sweep. A member whose nominal satisfies every row is left as it is.
    Rows with ``b = −inf`` or a zero normal are skipped. Compiled (numba), one call for the batch.
    """
    v0 = np.asarray(vel_nom_enu, float)
    A = np.asarray(A, float)
    b = np.asarray(b, float)
    shape = v0.shape[:-1]
    K = b.shape[-1] if b.ndim else 0
    v0 = v0.reshape(-1, 3)
    A = A.reshape(-1, K, 3)
    b = b.reshape(-1, K)
    if not (np.all(np.isfinite(v0)) and np.all(np.isfinite(A)) and not np.any(np.isnan(b))
            and not np.any(b == np.inf)):
        raise ValueError("project_velocity: non-finite input")
    P = len(v0)
    v, active, resid = np.empty((P, 3)), np.empty(P, np.int64), np.empty(P)
    _project_kernel(np.ascontiguousarray(v0), np.ascontiguousarray(A), np.ascontiguousarray(b), float(v_max),
                    float(keep_right), int(n_reciprocal), int(max_sweeps), float(tol), v, active, resid,
                    np.empty(K), np.empty(K, np.int64), np.empty((3, K)))
    return SafetyResult(v.reshape(*shape, 3), active.reshape(shape), resid.reshape(shape))


@numba.njit(cache=True, nogil=True)
def _project_kernel(v0: NDArray, A: NDArray, b: NDArray, v_max: float, keep_right: float,
                    n_reciprocal: int, max_sweeps: int, tol: float, v: NDArray, active: NDArray,
                    resid: NDArray, mu: NDArray, rows: NDArray,
                    scratch: NDArray) -> None:  # pragma: no cover - compiled
    """``project_velocity`` on (P, 3), (P, K, 3), (P, K), written into the arrays passed.

    The results go into velocities ``v`` (P, 3), active counts ``active`` (P,) and residuals
    ``resid`` (P,) (the kernel allocates nothing, which keeps its compilation short); ``mu``,
    ``rows`` (K,) and ``scratch`` (3, K) are work space.
    """
    P, K = b.shape
    for p in range(P):
        Ap, bp = A[p], b[p]
        x, y, z, n_active = _hildreth_member(v0[p, 0], v0[p, 1], v0[p, 2], Ap, bp, mu, rows, scratch,
                                             max_sweeps, tol)
        if keep_right > 0.0 and n_active > 0:
            # Tie-break: shift the nominal along t_k = e_z × a_k of the active rows and solve again.
            sx, sy = 0.0, 0.0
            for k in range(K):
                if mu[k] > 0.0:
                    tx, ty = -Ap[k, 1], Ap[k, 0]
                    sign = 1.0
                    if k >= n_reciprocal and tx * v0[p, 0] + ty * v0[p, 1] < 0.0:
                        sign = -1.0
                    sx += mu[k] * sign * tx
                    sy += mu[k] * sign * ty
            x, y, z, n_active = _hildreth_member(v0[p, 0] + keep_right * sx, v0[p, 1] + keep_right * sy,
                                                 v0[p, 2], Ap, bp, mu, rows, scratch, max_sweeps, tol)
        speed = math.sqrt(x * x + y * y + z * z)
        if speed > v_max:
            scale = v_max / max(speed, 1e-300)
            x, y, z = x * scale, y * scale, z * scale
        v[p, 0], v[p, 1], v[p, 2] = x, y, z
        worst = 0.0
        for k in range(K):
            worst = max(worst, bp[k] - (Ap[k, 0] * x + Ap[k, 1] * y + Ap[k, 2] * z))
        resid[p] = worst if worst > tol else 0.0
        active[p] = n_active
    return v, active, resid


@numba.njit(cache=True, nogil=True)
def _hildreth_member(x: float, y: float, z: float, A: NDArray, b: NDArray, mu: NDArray, rows: NDArray,
                     scratch: NDArray, max_sweeps: int, tol: float,
                     ) -> tuple[float, float, float, int]:  # pragma: no cover - compiled
    """Hildreth's dual coordinate ascent for min ½‖v − v0‖² s.t. A v ≥ b, v0 = (x, y, z): v = v0 + Aᵀ μ.

    ``μ_k ← max(0, μ_k + (b_k − a_k · v)/‖a_k‖²)``, ``v ← v + Δμ_k a_k`` over the rows (those with
    ``b = −inf`` or a zero normal skipped), until no multiplier moves by more than ``tol`` (as a
    velocity, ``|Δμ_k| ‖a_k‖``) in a sweep or ``max_sweeps`` sweeps are done. A nominal that
    already satisfies every row is returned as it is. Returns v and the number of rows with
    μ_k > 0; writes μ into ``mu`` (K,); ``rows`` (K,) and ``scratch`` (3, K) are work space.
    """
    K = b.shape[0]
    for k in range(K):
        mu[k] = 0.0
    violated = False
    for k in range(K):
        if A[k, 0] * x + A[k, 1] * y + A[k, 2] * z < b[k] - tol:
            violated = True
            break
    if not violated:
        return x, y, z, 0
    norm2, norm, wake = scratch[0], scratch[1], scratch[2]
    n_rows = 0
    for k in range(K):
        n2 = A[k, 0] * A[k, 0] + A[k, 1] * A[k, 1] + A[k, 2] * A[k, 2]
        if n2 > 0.0 and b[k] > -np.inf:
            rows[n_rows] = k
            norm2[n_rows] = n2
            norm[n_rows] = math.sqrt(n2)
            wake[n_rows] = 0.0
            n_rows += 1
    # A row with μ = 0 and slack s (a · v − b ≥ 0) cannot be violated before v has travelled
    # s / ‖a‖; until then its update is μ = 0 again, and it is skipped. ``moved`` is the length of
    # v's path so far, ``wake`` where on it each resting row must be looked at again. A crowd's
    # member has rows for fifty neighbours, most of them slack: same iterates, a fraction of the work.
    moved = 0.0
    for _ in range(max_sweeps):
        change = 0.0
        for r in range(n_rows):
            k = rows[r]
            if mu[k] == 0.0 and moved < wake[r]:
                continue
            a0, a1, a2 = A[k, 0], A[k, 1], A[k, 2]
            slack = (a0 * x + a1 * y + a2 * z) - b[k]
            new = mu[k] - slack / norm2[r]
            if new <= 0.0:
                new = 0.0
            dm = new - mu[k]
            if dm != 0.0:
                x += dm * a0
                y += dm * a1
                z += dm * a2
                mu[k] = new
                step = abs(dm) * norm[r]
                moved += step
                change = max(change, step)
            if new == 0.0:
                # Resting: its slack now is the old one plus what the step along a itself added.
                wake[r] = moved + max(slack + dm * norm2[r], 0.0) / norm[r]
        if change < tol:
            break
    n_active = 0
    for k in range(K):
        n_active += mu[k] > 0.0
    return x, y, z, n_active
