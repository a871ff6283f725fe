"""Planner time per call (eqs. 7-8, safety filter) and per 100 Hz cycle for N = 1, 3, 10, 50 vehicles.

Run: ``.venv/bin/python bench/bench_navigation.py [--quick]``. The world is the paper's
(8 boxes), the parameters the defaults (κ = 50, λ = 1e16, λ_sq = 1, v_max = 3 m/s). Vehicles
fly their references towards goals across the world, each planner stepping at 100 Hz with
the others' positions, as ``gcs serve`` calls them. Columns: median and 95th percentile of
the wall time of one call / one cycle (all N planners), the share of the 10 ms cycle budget,
and the ratio to a baseline measured in the same run: one evaluation of φ and ∇φ at one
point (``NavigationFunction.evaluate``), so the table reads the same on a faster machine.
The ``batched reference_step`` rows step all N references in one vectorised call instead (same
equations). The ``FleetPlanner.step`` rows are the ground station's per-tick planner call
(``gcs.core.station.GroundStation.step``), safety filter included, in the situation it is built for: N
vehicles in formation (``gcs.core.formation.initial_formation``, d1 = 1.5 m, packed around and above
the target) about a target crossing the middle of the world at 1 m/s, each vehicle a double
integrator tracking its set-point; the first second (the vehicles closing on their goals from
0.3 m of random error) is left out. The planners' kernels are compiled (numba) and built before
the clock starts.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np

from gcs.core.formation import initial_formation
from gcs.core.navigation import NavigationFunction
from gcs.core.planner import FleetPlanner, Planner, PlannerParams, ReferenceState, reference_step
from gcs.core.safety import fleet_vehicle_rows
from protocol.world import Scenario, load_scenario

DT = 0.01


def _spread(world: Scenario, n: int, rng: np.random.Generator) -> np.ndarray:
    """n free points at least 1.6 m apart and 0.75 m from obstacles and walls."""
    lo, hi = np.add(world.workspace.min, 0.75), np.subtract(world.workspace.max, 0.75)
    pts: list[np.ndarray] = []
    while len(pts) < n:
        p = rng.uniform(lo, hi)
        if world.obstacle_distance(p) > 0.75 and all(np.linalg.norm(p - q) > 1.6 for q in pts):
            pts.append(p)
    return np.array(pts)


def _timed(fn: Callable[[], object], reps: int) -> np.ndarray:
    out = np.empty(reps)
    for k in range(reps):
        t0 = time.perf_counter()
        fn()
        out[k] = time.perf_counter() - t0
    return out * 1e6


def bench_planners(world: Scenario, nav: NavigationFunction, params: PlannerParams, n: int,
                   cycles: int) -> np.ndarray:
    rng = np.random.default_rng(n)
    pos, goals = _spread(world, n, rng), _spread(world, n, rng)
    vel = np.zeros((n, 3))
    planners = [Planner(world, params, navigation=nav) for _ in range(n)]
    zero = np.zeros(3)

    def cycle() -> None:
        for i, pl in enumerate(planners):
            out = pl.step(DT, pos[i], vel[i], goals[i], zero, np.delete(pos, i, axis=0))
            pos[i], vel[i] = out.pos_enu, out.vel_enu

    return _timed(cycle, cycles)


def bench_batched(world: Scenario, nav: NavigationFunction, params: PlannerParams, n: int,
                  cycles: int) -> np.ndarray:
    rng = np.random.default_rng(n)
    pos, goals = _spread(world, n, rng), _spread(world, n, rng)
    ref = ReferenceState(pos, np.zeros((n, 3)))
    zero = np.zeros((n, 3))
    rng_v = params.d1_m + 5.0 * params.v_max / params.alpha_vehicle

    def cycle() -> None:
        nonlocal ref
        A, b = fleet_vehicle_rows(ref.pos_enu, params.d1_m, params.alpha_vehicle, rng_v, zero)
        ref, _, _ = reference_step(nav, params, ref, DT, goals, zero, A, b)

    return _timed(cycle, cycles)


def bench_fleet(world: Scenario, nav: NavigationFunction, params: PlannerParams, n: int,
                cycles: int, warm: int = 100) -> np.ndarray:
    """``FleetPlanner.step`` per tick for n vehicles in formation about a moving target (module doc)."""
    rng = np.random.default_rng(n)
    offsets = initial_formation(n, params.d1_m, 0.5, 0.5)
    target, target_vel = np.array([-3.0, -1.0, 0.0]), np.array([1.0, 0.3, 0.0])
    pos = target + offsets + rng.normal(0.0, 0.3, offsets.shape)
    vel = np.zeros((n, 3))
    goal_vel = np.tile(target_vel, (n, 1))
    fleet = FleetPlanner(world, params, navigation=nav)
    ids = list(range(1, n + 1))
    out = np.empty(warm + cycles)
    for k in range(warm + cycles):
        goals = target + target_vel * (k * DT) + offsets
        t0 = time.perf_counter()
        sp = fleet.step(DT, ids, pos, vel, goals, goal_vel)
        out[k] = time.perf_counter() - t0
        pos_d, vel_d, acc_d = (np.array([getattr(o, f) for o in sp])
                               for f in ("pos_enu", "vel_enu", "acc_enu"))
        acc = acc_d + 16.0 * (pos_d - pos) + 8.0 * (vel_d - vel)
        pos, vel = pos + vel * DT + 0.5 * acc * DT * DT, vel + acc * DT
    return out[warm:] * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer cycles")
    args = parser.parse_args()
    world = load_scenario("paper")
    params = PlannerParams()
    nav = NavigationFunction(world, params.kappa, params.lam, params.lam_sq,
                             clearance_m=params.clearance_m, squircle_s=params.squircle_s)
    reps = 300 if args.quick else 2000
    x, g = np.array([-8.0, -3.0, 3.0]), np.array([5.0, 5.0, 2.0])
    base = float(np.median(_timed(lambda: nav.evaluate(x, g), reps)))
    rows = [("phi + gradient, 1 point (baseline)", 1, np.full(1, base))]
    for n, cycles in ((1, reps), (3, reps // 2), (50, max(20, reps // 40))):
        rows.append((f"Planner.step x {n}", n, bench_planners(world, nav, params, n, cycles)))
    for n, cycles in ((3, reps // 2), (50, reps // 4)):
        rows.append((f"batched reference_step, N = {n}", n, bench_batched(world, nav, params, n, cycles)))
    for n in (3, 10, 50):
        rows.append((f"FleetPlanner.step, formation, N = {n}", n,
                     bench_fleet(world, nav, params, n, reps // 4)))
    print(f"{'case':38} {'N':>3} {'median us':>10} {'p95 us':>9} {'% of 10 ms':>10} {'x baseline':>10}")
    for name, n, t in rows:
        med, p95 = float(np.median(t)), float(np.percentile(t, 95))
        print(f"{name:38} {n:3d} {med:10.0f} {p95:9.0f} {med / 100:10.1f} {med / base:10.2f}")


if __name__ == "__main__":
    main()
