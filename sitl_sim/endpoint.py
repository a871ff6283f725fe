"""One UDP MAVLink link of a simulated vehicle, as PX4 SITL runs it.

The link binds a local UDP port, sends to a configured ``host:port`` (PX4:
14540+i for the offboard API, 14550 for the ground station) and, once a valid
message arrives, answers whoever sent it (the peer follows the last valid
sender; with signing, the last sender of a correctly signed message, so an
unsigned packet cannot redirect the link).

Receiving is robust: every datagram is parsed on its own (a truncated frame
never swallows the start of the next datagram), and garbage, truncated frames,
bad CRCs, unknown message ids and signature failures are counted in
``LinkStats`` and dropped, never raised. With a signing key, outgoing messages
are signed and incoming ones enforced by ``protocol.mavlink.setup_signing``
(HEARTBEAT and RADIO_STATUS may come unsigned, as PX4; a forged future
timestamp cannot lock the genuine sender out).

Non-blocking, no threads: the node polls ``fileno()`` with a selector.
"""

from __future__ import annotations

import logging
import socket
import struct
from dataclasses import dataclass, field
from typing import Any

from protocol.mavlink import SigningKey, SigningStats, mavlink, setup_signing

__all__ = ["DEFAULT_RCVBUF_BYTES", "LinkStats", "MavEndpoint", "resolve_host"]

log = logging.getLogger(__name__)

DEFAULT_RCVBUF_BYTES = 8 << 20
"""Requested SO_RCVBUF: the default (~256 datagrams) overflows under floods or busy GCS links."""

_MARKERS = (mavlink.PROTOCOL_MARKER_V1, mavlink.PROTOCOL_MARKER_V2)
_IDLE_EXPECTED = mavlink.HEADER_LEN_V1 + 2
_V2_MIN = 12  # header 10 + CRC 2, empty payload
_V1_MIN = 8   # header 6 + CRC 2


def resolve_host(host: str) -> str:
    """IPv4 address of ``host``; ``ValueError`` with the name when it does not resolve."""
    try:
        return socket.gethostbyname(host)
    except (OSError, UnicodeError) as exc:
        raise ValueError(f"host {host!r} does not resolve: {exc}") from None


@dataclass
class LinkStats:
    """Receive and send counters of one link (all drops are counted here, none raise)."""

    datagrams: int = 0
    bytes: int = 0
    messages: int = 0
    garbage: int = 0
    truncated: int = 0
    bad_crc: int = 0
    malformed: int = 0
    unknown_id: int = 0
    rejected_signature: int = 0
    sent: int = 0
    send_errors: int = 0
    pack_errors: int = 0
    peer_changes: int = 0
    signing: SigningStats | None = field(default=None, repr=False)

    @property
    def dropped(self) -> int:
        """Everything received that did not become a message."""
        return (self.garbage + self.truncated + self.bad_crc + self.malformed + self.unknown_id
                + self.rejected_signature)


class MavEndpoint:
    """A UDP MAVLink 2 endpoint for one vehicle link (see the module docstring).

    ``local`` is the (host, port) to bind (port 0: any free port); ``remote``
    the initial destination. ``sysid``/``compid`` are the vehicle's, stamped on
    everything sent.
    """

    def __init__(
        self,
        name: str,
        local: tuple[str, int],
        remote: tuple[str, int],
        sysid: int,
        compid: int = 1,
        *,
        key: SigningKey | None = None,
        link_id: int = 0,
        rcvbuf_bytes: int = DEFAULT_RCVBUF_BYTES,
    ) -> None:
        self.name = name
        self.stats = LinkStats()
        self._remote_default = (resolve_host(remote[0]), int(remote[1]))
        self.peer: tuple[str, int] = self._remote_default
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf_bytes)
            self._sock.setblocking(False)
            self._sock.bind((resolve_host(local[0]) if local[0] else "", int(local[1])))
        except OSError:
            self._sock.close()
            raise
        self.mav: Any = mavlink.MAVLink(self, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self._signed = key is not None
        if key is not None:
            self.stats.signing = setup_signing(self, key, link_id=link_id)

    # pymavlink's signing setup expects a mavutil-like connection: these two members are that.

    def setup_signing(self, secret_key: bytes, sign_outgoing: bool = True,
                      allow_unsigned_callback: Any = None, initial_timestamp: int | None = None,
                      link_id: int | None = None) -> None:
        """Set this endpoint's MAVLink 2 signing state, as mavutil's ``setup_signing`` does.

        ``initial_timestamp`` is in 10 µs units since 2015-01-01 UTC (0 when not given);
        ``link_id`` defaults to 0.
        """
        s = self.mav.signing
        s.secret_key = secret_key
        s.sign_outgoing = sign_outgoing
        s.allow_unsigned_callback = allow_unsigned_callback
        s.link_id = 0 if link_id is None else link_id
        s.timestamp = 0 if initial_timestamp is None else initial_timestamp

    def write(self, buf: bytes) -> None:
        """Pymavlink's send path: one packed frame to the current peer (errors counted, not raised)."""
        try:
            self._sock.sendto(buf, self.peer)
            self.stats.sent += 1
        except OSError as exc:
            self.stats.send_errors += 1
            if self.stats.send_errors in (1, 10, 100, 1000):
                log.warning("%s: send to %s failed (%s errors so far): %s", self.name, self.peer,
                            self.stats.send_errors, exc)

    # ------------------------------------------------------------------ public

    @property
    def local_address(self) -> tuple[str, int]:
        """The (host, port) this endpoint's UDP socket is bound to."""
        host, port = self._sock.getsockname()[:2]
        return host, port

    def fileno(self) -> int:
        """File descriptor of the UDP socket, for ``select``/``selectors``."""
        return self._sock.fileno()

    def send(self, msg: Any) -> None:
        """Pack (sequence number, signature) and send one message to the peer.

        A message whose fields do not pack (a bug upstream) is counted in
        ``pack_errors`` and logged, not raised: one bad reply must not stop the link.
        """
        try:
            self.mav.send(msg)
        except (struct.error, ValueError, TypeError, OverflowError) as exc:
            self.stats.pack_errors += 1
            log.error("%s: cannot pack %s: %s", self.name, msg.get_type(), exc)

    def send_all(self, msgs: list[Any]) -> None:
        """Send each message of ``msgs`` in order, as ``send`` does."""
        for m in msgs:
            self.send(m)

    def receive(self, max_datagrams: int = 1000) -> list[Any]:
        """Read up to ``max_datagrams`` waiting datagrams; the valid messages they held, in order."""
        out: list[Any] = []
        for _ in range(max_datagrams):
            try:
                data, addr = self._sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:
                # ICMP errors surface here on some systems; the link stays up.
                self.stats.send_errors += 1
                log.debug("%s: recvfrom: %s", self.name, exc)
                continue
            self.stats.datagrams += 1
            self.stats.bytes += len(data)
            msgs = self._parse(data)
            if msgs:
                if (not self._signed or any(m.get_signed() for m in msgs)) and addr != self.peer:
                    self.peer = (addr[0], addr[1])
                    self.stats.peer_changes += 1
                out.extend(msgs)
        return out

    def close(self) -> None:
        """Close the UDP socket."""
        self._sock.close()

    # ------------------------------------------------------------------ parsing

    def _parse(self, data: bytes) -> list[Any]:
        st = self.stats
        if data.find(_MARKERS[1]) < 0 and data.find(_MARKERS[0]) < 0:
            st.garbage += 1
            return []
        verdict = _precheck(data)
        if verdict is not None:
            if verdict == "truncated":
                st.truncated += 1
            elif verdict == "unknown_id":
                st.unknown_id += 1
            else:
                st.bad_crc += 1
            return []
        mav = self.mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = _IDLE_EXPECTED
        mav.have_prefix_error = False
        try:
            msgs = mav.parse_buffer(data) or []
        except Exception as exc:  # a parser bug must not take the vehicle down
            st.malformed += 1
            log.debug("%s: parser raised %r", self.name, exc)
            msgs = []
        if mav.buf_len() > 0:
            st.truncated += 1
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = _IDLE_EXPECTED
        good = []
        for m in msgs:
            mtype = m.get_type()
            if mtype == "BAD_DATA":
                reason = str(getattr(m, "reason", ""))
                if "signature" in reason:
                    st.rejected_signature += 1
                elif "CRC" in reason:
                    st.bad_crc += 1
                elif "prefix" in reason:
                    st.garbage += 1
                else:
                    st.malformed += 1
            elif mtype.startswith("UNKNOWN"):
                st.unknown_id += 1
            else:
                good.append(m)
        st.messages += len(good)
        return good


def _precheck(data: bytes) -> str | None:
    """Cheap verdict on a datagram holding exactly one frame: why it must be dropped, or None.

    Floods are mostly single bad frames; rejecting truncated frames, unknown ids
    and bad CRCs here costs a few microseconds instead of a full pymavlink parse.
    None means "parse it": a good frame, or anything else (several frames, a
    garbage prefix, bad flags), which the full parser classifies.
    """
    n = len(data)
    marker = data[0]
    if marker == mavlink.PROTOCOL_MARKER_V2:
        if n < _V2_MIN:
            return "truncated"
        plen, flags = data[1], data[2]
        if flags & ~mavlink.MAVLINK_IFLAG_SIGNED:
            return None
        hdr = 10
        expected = _V2_MIN + plen + (mavlink.MAVLINK_SIGNATURE_BLOCK_LEN if flags else 0)
        msgid = data[7] | data[8] << 8 | data[9] << 16
    elif marker == mavlink.PROTOCOL_MARKER_V1:
        if n < _V1_MIN:
            return "truncated"
        plen = data[1]
        hdr = 6
        expected = _V1_MIN + plen
        msgid = data[5]
    else:
        return None
    if n < expected:
        return "truncated"
    if n > expected:
        return None
    cls = mavlink.mavlink_map.get(msgid)
    if cls is None:
        return "unknown_id"
    end = hdr + plen
    crc = mavlink.x25crc(data[1:end] + bytes((cls.crc_extra,))).crc
    if crc != data[end] | data[end + 1] << 8:
        return "bad_crc"
    return None
