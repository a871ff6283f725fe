"""What a PX4 vehicle makes of the offboard setpoint messages, as ENU targets.

A vehicle's side of the offboard contract: SET_POSITION_TARGET_LOCAL_NED,
SET_POSITION_TARGET_GLOBAL_INT and SET_ATTITUDE_TARGET decoded as PX4 v1.14's
MAVLink receiver decodes them, into the fleet's ENU frame (``PositionTarget``,
``AttitudeTarget``), or refused with the receiver's words (``SetpointError``).
Pure: the vehicle's attitude, the fleet origin and the home altitude come in as
arguments. (``protocol.mavlink.setpoints`` is the station's side: the setpoints it
packs, in MAV_FRAME_LOCAL_NED.)

Notes
-----
PX4 behaviour implemented here (``mavlink_receiver.cpp``, v1.14/v1.15):

- SET_POSITION_TARGET_LOCAL_NED, MAV_FRAME_LOCAL_NED: every position, velocity and
  acceleration component the ``type_mask`` does not ignore is used, each on its own
  (an ignored component is NaN, "not used", as in PX4's ``trajectory_setpoint``).
- MAV_FRAME_BODY_NED: position is never used; the velocity (when none of its three
  bits is set) is forward/right/down, turned by the vehicle's yaw only (vertical stays
  vertical); the acceleration (likewise) is FRD, turned by the whole attitude. Yaw is
  absolute, as in LOCAL_NED.
- Every other frame, MAV_FRAME_LOCAL_OFFSET_NED and MAV_FRAME_BODY_OFFSET_NED among
  them, is refused ("coordinate frame N unsupported"), as PX4 refuses them.
- FORCE with a used acceleration is refused ("force not supported"); a setpoint using
  neither position, velocity nor acceleration is refused ("invalid").
- SET_POSITION_TARGET_GLOBAL_INT: the position is used only when none of its bits is
  set; latitude and longitude go through PX4's projection (``protocol.frames``), the
  altitude is AMSL (MAV_FRAME_GLOBAL_INT) or above home (GLOBAL_RELATIVE_ALT_INT).
  GLOBAL_TERRAIN_ALT_INT needs a terrain estimate, which the simulated vehicles (no
  distance sensor) do not have: refused, where PX4 drops it silently; other frames are
  refused ("invalid coordinate frame N"). Velocity and acceleration are NED, each
  component on its own.
- SET_ATTITUDE_TARGET: the attitude quaternion (FRD body to NED) unless
  ATTITUDE_IGNORE, with the body yaw rate as a yaw-rate feed-forward unless ignored;
  else the body rates when neither the roll nor the pitch rate is ignored (an ignored
  yaw rate is 0); the collective thrust, normalised 0..1. A message with neither is
  refused (PX4 ignores it silently). THROTTLE_IGNORE is refused (PX4 would fly zero
  thrust) and so is THRUST_BODY_SET (bit 32: the dialect here has no ``thrust_body``).

Beyond PX4: a value that is not finite in a field the ``type_mask`` uses is refused
(PX4 would take a NaN for "not used" and fail its position controller over on an
infinity): only the mask says what is not used. So are a latitude or longitude out of
range and a quaternion of zero length.

Frames: NED/FRD in, ENU/FLU out (``protocol.frames``); SI units; yaw ENU (from east,
counter-clockwise), yaw rate about up.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from protocol.frames import (
    attitude_ned_frd_to_enu_flu,
    frd_to_flu,
    geodetic_to_ned,
    ned_to_enu,
    yaw_ned_to_enu,
    yawrate_ned_to_enu,
)
from protocol.mavlink.endpoint import mavlink
from protocol.mavlink.setpoints import (  # the type_mask bits of SET_POSITION_TARGET_*, defined once
    _FORCE,
    _IGN_ACC,
    _IGN_AX,
    _IGN_AY,
    _IGN_AZ,
    _IGN_POS,
    _IGN_VEL,
    _IGN_VX,
    _IGN_VY,
    _IGN_VZ,
    _IGN_X,
    _IGN_Y,
    _IGN_YAW,
    _IGN_YAW_RATE,
    _IGN_Z,
)

__all__ = [
    "ATTITUDE_TARGET_THRUST_BODY_SET",
    "AttitudeTarget",
    "PositionTarget",
    "SetpointError",
    "attitude_target_from_msg",
    "position_target_from_global_int",
    "position_target_from_local_ned",
]

M = mavlink
_NAN3 = (math.nan, math.nan, math.nan)

_ATT_IGN_ROLL_RATE = M.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
_ATT_IGN_PITCH_RATE = M.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
_ATT_IGN_YAW_RATE = M.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
_ATT_IGN_THROTTLE = M.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
_ATT_IGN_ATTITUDE = M.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
ATTITUDE_TARGET_THRUST_BODY_SET = 32
"""SET_ATTITUDE_TARGET ``type_mask`` bit: use the MAVLink 2 ``thrust_body`` extension (newer dialects)."""


class SetpointError(ValueError):
    """A setpoint message the vehicle does not fly; ``str()`` is what it says (STATUSTEXT).

    ``key`` names the cause from a small fixed set, for rate-limiting the notices.
    """

    def __init__(self, key: str, text: str) -> None:
        super().__init__(text)
        self.key = key


@dataclass(frozen=True)
class PositionTarget:
    """An offboard position/velocity/acceleration target in the fleet's ENU frame.

    As PX4's ``trajectory_setpoint``: NaN marks a component that is not used. Units: m,
    m/s, m/s², rad (yaw from east, counter-clockwise), rad/s (about up).
    """

    pos_enu: tuple[float, float, float] = _NAN3
    vel_enu: tuple[float, float, float] = _NAN3
    acc_enu: tuple[float, float, float] = _NAN3
    yaw_enu: float = math.nan
    yaw_rate_enu: float = math.nan

    @property
    def uses_position(self) -> bool:
        """True when at least one position component is used."""
        return not all(map(math.isnan, self.pos_enu))

    @property
    def uses_velocity(self) -> bool:
        """True when at least one velocity component is used."""
        return not all(map(math.isnan, self.vel_enu))

    @property
    def uses_acceleration(self) -> bool:
        """True when at least one acceleration component is used."""
        return not all(map(math.isnan, self.acc_enu))


@dataclass(frozen=True)
class AttitudeTarget:
    """An offboard attitude or body-rate target (ENU world, FLU body, SI).

    ``q_enu_flu``: the desired attitude (FLU body to ENU world, scalar first, unit), or
    None for body rates alone. ``rates_flu``: the body rates flown without an attitude
    (rad/s); NaN with one. ``yaw_rate_enu``: with an attitude, the yaw-rate feed-forward
    about up (rad/s; NaN: none). ``thrust``: the collective thrust, normalised as PX4's
    (0..1 as sent: the vehicle clamps it).
    """

    q_enu_flu: tuple[float, float, float, float] | None
    rates_flu: tuple[float, float, float]
    yaw_rate_enu: float
    thrust: float


def _used(name: str, mask: int, bit: int, value: float) -> float:
    """``value`` if the mask uses it (it must be finite), else NaN."""
    if mask & bit:
        return math.nan
    v = float(value)
    if not math.isfinite(v):
        raise SetpointError("sp-nonfinite", f"{name}: non-finite value")
    return v


def _yaw_fields(msg: Any, name: str) -> tuple[float, float]:
    """(yaw ENU, yaw rate ENU) of the message, NaN where ignored."""
    m = msg.type_mask
    yaw = _used(name, m, _IGN_YAW, msg.yaw)
    rate = _used(name, m, _IGN_YAW_RATE, msg.yaw_rate)
    return (math.nan if math.isnan(yaw) else float(yaw_ned_to_enu(yaw)),
            math.nan if math.isnan(rate) else float(yawrate_ned_to_enu(rate)))


def _target(name: str, mask: int, pos_enu: tuple[float, float, float], vel_enu: tuple[float, float, float],
            acc_enu: tuple[float, float, float], yaw_enu: float, yaw_rate_enu: float) -> PositionTarget:
    """The target, after PX4's checks: FORCE with an acceleration, and something to fly."""
    t = PositionTarget(pos_enu, vel_enu, acc_enu, yaw_enu, yaw_rate_enu)
    if t.uses_acceleration and mask & _FORCE:
        raise SetpointError("sp-force", f"{name} force not supported")
    if not (t.uses_position or t.uses_velocity or t.uses_acceleration):
        raise SetpointError("sp-empty", f"{name} invalid")
    return t


def _enu(x: float, y: float, z: float) -> tuple[float, float, float]:
    """ENU of a NED triple whose components may be NaN (not used)."""
    return y, x, -z


def _wire_triple(msg: Any, names: tuple[str, str, str], mask: int, bits: tuple[int, int, int],
                 label: str) -> tuple[float, float, float]:
    """A NED triple of the message, NaN where its bit is set; non-finite used values refused."""
    x, y, z = (_used(label, mask, b, getattr(msg, n)) for n, b in zip(names, bits, strict=True))
    return x, y, z


def position_target_from_local_ned(msg: Any, R_enu_flu: ArrayLike) -> PositionTarget:
    """SET_POSITION_TARGET_LOCAL_NED as PX4 flies it, for a vehicle at attitude ``R_enu_flu``.

    ``R_enu_flu`` (3, 3) is the vehicle's attitude (FLU body to ENU world) when the message
    arrives: MAV_FRAME_BODY_NED is turned by it (see the module docstring). Raises
    ``SetpointError`` with PX4's words.
    """
    name = "SET_POSITION_TARGET_LOCAL_NED"
    m = int(msg.type_mask)
    frame = int(msg.coordinate_frame)
    if frame == M.MAV_FRAME_LOCAL_NED:
        pos = _enu(*_wire_triple(msg, ("x", "y", "z"), m, (_IGN_X, _IGN_Y, _IGN_Z), name))
        vel = _enu(*_wire_triple(msg, ("vx", "vy", "vz"), m, (_IGN_VX, _IGN_VY, _IGN_VZ), name))
        acc = _enu(*_wire_triple(msg, ("afx", "afy", "afz"), m, (_IGN_AX, _IGN_AY, _IGN_AZ), name))
    elif frame == M.MAV_FRAME_BODY_NED:
        R = np.asarray(R_enu_flu, dtype=np.float64).reshape(3, 3)
        pos = _NAN3
        vel = acc = _NAN3
        if not m & _IGN_VEL:
            fwd, right, down = _wire_triple(msg, ("vx", "vy", "vz"), 0, (0, 0, 0), name)
            # Turned by the heading only: a tilted vehicle still climbs when asked to climb.
            yaw = math.atan2(float(R[1, 0]), float(R[0, 0]))
            c, s = math.cos(yaw), math.sin(yaw)
            vel = (c * fwd + s * right, s * fwd - c * right, -down)
        if not m & _IGN_ACC:
            a_frd = _wire_triple(msg, ("afx", "afy", "afz"), 0, (0, 0, 0), name)
            a = R @ frd_to_flu(a_frd)
            acc = (float(a[0]), float(a[1]), float(a[2]))
    else:
        raise SetpointError("sp-frame", f"{name} coordinate frame {frame} unsupported")
    yaw_enu, rate_enu = _yaw_fields(msg, name)
    return _target(name, m, pos, vel, acc, yaw_enu, rate_enu)


def position_target_from_global_int(msg: Any, origin_lla: tuple[float, float, float],
                                    home_alt_m: float) -> PositionTarget:
    """SET_POSITION_TARGET_GLOBAL_INT as PX4 flies it, in the ENU frame whose origin is ``origin_lla``.

    ``origin_lla``: the fleet frame's origin (lat deg, lon deg, alt m AMSL); ``home_alt_m``:
    the vehicle's home altitude, m AMSL (GLOBAL_RELATIVE_ALT_INT). Raises ``SetpointError``.
    """
    name = "SET_POSITION_TARGET_GLOBAL_INT"
    m = int(msg.type_mask)
    frame = int(msg.coordinate_frame)
    pos = _NAN3
    if not m & _IGN_POS:
        lat, lon, alt = msg.lat_int / 1e7, msg.lon_int / 1e7, _used(name, 0, 0, msg.alt)
        if frame == M.MAV_FRAME_GLOBAL_INT:
            amsl = alt
        elif frame == M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT:
            amsl = home_alt_m + alt
        elif frame == M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT:
            raise SetpointError("sp-terrain", f"{name}: no terrain estimate for frame {frame}")
        else:
            raise SetpointError("sp-frame", f"{name} invalid coordinate frame {frame}")
        if not (abs(lat) <= 90.0 and abs(lon) <= 180.0):
            raise SetpointError("sp-latlon", f"{name}: latitude {lat:g} or longitude {lon:g} out of range")
        ned = geodetic_to_ned((lat, lon, amsl), *origin_lla)
        p = ned_to_enu(ned)
        pos = (float(p[0]), float(p[1]), float(p[2]))
    vel = _enu(*_wire_triple(msg, ("vx", "vy", "vz"), m, (_IGN_VX, _IGN_VY, _IGN_VZ), name))
    acc = _enu(*_wire_triple(msg, ("afx", "afy", "afz"), m, (_IGN_AX, _IGN_AY, _IGN_AZ), name))
    yaw_enu, rate_enu = _yaw_fields(msg, name)
    return _target(name, m, pos, vel, acc, yaw_enu, rate_enu)


def attitude_target_from_msg(msg: Any) -> AttitudeTarget:
    """SET_ATTITUDE_TARGET as PX4 flies it on a multicopter (module docstring); raises ``SetpointError``."""
    name = "SET_ATTITUDE_TARGET"
    m = int(msg.type_mask)
    if m & ATTITUDE_TARGET_THRUST_BODY_SET:
        raise SetpointError("att-thrust-body", f"{name}: thrust_body (type_mask bit 32) not supported")
    if m & _ATT_IGN_THROTTLE:
        raise SetpointError("att-no-thrust", f"{name}: a setpoint without thrust is not supported")
    thrust = float(msg.thrust)
    if not math.isfinite(thrust):
        raise SetpointError("sp-nonfinite", f"{name}: non-finite thrust")
    if not m & _ATT_IGN_ATTITUDE:
        w, x, y, z = (float(c) for c in msg.q)
        try:
            q_enu, _ = attitude_ned_frd_to_enu_flu(w, x, y, z)
        except ValueError:
            raise SetpointError("att-quat", f"{name}: invalid attitude quaternion") from None
        yaw_rate = math.nan
        if not m & _ATT_IGN_YAW_RATE:
            r = float(msg.body_yaw_rate)
            if not math.isfinite(r):
                raise SetpointError("sp-nonfinite", f"{name}: non-finite value")
            yaw_rate = float(yawrate_ned_to_enu(r))
        return AttitudeTarget(q_enu, _NAN3, yaw_rate, thrust)
    if not m & (_ATT_IGN_ROLL_RATE | _ATT_IGN_PITCH_RATE):
        frd = (float(msg.body_roll_rate), float(msg.body_pitch_rate),
               0.0 if m & _ATT_IGN_YAW_RATE else float(msg.body_yaw_rate))
        if not all(map(math.isfinite, frd)):
            raise SetpointError("sp-nonfinite", f"{name}: non-finite value")
        w_flu = frd_to_flu(frd)
        return AttitudeTarget(None, (float(w_flu[0]), float(w_flu[1]), float(w_flu[2])), math.nan, thrust)
    raise SetpointError("att-empty", f"{name} ignores both the attitude and the body rates")
