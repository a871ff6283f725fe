r"""Vehicle-to-goal assignment (paper eq. 5) with hysteresis.

Eq. (5): the permutation :math:`\xi` minimising :math:`\sum_i \|x_i - g_{\xi(i)}\|^2` (squared
ENU distances, m^2), solved with the Hungarian method (``scipy.optimize.linear_sum_assignment``).

Hysteresis (beyond the paper): goals move every cycle, and near-ties would make vehicles swap
goals back and forth. The previous permutation is kept unless the optimal one lowers the cost
by more than ``margin`` (m^2); with ``margin = 0`` this is plain eq. (5).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linear_sum_assignment

__all__ = ["Assigner", "assignment_cost", "optimal_assignment"]


def _check(name: str, a: ArrayLike) -> NDArray[np.float64]:
    arr = np.asarray(a, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    return arr


def _cost_matrix(vehicle_pos: NDArray[np.float64], goals: NDArray[np.float64]) -> NDArray[np.float64]:
    diff = vehicle_pos[:, None, :] - goals[None, :, :]
    return np.einsum("ijk,ijk->ij", diff, diff)


def assignment_cost(vehicle_pos: ArrayLike, goals: ArrayLike, perm: ArrayLike) -> float:
    """Eq. (5) cost (m^2) of sending vehicle i to goal ``perm[i]``."""
    x, g = _check("vehicle_pos", vehicle_pos), _check("goals", goals)
    p = np.asarray(perm, dtype=int)
    return float(np.sum((x - g[p]) ** 2))


def optimal_assignment(vehicle_pos: ArrayLike, goals: ArrayLike) -> NDArray[np.int64]:
    """Goal index per vehicle minimising eq. (5), for equal numbers of vehicles and goals (N, 3)."""
    return _optimal(_square_costs(vehicle_pos, goals))


def _square_costs(vehicle_pos: ArrayLike, goals: ArrayLike) -> NDArray[np.float64]:
    """The (N, N) eq. (5) cost matrix of checked positions and as many goals."""
    x, g = _check("vehicle_pos", vehicle_pos), _check("goals", goals)
    if x.shape != g.shape:
        raise ValueError(f"need as many goals as vehicles, got {g.shape[0]} goals for {x.shape[0]}")
    return _cost_matrix(x, g)


def _optimal(cost: NDArray[np.float64]) -> NDArray[np.int64]:
    rows, cols = linear_sum_assignment(cost)
    perm = np.empty(cost.shape[0], dtype=np.int64)
    perm[rows] = cols
    return perm


class Assigner:
    """Eq. (5) with hysteresis: keeps the previous permutation unless a swap gains > ``margin`` m^2.

    Parameters
    ----------
    margin : float
        Minimum decrease of the eq. (5) cost (m^2) that justifies changing the assignment, >= 0.
    """

    def __init__(self, margin: float = 0.5) -> None:
        if not (isinstance(margin, int | float) and math.isfinite(margin) and margin >= 0):
            raise ValueError(f"assignment margin must be a finite number >= 0 m^2, got {margin!r}")
        self.margin_m2 = float(margin)
        self._perm: NDArray[np.int64] | None = None
        self.changes = 0

    def reset(self) -> None:
        """Forget the previous assignment."""
        self._perm = None

    @property
    def current(self) -> NDArray[np.int64] | None:
        """The permutation in force (goal index per vehicle), or None before the first call."""
        return None if self._perm is None else self._perm.copy()

    def assign(self, vehicle_pos: ArrayLike, goals: ArrayLike) -> NDArray[np.int64]:
        """Goal index per vehicle (N,) for vehicle positions and goals (N, 3), ENU m.

        Raises
        ------
        ValueError
            On shapes other than (N, 3) with equal N, or non-finite values.
        """
        cost = _square_costs(vehicle_pos, goals)
        best = _optimal(cost)
        if self._perm is None or self._perm.size != best.size:
            self._perm = best
            return best.copy()
        idx = np.arange(best.size)
        gain = float(cost[idx, self._perm].sum() - cost[idx, best].sum())
        if gain > self.margin_m2 and not np.array_equal(best, self._perm):
            self._perm = best
            self.changes += 1
        return self._perm.copy()
