"""Vehicle loss, end to end: one ``sitl-sim`` process per vehicle, one is killed mid-run.

The ground station must drop the lost vehicle from the formation, re-plan with
the rest within 1 s of declaring the link lost, take the vehicle back when it
returns, and still decide. The target is cold, so the decision waits for the
deadline and leaves time for the return.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
from conftest import free_port, stop_process, wait_for
from ports import free_base

from protocol.session import open_session, session_config
from protocol.topics import DecodeError, Detection, Formation, decode

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
LINK_LOSS_S = 1.5


def _config(tmp_path: Path, base: int, zenoh_ep: str) -> Path:
    text = (ROOT / "configs" / "sim.toml").read_text()
    for k in range(3):
        text = text.replace(f"udpin:127.0.0.1:{14540 + k}", f"udpin:127.0.0.1:{base + k}")
    text = text.replace("tcp/127.0.0.1:7447", zenoh_ep)
    text = text.replace("link_loss_s = 3.5", f"link_loss_s = {LINK_LOSS_S}")
    # Long enough for the loss, the re-plan and the rejoin (about 25 s of the window), short
    # enough to keep the suite's time.
    assert "deadline_s = 50.0" in text
    text = text.replace("deadline_s = 50.0", "deadline_s = 40.0")
    path = tmp_path / "loss.toml"
    path.write_text(text)
    return path


@pytest.mark.timeout(240)
def test_killing_a_vehicle_replans_with_the_rest_and_still_decides(tmp_path: Path) -> None:
    zenoh_ep = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    base = free_base(3)
    config = _config(tmp_path, base, zenoh_ep)
    formations: list[tuple[float, Formation]] = []
    detections: list[Detection] = []
    lock = threading.Lock()

    def on_formation(sample: zenoh.Sample) -> None:
        f = decode(sample.payload.to_bytes(), Formation)
        if not isinstance(f, DecodeError):
            with lock:
                formations.append((time.monotonic(), f))

    def on_detection(sample: zenoh.Sample) -> None:
        d = decode(sample.payload.to_bytes(), Detection)
        if not isinstance(d, DecodeError):
            with lock:
                detections.append(d)

    procs: dict[str, subprocess.Popen[bytes]] = {}
    epoch = f"{time.time():.3f}"
    with open_session(session_config("router", connect=(), listen=(zenoh_ep,))) as router:
        router.declare_subscriber("radswarm/default/formation", on_formation)
        router.declare_subscriber("radswarm/default/detection", on_detection)
        try:
            def start_vehicle(k: int, attempt: int = 0) -> None:
                log = open(tmp_path / f"sitl-{k}-{attempt}.log", "wb")  # noqa: SIM115 - closed with the process
                procs[f"sitl{k}"] = subprocess.Popen(
                    [str(BIN / "sitl-sim"), "--vehicles", "1", "--sysid", str(k), "--base-port", str(base),
                     "--gcs-port", str(free_port()), "--zenoh", zenoh_ep, "--target-epoch", epoch, "--cold"],
                    stdout=log, stderr=subprocess.STDOUT)

            for k in (1, 2, 3):
                start_vehicle(k)
            serve_log = open(tmp_path / "serve.log", "wb")  # noqa: SIM115
            procs["serve"] = subprocess.Popen([str(BIN / "gcs"), "serve", "--config", str(config)],
                                              stdout=serve_log, stderr=subprocess.STDOUT)

            def team_of(n: int) -> bool:
                if procs["serve"].poll() is not None:
                    pytest.fail("gcs serve exited early:\n" + (tmp_path / "serve.log").read_text()[-3000:])
                with lock:
                    return any(len(f.sysids) == n for _, f in formations[-5:])

            wait_for(lambda: team_of(3), 60, interval=0.05, what="a formation of 3")
            t_formed = time.monotonic()
            wait_for(lambda: time.monotonic() - t_formed > 5.0, 10, what="5 s of formation flight")
            with lock:
                assert not detections or detections[-1].decision == "pending", \
                    "decided before the loss: nothing left to show"
            os.kill(procs["sitl3"].pid, signal.SIGKILL)
            t_kill = time.monotonic()
            wait_for(lambda: team_of(2), LINK_LOSS_S + 5, interval=0.02,
                     what="the formation re-planned for 2")
            with lock:
                t_replan = next(t for t, f in formations if t > t_kill and f.sysids == [1, 2])
            assert t_replan - t_kill <= LINK_LOSS_S + 1.0, (t_replan - t_kill)

            # The vehicle comes back (on the ground at its spawn point): it is brought up again
            # and rejoins the formation.
            start_vehicle(3, attempt=1)
            t_back = time.monotonic()
            wait_for(lambda: team_of(3) and any(t > t_back and len(f.sysids) == 3 for t, f in formations),
                     40, interval=0.1, what="vehicle 3 back in the formation")
            with lock:
                assert not detections or detections[-1].decision == "pending", "decided before the rejoin"

            def decided() -> bool:
                with lock:
                    return bool(detections) and detections[-1].decision != "pending"

            wait_for(decided, 120, interval=0.2, what="a decision with the remaining vehicles")
            assert procs["serve"].wait(60) == 0
        finally:
            for p in procs.values():
                stop_process(p, 15.0)
    serve_text = (tmp_path / "serve.log").read_text()
    assert "vehicle 3: link lost" in serve_text
    assert "team is now [1, 2]" in serve_text
