"""``gcs plan``: pre-flight planning of a deployment (eqs. 2-4).

For a team of N detectors, a deadline T and an optional altitude floor h, it solves the
formation two ways -- the loop's QP (eq. 4, :class:`gcs.formation.FormationSolver`, from its
deterministic first solution) and the nonlinear reference (eq. 3, :mod:`gcs.reference`) -- and
reports, for each, the positions relative to the target (ENU, m), distances, SNRs (eq. 2c),
Chernoff p and PMD bound (eq. 3b, :mod:`gcs.detection`) and solve time. For the better of the
two, held static, it adds the earliest feasible deadline and the deadlines at which the PMD
bound reaches 0.05 and 0.01.

Parameters come from a deployment file (``--config``: detector, source, alpha, deadline, d1,
d2 and the floor ``max(h_m, min_altitude_m)`` that ``gcs serve`` flies) or default to the
paper's (3 vehicles, T = 50 s, 3D, no floor); command-line options override either.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gcs.detection import DetectionModel, deadline_for_pmd, earliest_feasible_deadline, static_bound
from gcs.formation import FormationSolver
from gcs.reference import optimal_formation

__all__ = [
    "PLAN_PMD_TARGETS",
    "FormationSummary",
    "Plan",
    "PlanError",
    "PlanInputs",
    "make_plan",
    "plan_to_json",
    "render_plan",
    "resolve_inputs",
    "run_plan",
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


def _check_inputs(inputs: PlanInputs) -> None:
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
    _check_inputs(inputs)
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


def render_plan(plan: Plan) -> Any:
    """A rich renderable: the QP and the reference side by side, then the deadline figures."""
    from rich import box
    from rich.console import Group
    from rich.table import Table

    i = plan.inputs
    floor = "none" if i.altitude_floor_m is None else f"{i.altitude_floor_m:g} m"
    title = (f"{i.vehicles} vehicles, T = {i.deadline_s:g} s, floor {floor}, "
             f"d1 = {i.d1_m:g} m, d2 = {i.d2_m:g} m, alpha = {i.model.alpha:g}")
    table = Table(title=title, box=box.SIMPLE_HEAD, pad_edge=False)
    table.add_column("", justify="right")
    for name in ("QP eq. 4", "reference eq. 3"):
        table.add_column(f"{name}\noffset ENU (m)", justify="right", no_wrap=True)
        table.add_column("d (m)", justify="right", no_wrap=True)
        table.add_column("mu", justify="right", no_wrap=True)

    def cells(s: FormationSummary, k: int) -> list[str]:
        x, y, z = s.positions_m[k]
        return [f"{x:+.2f} {y:+.2f} {z:+.2f}", f"{s.distances_m[k]:.4f}", f"{s.mu[k]:.2f}"]

    order_qp = np.argsort(plan.qp.distances_m)
    order_ref = np.argsort(plan.reference.distances_m)
    for k in range(i.vehicles):
        table.add_row(str(k + 1), *cells(plan.qp, int(order_qp[k])),
                      *cells(plan.reference, int(order_ref[k])))

    def fmt(x: float, unit: str = "") -> str:
        return "n/a (infeasible)" if not math.isfinite(x) else f"{x:.4g}{unit}"

    summary = Table(box=box.SIMPLE_HEAD, pad_edge=False)
    summary.add_column("")
    summary.add_column("QP eq. 4", justify="right")
    summary.add_column("reference eq. 3", justify="right")
    summary.add_row("Chernoff p", fmt(plan.qp.p), fmt(plan.reference.p))
    summary.add_row("PMD bound", f"{plan.qp.pmd_bound:.4e}", f"{plan.reference.pmd_bound:.4e}")
    summary.add_row("solve time", f"{plan.qp.solve_ms:.1f} ms", f"{plan.reference.solve_ms:.1f} ms")
    figures = Table(title="better formation held static", show_header=False,
                    box=box.SIMPLE, pad_edge=False)
    figures.add_row("earliest feasible deadline", fmt(plan.earliest_feasible_deadline_s, " s"))
    for k, v in plan.deadline_for_pmd_s.items():
        figures.add_row(f"deadline for PMD bound {k}", fmt(v, " s"))
    return Group(table, summary, figures)


def resolve_inputs(config: Path | None, vehicles: int | None, deadline_s: float | None,
                   altitude_floor_m: float | None) -> PlanInputs:
    """Inputs from the optional deployment file, overridden by the options given.

    Raises :class:`PlanError` naming the option or the configuration error.
    """
    base = PlanInputs()
    if config is not None:
        from gcs.config import ConfigError, load_config

        try:
            cfg = load_config(config)
        except ConfigError as exc:
            raise PlanError(str(exc)) from None
        det, safety = cfg.detection, cfg.safety
        # The smallest cross-section: a plan that holds for the least sensitive detector.
        chi = min(v.cross_section_m2 for v in cfg.vehicles)
        base = PlanInputs(
            vehicles=len(cfg.vehicles), deadline_s=det.deadline_s,
            altitude_floor_m=max(safety.h_m, safety.min_altitude_m),
            d1_m=safety.formation_d1_m, d2_m=safety.formation_d2_m,
            model=DetectionModel(chi_m2=chi, beta_cps=det.beta_cps, a=det.a, alpha=det.alpha),
        )
    inputs = PlanInputs(
        vehicles=base.vehicles if vehicles is None else vehicles,
        deadline_s=base.deadline_s if deadline_s is None else deadline_s,
        altitude_floor_m=base.altitude_floor_m if altitude_floor_m is None else altitude_floor_m,
        d1_m=base.d1_m, d2_m=base.d2_m, model=base.model,
    )
    _check_inputs(inputs)
    return inputs


def run_plan(config: Path | None, vehicles: int | None, deadline_s: float | None,
             altitude_floor_m: float | None, as_json: bool) -> int:
    """The ``gcs plan`` command: print the plan (rich table, or one JSON object); exit code.

    Bad arguments print ``error: ...`` on stderr and give exit code 2; a missing nlopt gives 1.
    """
    import json
    import sys

    from rich.console import Console

    try:
        plan = make_plan(resolve_inputs(config, vehicles, deadline_s, altitude_floor_m))
    except PlanError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except ImportError as exc:
        print(f"error: the nonlinear reference needs nlopt ({exc}); install it with `pip install nlopt`",
              file=sys.stderr)
        return 1
    if as_json:
        print(json.dumps(plan_to_json(plan)))
    else:
        Console().print(render_plan(plan))
    return 0
