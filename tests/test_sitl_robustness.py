"""Malformed traffic is counted and dropped, never fatal; valid traffic keeps flowing during a flood.

The first tests drive one ``MavEndpoint`` directly over real UDP loopback and check
each kind of bad datagram lands in the right counter. The last one floods a running
sitl-sim with 10^5 malformed packets while a pymavlink ground station keeps talking
to it, and accounts for every flood packet: counted by the vehicle, or dropped by
the kernel when the socket buffer was full (read from /proc/net/udp).
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import free_port, wait_for
from hypothesis import given, settings
from hypothesis import strategies as st
from sitl_helpers import MAV, SitlProcess, ack_of, heartbeat_of, recv_until, send_command

from protocol.world import load_scenario
from sitl_sim.endpoint import MavEndpoint
from sitl_sim.node import NodeConfig, NodeStats, SitlNode

AV = MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION
Pair = tuple[MavEndpoint, socket.socket]


def frame(msg: Any, src: int = 255, comp: int = 190, v1: bool = False) -> bytes:
    return bytes(msg.pack(MAV.MAVLink(None, srcSystem=src, srcComponent=comp), force_mavlink1=v1))


def heartbeat() -> Any:
    return MAV.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)


def bad_crc(data: bytes) -> bytes:
    b = bytearray(data)
    b[-1] ^= 0xFF
    return bytes(b)


def unknown_id(data: bytes, msgid: int = 0xABCDE) -> bytes:
    b = bytearray(data)
    b[7:10] = msgid.to_bytes(3, "little")
    return bytes(b)


@pytest.fixture
def endpoint() -> Iterator[Pair]:
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client.bind(("127.0.0.1", 0))
    ep = MavEndpoint("test", ("127.0.0.1", 0), client.getsockname(), sysid=1)
    try:
        yield ep, client
    finally:
        ep.close()
        client.close()


def feed(ep: MavEndpoint, client: socket.socket, datagrams: list[bytes]) -> list[Any]:
    before = ep.stats.datagrams
    for d in datagrams:
        client.sendto(d, ep.local_address)
    got: list[Any] = []
    wait_for(lambda: got.extend(ep.receive()) or ep.stats.datagrams - before >= len(datagrams), 5,
             what="datagrams read")
    return got


@pytest.mark.timeout(30)
def test_each_kind_of_bad_datagram_has_its_counter(endpoint: Pair) -> None:
    ep, client = endpoint
    good = frame(heartbeat())
    assert [m.get_type() for m in feed(ep, client, [good])] == ["HEARTBEAT"]
    assert feed(ep, client, [b"\x00\x01garbage" * 10, b"", bytes(65000)]) == []
    assert ep.stats.garbage == 3
    assert feed(ep, client, [good[: len(good) // 2]]) == []
    assert ep.stats.truncated == 1
    assert feed(ep, client, [bad_crc(good)]) == []
    assert ep.stats.bad_crc == 1
    assert feed(ep, client, [unknown_id(good)]) == []
    assert ep.stats.unknown_id == 1
    assert ep.stats.dropped == 6
    assert ep.stats.messages == 1


@pytest.mark.timeout(30)
def test_truncated_frame_never_swallows_the_next_datagram(endpoint: Pair) -> None:
    ep, client = endpoint
    good = frame(heartbeat())
    got = feed(ep, client, [good[:5], good, good[:-3], good])
    assert [m.get_type() for m in got] == ["HEARTBEAT", "HEARTBEAT"]
    assert ep.stats.truncated == 2


@pytest.mark.timeout(30)
def test_several_frames_garbage_prefix_and_mavlink1_in_one_datagram(endpoint: Pair) -> None:
    ep, client = endpoint
    hb = frame(heartbeat())
    v1 = frame(heartbeat(), v1=True)
    got = feed(ep, client, [hb + hb, b"junk" + hb, v1, hb + b"\x00\x00tail"])
    assert [m.get_type() for m in got] == ["HEARTBEAT"] * 5
    assert ep.stats.garbage == 2


@pytest.mark.timeout(30)
def test_peer_follows_the_last_valid_sender_only(endpoint: Pair) -> None:
    ep, client = endpoint
    other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    other.bind(("127.0.0.1", 0))
    try:
        feed(ep, other, [b"garbage from elsewhere", bad_crc(frame(heartbeat()))])
        assert ep.peer == client.getsockname()
        feed(ep, other, [frame(heartbeat())])
        assert ep.peer == other.getsockname()
    finally:
        other.close()


def kernel_drops(port: int) -> int | None:
    """Datagrams the kernel dropped on the UDP socket bound to ``port`` (None without /proc/net/udp)."""
    row = _udp_row(port)
    return None if row is None else row[1]


def queued_bytes(port: int) -> int | None:
    """Bytes waiting in the receive queue of the UDP socket bound to ``port`` (None without /proc/net/udp)."""
    row = _udp_row(port)
    return None if row is None else row[0]


def _udp_row(port: int) -> tuple[int, int] | None:
    p = Path("/proc/net/udp")
    if not p.exists():
        return None
    queued = drops = 0
    for line in p.read_text().splitlines()[1:]:
        cols = line.split()
        if int(cols[1].split(":")[1], 16) == port:
            queued += int(cols[4].split(":")[1], 16)
            drops += int(cols[-1])
    return queued, drops


@pytest.mark.timeout(90)
def test_flood_of_malformed_packets_leaves_the_vehicle_answering() -> None:
    n_flood = 100_000
    rng = np.random.default_rng(7)
    hb = frame(heartbeat())
    kinds = [
        lambda: rng.bytes(int(rng.integers(1, 40))).replace(b"\xfd", b"").replace(b"\xfe", b"") or b"\x00",
        lambda: hb[: int(rng.integers(1, len(hb) - 1))],
        lambda: bad_crc(hb),
        lambda: unknown_id(hb, int(rng.integers(20000, 0xFFFFFF))),
    ]
    packets = [kinds[k % 4]() for k in range(n_flood)]
    with SitlProcess(1, listen_gcs=False) as sitl:
        c = sitl.conns[0]
        assert heartbeat_of(c, 1, timeout=15) is not None
        (vehicle,) = c.clients
        port = vehicle[1]
        drops_before = kernel_drops(port) or 0
        flooder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        done = threading.Event()

        def flood() -> None:
            try:
                for k in range(0, n_flood, 1000):
                    for d in packets[k:k + 1000]:
                        flooder.sendto(d, vehicle)
                    time.sleep(0.02)  # ~50k packets/s: a flood, not a kernel-buffer benchmark
            finally:
                done.set()

        t = threading.Thread(target=flood, daemon=True)
        sent = acked_during = 0
        boot_ms = []
        t.start()
        try:
            while not done.is_set():
                send_command(c, 1, MAV.MAV_CMD_REQUEST_MESSAGE, (AV,))
                sent += 1
                ack = ack_of(c, MAV.MAV_CMD_REQUEST_MESSAGE, timeout=0.2)
                acked_during += ack is not None and not done.is_set()
                lpn = recv_until(c, "LOCAL_POSITION_NED", timeout=0.05)
                if lpn is not None:
                    boot_ms.append(lpn.time_boot_ms)
        finally:
            t.join(30)
            flooder.close()
        assert acked_during >= 1, "no command answered during the flood"
        assert len(boot_ms) >= 2 and boot_ms[-1] > boot_ms[0], "the simulation stalled"
        # after the flood, the vehicle answers at once
        send_command(c, 1, MAV.MAV_CMD_REQUEST_MESSAGE, (AV,))
        ack = ack_of(c, MAV.MAV_CMD_REQUEST_MESSAGE, timeout=3)
        assert ack is not None and ack.result == MAV.MAV_RESULT_ACCEPTED
        assert heartbeat_of(c, 1, timeout=3) is not None
        # The vehicle reads a bounded number of datagrams per tick: what is still queued when it
        # stops would be neither counted nor dropped.
        if queued_bytes(port) is not None:
            wait_for(lambda: queued_bytes(port) == 0, 20, what="the vehicle's socket drained")
        drops = kernel_drops(port)
        assert sitl.stop() == 0
        st = sitl.link_stats()["sysid 1 offboard"]
    counted = st["garbage"] + st["truncated"] + st["bad_crc"] + st["unknown_id"] + st["malformed"]
    assert st["bad_crc"] > 0 and st["truncated"] > 0 and st["unknown_id"] > 0 and st["garbage"] > 0
    if drops is not None:
        lost = drops - drops_before
        print(f"flood of {n_flood}: {counted} counted by the vehicle, {lost} lost in the kernel, "
              f"{acked_during} commands answered during the flood")
        # every flood packet is accounted for: counted and dropped by the vehicle, or lost in the kernel
        # (which may also have lost some of the ground station's own packets)
        assert n_flood <= counted + lost <= n_flood + sent + 200
    else:
        assert counted >= n_flood // 2


# --------------------------------------------------------------------------- the autopilot on its own

_FLOATS = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32),
                    st.sampled_from([0.0, 1.0, -1.0, 6.0, 4.0, 3.0, 21196.0, 1e38, -1e38]))
_COMMANDS = [400, 22, 21, 20, 192, 176, 512, 511, 510, 410, 520, 246, 31010, 0, 65535]
_PARAMS = [b"MIS_TAKEOFF_ALT", b"COM_OF_LOSS_T", b"MAV_SYS_ID", b"COM_OBL_ACT", b"NOPE", b"", b"\xff\xfe"]


def _messages() -> st.SearchStrategy[Any]:
    def cmd(c: int, target: int, ps: list[float]) -> Any:
        return MAV.MAVLink_command_long_message(target, 1, c, 0, *ps)

    def cmd_int(c: int, frame_: int, x: int, y: int, ps: list[float]) -> Any:
        return MAV.MAVLink_command_int_message(1, 1, frame_, c, 0, 0, *ps[:4], x, y, ps[4])

    def sp(mask: int, frame_: int, vals: list[float]) -> Any:
        return MAV.MAVLink_set_position_target_local_ned_message(0, 1, 1, frame_, mask, *vals)

    def pset(name: bytes, value: float, ptype: int) -> Any:
        return MAV.MAVLink_param_set_message(1, 1, name, value, ptype)

    def pread(name: bytes, index: int) -> Any:
        return MAV.MAVLink_param_request_read_message(1, 1, name, index)

    i32 = st.integers(-(2**31), 2**31 - 1)
    return st.one_of(
        st.builds(cmd, st.sampled_from(_COMMANDS), st.sampled_from([0, 1, 2]), st.lists(_FLOATS, min_size=7,
                                                                                      max_size=7)),
        st.builds(cmd_int, st.sampled_from(_COMMANDS), st.sampled_from([0, 1, 3, 5, 6, 8]), i32, i32,
                  st.lists(_FLOATS, min_size=5, max_size=5)),
        st.builds(sp, st.integers(0, 0xFFFF), st.sampled_from([1, 7, 8, 9]), st.lists(_FLOATS, min_size=11,
                                                                                      max_size=11)),
        st.builds(pset, st.sampled_from(_PARAMS), _FLOATS, st.sampled_from([0, 6, 9, 10])),
        st.builds(pread, st.sampled_from(_PARAMS), st.integers(-3, 40)),
        st.just(MAV.MAVLink_param_request_list_message(1, 1)),
    )


@settings(derandomize=True, max_examples=400, deadline=None)
@given(msgs=st.lists(_messages(), min_size=1, max_size=25), landed=st.booleans(),
       z=st.floats(0.0, 12.0), speed=st.floats(-30.0, 30.0))
def test_autopilot_survives_any_command_sequence(msgs: list[Any], landed: bool, z: float,
                                                 speed: float) -> None:
    """Whatever arrives, the autopilot answers without raising, every reply packs, every setpoint is
    finite or NaN (its "not used" value), and an armed vehicle never gets a position outside the fence."""
    from protocol.world import load_scenario
    from sitl_sim.autopilot import Autopilot, AutopilotConfig, VehicleSnapshot

    scn = load_scenario("paper")
    ap = Autopilot(AutopilotConfig.from_scenario(scn, 1, (-3.0, -2.0, 0.0)))
    packer = MAV.MAVLink(None, srcSystem=1, srcComponent=1)
    state = VehicleSnapshot(np.array([-3.0, -2.0, z]), np.array([speed, 0.0, 0.0]), np.eye(3), np.zeros(3),
                            landed)
    lo, hi = np.array(scn.workspace.min), np.array(scn.workspace.max)
    t = 0.0
    for m in msgs:
        m.pack(MAV.MAVLink(None, srcSystem=255, srcComponent=190))  # as if received: header fields set
        for reply in ap.handle(m, t):
            reply.pack(packer)
        t += 0.01
        out = ap.tick(t, state)
        for msg in out.messages:
            msg.pack(packer)
        sp = out.setpoint
        vals = np.array([*sp.pos_enu, *sp.vel_enu, *sp.acc_enu, sp.yaw_enu, sp.yaw_rate_enu])
        assert not np.isinf(vals).any()
        pos = np.array(sp.pos_enu)
        ok = np.isnan(pos) | ((pos >= lo - 1e-9) & (pos <= hi + 1e-9))
        assert ok.all() or not out.armed, pos


def _run_with_a_stall(stall_s: float, **kw: Any) -> tuple[NodeStats, float]:
    """Run a one-vehicle node (no Zenoh) whose loop stalls once for ``stall_s``; (stats, sim t).

    The stall is real: the loop's own stop check blocks for that long, as a GC pause or a busy
    machine would block the loop.
    """
    cfg = NodeConfig(1, load_scenario("paper"), base_port=free_port(), gcs_port=free_port(),
                     bind_host="127.0.0.1", zenoh_connect=(), **kw)
    loops = 0

    def should_stop() -> bool:
        nonlocal loops
        loops += 1
        if loops == 20:
            time.sleep(stall_s)   # the fault injected, not a synchronisation
        return loops > 80

    with SitlNode(cfg) as node:
        stats = node.run(should_stop)
        return stats, node.sim.t


@pytest.mark.timeout(30)
def test_a_stall_is_stepped_through_and_only_a_long_one_drops_time() -> None:
    # 0.4 s is four times what the node used to drop: the detectors keep counting through it, so
    # the count batches stay contiguous in Unix time (nothing dropped shifts their offset).
    stats, t = _run_with_a_stall(0.4)
    assert stats.max_lag_s >= 0.4
    assert stats.overruns == 0 and stats.dropped_sim_s == 0.0
    assert t >= 0.4 + 0.01 * 60                 # the stalled time was simulated
    # beyond the bound the excess is dropped and counted, never spiralling
    stats, _ = _run_with_a_stall(1.0, max_backlog_s=0.3)
    assert stats.overruns >= 1 and stats.dropped_sim_s >= 1.0 - 0.3 - 0.02
    with pytest.raises(ValueError, match="max_backlog_s"):
        NodeConfig(1, load_scenario("paper"), max_backlog_s=-1.0)


def test_a_fleet_spreads_its_telemetry_over_the_ticks() -> None:
    """Vehicles stream at phases of their own (as vehicles booted at different times), so a fleet's
    positions do not all arrive in one tick; each vehicle keeps its rate."""
    from protocol.world import load_scenario
    from sitl_sim.autopilot import Autopilot, AutopilotConfig, VehicleSnapshot

    scn = load_scenario("paper")
    fleet = [Autopilot(AutopilotConfig.from_scenario(scn, k + 1, (-3.0 + k, -2.0, 0.0))) for k in range(10)]
    per_tick: list[int] = []
    per_vehicle = [0] * len(fleet)
    for i in range(1, 301):  # 3 s at 100 Hz
        n = 0
        for k, ap in enumerate(fleet):
            state = VehicleSnapshot(np.array([-3.0 + k, -2.0, 0.0]), np.zeros(3), np.eye(3), np.zeros(3),
                                    True)
            lpn = sum(m.get_type() == "LOCAL_POSITION_NED" for m in ap.tick(0.01 * i, state).messages)
            per_vehicle[k] += lpn
            n += lpn
        per_tick.append(n)
    assert max(per_tick) <= 7  # of 10: at 30 Hz a 100 Hz tick would otherwise carry all ten
    assert all(88 <= c <= 91 for c in per_vehicle), per_vehicle
