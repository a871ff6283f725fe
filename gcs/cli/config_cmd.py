"""``gcs config`` subcommands: ``check FILE`` and ``show FILE``.

Every invalid file prints one ``error: FILE: KEY = VALUE: RULE`` line on stderr
and exits with code 2. ``load_or_exit`` gives other commands (``gcs serve``,
``gcs demo``) the same behaviour before they open any link.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from gcs.config import ConfigError, DeploymentConfig, load_config, render_toml

__all__ = ["CONFIG_ERROR_EXIT", "config_app", "load_or_exit"]

CONFIG_ERROR_EXIT = 2
"""Exit code of every command given an invalid configuration."""

config_app = typer.Typer(help="Check and show deployment configuration files.", no_args_is_help=True)

_FileArg = Annotated[Path, typer.Argument(help="Deployment TOML file.", show_default=False)]


def load_or_exit(path: str | Path) -> DeploymentConfig:
    """``load_config``, or print the error (and nothing else) on stderr and exit with code 2."""
    try:
        return load_config(path)
    except ConfigError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(CONFIG_ERROR_EXIT) from None


@config_app.command("check")
def check(file: _FileArg) -> None:
    """Validate FILE: one OK line with a summary (exit 0), or the first broken rule (exit 2).

    The summary names every endpoint several vehicles share, with their sysids.
    """
    cfg = load_or_exit(file)
    for w in cfg.warnings:
        typer.echo(f"warning: {w}", err=True)
    signing = f"signed (key {cfg.signing_key.fingerprint})" if cfg.signing_key else "unsigned"
    c = cfg.zenoh_certificate
    zenoh = ("zenoh plain" if c is None else f"zenoh mutual TLS (certificate {c.common_name!r} "
             f"of {c.issuer!r}, expires {c.not_after:%Y-%m-%d})")
    shared = "".join(f", endpoint {ep} shared by sysids {', '.join(map(str, sysids))}"
                     for ep, sysids in cfg.shared_endpoints.items())
    typer.echo(
        f"OK {file}: fleet {cfg.fleet!r}, {len(cfg.vehicles)} vehicle(s) (sysids "
        f"{', '.join(map(str, cfg.sysids))}{shared}), world {cfg.scenario.name!r}, deadline "
        f"{cfg.detection.deadline_s:g} s (earliest feasible >= {cfg.earliest_deadline_s:.3g} s), "
        f"links {signing}, {zenoh}, {len(cfg.warnings)} warning(s)"
    )


@config_app.command("show")
def show(file: _FileArg) -> None:
    """Print FILE's resolved values, defaults included, as TOML; the signing key is redacted.

    Shared endpoints are named in the header and beside each vehicle's endpoint, as comments.
    """
    typer.echo(render_toml(load_or_exit(file)), nl=False)
