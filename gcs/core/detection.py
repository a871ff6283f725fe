r"""Detection model and Chernoff bounds of the Poisson likelihood-ratio test (paper eqs. 1-3).

Notation (SI): a detector of cross-section ``chi`` (m^2) at distance ``d`` (m)
from a source of intensity ``a`` sees, on top of the background rate ``beta``
(counts/s), the source rate of eq. (1); their ratio is the SNR of eq. (2c)

.. math:: \mu(d) = 1 + \frac{\chi a}{\beta (2\chi + d^2)} \ge 1 .

Detector *i* observed over a time slice *k* contributes an **exposure**
:math:`w_{ik} = \beta\,\Delta t_{ik}` (dimensionless: the expected background
count of that slice) at SNR :math:`\mu_{ik}`. Every function here takes the
pair ``(mu, exposure)`` as flat or broadcastable arrays, so one code path
serves a static formation held for a deadline ``T`` (``exposure = beta*T`` per
detector), a discretised trajectory (eq. 3, ``exposure = beta*dk``) and the
count batches of :mod:`gcs.core.fusion`.

The test and its bounds
-----------------------
With :math:`L = \log\mu` and counts :math:`n_{ik}`, the log-likelihood ratio
of H1 (source, rate :math:`\beta\mu`) against H0 (background only) is

.. math:: \Lambda = \sum_{ik} n_{ik} L_{ik} - w_{ik}(\mu_{ik} - 1).

Its log moment generating function under H0 is
:math:`\psi(p) = \sum w(\mu^p - 1 - p(\mu - 1))`, and
:math:`E_1[e^{(p-1)\Lambda}] = E_0[e^{p\Lambda}]`. Markov's inequality gives,
for the test "decide H1 iff :math:`\Lambda \ge \gamma`" and any
:math:`p\in(0,1)`,

.. math:: P_{FA} \le e^{\psi(p) - p\gamma}, \qquad P_{MD} \le e^{\psi(p) + (1-p)\gamma}.

The Neyman-Pearson choice ties the threshold to the tilt, :math:`\gamma =
\psi'(p) = J(p)` with

.. math:: J(p) = \sum w\,[\mu^p \log\mu - \mu + 1]            \quad\text{(objective 2a / 3a)}

and then :math:`\psi - p\psi' = -F(p)` with

.. math:: F(p) = \sum w\,[p\mu^p\log\mu - \mu^p + 1]          \quad\text{(constraint 2b / 3b)}.

So (3b), :math:`F(p) = -\log\alpha`, makes the PFA bound exactly
:math:`\alpha`, and the PMD bound is :math:`e^{-F(p) + J(p)}`, i.e.

.. math:: \boxed{\;P_{MD} \le \alpha\, e^{J(p)}\;}, \qquad \log \mathrm{PMD_{bound}} = \log\alpha + J(p).

The objective (3a) is therefore the **logarithm** of the PMD bound up to the
additive constant :math:`\log\alpha` -- not proportional to it -- and it is
the LRT threshold itself. Two further exact facts used elsewhere:

* :math:`F(0) = 0`, :math:`F'(p) = \sum w\,p\,\mu^p (\log\mu)^2 > 0`: F is
  increasing and convex on (0, 1), so (3b) has a root in (0, 1) iff
  :math:`F(1) = \sum w\,(\mu\log\mu - \mu + 1) > -\log\alpha` (F(1) is the
  Kullback-Leibler divergence of H1 from H0 over the window). Otherwise the
  problem is **infeasible: not enough information before the deadline**. At
  :math:`F(1) = -\log\alpha` the PMD bound is exactly 1.
* Envelope theorem on :math:`\log \mathrm{PMD_{bound}}` with p(mu) defined
  by (3b): :math:`\partial \log \mathrm{PMD_{bound}} / \partial \mu_{ik} =
  w_{ik}(\mu_{ik}^{p-1} - 1) < 0` (Lemma 2 of the paper, quantified). The
  formation weights (:mod:`gcs.core.formation`) are built from it.

When all SNRs are equal (one static detector, or a symmetric formation), (3b)
has the closed form :math:`p = (1 + W_0((c/W - 1)/e)) / \log\mu` with
:math:`c = -\log\alpha`, :math:`W=\sum w` and :math:`W_0` the principal
Lambert-W branch; otherwise a safeguarded Newton iteration (bracketed, falling
back to bisection) solves it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import lambertw

__all__ = [
    "ChernoffBound",
    "DetectionModel",
    "chernoff_bound",
    "chernoff_p",
    "deadline_for_pmd",
    "earliest_feasible_deadline",
    "fast_bound",
    "log_pmd_gradient_mu",
    "log_pmd_gradient_sq_distance",
    "mu_of_distance",
    "objective_j",
    "pfa_exponent_f",
    "static_bound",
]

_P_TOL = 1e-13


@dataclass(frozen=True)
class DetectionModel:
    """Detector and source model of the paper (defaults: Domino neutron detector, 5 uCi Cf-252).

    Parameters
    ----------
    chi_m2 : float
        Detector cross-section chi (m^2), > 0.
    beta_cps : float
        Background count rate beta (counts/s), > 0.
    a : float
        Source intensity a (eq. 1 units: counts/s times m^2 per m^2 of cross-section), > 0.
    alpha : float
        Required bound on the probability of false alarm, in (0, 1).
    """

    chi_m2: float = 2.77e-6
    beta_cps: float = 0.00583
    a: float = 1.7e4
    alpha: float = 1e-3

    def __post_init__(self) -> None:
        for name in ("chi_m2", "beta_cps", "a"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"DetectionModel.{name} must be a finite number > 0, got {value!r}")
        if not (isinstance(self.alpha, int | float) and 0 < self.alpha < 1):
            raise ValueError(f"DetectionModel.alpha must be in (0, 1), got {self.alpha!r}")

    def mu(self, d_m: ArrayLike, chi_m2: float | None = None) -> NDArray[np.float64]:
        """SNR mu (eq. 2c) at distance ``d_m`` (m); ``chi_m2`` overrides the model's cross-section."""
        return mu_of_distance(d_m, self.chi_m2 if chi_m2 is None else chi_m2, self.beta_cps, self.a)


@dataclass(frozen=True)
class ChernoffBound:
    """Result of solving (3b) and evaluating the bounds.

    Attributes
    ----------
    p : float
        Chernoff tilt in (0, 1) solving (3b); ``nan`` when infeasible.
    pmd_bound : float
        Bound on the probability of missed detection, ``alpha * exp(J(p))``; 1 when infeasible.
    pfa_bound : float
        Bound on the probability of false alarm (``alpha`` when feasible).
    feasible : bool
        Whether (3b) has a solution p in (0, 1).
    reason : str
        Empty when feasible, otherwise the stated condition that failed.
    threshold : float
        LRT threshold gamma = J(p) on the log-likelihood ratio; ``inf`` when infeasible
        (never decide H1, which keeps PFA = 0).
    information : float
        F(1) = sum w (mu log mu - mu + 1), the KL divergence of H1 from H0 over the window.
    """

    p: float
    pmd_bound: float
    pfa_bound: float
    feasible: bool
    reason: str
    threshold: float
    information: float

    @property
    def log_pmd_bound(self) -> float:
        """Natural log of ``pmd_bound``, ``log(alpha) + gamma`` (exact where ``pmd_bound`` underflows)."""
        if not self.feasible:
            return 0.0
        return min(0.0, math.log(self.pfa_bound) + self.threshold)


def mu_of_distance(d_m: ArrayLike, chi_m2: float, beta_cps: float, a: float) -> NDArray[np.float64]:
    """SNR of eq. (2c), vectorised: ``1 + chi*a / (beta*(2*chi + d^2))``.

    Parameters
    ----------
    d_m : array_like
        Detector-source distances (m), >= 0, any shape.
    chi_m2, beta_cps, a : float
        Cross-section (m^2), background rate (counts/s), source intensity.

    Returns
    -------
    ndarray
        mu >= 1, same shape as ``d_m``.
    """
    d = np.asarray(d_m, dtype=float)
    return 1.0 + chi_m2 * a / (beta_cps * (2.0 * chi_m2 + d * d))


def _check(mu: ArrayLike, exposure: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    m = np.asarray(mu, dtype=float)
    w = np.asarray(exposure, dtype=float)
    try:
        m, w = np.broadcast_arrays(m, w)
    except ValueError as exc:
        raise ValueError(f"mu {m.shape} and exposure {w.shape} do not broadcast") from exc
    if not (np.all(np.isfinite(m)) and np.all(np.isfinite(w))):
        raise ValueError("mu and exposure must be finite")
    if np.any(m < 1.0):
        raise ValueError(f"mu must be >= 1 (eq. 2c), got min {m.min()}")
    if np.any(w < 0.0):
        raise ValueError(f"exposure beta*dt must be >= 0, got min {w.min()}")
    return m.ravel(), w.ravel()


def _g(x: NDArray[np.float64]) -> NDArray[np.float64]:
    """(x - 1) e^x + 1 without cancellation at small x (series x^2/2 + x^3/3 + x^4/8 + x^5/30)."""
    small = np.abs(x) < 1e-3
    xs = np.where(small, x, 0.0)
    series = xs * xs * (0.5 + xs * (1.0 / 3.0 + xs * (0.125 + xs / 30.0)))
    xl = np.where(small, 0.0, x)
    return np.where(small, series, xl * np.exp(xl) - np.expm1(xl))


def pfa_exponent_f(p: float, mu: ArrayLike, exposure: ArrayLike) -> float:
    """F(p), the left side of (2b)/(3b): ``sum w (p mu^p log mu - mu^p + 1)`` (dimensionless)."""
    m, w = _check(mu, exposure)
    return float(np.dot(w, _g(p * np.log(m))))


def objective_j(p: float, mu: ArrayLike, exposure: ArrayLike) -> float:
    """J(p), the objective (2a)/(3a): ``sum w (mu^p log mu - mu + 1)``; log PMD bound = log alpha + J."""
    m, w = _check(mu, exposure)
    L = np.log(m)
    return float(np.dot(w, L * np.exp(p * L) - np.expm1(L)))


def _solve_p(L: NDArray[np.float64], w: NDArray[np.float64], c: float, p_start: float = 1.0) -> float:
    """Root of F(p) = c on (0, 1), given F(1) > c > 0; Newton starts at ``p_start``."""
    informative = (w > 0) & (L > 0)
    L, w = L[informative], w[informative]
    if p_start >= 1.0 and np.ptp(L) <= 1e-12 * L[0]:
        # Equal SNRs: (x - 1) e^x = c/W - 1 with x = pL, so x - 1 = W0((c/W - 1)/e).
        W = float(w.sum())
        x = 1.0 + float(np.real(lambertw((c / W - 1.0) / math.e, 0)))
        return min(max(x / float(L[0]), 0.0), 1.0)
    lo, hi, p = 0.0, 1.0, min(max(p_start, 1e-6), 1.0)
    for _ in range(200):
        e = np.exp(p * L)
        f = float(np.dot(w, _g(p * L))) - c
        if abs(f) <= 1e-14 * c:
            return p
        if f > 0:
            hi = p
        else:
            lo = p
        if hi - lo < _P_TOL:
            break
        fp = float(np.dot(w, p * L * L * e))
        # F is increasing and convex: Newton from the right never overshoots; bisect otherwise.
        step = p - f / fp if fp > 0 else -1.0
        p = step if lo < step < hi else 0.5 * (lo + hi)
    return 0.5 * (lo + hi)


def chernoff_p(mu: ArrayLike, exposure: ArrayLike, alpha: float) -> float:
    """The tilt p in (0, 1) solving (3b) ``F(p) = -log(alpha)``, or ``nan`` if none exists.

    Parameters
    ----------
    mu : array_like
        SNRs (>= 1) of every detector-slice.
    exposure : array_like
        Matching exposures ``beta * dt`` (dimensionless), broadcastable to ``mu``.
    alpha : float
        PFA bound in (0, 1).
    """
    return chernoff_bound(mu, exposure, alpha).p


def fast_bound(log_mu: NDArray[np.float64], exposure: float, alpha: float,
               p_start: float = 1.0) -> tuple[float, float]:
    """``(p, log PMD bound)`` for static detectors, for a solver's inner loop: no input checks.

    ``log_mu`` (N,) are log SNRs (>= 0), ``exposure`` is ``beta * T`` shared by all. Safeguarded
    Newton on (3b) from ``p_start`` (the previous cycle's p converges in one or two steps).
    Infeasible gives ``(nan, 0.0)`` (PMD bound 1). Same mathematics as :func:`chernoff_bound`.
    """
    c = -math.log(alpha) / exposure
    em1 = np.expm1(log_mu)
    if not float(np.dot(log_mu, em1 + 1.0)) - float(em1.sum()) > c:
        return math.nan, 0.0
    lo, hi = 0.0, 1.0
    p = p_start if 0.0 < p_start < 1.0 else 1.0
    for _ in range(100):
        x = p * log_mu
        e = np.exp(x)
        f = float(np.dot(x, e)) - float(np.expm1(x).sum()) - c
        if abs(f) <= 1e-13 * c:
            break
        if f > 0:
            hi = p
        else:
            lo = p
        if hi - lo < _P_TOL:
            break
        fp = float(np.dot(x * log_mu, e))
        step = p - f / fp if fp > 0 else -1.0
        p = step if lo < step < hi else 0.5 * (lo + hi)
    J = exposure * (float(np.dot(log_mu, np.exp(p * log_mu))) - float(em1.sum()))
    return p, min(0.0, math.log(alpha) + J)


def chernoff_bound(mu: ArrayLike, exposure: ArrayLike, alpha: float, p_start: float = 1.0) -> ChernoffBound:
    """Solve (3b) for p and evaluate the PFA/PMD bounds of the NP test (eqs. 2-3).

    Parameters
    ----------
    mu : array_like
        SNRs (>= 1) of every detector-slice (eq. 2c / 3c).
    exposure : array_like
        Matching exposures ``beta * dt`` (dimensionless), broadcastable to ``mu``.
    alpha : float
        Required PFA bound in (0, 1).
    p_start : float
        Where Newton starts on (3b), in (0, 1]: a previous p for data that grew a little
        (the same root, in a few steps instead of eight).

    Returns
    -------
    ChernoffBound
        Feasible iff ``F(1) = sum w (mu log mu - mu + 1) > -log(alpha)``; then
        ``pfa_bound = alpha`` and ``pmd_bound = alpha * exp(J(p))``.
    """
    if not 0 < alpha < 1:
        raise ValueError(f"alpha must be in (0, 1), got {alpha!r}")
    m, w = _check(mu, exposure)
    L = np.log(m)
    c = -math.log(alpha)
    info = float(np.dot(w, L * m - np.expm1(L))) if m.size else 0.0
    if not info > c:
        return ChernoffBound(
            p=math.nan, pmd_bound=1.0, pfa_bound=alpha, feasible=False,
            reason=(
                "infeasible: not enough information before the deadline "
                f"(need sum beta*dt*(mu log mu - mu + 1) > -log(alpha) = {c:.4g}, have {info:.4g})"
            ),
            threshold=math.inf, information=info,
        )
    p = _solve_p(L, w, c, p_start if 0.0 < p_start <= 1.0 else 1.0)
    J = float(np.dot(w, L * np.exp(p * L) - np.expm1(L)))
    return ChernoffBound(
        p=p, pmd_bound=min(1.0, alpha * math.exp(J)), pfa_bound=alpha, feasible=True, reason="",
        threshold=J, information=info,
    )


def static_bound(mu: ArrayLike, beta_cps: float, deadline_s: float, alpha: float) -> ChernoffBound:
    """Chernoff bound for detectors holding SNRs ``mu`` (N,) for ``deadline_s`` s (exposure beta*T each)."""
    if not (math.isfinite(deadline_s) and deadline_s >= 0):
        raise ValueError(f"deadline must be a finite number of seconds >= 0, got {deadline_s!r}")
    return chernoff_bound(mu, beta_cps * deadline_s, alpha)


def log_pmd_gradient_mu(mu: ArrayLike, exposure: ArrayLike, p: float) -> NDArray[np.float64]:
    """D log(PMD bound) / d mu_i = w_i (mu_i^(p-1) - 1) (<= 0), with p tracking (3b) (envelope theorem).

    Returns an array shaped like the broadcast of ``mu`` and ``exposure``.
    """
    m = np.asarray(mu, dtype=float)
    w = np.asarray(exposure, dtype=float)
    return w * np.expm1((p - 1.0) * np.log(m))


def log_pmd_gradient_sq_distance(
    sq_dist_m2: ArrayLike, model: DetectionModel, deadline_s: float
) -> tuple[ChernoffBound, NDArray[np.float64]]:
    """Bound of a static formation and d log(PMD bound) / d(d_i^2) (1/m^2, >= 0) for each detector.

    Chain rule on eq. (2c): ``d mu / d(d^2) = -chi a / (beta (2 chi + d^2)^2)``, times
    :func:`log_pmd_gradient_mu` with exposure ``beta * deadline_s``. Where the deadline is
    infeasible the PMD bound is flat at 1; the gradient returned there is that of the information
    deficit ``-log(alpha) - F(1)`` instead (``d F(1) / d mu = w log mu``), which still points to
    the formations that become feasible sooner.
    """
    s = np.asarray(sq_dist_m2, dtype=float)
    mu = mu_of_distance(np.sqrt(np.maximum(s, 0.0)), model.chi_m2, model.beta_cps, model.a)
    w = model.beta_cps * deadline_s
    bound = chernoff_bound(mu, w, model.alpha)
    dmu_ds = -model.chi_m2 * model.a / (model.beta_cps * (2.0 * model.chi_m2 + s) ** 2)
    dlog_dmu = log_pmd_gradient_mu(mu, w, bound.p) if bound.feasible else -w * np.log(mu)
    return bound, dlog_dmu * dmu_ds


def earliest_feasible_deadline(mu: ArrayLike, beta_cps: float, alpha: float) -> float:
    """Smallest deadline T (s) for which (3b) has a root in (0, 1), for static SNRs ``mu`` (N,).

    ``T* = -log(alpha) / (beta * sum(mu log mu - mu + 1))``; any T > T* is feasible (at T* itself
    p = 1 and the PMD bound is exactly 1). ``inf`` when every mu is 1.
    """
    if not 0 < alpha < 1:
        raise ValueError(f"alpha must be in (0, 1), got {alpha!r}")
    if not beta_cps > 0:
        raise ValueError(f"beta must be > 0, got {beta_cps!r}")
    m, _ = _check(mu, 1.0)
    L = np.log(m)
    info_rate = beta_cps * float(np.sum(L * m - np.expm1(L)))
    return -math.log(alpha) / info_rate if info_rate > 0 else math.inf


def deadline_for_pmd(mu: ArrayLike, beta_cps: float, alpha: float, pmd: float) -> float:
    """Deadline T (s) at which static SNRs ``mu`` (N,) reach PMD bound ``pmd`` (in (0, 1)).

    Exposure scales with T, so with f(p) = F(p)/T and j(p) = J(p)/T the bound is explicit in p:
    ``T(p) = -log(alpha)/f(p)`` and ``log PMD = log(alpha) (1 - j(p)/f(p))``. j/f increases from
    -inf (p -> 0) to 1 (p -> 1), so the p reaching ``pmd`` is the root of a monotone function,
    found by bisection/Brent; ``inf`` when every mu is 1.
    """
    from scipy.optimize import brentq

    if not 0 < pmd < 1:
        raise ValueError(f"target PMD must be in (0, 1), got {pmd!r}")
    if not 0 < alpha < 1:
        raise ValueError(f"alpha must be in (0, 1), got {alpha!r}")
    m, _ = _check(mu, 1.0)
    L = np.log(m)[np.log(m) > 0]
    if L.size == 0:
        return math.inf
    target = math.log(pmd / alpha) / -math.log(alpha)

    def ratio(p: float) -> float:
        f = float(np.sum(_g(p * L)))
        j = float(np.sum(L * np.exp(p * L) - np.expm1(L)))
        return j / f - target

    p_lo = 1e-9
    while ratio(p_lo) > 0 and p_lo > 1e-300:
        p_lo *= 1e-3
    p = brentq(ratio, p_lo, 1.0 - 1e-15, xtol=1e-15, rtol=1e-14)
    return -math.log(alpha) / (beta_cps * float(np.sum(_g(p * L))))
