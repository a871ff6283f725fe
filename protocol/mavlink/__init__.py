"""The MAVLink side of the wire contract, on pymavlink (MAVLink 2, common dialect).

What lives here and nowhere else, one module per part of the contract:

- ``endpoint``: connection helpers and endpoint parsing (``connect``,
  ``parse_endpoint``), the one datagram framer of every UDP link (``parse_datagram``,
  ``accept_frame``, ``could_hold_heartbeat``, counters by reason in ``FrameStats``),
  a socket several vehicles share (``system_segments``, ``shared_connection``) and the
  ground station's ids;
- ``modes``: PX4 custom-mode encoding (``px4_custom_mode``, ``decode_heartbeat``);
- ``setpoints``: SET_POSITION_TARGET_LOCAL_NED type masks and the ENU <-> NED
  packing of setpoints (``setpoint_to_msg``, ``SetpointBatch``, ``setpoint_from_msg``);
- ``offboard``: the vehicle's side of offboard: SET_POSITION_TARGET_LOCAL_NED in every
  frame, SET_POSITION_TARGET_GLOBAL_INT and SET_ATTITUDE_TARGET as PX4 flies them
  (``position_target_from_local_ned``, ``position_target_from_global_int``,
  ``attitude_target_from_msg``, refusals ``SetpointError``);
- ``commands``: the command protocol with retries (``command_long``);
- ``signing``: MAVLink 2 signing: key files (``load_signing_key``), a receive check
  that is not fooled by forged future timestamps, the PX4 unsigned policy and
  rejection counters (``setup_signing``);
- ``timesync``: TIMESYNC requests and PX4's answers (``timesync_request``,
  ``timesync_reply``) and SYSTEM_TIME (``system_time_msg``).

Every public name is importable from here (``from protocol.mavlink import X``).

Notes
-----
Importing this package selects MAVLink 2 and the common dialect in pymavlink
(``endpoint`` does it, and owns ``mavlink``, the generated dialect module).
Frames: NED/FRD on the wire, ENU/FLU inside, converted only in ``protocol/``.
"""

from __future__ import annotations

from protocol.mavlink.commands import MAV_RESULT_NAMES, CommandOutcome, command_long
from protocol.mavlink.endpoint import (
    GCS_COMPONENT_ID,
    GCS_SYSTEM_ID,
    Endpoint,
    FrameCounters,
    FrameStats,
    Segment,
    accept_frame,
    connect,
    could_hold_heartbeat,
    kernel_drops,
    mavlink,
    parse_datagram,
    parse_endpoint,
    shared_connection,
    system_segments,
)
from protocol.mavlink.modes import (
    HeartbeatInfo,
    Px4AutoSubMode,
    Px4MainMode,
    decode_heartbeat,
    px4_custom_mode,
    px4_decode_custom_mode,
    px4_mode_from_name,
    px4_mode_name,
)
from protocol.mavlink.offboard import (
    ATTITUDE_TARGET_THRUST_BODY_SET,
    AttitudeTarget,
    PositionTarget,
    SetpointError,
    attitude_target_from_msg,
    position_target_from_global_int,
    position_target_from_local_ned,
)
from protocol.mavlink.setpoints import (
    TYPEMASK_ACCELERATION,
    TYPEMASK_POS_VEL_ACC,
    TYPEMASK_POSITION,
    TYPEMASK_VELOCITY,
    Setpoint,
    SetpointBatch,
    setpoint_from_msg,
    setpoint_to_msg,
    type_mask,
)
from protocol.mavlink.signing import (
    ALLOWED_UNSIGNED_IDS,
    SigningKey,
    SigningKeyError,
    SigningStats,
    load_signing_key,
    setup_signing,
    signing_timestamp_now,
)
from protocol.mavlink.timesync import (
    TIMESYNC_HAS_TARGET,
    is_timesync_request,
    system_time_msg,
    timesync_reply,
    timesync_request,
)

__all__ = [
    "ALLOWED_UNSIGNED_IDS",
    "ATTITUDE_TARGET_THRUST_BODY_SET",
    "GCS_COMPONENT_ID",
    "GCS_SYSTEM_ID",
    "MAV_RESULT_NAMES",
    "TIMESYNC_HAS_TARGET",
    "TYPEMASK_ACCELERATION",
    "TYPEMASK_POSITION",
    "TYPEMASK_POS_VEL_ACC",
    "TYPEMASK_VELOCITY",
    "AttitudeTarget",
    "CommandOutcome",
    "Endpoint",
    "FrameCounters",
    "FrameStats",
    "HeartbeatInfo",
    "PositionTarget",
    "Px4AutoSubMode",
    "Px4MainMode",
    "Segment",
    "Setpoint",
    "SetpointBatch",
    "SetpointError",
    "SigningKey",
    "SigningKeyError",
    "SigningStats",
    "accept_frame",
    "attitude_target_from_msg",
    "command_long",
    "connect",
    "could_hold_heartbeat",
    "decode_heartbeat",
    "is_timesync_request",
    "kernel_drops",
    "load_signing_key",
    "mavlink",
    "parse_datagram",
    "parse_endpoint",
    "position_target_from_global_int",
    "position_target_from_local_ned",
    "px4_custom_mode",
    "px4_decode_custom_mode",
    "px4_mode_from_name",
    "px4_mode_name",
    "setpoint_from_msg",
    "setpoint_to_msg",
    "setup_signing",
    "shared_connection",
    "signing_timestamp_now",
    "system_segments",
    "system_time_msg",
    "timesync_reply",
    "timesync_request",
    "type_mask",
]
