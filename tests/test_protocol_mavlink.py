"""protocol/mavlink/: PX4 modes, type masks, setpoint packing, endpoints, command protocol."""

from __future__ import annotations

import math
import socket
import threading

import numpy as np
import pytest
from conftest import free_port
from hypothesis import given
from hypothesis import strategies as st

from protocol.mavlink import (
    TYPEMASK_POS_VEL_ACC,
    TYPEMASK_POSITION,
    TYPEMASK_VELOCITY,
    FrameStats,
    Px4AutoSubMode,
    Px4MainMode,
    Setpoint,
    SetpointBatch,
    command_long,
    connect,
    decode_heartbeat,
    mavlink,
    parse_datagram,
    parse_endpoint,
    px4_custom_mode,
    px4_decode_custom_mode,
    px4_mode_from_name,
    px4_mode_name,
    setpoint_from_msg,
    setpoint_to_msg,
    type_mask,
)

# custom_mode values as PX4 reports them in HEARTBEAT (main mode << 16 | sub mode << 24),
# written out by hand so the encoder is checked against numbers, not against itself
PX4_TABLE = {
    "MANUAL": 65536,
    "ALTCTL": 131072,
    "POSCTL": 196608,
    "ACRO": 327680,
    "OFFBOARD": 393216,
    "STABILIZED": 458752,
    "RATTITUDE": 524288,
    "AUTO.READY": 17039360,
    "AUTO.TAKEOFF": 33816576,
    "AUTO.LOITER": 50593792,
    "AUTO.MISSION": 67371008,
    "AUTO.RTL": 84148224,
    "AUTO.LAND": 100925440,
    "AUTO.RTGS": 117702656,
    "AUTO.FOLLOW_TARGET": 134479872,
}


@pytest.mark.parametrize(("name", "custom_mode"), PX4_TABLE.items())
def test_px4_modes_against_the_table(name: str, custom_mode: int) -> None:
    main, sub = px4_mode_from_name(name)
    assert px4_custom_mode(main, sub) == custom_mode
    assert px4_decode_custom_mode(custom_mode) == (main, sub)
    assert px4_mode_name(main, sub) == name


def test_mode_names() -> None:
    assert px4_mode_from_name("hold") == (Px4MainMode.AUTO, Px4AutoSubMode.LOITER)
    assert px4_mode_name(99, 0) == "UNKNOWN(99,0)"
    with pytest.raises(ValueError, match="unknown PX4 mode"):
        px4_mode_from_name("WARP")
    with pytest.raises(ValueError):
        px4_custom_mode(256)


def _heartbeat(base_mode: int, custom_mode: int):
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base_mode, custom_mode,
        mavlink.MAV_STATE_ACTIVE, 3,
    )


def test_decode_heartbeat() -> None:
    armed = mavlink.MAV_MODE_FLAG_SAFETY_ARMED | mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    info = decode_heartbeat(_heartbeat(armed, PX4_TABLE["OFFBOARD"]))
    assert info.mode == "OFFBOARD" and info.armed and info.autopilot == mavlink.MAV_AUTOPILOT_PX4
    info = decode_heartbeat(_heartbeat(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_TABLE["AUTO.LAND"]))
    assert info.mode == "AUTO.LAND" and not info.armed
    # Without CUSTOM_MODE_ENABLED the custom mode carries no meaning.
    assert decode_heartbeat(_heartbeat(0, PX4_TABLE["OFFBOARD"])).mode == "UNKNOWN"


def test_type_masks_match_mavsdk() -> None:
    assert TYPEMASK_POSITION == 0x09F8
    assert TYPEMASK_VELOCITY == 0x09C7
    assert TYPEMASK_POS_VEL_ACC == 0x0800
    assert type_mask(position=True, velocity=True, acceleration=True, yaw_rate=True) == 0x0400
    assert type_mask() == 0x0DFF


coord = st.floats(-1000, 1000, allow_nan=False, width=32)
triple = st.tuples(coord, coord, coord)


@given(
    st.one_of(st.none(), triple), st.one_of(st.none(), triple), st.one_of(st.none(), triple),
    st.one_of(st.none(), st.floats(-3.0, 3.0, width=32)),
)
def test_setpoint_round_trip_through_the_wire(pos, vel, acc, yaw) -> None:
    sp = Setpoint(pos_enu=pos, vel_enu=vel, acc_enu=acc, yaw_enu=yaw)
    sender = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    wire = setpoint_to_msg(sp, target_system=3).pack(sender)
    receiver = mavlink.MAVLink(None)
    msg = receiver.parse_char(bytearray(wire))
    assert msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and msg.target_system == 3
    back = setpoint_from_msg(msg)
    for a, b in ((sp.pos_enu, back.pos_enu), (sp.vel_enu, back.vel_enu), (sp.acc_enu, back.acc_enu)):
        assert (a is None) == (b is None)
        if a is not None:
            np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-4)
    assert (sp.yaw_enu is None) == (back.yaw_enu is None)
    if sp.yaw_enu is not None:
        assert abs(math.remainder(back.yaw_enu - sp.yaw_enu, 2 * math.pi)) < 1e-5


class _Capture:
    """pymavlink's ``file``: keeps what it is given to write."""

    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, buf: bytes) -> None:
        self.frames.append(bytes(buf))


finite = st.floats(-1e4, 1e4)


@given(
    st.lists(st.tuples(st.tuples(finite, finite, finite), st.tuples(finite, finite, finite),
                       st.tuples(finite, finite, finite), st.floats(-10.0, 10.0), st.integers(0, 2**40),
                       st.integers(1, 255), st.integers(0, 255)),
             min_size=1, max_size=8),
    st.booleans(),
)
def test_a_fleets_setpoint_batch_writes_what_pymavlink_writes(rows, signed) -> None:
    pos, vel, acc, yaw, ms, target, seq = (list(c) for c in zip(*rows, strict=True))
    batch = SetpointBatch(target, pos, vel, acc, yaw, target_component=1)
    assert batch.ok.all()
    for k in range(len(rows)):
        senders = [mavlink.MAVLink(_Capture(), srcSystem=255, srcComponent=190) for _ in range(2)]
        for mav in senders:
            mav.seq = seq[k]
            if signed:
                mav.signing.secret_key = bytes(range(32))
                mav.signing.sign_outgoing = True
                mav.signing.link_id = 2
                mav.signing.timestamp = 987_654_321
        sp = Setpoint(pos_enu=pos[k], vel_enu=vel[k], acc_enu=acc[k], yaw_enu=yaw[k])
        # A command between two set-points: the frames and pymavlink's own sends share one sequence.
        for _ in range(2):
            senders[0].send(setpoint_to_msg(sp, target[k], 1, ms[k]))
            senders[1].file.write(batch.frame(k, senders[1], ms[k]))
            for mav in senders:
                mav.command_long_send(target[k], 1, mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0)
        assert senders[1].file.frames == senders[0].file.frames
        state = [(m.seq, m.total_packets_sent, m.total_bytes_sent, m.signing.timestamp) for m in senders]
        assert state[1] == state[0]
        receiver = mavlink.MAVLink(None)
        if signed:
            receiver.signing.secret_key = bytes(range(32))
        back = receiver.parse_char(bytearray(senders[1].file.frames[-2]))
        assert back.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and back.target_system == target[k]


def test_a_setpoint_batch_refuses_rows_a_vehicle_would_refuse() -> None:
    zeros = np.zeros((4, 3))
    pos = [(0.0, 0.0, 1.0), (0.0, np.nan, 1.0), (np.inf, 0.0, 1.0), (1e39, 0.0, 1.0)]
    batch = SetpointBatch([1, 2, 3, 4], pos, zeros, zeros, [0.0, 0.0, 0.0, 0.0])
    assert batch.ok.tolist() == [True, False, False, False]
    mav = mavlink.MAVLink(_Capture(), srcSystem=255, srcComponent=190)
    with pytest.raises(ValueError, match="vehicle 2"):
        batch.frame(1, mav)
    assert mav.seq == 0 and mav.total_packets_sent == 0
    assert mavlink.MAVLink(None).parse_char(bytearray(batch.frame(0, mav))).target_system == 1


def test_setpoint_enu_goes_out_as_ned() -> None:
    msg = setpoint_to_msg(Setpoint(pos_enu=(1.0, 2.0, 3.0), yaw_enu=0.0), target_system=1)
    assert (msg.x, msg.y, msg.z) == (2.0, 1.0, -3.0)
    assert msg.yaw == pytest.approx(math.pi / 2)
    assert msg.type_mask == TYPEMASK_POSITION


def test_setpoint_refusals() -> None:
    msg = setpoint_to_msg(Setpoint(pos_enu=(0.0, 0.0, 1.0)), target_system=1)
    msg.coordinate_frame = mavlink.MAV_FRAME_BODY_NED
    with pytest.raises(ValueError, match="coordinate_frame"):
        setpoint_from_msg(msg)
    msg.coordinate_frame = mavlink.MAV_FRAME_LOCAL_NED
    msg.type_mask |= 512
    with pytest.raises(ValueError, match="FORCE"):
        setpoint_from_msg(msg)
    assert not Setpoint(pos_enu=(math.nan, 0.0, 1.0)).is_finite()
    assert Setpoint(vel_enu=(0.0, 1.0, 0.0), yaw_enu=1.0).is_finite()


@pytest.mark.parametrize(
    ("text", "kind", "host", "port"),
    [
        ("udpin:0.0.0.0:14550", "udpin", "0.0.0.0", 14550),
        ("udp:127.0.0.1:14541", "udpin", "127.0.0.1", 14541),
        ("udpout:10.0.0.2:14540", "udpout", "10.0.0.2", 14540),
        ("tcp:localhost:5760", "tcp", "localhost", 5760),
    ],
)
def test_parse_endpoint(text: str, kind: str, host: str, port: int) -> None:
    ep = parse_endpoint(text)
    assert (ep.kind, ep.host, ep.port) == (kind, host, port)


@pytest.mark.parametrize("text", ["", "udpin:14550", "serial:/dev/ttyUSB0", "udpin:host:0", "udpin:h:70000", "udp://127.0.0.1:14542",
                                  "http://x:1"])
def test_parse_endpoint_refuses(text: str) -> None:
    with pytest.raises(ValueError, match="endpoint"):
        parse_endpoint(text)


class Responder(threading.Thread):
    """A minimal vehicle on UDP loopback that answers COMMAND_LONG after ``ignore`` silent sends."""

    def __init__(self, port: int, ignore: int, results: list[int]) -> None:
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.1)
        self.ignore = ignore
        self.results = results
        self.confirmations: list[int] = []
        self.stop = threading.Event()
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)

    def run(self) -> None:
        while not self.stop.is_set():
            try:
                data, addr = self.sock.recvfrom(4096)
            except TimeoutError:
                continue
            for msg in self.mav.parse_buffer(data) or []:
                if msg.get_type() != "COMMAND_LONG":
                    continue
                self.confirmations.append(msg.confirmation)
                if len(self.confirmations) <= self.ignore:
                    continue
                for result in self.results:
                    ack = mavlink.MAVLink_command_ack_message(msg.command, result, 50, 0,
                                                               msg.get_srcSystem(), msg.get_srcComponent())
                    self.sock.sendto(ack.pack(self.mav), addr)

    def close(self) -> None:
        self.stop.set()
        self.join(2)
        self.sock.close()


@pytest.fixture
def link():
    port = free_port()
    conn = connect(f"udpout:127.0.0.1:{port}")
    yield conn, port
    conn.close()


@pytest.mark.timeout(30)
def test_command_long_retries_with_increasing_confirmation(link) -> None:
    conn, port = link
    vehicle = Responder(port, ignore=2, results=[mavlink.MAV_RESULT_ACCEPTED])
    vehicle.start()
    try:
        out = command_long(conn, 1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [1.0], timeout_s=0.3)
    finally:
        vehicle.close()
    assert out.ok and out.name == "ACCEPTED"
    assert out.attempts == 3
    assert vehicle.confirmations[:3] == [0, 1, 2]


@pytest.mark.timeout(30)
def test_command_long_times_out(link) -> None:
    conn, port = link
    vehicle = Responder(port, ignore=100, results=[])
    vehicle.start()
    try:
        out = command_long(conn, 1, 1, mavlink.MAV_CMD_NAV_LAND, retries=2, timeout_s=0.1)
    finally:
        vehicle.close()
    assert out.result is None and out.name == "TIMEOUT" and out.attempts == 3
    assert vehicle.confirmations == [0, 1, 2]


@pytest.mark.timeout(30)
def test_command_long_in_progress_then_final(link) -> None:
    conn, port = link
    vehicle = Responder(port, ignore=0,
                        results=[mavlink.MAV_RESULT_IN_PROGRESS, mavlink.MAV_RESULT_DENIED])
    vehicle.start()
    try:
        out = command_long(conn, 1, 1, mavlink.MAV_CMD_NAV_TAKEOFF, timeout_s=0.5)
    finally:
        vehicle.close()
    assert out.name == "DENIED" and out.attempts == 1 and out.progress == 50


def test_command_long_rejects_too_many_params(link) -> None:
    conn, _ = link
    with pytest.raises(ValueError, match="7 parameters"):
        command_long(conn, 1, 1, 400, [0.0] * 8)


def test_parse_datagram_gives_what_the_stream_parser_gives_and_counts_the_rest() -> None:
    """One whole frame (the short way to pymavlink's decode), a broken one and two in a datagram:
    the messages and counters of pymavlink's own parser; what it refuses is counted by reason, and
    a cut frame leaves nothing behind for the next datagram."""
    tx = mavlink.MAVLink(None, srcSystem=3, srcComponent=1)
    one = bytes(mavlink.MAVLink_local_position_ned_message(10, 1.0, 2.0, -3.0, 0.1, 0.2, 0.3).pack(tx))
    broken = bytearray(one)
    broken[-1] ^= 0xFF
    two = one + bytes(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(tx))
    fast, stream = mavlink.MAVLink(None), mavlink.MAVLink(None)
    fast.robust_parsing = stream.robust_parsing = True
    counts = FrameStats()
    for data in (one, bytes(broken), two):
        got = parse_datagram(fast, data, counts)
        want = [m for m in stream.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]
        assert [m.to_dict() for m in got] == [m.to_dict() for m in want]
    for counter in ("total_packets_received", "total_bytes_received", "total_receive_errors"):
        assert getattr(fast, counter) == getattr(stream, counter), counter
    assert counts == FrameStats(messages=3, bad_crc=1)
    assert parse_datagram(fast, one[:-3], counts) == []
    (lpn,) = parse_datagram(fast, one, counts)
    assert lpn.get_type() == "LOCAL_POSITION_NED" and (lpn.x, lpn.y, lpn.z) == (1.0, 2.0, -3.0)
    assert counts == FrameStats(messages=4, bad_crc=1, truncated=1)
