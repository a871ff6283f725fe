"""Nodes reconnect when the Zenoh router comes back (docs/architecture.md, "Zenoh key space").

The router runs as its own process (as zenohd does in the field), ``sitl-sim``
(started before the router: start order does not matter) publishes the target
track through it, and a plain client subscriber in the test reads the track.
The router is killed (SIGKILL: no goodbye to the clients) and started again on
the same port; the *same* subscriber session and the *same* sitl-sim process
must receive and send samples again.
"""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pytest
import zenoh
from conftest import free_port, stop_process, wait_for

from protocol.session import open_session, session_config
from protocol.topics import FleetKeys

SITL = str(Path(sys.executable).with_name("sitl-sim"))

# The router process: a router-mode session from protocol.topics (what ``gcs demo``
# embeds), held open until SIGTERM/SIGINT. It prints one line once it listens.
_ROUTER = textwrap.dedent("""
    import signal, sys, threading
    from protocol.session import open_session, session_config
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with open_session(session_config("router", connect=(), listen=(sys.argv[1],))):
        print("router up", flush=True)
        stop.wait()
""")


def _start_router(endpoint: str, log: Path) -> subprocess.Popen[bytes]:
    """Start the router process and return once it listens on ``endpoint``."""
    with open(log, "wb") as out:
        proc = subprocess.Popen([sys.executable, "-c", _ROUTER, endpoint],
                                stdout=out, stderr=subprocess.STDOUT)
    wait_for(lambda: proc.poll() is not None or "router up" in log.read_text(),
             20, interval=0.02, what="the router process to listen")
    if proc.poll() is not None:
        pytest.fail("the router process exited:\n" + log.read_text()[-3000:])
    return proc


@pytest.mark.timeout(90)
def test_sitl_and_a_subscriber_reconnect_when_the_router_restarts(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    received = 0
    lock = threading.Lock()

    def on_track(_sample: zenoh.Sample) -> None:
        nonlocal received
        with lock:
            received += 1

    def count() -> int:
        with lock:
            return received

    procs: list[subprocess.Popen[bytes]] = []
    with open(tmp_path / "sitl.log", "wb") as sitl_log:
        try:
            # sitl-sim first: start order must not matter, a node waits for its router.
            sitl = subprocess.Popen(
                [SITL, "--vehicles", "1", "--zenoh", endpoint, "--base-port", str(free_port()),
                 "--gcs-port", str(free_port()), "--seed", "1"],
                stdout=sitl_log, stderr=subprocess.STDOUT)
            procs.append(sitl)
            procs.insert(0, _start_router(endpoint, tmp_path / "router-0.log"))
            with open_session(session_config("client", connect=(endpoint,))) as session:
                session.declare_subscriber(FleetKeys("default").target_track, on_track)

                def alive_and_above(n: int) -> bool:
                    if sitl.poll() is not None:
                        pytest.fail("sitl-sim exited:\n" + (tmp_path / "sitl.log").read_text()[-3000:])
                    return count() > n

                wait_for(lambda: alive_and_above(10), 30, interval=0.02, what="target-track samples")
                (first_router,) = session.info.routers_zid()

                procs[0].send_signal(signal.SIGKILL)
                procs[0].wait(10)
                # Samples published while the router is down are lost; anything counted after this
                # point (plus a margin for samples already in flight) came through the new router.
                before = count()
                procs[0] = _start_router(endpoint, tmp_path / "router-1.log")
                wait_for(lambda: alive_and_above(before + 10), 30, interval=0.02,
                         what="target-track samples through the restarted router")
                # The subscriber's session is attached to the new router (a new Zenoh id), and the
                # publisher is the same sitl-sim process, still running.
                routers = session.info.routers_zid()
                assert len(routers) == 1 and str(routers[0]) != str(first_router), (first_router, routers)
                assert sitl.poll() is None
        finally:
            for p in reversed(procs):
                stop_process(p, 5.0)
