r"""The exact-boundary decision rule: the LRT's statistic against its exact null law (beyond the paper).

The paper tests the log-likelihood ratio of eq. (2a) once, at the deadline, against the
Chernoff threshold J(p) of (3b). Its PFA bound is a bound, often far below alpha, and the
test waits for the deadline. Given the trajectory, the exact law of the statistic is
computable, so the whole budget alpha can be spent, and spent over the window.

Statistic
    For batches k (one detector, ``[t0, t1]`` s) with counts :math:`n_k`, exposure
    :math:`w_k = \beta (t_1 - t_0)` (expected counts under H0) and mean SNR
    :math:`\mu_k \ge 1` (eq. 2c), the LR is
    :math:`\Lambda = \sum_k n_k \log\mu_k - w_k(\mu_k - 1)`. Its drift term depends only on
    the trajectory, so :math:`\sum_k n_k \log\mu_k` is an equivalent statistic. Put its
    weights on an integer lattice of step :math:`\delta` (log-SNR units, default 0.005):

    .. math:: S = \sum_k n_k q_k, \qquad q_k = \operatorname{round}(\log\mu_k / \delta) \ge 0.

Null law
    Under H0 the :math:`n_k` are independent Poisson(:math:`w_k`), so the law of
    :math:`S_k = \sum_{j \le k} n_j q_j` on the lattice follows by a forward recursion, one
    convolution per batch. Two masses are not followed: counts beyond the point where the
    Poisson probabilities fall below 1e-18, and S beyond ``s_max``. Both are charged to the
    false-alarm budget as if they had been rejections, and a statistic beyond ``s_max`` is
    rejected (its probability was charged).

Boundaries
    After batch k, which ends ``t_k`` s after the window opened, the rule may have spent
    :math:`\alpha (t_k/T)^\rho` in all (Lan-DeMets spending, ``rho`` > 0). The upper boundary
    :math:`c_k` is the smallest lattice value with
    :math:`P_0(S_k \ge c_k, \text{not rejected before}) \le \alpha (t_k/T)^\rho - \text{spent}`;
    that mass leaves the law (it was rejected). At the deadline a last look spends what is
    left of alpha. S crossing a boundary decides *radioactive*. So
    :math:`P_{FA} \le \alpha` exactly, conditionally on the trajectory, for any trajectory
    that does not depend on the counts (the formation ignores them), and in any order of the
    batches: the recursion runs in the order they are folded, and each look spends at most
    :math:`\alpha (t_k/T)^\rho - \text{spent} \le \alpha - \text{spent}`.

Missed detection
    Under H1 the counts are Poisson(:math:`w_k \mu_k`). The same recursion with those means,
    cut at the same boundaries, gives the exact H1 probability that S never crosses.
    Together with the Ville stop on the LR for *not radioactive*, :math:`\Lambda \le
    \log\beta_e` (:math:`P_1 \le \beta_e`, ``gcs.core.fusion``), the rule's missed-detection
    probability is at most :math:`\beta_e + P_1(\text{no crossing})`, known exactly once the
    deadline's look is placed (``final``).

Everything is given, nothing is read: arrays and numbers in, arrays and numbers out. A batch
costs a few shifted additions over the support of S below its boundary, for both laws: about
0.1 ms on the paper's window (3 detectors, a law of ~2500 cells), 0.45 ms for 50 detectors
with 0.1 s batches (25000 batches, ~70000 cells: 11 s of CPU over a 50 s window).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["DELTA", "S_MAX", "ExactFinal", "ExactRule", "exact_boundaries", "lattice_weights"]

DELTA = 0.005
"""Lattice step of the statistic's weights, log-SNR units: rounding moves each weight by at most
0.0025, a loss of power the bench cannot see (docs/benchmarks.md, "Decision rules on flown windows")."""

S_MAX = 2**20 - 1
"""Default largest lattice value the recursion follows: S = 5243 in log-LR units, hundreds of
counts near the source where H0 expects a few per window; an 8 MB law at most."""

_POIS_TOL = 1e-18


def lattice_weights(mu: ArrayLike, delta: float = DELTA) -> np.ndarray:
    r"""The statistic's integer weights :math:`q = \operatorname{round}(\log\mu / \delta)`.

    Parameters
    ----------
    mu : array_like
        SNRs (eq. 2c), finite and >= 1.
    delta : float
        Lattice step, log-SNR units, > 0.

    Returns
    -------
    numpy.ndarray of int64
        One weight >= 0 per SNR.

    Raises
    ------
    ValueError
        An SNR below 1 or not finite, or a step that is not finite and > 0.
    """
    m = np.asarray(mu, dtype=float)
    if not (math.isfinite(delta) and delta > 0):
        raise ValueError(f"delta must be finite and > 0, got {delta!r}")
    if not (np.all(np.isfinite(m)) and np.all(m >= 1.0)):
        raise ValueError("every SNR must be finite and >= 1")
    return np.rint(np.log(m) / delta).astype(np.int64)


def _pois_pmf(lam: float) -> np.ndarray:
    """Poisson(lam) probabilities of 0, 1, ... up to where they fall below 1e-18 (past the mean)."""
    out = [math.exp(-lam)]
    n = 0
    while n < lam or out[-1] > _POIS_TOL:
        n += 1
        out.append(out[-1] * lam / n)
    return np.asarray(out)


def _advance(p: np.ndarray, q: int, lam: float, cells: int) -> tuple[np.ndarray, float]:
    """The law of S after one batch of weight ``q`` and Poisson mean ``lam``, and the mass lost.

    ``p`` covers lattice values 0 .. len(p) - 1; the result covers as many as the batch can
    reach, at most ``cells``.
    """
    pr = _pois_pmf(lam)
    g = len(p)
    size = min(cells, g + (len(pr) - 1) * q) if q > 0 else g
    new = np.zeros(size)
    new[:g] = pr[0] * p
    for n in range(1, len(pr)):
        s = n * q
        if s >= size:
            break
        new[s:s + g] += pr[n] * p[:size - s]
    lost = max(0.0, float(p.sum()) - float(new.sum()))
    return new, lost


def _tail_boundary(p: np.ndarray, allowed: float, never: int) -> tuple[int, float]:
    """Smallest c with P(S >= c) <= ``allowed`` under ``p`` (``never`` if ``allowed`` <= 0), and P(S >= c)."""
    if allowed <= 0.0:
        return never, 0.0
    tail = np.cumsum(p[::-1])[::-1]  # tail[c] = P(S >= c)
    ok = np.flatnonzero(tail <= allowed)
    return (int(ok[0]), float(tail[ok[0]])) if ok.size else (min(len(p), never), 0.0)


@dataclass(frozen=True)
class ExactFinal:
    """The deadline's look of an ``ExactRule``.

    Attributes
    ----------
    boundary : int
        Lattice boundary c of the last look: *radioactive* iff S >= c. ``never`` (s_max + 1)
        when nothing was left to spend.
    spent : float
        The false-alarm probability the rule spends in all, <= alpha.
    p_no_crossing : float or None
        Exact H1 probability that S crosses no boundary, the last included; None without the
        H1 recursion.
    """

    boundary: int
    spent: float
    p_no_crossing: float | None


class ExactRule:
    r"""Exact boundaries for the lattice LR statistic, one batch at a time (module docstring).

    Parameters
    ----------
    alpha : float
        False-alarm budget, in (0, 1).
    deadline_s : float
        Window length T (s), > 0.
    rho : float
        Spending exponent: :math:`\alpha (t/T)^\rho` spent by time t; > 0, ``inf`` for a single
        look at the deadline.
    delta : float
        Lattice step (log-SNR units), > 0.
    s_max : int
        Largest lattice value followed, >= 1; the mass beyond is charged to the budget.
    h1 : bool
        Also run the H1 recursion (the missed-detection guarantee).

    Attributes
    ----------
    s : int
        The lattice statistic S of the counts folded so far.
    drift : float
        :math:`\sum_k w_k(\mu_k - 1)`, so that :math:`\delta S - \text{drift}` is the lattice
        LR.
    spent : float
        False-alarm probability spent by the looks so far (lost mass included).
    boundary : int or None
        Lattice boundary of the last batch's look; None before the first. ``never`` when none.
        The deadline's is ``final().boundary``.
    crossed : bool
        Whether S reached a boundary (the rule decided *radioactive*).
    batches : int
        Batches folded.
    """

    def __init__(self, alpha: float, deadline_s: float, rho: float = 1.0, *, delta: float = DELTA,
                 s_max: int = S_MAX, h1: bool = True) -> None:
        if not (isinstance(alpha, int | float) and 0.0 < alpha < 1.0):
            raise ValueError(f"alpha must be in (0, 1), got {alpha!r}")
        if not (isinstance(deadline_s, int | float) and math.isfinite(deadline_s) and deadline_s > 0):
            raise ValueError(f"deadline_s must be a finite number of seconds > 0, got {deadline_s!r}")
        if not (isinstance(rho, int | float) and rho > 0 and not math.isnan(rho)):
            raise ValueError(f"rho must be > 0 (inf: the deadline's look only), got {rho!r}")
        if not (isinstance(delta, int | float) and math.isfinite(delta) and delta > 0):
            raise ValueError(f"delta must be finite and > 0, got {delta!r}")
        if not (isinstance(s_max, int) and 1 <= s_max <= 2**28):
            raise ValueError(f"s_max must be an int in [1, 2**28], got {s_max!r}")
        self.alpha, self.deadline_s, self.rho, self.delta = float(alpha), float(deadline_s), float(rho), \
            float(delta)
        self.s_max = s_max
        self.never = s_max + 1
        self._p0 = np.ones(1)
        self._p1: np.ndarray | None = np.ones(1) if h1 else None
        self._hit1 = 0.0  # H1 mass rejected so far (lost mass counts as rejected, as under H0)
        self.s = 0
        self.drift = 0.0
        self.spent = 0.0
        self.boundary: int | None = None
        self.crossed = False
        self.batches = 0
        self._final: ExactFinal | None = None

    def fold(self, counts: int, mu: float, w: float, t_rel_s: float) -> bool:
        """Fold one batch in and look: whether S has crossed a boundary (now or before).

        Parameters
        ----------
        counts : int
            The batch's counts, >= 0.
        mu : float
            Its mean SNR (eq. 2c), finite, >= 1.
        w : float
            Its exposure, expected counts under H0 (``beta * (t1 - t0)``), finite, >= 0.
        t_rel_s : float
            When the look is taken, s since the window opened (the batch's end): the budget
            spent by then is ``alpha * (t/T)**rho``, t clamped into [0, T]. Any order: a look
            whose share is already spent places no boundary.

        Returns
        -------
        bool
            ``crossed``.

        Raises
        ------
        ValueError
            A value out of range, or the deadline's look already taken (``final``).
        """
        if self._final is not None:
            raise ValueError("the deadline's look was taken: no batch folds after it")
        if not (isinstance(counts, int | np.integer) and counts >= 0):
            raise ValueError(f"counts must be an int >= 0, got {counts!r}")
        if not (isinstance(w, int | float) and math.isfinite(w) and w >= 0):
            raise ValueError(f"w must be finite and >= 0, got {w!r}")
        if not (isinstance(t_rel_s, int | float) and math.isfinite(t_rel_s)):
            raise ValueError(f"t_rel_s must be finite, got {t_rel_s!r}")
        q = int(lattice_weights(mu, self.delta))
        cells = self.s_max + 1
        self._p0, lost0 = _advance(self._p0, q, float(w), cells)
        self.spent += lost0
        if self._p1 is not None:
            self._p1, lost1 = _advance(self._p1, q, float(w) * float(mu), cells)
            self._hit1 += lost1
        self.s += int(counts) * q
        self.drift += float(w) * (float(mu) - 1.0)
        self.batches += 1
        share = 0.0 if math.isinf(self.rho) else min(1.0, max(0.0, t_rel_s / self.deadline_s)) ** self.rho
        c = self._look(self.alpha * share - self.spent)
        self.boundary = c
        if self.s >= c:
            self.crossed = True
        return self.crossed

    def _look(self, allowed: float) -> int:
        """Place a boundary for ``allowed`` and take the mass at and above it out of both laws."""
        c, tail = _tail_boundary(self._p0, allowed, self.never)
        if c < len(self._p0):
            self.spent += tail
            self._p0 = self._p0[:c].copy()
        if self._p1 is not None and c < len(self._p1):
            self._hit1 += float(self._p1[c:].sum())
            self._p1 = self._p1[:c].copy()
        return c

    def final(self) -> ExactFinal:
        """The deadline's look: the boundary for what is left of alpha, and the H1 guarantee.

        The first call closes the rule (no batch folds after it); later calls return the same.
        """
        if self._final is None:
            self._final = self.preview()
            if self.s >= self._final.boundary:
                self.crossed = True
        return self._final

    def preview(self) -> ExactFinal:
        """What ``final`` would give if the window ended now, without closing the rule."""
        if self._final is not None:
            return self._final
        c, tail = _tail_boundary(self._p0, self.alpha - self.spent, self.never)
        spent = self.spent + tail
        miss = None
        if self._p1 is not None:
            miss = min(1.0, max(0.0, 1.0 - self._hit1 - float(self._p1[c:].sum())))
        return ExactFinal(boundary=c, spent=spent, p_no_crossing=miss)

    def lr_threshold(self, c: int | None) -> float:
        r"""A lattice boundary on the LR scale, :math:`\delta c - \text{drift}`; inf for none.

        The lattice LR :math:`\delta S - \text{drift}` differs from :math:`\Lambda` by at most
        :math:`\delta/2` per count.
        """
        if c is None or c >= self.never:
            return math.inf
        return self.delta * c - self.drift

    @property
    def closed(self) -> bool:
        """Whether the deadline's look was taken."""
        return self._final is not None


def exact_boundaries(counts: ArrayLike | None, mu: ArrayLike, w: ArrayLike, t_rel_s: ArrayLike, alpha: float,
                     deadline_s: float, rho: float = 1.0, *, delta: float = DELTA, s_max: int = S_MAX
                     ) -> tuple[np.ndarray, ExactFinal]:
    """``ExactRule`` over a whole window: every look's boundary and the deadline's.

    Parameters
    ----------
    counts : array_like (K,) of int or None
        The batches' counts (None: zeros; the boundaries do not depend on them).
    mu, w, t_rel_s : array_like (K,)
        SNRs (>= 1), exposures (expected H0 counts) and look times (s since the window
        opened), in folding order.
    alpha, deadline_s, rho, delta, s_max
        As ``ExactRule``.

    Returns
    -------
    c : numpy.ndarray (K,) of int64
        Lattice boundary of each look (``s_max + 1``: none).
    final : ExactFinal
        The deadline's look.
    """
    m = np.asarray(mu, dtype=float).ravel()
    ww = np.asarray(w, dtype=float).ravel()
    tt = np.asarray(t_rel_s, dtype=float).ravel()
    n = np.zeros(len(m), dtype=np.int64) if counts is None else np.asarray(counts).ravel()
    if not len(n) == len(ww) == len(tt) == len(m):
        raise ValueError("counts, mu, w and t_rel_s must have one entry per batch")
    rule = ExactRule(alpha, deadline_s, rho, delta=delta, s_max=s_max)
    c = np.empty(len(m), dtype=np.int64)
    for k in range(len(m)):
        rule.fold(int(n[k]), float(m[k]), float(ww[k]), float(tt[k]))
        assert rule.boundary is not None
        c[k] = rule.boundary
    return c, rule.final()
