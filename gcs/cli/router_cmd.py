"""``gcs router-config FILE`` prints the fleet router's configuration; ``gcs router FILE`` runs it.

Both take the access control from the deployment file (its fleet and team), so the router and
the fleet never drift apart. Errors print one ``error: ...`` line and exit with code 2.
"""

from __future__ import annotations

import json
import logging
import threading
from pathlib import Path
from typing import Annotated, Any

import typer

from gcs.cli.config_cmd import load_or_exit

__all__ = ["register"]

_FileArg = Annotated[Path, typer.Argument(help="Deployment TOML file.", show_default=False)]
_Listen = Annotated[list[str] | None, typer.Option(
    "--listen", help="tls/HOST:PORT to listen on for the fleet (repeatable) [default: tls/0.0.0.0:7447].")]
_Plain = Annotated[list[str] | None, typer.Option(
    "--plain", help="tcp/HOST:PORT for read-only dashboards without a certificate (repeatable).")]
_Iface = Annotated[list[str] | None, typer.Option(
    "--plain-interface", help="Interface whose plain clients may read [default: lo].")]
_Viewer = Annotated[list[str] | None, typer.Option(
    "--viewer", help="A viewer-<name> that may read (repeatable).")]
_Cert = Annotated[Path | None, typer.Option("--cert", help="The router's certificate [default: router.pem "
                                            "beside zenoh.ca].")]
_Key = Annotated[Path | None, typer.Option(
    "--key", help="The router's key [default: router.key beside zenoh.ca].")]


def _config(file: Path, listen: list[str] | None, plain: list[str] | None, iface: list[str] | None,
            viewer: list[str] | None, cert: Path | None, key: Path | None) -> dict[str, Any]:
    from gcs.service.router import RouterFiles, RouterSettings, deployment_router_config

    cfg = load_or_exit(file)
    settings = RouterSettings(listen=tuple(listen or ("tls/0.0.0.0:7447",)), plain=tuple(plain or ()),
                              plain_interfaces=tuple(iface or ("lo",)), viewers=tuple(viewer or ()))
    files = None
    if cert is not None or key is not None:
        if cert is None or key is None:
            typer.echo("error: --cert and --key go together", err=True)
            raise typer.Exit(2)
        files = RouterFiles(cert=cert.resolve(), key=key.resolve())
    try:
        return deployment_router_config(cfg, settings, files)
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None


def router_config_cmd(file: _FileArg, listen: _Listen = None, plain: _Plain = None,
                      plain_interface: _Iface = None, viewer: _Viewer = None, cert: _Cert = None,
                      key: _Key = None) -> None:
    """Print the Zenoh router configuration of FILE's fleet (JSON, which zenohd -c reads as JSON5)."""
    typer.echo(json.dumps(_config(file, listen, plain, plain_interface, viewer, cert, key), indent=2))


def router_cmd(file: _FileArg, listen: _Listen = None, plain: _Plain = None,
               plain_interface: _Iface = None, viewer: _Viewer = None, cert: _Cert = None,
               key: _Key = None) -> None:
    """Run FILE's fleet router here (mutual TLS, access control) until SIGINT or SIGTERM."""
    import signal

    from gcs.service.router import run_router

    config = _config(file, listen, plain, plain_interface, viewer, cert, key)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        run_router(config, stop)
    except Exception as exc:  # zenoh raises its own error type for a port in use or a bad file
        typer.echo(f"error: the router did not start: {exc}", err=True)
        raise typer.Exit(2) from None


def register(app: typer.Typer) -> None:
    """Add ``router-config`` and ``router`` to the ``gcs`` command line."""
    app.command("router-config")(router_config_cmd)
    app.command("router")(router_cmd)
