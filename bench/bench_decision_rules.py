"""Which decision rule: the LRT's rules replayed with Poisson resamples on flown lockstep windows.

Run: ``.venv/bin/python bench/bench_decision_rules.py [--seeds N] [--resamples M] [--quick]``.

Flights. ``--seeds`` lockstep runs of ``configs/sim.toml`` (the paper's parameters: 3 vehicles,
5 uCi, T = 50 s), seeds 0..N-1 with the campaign's draws (``gcs.campaign.make_draws``: hot or cold,
spawn jitter, target start and shift, track noise), flown through the deadline
(``stop_at_deadline``). The station passed in (``station=``) runs the deadline rule
(``detection.sequential = false``), so its fusion folds every batch of the window (a sequential
one refuses the batches after its decision); nothing in ``GroundStation`` reads the decision, so
the trajectory is the one the default station flies. From each run: the station's
``export_state().fusion.batches`` (sysid, seq, t0, t1, counts, mean_mu, in folding order), and
from the simulator's ``DetectorBank`` (a recording subclass swapped in for the run) each batch's
expected count with the source, ``integral of lambda dt`` along the true trajectories, whatever
the run's hot flag: ``mu_true = Lambda / (beta (t1 - t0))``. The lockstep decision of the default
rule on that run is the default ``LrtFusion`` fed the recorded counts (same batches, same order).

Replays. Per flown window and hypothesis, ``--resamples`` sets of counts: under H0 Poisson(w), under
H1 Poisson(w mean_mu) (the station's SNR) and, for the mu check, Poisson(Lambda) (the truth), with
w = beta (t1 - t0); drawn as a Poisson total placed on the batches in proportion to their means
(the same law as independent Poisson counts per batch). Each set goes through the rules below,
evaluated vectorised; ``check_against_fusion`` feeds a few hundred of them to the product's
``LrtFusion`` (``add_batch`` in the recorded order, ``report`` at the deadline) and asserts the same
decision and decision time for every rule the fusion can run: ``np``, ``seq`` and the ``exact rho``
rules at level alpha (``LrtFusion(rule="exact")``, ``gcs.core.exact``).

Rules. ``np``: the paper's Neyman-Pearson test at the deadline, threshold J(p) of (3b).
``seq a_e``: the sequential rule, radioactive once Lambda >= log(1/a_e), not radioactive once
Lambda <= log(beta_e) (beta_e = 0.01), else the deadline test at alpha - a_e (a_e = alpha: the
fusion needs a_e < alpha, so alpha (1 - 1e-9)). ``exact``: the statistic S = sum n_k q_k with
q_k = round(log(mu_k) / delta) (delta = 0.005, the LR's weights on a lattice) against boundaries
computed from its exact null law given the trajectory (a forward recursion over the batches:
Poisson counts of known means; the masses it cannot follow are charged to the budget), so
P_FA <= alpha holds conditionally on the trajectory, hence overall: ``exact T`` looks only at the
deadline (the most powerful test of these data at level alpha, to the lattice); ``exact rho``
spends alpha (t/T)^rho over the window (Lan-DeMets), the last look at the deadline spending what
is left, with the Ville lower stop at beta_e. The trajectories do not depend on the counts (the
formation ignores them), which every guarantee here needs.

max_pmd. Each rule with max_pmd 1 and 0.05 (``detection.max_pmd``, configs/sim.toml's 0.05): at
the deadline a "not radioactive" whose missed-detection guarantee exceeds max_pmd is
"inconclusive", and so is every deadline decision below the threshold when (3b) has no root
(``LrtFusion.report``; the fusion check runs the fusion with ``max_pmd``). Guarantees:
``np``/``seq``: the fusion's ``pmd_bound`` (beta_e + alpha_T e^gamma_T); ``exact``: beta_e + the
exact probability under H1 of no upper crossing (the same recursion with the H1 means). An early
Ville "not radioactive" has beta_e = 0.01. ``exact rho = 4 at alpha/10`` spends a tenth of alpha.

Columns. PFA: resamples under H0 decided radioactive, with the Clopper-Pearson 95 % interval;
exact PFA: the recursion's (exact rules); "PFA <= 1e-3": shown (interval below alpha),
consistent (interval reaches below alpha) or violated. P_D: under H1 with the station's SNRs, and
with the simulator's (truth). Decision times: every hot resample, a deadline decision at T.
"radioactive by 15 s": hot resamples decided radioactive within 15 s of the window opening.

Limits. The NP ceiling is the randomised most powerful test at level alpha on the data up to
15 s and up to T, per window, computed exactly under the lattice statistic: no rule with
P_FA <= alpha decides "radioactive" by that time with a larger probability. The static plan is
the station's formation at the deadline held for T: its Chernoff PMD bound, the deadline that
bound needs for 0.05 (``deadline_for_pmd``), and the exact P_D of the plan.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import hashlib
import math
import os
import pickle
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import msgspec
import numpy as np
from scipy.stats import beta as beta_dist

ROOT = Path(__file__).resolve().parent.parent

ALPHA_E_DEFAULT_PMD = 0.01
DELTA = 0.005          # lattice of the exact rules' statistic (log mu units)
GOAL_PD, GOAL_T_S = 0.95, 15.0


# ----------------------------------------------------------------------------- flights


def _recording_bank() -> type:
    from sitl_sim.detectors import DetectorBank

    class RecordingBank(DetectorBank):
        """DetectorBank that keeps each batch's expected count with the source present."""

        records: ClassVar[list[tuple[int, int, float, float, float, float]]] = []

        def reset_rate(self, d2_m2: Any) -> None:
            m = self.model
            self._hot_prev = m.beta_cps + m.chi_m2 * m.a / (2.0 * m.chi_m2 + np.asarray(d2_m2, dtype=float))
            super().reset_rate(d2_m2)

        def accumulate_samples(self, d2_m2: Any, dt: float) -> None:
            d2 = np.asarray(d2_m2, dtype=float)
            m = self.model
            rate = m.beta_cps + m.chi_m2 * m.a / (2.0 * m.chi_m2 + d2)  # eq. (1), source present
            prev = rate[0] if getattr(self, "_hot_prev", None) is None else self._hot_prev
            lam = getattr(self, "_hot_lam", None)
            lam = np.zeros(d2.shape[1]) if lam is None else lam
            self._hot_lam = lam + dt * (0.5 * prev + rate[:-1].sum(axis=0) + 0.5 * rate[-1])
            self._hot_prev = rate[-1]
            super().accumulate_samples(d2_m2, dt)

        def close_batch(self, t0: float, t1: float) -> list:
            flown = self._lam.copy()
            hot = getattr(self, "_hot_lam", np.zeros_like(flown))
            out = super().close_batch(t0, t1)
            for b, f, h in zip(out, flown, hot, strict=True):
                RecordingBank.records.append((b.sysid, b.seq, t0, t1, float(f), float(h)))
            self._hot_lam = np.zeros_like(flown)
            return out

    return RecordingBank


def fly(cfg_path: str, seed: int) -> dict[str, Any]:
    """One campaign seed flown in lockstep through the deadline; the window's batches and truth."""
    import sitl_sim.lockstep as sl
    from gcs.campaign import CampaignSpec, make_draws
    from gcs.config import load_config
    from gcs.core.station import GroundStation
    from gcs.lockstep import run_lockstep

    c0 = time.process_time()
    cfg = load_config(cfg_path)
    spec = CampaignSpec(cfg, seed + 1)
    d = make_draws(spec, [seed])[0]
    cfg_np = msgspec.structs.replace(cfg, detection=msgspec.structs.replace(cfg.detection, sequential=False))
    bank = _recording_bank()
    bank.records = []
    saved = sl.DetectorBank
    sl.DetectorBank = bank
    try:
        st = GroundStation(cfg_np.station)
        res = run_lockstep(cfg_np, hot=d.hot, seed=d.seed, max_time_s=spec.time_limit_s,
                           stop_at_deadline=True, station=st,
                           spawn_offsets_enu=np.asarray(d.spawn_offsets_enu, dtype=float),
                           target_t0_s=d.target_t0_s, target_shift_enu=d.target_shift_enu,
                           track_noise_m=d.track_noise_m, track_noise_seed=d.track_noise_seed)
    finally:
        sl.DetectorBank = saved
    state = st.export_state()
    assert state is not None
    fs = state.fusion
    b = fs.batches
    truth = {(r[0], r[1]): r for r in bank.records}
    rows = [truth[(s, q)] for s, q in zip(b.sysid, b.seq, strict=True)]
    assert all(abs(r[2] - t0) < 1e-9 and abs(r[3] - t1) < 1e-9
               for r, t0, t1 in zip(rows, b.t0, b.t1, strict=True))
    plan = getattr(st, "_last", None)  # the station's formation at the end: offsets from the target, m
    chi = np.asarray(cfg.station.cross_sections_m2, dtype=float)
    plan_mu = np.full(len(chi), np.nan) if plan is None else \
        np.sort([float(st.model.mu(np.linalg.norm(o), c)) for o, c in zip(plan.offsets, chi, strict=True)])
    return {
        "seed": seed, "hot": bool(d.hot), "start_s": fs.start_s, "decision": fs.decision,
        "sysid": np.asarray(b.sysid), "seq": np.asarray(b.seq),
        "t0": np.asarray(b.t0), "t1": np.asarray(b.t1),
        "counts": np.asarray(b.counts), "mu": np.asarray(b.mean_mu),
        "lam_flown": np.asarray([r[4] for r in rows]), "lam_hot": np.asarray([r[5] for r in rows]),
        "plan_mu": plan_mu,
        "plan_pmd_bound": float(res.formation_pmd_bound) if res.formation_pmd_bound is not None else math.nan,
        "refused": dict(fs.refused), "cpu_s": time.process_time() - c0,
    }


def _fly_job(cfg_path: str, seed: int) -> dict[str, Any]:
    """``fly`` for a worker process: any error comes back as a RuntimeError with its traceback."""
    try:
        return fly(cfg_path, seed)
    except Exception:  # some of the project's errors do not survive pickling
        import traceback

        raise RuntimeError(f"seed {seed}: {traceback.format_exc()}") from None


def fly_all(cfg_path: str, seeds: list[int], jobs: int, cache: Path | None) -> list[dict[str, Any]]:
    """Fly ``seeds`` (``jobs`` at a time); with ``cache`` (a directory) keep each flight and reuse it."""
    key = hashlib.sha256(Path(cfg_path).read_bytes()).hexdigest()[:16]
    done: dict[int, dict[str, Any]] = {}
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
        for s in seeds:
            path = cache / f"{key}-{s}.pkl"
            if path.exists():
                done[s] = pickle.loads(path.read_bytes())
        if done:
            print(f"flights: {len(done)} of {len(seeds)} from {cache}", file=sys.stderr)

    def keep(f: dict[str, Any]) -> None:
        done[f["seed"]] = f
        if cache is not None:
            (cache / f"{key}-{f['seed']}.pkl").write_bytes(pickle.dumps(f))
        print(f"flew seed {f['seed']} ({'hot' if f['hot'] else 'cold'}) in {f['cpu_s']:.1f} s CPU",
              file=sys.stderr)

    todo = [s for s in seeds if s not in done]
    if jobs > 1 and len(todo) > 1:
        with cf.ProcessPoolExecutor(jobs) as ex:
            for f in ex.map(_fly_job, [cfg_path] * len(todo), todo):
                keep(f)
    else:
        for s in todo:
            keep(fly(cfg_path, s))
    return [done[s] for s in seeds]


# ----------------------------------------------------------------------------- exact null law


def _pois_pmf(lam: float, tol: float = 1e-18) -> np.ndarray:
    """Poisson(lam) probabilities of 0, 1, ... up to where they fall below ``tol`` (past the mean)."""
    out = [math.exp(-lam)]
    n = 0
    while n < lam or out[-1] > tol:
        n += 1
        out.append(out[-1] * lam / n)
    return np.asarray(out)


def exact_boundaries(q: np.ndarray, lam0: np.ndarray, t_rel: np.ndarray, deadline_s: float, alpha: float,
                     rho: float, grid: int) -> tuple[np.ndarray, int, float]:
    """Per-batch upper boundaries c_k on S_k = cumsum(n q) and the deadline's, from S's exact H0 law.

    Spending alpha (t/T)^rho (rho = inf: only the deadline look). Returns (c (K,), c_final, spent);
    c = grid + 1 means no rejection there. Masses the recursion does not follow (more than
    n_max counts in one batch, S beyond the grid) are charged to the budget as if they rejected.
    """
    p = np.zeros(grid + 1)
    p[0] = 1.0
    spent = 0.0
    never = grid + 1
    c = np.full(len(q), never, dtype=np.int64)
    for k in range(len(q)):
        p, lost = _advance(p, int(q[k]), float(lam0[k]))
        spent += lost
        f = 0.0 if not math.isfinite(rho) else min(1.0, max(0.0, t_rel[k] / deadline_s)) ** rho
        c[k], spent, p = _look(p, alpha * f - spent, spent)
    c_final, spent, p = _look(p, alpha - spent, spent)
    return c, c_final, spent


def _advance(p: np.ndarray, qk: int, lam: float) -> tuple[np.ndarray, float]:
    """The law of S after one batch of weight ``qk`` and Poisson mean ``lam``; the mass lost."""
    pr = _pois_pmf(lam)
    g = len(p)
    new = pr[0] * p
    for n in range(1, len(pr)):
        s = n * qk
        if s < g:
            new[s:] += pr[n] * p[:g - s]
    total = float(p.sum())
    lost = max(0.0, total - float(new.sum()))  # beyond the grid or beyond n_max
    return new, lost


def _look(p: np.ndarray, allowed: float, spent: float) -> tuple[int, float, np.ndarray]:
    """Smallest c with P(S >= c, alive) <= allowed; reject there (the mass leaves)."""
    g = len(p)
    if allowed <= 0.0:
        return g, spent, p
    tail = np.cumsum(p[::-1])[::-1]  # tail[c] = P(S >= c)
    ok = np.flatnonzero(tail <= allowed)
    c = int(ok[0]) if ok.size else g
    if c < g:
        spent += float(tail[c])
        p = p.copy()
        p[c:] = 0.0
    return c, spent, p


def exact_power(q: np.ndarray, lam1: np.ndarray, c: np.ndarray, c_final: int, grid: int) -> float:
    """P1(S crosses c_k at some k or c_final at the deadline), the upper boundary alone.

    S never decreases, so the mass that leaves the grid crosses the deadline's boundary at the latest.
    """
    p = np.zeros(grid + 1)
    p[0] = 1.0
    hit = 0.0
    for k in range(len(q)):
        p, lost = _advance(p, int(q[k]), float(lam1[k]))
        hit += lost
        if c[k] <= grid:
            hit += float(p[c[k]:].sum())
            p[c[k]:] = 0.0
    if c_final <= grid:
        hit += float(p[c_final:].sum())
    return min(1.0, hit)


def np_ceiling(q: np.ndarray, lam0: np.ndarray, lam1: np.ndarray, alpha: float, grid: int) -> float:
    """Power of the randomised most powerful level-alpha test on S (exact laws of S under H0 and H1)."""
    p0 = np.zeros(grid + 1)
    p0[0] = 1.0
    p1 = p0.copy()
    for k in range(len(q)):
        p0, _ = _advance(p0, int(q[k]), float(lam0[k]))
        p1, _ = _advance(p1, int(q[k]), float(lam1[k]))
    # The likelihood ratio of S's laws, highest first (the NP lemma's order).
    with np.errstate(divide="ignore", invalid="ignore"):
        lr = np.where(p0 > 0, p1 / p0, np.inf)
    order = np.argsort(-lr, kind="stable")
    a0, a1 = p0[order], p1[order]
    lost0 = max(0.0, 1.0 - float(p0.sum()))  # the mass off the grid: give it to H0's rejection region
    c0 = np.cumsum(a0) + lost0
    k = int(np.searchsorted(c0, alpha, side="right"))  # a0[:k] fit fully
    power = float(a1[:k].sum())
    if k < len(a0) and a0[k] > 0:
        used = (c0[k - 1] if k else lost0)
        power += a1[k] * max(0.0, alpha - used) / a0[k]
    return min(1.0, power + max(0.0, 1.0 - float(p1.sum())))


# ----------------------------------------------------------------------------- rules


@dataclass(frozen=True)
class Rule:
    name: str
    kind: str               # "np", "seq" or "exact"
    alpha_e: float = 0.0    # seq: early false-alarm share
    beta_e: float = 0.0     # seq / exact: Ville lower stop (0: none)
    rho: float = math.inf   # exact: spending exponent (inf: deadline only)
    level: float = 1.0      # exact: the false-alarm level spent, times alpha


@dataclass
class Window:
    """One flown window prepared for the rules: the statistics' deterministic parts and thresholds."""

    f: dict[str, Any]
    w: np.ndarray
    L: np.ndarray
    drift: np.ndarray               # w (mu - 1) per batch
    t_rel: np.ndarray               # each batch's decision time if it decides, s since the window opened
    q: np.ndarray
    thr: dict[str, float]           # deadline threshold on Lambda per rule (np / seq)
    pmd_guard: dict[str, float]     # the deadline "not radioactive" guarantee per rule; inf: none
    bounds: dict[str, tuple[np.ndarray, int]]  # exact rules: (c_k, c_final)
    spent: dict[str, float]         # exact rules: P0(reject) by the recursion (lost mass charged)


def grid_of(q: np.ndarray, counts: int) -> int:
    return int(counts * max(1, int(q.max()))) + 1


def prepare(f: dict[str, Any], rules: list[Rule], model: Any, deadline_s: float) -> Window:
    from gcs.core.detection import chernoff_bound

    w = model.beta_cps * (f["t1"] - f["t0"])
    mu = f["mu"]
    L = np.log(mu)
    t_rel = np.minimum(np.maximum(f["t1"] - f["start_s"], 0.0), deadline_s)
    q = np.rint(L / DELTA).astype(np.int64)
    grid = grid_of(q, 12)
    thr, guard, bounds, spent_by = {}, {}, {}, {}
    for r in rules:
        if r.kind in ("np", "seq"):
            b = chernoff_bound(mu, w, model.alpha - r.alpha_e)
            thr[r.name] = b.threshold
            # No root of (3b): inconclusive at the deadline whatever max_pmd (LrtFusion.report).
            guard[r.name] = min(1.0, r.beta_e + b.pmd_bound) if b.feasible else math.inf
        else:
            a = model.alpha * r.level
            c, c_final, spent = exact_boundaries(q, w, t_rel, deadline_s, a, r.rho, grid)
            assert spent <= a * (1 + 1e-9), (r.name, spent)
            bounds[r.name] = (c, c_final)
            spent_by[r.name] = spent
            guard[r.name] = min(1.0, r.beta_e + 1.0 - exact_power(q, w * mu, c, c_final, grid))
    return Window(f=f, w=w, L=L, drift=w * (mu - 1.0), t_rel=t_rel, q=q, thr=thr, pmd_guard=guard,
                  bounds=bounds, spent=spent_by)


def sample_counts(rng: np.random.Generator, lam: np.ndarray, m: int) -> np.ndarray:
    """(m, K) independent Poisson(lam) counts: a Poisson total per row placed in proportion to lam."""
    k = len(lam)
    total = float(lam.sum())
    n = rng.poisson(total, m)
    cdf = np.cumsum(lam) / total
    idx = np.minimum(np.searchsorted(cdf, rng.random(int(n.sum())), side="right"), k - 1)
    rows = np.repeat(np.arange(m), n)
    return np.bincount(rows * k + idx, minlength=m * k).reshape(m, k)


def _first(mask: np.ndarray) -> np.ndarray:
    k = mask.shape[1]
    i = mask.argmax(axis=1)
    i[~mask[np.arange(len(i)), i]] = k
    return i


RAD, NOT, INC = 1, 0, 2


@dataclass
class Paths:
    lam: np.ndarray   # (m, K) Lambda after each batch, summed as LrtFusion sums it
    s: np.ndarray     # (m, K) the exact rules' lattice statistic


def paths(win: Window, counts: np.ndarray) -> Paths:
    return Paths(lam=np.cumsum(counts * win.L - win.drift, axis=1), s=np.cumsum(counts * win.q, axis=1))


def decide(win: Window, rule: Rule, pa: Paths, deadline_s: float
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Decisions (RAD/NOT), decision times (s since the window opened), the NOT taken at the deadline."""
    m, k = pa.lam.shape
    never = np.full(m, k)
    if rule.kind == "np":
        up, low = never, never
    elif rule.kind == "seq":
        up = _first(pa.lam >= -math.log(rule.alpha_e))
        low = _first(pa.lam <= math.log(rule.beta_e))
    else:
        up = _first(pa.s >= win.bounds[rule.name][0])
        low = _first(pa.lam <= math.log(rule.beta_e)) if rule.beta_e > 0 else never
    dec = np.full(m, NOT)
    t = np.full(m, deadline_s)
    early_up = up < np.minimum(low, k)
    early_low = low < np.minimum(up, k)
    dec[early_up] = RAD
    t[early_up] = win.t_rel[up[early_up]]
    t[early_low] = win.t_rel[low[early_low]]
    at_deadline = ~(early_up | early_low)
    if rule.kind == "exact":
        rad_t = pa.s[:, -1] >= win.bounds[rule.name][1]
    else:
        rad_t = pa.lam[:, -1] >= win.thr[rule.name]
    dec[at_deadline & rad_t] = RAD
    return dec, t, at_deadline & ~rad_t


def with_max_pmd(win: Window, rule: Rule, dec: np.ndarray, deadline_not: np.ndarray,
                 max_pmd: float) -> np.ndarray:
    """A deadline "not radioactive" whose missed-detection guarantee exceeds ``max_pmd`` is inconclusive."""
    if win.pmd_guard[rule.name] <= max_pmd:
        return dec
    out = dec.copy()
    out[deadline_not] = INC
    return out


def fusion_for(rule: Rule, model: Any, deadline_s: float, start_s: float, max_pmd: float) -> Any:
    from gcs.core.fusion import LrtFusion

    if rule.kind == "np":
        return LrtFusion(model, deadline_s, start_s=start_s, sequential=False, max_pmd=max_pmd)
    if rule.kind == "exact":
        return LrtFusion(model, deadline_s, start_s=start_s, rule="exact", exact_rho=rule.rho,
                         early_pmd=rule.beta_e, max_pmd=max_pmd)
    return LrtFusion(model, deadline_s, start_s=start_s, sequential=True, early_pfa=rule.alpha_e,
                     early_pmd=rule.beta_e, max_pmd=max_pmd)


def fusion_decide(win: Window, rule: Rule, counts: np.ndarray, model: Any, deadline_s: float,
                  max_pmd: float) -> tuple[str, float, bool, float]:
    """The product's LrtFusion on one set of counts in the recorded order, reported at the deadline.

    Returns its decision, decision time, whether it was taken at the deadline, and its pmd_bound.
    """
    from protocol.topics import CountBatch

    f = win.f
    fu = fusion_for(rule, model, deadline_s, f["start_s"], max_pmd)
    for j in range(len(counts)):
        fu.add_batch(CountBatch(sysid=int(f["sysid"][j]), seq=int(f["seq"][j]), t0=float(f["t0"][j]),
                                t1=float(f["t1"][j]), counts=int(counts[j])), float(f["mu"][j]))
    rep = fu.report(f["start_s"] + deadline_s)
    assert rep.decision != "pending"
    early = rep.reason.startswith(("sequential", "exact:"))
    return rep.decision, float(rep.decided_at_s), not early, rep.pmd_bound


def fusion_runs(rule: Rule) -> bool:
    """Whether ``LrtFusion`` runs ``rule``: np, seq, and the exact rules at alpha with a Ville stop."""
    return rule.kind != "exact" or (rule.level == 1.0 and rule.beta_e > 0 and math.isfinite(rule.rho))


def check_against_fusion(wins: list[Window], rules: list[Rule], model: Any, deadline_s: float, n: int,
                         rng: np.random.Generator) -> int:
    """Assert that the vectorised rules decide as LrtFusion on ``n`` resamples per rule.

    H1 and H0 alternate; the fusion with max_pmd 1 and 0.05. Returns the decisions compared.
    """
    checked = 0
    codes = {"radioactive": RAD, "not_radioactive": NOT, "inconclusive": INC}
    for rule in rules:
        if rule.kind == "exact" and not fusion_runs(rule):
            continue
        for i in range(n):
            win = wins[i % len(wins)]
            counts = sample_counts(rng, win.w * (win.f["mu"] if i % 2 == 0 else 1.0), 1)
            dec, t, dl_not = decide(win, rule, paths(win, counts), deadline_s)
            for max_pmd in (1.0, 0.05):
                decision, at, at_deadline, pmd_bound = fusion_decide(win, rule, counts[0], model, deadline_s,
                                                                     max_pmd)
                if decision != "radioactive" and at_deadline and math.isfinite(win.pmd_guard[rule.name]):
                    assert math.isclose(pmd_bound, win.pmd_guard[rule.name], rel_tol=1e-9, abs_tol=1e-15)
                code = codes[decision]
                mine = with_max_pmd(win, rule, dec, dl_not, max_pmd)
                assert (code, round(at, 9)) == (int(mine[0]), round(float(t[0]), 9)), \
                    (rule.name, i, max_pmd, decision, at, mine[0], t[0])
                checked += 1
    return checked


# ----------------------------------------------------------------------------- tables


def cp(k: int, n: int) -> tuple[float, float]:
    lo = 0.0 if k == 0 else float(beta_dist.ppf(0.025, k, n - k + 1))
    hi = 1.0 if k == n else float(beta_dist.ppf(0.975, k + 1, n - k))
    return lo, hi


def fmt_p(x: float) -> str:
    return f"{x:.3g}" if 0 < x < 1e-2 else f"{x:.3f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=24, help="lockstep runs (campaign seeds 0..N-1)")
    ap.add_argument("--resamples", type=int, default=5000, help="Poisson resamples per window and hypothesis")
    ap.add_argument("--quick", action="store_true", help="4 seeds, 400 resamples")
    ap.add_argument("--config", default=str(ROOT / "configs" / "sim.toml"))
    ap.add_argument("--jobs", type=int, default=1, help="lockstep runs in parallel")
    ap.add_argument("--check", type=int, default=120, help="resamples per rule checked against LrtFusion")
    ap.add_argument("--cache", type=Path, default=None,
                    help="keep each flight in this directory (reused for the same seed and config)")
    ap.add_argument("--rng-seed", type=int, default=20240601)
    args = ap.parse_args()
    if args.quick:
        args.seeds, args.resamples, args.check = 4, min(args.resamples, 400), min(args.check, 40)
    if args.seeds < 1 or args.resamples < 1:
        ap.error("--seeds and --resamples must be >= 1")

    from gcs.config import load_config
    from gcs.core.detection import deadline_for_pmd, static_bound
    from gcs.core.station import GroundStation

    cpu0 = time.process_time()
    wall0 = time.perf_counter()
    cfg = load_config(args.config)
    det = cfg.detection
    model = GroundStation(cfg.station).model
    T, alpha = det.deadline_s, det.alpha
    flights = fly_all(args.config, list(range(args.seeds)), args.jobs, args.cache)
    fly_cpu = sum(f["cpu_s"] for f in flights)
    cpu_fly_here = time.process_time() - cpu0

    rules = [
        Rule("np (paper, deadline)", "np"),
        Rule("seq a_e = alpha/2", "seq", alpha / 2, ALPHA_E_DEFAULT_PMD),
        Rule("seq a_e = 0.9 alpha", "seq", 0.9 * alpha, ALPHA_E_DEFAULT_PMD),
        Rule("seq a_e = alpha (truncated SPRT)", "seq", alpha * (1 - 1e-9), ALPHA_E_DEFAULT_PMD),
        Rule("exact T (deadline)", "exact"),
        Rule("exact rho = 4", "exact", beta_e=ALPHA_E_DEFAULT_PMD, rho=4.0),
        Rule("exact rho = 2", "exact", beta_e=ALPHA_E_DEFAULT_PMD, rho=2.0),
        Rule("exact rho = 1", "exact", beta_e=ALPHA_E_DEFAULT_PMD, rho=1.0),
        Rule("exact rho = 4 at alpha/10", "exact", beta_e=ALPHA_E_DEFAULT_PMD, rho=4.0, level=0.1),
    ]
    wins = [prepare(f, rules, model, T) for f in flights]
    rng = np.random.default_rng(args.rng_seed)
    checked = check_against_fusion(wins, rules, model, T, args.check, rng)

    # The station's own deadline decision on the flown counts, through the vectorised rule.
    names = {RAD: "radioactive", NOT: "not_radioactive", INC: "inconclusive"}
    for win in wins:
        dec, _, dl_not = decide(win, rules[0], paths(win, win.f["counts"][None, :]), T)
        assert names[int(with_max_pmd(win, rules[0], dec, dl_not, det.max_pmd)[0])] == win.f["decision"]

    m = args.resamples
    chunk = 1000
    hyps = ("h0", "h1", "h1_truth")
    acc: dict[tuple[str, str, float], list[np.ndarray]] = {}
    times: dict[str, list[np.ndarray]] = {}
    for win in wins:
        lams = {"h0": win.w, "h1": win.w * win.f["mu"], "h1_truth": win.f["lam_hot"]}
        for h in hyps:
            for start in range(0, m, chunk):
                pa = paths(win, sample_counts(rng, lams[h], min(chunk, m - start)))
                for rule in rules:
                    dec, t, dl_not = decide(win, rule, pa, T)
                    for max_pmd in (1.0, 0.05):
                        acc.setdefault((rule.name, h, max_pmd), []).append(
                            with_max_pmd(win, rule, dec, dl_not, max_pmd))
                    if h == "h1":
                        times.setdefault(rule.name, []).append(t)
                        times.setdefault(rule.name + "|rad", []).append(t[dec == RAD])

    # Limits: NP ceilings per window (exact), the static plan.
    ceil_t, ceil_15 = [], []
    for win in wins:
        grid = grid_of(win.q, 30)
        lam1 = win.w * win.f["mu"]
        ceil_t.append(np_ceiling(win.q, win.w, lam1, alpha, grid))
        sel = win.t_rel <= GOAL_T_S + 1e-9
        ceil_15.append(np_ceiling(win.q[sel], win.w[sel], lam1[sel], alpha, grid))
    exact_pfa = {r.name: float(np.mean([w.spent[r.name] for w in wins])) for r in rules if r.kind == "exact"}
    exact_pd = {r.name: float(np.mean([1.0 - (w.pmd_guard[r.name] - r.beta_e) for w in wins]))
                for r in rules if r.kind == "exact"}
    plan_mu = np.nanmedian(np.stack([f["plan_mu"] for f in flights]), axis=0)
    if not np.all(np.isfinite(plan_mu)):
        raise SystemExit("the station kept no formation (GroundStation._last): no static plan to compare")
    plan = static_bound(plan_mu, det.beta_cps, T, alpha)
    t_pmd05 = deadline_for_pmd(plan_mu, det.beta_cps, alpha, 0.05)

    def plan_np(t_s: float, a_scale: float = 1.0) -> float:
        mu_s = 1.0 + (plan_mu - 1.0) * a_scale
        qs = np.rint(np.log(mu_s) / DELTA).astype(np.int64)
        w = np.full(len(mu_s), det.beta_cps * t_s)
        return np_ceiling(qs, w, w * mu_s, alpha, int(80 * qs.max()))

    plan_pd_t, plan_pd_15 = plan_np(T), plan_np(GOAL_T_S)
    lo, hi = 1.0, 20.0
    for _ in range(30):  # deadline at which the plan's NP ceiling reaches GOAL_PD
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if plan_np(mid * T) >= GOAL_PD else (mid, hi)
    t_np95 = hi * T
    lo, hi = 1.0, 20.0
    for _ in range(30):  # source intensity at T for GOAL_PD (mu - 1 scales with a)
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if plan_np(T, mid) >= GOAL_PD else (mid, hi)
    a_np95 = hi

    # mu check: the station's mean_mu against the simulator's truth.
    ratio = np.concatenate([f["mu"] / (f["lam_hot"] / (det.beta_cps * (f["t1"] - f["t0"]))) for f in flights])
    sum_st = np.asarray([float((w.w * w.f["mu"]).sum()) for w in wins])
    sum_true = np.asarray([float(f["lam_hot"].sum()) for f in flights])
    for f in flights:  # the flown counts are Poisson(lam_flown): truth with the source iff hot
        ref = f["lam_hot"] if f["hot"] else det.beta_cps * (f["t1"] - f["t0"])
        assert np.allclose(f["lam_flown"], ref, rtol=1e-9, atol=1e-15)
    default = rules[1]
    lock = [(w.f["hot"], fusion_decide(w, default, w.f["counts"], model, T, det.max_pmd)[0] == "radioactive")
            for w in wins]
    lock_rad = [r for h, r in lock if h]
    lock_fa = [r for h, r in lock if not h]

    n_tot = m * len(wins)
    out = print
    out(f"\n{len(wins)} lockstep windows ({sum(f['hot'] for f in flights)} flown hot), {m} resamples per "
        f"window and hypothesis ({n_tot} under H0, {n_tot} under H1); {checked} decisions checked against "
        "LrtFusion\n")
    out("| rule | PFA (k / n) | PFA 95 % CI | exact PFA | PFA <= 1e-3 | P_D | P_D 95 % CI | "
        "P_D, H1 from truth | inconclusive hot / cold, max_pmd 1 | inconclusive hot / cold, max_pmd 0.05 | "
        "hot decision time mean / median s | radioactive by 15 s |")
    out("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rules:
        d0 = np.concatenate(acc[(r.name, "h0", 1.0)])
        d1 = np.concatenate(acc[(r.name, "h1", 1.0)])
        k0, k1 = int((d0 == RAD).sum()), int((d1 == RAD).sum())
        lo0, hi0 = cp(k0, len(d0))
        lo1, hi1 = cp(k1, len(d1))
        pd_truth = float(np.mean(np.concatenate(acc[(r.name, "h1_truth", 1.0)]) == RAD))
        inc = {(h, x): float(np.mean(np.concatenate(acc[(r.name, h, x)]) == INC))
               for h in ("h1", "h0") for x in (1.0, 0.05)}
        th = np.concatenate(times[r.name])
        by15 = float((np.concatenate(times[r.name + "|rad"]) <= GOAL_T_S).sum()) / len(th)
        ex = f"{fmt_p(exact_pfa[r.name])}" if r.name in exact_pfa else ""
        holds = "shown" if hi0 <= alpha else ("consistent" if lo0 <= alpha else "violated")
        out(f"| {r.name} | {k0} / {len(d0)} | [{fmt_p(lo0)}, {fmt_p(hi0)}] | {ex} | {holds} | "
            f"{k1 / len(d1):.3f} | [{lo1:.3f}, {hi1:.3f}] | {pd_truth:.3f} | "
            f"{inc['h1', 1.0]:.3f} / {inc['h0', 1.0]:.3f} | {inc['h1', 0.05]:.3f} / {inc['h0', 0.05]:.3f} | "
            f"{th.mean():.1f} / {np.median(th):.1f} | {by15:.3f} |")
    out("exact P_D (recursion, mean over windows, upper boundary alone): "
        + ", ".join(f"{k} {v:.3f}" for k, v in exact_pd.items()))
    guards = {r.name: np.asarray([w.pmd_guard[r.name] for w in wins]) for r in rules}
    out("deadline PMD guarantee (inf: no root of (3b)), median [min, max] over windows: "
        + "; ".join(f"{k} {np.median(v):.3f} [{v.min():.3f}, {v.max():.3f}]" for k, v in guards.items()))
    ct, c15 = np.asarray(ceil_t), np.asarray(ceil_15)
    out(f"\nNP ceiling (randomised most powerful level-alpha test, exact per window): P(radioactive by "
        f"T = {T:g} s) mean {ct.mean():.3f} [min {ct.min():.3f}, max {ct.max():.3f}]; by {GOAL_T_S:g} s mean "
        f"{c15.mean():.3f} [max {c15.max():.3f}]")
    w_plan = det.beta_cps * T * len(plan_mu)
    solver = np.nanmedian([f["plan_pmd_bound"] for f in flights])
    out(f"static plan (station's formation at the deadline, median over runs): mu = "
        f"{np.array2string(plan_mu, precision=2)}, expected counts over T under H0 {w_plan:.2f}, "
        f"under H1 {det.beta_cps * T * plan_mu.sum():.2f}; Chernoff PMD bound at T {plan.pmd_bound:.3f} "
        f"(threshold {plan.threshold:.2f}; the formation solver's {solver:.3f}); PMD bound 0.05 needs "
        f"T = {t_pmd05:.0f} s; exact NP P_D at T {plan_pd_t:.3f}, at {GOAL_T_S:g} s {plan_pd_15:.3f}; "
        f"NP P_D {GOAL_PD} needs T = {t_np95:.0f} s, or a = {a_np95:.2f} x {det.a:g} at T")
    r_st = sum_st / sum_true
    pd_win = [1 - w.pmd_guard["exact T (deadline)"] for w in wins]
    out(f"\nmu check: station mean_mu / truth per batch: mean {ratio.mean():.5f}, median "
        f"{np.median(ratio):.5f}, 1-99 % [{np.percentile(ratio, 1):.4f}, {np.percentile(ratio, 99):.4f}]; "
        f"per window sum w mu / sum Lambda: mean {r_st.mean():.5f} [{r_st.min():.4f}, {r_st.max():.4f}]; "
        f"expected hot counts per window mean {sum_true.mean():.2f} [{sum_true.min():.2f}, "
        f"{sum_true.max():.2f}]; per-window P_D of exact T [{min(pd_win):.3f}, {max(pd_win):.3f}]")
    k_l, n_l = sum(lock_rad), len(lock_rad)
    lo_l, hi_l = cp(k_l, n_l) if n_l else (0.0, 1.0)
    out(f"lockstep decisions of the default rule on the flown counts: {k_l} / {n_l} hot radioactive "
        f"(95 % CI [{lo_l:.2f}, {hi_l:.2f}]), {sum(lock_fa)} / {len(lock_fa)} cold radioactive; "
        f"refused by the station's fusion per run: {flights[0]['refused']}")
    replay = time.process_time() - cpu0 - cpu_fly_here
    out(f"\nCPU: flights {fly_cpu:.0f} s ({fly_cpu / len(flights):.1f} s each), replays {replay:.0f} s, "
        f"total {fly_cpu + replay:.0f} s; wall {time.perf_counter() - wall0:.0f} s; "
        f"load average {os.getloadavg()[0]:.1f}")

if __name__ == "__main__":
    main()
