"""The Zenoh side of the wire contract: key space and payloads.

Key space (one prefix per fleet, docs/architecture.md, "Zenoh key space")::

    radswarm/<fleet>/vehicle/<sysid>/counts   CountBatch
    radswarm/<fleet>/vehicle/<sysid>/state    VehicleState
    radswarm/<fleet>/target/track             TargetTrack
    radswarm/<fleet>/formation                Formation
    radswarm/<fleet>/detection                Detection
    radswarm/<fleet>/alive/<node>             liveliness tokens

Every payload is a JSON object with a version field ``v`` (currently 1) so a
dashboard in any language can read it. Times ``t``/``t0``/``t1`` are the
sender's clock in seconds (Unix time when networked, simulated time in
lockstep). Positions and velocities are ENU metres and m/s in the fleet frame.

Decoding never raises: ``decode`` returns the payload or a ``DecodeError``
value. Sessions and subscriber callbacks are in ``protocol.session``; this module
imports no Zenoh, so the pure ground-station core can use the payloads.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Annotated, Any, Literal, TypeVar

import msgspec

__all__ = [
    "DEFAULT_ROUTER",
    "PAYLOAD_VERSION",
    "CountBatch",
    "DecodeError",
    "Detection",
    "FleetKeys",
    "Formation",
    "Payload",
    "TargetTrack",
    "VehicleState",
    "decode",
    "encode",
    "payload_kind",
]

PAYLOAD_VERSION = 1
DEFAULT_ROUTER = "tcp/127.0.0.1:7447"

_FLEET_RE = re.compile(r"^[A-Za-z0-9_\-]+$")

Vec3 = tuple[float, float, float]
SysId = Annotated[int, msgspec.Meta(ge=1, le=255)]
NonNeg = Annotated[int, msgspec.Meta(ge=0)]


# --------------------------------------------------------------------------- keys


@dataclass(frozen=True)
class FleetKeys:
    """Key expressions of one fleet. ``fleet`` is letters, digits, ``_`` and ``-``."""

    fleet: str

    def __post_init__(self) -> None:
        if not _FLEET_RE.match(self.fleet):
            raise ValueError(
                f"fleet name {self.fleet!r} is not a valid key chunk; use letters, digits, _ and -"
            )

    @property
    def prefix(self) -> str:
        return f"radswarm/{self.fleet}"

    def counts(self, sysid: int | str = "*") -> str:
        return f"{self.prefix}/vehicle/{sysid}/counts"

    def state(self, sysid: int | str = "*") -> str:
        return f"{self.prefix}/vehicle/{sysid}/state"

    @property
    def target_track(self) -> str:
        return f"{self.prefix}/target/track"

    @property
    def formation(self) -> str:
        return f"{self.prefix}/formation"

    @property
    def detection(self) -> str:
        return f"{self.prefix}/detection"

    def alive(self, node: str = "*") -> str:
        if node != "*" and not _FLEET_RE.match(node):
            raise ValueError(f"node name {node!r} is not a valid key chunk")
        return f"{self.prefix}/alive/{node}"

    @property
    def everything(self) -> str:
        return f"{self.prefix}/**"

    @staticmethod
    def sysid_of(key: str) -> int | None:
        """The sysid in a ``.../vehicle/<sysid>/...`` key, or None."""
        m = re.search(r"/vehicle/(\d+)/", key)
        return int(m.group(1)) if m else None


# --------------------------------------------------------------------------- payloads


class _Base(msgspec.Struct, frozen=True, forbid_unknown_fields=False):
    v: int = PAYLOAD_VERSION


def _finite(name: str, *vals: float) -> None:
    for x in vals:
        if not math.isfinite(x):
            raise ValueError(f"{name} must be finite, got {x}")


class CountBatch(_Base, frozen=True):
    """Counts of one detector over ``[t0, t1]`` s (eq. 1 process). ``seq`` increases by 1 per batch."""

    sysid: SysId = 1
    seq: NonNeg = 0
    t0: float = 0.0
    t1: float = 0.0
    counts: NonNeg = 0
    cross_section_m2: Annotated[float, msgspec.Meta(gt=0)] = 2.77e-6

    def __post_init__(self) -> None:
        _finite("t0/t1", self.t0, self.t1)
        if self.t1 < self.t0:
            raise ValueError(f"t1 ({self.t1}) before t0 ({self.t0})")


class TargetTrack(_Base, frozen=True):
    """Target estimate at time ``t``: ENU position (m) and velocity (m/s)."""

    t: float = 0.0
    pos_enu: Vec3 = (0.0, 0.0, 0.0)
    vel_enu: Vec3 = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        _finite("t, pos_enu, vel_enu", self.t, *self.pos_enu, *self.vel_enu)


class VehicleState(_Base, frozen=True):
    """What the ground station knows of one vehicle."""

    t: float = 0.0
    sysid: SysId = 1
    pos_enu: Vec3 = (0.0, 0.0, 0.0)
    vel_enu: Vec3 = (0.0, 0.0, 0.0)
    yaw_enu: float = 0.0
    armed: bool = False
    mode: str = "UNKNOWN"
    link_up: bool = False
    in_formation: bool = False
    goal_enu: Vec3 | None = None
    phi: float | None = None
    """Navigation-function value (eq. 7) of the vehicle's planner, in [0, 1]."""

    def __post_init__(self) -> None:
        _finite("t, pos_enu, vel_enu, yaw_enu", self.t, *self.pos_enu, *self.vel_enu, self.yaw_enu)


class Formation(_Base, frozen=True):
    """Formation goals (ENU, m) with the vehicle each is assigned to, and solver status."""

    t: float = 0.0
    sysids: list[SysId] = msgspec.field(default_factory=list)
    goals_enu: list[Vec3] = msgspec.field(default_factory=list)
    weights: list[float] = msgspec.field(default_factory=list)
    status: str = "none"
    solve_ms: float = 0.0
    pmd_bound: float | None = None

    def __post_init__(self) -> None:
        if len(self.goals_enu) != len(self.sysids):
            raise ValueError("sysids and goals_enu must have the same length")
        if self.weights and len(self.weights) != len(self.sysids):
            raise ValueError("weights must be empty or one per vehicle")


class Detection(_Base, frozen=True):
    """LRT statistic against threshold, Chernoff bounds and the decision."""

    t: float = 0.0
    elapsed_s: float = 0.0
    deadline_s: float = 0.0
    statistic: float = 0.0
    threshold: float = 0.0
    pfa_bound: float = 1.0
    pmd_bound: float = 1.0
    decision: Literal["pending", "radioactive", "not_radioactive"] = "pending"
    decided_at_s: float | None = None
    gaps: NonNeg = 0


Payload = CountBatch | TargetTrack | VehicleState | Formation | Detection
P = TypeVar("P", CountBatch, TargetTrack, VehicleState, Formation, Detection)


@dataclass(frozen=True)
class DecodeError:
    """A payload that could not be decoded: why, and the start of what arrived."""

    kind: str
    reason: str
    excerpt: str

    def __str__(self) -> str:
        return f"cannot decode {self.kind}: {self.reason} (payload starts {self.excerpt!r})"


class _Version(msgspec.Struct):
    v: int


_encoder = msgspec.json.Encoder()
_version_decoder = msgspec.json.Decoder(_Version)
_decoders: dict[type, msgspec.json.Decoder[Any]] = {
    t: msgspec.json.Decoder(t) for t in (CountBatch, TargetTrack, VehicleState, Formation, Detection)
}


def encode(payload: Payload) -> bytes:
    """JSON bytes of a payload (raises ``ValueError`` on a non-finite float)."""
    return _encoder.encode(payload)


def decode(data: bytes | bytearray | memoryview | str, kind: type[P]) -> P | DecodeError:
    """Decode JSON into ``kind``; malformed JSON, wrong types or versions give a ``DecodeError``."""
    raw = data.encode() if isinstance(data, str) else bytes(data)
    excerpt = raw[:80].decode("utf-8", "replace")
    try:
        version = _version_decoder.decode(raw).v
    except msgspec.DecodeError as exc:
        return DecodeError(kind.__name__, f"no version field v: {exc}", excerpt)
    if version != PAYLOAD_VERSION:
        return DecodeError(
            kind.__name__, f"unknown version v={version} (this build reads v={PAYLOAD_VERSION})",
            excerpt,
        )
    try:
        return _decoders[kind].decode(raw)
    except (msgspec.DecodeError, ValueError, TypeError) as exc:
        return DecodeError(kind.__name__, str(exc), excerpt)


_KINDS: list[tuple[re.Pattern[str], type]] = [
    (re.compile(r"^vehicle/\d+/counts$"), CountBatch),
    (re.compile(r"^vehicle/\d+/state$"), VehicleState),
    (re.compile(r"^target/track$"), TargetTrack),
    (re.compile(r"^formation$"), Formation),
    (re.compile(r"^detection$"), Detection),
]


def payload_kind(key: str, fleet: str) -> type | None:
    """The payload type of ``protocol.topics`` published on ``key`` of ``fleet``, or None."""
    prefix = FleetKeys(fleet).prefix + "/"
    if not key.startswith(prefix):
        return None
    rest = key[len(prefix):]
    for pattern, kind in _KINDS:
        if pattern.match(rest):
            return kind
    return None
