"""``gcs certs`` subcommands: ``init DIR`` makes the fleet CA, ``issue DIR NODE`` a node's certificate.

Errors print one ``error: ...`` line on stderr and exit with code 2. Private keys are written
0600 and never printed; what is printed is each certificate's name, validity and fingerprint.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from protocol.credentials import CertError, CertInfo, init_ca, issue

__all__ = ["certs_app"]

certs_app = typer.Typer(help="Make the fleet's TLS credentials (a CA and one certificate per node).",
                        no_args_is_help=True)

_DirArg = Annotated[Path, typer.Argument(help="Credentials directory.", show_default=False)]
_Days = Annotated[int, typer.Option("--days", help="Validity in days (1..3650).")]
_Force = Annotated[bool, typer.Option("--force", help="Replace existing files.")]


def _done(info: CertInfo) -> None:
    typer.echo(f"{info.path}: {info.common_name!r} issued by {info.issuer!r}, valid until "
               f"{info.not_after:%Y-%m-%d %H:%M} UTC, fingerprint {info.fingerprint}")


@certs_app.command("init")
def init(directory: _DirArg,
         fleet: Annotated[str, typer.Option("--fleet", help="Fleet name in the CA's name.")] = "default",
         days: _Days = 365, force: _Force = False) -> None:
    """Make the fleet CA in DIRECTORY: ca.pem and ca.key (0600; keep it off the field hosts)."""
    try:
        _done(init_ca(directory, fleet=fleet, days=days, force=force))
    except CertError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None


@certs_app.command("issue")
def issue_cmd(directory: _DirArg,
              node: Annotated[str, typer.Argument(
                  help="gcs, tracker, router, vehicle-<sysid> or viewer-<name>.", show_default=False)],
              host: Annotated[list[str] | None, typer.Option(
                  "--host", help="A further host name or IP address of the node (repeatable).")] = None,
              days: _Days = 365, force: _Force = False) -> None:
    """Issue NODE's certificate and key (0600) from the fleet CA in DIRECTORY."""
    try:
        _done(issue(directory, node, hosts=tuple(host or ()), days=days, force=force))
    except CertError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
