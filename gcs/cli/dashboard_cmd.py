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

``--foxglove PORT`` (or ``HOST:PORT``, on 127.0.0.1 by default) serves the same traffic over the
Foxglove WebSocket protocol as well (``gcs.dashboard.foxglove_ws``), with the config's scenario
for the obstacles; ``--dashboard off`` leaves the HTTP server out.

``gcs demo`` and ``gcs serve`` run this command as their child (``gcs.service.dashboard_child``) with two
hidden options: ``--exit-with-stdin`` (stop when stdin closes, so the child never outlives its
parent, even one killed) and ``--nice N`` (lower its priority, and leave a real-time policy
inherited from the parent).
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from gcs.cli.config_cmd import load_or_exit

if TYPE_CHECKING:
    from gcs.config import DeploymentConfig

__all__ = ["DEFAULT_ADDRESS", "DEFAULT_VIEWER", "OFF", "dashboard_cmd", "parse_address", "parse_foxglove",
           "register"]

DEFAULT_ADDRESS = "127.0.0.1:7480"
DEFAULT_VIEWER = "viewer-dashboard"
OFF = "off"
"""The value of ``--dashboard`` and ``--foxglove`` that turns the server off."""


def _fail(msg: str) -> typer.Exit:
    typer.echo(f"error: {msg}", err=True)
    return typer.Exit(2)


def parse_address(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[v6]:PORT`` too) as a host and a port in 0..65535, or ``ValueError``."""
    host, sep, port = text.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"--dashboard {text!r}: expected HOST:PORT or {OFF}, e.g. {DEFAULT_ADDRESS}")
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


def parse_foxglove(text: str) -> tuple[str, int] | None:
    """``PORT`` (on 127.0.0.1) or ``HOST:PORT`` as a host and a port in 0..65535, None for ``off``.

    Raises
    ------
    ValueError
        Anything else, saying what is expected.
    """
    if text == OFF:
        return None
    host, sep, port = text.rpartition(":")
    host = host.strip("[]") if sep else "127.0.0.1"
    if not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"--foxglove {text!r}: expected PORT, HOST:PORT or {OFF}, e.g. 8765")
    return host, int(port)


def _url(scheme: str, address: tuple[str, int]) -> str:
    h = f"[{address[0]}]" if ":" in address[0] else address[0]
    return f"{scheme}://{h}:{address[1]}/"


def _lower_priority(nice: int) -> None:
    """Add ``nice`` to this process's niceness and leave SCHED_FIFO or SCHED_RR for SCHED_OTHER."""
    if hasattr(os, "nice"):
        os.nice(nice)
    if hasattr(os, "sched_getscheduler") and os.sched_getscheduler(0) & ~getattr(
            os, "SCHED_RESET_ON_FORK", 0) in (os.SCHED_FIFO, os.SCHED_RR):
        try:  # lowering needs no privilege
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError as exc:
            logging.getLogger(__name__).warning("dashboard: stays real-time: %s", exc.strerror)


_STDIN_GRACE_S = 10.0
"""How long a child whose stdin has closed may take to stop cleanly before it exits at once."""


def _watch_stdin(loop: Any, stop: Any) -> None:
    """Set ``stop`` (on ``loop``) once stdin reaches its end: the parent has closed it or died.

    If the process has not ended ``_STDIN_GRACE_S`` later (a Zenoh session still opening, which
    waits for its router for ever), it exits at once: a child never outlives its parent.
    """
    import sys
    import time

    def run() -> None:
        while sys.stdin.buffer.read(4096):
            pass
        with contextlib.suppress(RuntimeError):  # the loop has closed: the process is ending anyway
            loop.call_soon_threadsafe(stop.set)
        time.sleep(_STDIN_GRACE_S)
        os._exit(0)

    threading.Thread(target=run, name="stdin-watch", daemon=True).start()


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
        "--dashboard", help=f"HTTP address HOST:PORT to serve on, or {OFF}.")] = DEFAULT_ADDRESS,
    foxglove: Annotated[str, typer.Option(
        "--foxglove", help="Serve over the Foxglove WebSocket protocol too, on PORT (127.0.0.1) or "
        f"HOST:PORT; {OFF}: not.")] = OFF,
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
    exit_with_stdin: Annotated[bool, typer.Option("--exit-with-stdin", hidden=True)] = False,
    nice: Annotated[int, typer.Option("--nice", hidden=True, min=0, max=19)] = 0,
) -> None:
    """Serve the fleet's latest samples and live events over HTTP (read-only; the REST plugin's format).

    With --foxglove, over the Foxglove WebSocket protocol too.
    """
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
        http = None if dashboard == OFF else parse_address(dashboard)
        fox = parse_foxglove(foxglove)
    except ValueError as exc:
        raise _fail(str(exc)) from None
    if http is None and fox is None:
        raise _fail(f"--dashboard {OFF} and --foxglove {OFF}: nothing to serve")
    if recording is not None and (fox is not None or http is None):
        raise _fail("--replay serves the recording to the page: it takes --dashboard HOST:PORT, "
                    "not --foxglove (open the run's telemetry.mcap in Foxglove)")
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
    if nice:
        _lower_priority(nice)
    source = (f"replaying {recording.path} ({recording.duration:.1f} s, {len(recording.events)} samples) "
              f"at {speed:g}x") if recording is not None else f"from {', '.join(endpoints)}"
    source = f"radswarm/{fleet_name}/** {source}"

    def ready(address: tuple[str, int]) -> None:
        typer.echo(f"dashboard: {_url('http', address)} serving {source} (Ctrl-C stops)")

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        if exit_with_stdin:
            _watch_stdin(loop, stop)
        bridge = None
        try:
            if fox is not None:
                from gcs.dashboard.foxglove_ws import SUBPROTOCOL, FoxgloveBridge, FoxgloveSettings

                bridge = FoxgloveBridge(FoxgloveSettings(
                    fleet=fleet_name, connect=tuple(endpoints), tls=tls, host=fox[0], port=fox[1],
                    scenario=cfg.scenario if cfg is not None else None))
                try:
                    address = await asyncio.to_thread(bridge.start)
                except OSError as exc:
                    raise _fail(f"cannot serve Foxglove on {foxglove}: {exc}") from None
                typer.echo(f"foxglove: {_url('ws', address)} ({SUBPROTOCOL}) serving {source}")
            if http is not None:
                settings = DashboardSettings(fleet=fleet_name, connect=tuple(endpoints), tls=tls,
                                             host=http[0], port=http[1], scenario=_world(cfg, replay),
                                             recording=recording, speed=speed)
                await run_dashboard(settings, stop, on_ready=ready)
            else:
                await stop.wait()
        finally:
            if bridge is not None:
                await asyncio.to_thread(bridge.stop)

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
