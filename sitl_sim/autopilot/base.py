"""What every part of the SITL autopilot shares: the data in and out, the configuration, the base class.

- ``VehicleSnapshot``: the true state of a vehicle, as its estimator would see it (``tick``'s input);
- ``SimSetpoint`` (with ``SimAttitude``), ``TickOutput``: what ``tick`` hands ``LockstepSim`` and
  the node (setpoint, arm state, rotor effectiveness);
- ``LogLine``: a line for the node's log (everything also sent as STATUSTEXT);
- ``AutopilotConfig``: the static configuration of one vehicle's autopilot;
- ``Counters``: what the autopilot received, refused and clamped;
- ``AutopilotBase``: the state the mode machine, the command handlers and the
  telemetry builder all read (configuration, parameters, home, geofence, the
  vehicle's clocks and last snapshot) and the STATUSTEXT notices they all send.

Clocks: the vehicle's time since boot is the ``now_s`` every call is given (the
simulated time). Its Unix clock is that plus ``unix_offset_s``, which the node sets
(``set_unix_offset``: the host's Unix time at boot, plus ``NodeConfig.clock_offset_s``,
moved by any simulated time the node drops); until then it is 0, the Unix clock being
the simulated time as in lockstep. SYSTEM_TIME reports both.

Notes
-----
MAVLink contract implemented here: STATUSTEXT as PX4 sends it (a text beyond 50
bytes is chunked with the MAVLink 2 ``id``/``chunk_seq`` fields), rate-limited
per cause so that floods of bad input do not flood the link; the home position
and geofence every mode, command and stream is checked against.
Frames: ENU world / FLU body inside; NED/FRD only on the wire.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from protocol.mavlink import mavlink
from protocol.world import Origin, Scenario, Workspace
from sitl_sim.params import ParamSet, default_specs

__all__ = [
    "AutopilotBase",
    "AutopilotConfig",
    "Counters",
    "FloatArray",
    "LogLine",
    "SimAttitude",
    "SimSetpoint",
    "TickOutput",
    "VehicleSnapshot",
    "tuple3",
]

FloatArray = NDArray[np.float64]

M = mavlink
_FENCE_MARGIN_M = 0.3
_NOTICE_MIN_INTERVAL_S = 1.0
_STATUSTEXT_CHUNK = 50


@dataclass(frozen=True)
class VehicleSnapshot:
    """The true state of one vehicle as the autopilot's estimator would see it (ENU/FLU, SI).

    ``acc_enu`` is the acceleration (m/s², ENU, gravity not included; None: unknown,
    taken as 0), from which the simulated IMU's specific force follows.
    """

    pos_enu: NDArray[np.float64]
    vel_enu: NDArray[np.float64]
    R_enu_flu: NDArray[np.float64]
    omega_flu: NDArray[np.float64]
    landed: bool
    acc_enu: NDArray[np.float64] | None = None


@dataclass(frozen=True)
class SimAttitude:
    """An attitude or body-rate setpoint for ``LockstepSim.set_attitude_setpoints`` (ENU world, FLU body).

    ``q_enu_flu``: the desired attitude (w, x, y, z; FLU body to ENU world, unit), or None
    for body rates alone. ``rates_flu``: rad/s in the desired body frame, the feed-forward
    of an attitude or the rates flown without one. ``thrust_weights``: the collective
    thrust along body z in weights of the vehicle (1: its weight, hover when level).
    """

    q_enu_flu: tuple[float, float, float, float] | None
    rates_flu: tuple[float, float, float]
    thrust_weights: float


@dataclass(frozen=True)
class SimSetpoint:
    """A setpoint for ``LockstepSim.set_setpoints`` (ENU, SI), with its NaN conventions.

    NaN in a ``pos_enu`` component: that axis' position error is not used; NaN
    velocity: zero target velocity (but on an axis with a NaN position and an
    acceleration: no velocity loop, the axis is acceleration-controlled); NaN
    acceleration: no feed-forward; NaN yaw: hold the current yaw. With ``attitude``
    the vehicle flies that on its attitude loop alone (``set_attitude_setpoints``) and
    the other fields are not flown.
    """

    pos_enu: tuple[float, float, float]
    vel_enu: tuple[float, float, float]
    acc_enu: tuple[float, float, float]
    yaw_enu: float
    yaw_rate_enu: float = 0.0
    attitude: SimAttitude | None = None


class TickOutput(NamedTuple):
    """What ``Autopilot.tick`` returns: messages for every link, arm state, setpoint, rotor effectiveness.

    ``armed`` is whether the motors run (False also while a flight termination holds them
    off); ``rotor_effectiveness`` the share of its commanded thrust each rotor makes, in the
    airframe's rotor order (``LockstepSim.set_rotor_effectiveness``; injected motor failures).
    """

    messages: list[Any]
    armed: bool
    setpoint: SimSetpoint
    rotor_effectiveness: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)


@dataclass(frozen=True)
class LogLine:
    """A line for the node's log: vehicle time (s), MAV_SEVERITY, text."""

    t: float
    severity: int
    text: str


@dataclass(frozen=True)
class AutopilotConfig:
    """Static configuration of one vehicle's autopilot.

    ``home_enu`` is the spawn point (ENU m, fleet frame); ``workspace`` the
    geofence; ``origin`` the fleet frame's geodetic origin (LOCAL_POSITION_NED
    zero, GLOBAL_POSITION_INT derived from it).
    """

    sysid: int
    workspace: Workspace
    origin: Origin
    home_enu: tuple[float, float, float]
    compid: int = 1
    takeoff_alt_m: float = 2.5

    def __post_init__(self) -> None:
        if not 1 <= self.sysid <= 254:
            raise ValueError(f"sysid {self.sysid} outside 1..254")
        if not all(math.isfinite(c) for c in self.home_enu):
            raise ValueError(f"home_enu {self.home_enu} must be finite")

    @classmethod
    def from_scenario(cls, scenario: Scenario, sysid: int, home_enu: Sequence[float]) -> AutopilotConfig:
        """The configuration of vehicle ``sysid`` at ``home_enu`` (ENU, m) in ``scenario``'s world."""
        h = tuple(float(c) for c in home_enu)
        return cls(sysid=sysid, workspace=scenario.workspace, origin=scenario.origin,
                   home_enu=(h[0], h[1], h[2]))


@dataclass
class Counters:
    """What the autopilot received and what it refused, clamped or ignored, since boot."""

    commands: int = 0
    commands_unsupported: int = 0
    commands_denied: int = 0
    foreign: int = 0
    ignored: int = 0
    setpoints: int = 0
    setpoints_refused: int = 0
    setpoints_clamped: int = 0
    params_unknown: int = 0
    params_refused: int = 0
    failsafes: int = 0
    by_type: dict[str, int] = field(default_factory=dict)


class AutopilotBase:
    """The state and helpers shared by the parts of ``sitl_sim.autopilot.Autopilot``.

    Holds the configuration, the parameter set, the counters, home (ENU and
    geodetic), the geofence, the vehicle's clocks (``_now``, the time since boot
    in s, and ``unix_offset_s``) with its last snapshot (``_state``) and the
    STATUSTEXT outbox.
    """

    def __init__(self, config: AutopilotConfig, params: ParamSet | None = None) -> None:
        self.cfg = config
        self.params = params if params is not None else ParamSet(
            default_specs(config.sysid, config.takeoff_alt_m))
        self.counters = Counters()
        self._now = 0.0
        self._state: VehicleSnapshot | None = None
        self._home = np.array(config.home_enu, dtype=float)
        self._home_lla = config.origin.geodetic(self._home)
        self._fence_min = np.array(config.workspace.min, dtype=float)
        self._fence_max = np.array(config.workspace.max, dtype=float)
        self._fence_lo = self._fence_min + np.array([_FENCE_MARGIN_M, _FENCE_MARGIN_M, 0.0])
        self._fence_hi = self._fence_max - _FENCE_MARGIN_M
        self._outbox: list[Any] = []
        self._log: list[LogLine] = []
        self._last_notice: dict[str, float] = {}
        self._text_id = 0
        self._unix_offset_us = 0

    @property
    def unix_offset_s(self) -> float:
        """The vehicle's Unix clock minus its time since boot, s (``set_unix_offset``; 0 until set)."""
        return self._unix_offset_us / 1e6

    def set_unix_offset(self, unix_minus_boot_s: float) -> None:
        """From now on the vehicle's Unix clock is its time since boot plus ``unix_minus_boot_s`` (s).

        Kept to the microsecond, SYSTEM_TIME's resolution. Raises ValueError if it is not finite.
        """
        if not math.isfinite(unix_minus_boot_s):
            raise ValueError(f"unix_minus_boot_s = {unix_minus_boot_s}: must be finite")
        self._unix_offset_us = round(unix_minus_boot_s * 1e6)

    @property
    def sysid(self) -> int:
        """The vehicle's MAVLink system id, ``cfg.sysid``."""
        return self.cfg.sysid

    def notify(self, text: str, severity: int = M.MAV_SEVERITY_INFO, now_s: float | None = None) -> None:
        """Queue a STATUSTEXT for every link (sent by the next ``tick``) and a log line."""
        t = self._now if now_s is None else now_s
        self._log.append(LogLine(t, severity, text))
        self._text_id = self._text_id % 0xFFFF + 1
        self._outbox.extend(_statustext(text, severity, chunk_id=self._text_id))

    def pop_log(self) -> list[LogLine]:
        """Log lines (everything also sent as STATUSTEXT) since the last call."""
        out, self._log = self._log, []
        return out

    def _notice(self, key: str, text: str, severity: int = M.MAV_SEVERITY_WARNING) -> None:
        """A rate-limited ``notify``: floods of bad input must not flood STATUSTEXT.

        ``key`` must come from a small fixed set (never from wire data), so the
        table of last notices stays bounded whatever arrives.
        """
        last = self._last_notice.get(key, -math.inf)
        if self._now - last >= _NOTICE_MIN_INTERVAL_S:
            self._last_notice[key] = self._now
            self.notify(text, severity)

    def _p(self, name: str) -> float:
        return self.params[name]

    def _yaw_now(self) -> float:
        if self._state is None:
            return 0.0
        R = self._state.R_enu_flu
        return math.atan2(float(R[1, 0]), float(R[0, 0]))

    def _pos_now(self) -> NDArray[np.float64]:
        return self._home.copy() if self._state is None else np.array(self._state.pos_enu, dtype=float)

    def _inside_fence(self, p: NDArray[np.float64]) -> bool:
        return bool(np.all(p >= self._fence_min) and np.all(p <= self._fence_max))

    def _clamp_fence(self, p: FloatArray) -> FloatArray:
        """``p`` clamped into the geofence shrunk by ``_FENCE_MARGIN_M`` (not at the ground)."""
        return np.minimum(np.maximum(p, self._fence_lo), self._fence_hi)


def tuple3(a: Any) -> tuple[float, float, float]:
    """The first three elements of ``a`` as a tuple of floats."""
    return float(a[0]), float(a[1]), float(a[2])


def _statustext(text: str, severity: int, chunk_id: int) -> list[Any]:
    """STATUSTEXT messages for ``text``; beyond 50 bytes it is chunked (MAVLink 2 ``id``/``chunk_seq``)."""
    data = text.encode("ascii", "replace")
    if len(data) <= _STATUSTEXT_CHUNK:
        return [M.MAVLink_statustext_message(severity, data, 0, 0)]
    cid = chunk_id
    chunks = [data[k:k + _STATUSTEXT_CHUNK] for k in range(0, len(data), _STATUSTEXT_CHUNK)]
    if len(chunks[-1]) == _STATUSTEXT_CHUNK:
        chunks.append(b"")
    return [M.MAVLink_statustext_message(severity, c, cid, k) for k, c in enumerate(chunks)]
