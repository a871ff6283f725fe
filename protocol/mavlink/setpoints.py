"""Offboard setpoints as SET_POSITION_TARGET_LOCAL_NED.

The setpoint part of the wire contract: the message's ``type_mask``
(``type_mask``, ``TYPEMASK_*``), the ENU ``Setpoint`` the fleet computes, its
packing into and out of the message (``setpoint_to_msg``, ``setpoint_from_msg``)
and the MAVLink 2 framing of a whole fleet's setpoints at once (``SetpointBatch``,
on its frame template).

Notes
-----
Frames: NED/FRD on the wire, ENU/FLU inside, converted only in ``protocol/``.
A ``Setpoint`` is ENU (yaw from east, counter-clockwise; yaw rate about up); the
message is MAV_FRAME_LOCAL_NED (yaw from north, clockwise; yaw rate about down).
The conversion is ``protocol.frames``' and happens here, on packing and unpacking.
"""

from __future__ import annotations

import hashlib
import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass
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
from protocol.mavlink.endpoint import mavlink

__all__ = [
    "TYPEMASK_ACCELERATION",
    "TYPEMASK_POSITION",
    "TYPEMASK_POS_VEL_ACC",
    "TYPEMASK_VELOCITY",
    "Setpoint",
    "SetpointBatch",
    "setpoint_from_msg",
    "setpoint_to_msg",
    "type_mask",
]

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
    """One SET_POSITION_TARGET_LOCAL_NED per vehicle of a fleet, packed in one go; ENU in, NED out.

    Each carries position, velocity, acceleration feed-forward and yaw (what ``gcs serve``
    streams).

    ``frame(k, mav, time_boot_ms)`` is the frame ``mav.send(setpoint_to_msg(Setpoint(pos_enu[k],
    vel_enu[k], acc_enu[k], yaw_enu[k]), target_systems[k], target_component, time_boot_ms))``
    would write, with ``mav`` moved the same way (sequence, counters, signing timestamp); the
    caller writes it (``conn.write``). The MAVLink 2 framing is done here, with pymavlink's CRC,
    because its generic path builds a message, a header object and several buffers per frame,
    at 100 Hz for every vehicle of a fleet. The payloads of the whole fleet are filled by numpy
    here, when the set-points are computed; what depends on the moment of sending (the time
    stamp, the link's sequence number, so the CRC and the signature) is written per frame by
    ``frame``, which the caller runs under the link's send lock, so that the sends that follow
    a tick's wake-up do only the per-frame part.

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
    """Unpack SET_POSITION_TARGET_LOCAL_NED into an ENU ``Setpoint``, the inverse of ``setpoint_to_msg``.

    A ``Setpoint`` holds whole groups: one is used only when none of its ignore bits
    is set. (A vehicle decodes every component on its own, as PX4 does:
    ``protocol.mavlink.offboard``.) The FORCE bit is not supported and raises
    ``ValueError``, as does a frame other than MAV_FRAME_LOCAL_NED.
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
