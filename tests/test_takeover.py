"""Taking over a team already flying, and resuming the detection window after a restart.

A ground station killed with ``kill -9`` mid-mission and started again finds its vehicles
armed and airborne. It must learn each one's state before it commands anything, whatever
order the vehicle's first messages come in, take the airborne ones over where they are (no
arming, no take-off) and bring up only those on the ground; and it must go on with the LRT
it had, from the state it persisted in the run directory, or say why it starts from zero.

Three levels, all on real parts: a scripted vehicle on real UDP against a real
``VehicleLink`` and ``Fleet`` (message orders); the fusion and the station's state through
real JSON files (persistence, hostile files); and a real ``sitl-sim`` with a real ``gcs
serve`` killed and restarted (end to end).
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import pytest
import zenoh
from conftest import free_port, stop_process, wait_for
from ports import free_base

from gcs.config import DeploymentConfig, load_config
from gcs.core.detection import DetectionModel
from gcs.core.fusion import FusionState, LrtFusion
from gcs.core.station import GroundStation
from gcs.rundir import LRT_STATE
from gcs.service.bringup import Fleet
from gcs.service.links import LinkConfig, VehicleLink
from gcs.service.loop import StateFile
from protocol.mavlink import (
    Px4AutoSubMode,
    Px4MainMode,
    Setpoint,
    connect,
    decode_heartbeat,
    mavlink,
    px4_custom_mode,
)
from protocol.session import open_session, session_config
from protocol.topics import CountBatch, DecodeError, Detection, Formation, TargetTrack, decode

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
M = mavlink

HOLD = (Px4MainMode.AUTO, Px4AutoSubMode.LOITER)
LAND = (Px4MainMode.AUTO, Px4AutoSubMode.LAND)
TAKEOFF = (Px4MainMode.AUTO, Px4AutoSubMode.TAKEOFF)
OFFBOARD = (Px4MainMode.OFFBOARD, 0)
_RATES_HZ = {"HEARTBEAT": 1.0, "LOCAL_POSITION_NED": 20.0, "EXTENDED_SYS_STATE": 2.0}


# --------------------------------------------------------------------------- a scripted vehicle


class ScriptedVehicle:
    """The vehicle's end of a real UDP link (system 1, component 1), on a thread of its own.

    Each stream (HEARTBEAT, LOCAL_POSITION_NED, EXTENDED_SYS_STATE) starts at its offset (s)
    after ``start`` -- None: never -- and then runs at a PX4 vehicle's default rate, so the
    offsets set the order of the first messages. Every COMMAND_LONG is recorded and answered
    with COMMAND_ACK, acting as PX4 does: arming, a take-off (AUTO.TAKEOFF, then Hold at
    2.5 m), a mode change (OFFBOARD only while setpoints stream).
    """

    def __init__(self, port: int, starts: Mapping[str, float | None], *, armed: bool, mode: tuple[int, int],
                 landed: int, alt_m: float) -> None:
        self.conn = connect(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
        self.starts = dict(starts)
        self.armed, self.mode, self.landed, self.alt_m = armed, mode, landed, alt_m
        self.state = M.MAV_STATE_ACTIVE
        """The MAV_STATE its heartbeats say (PX4: CRITICAL while a failsafe acts)."""
        self.commands: list[tuple[float, int, tuple[float, ...]]] = []
        """Each COMMAND_LONG received but SET_MESSAGE_INTERVAL: (time since start, command, params)."""
        self.sent: list[tuple[float, str]] = []
        self._setpoint_at = -math.inf
        self._climbed_at: float | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="scripted-vehicle", daemon=True)

    def start(self) -> ScriptedVehicle:
        self._t0 = time.monotonic()
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.conn.close()

    def got(self, command: int) -> list[tuple[float, tuple[float, ...]]]:
        """When (s since start) ``command`` came, with its parameters."""
        with self._lock:
            return [(t, p) for t, c, p in self.commands if c == command]

    def first_sent(self) -> list[str]:
        """The streams in the order their first messages went out."""
        with self._lock:
            order: list[str] = []
            for _, kind in self.sent:
                if kind not in order:
                    order.append(kind)
            return order

    def first_sent_at(self, kind: str) -> float:
        with self._lock:
            return next(t for t, k in self.sent if k == kind)

    def _send(self, kind: str, now: float) -> None:
        mav = self.conn.mav
        if kind == "HEARTBEAT":
            base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (M.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
            mav.heartbeat_send(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, base, px4_custom_mode(*self.mode),
                               self.state)
        elif kind == "LOCAL_POSITION_NED":
            mav.local_position_ned_send(int(1e3 * now), 1.0, 2.0, -self.alt_m, 0.0, 0.0, 0.0)
        else:
            mav.extended_sys_state_send(M.MAV_VTOL_STATE_UNDEFINED, self.landed)
        with self._lock:
            self.sent.append((now, kind))

    def _run(self) -> None:
        due = {k: s for k, s in self.starts.items() if s is not None}
        while not self._stop.is_set():
            now = time.monotonic() - self._t0
            if self._climbed_at is not None and now >= self._climbed_at:
                self._climbed_at = None
                self.mode, self.landed, self.alt_m = HOLD, M.MAV_LANDED_STATE_IN_AIR, 2.5
                due["HEARTBEAT"] = now
            for kind, at in list(due.items()):
                if now >= at:
                    self._send(kind, now)
                    due[kind] = at + 1.0 / _RATES_HZ[kind]
            msg = self.conn.recv_match(blocking=True, timeout=0.005)
            if msg is not None:
                self._receive(msg, now, due)

    def _receive(self, msg: Any, now: float, due: dict[str, float]) -> None:
        kind = msg.get_type()
        if kind == "SET_POSITION_TARGET_LOCAL_NED":
            self._setpoint_at = now
            return
        if kind != "COMMAND_LONG":
            return
        params = (msg.param1, msg.param2, msg.param3)
        result = M.MAV_RESULT_ACCEPTED
        if msg.command != M.MAV_CMD_SET_MESSAGE_INTERVAL:
            with self._lock:
                self.commands.append((now, msg.command, params))
        if msg.command == M.MAV_CMD_COMPONENT_ARM_DISARM:
            self.armed = msg.param1 == 1.0
        elif msg.command == M.MAV_CMD_NAV_TAKEOFF:
            self.mode, self.landed = TAKEOFF, M.MAV_LANDED_STATE_TAKEOFF
            self._climbed_at = now + 0.5
        elif msg.command == M.MAV_CMD_DO_SET_MODE:
            wanted = (int(msg.param2), int(msg.param3) if int(msg.param2) == Px4MainMode.AUTO else 0)
            if wanted == OFFBOARD and now - self._setpoint_at > 1.0:
                result = M.MAV_RESULT_TEMPORARILY_REJECTED  # PX4: no setpoint stream, no OFFBOARD
            else:
                self.mode = wanted
        self.conn.mav.command_ack_send(msg.command, result)
        if "HEARTBEAT" in due:
            due["HEARTBEAT"] = now  # say the new state at once


def _stand_in_loop(fleet: Fleet, link: VehicleLink, stop: threading.Event) -> None:
    """What ``ServeLoop`` does for the sequencer: hold setpoints for a streaming vehicle, ``notice``."""
    while not stop.is_set():
        snaps = {1: link.snapshot()}
        fleet.notice(snaps)
        pos = snaps[1].pos_enu
        if fleet.streaming(snaps) and pos is not None:
            link.send_setpoint(Setpoint(pos_enu=pos, vel_enu=(0.0, 0.0, 0.0), yaw_enu=0.0))
        stop.wait(0.02)  # the loop's setpoint period, not a synchronisation


@pytest.fixture
def take_over() -> Iterator[Any]:
    """Build a real link and fleet against a scripted vehicle: ``take_over(starts, **vehicle)``."""
    made: list[tuple[threading.Event, Fleet, VehicleLink, ScriptedVehicle, threading.Thread]] = []

    def run(starts: Mapping[str, float | None], **vehicle: Any) -> tuple[Fleet, VehicleLink, ScriptedVehicle]:
        port = free_port()
        # The link listens before the vehicle says anything: no first message is lost.
        link = VehicleLink(LinkConfig(1, f"udpin:127.0.0.1:{port}", link_loss_s=5.0)).start()
        fleet = Fleet([link], setpoint_hz=50.0)
        stop = threading.Event()
        loop = threading.Thread(target=_stand_in_loop, args=(fleet, link, stop), daemon=True)
        v = ScriptedVehicle(port, starts, **vehicle)
        made.append((stop, fleet, link, v, loop))
        fleet.start(stop)
        loop.start()
        v.start()
        return fleet, link, v

    yield run
    for stop, fleet, link, v, loop in made:
        stop.set()
        loop.join(2.0)
        fleet.join(5.0)
        v.close()
        link.close()


def _active(fleet: Fleet, link: VehicleLink) -> bool:
    return fleet.active({1: link.snapshot()}) == [1]


ORDERS: dict[str, dict[str, float | None]] = {
    "heartbeat first, landed state 1 s late": {"HEARTBEAT": 0.0, "LOCAL_POSITION_NED": 0.05,
                                               "EXTENDED_SYS_STATE": 1.0},
    "landed state first": {"EXTENDED_SYS_STATE": 0.0, "LOCAL_POSITION_NED": 0.05, "HEARTBEAT": 0.3},
    "position first": {"LOCAL_POSITION_NED": 0.0, "HEARTBEAT": 0.3, "EXTENDED_SYS_STATE": 0.6},
    "no landed state at all": {"HEARTBEAT": 0.0, "LOCAL_POSITION_NED": 0.05, "EXTENDED_SYS_STATE": None},
}


@pytest.mark.timeout(30)
@pytest.mark.parametrize("order", list(ORDERS))
def test_an_airborne_vehicle_is_taken_over_in_place_in_every_message_order(
        take_over: Any, order: str, caplog: pytest.LogCaptureFixture) -> None:
    starts = ORDERS[order]
    with caplog.at_level(logging.INFO, logger="gcs.service.bringup"):
        fleet, link, v = take_over(starts, armed=True, mode=HOLD, landed=M.MAV_LANDED_STATE_IN_AIR, alt_m=2.5)
        wait_for(lambda: _active(fleet, link), 15, interval=0.02, what="the vehicle in the team")
    expected_first = sorted((k for k, s in starts.items() if s is not None), key=lambda k: starts[k])
    assert v.first_sent()[:len(expected_first)] == expected_first, "the order was not the one injected"
    assert v.got(M.MAV_CMD_COMPONENT_ARM_DISARM) == [], "an airborne vehicle was armed again"
    assert v.got(M.MAV_CMD_NAV_TAKEOFF) == [], "an airborne vehicle was told to take off"
    modes = [(int(p[1]), int(p[2])) for _, p in v.got(M.MAV_CMD_DO_SET_MODE)]
    assert modes and set(modes) == {OFFBOARD}, modes
    (t_offboard, _), *_ = v.got(M.MAV_CMD_DO_SET_MODE)
    text = caplog.text
    assert "vehicle 1: airborne in AUTO.LOITER at 2.50 m" in text and "taking it over in place" in text
    if starts["EXTENDED_SYS_STATE"] is None:
        # Decided from armed and altitude, after waiting for the landed state that never came.
        assert "vehicle 1: no landed state (EXTENDED_SYS_STATE) 3 s after link up" in text
        assert t_offboard >= v.first_sent_at("HEARTBEAT") + 3.0
    else:
        assert "(landed state in_air)" in text
        # It waited for the landed state rather than guess before it came.
        assert t_offboard > v.first_sent_at("EXTENDED_SYS_STATE")


@pytest.mark.timeout(30)
def test_a_vehicle_landing_but_still_airborne_is_taken_over_too(take_over: Any,
                                                                caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.INFO, logger="gcs.service.bringup"):
        fleet, link, v = take_over(ORDERS["heartbeat first, landed state 1 s late"], armed=True, mode=LAND,
                                   landed=M.MAV_LANDED_STATE_LANDING, alt_m=1.2)
        wait_for(lambda: _active(fleet, link), 15, interval=0.02, what="the vehicle in the team")
    assert v.got(M.MAV_CMD_COMPONENT_ARM_DISARM) == [] and v.got(M.MAV_CMD_NAV_TAKEOFF) == []
    assert {(int(p[1]), int(p[2])) for _, p in v.got(M.MAV_CMD_DO_SET_MODE)} == {OFFBOARD}
    assert "vehicle 1: landing (AUTO.LAND) but still airborne at 1.20 m (landed state landing)" in caplog.text


@pytest.mark.timeout(30)
@pytest.mark.parametrize(("armed", "landed", "alt_m", "ess"), [
    (False, M.MAV_LANDED_STATE_ON_GROUND, 0.0, 0.0),      # disarmed on its spawn point
    (True, M.MAV_LANDED_STATE_UNDEFINED, 0.05, None),     # armed, standing, no landed state
], ids=["disarmed on the ground", "armed on the ground without a landed state"])
def test_a_vehicle_on_the_ground_is_armed_and_taken_off(take_over: Any, armed: bool, landed: int,
                                                       alt_m: float, ess: float | None) -> None:
    fleet, link, v = take_over({"HEARTBEAT": 0.0, "LOCAL_POSITION_NED": 0.05, "EXTENDED_SYS_STATE": ess},
                               armed=armed, mode=HOLD, landed=landed, alt_m=alt_m)
    wait_for(lambda: _active(fleet, link), 15, interval=0.02, what="the vehicle in the team")
    arms, takeoffs = v.got(M.MAV_CMD_COMPONENT_ARM_DISARM), v.got(M.MAV_CMD_NAV_TAKEOFF)
    assert len(takeoffs) == 1
    if armed:
        assert arms == []
    else:
        assert [p[0] for _, p in arms] == [1.0] and arms[0][0] < takeoffs[0][0]
    assert {(int(p[1]), int(p[2])) for _, p in v.got(M.MAV_CMD_DO_SET_MODE)} == {OFFBOARD}


@pytest.mark.timeout(30)
def test_a_vehicle_reporting_a_failure_leaves_the_team_and_is_left_alone_until_it_clears(
        take_over: Any, caplog: pytest.LogCaptureFixture) -> None:
    """PX4's HEARTBEAT says MAV_STATE_CRITICAL while a failsafe acts, FLIGHT_TERMINATION once it
    terminated: the station drops such a vehicle in the tick it hears it, whatever its mode, and
    neither streams to it nor brings it up until it reports no failure."""
    with caplog.at_level(logging.INFO, logger="gcs.service.bringup"):
        fleet, link, v = take_over(ORDERS["heartbeat first, landed state 1 s late"], armed=True,
                                   mode=OFFBOARD, landed=M.MAV_LANDED_STATE_IN_AIR, alt_m=2.5)
        wait_for(lambda: _active(fleet, link), 15, interval=0.02, what="the vehicle in the team")
        for state, name in ((M.MAV_STATE_CRITICAL, "critical"), (M.MAV_STATE_FLIGHT_TERMINATION,
                                                                  "flight termination")):
            v.state = state
            wait_for(lambda: not _active(fleet, link), 3, interval=0.02, what=f"{name}: out of the team")
            assert fleet.streaming({1: link.snapshot()}) == []
            modes = len(v.got(M.MAV_CMD_DO_SET_MODE))
            t0 = time.monotonic()
            wait_for(lambda t0=t0: time.monotonic() - t0 > 1.2, 3, what="a heartbeat more")
            assert not _active(fleet, link) and len(v.got(M.MAV_CMD_DO_SET_MODE)) == modes
            assert f"vehicle 1: reports {name} (MAV_STATE_" in caplog.text
            v.state = M.MAV_STATE_ACTIVE
            wait_for(lambda: _active(fleet, link), 10, interval=0.02, what="back in the team")
        assert "vehicle 1: reports no failure any more" in caplog.text


# --------------------------------------------------------------------------- persistence: the fusion


def _feed(fusion: LrtFusion, rng: np.random.Generator, t0: float, t1: float, sysids: tuple[int, ...],
          seq0: int) -> None:
    """10 Hz batches of every detector over ``[t0, t1]`` s, with gaps and duplicates; a report each 0.1 s."""
    for k in range(round((t1 - t0) * 10)):
        a = t0 + 0.1 * k
        for s in sysids:
            b = CountBatch(sysid=s, seq=seq0 + k, t0=a, t1=a + 0.1, counts=int(rng.poisson(0.02)))
            if s == 2 and k % 37 == 5:
                fusion.add_gap(b)  # arrived, but no trajectory for it
            else:
                fusion.add_batch(b, float(1.0 + rng.uniform(0.0, 40.0)))
        fusion.add_batch(CountBatch(sysid=sysids[0], seq=seq0 + k, t0=a, t1=a + 0.1), 2.0)  # a duplicate
        fusion.report(a + 0.1)


@pytest.mark.parametrize("sequential", [False, True])
def test_a_resumed_fusion_reports_and_decides_as_the_uninterrupted_one(sequential: bool) -> None:
    model = DetectionModel(a=5e4)
    start, deadline, team = 1.7e9, 20.0, (1, 2, 3)

    def fusion() -> LrtFusion:
        return LrtFusion(model, deadline, start_s=start, sequential=sequential, grace_s=0.5,
                         bound_period_s=0.5, max_gap_s=2.0)

    rngs = [np.random.default_rng(11) for _ in range(2)]
    whole, first = fusion(), fusion()
    for f, rng in zip((whole, first), rngs, strict=True):
        f.expect(team, start)
        _feed(f, rng, start, start + 6.0, team, 0)
        f.data_link(False, start + 6.0)
        f.data_link(True, start + 6.5)
        f.expect((1, 3), start + 6.5)
        _feed(f, rng, start + 6.5, start + 8.0, (1, 3), 65)
    # Through the JSON a file holds.
    state = msgspec.json.decode(msgspec.json.encode(first.export_state()), type=FusionState)
    assert state == first.export_state()
    resumed = fusion()
    resumed.resume(state)
    for f, rng in ((whole, rngs[0]), (resumed, rngs[1])):
        f.expect(team, start + 8.0)
        _feed(f, rng, start + 8.0, start + deadline, team, 80)
    for t in (start + 8.0, start + 14.05, start + deadline + 0.2, start + deadline + 1.0):
        assert resumed.report(t) == whole.report(t), t
    final = whole.report(start + deadline + 1.0)
    assert final.decision != "pending" and final.batches > 100 and final.gaps > 0
    assert final.refused_by["duplicate"] > 0


def test_a_fusion_resumes_a_decided_window_decided() -> None:
    model = DetectionModel(a=5e4)
    f = LrtFusion(model, 10.0, start_s=0.0, sequential=True)
    _feed(f, np.random.default_rng(3), 0.0, 10.0, (1, 2, 3), 0)
    assert f.report(10.0).decision != "pending"
    g = LrtFusion(model, 10.0, start_s=0.0, sequential=True)
    g.resume(f.export_state())
    assert g.report(10.5) == f.report(10.5)
    assert g.add_batch(CountBatch(sysid=1, seq=999, t0=9.0, t1=9.1), 2.0) == "after_decision"


def test_a_fusion_refuses_a_state_of_another_test_or_one_that_does_not_hold_together() -> None:
    model = DetectionModel(a=5e4)
    f = LrtFusion(model, 10.0, start_s=0.0, max_gap_s=2.0)
    f.expect((1, 2), 0.0)
    _feed(f, np.random.default_rng(5), 0.0, 3.0, (1, 2), 0)
    state = f.export_state()
    b = state.batches
    bad = {
        "another test": msgspec.structs.replace(state, deadline_s=20.0),
        "different lengths": msgspec.structs.replace(
            state, batches=msgspec.structs.replace(b, seq=b.seq[:-1])),
        "not an interval inside": msgspec.structs.replace(
            state, batches=msgspec.structs.replace(b, t1=[*b.t1[:-1], 1e6])),
        "above the model's largest": msgspec.structs.replace(
            state, batches=msgspec.structs.replace(b, mean_mu=[*b.mean_mu[:-1], 1e200])),
        "taken twice": msgspec.structs.replace(state, gap_batches=[(b.sysid[0], b.seq[0])]),
        "without a decision time": msgspec.structs.replace(state, decision="radioactive"),
    }
    for why, s in bad.items():
        fresh = LrtFusion(model, 10.0, start_s=0.0, max_gap_s=2.0)
        with pytest.raises(ValueError, match=why):
            fresh.resume(s)
        assert fresh.report(1.0).batches == 0, "a refused state left something behind"
    with pytest.raises(ValueError, match="only a fresh fusion"):
        f.resume(state)


# --------------------------------------------------------------------------- persistence: the station's file


@pytest.fixture(scope="module")
def cfg(tmp_path_factory: pytest.TempPathFactory) -> DeploymentConfig:
    """configs/sim.toml with the window opening at the team's first tick: ``_flown``'s team hovers
    where it spawned, never in formation."""
    text = (ROOT / "configs" / "sim.toml").read_text()
    assert 'window_opens = "formation"' in text
    path = tmp_path_factory.mktemp("cfg") / "sim.toml"
    path.write_text(text.replace('window_opens = "formation"', 'window_opens = "team"'))
    return load_config(path)


def _flown(cfg: DeploymentConfig, t: float, seconds: float) -> tuple[GroundStation, float]:
    """A station whose team hovered and counted from ``t`` (Unix s) for ``seconds``; it and its time."""
    gs = GroundStation(cfg.station)
    pos = {s: np.array([*cfg.scenario.spawns[k][:2], 2.5]) for k, s in enumerate(cfg.sysids)}
    rng = np.random.default_rng(2)
    now = t
    for k in range(round(seconds / 0.05)):
        now = t + 0.05 * k
        gs.observe_target(TargetTrack(t=now, pos_enu=(5.0, -3.0, 0.0)))
        for s, p in pos.items():
            gs.observe_vehicle(s, now, p, (0.0, 0.0, 0.0))
        if k % 2 == 0 and k >= 4:
            for s in cfg.sysids:
                gs.add_counts(CountBatch(sysid=s, seq=k // 2, t0=now - 0.2, t1=now - 0.1,
                                         counts=int(rng.poisson(0.01))))
        gs.step(now, 0.05, cfg.sysids, cfg.sysids)
    return gs, now


@pytest.fixture(scope="module")
def saved(cfg: DeploymentConfig,
          tmp_path_factory: pytest.TempPathFactory) -> tuple[bytes, float, GroundStation]:
    """A station's window written by a real ``StateFile``: the file's bytes, its time, the station."""
    gs, now = _flown(cfg, 1.7e9, 4.0)
    path = tmp_path_factory.mktemp("run") / LRT_STATE
    sf = StateFile(path, cfg.fleet)
    state = gs.export_state()
    assert state is not None
    sf.save(state)
    sf.close()
    return path.read_bytes(), now, gs


def test_a_restarted_station_resumes_the_window_from_the_run_directory(
        cfg: DeploymentConfig, saved: tuple[bytes, float, GroundStation], tmp_path: Path,
        caplog: pytest.LogCaptureFixture) -> None:
    data, now, before = saved
    (tmp_path / LRT_STATE).write_bytes(data)
    gs = GroundStation(cfg.station)
    with caplog.at_level(logging.INFO, logger="gcs.service.loop"):
        assert StateFile(tmp_path / LRT_STATE, cfg.fleet).resume(gs, now + 2.0)
    old = before.step(now + 2.0, 0.05, [], []).detection
    new = gs.step(now + 2.0, 0.05, [], []).detection
    assert new.statistic == old.statistic != 0.0
    assert (new.t - new.elapsed_s) == pytest.approx(old.t - old.elapsed_s)  # the same window
    m = re.search(r"resuming the detection window from (\S+): statistic (\S+) after (\d+) batches, "
                  r"(\S+) s left$", caplog.text, re.MULTILINE)
    assert m is not None, caplog.text
    assert m[1] == str(tmp_path / LRT_STATE) and float(m[2]) == pytest.approx(old.statistic, abs=1e-3)
    assert int(m[3]) > 50 and float(m[4]) == pytest.approx(cfg.detection.deadline_s - old.elapsed_s, abs=0.1)
    # The batch checks go on too: an interval a detector already delivered is refused.
    assert gs.add_counts(CountBatch(sysid=1, seq=500, t0=now - 0.5, t1=now - 0.4)) == "overlap"


def _edited(data: bytes, edit: Any) -> bytes:
    doc = json.loads(data)
    edit(doc)
    return json.dumps(doc).encode()


def _at(path: str, value: Any) -> Any:
    """A genuine file's bytes to the same with the value at ``path`` (dotted keys and indices) replaced."""
    return lambda d: _edited(d, _set(path, value))


def _set(path: str, value: Any) -> Any:
    def edit(doc: Any) -> None:
        *keys, last = path.split(".")
        for k in keys:
            doc = doc[int(k)] if isinstance(doc, list) else doc[k]
        if isinstance(doc, list):
            doc[int(last)] = value
        else:
            doc[last] = value
    return edit


HOSTILE: dict[str, tuple[Any, str]] = {
    # what the file holds: (how to make it from a genuine one, what the warning says)
    "garbage": (lambda d: np.random.default_rng(0).bytes(4096), "unreadable"),
    "truncated": (lambda d: d[: len(d) // 2], "unreadable"),
    "not utf-8": (lambda d: b"\xff\xfe" + d, "unreadable"),
    "empty": (lambda d: b"", "unreadable"),
    "a list": (lambda d: b"[1, 2, 3]", "unreadable"),
    "wrong type": (_at("station.fusion.start_s", "yesterday"), "unreadable"),
    "unknown field": (_at("station.fusion.statistic", 1e9), "unreadable"),
    "another version": (_at("v", 2), "unreadable"),
    "huge count": (_at("station.fusion.batches.counts.0", 2**70), "unreadable"),
    "huge time": (_at("station.fusion.batches.t1.0", 1e308), "unreadable"),
    "a number beyond float": (lambda d: re.sub(rb'"start_s":[^,]+', b'"start_s":1e999', d, count=1),
                              "unreadable"),
    "negative sequence number": (_at("station.fusion.batches.seq.0", -1), "unreadable"),
    "a sysid out of range": (_at("station.fusion.batches.sysid.0", 4096), "unreadable"),
    "an SNR below 1": (_at("station.fusion.batches.mean_mu.0", 0.5), "unreadable"),
    "an SNR no detector sees": (_at("station.fusion.batches.mean_mu.0", 1e250),
                                "above the model's largest"),
    "lists of different lengths": (lambda d: _edited(d, lambda doc: doc["station"]["fusion"]["batches"]["t0"]
                                                     .pop()), "different lengths"),
    "an interval outside the window": (_at("station.fusion.batches.t0.0", 1.0),
                                       "not an interval inside the window"),
    "another fleet": (_at("fleet", "other"), "for another fleet ('other'"),
    "another team": (_at("station.sysids", [1, 2, 4]), "for another team"),
    "other detectors": (_at("station.cross_sections_m2", [1e-6, 1e-6, 1e-6]),
                        "for other detectors"),
    "another deadline": (_at("station.fusion.deadline_s", 30.0), "for another test"),
    "expired": (_at("station.fusion.start_s", 1.7e9 - 60.0), "expired"),
    "saved in the future": (_at("station.saved_at_s", 1.7e9 + 3600.0), "outside its window"),
    "far too big": (lambda d: d + b" " * (4 << 20), "more than a window of this team can hold"),
}


@pytest.mark.parametrize("kind", list(HOSTILE))
def test_a_corrupt_or_hostile_state_file_is_refused_and_the_lrt_starts_from_zero(
        cfg: DeploymentConfig, saved: tuple[bytes, float, GroundStation], tmp_path: Path, kind: str,
        caplog: pytest.LogCaptureFixture) -> None:
    data, now, _ = saved
    make, why = HOSTILE[kind]
    path = tmp_path / LRT_STATE
    path.write_bytes(make(data))
    gs = GroundStation(cfg.station)
    with caplog.at_level(logging.INFO, logger="gcs.service.loop"):
        assert not StateFile(path, cfg.fleet).resume(gs, now + 2.0)
    (warning,) = [r for r in caplog.records if r.name == "gcs.service.loop" and r.levelno == logging.WARNING]
    assert warning.getMessage().startswith(f"{path} refused (")
    assert why in warning.getMessage() and warning.getMessage().endswith("the LRT starts from zero")
    assert gs.export_state() is None, "a refused file opened a window"
    # The station starts a window of its own when the team forms.
    pos = np.array([0.0, 0.0, 2.5])
    gs.observe_target(TargetTrack(t=now + 2.0, pos_enu=(5.0, -3.0, 0.0)))
    gs.observe_vehicle(1, now + 2.0, pos, (0.0, 0.0, 0.0))
    det = gs.step(now + 2.0, 0.05, [1], [1]).detection
    assert det.elapsed_s == 0.0 and det.statistic == 0.0


def test_no_state_file_starts_from_zero(cfg: DeploymentConfig, tmp_path: Path,
                                        caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.INFO, logger="gcs.service.loop"):
        assert not StateFile(tmp_path / LRT_STATE, cfg.fleet).resume(GroundStation(cfg.station), 1.7e9)
    assert f"no {tmp_path / LRT_STATE}: the LRT starts from zero" in caplog.text


# --------------------------------------------------------------------------- end to end: kill -9 and restart


DEADLINE_S = 20.0
"""Long enough for the team to form, be orphaned and be taken back; short for the suite's budget."""
SOURCE_A = 1e5
"""A source bright enough to be told in what is left of the window after the restart."""
KILL_AFTER_S = 4.0
"""Window time before the kill: a window the restarted station has something to resume of."""


def _e2e_config(tmp_path: Path, base: int, zenoh_ep: str) -> Path:
    text = (ROOT / "configs" / "sim.toml").read_text()
    for k in range(3):
        text = text.replace(f"udpin:127.0.0.1:{14540 + k}", f"udpin:127.0.0.1:{base + k}")
    text = text.replace("tcp/127.0.0.1:7447", zenoh_ep)
    text = text.replace('on_decision = "land"', 'on_decision = "hold"')
    # A bright source and the deadline rule: the decision comes at the deadline, after the restart.
    text = text.replace("a = 1.7e4", f"a = {SOURCE_A:g}")
    text = text.replace("deadline_s = 50.0", f"deadline_s = {DEADLINE_S}")
    text = text.replace("sequential = true", "sequential = false")
    # The window opens at the team's first tick, as the restart is timed against it (not once the
    # team holds the formation it earned, some 10 s later).
    assert 'window_opens = "formation"' in text
    text = text.replace('window_opens = "formation"', 'window_opens = "team"')
    path = tmp_path / "takeover.toml"
    path.write_text(text)
    return path


def _hold_on_offboard_loss(base: int) -> None:
    """COM_OBL_ACT = 1 on every vehicle, over the offboard links before gcs serve binds them.

    The vehicles then hold where the setpoint stream stopped for as long as the restart takes
    (the field team of the issue); with PX4's default (Land after 5 s) the outcome would depend
    on how fast this machine starts a ground station.
    """
    conns = [connect(f"udpin:127.0.0.1:{base + k}") for k in range(3)]
    try:
        for k, c in enumerate(conns):
            def echoed(c: Any = c, sysid: int = k + 1) -> bool:
                c.mav.param_set_send(sysid, 1, b"COM_OBL_ACT", 1.0, M.MAV_PARAM_TYPE_REAL32)
                m = c.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
                return m is not None and m.param_id == "COM_OBL_ACT"

            wait_for(echoed, 20, interval=0.0, what=f"vehicle {k + 1}'s COM_OBL_ACT echo")
    finally:
        for c in conns:
            c.close()


class _GcsLinkWatch:
    """What the vehicles say on their GCS link, read on a thread: every heartbeat's mode and armed flag."""

    def __init__(self, port: int) -> None:
        self.conn = connect(f"udpin:127.0.0.1:{port}")
        self.beats: list[tuple[float, int, str, bool]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            m = self.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.1)
            if m is not None and m.get_srcComponent() == 1:
                hb = decode_heartbeat(m)
                with self._lock:
                    self.beats.append((time.monotonic(), m.get_srcSystem(), hb.mode, hb.armed))

    def since(self, t: float) -> list[tuple[float, int, str, bool]]:
        with self._lock:
            return [b for b in self.beats if b[0] >= t]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.conn.close()


@pytest.mark.timeout(120)
def test_kill_9_and_restart_takes_the_flying_team_over_and_resumes_the_window(tmp_path: Path) -> None:
    zenoh_ep = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    base, gcs_port = free_base(3), free_port()
    config = _e2e_config(tmp_path, base, zenoh_ep)
    run_dir = tmp_path / "run"
    formations: list[tuple[float, Formation]] = []
    detections: list[tuple[float, Detection]] = []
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
                detections.append((time.monotonic(), d))

    procs: dict[str, subprocess.Popen[bytes]] = {}
    sitl_log, serve_logs = tmp_path / "sitl.log", [tmp_path / "serve-0.log", tmp_path / "serve-1.log"]
    watch = _GcsLinkWatch(gcs_port)

    def start_serve(k: int) -> None:
        with open(serve_logs[k], "wb") as out:
            procs["serve"] = subprocess.Popen(
                [str(BIN / "gcs"), "serve", "--config", str(config), "--out", str(run_dir)],
                stdout=out, stderr=subprocess.STDOUT)

    def alive() -> None:
        for name, p in procs.items():
            if p.poll() is not None:
                pytest.fail(f"{name} exited early:\n" + "".join(
                    f.read_text(errors="replace")[-3000:] for f in serve_logs if f.exists()))

    try:
        with open_session(session_config("router", connect=(), listen=(zenoh_ep,))) as router:
            router.declare_subscriber("radswarm/default/formation", on_formation)
            router.declare_subscriber("radswarm/default/detection", on_detection)
            with open(sitl_log, "wb") as out:
                procs["sitl"] = subprocess.Popen(
                    [str(BIN / "sitl-sim"), "--vehicles", "3", "--base-port", str(base), "--gcs-port",
                     str(gcs_port), "--zenoh", zenoh_ep, "--source-intensity", f"{SOURCE_A:g}",
                     "--seed", "3"],
                    stdout=out, stderr=subprocess.STDOUT)
            _hold_on_offboard_loss(base)
            start_serve(0)

            def formed() -> bool:
                alive()
                with lock:
                    return any(len(f.sysids) == 3 and f.status != "re-planning" for _, f in formations[-5:])

            wait_for(formed, 45, interval=0.05, what="a formation of 3")

            def window_s() -> float:
                with lock:
                    return detections[-1][1].elapsed_s if detections else 0.0

            wait_for(lambda: window_s() >= KILL_AFTER_S, KILL_AFTER_S + 5, interval=0.05,
                     what=f"{KILL_AFTER_S} s of the detection window")
            # A state saved with the formation flying (written about once a second).
            formed_at = time.time()
            state = run_dir / LRT_STATE
            wait_for(lambda: state.exists() and state.stat().st_mtime > formed_at, 5, interval=0.05,
                     what="the window's state saved in formation")
            with lock:
                before = [d for _, d in detections]
            assert before and before[-1].decision == "pending", "decided before the kill"
            start_s = before[-1].t - before[-1].elapsed_s
            armed_before = sitl_log.read_text(errors="replace").count("Armed by command")
            assert armed_before == 3

            os.kill(procs["serve"].pid, signal.SIGKILL)
            procs["serve"].wait(10)
            t_restart = time.monotonic()
            start_serve(1)

            def decided() -> bool:
                alive()
                with lock:
                    return any(t > t_restart and d.decision != "pending" for t, d in detections)

            wait_for(decided, DEADLINE_S + 30, interval=0.1, what="the restarted gcs serve's decision")
            with lock:
                after = [(t, d) for t, d in detections if t > t_restart]
            t_decided, final = next((t, d) for t, d in after if d.decision != "pending")
            alive()
            # Stopped while its router is there: SIGINT lands every vehicle where it is.
            stop_process(procs["serve"], 30.0)
            assert procs["serve"].returncode == 0
    finally:
        watch_beats = watch.since(0.0)
        watch.close()
        for p in reversed(procs.values()):
            stop_process(p, 15.0)
    restarted = serve_logs[1].read_text(errors="replace")
    sitl_text = sitl_log.read_text(errors="replace")
    # No vehicle was armed again or told to take off after the restart: the simulator says every
    # arming, and the vehicles' own heartbeats never showed AUTO.TAKEOFF or a disarmed vehicle.
    assert sitl_text.count("Armed by command") == 3, sitl_text[-3000:]
    flying = [b for b in watch_beats if t_restart <= b[0] <= t_decided]
    assert {b[1] for b in flying} == {1, 2, 3}
    assert all(armed and mode != "AUTO.TAKEOFF" for _, _, mode, armed in flying), \
        sorted({(s, m, a) for _, s, m, a in flying})
    for s in (1, 2, 3):
        assert re.search(rf"vehicle {s}: airborne in \S+ at \S+ m \(landed state in_air\): taking it over in "
                         "place", restarted), restarted[-3000:]
    assert "arming and taking off" not in restarted
    # The restarted gcs serve went on with the first one's window, to its decision.
    m = re.search(r"resuming the detection window from \S+: statistic \S+ after (\d+) batches, (\S+) s left",
                  restarted)
    assert m is not None, restarted[-3000:]
    assert int(m[1]) > 0 and 0.0 < float(m[2]) < DEADLINE_S
    first = after[0][1]
    assert (first.t - first.elapsed_s) == pytest.approx(start_s, abs=1e-3)
    assert final.decision in ("radioactive", "not_radioactive", "inconclusive")
    assert final.decided_at_s == pytest.approx(DEADLINE_S, abs=0.5)
    assert "DECISION:" in restarted
