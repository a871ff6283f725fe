"""The SITL vehicle's parameter set: fixed, typed, PX4 names, PX4 wire encoding.

The set is fixed at construction (no parameter appears or disappears while the
vehicle runs), listed in a stable order (sorted by name, as PX4 lists them), so
``param_count`` and every ``param_index`` never change. Values are checked
against a range on set.

Wire encoding, as PX4 (``MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE``): a
REAL32 parameter travels as its float value; an INT32 parameter travels as its
int32 bit pattern reinterpreted as a float32 in ``param_value``.

Pure: no I/O, no clocks.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterator
from dataclasses import dataclass

from protocol.mavlink import mavlink

__all__ = [
    "PARAM_TYPE_INT32",
    "PARAM_TYPE_REAL32",
    "ParamSet",
    "ParamSetError",
    "ParamSpec",
    "decode_wire",
    "default_specs",
    "encode_wire",
]

PARAM_TYPE_REAL32: int = mavlink.MAV_PARAM_TYPE_REAL32
PARAM_TYPE_INT32: int = mavlink.MAV_PARAM_TYPE_INT32

_INT32_MIN, _INT32_MAX = -(2**31), 2**31 - 1
_F32 = struct.Struct("<f")
_I32 = struct.Struct("<i")


class ParamSetError(ValueError):
    """A parameter set that was refused; the message names the parameter, the value and the rule."""


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: PX4 name (<= 16 chars), wire type, default, inclusive range, meaning.

    ``read_only`` parameters are listed and readable but refuse PARAM_SET.
    """

    name: str
    type: int
    default: float
    min: float
    max: float
    description: str
    read_only: bool = False

    def __post_init__(self) -> None:
        if not 0 < len(self.name) <= 16 or not self.name.isascii():
            raise ValueError(f"parameter name {self.name!r} must be 1..16 ASCII characters")
        if self.type not in (PARAM_TYPE_REAL32, PARAM_TYPE_INT32):
            raise ValueError(f"parameter {self.name}: type {self.type} is neither REAL32 nor INT32")
        if not self.min <= self.default <= self.max:
            raise ValueError(
                f"parameter {self.name}: default {self.default} outside [{self.min}, {self.max}]")
        if self.type == PARAM_TYPE_INT32 and self.default != int(self.default):
            raise ValueError(f"parameter {self.name}: INT32 default {self.default} is not an integer")


def default_specs(sysid: int = 1, takeoff_alt_m: float = 2.5) -> tuple[ParamSpec, ...]:
    """The vehicle's parameters with PX4 defaults (``MAV_SYS_ID`` is the vehicle's sysid)."""
    f, i = PARAM_TYPE_REAL32, PARAM_TYPE_INT32
    return (
        ParamSpec("COM_ARM_WO_GPS", i, 1, 0, 1, "arming without GPS allowed (1)"),
        ParamSpec("COM_DISARM_LAND", f, 2.0, -1.0, 20.0,
                  "s on the ground after landing before auto-disarm; <= 0 disables"),
        ParamSpec("COM_DISARM_PRFLT", f, 10.0, -1.0, 20.0,
                  "s armed on the ground without taking off before auto-disarm; <= 0 disables"),
        ParamSpec("COM_FAIL_ACT_T", f, 5.0, 0.0, 25.0,
                  "s in Hold after a failsafe triggers before its action (COM_OBL_ACT) runs"),
        ParamSpec("COM_OBL_ACT", i, 0, 0, 1, "offboard-loss action after COM_FAIL_ACT_T: 0 Land, 1 Hold"),
        ParamSpec("COM_OF_LOSS_T", f, 1.0, 0.0, 60.0,
                  "s of offboard setpoint silence before the offboard-loss failsafe"),
        ParamSpec("COM_RC_IN_MODE", i, 4, 0, 4, "RC input mode: 4 = no RC (stick input disabled)"),
        ParamSpec("MAV_SYS_ID", i, sysid, 1, 254, "MAVLink system id of this vehicle", read_only=True),
        ParamSpec("MAV_TYPE", i, mavlink.MAV_TYPE_QUADROTOR, 0, 255, "MAV_TYPE reported in HEARTBEAT",
                  read_only=True),
        ParamSpec("MIS_TAKEOFF_ALT", f, takeoff_alt_m, 0.0, 80.0, "m above home reached by takeoff"),
        ParamSpec("MPC_ACC_DOWN_MAX", f, 3.0, 2.0, 15.0, "m/s^2 vertical acceleration limit, downward"),
        ParamSpec("MPC_ACC_HOR", f, 3.0, 2.0, 15.0, "m/s^2 horizontal acceleration limit of trajectories"),
        ParamSpec("MPC_ACC_UP_MAX", f, 4.0, 2.0, 15.0, "m/s^2 vertical acceleration limit, upward"),
        ParamSpec("MPC_LAND_SPEED", f, 0.7, 0.2, 3.0, "m/s descent speed in Land"),
        ParamSpec("MPC_THR_HOVER", f, 0.5, 0.1, 0.8,
                  "normalised thrust of hover: offboard attitude thrust T is flown as T / MPC_THR_HOVER "
                  "times the vehicle's weight"),
        ParamSpec("MPC_TKO_SPEED", f, 1.5, 0.5, 5.0, "m/s climb speed in Takeoff"),
        ParamSpec("MPC_XY_CRUISE", f, 5.0, 0.5, 20.0,
                  "m/s speed toward a position goal (offboard position steps, reposition, RTL)"),
        ParamSpec("MPC_XY_VEL_MAX", f, 12.0, 0.5, 20.0, "m/s horizontal speed limit of offboard velocity"),
        ParamSpec("MPC_Z_VEL_MAX_DN", f, 1.5, 0.5, 4.0, "m/s descent speed limit of offboard velocity"),
        ParamSpec("MPC_Z_VEL_MAX_UP", f, 3.0, 0.5, 8.0, "m/s climb speed limit of offboard velocity"),
        ParamSpec("NAV_MC_ALT_RAD", f, 0.1, 0.05, 10.0, "m: Takeoff is done within this of its altitude"),
        ParamSpec("SYS_AUTOSTART", i, 4001, 0, 9_999_999, "airframe id (PX4 generic quadrotor)",
                  read_only=True),
    )


def encode_wire(value: float, ptype: int) -> float:
    """Value as it travels in ``param_value``: REAL32 as is, INT32 as its bits read as float32."""
    if ptype == PARAM_TYPE_INT32:
        return _F32.unpack(_I32.pack(int(value)))[0]
    return float(value)


def decode_wire(wire: float, ptype: int) -> float:
    """Inverse of ``encode_wire`` (raises ``ParamSetError`` if ``wire`` is not a float32)."""
    if ptype == PARAM_TYPE_INT32:
        try:
            return float(_I32.unpack(_F32.pack(wire))[0])
        except (struct.error, OverflowError) as exc:
            raise ParamSetError(f"INT32 wire value {wire!r} does not fit a float32: {exc}") from None
    return float(wire)


class ParamSet:
    """The values of a fixed list of ``ParamSpec``s, in stable (sorted by name) order."""

    def __init__(self, specs: tuple[ParamSpec, ...] | None = None) -> None:
        specs = default_specs() if specs is None else specs
        ordered = sorted(specs, key=lambda s: s.name)
        names = [s.name for s in ordered]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate parameter names in {names}")
        self._specs: tuple[ParamSpec, ...] = tuple(ordered)
        self._index = {s.name: k for k, s in enumerate(ordered)}
        self._values: list[float] = [float(s.default) for s in ordered]

    def __len__(self) -> int:
        return len(self._specs)

    def __contains__(self, name: object) -> bool:
        return name in self._index

    def __iter__(self) -> Iterator[ParamSpec]:
        return iter(self._specs)

    @property
    def names(self) -> tuple[str, ...]:
        """The parameter names in list order (sorted by name, as their indices are)."""
        return tuple(s.name for s in self._specs)

    def index(self, name: str) -> int:
        """Position of ``name`` in the list (``KeyError`` if unknown)."""
        return self._index[name]

    def spec(self, name_or_index: str | int) -> ParamSpec:
        """The spec by name or index (``KeyError``/``IndexError`` if unknown)."""
        if isinstance(name_or_index, int):
            if not 0 <= name_or_index < len(self._specs):
                raise IndexError(f"parameter index {name_or_index} outside 0..{len(self._specs) - 1}")
            return self._specs[name_or_index]
        return self._specs[self._index[name_or_index]]

    def __getitem__(self, name: str) -> float:
        return self._values[self._index[name]]

    def get_int(self, name: str) -> int:
        """The value of parameter ``name`` as an int (``KeyError`` if unknown)."""
        return int(self[name])

    def set(self, name: str, value: float) -> float:
        """Set a parameter from its plain value (not wire encoded); returns the stored value.

        Raises ``KeyError`` for an unknown name and ``ParamSetError`` for a
        read-only parameter, a non-finite or out-of-range value, or a
        non-integer value for an INT32 parameter.
        """
        k = self._index[name]
        s = self._specs[k]
        if s.read_only:
            raise ParamSetError(f"{name} is read-only")
        v = float(value)
        if not math.isfinite(v):
            raise ParamSetError(f"{name} = {v}: must be finite")
        if s.type == PARAM_TYPE_INT32 and v != int(v):
            raise ParamSetError(f"{name} = {v}: INT32 parameter needs an integer")
        if not s.min <= v <= s.max:
            raise ParamSetError(f"{name} = {v:g}: outside [{s.min:g}, {s.max:g}]")
        self._values[k] = v
        return v

    def set_from_wire(self, name: str, wire: float, wire_type: int) -> float:
        """Apply a PARAM_SET: ``wire`` decoded by ``wire_type``; returns the stored value.

        An INT32 parameter also accepts a REAL32 PARAM_SET holding an integral
        value (what a plain pymavlink ``param_set_send`` produces); a REAL32
        parameter refuses an INT32 set. Errors as ``set``.
        """
        s = self.spec(name)
        if wire_type == s.type:
            value = decode_wire(wire, wire_type)
        elif s.type == PARAM_TYPE_INT32 and wire_type == PARAM_TYPE_REAL32:
            value = float(wire)
        else:
            raise ParamSetError(f"{name}: PARAM_SET type {wire_type} does not match parameter type {s.type}")
        if s.type == PARAM_TYPE_INT32 and math.isfinite(value) and not _INT32_MIN <= value <= _INT32_MAX:
            raise ParamSetError(f"{name} = {value:g}: outside int32")
        return self.set(name, value)

    def wire(self, name_or_index: str | int) -> tuple[str, float, int, int, int]:
        """PARAM_VALUE fields ``(param_id, param_value, param_type, param_count, param_index)``."""
        s = self.spec(name_or_index)
        k = self._index[s.name]
        return s.name, encode_wire(self._values[k], s.type), s.type, len(self._specs), k
