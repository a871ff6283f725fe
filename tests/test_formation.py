"""Formation QP (eq. 4) against the nonlinear reference (eq. 3), constraints, degeneracy, fallback."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from gcs.detection import DetectionModel, static_bound
from gcs.formation import FormationResult, FormationSolver, initial_formation
from gcs.reference import constraint_violation, optimal_formation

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
])
def test_bad_configuration_is_rejected(kwargs: dict, match: str) -> None:
    args = {"n": 3, "d1_m": D1, "d2_m": D2, "h_m": None, "model": MODEL, "deadline_s": 100.0} | kwargs
    with pytest.raises(ValueError, match=match):
        FormationSolver(**args)
