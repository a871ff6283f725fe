r"""Likelihood-ratio test fusing count batches of any number of detectors (paper eqs. 2-3).

Each batch *k* of detector *i* covers ``[t0, t1]`` s with ``n_k`` counts. Under H0 the count
is Poisson with mean :math:`w_k = \beta (t_1 - t_0)`; under H1 with mean :math:`w_k \bar\mu_k`,
where :math:`\bar\mu_k` is the SNR (eq. 2c) averaged over the interval along the detector's
measured trajectory relative to the target track (:func:`mean_mu_over_interval`). The exact
log-likelihood ratio of the batched data is then

.. math:: \Lambda = \sum_k n_k \log\bar\mu_k - w_k(\bar\mu_k - 1),

accumulated as a sum of logs (the authors' code multiplied likelihoods, which overflows after
a few hundred counts; this stays finite for any count). The Chernoff machinery of
:mod:`gcs.core.detection` applies unchanged with ``(mu, exposure) = (mu_bar_k, w_k)``.

Deadline rule (Neyman-Pearson, the paper's test)
    At the deadline T: decide *radioactive* iff :math:`\Lambda \ge \gamma = J(p)`, p from (3b)
    over the exposure actually collected. Then :math:`P_{FA} \le \alpha` and
    :math:`P_{MD} \le \alpha e^{\gamma}`.

    A verdict of *not radioactive* is only as good as that PMD bound, so it is given only when
    the bound is at most ``max_pmd``; otherwise the decision is *inconclusive* (the counts are
    below the threshold, but the window held too little information to clear the target). If
    (3b) has no root at all (PMD bound 1, no finite threshold) the decision is *inconclusive*
    too. ``reason`` says which.
    ``status(t)`` reports the same threshold and bounds for the data so far at any time
    (solving (3b) again at most every ``bound_period_s``: with 50 detectors the window
    holds ~25000 batches and one solve takes milliseconds; the decision itself always
    uses the bound of all the data).

Projected bound (beyond the paper)
    With ``plan(mu)`` the station tells the fusion the SNR (eq. 2c) each member sees at its
    place in the current formation. ``pmd_bound_projected`` is then the PMD bound the test will
    have at the deadline if the team holds that formation for the rest of the window: the data
    so far plus ``beta * (remaining time)`` of exposure per member at those SNRs. It is what the
    operator needs while the decision is pending: whether this window can still end in a
    verdict.

Sequential mode (beyond the paper)
    Split the false-alarm budget, :math:`\alpha = \alpha_e + \alpha_T`, and pick an early
    missed-detection budget :math:`\beta_e`. After every accepted batch:
    decide *radioactive* as soon as :math:`\Lambda \ge \log(1/\alpha_e)`; decide *not
    radioactive* as soon as :math:`\Lambda \le \log\beta_e`; otherwise at the deadline apply
    the deadline rule at level :math:`\alpha_T`.

    Guarantee: :math:`e^{\Lambda}` after each batch is a non-negative martingale of mean 1
    under H0, and :math:`e^{-\Lambda}` one under H1, as long as the SNRs are fixed by the
    trajectories and not by the counts (true here: the formation ignores the counts). Ville's
    inequality gives :math:`P_0(\sup\Lambda \ge \log 1/\alpha_e) \le \alpha_e` and
    :math:`P_1(\inf\Lambda \le \log\beta_e) \le \beta_e`, for any arrival order and any
    stopping. Hence overall :math:`P_{FA} \le \alpha_e + \alpha_T = \alpha` and
    :math:`P_{MD} \le \beta_e + \alpha_T e^{\gamma_T}` -- the bounds ``status`` reports in
    this mode. Defaults: :math:`\alpha_e = \alpha/2`, :math:`\beta_e = 0.01`; :math:`\beta_e`
    may not exceed ``max_pmd``, so an early *not radioactive* is always one the deadline rule
    would also accept.

Exact rule (beyond the paper)
    ``rule="exact"``: the statistic on a lattice, :math:`S = \sum_k n_k
    \operatorname{round}(\log\bar\mu_k/\delta)`, against boundaries from its exact law under H0
    given the trajectory (:class:`gcs.core.exact.ExactRule`, a recursion in the order the batches
    are folded), spending :math:`\alpha (t/T)^\rho` by the end t of each batch (``exact_rho``)
    and what is left at the deadline. *Radioactive* as soon as S reaches its boundary; *not
    radioactive* as soon as :math:`\Lambda \le \log\beta_e` (Ville, as in sequential mode);
    at the deadline *not radioactive* only when the exact guarantee, :math:`\beta_e` plus the
    H1 probability that S crosses no boundary, is at most ``max_pmd``. :math:`P_{FA} \le \alpha`
    exactly, under the same condition as the sequential rule (SNRs fixed by the trajectories,
    not by the counts). ``status`` reports the boundary of the last look on the LR scale
    (:math:`\delta c - \sum_k w_k(\bar\mu_k - 1)`, within :math:`\delta/2` per count of
    :math:`\Lambda`) as ``threshold`` and ``early_upper``, the alpha spent so far as
    ``pfa_bound``, and as ``pmd_bound`` the guarantee the rule would have if the window ended
    now; it projects no bound (the Chernoff projection is not this rule's).

Sequence gaps
    Each detector's ``seq`` increases by one per batch. A missing batch is left out of both
    sums (its exposure is not counted, so it is not read as zero counts) and counted in
    ``gaps``; if it arrives late it is accepted and the gap closes. Duplicates, batches outside
    the window and batches with an unusable SNR are refused with a reason and counted.

Missing data (beyond the paper)
    The bounds above hold for the data the test got. When a detector's data stops -- lost
    batches, a killed router, batches an attacker suppressed -- they no longer say what the
    formation was designed for, and a suppression that picks which batches go missing can bias
    the statistic either way. So with ``max_gap_s`` the fusion keeps, per member of the team
    (``expect``), where the time its accepted batches cover ends and its longest uncovered
    stretch of the window; time while the data link is down (``data_link``) counts as
    uncovered for every member, whatever arrives for it later. A vehicle outside the team owes
    no data. If any member's stretch exceeds ``max_gap_s``, the deadline decision is
    *inconclusive* with the members and seconds in ``reason``, and the sequential rule no longer
    decides *not radioactive*; an early *radioactive* already decided stays. Only the newest
    link outage is remembered, so a batch for the time of an older one, arriving after a later
    one, is credited (batches are folded within seconds of their interval).

Feeding it from the 100 Hz loop
    Keep, per vehicle, a short history of ``(t, pos_enu)`` and one of the target track; on each
    :class:`protocol.topics.CountBatch` call ``add_batch_along(batch, det_t, det_pos_enu,
    tgt_t, tgt_pos_enu)`` (or compute the SNR yourself and call ``add_batch``); call
    ``status(t)`` when publishing: it returns the :class:`protocol.topics.Detection` payload
    (``report(t)`` adds p, feasibility, the reason and refusal counts). A batch that arrived but
    cannot be placed (no trajectory for its interval) goes to ``add_gap``. Times are the
    senders' clock (s); the window is ``[start_s, start_s + deadline_s]``.

Persisting the window
    ``export_state()`` gives the test as plain data (:class:`FusionState`: the window, every
    accepted batch's interval, counts and mean SNR, the gap and coverage bookkeeping, the
    refusals and the decision), and ``resume(state)`` continues it in a fresh fusion of the same
    configuration: the statistic is summed again in the same order and the bounds solved from
    the same warm start, so the resumed fusion reports and decides as the exported one would
    have. ``resume`` checks the state first and refuses one that does not fit with a
    ``ValueError`` saying why.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Annotated, Literal

import msgspec
import numba
import numpy as np
from numpy.typing import ArrayLike

from gcs.core.detection import ChernoffBound, DetectionModel, chernoff_bound
from gcs.core.exact import ExactRule
from protocol.topics import Count, CountBatch, Detection, NonNeg, SysId

__all__ = ["CoverageState", "FusionBatches", "FusionState", "FusionStatus", "LrtFusion", "Rule",
           "mean_mu_over_interval"]

Rule = Literal["sequential", "deadline", "exact"]
"""The decision rules (module docstring): ``"deadline"`` is the paper's test alone."""
Decision = Literal["pending", "radioactive", "not_radioactive", "inconclusive"]
Refusal = Literal["duplicate", "before_window", "after_deadline", "after_decision", "bad_mu",
                  "empty_interval", "bad_history"]
"""The reasons ``LrtFusion`` refuses a batch for."""

_EDGE_TOL_S = 1e-9
_EXACT_EARLY = "exact:"  # the reasons of the exact rule's decisions before the deadline start so
_MISSING_LISTED = 5  # members named in an inconclusive decision's reason (a large team's would be long)


def mean_mu_over_interval(
    t0: float, t1: float,
    det_t: ArrayLike, det_pos_enu: ArrayLike,
    tgt_t: ArrayLike, tgt_pos_enu: ArrayLike,
    model: DetectionModel, chi_m2: float | None = None, samples: int = 17,
) -> float:
    r"""Mean SNR (eq. 2c) over ``[t0, t1]`` s along a detector trajectory relative to the target.

    Parameters
    ----------
    t0, t1 : float
        Interval (s), ``t1 >= t0``.
    det_t, det_pos_enu : array_like (K,), (K, 3)
        Detector position history, ENU (m), times increasing.
    tgt_t, tgt_pos_enu : array_like (M,), (M, 3)
        Target track history, ENU (m), times increasing.
    model : DetectionModel
        Background, intensity and default cross-section.
    chi_m2 : float, optional
        The detector's cross-section χ (m², eq. 1); default the model's.
    samples : int
        Trapezoid nodes over the interval; positions are linearly interpolated (held constant
        beyond the ends of a history).

    Returns
    -------
    float
        :math:`\frac{1}{t_1 - t_0}\int \mu\,dt` (mu at ``t0`` for an empty interval).
    """
    dt_ = np.asarray(det_t, dtype=float)
    dp = np.asarray(det_pos_enu, dtype=float)
    tt = np.asarray(tgt_t, dtype=float)
    tp = np.asarray(tgt_pos_enu, dtype=float)
    if dp.ndim != 2 or dp.shape != (dt_.size, 3) or tp.ndim != 2 or tp.shape != (tt.size, 3):
        raise ValueError("histories must be times (K,) with positions (K, 3)")
    if dt_.size == 0 or tt.size == 0:
        raise ValueError("empty position history")
    chi = model.chi_m2 if chi_m2 is None else chi_m2
    n = max(2, samples) if t1 > t0 else 1
    return _mean_mu_kernel(float(t0), float(t1), n, np.ascontiguousarray(dt_), np.ascontiguousarray(dp),
                           np.ascontiguousarray(tt), np.ascontiguousarray(tp), float(chi),
                           float(model.beta_cps), float(model.a))


@numba.njit(cache=True, nogil=True)
def _interp_at(t: float, ts: np.ndarray, ps: np.ndarray, k: int, out: np.ndarray) -> int:  # pragma: no cover
    """Row of ``ps`` at time ``t`` linearly interpolated (held beyond the ends) into ``out``.

    Searches from sample ``k`` on (the nodes come in increasing time); returns the index to start
    from next.
    """
    n = ts.shape[0]
    if t <= ts[0]:
        for c in range(3):
            out[c] = ps[0, c]
        return k
    if t >= ts[n - 1]:
        for c in range(3):
            out[c] = ps[n - 1, c]
        return k
    while k < n - 2 and ts[k + 1] < t:
        k += 1
    span = ts[k + 1] - ts[k]
    f = (t - ts[k]) / span if span > 0.0 else 0.0
    for c in range(3):
        out[c] = ps[k, c] + f * (ps[k + 1, c] - ps[k, c])
    return k


@numba.njit(cache=True, nogil=True)
def _mean_mu_kernel(t0: float, t1: float, n: int, det_t: np.ndarray, det_p: np.ndarray, tgt_t: np.ndarray,
                    tgt_p: np.ndarray, chi: float, beta: float, a: float) -> float:  # pragma: no cover
    """``mean_mu_over_interval`` on n equally spaced nodes, trapezoid rule.

    Compiled: one count batch costs this ten times a tick for a large team, where numpy's calls on
    17 nodes cost tens of microseconds.
    """
    d, g = np.empty(3), np.empty(3)
    kd, kg = 0, 0
    total = 0.0
    first = 0.0
    mu = 0.0
    for i in range(n):
        t = t0 + (t1 - t0) * i / (n - 1) if n > 1 else t0
        kd = _interp_at(t, det_t, det_p, kd, d)
        kg = _interp_at(t, tgt_t, tgt_p, kg, g)
        r2 = (d[0] - g[0]) ** 2 + (d[1] - g[1]) ** 2 + (d[2] - g[2]) ** 2
        mu = 1.0 + chi * a / (beta * (2.0 * chi + r2))  # eq. (2c), as mu_of_distance
        if i == 0:
            first = mu
        total += mu
    if n == 1:
        return mu
    return (total - 0.5 * (first + mu)) / (n - 1)


class _Samples:
    """SNR and exposure of every folded batch, in arrays that grow by doubling.

    The bound is solved on all of them: turning a list into an array for each solve would add
    milliseconds at tens of thousands of batches (a 50-vehicle team's half minute;
    docs/benchmarks.md).
    """

    def __init__(self) -> None:
        self._a = np.empty((2, 1024))
        self.n = 0

    def append(self, mu: float, w: float) -> None:
        if self.n == self._a.shape[1]:
            self._a = np.concatenate([self._a, np.empty_like(self._a)], axis=1)
        self._a[0, self.n] = mu
        self._a[1, self.n] = w
        self.n += 1

    @property
    def mu(self) -> np.ndarray:
        return self._a[0, :self.n]

    @property
    def w(self) -> np.ndarray:
        return self._a[1, :self.n]


_Time = Annotated[float, msgspec.Meta(ge=-1e12, le=1e12)]
_Span = Annotated[float, msgspec.Meta(ge=0.0, le=1e12)]
_Positive = Annotated[float, msgspec.Meta(gt=0.0, le=1e12)]


class FusionBatches(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The accepted batches of a window, in the order they were folded: one list per field.

    Attributes
    ----------
    sysid, seq : list of int
        Detector (vehicle) and sequence number of each batch.
    t0, t1 : list of float
        Each batch's interval, s on the senders' clock.
    counts : list of int
        Counts over each interval.
    mean_mu : list of float
        The SNR (eq. 2c) each was folded with, averaged over its interval, >= 1.
    """

    sysid: list[SysId] = msgspec.field(default_factory=list)
    seq: list[NonNeg] = msgspec.field(default_factory=list)
    t0: list[_Time] = msgspec.field(default_factory=list)
    t1: list[_Time] = msgspec.field(default_factory=list)
    counts: list[Count] = msgspec.field(default_factory=list)
    mean_mu: list[Annotated[float, msgspec.Meta(ge=1.0, le=1e300)]] = msgspec.field(default_factory=list)


class CoverageState(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """What the missing-data rule keeps of one detector (module docstring, "Missing data").

    Attributes
    ----------
    sysid : int
        The detector's vehicle.
    end_s : float
        Where the time its accepted batches cover ends, s (senders' clock).
    worst_s : float
        Its longest uncovered stretch so far while in the team, s.
    member : bool
        Whether it is in the team (``expect``).
    """

    sysid: SysId
    end_s: _Time
    worst_s: _Span
    member: bool


class FusionState(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """An ``LrtFusion``'s test as plain data: ``LrtFusion.export_state`` makes it, ``resume`` takes it.

    Attributes
    ----------
    start_s : float
        Window start, s on the senders' clock (Unix time in ``gcs serve``).
    deadline_s : float
        Window length T, s.
    beta_cps, a, alpha : float
        The detection model it was run with (counts/s, source intensity, PFA bound).
    sequential : bool
        Whether the sequential rule is on; ``early_pfa`` and ``early_pmd`` are its alpha_e and
        beta_e (both 0 without it; the exact rule has alpha_e 0 and its beta_e).
    early_pfa, early_pmd : float
        See ``sequential``.
    max_gap_s : float or None
        The missing-data tolerance, s; None for none.
    batches : FusionBatches
        Every accepted batch: the statistic and the bounds are recomputed from them.
    gap_batches : list of (int, int)
        ``(sysid, seq)`` of the batches that arrived but could not be used (``add_gap``).
    coverage : list of CoverageState
        Per detector ever in the team.
    link_down : (float, float or None) or None
        The newest data-link outage, from and to (s; None while it lasts); None: never down.
    link_worst_s : float
        The longest closed outage within the window, s.
    gap_over : bool
        A closed stretch beyond ``max_gap_s`` was seen.
    refused : dict
        Refused batches by reason.
    decision : str
        ``"pending"`` or the decision taken.
    decided_at_s : float or None
        When it was taken, s since the window opened.
    reason : str
        Why it was taken (empty while pending).
    bound_n : int
        How many of ``batches`` the last reported bound was solved on; -1: none solved yet.
    bound_p0 : float
        The warm start p of that solve, in (0, 1].
    bound_t : float or None
        The report time of that solve, s; None: solved for a decision (not by time).
    rule : str or None
        ``"sequential"``, ``"deadline"`` or ``"exact"``; None (a state without it): the one
        ``sequential`` says.
    exact_rho : float
        The exact rule's spending exponent (1 for the other rules).
    """

    start_s: _Time
    deadline_s: _Positive
    beta_cps: _Positive
    a: _Positive
    alpha: Annotated[float, msgspec.Meta(gt=0.0, lt=1.0)]
    sequential: bool
    early_pfa: Annotated[float, msgspec.Meta(ge=0.0, lt=1.0)]
    early_pmd: Annotated[float, msgspec.Meta(ge=0.0, lt=1.0)]
    max_gap_s: _Positive | None
    batches: FusionBatches
    gap_batches: list[tuple[SysId, NonNeg]]
    coverage: list[CoverageState]
    link_down: tuple[_Time, _Time | None] | None
    link_worst_s: _Span
    gap_over: bool
    refused: dict[Refusal, NonNeg]
    decision: Decision
    decided_at_s: _Span | None
    reason: Annotated[str, msgspec.Meta(max_length=2000)]
    bound_n: Annotated[int, msgspec.Meta(ge=-1, le=2**40)]
    bound_p0: Annotated[float, msgspec.Meta(gt=0.0, le=1.0)]
    bound_t: _Time | None
    rule: Rule | None = None
    exact_rho: Annotated[float, msgspec.Meta(gt=0.0, le=1e3)] = 1.0


@dataclass(frozen=True)
class FusionStatus:
    """Test state at time ``t`` (sender clock, s); fields of the Detection payload plus details.

    ``decided_at_s`` and ``elapsed_s`` are seconds since the window opened. ``pfa_bound`` and
    ``pmd_bound`` are those of the rule in force (see the module docstring) for the exposure
    collected so far; they freeze with the decision. After an early (sequential) decision
    ``pmd_bound`` is therefore ``beta_e`` plus the deadline test's bound on the data up to then,
    often 1 -- the guarantee of the early decision itself is ``alpha_e`` (radioactive) or
    ``beta_e`` (not radioactive). The exact rule's are in the module docstring ("Exact rule");
    it has no Chernoff ``p`` (NaN).
    """

    t: float
    elapsed_s: float
    deadline_s: float
    statistic: float
    threshold: float
    pfa_bound: float
    pmd_bound: float
    decision: Decision
    decided_at_s: float | None
    gaps: int
    p: float
    feasible: bool
    reason: str
    batches: int
    refused: int
    refused_by: dict[str, int]
    pmd_bound_projected: float | None = None
    early_upper: float | None = None
    early_lower: float | None = None

    def to_detection(self) -> Detection:
        """The ``radswarm/<fleet>/detection`` payload.

        An infinite threshold (no root of (3b): not enough information yet) is sent as null,
        with ``feasible`` false. ``reason`` is sent once decided; ``refused`` holds the
        refusals by reason.
        """
        return Detection(
            t=self.t, elapsed_s=self.elapsed_s, deadline_s=self.deadline_s,
            statistic=self.statistic, threshold=self.threshold if math.isfinite(self.threshold) else None,
            feasible=self.feasible, pfa_bound=self.pfa_bound, pmd_bound=self.pmd_bound,
            pmd_bound_projected=self.pmd_bound_projected, decision=self.decision,
            decided_at_s=self.decided_at_s, gaps=self.gaps,
            reason=None if self.decision == "pending" else self.reason, refused=dict(self.refused_by),
            early_upper=self.early_upper, early_lower=self.early_lower,
        )


class _Track:
    __slots__ = ("first", "last", "seen", "unusable", "unusable_seqs")

    def __init__(self, seq: int) -> None:
        self.first = self.last = seq
        self.seen: set[int] = set()
        self.unusable = 0
        self.unusable_seqs: set[int] = set()  # which they were: export_state

    def gaps(self) -> int:
        return self.last - self.first + 1 - len(self.seen) + self.unusable


class _Coverage:
    """The time one detector's accepted batches cover, and its longest uncovered stretch (s).

    ``end`` is where the covered time ends (sender clock); ``worst`` the longest stretch so far
    not covered while the vehicle was in the team (``member``).
    """

    __slots__ = ("end", "member", "worst")

    def __init__(self, t: float) -> None:
        self.end = t
        self.worst = 0.0
        self.member = True

    def cover(self, t0: float, t1: float) -> None:
        if self.member:
            self.worst = max(self.worst, t0 - self.end)
        self.end = max(self.end, t1)

    def join(self, t: float) -> None:
        # Time outside the team is owed by no one: the uncovered stretch starts now at the earliest.
        self.member = True
        self.end = max(self.end, t)

    def leave(self, t: float) -> None:
        self.worst = max(self.worst, t - self.end)
        self.member = False

    def longest(self, t: float) -> float:
        """Longest uncovered stretch up to time ``t`` (s), the one still open included."""
        return max(self.worst, t - self.end) if self.member else self.worst


class LrtFusion:
    """Fuses count batches into the LRT; decides at the deadline, or earlier by the rule in force.

    Parameters
    ----------
    model : DetectionModel
        beta, a, default chi and the PFA bound alpha.
    deadline_s : float
        Length T (s) of the decision window, > 0.
    start_s : float, optional
        Window start (sender clock, s); default: ``t0`` of the first accepted batch.
    sequential : bool
        Enable the sequential rule (module docstring); without ``rule``, False is ``"deadline"``.
    rule : {"sequential", "deadline", "exact"}, optional
        The decision rule (module docstring); default the one ``sequential`` says. Given, it
        must agree with a ``sequential`` that is True.
    exact_rho : float
        The exact rule's spending exponent rho, in (0, 1000]: alpha (t/T)^rho spent by time t.
    early_pfa : float, optional
        alpha_e, the share of alpha spent on early "radioactive" decisions; default alpha/2
        (sequential rule only).
    early_pmd : float
        beta_e, the missed-detection budget of early "not radioactive" decisions (sequential and
        exact rules).
    grace_s : float
        Wait this long after the deadline for batches still in flight before deciding.
    bound_period_s : float
        Between decisions, the reported threshold and bounds are those of the data at most
        this many seconds (of ``report``'s ``t``) old; 0 solves (3b) at every report with new data.
    max_gap_s : float
        Longest stretch (s) a member of the team (``expect``) may go without data before the
        decision is inconclusive (module docstring, "Missing data"); infinite: never.
    max_pmd : float
        Largest PMD bound, in (0, 1], with which the deadline rule decides *not radioactive*;
        above it the decision is *inconclusive* (module docstring). 1: any feasible bound.
    """

    def __init__(self, model: DetectionModel, deadline_s: float, *, start_s: float | None = None,
                 sequential: bool = False, rule: Rule | None = None, exact_rho: float = 1.0,
                 early_pfa: float | None = None, early_pmd: float = 0.01, grace_s: float = 0.0,
                 bound_period_s: float = 0.0, max_gap_s: float = math.inf, max_pmd: float = 1.0) -> None:
        if not isinstance(model, DetectionModel):
            raise ValueError(f"model must be a DetectionModel, got {type(model).__name__}")
        if not (math.isfinite(deadline_s) and deadline_s > 0):
            raise ValueError(f"deadline must be a finite number of seconds > 0, got {deadline_s!r}")
        if start_s is not None and not math.isfinite(start_s):
            raise ValueError(f"start_s must be finite, got {start_s!r}")
        if not (math.isfinite(grace_s) and grace_s >= 0):
            raise ValueError(f"grace_s must be >= 0, got {grace_s!r}")
        if not (math.isfinite(bound_period_s) and bound_period_s >= 0):
            raise ValueError(f"bound_period_s must be >= 0, got {bound_period_s!r}")
        if not max_gap_s > 0:
            raise ValueError(f"max_gap_s must be > 0, got {max_gap_s!r}")
        if not 0 < max_pmd <= 1:
            raise ValueError(f"max_pmd must be in (0, 1], got {max_pmd!r}")
        if rule is None:
            rule = "sequential" if sequential else "deadline"
        elif rule not in ("sequential", "deadline", "exact"):
            raise ValueError(f"rule must be 'sequential', 'deadline' or 'exact', got {rule!r}")
        elif sequential and rule != "sequential":
            raise ValueError(f"sequential=True contradicts rule={rule!r}")
        sequential = rule == "sequential"
        if rule == "exact" and not (isinstance(exact_rho, int | float) and 0 < exact_rho <= 1e3):
            raise ValueError(f"exact_rho must be in (0, 1000], got {exact_rho!r}")
        alpha_e = model.alpha / 2 if early_pfa is None else early_pfa
        if sequential and not 0 < alpha_e < model.alpha:
            raise ValueError(f"early_pfa must be in (0, alpha={model.alpha}), got {alpha_e!r}")
        if rule != "deadline":
            if not 0 < early_pmd < 1:
                raise ValueError(f"early_pmd must be in (0, 1), got {early_pmd!r}")
            if early_pmd > max_pmd:
                raise ValueError(f"early_pmd ({early_pmd!r}) must not exceed max_pmd ({max_pmd!r}): an early "
                                 "'not radioactive' would be one the deadline rule refuses")
        self.model, self.deadline_s, self.grace_s = model, float(deadline_s), float(grace_s)
        self.sequential = sequential
        self.rule: Rule = rule
        self.exact_rho = float(exact_rho) if rule == "exact" else 1.0
        self.start_s = start_s
        self._alpha_e = alpha_e if sequential else 0.0
        self._beta_e = early_pmd if rule != "deadline" else 0.0
        self._alpha_t = model.alpha - self._alpha_e
        self._upper = -math.log(alpha_e) if sequential else math.inf
        self._lower = math.log(early_pmd) if rule != "deadline" else -math.inf
        self._exact = ExactRule(model.alpha, self.deadline_s, self.exact_rho) if rule == "exact" else None
        self._data = _Samples()
        # What export_state needs of each folded batch: sysid, seq, t0, t1, counts, mu. Python
        # lists, so that exporting copies them instead of converting an array's every element.
        self._rows: tuple[list[int], list[int], list[float], list[float], list[int], list[float]] = \
            ([], [], [], [], [], [])
        self._stat = 0.0
        self._tracks: dict[int, _Track] = {}
        self._refused: dict[str, int] = {}
        self._bound_period_s = float(bound_period_s)
        self._bound: ChernoffBound | None = None
        self._bound_stale = True
        self._bound_t = -math.inf
        self._bound_n = -1   # batches the bound was solved on, and its warm start: for export_state
        self._bound_p0 = 1.0
        self._decision: Decision = "pending"
        self._decided_at: float | None = None
        self._final: FusionStatus | None = None
        self._reason = ""
        self._max_gap_s = float(max_gap_s)
        self._cover: dict[int, _Coverage] = {}
        self._down: tuple[float, float] | None = None  # the newest outage (from, to); to = inf while down
        self._link_worst = 0.0
        self._gap_over = False  # a closed stretch beyond max_gap_s was seen (it stays seen)
        self._max_pmd = float(max_pmd)
        self._plan_mu: np.ndarray | None = None  # per member, at its place in the current formation
        self._projected: float | None = None
        self._projected_t = -math.inf

    # ------------------------------------------------------------------ input

    @property
    def end_s(self) -> float | None:
        """Window end (sender clock, s), once the start is known."""
        return None if self.start_s is None else self.start_s + self.deadline_s

    @property
    def refused(self) -> dict[str, int]:
        """Refused batches by reason."""
        return dict(self._refused)

    def _refuse(self, why: str) -> str:
        self._refused[why] = self._refused.get(why, 0) + 1
        return why

    def add_batch(self, batch: CountBatch, mean_mu: float) -> str:
        """Fold one batch in, with its interval-mean SNR ``mean_mu`` (>= 1, eq. 2c).

        Returns ``"accepted"`` or the reason it was refused (``"duplicate"``, ``"before_window"``,
        ``"after_deadline"``, ``"after_decision"``, ``"bad_mu"``, ``"empty_interval"``); refusals
        are counted in ``status().refused``. An accepted batch covers its interval of its
        detector's time (``expect``).
        """
        if not (isinstance(mean_mu, int | float) and math.isfinite(mean_mu) and mean_mu >= 1.0):
            return self._refuse("bad_mu")
        if batch.t1 - batch.t0 <= 0:
            return self._refuse("empty_interval")
        if self._final is not None:
            return self._refuse("after_decision")
        if self.start_s is None:
            self.start_s = batch.t0
        if batch.t0 < self.start_s - _EDGE_TOL_S:
            return self._refuse("before_window")
        if batch.t1 > self.start_s + self.deadline_s + _EDGE_TOL_S:
            return self._refuse("after_deadline")
        if self._take_seq(batch) is None:
            return self._refuse("duplicate")
        w = self.model.beta_cps * (batch.t1 - batch.t0)
        log_mu = math.log(mean_mu)
        self._fold(batch, float(mean_mu), w)
        self._stat += batch.counts * log_mu - w * (mean_mu - 1.0)
        self._bound_stale = True
        self._covered(batch.sysid, batch.t0, batch.t1)
        if self._exact is not None:
            self._exact_fold(batch, float(mean_mu), w)
        elif self.sequential and self._decision == "pending":
            if self._stat >= self._upper:
                self._decide("radioactive", batch.t1, "sequential: statistic above log(1/alpha_e)")
            elif self._stat <= self._lower and not self._data_missing(batch.t1):
                self._decide("not_radioactive", batch.t1, "sequential: statistic below log(beta_e)")
        return "accepted"

    def _exact_fold(self, batch: CountBatch, mu: float, w: float) -> None:
        """The exact rule's look after an accepted batch (module docstring, "Exact rule")."""
        assert self._exact is not None and self.start_s is not None
        if self._exact.fold(batch.counts, mu, w, batch.t1 - self.start_s):
            self._decide("radioactive", batch.t1, f"{_EXACT_EARLY} statistic reached the exact boundary "
                         f"(alpha spent {self._exact.spent:.3g})")
        elif self._stat <= self._lower and not self._data_missing(batch.t1):
            self._decide("not_radioactive", batch.t1, f"{_EXACT_EARLY} statistic below log(beta_e)")

    def _fold(self, batch: CountBatch, mu: float, w: float) -> None:
        """Keep an accepted batch with its SNR ``mu`` and exposure ``w``: for the bound and the export."""
        self._data.append(mu, w)
        for column, value in zip(self._rows, (batch.sysid, batch.seq, batch.t0, batch.t1, batch.counts, mu),
                                 strict=True):
            column.append(value)

    def expect(self, sysids: Iterable[int], t: float) -> None:
        """From time ``t`` (s, sender clock) on, the team is ``sysids``: their data is expected.

        Call it when the window opens and whenever the team changes; a vehicle that leaves owes
        no data until it is back.
        """
        t = self._in_window(t)
        team = set(sysids)
        for s, c in self._cover.items():
            if c.member and s not in team:
                c.leave(t)
        for s in team:
            c = self._cover.get(s)
            if c is None:
                self._cover[s] = _Coverage(t)
            elif not c.member:
                c.join(t)

    def data_link(self, up: bool, t: float) -> None:
        """The data link (the batches' way in) is ``up`` or down from time ``t`` (s, sender clock).

        While it is down, the time counts as uncovered for every member of the team.
        """
        down_now = self._down is not None and self._down[1] == math.inf
        if not up and not down_now:
            self._down = (t, math.inf)
        elif up and down_now:
            assert self._down is not None
            self._down = (self._down[0], t)
            self._link_worst = max(self._link_worst, self._in_window(t) - self._in_window(self._down[0]))

    def _in_window(self, t: float) -> float:
        """``t`` clamped into the window (unchanged before its start is known)."""
        if self.start_s is None:
            return t
        return min(max(t, self.start_s), self.start_s + self.deadline_s)

    def _covered(self, sysid: int, t0: float, t1: float) -> None:
        c = self._cover.get(sysid)
        if c is None:
            return  # never in the team: its data is no one's gap
        d = self._down
        if d is None or t1 <= d[0] or t0 >= d[1]:
            c.cover(t0, t1)
            return
        # Time while the link was down stays missing, whatever arrives for it later: credit
        # only what lies outside the outage.
        if t0 < d[0]:
            c.cover(t0, d[0])
        if t1 > d[1]:
            c.cover(d[1], t1)

    def missing(self, t: float) -> list[tuple[int, float]]:
        """Members whose data was missing longer than ``max_gap_s`` up to time ``t`` (s), worst first.

        Each as ``(sysid, seconds)``, the longest uncovered stretch within the window (one still
        open at ``t`` included).
        """
        t = self._in_window(t)
        over = [(s, c.longest(t)) for s, c in self._cover.items()]
        return sorted(((s, g) for s, g in over if g > self._max_gap_s), key=lambda x: (-x[1], x[0]))

    def _data_missing(self, t: float) -> bool:
        if not math.isfinite(self._max_gap_s):
            return False
        # A closed stretch too long stays so (the worst only grows): remembered, so that the
        # batches after it do not scan the team again. An open one is not: it may be batches
        # still waiting in the station's queue for their trajectory, which close it when folded.
        if not self._gap_over:
            self._gap_over = any(c.worst > self._max_gap_s for c in self._cover.values())
        return self._gap_over or bool(self.missing(t))

    def _missing_reason(self, t: float) -> str:
        over = self.missing(t)
        names = ", ".join(f"vehicle {s} for {g:.1f} s" for s, g in over[:_MISSING_LISTED])
        more = f" and {len(over) - _MISSING_LISTED} more" if len(over) > _MISSING_LISTED else ""
        link = self._link_worst
        if self._down is not None and self._down[1] == math.inf:
            link = max(link, self._in_window(t) - self._in_window(self._down[0]))
        why = f" (data link down for {link:.1f} s)" if link > self._max_gap_s else ""
        return f"detector data missing: {names}{more}{why}"

    def add_gap(self, batch: CountBatch) -> str:
        """Record a batch that arrived but cannot be used (e.g. no trajectory for its interval).

        Like a lost batch it is left out of both sums and counted in ``gaps``; its sequence
        number is taken, so a copy arriving later is a duplicate.
        """
        track = self._take_seq(batch)
        if track is None:
            return self._refuse("duplicate")
        track.unusable += 1
        track.unusable_seqs.add(batch.seq)
        return "gap"

    def _take_seq(self, batch: CountBatch) -> _Track | None:
        """Mark ``batch.seq`` seen on its detector's track; None if it was seen before."""
        track = self._tracks.get(batch.sysid)
        if track is None:
            track = self._tracks[batch.sysid] = _Track(batch.seq)
        if batch.seq in track.seen:
            return None
        track.seen.add(batch.seq)
        track.first = min(track.first, batch.seq)
        track.last = max(track.last, batch.seq)
        return track

    def add_batch_along(self, batch: CountBatch, det_t: ArrayLike, det_pos_enu: ArrayLike,
                        tgt_t: ArrayLike, tgt_pos_enu: ArrayLike, chi_m2: float | None = None) -> str:
        """``add_batch`` with the SNR averaged along measured histories (see :func:`mean_mu_over_interval`).

        ``chi_m2`` is the detector's configured cross-section χ (m², eq. 1; default the model's);
        whatever the batch states is not used (the sender is not trusted with the model). A
        history that cannot be used is refused (``"bad_history"``) rather than raised.
        """
        try:
            mu = mean_mu_over_interval(batch.t0, batch.t1, det_t, det_pos_enu, tgt_t, tgt_pos_enu,
                                       self.model, chi_m2)
        except ValueError:
            return self._refuse("bad_history")
        return self.add_batch(batch, mu)

    def plan(self, mu: ArrayLike | None) -> None:
        """The SNR (eq. 2c) each member sees at its place in the formation flown from now on.

        Parameters
        ----------
        mu : array_like, shape (N,), or None
            One SNR >= 1 per team member (the detector's rate over the background at its
            formation goal); None or empty: no formation, no projection.
        """
        arr = None if mu is None else np.asarray(mu, dtype=float).ravel()
        if arr is not None and arr.size and not (np.all(np.isfinite(arr)) and np.all(arr >= 1.0)):
            raise ValueError("plan: every SNR must be finite and >= 1")
        arr = arr if arr is not None and arr.size else None
        old = self._plan_mu
        same = arr is None if old is None else arr is not None and np.array_equal(arr, old)
        if not same:
            # The station passes its formation every tick; only a new one costs a solve.
            self._plan_mu = arr
            self._projected_t = -math.inf

    # ------------------------------------------------------------------ output

    def _current_bound(self, t: float | None = None) -> ChernoffBound:
        """The (3b) bound of all the data; with ``t``, one at most ``bound_period_s`` old."""
        if self._bound is None or (self._bound_stale and (
                t is None or t - self._bound_t >= self._bound_period_s or t < self._bound_t)):
            # Warm: the root moves little between two reports.
            p0 = self._bound.p if self._bound is not None and self._bound.feasible else 1.0
            self._bound = self._solve(self._data.n, p0)
            self._bound_n, self._bound_p0 = self._data.n, p0
            self._bound_stale = False
            self._bound_t = -math.inf if t is None else t
        return self._bound

    def _solve(self, n: int, p0: float) -> ChernoffBound:
        """The (3b) bound of the first ``n`` folded batches, Newton from ``p0``."""
        d = self._data
        return chernoff_bound(d.mu[:n], d.w[:n], self._alpha_t, p0) if n \
            else chernoff_bound(np.ones(1), np.zeros(1), self._alpha_t)

    def _decide(self, decision: Decision, t: float, reason: str) -> None:
        self._decision = decision
        assert self.start_s is not None
        self._decided_at = max(0.0, min(t - self.start_s, self.deadline_s))
        self._reason = reason
        self._final = self._snapshot(t, exact=True)

    def _snapshot(self, t: float, exact: bool = False) -> FusionStatus:
        if self._exact is not None:
            return self._exact_snapshot(t)
        b = self._current_bound(None if exact else t)
        elapsed = 0.0 if self.start_s is None else max(0.0, t - self.start_s)
        pmd = min(1.0, self._beta_e + b.pmd_bound)
        # Once decided, the bound is final: nothing is projected any more.
        projected = pmd if exact else self._projection(t, b, pmd)
        return FusionStatus(
            t=t, elapsed_s=elapsed, deadline_s=self.deadline_s, statistic=self._stat,
            threshold=b.threshold, pfa_bound=self._alpha_e + b.pfa_bound, pmd_bound=pmd,
            decision=self._decision, decided_at_s=self._decided_at, gaps=self.gaps,
            p=b.p, feasible=b.feasible, reason=self._reason or b.reason,
            batches=self._data.n, refused=sum(self._refused.values()), refused_by=dict(self._refused),
            pmd_bound_projected=projected,
            early_upper=self._upper if self.sequential else None,
            early_lower=self._lower if self.sequential else None,
        )

    def _exact_snapshot(self, t: float) -> FusionStatus:
        """The exact rule's state (module docstring, "Exact rule"): the boundary of the last look."""
        ex = self._exact
        assert ex is not None
        look = ex.final() if ex.closed else ex.preview()
        early = ex.lr_threshold(ex.boundary)
        threshold = ex.lr_threshold(look.boundary) if ex.closed else early
        assert look.p_no_crossing is not None
        elapsed = 0.0 if self.start_s is None else max(0.0, t - self.start_s)
        return FusionStatus(
            t=t, elapsed_s=elapsed, deadline_s=self.deadline_s, statistic=self._stat, threshold=threshold,
            pfa_bound=look.spent if ex.closed else ex.spent,
            pmd_bound=min(1.0, self._beta_e + look.p_no_crossing), decision=self._decision,
            decided_at_s=self._decided_at, gaps=self.gaps, p=math.nan, feasible=math.isfinite(threshold),
            reason=self._reason, batches=self._data.n, refused=sum(self._refused.values()),
            refused_by=dict(self._refused), pmd_bound_projected=None,
            early_upper=early if math.isfinite(early) else None,
            early_lower=self._lower,
        )

    def _exact_deadline(self, t: float) -> None:
        """The exact rule's deadline decision: its last look, then the verdict ``max_pmd`` allows."""
        assert self._exact is not None
        look = self._exact.final()
        assert look.p_no_crossing is not None
        pmd = min(1.0, self._beta_e + look.p_no_crossing)
        if self._data_missing(t):
            self._decide("inconclusive", t, self._missing_reason(t))
        elif self._exact.s >= look.boundary:
            self._decide("radioactive", t, "deadline: statistic reached the exact rule's last boundary")
        elif pmd <= self._max_pmd:
            self._decide("not_radioactive", t, f"deadline: statistic below the exact boundary, PMD guarantee "
                         f"{pmd:.2g} <= max_pmd {self._max_pmd:g}")
        else:
            self._decide("inconclusive", t,
                         f"deadline: statistic below the exact boundary, but the PMD guarantee {pmd:.2g} is "
                         f"above max_pmd {self._max_pmd:g}: too little information to clear the target")

    def _projection(self, t: float, bound: ChernoffBound, pmd: float) -> float | None:
        """The PMD bound at the deadline if the team holds ``plan``'s formation (module docstring).

        Solved again at most every ``bound_period_s`` (like the bound of the data), and at once
        after a new ``plan``.
        """
        if self._plan_mu is None or self.start_s is None:
            return None
        remaining = self.start_s + self.deadline_s - t
        if remaining <= 0:
            return pmd
        if self._projected is None or t - self._projected_t >= self._bound_period_s or t < self._projected_t:
            d = self._data
            n = d.n
            mu = np.concatenate([d.mu[:n], self._plan_mu])
            w = np.concatenate([d.w[:n], np.full(self._plan_mu.size, self.model.beta_cps * remaining)])
            p0 = bound.p if bound.feasible else 1.0
            self._projected = min(1.0, self._beta_e + chernoff_bound(mu, w, self._alpha_t, p0).pmd_bound)
            self._projected_t = t
        return self._projected

    @property
    def gaps(self) -> int:
        """Batches missing from the detectors' sequence numbers so far."""
        return sum(t.gaps() for t in self._tracks.values())

    def status(self, t: float) -> Detection:
        """The ``radswarm/<fleet>/detection`` payload at time ``t`` (see :meth:`report`)."""
        return self.report(t).to_detection()

    def report(self, t: float) -> FusionStatus:
        """State at time ``t`` (sender clock, s), deciding by the deadline rule when it is time.

        The deadline rule decides once ``t >= start + deadline + grace`` (inconclusive if data was
        missing too long). After a decision the result is frozen (gaps and refusals keep counting).
        """
        if self._final is None and self.start_s is not None and \
                t >= self.start_s + self.deadline_s + self.grace_s and self._exact is not None:
            self._exact_deadline(t)
        if self._final is None and self.start_s is not None and \
                t >= self.start_s + self.deadline_s + self.grace_s:
            b = self._current_bound()
            pmd = min(1.0, self._beta_e + b.pmd_bound)
            if self._data_missing(t):
                self._decide("inconclusive", t, self._missing_reason(t))
            elif not b.feasible:
                self._decide("inconclusive", t, b.reason)
            elif self._stat >= b.threshold:
                self._decide("radioactive", t, "deadline: statistic >= threshold")
            elif pmd <= self._max_pmd:
                self._decide("not_radioactive", t, f"deadline: statistic < threshold, PMD bound {pmd:.2g} "
                             f"<= max_pmd {self._max_pmd:g}")
            else:
                self._decide("inconclusive", t,
                             f"deadline: statistic < threshold, but the PMD bound {pmd:.2g} is above max_pmd "
                             f"{self._max_pmd:g}: too little information to clear the target")
        if self._final is not None:
            f = self._final
            elapsed = 0.0 if self.start_s is None else max(0.0, t - self.start_s)
            return FusionStatus(**{**f.__dict__, "t": t, "elapsed_s": elapsed,
                                   "gaps": self.gaps, "refused": sum(self._refused.values()),
                                   "refused_by": dict(self._refused)})
        return self._snapshot(t)

    # ------------------------------------------------------------------ persisting

    def export_state(self) -> FusionState:
        """The test so far as plain data, for ``resume`` in another fusion (another process).

        Returns
        -------
        FusionState
            Everything ``resume`` needs to continue identically.

        Raises
        ------
        ValueError
            Before the window's start is known (nothing to continue).
        """
        if self.start_s is None:
            raise ValueError("the detection window has not started: nothing to export")
        sysid, seq, t0, t1, counts, mu = (list(c) for c in self._rows)
        gap_batches = [(s, q) for s, tr in self._tracks.items() for q in sorted(tr.unusable_seqs)]
        down = None if self._down is None else \
            (self._down[0], None if self._down[1] == math.inf else self._down[1])
        return FusionState(
            start_s=self.start_s, deadline_s=self.deadline_s, beta_cps=self.model.beta_cps, a=self.model.a,
            alpha=self.model.alpha, sequential=self.sequential, rule=self.rule, exact_rho=self.exact_rho,
            early_pfa=self._alpha_e,
            early_pmd=self._beta_e, max_gap_s=None if self._max_gap_s == math.inf else self._max_gap_s,
            batches=FusionBatches(sysid=sysid, seq=seq, t0=t0, t1=t1, counts=counts, mean_mu=mu),
            gap_batches=gap_batches,
            coverage=[CoverageState(sysid=s, end_s=c.end, worst_s=c.worst, member=c.member)
                      for s, c in self._cover.items()],
            link_down=down, link_worst_s=self._link_worst, gap_over=self._gap_over,
            refused=dict(self._refused), decision=self._decision, decided_at_s=self._decided_at,
            reason=self._reason, bound_n=self._bound_n if self._bound is not None else -1,
            bound_p0=self._bound_p0, bound_t=None if self._bound_t == -math.inf else self._bound_t,
        )

    def resume(self, state: FusionState) -> None:
        """Continue the test ``state`` holds (``export_state`` of a fusion of this configuration).

        Only a fresh fusion (nothing added yet) resumes. The state is checked whole before
        anything is taken from it, so a refused one leaves this fusion as it was.

        Parameters
        ----------
        state : FusionState
            As exported; a decoded file's ranges are checked by its type, the rest here.

        Raises
        ------
        ValueError
            This fusion is not fresh, or ``state`` is for another test (model, deadline, rule,
            tolerance) or does not hold together (lists of unequal length, a batch outside the
            window or above the model's largest SNR, a sequence number taken twice, a decision
            without its time); the message says which.
        """
        if self._data.n or self._tracks or self._cover or self._refused or self._down is not None:
            raise ValueError("only a fresh fusion resumes a state")
        self._check(state)
        b = state.batches
        for k in range(len(b.seq)):
            batch = CountBatch(sysid=b.sysid[k], seq=b.seq[k], t0=b.t0[k], t1=b.t1[k], counts=b.counts[k])
            w = self.model.beta_cps * (batch.t1 - batch.t0)
            mu = b.mean_mu[k]
            self._fold(batch, mu, w)
            # The same sum in the same order as add_batch: the same float, bit for bit.
            self._stat += batch.counts * math.log(mu) - w * (mu - 1.0)
            self._take_seq(batch)
            if self._exact is not None:
                # The recursion again in the folding order: the same boundaries, the same spending.
                self._exact.fold(batch.counts, mu, w, batch.t1 - state.start_s)
        for sysid, seq in state.gap_batches:
            track = self._take_seq(CountBatch(sysid=sysid, seq=seq))
            assert track is not None  # _check refused repeated sequence numbers
            track.unusable += 1
            track.unusable_seqs.add(seq)
        for c in state.coverage:
            cover = self._cover[c.sysid] = _Coverage(c.end_s)
            cover.worst, cover.member = c.worst_s, c.member
        self.start_s = state.start_s
        if state.link_down is not None:
            frm, to = state.link_down
            self._down = (frm, math.inf if to is None else to)
        self._link_worst, self._gap_over = state.link_worst_s, state.gap_over
        self._refused = dict(state.refused)
        if state.bound_n >= 0:
            self._bound = self._solve(state.bound_n, state.bound_p0)
            self._bound_n, self._bound_p0 = state.bound_n, state.bound_p0
            self._bound_stale = state.bound_n != self._data.n
            self._bound_t = -math.inf if state.bound_t is None else state.bound_t
        if state.decision != "pending":
            assert state.decided_at_s is not None  # _check
            self._decision, self._decided_at, self._reason = state.decision, state.decided_at_s, state.reason
            if self._exact is not None and not state.reason.startswith(_EXACT_EARLY):
                self._exact.final()  # decided at the deadline: by its last look
            # Its elapsed time and counts are those of each report; the rest is the data's, unchanged.
            self._final = self._snapshot(self.start_s + state.decided_at_s, exact=True)

    def _check(self, state: FusionState) -> None:
        """Raise ``ValueError`` if ``state`` is not for this test or does not hold together."""
        m = self.model
        rule = state.rule or ("sequential" if state.sequential else "deadline")
        mine = (m.beta_cps, m.a, m.alpha, self.deadline_s, self.sequential, self.rule, self.exact_rho,
                self._alpha_e, self._beta_e, None if self._max_gap_s == math.inf else self._max_gap_s)
        theirs = (state.beta_cps, state.a, state.alpha, state.deadline_s, state.sequential, rule,
                  state.exact_rho, state.early_pfa, state.early_pmd, state.max_gap_s)
        if mine != theirs:
            raise ValueError("the state is for another test (model, deadline, rule or data-gap tolerance): "
                             f"{theirs} is not {mine}")
        b = state.batches
        n = len(b.seq)
        if not len(b.sysid) == len(b.t0) == len(b.t1) == len(b.counts) == len(b.mean_mu) == n:
            raise ValueError("the batches' fields are lists of different lengths")
        lo, hi = state.start_s - _EDGE_TOL_S, state.start_s + state.deadline_s + _EDGE_TOL_S
        # The largest SNR of eq. (2c), at zero distance, for any cross-section.
        mu_max = 1.0 + m.a / (2.0 * m.beta_cps)
        for k in range(n):
            if not lo <= b.t0[k] < b.t1[k] <= hi:
                raise ValueError(f"batch {k} ({b.t0[k]!r}, {b.t1[k]!r}) is not an interval inside the window")
            if b.mean_mu[k] > mu_max * (1.0 + 1e-9):
                raise ValueError(f"batch {k}'s SNR {b.mean_mu[k]!r} is above the model's largest, "
                                 f"{mu_max:.6g}")
        taken = set(zip(b.sysid, b.seq, strict=True))
        if len(taken) != n or len(taken | set(state.gap_batches)) != n + len(state.gap_batches):
            raise ValueError("a detector's sequence number is taken twice")
        if len({c.sysid for c in state.coverage}) != len(state.coverage):
            raise ValueError("a detector's coverage is given twice")
        for c in state.coverage:
            if c.end_s > hi:
                raise ValueError(f"vehicle {c.sysid}'s coverage ends at {c.end_s!r}, after the window")
        down = state.link_down
        if down is not None and down[1] is not None and down[1] < down[0]:
            raise ValueError("the data-link outage ends before it starts")
        if state.decision == "pending":
            if state.decided_at_s is not None or state.reason:
                raise ValueError("a pending test with a decision time or reason")
        elif state.decided_at_s is None or state.decided_at_s > state.deadline_s:
            raise ValueError(f"decided ({state.decision}) without a decision time inside the window")
        if state.bound_n > n:
            raise ValueError(f"the bound was solved on {state.bound_n} batches of {n}")
