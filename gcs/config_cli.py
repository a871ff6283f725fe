"""``gcs config`` subcommands."""

from __future__ import annotations

import typer

__all__ = ["config_app"]

config_app = typer.Typer(help="Check and show deployment configuration files.", no_args_is_help=True)
