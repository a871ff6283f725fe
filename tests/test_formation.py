"""Formation QP (eq. 4) against the nonlinear reference (eq. 3), constraints, degeneracy, fallback."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from gcs.core.detection import DetectionModel, static_bound
from gcs.core.formation import FormationResult, FormationSolver, initial_formation
from gcs.core.reference import constraint_violation, optimal_formation
from protocol.world import Box, Cylinder, Sphere, load_scenario, signed_distance
from sitl_sim.target import TargetPath

MODEL = DetectionModel()
D1, D2 = 1.5, 0.5


@functools.cache
def _reference(n: int, T: float, h: float | None):
    return optimal_formation(n, T, D1, D2, h, MODEL, starts=5, seed=7)


@pytest.mark.parametrize("h", [None, 0.5])
@pytest.mark.parametrize("T", [50.0, 100.0, 150.0])
@pytest.mark.parametrize("n", [3, 4, 5, 6])
def test_qp_matches_nonlinear_optimum(n: int, T: float, h: float | None) -> None:
    solver = FormationSolver(n, D1, D2, h, MODEL, T)
    target = np.array([2.0, -1.0, 0.3])
    res = solver.solve(target)
    assert isinstance(res, FormationResult) and not res.fallback and res.status == "solved"
    np.testing.assert_allclose(res.positions_enu, target + res.offsets)
    # Every constraint of (3d)(3e)(4d) holds within 1e-6 m.
    assert constraint_violation(res.offsets, D1, D2, h) <= 1e-6
    # The PMD bound it reports is the bound of the formation it returns.
    d = np.linalg.norm(res.offsets, axis=1)
    assert res.pmd_bound == pytest.approx(static_bound(MODEL.mu(d), MODEL.beta_cps, T, MODEL.alpha).pmd_bound,
                                          rel=1e-9)
    ref = _reference(n, T, h)
    assert ref.violation_m <= 1e-6
    assert res.pmd_bound / ref.pmd_bound <= 1.01
    # The paper's structure: one detector at d2 (above the target at the floor), the rest trailing.
    d = np.sort(d)
    assert d[0] == pytest.approx(max(D2, h or 0.0), abs=2e-3)
    assert d[1] > 2 * D2
    assert res.weights.max() == pytest.approx(1.0)
    assert np.argmax(res.weights) == np.argmin(np.linalg.norm(res.offsets, axis=1))


def test_steady_state_tracks_a_moving_target_with_warm_solves() -> None:
    solver = FormationSolver(4, D1, D2, 0.5, MODEL, 100.0)
    first = solver.solve(np.zeros(3))
    pmd = [first.pmd_bound]
    for k in range(1, 300):
        target = np.array([0.015 * k, 2.0 * math.sin(0.01 * k), 0.0])
        res = solver.solve(target)
        assert not res.fallback
        assert constraint_violation(res.offsets, D1, D2, 0.5) <= 1e-6
        np.testing.assert_allclose(res.positions_enu - target, res.offsets, atol=1e-12)
        pmd.append(res.pmd_bound)
    # The formation is translation invariant: the bound stays at the converged optimum.
    assert max(pmd) / min(pmd) < 1.0 + 1e-6


def test_a_formation_turned_about_the_target_is_a_fixed_point_of_its_turned_qp() -> None:
    # What the station relies on to hold a formation in the target's frame: (4a) and (4d) do not
    # change under a turn about the vertical through the target, so the QP linearised about the
    # turned optimum returns it, step after step, as the target turns.
    from gcs.core.planner import rotate_z

    solver = FormationSolver(3, D1, D2, 0.5, MODEL, 50.0)
    first = solver.solve(np.zeros(3))
    o, target = first.offsets, np.zeros(3)
    for _ in range(200):
        target = target + np.array([0.015, 0.0, 0.0])
        res = solver.solve(target, target + rotate_z(o, 0.005))   # 0.5 rad/s at 100 Hz
        assert not res.fallback
        np.testing.assert_allclose(res.offsets, rotate_z(o, 0.005), atol=1e-4)
        o = res.offsets
    assert res.pmd_bound == pytest.approx(first.pmd_bound, rel=1e-6)
    np.testing.assert_allclose(np.linalg.norm(o, axis=1), np.linalg.norm(first.offsets, axis=1), atol=1e-4)


@pytest.mark.parametrize("obstacles", [(), "paper"])
def test_set_distances_moves_the_warm_formation_to_the_one_a_fresh_solver_finds(obstacles: object) -> None:
    obs = load_scenario("paper").obstacles if obstacles == "paper" else ()
    target = np.array([-3.6, 0.0, 0.0])    # 1.6 m beside the box at (-6, 0) of the paper's world
    solver = FormationSolver(3, D1 + 0.15, D2 + 0.15, 0.5, MODEL, 50.0, obstacles=obs,
                             obstacle_clearance_m=0.65)
    solver.solve(target)
    d1, d2 = D1 + 0.05, D2 + 0.01
    for m1, m2 in zip(np.linspace(0.15, 0.05, 21), np.linspace(0.15, 0.01, 21), strict=True):
        solver.set_distances(D1 + m1, D2 + m2, 0.5 + max(m1, m2))   # the station's steps of 5 mm
        res = solver.solve(target)
        assert not res.fallback
        assert constraint_violation(res.offsets, D1 + m1, D2 + m2, 0.5) <= 1e-6
    for _ in range(100):
        res = solver.solve(target)
    fresh = FormationSolver(3, d1, d2, 0.5, MODEL, 50.0, obstacles=obs,
                            obstacle_clearance_m=0.55).solve(target)
    assert res.pmd_bound == pytest.approx(fresh.pmd_bound, rel=1e-3)
    assert solver.obstacle_range_m == pytest.approx(0.55 + 2.0)      # the default range follows
    # Growing again keeps the held (fallback) formation feasible: it is scaled with d1, d2.
    solver.set_distances(D1 + 0.15, D2 + 0.15)
    held = solver._last_feasible
    assert constraint_violation(held, D1 + 0.15, D2 + 0.15, 0.5) <= 1e-9
    with pytest.raises(ValueError, match="d2_m"):
        solver.set_distances(D1, 0.0)


def test_warm_solve_at_the_fixed_point_does_not_move() -> None:
    solver = FormationSolver(5, D1, D2, None, MODEL, 100.0)
    a = solver.solve(np.zeros(3))
    b = solver.solve(np.zeros(3))
    np.testing.assert_allclose(a.offsets, b.offsets, atol=1e-6)


@pytest.mark.parametrize("h", [None, 0.5])
def test_degenerate_linearisation_points(h: float | None) -> None:
    solver = FormationSolver(4, D1, D2, h, MODEL, 100.0)
    target = np.array([1.0, 1.0, 0.0])
    solver.solve(target)
    # All vehicles on one point, on the target itself.
    res = solver.solve(target, prev_positions=np.tile(target, (4, 1)))
    assert not res.fallback and constraint_violation(res.offsets, D1, D2, h) <= 1e-6
    # Two coincident vehicles, one straight above the target.
    prev = target + np.array([[0, 0, 0.5], [2, 0, 0.5], [2, 0, 0.5], [0, 2, 0.5]])
    res = solver.solve(target, prev_positions=prev)
    assert not res.fallback and constraint_violation(res.offsets, D1, D2, h) <= 1e-6
    # Below the floor: the restriction is still feasible, the floor is enforced.
    below = np.array([[1, 0, -2], [-1, 0, -2], [0, 1, -2], [0, -1, -2.0]])
    res = solver.solve(target, prev_positions=target + below)
    assert not res.fallback and constraint_violation(res.offsets, D1, D2, h) <= 1e-6


def test_solver_failure_falls_back_to_last_feasible_formation() -> None:
    # A real OSQP failure: an iteration limit of 1 cannot reach the tolerances.
    solver = FormationSolver(3, D1, D2, 0.5, MODEL, 100.0, max_iter=1)
    target = np.array([3.0, 0.0, 0.0])
    res = solver.solve(target)
    assert res.fallback and "maximum iterations" in res.status
    assert constraint_violation(res.offsets, D1, D2, 0.5) <= 1e-9  # the greedy packing
    np.testing.assert_allclose(res.positions_enu, target + res.offsets)
    # After a good solve, failures hold that formation, moved with the target.
    good_solver = FormationSolver(3, D1, D2, 0.5, MODEL, 100.0)
    good = good_solver.solve(np.zeros(3))
    bad = good_solver.solve([math.nan, 0.0, 0.0])
    assert bad.fallback and "bad input" in bad.status
    np.testing.assert_allclose(bad.offsets, good.offsets)
    wrong_shape = good_solver.solve(np.zeros(3), prev_positions=np.zeros((2, 3)))
    assert wrong_shape.fallback and "prev_positions" in wrong_shape.status
    moved = good_solver.solve([1.0, 2.0, 0.0])
    assert not moved.fallback


@pytest.mark.parametrize("target,prev", [
    ("north", None), (None, None), ([1.0, 2.0, 3.0, 4.0], None), ([[1.0, 2.0, 3.0]], None),
    ([0.0, 0.0, math.inf], None), ([0.0, 0.0, 0.0], "here"), ([0.0, 0.0, 0.0], [[math.nan] * 3] * 3),
])
def test_garbage_input_never_raises(target: object, prev: object) -> None:
    solver = FormationSolver(3, D1, D2, 0.5, MODEL, 100.0)
    good = solver.solve(np.zeros(3))
    res = solver.solve(target, prev_positions=prev)  # type: ignore[arg-type]
    assert res.fallback and res.status
    np.testing.assert_allclose(res.offsets, good.offsets)
    assert np.all(np.isfinite(res.positions_enu))


@pytest.mark.parametrize("h", [None, 0.5])
def test_one_and_two_vehicles(h: float | None) -> None:
    one = FormationSolver(1, D1, D2, h, MODEL, 100.0).solve(np.zeros(3))
    assert one.status == "solved"
    assert np.linalg.norm(one.offsets[0]) == pytest.approx(max(D2, h or 0.0), abs=1e-6)
    two = FormationSolver(2, D1, D2, h, MODEL, 100.0).solve(np.zeros(3))
    assert not two.fallback and constraint_violation(two.offsets, D1, D2, h) <= 1e-6


@pytest.mark.parametrize("n", [12, 25])
def test_larger_teams_stay_feasible(n: int) -> None:
    solver = FormationSolver(n, D1, D2, 0.5, MODEL, 100.0, cold_iterations=20)
    for k in range(5):
        res = solver.solve(np.array([0.1 * k, 0.0, 0.0]))
        assert not res.fallback and constraint_violation(res.offsets, D1, D2, 0.5) <= 1e-6


def test_initial_formation_is_deterministic_and_feasible() -> None:
    a = initial_formation(7, D1, D2, 0.5)
    b = initial_formation(7, D1, D2, 0.5)
    np.testing.assert_array_equal(a, b)
    assert constraint_violation(a, D1, D2, 0.5) <= 0
    np.testing.assert_allclose(a[0], [0, 0, 0.5])  # straight above the target


@pytest.mark.parametrize("kwargs,match", [
    ({"n": 0}, "vehicles"), ({"d1_m": -1.0}, "d1_m"), ({"d2_m": 0.0}, "d2_m"),
    ({"deadline_s": 0.0}, "deadline"), ({"h_m": math.inf}, "h_m"), ({"model": "paper"}, "model"),
    ({"active_set": "yes"}, "active_set"),
])
def test_bad_configuration_is_rejected(kwargs: dict, match: str) -> None:
    args = {"n": 3, "d1_m": D1, "d2_m": D2, "h_m": None, "model": MODEL, "deadline_s": 100.0} | kwargs
    with pytest.raises(ValueError, match=match):
        FormationSolver(**args)


# ---------------------------------------------------------------------- obstacles

PAPER = load_scenario("paper")
CLEARANCE = 0.65  # the planner's 0.5 m inflation plus the 0.15 m tracking margin
FD1, FD2, FH = 1.65, 0.65, 0.5  # d1, d2 plus the tracking margin; the formation floor
BOX = PAPER.obstacles[3]  # the box at (-6, 0) the paper's target circles


def _min_clearance(positions: np.ndarray) -> float:
    return min(float(signed_distance(o, positions).min()) for o in PAPER.obstacles)


def _circle(t: float) -> np.ndarray:
    ang = 1.5 * t / 3.0  # 1.5 m/s on a circle of radius 3 m around the box at (-6, 0)
    return np.array([-6.0 + 3.0 * math.cos(ang), 3.0 * math.sin(ang), 0.0])


@pytest.mark.parametrize("n,path,seconds", [(3, "paper", 25.0), (4, "circle", 12.6), (6, "circle", 6.0)])
def test_goals_keep_the_obstacle_clearance_around_a_box(n: int, path: str, seconds: float) -> None:
    assert isinstance(BOX, Box) and BOX.center == (-6.0, 0.0, 1.55)
    target_path = TargetPath(PAPER.target)
    solver = FormationSolver(n, FD1, FD2, FH, MODEL, 100.0, obstacles=PAPER.obstacles,
                             obstacle_clearance_m=CLEARANCE)
    blind = FormationSolver(n, FD1, FD2, FH, MODEL, 100.0)
    worst, blind_worst = math.inf, math.inf
    for k in range(int(100 * seconds)):  # 100 Hz
        t = 0.01 * k
        target = target_path.state(t)[0] if path == "paper" else _circle(t)
        res = solver.solve(target)
        assert not res.fallback and res.status == "solved", (t, res.status)
        np.testing.assert_allclose(res.positions_enu, target + res.offsets, atol=1e-12)
        clearance = _min_clearance(res.positions_enu)
        assert clearance >= CLEARANCE - 1e-6, (t, clearance)
        assert constraint_violation(res.offsets, FD1, FD2, FH) <= 1e-6
        assert math.isfinite(res.pmd_bound) and 0.0 < res.pmd_bound < 1.0
        worst = min(worst, clearance)
        blind_worst = min(blind_worst, _min_clearance(blind.solve(target).positions_enu))
    # Without obstacle rows the same path puts goals inside the clearance: the rows are binding.
    assert blind_worst < CLEARANCE - 0.1
    assert worst == pytest.approx(CLEARANCE, abs=5e-3)


def test_the_active_set_steps_give_the_formation_of_the_osqp_steps() -> None:
    # With active_set the warm steps are DAQP's from the last active set, the cold solve OSQP's
    # (gcs.core.formation, "Two QP methods"): on the same path the PMD bounds agree within 1 %.
    kw = {"obstacles": PAPER.obstacles, "obstacle_clearance_m": CLEARANCE}
    daqp = FormationSolver(12, FD1, FD2, FH, MODEL, 100.0, active_set=True, **kw)
    admm = FormationSolver(12, FD1, FD2, FH, MODEL, 100.0, **kw)
    assert daqp.active_set and not admm.active_set
    ratios = []
    for k in range(300):
        target = _circle(0.01 * k)
        a, b = daqp.solve(target), admm.solve(target)
        assert not a.fallback and not b.fallback, (k, a.status, b.status)
        assert _min_clearance(a.positions_enu) >= CLEARANCE - 1e-6
        assert constraint_violation(a.offsets, FD1, FD2, FH) <= 1e-6
        ratios.append(a.pmd_bound / b.pmd_bound)
    assert max(abs(r - 1.0) for r in ratios) < 0.01, (min(ratios), max(ratios))


def test_goal_landing_in_a_clearance_without_a_row_is_relinearised() -> None:
    # With the range equal to the clearance a row switches on only once its goal is inside the
    # clearance, so the warm step regularly lands goals there: each must be re-linearised where
    # it landed (without that step this path gives about one fallback per 50 cycles).
    solver = FormationSolver(4, FD1, FD2, FH, MODEL, 100.0, obstacles=PAPER.obstacles,
                             obstacle_clearance_m=CLEARANCE, obstacle_range_m=CLEARANCE)
    for k in range(600):
        target = _circle(0.01 * k)
        res = solver.solve(target)
        assert not res.fallback and res.status == "solved", (k, res.status)
        assert _min_clearance(res.positions_enu) >= CLEARANCE - 1e-6
        assert constraint_violation(res.offsets, FD1, FD2, FH) <= 1e-6


def test_target_inside_a_box_clearance_with_an_infeasible_restriction_falls_back() -> None:
    solver = FormationSolver(3, FD1, FD2, FH, MODEL, 100.0, obstacles=PAPER.obstacles,
                             obstacle_clearance_m=CLEARANCE)
    start = np.array([-6.0, 3.0, 0.0])
    good = solver.solve(start)
    assert not good.fallback and _min_clearance(good.positions_enu) >= CLEARANCE - 1e-6
    # The target 0.3 m from the box's +x face, vehicle 0 linearised between them: (4c) asks it to
    # move away from the target (towards the box), its obstacle row away from the box.
    target = np.array([-6.0 + 0.8 + 0.3, 0.0, 0.0])
    prev = target + np.array([[-0.2, 0.0, 0.0], [1.5, 1.5, 1.0], [1.5, -1.5, 1.0]])
    res = solver.solve(target, prev_positions=prev)
    assert res.fallback and "infeasible" in res.status
    # Moved with the target, the held formation reaches into the clearance, and says so.
    assert "inside the obstacle clearance" in res.status
    assert _min_clearance(res.positions_enu) < CLEARANCE
    np.testing.assert_allclose(res.offsets, good.offsets)
    np.testing.assert_allclose(res.positions_enu, target + good.offsets)
    assert math.isfinite(res.pmd_bound)
    # The next cycle linearises about the last feasible formation again and recovers.
    after = solver.solve(start)
    assert not after.fallback and _min_clearance(after.positions_enu) >= CLEARANCE - 1e-6


@pytest.mark.parametrize("obstacle", [
    BOX, Cylinder(center=(-6.0, 0.0, 1.5), radius=0.8, height=3.0),
    Sphere(center=(-6.0, 0.0, 1.5), radius=1.2),
])
def test_goal_linearised_inside_the_clearance_is_pushed_out(obstacle: Box | Cylinder | Sphere) -> None:
    solver = FormationSolver(3, FD1, FD2, FH, MODEL, 100.0, obstacles=[obstacle],
                             obstacle_clearance_m=CLEARANCE)
    target = np.array([-6.0, 3.0, 0.0])
    solver.solve(target)
    # Vehicle 1 inside the solid near its +y side, vehicle 2 inside the clearance off that side.
    prev = np.array([[-6.0, 3.0, 0.65], [-6.0, 0.6, 1.0], [-6.0, 1.4, 1.5]])
    assert signed_distance(obstacle, prev[1]) < 0 < signed_distance(obstacle, prev[2]) < CLEARANCE
    res = solver.solve(target, prev_positions=prev)
    assert not res.fallback, res.status
    assert float(signed_distance(obstacle, res.positions_enu).min()) >= CLEARANCE - 1e-6
    assert constraint_violation(res.offsets, FD1, FD2, FH) <= 1e-6
    # Out through the nearest side (+y), not over the top or through the far side.
    side = 0.8 if not isinstance(obstacle, Sphere) else 0.0
    assert res.positions_enu[1, 1] >= side + CLEARANCE - 1e-6
    assert res.positions_enu[1, 2] < 3.0


def test_goal_linearised_inside_near_the_top_is_pushed_up() -> None:
    solver = FormationSolver(2, FD1, FD2, FH, MODEL, 100.0, obstacles=[BOX], obstacle_clearance_m=CLEARANCE)
    target = np.array([-6.0, 1.2, 0.0])  # 0.4 m from the +y face: inside the clearance
    solver.solve(target)
    prev = np.array([[-6.0, 1.2, 0.65], [-6.0, 0.0, 2.9]])  # vehicle 1 inside, 0.15 m below the top
    res = solver.solve(target, prev_positions=prev)
    assert not res.fallback, res.status
    assert float(signed_distance(BOX, res.positions_enu).min()) >= CLEARANCE - 1e-6
    assert res.positions_enu[1, 2] >= 3.05 + CLEARANCE - 1e-6
    assert constraint_violation(res.offsets, FD1, FD2, FH) <= 1e-6


def test_no_obstacles_gives_the_same_formation() -> None:
    target = np.array([1.0, -2.0, 0.0])
    a = FormationSolver(4, D1, D2, 0.5, MODEL, 100.0)
    b = FormationSolver(4, D1, D2, 0.5, MODEL, 100.0, obstacles=(), obstacle_clearance_m=0.65)
    for k in range(20):
        ra, rb = a.solve(target + 0.015 * k), b.solve(target + 0.015 * k)
        np.testing.assert_array_equal(ra.offsets, rb.offsets)


@pytest.mark.parametrize("kwargs,match", [
    ({"obstacles": ["box"]}, "obstacles\\[0\\]"), ({"obstacles": 3}, "sequence"),
    ({"obstacle_clearance_m": -0.1}, "obstacle_clearance_m"),
    ({"obstacle_clearance_m": math.nan}, "obstacle_clearance_m"),
    ({"obstacle_clearance_m": 1.0, "obstacle_range_m": 0.5}, "obstacle_range_m"),
])
def test_bad_obstacle_configuration_is_rejected(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        FormationSolver(3, D1, D2, None, MODEL, 100.0, **kwargs)
