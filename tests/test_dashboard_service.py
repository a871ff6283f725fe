"""``gcs serve`` and ``gcs demo`` with the dashboard on: a child ``gcs dashboard`` beside the mission.

A real router, the real ``gcs serve`` (no vehicles answer: its Zenoh side is what is served), a
plain HTTP client on the event stream. A dashboard that cannot serve must not stop the mission,
and the child must never outlive its parent (docs/architecture.md, "Processes and packages").
"""

from __future__ import annotations

import json
import queue
import re
import signal
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from conftest import free_port, stop_process, wait_for
from ports import free_base
from test_dashboard import SseReader, get

from protocol.session import open_session, session_config
from protocol.topics import FleetKeys

BIN = Path(sys.executable).parent
ROOT = Path(__file__).resolve().parent.parent
KEYS = FleetKeys("default")  # configs/sim.toml's fleet, on a router of this test's own
TIMEOUT_S = 20.0


@pytest.fixture
def router(tmp_path: Path) -> Iterator[tuple[Path, str, zenoh.Session]]:
    """configs/sim.toml on free ports, its router, and a client session on it."""
    zenoh_ep = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    text = (ROOT / "configs" / "sim.toml").read_text()
    base = free_base(3)
    for k in range(3):
        text = text.replace(f"udpin:127.0.0.1:{14540 + k}", f"udpin:127.0.0.1:{base + k}")
    config = tmp_path / "sim.toml"
    config.write_text(text.replace("tcp/127.0.0.1:7447", zenoh_ep))
    with open_session(session_config("router", connect=(), listen=(zenoh_ep,))), \
            open_session(session_config("client", connect=(zenoh_ep,))) as client:
        yield config, zenoh_ep, client


def _serve(config: Path, log: Path, *args: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen([str(BIN / "gcs"), "serve", "--config", str(config), *args],
                            stdout=log.open("wb"), stderr=subprocess.STDOUT)


def _serving(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


def _logged(proc: subprocess.Popen[bytes], log: Path, pattern: str) -> re.Match[str] | None:
    assert proc.poll() is None, log.read_text()
    return re.search(pattern, log.read_text(), re.MULTILINE)


def test_serve_runs_the_dashboard_and_it_streams_the_fleet(router: tuple[Path, str, zenoh.Session],
                                                          tmp_path: Path) -> None:
    config, _, client = router
    port = free_port(socket.SOCK_STREAM)
    log, run_dir = tmp_path / "serve.log", tmp_path / "run"
    proc = _serve(config, log, "--out", str(run_dir), "--dashboard", f"127.0.0.1:{port}")
    try:
        wait_for(lambda: _logged(proc, log, rf"INFO gcs\.service\.dashboard_child: dashboard: "
                                            rf"http://127\.0\.0\.1:{port}/ serving radswarm/default/\*\*"),
                 TIMEOUT_S, 0.05, "the dashboard's URL in gcs serve's log")
        # The ground station's token reached the dashboard: the snapshot holds it.
        def token() -> bool:
            return any(s["key"] == KEYS.alive("gcs") for s in json.loads(get(port, f"/{KEYS.alive()}")[2]))

        wait_for(token, TIMEOUT_S, 0.05, "gcs serve's token in the dashboard's snapshot")
        # And the stream is live: what is published now arrives as an event.
        reader = SseReader(port, f"/{KEYS.prefix}/probe")
        try:
            assert reader.status.startswith("HTTP/1.1 200"), reader.status
            probe = client.declare_publisher(f"{KEYS.prefix}/probe", encoding=zenoh.Encoding.APPLICATION_JSON)

            def streamed() -> tuple[str, dict[str, Any]] | None:
                probe.put(b'{"probe": true}')
                try:
                    return reader.events.get(timeout=0.1)
                except queue.Empty:
                    return None

            kind, obj = wait_for(streamed, TIMEOUT_S, 0.0, "a live event")  # type: ignore[misc]
            assert kind == "PUT" and obj == {"key": f"{KEYS.prefix}/probe", "value": {"probe": True},
                                             "encoding": "application/json", "timestamp": obj["timestamp"]}
        finally:
            reader.close()
        assert "dashboard: http://" in (run_dir / "dashboard.log").read_text()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(TIMEOUT_S) == 0, log.read_text()[-3000:]
        # The child went with it.
        wait_for(lambda: not _serving(port), TIMEOUT_S, 0.05, "the dashboard to stop with gcs serve")
        assert "WARNING gcs.service.dashboard_child" not in log.read_text()
    finally:
        stop_process(proc, 15.0)


def test_a_taken_port_is_a_warning_and_the_mission_flies_on(router: tuple[Path, str, zenoh.Session],
                                                           tmp_path: Path) -> None:
    config, _, client = router
    log = tmp_path / "serve.log"
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        proc = _serve(config, log, "--dashboard", f"127.0.0.1:{port}")
        try:
            wait_for(lambda: _logged(proc, log, rf"WARNING gcs\.service\.dashboard_child: dashboard: not "
                                                rf"serving \(cannot serve on 127\.0\.0\.1:{port}: .*address "
                                                rf"already in use\); the mission flies on without it"),
                     TIMEOUT_S, 0.05, "gcs serve's warning of the taken port")

            def alive() -> bool:  # the ground station is up and on the fleet
                assert proc.poll() is None, log.read_text()
                return any(r.ok is not None and str(r.ok.key_expr) == KEYS.alive("gcs")
                           for r in client.liveliness().get(KEYS.alive(), timeout=2.0))

            wait_for(alive, TIMEOUT_S, 0.1, "gcs serve's liveliness token")
            proc.send_signal(signal.SIGINT)
            assert proc.wait(TIMEOUT_S) == 0, log.read_text()[-3000:]
        finally:
            stop_process(proc, 15.0)


def test_the_dashboard_does_not_outlive_a_killed_serve(router: tuple[Path, str, zenoh.Session],
                                                       tmp_path: Path) -> None:
    config, _, _ = router
    port = free_port(socket.SOCK_STREAM)
    log = tmp_path / "serve.log"
    proc = _serve(config, log, "--dashboard", f"127.0.0.1:{port}", "--foxglove", "0")
    try:
        def both() -> re.Match[str] | None:
            fox = _logged(proc, log, r"foxglove: ws://127\.0\.0\.1:(\d+)/ \(foxglove\.sdk\.v1\)")
            return fox if fox and _logged(proc, log, rf"dashboard: http://127\.0\.0\.1:{port}/") else None

        found = wait_for(both, TIMEOUT_S, 0.05, "both URLs in gcs serve's log")
        fox_port = int(found.group(1))  # type: ignore[union-attr]
        assert _serving(port) and _serving(fox_port)
        proc.kill()  # no clean-up of its own: the child sees its stdin close
        proc.wait()
        wait_for(lambda: not _serving(port) and not _serving(fox_port), TIMEOUT_S, 0.05,
                 "the dashboard to exit after its parent was killed")
    finally:
        stop_process(proc, 5.0)


def test_a_dashboard_waiting_for_its_router_goes_with_a_killed_serve(tmp_path: Path) -> None:
    # No router: the child's Zenoh session waits for one for ever, after its HTTP port is bound.
    text = (ROOT / "configs" / "sim.toml").read_text()
    base = free_base(3)
    for k in range(3):
        text = text.replace(f"udpin:127.0.0.1:{14540 + k}", f"udpin:127.0.0.1:{base + k}")
    config = tmp_path / "sim.toml"
    config.write_text(text.replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"))
    port = free_port(socket.SOCK_STREAM)
    log = tmp_path / "serve.log"
    proc = _serve(config, log, "--dashboard", f"127.0.0.1:{port}")
    try:
        wait_for(lambda: proc.poll() is None and _serving(port), TIMEOUT_S, 0.05, "the dashboard's port")
        proc.kill()
        proc.wait()
        wait_for(lambda: not _serving(port), TIMEOUT_S, 0.05, "the dashboard to exit without its router")
    finally:
        stop_process(proc, 5.0)


@pytest.mark.parametrize(("command", "args", "why"), [
    ("serve", ["--dashboard", "nonsense"], "--dashboard 'nonsense': expected HOST:PORT or off"),
    ("serve", ["--foxglove", "x:y"], "--foxglove 'x:y': expected PORT, HOST:PORT or off"),
    ("demo", ["--dashboard", "127.0.0.1:99999"], "--dashboard '127.0.0.1:99999': expected"),
])
def test_bad_dashboard_values_exit_2_before_anything_starts(tmp_path: Path, command: str, args: list[str],
                                                            why: str) -> None:
    out = subprocess.run([str(BIN / "gcs"), command, "--config", str(ROOT / "configs" / "sim.toml"),
                          "--out", str(tmp_path / "run"), *args], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out.stdout + out.stderr
    assert out.stderr.startswith("error: ") and why in out.stderr, out.stderr
    assert not (tmp_path / "run").exists()  # nothing was started or written
