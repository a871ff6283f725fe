"""``gcs serve``, ``gcs demo`` and ``gcs report``: the commands that fly and the one that looks back."""

from __future__ import annotations

import logging
import threading
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated

import typer

from gcs.cli.config_cmd import load_or_exit

__all__ = ["demo", "register", "report", "serve"]

_ConfigOpt = Annotated[Path, typer.Option("--config", help="Deployment TOML file.")]


def _logging(verbose: bool) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")


def serve(
    config: _ConfigOpt,
    out: Annotated[Path | None, typer.Option("--out", help="Write vehicle tlogs to this directory.")] = None,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log every event.")] = False,
) -> None:
    """Run the ground station: bring the team up, fly the formation, decide, act on the decision."""
    from gcs.service.serve import install_signal_handlers
    from gcs.service.serve import serve as run

    cfg = load_or_exit(config)
    _logging(verbose)
    for w in cfg.warnings:
        logging.getLogger("gcs").warning("config: %s", w)
    stop = threading.Event()
    install_signal_handlers(stop)
    result = run(cfg, out_dir=out, stop=stop)
    raise typer.Exit(result.exit_code)


def demo(
    cold: Annotated[bool, typer.Option("--cold", help="No radiation source: background only.")] = False,
    vehicles: Annotated[int | None, typer.Option("--vehicles", min=1, max=20,
                                                 help="Team size [default: the config's].")] = None,
    out: Annotated[Path | None, typer.Option(
        "--out", help="Run directory [default: runs/<timestamp>].")] = None,
    config: Annotated[Path | None, typer.Option("--config", help="Deployment TOML file "
                                                "[default: configs/sim.toml].")] = None,
    seed: Annotated[int, typer.Option("--seed", min=0, help="Seed of the simulator.")] = 0,
) -> None:
    """Fly the bundled scenario end to end on this machine and say what was decided."""
    from gcs.service.demo import DEFAULT_CONFIG, run_demo

    cfg = load_or_exit(config or DEFAULT_CONFIG)
    out_dir = out or Path("runs") / datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    result = run_demo(cfg, out_dir=out_dir, cold=cold, n_vehicles=vehicles, seed=seed)
    typer.echo(result.message)
    raise typer.Exit(result.exit_code)


def report(
    run_dir: Annotated[Path, typer.Argument(help="Run directory (vehicle-<sysid>.tlog, zenoh.jsonl).")],
    scenario: Annotated[str | None, typer.Option(
        "--scenario", help="Scenario name or TOML file [default: the run's saved world].")] = None,
    d1: Annotated[float | None, typer.Option(
        "--d1", help="Inter-vehicle distance d1 (m) [default: the run's].")] = None,
    d2: Annotated[float | None, typer.Option(
        "--d2", help="Vehicle-target distance d2 (m) [default: the run's].")] = None,
) -> None:
    """Re-render summary.json, the plots and report.html of a recorded run."""
    from gcs.report import RunDataError, render

    try:
        paths = render(run_dir, scenario, d1, d2)
    except (RunDataError, ValueError) as exc:
        typer.echo(f"gcs report: {exc}", err=True)
        raise typer.Exit(2) from None
    for p in paths:
        typer.echo(str(p))


def register(app: typer.Typer) -> None:
    """Add the commands to the ``gcs`` application."""
    app.command("serve")(serve)
    app.command("demo")(demo)
    app.command("report")(report)
