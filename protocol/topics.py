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

Decoding never raises, whatever arrives: ``decode`` returns the payload or a
``DecodeError`` value. It refuses a payload longer than ``MAX_PAYLOAD_BYTES``
before parsing it, nesting deeper than the interpreter's recursion limit, bytes
that are not UTF-8, NaN or Infinity literals (not JSON), numbers out of a
field's range (a float beyond the double range, an integer beyond the field's
bound) and wrong types. Unknown fields are accepted and ignored: a v1 reader
reads what a newer v1 writer adds (forward compatibility), and nothing of them
is kept. Sessions and subscriber callbacks are in ``protocol.session``; this
module imports no Zenoh, so the pure ground-station core can use the payloads.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Annotated, Any, Literal, TypeVar

import msgspec

__all__ = [
    "DEFAULT_ROUTER",
    "MAX_PAYLOAD_BYTES",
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
MAX_PAYLOAD_BYTES = 64 * 1024
"""Longest payload ``decode`` parses (bytes), well above the largest genuine one (a large team's
``Formation``); anything longer is refused before the parser sees it."""

_FLEET_RE = re.compile(r"^[A-Za-z0-9_\-]+$")

Vec3 = tuple[float, float, float]
SysId = Annotated[int, msgspec.Meta(ge=1, le=255)]
# Integers are bounded: JSON has no limit, and an integer beyond a double's range would
# overflow where the LRT turns counts into floats.
NonNeg = Annotated[int, msgspec.Meta(ge=0, le=2**63 - 1)]
Count = Annotated[int, msgspec.Meta(ge=0, le=2**32 - 1)]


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
        """``radswarm/<fleet>``, the start of every key of the fleet."""
        return f"radswarm/{self.fleet}"

    def counts(self, sysid: int | str = "*") -> str:
        """Key of vehicle ``sysid``'s ``CountBatch`` es (``*``: every vehicle's)."""
        return f"{self.prefix}/vehicle/{sysid}/counts"

    def state(self, sysid: int | str = "*") -> str:
        """Key of vehicle ``sysid``'s ``VehicleState`` (``*``: every vehicle's)."""
        return f"{self.prefix}/vehicle/{sysid}/state"

    @property
    def target_track(self) -> str:
        """Key of the ``TargetTrack``."""
        return f"{self.prefix}/target/track"

    @property
    def formation(self) -> str:
        """Key of the ``Formation``."""
        return f"{self.prefix}/formation"

    @property
    def detection(self) -> str:
        """Key of the ``Detection``."""
        return f"{self.prefix}/detection"

    def alive(self, node: str = "*") -> str:
        """Key of node ``node``'s liveliness token (``*``: every node's); a bad name raises ``ValueError``."""
        if node != "*" and not _FLEET_RE.match(node):
            raise ValueError(f"node name {node!r} is not a valid key chunk")
        return f"{self.prefix}/alive/{node}"

    @property
    def everything(self) -> str:
        """Key expression of every key of the fleet."""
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
    """Counts of one detector over ``[t0, t1]`` s (the Poisson process of eq. 1).

    Attributes
    ----------
    sysid : int
        The vehicle carrying the detector, 1..255.
    seq : int
        Batch number; increases by 1 per batch.
    t0, t1 : float
        The interval (s, sender's clock), ``t0 <= t1``, finite.
    counts : int
        Counts over the interval, 0..2**32 - 1.
    cross_section_m2 : float or None
        The detector's cross-section χ (m², eq. 1) as the sender states it; None: not stated.
        The ground station refuses a batch stating another χ than its configuration's for that
        vehicle, and its LRT always uses the configured one.
    """

    sysid: SysId = 1
    seq: NonNeg = 0
    t0: float = 0.0
    t1: float = 0.0
    counts: Count = 0
    cross_section_m2: Annotated[float, msgspec.Meta(gt=0)] | None = None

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
    setpoint_age_s: float | None = None
    """Seconds since the station last sent this vehicle a set-point; null if it has sent none."""
    failure: str | None = None
    """The failure the vehicle reports, which keeps it out of the team: ``"critical"``, ``"emergency"``,
    ``"flight_termination"`` (its HEARTBEAT's MAV_STATE) or ``"position_lost"``; null if none."""

    def __post_init__(self) -> None:
        _finite("t, pos_enu, vel_enu, yaw_enu", self.t, *self.pos_enu, *self.vel_enu, self.yaw_enu)


class Formation(_Base, frozen=True):
    """Formation goals (ENU, m) with the vehicle each is assigned to, and solver status.

    ``pmd_bound`` is the formation's PMD bound held static for the deadline (eq. 3); ``d1_m`` and
    ``d2_m`` are the separations (3d), (3e) it was designed at: d1 and d2 plus the tracking
    margins of the moment (m). All three are null when no solved formation is flown.
    """

    t: float = 0.0
    sysids: list[SysId] = msgspec.field(default_factory=list)
    goals_enu: list[Vec3] = msgspec.field(default_factory=list)
    weights: list[float] = msgspec.field(default_factory=list)
    status: str = "none"
    solve_ms: float = 0.0
    pmd_bound: float | None = None
    d1_m: float | None = None
    d2_m: float | None = None

    def __post_init__(self) -> None:
        if len(self.goals_enu) != len(self.sysids):
            raise ValueError("sysids and goals_enu must have the same length")
        if self.weights and len(self.weights) != len(self.sysids):
            raise ValueError("weights must be empty or one per vehicle")


class Detection(_Base, frozen=True):
    """LRT statistic against threshold, Chernoff bounds and the decision (eqs. 2-3).

    Attributes
    ----------
    t : float
        Time of the sample (s, the ground station's clock).
    elapsed_s, deadline_s : float
        Seconds since the detection window opened; the window's length T (s).
    statistic : float
        The log-likelihood ratio of the counts so far (eq. 2a).
    threshold : float or None
        The threshold J(p) the statistic is compared with (eq. 2a); null while (3b) has no root
        (``feasible`` false: the data so far cannot reach the PFA bound at any threshold).
    feasible : bool
        Whether the data so far gives the test a finite threshold.
    pfa_bound, pmd_bound : float
        Bounds on the probabilities of false alarm and missed detection (eq. 3) of the data so
        far (frozen at the decision).
    pmd_bound_projected : float or None
        The PMD bound the test will have at the deadline if the team holds its current
        formation for the rest of the window; null without a formation. Equal to
        ``pmd_bound`` once decided.
    decision : str
        ``"pending"``, ``"radioactive"``, ``"not_radioactive"`` or ``"inconclusive"``.
        *Not radioactive* is given only with a PMD bound at most the station's
        ``detection.max_pmd``; *inconclusive* when the bound is above it, when the test had
        no finite threshold, or when count data of a team member was missing for longer than
        ``detection.max_data_gap_s``. ``reason`` says which.
    decided_at_s : float or None
        Seconds since the window opened at which the decision was taken.
    gaps : int
        Count batches missing from the detectors' sequence numbers.
    reason : str or None
        Why the decision was taken; None while pending.
    refused : dict of str to int
        Count batches refused so far, by reason: the ground station's checks
        (``unknown_sysid``, ``cross_section``, ``future``, ``overlap``, ``rate``) and the LRT's
        own (``before_window``, ``after_deadline``, ``after_decision``, ``duplicate``, ...).
    data_link_up : bool
        Whether the station has its data link (the Zenoh router) at ``t``.
    early_upper, early_lower : float or None
        The sequential rule's stops (``detection.rule``): "radioactive" as soon as the
        statistic reaches ``early_upper`` = log(1/alpha_e), "not radioactive" as soon as it falls
        to ``early_lower`` = log(beta_e); null when only the deadline test runs. For the exact
        rule ``early_upper`` (and ``threshold``) is the boundary of its last look on the LR scale
        and ``pfa_bound`` the alpha it has spent (``gcs.core.fusion``, "Exact rule").
    """

    t: float = 0.0
    elapsed_s: float = 0.0
    deadline_s: float = 0.0
    statistic: float = 0.0
    threshold: float | None = None
    feasible: bool = False
    pfa_bound: float = 1.0
    pmd_bound: float = 1.0
    pmd_bound_projected: float | None = None
    decision: Literal["pending", "radioactive", "not_radioactive", "inconclusive"] = "pending"
    decided_at_s: float | None = None
    gaps: NonNeg = 0
    reason: str | None = None
    refused: dict[str, NonNeg] = msgspec.field(default_factory=dict)
    data_link_up: bool = True
    early_upper: float | None = None
    early_lower: float | None = None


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
    v: Annotated[int, msgspec.Meta(ge=0, le=2**31 - 1)]


_encoder = msgspec.json.Encoder()
_version_decoder = msgspec.json.Decoder(_Version)
_decoders: dict[type, msgspec.json.Decoder[Any]] = {
    t: msgspec.json.Decoder(t) for t in (CountBatch, TargetTrack, VehicleState, Formation, Detection)
}


def encode(payload: Payload) -> bytes:
    """JSON bytes of a payload (raises ``ValueError`` on a non-finite float)."""
    return _encoder.encode(payload)


def decode(data: bytes | bytearray | memoryview | str, kind: type[P]) -> P | DecodeError:
    """Decode JSON into ``kind``; never raises.

    Parameters
    ----------
    data : bytes-like or str
        The payload as received (any object with the buffer protocol).
    kind : type
        One of the payload structs.

    Returns
    -------
    payload or DecodeError
        The payload, or why it could not be read (see the module docstring for what is refused).
    """
    name = getattr(kind, "__name__", repr(kind))
    decoder = _decoders.get(kind)
    if decoder is None:
        return DecodeError(name, "not a payload type of protocol.topics", "")
    if isinstance(data, str):
        # Sized in characters first (each is at least one byte): a huge string is never encoded.
        if len(data) > MAX_PAYLOAD_BYTES:
            return DecodeError(name, _too_long(len(data)), data[:80])
        try:
            raw = data.encode()
        except UnicodeEncodeError as exc:  # lone surrogates
            excerpt = data[:80].encode("utf-8", "replace").decode()
            return DecodeError(name, f"not UTF-8: {exc.reason}", excerpt)
        if len(raw) > MAX_PAYLOAD_BYTES:
            return DecodeError(name, _too_long(len(raw)), data[:80])
    else:
        # Anything with the buffer protocol: bytes, bytearray, memoryview, msgspec.Raw (the recorder's).
        try:
            view = memoryview(data)
        except TypeError:
            return DecodeError(name, f"payload is {type(data).__name__}, not bytes or str", "")
        if view.nbytes > MAX_PAYLOAD_BYTES:
            head = bytes(data[:80]) if isinstance(data, bytes | bytearray) else b""
            return DecodeError(name, _too_long(view.nbytes), head.decode("utf-8", "replace"))
        raw = data if isinstance(data, bytes) else view.tobytes()
    excerpt = raw[:80].decode("utf-8", "replace")
    try:
        version = _version_decoder.decode(raw).v
    except (msgspec.DecodeError, RecursionError) as exc:
        return DecodeError(name, f"no version field v: {_why(exc)}", excerpt)
    if version != PAYLOAD_VERSION:
        return DecodeError(
            name, f"unknown version v={version} (this build reads v={PAYLOAD_VERSION})",
            excerpt,
        )
    try:
        # The parser checks UTF-8 only in the strings it keeps; an unknown field's must be text too.
        raw.decode()
    except UnicodeDecodeError as exc:
        return DecodeError(name, f"not UTF-8 at byte {exc.start}", excerpt)
    try:
        return decoder.decode(raw)
    except (msgspec.DecodeError, ValueError, TypeError, RecursionError) as exc:
        return DecodeError(name, _why(exc), excerpt)


def _too_long(size: int) -> str:
    return f"payload of {size} bytes or more is longer than {MAX_PAYLOAD_BYTES} bytes: not parsed"


def _why(exc: Exception) -> str:
    if isinstance(exc, RecursionError):
        return "nested too deeply"
    return str(exc)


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
