"""Garbage never costs a genuine frame, and a udpin link answers its vehicle only.

Real UDP on loopback, no mocks: a pymavlink "vehicle" on its own socket speaks to a real gcs
``VehicleLink``, interleaving its genuine frames with every kind of bad datagram, and
strangers on other sockets try to be answered. The framer is ``protocol.mavlink.parse_datagram``,
shared with ``sitl-sim``'s endpoint (the last tests feed both the same datagrams). Random
inputs come from seeded generators; waits poll a condition (a counter reached), never sleep.
"""

from __future__ import annotations

import logging
import socket
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pytest
from conftest import free_port, wait_for
from pymavlink import mavutil

from gcs.service.links import LinkConfig, LinkReader, LinkStats, VehicleLink, send_setpoints
from protocol.mavlink import (
    FrameStats,
    SetpointBatch,
    SigningKey,
    connect,
    could_hold_heartbeat,
    mavlink,
    parse_datagram,
    signing_timestamp_now,
)
from sitl_sim.endpoint import MavEndpoint

LOOPBACK = "127.0.0.1"
KEY = SigningKey(bytes(range(32)))
WRONG_KEY = SigningKey(bytes(range(1, 33)))
CHUNK = 200
"""Datagrams sent before the test waits for the link to read them: far below what its socket buffer holds."""


class ManualClock:
    """The link's monotonic clock, moved only by the test (s)."""

    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def packer(sysid: int = 1, compid: int = 1, key: SigningKey | None = None, timestamp: int = 0) -> Any:
    """A pymavlink MAVLink that packs frames from ``sysid``/``compid``, signed with ``key`` if given."""
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if key is not None:
        mav.signing.secret_key = key.secret
        mav.signing.sign_outgoing = True
        mav.signing.link_id = 0
        mav.signing.timestamp = timestamp or signing_timestamp_now()
    return mav


def heartbeat(custom_mode: int = 0) -> Any:
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                             mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode,
                                             mavlink.MAV_STATE_STANDBY, 3)


def lpn(k: int) -> Any:
    return mavlink.MAVLink_local_position_ned_message(k, 0.001 * k, 1.0, -2.0, 0.0, 0.0, 0.0)


def att_q(k: int) -> Any:
    return mavlink.MAVLink_attitude_quaternion_message(k, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def raw_frame(msgid: int, payload: bytes, sysid: int = 1, compid: int = 1, seq: int = 0) -> bytes:
    """A MAVLink 2 frame of ``payload`` with a valid CRC, whatever the payload holds."""
    header = bytes((mavlink.PROTOCOL_MARKER_V2, len(payload), 0, 0, seq, sysid, compid))
    header += msgid.to_bytes(3, "little")
    crc = mavlink.x25crc(header[1:] + payload + bytes((mavlink.mavlink_map[msgid].crc_extra,))).crc
    return header + payload + crc.to_bytes(2, "little")


class Rig(NamedTuple):
    """A udpin link read by ``poll`` and the pymavlink vehicle that speaks to it."""

    link: VehicleLink
    reader: LinkReader
    vehicle: Any   # a pymavlink udpout connection from its own socket, sysid 1, compid 1
    port: int
    clock: ManualClock

    @property
    def vehicle_addr(self) -> tuple[str, int]:
        """Where the vehicle's datagrams come from (its socket is bound to any address)."""
        return LOOPBACK, self.vehicle.port.getsockname()[1]

    def read(self, datagrams: int) -> LinkStats:
        """Poll until the link has read ``datagrams`` datagrams in all; its counters then."""
        wait_for(lambda: (self.reader.poll(), self.link.stats().datagrams >= datagrams)[1], 10,
                 what=f"{datagrams} datagrams read")
        return self.link.stats()


@contextmanager
def make_rig(tmp_path: Path, key: SigningKey | None = None, link_loss_s: float = 3.5) -> Iterator[Rig]:
    port = free_port()
    clock = ManualClock()
    link = VehicleLink(LinkConfig(1, f"udpin:{LOOPBACK}:{port}", link_loss_s=link_loss_s, signing_key=key,
                                  tlog_path=tmp_path / "vehicle-1.tlog"), clock=clock)
    vehicle = connect(f"udpout:{LOOPBACK}:{port}", source_system=1, source_component=1)
    if key is not None:
        vehicle.setup_signing(key.secret, sign_outgoing=True, link_id=0,
                              initial_timestamp=signing_timestamp_now())
    try:
        yield Rig(link, LinkReader([link]), vehicle, port, clock)
    finally:
        vehicle.close()
        link.close()


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[Rig]:
    with make_rig(tmp_path) as r:
        yield r


@pytest.fixture
def stranger() -> Iterator[socket.socket]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind((LOOPBACK, 0))
    sock.setblocking(False)
    try:
        yield sock
    finally:
        sock.close()


def bring_up(rig: Rig) -> int:
    """The vehicle's first heartbeat pins the link; the datagrams read so far."""
    rig.vehicle.mav.send(heartbeat())
    wait_for(lambda: (rig.reader.poll(), rig.link.snapshot().link_up)[1], 10, what="link up")
    assert rig.link.peer == rig.vehicle_addr
    return rig.link.stats().datagrams


def no_errors(caplog: pytest.LogCaptureFixture) -> None:
    bad = [r for r in caplog.records if r.levelno >= logging.ERROR or r.exc_info]
    assert not bad, [r.getMessage() for r in bad]


def drain(sock: socket.socket) -> int:
    """Bytes waiting on a non-blocking socket, read and dropped."""
    total = 0
    while True:
        try:
            total += len(sock.recv(65535))
        except BlockingIOError:
            return total


def setpoint_stream(link: VehicleLink, n: int) -> None:
    """``n`` set-points as the serve loop sends them (``send_setpoints``, one fleet batch per tick)."""
    batch = SetpointBatch([1], [[1.0, 2.0, 3.0]], [[0.0, 0.0, 0.0]], [[0.0, 0.0, 0.0]], [0.0])
    for _ in range(n):
        assert send_setpoints(batch, {1: link}) == []


def setpoints_received(vehicle: Any, n: int) -> int:
    """SET_POSITION_TARGET_LOCAL_NED frames the vehicle receives, until ``n`` came (5 s without one: stop)."""
    got = 0
    while got < n and vehicle.recv_match(type="SET_POSITION_TARGET_LOCAL_NED", blocking=True,
                                         timeout=5.0) is not None:
        got += 1
    return got


# ------------------------------------------------------------------------------------ the flood


def bad_datagrams(rng: np.random.Generator, n: int) -> list[tuple[str, bytes]]:
    """``n`` bad datagrams from the vehicle's address, each labelled with the counter it must move.

    Frames are packed by a packer of their own, so the vehicle's sequence numbers stay its own.
    """
    mav = packer(1, 1)
    other = packer(2, 1)
    samples = [bytes(m.pack(mav)) for m in (heartbeat(), lpn(7), att_q(7))]

    def noise() -> bytes:
        return rng.bytes(int(rng.integers(1, 80))).replace(b"\xfd", b"\x00").replace(b"\xfe", b"\x01")

    def prefix() -> bytes:
        whole = samples[int(rng.integers(0, 3))]
        return whole[: int(rng.integers(1, len(whole)))]

    def long_start() -> bytes:
        # The start of a frame announcing 255 payload bytes: a stream parser waits for them and eats
        # the frames that follow.
        return bytes((mavlink.PROTOCOL_MARKER_V2, 255, 0)) + rng.bytes(int(rng.integers(0, 120)))

    def bad_crc() -> bytes:
        b = bytearray(samples[int(rng.integers(0, 3))])
        b[-1 - int(rng.integers(0, 2))] ^= 1 << int(rng.integers(0, 8))
        return bytes(b)

    def unknown() -> bytes:
        b = bytearray(samples[1])
        b[7:10] = int(rng.integers(50_000, 1 << 24)).to_bytes(3, "little")
        return bytes(b)

    def bad_flags() -> bytes:
        b = bytearray(samples[1])
        b[2] = 0x02
        return bytes(b)

    kinds: dict[str, Callable[[], bytes]] = {
        "garbage": noise, "empty": lambda: b"", "truncated": prefix, "partial": long_start,
        "bad_crc": bad_crc, "unknown_id": unknown, "malformed": bad_flags,
        "wrong_sysid": lambda: bytes((lpn(1), heartbeat(), att_q(1))[int(rng.integers(0, 3))].pack(other)),
    }
    names = list(kinds)
    return [(name, kinds[name]()) for name in (names[int(rng.integers(0, len(names)))] for _ in range(n))]


@pytest.mark.timeout(120)
def test_a_flood_of_garbage_costs_no_genuine_frame(rig: Rig, stranger: socket.socket,
                                                   caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.DEBUG)
    rng = np.random.default_rng(20240607)
    n_bad, n_genuine = 10_000, 3_000
    bad = bad_datagrams(rng, n_bad - 500)
    # A tenth of the flood from strangers: a one-byte datagram, or the vehicle's own heartbeat from elsewhere.
    hb_elsewhere = bytes(heartbeat().pack(packer(1, 1)))
    bad += [("stranger", b"\x00" if k % 2 else hb_elsewhere) for k in range(500)]
    genuine = [(kind, k) for k in range(n_genuine // 3) for kind in ("HEARTBEAT", "LOCAL_POSITION_NED",
                                                                     "ATTITUDE_QUATERNION")]
    order = rng.permutation(len(bad) + len(genuine))
    sent = bring_up(rig)
    first_seq = rig.vehicle.mav.seq
    build = {"HEARTBEAT": heartbeat, "LOCAL_POSITION_NED": lpn, "ATTITUDE_QUATERNION": att_q}
    for start in range(0, len(order), CHUNK):
        for i in order[start:start + CHUNK]:
            if i < len(bad):
                kind, data = bad[i]
                if kind == "stranger":
                    stranger.sendto(data, (LOOPBACK, rig.port))
                else:
                    rig.vehicle.write(data)
            else:
                kind, k = genuine[i - len(bad)]
                rig.vehicle.mav.send(build[kind](k))
            sent += 1
        stats = rig.read(sent)
    assert stats.datagrams == sent

    expected = Counter(kind for kind, _ in bad)
    assert stats.garbage == expected["garbage"] + expected["empty"]
    assert stats.truncated == expected["truncated"] + expected["partial"]
    for reason in ("bad_crc", "unknown_id", "malformed", "wrong_sysid", "stranger"):
        assert getattr(stats, reason) == expected[reason], reason
    assert stats.rejected_signature == stats.unsigned == stats.bad_value == 0
    assert stats.messages == 1 + n_genuine + expected["wrong_sysid"]   # with the first heartbeat
    # One frame or one bad thing per datagram: each is counted once, as a message, a drop or a stranger's.
    assert stats.messages + stats.dropped + stats.stranger == sent
    assert stats.pins == 1 and rig.link.peer == rig.vehicle_addr
    want = [genuine[i - len(bad)] for i in order if i >= len(bad)]
    last = next(k for kind, k in reversed(want) if kind == "LOCAL_POSITION_NED")
    snap = rig.link.snapshot()
    assert snap.link_up and snap.pos_enu == pytest.approx((1.0, 0.001 * last, 2.0))
    assert snap.bad_packets == stats.dropped

    # Rate-limited report: what grew since the link was made, by reason, once 10 s have passed.
    rig.clock.t += 10.0
    rig.link.check_loss()
    (report,) = [r.getMessage() for r in caplog.records if "dropped in the last" in r.getMessage()]
    assert f"garbage {stats.garbage}," in report and f"stranger {expected['stranger']}," in report
    rig.link.check_loss()
    assert sum("dropped in the last" in r.getMessage() for r in caplog.records) == 1
    no_errors(caplog)

    # Every genuine frame reached the station, once, in order, with no sequence number skipped.
    rig.link.close()
    log = mavutil.mavlink_connection(str(rig.link.cfg.tlog_path))
    got = []
    while (m := log.recv_match()) is not None:
        if m.get_srcSystem() == 1:
            index = m.custom_mode if m.get_type() == "HEARTBEAT" else m.time_boot_ms
            got.append((m.get_type(), index, m.get_seq()))
    assert [g[:2] for g in got[1:]] == want
    assert [g[2] for g in got[1:]] == [(first_seq + j) % 256 for j in range(len(want))]


@pytest.mark.timeout(60)
def test_hostile_values_in_valid_frames_raise_nothing(rig: Rig, caplog: pytest.LogCaptureFixture) -> None:
    """Valid frames (CRC right) of every message the link handles, with random payloads: each is
    read or counted, none raises, and the link keeps reading."""
    caplog.set_level(logging.DEBUG)
    rng = np.random.default_rng(5)
    sent = bring_up(rig)
    ids = [mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
           mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, mavlink.MAVLINK_MSG_ID_ATTITUDE,
           mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, mavlink.MAVLINK_MSG_ID_STATUSTEXT,
           mavlink.MAVLINK_MSG_ID_COMMAND_ACK]
    n = 2_000
    for k in range(n):
        msgid = ids[k % len(ids)]
        size = mavlink.mavlink_map[msgid].unpacker.size
        rig.vehicle.write(raw_frame(msgid, rng.bytes(int(rng.integers(1, size + 1))), seq=k % 256))
        sent += 1
        if k % CHUNK == CHUNK - 1:
            rig.read(sent)
    rig.vehicle.mav.send(lpn(42))
    stats = rig.read(sent + 1)
    assert stats.messages == 1 + n + 1 and stats.dropped == 0
    assert rig.link.snapshot().pos_enu[1] == pytest.approx(0.042)
    no_errors(caplog)


# ------------------------------------------------------------------------------------ pinning


@pytest.mark.timeout(60)
@pytest.mark.parametrize("signed", [False, True])
def test_a_stranger_gets_nothing_back(tmp_path: Path, stranger: socket.socket, signed: bool) -> None:
    """One byte, or the vehicle's own heartbeat from another address, earns a stranger no reply:
    the set-point stream and the commands go to the vehicle alone."""
    with make_rig(tmp_path, key=KEY if signed else None) as rig:
        sent = bring_up(rig)     # and the link asks the vehicle for its telemetry rates
        datagrams = [b"\x00", bytes(heartbeat().pack(packer(1, 1)))]
        if signed:
            # Signed, but not with our key: it passes as an unsigned heartbeat would, and pins nothing.
            datagrams.append(bytes(heartbeat().pack(packer(1, 1, WRONG_KEY))))
        for data in datagrams:
            stranger.sendto(data, (LOOPBACK, rig.port))
        stats = rig.read(sent + len(datagrams))
        assert stats.stranger == len(datagrams) and stats.pins == 1
        assert rig.link.peer == rig.vehicle_addr

        setpoint_stream(rig.link, 300)
        assert setpoints_received(rig.vehicle, 300) == 300   # the positive control
        assert drain(stranger) == 0
        # pymavlink's udpin would have listed the stranger as a client to send to.
        assert rig.link._conn.clients == set()


@pytest.mark.timeout(60)
def test_the_link_moves_to_a_new_address_only_after_it_was_lost(tmp_path: Path,
                                                                 stranger: socket.socket) -> None:
    with make_rig(tmp_path, link_loss_s=1.0) as rig:
        sent = bring_up(rig)
        moved = bytes(heartbeat().pack(packer(1, 1)))
        stranger.sendto(moved, (LOOPBACK, rig.port))
        assert rig.read(sent + 1).stranger == 1 and rig.link.peer == rig.vehicle_addr

        rig.clock.t += 1.5   # no heartbeat for longer than link_loss_s
        rig.link.check_loss()
        assert not rig.link.snapshot().link_up
        stranger.sendto(moved, (LOOPBACK, rig.port))
        stats = rig.read(sent + 2)
        assert stats.stranger == 1 and stats.pins == 2
        assert rig.link.peer == stranger.getsockname()
        snap = rig.link.snapshot()
        assert snap.link_up and snap.link_losses == 1

        drain(stranger)     # the telemetry requests of the new link-up
        setpoint_stream(rig.link, 20)
        wait_for(lambda: drain(stranger) > 0, 5, what="set-points at the new address")
        rig.vehicle.port.setblocking(False)
        drain(rig.vehicle.port)
        setpoint_stream(rig.link, 20)
        assert drain(rig.vehicle.port) == 0
        # The old address is a stranger's now.
        rig.vehicle.mav.send(heartbeat())
        assert rig.read(sent + 3).stranger == 2


def test_any_frame_of_the_autopilot_keeps_the_link_and_silence_loses_it(tmp_path: Path) -> None:
    """On a lossy radio a few 1 Hz heartbeats in a row go missing while the telemetry flows: the
    link stays up as long as anything comes from the autopilot, and is lost once nothing does."""
    with make_rig(tmp_path, link_loss_s=1.0) as rig:
        sent = bring_up(rig)
        for k in range(3):   # 3 s with no heartbeat, a position frame every 0.8 s
            rig.clock.t += 0.8
            rig.vehicle.mav.send(lpn(k))
            sent += 1
            rig.read(sent)
            rig.link.check_loss()
            assert rig.link.snapshot().link_up, k
        rig.clock.t += 0.6
        other = packer(1, 191)   # another component of the vehicle (a companion computer) does not count
        rig.vehicle.write(bytes(lpn(9).pack(other)))
        rig.read(sent + 1)
        rig.clock.t += 0.6
        rig.link.check_loss()
        snap = rig.link.snapshot()
        assert not snap.link_up and snap.link_losses == 1


@pytest.mark.timeout(60)
def test_with_signing_a_signed_heartbeat_moves_the_link_at_any_time(tmp_path: Path,
                                                                    stranger: socket.socket) -> None:
    with make_rig(tmp_path, key=KEY, link_loss_s=1.0) as rig:
        sent = bring_up(rig)
        unsigned = bytes(heartbeat().pack(packer(1, 1)))
        stranger.sendto(unsigned, (LOOPBACK, rig.port))
        rig.clock.t += 1.5
        rig.link.check_loss()
        stranger.sendto(unsigned, (LOOPBACK, rig.port))   # not even once the link is lost
        stats = rig.read(sent + 2)
        assert stats.stranger == 2 and rig.link.peer == rig.vehicle_addr
        assert not rig.link.snapshot().link_up

        rig.vehicle.mav.send(heartbeat())   # the vehicle is back where it was
        assert rig.read(sent + 3).pins == 1 and rig.link.snapshot().link_up
        # Its own stream continues from elsewhere (a new radio bridge, say): signed, so at once.
        later = rig.vehicle.mav.signing.timestamp + 100
        stranger.sendto(bytes(heartbeat().pack(packer(1, 1, KEY, later))), (LOOPBACK, rig.port))
        stats = rig.read(sent + 4)
        assert stats.pins == 2 and rig.link.peer == stranger.getsockname() and rig.link.snapshot().link_up


# ------------------------------------------------------------------------------------ one framer


def test_could_hold_heartbeat_never_misses_one_the_parser_finds() -> None:
    """The header screen a udpin link applies to strangers' datagrams: whenever ``parse_datagram``
    finds a heartbeat of the vehicle's autopilot in a datagram, the screen lets it through."""
    rng = np.random.default_rng(11)
    mine, signed_mine, other = packer(1, 1), packer(1, 1, KEY), packer(3, 1)
    pieces = [lambda: bytes(heartbeat().pack(mine)), lambda: bytes(heartbeat().pack(signed_mine)),
              lambda: bytes(heartbeat().pack(other)), lambda: bytes(lpn(3).pack(mine)),
              lambda: rng.bytes(int(rng.integers(1, 30))), lambda: bytes(lpn(3).pack(mine))[:9]]
    hits = 0
    for _ in range(3_000):
        data = b"".join(pieces[int(rng.integers(0, len(pieces)))]() for _ in range(int(rng.integers(1, 4))))
        for signed in (False, True):
            mav = packer(200, 1)
            if signed:
                mav.signing.secret_key = KEY.secret
            found = any(m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1 and m.get_srcComponent() == 1
                        and (m.get_signed() or not signed)
                        for m in parse_datagram(mav, data, FrameStats()))
            screened = could_hold_heartbeat(data, 1, 1, signed=signed)
            assert screened or not found, data
            hits += found
    assert hits > 500
    assert not could_hold_heartbeat(bytes(heartbeat().pack(other)), 1, 1, signed=False)
    assert not could_hold_heartbeat(bytes(heartbeat().pack(mine)), 1, 1, signed=True)
    assert not could_hold_heartbeat(b"\x00", 1, 1, signed=False)


@pytest.mark.timeout(60)
def test_sitl_and_the_station_count_the_same_datagrams_the_same_way(rig: Rig) -> None:
    """``sitl_sim``'s endpoint and a gcs link share one framer: the same datagrams, the same
    counters by reason and the same messages."""
    rng = np.random.default_rng(3)
    datagrams = [data for kind, data in bad_datagrams(rng, 600) if kind != "wrong_sysid"]
    frames = bytes(lpn(1).pack(packer(1, 1)))
    v1 = bytes(heartbeat().pack(packer(1, 1), force_mavlink1=True))
    datagrams += [frames + frames, b"junk" + frames, v1]
    sent = bring_up(rig)
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client.bind((LOOPBACK, 0))
    ep = MavEndpoint("test", (LOOPBACK, 0), client.getsockname(), sysid=9)
    try:
        ep_messages: list[Any] = []
        for data in datagrams:
            client.sendto(data, ep.local_address)
            rig.vehicle.write(data)
        wait_for(lambda: ep_messages.extend(ep.receive()) or ep.stats.datagrams >= len(datagrams), 10,
                 what="the endpoint's datagrams")
        link_stats = rig.read(sent + len(datagrams))
    finally:
        ep.close()
        client.close()
    for reason in ("garbage", "truncated", "bad_crc", "unknown_id", "malformed", "rejected_signature"):
        assert getattr(ep.stats, reason) == getattr(link_stats, reason), reason
    assert ep.stats.messages == link_stats.messages - 1 == len(ep_messages) == 4   # link: + its heartbeat
    assert ep.stats.dropped == link_stats.dropped
