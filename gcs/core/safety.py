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

The separations the filter keeps are d1 and d2 plus the tracking error the team has shown
(``TrackingBound``, ``inward_errors``): the ground station earns its formation's margins in
flight instead of adding a fixed one, and the filter holds the measured positions that much
outside d1 and d2, so that a vehicle that errs by as much as it has shown is stopped before them.

The rows constrain the references' velocities, but a vehicle also closes the distance between
itself and its reference (its tracking lag ``ℓ_i``) whatever its reference does: a vehicle whose
attitude an acceleration step has thrown off falls ``ℓ`` behind and then flies that distance
on its own. A margin earned from members holding their goals does not cover that (lockstep: 30
vehicles converging, one thrown to 65° of tilt lagged its reference by 0.8 m for 0.7 s, less
than ``reanchor_m``, and flew to 1.29 m from a neighbour whose rows kept d1 plus 0.1 m).
So each pair also keeps ``d1 + ℓ_i + ℓ_j`` (``fleet_vehicle_rows``' ``lag_m``,
``gcs.core.planner.FleetPlanner.step``'s ``lag_floor_m``): measured positions that far apart are
still d1 apart once both lags are closed, and while a lag grows the neighbour is moved off (its
row's ``h`` goes below zero; rows that then conflict end in ``project_velocity``'s compromise).
The whole length of the lag counts, not its part towards the neighbour: a vehicle thrown off its
reference does not close its lag along it (the one above flew 0.4 m towards a neighbour its
reference kept 1.66 m from). Towards the target each vehicle keeps ``d2`` plus the part of its
lag towards the target, the quantity ``TrackingBound`` measures for d2's margin (``inward_errors``):
d2's margin costs about 17 % of the PMD bound per centimetre, and the whole length of the
centimetre-sized lags of a turning formation raised the flown bound 4 % (lockstep, two seeds;
with the part towards the target the paper mission's formation quality is unchanged,
``bench/bench_formation_quality.py``).
The larger of each of these and the earned separation is kept, not their sum: in formation the
lags are within the earned margins, so the formation is held as before; the sum pressed the
lower members of the crowd below the altitude floor (0.25 m against 0.3 m).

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
    "TrackingBound",
    "barrier_rows",
    "fleet_vehicle_rows",
    "inward_errors",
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
                       frame_vel_enu: ArrayLike | None = None, *, lag_m: ArrayLike | None = None,
                       lag_base_m: float | None = None,
                       ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``vehicle_rows`` for a whole fleet at once, for a batched planner cycle.

    Parameters
    ----------
    pos_enu : (N, 3) positions of all vehicles, m.
    frame_vel_enu : (N, 3) velocity of each vehicle's frame, m/s, or None (the ground frame):
        the row of vehicle i about vehicle j is taken in *j's* frame (where its reference is
        heading), where j moves away from i (``vehicle_rows``).
    lag_m : (N,) each vehicle's tracking lag ``ℓ_i``, m (>= 0), or None (none): the pair (i, j)
        keeps ``max(d_min_m, lag_base_m + ℓ_i + ℓ_j)`` instead of ``d_min_m`` (module docstring).
    lag_base_m : separation the lags are added to, m; None: ``d_min_m``.

    Returns
    -------
    A : (N, N − 1, 3); b : (N, N − 1). Row j of vehicle i is about the j-th other vehicle;
    pairs farther than ``range_m`` (or coincident) are inactive rows (zero, ``b = −inf``).
    """
    p = np.ascontiguousarray(np.asarray(pos_enu, float).reshape(-1, 3))
    frames = (np.zeros((0, 3)) if frame_vel_enu is None
              else np.ascontiguousarray(np.asarray(frame_vel_enu, float).reshape(len(p), 3)))
    n = len(p)
    lag = np.zeros(n) if lag_m is None else np.ascontiguousarray(np.asarray(lag_m, float).reshape(n))
    base = float(d_min_m) if lag_base_m is None else float(lag_base_m)
    A, b = np.zeros((n, max(n - 1, 0), 3)), np.full((n, max(n - 1, 0)), -np.inf)
    _fleet_rows_kernel(p, float(d_min_m), float(alpha), float(range_m), frames, lag, base, A, b)
    return A, b


@numba.njit(cache=True, nogil=True)
def _fleet_rows_kernel(p: NDArray, d_min_m: float, alpha: float, range_m: float, frames: NDArray,
                       lag: NDArray, base: float, A: NDArray,
                       b: NDArray) -> None:  # pragma: no cover - compiled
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
                bk = -0.5 * alpha * (dist - max(d_min_m, base + lag[i] + lag[j]))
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
                     keep_right: float | ArrayLike = 0.0, n_reciprocal: int = 0, max_sweeps: int = 100,
                     tol: float = 1e-9) -> SafetyResult:
    """The velocity nearest to ``vel_nom_enu`` with ``A v ≥ b`` and ‖v‖ ≤ v_max; batched.

    Parameters
    ----------
    vel_nom_enu : (..., 3) nominal velocity, m/s.
    A, b : (..., K, 3), (..., K) constraint rows; a zero row with ``b = −inf`` is inactive.
        The first ``n_reciprocal`` rows are other vehicles, the rest static barriers.
    v_max : speed bound, m/s. Scaling towards 0 keeps every row with b ≤ 0 satisfied.
    keep_right : gain of the tangential tie-break, >= 0: one for the batch or one per member,
        shape (...). Each active row adds ``keep_right μ_k t_k`` to the nominal,
        ``t_k = e_z × a_k``: for other vehicles always this way round (both vehicles of a pair
        then turn the same way about each other), for static barriers signed along the
        nominal's own tangential component (so it never opposes the way the navigation function slides round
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
    gains = np.ascontiguousarray(np.broadcast_to(np.asarray(keep_right, float), shape).reshape(P))
    if not (np.all(np.isfinite(gains)) and np.all(gains >= 0.0)):
        raise ValueError("project_velocity: keep_right must be finite and >= 0")
    v, active, resid = np.empty((P, 3)), np.empty(P, np.int64), np.empty(P)
    _project_kernel(np.ascontiguousarray(v0), np.ascontiguousarray(A), np.ascontiguousarray(b), float(v_max),
                    gains, int(n_reciprocal), int(max_sweeps), float(tol), v, active, resid,
                    np.empty(K), np.empty(K, np.int64), np.empty((3, K)))
    return SafetyResult(v.reshape(*shape, 3), active.reshape(shape), resid.reshape(shape))


@numba.njit(cache=True, nogil=True)
def _project_kernel(v0: NDArray, A: NDArray, b: NDArray, v_max: float, keep_right: NDArray,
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
        gain = keep_right[p]
        if gain > 0.0 and n_active > 0:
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
            x, y, z, n_active = _hildreth_member(v0[p, 0] + gain * sx, v0[p, 1] + gain * sy,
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


def inward_errors(pos_enu: ArrayLike, goals_enu: ArrayLike, target_enu: ArrayLike,
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """How far each vehicle, and each pair, flies inside the separations of its goals (m, >= 0).

    ``r_i = max(0, ‖g_i − x_t‖ − ‖x_i − x_t‖)`` and ``r_ij = max(0, ‖g_i − g_j‖ − ‖x_i − x_j‖)``,
    with x the measured positions, g the goals and x_t the target (ENU m): the distance the
    formation was designed to keep (3e) (or 3d) less the one flown. Only an error towards the
    target (or the other vehicle) counts; one across it or away does not (a member straight above
    the target breaks d2 only by sinking).

    Parameters
    ----------
    pos_enu, goals_enu : (N, 3) measured positions and goals, m.
    target_enu : (3,) target position, m.

    Returns
    -------
    r : (N,) towards the target, m; r_pair : (N, N) towards each other (symmetric, zero diagonal), m.
    """
    x = np.asarray(pos_enu, float).reshape(-1, 3)
    g = np.asarray(goals_enu, float).reshape(-1, 3)
    tgt = np.asarray(target_enu, float).reshape(3)
    r = np.maximum(0.0, np.linalg.norm(g - tgt, axis=1) - np.linalg.norm(x - tgt, axis=1))
    r_pair = np.maximum(0.0, np.linalg.norm(g[:, None] - g[None], axis=-1)
                        - np.linalg.norm(x[:, None] - x[None], axis=-1))
    return r, r_pair


class TrackingBound:
    """The tracking error a team has shown in formation, and the margins it earns (beyond the paper).

    The formation's constraints (4b)-(4d) are active at its optimum, so goals exactly d1 and d2
    apart would be broken by any tracking error; the goals are therefore designed at d1 + m1 and
    d2 + m2. A fixed margin costs dearly: the PMD bound grows about 17 % per centimetre of d2 (the
    top detector's distance) and 0.7 % per centimetre of d1 (paper's detector, T = 50 s, floor
    0.5 m; docs/benchmarks.md). Here the margins are the errors measured in flight. Each sample
    takes, for the members holding their goals (within ``in_formation_m``), how far each flies
    inside its setpoint's distance from the target and each pair inside its setpoints' distance
    from each other (``inward_errors``, telemetry against the setpoints commanded for the same
    instant: the tracking error that can break a separation), and only where that constraint is
    active (the goal within ``active_m`` of d2 + m2, the pair of d1 + m1): a vehicle flying 1.6 m
    from the target owes nothing to d2. The bounds ``B1`` (pairs) and ``B2`` (target) are the
    largest of these over the last ``window_s`` seconds of samples (20 s, more than a lap of the
    paper's target, kept its first manoeuvres' errors in the margins for most of the detection
    window and cost 15-30 % of the flown PMD bound; docs/benchmarks.md). Time without samples (no
    one in formation) does not age them.

    Two margins come from each bound (``filter_margins`` and ``margins``):

    * the safety filter keeps ``f1 = max(B1, pair_floor_m)`` beyond d1 and ``f2 = B2`` beyond d2:
      a vehicle that errs by as much as it has shown is stopped before d1 or d2. d1's has a floor:
      near the boxes the static barriers brake one member and release it, and the pair behind
      closed 3 cm past a barrier 3 cm beyond d1 (lockstep, docs/benchmarks.md); d1's margin is cheap.
    * the goals keep ``m1 = f1 + pair_room_m`` and ``m2 = gain f2`` (at least ``floor_m``, at most
      ``cap_m``, quantised up to ``step_m``): room between goal and barrier. A pair ``h`` beyond its
      barrier may close at only ``α_v h / 2``, so with goals on the barrier every correction a member
      made towards a neighbour was braked (members 0.1-0.3 m off their goals); d2's room is what
      its margin costs, so it is a fraction of the bound, not a constant.

    Until ``min_samples_s`` of samples have come (``earned``) the goals keep ``cap_m`` and the
    filter what the cap's margins imply (``cap_m - pair_room_m``, ``cap_m / gain``). Ten seconds:
    the errors that matter come with the target's manoeuvres (the paper's target changes its turn
    three times in its first 15 s, and each change sank the top detector 3-5 cm below its
    setpoint), and with a margin earned in 2 s of calm flight the first change took the top
    detector 5 mm through d2 (lockstep, docs/benchmarks.md). What the bound has not seen it
    cannot cover: a target that manoeuvres harder than it did in the last ``window_s`` is met by
    the filter alone.

    Parameters
    ----------
    cap_m : float
        Margin on the goals before any is earned, and the largest, m.
    floor_m : float
        Smallest margin on the goals, m (the formation QP's tolerance and the filter's rest point
        need some).
    gain : float
        d2's margin per metre of bound (> 1: the next lap may be worse than the last).
    window_s : float
        Seconds of samples the bounds are taken over.
    min_samples_s : float
        Seconds of samples before a margin is earned.
    step_m : float
        Quantum of the goals' margins, m: a formation is re-designed only when one crosses a step.
    in_formation_m : float
        A member counts when it is within this of its goal, m.
    active_m : float
        A goal's distance counts when within this of its design distance, m.
    pair_floor_m : float
        Least margin the filter keeps beyond d1, m.
    pair_room_m : float
        Room between d1's barrier and the goals, m.
    """

    _BUCKET_S = 0.25

    def __init__(self, cap_m: float, floor_m: float = 0.005, *, gain: float = 1.5, window_s: float = 10.0,
                 min_samples_s: float = 10.0, step_m: float = 0.005, in_formation_m: float = 0.3,
                 active_m: float = 0.05, pair_floor_m: float = 0.05, pair_room_m: float = 0.05) -> None:
        checks = (("cap_m", cap_m, cap_m >= 0.0), ("floor_m", floor_m, 0.0 <= floor_m <= cap_m),
                  ("gain", gain, gain >= 1.0), ("window_s", window_s, window_s > 0.0),
                  ("min_samples_s", min_samples_s, 0.0 <= min_samples_s <= window_s),
                  ("step_m", step_m, step_m > 0.0), ("in_formation_m", in_formation_m, in_formation_m > 0.0),
                  ("active_m", active_m, active_m >= 0.0),
                  ("pair_floor_m", pair_floor_m, pair_floor_m >= 0.0),
                  ("pair_room_m", pair_room_m, pair_room_m >= 0.0))
        for name, value, ok in checks:
            if not (isinstance(value, int | float) and math.isfinite(value) and ok):
                raise ValueError(f"TrackingBound: {name} = {value!r} is out of range")
        self.cap_m, self.floor_m, self.gain = float(cap_m), float(floor_m), float(gain)
        self.window_s, self.min_samples_s, self.step_m = float(window_s), float(min_samples_s), float(step_m)
        self.in_formation_m, self.active_m = float(in_formation_m), float(active_m)
        self.pair_floor_m, self.pair_room_m = float(pair_floor_m), float(pair_room_m)
        # Closed buckets (seconds of samples, worst pair error, worst target error), oldest first.
        self._buckets: list[tuple[float, float, float]] = []
        self._open = [0.0, 0.0, 0.0]
        self._last_t: float | None = None

    def add(self, t: float, pos_enu: ArrayLike, setpoints_enu: ArrayLike, goals_enu: ArrayLike,
            target_enu: ArrayLike, d1_m: float, d2_m: float) -> None:
        """One sample at ``t`` (s): the team's positions, setpoints and goals (N, 3) m, the target (3,) m.

        The setpoints are the ones commanded for ``t`` (the errors are the vehicles' tracking,
        ``inward_errors`` of the positions about them); the goals say who holds formation and,
        with ``d1_m`` and ``d2_m`` (the distances the goals were designed for, m, margins included),
        which constraints are active. Measured against the setpoints, not the goals, so that a
        re-designed formation (goals that jump when a margin grows) is not taken for an error.
        """
        x = np.asarray(pos_enu, float).reshape(-1, 3)
        sp = np.asarray(setpoints_enu, float).reshape(-1, 3)
        g = np.asarray(goals_enu, float).reshape(-1, 3)
        tgt = np.asarray(target_enu, float).reshape(3)
        dt = 0.0 if self._last_t is None else min(max(t - self._last_t, 0.0), 0.1)
        self._last_t = t
        if not all(np.all(np.isfinite(a)) for a in (x, sp, g, tgt)):
            return
        holding = np.linalg.norm(x - g, axis=1) <= self.in_formation_m
        if not holding.any():
            return
        r, r_pair = inward_errors(x, sp, tgt)
        active_t = holding & (np.linalg.norm(g - tgt, axis=1) <= d2_m + self.active_m)
        pair_dist = np.linalg.norm(g[:, None] - g[None], axis=-1)
        active_p = holding[:, None] & holding[None, :] & (pair_dist <= d1_m + self.active_m)
        np.fill_diagonal(active_p, False)
        o = self._open
        o[0] += dt
        o[1] = max(o[1], float(r_pair[active_p].max(initial=0.0)))
        o[2] = max(o[2], float(r[active_t].max(initial=0.0)))
        if o[0] >= self._BUCKET_S:
            self._buckets.append((o[0], o[1], o[2]))
            self._open = [0.0, 0.0, 0.0]
            total = sum(b[0] for b in self._buckets)
            while self._buckets and total - self._buckets[0][0] >= self.window_s:
                total -= self._buckets.pop(0)[0]

    @property
    def samples_s(self) -> float:
        """Seconds of samples the bounds hold (at most about ``window_s``)."""
        return sum(b[0] for b in self._buckets) + self._open[0]

    @property
    def earned(self) -> bool:
        """Whether enough samples came for the margins to be the team's own (``min_samples_s``)."""
        return self.samples_s >= self.min_samples_s

    def bounds(self) -> tuple[float, float]:
        """The worst inward errors over the window, m: (pairs, towards the target)."""
        parts = [*self._buckets, tuple(self._open)]
        return max(b[1] for b in parts), max(b[2] for b in parts)

    def filter_margins(self) -> tuple[float, float]:
        """What the safety filter keeps beyond d1 and d2 now, m (class docstring)."""
        top_pair, top_target = max(self.cap_m - self.pair_room_m, 0.0), self.cap_m / self.gain
        if not self.earned:
            return top_pair, top_target
        b_pair, b_target = self.bounds()
        return min(max(b_pair, self.pair_floor_m), top_pair), min(b_target, top_target)

    def margins(self) -> tuple[float, float]:
        """The goals' margins beyond d1 and d2, m: ``cap_m`` for both until ``earned``."""
        if not self.earned:
            return self.cap_m, self.cap_m
        f_pair, f_target = self.filter_margins()
        return self._quantised(f_pair + self.pair_room_m), self._quantised(self.gain * f_target)

    def _quantised(self, m: float) -> float:
        m = min(max(m, self.floor_m), self.cap_m)
        return min(math.ceil(m / self.step_m - 1e-9) * self.step_m, self.cap_m)
