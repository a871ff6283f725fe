"""Detectors (eq. 1): the rate, Λ integrated along the trajectory, and Poisson statistics."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from protocol.world import load_scenario
from sitl_sim.detectors import DetectorBank, DetectorModel, count_rate, snr_mu
from sitl_sim.lockstep import LockstepSim, SimConfig
from sitl_sim.target import TargetPath

ALPHA = 1e-3   # significance of every statistical test below (two-sided)
PAPER = DetectorModel()


def test_rate_is_eq_1() -> None:
    assert PAPER.chi_m2 == 2.77e-6 and PAPER.beta_cps == 0.00583 and PAPER.a == 1.7e4
    d2 = np.array([0.0, 0.25, 1.0, 9.0])
    np.testing.assert_allclose(count_rate(d2, PAPER), 0.00583 + 2.77e-6 * 1.7e4 / (2 * 2.77e-6 + d2))
    cold = DetectorModel(hot=False)
    np.testing.assert_array_equal(count_rate(d2, cold), 0.00583)
    np.testing.assert_allclose(snr_mu(d2, PAPER), 1 + (count_rate(d2, PAPER) - 0.00583) / 0.00583)
    with pytest.raises(ValueError, match="chi_m2"):
        DetectorModel(chi_m2=0.0)
    with pytest.raises(ValueError, match="beta_cps"):
        DetectorModel(beta_cps=float("nan"))


def test_expected_counts_follow_the_continuous_trajectory() -> None:
    # A detector flies past the source in a straight line at speed u with closest approach d0:
    # Λ = ∫ χa/(2χ + d0² + u²t²) dt + β T has a closed form; the trapezoid at 500 Hz must match it.
    m = PAPER
    u, d0, h = 2.0, 0.5, 1.0 / 500.0
    t = np.arange(-2500, 2501) * h        # -5 s .. 5 s
    d2 = d0**2 + (u * t) ** 2
    bank = DetectorBank([1], m, np.random.default_rng(0))
    bank.reset_rate(d2[:1])
    for x in d2[1:]:
        bank.accumulate([x], h)
    c = math.sqrt(2 * m.chi_m2 + d0**2)
    exact = m.chi_m2 * m.a / (u * c) * 2 * math.atan(u * 5.0 / c) + m.beta_cps * 10.0
    assert bank.expected[0] == pytest.approx(exact, rel=1e-6)
    # a rate sampled once at the batch midpoint (what this must not be) is far off
    assert abs(float(count_rate(d0**2, m)) * 10.0 - exact) / exact > 1.0


def _dispersion_test(x: np.ndarray) -> float:
    """Two-sided p-value of the Poisson dispersion test: Σ(x − x̄)²/x̄ ~ χ²(n − 1)."""
    n = len(x)
    D = np.sum((x - x.mean()) ** 2) / x.mean()
    cdf = stats.chi2.cdf(D, n - 1)
    return 2 * min(cdf, 1 - cdf)


def _mean_test(x: np.ndarray, lam: float) -> float:
    """Two-sided p-value of the mean of n Poisson(λ) counts (exact: their sum is Poisson(nλ))."""
    n, s = len(x), int(x.sum())
    return min(1.0, 2 * min(stats.poisson.cdf(s, n * lam), stats.poisson.sf(s - 1, n * lam)))


@pytest.mark.parametrize(("model", "d2"), [
    (PAPER, 0.25),                          # the paper's source 0.5 m away: ~0.02 counts per batch
    (DetectorModel(a=1.7e6), 0.25),         # a strong source: ~2 counts per batch
    (DetectorModel(hot=False), 0.25),       # --cold: background only
])
def test_counts_over_1e4_intervals_are_poisson_with_the_eq_1_rate(model: DetectorModel, d2: float) -> None:
    n_intervals, h = 10_000, 1.0 / 500.0
    steps = round(1.0 / (model.batch_hz * h))
    # 100 detectors at the same distance, 100 batches each: 10^4 seeded intervals
    bank = DetectorBank(np.arange(1, 101), model, np.random.default_rng(2024))
    bank.reset_rate(np.full(100, d2))
    counts = []
    for k in range(n_intervals // 100):
        for _ in range(steps):
            bank.accumulate(np.full(100, d2), h)
        batches = bank.close_batch(k * 0.1, (k + 1) * 0.1)
        assert [b.seq for b in batches] == [k] * 100
        counts.extend(b.counts for b in batches)
    x = np.array(counts, dtype=float)
    lam = float(count_rate(d2, model)) / model.batch_hz
    assert _mean_test(x, lam) > ALPHA
    assert _dispersion_test(x) > ALPHA
    # the same tests do reject a rate 10 % off when there are enough counts to tell
    if lam * n_intervals > 5000:
        assert _mean_test(x, 1.1 * lam) < ALPHA
        rng = np.random.default_rng(1)
        over = rng.poisson(lam * rng.gamma(2.0, 0.5, n_intervals)).astype(float)   # same mean, var > mean
        assert _dispersion_test(over) < ALPHA


def test_lockstep_publishes_counts_of_the_true_trajectory() -> None:
    # A strong source and three vehicles standing at their spawns while the target drives by
    # for 10 s: each vehicle's Λ is the eq. (1) rate integrated along the true distances, and
    # the published counts are Poisson with that mean (one exact test on the fleet total).
    scn = load_scenario("paper")
    sim = LockstepSim(SimConfig(n_vehicles=3, scenario=scn, detector=DetectorModel(a=2e8), seed=5))
    sim.step(10.0)
    batches = sim.pop_count_batches()
    assert len(batches) == 300 and {b.sysid for b in batches} == {1, 2, 3}
    total = sum(b.counts for b in batches)
    t = np.arange(0, 5001) * 0.002
    tpos, _ = TargetPath(scn.target).states(t)
    d2 = np.sum((sim.pos_enu[None] - tpos[:, None]) ** 2, axis=-1)
    expect = float(np.trapezoid(count_rate(d2, sim.cfg.detector), t, axis=0).sum())
    assert expect > 100   # enough counts for the test to tell a wrong rate
    p = 2 * min(stats.poisson.cdf(total, expect), stats.poisson.sf(total - 1, expect))
    assert p > ALPHA, (total, expect)
    # the same test rejects the background-only mean (what --cold would give)
    cold = 3 * 10.0 * sim.cfg.detector.beta_cps
    assert 2 * min(stats.poisson.cdf(total, cold), stats.poisson.sf(total - 1, cold)) < ALPHA
