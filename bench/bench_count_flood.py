"""Count-batch floods: what forged batches cost the ground station, and that none displaces a genuine one.

Run: ``.venv/bin/python bench/bench_count_flood.py [--window S] [--repeat R]``. One ``GroundStation`` per row,
built from ``configs/sim.toml`` (three vehicles; the sequential rule off, so that every genuine
batch of the window is folded, none refused after an early decision), flies ``--window`` s of
100 Hz ticks in this process: the team hovers, the target stands, each detector sends a batch
of 0.1 s every ten ticks (seeded Poisson background counts), and the formation is solved inline
every tick, as in lockstep runs. The rows add a flood of forged batches spread evenly over the
ticks, made like ``tests/test_count_checks.py``'s: a vehicle outside the team, another detector's
cross-section, future intervals, replays of the newest genuine batch under any ``seq`` and
counts, and past intervals of any length (built before the timed calls, so that their making is
not counted). The first row is the no-flood baseline, measured in the same run; every run uses
the same seed, so the genuine batches are the same in all of them.

Columns: ``genuine folded`` is the number of genuine batches the LRT took in (of those sent) and
``statistic`` whether the LRT statistic after the window equals the baseline's to the bit;
``add_counts`` the station time per batch (µs) for genuine and forged ones; ``tick`` the mean and
p99 time of one tick's station calls (observations, every ``add_counts``, ``step``; µs) and the
mean's ratio to the baseline's, each the least over ``--repeat`` runs (rows interleaved); then the
refusals by reason in the last ``Detection`` payload.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import msgspec
import numpy as np

from gcs.config import DeploymentConfig, load_config
from gcs.core.station import GroundStation
from protocol.topics import CountBatch, TargetTrack

ROOT = Path(__file__).resolve().parent.parent
FLOODS = (0, 1_000, 10_000, 100_000)
DT = 0.01
TICKS_PER_BATCH = 10
REASONS = ("unknown_sysid", "cross_section", "future", "overlap", "rate")


def _forgeries(rng: np.random.Generator, n: int, newest: CountBatch, now: float,
               chi: float) -> list[CountBatch]:
    """``n`` forged batches of the five kinds, around the newest genuine batch and the station's time."""
    kind = rng.integers(0, 5, n).tolist()
    seq = rng.integers(0, 2**40, n).tolist()
    counts = rng.choice([0, 40], n).tolist()
    shift = rng.uniform(0.0, 30.0, n).tolist()
    out = []
    for k, q, c, dt in zip(kind, seq, counts, shift, strict=True):
        if k == 0:
            out.append(CountBatch(sysid=4 + q % 250, seq=q, t0=newest.t0, t1=newest.t1, counts=c))
        elif k == 1:
            out.append(CountBatch(sysid=newest.sysid, seq=q, t0=newest.t1, t1=newest.t1 + 0.1, counts=c,
                                  cross_section_m2=chi * (1.5 + dt)))
        elif k == 2:
            out.append(CountBatch(sysid=newest.sysid, seq=q, t0=now + 1.0 + dt, t1=now + 1.1 + dt, counts=c))
        elif k == 3:
            out.append(msgspec.structs.replace(newest, seq=q, counts=c))
        else:
            out.append(CountBatch(sysid=newest.sysid, seq=q, t0=newest.t0 - dt, t1=newest.t1 - 0.01,
                                  counts=c))
    return out


def run(cfg: DeploymentConfig, window_s: float, forged_total: int, seed: int = 0) -> dict[str, object]:
    """One station over ``window_s`` of ticks with ``forged_total`` forged batches spread over them."""
    gs = GroundStation(cfg.station)
    rng_counts, rng_forge = np.random.default_rng(seed), np.random.default_rng(seed + 1)
    pos = {s: np.array([*cfg.scenario.spawns[k][:2], 2.5]) for k, s in enumerate(cfg.sysids)}
    target = TargetTrack(t=0.0, pos_enu=(5.0, -3.0, 0.0))
    chi = cfg.vehicles[0].cross_section_m2
    beta = cfg.detection.beta_cps
    ticks = round(window_s / DT)
    per_tick = np.diff(np.linspace(0, forged_total, ticks + 1).round().astype(int))
    tick_ns, genuine_ns, forged_ns = [], 0, 0
    sent = accepted = 0
    newest: CountBatch | None = None
    t = 0.0
    for i in range(ticks):
        t = 100.0 + i * DT
        track = msgspec.structs.replace(target, t=t)
        genuine = []
        if i and i % TICKS_PER_BATCH == 0:
            k = i // TICKS_PER_BATCH
            genuine = [CountBatch(sysid=s, seq=k - 1, t0=t - 0.1, t1=t, cross_section_m2=chi,
                                  counts=int(rng_counts.poisson(beta * 0.1))) for s in cfg.sysids]
            newest = genuine[-1]
        forged = _forgeries(rng_forge, int(per_tick[i]), newest, t, chi) if newest is not None else []
        c0 = time.perf_counter_ns()
        gs.observe_target(track)
        for s, p in pos.items():
            gs.observe_vehicle(s, t, p, (0.0, 0.0, 0.0))
        c1 = time.perf_counter_ns()
        for b in genuine:
            accepted += gs.add_counts(b) == "accepted"
        c2 = time.perf_counter_ns()
        for b in forged:
            gs.add_counts(b)
        c3 = time.perf_counter_ns()
        step = gs.step(t, DT, cfg.sysids, cfg.sysids)
        c4 = time.perf_counter_ns()
        tick_ns.append(c4 - c0)
        genuine_ns += c2 - c1
        forged_ns += c3 - c2
        sent += len(genuine)
    assert gs._fusion is not None
    status = gs._fusion.report(t)
    # The last batches may still wait for their trajectory: those in the queue are not yet folded.
    ticks_arr = np.asarray(tick_ns) / 1e3
    forged_sent = int(per_tick.sum()) if forged_total else 0
    return {
        "forged": forged_sent, "sent": sent, "accepted": accepted, "folded": status.batches,
        "statistic": status.statistic, "genuine_us": genuine_ns / 1e3 / max(sent, 1),
        "forged_us": forged_ns / 1e3 / forged_sent if forged_sent else float("nan"),
        "tick_mean_us": float(ticks_arr.mean()), "tick_p99_us": float(np.percentile(ticks_arr, 99)),
        "refused": {r: step.detection.refused.get(r, 0) for r in REASONS},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--window", type=float, default=20.0, help="seconds of 100 Hz ticks per run")
    ap.add_argument("--repeat", type=int, default=3, help="runs per row; the row gives each time's least")
    args = ap.parse_args()
    # The refusal warnings (one line per reason per 5 s) are made as in service, not printed here.
    gcs_log = logging.getLogger("gcs")
    gcs_log.addHandler(logging.NullHandler())
    gcs_log.propagate = False
    base = load_config(ROOT / "configs" / "sim.toml")
    cfg = msgspec.structs.replace(base, detection=msgspec.structs.replace(base.detection, sequential=False))
    run(cfg, 1.0, 1000)  # warm-up: the formation solver's and the kernels' first calls
    # Rows interleaved over the repeats, so that a busy spell of the machine hits them all alike;
    # the least time of each column over the repeats is the one least disturbed.
    runs = [[run(cfg, args.window, n) for n in FLOODS] for _ in range(args.repeat)]
    rows = []
    for k in range(len(FLOODS)):
        mine = [r[k] for r in runs]
        assert all(m["statistic"] == mine[0]["statistic"] and m["folded"] == mine[0]["folded"] for m in mine)
        rows.append({**mine[0], **{c: min(m[c] for m in mine)  # type: ignore[type-var]
                                   for c in ("genuine_us", "forged_us", "tick_mean_us", "tick_p99_us")}})
    ref = rows[0]
    print(f"Count-batch floods: {len(cfg.sysids)} vehicles, {args.window:g} s of {1 / DT:.0f} Hz ticks "
          f"per run, formation solved inline; least of {args.repeat} runs")
    print()
    cols = ["forged batches", "genuine folded", "statistic", "add_counts genuine µs/batch",
            "add_counts forged µs/batch", "tick mean µs", "tick p99 µs", "tick vs baseline",
            "refused by reason"]
    print("| " + " | ".join(cols) + " |")
    print("|" + "|".join("-" * (len(c) + 2) for c in cols) + "|")
    for r in rows:
        refused = ", ".join(f"{k} {v}" for k, v in r["refused"].items() if v) or "none"
        forged_us = "" if r["forged"] == 0 else f"{r['forged_us']:.2f}"
        same = "= baseline" if r["statistic"] == ref["statistic"] else "DIFFERS"
        cells = [f"{r['forged']}" + (" (baseline)" if r is ref else ""),
                 f"{r['folded']} of {r['sent']} sent ({r['accepted']} accepted)", same,
                 f"{r['genuine_us']:.2f}", forged_us, f"{r['tick_mean_us']:.0f}", f"{r['tick_p99_us']:.0f}",
                 f"{r['tick_mean_us'] / ref['tick_mean_us']:.2f}", refused]
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
