"""LRT fusion on simulated counts: error rates, log domain, gaps, sequential early decisions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs.core.detection import DetectionModel, chernoff_bound, static_bound
from gcs.core.fusion import FusionStatus, LrtFusion, mean_mu_over_interval
from protocol.topics import CountBatch, DecodeError, Detection, decode, encode

DIST = np.array([0.5, 1.5, 1.5])
BATCH_S = 1.0


def _run(model: DetectionModel, T: float, counts: np.ndarray, mu: np.ndarray, **kw) -> LrtFusion:
    """Feed counts (K batches, N detectors) of BATCH_S each into a fresh fusion, decide at T."""
    fusion = LrtFusion(model, T, start_s=0.0, **kw)
    for k in range(counts.shape[0]):
        for i in range(counts.shape[1]):
            fusion.add_batch(CountBatch(sysid=i + 1, seq=k, t0=k * BATCH_S, t1=(k + 1) * BATCH_S,
                                        counts=int(counts[k, i])), float(mu[i]))
    fusion.report(T)
    return fusion


def _simulate(model: DetectionModel, T: float, trials: int, seed: int, **kw):
    mu = model.mu(DIST)
    k = round(T / BATCH_S)
    rng = np.random.default_rng(seed)
    out = {}
    for hyp, rate in (("h0", model.beta_cps * BATCH_S * np.ones(3)),
                      ("h1", model.beta_cps * BATCH_S * mu)):
        counts = rng.poisson(rate, size=(trials, k, 3))
        out[hyp] = [_run(model, T, counts[j], mu, **kw).report(T) for j in range(trials)]
    return out


MC_MODEL = DetectionModel(alpha=0.05)
MC_T = 20.0


@pytest.fixture(scope="module")
def deadline_runs():
    return _simulate(MC_MODEL, MC_T, 1500, seed=11)


@pytest.fixture(scope="module")
def sequential_runs():
    return _simulate(MC_MODEL, MC_T, 1500, seed=11, sequential=True, early_pmd=0.01)


def test_deadline_rule_error_rates_within_bounds(deadline_runs) -> None:
    h0, h1 = deadline_runs["h0"], deadline_runs["h1"]
    bound = static_bound(MC_MODEL.mu(DIST), MC_MODEL.beta_cps, MC_T, MC_MODEL.alpha)
    assert all(s.decision != "pending" and s.decided_at_s == MC_T for s in h0 + h1)
    assert h0[0].threshold == pytest.approx(bound.threshold, rel=1e-9)
    assert h0[0].pmd_bound == pytest.approx(bound.pmd_bound, rel=1e-9)
    pfa = np.mean([s.decision == "radioactive" for s in h0])
    pmd = np.mean([s.decision == "not_radioactive" for s in h1])
    assert 0 < pfa <= MC_MODEL.alpha
    assert 0 < pmd <= bound.pmd_bound


def test_sequential_decides_earlier_within_its_bounds(deadline_runs, sequential_runs) -> None:
    h0, h1 = sequential_runs["h0"], sequential_runs["h1"]
    # The procedure's stated bounds: PFA <= alpha_e + alpha_T = alpha, PMD <= beta_e + PMD bound at
    # level alpha_T over the full window.
    late = static_bound(MC_MODEL.mu(DIST), MC_MODEL.beta_cps, MC_T, MC_MODEL.alpha / 2)
    stated_pfa, stated_pmd = MC_MODEL.alpha, 0.01 + late.pmd_bound
    at_deadline = [s for s in h0 + h1 if s.decided_at_s == MC_T]
    assert at_deadline
    assert all(s.pfa_bound == pytest.approx(stated_pfa) for s in h0 + h1)
    assert at_deadline[0].pmd_bound == pytest.approx(stated_pmd, rel=1e-9)
    pfa = np.mean([s.decision == "radioactive" for s in h0])
    pmd = np.mean([s.decision == "not_radioactive" for s in h1])
    assert pfa <= stated_pfa and pmd <= stated_pmd
    t_seq = np.mean([s.decided_at_s for s in h0 + h1])
    t_deadline = np.mean([s.decided_at_s for s in deadline_runs["h0"] + deadline_runs["h1"]])
    assert t_seq < t_deadline
    early = [s for s in h0 + h1 if s.decided_at_s < MC_T]
    assert early and all("sequential" in s.reason for s in early)


def test_log_domain_survives_a_million_counts() -> None:
    model = DetectionModel()
    mu = float(model.mu(0.5))
    fusion = LrtFusion(model, 100.0, start_s=0.0)
    n_batches, per = 10, 100_000
    for k in range(n_batches):
        batch = CountBatch(seq=k, t0=10.0 * k, t1=10.0 * (k + 1), counts=per)
        assert fusion.add_batch(batch, mu) == "accepted"
    s = fusion.report(100.0)
    expected = n_batches * (per * math.log(mu) - model.beta_cps * 10.0 * (mu - 1))
    assert math.isfinite(s.statistic) and s.statistic == pytest.approx(expected, rel=1e-12)
    assert s.decision == "radioactive"
    # What multiplying likelihood ratios would have done:
    with np.errstate(over="ignore"):
        assert not np.isfinite(np.prod(np.full(n_batches * per, mu)))
    encode(s.to_detection())  # finite, so it goes on the wire


def test_gap_left_out_of_both_sums_and_reported() -> None:
    model = DetectionModel(alpha=0.05)
    mu = model.mu([0.5, 1.5])
    fusion = LrtFusion(model, 10.0, start_s=0.0)
    accepted_mu, accepted_w, stat = [], [], 0.0
    for k in range(10):
        for i in (0, 1):
            if i == 1 and k in (3, 4):
                continue  # lost on the way
            c = 2 + k % 3
            batch = CountBatch(sysid=i + 1, seq=k, t0=k, t1=k + 1.0, counts=c)
            assert fusion.add_batch(batch, float(mu[i])) == "accepted"
            accepted_mu.append(mu[i])
            accepted_w.append(model.beta_cps)
            stat += c * math.log(mu[i]) - model.beta_cps * (mu[i] - 1)
    s = fusion.report(5.0)
    assert s.gaps == 2 and s.batches == 18
    assert s.statistic == pytest.approx(stat, rel=1e-12)
    b = chernoff_bound(accepted_mu, accepted_w, model.alpha)
    assert s.threshold == pytest.approx(b.threshold) and s.pmd_bound == pytest.approx(b.pmd_bound)
    # Reading the gap as zero counts would have charged its exposure: a lower statistic and
    # another threshold.
    as_zero = chernoff_bound(accepted_mu + [mu[1]] * 2, accepted_w + [model.beta_cps] * 2, model.alpha)
    assert s.statistic - (stat - 2 * model.beta_cps * (mu[1] - 1)) == pytest.approx(
        2 * model.beta_cps * (mu[1] - 1))
    assert s.threshold != pytest.approx(as_zero.threshold, rel=1e-6)
    # A late arrival closes the gap; a duplicate is refused and counted.
    assert fusion.add_batch(CountBatch(sysid=2, seq=3, t0=3.0, t1=4.0, counts=1), float(mu[1])) == "accepted"
    assert fusion.add_batch(CountBatch(sysid=2, seq=3, t0=3.0, t1=4.0, counts=1), float(mu[1])) == "duplicate"
    s = fusion.report(6.0)
    assert s.gaps == 1 and s.refused == 1 and fusion.refused == {"duplicate": 1}
    payload = decode(encode(fusion.status(6.0)), Detection)
    assert isinstance(payload, Detection) and payload.gaps == 1 and payload.decision == "pending"
    assert payload.statistic == pytest.approx(s.statistic) and payload.threshold == pytest.approx(s.threshold)
    # A batch that arrived but could not be placed is a gap too, and its copy a duplicate.
    unplaced = CountBatch(sysid=2, seq=4, t0=4.0, t1=5.0, counts=9)
    assert fusion.add_gap(unplaced) == "gap"
    assert fusion.add_batch(unplaced, float(mu[1])) == "duplicate"
    after = fusion.report(6.0)
    assert after.gaps == 1 and after.statistic == pytest.approx(s.statistic)


def test_refusals_are_reasoned_and_counted() -> None:
    model = DetectionModel()
    fusion = LrtFusion(model, 10.0, start_s=5.0)
    assert fusion.add_batch(CountBatch(seq=0, t0=4.0, t1=5.0), 2.0) == "before_window"
    assert fusion.add_batch(CountBatch(seq=1, t0=14.5, t1=15.5), 2.0) == "after_deadline"
    assert fusion.add_batch(CountBatch(seq=2, t0=6.0, t1=7.0), 0.5) == "bad_mu"
    assert fusion.add_batch(CountBatch(seq=2, t0=6.0, t1=7.0), math.nan) == "bad_mu"
    assert fusion.add_batch(CountBatch(seq=2, t0=6.0, t1=6.0), 2.0) == "empty_interval"
    assert fusion.add_batch_along(CountBatch(seq=2, t0=6.0, t1=7.0), [], np.zeros((0, 3)),
                                  [0.0], np.zeros((1, 3))) == "bad_history"
    assert fusion.report(7.0).refused == 6


def test_infeasible_deadline_is_inconclusive_with_a_null_threshold() -> None:
    model = DetectionModel()
    fusion = LrtFusion(model, 10.0, start_s=0.0, grace_s=0.5)
    fusion.add_batch(CountBatch(seq=0, t0=0.0, t1=10.0, counts=3), float(model.mu(1.5)))
    assert fusion.report(10.2).decision == "pending"  # still within the grace period
    s = fusion.report(10.5)
    assert s.decision == "inconclusive" and not s.feasible and s.pmd_bound == 1.0
    assert "not enough information before the deadline" in s.reason
    assert s.decided_at_s == 10.0
    assert fusion.add_batch(CountBatch(seq=1, t0=9.0, t1=10.0), 2.0) == "after_decision"
    assert math.isinf(s.threshold)
    wire = decode(encode(s.to_detection()), Detection)
    assert not isinstance(wire, DecodeError)
    assert wire.threshold is None and wire.feasible is False and wire.decision == "inconclusive"
    assert b"1e+300" not in encode(s.to_detection()) and b'"threshold":null' in encode(s.to_detection())


def test_the_detection_payload_carries_the_sequential_stops_only_when_the_rule_runs() -> None:
    model = DetectionModel()
    batch = CountBatch(seq=0, t0=0.0, t1=1.0, counts=0)
    seq = LrtFusion(model, 10.0, start_s=0.0, sequential=True, early_pfa=0.9 * model.alpha, early_pmd=0.01)
    seq.add_batch(batch, float(model.mu(1.5)))
    wire = decode(encode(seq.report(1.0).to_detection()), Detection)
    assert not isinstance(wire, DecodeError)
    assert wire.early_upper == pytest.approx(math.log(1 / (0.9 * model.alpha)))
    assert wire.early_lower == pytest.approx(math.log(0.01))
    plain = LrtFusion(model, 10.0, start_s=0.0)
    plain.add_batch(batch, float(model.mu(1.5)))
    wire = decode(encode(plain.report(1.0).to_detection()), Detection)
    assert not isinstance(wire, DecodeError)
    assert wire.early_upper is None and wire.early_lower is None


def _cold_window(max_pmd: float, mu: float, deadline_s: float = 50.0) -> FusionStatus:
    """A deadline decision on zero counts from three detectors at SNR ``mu`` (10 batches/s each)."""
    model = DetectionModel()
    fusion = LrtFusion(model, deadline_s, start_s=0.0, max_pmd=max_pmd)
    n = int(deadline_s * 10)
    for k in range(n):
        for sysid in (1, 2, 3):
            fusion.add_batch(CountBatch(sysid=sysid, seq=k, t0=k / 10, t1=(k + 1) / 10), mu)
    return fusion.report(deadline_s)


def test_not_radioactive_only_with_a_pmd_bound_at_most_max_pmd() -> None:
    strong = _cold_window(0.05, 20.0)
    assert strong.feasible and strong.pmd_bound <= 0.05
    assert strong.decision == "not_radioactive" and "<= max_pmd 0.05" in strong.reason
    assert strong.elapsed_s == 50.0
    weak = _cold_window(0.05, 12.0)
    assert weak.feasible and 0.05 < weak.pmd_bound < 1.0, weak.pmd_bound
    assert weak.decision == "inconclusive"
    assert "above max_pmd 0.05" in weak.reason and "too little information" in weak.reason
    # The paper's rule (any feasible bound clears the target) is max_pmd = 1.
    assert _cold_window(1.0, 12.0).decision == "not_radioactive"


def test_the_projected_bound_is_the_deadline_bound_of_the_formation_held() -> None:
    model = DetectionModel()
    mu = 200.0
    fusion = LrtFusion(model, 20.0, start_s=0.0)
    assert fusion.report(0.0).pmd_bound_projected is None  # no formation yet
    fusion.plan([mu, mu, mu])
    for k in range(50):  # the first 5 s
        for sysid in (1, 2, 3):
            fusion.add_batch(CountBatch(sysid=sysid, seq=k, t0=k / 10, t1=(k + 1) / 10), mu)
    early = fusion.report(5.0)
    # 5 s of data plus 15 s more at the same SNR: the bound of 20 s at that SNR.
    full = chernoff_bound(np.full(3, mu), np.full(3, model.beta_cps * 20.0), model.alpha)
    assert early.pmd_bound_projected == pytest.approx(full.pmd_bound, rel=1e-6)
    assert early.pmd_bound_projected < early.pmd_bound
    # A worse formation projects a worse bound; no formation projects nothing.
    fusion.plan([mu / 4] * 3)
    assert fusion.report(5.0).pmd_bound_projected > early.pmd_bound_projected
    fusion.plan(None)
    assert fusion.report(5.0).pmd_bound_projected is None
    with pytest.raises(ValueError, match=">= 1"):
        fusion.plan([0.5])


def test_max_pmd_and_the_early_budget_are_checked() -> None:
    model = DetectionModel()
    for bad in (0.0, -0.1, 1.5, math.nan):
        with pytest.raises(ValueError, match="max_pmd"):
            LrtFusion(model, 10.0, max_pmd=bad)
    with pytest.raises(ValueError, match="must not exceed max_pmd"):
        LrtFusion(model, 10.0, sequential=True, early_pmd=0.02, max_pmd=0.01)


def test_mean_mu_along_trajectories() -> None:
    model = DetectionModel()
    t = np.linspace(0.0, 10.0, 101)
    target = np.column_stack([t, np.zeros_like(t), np.zeros_like(t)])
    # Flying along at a constant offset: mu of that distance.
    beside = target + np.array([0.0, 1.2, 0.9])
    assert mean_mu_over_interval(2.0, 3.0, t, beside, t, target, model) == pytest.approx(float(model.mu(1.5)))
    # Hovering while the target passes: the integral of mu over the pass (fine quadrature reference).
    still = np.tile([5.0, 1.0, 0.0], (t.size, 1))
    got = mean_mu_over_interval(4.0, 6.0, t, still, t, target, model, samples=401)
    ts = np.linspace(4.0, 6.0, 20001)
    ref = np.mean(model.mu(np.hypot(ts - 5.0, 1.0)))
    assert got == pytest.approx(float(ref), rel=1e-4)
    # The configured cross-section is used, never the one the batch states.
    fusion = LrtFusion(model, 10.0, start_s=0.0)
    big = CountBatch(seq=0, t0=2.0, t1=3.0, counts=1, cross_section_m2=model.chi_m2 / 3)
    assert fusion.add_batch_along(big, t, beside, t, target, chi_m2=4 * model.chi_m2) == "accepted"
    assert fusion._data.mu[0] == pytest.approx(float(model.mu(1.5, chi_m2=4 * model.chi_m2)))


def test_bound_period_lags_the_report_never_the_decision() -> None:
    model = DetectionModel(alpha=0.05, beta_cps=1.0)
    mu = 20.0  # informative enough for (3b) to have a root from the first batch on
    exact = LrtFusion(model, 10.0, start_s=0.0)
    lagged = LrtFusion(model, 10.0, start_s=0.0, bound_period_s=1.0)

    def feed(k: int) -> None:
        for f in (exact, lagged):
            f.add_batch(CountBatch(seq=k, t0=0.1 * k, t1=0.1 * (k + 1), counts=k % 2), mu)

    first = None
    for k in range(5):
        feed(k)
        t = 0.1 * (k + 1)
        e, g = exact.report(t), lagged.report(t)
        assert g.statistic == pytest.approx(e.statistic, rel=1e-12)  # the statistic never lags
        first = first or g.threshold
        # Within the period the reported threshold is that of the first batch's data.
        assert g.threshold == first
        assert e.threshold == first if k == 0 else e.threshold != first
    # Once the period has passed it is the exact one again.
    assert lagged.report(1.2).threshold == pytest.approx(exact.report(1.2).threshold, rel=1e-12)
    for k in range(5, 100):
        feed(k)
    # The deadline decision takes the bound of all the data, lag or not.
    e, g = exact.report(10.0), lagged.report(10.0)
    assert g.decision == e.decision != "pending"
    assert (g.threshold, g.pmd_bound, g.pfa_bound) == (e.threshold, e.pmd_bound, e.pfa_bound)


def test_bad_configuration() -> None:
    with pytest.raises(ValueError, match="deadline"):
        LrtFusion(DetectionModel(), 0.0)
    with pytest.raises(ValueError, match="bound_period_s"):
        LrtFusion(DetectionModel(), 10.0, bound_period_s=-1.0)
    with pytest.raises(ValueError, match="early_pfa"):
        LrtFusion(DetectionModel(), 10.0, sequential=True, early_pfa=0.5)
    with pytest.raises(ValueError, match="early_pmd"):
        LrtFusion(DetectionModel(), 10.0, sequential=True, early_pmd=1.5)


def test_samples_keep_every_batch_past_the_first_buffer() -> None:
    from gcs.core.fusion import _Samples

    rng = np.random.default_rng(7)
    mu, w = 1.0 + rng.random(3000), rng.random(3000)
    data = _Samples()
    for m, x in zip(mu, w, strict=True):
        data.append(float(m), float(x))
    assert data.n == 3000
    assert np.array_equal(data.mu, mu) and np.array_equal(data.w, w)
