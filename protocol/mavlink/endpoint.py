"""MAVLink endpoints and connections, and the pymavlink dialect the wire uses.

The transport end of the wire contract: which MAVLink version and dialect
(MAVLink 2, common), the endpoint strings (``parse_endpoint``), opening a link
(``connect``), the framer every UDP link reads with (``parse_datagram``: each datagram
parsed on its own, what is dropped counted by reason in ``FrameStats``; ``accept_frame``
counts what a stream parser gives; ``could_hold_heartbeat`` screens a datagram by its
headers; ``system_segments`` cuts one by its frames' source systems, for a socket that
several vehicles share, each read by a connection of its own, ``shared_connection``) and
the ids the ground station sends from (``GCS_SYSTEM_ID``, ``GCS_COMPONENT_ID``).

Notes
-----
Importing this module selects MAVLink 2 and the common dialect in pymavlink;
``mavlink``, the generated dialect module, is owned here and the other modules of
``protocol.mavlink`` take it from here. Nothing here carries a frame quantity
(NED/FRD on the wire, ENU/FLU inside: that conversion is ``setpoints``' and
``protocol.frames``').
"""

from __future__ import annotations

import os
import re
import socket
import struct
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil

mavutil.set_dialect("common")
mavlink: Any = mavutil.mavlink
"""The generated pymavlink module of the common dialect, MAVLink 2."""

__all__ = [
    "GCS_COMPONENT_ID",
    "GCS_SYSTEM_ID",
    "Endpoint",
    "FrameCounters",
    "FrameStats",
    "Segment",
    "accept_frame",
    "connect",
    "could_hold_heartbeat",
    "kernel_drops",
    "mavlink",
    "parse_datagram",
    "parse_endpoint",
    "shared_connection",
    "system_segments",
]

GCS_SYSTEM_ID = 255
GCS_COMPONENT_ID = mavlink.MAV_COMP_ID_MISSIONPLANNER  # 190, as QGC and MAVSDK

_ENDPOINT_RE = re.compile(r"^(udpin|udpout|udp|tcp|tcpin):(?P<host>[^:/\s]+):(?P<port>\d+)$")


@dataclass(frozen=True)
class Endpoint:
    """A parsed MAVLink endpoint in pymavlink's ``kind:host:port`` form."""

    kind: str
    host: str
    port: int

    def url(self) -> str:
        """The endpoint as pymavlink's connection string, ``kind:host:port``."""
        return f"{self.kind}:{self.host}:{self.port}"


def parse_endpoint(text: str) -> Endpoint:
    """Parse ``udpin:HOST:PORT``, ``udpout:HOST:PORT``, ``tcp:HOST:PORT`` or ``tcpin:HOST:PORT``.

    ``udp:`` is pymavlink's alias of ``udpin:``. Raises ``ValueError`` with the
    offending text and the accepted forms.
    """
    m = _ENDPOINT_RE.match(text.strip())
    if not m:
        raise ValueError(
            f"MAVLink endpoint {text!r} does not parse; expected udpin:HOST:PORT, "
            "udpout:HOST:PORT, tcp:HOST:PORT or tcpin:HOST:PORT"
        )
    kind = "udpin" if m.group(1) == "udp" else m.group(1)
    port = int(m.group("port"))
    if not 0 < port < 65536:
        raise ValueError(f"MAVLink endpoint {text!r}: port {port} is outside 1..65535")
    return Endpoint(kind, m.group("host"), port)


def connect(
    endpoint: str | Endpoint,
    *,
    source_system: int = GCS_SYSTEM_ID,
    source_component: int = GCS_COMPONENT_ID,
    rcvbuf_bytes: int = 1 << 21,
) -> Any:
    """Open a pymavlink connection (MAVLink 2, common dialect).

    UDP sockets get a larger receive buffer: the default one fills up on a
    busy link, which then starts losing packets.
    """
    ep = endpoint if isinstance(endpoint, Endpoint) else parse_endpoint(endpoint)
    conn = mavutil.mavlink_connection(
        ep.url(),
        source_system=source_system,
        source_component=source_component,
        autoreconnect=ep.kind.startswith("tcp"),
    )
    sock = getattr(conn, "port", None)
    if isinstance(sock, socket.socket) and sock.type == socket.SOCK_DGRAM:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf_bytes)
    return conn


class _SharedSocketFile(mavutil.mavfile):  # type: ignore[misc]
    """A pymavlink connection over a UDP socket that another object owns and reads."""

    def __init__(self, sock: socket.socket, write: Callable[[bytes], None], address: str,
                 source_system: int, source_component: int) -> None:
        super().__init__(sock.fileno(), address, source_system=source_system,
                         source_component=source_component)
        self.port = sock
        self._write = write
        self._release: Callable[[], None] | None = None

    def write(self, buf: bytes) -> None:
        self._write(bytes(buf))

    def close(self) -> None:
        release, self._release = self._release, None
        if release is not None:
            release()


def shared_connection(
    sock: socket.socket,
    write: Callable[[bytes], None],
    *,
    address: str = "shared",
    release: Callable[[], None] | None = None,
    source_system: int = GCS_SYSTEM_ID,
    source_component: int = GCS_COMPONENT_ID,
) -> Any:
    """A pymavlink connection of its own over a UDP socket that several connections share.

    Parameters
    ----------
    sock : socket.socket
        The shared socket; its owner reads it and hands each connection its datagrams.
    write : callable
        Sends one packed frame (where the owner decides: a pinned peer, a destination).
    address : str
        What the connection calls its address (pymavlink's ``address``, for logs).
    release : callable or None
        Called once by ``close`` instead of closing the socket, which the owner closes.
    source_system, source_component : int
        The ids its frames are sent from.

    Returns
    -------
    pymavlink ``mavfile``
        With a parser and an encoder of its own (``mav``: sequence numbers, signing state,
        ``setup_signing``) and ``port`` the shared socket, as ``connect`` gives for UDP.
    """
    conn = _SharedSocketFile(sock, write, address, source_system, source_component)
    conn._release = release
    return conn


_V2 = mavlink.PROTOCOL_MARKER_V2
_V1 = mavlink.PROTOCOL_MARKER_V1
_V2_MIN = mavlink.HEADER_LEN_V2 + 2
"""Bytes of the shortest MAVLink 2 frame: header and CRC around an empty payload."""
_V1_MIN = mavlink.HEADER_LEN_V1 + 2
"""Bytes of the shortest MAVLink 1 frame."""
_SIGNED = mavlink.MAVLINK_IFLAG_SIGNED
_SIGNATURE_LEN = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN
_IDLE_EXPECTED = mavlink.HEADER_LEN_V1 + 2
"""``expected_length`` of a pymavlink parser that holds no partial frame (what its constructor sets)."""
_HEARTBEAT = mavlink.MAVLINK_MSG_ID_HEARTBEAT


class FrameCounters(Protocol):
    """What ``parse_datagram`` and ``accept_frame`` count into: one attribute per outcome.

    ``FrameStats`` is one; any object with these integer attributes will do (``sitl_sim``'s
    ``LinkStats`` is another).
    """

    messages: int
    garbage: int
    truncated: int
    bad_crc: int
    unknown_id: int
    malformed: int
    rejected_signature: int


@dataclass
class FrameStats:
    """Outcome counters of a link's framer, by reason (see ``parse_datagram``).

    Attributes
    ----------
    messages : int
        Frames that passed every check and were decoded.
    garbage : int
        Datagrams with no frame marker at all (empty ones included), and runs of bytes
        before or between frames that do not start one.
    truncated : int
        Datagrams that end inside a frame: shorter than the frame their header announces.
    bad_crc : int
        Frames whose checksum does not match their bytes and message id.
    unknown_id : int
        Frames of a message id the dialect does not define.
    malformed : int
        Frames that pass the checksum but do not decode (unknown incompatibility flags,
        a length that disagrees with the header, a payload that does not unpack).
    rejected_signature : int
        Frames refused by MAVLink 2 signing: unsigned, wrongly signed or replayed (only on
        a link with a signing key; which of the three is in its ``SigningStats``).
    """

    messages: int = 0
    garbage: int = 0
    truncated: int = 0
    bad_crc: int = 0
    unknown_id: int = 0
    malformed: int = 0
    rejected_signature: int = 0

    @property
    def dropped(self) -> int:
        """Everything counted that did not become a message."""
        return (self.garbage + self.truncated + self.bad_crc + self.unknown_id + self.malformed
                + self.rejected_signature)


def parse_datagram(mav: Any, data: bytes, counters: FrameCounters) -> list[Any]:
    """The valid messages of one received UDP datagram, parsed on its own; the rest counted.

    Parameters
    ----------
    mav : pymavlink ``MAVLink``
        The link's parser: it checks CRCs and, with a signing key, signatures
        (``setup_signing``), and its signing state persists across datagrams.
    data : bytes
        One datagram, as ``recvfrom`` gave it.
    counters : FrameCounters
        Incremented once per decoded message and once per rejected frame or run of
        garbage, by reason (``FrameStats`` says what each counts); a datagram with several
        frames can move several counters.

    Returns
    -------
    list
        The decoded pymavlink messages in their order in ``data``; never BAD_DATA or
        UNKNOWN messages.

    Notes
    -----
    No parser state carries over between datagrams: ``mav``'s stream buffer is emptied
    before and after, so a datagram that ends inside a frame cannot swallow the frames of
    the next one. A datagram that is exactly one frame by its header (what vehicles send)
    goes straight to pymavlink's ``decode``; several frames, or bytes around them, go
    through pymavlink's robust stream parser, which skips a garbage prefix to the next
    marker. Nothing raises: an exception from pymavlink itself is counted as
    ``malformed``. pymavlink's own totals (``total_packets_received`` ...) move only for
    what reaches its decoder.
    """
    n = len(data)
    if n == 0:
        counters.garbage += 1
        return []
    marker = data[0]
    if marker in (_V2, _V1):
        length = _frame_length(data, 0)
        if length is None or n < length:
            counters.truncated += 1
            return []
        if n == length:
            return _one_frame(mav, data, counters)
    elif data.find(_V2) < 0 and data.find(_V1) < 0:
        counters.garbage += 1
        return []
    return _frames(mav, data, counters)


def accept_frame(msg: Any, counters: FrameCounters) -> bool:
    """Whether a message from pymavlink's parser is a decoded message; counts it either way.

    Parameters
    ----------
    msg : pymavlink ``MAVLink_message``
        What a pymavlink parser returned, on a datagram (``parse_datagram`` calls this) or on
        a stream connection (TCP, serial: its parser resynchronises on the next marker).
    counters : FrameCounters
        ``messages`` for a decoded message; for pymavlink's BAD_DATA the reason it gives
        (``bad_crc``, ``rejected_signature``, ``garbage`` for a bad prefix, else
        ``malformed``); ``unknown_id`` for its UNKNOWN messages.

    Returns
    -------
    bool
        True for a decoded message of the dialect.
    """
    kind = msg.get_type()
    if kind == "BAD_DATA":
        _count_failure(str(getattr(msg, "reason", "")), counters)
        return False
    if kind.startswith("UNKNOWN_"):
        counters.unknown_id += 1
        return False
    counters.messages += 1
    return True


def could_hold_heartbeat(data: bytes, sysid: int, compid: int, *, signed: bool) -> bool:
    """Whether a datagram may hold a whole HEARTBEAT from ``sysid``/``compid``, by frame headers only.

    Parameters
    ----------
    data : bytes
        One datagram.
    sysid, compid : int
        The sender the HEARTBEAT must come from.
    signed : bool
        Only a MAVLink 2 frame with the signed flag qualifies.

    Returns
    -------
    bool
        False when ``parse_datagram`` cannot find such a HEARTBEAT in ``data``; True does
        not mean it will (the CRC and signature are not checked here).

    Notes
    -----
    Walks the frames as pymavlink's robust parser does (a frame spans the length its
    header announces, bytes that start none are skipped to the next marker), without
    checksums or HMACs, so a link can turn a stranger's datagram away for the price of
    reading a few headers.
    """
    i, n = _next_marker(data, 0), len(data)
    while i >= 0:
        marker = data[i]
        length = _frame_length(data, i)
        if length is None or i + length > n:
            return False
        if marker == _V2:
            src, comp = data[i + 5], data[i + 6]
            msgid = data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16
            ok = not signed or data[i + 2] & _SIGNED
        else:
            src, comp, msgid = data[i + 3], data[i + 4], data[i + 5]
            ok = not signed
        if ok and msgid == _HEARTBEAT and src == sysid and comp == compid:
            return True
        i = _next_marker(data, i + length)
    return False


class Segment(NamedTuple):
    """A run of a datagram's bytes whose whole frames come from one source system (``system_segments``)."""

    sysid: int | None
    """The frames' source system; None for a datagram that holds no whole frame."""
    data: bytes
    frames: int
    """Whole frames in ``data``, by their headers."""


def system_segments(data: bytes) -> list[Segment]:
    """Cut a datagram into runs of consecutive frames of one source system, by frame headers only.

    Parameters
    ----------
    data : bytes
        One datagram, as ``recvfrom`` gave it.

    Returns
    -------
    list of Segment
        In the datagram's order; each one's bytes end where the next one's first frame starts.
        Bytes before the first whole frame go with the first run and a cut-off frame at the
        end with the last, so ``parse_datagram`` counts them where they land. A datagram with
        no whole frame is one segment of sysid None.

    Notes
    -----
    Walks the frames as ``could_hold_heartbeat`` does (the length each header announces,
    bytes that start no frame skipped to the next marker), without checksums or HMACs: the
    frames of a run are then parsed, and verified, by the connection of that sysid. A forged
    header can only move bytes into another run, where they fail its checks or are counted
    as another system's.
    """
    n = len(data)
    starts: list[tuple[int, int]] = []
    i = _next_marker(data, 0)
    while i >= 0:
        length = _frame_length(data, i)
        if length is None or i + length > n:
            break
        starts.append((i, data[i + 5] if data[i] == _V2 else data[i + 3]))
        i = _next_marker(data, i + length)
    if not starts:
        return [Segment(None, data, 0)]
    if len(starts) == 1:
        return [Segment(starts[0][1], data, 1)]
    out: list[Segment] = []
    begin, sysid, frames = 0, starts[0][1], 0
    for at, src in starts:
        if src != sysid:
            out.append(Segment(sysid, data[begin:at], frames))
            begin, sysid, frames = at, src, 0
        frames += 1
    out.append(Segment(sysid, data[begin:], frames))
    return out


def _next_marker(data: bytes, start: int) -> int:
    """Index of the first frame marker at or after ``start``, -1 when there is none."""
    v2, v1 = data.find(_V2, start), data.find(_V1, start)
    return v1 if v2 < 0 else v2 if v1 < 0 else min(v1, v2)


def _frame_length(data: bytes, i: int) -> int | None:
    """Bytes of the frame whose marker is at ``data[i]``, as its header says; None before a whole header.

    A MAVLink 2 header with incompatibility flags other than "signed" still gives a length
    (as pymavlink reads it); pymavlink then rejects the frame.
    """
    rest = len(data) - i
    if data[i] == _V2:
        if rest < _V2_MIN:
            return None
        return _V2_MIN + data[i + 1] + (_SIGNATURE_LEN if data[i + 2] & _SIGNED else 0)
    if rest < _V1_MIN:
        return None
    return _V1_MIN + data[i + 1]


def _one_frame(mav: Any, data: bytes, counters: FrameCounters) -> list[Any]:
    """Decode a datagram that is exactly one frame, as pymavlink's stream parser would."""
    mav.total_bytes_received += len(data)
    mav.total_packets_received += 1
    if data[0] == _V2 and data[2] & ~_SIGNED:
        # The stream parser refuses unknown incompatibility flags before decoding; so do we.
        mav.total_receive_errors += 1
        counters.malformed += 1
        return []
    try:
        msg = mav.decode(bytearray(data))
    except mavlink.MAVError as exc:
        mav.total_receive_errors += 1
        _count_failure(exc.message, counters)
        return []
    except Exception:  # a pymavlink bug on hostile bytes: the link must keep reading
        counters.malformed += 1
        return []
    return [msg] if accept_frame(msg, counters) else []


def _frames(mav: Any, data: bytes, counters: FrameCounters) -> list[Any]:
    """Parse a datagram that is not exactly one frame with pymavlink's robust stream parser."""
    _reset(mav)
    try:
        msgs = mav.parse_buffer(data) or []
        if mav.buf_len() > 0:
            counters.truncated += 1
    except Exception:  # a pymavlink bug on hostile bytes: the link must keep reading
        counters.malformed += 1
        msgs = []
    finally:
        _reset(mav)
    return [m for m in msgs if accept_frame(m, counters)]


def _reset(mav: Any) -> None:
    """Empty pymavlink's stream buffer, as a freshly made parser has it."""
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = _IDLE_EXPECTED
    mav.have_prefix_error = False


def _count_failure(reason: str, counters: FrameCounters) -> None:
    """Count a frame pymavlink refused, by the reason it gives (its MAVError messages)."""
    if "signature" in reason:
        counters.rejected_signature += 1
    elif "CRC" in reason:
        counters.bad_crc += 1
    elif "prefix" in reason:
        counters.garbage += 1
    else:
        counters.malformed += 1


# getsockopt(SOL_SOCKET, SO_MEMINFO) gives the socket's memory counters, the drops at index
# SK_MEMINFO_DROPS: exact at any moment, where SO_RXQ_OVFL's ancillary counter comes with each
# datagram read (a cost per datagram) and only counts the drops before that datagram was queued.
_SO_MEMINFO = 55
_SK_MEMINFO_DROPS = 8


def kernel_drops(sock: object) -> int | None:
    """Datagrams the kernel dropped on ``sock`` for a full receive buffer (Linux SO_MEMINFO).

    None where it cannot tell: not Linux, not an open socket, or a kernel without the counter.
    """
    if not sys.platform.startswith("linux") or not isinstance(sock, socket.socket) or sock.fileno() < 0:
        return None
    size = 4 * (_SK_MEMINFO_DROPS + 1)
    try:
        raw = sock.getsockopt(socket.SOL_SOCKET, _SO_MEMINFO, size)
    except OSError:
        return None
    return struct.unpack_from("I", raw, 4 * _SK_MEMINFO_DROPS)[0] if len(raw) >= size else None
