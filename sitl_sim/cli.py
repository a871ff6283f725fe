"""The ``sitl-sim`` command line."""

from __future__ import annotations

import typer

__all__ = ["app", "main"]

app = typer.Typer(
    name="sitl-sim",
    help="radswarm SITL: N PX4-compatible simulated quadrotors, a moving target and detectors.",
    add_completion=False,
)


@app.command()
def run() -> None:
    """Run the simulated fleet (not there yet)."""
    typer.echo("sitl-sim is not there yet: it arrives with the sitl_sim issue.")


def main() -> None:
    app()
