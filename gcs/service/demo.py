"""``gcs demo``: the embedded default. Router, simulator and ground station on one machine.

It makes the run's fleet credentials (a CA and a certificate per node, in ``<run>/certs``),
opens the Zenoh router with the fleet's access control (``gcs.service.router``), starts
``sitl-sim`` and ``gcs serve`` as separate processes on loopback, records every Zenoh sample
of the fleet, shows live progress, and when the ground station has decided and landed,
renders the run report. Everything a run produces lands in one directory (default
``runs/<timestamp>``).

The nodes speak mutual TLS on a ``tls/localhost`` port of their own; the config's plain
endpoint (``tcp/127.0.0.1:7447``) stays open for dashboards without credentials, which read
everything there and can publish nothing that reaches another node.

The dashboard (``dashboard``, default off here, on at ``127.0.0.1:7480`` from ``gcs demo``) is
``gcs dashboard`` as a child process (``gcs.service.dashboard_child``) on that plain endpoint.
It is started before the vehicles and the ground station, so that its start-up does not take
CPU from them, and the demo prints its URLs; if it cannot serve, the demo prints why and flies
on. The demo's ``gcs serve`` runs with ``--dashboard off``: one dashboard per demo.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import zenoh
from rich.console import Console
from rich.live import Live
from rich.table import Table

from gcs.config import DeploymentConfig, VehicleConfig, render_toml
from gcs.service.dashboard_child import DashboardChild, dashboard_args
from gcs.service.router import open_router
from protocol.access import router_config
from protocol.credentials import init_ca, issue, node_files
from protocol.mavlink import parse_endpoint
from protocol.session import TlsFiles, session_config
from protocol.topics import DecodeError, Detection, TargetTrack, VehicleState, decode

__all__ = ["DEFAULT_CONFIG", "DemoResult", "run_demo", "stop_process"]

DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "sim.toml"
"""``configs/sim.toml`` of the source tree: 3 SITL vehicles, the paper's parameters and world."""

WALL_LIMIT_S = 120.0
DASHBOARD_START_S = 20.0
"""How long the demo waits for its dashboard before it flies without having shown the URL."""
_OFF = "off"
# The demo's own recorder and progress display read through the router as a viewer like any
# dashboard: the router's access control denies its own in-process session too.
_VIEWER = "viewer-demo"


@dataclass(frozen=True)
class DemoResult:
    """How a demo ended: the decision (None if none was reached) and where the run was written."""

    out_dir: Path
    decision: str | None
    decided_at_s: float | None
    exit_code: int
    message: str


@dataclass
class _Progress:
    """What the live display shows, updated from Zenoh callbacks."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    states: dict[int, VehicleState] = field(default_factory=dict)
    detection: Detection | None = None
    track: TargetTrack | None = None

    def on_sample(self, sample: object) -> None:
        key = str(sample.key_expr)  # type: ignore[attr-defined]
        data = sample.payload.to_bytes()  # type: ignore[attr-defined]
        if key.endswith("/state"):
            st = decode(data, VehicleState)
            if not isinstance(st, DecodeError):
                with self.lock:
                    self.states[st.sysid] = st
        elif key.endswith("/detection"):
            det = decode(data, Detection)
            if not isinstance(det, DecodeError):
                with self.lock:
                    self.detection = det
        elif key.endswith("/target/track"):
            tr = decode(data, TargetTrack)
            if not isinstance(tr, DecodeError):
                with self.lock:
                    self.track = tr

    def phase(self) -> str:
        with self.lock:
            states = list(self.states.values())
            det = self.detection
        if det is not None and det.decision != "pending":
            if any(s.mode == "AUTO.LAND" for s in states):
                return f"decided ({det.decision}), landing"
            return f"decided ({det.decision})"
        if not states or not any(s.armed for s in states):
            return "starting"
        modes = {s.mode for s in states}
        if "AUTO.TAKEOFF" in modes:
            return "take-off"
        if states and all(s.in_formation for s in states if s.link_up):
            return "in formation"
        if "OFFBOARD" in modes:
            return "approach"
        return ", ".join(sorted(modes))

    def table(self, elapsed_s: float) -> Table:
        t = Table(title=f"radswarm demo  {elapsed_s:5.1f} s", expand=False)
        t.add_column("phase")
        t.add_column("distance to formation")
        t.add_column("LRT statistic / threshold")
        t.add_column("bounds PFA / PMD (at deadline)")
        t.add_column("time to deadline")
        with self.lock:
            states = list(self.states.values())
            det = self.detection
        gaps = [float(np.linalg.norm(np.subtract(s.pos_enu, s.goal_enu)))
                for s in states if s.goal_enu is not None and s.link_up]
        dist = f"{max(gaps):.2f} m (worst of {len(gaps)})" if gaps else "-"
        if det is None:
            lrt = bounds = left = "-"
        else:
            threshold = "-" if det.threshold is None else f"{det.threshold:.4g}"
            lrt = f"{det.statistic:8.3f} / {threshold}"
            at_t = "" if det.pmd_bound_projected is None else f" ({det.pmd_bound_projected:.1e})"
            bounds = f"{det.pfa_bound:.1e} / {det.pmd_bound:.1e}{at_t}"
            left = f"{max(det.deadline_s - det.elapsed_s, 0.0):5.1f} s"
        t.add_row(self.phase(), dist, lrt, bounds, left)
        return t


def _script(name: str) -> str:
    exe = Path(sys.executable).parent / name
    if not exe.exists():
        raise FileNotFoundError(f"{name} is not installed beside {sys.executable}; run `make demo`")
    return str(exe)


def _demo_config(cfg: DeploymentConfig, n_vehicles: int | None, out_dir: Path, tls_endpoint: str) -> Path:
    """The config the ground station flies: the given one, with N SITL vehicles if asked, over TLS."""
    if n_vehicles is not None and n_vehicles != len(cfg.vehicles):
        first = cfg.vehicles[0]
        base = parse_endpoint(first.endpoint)
        vehicles = [VehicleConfig(sysid=k + 1, endpoint=f"udpin:{base.host}:{base.port + k}",
                                  cross_section_m2=first.cross_section_m2) for k in range(n_vehicles)]
        cfg = msgspec.structs.replace(cfg, vehicles=vehicles)
    creds = node_files(out_dir / "certs", "gcs")
    zenoh = msgspec.structs.replace(cfg.zenoh, endpoints=[tls_endpoint], ca=str(creds.ca),
                                    cert=str(creds.cert), key=str(creds.key))
    path = out_dir / "config.toml"
    defaulted = cfg.defaulted - {"zenoh.endpoints", "zenoh.ca", "zenoh.cert", "zenoh.key"}
    path.write_text(render_toml(msgspec.structs.replace(cfg, zenoh=zenoh, defaulted=defaulted)))
    return path


def _credentials(out_dir: Path, fleet: str, sysids: list[int]) -> Path:
    """Make the run's fleet CA and certificates: router, ground station, tracker, each vehicle."""
    certs = out_dir / "certs"
    init_ca(certs, fleet=fleet, days=7)
    for node in ("router", "gcs", "tracker", _VIEWER, *(f"vehicle-{s}" for s in sysids)):
        issue(certs, node, days=7)
    return certs


def _free_tcp_port(host: str) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def stop_process(proc: subprocess.Popen[Any], grace_s: float = 5.0) -> None:
    """SIGINT a child process (a clean stop), and kill it if it has not exited after ``grace_s``."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(grace_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def run_demo(cfg: DeploymentConfig, *, out_dir: Path, cold: bool = False, n_vehicles: int | None = None,
             seed: int = 0, console: Console | None = None, live: bool = True, dashboard: str = _OFF,
             foxglove: str = _OFF) -> DemoResult:
    """Fly the scenario end to end; return how it ended. Never leaves a process behind.

    ``dashboard`` (``HOST:PORT``) and ``foxglove`` (``PORT`` or ``HOST:PORT``) are
    ``gcs dashboard``'s, already checked; ``off`` leaves that server out.
    """
    from gcs.report import render
    from gcs.service.recorder import Recorder

    console = console or Console()
    out_dir.mkdir(parents=True, exist_ok=True)
    n = n_vehicles or len(cfg.vehicles)
    sysids = list(range(1, n + 1)) if n_vehicles is not None else cfg.sysids
    router_ep = cfg.zenoh.endpoints[0]
    tls_ep = f"tls/localhost:{_free_tcp_port('127.0.0.1')}"
    certs = _credentials(out_dir, cfg.fleet, sysids)
    config_path = _demo_config(cfg, n_vehicles, out_dir, tls_ep)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    progress = _Progress()
    t_start = time.monotonic()
    router_files, viewer = node_files(certs, "router"), node_files(certs, _VIEWER)
    try:
        router = open_router(router_config(
            cfg.fleet, sysids, listen=[tls_ep.replace("localhost", "127.0.0.1"), router_ep],
            ca=str(router_files.ca), cert=str(router_files.cert), key=str(router_files.key),
            viewers=[_VIEWER], plain_interfaces=["lo"]))
    except Exception as exc:
        return DemoResult(out_dir, None, None, 1,
                          f"cannot open the Zenoh router on {router_ep}: {exc} (is another demo running?)")
    session = zenoh.open(session_config("client", connect=[tls_ep], tls=TlsFiles(
        ca=str(viewer.ca), cert=str(viewer.cert), key=str(viewer.key))))
    procs: list[subprocess.Popen[bytes]] = []
    servers = int(dashboard != _OFF) + int(foxglove != _OFF)
    child = DashboardChild(dashboard_args(dashboard=dashboard, foxglove=foxglove, config=config_path,
                                          connect=[router_ep]), servers, log_path=out_dir / "dashboard.log",
                           warn=False)
    try:
        if servers:
            child.start()
        with Recorder(session, cfg.fleet, out_dir):
            session.declare_subscriber(cfg.keys.everything, progress.on_sample)
            first = parse_endpoint(cfg.vehicles[0].endpoint).port - (cfg.vehicles[0].sysid - 1)
            sitl_cmd = [_script("sitl-sim"), "--vehicles", str(n), "--fleet", cfg.fleet,
                        "--base-port", str(first),
                        "--source-intensity", repr(cfg.detection.a),
                        "--background", repr(cfg.detection.beta_cps),
                        "--cross-section", repr(cfg.vehicles[0].cross_section_m2),
                        "--scenario", str(cfg.world.scenario), "--zenoh", tls_ep, "--zenoh-certs", str(certs),
                        "--seed", str(seed)]
            if cold:
                sitl_cmd.append("--cold")
            if servers:
                _show_dashboard(child, console)
            with open(out_dir / "sitl-sim.log", "wb") as sitl_log, \
                    open(out_dir / "gcs-serve.log", "wb") as gcs_log:
                procs.append(subprocess.Popen(sitl_cmd, stdout=sitl_log, stderr=subprocess.STDOUT, env=env))
                serve = subprocess.Popen([_script("gcs"), "serve", "--config", str(config_path),
                                          "--out", str(out_dir), "--dashboard", _OFF],
                                         stdout=gcs_log, stderr=subprocess.STDOUT, env=env)
                procs.append(serve)
                code = _watch(serve, procs[0], progress, console, t_start, live)
    finally:
        for p in reversed(procs):
            stop_process(p)
        child.stop()
        session.close()
        router.close()

    det = progress.detection
    decision = det.decision if det is not None and det.decision != "pending" else None
    if code != 0 or decision is None:
        why = {None: "no decision was reached"}.get(decision, "")
        return DemoResult(out_dir, decision, None, 1,
                          f"demo failed: gcs serve exited with {code}; {why}; logs in {out_dir}")
    render(out_dir, cfg.scenario, cfg.safety.d1_m, cfg.safety.d2_m, fleet=cfg.fleet,
           extra={"cold": cold, "seed": seed, "wall_time_s": round(time.monotonic() - t_start, 2)})
    assert det is not None
    # The bound that qualifies a decision is the one on its own error: a false alarm for
    # "radioactive", a missed detection for "not radioactive".
    if decision == "inconclusive":
        return DemoResult(out_dir, decision, det.decided_at_s, 0,
                          f"inconclusive at t = {det.decided_at_s:.1f} s: {det.reason or 'no guarantee'}; "
                          f"run written to {out_dir}")
    if decision == "radioactive":
        word, bound = "RADIOACTIVE", f"probability of false alarm <= {det.pfa_bound:.1e}"
    else:
        word, bound = "NOT radioactive", f"probability of missed detection <= {det.pmd_bound:.1e}"
    return DemoResult(
        out_dir, decision, det.decided_at_s, 0,
        f"decided: target is {word} at t = {det.decided_at_s:.1f} s ({bound}); run written to {out_dir}",
    )


def _show_dashboard(child: DashboardChild, console: Console) -> None:
    """Print the dashboard's URLs once it serves, or why it does not (the mission flies on either way)."""
    if child.wait_ready(DASHBOARD_START_S):
        for name, url in child.urls.items():
            extra = " (foxglove.sdk.v1)" if name == "foxglove" else ""
            console.print(f"{name}: {url}{extra}", markup=False, highlight=False, soft_wrap=True)
    elif child.error is not None:
        console.print(f"warning: no dashboard: {child.error}; the mission flies on without it",
                      markup=False, highlight=False, soft_wrap=True)
    else:
        console.print(f"warning: the dashboard has not started within {DASHBOARD_START_S:.0f} s; the "
                      "mission flies on", markup=False, highlight=False, soft_wrap=True)
    child.warn = True  # from here on, a dashboard that dies is logged


def _watch(serve: subprocess.Popen[bytes], sitl: subprocess.Popen[bytes], progress: _Progress,
           console: Console, t_start: float, live: bool) -> int:
    """Show progress until ``gcs serve`` exits; stop everything at the wall limit."""
    def running() -> bool:
        return serve.poll() is None and sitl.poll() is None and time.monotonic() - t_start < WALL_LIMIT_S

    if live and console.is_terminal:
        with Live(progress.table(0.0), console=console, refresh_per_second=4) as view:
            while running():
                view.update(progress.table(time.monotonic() - t_start))
                serve_wait(serve, 0.25)
    else:
        last = ""
        while running():
            line = progress.phase()
            if line != last:
                console.print(f"[{time.monotonic() - t_start:5.1f} s] {line}")
                last = line
            serve_wait(serve, 0.25)
    if serve.poll() is None:
        why = "sitl-sim exited" if sitl.poll() is not None else f"wall limit {WALL_LIMIT_S:.0f} s reached"
        console.print(f"stopping: {why}")
        return 1
    return serve.returncode


def serve_wait(proc: subprocess.Popen[bytes], timeout: float) -> None:
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout)
