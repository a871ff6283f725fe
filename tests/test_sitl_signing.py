"""MAVLink 2 signing on sitl-sim links (``--signing-key``): accept, reject, replay, forged timestamp.

The ground station is pymavlink with the same key (``protocol.mavlink.setup_signing``);
unsigned, wrongly signed, replayed and forged packets are packed by hand with a
second pymavlink packer and sent from the ground station's own socket, so they
come from the very address and stream (sysid 255, compid 190, link 0) the
genuine packets use.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sitl_helpers import MAV, SitlProcess, ack_of, command, heartbeat_of, recv_until

from protocol.mavlink import SigningKey, load_signing_key, setup_signing, signing_timestamp_now

AV = MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION
CMD = MAV.MAV_CMD_REQUEST_MESSAGE


@pytest.fixture(scope="module")
def key_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    p = tmp_path_factory.mktemp("signing") / "fleet.key"
    p.write_text(np.random.default_rng(20261214).bytes(32).hex())
    return p


@pytest.fixture(scope="module")
def sitl(key_file: Path) -> Iterator[SitlProcess]:
    key = load_signing_key(key_file)
    with SitlProcess(1, args=["--signing-key", str(key_file)], listen_gcs=False,
                     signing=lambda c: setup_signing(c, key)) as s:
        assert heartbeat_of(s.conns[0], 1, timeout=15) is not None
        yield s


def packer(secret: bytes | None, timestamp: int | None = None) -> Any:
    """A pymavlink packer as the GCS (255/190, link 0); signing with ``secret`` if given."""
    mav = MAV.MAVLink(None, srcSystem=255, srcComponent=190)
    if secret is not None:
        mav.signing.secret_key = secret
        mav.signing.sign_outgoing = True
        mav.signing.link_id = 0
        mav.signing.timestamp = signing_timestamp_now() if timestamp is None else timestamp
    return mav


def request_av(confirmation: int = 0) -> Any:
    nan = math.nan
    return MAV.MAVLink_command_long_message(1, 1, CMD, confirmation, AV, nan, nan, nan, nan, nan, nan)


def send_raw(s: SitlProcess, data: bytes) -> None:
    c = s.conns[0]
    (vehicle,) = c.clients  # pymavlink's udpin learns the sender's address
    c.port.sendto(data, vehicle)


def no_ack(s: SitlProcess, timeout: float = 0.8) -> bool:
    return ack_of(s.conns[0], CMD, timeout=timeout) is None


@pytest.mark.timeout(60)
def test_signed_command_is_accepted_and_replies_are_signed(sitl: SitlProcess) -> None:
    c = sitl.conns[0]
    assert command(c, 1, CMD, (AV,)) == MAV.MAV_RESULT_ACCEPTED
    av = recv_until(c, "AUTOPILOT_VERSION", timeout=2)
    assert av is not None and av.get_signed()
    hb = recv_until(c, "HEARTBEAT", timeout=2)
    assert hb is not None and hb.get_signed()


@pytest.mark.timeout(60)
def test_unsigned_and_wrongly_signed_commands_are_dropped(sitl: SitlProcess) -> None:
    send_raw(sitl, request_av().pack(packer(None)))
    assert no_ack(sitl)
    send_raw(sitl, request_av().pack(packer(bytes(32))))
    assert no_ack(sitl)
    assert command(sitl.conns[0], 1, CMD, (AV,)) == MAV.MAV_RESULT_ACCEPTED


@pytest.mark.timeout(60)
def test_unsigned_param_set_and_setpoints_are_dropped(sitl: SitlProcess, key_file: Path) -> None:
    c = sitl.conns[0]
    send_raw(sitl, MAV.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", 7.0,
                                                 MAV.MAV_PARAM_TYPE_REAL32).pack(packer(None)))
    c.mav.param_request_read_send(1, 1, b"MIS_TAKEOFF_ALT", -1)
    pv = recv_until(c, "PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT", timeout=2)
    assert pv is not None and pv.param_value == pytest.approx(2.5)
    sp = MAV.MAVLink_set_position_target_local_ned_message(0, 1, 1, MAV.MAV_FRAME_LOCAL_NED, 0x09F8, 0, 0, -2,
                                                           0, 0, 0, 0, 0, 0, 0, 0)
    unsigned = packer(None)
    for _ in range(10):
        send_raw(sitl, sp.pack(unsigned))
    # the unsigned stream does not count as a setpoint stream
    assert command(c, 1, MAV.MAV_CMD_DO_SET_MODE, (1, 6, 0)) == MAV.MAV_RESULT_TEMPORARILY_REJECTED


@pytest.mark.timeout(60)
def test_replayed_command_is_dropped(sitl: SitlProcess) -> None:
    c = sitl.conns[0]
    data = bytes(request_av().pack(c.mav))  # signed with the genuine key and stream
    send_raw(sitl, data)
    assert ack_of(c, CMD, timeout=1.0) is not None
    send_raw(sitl, data)
    assert no_ack(sitl)


@pytest.mark.timeout(60)
def test_forged_future_timestamp_does_not_lock_out_the_ground_station(sitl: SitlProcess) -> None:
    far_future = signing_timestamp_now() + 100 * 365 * 24 * 3600 * 100_000
    forger = packer(np.random.default_rng(1).bytes(32), timestamp=far_future)
    send_raw(sitl, request_av().pack(forger))
    assert no_ack(sitl)
    # the genuine ground station, whose timestamps are far below the forged one, still gets through
    for _ in range(3):
        assert command(sitl.conns[0], 1, CMD, (AV,)) == MAV.MAV_RESULT_ACCEPTED


@pytest.mark.timeout(60)
def test_rejections_are_counted(sitl: SitlProcess, key_file: Path) -> None:
    c = sitl.conns[0]
    unsigned = packer(None)
    wrong = packer(SigningKey(bytes(range(32))).secret)
    for _ in range(5):
        send_raw(sitl, request_av().pack(unsigned))
    for _ in range(4):
        send_raw(sitl, request_av().pack(wrong))
    replay = bytes(request_av().pack(c.mav))
    for _ in range(3):
        send_raw(sitl, replay)
    send_raw(sitl, MAV.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(unsigned))
    assert command(c, 1, CMD, (AV,)) == MAV.MAV_RESULT_ACCEPTED  # everything above has been read by now
    assert sitl.stop() == 0
    stats = sitl.link_stats()["sysid 1 offboard"]
    assert stats["rejected_unsigned"] >= 5
    assert stats["rejected_bad_signature"] >= 4
    assert stats["rejected_replay"] >= 2
    assert stats["accepted_unsigned"] >= 1          # the unsigned HEARTBEAT, as PX4
    assert stats["accepted_signed"] >= 3
    assert stats["rejected_signature"] == (stats["rejected_unsigned"] + stats["rejected_bad_signature"]
                                           + stats["rejected_replay"])
