"""``gcs dashboard``: serve the fleet's Zenoh key space to browsers, read-only (``gcs.dashboard``).

The fleet and the router come from ``--config FILE`` (its ``fleet`` and ``[zenoh]`` endpoints),
or from ``--fleet`` and ``--connect``. On ``tls/`` endpoints the dashboard shows a viewer's
certificate (``--viewer``, default ``viewer-dashboard``; ``gcs certs issue DIR viewer-dashboard``)
from ``--credentials DIR`` (default: the directory of the config's ``zenoh.ca``); the router must
name that viewer (``gcs router FILE --viewer viewer-dashboard``).

``--replay RUN_DIR`` serves a recorded run's ``zenoh.jsonl`` instead, through the same page and
the same event stream, at ``--speed`` times the recorded pace (the page's slider seeks and
pauses; ``gcs.dashboard.replay``); it opens no Zenoh session. Lines of the recording that do not
parse are skipped and counted in one ``warning:`` line.

``GET /scenario.json`` gives the page the world: the config's ``world.scenario`` and its
``safety.d1_m``/``d2_m``; in a replay without ``--config``, the run directory's ``config.toml``;
otherwise the built-in ``paper`` world with the default separations. Errors print one
``error: ...`` line and exit with code 2.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from gcs.cli.config_cmd import load_or_exit

if TYPE_CHECKING:
    from gcs.config import DeploymentConfig

__all__ = ["dashboard_cmd", "register"]

DEFAULT_ADDRESS = "127.0.0.1:7480"
DEFAULT_VIEWER = "viewer-dashboard"


def _fail(msg: str) -> typer.Exit:
    typer.echo(f"error: {msg}", err=True)
    return typer.Exit(2)


def parse_address(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[v6]:PORT`` too) as a host and a port in 0..65535, or ``ValueError``."""
    host, sep, port = text.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"--dashboard {text!r}: expected HOST:PORT, e.g. {DEFAULT_ADDRESS}")
    return host, int(port)


def _world(cfg: DeploymentConfig | None, replay: Path | None) -> dict[str, Any]:
    """What ``GET /scenario.json`` serves (module docstring)."""
    from gcs.config import ConfigError, load_config
    from gcs.core.params import SafetyConfig
    from gcs.dashboard.server import scenario_view
    from protocol.world import load_scenario

    if cfg is None and replay is not None and (replay / "config.toml").is_file():
        try:
            cfg = load_config(replay / "config.toml")
        except ConfigError as exc:
            typer.echo(f"warning: {exc}; the page shows the paper world", err=True)
    if cfg is not None:
        return scenario_view(cfg.scenario, cfg.safety.d1_m, cfg.safety.d2_m)
    safety = SafetyConfig()
    return scenario_view(load_scenario("paper"), safety.d1_m, safety.d2_m)


def dashboard_cmd(
    config: Annotated[Path | None, typer.Option(
        "--config", help="Deployment TOML file (fleet, Zenoh).")] = None,
    connect: Annotated[list[str] | None, typer.Option(
        "--connect", help="Zenoh endpoint of the router (repeatable) (default: the config's, or "
        "tcp/127.0.0.1:7447).")] = None,
    fleet: Annotated[str | None, typer.Option(
        "--fleet", help="Fleet name: serves radswarm/<fleet>/** (default: the config's, or "
        "default).")] = None,
    dashboard: Annotated[str, typer.Option(
        "--dashboard", help="HTTP address HOST:PORT to serve on.")] = DEFAULT_ADDRESS,
    credentials: Annotated[Path | None, typer.Option(
        "--credentials", help="Directory with ca.pem and the viewer's .pem/.key, for tls/ endpoints "
        "(default: beside the config's zenoh.ca).")] = None,
    viewer: Annotated[str, typer.Option(
        "--viewer", help="The viewer-<name> certificate to show on tls/.")] = DEFAULT_VIEWER,
    replay: Annotated[Path | None, typer.Option(
        "--replay", help="Serve this run directory's recorded zenoh.jsonl instead of a router "
        "(no Zenoh session).")] = None,
    speed: Annotated[float, typer.Option(
        "--speed", help="Replay pace, times the recorded one (the page can change it).")] = 1.0,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log debug messages.")] = False,
) -> None:
    """Serve the fleet's latest samples and live events over HTTP (read-only; the REST plugin's format)."""
    import asyncio
    import signal

    from gcs.dashboard.replay import MAX_SPEED, ReplayError, load_recording
    from gcs.dashboard.server import DashboardSettings, run_dashboard
    from protocol.credentials import CertError, check_node_credentials, node_files, validate_node_name
    from protocol.session import TlsFiles
    from protocol.topics import DEFAULT_ROUTER, FleetKeys

    cfg = load_or_exit(config) if config is not None else None
    recording = None
    if not 0 < speed <= MAX_SPEED:
        raise _fail(f"--speed {speed:g}: must be above 0 and at most {MAX_SPEED:g}")
    if replay is not None:
        if connect:
            raise _fail("--replay serves a recording: it connects to no router, drop --connect")
        try:
            recording = load_recording(replay, fleet)
        except ReplayError as exc:
            raise _fail(str(exc)) from None
        if recording.skipped:
            first = f" (first: {recording.warnings[0]})" if recording.warnings else ""
            typer.echo(f"warning: {recording.path}: {recording.skipped} line(s) skipped{first}", err=True)
    fleet_name = fleet or (recording.fleet if recording is not None else None) or (
        cfg.fleet if cfg is not None else "default")
    endpoints = list(connect or (cfg.zenoh.endpoints if cfg is not None else [DEFAULT_ROUTER]))
    try:
        FleetKeys(fleet_name)
        host, port = parse_address(dashboard)
    except ValueError as exc:
        raise _fail(str(exc)) from None
    tls = None
    if recording is None and any(ep.startswith(("tls/", "quic/")) for ep in endpoints):
        if credentials is None and cfg is not None and cfg.zenoh.ca is not None:
            credentials = Path(cfg.zenoh.ca).parent
        if credentials is None:
            raise _fail("a tls/ endpoint needs --credentials DIR with ca.pem and the viewer's certificate "
                        f"(gcs certs issue DIR {viewer})")
        try:
            if not validate_node_name(viewer).startswith("viewer-"):
                raise CertError(f"--viewer {viewer!r}: the dashboard is read-only, give a viewer-<name>")
            files = node_files(credentials, viewer)
            check_node_credentials(files)
        except CertError as exc:
            raise _fail(str(exc)) from None
        tls = TlsFiles(ca=str(files.ca), cert=str(files.cert), key=str(files.key))
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    settings = DashboardSettings(fleet=fleet_name, connect=tuple(endpoints), tls=tls, host=host, port=port,
                                 scenario=_world(cfg, replay), recording=recording, speed=speed)
    source = (f"replaying {recording.path} ({recording.duration:.1f} s, {len(recording.events)} samples) "
              f"at {speed:g}x") if recording is not None else f"from {', '.join(endpoints)}"

    def ready(address: tuple[str, int]) -> None:
        h = f"[{address[0]}]" if ":" in address[0] else address[0]
        typer.echo(f"dashboard: http://{h}:{address[1]}/ serving radswarm/{fleet_name}/** "
                   f"{source} (Ctrl-C stops)")

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        await run_dashboard(settings, stop, on_ready=ready)

    try:
        asyncio.run(main())
    except OSError as exc:  # the HTTP port is taken or the host is not ours
        raise _fail(f"cannot serve on {dashboard}: {exc.strerror or exc}") from None
    except ValueError as exc:  # an endpoint that does not parse
        raise _fail(str(exc)) from None
    typer.echo("dashboard: stopped")


def register(app: typer.Typer) -> None:
    """Add ``dashboard`` to the ``gcs`` command line."""
    app.command("dashboard")(dashboard_cmd)
