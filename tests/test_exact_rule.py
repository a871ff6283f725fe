"""The exact-boundary rule: its recursion against the bench and brute force, its error rates, the fusion."""

from __future__ import annotations

import functools
import importlib.util
import itertools
import math
import sys
from pathlib import Path
from types import ModuleType

import msgspec
import numpy as np
import pytest
from scipy.stats import beta as beta_dist
from scipy.stats import poisson

from gcs.core.detection import DetectionModel, chernoff_bound
from gcs.core.exact import DELTA, S_MAX, ExactRule, exact_boundaries, lattice_weights
from gcs.core.fusion import LrtFusion
from gcs.core.params import DetectionConfig
from protocol.topics import CountBatch

ROOT = Path(__file__).resolve().parent.parent
T = 50.0
BETA_E = 0.01


@functools.cache
def _bench() -> ModuleType:
    """bench/bench_decision_rules.py, the vectorised rules (bench/ is no package)."""
    name = "bench_decision_rules"
    spec = importlib.util.spec_from_file_location(name, ROOT / "bench" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # its dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def _window(seed: int, n_det: int = 3, batch_s: float = 1.0, scale: float = 1.0) -> dict[str, np.ndarray]:
    """A synthetic window in folding order: per batch period, one batch per detector.

    The SNRs wander around a formation like the paper's (one detector close, two farther).
    """
    rng = np.random.default_rng(seed)
    k = round(T / batch_s)
    base = np.array([32.0, 4.2, 4.2, 2.0, 8.0][:n_det])
    mu = 1.0 + (base - 1.0) * scale * np.exp(0.2 * rng.standard_normal((k, n_det)))
    t1 = np.repeat((np.arange(k) + 1) * batch_s, n_det)
    return {"mu": mu.ravel(), "w": np.full(k * n_det, DetectionModel().beta_cps * batch_s),
            "t0": t1 - batch_s, "t1": t1, "sysid": np.tile(np.arange(1, n_det + 1), k),
            "seq": np.repeat(np.arange(k), n_det)}


def _cp_interval(k: int, n: int, level: float) -> tuple[float, float]:
    a = (1.0 - level) / 2
    lo = 0.0 if k == 0 else float(beta_dist.ppf(a, k, n - k + 1))
    hi = 1.0 if k == n else float(beta_dist.ppf(1 - a, k + 1, n - k))
    return lo, hi


def _rejects(win: dict[str, np.ndarray], c: np.ndarray, c_final: int, counts: np.ndarray) -> np.ndarray:
    s = np.cumsum(counts * lattice_weights(win["mu"]), axis=1)
    return (s >= c).any(axis=1) | (s[:, -1] >= c_final)


# ----------------------------------------------------------------------------- the recursion


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("rho", [1.0, 2.0, 4.0, math.inf])
def test_matches_the_bench(seed: int, rho: float) -> None:
    bench = _bench()
    win = _window(seed, n_det=2 + seed % 3)
    t_rel = win["t1"].copy()
    if seed % 2:
        np.random.default_rng(seed).shuffle(t_rel)  # batches folded out of time order
    q = np.rint(np.log(win["mu"]) / bench.DELTA).astype(np.int64)
    assert np.array_equal(q, lattice_weights(win["mu"]))
    grid = bench.grid_of(q, 12)
    c, c_final, spent = bench.exact_boundaries(q, win["w"], t_rel, T, 1e-3, rho, grid)
    power = bench.exact_power(q, win["w"] * win["mu"], c, c_final, grid)
    for s_max in (grid, None):
        kw = {} if s_max is None else {"s_max": s_max}
        mine, final = exact_boundaries(None, win["mu"], win["w"], t_rel, 1e-3, T, rho, **kw)
        never = (S_MAX if s_max is None else s_max) + 1
        # The bench's "none" is its grid's end; the same look places none. A few looks differ by
        # a cell: those where what is left to spend is rounding (the second look at the same
        # time), summed in another order; the law's masses agree (spent, power below).
        ours = np.where(mine == never, -1, mine)
        theirs = np.where(c == grid + 1, -1, c)
        off = np.flatnonzero(ours != theirs)
        assert len(off) <= max(1, len(c) // 50), off
        assert np.all(np.abs(ours[off] - theirs[off]) <= 1)
        assert np.all(ours[off] >= 0) and np.all(theirs[off] >= 0)
        assert (final.boundary == never) == (c_final == grid + 1)
        if c_final != grid + 1:
            assert final.boundary == c_final
        assert math.isclose(final.spent, spent, rel_tol=1e-9)
        assert final.p_no_crossing is not None
        assert math.isclose(final.p_no_crossing, 1.0 - power, rel_tol=1e-9, abs_tol=1e-15)
        assert final.spent <= 1e-3 * (1 + 1e-12)


@pytest.mark.parametrize("rho", [1.0, 3.0])
def test_brute_force_on_a_tiny_window(rho: float) -> None:
    # Three batches with means large enough for the boundaries to cut inside a small support.
    mu = np.array([3.0, 1.7, 5.0])
    w = np.array([0.6, 0.9, 0.4])
    t_rel = np.array([10.0, 30.0, 50.0])
    alpha = 0.05
    c, final = exact_boundaries(None, mu, w, t_rel, alpha, T, rho)
    q = lattice_weights(mu)
    p_rej = {0: 0.0, 1: 0.0}
    n_max = 30
    for n in itertools.product(range(n_max), repeat=3):
        s = np.cumsum(np.asarray(n) * q)
        rej = bool((s >= c).any() or s[-1] >= final.boundary)
        if rej:
            for h, lam in ((0, w), (1, w * mu)):
                p_rej[h] += float(np.prod(poisson.pmf(n, lam)))
    assert math.isclose(p_rej[0], final.spent, rel_tol=1e-9, abs_tol=1e-15)
    assert final.spent <= alpha
    assert final.p_no_crossing is not None
    assert math.isclose(1.0 - p_rej[1], final.p_no_crossing, rel_tol=1e-9, abs_tol=1e-15)
    # Spending: by each look at most alpha (t/T)^rho.
    rule = ExactRule(alpha, T, rho)
    for k in range(3):
        rule.fold(0, float(mu[k]), float(w[k]), float(t_rel[k]))
        assert rule.spent <= alpha * (t_rel[k] / T) ** rho * (1 + 1e-12)


def test_pfa_on_h0_resamples_is_the_exact_law_and_within_alpha() -> None:
    # alpha 0.05 so that a feasible number of draws resolves it.
    alpha, draws = 0.05, 40_000
    win = _window(11, batch_s=0.5, scale=3.0)
    c, final = exact_boundaries(None, win["mu"], win["w"], win["t1"], alpha, T, 1.0)
    assert final.spent <= alpha * (1 + 1e-12)
    rng = np.random.default_rng(20240601)
    counts = rng.poisson(win["w"], size=(draws, len(win["w"])))
    k = int(_rejects(win, c, final.boundary, counts).sum())
    lo, hi = _cp_interval(k, draws, 0.999)
    # The rule spends alpha up to the lattice: the frequency is the recursion's, and not above alpha.
    assert lo <= final.spent <= hi, (k, draws, final.spent)
    assert lo <= alpha
    # At half the level the Clopper-Pearson bound itself shows P_FA under alpha.
    c2, final2 = exact_boundaries(None, win["mu"], win["w"], win["t1"], alpha / 2, T, 1.0)
    k2 = int(_rejects(win, c2, final2.boundary, counts).sum())
    assert _cp_interval(k2, draws, 0.999)[1] < alpha


def test_power_at_least_the_deadline_tests() -> None:
    alpha, draws = 1e-3, 20_000
    win = _window(5, scale=0.5)  # a weak source: the paper's test misses a third
    c, final = exact_boundaries(None, win["mu"], win["w"], win["t1"], alpha, T, 1.0)
    rng = np.random.default_rng(7)
    counts = rng.poisson(win["w"] * win["mu"], size=(draws, len(win["w"])))
    lam = (counts * np.log(win["mu"])).sum(axis=1) - (win["w"] * (win["mu"] - 1.0)).sum()
    np_pd = float((lam >= chernoff_bound(win["mu"], win["w"], alpha).threshold).mean())
    exact_pd = float(_rejects(win, c, final.boundary, counts).mean())
    assert final.p_no_crossing is not None
    assert 0.3 < np_pd < 0.95, np_pd
    assert exact_pd >= np_pd, (exact_pd, np_pd)
    assert math.isclose(exact_pd, 1.0 - final.p_no_crossing, abs_tol=4 * math.sqrt(0.25 / draws))


def test_lattice_threshold_and_final_close_the_rule() -> None:
    rule = ExactRule(1e-3, T)
    assert rule.boundary is None and rule.lr_threshold(None) == math.inf
    rule.fold(0, 4.0, 0.1, 10.0)
    assert rule.boundary is not None and rule.boundary < rule.never
    assert math.isclose(rule.lr_threshold(rule.boundary), DELTA * rule.boundary - 0.1 * 3.0)
    f = rule.final()
    assert rule.closed and rule.final() is f and rule.preview() is f
    with pytest.raises(ValueError, match="deadline's look"):
        rule.fold(0, 4.0, 0.1, 20.0)


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"alpha": 0.0}, "alpha"), ({"alpha": 1.0}, "alpha"), ({"deadline_s": 0.0}, "deadline_s"),
    ({"deadline_s": math.inf}, "deadline_s"), ({"rho": 0.0}, "rho"), ({"rho": math.nan}, "rho"),
    ({"delta": -1.0}, "delta"), ({"s_max": 0}, "s_max"), ({"s_max": 2.5}, "s_max"),
])
def test_bad_parameters_refused(kwargs: dict[str, float], match: str) -> None:
    args = {"alpha": 1e-3, "deadline_s": T, **kwargs}
    with pytest.raises(ValueError, match=match):
        ExactRule(**args)


@pytest.mark.parametrize(("batch", "match"), [
    ((-1, 2.0, 0.1, 1.0), "counts"), ((1.5, 2.0, 0.1, 1.0), "counts"), ((1, 0.5, 0.1, 1.0), "SNR"),
    ((1, math.nan, 0.1, 1.0), "SNR"), ((1, 2.0, -0.1, 1.0), "w"), ((1, 2.0, math.inf, 1.0), "w"),
    ((1, 2.0, 0.1, math.nan), "t_rel_s"),
])
def test_bad_batches_refused(batch: tuple[float, float, float, float], match: str) -> None:
    rule = ExactRule(1e-3, T)
    with pytest.raises(ValueError, match=match):
        rule.fold(*batch)  # type: ignore[arg-type]
    assert rule.batches == 0 and rule.spent == 0.0


def test_whole_window_arrays_must_agree() -> None:
    with pytest.raises(ValueError, match="one entry per batch"):
        exact_boundaries(None, [2.0, 3.0], [0.1], [1.0, 2.0], 1e-3, T)


# ----------------------------------------------------------------------------- the fusion


def _reference(win: dict[str, np.ndarray], counts: np.ndarray, order: np.ndarray, max_pmd: float,
               rho: float = 1.0) -> tuple[str, float, ExactRule]:
    """The exact rule by hand on the class: crossings, the Ville stop, the deadline's look."""
    rule = ExactRule(1e-3, T, rho)
    lam = 0.0
    for j in order:
        mu, w = float(win["mu"][j]), float(win["w"][j])
        lam += int(counts[j]) * math.log(mu) - w * (mu - 1.0)
        if rule.fold(int(counts[j]), mu, w, float(win["t1"][j])):
            return "radioactive", float(win["t1"][j]), rule
        if lam <= math.log(BETA_E):
            return "not_radioactive", float(win["t1"][j]), rule
    f = rule.final()
    assert f.p_no_crossing is not None
    if rule.s >= f.boundary:
        return "radioactive", T, rule
    return ("not_radioactive" if BETA_E + f.p_no_crossing <= max_pmd else "inconclusive"), T, rule


def _feed(fusion: LrtFusion, win: dict[str, np.ndarray], counts: np.ndarray, order: np.ndarray) -> None:
    for j in order:
        batch = CountBatch(sysid=int(win["sysid"][j]), seq=int(win["seq"][j]), t0=float(win["t0"][j]),
                           t1=float(win["t1"][j]), counts=int(counts[j]))
        fusion.add_batch(batch, float(win["mu"][j]))


def test_fusion_decides_as_the_class() -> None:
    model = DetectionModel()
    rng = np.random.default_rng(3)
    seen = set()
    for i in range(60):
        win = _window(100 + i % 6, scale=0.5 + (i % 4) * 0.3)
        hot = i % 2 == 0
        counts = rng.poisson(win["w"] * (win["mu"] if hot else 1.0))
        order = np.arange(len(counts))
        if i % 3 == 0:  # arrival order is not time order: the recursion follows the fusion's
            order = rng.permutation(order)
        for max_pmd in (1.0, 0.05):
            want, at, rule = _reference(win, counts, order, max_pmd)
            fusion = LrtFusion(model, T, start_s=0.0, rule="exact", early_pmd=BETA_E, max_pmd=max_pmd)
            _feed(fusion, win, counts, order)
            rep = fusion.report(T)
            assert (rep.decision, rep.decided_at_s) == (want, at), (i, max_pmd)
            seen.add(want)
            if (want == "not_radioactive" and at == T) or want == "inconclusive":
                f = rule.final()
                assert f.p_no_crossing is not None
                assert math.isclose(rep.pmd_bound, min(1.0, BETA_E + f.p_no_crossing), rel_tol=1e-12)
                assert math.isclose(rep.pfa_bound, f.spent, rel_tol=1e-12)
                assert rep.threshold == pytest.approx(rule.lr_threshold(f.boundary))
            det = rep.to_detection()
            assert det.pfa_bound <= model.alpha * (1 + 1e-12)
            assert det.early_lower == pytest.approx(math.log(BETA_E))
            assert det.pmd_bound_projected is None
    assert {"radioactive", "not_radioactive", "inconclusive"} <= seen


def test_fusion_pending_status_and_refusals() -> None:
    model = DetectionModel()
    win = _window(1)
    fusion = LrtFusion(model, T, start_s=0.0, rule="exact", early_pmd=BETA_E, max_pmd=0.05)
    det = fusion.status(0.0)
    assert det.threshold is None and not det.feasible and det.pfa_bound == 0.0 and det.early_upper is None
    zeros = np.zeros(len(win["mu"]), dtype=int)
    _feed(fusion, win, zeros, np.arange(3))
    det = fusion.status(1.0)
    ex = fusion._exact
    assert ex is not None and ex.batches == 3
    assert det.decision == "pending" and det.threshold is not None and det.feasible
    assert det.threshold == det.early_upper == pytest.approx(ex.lr_threshold(ex.boundary))
    assert 0.0 < det.pfa_bound <= model.alpha * 1.0 / T * (1 + 1e-9)
    assert 0.0 < det.pmd_bound <= 1.0
    # A duplicate and a batch after the deadline are refused before the recursion sees them.
    assert fusion.add_batch(CountBatch(sysid=1, seq=0, t0=0.0, t1=1.0, counts=5), 30.0) == "duplicate"
    assert fusion.add_batch(CountBatch(sysid=1, seq=99, t0=50.0, t1=51.0, counts=5), 30.0) == "after_deadline"
    assert ex.batches == 3 and fusion.report(1.0).decision == "pending"


def test_fusion_export_resume_refolds_the_recursion() -> None:
    model = DetectionModel()
    win = _window(4, scale=0.4)
    rng = np.random.default_rng(9)
    for trial in range(8):
        counts = rng.poisson(win["w"] * (win["mu"] if trial % 2 else 1.0))
        order = np.arange(len(counts))
        a = LrtFusion(model, T, start_s=0.0, rule="exact", exact_rho=2.0, early_pmd=BETA_E, max_pmd=0.05)
        half = len(order) // 2
        _feed(a, win, counts, order[:half])
        state = msgspec.json.decode(msgspec.json.encode(a.export_state()), type=type(a.export_state()))
        assert state.rule == "exact" and state.exact_rho == 2.0
        b = LrtFusion(model, T, start_s=0.0, rule="exact", exact_rho=2.0, early_pmd=BETA_E, max_pmd=0.05)
        b.resume(state)
        assert b.report(half / 3) == a.report(half / 3)
        _feed(a, win, counts, order[half:])
        _feed(b, win, counts, order[half:])
        ra, rb = a.report(T), b.report(T)
        assert ra == rb
        # Resumed after the decision, early or at the deadline, it reports the same.
        c = LrtFusion(model, T, start_s=0.0, rule="exact", exact_rho=2.0, early_pmd=BETA_E, max_pmd=0.05)
        c.resume(a.export_state())
        assert c.report(T + 1.0) == a.report(T + 1.0)
    for other in ({"rule": "exact", "exact_rho": 1.0}, {"rule": "sequential"}, {"rule": "deadline"}):
        d = LrtFusion(model, T, start_s=0.0, early_pmd=BETA_E, max_pmd=0.05, **other)  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="another test"):
            d.resume(state)


def test_fusion_rule_options() -> None:
    model = DetectionModel()
    assert LrtFusion(model, T).rule == "deadline"
    assert LrtFusion(model, T, sequential=True).rule == "sequential"
    assert LrtFusion(model, T, rule="sequential").sequential
    ex = LrtFusion(model, T, rule="exact", exact_rho=3.0)
    assert not ex.sequential and ex.exact_rho == 3.0
    with pytest.raises(ValueError, match="contradicts"):
        LrtFusion(model, T, sequential=True, rule="exact")
    with pytest.raises(ValueError, match="rule must be"):
        LrtFusion(model, T, rule="bayes")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="exact_rho"):
        LrtFusion(model, T, rule="exact", exact_rho=0.0)
    with pytest.raises(ValueError, match="must not exceed max_pmd"):
        LrtFusion(model, T, rule="exact", early_pmd=0.1, max_pmd=0.05)


def test_config_rule() -> None:
    assert DetectionConfig().decision_rule == "sequential"
    assert DetectionConfig(sequential=False).decision_rule == "deadline"
    assert DetectionConfig(rule="exact").decision_rule == "exact"
    assert DetectionConfig(sequential=False, rule="exact", exact_rho=2.0).decision_rule == "exact"
    dec = msgspec.convert({"rule": "deadline"}, DetectionConfig)
    assert dec.decision_rule == "deadline" and dec.exact_rho == 1.0
    with pytest.raises(msgspec.ValidationError, match="contradicts"):
        msgspec.convert({"sequential": False, "rule": "sequential"}, DetectionConfig)
    with pytest.raises(msgspec.ValidationError, match="exact_rho"):
        msgspec.convert({"exact_rho": -1.0}, DetectionConfig)
