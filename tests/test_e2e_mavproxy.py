"""Three vehicles behind one MAVProxy, flown by ``gcs serve`` on one shared endpoint.

``sitl-sim`` (three vehicles, one process) sends each vehicle's offboard link to a port of
its own, where a real MAVProxy listens (``--master`` per vehicle); MAVProxy forwards every
vehicle's frames through its one ``--out`` to the station's single ``udpin`` endpoint, which
all three vehicles of the config share (``gcs.service.links.SharedEndpoint``), and routes the
station's frames back to the vehicle each one targets. A fourth ``--master`` is a bare socket
speaking as sysid 9, a system that is none of the fleet's: the station must count its frames by
sysid and never answer it.

Signed, the same mission with the fleet's key on both sides: MAVProxy (with no key of its own)
forwards a signed MAVLink 2 frame untouched, its signature included, so each vehicle's frames
are verified by the station with that vehicle's key, and the station's by the vehicle.

MAVProxy routes a frame by its ``target_system``; one without (HEARTBEAT, and TIMESYNC in
pymavlink's common dialect, which gives it no target fields) goes to its first ``--master``
only. So the station's TIMESYNC requests reach vehicle 1 alone, and the mission runs with
``links.clock_sync = "none"`` (the simulated vehicles keep this host's clock; ``gcs config
check`` warns of the combination).

The source is four times the paper's (a = 6.8e4) and the deadline 30 s, so the decision comes
soon after the team first holds its formation (``planner.window_opens = "formation"``: the
window opens only then). The run is judged from what it produces: the in-test Zenoh router
records every sample (``zenoh.jsonl``; each vehicle's ``in_formation``), ``gcs serve --out``
writes the tlogs and its ``link-stats`` and ``endpoint-stats`` lines, ``gcs report`` makes
``summary.json`` (closest approaches against d1 and d2).
"""

from __future__ import annotations

import json
import re
import selectors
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

from gcs.config import load_config
from gcs.service.recorder import Recorder
from protocol.mavlink import GCS_COMPONENT_ID, GCS_SYSTEM_ID, mavlink
from protocol.session import open_session, session_config
from protocol.topics import DecodeError, Detection, VehicleState, decode

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
MAVPROXY = BIN / "mavproxy.py"
N_VEHICLES = 3
SOURCE_A = 6.8e4  # source intensity of eq. (1): 4 x the paper's 1.7e4 (~20 uCi)
DEADLINE_S = 30.0
STRANGER_SYSID = 9
KEY_SEED = 2121
DECISION_TIMEOUT_S = 120.0  # from the start of the processes to the decision
LANDED_TIMEOUT_S = 60.0  # from the decision to gcs serve's exit (the team home and landing)
LOOPBACK = "127.0.0.1"


def _config(tmp_path: Path, station_port: int, zenoh_ep: str, key_file: Path | None) -> Path:
    """configs/sim.toml: every vehicle on one endpoint, the hot source, a 30 s deadline."""
    text = (ROOT / "configs" / "sim.toml").read_text()
    for k in range(N_VEHICLES):
        old = f"udpin:127.0.0.1:{14540 + k}"
        assert old in text
        text = text.replace(old, f"udpin:{LOOPBACK}:{station_port}")
    for old, new in (("tcp/127.0.0.1:7447", zenoh_ep), ("a = 1.7e4", f"a = {SOURCE_A:.1e}"),
                     ("deadline_s = 50.0", f"deadline_s = {DEADLINE_S}")):
        assert old in text
        text = text.replace(old, new)
    assert 'window_opens = "formation"' in text
    # MAVProxy sends a frame without a target to its first --master only, and this dialect's TIMESYNC
    # has no target: vehicles 2 and 3 would never be asked their clock. They run on this host's clock.
    text += '\n[links]\nclock_sync = "none"\n'
    if key_file is not None:
        text += f'\n[signing]\nkey_file = "{key_file}"\n'
    path = tmp_path / "mavproxy.toml"
    path.write_text(text)
    return path


class Stranger:
    """A system MAVProxy hears on a master of its own (sysid 9): heartbeats and positions at 5 Hz.

    Records every frame that comes back to it, by source and target.
    """

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((LOOPBACK, 0))
        self.sock.setblocking(False)
        self._dest = (LOOPBACK, port)
        self._mav = mavlink.MAVLink(None, srcSystem=STRANGER_SYSID,
                                    srcComponent=mavlink.MAV_COMP_ID_AUTOPILOT1)
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self.sent = 0
        self.received: list[tuple[int, int, int, str]] = []   # (src sysid, src compid, target, type)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="stranger", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self.sock, selectors.EVENT_READ)
        next_send = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_send:
                next_send = now + 0.2
                heartbeat = mavlink.MAVLink_heartbeat_message(
                    mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, mavlink.MAV_STATE_STANDBY, 3)
                position = mavlink.MAVLink_local_position_ned_message(0, 5.0, 5.0, -1.0, 0, 0, 0)
                for msg in (heartbeat, position):
                    try:
                        self.sock.sendto(msg.pack(self._mav), self._dest)
                        self.sent += 1
                    except OSError:   # MAVProxy not listening yet: an ICMP error on the next call
                        pass
            for _ in sel.select(max(0.0, next_send - time.monotonic())):
                try:
                    data = self.sock.recv(65535)
                except OSError:
                    continue
                for m in self._parser.parse_buffer(data) or []:
                    if m.get_type() != "BAD_DATA":
                        self.received.append((m.get_srcSystem(), m.get_srcComponent(),
                                              getattr(m, "target_system", -1), m.get_type()))
        sel.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.sock.close()


def _stats(text: str, kind: str) -> list[dict[str, Any]]:
    return [json.loads(m) for m in re.findall(rf"{kind} (\{{.*\}})", text)]


@pytest.mark.timeout(300)
@pytest.mark.skipif(not MAVPROXY.exists(), reason="MAVProxy is not installed in this environment")
@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_three_vehicles_behind_one_mavproxy_fly_a_mission_to_a_decision(tmp_path: Path, signed: bool) -> None:
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    key_file: Path | None = None
    if signed:
        key_file = tmp_path / "fleet.key"
        key_file.write_bytes(np.random.default_rng(KEY_SEED).bytes(32))
    sitl_base = free_base(N_VEHICLES + 1)   # vehicles' offboard ports, then the stranger's master
    station_port = free_port()
    router_port = free_port(socket.SOCK_STREAM)
    router_ep = f"tcp/{LOOPBACK}:{router_port}"
    config = _config(tmp_path, station_port, router_ep, key_file)
    cfg = load_config(config)
    assert cfg.shared_endpoints == {f"udpin:{LOOPBACK}:{station_port}": (1, 2, 3)}

    lock = threading.Lock()
    detections: list[Detection] = []
    in_formation: set[int] = set()

    def on_detection(sample: zenoh.Sample) -> None:
        d = decode(sample.payload.to_bytes(), Detection)
        if not isinstance(d, DecodeError):
            with lock:
                detections.append(d)

    def on_state(sample: zenoh.Sample) -> None:
        s = decode(sample.payload.to_bytes(), VehicleState)
        if not isinstance(s, DecodeError) and s.in_formation:
            with lock:
                in_formation.add(s.sysid)

    def last_detection() -> Detection | None:
        with lock:
            return detections[-1] if detections else None

    procs: dict[str, subprocess.Popen[bytes]] = {}
    stranger = Stranger(sitl_base + N_VEHICLES)
    t_start = time.monotonic()
    try:
        with open_session(session_config("router", connect=(), listen=(router_ep,))) as router, \
                Recorder(router, "default", run_dir):
            router.declare_subscriber("radswarm/default/detection", on_detection)
            router.declare_subscriber("radswarm/default/vehicle/*/state", on_state)
            try:
                with open(run_dir / "mavproxy.log", "wb") as mp_log, \
                        open(run_dir / "sitl-sim.log", "wb") as sitl_log, \
                        open(run_dir / "gcs-serve.log", "wb") as serve_log:
                    masters = [f"--master=udpin:{LOOPBACK}:{sitl_base + k}" for k in range(N_VEHICLES + 1)]
                    procs["mavproxy"] = subprocess.Popen(
                        [sys.executable, str(MAVPROXY), *masters, f"--out=udpout:{LOOPBACK}:{station_port}",
                         "--daemon", "--nowait", "--streamrate=-1", f"--state-basedir={tmp_path}",
                         "--default-modules=link"],
                        stdin=subprocess.DEVNULL, stdout=mp_log, stderr=subprocess.STDOUT, cwd=tmp_path)
                    sitl_cmd = [str(BIN / "sitl-sim"), "--vehicles", str(N_VEHICLES), "--base-port",
                                str(sitl_base), "--gcs-port", str(free_port()), "--source-intensity",
                                repr(SOURCE_A), "--zenoh", router_ep]
                    if key_file is not None:
                        sitl_cmd += ["--signing-key", str(key_file)]
                    procs["sitl"] = subprocess.Popen(sitl_cmd, stdout=sitl_log, stderr=subprocess.STDOUT)
                    procs["serve"] = subprocess.Popen(
                        [str(BIN / "gcs"), "serve", "--config", str(config), "--out", str(run_dir)],
                        stdout=serve_log, stderr=subprocess.STDOUT)

                def decided() -> bool:
                    for name, p in procs.items():
                        if p.poll() is not None:
                            pytest.fail(f"{name} exited before the decision:\n"
                                        + (run_dir / "gcs-serve.log").read_text()[-3000:]
                                        + (run_dir / "mavproxy.log").read_text()[-2000:])
                    d = last_detection()
                    return d is not None and d.decision != "pending"

                wait_for(decided, DECISION_TIMEOUT_S, interval=0.05, what="the decision")
                t_decided = time.monotonic()
                # on_decision = "land": gcs serve ends once every vehicle is home and landing.
                assert procs["serve"].wait(LANDED_TIMEOUT_S) == 0, \
                    (run_dir / "gcs-serve.log").read_text()[-3000:]
            finally:
                for name in ("serve", "sitl", "mavproxy"):
                    if name in procs:
                        stop_process(procs[name], 15.0)
    finally:
        stranger.close()
    serve_text = (run_dir / "gcs-serve.log").read_text()
    sitl_text = (run_dir / "sitl-sim.log").read_text()
    print(f"decided {t_decided - t_start:.1f} s after the start")

    # The decision, with every vehicle in formation.
    d = last_detection()
    assert d is not None and d.decision == "radioactive", d
    assert d.pfa_bound <= cfg.detection.alpha
    assert in_formation == {1, 2, 3}, in_formation
    assert "Traceback" not in serve_text and "Traceback" not in sitl_text

    # One endpoint for the three, pinned once to MAVProxy's --out; sysid 9 counted, never answered.
    (shared,) = _stats(serve_text, "endpoint-stats")
    assert shared["sysids"] == [1, 2, 3] and shared["pins"] == 1, shared
    assert list(shared["stranger_sysids"]) == [str(STRANGER_SYSID)], shared
    assert shared["stranger_sysids"][str(STRANGER_SYSID)] > 10, shared
    station_ids = [r for r in stranger.received if (r[0], r[1]) == (GCS_SYSTEM_ID, GCS_COMPONENT_ID)]
    assert station_ids == [], station_ids[:10]
    assert not [r for r in stranger.received if r[2] == STRANGER_SYSID], stranger.received[:10]
    assert stranger.sent > 50
    # Strangers only by sysid: no endpoint warning but of sysid 9, no other address heard after the pin.
    for line in serve_text.splitlines():
        if "endpoint" in line and "dropped in the last" in line:
            assert re.fullmatch(rf".*dropped in the last \d+ s: sysid {STRANGER_SYSID} \d+ frames \(.*",
                                line), line
    links = {s["sysid"]: s for s in _stats(serve_text, "link-stats")}
    assert sorted(links) == [1, 2, 3], serve_text[-3000:]
    for s in links.values():
        assert s["shared"] and s["peer"] == shared["peer"], s
        assert s["link_losses"] == 0 and s["messages"] > 1000, s
        assert s["wrong_sysid"] == s["stranger"] == s["rejected_signature"] == s["dropped"] == 0, s
    assert "link lost" not in serve_text
    for s in _stats(sitl_text, "link-stats"):
        if "offboard" in s["name"]:
            assert s["rejected_signature"] == 0, s
            assert s["messages"] > 1000, s

    # The closest approaches of the whole run.
    report = subprocess.run([str(BIN / "gcs"), "report", str(run_dir), "--scenario", str(cfg.world.scenario),
                             "--d1", repr(cfg.safety.d1_m), "--d2", repr(cfg.safety.d2_m)],
                            capture_output=True, text=True, timeout=120)
    assert report.returncode == 0, report.stdout + report.stderr
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["decision"] == "radioactive" and summary["n_vehicles"] == N_VEHICLES, summary
    for sysid, v in summary["vehicles"].items():
        assert v["airborne_s"] > 5.0 and v["link_losses"] == 0, (sysid, v)
    assert summary["min_inter_vehicle_m"] >= cfg.safety.d1_m, summary
    assert summary["min_vehicle_target_m"] >= cfg.safety.d2_m, summary
    print(f"min inter-vehicle {summary['min_inter_vehicle_m']:.3f} m (d1 {cfg.safety.d1_m} m), "
          f"min vehicle-target {summary['min_vehicle_target_m']:.3f} m (d2 {cfg.safety.d2_m} m), "
          f"decided at {d.decided_at_s} s of the window; sysid {STRANGER_SYSID}: "
          f"{shared['stranger_sysids'][str(STRANGER_SYSID)]} frames counted, {stranger.sent} sent")
