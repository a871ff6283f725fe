"""Formation update time per cycle (eq. 4 QP, warm OSQP workspace) against the nlopt reference (eq. 3).

Run: ``.venv/bin/python bench/bench_formation.py [--quick]``. For each team size the QP is
solved cold once (deterministic first solution, iterated to convergence), then for a number of
100 Hz cycles with the target moving at 1.5 m/s on a circle; the table gives the median and
95th percentile of the warm cycle time. In the same run nlopt SLSQP solves eq. (3) for N = 3
and 6 (seeded multistart; time per local solve and in total), and the last columns give the
speed ratio at equal PMD bound (the QP's bound over nlopt's, which should be <= 1.01).
Parameters: the paper's detector and source, d1 = 1.5 m, d2 = 0.5 m, h = 0.5 m, T = 100 s.

A second table runs the paper's 8-box world (protocol/worlds/paper.toml) with the target circling
the box at (-6, 0) at radius 3 m, 1.5 m/s, goals kept 0.65 m from every obstacle. It gives the warm
cycle time of the two QP methods on the same path in the same run (DAQP started from the last
active set, ``planner.formation_qp = "active-set"``, and OSQP's warm workspace, the default), the
ratio of their PMD bounds cycle by cycle (median, smallest and largest; below 1: the active set's
is lower), the same solver and path without obstacles, the fallbacks and the smallest
goal-obstacle distance over the run.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from gcs.core.detection import DetectionModel
from gcs.core.formation import FormationSolver
from gcs.core.reference import optimal_formation
from protocol.world import load_scenario

SIZES = (3, 6, 12, 25, 50, 100)
OBSTACLE_SIZES = (3, 6, 12, 50)
CLEARANCE = 0.65
NLOPT_SIZES = (3, 6)
D1, D2, H, T = 1.5, 0.5, 0.5, 100.0


def _cycles(n: int, quick: bool) -> int:
    base = 400 if n <= 12 else 200 if n <= 50 else 60
    return max(20, base // 4) if quick else base


def bench_qp(n: int, model: DetectionModel, cycles: int, refresh_tol: float) -> dict[str, float]:
    solver = FormationSolver(n, D1, D2, H, model, T, cold_iterations=_cold_iterations(n),
                             refresh_tol=refresh_tol)
    t0 = time.perf_counter()
    first = solver.solve(np.zeros(3))
    cold_ms = 1e3 * (time.perf_counter() - t0)
    times, fallbacks = [], 0
    res = first
    for k in range(1, cycles + 1):
        ang = 0.01 * k  # 1.5 m/s on a circle of radius 1.5 m, 100 Hz cycles
        target = np.array([1.5 * math.sin(ang), 1.5 * (1 - math.cos(ang)), 0.0])
        t0 = time.perf_counter()
        res = solver.solve(target)
        times.append(1e3 * (time.perf_counter() - t0))
        fallbacks += res.fallback
    return {"cold_ms": cold_ms, "median_ms": float(np.median(times)),
            "p95_ms": float(np.percentile(times, 95)), "pmd": res.pmd_bound, "fallbacks": fallbacks}


def _cold_iterations(n: int) -> int:
    return 200 if n <= 12 else 30 if n <= 25 else 10


def bench_obstacles(n: int, model: DetectionModel, cycles: int, with_obstacles: bool,
                    active_set: bool = False) -> dict[str, object]:
    scenario = load_scenario("paper")
    obstacles = scenario.obstacles if with_obstacles else ()
    solver = FormationSolver(n, D1, D2, H, model, T, cold_iterations=_cold_iterations(n),
                             obstacles=obstacles, obstacle_clearance_m=CLEARANCE, active_set=active_set)
    solver.solve(np.array([-3.0, 0.0, 0.0]))
    times, fallbacks, clearance, pmd = [], 0, math.inf, []
    for k in range(1, cycles + 1):
        ang = 0.005 * k  # 1.5 m/s on a circle of radius 3 m around the box at (-6, 0), 100 Hz
        target = np.array([-6.0 + 3.0 * math.cos(ang), 3.0 * math.sin(ang), 0.0])
        t0 = time.perf_counter()
        res = solver.solve(target)
        times.append(1e3 * (time.perf_counter() - t0))
        fallbacks += res.fallback
        pmd.append(res.pmd_bound)
        clearance = min(clearance, float(scenario.obstacle_distance(res.positions_enu).min()))
    return {"median_ms": float(np.median(times)), "p95_ms": float(np.percentile(times, 95)),
            "fallbacks": fallbacks, "clearance_m": clearance, "pmd": np.asarray(pmd)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer cycles")
    args = parser.parse_args()
    model = DetectionModel()
    ref = {}
    for n in NLOPT_SIZES:
        r = optimal_formation(n, T, D1, D2, H, model, starts=8, seed=0)
        ref[n] = r
    rows = [(n, bench_qp(n, model, _cycles(n, args.quick), 1e-6),
             bench_qp(n, model, _cycles(n, args.quick), 0.0)) for n in SIZES]
    print(f"Formation QP (eq. 4), warm OSQP, h = {H} m, T = {T:g} s; nlopt SLSQP reference (eq. 3)")
    print("warm = default (directions pushed to OSQP when they move > 1e-6); every = pushed every cycle")
    print()
    cols = ["N", "warm median ms", "warm p95 ms", "every median ms", "cold ms", "fallbacks", "PMD bound",
            "nlopt ms/start", "nlopt total ms", "QP/nlopt PMD", "nlopt/QP time"]
    print("| " + " | ".join(cols) + " |")
    print("|" + "|".join("-" * (len(c) + 2) for c in cols) + "|")
    for n, q, every in rows:
        cells = [f"{n}", f"{q['median_ms']:.3f}", f"{q['p95_ms']:.3f}", f"{every['median_ms']:.3f}",
                 f"{q['cold_ms']:.0f}", f"{q['fallbacks'] + every['fallbacks']}", f"{q['pmd']:.3e}"]
        if n in ref:
            r = ref[n]
            per_start = r.solve_ms / r.starts
            cells += [f"{per_start:.1f}", f"{r.solve_ms:.0f}", f"{q['pmd'] / r.pmd_bound:.5f}",
                      f"{per_start / q['median_ms']:.0f}x per start, "
                      f"{r.solve_ms / q['median_ms']:.0f}x total"]
        else:
            cells += ["", "", "", ""]
        print("| " + " | ".join(cells) + " |")
    print()
    print(f"Paper world (8 boxes), target circling the box at (-6, 0), clearance {CLEARANCE} m")
    print('active set = DAQP from the last active set (planner.formation_qp = "active-set"); '
          "OSQP = warm workspace, the default")
    print()
    cols = ["N", "active set median ms", "active set p95 ms", "OSQP median ms", "OSQP p95 ms",
            "OSQP/active set", "PMD active set/OSQP: median (min..max)", "none median ms", "fallbacks",
            "min goal-obstacle m", "none: min goal-obstacle m"]
    print("| " + " | ".join(cols) + " |")
    print("|" + "|".join("-" * (len(c) + 2) for c in cols) + "|")
    for n in OBSTACLE_SIZES:
        cycles = (300 if n <= 12 else 60) if args.quick else (1257 if n <= 12 else 150)  # 1257: one lap
        obs = bench_obstacles(n, model, cycles, True, active_set=True)
        admm = bench_obstacles(n, model, cycles, True)
        none = bench_obstacles(n, model, cycles, False)
        r = obs["pmd"] / admm["pmd"]  # type: ignore[operator]
        cells = [f"{n}", f"{obs['median_ms']:.3f}", f"{obs['p95_ms']:.3f}", f"{admm['median_ms']:.3f}",
                 f"{admm['p95_ms']:.3f}", f"{admm['median_ms'] / obs['median_ms']:.1f}",  # type: ignore[operator]
                 f"{np.median(r):.4f} ({r.min():.4f}..{r.max():.4f})", f"{none['median_ms']:.3f}",
                 f"{obs['fallbacks']} / {admm['fallbacks']}",
                 f"{obs['clearance_m']:.3f}", f"{none['clearance_m']:.3f}"]
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
