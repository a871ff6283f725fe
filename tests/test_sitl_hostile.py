"""A hostile network: sender pinning and real time under a flood (``sitl_sim.endpoint``, ``sitl_sim.node``).

The first tests drive ``MavEndpoint`` over real UDP loopback: who pins a link and who does
not, signing, the re-pin after the peer's silence, and the pinned peer's own socket (the
lane) that a stranger's flood cannot fill. The others run ``sitl-sim``: a stranger gets
nothing back while the genuine ground station gets telemetry, another ground station takes
the link over once the first has gone silent, and a flood of 10^5 malformed datagrams at one
vehicle costs no real time while the vehicle keeps answering. Every random datagram is seeded.
"""

from __future__ import annotations

import math
import re
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import wait_for
from sitl_helpers import MAV, SitlProcess, ack_of, heartbeat_of, recv_until, send_command

from protocol.mavlink import SigningKey, signing_timestamp_now
from protocol.world import load_scenario
from sitl_sim.endpoint import PEER_LOSS_S, MavEndpoint
from sitl_sim.node import NodeConfig

AV = MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION
CMD = MAV.MAV_CMD_REQUEST_MESSAGE
KEY = SigningKey(np.random.default_rng(20260601).bytes(32))


def packer(src: int = 255, comp: int = 190, key: SigningKey | None = None) -> Any:
    """A pymavlink packer speaking as ``src``/``comp``, signing with ``key`` if given."""
    mav = MAV.MAVLink(None, srcSystem=src, srcComponent=comp)
    if key is not None:
        mav.signing.secret_key = key.secret
        mav.signing.sign_outgoing = True
        mav.signing.link_id = 0
        mav.signing.timestamp = signing_timestamp_now()
    return mav


def request(target: int = 1) -> Any:
    nan = math.nan
    return MAV.MAVLink_command_long_message(target, 1, CMD, 0, AV, nan, nan, nan, nan, nan, nan)


def heartbeat(mav_type: int = MAV.MAV_TYPE_GCS) -> Any:
    return MAV.MAVLink_heartbeat_message(mav_type, MAV.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)


def pack(msg: Any, mav: Any) -> bytes:
    return bytes(msg.pack(mav))


def udp() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


def malformed(rng: np.random.Generator, n: int) -> list[bytes]:
    """Garbage, truncated frames, bad CRCs and unknown ids in turn, as a flood would bring."""
    hb = pack(heartbeat(), packer())
    out = []
    for k in range(n):
        b = bytearray(hb)
        if k % 4 == 0:
            junk = rng.bytes(int(rng.integers(1, 40))).replace(b"\xfd", b"").replace(b"\xfe", b"")
            out.append(junk or b"\0")
            continue
        if k % 4 == 1:
            b = b[: int(rng.integers(1, len(hb) - 1))]
        elif k % 4 == 2:
            b[-1] ^= 0xFF
        else:
            b[7:10] = int(rng.integers(20000, 0xFFFFFF)).to_bytes(3, "little")
        out.append(bytes(b))
    return out


def softnet_drops() -> int:
    """Packets the kernel dropped before any socket saw them (per-CPU backlog full), all CPUs."""
    p = Path("/proc/net/softnet_stat")
    if not p.exists():
        return 0
    return sum(int(line.split()[1], 16) for line in p.read_text().splitlines())


@pytest.fixture
def gcs() -> Iterator[socket.socket]:
    """The configured remote of the endpoint under test: where it sends until pinned."""
    s = udp()
    try:
        yield s
    finally:
        s.close()


@pytest.fixture
def ep(gcs: socket.socket) -> Iterator[MavEndpoint]:
    e = MavEndpoint("test", ("127.0.0.1", 0), gcs.getsockname(), sysid=1)
    try:
        yield e
    finally:
        e.close()


def feed(ep: MavEndpoint, sender: socket.socket, datagrams: list[bytes]) -> list[Any]:
    """Send ``datagrams`` from ``sender`` and read until the endpoint has taken them all; what it let in."""
    before = ep.stats.datagrams
    for d in datagrams:
        sender.sendto(d, ep.local_address)
    got: list[Any] = []
    wait_for(lambda: got.extend(ep.receive()) or ep.stats.datagrams - before >= len(datagrams), 5,
             what="datagrams read")
    return got


def reply_reaches(ep: MavEndpoint, to: socket.socket) -> bytes:
    """Have the endpoint send one frame; the datagram ``to`` receives (the test fails without one)."""
    ep.send(heartbeat(MAV.MAV_TYPE_QUADROTOR))
    to.settimeout(5)
    try:
        return to.recv(65535)
    finally:
        to.settimeout(None)


def pending(sock: socket.socket) -> int:
    """Bytes waiting in ``sock``, read and discarded."""
    n = 0
    timeout = sock.gettimeout()
    sock.setblocking(False)
    try:
        while True:
            n += len(sock.recv(65535))
    except BlockingIOError:
        return n
    finally:
        sock.settimeout(timeout)


def drain(ep: MavEndpoint) -> None:
    """Read until the endpoint's sockets are empty."""
    while True:
        before = ep.stats.datagrams
        ep.receive(1000)
        if ep.stats.datagrams == before:
            return


# --------------------------------------------------------------------------- the endpoint


@pytest.mark.timeout(30)
def test_only_a_ground_station_pins_the_link(ep: MavEndpoint, gcs: socket.socket) -> None:
    other, station = udp(), udp()
    try:
        assert reply_reaches(ep, gcs)  # not pinned: the configured remote
        vehicle2 = packer(2, 1)
        assert len(feed(ep, other, [pack(heartbeat(MAV.MAV_TYPE_QUADROTOR), vehicle2),
                                    pack(request(target=2), packer()),
                                    pack(request(target=1), packer(1, 1))])) == 3
        # another vehicle's heartbeat, a command for another vehicle and this vehicle's own frame
        # reflected back all reach the autopilot (which ignores them) and pin nothing
        assert not ep.pinned and ep.stats.peer_changes == 0
        assert feed(ep, station, [pack(request(), packer())])
        assert ep.pinned and ep.peer == station.getsockname() and ep.stats.peer_changes == 1
        # pinned: a stranger's heartbeat and command are dropped, its garbage too, all counted
        assert feed(ep, other, [pack(heartbeat(), packer()), pack(request(), packer()), b"junk"]) == []
        assert ep.stats.strangers == 3 and ep.peer == station.getsockname()
        assert reply_reaches(ep, station)
        assert pending(other) == 0 and pending(gcs) == 0
    finally:
        other.close()
        station.close()


@pytest.mark.timeout(30)
def test_with_signing_only_signed_messages_pin_and_a_signed_gcs_heartbeat_re_pins(gcs: socket.socket) -> None:
    ep = MavEndpoint("signed", ("127.0.0.1", 0), gcs.getsockname(), sysid=1, key=KEY)
    a, b = udp(), udp()
    try:
        assert feed(ep, a, [pack(request(), packer())]) == []           # unsigned: refused by signing
        assert len(feed(ep, a, [pack(heartbeat(), packer())])) == 1      # may pass unsigned, pins not
        assert not ep.pinned
        assert feed(ep, a, [pack(request(), packer(key=KEY))])
        assert ep.peer == a.getsockname()
        # while the peer is live, neither a signed command nor another vehicle's signed heartbeat
        # (the fleet shares the key) moves the link, only a ground station's signed heartbeat
        assert feed(ep, b, [pack(request(), packer(254, 190, KEY)),
                            pack(heartbeat(MAV.MAV_TYPE_QUADROTOR), packer(2, 1, KEY))]) == []
        assert ep.peer == a.getsockname() and ep.stats.strangers == 2
        assert feed(ep, b, [pack(heartbeat(), packer(250, 190, KEY))])
        assert ep.peer == b.getsockname() and ep.stats.peer_changes == 2
    finally:
        ep.close()
        a.close()
        b.close()


@pytest.mark.timeout(30)
def test_another_station_pins_only_after_the_peer_was_silent_for_the_loss_time(gcs: socket.socket) -> None:
    loss = 0.5
    ep = MavEndpoint("loss", ("127.0.0.1", 0), gcs.getsockname(), sysid=1, peer_loss_s=loss)
    a, b = udp(), udp()
    try:
        assert feed(ep, a, [pack(request(), packer())])
        for _ in range(20):  # while a speaks, b is a stranger
            assert feed(ep, a, [pack(request(), packer())])
            assert feed(ep, b, [pack(request(), packer())]) == []
        last_a = time.monotonic()
        assert feed(ep, a, [pack(request(), packer())])
        assert ep.peer == a.getsockname() and ep.stats.strangers == 20
        wait_for(lambda: feed(ep, b, [pack(request(), packer())]) and ep.peer == b.getsockname(), 10,
                 interval=0.02, what="b to pin the link")
        # the endpoint heard a no earlier than last_a, and needs loss s of silence after that
        assert time.monotonic() - last_a >= loss
        assert feed(ep, a, [pack(request(), packer())]) == []  # a is the stranger now
    finally:
        ep.close()
        a.close()
        b.close()


@pytest.mark.timeout(30)
def test_a_flood_that_fills_the_socket_does_not_delay_the_pinned_peer(ep: MavEndpoint) -> None:
    peer, stranger = udp(), udp()
    n = 5000  # several times what the link's socket holds
    try:
        assert feed(ep, peer, [pack(request(), packer())])
        drops_before = softnet_drops()
        for d in malformed(np.random.default_rng(3), n):
            stranger.sendto(d, ep.local_address)
        peer.sendto(pack(request(), packer()), ep.local_address)
        got: list[Any] = []
        # one datagram per read: the peer's comes first although the flood was queued before it
        wait_for(lambda: got.extend(ep.receive(1)) or got, 5, what="the peer's command")
        assert got[0].get_type() == "COMMAND_LONG" and ep.stats.strangers < 100
        drain(ep)
        lost_elsewhere = softnet_drops() - drops_before
    finally:
        ep.close()  # reads the kernel's drop count
        peer.close()
        stranger.close()
    st = ep.stats
    assert st.kernel_drops > 0
    # every flood datagram was read (a stranger's) or dropped by the kernel at the full socket
    assert n - lost_elsewhere <= st.strangers + st.kernel_drops <= n


def test_budgets_and_loss_time_are_validated() -> None:
    scn = load_scenario("paper")
    for bad in ({"recv_budget": 0}, {"link_budget": 0}, {"peer_loss_s": 0.0}, {"peer_loss_s": math.inf}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            NodeConfig(1, scn, **bad)


# --------------------------------------------------------------------------- sitl-sim


def stopped_line(sitl: SitlProcess) -> dict[str, float]:
    """Overruns, dropped simulated seconds and throttled reads from sitl-sim's exit line."""
    m = re.search(r"(\d+) overruns \(([\d.]+) s dropped\).*, (\d+) throttled link reads", sitl.stderr())
    assert m is not None, sitl.stderr()
    return {"overruns": int(m.group(1)), "dropped_s": float(m.group(2)), "throttled": int(m.group(3))}


def vehicle_address(conn: Any) -> tuple[str, int]:
    (addr,) = conn.clients  # pymavlink's udpin learns where the vehicle sends from
    return addr


@pytest.mark.timeout(60)
def test_a_stranger_gets_nothing_while_the_ground_station_gets_telemetry() -> None:
    rng = np.random.default_rng(11)
    with SitlProcess(1, listen_gcs=False) as sitl:
        c = sitl.conns[0]
        assert heartbeat_of(c, 1, timeout=15) is not None
        send_command(c, 1, CMD, (AV,))
        assert ack_of(c, CMD, timeout=3) is not None  # pinned
        vehicle = vehicle_address(c)
        stranger = udp()
        try:
            kinds = [pack(request(), packer(254, 190)), pack(heartbeat(), packer(254, 190)),
                     pack(MAV.MAVLink_command_long_message(1, 1, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1,
                                                           *[math.nan] * 6), packer(254, 190)),
                     pack(MAV.MAVLink_param_request_list_message(1, 1), packer(254, 190)), b"junk"]
            sent = 0
            for k in rng.integers(0, len(kinds), 200).tolist():
                stranger.sendto(kinds[k], vehicle)
                sent += 1
            # the window: until the ground station has two more heartbeats and a fresh position,
            # well after the vehicle read the stranger's datagrams (they were sent first)
            assert heartbeat_of(c, 1, timeout=5) is not None
            assert heartbeat_of(c, 1, lambda i: not i.armed, timeout=5) is not None  # its ARM ignored
            assert recv_until(c, "LOCAL_POSITION_NED", timeout=2) is not None
            assert pending(stranger) == 0
        finally:
            stranger.close()
        assert sitl.stop() == 0
        st = sitl.link_stats()["sysid 1 offboard"]
    assert st["strangers"] == sent and st["peer_changes"] == 0


@pytest.mark.timeout(60)
def test_another_ground_station_takes_over_once_the_first_went_silent() -> None:
    with SitlProcess(1, listen_gcs=False) as sitl:
        c = sitl.conns[0]
        assert heartbeat_of(c, 1, timeout=15) is not None
        last_c = time.monotonic()  # the vehicle hears c no earlier; c says nothing after this command
        send_command(c, 1, CMD, (AV,))
        assert ack_of(c, CMD, timeout=3) is not None
        vehicle = vehicle_address(c)
        other = udp()
        other_mav = packer(254, 190)
        answered: list[float] = []
        try:
            def ask() -> bool:
                other.sendto(pack(request(), other_mav), vehicle)
                other.settimeout(0.2)
                try:
                    while True:
                        data = other.recv(65535)
                        if data:
                            answered.append(time.monotonic())
                            return True
                except TimeoutError:
                    return False
                finally:
                    other.settimeout(None)

            wait_for(ask, 15, interval=0.0, what="the second station to get an answer")
            assert answered[0] - last_c >= PEER_LOSS_S  # sitl-sim's default loss time
            # from now on c gets nothing: drop what reached it before the answer above, then
            # watch while the new peer gets two heartbeats
            pending(c.port)
            decoder = MAV.MAVLink(None)
            heartbeats = 0
            other.settimeout(3)
            while heartbeats < 2:
                msgs = decoder.parse_buffer(other.recv(65535)) or []
                heartbeats += sum(m.get_type() == "HEARTBEAT" for m in msgs)
            assert pending(c.port) == 0
        finally:
            other.close()
        assert sitl.stop() == 0
        st = sitl.link_stats()["sysid 1 offboard"]
    assert st["peer_changes"] == 1 and st["strangers"] >= 1


@pytest.mark.timeout(120)
def test_a_flood_at_one_vehicle_keeps_real_time_and_the_vehicle_answers() -> None:
    n_flood = 100_000
    packets = malformed(np.random.default_rng(7), n_flood)
    with SitlProcess(2, listen_gcs=False) as sitl:
        c = sitl.conns[0]
        for k in range(2):
            assert heartbeat_of(sitl.conns[k], k + 1, timeout=15) is not None
        send_command(c, 1, CMD, (AV,))
        assert ack_of(c, CMD, timeout=3) is not None  # pinned
        vehicle = vehicle_address(c)
        drops_before = softnet_drops()
        flooder = udp()
        done = threading.Event()

        def flood() -> None:
            try:
                for d in packets:
                    flooder.sendto(d, vehicle)
            finally:
                done.set()

        t = threading.Thread(target=flood, daemon=True)
        asked = answered_during = 0
        t.start()
        try:
            while not done.is_set():
                send_command(c, 1, CMD, (AV,))
                asked += 1
                answered_during += ack_of(c, CMD, timeout=0.5) is not None and not done.is_set()
        finally:
            t.join(60)
            flooder.close()
        lost_elsewhere = softnet_drops() - drops_before
        send_command(c, 1, CMD, (AV,))
        ack = ack_of(c, CMD, timeout=3)
        assert ack is not None and ack.result == MAV.MAV_RESULT_ACCEPTED
        # a heartbeat period later the vehicle has long read or lost everything the flood left queued
        assert heartbeat_of(c, 1, timeout=3) is not None and heartbeat_of(c, 1, timeout=3) is not None
        assert sitl.stop() == 0
        stopped = stopped_line(sitl)
        st = sitl.link_stats()["sysid 1 offboard"]
        other = sitl.link_stats()["sysid 2 offboard"]
    print(f"flood of {n_flood}: {st['strangers']} read, {st['kernel_drops']} dropped by the kernel, "
          f"{answered_during} of {asked} commands answered during it; {stopped}")
    assert answered_during >= 1
    assert stopped["overruns"] == 0 and stopped["dropped_s"] == 0.0
    assert stopped["throttled"] >= 1  # the read budget was reached: the bound, not luck, kept the time
    assert n_flood - lost_elsewhere <= st["strangers"] + st["kernel_drops"] <= n_flood
    assert st["garbage"] > 0 and st["truncated"] > 0 and st["bad_crc"] > 0 and st["unknown_id"] > 0
    assert other["strangers"] == 0 and other["kernel_drops"] == 0
