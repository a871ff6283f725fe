"""MAVLink 2 message signing.

The authentication part of the wire contract: signing keys and their files
(``SigningKey``, ``SigningKeyError``, ``load_signing_key``), the signing clock
(``signing_timestamp_now``), a receive-side signature check that verifies the
HMAC before it lets a packet advance its stream's timestamp (so a forged
far-future timestamp cannot lock out the genuine sender), PX4's policy of
messages accepted unsigned (``ALLOWED_UNSIGNED_IDS``) and the rejection counters
(``SigningStats``), all put on a connection by ``setup_signing``.

Notes
-----
Signing covers whole frames and carries no frame quantity (NED/FRD on the
wire, ENU/FLU inside), so nothing here converts one.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import re
import struct
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from protocol.mavlink.endpoint import mavlink

__all__ = [
    "ALLOWED_UNSIGNED_IDS",
    "SigningKey",
    "SigningKeyError",
    "SigningStats",
    "load_signing_key",
    "setup_signing",
    "signing_timestamp_now",
]

ALLOWED_UNSIGNED_IDS = frozenset({mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_RADIO_STATUS})
"""Message ids a signed link still accepts unsigned, as PX4 does."""

_SIGNING_EPOCH = 1420070400  # 2015-01-01, MAVLink 2 signing epoch
_NEW_STREAM_WINDOW = 60 * 100_000  # a new stream may lag our clock by 1 minute (10 µs units)


class SigningKeyError(ValueError):
    """A signing key file is missing or malformed. The message names the file, never the key."""


class SigningKey:
    """A MAVLink 2 signing secret (32 bytes). ``repr`` and ``str`` never show it."""

    __slots__ = ("_secret", "source")

    def __init__(self, secret: bytes, source: str = "<memory>") -> None:
        if len(secret) != 32:
            raise SigningKeyError(f"signing key from {source}: must be 32 bytes, got {len(secret)}")
        self._secret = bytes(secret)
        self.source = source

    @property
    def secret(self) -> bytes:
        """The 32 secret bytes, for handing to pymavlink's signing setup; never log them."""
        return self._secret

    @property
    def fingerprint(self) -> str:
        """First 8 hex characters of SHA-256(key): identifies a key in logs without revealing it."""
        return hashlib.sha256(self._secret).hexdigest()[:8]

    def __repr__(self) -> str:
        return f"SigningKey(source={self.source!r}, fingerprint={self.fingerprint})"

    __str__ = __repr__

    def __eq__(self, other: object) -> bool:
        return isinstance(other, SigningKey) and hmac.compare_digest(self._secret, other._secret)

    def __hash__(self) -> int:
        return hash(self.fingerprint)

    def __reduce__(self) -> Any:
        raise TypeError("SigningKey is not picklable")


def load_signing_key(path: str | os.PathLike[str]) -> SigningKey:
    """Read a signing key file: exactly 32 raw bytes, or 64 hex characters (whitespace ignored)."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise SigningKeyError(f"signing key file {str(p)!r} does not exist") from None
    except OSError as exc:
        raise SigningKeyError(f"signing key file {str(p)!r} cannot be read: {exc.strerror}") from None
    if len(data) == 32:
        return SigningKey(data, str(p))
    text = data.strip()
    if len(text) == 64 and re.fullmatch(rb"[0-9a-fA-F]{64}", text):
        return SigningKey(bytes.fromhex(text.decode()), str(p))
    raise SigningKeyError(
        f"signing key file {str(p)!r} holds {len(data)} bytes; expected 32 raw bytes "
        "or 64 hexadecimal characters"
    )


def signing_timestamp_now() -> int:
    """Current MAVLink 2 signing timestamp: 10 µs units since 2015-01-01 UTC."""
    return int((max(time.time(), _SIGNING_EPOCH) - _SIGNING_EPOCH) * 100_000)


@dataclass
class SigningStats:
    """Counters of a signed link's receive side (pymavlink would hide these as BAD_DATA)."""

    accepted_signed: int = 0
    accepted_unsigned: int = 0
    rejected_unsigned: int = 0
    rejected_bad_signature: int = 0
    rejected_replay: int = 0
    by_msgid: dict[int, int] = field(default_factory=dict)

    @property
    def rejected(self) -> int:
        """Packets rejected so far: unsigned, bad signature or replayed."""
        return self.rejected_unsigned + self.rejected_bad_signature + self.rejected_replay


class _SignatureCheck:
    """Replacement for pymavlink's ``MAVLink.check_signature``.

    pymavlink 2.4.50 stores a packet's timestamp before verifying its signature,
    so one forged packet with a far-future timestamp locks out the genuine
    sender. Here the HMAC is verified first, and only a verified packet may
    advance its stream's timestamp.
    """

    def __init__(self, mav: Any, stats: SigningStats) -> None:
        self._mav = mav
        self._stats = stats
        self.last_failure: str | None = None
        self._ts = struct.Struct("<IH")

    def __call__(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        signing = self._mav.signing
        link_id = msgbuf[-13]
        tlow, thigh = self._ts.unpack(bytes(msgbuf[-12:-6]))
        timestamp = tlow + (thigh << 32)
        digest = hashlib.sha256(signing.secret_key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(digest, bytes(msgbuf[-6:])):
            self.last_failure = "bad_signature"
            return False
        now = max(signing.timestamp, signing_timestamp_now())
        stream = (link_id, src_system, src_component)
        last = signing.stream_timestamps.get(stream)
        if last is not None and timestamp <= last:
            self.last_failure = "replay"
            return False
        if last is None and timestamp + _NEW_STREAM_WINDOW < now:
            self.last_failure = "replay"
            return False
        signing.stream_timestamps[stream] = timestamp
        signing.timestamp = max(now, timestamp)
        self.last_failure = None
        self._stats.accepted_signed += 1
        return True


def setup_signing(
    conn: Any,
    key: SigningKey,
    *,
    link_id: int = 0,
    sign_outgoing: bool = True,
    allow_unsigned_ids: Iterable[int] = ALLOWED_UNSIGNED_IDS,
) -> SigningStats:
    """Sign a connection's outgoing packets and enforce signatures on incoming ones.

    Incoming packets must carry a valid signature with a timestamp newer than
    the last one of their stream (link id, sysid, compid); exceptions are the
    ids in ``allow_unsigned_ids`` (HEARTBEAT and RADIO_STATUS by default, as
    PX4), which pass whether unsigned or wrongly signed. Everything refused is
    counted in the returned ``SigningStats`` and reaches pymavlink's reader as
    BAD_DATA.
    """
    if not 0 <= link_id <= 255:
        raise ValueError(f"signing link_id {link_id} outside 0..255")
    allowed = frozenset(allow_unsigned_ids)
    stats = SigningStats()
    check = _SignatureCheck(conn.mav, stats)

    def allow_unsigned(_mav: Any, msg_id: int) -> bool:
        reason, check.last_failure = check.last_failure or "unsigned", None
        if msg_id in allowed:
            stats.accepted_unsigned += 1
            return True
        if reason == "bad_signature":
            stats.rejected_bad_signature += 1
        elif reason == "replay":
            stats.rejected_replay += 1
        else:
            stats.rejected_unsigned += 1
        stats.by_msgid[msg_id] = stats.by_msgid.get(msg_id, 0) + 1
        return False

    conn.setup_signing(
        key.secret,
        sign_outgoing=sign_outgoing,
        allow_unsigned_callback=allow_unsigned,
        initial_timestamp=signing_timestamp_now(),
        link_id=link_id,
    )
    conn.mav.check_signature = check
    return stats
