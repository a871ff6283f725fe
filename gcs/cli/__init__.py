"""The ``gcs`` command line."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from gcs.cli.campaign_cmd import register as register_campaign
from gcs.cli.certs_cmd import certs_app
from gcs.cli.config_cmd import config_app
from gcs.cli.dashboard_cmd import register as register_dashboard
from gcs.cli.router_cmd import register as register_router
from gcs.cli.run_cmd import register

__all__ = ["app", "main"]

app = typer.Typer(
    name="gcs",
    help="radswarm ground station: plan, fly and decide whether a moving target is radioactive.",
    no_args_is_help=True,
    add_completion=False,
)

app.add_typer(config_app, name="config")
app.add_typer(certs_app, name="certs")
register(app)
register_router(app)
register_campaign(app)
register_dashboard(app)


@app.callback()
def _root() -> None:
    """Radswarm ground station."""


@app.command()
def plan(
    config: Annotated[Path | None, typer.Option("--config", help="Deployment TOML file.")] = None,
    vehicles: Annotated[int | None, typer.Option("--vehicles", help="Team size N [default: 3].")] = None,
    deadline: Annotated[float | None, typer.Option(
        "--deadline", help="Decision deadline T (s) [default: 50].")] = None,
    altitude_floor: Annotated[float | None, typer.Option(
        "--altitude-floor", help="Minimum height above the target h (m) [default: none].")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """Pre-flight plan: optimal formation (QP eq. 4 and nonlinear eq. 3), PMD bound, deadlines."""
    from gcs.cli.plan import run_plan

    raise typer.Exit(run_plan(config, vehicles, deadline, altitude_floor, json_out))


def main() -> None:
    """Run the ``gcs`` command line."""
    app()
