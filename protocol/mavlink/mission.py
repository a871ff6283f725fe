"""The mission protocol's items on the wire: MISSION_ITEM(_INT) in and out, checked, and placed in ENU.

One item of a mission, geofence or rally list is a ``MissionItem``: the wire
fields, kept as they arrived so that a download gives back what was uploaded.
Global positions are kept as integer degrees * 1e7 whichever message carried
them (MISSION_ITEM_INT, or the legacy MISSION_ITEM with float degrees).

- ``item_from_msg``: a received MISSION_ITEM or MISSION_ITEM_INT as a ``MissionItem``;
- ``check_item``: the MAV_MISSION_RESULT an item earns for a list type (PX4's
  checks, plus range checks on what PX4 would store and fly);
- ``item_to_msg``: the MISSION_ITEM_INT (or legacy MISSION_ITEM) that sends it back;
- ``item_position_enu``: where a global item lies in the fleet frame (ENU, m).

Notes
-----
Frames: items carry WGS-84 latitude/longitude and an altitude either above mean
sea level (``MAV_FRAME_GLOBAL``/``_INT``) or above home
(``MAV_FRAME_GLOBAL_RELATIVE_ALT``/``_INT``), or no position at all
(``MAV_FRAME_MISSION``). They are placed in the fleet's ENU frame here, through
``protocol.frames`` (the azimuthal equidistant projection GLOBAL_POSITION_INT
uses), and nowhere else.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from protocol.frames import geodetic_to_ned, ned_to_enu
from protocol.mavlink.endpoint import mavlink
from protocol.world import Origin

__all__ = [
    "FENCE_COMMANDS",
    "GLOBAL_FRAMES",
    "MAX_ITEMS",
    "MISSION_NAV_COMMANDS",
    "MISSION_OTHER_COMMANDS",
    "MISSION_RESULT_NAMES",
    "MISSION_TYPES",
    "RALLY_COMMANDS",
    "MissionItem",
    "check_item",
    "item_from_msg",
    "item_position_enu",
    "item_to_msg",
]

M = mavlink

MISSION_TYPES = (M.MAV_MISSION_TYPE_MISSION, M.MAV_MISSION_TYPE_FENCE, M.MAV_MISSION_TYPE_RALLY)
"""The list types a vehicle stores (MAV_MISSION_TYPE_ALL only clears)."""

MAX_ITEMS: dict[int, int] = {
    M.MAV_MISSION_TYPE_MISSION: 500,
    M.MAV_MISSION_TYPE_FENCE: 64,
    M.MAV_MISSION_TYPE_RALLY: 8,
}
"""Items per list type, PX4's storage sizes: a longer MISSION_COUNT is answered NO_SPACE."""

GLOBAL_FRAMES = {
    M.MAV_FRAME_GLOBAL: False, M.MAV_FRAME_GLOBAL_INT: False,
    M.MAV_FRAME_GLOBAL_RELATIVE_ALT: True, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: True,
}
"""The global frames PX4 accepts for items, and whether their altitude is above home."""

MISSION_NAV_COMMANDS = frozenset({
    M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_UNLIM, M.MAV_CMD_NAV_LOITER_TIME,
    M.MAV_CMD_NAV_LAND, M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_NAV_LOITER_TO_ALT,
    M.MAV_CMD_DO_SET_ROI_LOCATION, M.MAV_CMD_NAV_RETURN_TO_LAUNCH,
})
"""Commands a mission item with a global position may carry (PX4's list, without VTOL and gates)."""

MISSION_OTHER_COMMANDS = frozenset({
    M.MAV_CMD_DO_JUMP, M.MAV_CMD_DO_CHANGE_SPEED, M.MAV_CMD_DO_SET_HOME, M.MAV_CMD_DO_LAND_START,
    M.MAV_CMD_DO_TRIGGER_CONTROL, M.MAV_CMD_DO_DIGICAM_CONTROL, M.MAV_CMD_DO_MOUNT_CONFIGURE,
    M.MAV_CMD_DO_MOUNT_CONTROL, M.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW,
    M.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, M.MAV_CMD_SET_CAMERA_FOCUS,
    M.MAV_CMD_IMAGE_START_CAPTURE, M.MAV_CMD_IMAGE_STOP_CAPTURE, M.MAV_CMD_VIDEO_START_CAPTURE,
    M.MAV_CMD_VIDEO_STOP_CAPTURE, M.MAV_CMD_DO_SET_CAM_TRIGG_DIST, M.MAV_CMD_DO_SET_CAM_TRIGG_INTERVAL,
    M.MAV_CMD_SET_CAMERA_MODE, M.MAV_CMD_NAV_DELAY, M.MAV_CMD_NAV_RETURN_TO_LAUNCH,
    M.MAV_CMD_DO_SET_ROI_NONE, M.MAV_CMD_CONDITION_DELAY, M.MAV_CMD_DO_SET_ROI_WPNEXT_OFFSET,
})
"""Commands a mission item without a position (``MAV_FRAME_MISSION``) may carry, as PX4."""

FENCE_COMMANDS = frozenset({
    M.MAV_CMD_NAV_FENCE_RETURN_POINT, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
    M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION, M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION,
    M.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION,
})
"""Commands of geofence items."""

RALLY_COMMANDS = frozenset({M.MAV_CMD_NAV_RALLY_POINT})
"""Commands of rally items."""

MISSION_RESULT_NAMES: dict[int, str] = {
    k: v.name for k, v in M.enums["MAV_MISSION_RESULT"].items() if v.name != "MAV_MISSION_RESULT_ENUM_END"}
"""MAV_MISSION_RESULT value -> name, for messages."""

_CIRCLES = (M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, M.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION)
_DEG_E7_LAT = 90 * 10**7
_DEG_E7_LON = 180 * 10**7


@dataclass(frozen=True)
class MissionItem:
    """One stored item: the MISSION_ITEM_INT fields (``x``/``y`` degE7 in global frames, else raw)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int | float
    y: int | float
    z: float
    mission_type: int

    @property
    def is_global(self) -> bool:
        """True when the item carries a global position (a frame of ``GLOBAL_FRAMES``)."""
        return self.frame in GLOBAL_FRAMES

    @property
    def lat_deg(self) -> float:
        """Latitude, deg (global frames)."""
        return float(self.x) / 1e7

    @property
    def lon_deg(self) -> float:
        """Longitude, deg (global frames)."""
        return float(self.y) / 1e7


def item_from_msg(msg: Any) -> MissionItem:
    """A received MISSION_ITEM_INT, or legacy MISSION_ITEM (float degrees), as a ``MissionItem``.

    A legacy item's non-finite or far out-of-range degrees become an out-of-range
    degE7 value, so ``check_item`` refuses it instead of this raising.
    """
    legacy = msg.get_type() == "MISSION_ITEM"
    x: int | float = msg.x
    y: int | float = msg.y
    if msg.frame in GLOBAL_FRAMES and legacy:
        x, y = _deg_to_e7(float(msg.x)), _deg_to_e7(float(msg.y))
    elif not legacy:
        x, y = int(msg.x), int(msg.y)
    return MissionItem(int(msg.seq), int(msg.frame), int(msg.command), int(msg.current),
                       int(msg.autocontinue), float(msg.param1), float(msg.param2), float(msg.param3),
                       float(msg.param4), x, y, float(msg.z), int(getattr(msg, "mission_type", 0)))


def _deg_to_e7(deg: float) -> int:
    if not math.isfinite(deg) or abs(deg) > 1000.0:
        return 2**31 - 1
    return round(deg * 1e7)


def check_item(item: MissionItem, mission_type: int) -> int:
    """The MAV_MISSION_RESULT for storing ``item`` in a list of ``mission_type`` (ACCEPTED if fine).

    PX4's checks: a frame other than the global ones and ``MAV_FRAME_MISSION`` is
    UNSUPPORTED_FRAME; an unknown command UNSUPPORTED; a fence or rally command in
    a mission, or a polygon of fewer than 3 vertices, ERROR. Beyond PX4, what it
    would store and then fly is range-checked: latitude beyond +-90 deg is
    INVALID_PARAM5_X, longitude beyond +-180 deg INVALID_PARAM6_Y, a non-finite
    altitude INVALID_PARAM7, a non-finite or non-positive fence circle radius
    INVALID_PARAM1, and a mission-list command in a fence or rally list UNSUPPORTED.
    """
    if item.is_global:
        if not abs(int(item.x)) <= _DEG_E7_LAT:
            return M.MAV_MISSION_INVALID_PARAM5_X
        if not abs(int(item.y)) <= _DEG_E7_LON:
            return M.MAV_MISSION_INVALID_PARAM6_Y
        if not math.isfinite(item.z):
            return M.MAV_MISSION_INVALID_PARAM7
        allowed = MISSION_NAV_COMMANDS | FENCE_COMMANDS | RALLY_COMMANDS
    elif item.frame == M.MAV_FRAME_MISSION:
        allowed = MISSION_OTHER_COMMANDS
    else:
        return M.MAV_MISSION_UNSUPPORTED_FRAME
    if item.command not in allowed:
        return M.MAV_MISSION_UNSUPPORTED
    if mission_type == M.MAV_MISSION_TYPE_MISSION:
        if item.command in FENCE_COMMANDS | RALLY_COMMANDS:
            return M.MAV_MISSION_ERROR
    elif mission_type == M.MAV_MISSION_TYPE_FENCE:
        if item.command not in FENCE_COMMANDS:
            return M.MAV_MISSION_UNSUPPORTED
        if item.command in (M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
                            M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION):
            if not (math.isfinite(item.param1) and int(item.param1 + 0.5) >= 3):
                return M.MAV_MISSION_ERROR
        elif item.command in _CIRCLES and not (math.isfinite(item.param1) and item.param1 > 0):
            return M.MAV_MISSION_INVALID_PARAM1
    elif item.command not in RALLY_COMMANDS:
        return M.MAV_MISSION_UNSUPPORTED
    return M.MAV_MISSION_ACCEPTED


def item_to_msg(item: MissionItem, target_system: int, target_component: int, *, int_mode: bool,
                current: bool) -> Any:
    """The MISSION_ITEM_INT (``int_mode``) or legacy MISSION_ITEM that sends ``item``.

    As PX4: the frame follows the message (``*_INT`` frames in MISSION_ITEM_INT,
    the float ones in MISSION_ITEM), and ``current`` marks the active item.
    """
    frame = item.frame
    if item.is_global:
        rel = GLOBAL_FRAMES[frame]
        if int_mode:
            frame = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT if rel else M.MAV_FRAME_GLOBAL_INT
        else:
            frame = M.MAV_FRAME_GLOBAL_RELATIVE_ALT if rel else M.MAV_FRAME_GLOBAL
    args = (target_system, target_component, item.seq, frame, item.command, int(current), item.autocontinue,
            item.param1, item.param2, item.param3, item.param4)
    if int_mode:
        x, y = (int(item.x), int(item.y)) if item.is_global else (round(float(item.x)), round(float(item.y)))
        return M.MAVLink_mission_item_int_message(*args, x, y, item.z, item.mission_type)
    if item.is_global:
        return M.MAVLink_mission_item_message(*args, item.lat_deg, item.lon_deg, item.z, item.mission_type)
    return M.MAVLink_mission_item_message(*args, float(item.x), float(item.y), item.z, item.mission_type)


def item_position_enu(item: MissionItem, origin: Origin, home_alt_amsl_m: float) -> NDArray[np.float64]:
    """Where a global item lies in the fleet frame, ENU m (``z``: its altitude above the origin).

    ``home_alt_amsl_m`` is the home altitude above mean sea level (m) that
    relative altitudes are measured from.
    """
    alt = item.z + (home_alt_amsl_m if GLOBAL_FRAMES[item.frame] else 0.0)
    ned = geodetic_to_ned((item.lat_deg, item.lon_deg, alt), origin.lat_deg, origin.lon_deg, origin.alt_m)
    return np.asarray(ned_to_enu(ned), dtype=float)

