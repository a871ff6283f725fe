"""Pre-flight planning of a deployment (eqs. 2-4), the computation behind ``gcs plan``.

For a team of N detectors, a deadline T and an optional altitude floor h, it solves the
formation two ways -- the loop's QP (eq. 4, :class:`gcs.core.formation.FormationSolver`, from its
deterministic first solution) and the nonlinear reference (eq. 3, :mod:`gcs.core.reference`) -- and
reports, for each, the positions relative to the target (ENU, m), distances, SNRs (eq. 2c),
Chernoff p and PMD bound (eq. 3b, :mod:`gcs.core.detection`) and solve time. For the better of the
two, held static, it adds the earliest feasible deadline and the deadlines at which the PMD
bound reaches 0.05 and 0.01.

``PlanInputs`` default to the paper's (3 vehicles, T = 50 s, 3D, no floor); the command
(``gcs.cli.plan``) fills them from a deployment file and its options.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gcs.core.detection import DetectionModel, deadline_for_pmd, earliest_feasible_deadline, static_bound
from gcs.core.formation import FormationSolver
from gcs.core.reference import optimal_formation

__all__ = [
    "PLAN_PMD_TARGETS",
    "FormationSummary",
    "Plan",
    "PlanError",
    "PlanInputs",
    "check_inputs",
    "make_plan",
    "plan_to_json",
]

PLAN_PMD_TARGETS = ("0.05", "0.01")
MAX_VEHICLES = 100
DEFAULT_DEADLINE_S = 50.0


class PlanError(ValueError):
    """A bad ``gcs plan`` argument or configuration (exit code 2)."""


@dataclass(frozen=True)
class PlanInputs:
    """What to plan for: team size, deadline T (s), floor h (m, None for none), d1/d2 (m), model."""

    vehicles: int = 3
    deadline_s: float = DEFAULT_DEADLINE_S
    altitude_floor_m: float | None = None
    d1_m: float = 1.5
    d2_m: float = 0.5
    model: DetectionModel = field(default_factory=DetectionModel)


@dataclass(frozen=True)
class FormationSummary:
    """One formation: positions relative to the target (N, 3) ENU m, and its detection figures."""

    positions_m: NDArray[np.float64]
    distances_m: NDArray[np.float64]
    mu: NDArray[np.float64]
    p: float
    pmd_bound: float
    solve_ms: float


@dataclass(frozen=True)
class Plan:
    """QP and reference formations, and deadline figures of the better one."""

    inputs: PlanInputs
    qp: FormationSummary
    reference: FormationSummary
    earliest_feasible_deadline_s: float
    deadline_for_pmd_s: dict[str, float]


def _summary(offsets: NDArray[np.float64], inputs: PlanInputs, solve_ms: float) -> FormationSummary:
    m = inputs.model
    d = np.linalg.norm(offsets, axis=1)
    mu = m.mu(d)
    b = static_bound(mu, m.beta_cps, inputs.deadline_s, m.alpha)
    return FormationSummary(positions_m=offsets, distances_m=d, mu=mu, p=b.p, pmd_bound=b.pmd_bound,
                            solve_ms=solve_ms)


def check_inputs(inputs: PlanInputs) -> None:
    """Raise ``PlanError`` naming the option when ``inputs`` cannot be planned for."""
    if not (isinstance(inputs.vehicles, int) and 1 <= inputs.vehicles <= MAX_VEHICLES):
        raise PlanError(f"--vehicles must be an integer in [1, {MAX_VEHICLES}], got {inputs.vehicles!r}")
    if not (math.isfinite(inputs.deadline_s) and 0 < inputs.deadline_s <= 86400):
        raise PlanError(f"--deadline must be a number of seconds in (0, 86400], got {inputs.deadline_s!r}")
    h = inputs.altitude_floor_m
    if h is not None and not (math.isfinite(h) and 0 <= h <= 100):
        raise PlanError(f"--altitude-floor must be a number of metres in [0, 100], got {h!r}")


def make_plan(inputs: PlanInputs, *, starts: int | None = None, seed: int = 0) -> Plan:
    """Solve the QP (cold, to convergence) and the nonlinear reference; the library call of ``gcs plan``.

    ``starts`` is the reference's multistart count (default 16 up to 6 vehicles, fewer above).
    Raises :class:`PlanError` on bad inputs.
    """
    check_inputs(inputs)
    n, m = inputs.vehicles, inputs.model
    solver = FormationSolver(n, inputs.d1_m, inputs.d2_m, inputs.altitude_floor_m, m, inputs.deadline_s)
    res = solver.solve(np.zeros(3))
    qp = _summary(res.offsets, inputs, res.solve_ms)
    if starts is None:
        starts = 16 if n <= 6 else 6 if n <= 12 else 3
    ref_res = optimal_formation(n, inputs.deadline_s, inputs.d1_m, inputs.d2_m, inputs.altitude_floor_m, m,
                                starts=starts, seed=seed)
    ref = _summary(ref_res.offsets_enu, inputs, ref_res.solve_ms)
    best = qp if qp.pmd_bound <= ref.pmd_bound else ref
    return Plan(
        inputs=inputs, qp=qp, reference=ref,
        earliest_feasible_deadline_s=earliest_feasible_deadline(best.mu, m.beta_cps, m.alpha),
        deadline_for_pmd_s={k: deadline_for_pmd(best.mu, m.beta_cps, m.alpha, float(k))
                            for k in PLAN_PMD_TARGETS},
    )


def _num(x: float) -> float | None:
    """JSON has no NaN/inf: a non-finite number (infeasible p, never-feasible deadline) is null."""
    return float(x) if math.isfinite(x) else None


def _summary_json(s: FormationSummary) -> dict[str, Any]:
    return {
        "positions_m": [[float(v) for v in row] for row in s.positions_m],
        "distances_m": [float(v) for v in s.distances_m],
        "mu": [float(v) for v in s.mu],
        "p": _num(s.p),
        "pmd_bound": float(s.pmd_bound),
        "solve_ms": float(s.solve_ms),
    }


def plan_to_json(plan: Plan) -> dict[str, Any]:
    """The ``gcs plan --json`` object (version ``v`` = 1); non-finite numbers become null."""
    return {
        "v": 1,
        "vehicles": plan.inputs.vehicles,
        "deadline_s": plan.inputs.deadline_s,
        "altitude_floor_m": plan.inputs.altitude_floor_m,
        "qp": _summary_json(plan.qp),
        "reference": _summary_json(plan.reference),
        "earliest_feasible_deadline_s": _num(plan.earliest_feasible_deadline_s),
        "deadline_for_pmd_s": {k: _num(v) for k, v in plan.deadline_for_pmd_s.items()},
    }
