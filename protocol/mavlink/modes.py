"""PX4 flight modes as HEARTBEAT carries them.

The mode part of the wire contract: PX4's main and AUTO sub modes
(``Px4MainMode``, ``Px4AutoSubMode``, ``Px4PosctlSubMode``), their packing into HEARTBEAT
``custom_mode`` (``px4_custom_mode``, ``px4_decode_custom_mode``), their names
(``px4_mode_name``, ``px4_mode_from_name``) and what a HEARTBEAT says about a
vehicle (``decode_heartbeat``, ``HeartbeatInfo``).

Notes
-----
Modes carry no frame quantity (NED/FRD on the wire, ENU/FLU inside), so nothing
here converts one.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from typing import Any

from protocol.mavlink.endpoint import mavlink

__all__ = [
    "HeartbeatInfo",
    "Px4AutoSubMode",
    "Px4MainMode",
    "Px4PosctlSubMode",
    "decode_heartbeat",
    "px4_custom_mode",
    "px4_decode_custom_mode",
    "px4_mode_from_name",
    "px4_mode_name",
]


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


class Px4PosctlSubMode(IntEnum):
    """PX4 sub modes of POSCTL (``custom_mode`` bits 24..31)."""

    POSCTL = 0
    ORBIT = 1


_MODE_NAMES: dict[tuple[int, int], str] = {
    (Px4MainMode.MANUAL, 0): "MANUAL",
    (Px4MainMode.ALTCTL, 0): "ALTCTL",
    (Px4MainMode.POSCTL, 0): "POSCTL",
    (Px4MainMode.POSCTL, Px4PosctlSubMode.ORBIT): "POSCTL.ORBIT",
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
_MODE_BY_NAME["ORBIT"] = _MODE_BY_NAME["POSCTL.ORBIT"]


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """Encode a PX4 main/sub mode as HEARTBEAT ``custom_mode``: ``main << 16 | sub << 24``."""
    if not 0 <= main <= 255 or not 0 <= sub <= 255:
        raise ValueError(f"PX4 mode ({main}, {sub}) out of range 0..255")
    return (int(main) << 16) | (int(sub) << 24)


def px4_decode_custom_mode(custom_mode: int) -> tuple[int, int]:
    """Split HEARTBEAT ``custom_mode`` into PX4 (main, sub) modes."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def px4_mode_name(main: int, sub: int = 0) -> str:
    """Name of a PX4 mode (``"OFFBOARD"``, ``"AUTO.LOITER"``, ``"POSCTL.ORBIT"``...).

    ``"UNKNOWN(main,sub)"`` if it has none; outside AUTO an unknown sub mode names the main mode.
    """
    name = _MODE_NAMES.get((main, sub))
    if name is None and main != Px4MainMode.AUTO:
        name = _MODE_NAMES.get((main, 0))
    return name if name is not None else f"UNKNOWN({main},{sub})"


def px4_mode_from_name(name: str) -> tuple[int, int]:
    """(main, sub) of a PX4 mode name; ``HOLD`` is ``AUTO.LOITER``, ``ORBIT`` ``POSCTL.ORBIT``.

    ``ValueError`` if unknown.
    """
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
