"""MAVLink endpoints and connections, and the pymavlink dialect the wire uses.

The transport end of the wire contract: which MAVLink version and dialect
(MAVLink 2, common), the endpoint strings (``parse_endpoint``), opening a link
(``connect``), decoding one received datagram (``read_datagram``) and the ids the
ground station sends from (``GCS_SYSTEM_ID``, ``GCS_COMPONENT_ID``).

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
from dataclasses import dataclass
from typing import Any

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil

mavutil.set_dialect("common")
mavlink: Any = mavutil.mavlink
"""The generated pymavlink module of the common dialect, MAVLink 2."""

__all__ = [
    "GCS_COMPONENT_ID",
    "GCS_SYSTEM_ID",
    "Endpoint",
    "connect",
    "mavlink",
    "parse_endpoint",
    "read_datagram",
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


_V2_OVERHEAD = mavlink.HEADER_LEN_V2 + 2
"""Bytes of header and CRC around a MAVLink 2 payload (an unsigned frame's length less its payload's)."""


def read_datagram(mav: Any, data: bytes) -> list[Any]:
    """The messages of one received datagram, checked (CRC, signature) and decoded by ``mav``.

    A datagram that is one whole MAVLink 2 frame, as vehicles send them, goes straight
    to pymavlink's ``decode``; anything else (several frames, a part of one, MAVLink 1,
    bytes that are not a frame) goes through its stream parser (``parse_buffer``), which
    costs more. Either way a frame that fails a check is a BAD_DATA message,
    as pymavlink's robust parser gives it, and ``mav``'s counters move the same way.
    """
    if mav.buf_len() == 0 and _one_v2_frame(data):
        mav.total_bytes_received += len(data)
        mav.total_packets_received += 1
        try:
            return [mav.decode(bytearray(data))]
        except mavlink.MAVError as exc:
            mav.total_receive_errors += 1
            return [mavlink.MAVLink_bad_data(bytearray(data), exc.message)]
    return mav.parse_buffer(data) or []


def _one_v2_frame(data: bytes) -> bool:
    """Whether ``data`` is exactly one MAVLink 2 frame by its header (marker, known flags, length)."""
    if len(data) < _V2_OVERHEAD or data[0] != mavlink.PROTOCOL_MARKER_V2 \
            or data[2] & ~mavlink.MAVLINK_IFLAG_SIGNED:
        return False
    signature = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN if data[2] & mavlink.MAVLINK_IFLAG_SIGNED else 0
    return len(data) == _V2_OVERHEAD + data[1] + signature
