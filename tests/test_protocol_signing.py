"""MAVLink 2 signing in protocol/mavlink/, over real UDP loopback links.

Keys are generated here; none is committed.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Iterator
from pathlib import Path

import pytest
from conftest import free_port, wait_for

from protocol.mavlink import (
    SigningKey,
    SigningKeyError,
    connect,
    load_signing_key,
    mavlink,
    setup_signing,
    signing_timestamp_now,
)


@pytest.fixture
def key() -> SigningKey:
    return SigningKey(os.urandom(32), "test")


# --------------------------------------------------------------------------- key files


def test_load_raw_and_hex_key_files(tmp_path: Path) -> None:
    secret = os.urandom(32)
    raw = tmp_path / "raw.key"
    raw.write_bytes(secret)
    hexfile = tmp_path / "hex.key"
    hexfile.write_text(secret.hex().upper() + "\n")
    assert load_signing_key(raw).secret == secret
    assert load_signing_key(hexfile).secret == secret
    assert load_signing_key(raw) == load_signing_key(hexfile)


@pytest.mark.parametrize(
    "content", [b"", b"\x00" * 31, b"\x00" * 33, b"ab" * 31, b"zz" * 32, b"00" * 33, b"0x" + b"00" * 31]
)
def test_malformed_key_file_names_the_file(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "fleet.key"
    path.write_bytes(content)
    with pytest.raises(SigningKeyError, match=r"fleet\.key") as err:
        load_signing_key(path)
    assert "32 raw bytes or 64 hexadecimal" in str(err.value)


def test_missing_key_file(tmp_path: Path) -> None:
    with pytest.raises(SigningKeyError, match="does not exist"):
        load_signing_key(tmp_path / "nope.key")


def test_key_never_shown(tmp_path: Path) -> None:
    secret = os.urandom(32)
    path = tmp_path / "k.key"
    path.write_text(secret.hex())
    key = load_signing_key(path)
    for text in (repr(key), str(key), f"{key}", repr([key])):
        assert secret.hex() not in text.lower()
        assert str(secret) not in text
    assert key.fingerprint in repr(key)
    with pytest.raises(TypeError):
        import pickle

        pickle.dumps(key)
    # A near-miss file's error does not echo its content either.
    bad = tmp_path / "bad.key"
    bad.write_text(secret.hex() + "00")
    with pytest.raises(SigningKeyError) as err:
        load_signing_key(bad)
    assert secret.hex() not in str(err.value)


# --------------------------------------------------------------------------- signed links


class Sender:
    """Raw UDP sender of hand-built MAVLink 2 packets, signed or not."""

    def __init__(self, port: int, sysid: int = 255, compid: int = 190) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.addr = ("127.0.0.1", port)
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)

    def sign_with(self, secret: bytes | None, timestamp: int | None = None, link_id: int = 0) -> None:
        self.mav.signing.secret_key = secret
        self.mav.signing.sign_outgoing = secret is not None
        self.mav.signing.link_id = link_id
        self.mav.signing.timestamp = signing_timestamp_now() if timestamp is None else timestamp

    def packet(self, msg) -> bytes:
        return msg.pack(self.mav)

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, self.addr)

    def command(self, n: int = 0) -> bytes:
        data = self.packet(mavlink.MAVLink_command_long_message(1, 1, 400, n, 1, 0, 0, 0, 0, 0, 0))
        self.send(data)
        return data

    def heartbeat(self) -> None:
        self.send(self.packet(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)))

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def signed_receiver(key: SigningKey) -> Iterator[tuple[object, object, Sender]]:
    port = free_port()
    conn = connect(f"udpin:127.0.0.1:{port}", source_system=1, source_component=1)
    stats = setup_signing(conn, key)
    sender = Sender(port)
    try:
        yield conn, stats, sender
    finally:
        sender.close()
        conn.close()


def received(conn, kind: str) -> list:
    """Drain the receive buffer; return the messages of ``kind`` (BAD_DATA included on request)."""
    out = []
    while (msg := conn.recv_msg()) is not None:
        if msg.get_type() == kind:
            out.append(msg)
    return out


def collect(conn, kind: str, count: int, timeout: float = 5.0) -> list:
    got: list = []
    wait_for(lambda: got.extend(received(conn, kind)) or len(got) >= count, timeout, what=f"{count} {kind}")
    return got


@pytest.mark.timeout(30)
def test_signed_link_accepts_signed_rejects_unsigned_and_wrong_key(signed_receiver, key) -> None:
    conn, stats, sender = signed_receiver
    sender.sign_with(key.secret)
    sender.command(1)
    assert collect(conn, "COMMAND_LONG", 1)[0].confirmation == 1
    assert stats.accepted_signed == 1

    sender.sign_with(None)
    sender.command(2)
    wait_for(lambda: received(conn, "COMMAND_LONG") == [] and stats.rejected_unsigned == 1, 5,
             what="unsigned command rejected")

    sender.sign_with(os.urandom(32))
    sender.command(3)
    wait_for(lambda: received(conn, "COMMAND_LONG") == [] and stats.rejected_bad_signature == 1, 5,
             what="wrongly signed command rejected")
    assert stats.rejected == 2
    assert stats.by_msgid == {mavlink.MAVLINK_MSG_ID_COMMAND_LONG: 2}


@pytest.mark.timeout(30)
def test_unsigned_heartbeat_passes_as_on_px4(signed_receiver) -> None:
    conn, stats, sender = signed_receiver
    sender.sign_with(None)
    sender.heartbeat()
    assert collect(conn, "HEARTBEAT", 1)
    assert stats.accepted_unsigned == 1 and stats.rejected == 0


@pytest.mark.timeout(30)
def test_replayed_packet_is_rejected(signed_receiver, key) -> None:
    conn, stats, sender = signed_receiver
    sender.sign_with(key.secret)
    first = sender.command(1)
    collect(conn, "COMMAND_LONG", 1)
    sender.send(first)
    wait_for(lambda: received(conn, "COMMAND_LONG") == [] and stats.rejected_replay == 1, 5,
             what="replay rejected")


@pytest.mark.timeout(30)
def test_forged_future_timestamp_does_not_lock_out_the_genuine_sender(signed_receiver, key) -> None:
    conn, stats, sender = signed_receiver
    sender.sign_with(key.secret)
    sender.command(1)
    collect(conn, "COMMAND_LONG", 1)

    # An attacker on the link impersonates the ground station's stream (same
    # link id, sysid, compid) with a timestamp a year ahead and a wrong key.
    forger = Sender(sender.addr[1])
    try:
        forger.sign_with(os.urandom(32), timestamp=signing_timestamp_now() + 365 * 86400 * 100_000)
        forger.command(99)
    finally:
        forger.close()
    wait_for(lambda: received(conn, "COMMAND_LONG") == [] and stats.rejected_bad_signature == 1, 5,
             what="forged packet rejected")

    for n in range(2, 5):
        sender.command(n)
    assert [m.confirmation for m in collect(conn, "COMMAND_LONG", 3)] == [2, 3, 4]


@pytest.mark.timeout(30)
def test_plain_pymavlink_is_locked_out_by_the_same_forgery(key) -> None:
    """Why protocol/ replaces pymavlink's check: the forgery above defeats it."""
    port = free_port()
    conn = connect(f"udpin:127.0.0.1:{port}", source_system=1, source_component=1)
    conn.setup_signing(key.secret, sign_outgoing=True, link_id=0)
    sender, forger = Sender(port), Sender(port)
    try:
        forger.sign_with(os.urandom(32), timestamp=signing_timestamp_now() + 365 * 86400 * 100_000)
        forger.command(99)
        genuine: list = []

        def pump(n: int) -> bool:
            genuine.extend(received(conn, "COMMAND_LONG"))
            return conn.mav.signing.badsig_count >= n or bool(genuine)

        wait_for(lambda: pump(1), 5, what="forgery parsed")
        sender.sign_with(key.secret)
        sender.command(1)
        wait_for(lambda: pump(2), 5, what="genuine packet parsed")
        assert genuine == []
        assert conn.mav.signing.badsig_count == 2
    finally:
        sender.close()
        forger.close()
        conn.close()


@pytest.mark.timeout(30)
def test_signed_links_talk_to_each_other(key) -> None:
    port = free_port()
    vehicle = connect(f"udpin:127.0.0.1:{port}", source_system=1, source_component=1)
    gcs = connect(f"udpout:127.0.0.1:{port}")
    try:
        vstats = setup_signing(vehicle, key)
        setup_signing(gcs, key)
        gcs.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        assert collect(vehicle, "COMMAND_LONG", 1)
        # The reply goes back over the same (now known) address, signed.
        vehicle.mav.command_ack_send(400, 0, 0, 0, 255, 190)
        assert collect(gcs, "COMMAND_ACK", 1)[0].command == 400
        assert vstats.accepted_signed == 1 and vstats.rejected == 0
    finally:
        gcs.close()
        vehicle.close()


def test_link_id_range(key) -> None:
    conn = connect(f"udpin:127.0.0.1:{free_port()}")
    try:
        with pytest.raises(ValueError, match="link_id"):
            setup_signing(conn, key, link_id=300)
    finally:
        conn.close()
