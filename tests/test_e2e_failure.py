"""A failure injected into one vehicle of a flying team, end to end: one ``sitl-sim`` per vehicle,
``gcs serve`` on configs/sim.toml, real Zenoh, MAV_CMD_INJECT_FAILURE from pymavlink.

Once the team of three holds its formation, the test stops a motor of vehicle 3 through that
vehicle's GCS link (the link ``gcs serve`` does not use), with ``COM_ACT_FAIL_ACT`` set to
terminate: PX4's failure detector sees the ESC go silent, and 0.3 s later the flight is
terminated (HEARTBEAT ``MAV_STATE_FLIGHT_TERMINATION``) and the vehicle falls. The station must
drop it (its published state says why), re-plan the formation for the other two, keep d1 and
d2 for them and still decide. The source is hot and four times the paper's, so the decision
comes soon after the two hold their formation; what the test measured is printed (a
``FAILURE-E2E`` line) and kept in docs/benchmarks.md ("Failure injection").
"""

from __future__ import annotations

import math
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from conftest import free_port, stop_process, wait_for
from ports import free_base

from protocol.mavlink import connect, decode_heartbeat, mavlink
from protocol.session import open_session, session_config
from protocol.topics import DecodeError, Detection, Formation, TargetTrack, VehicleState, decode
from sitl_sim.params import decode_wire

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
M = mavlink
SOURCE_A = 6.8e4  # four times the paper's: the sequential rule decides within the window's first seconds
FAILED = 3
D1_M, D2_M = 1.5, 0.5


def _config(tmp_path: Path, base: int, zenoh_ep: str) -> Path:
    text = (ROOT / "configs" / "sim.toml").read_text()
    for k in range(3):
        text = text.replace(f"udpin:127.0.0.1:{14540 + k}", f"udpin:127.0.0.1:{base + k}")
    text = text.replace("tcp/127.0.0.1:7447", zenoh_ep)
    assert "a = 1.7e4" in text and f"d1_m = {D1_M}" in text and f"d2_m = {D2_M}" in text
    text = text.replace("a = 1.7e4", f"a = {SOURCE_A:g}")
    path = tmp_path / "failure.toml"
    path.write_text(text)
    return path


class Telemetry:
    """The vehicles' GCS links, read on a thread: positions by receive time, the failed one's answers.

    Every vehicle sends the same telemetry on its GCS link as on the offboard link ``gcs serve``
    reads (the rates it asked for included), so positions arrive here at 50 Hz, stamped with the
    host's clock on receipt (loopback: no delay worth counting).
    """

    def __init__(self, shared_port: int, failed_port: int) -> None:
        self.shared = connect(f"udpin:127.0.0.1:{shared_port}")
        self.failed = connect(f"udpin:127.0.0.1:{failed_port}")
        self.lock = threading.Lock()
        self.pos: dict[int, list[tuple[float, float, float, float]]] = {1: [], 2: [], 3: []}
        self.acks: list[Any] = []
        self.params: dict[str, float] = {}
        self.texts: list[str] = []
        self.states: list[tuple[float, int]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="gcs-links", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            for conn in (self.shared, self.failed):
                while (m := conn.recv_match(blocking=False)) is not None:
                    self._take(m, time.time())
            self._stop.wait(0.002)

    def _take(self, m: Any, now: float) -> None:
        kind, sysid = m.get_type(), m.get_srcSystem()
        with self.lock:
            if kind == "LOCAL_POSITION_NED" and sysid in self.pos:
                self.pos[sysid].append((now, m.y, m.x, -m.z))  # NED to ENU
            elif sysid != FAILED:
                return
            elif kind == "COMMAND_ACK":
                self.acks.append(m)
            elif kind == "PARAM_VALUE":
                self.params[m.param_id] = decode_wire(m.param_value, m.param_type)
            elif kind == "STATUSTEXT":
                self.texts.append(m.text)
            elif kind == "HEARTBEAT" and m.get_srcComponent() == 1:
                self.states.append((now, decode_heartbeat(m).system_status))

    def set_param(self, name: str, value: float) -> None:
        self.failed.mav.param_set_send(FAILED, 1, name.encode(), value, M.MAV_PARAM_TYPE_REAL32)
        wait_for(lambda: self._param(name) == value, 5, what=f"{name} = {value}")

    def _param(self, name: str) -> float | None:
        with self.lock:
            return self.params.get(name)

    def inject(self, unit: int, ftype: int, instance: int) -> int:
        self.failed.mav.command_long_send(FAILED, 1, M.MAV_CMD_INJECT_FAILURE, 0, unit, ftype, instance,
                                          math.nan, math.nan, math.nan, math.nan)

        def ack() -> Any:
            with self.lock:
                return next((a for a in self.acks if a.command == M.MAV_CMD_INJECT_FAILURE), None)

        return int(wait_for(ack, 5, what="the INJECT_FAILURE answer").result)  # type: ignore[attr-defined]

    def track(self, sysid: int) -> np.ndarray:
        with self.lock:
            return np.array(self.pos[sysid])

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.shared.close()
        self.failed.close()


def _at(samples: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Positions (k, 3) of ``samples`` (n, 4: time, x, y, z) at times ``t`` (k,), linearly between samples."""
    return np.stack([np.interp(t, samples[:, 0], samples[:, i]) for i in (1, 2, 3)], axis=1)


@pytest.mark.timeout(180)
def test_a_vehicle_terminated_by_an_injected_motor_failure_is_dropped_and_the_rest_decide(
        tmp_path: Path) -> None:
    zenoh_ep = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    base = free_base(3)
    config = _config(tmp_path, base, zenoh_ep)
    shared_gcs, failed_gcs = free_port(), free_port()
    lock = threading.Lock()
    formations: list[tuple[float, Formation]] = []
    detections: list[Detection] = []
    states: list[tuple[float, VehicleState]] = []
    tracks: list[TargetTrack] = []

    def keep(kind: Any, sink: list[Any], stamped: bool) -> Any:
        def on_sample(sample: zenoh.Sample) -> None:
            p = decode(sample.payload.to_bytes(), kind)
            if not isinstance(p, DecodeError):
                with lock:
                    sink.append((time.monotonic(), p) if stamped else p)
        return on_sample

    procs: dict[str, subprocess.Popen[bytes]] = {}
    tel = Telemetry(shared_gcs, failed_gcs)
    epoch = f"{time.time():.3f}"
    try:
        with open_session(session_config("router", connect=(), listen=(zenoh_ep,))) as router:
            router.declare_subscriber("radswarm/default/formation", keep(Formation, formations, True))
            router.declare_subscriber("radswarm/default/detection", keep(Detection, detections, False))
            router.declare_subscriber("radswarm/default/vehicle/*/state", keep(VehicleState, states, True))
            router.declare_subscriber("radswarm/default/target/track", keep(TargetTrack, tracks, False))
            for k in (1, 2, 3):
                log = open(tmp_path / f"sitl-{k}.log", "wb")  # noqa: SIM115 - closed with the process
                procs[f"sitl{k}"] = subprocess.Popen(
                    [str(BIN / "sitl-sim"), "--vehicles", "1", "--sysid", str(k), "--base-port", str(base),
                     "--gcs-port", str(failed_gcs if k == FAILED else shared_gcs), "--zenoh", zenoh_ep,
                     "--target-epoch", epoch, "--source-intensity", repr(SOURCE_A)],
                    stdout=log, stderr=subprocess.STDOUT)
            serve_log = open(tmp_path / "serve.log", "wb")  # noqa: SIM115
            procs["serve"] = subprocess.Popen(
                [str(BIN / "gcs"), "serve", "--config", str(config), "--dashboard", "off"], stdout=serve_log,
                stderr=subprocess.STDOUT)

            def team_of(n: int) -> bool:
                if procs["serve"].poll() is not None:
                    pytest.fail("gcs serve exited early:\n" + (tmp_path / "serve.log").read_text()[-3000:])
                with lock:
                    return any(len(f.sysids) == n for _, f in formations[-5:])

            # Armed for it before the flight: PX4's SYS_FAILURE_EN, and terminate on a motor failure.
            wait_for(lambda: tel.states, 30, what="vehicle 3's heartbeat on its GCS link")
            tel.set_param("SYS_FAILURE_EN", 1.0)
            tel.set_param("COM_ACT_FAIL_ACT", 4.0)
            wait_for(lambda: team_of(3), 60, interval=0.05, what="a formation of 3")
            with lock:
                assert not detections or detections[-1].decision == "pending", "decided before the failure"
            assert tel.inject(M.FAILURE_UNIT_SYSTEM_MOTOR, M.FAILURE_TYPE_OFF, 1) == M.MAV_RESULT_ACCEPTED
            t_inject = time.monotonic()

            def dropped() -> float | None:
                with lock:
                    return next((t for t, s in states if t > t_inject and s.sysid == FAILED
                                 and s.failure == "flight_termination"), None)

            def replanned() -> float | None:
                with lock:
                    return next((t for t, f in formations if t > t_inject and f.sysids == [1, 2]), None)

            t_drop = float(wait_for(dropped, 5, interval=0.02, what="vehicle 3 published as terminated"))
            t_replan = float(wait_for(replanned, 5, interval=0.02, what="the formation re-planned for 2"))

            def decided() -> Detection | None:
                with lock:
                    return detections[-1] if detections and detections[-1].decision != "pending" else None

            decision = wait_for(decided, 90, interval=0.1, what="a decision with the other two")
            t_decided = time.monotonic()
    finally:
        for p in procs.values():
            stop_process(p, 15.0)
        tel.close()

    assert isinstance(decision, Detection) and decision.decision == "radioactive"
    assert any(s == M.MAV_STATE_FLIGHT_TERMINATION for _, s in tel.states)
    assert any("Motor failure detected" in t for t in tel.texts)
    # The team's separations from the re-plan to the decision (d2 to the target on the ground).
    t_lo = time.time() - (time.monotonic() - t_replan)
    t_hi = time.time() - (time.monotonic() - t_decided)
    one, two, three = tel.track(1), tel.track(2), tel.track(3)
    t = one[(one[:, 0] >= t_lo) & (one[:, 0] <= t_hi), 0]
    assert len(t) > 50
    p1, p2 = _at(one, t), _at(two, t)
    target = np.array([(tr.t, *tr.pos_enu) for tr in tracks])
    pt = _at(target, t)
    min_d1 = float(np.min(np.linalg.norm(p1 - p2, axis=1)))
    min_d2 = float(min(np.min(np.linalg.norm(p1 - pt, axis=1)), np.min(np.linalg.norm(p2 - pt, axis=1))))
    fell = float(three[three[:, 0] <= t_lo + 5.0, 3].min()) if len(three) else math.nan
    print(f"FAILURE-E2E inject->drop {t_drop - t_inject:.2f} s, inject->replan {t_replan - t_inject:.2f} s, "
          f"decided {decision.decision} {t_decided - t_inject:.1f} s after the failure "
          f"(window {decision.elapsed_s:.1f} s), min inter-vehicle {min_d1:.3f} m, min vehicle-target "
          f"{min_d2:.3f} m, vehicle 3 down to {fell:.2f} m")
    # PX4 says it in its 1 Hz HEARTBEAT, 0.3 s after the ESC went silent; the states go out at 10 Hz.
    assert t_drop - t_inject < 2.0 and t_replan - t_inject < 2.0
    assert min_d1 >= D1_M and min_d2 >= D2_M, (min_d1, min_d2)
    serve_text = (tmp_path / "serve.log").read_text()
    assert "vehicle 3: reports flight termination (MAV_STATE_FLIGHT_TERMINATION" in serve_text
    assert "team is now [1, 2]" in serve_text
