"""gcs/service/links.py against a real ``sitl-sim`` process over UDP loopback."""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pytest
from conftest import free_port, stop_process, wait_for
from ports import free_base

from gcs.service.links import (
    LinkConfig,
    LinkReader,
    VehicleLink,
    VehicleSnapshot,
    reported_failure,
    send_setpoints,
    start_links,
)
from protocol.mavlink import Setpoint, SetpointBatch, SigningKey, mavlink, setpoint_from_msg

SITL = str(Path(sys.executable).with_name("sitl-sim"))


def start_sitl(base: int, *extra: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen([SITL, "--vehicles", "1", "--base-port", str(base), "--gcs-port",
                             str(free_port()), "--zenoh", "none", *extra],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


@pytest.fixture
def vehicle() -> Iterator[tuple[int, subprocess.Popen[bytes]]]:
    base = free_port()
    proc = start_sitl(base)
    try:
        yield base, proc
    finally:
        stop_process(proc)


@pytest.mark.timeout(90)
def test_bring_up_fly_land_and_record(vehicle, tmp_path: Path) -> None:
    base, _ = vehicle
    tlog = tmp_path / "vehicle-1.tlog"
    with VehicleLink(LinkConfig(1, f"udpin:127.0.0.1:{base}", tlog_path=tlog)) as link:
        assert link.wait_until(lambda s: s.link_up and s.pos_enu is not None, 10)
        start = link.snapshot()
        assert start.mode == "AUTO.LOITER" and not start.armed
        assert start.pos_enu[2] == pytest.approx(0, abs=0.05)
        assert link.arm().ok
        assert link.takeoff().ok
        assert link.wait_until(lambda s: s.mode == "AUTO.TAKEOFF", 5)
        assert link.wait_until(lambda s: s.mode == "AUTO.LOITER" and s.landed_state == "in_air", 30)
        goal = (start.pos_enu[0] + 1.0, start.pos_enu[1] - 1.0, 2.0)
        for _ in range(20):
            link.send_setpoint(Setpoint(pos_enu=goal, yaw_enu=0.5))
        assert link.offboard().ok

        def at_goal(s) -> bool:
            link.send_setpoint(Setpoint(pos_enu=goal, yaw_enu=0.5))
            return s.mode == "OFFBOARD" and math.dist(s.pos_enu, goal) < 0.1 and abs(s.yaw_enu - 0.5) < 0.05

        wait_for(lambda: at_goal(link.snapshot()), 20, interval=0.02, what="vehicle at the ENU goal")
        assert link.land().ok
        assert link.wait_until(lambda s: not s.armed and s.landed_state == "on_ground", 40)
        assert any("auto-disarm" in t for t in link.snapshot().statustext)
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(tlog))
    kinds = set()
    while (m := log.recv_match()) is not None:
        kinds.add(m.get_type())
    assert {"HEARTBEAT", "LOCAL_POSITION_NED", "COMMAND_ACK", "EXTENDED_SYS_STATE"} <= kinds


@pytest.mark.timeout(60)
def test_link_loss_and_return(tmp_path: Path) -> None:
    base = free_port()
    proc = start_sitl(base)
    try:
        with VehicleLink(LinkConfig(1, f"udpin:127.0.0.1:{base}", link_loss_s=1.5)) as link:
            assert link.wait_until(lambda s: s.link_up, 10)
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
            assert link.wait_until(lambda s: not s.link_up, 5)
            assert link.snapshot().link_losses == 1
            proc = start_sitl(base)
            assert link.wait_until(lambda s: s.link_up, 10)
            assert link.snapshot().link_losses == 1
    finally:
        stop_process(proc)


@pytest.mark.timeout(60)
def test_signed_links(tmp_path: Path) -> None:
    secret = os.urandom(32)
    keyfile = tmp_path / "fleet.key"
    keyfile.write_text(secret.hex())
    base = free_port()
    proc = start_sitl(base, "--signing-key", str(keyfile))
    try:
        with VehicleLink(LinkConfig(1, f"udpin:127.0.0.1:{base}", signing_key=SigningKey(secret))) as good:
            assert good.wait_until(lambda s: s.link_up, 10)
            assert good.arm().ok
            assert good.arm(False).ok
        with VehicleLink(LinkConfig(1, f"udpin:127.0.0.1:{base}",
                                    signing_key=SigningKey(os.urandom(32)))) as wrong:
            # Heartbeats pass unsigned (as on PX4), but only a signed one pins a signed link: with the
            # wrong key the vehicle's datagrams are a stranger's, the link stays down and nothing is
            # sent to the vehicle.
            assert wait_for(lambda: wrong._signing.accepted_unsigned >= 2, 10)   # two heartbeats seen
            assert wrong.peer is None and not wrong.snapshot().link_up
            assert wrong.stats().stranger > 2 and wrong.stats().messages == 0
            out = wrong.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), retries=1, timeout_s=0.3)
            assert out.result is None and out.name == "TIMEOUT"
    finally:
        stop_process(proc)


def test_non_finite_setpoint_is_refused(vehicle) -> None:
    base, _ = vehicle
    with VehicleLink(LinkConfig(1, f"udpin:127.0.0.1:{base}")) as link:
        with pytest.raises(ValueError, match="non-finite"):
            link.send_setpoint(Setpoint(pos_enu=(0.0, np.nan, 1.0)))
        assert link.setpoints_sent == 0


def test_a_sent_setpoint_is_counted_without_rebuilding_the_snapshot() -> None:
    """The loop takes every vehicle's snapshot each tick and sends each a set-point: the count
    lives beside the snapshot, so a snapshot is rebuilt only when the vehicle said something."""
    link = VehicleLink(LinkConfig(sysid=4, endpoint=f"udpin:127.0.0.1:{free_port()}"))
    try:
        before = link.snapshot()
        link.send_setpoint(Setpoint(pos_enu=(0.0, 1.0, 2.0)))
        assert link.setpoints_sent == 1
        assert link.snapshot() is before
        link._version += 1  # what a received message does
        assert link.snapshot() is not before and link.snapshot() == before
    finally:
        link.close()


@pytest.mark.timeout(90)
def test_one_reader_for_a_fleet_by_poll_or_by_its_thread(tmp_path: Path) -> None:
    base = free_base(3)
    proc = subprocess.Popen([SITL, "--vehicles", "3", "--base-port", str(base), "--gcs-port",
                             str(free_port()), "--zenoh", "none"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    links = [VehicleLink(LinkConfig(k + 1, f"udpin:127.0.0.1:{base + k}",
                                    tlog_path=tmp_path / f"vehicle-{k + 1}.tlog")) for k in range(3)]
    try:
        before = set(threading.enumerate())
        reader = start_links(links)
        assert isinstance(reader, LinkReader)
        assert len(set(threading.enumerate()) - before) == 1  # one reader thread, not three
        for link in links:
            assert link.wait_until(lambda s: s.link_up and None not in (s.pos_enu, s.yaw_enu), 15)
        spawns = [link.snapshot().pos_enu for link in links]
        assert len({tuple(round(c, 1) for c in p) for p in spawns}) == 3  # each link hears its own vehicle

        # Driven by poll (as the loop does), telemetry keeps arriving and commands get their ACKs.
        def polled(cond, timeout_s: float) -> bool:
            def step():
                reader.poll()
                return cond()
            return bool(wait_for(step, timeout_s))

        t_before = links[0].snapshot().pos_time_s
        assert polled(lambda: links[0].snapshot().pos_time_s > t_before, 5)
        outcome: list = []
        arming = threading.Thread(target=lambda: outcome.append(links[1].arm()))
        arming.start()
        assert polled(lambda: outcome and outcome[0].ok and links[1].snapshot().armed, 10)
        arming.join(5)
        # Left alone, the reader's thread takes over again.
        t_before = links[2].snapshot().pos_time_s
        assert links[2].wait_until(lambda s: s.pos_time_s > t_before, 5)

        # Closing one link leaves the others read; the last one ends the thread.
        links[0].close()
        t_before = links[1].snapshot().pos_time_s
        assert links[1].wait_until(lambda s: s.pos_time_s > t_before, 5)
        links[1].close()
        # Enough of vehicle 3's telemetry at the asked rates for the count below (~60 messages a second).
        assert wait_for(lambda: links[2]._tlog is not None and links[2]._tlog.messages >= 250, 15)
        links[2].close()
        assert not reader._thread.is_alive()
    finally:
        for link in links:
            if link._reader is not None:
                link.close()
        stop_process(proc)
    # At link-up the station asks for position at 50 Hz, attitude at 10 Hz, no GLOBAL_POSITION_INT
    # (10 Hz by default) and, once ATTITUDE_QUATERNION comes, no ATTITUDE (20 Hz by default); from
    # the answers on (the first COMMAND_ACK), each vehicle obliges.
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(tmp_path / "vehicle-3.tlog"))
    counts = dict.fromkeys(("LOCAL_POSITION_NED", "ATTITUDE_QUATERNION", "GLOBAL_POSITION_INT", "ATTITUDE"),
                           0)
    acked: float | None = None
    while (m := log.recv_match(type=["COMMAND_ACK", *counts])) is not None:
        if m.get_type() == "COMMAND_ACK":
            acked = m._timestamp if acked is None else acked
        elif acked is not None and m._timestamp > acked + 0.2:
            counts[m.get_type()] += 1
    assert counts["LOCAL_POSITION_NED"] >= 50
    assert 3.5 <= counts["LOCAL_POSITION_NED"] / counts["ATTITUDE_QUATERNION"] <= 6.5
    assert counts["GLOBAL_POSITION_INT"] == counts["ATTITUDE"] == 0


def test_a_stream_link_cannot_share_a_reader() -> None:
    port = free_port(socket.SOCK_STREAM)
    with socket.create_server(("127.0.0.1", port)) as server:
        link = VehicleLink(LinkConfig(1, f"tcp:127.0.0.1:{port}"))
        try:
            assert not link.datagram
            with pytest.raises(ValueError, match="UDP links only"):
                LinkReader([link])
        finally:
            link.close()
        server.close()


def test_a_snapshot_carries_every_field() -> None:
    """The snapshot merges what arrives at the telemetry rate (kept in plain attributes) into the
    rest: every field reaches it, none is left at its default."""
    link = VehicleLink(LinkConfig(sysid=4, endpoint=f"udpin:127.0.0.1:{free_port()}"))
    try:
        values = {"sysid": 4, "link_up": True, "discovered": True, "last_heartbeat_s": 12.5,
                  "mode": "OFFBOARD", "armed": True, "landed_state": "in_air",
                  "system_status": mavlink.MAV_STATE_ACTIVE, "position_lost": True,
                  "pos_enu": (1.0, 2.0, 3.0),
                  "vel_enu": (0.1, 0.2, 0.3), "pos_time_s": 12.0, "q_enu_flu": (1.0, 0.0, 0.0, 0.0),
                  "yaw_enu": 0.5, "statustext": ("hello",), "rejected_packets": 0, "bad_packets": 2,
                  "link_losses": 1, "clock_offset_s": 5.0}
        defaults = VehicleSnapshot(sysid=4)
        assert set(VehicleSnapshot.__struct_fields__) == set(values)
        assert all(getattr(defaults, k) != v for k, v in values.items()
                   if k not in ("sysid", "rejected_packets"))
        link._base = VehicleSnapshot(**values)
        link._stats.bad_crc = 2   # the framer's counters reach the snapshot as bad_packets
        link._pos_enu, link._vel_enu = values["pos_enu"], values["vel_enu"]
        link._pos_time_s = values["pos_time_s"]
        link._q_enu_flu, link._yaw_enu = values["q_enu_flu"], values["yaw_enu"]
        link._statustext = ["hello"]
        link._version += 1
        link._clock = lambda: 13.0  # within the loss timeout of the heartbeat at 12.5 s
        assert link.snapshot() == VehicleSnapshot(**values)
    finally:
        link.close()


class RawVehicle(NamedTuple):
    """A link read by ``poll`` and a bare UDP socket playing its vehicle (sysid 1)."""

    link: VehicleLink
    reader: LinkReader
    mav: Any  # packs the vehicle's frames
    send: Callable[[bytes], object]
    sock: socket.socket  # the vehicle's socket: what the link sends it arrives here


@pytest.fixture
def raw_vehicle() -> Iterator[RawVehicle]:
    """The vehicle's first datagram is a heartbeat: a udpin link reads only the address it came from."""
    port = free_port()
    link = VehicleLink(LinkConfig(sysid=1, endpoint=f"udpin:127.0.0.1:{port}"))
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        reader = LinkReader([link])
        tx.sendto(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3).pack(mav), ("127.0.0.1", port))
        assert wait_for(lambda: (reader.poll(), link.snapshot().link_up)[1], 5)
        yield RawVehicle(link, reader, mav, lambda data: tx.sendto(data, ("127.0.0.1", port)), tx)
    finally:
        tx.close()
        link.close()


def test_the_station_says_it_is_there_once_a_second(raw_vehicle: RawVehicle) -> None:
    """While the link is up the station sends its own HEARTBEAT (a ground station's, from sysid
    255) at 1 Hz, as QGroundControl and MAVSDK do: PX4 tells from it that its GCS is there."""
    _, reader, _, _, sock = raw_vehicle
    sock.setblocking(False)
    parser = mavlink.MAVLink(None)
    beats: list[float] = []

    def three_beats() -> bool:
        reader.poll()
        while True:
            try:
                data = sock.recv(512)
            except BlockingIOError:
                break
            msg = parser.parse_char(bytearray(data))
            if msg is not None and msg.get_type() == "HEARTBEAT":
                assert msg.type == mavlink.MAV_TYPE_GCS and msg.get_srcSystem() == 255
                beats.append(time.monotonic())
        return len(beats) >= 3

    wait_for(three_beats, 10.0, what="three heartbeats of the station")
    # Once a second, not at every poll (0.1 s): a loaded machine only makes the gaps longer.
    gaps = np.diff(beats)
    assert np.all(gaps > 0.5), gaps


def test_several_frames_and_broken_frames_in_datagrams(raw_vehicle: RawVehicle) -> None:
    """A datagram that is one whole frame takes the short way to pymavlink's decode; several frames
    in one datagram read as the stream parser reads them; a frame whose CRC is wrong is counted,
    and so are the halves of a frame cut in two, which no longer join across datagrams."""
    link, reader, mav, send, _ = raw_vehicle

    def lpn(north: float) -> bytes:
        return bytes(mavlink.MAVLink_local_position_ned_message(10, north, 0, -1.0, 0, 0, 0).pack(mav))

    def sent(data: bytes, north_enu_y: float) -> VehicleSnapshot:
        send(data)

        def read() -> bool:
            reader.poll()
            pos = link.snapshot().pos_enu
            return pos is not None and pos[1] == north_enu_y

        assert wait_for(read, 5)
        return link.snapshot()

    level = bytes(mavlink.MAVLink_attitude_quaternion_message(10, 1.0, 0.0, 0.0, 0.0, 0, 0, 0).pack(mav))
    snap = sent(level + lpn(1.0), 1.0)   # two frames in one datagram: both read
    assert snap.q_enu_flu is not None and snap.bad_packets == 0
    broken = bytearray(lpn(9.0))
    broken[-1] ^= 0xFF
    send(bytes(broken))
    snap = sent(lpn(2.0), 2.0)
    assert snap.bad_packets == 1 and snap.pos_enu[1] == 2.0
    whole = lpn(3.0)
    send(whole[:7])   # a frame in two datagrams: neither half is a frame
    send(whole[7:])
    snap = sent(lpn(4.0), 4.0)
    stats = link.stats()
    assert stats.bad_crc == 1 and stats.truncated >= 1 and stats.dropped >= 3   # the CRC, then both halves
    assert snap.bad_packets == stats.dropped and stats.messages == 5


def test_the_failures_a_vehicle_reports_reach_the_snapshot(raw_vehicle: RawVehicle) -> None:
    """PX4's MAV_STATE in the HEARTBEAT (CRITICAL in a failsafe, FLIGHT_TERMINATION) and a position
    that stops while the autopilot still speaks (PX4 sends none while its estimate is invalid) are
    failures; a stall of everything is no position loss, and a position back ends it."""
    link, reader, mav, send, _ = raw_vehicle

    def heartbeat(state: int) -> bytes:
        return bytes(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, state, 3).pack(mav))

    def attitude() -> bytes:
        return bytes(mavlink.MAVLink_attitude_quaternion_message(10, 1.0, 0.0, 0.0, 0.0, 0, 0, 0).pack(mav))

    def position() -> bytes:
        return bytes(mavlink.MAVLink_local_position_ned_message(10, 1, 2, -1, 0, 0, 0).pack(mav))

    camera = mavlink.MAVLink(None, srcSystem=1, srcComponent=100)  # its frames are not the autopilot's

    def failure_after(data: bytes) -> str | None:
        send(data)
        seen = link.snapshot().statustext
        send(bytes(mavlink.MAVLink_statustext_message(6, b"mark", 0, 0).pack(camera)))
        wait_for(lambda: (reader.poll(), link.snapshot().statustext != seen)[1], 5, what="the frames read")
        return reported_failure(link.snapshot())

    assert failure_after(heartbeat(mavlink.MAV_STATE_CRITICAL)) == "critical"
    assert failure_after(heartbeat(mavlink.MAV_STATE_FLIGHT_TERMINATION)) == "flight_termination"
    assert failure_after(heartbeat(mavlink.MAV_STATE_ACTIVE)) is None
    assert failure_after(position()) is None
    t0 = time.monotonic()
    wait_for(lambda: time.monotonic() - t0 > 1.2, 5, what="a stall longer than position_loss_s")
    assert failure_after(attitude()) is None, "the first frames after a stall are no position loss"
    for _ in range(8):
        assert failure_after(attitude()) is None  # ten frames of the autopilot, none a position
    assert failure_after(attitude()) == "position_lost" and link.snapshot().position_lost
    assert failure_after(position()) is None and not link.snapshot().position_lost


def test_a_zero_attitude_quaternion_is_counted_not_raised(raw_vehicle: RawVehicle) -> None:
    """A vehicle (or a corrupted frame with a valid CRC) that sends q = 0 must not stop the reader."""
    link, reader, mav, send, _ = raw_vehicle
    for msg in (mavlink.MAVLink_attitude_quaternion_message(10, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
                mavlink.MAVLink_attitude_quaternion_message(20, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)):
        send(msg.pack(mav))

    def read() -> bool:
        reader.poll()
        return link.snapshot().q_enu_flu is not None

    assert wait_for(read, 5)
    snap = link.snapshot()
    assert snap.bad_packets == 1
    # Level and facing north on the wire: a yaw of 90 degrees about ENU up.
    np.testing.assert_allclose(snap.q_enu_flu, [math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)], atol=1e-12)
    assert snap.yaw_enu == pytest.approx(math.pi / 2)


def test_a_fleets_setpoints_go_to_each_vehicle_and_a_non_finite_one_to_none() -> None:
    """``send_setpoints`` sends a fleet's batch: each vehicle receives its own row, in NED, as
    ``send_setpoint`` would send it; a row that is not finite is refused and that vehicle gets nothing."""
    vehicles, links = [], []
    try:
        for sysid in (1, 2, 3):
            port = free_port()
            links.append(VehicleLink(LinkConfig(sysid=sysid, endpoint=f"udpin:127.0.0.1:{port}")))
            rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            rx.bind(("127.0.0.1", 0))
            rx.settimeout(5.0)
            vehicles.append(rx)
            # A udpin link answers the address its vehicle's first heartbeat came from.
            rx.sendto(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3).pack(
                mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)), ("127.0.0.1", port))
        reader = LinkReader(links)
        assert wait_for(lambda: (reader.poll(), all(link.snapshot().link_up for link in links))[1], 5)
        pos = np.array([[1.0, 2.0, 3.0], [np.nan, 0.0, 1.0], [-4.0, 5.0, 6.0]])
        vel = np.full((3, 3), 0.5)
        batch = SetpointBatch([1, 2, 3, 4], np.vstack([pos, pos[:1]]), np.vstack([vel, vel[:1]]),
                              np.zeros((4, 3)), [0.0, 0.0, 1.0, 0.0])
        # Vehicle 4 is not among the links (landed, say): its row is skipped.
        assert send_setpoints(batch, {link.cfg.sysid: link for link in links}) == [2]

        def setpoint_at(rx: socket.socket) -> Any:
            # What the link asked for at link-up (message intervals) comes first, and the
            # ground station's heartbeat comes every second.
            while True:
                msg = mavlink.MAVLink(None).parse_char(bytearray(rx.recv(512)))
                if msg.get_type() not in ("COMMAND_LONG", "HEARTBEAT"):
                    return msg

        for k in (0, 2):
            got = setpoint_at(vehicles[k])
            assert got.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and got.target_system == k + 1
            sp = setpoint_from_msg(got)
            np.testing.assert_allclose(sp.pos_enu, pos[k], rtol=1e-6)
            np.testing.assert_allclose(sp.vel_enu, vel[k], rtol=1e-6)
            assert links[k].setpoints_sent == 1
        vehicles[1].settimeout(0.2)
        with pytest.raises(TimeoutError):
            setpoint_at(vehicles[1])
        assert links[1].setpoints_sent == 0
    finally:
        for rx in vehicles:
            rx.close()
        for link in links:
            link.close()


def test_a_flooded_link_does_not_starve_the_others() -> None:
    """Each poll takes one datagram from every ready link per round, at most ``_DRAIN_MAX`` rounds:
    a link with a backlog gives up that many, and the quiet link's one datagram is read too."""
    from gcs.service import links as links_module

    limit = links_module._DRAIN_MAX
    ports = [free_port(), free_port()]
    links = [VehicleLink(LinkConfig(sysid=k + 1, endpoint=f"udpin:127.0.0.1:{port}"))
             for k, port in enumerate(ports)]
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        reader = LinkReader(links)
        senders = [mavlink.MAVLink(None, srcSystem=k + 1, srcComponent=1) for k in range(2)]

        def lpn(k: int) -> bytes:
            return mavlink.MAVLink_local_position_ned_message(10, 1.0, 2.0, -3.0, 0, 0, 0).pack(senders[k])

        backlog = limit + 20
        for _ in range(backlog):
            tx.sendto(lpn(0), ("127.0.0.1", ports[0]))
        tx.sendto(lpn(1), ("127.0.0.1", ports[1]))
        received = [lambda k=k: links[k].stats().datagrams for k in range(2)]
        assert wait_for(lambda: len(reader._selector.select(0)) == 2, 5)   # both sockets readable
        reader.poll()
        assert (received[0](), received[1]()) == (limit, 1)
        reader.poll()
        assert (received[0](), received[1]()) == (backlog, 1)
    finally:
        tx.close()
        for link in links:
            link.close()
