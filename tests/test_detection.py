"""Detection model and Chernoff bounds (eqs. 1-3) against exact Poisson sums and Monte-Carlo."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import poisson

from gcs.core.detection import (
    ChernoffBound,
    DetectionModel,
    chernoff_bound,
    deadline_for_pmd,
    earliest_feasible_deadline,
    log_pmd_gradient_mu,
    mu_of_distance,
    objective_j,
    pfa_exponent_f,
    static_bound,
)

MODEL = DetectionModel()


def _psi(p: float, mu: np.ndarray, w: np.ndarray) -> float:
    """Log-MGF of the LLR under H0, straight from its definition."""
    return float(np.sum(w * (mu**p - 1.0 - p * (mu - 1.0))))


def test_mu_matches_eq_2c_and_is_monotone() -> None:
    d = np.array([0.0, 0.5, 1.5, 10.0])
    mu = mu_of_distance(d, 2.77e-6, 0.00583, 1.7e4)
    expected = 1 + 2.77e-6 * 1.7e4 / (0.00583 * (2 * 2.77e-6 + d**2))
    np.testing.assert_allclose(mu, expected, rtol=1e-15)
    assert np.all(np.diff(mu) < 0)  # Lemma 1
    assert MODEL.mu(0.5) == pytest.approx(mu[1])


@pytest.mark.parametrize("field,value", [("chi_m2", 0.0), ("beta_cps", -1.0), ("a", math.nan),
                                         ("alpha", 1.0), ("alpha", 0.0)])
def test_model_rejects_bad_values(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        DetectionModel(**{field: value})


def test_bad_inputs_raise_clear_errors() -> None:
    with pytest.raises(ValueError, match="mu must be >= 1"):
        chernoff_bound([0.5], 1.0, 1e-3)
    with pytest.raises(ValueError, match="exposure"):
        chernoff_bound([2.0], -1.0, 1e-3)
    with pytest.raises(ValueError, match="finite"):
        chernoff_bound([math.inf], 1.0, 1e-3)
    with pytest.raises(ValueError, match="alpha"):
        chernoff_bound([2.0], 1.0, 2.0)
    with pytest.raises(ValueError, match="broadcast"):
        chernoff_bound([2.0, 3.0], [1.0, 1.0, 1.0], 1e-3)


@pytest.mark.parametrize("T", [20.0, 50.0, 100.0, 150.0])
def test_p_solves_3b_and_pmd_relation_matches_direct_chernoff(T: float) -> None:
    mu = MODEL.mu([0.5, 1.5, 1.6, 2.3])
    w = np.full(mu.shape, MODEL.beta_cps * T)
    b = chernoff_bound(mu, w, MODEL.alpha)
    assert b.feasible and 0 < b.p < 1
    assert pfa_exponent_f(b.p, mu, w) == pytest.approx(-math.log(MODEL.alpha), rel=1e-10)
    gamma = b.threshold
    assert gamma == pytest.approx(objective_j(b.p, mu, w), rel=1e-12, abs=1e-12)
    # Direct Chernoff bounds at tilt p for threshold gamma.
    pfa_direct = math.exp(_psi(b.p, mu, w) - b.p * gamma)
    pmd_direct = math.exp(_psi(b.p, mu, w) + (1 - b.p) * gamma)
    assert pfa_direct == pytest.approx(MODEL.alpha, rel=1e-9)
    assert b.pmd_bound == pytest.approx(pmd_direct, rel=1e-9)
    # PMD bound = alpha * exp(J): log PMD is affine in J (3a), not proportional to it.
    assert math.log(b.pmd_bound) == pytest.approx(math.log(MODEL.alpha) + objective_j(b.p, mu, w), rel=1e-9)
    # p is also the best tilt for this gamma: no other p gives a tighter PFA bound.
    grid = np.linspace(0.01, 0.99, 981)
    pfa_grid = np.array([_psi(q, mu, w) - q * gamma for q in grid])
    assert pfa_grid.min() >= math.log(MODEL.alpha) - 1e-9


def test_closed_form_equal_mu_matches_iterative_solution() -> None:
    mu = MODEL.mu(0.8)
    single = static_bound([mu], MODEL.beta_cps, 120.0, MODEL.alpha)  # Lambert-W branch
    nudged = static_bound([mu, mu * (1 + 1e-9)], MODEL.beta_cps, 60.0, MODEL.alpha)  # Newton branch
    assert single.feasible
    assert single.p == pytest.approx(nudged.p, rel=1e-7)
    assert pfa_exponent_f(single.p, [mu], MODEL.beta_cps * 120.0) == pytest.approx(-math.log(MODEL.alpha))


def test_pmd_bound_decreases_with_mu_and_deadline() -> None:  # Lemma 2
    d = np.linspace(0.5, 1.2, 8)
    pmd = [static_bound(MODEL.mu([x]), MODEL.beta_cps, 300.0, MODEL.alpha).pmd_bound for x in d]
    assert np.all(np.diff(pmd) > 0)
    mu = MODEL.mu([0.5, 1.5, 1.5])
    by_t = [static_bound(mu, MODEL.beta_cps, T, MODEL.alpha).pmd_bound for T in (20, 50, 100, 150)]
    assert np.all(np.diff(by_t) < 0)


def test_trajectory_form_sums_over_detectors_and_slices() -> None:
    """mu_ik along trajectories (N, K) with exposure beta*dt_k (K,): the discretised (3a)/(3b)."""
    rng = np.random.default_rng(5)
    d = rng.uniform(0.5, 2.5, size=(3, 400))
    dt = rng.uniform(0.05, 0.3, size=400)
    mu = MODEL.mu(d)
    b = chernoff_bound(mu, MODEL.beta_cps * dt, MODEL.alpha)
    flat = chernoff_bound(mu.ravel(), np.tile(MODEL.beta_cps * dt, 3), MODEL.alpha)
    assert b.p == pytest.approx(flat.p, rel=1e-12) and b.pmd_bound == pytest.approx(flat.pmd_bound, rel=1e-12)
    f_value = float(np.sum(MODEL.beta_cps * dt * (b.p * mu**b.p * np.log(mu) - mu**b.p + 1)))
    assert f_value == pytest.approx(-math.log(MODEL.alpha), rel=1e-10)
    # Newton started anywhere in (0, 1] (a previous cycle's p) finds the same root.
    for start in (0.05, 0.9 * b.p, 1.1 * b.p, 1.0):
        warm = chernoff_bound(mu, MODEL.beta_cps * dt, MODEL.alpha, p_start=start)
        assert warm.p == pytest.approx(b.p, rel=1e-12)
        assert warm.threshold == pytest.approx(b.threshold, rel=1e-12)
    # Holding constant distances along the trajectory is the static case.
    const = chernoff_bound(np.repeat(MODEL.mu([0.5, 1.5, 1.5])[:, None], 400, axis=1),
                           np.full(400, MODEL.beta_cps * 0.25), MODEL.alpha)
    static = static_bound(MODEL.mu([0.5, 1.5, 1.5]), MODEL.beta_cps, 100.0, MODEL.alpha)
    assert const.p == pytest.approx(static.p, rel=1e-9)
    assert const.pmd_bound == pytest.approx(static.pmd_bound, rel=1e-9)


def test_infeasible_is_reported_with_condition() -> None:
    mu = MODEL.mu([0.5, 1.5, 1.5])
    t_star = earliest_feasible_deadline(mu, MODEL.beta_cps, MODEL.alpha)
    before = static_bound(mu, MODEL.beta_cps, 0.99 * t_star, MODEL.alpha)
    after = static_bound(mu, MODEL.beta_cps, 1.01 * t_star, MODEL.alpha)
    assert isinstance(before, ChernoffBound)
    assert not before.feasible and math.isnan(before.p) and before.pmd_bound == 1.0
    assert before.threshold == math.inf
    assert "not enough information before the deadline" in before.reason
    assert "-log(alpha)" in before.reason
    assert after.feasible and after.pmd_bound < 1.0 and after.reason == ""
    assert earliest_feasible_deadline([1.0, 1.0], MODEL.beta_cps, MODEL.alpha) == math.inf
    assert not chernoff_bound([1.0], 1e6, MODEL.alpha).feasible


def test_deadline_for_pmd_hits_target() -> None:
    mu = MODEL.mu([0.5, 1.5, 1.5])
    for target in (0.05, 0.01, 1e-6):
        T = deadline_for_pmd(mu, MODEL.beta_cps, MODEL.alpha, target)
        assert static_bound(mu, MODEL.beta_cps, T, MODEL.alpha).pmd_bound == pytest.approx(target, rel=1e-6)
    assert deadline_for_pmd([1.0], MODEL.beta_cps, MODEL.alpha, 0.05) == math.inf
    with pytest.raises(ValueError, match="PMD"):
        deadline_for_pmd(mu, MODEL.beta_cps, MODEL.alpha, 1.5)


def test_gradient_of_log_pmd_matches_finite_difference() -> None:
    mu = MODEL.mu([0.5, 1.5, 1.7])
    w = np.full(3, MODEL.beta_cps * 100.0)
    b = chernoff_bound(mu, w, MODEL.alpha)
    grad = log_pmd_gradient_mu(mu, w, b.p)
    for i in range(3):
        h = 1e-6 * mu[i]
        up, dn = mu.copy(), mu.copy()
        up[i] += h
        dn[i] -= h
        fd = (chernoff_bound(up, w, MODEL.alpha).log_pmd_bound
              - chernoff_bound(dn, w, MODEL.alpha).log_pmd_bound) / (2 * h)
        assert grad[i] == pytest.approx(fd, rel=1e-5)
        assert grad[i] < 0


# ----------------------------------------------------------------- exact Poisson sums and Monte-Carlo


def _exact_error_probs(mu: np.ndarray, w: np.ndarray, gamma: float) -> tuple[float, float]:
    """Exact P0(LLR >= gamma) and P1(LLR < gamma) by enumerating every count vector."""
    L = np.log(mu)
    offset = float(np.sum(w * (mu - 1.0)))
    out = []
    for rates in (w, w * mu):
        values = np.zeros(1)
        probs = np.ones(1)
        for rate, li in zip(rates, L, strict=True):
            n = np.arange(int(poisson.ppf(1 - 1e-15, rate)) + 2)
            pn = poisson.pmf(n, rate)
            values = (values[:, None] + n[None, :] * li).ravel()
            probs = (probs[:, None] * pn[None, :]).ravel()
        llr = values - offset
        out.append(probs)
        out.append(llr)
    p0, llr0, p1, llr1 = out
    return float(p0[llr0 >= gamma].sum()), float(p1[llr1 < gamma].sum())


CASES = {
    1: ([0.5], 60.0),
    3: ([0.5, 1.5, 1.9], 40.0),
    5: ([0.5, 1.5, 1.7, 2.0, 2.4], 30.0),
}


@pytest.mark.parametrize("n", [1, 3, 5])
def test_bounds_hold_against_exact_poisson_sums(n: int) -> None:
    dist, T = CASES[n]
    mu = MODEL.mu(dist)
    w = np.full(n, MODEL.beta_cps * T)
    b = chernoff_bound(mu, w, MODEL.alpha)
    assert b.feasible and b.pmd_bound < 1
    pfa, pmd = _exact_error_probs(mu, w, b.threshold)
    assert 0 < pfa <= b.pfa_bound
    assert 0 < pmd <= b.pmd_bound


@pytest.mark.parametrize("n", [1, 3, 5])
def test_bounds_hold_against_monte_carlo(n: int) -> None:
    dist, T = CASES[n]
    mu = MODEL.mu(dist)
    w = np.full(n, MODEL.beta_cps * T)
    b = chernoff_bound(mu, w, MODEL.alpha)
    rng = np.random.default_rng(1234 + n)
    trials = 200_000
    L = np.log(mu)
    offset = float(np.sum(w * (mu - 1.0)))
    llr0 = rng.poisson(w, size=(trials, n)) @ L - offset
    llr1 = rng.poisson(w * mu, size=(trials, n)) @ L - offset
    pfa_mc = float(np.mean(llr0 >= b.threshold))
    pmd_mc = float(np.mean(llr1 < b.threshold))
    exact_pfa, exact_pmd = _exact_error_probs(mu, w, b.threshold)
    # Monte-Carlo agrees with the exact sums (5 sigma) and sits below the bounds.
    assert abs(pfa_mc - exact_pfa) <= 5 * math.sqrt(exact_pfa / trials) + 1e-5
    assert abs(pmd_mc - exact_pmd) <= 5 * math.sqrt(exact_pmd / trials) + 1e-5
    assert pfa_mc <= b.pfa_bound
    assert pmd_mc <= b.pmd_bound


@settings(derandomize=True, max_examples=200, deadline=None)
@given(
    d=st.lists(st.floats(0.3, 6.0), min_size=1, max_size=8),
    T=st.floats(1.0, 2000.0),
    alpha=st.sampled_from([1e-6, 1e-3, 0.05, 0.3]),
)
def test_p_root_and_bounds_for_any_formation(d: list[float], T: float, alpha: float) -> None:
    mu = MODEL.mu(d)
    w = MODEL.beta_cps * T
    b = chernoff_bound(mu, w, alpha)
    info = float(np.sum(w * (mu * np.log(mu) - mu + 1)))
    assert b.feasible == (info > -math.log(alpha))
    if b.feasible:
        assert 0 < b.p < 1
        assert pfa_exponent_f(b.p, mu, w) == pytest.approx(-math.log(alpha), rel=1e-8)
        assert 0 <= b.pmd_bound <= 1  # may underflow to 0 at huge exposures; the log does not
        assert b.log_pmd_bound == pytest.approx(min(0.0, math.log(alpha) + objective_j(b.p, mu, w)),
                                                rel=1e-8, abs=1e-10)
        assert b.pmd_bound == pytest.approx(math.exp(b.log_pmd_bound), rel=1e-9, abs=1e-300)
    else:
        assert b.pmd_bound == 1.0 and b.reason
