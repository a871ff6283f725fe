"""The MAVLink side of the wire contract, on pymavlink (MAVLink 2, common dialect).

What lives here and nowhere else:

- connection helpers and endpoint parsing (``connect``, ``parse_endpoint``);
- PX4 custom-mode encoding (``px4_custom_mode``, ``decode_heartbeat``);
- SET_POSITION_TARGET_LOCAL_NED type masks and the ENU <-> NED packing of
  setpoints (``setpoint_to_msg``, ``SetpointBatch``, ``setpoint_from_msg``);
- the command protocol with retries (``command_long``);
- MAVLink 2 signing: key files (``load_signing_key``), a receive check that is
  not fooled by forged future timestamps, the PX4 unsigned policy and
  rejection counters (``setup_signing``).

Importing this module selects MAVLink 2 and the common dialect in pymavlink.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import os
import re
import socket
import struct
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from protocol.frames import (
    enu_to_ned,
    enu_to_ned_xyz,
    ned_to_enu,
    yaw_enu_to_ned,
    yaw_ned_to_enu,
    yawrate_enu_to_ned,
)

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil

mavutil.set_dialect("common")
mavlink: Any = mavutil.mavlink
"""The generated pymavlink module of the common dialect, MAVLink 2."""

__all__ = [
    "ALLOWED_UNSIGNED_IDS",
    "GCS_COMPONENT_ID",
    "GCS_SYSTEM_ID",
    "MAV_RESULT_NAMES",
    "TYPEMASK_ACCELERATION",
    "TYPEMASK_POSITION",
    "TYPEMASK_POS_VEL_ACC",
    "TYPEMASK_VELOCITY",
    "CommandOutcome",
    "Endpoint",
    "HeartbeatInfo",
    "Px4AutoSubMode",
    "Px4MainMode",
    "Setpoint",
    "SetpointBatch",
    "SigningKey",
    "SigningKeyError",
    "SigningStats",
    "command_long",
    "connect",
    "decode_heartbeat",
    "load_signing_key",
    "mavlink",
    "parse_endpoint",
    "px4_custom_mode",
    "px4_decode_custom_mode",
    "px4_mode_from_name",
    "px4_mode_name",
    "read_datagram",
    "setpoint_from_msg",
    "setpoint_to_msg",
    "setup_signing",
    "signing_timestamp_now",
    "type_mask",
]

GCS_SYSTEM_ID = 255
GCS_COMPONENT_ID = mavlink.MAV_COMP_ID_MISSIONPLANNER  # 190, as QGC and MAVSDK

# --------------------------------------------------------------------------- endpoints

_ENDPOINT_RE = re.compile(r"^(udpin|udpout|udp|tcp|tcpin):(?P<host>[^:/\s]+):(?P<port>\d+)$")


@dataclass(frozen=True)
class Endpoint:
    """A parsed MAVLink endpoint in pymavlink's ``kind:host:port`` form."""

    kind: str
    host: str
    port: int

    def url(self) -> str:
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

    UDP sockets get a larger receive buffer: the default holds ~256 datagrams
    and busy links start losing packets above ~40k msg/s.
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
    costs 1.7 times as much. Either way a frame that fails a check is a BAD_DATA message,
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


# --------------------------------------------------------------------------- PX4 modes


class Px4MainMode(IntEnum):
    """PX4 main modes (``custom_mode`` bits 16..23)."""

    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7
    RATTITUDE = 8


class Px4AutoSubMode(IntEnum):
    """PX4 sub modes of AUTO (``custom_mode`` bits 24..31)."""

    READY = 1
    TAKEOFF = 2
    LOITER = 3
    MISSION = 4
    RTL = 5
    LAND = 6
    RTGS = 7
    FOLLOW_TARGET = 8
    PRECLAND = 9


_MODE_NAMES: dict[tuple[int, int], str] = {
    (Px4MainMode.MANUAL, 0): "MANUAL",
    (Px4MainMode.ALTCTL, 0): "ALTCTL",
    (Px4MainMode.POSCTL, 0): "POSCTL",
    (Px4MainMode.ACRO, 0): "ACRO",
    (Px4MainMode.OFFBOARD, 0): "OFFBOARD",
    (Px4MainMode.STABILIZED, 0): "STABILIZED",
    (Px4MainMode.RATTITUDE, 0): "RATTITUDE",
    (Px4MainMode.AUTO, Px4AutoSubMode.READY): "AUTO.READY",
    (Px4MainMode.AUTO, Px4AutoSubMode.TAKEOFF): "AUTO.TAKEOFF",
    (Px4MainMode.AUTO, Px4AutoSubMode.LOITER): "AUTO.LOITER",
    (Px4MainMode.AUTO, Px4AutoSubMode.MISSION): "AUTO.MISSION",
    (Px4MainMode.AUTO, Px4AutoSubMode.RTL): "AUTO.RTL",
    (Px4MainMode.AUTO, Px4AutoSubMode.LAND): "AUTO.LAND",
    (Px4MainMode.AUTO, Px4AutoSubMode.RTGS): "AUTO.RTGS",
    (Px4MainMode.AUTO, Px4AutoSubMode.FOLLOW_TARGET): "AUTO.FOLLOW_TARGET",
    (Px4MainMode.AUTO, Px4AutoSubMode.PRECLAND): "AUTO.PRECLAND",
}
_MODE_BY_NAME = {name: key for key, name in _MODE_NAMES.items()}
_MODE_BY_NAME["HOLD"] = _MODE_BY_NAME["AUTO.LOITER"]


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """Encode a PX4 main/sub mode as HEARTBEAT ``custom_mode``: ``main << 16 | sub << 24``."""
    if not 0 <= main <= 255 or not 0 <= sub <= 255:
        raise ValueError(f"PX4 mode ({main}, {sub}) out of range 0..255")
    return (int(main) << 16) | (int(sub) << 24)


def px4_decode_custom_mode(custom_mode: int) -> tuple[int, int]:
    """Split HEARTBEAT ``custom_mode`` into PX4 (main, sub) modes."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def px4_mode_name(main: int, sub: int = 0) -> str:
    """Name of a PX4 mode (``"OFFBOARD"``, ``"AUTO.LOITER"``...), or ``"UNKNOWN(main,sub)"``."""
    name = _MODE_NAMES.get((main, sub))
    if name is None and main != Px4MainMode.AUTO:
        name = _MODE_NAMES.get((main, 0))
    return name if name is not None else f"UNKNOWN({main},{sub})"


def px4_mode_from_name(name: str) -> tuple[int, int]:
    """(main, sub) of a PX4 mode name; ``HOLD`` is ``AUTO.LOITER``. ``ValueError`` if unknown."""
    try:
        return _MODE_BY_NAME[name.upper()]
    except KeyError:
        raise ValueError(
            f"unknown PX4 mode {name!r}; known: {', '.join(sorted(_MODE_BY_NAME))}"
        ) from None


@dataclass(frozen=True)
class HeartbeatInfo:
    """What a HEARTBEAT says about a PX4 vehicle."""

    mode: str
    main_mode: int
    sub_mode: int
    armed: bool
    custom_mode_enabled: bool
    autopilot: int
    vehicle_type: int
    system_status: int


def decode_heartbeat(msg: Any) -> HeartbeatInfo:
    """Mode name and armed flag of a HEARTBEAT.

    Without ``MAV_MODE_FLAG_CUSTOM_MODE_ENABLED`` the custom mode means nothing
    and the mode is ``"UNKNOWN"`` (as MAVSDK reads it).
    """
    custom = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
    main, sub = px4_decode_custom_mode(msg.custom_mode)
    return HeartbeatInfo(
        mode=px4_mode_name(main, sub) if custom else "UNKNOWN",
        main_mode=main,
        sub_mode=sub,
        armed=bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED),
        custom_mode_enabled=custom,
        autopilot=msg.autopilot,
        vehicle_type=msg.type,
        system_status=msg.system_status,
    )


# --------------------------------------------------------------------------- setpoints

_IGN_X, _IGN_Y, _IGN_Z = 1, 2, 4
_IGN_VX, _IGN_VY, _IGN_VZ = 8, 16, 32
_IGN_AX, _IGN_AY, _IGN_AZ = 64, 128, 256
_FORCE = 512
_IGN_YAW, _IGN_YAW_RATE = 1024, 2048
_IGN_POS = _IGN_X | _IGN_Y | _IGN_Z
_IGN_VEL = _IGN_VX | _IGN_VY | _IGN_VZ
_IGN_ACC = _IGN_AX | _IGN_AY | _IGN_AZ


def type_mask(
    *,
    position: bool = False,
    velocity: bool = False,
    acceleration: bool = False,
    yaw: bool = False,
    yaw_rate: bool = False,
) -> int:
    """SET_POSITION_TARGET_LOCAL_NED ``type_mask`` that uses the named fields and ignores the rest."""
    mask = 0
    if not position:
        mask |= _IGN_POS
    if not velocity:
        mask |= _IGN_VEL
    if not acceleration:
        mask |= _IGN_ACC
    if not yaw:
        mask |= _IGN_YAW
    if not yaw_rate:
        mask |= _IGN_YAW_RATE
    return mask


TYPEMASK_POSITION = type_mask(position=True, yaw=True)
"""Position and yaw, as MAVSDK's ``set_position_ned`` (0x09F8)."""
TYPEMASK_VELOCITY = type_mask(velocity=True, yaw=True)
"""Velocity and yaw, as MAVSDK's ``set_velocity_ned`` (0x09C7)."""
TYPEMASK_ACCELERATION = type_mask(acceleration=True, yaw=True)
"""Acceleration and yaw."""
TYPEMASK_POS_VEL_ACC = type_mask(position=True, velocity=True, acceleration=True, yaw=True)
"""Position with velocity and acceleration feed-forward, and yaw: what ``gcs serve`` streams."""


@dataclass(frozen=True)
class Setpoint:
    """An offboard setpoint in the fleet's ENU frame; ``None`` marks a field the mask ignores.

    Units: m, m/s, m/s², rad (yaw from east, counter-clockwise), rad/s (about up).
    """

    pos_enu: tuple[float, float, float] | None = None
    vel_enu: tuple[float, float, float] | None = None
    acc_enu: tuple[float, float, float] | None = None
    yaw_enu: float | None = None
    yaw_rate_enu: float | None = None

    def is_finite(self) -> bool:
        """True when every field in use is finite (a vehicle refuses non-finite setpoints)."""
        for v in (self.pos_enu, self.vel_enu, self.acc_enu):
            if v is not None and not all(map(math.isfinite, v)):
                return False
        return all(s is None or math.isfinite(s) for s in (self.yaw_enu, self.yaw_rate_enu))


def _triple(v: ArrayLike) -> tuple[float, float, float]:
    a = np.asarray(v, dtype=np.float64).reshape(3)
    return float(a[0]), float(a[1]), float(a[2])


def setpoint_to_msg(sp: Setpoint, target_system: int, target_component: int = 1,
                    time_boot_ms: int = 0) -> Any:
    """Pack an ENU setpoint as SET_POSITION_TARGET_LOCAL_NED (frame MAV_FRAME_LOCAL_NED)."""
    # Component by component, without arrays: a single vehicle's link sends these at 100 Hz.
    ned = [c for v in (sp.pos_enu, sp.vel_enu, sp.acc_enu)
           for c in (_ZERO3 if v is None else enu_to_ned_xyz(*v))]
    yaw = float(yaw_enu_to_ned(float(sp.yaw_enu))) if sp.yaw_enu is not None else 0.0
    rate = float(yawrate_enu_to_ned(float(sp.yaw_rate_enu))) if sp.yaw_rate_enu is not None else 0.0
    mask = _MASKS[(sp.pos_enu is not None, sp.vel_enu is not None, sp.acc_enu is not None,
                   sp.yaw_enu is not None, sp.yaw_rate_enu is not None)]
    return _SPT(time_boot_ms & 0xFFFFFFFF, target_system, target_component, mavlink.MAV_FRAME_LOCAL_NED,
                mask, *ned, yaw, rate)


class SetpointBatch:
    """One SET_POSITION_TARGET_LOCAL_NED per vehicle of a fleet, packed in one go: position,
    velocity, acceleration feed-forward and yaw (what ``gcs serve`` streams), ENU in, NED out.

    ``frame(k, mav, time_boot_ms)`` is the frame ``mav.send(setpoint_to_msg(Setpoint(pos_enu[k],
    vel_enu[k], acc_enu[k], yaw_enu[k]), target_systems[k], target_component, time_boot_ms))``
    would write, with ``mav`` moved the same way (sequence, counters, signing timestamp); the
    caller writes it (``conn.write``). The MAVLink 2 framing is done here, with pymavlink's CRC,
    because its generic path builds a message, a header object and several buffers per frame,
    at 100 Hz for every vehicle of a fleet. The payloads of the whole fleet are filled by numpy
    here, when the set-points are computed; what depends on the moment of sending (the time
    stamp, the link's sequence number, so the CRC and the signature) is written per frame by
    ``frame``, which the caller runs under the link's send lock. 50 frames cost about a third
    of 50 pymavlink sends, and the sends that follow a tick's wake-up only the per-frame part.

    Parameters
    ----------
    target_systems : (N,) sysids.
    pos_enu, vel_enu, acc_enu : (N, 3) m, m/s, m/s².  yaw_enu : (N,) rad.
    target_component : the autopilot's component id.

    Attributes
    ----------
    target_systems : list of int, as given.
    ok : (N,) bool. False for a row with a value that is not finite or does not fit a
        float32 on the wire; ``frame`` refuses those rows (a vehicle refuses such set-points).
    """

    def __init__(self, target_systems: Sequence[int], pos_enu: ArrayLike, vel_enu: ArrayLike,
                 acc_enu: ArrayLike, yaw_enu: ArrayLike, target_component: int = 1) -> None:
        self.target_systems = [int(s) for s in target_systems]
        n = len(self.target_systems)
        # One (n, 3, 3) block through the frame conversion, then yaw; yaw rate stays 0.
        block = np.stack([np.asarray(v, dtype=np.float64).reshape(n, 3) for v in (pos_enu, vel_enu, acc_enu)],
                         axis=1)
        values = np.zeros((n, 11))
        values[:, :9] = enu_to_ned(block).reshape(n, 9)
        values[:, 9] = yaw_enu_to_ned(np.asarray(yaw_enu, dtype=np.float64).reshape(n))
        # NaN fails the comparison too.
        self.ok: NDArray[np.bool_] = (np.abs(values) <= _FLOAT32_MAX).all(axis=1)
        rec = np.repeat(_SPT_TEMPLATE, n)
        rec["values"] = np.where(self.ok[:, None], values, 0.0)
        rec["target_system"], rec["target_component"] = self.target_systems, target_component
        data = rec.tobytes()
        size = _SPT_FRAME.itemsize
        self._rows = [bytearray(data[k * size:(k + 1) * size]) for k in range(n)]

    def frame(self, k: int, mav: Any, time_boot_ms: int = 0) -> bytes:
        """Row ``k``'s frame as ``mav`` sends it at ``time_boot_ms``, with ``mav`` moved as a send moves it.

        Raises ValueError for a row that is not ``ok``.
        """
        if not self.ok[k]:
            raise ValueError(f"refusing to send a non-finite or out-of-range setpoint to vehicle "
                             f"{self.target_systems[k]}")
        row = self._rows[k]
        row[2] = mavlink.MAVLINK_IFLAG_SIGNED if mav.signing.sign_outgoing else 0
        row[4], row[5], row[6] = mav.seq, mav.srcSystem, mav.srcComponent
        row[10:14] = (time_boot_ms & 0xFFFFFFFF).to_bytes(4, "little")
        # The CRC covers the frame from byte 1 to the payload's end, then the message's CRC_EXTRA:
        # that byte goes where the CRC will be, so that one contiguous run of bytes is summed.
        row[-2], row[-1] = _SPT.crc_extra, 0
        crc = mavlink.x25crc(bytes(row[1:-1])).crc
        row[-2], row[-1] = crc & 0xFF, crc >> 8
        frame = bytes(row)
        signing = mav.signing
        if signing.sign_outgoing:
            frame += _SIGNING_TAIL.pack(signing.link_id, signing.timestamp)[:7]
            frame += hashlib.sha256(signing.secret_key + frame).digest()[:6]
            signing.timestamp += 1
        mav.seq = (mav.seq + 1) % 256
        mav.total_packets_sent += 1
        mav.total_bytes_sent += len(frame)
        return frame


_SPT = mavlink.MAVLink_set_position_target_local_ned_message
_SIGNING_TAIL = struct.Struct("<BQ")
"""Link id and the 48-bit timestamp (the first 7 bytes), before the 6 bytes of signature."""

_SPT_FRAME = np.dtype([
    ("magic", "u1"), ("len", "u1"), ("incompat", "u1"), ("compat", "u1"), ("seq", "u1"), ("sysid", "u1"),
    ("compid", "u1"), ("msgid_lo", "<u2"), ("msgid_hi", "u1"),
    ("time_boot_ms", "<u4"), ("values", "<f4", (11,)),  # x, y, z, vx, vy, vz, afx, afy, afz, yaw, yaw_rate
    ("type_mask", "<u2"), ("target_system", "u1"), ("target_component", "u1"), ("coordinate_frame", "u1"),
    ("crc", "<u2"),
])
"""An unsigned SET_POSITION_TARGET_LOCAL_NED frame: MAVLink 2 header, the payload in wire order, CRC."""
_SPT_TEMPLATE = np.zeros(1, dtype=_SPT_FRAME)
"""What every such frame of ``SetpointBatch`` shares: marker, length, message id, mask, frame."""
_SPT_TEMPLATE["magic"], _SPT_TEMPLATE["len"] = mavlink.PROTOCOL_MARKER_V2, _SPT.unpacker.size
_SPT_TEMPLATE["msgid_lo"], _SPT_TEMPLATE["msgid_hi"] = _SPT.id & 0xFFFF, _SPT.id >> 16
_SPT_TEMPLATE["type_mask"] = type_mask(position=True, velocity=True, acceleration=True, yaw=True)
_SPT_TEMPLATE["coordinate_frame"] = mavlink.MAV_FRAME_LOCAL_NED
_FLOAT32_MAX = float(np.finfo(np.float32).max)


_ZERO3 = (0.0, 0.0, 0.0)
_MASKS = {(pos, vel, acc, yaw, rate): type_mask(position=pos, velocity=vel, acceleration=acc, yaw=yaw,
                                                 yaw_rate=rate)
          for pos in (False, True) for vel in (False, True) for acc in (False, True)
          for yaw in (False, True) for rate in (False, True)}
"""type_mask by which of (position, velocity, acceleration, yaw, yaw rate) a setpoint uses."""


def setpoint_from_msg(msg: Any) -> Setpoint:
    """Unpack SET_POSITION_TARGET_LOCAL_NED into an ENU ``Setpoint``.

    A field group is used only when none of its ignore bits is set (PX4 treats a
    partly ignored group the same way for position/velocity/acceleration). The
    FORCE bit is not supported and raises ``ValueError``, as does a frame other
    than MAV_FRAME_LOCAL_NED.
    """
    if msg.coordinate_frame != mavlink.MAV_FRAME_LOCAL_NED:
        raise ValueError(f"unsupported coordinate_frame {msg.coordinate_frame}; only LOCAL_NED (1)")
    m = msg.type_mask
    if m & _FORCE:
        raise ValueError("type_mask FORCE_SET (force setpoints) is not supported")

    def group(bits: int, vals: Sequence[float]) -> tuple[float, float, float] | None:
        return None if m & bits else _triple(ned_to_enu(vals))

    return Setpoint(
        pos_enu=group(_IGN_POS, (msg.x, msg.y, msg.z)),
        vel_enu=group(_IGN_VEL, (msg.vx, msg.vy, msg.vz)),
        acc_enu=group(_IGN_ACC, (msg.afx, msg.afy, msg.afz)),
        yaw_enu=None if m & _IGN_YAW else float(yaw_ned_to_enu(msg.yaw)),
        yaw_rate_enu=None if m & _IGN_YAW_RATE else -float(msg.yaw_rate),
    )


# --------------------------------------------------------------------------- commands

MAV_RESULT_NAMES = {
    mavlink.MAV_RESULT_ACCEPTED: "ACCEPTED",
    mavlink.MAV_RESULT_TEMPORARILY_REJECTED: "TEMPORARILY_REJECTED",
    mavlink.MAV_RESULT_DENIED: "DENIED",
    mavlink.MAV_RESULT_UNSUPPORTED: "UNSUPPORTED",
    mavlink.MAV_RESULT_FAILED: "FAILED",
    mavlink.MAV_RESULT_IN_PROGRESS: "IN_PROGRESS",
    6: "CANCELLED",  # MAV_RESULT_CANCELLED; not in every pymavlink release
}


@dataclass(frozen=True)
class CommandOutcome:
    """Result of a COMMAND_LONG exchange; ``result`` is None when no final ACK came."""

    command: int
    result: int | None
    attempts: int
    progress: int = 0

    @property
    def ok(self) -> bool:
        return self.result == mavlink.MAV_RESULT_ACCEPTED

    @property
    def name(self) -> str:
        if self.result is None:
            return "TIMEOUT"
        return MAV_RESULT_NAMES.get(self.result, f"MAV_RESULT({self.result})")


def command_long(
    conn: Any,
    target_system: int,
    target_component: int,
    command: int,
    params: Sequence[float] = (),
    *,
    retries: int = 3,
    timeout_s: float = 0.5,
    in_progress_timeout_s: float = 10.0,
    recv_ack: Callable[[float], Any] | None = None,
) -> CommandOutcome:
    """Send COMMAND_LONG and wait for its COMMAND_ACK, resending on silence.

    Parameters beyond those given are NaN, as MAVSDK sends them ("unset" to
    PX4). Each resend increments ``confirmation`` (MAVLink command protocol).
    An IN_PROGRESS ACK stops the resends and extends the wait up to
    ``in_progress_timeout_s``. ``recv_ack(timeout)`` returns the next
    COMMAND_ACK or None; by default the connection is read directly, so pass
    your own when another thread owns the connection.
    """
    if len(params) > 7:
        raise ValueError(f"COMMAND_LONG has 7 parameters, got {len(params)}")
    p = [float(x) for x in params] + [math.nan] * (7 - len(params))

    def default_recv(timeout: float) -> Any:
        return conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=timeout)

    recv = recv_ack or default_recv
    own = conn.mav.srcSystem
    attempts = 0
    progress = 0
    for confirmation in range(retries + 1):
        attempts += 1
        conn.mav.command_long_send(target_system, target_component, command, confirmation, *p)
        deadline = time.monotonic() + timeout_s
        while (remaining := deadline - time.monotonic()) > 0:
            ack = recv(remaining)
            if ack is None:
                break
            if ack.command != command:
                continue
            tgt = getattr(ack, "target_system", 0)
            if tgt not in (0, own):
                continue
            if ack.result == mavlink.MAV_RESULT_IN_PROGRESS:
                progress = getattr(ack, "progress", 0)
                deadline = time.monotonic() + in_progress_timeout_s
                continue
            return CommandOutcome(command, ack.result, attempts, progress)
        if progress:
            break
    return CommandOutcome(command, None, attempts, progress)


# --------------------------------------------------------------------------- signing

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
