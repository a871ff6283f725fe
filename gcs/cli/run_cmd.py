"""``gcs serve``, ``gcs demo`` and ``gcs report``: the commands that fly and the one that looks back.

``gcs serve`` and ``gcs demo`` run the dashboard beside the mission, on ``127.0.0.1:7480`` unless
told otherwise (``--dashboard HOST:PORT``, or ``off``), and on ``--foxglove PORT`` the Foxglove
WebSocket server too: ``gcs dashboard`` as a read-only child process
(``gcs.service.dashboard_child``, which says why a process). Bad values are an ``error: ...``
and exit code 2 before anything connects; a dashboard that cannot serve is a warning, and the
mission flies on.
"""

from __future__ import annotations

import logging
import threading
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated

import typer

from gcs.cli.config_cmd import load_or_exit
from gcs.cli.dashboard_cmd import DEFAULT_ADDRESS, OFF, parse_address, parse_foxglove

__all__ = ["demo", "register", "report", "serve"]

_ConfigOpt = Annotated[Path, typer.Option("--config", help="Deployment TOML file.")]
_DashboardOpt = Annotated[str, typer.Option(
    "--dashboard", help=f"Serve the read-only dashboard on HOST:PORT (a process of its own), or {OFF}.")]
_FoxgloveOpt = Annotated[str, typer.Option(
    "--foxglove", help=f"Serve the fleet over the Foxglove WebSocket protocol too, on PORT (127.0.0.1) or "
    f"HOST:PORT; {OFF}: not.")]


def _dashboard_servers(dashboard: str, foxglove: str) -> int:
    """How many servers the dashboard child is to run (0: none); an ``error:`` and exit 2 on a bad value."""
    try:
        http = dashboard != OFF and parse_address(dashboard) is not None
        fox = parse_foxglove(foxglove) is not None
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    return int(http) + int(fox)


def _logging(verbose: bool) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")


def serve(
    config: _ConfigOpt,
    out: Annotated[Path | None, typer.Option("--out", help="Write vehicle tlogs to this directory.")] = None,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log every event.")] = False,
    dashboard: _DashboardOpt = DEFAULT_ADDRESS,
    foxglove: _FoxgloveOpt = OFF,
) -> None:
    """Run the ground station: bring the team up, fly the formation, decide, act on the decision."""
    from gcs.service.dashboard_child import DashboardChild, dashboard_args
    from gcs.service.serve import install_signal_handlers
    from gcs.service.serve import serve as run

    servers = _dashboard_servers(dashboard, foxglove)
    cfg = load_or_exit(config)
    _logging(verbose)
    for w in cfg.warnings:
        logging.getLogger("gcs").warning("config: %s", w)
    stop = threading.Event()
    install_signal_handlers(stop)
    child = None
    if servers:
        if out is not None:
            out.mkdir(parents=True, exist_ok=True)
        # The child reads the same config: the fleet, the router, the viewer's certificate beside
        # zenoh.ca on tls/, and the scenario for Foxglove.
        child = DashboardChild(dashboard_args(dashboard=dashboard, foxglove=foxglove, config=config),
                               servers, log_path=out / "dashboard.log" if out is not None else None)
        child.start()
    try:
        result = run(cfg, out_dir=out, stop=stop)
    finally:
        if child is not None:
            child.stop()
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
    dashboard: _DashboardOpt = DEFAULT_ADDRESS,
    foxglove: _FoxgloveOpt = OFF,
) -> None:
    """Fly the bundled scenario end to end on this machine and say what was decided."""
    from gcs.service.demo import DEFAULT_CONFIG, run_demo

    _dashboard_servers(dashboard, foxglove)
    cfg = load_or_exit(config or DEFAULT_CONFIG)
    out_dir = out or Path("runs") / datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    result = run_demo(cfg, out_dir=out_dir, cold=cold, n_vehicles=vehicles, seed=seed,
                      dashboard=dashboard, foxglove=foxglove)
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
