"""``gcs plan``: the pre-flight plan of a deployment, printed (``gcs.core.plan`` computes it).

Parameters come from a deployment file (``--config``: detector, source, alpha, deadline, d1,
d2 and the floor ``max(h_m, min_altitude_m)`` that ``gcs serve`` flies) or default to the
paper's (3 vehicles, T = 50 s, 3D, no floor); command-line options override either.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from gcs.core.detection import DetectionModel
from gcs.core.plan import FormationSummary, Plan, PlanError, PlanInputs, check_inputs, make_plan, plan_to_json

__all__ = ["render_plan", "resolve_inputs", "run_plan"]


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
    check_inputs(inputs)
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
