r"""Nonlinear reference optimum of the static detection formation (paper eq. 3), with nlopt SLSQP.

Problem, for N detectors holding offsets :math:`o_i = x_i - x_t` (ENU, m) for the whole
deadline T (s), so each has exposure :math:`\beta T` at :math:`\mu_i = \mu(\|o_i\|)` (eq. 3c):

.. math::
    \min_{o}\ \log \mathrm{PMD_{bound}}(o) = \log\alpha + J(p(o))
    \quad\text{s.t.}\quad \|o_i - o_j\| \ge d_1\ (3d),\quad \|o_i\| \ge d_2\ (3e),
    \quad o_{iz} \ge h\ \text{(optional altitude floor, as 4d)},

with p(o) from (3b). Minimising :math:`\log\mathrm{PMD_{bound}}` is minimising (3a) with (3b)
eliminated (see :mod:`gcs.core.detection`); its gradient is exact (envelope theorem) so SLSQP
(``LD_SLSQP``) gets analytic derivatives. Where a start is so far out that (3b) has no root, the
objective is continued by the information deficit (zero on the feasibility boundary, like
log 1), so such starts still descend towards feasible formations.

Separation constraints are used squared (smooth); the result is accepted only if it violates
no constraint by more than ``1e-7`` m. Starts: a deterministic one (one detector at the closest
allowed point, the rest on a ring), the two greedy packings of
:func:`gcs.core.formation.initial_formation`, and seeded random ones up to ``starts``; the best
result is returned. This is an offline tool (tests, benchmarks, ``gcs plan``), not the loop's
solver.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gcs.core.detection import ChernoffBound, DetectionModel, fast_bound, static_bound
from gcs.core.formation import initial_formation

__all__ = ["ReferenceResult", "constraint_violation", "optimal_formation"]

log = logging.getLogger(__name__)

_ACCEPT_VIOLATION_M = 1e-7


@dataclass(frozen=True)
class ReferenceResult:
    """Best static formation found.

    Attributes
    ----------
    offsets_enu : ndarray (N, 3)
        Detector positions relative to the target, ENU (m).
    distances_m, mu : ndarray (N,)
        Detector-target distances (m) and SNRs (eq. 2c).
    bound : ChernoffBound
        Chernoff p, PMD/PFA bounds of the formation held for the deadline.
    solve_ms : float
        Wall time of the whole multistart (ms).
    starts : int
        Number of local solves run.
    violation_m : float
        Largest constraint violation of the result (m), <= 1e-7.
    """

    offsets_enu: NDArray[np.float64]
    distances_m: NDArray[np.float64]
    mu: NDArray[np.float64]
    bound: ChernoffBound
    solve_ms: float
    starts: int
    violation_m: float

    @property
    def pmd_bound(self) -> float:
        """Bound on the probability of missed detection of the result, ``bound.pmd_bound``."""
        return self.bound.pmd_bound


def constraint_violation(offsets: NDArray[np.float64], d1_m: float, d2_m: float,
                         h_m: float | None) -> float:
    """Largest violation (m) of (3d), (3e) and the altitude floor by offsets (N, 3); 0 if none."""
    o = np.asarray(offsets, dtype=float)
    n = o.shape[0]
    worst = float(np.max(d2_m - np.linalg.norm(o, axis=1), initial=0.0))
    if n > 1:
        iu, ju = np.triu_indices(n, 1)
        worst = max(worst, float(np.max(d1_m - np.linalg.norm(o[iu] - o[ju], axis=1))))
    if h_m is not None:
        worst = max(worst, float(np.max(h_m - o[:, 2])))
    return max(worst, 0.0)


def _deterministic_start(n: int, d1: float, d2: float, h: float | None) -> NDArray[np.float64]:
    r0 = max(d2, h or 0.0)
    out = np.zeros((n, 3))
    out[0] = (0.0, 0.0, r0)
    if n > 1:
        k = n - 1
        rho = max(d1, d1 / (2 * math.sin(math.pi / k))) if k > 1 else d1
        ang = 2 * math.pi * np.arange(k) / k
        z = h if h is not None else r0 - d1 * 0.6
        out[1:, 0] = 1.05 * rho * np.cos(ang)
        out[1:, 1] = 1.05 * rho * np.sin(ang)
        out[1:, 2] = z
    return out


def optimal_formation(
    n: int,
    deadline_s: float,
    d1_m: float = 1.5,
    d2_m: float = 0.5,
    h_m: float | None = None,
    model: DetectionModel | None = None,
    *,
    starts: int = 16,
    seed: int = 0,
    max_eval: int = 3000,
) -> ReferenceResult:
    """Nonlinear optimum of eq. (3) for a static formation (seeded multistart SLSQP).

    Parameters
    ----------
    n : int
        Number of detectors (>= 1).
    deadline_s : float
        Decision deadline T (s), > 0.
    d1_m, d2_m : float
        Minimum detector-detector (3d) and detector-target (3e) distances (m), >= 0.
    h_m : float or None
        Altitude floor: every detector at least ``h_m`` m above the target; None for none.
    model : DetectionModel
        Detector and source parameters (paper defaults if None).
    starts, seed, max_eval : int
        Number of local solves, RNG seed of the random starts, evaluation budget per solve.

    Raises
    ------
    ValueError
        On bad parameters, or if no start converged to a feasible formation.
    """
    import nlopt

    model = model or DetectionModel()
    if not (isinstance(n, int) and n >= 1):
        raise ValueError(f"number of vehicles must be an integer >= 1, got {n!r}")
    if not (math.isfinite(deadline_s) and deadline_s > 0):
        raise ValueError(f"deadline must be > 0 s, got {deadline_s!r}")
    if not (d1_m >= 0 and d2_m >= 0 and math.isfinite(d1_m) and math.isfinite(d2_m)):
        raise ValueError(f"d1, d2 must be finite and >= 0, got {d1_m!r}, {d2_m!r}")
    if h_m is not None and not (math.isfinite(h_m) and h_m >= 0):
        raise ValueError(f"altitude floor must be finite and >= 0, got {h_m!r}")
    if starts < 1:
        raise ValueError(f"starts must be >= 1, got {starts!r}")

    iu, ju = np.triu_indices(n, 1)
    m_pairs = iu.size
    c_feas = -math.log(model.alpha)

    # SLSQP often ends "roundoff-limited" at the optimum, and nlopt then raises without the
    # point; so remember the best feasible point evaluated.
    best_seen: list[tuple[float, NDArray[np.float64]]] = []

    w = model.beta_cps * deadline_s
    chi_a_beta = model.chi_m2 * model.a / model.beta_cps
    p_warm = [1.0]

    def objective(x: NDArray[np.float64], grad: NDArray[np.float64]) -> float:
        # log PMD bound and its gradient as in gcs.core.detection.log_pmd_gradient_sq_distance, on the
        # lean path (fast_bound, warm-started p) because SLSQP evaluates it thousands of times.
        o = x.reshape(n, 3)
        s = np.einsum("ij,ij->i", o, o)
        ratio = chi_a_beta / (2.0 * model.chi_m2 + s)
        log_mu = np.log1p(ratio)
        p, log_pmd = fast_bound(log_mu, w, model.alpha, p_warm[0])
        if math.isnan(p):
            value = c_feas - w * float(np.sum(log_mu * (1.0 + ratio) - ratio))
            dlog_dmu = -w * log_mu
        else:
            p_warm[0] = p
            value = log_pmd
            dlog_dmu = w * np.expm1((p - 1.0) * log_mu)
        if grad.size:
            ds = -dlog_dmu * ratio / (2.0 * model.chi_m2 + s)
            grad[:] = (2.0 * ds[:, None] * o).ravel()
        if (not best_seen or value < best_seen[0][0]) and \
                constraint_violation(o, d1_m, d2_m, h_m) <= _ACCEPT_VIOLATION_M:
            best_seen[:] = [(value, o.copy())]
        return value

    def pair_c(result: NDArray[np.float64], x: NDArray[np.float64], grad: NDArray[np.float64]) -> None:
        o = x.reshape(n, 3)
        diff = o[iu] - o[ju]
        result[:] = d1_m**2 - np.einsum("ij,ij->i", diff, diff)
        if grad.size:
            grad[:] = 0.0
            g = grad.reshape(m_pairs, n, 3)
            rows = np.arange(m_pairs)
            g[rows, iu] = -2.0 * diff
            g[rows, ju] = 2.0 * diff

    def target_c(result: NDArray[np.float64], x: NDArray[np.float64], grad: NDArray[np.float64]) -> None:
        o = x.reshape(n, 3)
        result[:] = d2_m**2 - np.einsum("ij,ij->i", o, o)
        if grad.size:
            grad[:] = 0.0
            g = grad.reshape(n, n, 3)
            g[np.arange(n), np.arange(n)] = -2.0 * o

    span = 3.0 * (d1_m + d2_m) * max(1.0, n ** (1 / 3)) + (h_m or 0.0)
    lower = np.full((n, 3), -span)
    upper = np.full((n, 3), span)
    if h_m is not None:
        lower[:, 2] = h_m
        upper[:, 2] = h_m + span

    def local(x0: NDArray[np.float64]) -> tuple[float, NDArray[np.float64]] | None:
        opt = nlopt.opt(nlopt.LD_SLSQP, 3 * n)
        opt.set_min_objective(objective)
        if m_pairs:
            opt.add_inequality_mconstraint(pair_c, np.full(m_pairs, 1e-10))
        opt.add_inequality_mconstraint(target_c, np.full(n, 1e-10))
        opt.set_lower_bounds(lower.ravel())
        opt.set_upper_bounds(upper.ravel())
        opt.set_ftol_rel(1e-11)
        opt.set_xtol_rel(1e-10)
        opt.set_maxeval(max_eval)
        best_seen.clear()
        try:
            opt.optimize(np.clip(x0.ravel(), lower.ravel(), upper.ravel()))
        except Exception:
            # nlopt reports roundoff or a failed step as assorted exception types; the best
            # feasible point seen so far still counts.
            log.debug("SLSQP start ended early", exc_info=True)
        return best_seen[0] if best_seen else None

    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    x0s = [initial_formation(n, d1_m, d2_m, h_m, compact=True),
           initial_formation(n, d1_m, d2_m, h_m, compact=False),
           _deterministic_start(n, d1_m, d2_m, h_m)]
    radius = (d1_m + d2_m) * max(1.0, n ** (1 / 3))
    for _ in range(max(0, starts - len(x0s))):
        x = rng.normal(size=(n, 3))
        x *= radius * rng.uniform(0.5, 1.5, size=(n, 1)) / np.linalg.norm(x, axis=1, keepdims=True)
        if h_m is not None:
            x[:, 2] = h_m + np.abs(x[:, 2])
        x0s.append(x)
    best: tuple[float, NDArray[np.float64]] | None = None
    for x0 in x0s:
        res = local(x0)
        if res is not None and (best is None or res[0] < best[0]):
            best = res
    solve_ms = 1e3 * (time.perf_counter() - t0)
    if best is None:
        raise ValueError(f"no start converged to a feasible formation (n={n}, T={deadline_s})")
    o = best[1]
    d = np.linalg.norm(o, axis=1)
    mu = model.mu(d)
    return ReferenceResult(
        offsets_enu=o, distances_m=d, mu=mu,
        bound=static_bound(mu, model.beta_cps, deadline_s, model.alpha),
        solve_ms=solve_ms, starts=len(x0s), violation_m=constraint_violation(o, d1_m, d2_m, h_m),
    )
