"""Several vehicles on one endpoint (``gcs.service.links.SharedEndpoint``), against real UDP sockets.

A bare socket plays the router (MAVProxy, mavlink-router, a radio): it sends the frames of
several sysids from one address, each packed by a pymavlink encoder of that vehicle. Another
socket plays a stranger. The links are read by ``LinkReader.poll`` on the test's thread.
"""

from __future__ import annotations

import contextlib
import socket
from collections.abc import Iterator
from typing import Any, NamedTuple

import numpy as np
import pytest
from conftest import free_port, wait_for

from gcs.service.links import (
    LinkConfig,
    LinkReader,
    SharedEndpoint,
    VehicleLink,
    endpoint_report,
    open_links,
    send_setpoints,
)
from protocol.mavlink import (
    GCS_COMPONENT_ID,
    GCS_SYSTEM_ID,
    Setpoint,
    SetpointBatch,
    SigningKey,
    mavlink,
    setpoint_from_msg,
    signing_timestamp_now,
    system_segments,
)

LOOPBACK = "127.0.0.1"
SYSIDS = (1, 2, 3)
STRANGER_SYSID = 9


def _mav(sysid: int, key: SigningKey | None = None, link_id: int = 0) -> Any:
    """An encoder of vehicle ``sysid``'s autopilot (signing with ``key`` if given)."""
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=mavlink.MAV_COMP_ID_AUTOPILOT1)
    if key is not None:
        mav.signing.secret_key = key.secret
        mav.signing.link_id = link_id
        mav.signing.timestamp = signing_timestamp_now()
        mav.signing.sign_outgoing = True
    return mav


def _heartbeat(mav: Any) -> bytes:
    return bytes(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                                   0, 0, mavlink.MAV_STATE_STANDBY, 3).pack(mav))


def _position(mav: Any, x: float) -> bytes:
    return bytes(mavlink.MAVLink_local_position_ned_message(0, x, 0.0, -1.0, 0.0, 0.0, 0.0).pack(mav))


class Router(NamedTuple):
    """The shared endpoint's links, their reader and a socket sending for every vehicle."""

    links: dict[int, VehicleLink]
    reader: LinkReader
    shared: SharedEndpoint
    port: int
    sock: socket.socket
    mavs: dict[int, Any]

    def send(self, data: bytes, sock: socket.socket | None = None) -> None:
        (sock or self.sock).sendto(data, (LOOPBACK, self.port))

    def poll_until(self, cond: Any, timeout: float = 5.0, what: str = "condition") -> Any:
        return wait_for(lambda: (self.reader.poll(), cond())[1], timeout, what=what)


def _received(sock: socket.socket) -> list[Any]:
    """Every frame waiting on ``sock`` now, decoded (no signature check)."""
    sock.setblocking(False)
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    out = []
    while True:
        try:
            data = sock.recv(65535)
        except BlockingIOError:
            return out
        out += [m for m in parser.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]


@contextlib.contextmanager
def _router(cfgs: list[LinkConfig], mavs: dict[int, Any], port: int) -> Iterator[Router]:
    links = open_links(cfgs)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.bind((LOOPBACK, 0))
    try:
        reader = LinkReader(links)
        shared = links[0].shared
        assert shared is not None and all(link.shared is shared for link in links)
        yield Router({link.cfg.sysid: link for link in links}, reader, shared, port, tx, mavs)
    finally:
        tx.close()
        for link in links:
            link.close()


@pytest.fixture
def router() -> Iterator[Router]:
    port = free_port()
    cfgs = [LinkConfig(sysid=k, endpoint=f"udpin:{LOOPBACK}:{port}", link_loss_s=1.0) for k in SYSIDS]
    with _router(cfgs, {k: _mav(k) for k in (*SYSIDS, STRANGER_SYSID)}, port) as r:
        yield r


def test_a_datagram_is_cut_by_its_frames_source_systems() -> None:
    one, two = _mav(1), _mav(2)
    a, b, c = _heartbeat(one), _position(one, 1.0), _heartbeat(two)
    data = b"junk" + a + b + c + b"\xfd\x09"
    assert [(s.sysid, s.data, s.frames) for s in system_segments(data)] == [
        (1, b"junk" + a + b, 2), (2, c + b"\xfd\x09", 1)]
    assert system_segments(a) == [(1, a, 1)]
    assert system_segments(b"\xfd\x01") == [(None, b"\xfd\x01", 0)]


def test_frames_go_to_their_vehicles_link_and_a_strangers_are_counted_never_answered(router: Router) -> None:
    """One socket for three vehicles: each link sees its own vehicle only, the endpoint answers the
    router's address alone, a sysid not on the endpoint and a stranger's address get nothing."""
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stranger.bind((LOOPBACK, 0))
    try:
        for k in SYSIDS:
            router.send(_heartbeat(router.mavs[k]))
        router.poll_until(lambda: all(link.snapshot().link_up for link in router.links.values()),
                          what="every link up through the router")
        assert router.shared.peer == router.sock.getsockname()
        # Positions, one datagram holding two vehicles' frames, and a system the endpoint does not know.
        router.send(_position(router.mavs[1], 1.0) + _position(router.mavs[2], 2.0))
        router.send(_position(router.mavs[3], 3.0))
        for _ in range(4):
            router.send(_heartbeat(router.mavs[STRANGER_SYSID]))
        router.send(_heartbeat(_mav(1)), stranger)   # the address is a stranger's, whatever it says
        router.send(b"\xfd\x01")                     # no whole frame: the endpoint's own garbage
        router.poll_until(lambda: all(router.links[k].snapshot().pos_enu is not None for k in SYSIDS)
                          and router.shared.stats().stranger_sysids.get(STRANGER_SYSID) == 4
                          and router.shared.stats().stranger >= 1 and router.shared.stats().truncated == 1,
                          what="positions and strangers counted")
        for k in SYSIDS:
            assert router.links[k].snapshot().pos_enu[1] == pytest.approx(float(k))  # NED x is ENU y
            st = router.links[k].stats()
            assert st.wrong_sysid == 0 and st.stranger == 0 and st.dropped == 0, (k, st)
        # Replies: set-points and heartbeats of the station, to the router only, one per vehicle.
        n = len(SYSIDS)
        batch = SetpointBatch(list(SYSIDS), [(float(k), 0.0, 2.0) for k in SYSIDS], np.zeros((n, 3)),
                              np.zeros((n, 3)), np.zeros(n))
        assert send_setpoints(batch, router.links) == []
        targets: dict[int, list[Any]] = {}

        def every_setpoint() -> bool:
            for m in _received(router.sock):
                targets.setdefault(getattr(m, "target_system", -1), []).append(m)
            return all(any(m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" for m in targets.get(k, ()))
                       for k in SYSIDS)

        router.poll_until(every_setpoint, what="a set-point for each vehicle at the router")
        for k in SYSIDS:
            sp = next(m for m in targets[k] if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED")
            assert (sp.get_srcSystem(), sp.get_srcComponent()) == (GCS_SYSTEM_ID, GCS_COMPONENT_ID)
            assert setpoint_from_msg(sp).pos_enu == pytest.approx((float(k), 0.0, 2.0))
        assert STRANGER_SYSID not in targets
        assert _received(stranger) == []
        report = endpoint_report(router.shared)
        assert report["sysids"] == list(SYSIDS) and report["pins"] == 1
        assert report["stranger_sysids"] == {str(STRANGER_SYSID): 4}
        assert report["peer"] == "{}:{}".format(*router.sock.getsockname())
    finally:
        stranger.close()


def test_link_loss_is_per_vehicle_and_the_endpoint_moves_only_once_every_link_is_lost(router: Router) -> None:
    for k in SYSIDS:
        router.send(_heartbeat(router.mavs[k]))
    router.poll_until(lambda: all(link.snapshot().link_up for link in router.links.values()),
                      what="every link up")
    # Vehicle 2 goes quiet: its link alone is lost.
    keep = (1, 3)

    def lost_2() -> bool:
        for k in keep:
            router.send(_heartbeat(router.mavs[k]))
        return not router.links[2].snapshot().link_up

    router.poll_until(lost_2, what="vehicle 2's link lost")
    assert all(router.links[k].snapshot().link_up for k in keep)
    assert router.links[2].snapshot().link_losses == 1
    # While 1 and 3 are up, vehicle 2's heartbeat from another address does not move the endpoint.
    moved = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    moved.bind((LOOPBACK, 0))
    try:
        before = router.shared.stats().stranger
        router.send(_heartbeat(router.mavs[2]), moved)
        router.poll_until(lambda: router.shared.stats().stranger > before, what="the heartbeat refused")
        assert router.shared.peer == router.sock.getsockname() and not router.links[2].snapshot().link_up
        # Once every link is lost, a heartbeat from the new address moves the endpoint for all of them.
        router.poll_until(lambda: not any(link.snapshot().link_up for link in router.links.values()),
                          what="every link lost")
        router.send(_heartbeat(router.mavs[3]), moved)
        router.poll_until(lambda: router.shared.peer == moved.getsockname(), what="the endpoint moved")
        assert router.links[3].snapshot().link_up and router.shared.stats().pins == 2
    finally:
        moved.close()


def test_each_vehicle_is_verified_and_signs_with_its_own_key_and_stream() -> None:
    """Vehicle 1 and 2 have keys of their own, 3 shares 1's on another link id: a frame signed with
    another vehicle's key is refused, each one's own accepted, and what the station sends each
    verifies with that vehicle's key."""
    port = free_port()
    keys = {1: SigningKey(b"\x01" * 32), 2: SigningKey(b"\x02" * 32), 3: SigningKey(b"\x01" * 32)}
    cfgs = [LinkConfig(sysid=k, endpoint=f"udpin:{LOOPBACK}:{port}", signing_key=keys[k], link_id=k)
            for k in SYSIDS]
    with _router(cfgs, {k: _mav(k, keys[k], link_id=7) for k in SYSIDS}, port) as r:
        for k in SYSIDS:
            r.send(_heartbeat(r.mavs[k]))
        r.poll_until(lambda: all(link.snapshot().link_up for link in r.links.values()), what="links up")
        forged = _mav(2, keys[1], link_id=8)   # vehicle 2's sysid, vehicle 1's key
        r.send(_position(forged, 9.0))
        for k in SYSIDS:
            r.send(_position(r.mavs[k], float(k)))
        r.poll_until(lambda: all(r.links[k].snapshot().pos_enu is not None for k in SYSIDS)
                     and r.links[2].stats().rejected_signature == 1, what="positions and the forgery")
        assert r.links[2].snapshot().pos_enu[1] == pytest.approx(2.0)
        assert r.links[1].stats().rejected_signature == r.links[3].stats().rejected_signature == 0
        for link in r.links.values():
            link.send_setpoint(Setpoint(pos_enu=(0.0, 0.0, 2.0)))
        frames: list[Any] = []

        def every_one() -> bool:
            frames.extend(_received(r.sock))
            return {m.target_system for m in frames if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"} \
                >= set(SYSIDS)

        r.poll_until(every_one, what="a set-point for each vehicle")
        for k in SYSIDS:
            check = mavlink.MAVLink(None)
            check.signing.secret_key = keys[k].secret
            sp = next(m for m in frames
                      if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and m.target_system == k)
            buf = bytearray(sp.get_msgbuf())
            assert buf[2] & mavlink.MAVLINK_IFLAG_SIGNED and buf[-13] == k   # its own link id
            assert check.decode(buf).get_type() == "SET_POSITION_TARGET_LOCAL_NED"   # its own key
            other = mavlink.MAVLink(None)
            other.signing.secret_key = keys[2 if k != 2 else 1].secret
            with pytest.raises(mavlink.MAVError, match="signature"):
                other.decode(buf)


def test_one_key_and_one_link_id_on_a_shared_endpoint_is_refused() -> None:
    port = free_port()
    key = SigningKey(b"\x05" * 32)
    with pytest.raises(ValueError, match="own link_id"):
        open_links([LinkConfig(sysid=k, endpoint=f"udpin:{LOOPBACK}:{port}", signing_key=key)
                    for k in (1, 2)])
    # The port was given back: a link of its own opens on it.
    VehicleLink(LinkConfig(sysid=1, endpoint=f"udpin:{LOOPBACK}:{port}")).close()


def test_the_shared_socket_closes_with_its_last_link_and_started_links_share_one_reader() -> None:
    port = free_port()
    links = open_links([LinkConfig(sysid=k, endpoint=f"udpin:{LOOPBACK}:{port}") for k in SYSIDS]
                       + [LinkConfig(sysid=4, endpoint=f"udpin:{LOOPBACK}:{free_port()}")])
    shared = links[0].shared
    assert shared is not None and links[3].shared is None and shared.sysids == list(SYSIDS)
    for link in links:
        link.start()
    assert links[0]._reader is links[1]._reader is links[2]._reader is shared._reader
    for link in links[:2]:
        link.close()
    assert shared.socket.fileno() >= 0 and shared._reader is links[2]._reader
    links[2].close()
    links[3].close()
    assert shared.socket.fileno() < 0
