"""A failure injected into one vehicle of a flying team, end to end: one ``sitl-sim`` per vehicle,
``gcs serve`` on configs/sim.toml, real Zenoh, MAV_CMD_INJECT_FAILURE from pymavlink.

Once the team of three holds its formation, the test stops a motor of vehicle 3 through that
vehicle's GCS link (the link ``gcs serve`` does not use), with ``COM_ACT_FAIL_ACT`` set to
terminate: PX4's failure detector sees the ESC go silent, and 0.3 s later the flight is
terminated (HEARTBEAT ``MAV_STATE_FLIGHT_TERMINATION``) and the vehicle falls. The station must
drop it (its published state says why), re-plan the formation for the other two, keep d1 and
d2 for them and still decide. The source is hot and four times the paper's, so the decision
comes soon after the two hold their formation. The closest approaches of the two, from the re-plan
to the decision, come from the run directory (``gcs serve --out``: tlogs, and the Zenoh recording)
as ``gcs report`` computes them (positions on their senders' clocks); what the test measured is
printed (a ``FAILURE-E2E`` line) and kept in docs/benchmarks.md ("Failure injection").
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

from gcs.report.load import load_run
from gcs.report.summary import run_geometry
from gcs.service.recorder import Recorder
from protocol.mavlink import connect, decode_heartbeat, mavlink
from protocol.session import open_session, session_config
from protocol.topics import DecodeError, Detection, Formation, VehicleState, decode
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
    # The window opens 10 s after the team's first tick at the latest: some 8 s after the failure,
    # which comes as soon as the team of three is up; the two decide within seconds of it.
    assert "max_approach_s = 30.0" in text
    text = text.replace("max_approach_s = 30.0", "max_approach_s = 10.0")
    path = tmp_path / "failure.toml"
    path.write_text(text)
    return path


class GcsLink:
    """The failed vehicle's GCS link (the one ``gcs serve`` does not use), read on a thread of its own."""

    def __init__(self, port: int) -> None:
        self.failed = connect(f"udpin:127.0.0.1:{port}")
        self.lock = threading.Lock()
        self.acks: list[Any] = []
        self.params: dict[str, float] = {}
        self.texts: list[str] = []
        self.states: list[tuple[float, int]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="gcs-links", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            m = self.failed.recv_match(blocking=True, timeout=0.05)
            if m is not None and m.get_srcSystem() == FAILED:
                self._take(m, time.time())

    def _take(self, m: Any, now: float) -> None:
        kind = m.get_type()
        with self.lock:
            if kind == "COMMAND_ACK":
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

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.failed.close()


@pytest.mark.timeout(180)
def test_a_vehicle_terminated_by_an_injected_motor_failure_is_dropped_and_the_rest_decide(
        tmp_path: Path) -> None:
    zenoh_ep = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    base = free_base(3)
    config = _config(tmp_path, base, zenoh_ep)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    failed_gcs = free_port()
    lock = threading.Lock()
    # Unix receive times: the run directory's clock.
    formations: list[tuple[float, Formation]] = []
    detections: list[tuple[float, Detection]] = []
    states: list[tuple[float, VehicleState]] = []

    def keep(kind: Any, sink: list[Any]) -> Any:
        def on_sample(sample: zenoh.Sample) -> None:
            p = decode(sample.payload.to_bytes(), kind)
            if not isinstance(p, DecodeError):
                with lock:
                    sink.append((time.time(), p))
        return on_sample

    procs: dict[str, subprocess.Popen[bytes]] = {}
    link = GcsLink(failed_gcs)
    epoch = f"{time.time():.3f}"
    try:
        with open_session(session_config("router", connect=(), listen=(zenoh_ep,))) as router, \
                Recorder(router, "default", run_dir):
            router.declare_subscriber("radswarm/default/formation", keep(Formation, formations))
            router.declare_subscriber("radswarm/default/detection", keep(Detection, detections))
            router.declare_subscriber("radswarm/default/vehicle/*/state", keep(VehicleState, states))
            for k in (1, 2, 3):
                log = open(tmp_path / f"sitl-{k}.log", "wb")  # noqa: SIM115 - closed with the process
                procs[f"sitl{k}"] = subprocess.Popen(
                    [str(BIN / "sitl-sim"), "--vehicles", "1", "--sysid", str(k), "--base-port", str(base),
                     "--gcs-port", str(failed_gcs if k == FAILED else free_port()), "--zenoh", zenoh_ep,
                     "--target-epoch", epoch, "--source-intensity", repr(SOURCE_A)],
                    stdout=log, stderr=subprocess.STDOUT)
            serve_log = open(tmp_path / "serve.log", "wb")  # noqa: SIM115
            procs["serve"] = subprocess.Popen(
                [str(BIN / "gcs"), "serve", "--config", str(config), "--out", str(run_dir), "--dashboard",
                 "off"], stdout=serve_log, stderr=subprocess.STDOUT)

            def team_of(n: int) -> bool:
                if procs["serve"].poll() is not None:
                    pytest.fail("gcs serve exited early:\n" + (tmp_path / "serve.log").read_text()[-3000:])
                with lock:
                    return any(len(f.sysids) == n for _, f in formations[-5:])

            # Armed for it before the flight: PX4's SYS_FAILURE_EN, and terminate on a motor failure.
            wait_for(lambda: link.states, 30, what="vehicle 3's heartbeat on its GCS link")
            link.set_param("SYS_FAILURE_EN", 1.0)
            link.set_param("COM_ACT_FAIL_ACT", 4.0)
            wait_for(lambda: team_of(3), 60, interval=0.05, what="a formation of 3")
            with lock:
                assert not detections or detections[-1][1].decision == "pending", "decided before the failure"
            t_inject = time.time()
            assert link.inject(M.FAILURE_UNIT_SYSTEM_MOTOR, M.FAILURE_TYPE_OFF, 1) == M.MAV_RESULT_ACCEPTED

            def dropped() -> float | None:
                with lock:
                    return next((t for t, s in states if t > t_inject and s.sysid == FAILED
                                 and s.failure == "flight_termination"), None)

            def replanned() -> float | None:
                with lock:
                    return next((t for t, f in formations if t > t_inject and f.sysids == [1, 2]), None)

            def decided() -> tuple[float, Detection] | None:
                with lock:
                    last = detections[-1] if detections else None
                return last if last is not None and last[1].decision != "pending" else None

            t_drop = float(wait_for(dropped, 5, interval=0.02, what="vehicle 3 published as terminated"))
            t_replan = float(wait_for(replanned, 5, interval=0.02, what="the formation re-planned for 2"))
            t_decided, decision = wait_for(decided, 90, interval=0.1, what="a decision with the other two")
    finally:
        for p in procs.values():
            stop_process(p, 15.0)
        link.close()

    assert decision.decision == "radioactive", decision
    assert any(s == M.MAV_STATE_FLIGHT_TERMINATION for _, s in link.states)
    assert any("Motor failure detected" in t for t in link.texts)
    # The two's closest approaches from the re-plan to the decision, as gcs report computes them.
    g = run_geometry(load_run(run_dir))
    span = (g.grid_s >= t_replan) & (g.grid_s <= t_decided)
    pair = next(k for k, (a, b) in enumerate(g.pairs) if {int(a), int(b)} == {1, 2})
    both = span & g.both_airborne[pair]
    assert both.sum() > 100, "the two were not seen flying together after the re-plan"
    min_d1 = float(np.nanmin(g.inter_m[pair][both]))
    rows = [g.sysids.index(1), g.sysids.index(2)]
    min_d2 = float(np.nanmin(g.vehicle_target_m[rows][:, span]))
    z3 = g.pos_enu_m[g.sysids.index(FAILED), :, 2]
    fell = float(np.nanmin(z3[g.grid_s > t_inject]))
    print(f"FAILURE-E2E inject->drop {t_drop - t_inject:.2f} s, inject->replan {t_replan - t_inject:.2f} s, "
          f"decided {decision.decision} {t_decided - t_inject:.1f} s after the failure (window "
          f"{decision.elapsed_s:.1f} s), after the re-plan min inter-vehicle {min_d1:.3f} m, min "
          f"vehicle-target {min_d2:.3f} m; vehicle 3 down to {fell:.2f} m")
    # PX4 says it in its 1 Hz HEARTBEAT, 0.3 s after the ESC went silent; the states go out at 10 Hz.
    assert t_drop - t_inject < 2.0 and t_replan - t_inject < 2.0
    assert min_d1 >= D1_M and min_d2 >= D2_M, (min_d1, min_d2)
    assert fell < 0.1, "vehicle 3 did not come down"
    serve_text = (tmp_path / "serve.log").read_text()
    assert "vehicle 3: reports flight termination (MAV_STATE_FLIGHT_TERMINATION" in serve_text
    assert "team is now [1, 2]" in serve_text
