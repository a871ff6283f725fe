"""Losing the Zenoh router mid-mission, end to end: loud at once, and no "not radioactive".

The router runs as a process of its own (as zenohd does in the field), with a real
``sitl-sim`` (three vehicles, a hot target) and a real ``gcs serve`` connected to it.
Once the team flies in formation the router is killed (SIGKILL: no goodbye), so the
count batches and the target track stop reaching ``gcs serve``. It must warn within 2 s
and fly on; with the detectors' data missing for longer than the data-gap tolerance the
mission must not end "not radioactive" but "inconclusive". The router comes back once
``gcs serve`` has decided; ``gcs serve`` must say so, and publish that decision through it.
The detection is not sequential, so nothing is decided before the deadline but a verdict on
the missing data.
"""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest
import zenoh
from conftest import free_port, stop_process, wait_for
from ports import free_base

from protocol.session import open_session, session_config
from protocol.topics import DecodeError, Detection, FleetKeys, VehicleState, decode

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
KEYS = FleetKeys("default")
SYSIDS = (1, 2, 3)
DEADLINE_S = 25.0
"""Above the earliest feasible deadline of configs/sim.toml's team, and past the router's loss."""
GAP_TOLERANCE_S = 2.0
"""``detection.max_data_gap_s``'s default: how long count data may be missing."""

# The router process: a router-mode session from protocol.session (what ``gcs demo``
# embeds), held open until killed. It prints "ready" once it listens.
_ROUTER = textwrap.dedent("""
    import sys, threading
    from protocol.session import open_session, session_config
    with open_session(session_config("router", connect=[], listen=[sys.argv[1]])):
        print("ready", flush=True)
        threading.Event().wait()
""")


def _start_router(endpoint: str, log: Path) -> subprocess.Popen[bytes]:
    """Start the router process and return once it listens on ``endpoint``."""
    with open(log, "wb") as out:
        proc = subprocess.Popen([sys.executable, "-c", _ROUTER, endpoint], stdout=out,
                                stderr=subprocess.STDOUT)
    wait_for(lambda: proc.poll() is not None or "ready" in log.read_text(), 20, interval=0.02,
             what="the router process to listen")
    if proc.poll() is not None:
        pytest.fail("the router process exited:\n" + log.read_text()[-3000:])
    return proc


def _config(tmp_path: Path, base: int, zenoh_ep: str) -> Path:
    text = (ROOT / "configs" / "sim.toml").read_text()
    for k in range(len(SYSIDS)):
        text = text.replace(f"udpin:127.0.0.1:{14540 + k}", f"udpin:127.0.0.1:{base + k}")
    text = text.replace("tcp/127.0.0.1:7447", zenoh_ep)
    text = text.replace('on_decision = "land"', 'on_decision = "hold"')
    text = text.replace("deadline_s = 50.0", f"deadline_s = {DEADLINE_S}")
    text = text.replace("sequential = true", "sequential = false")
    # The window opens at the team's first tick, as the loss is timed against it (not once the team
    # holds the formation it earned, some 10 s later).
    assert 'window_opens = "formation"' in text
    text = text.replace('window_opens = "formation"', 'window_opens = "team"')
    path = tmp_path / "router-loss.toml"
    path.write_text(text)
    return path


@pytest.mark.timeout(90)
def test_losing_the_router_mid_mission_is_loud_and_does_not_end_not_radioactive(tmp_path: Path) -> None:
    zenoh_ep = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    base = free_base(len(SYSIDS))
    config = _config(tmp_path, base, zenoh_ep)
    serve_log = tmp_path / "serve.log"
    reached: set[int] = set()
    detections: list[Detection] = []
    lock = threading.Lock()

    def on_state(sample: zenoh.Sample) -> None:
        s = decode(sample.payload.to_bytes(), VehicleState)
        if not isinstance(s, DecodeError) and s.in_formation:
            with lock:
                reached.add(s.sysid)

    def on_detection(sample: zenoh.Sample) -> None:
        d = decode(sample.payload.to_bytes(), Detection)
        if not isinstance(d, DecodeError):
            with lock:
                detections.append(d)

    def serve_text() -> str:
        return serve_log.read_text(errors="replace")

    procs: dict[str, subprocess.Popen[bytes]] = {}
    try:
        procs["router"] = _start_router(zenoh_ep, tmp_path / "router-0.log")
        with open(tmp_path / "sitl.log", "wb") as out:
            procs["sitl"] = subprocess.Popen(
                [str(BIN / "sitl-sim"), "--vehicles", str(len(SYSIDS)), "--base-port", str(base),
                 "--gcs-port", str(free_port()), "--zenoh", zenoh_ep, "--seed", "5"],
                stdout=out, stderr=subprocess.STDOUT)
        with open(serve_log, "wb") as out:
            procs["serve"] = subprocess.Popen([str(BIN / "gcs"), "serve", "--config", str(config)],
                                              stdout=out, stderr=subprocess.STDOUT)
        # The test's own session, a client like a dashboard: it rejoins the restarted router.
        with open_session(session_config("client", connect=(zenoh_ep,))) as session:
            session.declare_subscriber(KEYS.state("*"), on_state)
            session.declare_subscriber(KEYS.detection, on_detection)

            # Each member has reached its place in the formation (around a moving target they
            # are not all within a hand's breadth of it at every instant).
            def in_formation() -> bool:
                for name in ("sitl", "serve"):
                    if procs[name].poll() is not None:
                        pytest.fail(f"{name} exited early:\n" + serve_text()[-3000:])
                with lock:
                    return reached == set(SYSIDS)

            wait_for(in_formation, 45, interval=0.05, what="the team in formation")
            with lock:
                assert detections and detections[-1].decision == "pending", "decided before the loss"
                elapsed_at_kill = detections[-1].elapsed_s
            assert elapsed_at_kill + GAP_TOLERANCE_S < DEADLINE_S, "no time left before the deadline"

            procs["router"].send_signal(signal.SIGKILL)
            t_kill = time.monotonic()
            procs["router"].wait(10)
            wait_for(lambda: "WARNING gcs.service.loop: Zenoh router lost" in serve_text(), 5, interval=0.02,
                     what="gcs serve's warning of the router's loss")
            warned_after_s = time.monotonic() - t_kill
            assert warned_after_s <= 2.0, warned_after_s
            assert "no count batches or target track until it is back" in serve_text()

            # Down for longer than the data-gap tolerance, and until gcs serve has decided (on the
            # missing data, or at the deadline at the latest).
            wait_for(lambda: time.monotonic() - t_kill > GAP_TOLERANCE_S + 1.0
                     and "DECISION:" in serve_text(),
                     DEADLINE_S - elapsed_at_kill + 10, interval=0.1, what="gcs serve's decision")
            assert procs["serve"].poll() is None, "gcs serve stopped flying:\n" + serve_text()[-3000:]
            (decision_line,) = [ln for ln in serve_text().splitlines() if "DECISION:" in ln]
            assert "not_radioactive" not in decision_line, decision_line
            assert "DECISION: inconclusive" in decision_line, decision_line

            procs["router"] = _start_router(zenoh_ep, tmp_path / "router-1.log")
            wait_for(lambda: "Zenoh router back after" in serve_text(), 20, interval=0.05,
                     what="gcs serve's notice of the router's return")
            with lock:
                before = len(detections)

            def decided_through_the_new_router() -> bool:
                with lock:
                    return any(d.decision != "pending" for d in detections[before:])

            wait_for(decided_through_the_new_router, 20, interval=0.05,
                     what="the decision published through the restarted router")
            with lock:
                final = next(d for d in detections[before:] if d.decision != "pending")
            assert final.decision == "inconclusive", final
            # The station was told of the outage by the loop, not only short of batches.
            assert "data link down" in (final.reason or ""), final.reason
        stop_process(procs["serve"], 15.0)
        assert procs["serve"].returncode == 0, serve_text()[-3000:]
    finally:
        # gcs serve first: the vehicles it lands must still be there.
        for p in reversed(procs.values()):
            stop_process(p, 15.0)
