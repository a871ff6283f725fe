"""Assignment (eq. 5): optimal against brute force, hysteresis against swaps below the margin."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from gcs.core.assignment import Assigner, assignment_cost, optimal_assignment


@pytest.mark.parametrize("n", range(1, 8))
def test_optimal_against_brute_force(n: int) -> None:
    rng = np.random.default_rng(100 + n)
    perms = list(itertools.permutations(range(n)))
    for _ in range(4 if n == 7 else 15):
        x = rng.uniform(-5, 5, size=(n, 3))
        g = rng.uniform(-5, 5, size=(n, 3))
        perm = optimal_assignment(x, g)
        assert sorted(perm.tolist()) == list(range(n))
        brute = min(assignment_cost(x, g, p) for p in perms)
        assert assignment_cost(x, g, perm) == pytest.approx(brute, rel=1e-12, abs=1e-12)
        # Margin 0 is plain eq. (5).
        assert assignment_cost(x, g, Assigner(0.0).assign(x, g)) == pytest.approx(brute, rel=1e-12)


def test_hysteresis_suppresses_swaps_below_margin() -> None:
    goals = np.array([[1.0, 0, 0], [-1.0, 0, 0]])
    assigner = Assigner(margin=0.5)
    # Vehicle 0 near goal 0, vehicle 1 near goal 1.
    assert assigner.assign([[0.9, 0, 0], [-0.9, 0, 0]], goals).tolist() == [0, 1]
    # Both drift so that the swap is now optimal, but gains only 2 * (1.05^2 - 0.95^2) = 0.4 m^2 < 0.5.
    x_small = np.array([[-0.05, 0.3, 0], [0.05, -0.3, 0]])
    assert optimal_assignment(x_small, goals).tolist() == [1, 0]
    assert assigner.assign(x_small, goals).tolist() == [0, 1]
    assert assigner.changes == 0
    # A gain above the margin switches: here 2 * (1.5^2 - 0.5^2) = 4 m^2.
    x_big = np.array([[-0.5, 0.3, 0], [0.5, -0.3, 0]])
    assert assigner.assign(x_big, goals).tolist() == [1, 0]
    assert assigner.changes == 1
    # Without hysteresis the small drift would already have swapped.
    plain = Assigner(0.0)
    plain.assign([[0.9, 0, 0], [-0.9, 0, 0]], goals)
    assert plain.assign(x_small, goals).tolist() == [1, 0]


def test_team_size_change_resets() -> None:
    a = Assigner(10.0)
    a.assign(np.zeros((3, 3)), np.eye(3))
    assert a.assign(np.zeros((2, 3)), np.eye(3)[:2]).size == 2


@pytest.mark.parametrize("x,g,match", [
    (np.zeros((3, 2)), np.zeros((3, 3)), "vehicle_pos"),
    (np.zeros((3, 3)), np.zeros((2, 3)), "as many goals"),
    (np.full((2, 3), np.nan), np.zeros((2, 3)), "finite"),
])
def test_bad_input(x: np.ndarray, g: np.ndarray, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        Assigner().assign(x, g)


def test_bad_margin() -> None:
    with pytest.raises(ValueError, match="margin"):
        Assigner(-1.0)
