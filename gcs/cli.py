"""The ``gcs`` command line."""

from __future__ import annotations

import typer

from gcs.config_cli import config_app

__all__ = ["app", "main"]

app = typer.Typer(
    name="gcs",
    help="radswarm ground station: plan, fly and decide whether a moving target is radioactive.",
    no_args_is_help=True,
    add_completion=False,
)

app.add_typer(config_app, name="config")


@app.callback()
def _root() -> None:
    """radswarm ground station."""


@app.command()
def demo() -> None:
    """Fly the bundled scenario end to end (not there yet)."""
    typer.echo("gcs demo is not there yet: it arrives with the 'gcs serve and gcs demo' issue.")


def main() -> None:
    app()
