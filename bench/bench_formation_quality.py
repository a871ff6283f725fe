"""Where the formation's time and PMD factor go: instrumented lockstep runs of the paper mission.

Run: ``.venv/bin/python bench/bench_formation_quality.py [--seeds 1 3 5 7] [--variant NAME ...]``
(about 15 s of CPU per run). Each run is ``gcs.lockstep.run_lockstep`` on ``configs/sim.toml`` with
a campaign seed's draws (``gcs.campaign.draws``: spawn jitter, target start and shift, 0.05 m
track noise), hot, flown until the window's deadline as the campaigns fly. The instrumentation
lives here, not in the product: a ``GroundStation`` subclass records each tick's goals, offsets,
assignment, setpoints and the formation solver's obstacle rows, and a wrapper around
``gcs.core.planner.project_velocity`` records the safety filter's rows, nominal and output.
Nothing it records changes what the station does. It also runs against another checkout
(``PYTHONPATH=TREE``), to compare two versions: what that station does not have reads as nan.

Table 1, per variant (the mean over the seeds):

- ``form s``: from the team's first tick until every member is within 0.2 m of its goal, s;
- ``window s``: from the team's first tick until the detection window opens, s;
- ``in 0.2 m``: share of the window with every member within 0.2 m of its goal;
- ``err p50 / p95``: the largest member's goal error over the window, m;
- ``swaps``: assignment (eq. 5) changes in the window; ``rows``: obstacle rows of the formation QP
  switching on or off in the window;
- ``flown``: the PMD bound of eq. (3) on the trajectory flown over the window (the campaigns'
  ``flown_pmd_bound``); ``on goals``: the same had every member sat on its goal (what the obstacle
  rows, the margins and the window's opening cost before any tracking error); ``paper``: the
  static optimum at the paper's constraints (d1, d2, the floor; 0.0822 for the default);
  ``flown/goals`` and ``flown/paper`` their ratios;
- ``m1 / m2``: the margins on d1 and d2 the formation was designed with at the end, m;
- ``min d1 / d2``: closest pair and closest vehicle-target distance while flying under the
  station, m (true positions); ``decided``: hot decision time since the window opened, s.

Table 2, per variant: member-ticks of the window more than 0.2 m off the goal, as a share of all,
by the first cause that applies: ``approach`` (the member has not yet reached its goal once),
``swap`` (within 3 s of an assignment change), ``reshape`` (the formation's shape -- its goals'
distances from each other and from the target -- changed by more than 5 cm in the last 2 s:
obstacle rows, a re-design), ``f:vehicle`` / ``f:target`` / ``f:static`` / ``f:floor`` (the safety
filter changed the member's velocity by more than 0.05 m/s with such a row tight), ``lag`` (none
of these).

Variants (``--variant``): ``default``; ``world-frame`` (``planner.formation_frame = "world"``);
``no-target-filter`` (``planner.target_filter_s = 0``); ``window-at-team``
(``planner.window_opens = "team"``); ``fixed-margin`` (``safety.earn_margin = false``: the fixed
``safety.tracking_margin_m``, 0.15 m); ``no-obstacles`` (the same world without its boxes).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import msgspec
import numpy as np

import gcs.core.planner as planner_module
from gcs.campaign.draws import DrawParams, draw
from gcs.campaign.runner import flown_pmd_bound
from gcs.config import DeploymentConfig, load_config
from gcs.core.detection import DetectionModel, chernoff_bound, mu_of_distance
from gcs.core.formation import FormationSolver
from gcs.core.station import GroundStation
from gcs.lockstep import base_spawns, run_lockstep
from protocol.world import MIN_SPAWN_SEPARATION_M

ROOT = Path(__file__).resolve().parent.parent
NEAR_M = 0.2

_FILTER: list[tuple] = []
_ORIGINAL_PROJECT = planner_module.project_velocity


def _recording_project(v_nom, A, b, v_max, **kw):
    res = _ORIGINAL_PROJECT(v_nom, A, b, v_max, **kw)
    _FILTER.append((np.array(v_nom, float), np.array(A, float), np.array(b, float), res.vel_enu.copy(),
                    int(kw.get("n_reciprocal", 0))))
    return res


planner_module.project_velocity = _recording_project


@dataclass
class Tick:
    t: float
    goals: np.ndarray
    offsets: np.ndarray
    changes: int
    obstacle_rows: np.ndarray
    filt: tuple
    margins: tuple[float, float]


class RecordingStation(GroundStation):
    """The product's station, recording what each tick decided (nothing it does changes)."""

    def __init__(self, cfg) -> None:
        super().__init__(cfg)
        self.ticks: list[Tick] = []

    def step(self, t, dt, streaming, active):
        n0 = len(_FILTER)
        out = super().step(t, dt, streaming, active)
        if out.goals and len(_FILTER) > n0 and set(out.goals) == set(out.team):
            ids = sorted(out.goals)
            solver = self._solvers.get(len(ids))
            rows = np.zeros(0, bool)
            if isinstance(solver, FormationSolver) and solver._k_obs:
                rows = np.isfinite(solver._l_check[solver._n_base_rows:])
            self.ticks.append(Tick(
                t=t, goals=np.array([out.goals[k] for k in ids]),
                offsets=np.array([self._offsets[k] for k in ids]), changes=self._assigner.changes,
                obstacle_rows=rows, filt=_FILTER[-1],
                margins=getattr(self, "_design", (self.cfg.safety.tracking_margin_m,) * 2)))
        return out


def _section(name: str, **kw: object) -> Callable[[DeploymentConfig], DeploymentConfig]:
    def apply(cfg: DeploymentConfig) -> DeploymentConfig:
        return msgspec.structs.replace(cfg, **{name: msgspec.structs.replace(getattr(cfg, name), **kw)})
    return apply


VARIANTS: dict[str, Callable[[DeploymentConfig], DeploymentConfig]] = {
    "default": lambda c: c,
    "world-frame": _section("planner", formation_frame="world"),
    "no-target-filter": _section("planner", target_filter_s=0.0),
    "window-at-team": _section("planner", window_opens="team"),
    "fixed-margin": _section("safety", earn_margin=False),
    "no-obstacles": _section("scenario", obstacles=[]),
}


def static_bound(cfg: DeploymentConfig, margin_m: float = 0.0, floor: bool = True) -> float:
    """The static optimum's PMD bound at d1, d2 plus ``margin_m`` (m), with or without the floor (4d)."""
    s, det = cfg.safety, cfg.detection
    model = DetectionModel(chi_m2=cfg.vehicles[0].cross_section_m2, beta_cps=det.beta_cps, a=det.a,
                           alpha=det.alpha)
    h = max(s.h_m, s.min_altitude_m) if floor else None
    return FormationSolver(len(cfg.vehicles), s.d1_m + margin_m, s.d2_m + margin_m, h, model,
                           det.deadline_s).solve(np.zeros(3)).pmd_bound


def _bound_on(dist: np.ndarray, cfg: DeploymentConfig) -> float:
    det = cfg.detection
    chi = np.asarray([v.cross_section_m2 for v in cfg.vehicles], float)
    mu = mu_of_distance(dist, chi[None, :], det.beta_cps, det.a)
    return float(chernoff_bound(mu, det.beta_cps / cfg.rates.loop_hz, det.alpha).pmd_bound)


def _shape(goals: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Rigid-motion invariants of a formation about the vertical through the target, m."""
    n = len(goals)
    iu = np.triu_indices(n, 1)
    pair = np.linalg.norm(goals[:, None] - goals[None], axis=-1)[iu]
    return np.concatenate([pair, np.linalg.norm(goals - target, axis=1), goals[:, 2] - target[2]])


def _filter_cause(filt: tuple, i: int) -> str:
    v_nom, A, b, v_safe, n_rec = filt
    if np.linalg.norm(v_safe[i] - v_nom[i]) < 0.05:
        return "lag"
    tight = np.isfinite(b[i]) & (np.einsum("kj,j->k", A[i], v_safe[i]) - b[i] < 1e-5)
    last = len(b[i]) - 1
    if tight[:n_rec - 1].any():
        return "f:vehicle"
    if n_rec and tight[n_rec - 1]:
        return "f:target"
    if last >= n_rec and tight[last] and np.allclose(A[i, last], (0.0, 0.0, 1.0)):
        return "f:floor"
    return "f:static" if tight[n_rec:].any() else "lag"


CAUSES = ("approach", "swap", "reshape", "f:vehicle", "f:target", "f:static", "f:floor", "lag")


def run_one(cfg: DeploymentConfig, seed: int) -> dict[str, float]:
    """One hot run of seed ``seed``'s campaign draw, reduced to the tables' columns."""
    d = draw(seed, hot_fraction=1.0, base_spawns_enu=base_spawns(cfg), scenario=cfg.scenario,
             min_separation_m=max(cfg.safety.formation_d1_m, MIN_SPAWN_SEPARATION_M), params=DrawParams())
    _FILTER.clear()
    st = RecordingStation(cfg.station)
    det = cfg.detection
    res = run_lockstep(cfg, hot=True, seed=seed, max_time_s=det.deadline_s + 60.0, stop_at_deadline=True,
                       station=st, spawn_offsets_enu=np.asarray(d.spawn_offsets_enu),
                       target_t0_s=d.target_t0_s, target_shift_enu=d.target_shift_enu,
                       track_noise_m=d.track_noise_m, track_noise_seed=d.track_noise_seed)
    ticks = st.ticks
    ts = np.array([k.t for k in ticks])
    idx = np.searchsorted(res.t, ts)
    pos, tgt = res.pos_enu[idx], res.target_enu[idx]
    goals = np.array([k.goals for k in ticks])
    err = np.linalg.norm(pos - goals, axis=-1)              # (K, N)
    start = res.window_start_s if res.window_start_s is not None else ts[0]
    win = (ts > start) & (ts <= start + det.deadline_s)
    all_near = err.max(axis=1) < NEAR_M
    out: dict[str, float] = {
        "form s": float(ts[np.argmax(all_near)] - ts[0]) if all_near.any() else math.inf,
        "window s": float(start - ts[0]),
        "in 0.2 m": float(all_near[win].mean()),
        "err p50": float(np.percentile(err.max(axis=1)[win], 50)),
        "err p95": float(np.percentile(err.max(axis=1)[win], 95)),
    }
    changes = np.array([k.changes for k in ticks])
    out["swaps"] = float(changes[win][-1] - changes[win][0])
    rows = [k.obstacle_rows for k in ticks]
    out["rows"] = float(sum(int(np.sum(a != b)) for a, b, w in zip(rows[:-1], rows[1:], win[1:], strict=True)
                            if w and a.shape == b.shape))
    n = err.shape[1]
    shape = np.array([_shape(g, x) for g, x in zip(goals, tgt, strict=True)])
    back = np.searchsorted(ts, ts - 2.0)
    reached = np.zeros(n, bool)
    last_swap = -math.inf
    causes = dict.fromkeys(CAUSES, 0)
    for k in range(len(ts)):
        reached |= err[k] < NEAR_M
        if k and changes[k] != changes[k - 1]:
            last_swap = ts[k]
        if not win[k]:
            continue
        reshaped = float(np.abs(shape[back[k]:k + 1] - shape[k]).max()) > 0.05
        for i in np.flatnonzero(err[k] >= NEAR_M):
            if not reached[i]:
                causes["approach"] += 1
            elif ts[k] - last_swap < 3.0:
                causes["swap"] += 1
            elif reshaped:
                causes["reshape"] += 1
            else:
                causes[_filter_cause(ticks[k].filt, i)] += 1
    total = max(1, int(win.sum()) * n)
    out.update({c: v / total for c, v in causes.items()})
    flown, _ = flown_pmd_bound(res, cfg)
    out["flown"] = float(flown) if flown is not None else math.nan
    out["on goals"] = _bound_on(np.linalg.norm(goals[win] - tgt[win][:, None, :], axis=-1), cfg)
    out["m1"], out["m2"] = (float(x) for x in ticks[-1].margins)
    p = pos[ts >= ts[0]]
    pairs = np.linalg.norm(p[:, :, None] - p[:, None], axis=-1)[:, *np.triu_indices(n, 1)]
    out["min d1"] = float(pairs.min())
    out["min d2"] = float(np.linalg.norm(p - tgt[ts >= ts[0]][:, None], axis=-1).min())
    out["decided"] = float(res.decided_at_s) if res.decision == "radioactive" else math.nan
    return out


COLUMNS = ("form s", "window s", "in 0.2 m", "err p50", "err p95", "swaps", "rows", "flown", "on goals",
           "flown/goals", "flown/paper", "m1", "m2", "min d1", "min d2", "decided")


def _fmt(x: float) -> str:
    return "nan" if not math.isfinite(x) else f"{x:.3g}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(ROOT / "configs" / "sim.toml"))
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 3, 5, 7])
    ap.add_argument("--variant", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    args = ap.parse_args(argv)
    base = load_config(args.config)
    paper = static_bound(base)
    fixed = base.safety.tracking_margin_m
    print(f"static optimum at the paper's constraints (d1 {base.safety.d1_m}, d2 {base.safety.d2_m}, "
          f"floor): {paper:.4f}; without the floor {static_bound(base, floor=False):.4f}; with the fixed "
          f"{fixed} m margin {static_bound(base, fixed):.4f}\n")
    results: dict[str, list[dict[str, float]]] = {}
    for name in args.variant:
        try:
            cfg = VARIANTS[name](base)
        except (TypeError, msgspec.ValidationError) as exc:   # an older tree without the key
            print(f"variant {name}: {exc}", file=sys.stderr)
            continue
        results[name] = []
        for seed in args.seeds:
            w0 = time.perf_counter()
            v = run_one(cfg, seed)
            v["flown/goals"], v["flown/paper"] = v["flown"] / v["on goals"], v["flown"] / paper
            results[name].append(v)
            print(f"  {name} seed {seed}: " + ", ".join(f"{c} {_fmt(v[c])}" for c in COLUMNS)
                  + f" ({time.perf_counter() - w0:.0f} s)", file=sys.stderr, flush=True)
    print(f"Table 1: seeds {' '.join(map(str, args.seeds))}, mean (min d1, min d2: the least)\n")
    print("| variant | " + " | ".join(COLUMNS) + " |")
    print("|---|" + "---|" * len(COLUMNS))
    for name, rows in results.items():
        agg = {c: float(np.nanmin([r[c] for r in rows])) if c.startswith("min") else
               float(np.nanmean([r[c] for r in rows])) if any(math.isfinite(r[c]) for r in rows) else math.nan
               for c in COLUMNS}
        print(f"| {name} | " + " | ".join(_fmt(agg[c]) for c in COLUMNS) + " |")
    print("\nTable 2: member-ticks of the window more than 0.2 m off the goal, by cause (share of all)\n")
    print("| variant | off | " + " | ".join(CAUSES) + " |")
    print("|---|---|" + "---|" * len(CAUSES))
    for name, rows in results.items():
        mean = {c: float(np.mean([r[c] for r in rows])) for c in CAUSES}
        print(f"| {name} | {_fmt(sum(mean.values()))} | " + " | ".join(_fmt(mean[c]) for c in CAUSES) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
