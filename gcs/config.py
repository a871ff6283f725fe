"""The field-deployment configuration: one TOML file, typed and validated on load.

A deployment file (SI units; ENU where a frame applies)::

    fleet = "default"             # Zenoh key chunk: radswarm/<fleet>/...
    on_decision = "land"          # after deciding: "hold" the formation or "land"

    [[vehicles]]                  # at least one; sysids unique, an endpoint shared by its text
    sysid = 1
    endpoint = "udpin:127.0.0.1:14540"
    cross_section_m2 = 2.77e-6

    [detection]                   # eqs. (1)-(3)
    beta_cps = 0.00583
    a = 1.7e4
    alpha = 1e-3
    deadline_s = 50.0
    sequential = true

    [safety]
    d1_m = 1.5                    # inter-vehicle separation (3d)
    d2_m = 0.5                    # vehicle-target separation (3e); d2 < d1
    h_m = 0.5                     # height above the target (4d)
    v_max_m_s = 3.0               # eq. (8)
    min_altitude_m = 0.3
    link_loss_s = 3.5
    tracking_margin_m = 0.15      # formation designed for d1, d2 plus this

    [world]
    scenario = "paper"            # built-in name, or a path relative to this file

    [planner]                     # eq. (7)-(8)
    kappa = 50.0
    lam = 1e16
    lam_sq = 4e5
    k_phi = 1.0
    assignment_margin_m2 = 2.0    # eq. (5) hysteresis

    [zenoh]
    mode = "client"
    endpoints = ["tcp/127.0.0.1:7447"]

    [signing]
    key_file = "keys/fleet.key"   # optional; relative to this file

    [links]
    clock_sync = "mavlink"        # vehicles' clocks by TIMESYNC/SYSTEM_TIME, or "none"

    [rates]
    loop_hz = 100.0
    setpoint_hz = 100.0
    telemetry_hz = 50.0
    loop_realtime_priority = 0    # 1-99: the loop's thread under SCHED_FIFO

Every key but ``vehicles`` has a default: the paper's parameters (Yadav & Tanner,
§III and §V) and the authors' planner gains. ``load_config``
checks types and ranges, then the cross-field rules, loads the scenario and the
signing key, and estimates the earliest feasible deadline. The first broken
rule raises ``ConfigError`` whose message is ``FILE: KEY = VALUE: RULE`` with
the key as a dotted path (``vehicles[2].sysid``). Warnings (a deadline with a
thin margin, an unsigned link on a non-loopback address, a v_max the scenario's
target outruns) come back in ``DeploymentConfig.warnings``; nothing here prints.

Earliest feasible deadline
--------------------------
Eq. (3b) has a solution p in (0, 1) only if ``β T Σ_i φ(μ_i) > -log α`` with
``φ(μ) = μ log μ - μ + 1`` (its left side grows with p and reaches that sum at
p = 1), so the earliest feasible deadline falls as any μ_i grows, and μ_i falls
with the vehicle-target distance r_i (eq. 2c). The check uses an *optimistic*
bound — every real formation needs at least as long — so it only rejects
deadlines no formation of the team could meet:

- every vehicle is at least ``lo = max(d2, h, min_altitude)`` from the target
  (the target is a ground vehicle, the formation holds h above it (4d), and
  the vehicles stay above the altitude floor);
- if the closest vehicle is at r_0, every other one is at least
  ``max(d1 - r_0, r_0)`` away (triangle inequality with separation d1);
- ``ψ_i(r) = φ(μ_i(r))`` is convex for ``r² > 2χ_i/3`` (1.4 mm for the paper's
  detector), so the bound ``ψ_k(r_0) + Σ_{j≠k} ψ_j(max(d1 - r_0, r_0))`` is
  largest at ``r_0 = lo`` or ``r_0 = max(d1/2, lo)``.

The estimate is therefore the smallest ``earliest_feasible_deadline`` over
"vehicle k at lo, the others at ``max(d1 - lo, lo)``" for every k, and "all at
``max(d1/2, lo)``". It ignores the separation among the other vehicles, the
approach and take-off time, so the true earliest deadline is later. A deadline
at or below the estimate is an error; one less than ``1 + DEADLINE_WARN_MARGIN``
times the estimate is feasible only with a thin margin and gives a warning.
"""

from __future__ import annotations

import ipaddress
import itertools
import json
import math
import re
from pathlib import Path
from typing import Annotated, Any, Literal, NoReturn

import msgspec
import numpy as np
import zenoh

from gcs.core.detection import earliest_feasible_deadline, mu_of_distance
from gcs.core.params import (
    HEARTBEAT_PERIOD_S,
    DetectionConfig,
    PlannerConfig,
    SafetyConfig,
    Section,
    StationConfig,
    finite,
)
from protocol.credentials import CertError, CertInfo, Credentials, check_node_credentials
from protocol.mavlink import (
    TIMESYNC_HAS_TARGET,
    Endpoint,
    SigningKey,
    SigningKeyError,
    load_signing_key,
    parse_endpoint,
)
from protocol.session import TlsFiles, session_config
from protocol.topics import DEFAULT_ROUTER, FleetKeys
from protocol.world import Scenario, ScenarioError, load_scenario

__all__ = [
    "DEADLINE_WARN_MARGIN",
    "HEARTBEAT_PERIOD_S",
    "PX4_MIN_SETPOINT_HZ",
    "ConfigError",
    "DeploymentConfig",
    "DetectionConfig",
    "LinksConfig",
    "PlannerConfig",
    "RatesConfig",
    "SafetyConfig",
    "SigningConfig",
    "VehicleConfig",
    "WorldConfig",
    "ZenohConfig",
    "estimate_earliest_deadline",
    "load_config",
    "parse_config",
    "render_toml",
]

DEADLINE_WARN_MARGIN = 0.2
"""A deadline below (1 + this) x the optimistic earliest feasible deadline gives a warning."""

PX4_MIN_SETPOINT_HZ = 2.0
"""PX4 leaves offboard mode when setpoints arrive at 2 Hz or less."""

_PATH_RE = re.compile(r"\.([^.\[\]]+)|\[(\d+)\]")
_HOSTNAME_RE = re.compile(r"^(?=.{1,253}$)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
                          r"(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*$")
_ZENOH_IP_RE = re.compile(r"^(tcp|udp|tls|quic)/(?P<host>\[[^\]]+\]|[^:/\[\]]+):(?P<port>\d+)$")


class ConfigError(ValueError):
    """A deployment file that does not parse or breaks a rule: ``FILE: KEY = VALUE: RULE``."""

    def __init__(self, where: str, key: str, value: object, rule: str) -> None:
        self.where, self.key, self.value, self.rule = where, key, value, rule
        super().__init__(f"{where}: {key} = {_show(value)}: {rule}")


class _Missing:
    def __repr__(self) -> str:
        return "<missing>"


_MISSING = _Missing()


def _show(value: object) -> str:
    return repr(value) if not isinstance(value, _Missing) else "<missing>"


class VehicleConfig(Section, frozen=True):
    """One vehicle of the team.

    Attributes
    ----------
    sysid : int
        MAVLink system id, 1..255, unique in the team.
    endpoint : str
        The vehicle's MAVLink link in pymavlink form (``udpin:HOST:PORT``,
        ``udpout:HOST:PORT``, ``tcp:HOST:PORT``, ``tcpin:HOST:PORT``). Vehicles behind one
        router or radio share a ``udpin`` or ``udpout`` endpoint by giving the same text; any
        other repeated link is an error.
    cross_section_m2 : float
        Detector cross-section χ (m², eq. 1), in (0, 0.01].
    """

    sysid: Annotated[int, msgspec.Meta(ge=1, le=255)]
    endpoint: str
    cross_section_m2: finite(0.0, 1e-2) = 2.77e-6

    def parsed_endpoint(self) -> Endpoint:
        """The endpoint parsed by ``protocol.mavlink.parse_endpoint`` (validated on load)."""
        return parse_endpoint(self.endpoint)

    @property
    def endpoint_key(self) -> tuple[str, ...]:
        """What identifies the link: two vehicles with the same key share an endpoint."""
        return _endpoint_key(self.parsed_endpoint())


class WorldConfig(Section, frozen=True):
    """The obstacle world and geofence.

    Attributes
    ----------
    scenario : str
        A built-in scenario name (``paper``, ``paper-light``, ``big``) or a scenario TOML
        path (``protocol/world.py``); a relative path is taken from the config
        file's directory, and ``load_config`` returns it absolute.
    """

    scenario: str = "paper"


class ZenohConfig(Section, frozen=True):
    """How this node joins Zenoh (multicast scouting is always off).

    With ``ca``, ``cert`` and ``key`` the ground station speaks mutual TLS: it shows its
    certificate (common name ``gcs``, ``gcs certs issue DIR gcs``) on ``tls/`` endpoints and
    trusts only a router the fleet CA signed; the router's access control then decides what
    it may publish (docs/architecture.md, "Zenoh key space"). Plain ``tcp/`` endpoints carry
    no authentication at all, so they are refused off loopback unless ``insecure = true``.

    Attributes
    ----------
    mode : {"client", "peer"}
        Session mode (``protocol.session.session_config``).
    endpoints : list of str
        Endpoints to connect to, ``tls/HOST:PORT``, ``tcp/HOST:PORT`` and the like; at least one.
    ca, cert, key : str or None
        The fleet CA, this node's certificate and its private key (PEM, relative to the config
        file's directory; ``load_config`` returns them absolute). All three or none.
    insecure : bool
        Allow unauthenticated ``tcp/`` or ``udp/`` endpoints to non-loopback addresses (a warning).
    """

    mode: Literal["client", "peer"] = "client"
    endpoints: list[str] = msgspec.field(default_factory=lambda: [DEFAULT_ROUTER])
    ca: str | None = None
    cert: str | None = None
    key: str | None = None
    insecure: bool = False

    @property
    def tls(self) -> TlsFiles | None:
        """The node's TLS files, or None when the session is plain."""
        if self.ca is None or self.cert is None or self.key is None:
            return None
        return TlsFiles(ca=self.ca, cert=self.cert, key=self.key)


class SigningConfig(Section, frozen=True):
    """MAVLink 2 signing. Without ``key_file`` links are unsigned.

    Attributes
    ----------
    key_file : str or None
        Key file (32 raw bytes or 64 hex characters), relative to the config
        file's directory; ``load_config`` returns it absolute.
    """

    key_file: str | None = None


class LinksConfig(Section, frozen=True):
    """How the ground station treats its MAVLink links beyond what ``safety`` and ``rates`` set.

    Attributes
    ----------
    clock_sync : {"mavlink", "none"}
        ``"mavlink"``: each vehicle's clock offset is estimated from TIMESYNC round trips (1 Hz)
        and SYSTEM_TIME (``gcs.core.timesync``), and its count batches are mapped to the
        station's clock, held until the offset is known. ``"none"``: the vehicles' clocks are
        the station's already (GPS or NTP), their batch times are used as they are and no
        TIMESYNC is sent (for vehicles that answer none).
    """

    clock_sync: Literal["mavlink", "none"] = "mavlink"


class RatesConfig(Section, frozen=True):
    """Loop, setpoint and telemetry rates.

    Attributes
    ----------
    loop_hz : float
        Ground-station loop rate (Hz), in (0, 1000].
    setpoint_hz : float
        Setpoint stream rate per vehicle (Hz), in (2, 1000] and at most ``loop_hz``
        (only fresh setpoints are sent, one per loop tick at most).
    telemetry_hz : float
        LOCAL_POSITION_NED rate asked of each vehicle (Hz), in [1, 1000]: the planners'
        feedback. Attitude is asked at 10 Hz (it only feeds the published state). Over a
        radio, position at 50 Hz is ~2 kB/s per vehicle.
    loop_realtime_priority : int
        0 (the default) runs the loop's thread at normal priority; 1-99 runs it under Linux's
        SCHED_FIFO at that priority, so the tick is not kept waiting for a CPU by other
        processes on a busy machine; that wait is the tail of the setpoint latency
        (``bench/bench_gcs.py --rt-priority``; figures in docs/benchmarks.md). It needs
        CAP_SYS_NICE or an RTPRIO limit of at least this value (``ulimit -r``, systemd's
        ``LimitRTPRIO=``); if the system refuses, ``gcs serve`` warns and runs at normal
        priority. A thread already real-time is left as it is. The threads the loop starts do
        not inherit it. A loop that overruns for good can then hold its core up to the
        kernel's RT throttling limit (95 % by default).
    """

    loop_hz: finite(0.0, 1000.0) = 100.0
    setpoint_hz: finite(PX4_MIN_SETPOINT_HZ, 1000.0) = 100.0
    telemetry_hz: finite(1.0, 1000.0, gt=False) = 50.0
    loop_realtime_priority: Annotated[int, msgspec.Meta(ge=0, le=99)] = 0


class _FileSchema(Section, frozen=True):
    vehicles: list[VehicleConfig]
    fleet: str = "default"
    on_decision: Literal["hold", "land"] = "land"
    detection: DetectionConfig = DetectionConfig()
    safety: SafetyConfig = SafetyConfig()
    world: WorldConfig = WorldConfig()
    planner: PlannerConfig = PlannerConfig()
    zenoh: ZenohConfig = ZenohConfig()
    signing: SigningConfig = SigningConfig()
    rates: RatesConfig = RatesConfig()
    links: LinksConfig = LinksConfig()


class DeploymentConfig(_FileSchema, frozen=True, kw_only=True):
    """A validated deployment: the file's sections with defaults filled in, and what was loaded.

    The section fields are those of the file (see the module docstring);
    ``world.scenario`` and ``signing.key_file`` are absolute paths when they name files.

    Attributes
    ----------
    source : str
        The config file as given to ``load_config``.
    scenario : Scenario
        The loaded world (``protocol.world``).
    signing_key : SigningKey or None
        The loaded key (its ``repr`` shows the fingerprint only).
    zenoh_certificate : CertInfo or None
        What ``zenoh.cert`` says of itself (name, issuer, expiry), checked against ``zenoh.ca``.
    earliest_deadline_s : float
        Optimistic estimate of the earliest feasible deadline (s) for this team (module docstring).
    warnings : tuple of str
        Rules met only with a thin margin, each naming its key.
    defaulted : frozenset of str
        Dotted keys that took their default (not in the file).
    """

    source: str
    scenario: Scenario
    signing_key: SigningKey | None
    earliest_deadline_s: float
    zenoh_certificate: CertInfo | None = None
    warnings: tuple[str, ...] = ()
    defaulted: frozenset[str] = frozenset()

    @property
    def keys(self) -> FleetKeys:
        """The fleet's Zenoh key expressions."""
        return FleetKeys(self.fleet)

    @property
    def sysids(self) -> list[int]:
        """The vehicles' MAVLink system ids, in file order."""
        return [v.sysid for v in self.vehicles]

    @property
    def shared_endpoints(self) -> dict[str, tuple[int, ...]]:
        """Endpoints several vehicles share, each with their sysids in file order (empty: none shared)."""
        groups: dict[tuple[str, ...], list[VehicleConfig]] = {}
        for v in self.vehicles:
            groups.setdefault(v.endpoint_key, []).append(v)
        return {g[0].endpoint: tuple(v.sysid for v in g) for g in groups.values() if len(g) > 1}

    @property
    def station(self) -> StationConfig:
        """The part of this deployment the loop body takes (``gcs.core.station.GroundStation``)."""
        return StationConfig(sysids=tuple(self.sysids),
                             cross_sections_m2=tuple(v.cross_section_m2 for v in self.vehicles),
                             detection=self.detection, safety=self.safety, planner=self.planner,
                             scenario=self.scenario)

    def zenoh_session_config(self) -> zenoh.Config:
        """The Zenoh configuration of this node (``protocol.session.session_config``)."""
        return session_config(self.zenoh.mode, connect=self.zenoh.endpoints, tls=self.zenoh.tls)

    def file_sections(self) -> dict[str, Any]:
        """The resolved file content as plain TOML-able data (no derived fields, no key material)."""
        return {name: msgspec.to_builtins(getattr(self, name))
                for name in _FileSchema.__struct_fields__}


# --------------------------------------------------------------------------- estimate


def estimate_earliest_deadline(
    cross_sections_m2: np.ndarray | list[float],
    *,
    beta_cps: float,
    a: float,
    alpha: float,
    d1_m: float,
    d2_m: float,
    vertical_m: float,
) -> float:
    """Optimistic (lower-bound) earliest feasible deadline (s) of a team; inf if never feasible.

    Parameters
    ----------
    cross_sections_m2 : array (N,)
        Detector cross-sections χ_i (m²).
    beta_cps, a, alpha : float
        Background rate (counts/s), source intensity, PFA bound (eqs. 1-3).
    d1_m, d2_m : float
        Inter-vehicle and vehicle-target separations (m).
    vertical_m : float
        Least vertical offset (m) of every vehicle above the target.

    Returns
    -------
    float
        The smallest ``gcs.core.detection.earliest_feasible_deadline`` over the
        candidate placements of the module docstring; every formation obeying
        d1, d2 and the vertical offset needs at least this long.
    """
    chi = np.asarray(cross_sections_m2, dtype=float).reshape(-1)
    n = chi.size
    lo = max(d2_m, vertical_m)
    ring = np.full(n, max(d1_m / 2.0, lo))
    candidates = [ring]
    for k in range(n):
        r = np.full(n, max(d1_m - lo, lo))
        r[k] = lo
        candidates.append(r)
    return min(
        float(earliest_feasible_deadline(mu_of_distance(r, chi, beta_cps, a), beta_cps, alpha))
        for r in candidates
    )


# --------------------------------------------------------------------------- loading


def load_config(path: str | Path) -> DeploymentConfig:
    """Read, parse and validate a deployment file.

    Raises
    ------
    ConfigError
        On the first broken rule, naming the file, the dotted key, the value and the rule.
    """
    p = Path(path)
    try:
        text = p.read_bytes()
    except FileNotFoundError:
        raise ConfigError(str(p), "<file>", str(p), "the config file does not exist") from None
    except OSError as exc:
        raise ConfigError(str(p), "<file>", str(p), f"cannot be read: {exc.strerror}") from None
    return parse_config(text, where=str(p), base_dir=p.resolve().parent)


def parse_config(
    text: str | bytes, *, where: str = "<config>", base_dir: str | Path = "."
) -> DeploymentConfig:
    """Parse and validate deployment TOML; relative paths are taken from ``base_dir``."""
    try:
        raw = msgspec.toml.decode(text)
    except msgspec.DecodeError as exc:
        line = _offending_line(text, str(exc))
        raise ConfigError(where, "<toml>", line, f"not valid TOML: {exc}") from None
    try:
        schema = msgspec.convert(raw, _FileSchema)
    except msgspec.ValidationError as exc:
        raise _from_validation(where, raw, str(exc)) from None
    return _validate(schema, raw, where, Path(base_dir))


def _offending_line(text: str | bytes, msg: str) -> str:
    """The line a TOML error points at (``... (at line 3, column 7)``), or the document's start."""
    doc = text.decode("utf-8", "replace") if isinstance(text, bytes) else text
    m = re.search(r"at line (\d+)", msg)
    lines = doc.splitlines()
    if m and 0 < int(m.group(1)) <= len(lines):
        return lines[int(m.group(1)) - 1]
    return doc[:60]


def _lookup(raw: Any, parts: list[str | int]) -> Any:
    cur = raw
    for part in parts:
        try:
            cur = cur[part]
        except (KeyError, IndexError, TypeError):
            return _MISSING
    return cur


def _dotted(parts: list[str | int]) -> str:
    out = ""
    for part in parts:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else part)
    return out


_CHOICES = {"on_decision": ("hold", "land"), "zenoh.mode": ("client", "peer"),
            "safety.on_data_loss": ("continue", "hold"), "links.clock_sync": ("mavlink", "none")}


def _from_validation(where: str, raw: Any, msg: str) -> ConfigError:
    """Turn msgspec's ``REASON - at `$.a[0].b``` into ``KEY = VALUE: RULE``."""
    reason, _, at = msg.partition(" - at `")
    parts: list[str | int] = [
        int(idx) if idx else name for name, idx in _PATH_RE.findall(at.rstrip("`").removeprefix("$"))
    ]
    m = re.match(r"Object contains unknown field `(.+)`", reason)
    if m:
        parts.append(m.group(1))
        known = _known_fields(parts[:-1])
        return ConfigError(where, _dotted(parts), _lookup(raw, parts),
                           f"unknown key; known keys here: {', '.join(known)}")
    m = re.match(r"Object missing required field `(.+)`", reason)
    if m:
        parts.append(m.group(1))
        return ConfigError(where, _dotted(parts), _MISSING, "required key is missing")
    key = _dotted(parts) or "<top level>"
    value = _lookup(raw, parts) if parts else "<document>"
    if reason.startswith("Invalid enum value") and key in _CHOICES:
        rule = f"must be one of {', '.join(map(repr, _CHOICES[key]))}"
    else:
        rule = re.sub(r"^Expected ", "must be ", reason).replace("`", "").replace(" | null", "")
        if parts == ["vehicles"]:
            rule += " (write each vehicle as a [[vehicles]] table)"
    return ConfigError(where, key, value, rule)


def _known_fields(parts: list[str | int]) -> list[str]:
    t: Any = _FileSchema
    for part in parts:
        if isinstance(part, int):
            continue
        ann = msgspec.structs.fields(t)
        nxt = next((f.type for f in ann if f.name == part), None)
        if nxt is None:
            return []
        args = getattr(nxt, "__args__", None)
        t = args[0] if args and getattr(nxt, "__origin__", None) is list else nxt
    try:
        return [f.name for f in msgspec.structs.fields(t)]
    except TypeError:
        return []


def _present(raw: Any, prefix: str = "") -> set[str]:
    keys: set[str] = set()
    if isinstance(raw, dict):
        for k, v in raw.items():
            dotted = f"{prefix}.{k}" if prefix else k
            keys.add(dotted)
            if isinstance(v, dict):
                keys |= _present(v, dotted)
    return keys


def _defaulted(raw: Any) -> frozenset[str]:
    present = _present(raw)
    out: set[str] = set()
    for f in msgspec.structs.fields(_FileSchema):
        if isinstance(f.default, Section):
            out |= {f"{f.name}.{sub}" for sub in f.default.__struct_fields__
                    if f"{f.name}.{sub}" not in present}
        elif f.name not in present:
            out.add(f.name)
    vehicles = raw.get("vehicles", []) if isinstance(raw, dict) else []
    for i, v in enumerate(vehicles):
        if isinstance(v, dict) and "cross_section_m2" not in v:
            out.add(f"vehicles[{i}].cross_section_m2")
    return frozenset(out)


def _valid_host(host: str) -> bool:
    try:
        ipaddress.ip_address(host.strip("[]"))
    except ValueError:
        return bool(_HOSTNAME_RE.match(host))
    return True


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def _is_local(host: str) -> bool:
    """Loopback, or the unspecified address a listener binds to take every local one."""
    if _is_loopback(host):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_unspecified
    except ValueError:
        return False


def _check_zenoh_endpoint(where: str, key: str, ep: str, mode: str) -> None:
    try:
        session_config(mode, connect=[ep])  # type: ignore[arg-type]
    except ValueError as exc:
        raise ConfigError(where, key, ep, str(exc)) from None
    if ep.startswith("unixsock-stream/"):
        return
    m = _ZENOH_IP_RE.match(ep)
    if not m:
        raise ConfigError(where, key, ep, "must be PROTO/HOST:PORT with PROTO tcp, udp, tls or quic, "
                          "or unixsock-stream/PATH")
    if not 0 < int(m.group("port")) < 65536:
        raise ConfigError(where, key, ep, "port must be in 1..65535")


def _check_zenoh_security(z: ZenohConfig, where: str, base_dir: Path,
                          warnings: list[str]) -> tuple[ZenohConfig, CertInfo | None]:
    """The ``[zenoh]`` section with its TLS paths made absolute, and the checked certificate.

    Refuses half a set of TLS files, credentials that are expired, of another CA or readable by
    others, ``tls/`` endpoints without credentials, and plain endpoints off loopback unless
    ``insecure`` is set (then a warning).
    """
    given = {k: getattr(z, k) for k in ("ca", "cert", "key")}
    if any(v is not None for v in given.values()) and any(v is None for v in given.values()):
        missing = next(k for k, v in given.items() if v is None)
        raise ConfigError(where, f"zenoh.{missing}", None,
                          "zenoh.ca, zenoh.cert and zenoh.key go together (mutual TLS needs all three)")
    info: CertInfo | None = None
    if z.ca is not None:
        paths = {k: _resolve(base_dir, v) for k, v in given.items()}
        z = msgspec.structs.replace(z, **{k: str(v) for k, v in paths.items()})
        try:
            info = check_node_credentials(Credentials(ca=paths["ca"], cert=paths["cert"], key=paths["key"]))
        except CertError as exc:
            key = next((f"zenoh.{k}" for k, v in paths.items() if str(v) in str(exc)), "zenoh.cert")
            raise ConfigError(where, key, getattr(z, key.split(".")[1]), str(exc)) from None
        if info.common_name != "gcs":
            warnings.append(f"zenoh.cert: its common name is {info.common_name!r}, not 'gcs'; the router's "
                            "access control grants the ground station's keys to 'gcs' only")
    for i, ep in enumerate(z.endpoints):
        proto = ep.split("/", 1)[0]
        if proto == "tls" and z.ca is None:
            raise ConfigError(where, f"zenoh.endpoints[{i}]", ep,
                              "a tls/ endpoint needs zenoh.ca, zenoh.cert and zenoh.key (gcs certs)")
        m = _ZENOH_IP_RE.match(ep)
        if proto in ("tcp", "udp") and m is not None and not _is_loopback(m.group("host").strip("[]")):
            if not z.insecure:
                raise ConfigError(where, f"zenoh.endpoints[{i}]", ep,
                                  "a plain endpoint off loopback is unauthenticated: anyone on the network "
                                  "can publish counts and tracks; use tls/ with zenoh.ca/cert/key "
                                  "(gcs certs), or set zenoh.insecure = true")
            warnings.append(f"zenoh.insecure: {ep!r} is plain {proto}/ off loopback; anyone who reaches it "
                            "can publish counts and target tracks")
    return z, info


def _resolve(base_dir: Path, value: str) -> Path:
    p = Path(value).expanduser()
    return p if p.is_absolute() else (base_dir / p).resolve()


def _looks_like_path(value: str) -> bool:
    return value.endswith(".toml") or "/" in value or "\\" in value


def _target_top_speed(scenario: Scenario) -> float:
    """Top speed (m/s) of the scenario's target: its fastest phase or waypoint segment."""
    t = scenario.target
    speeds = [ph.speed_m_s for ph in t.phases]
    speeds += [math.dist(w0[1:], w1[1:]) / (w1[0] - w0[0]) for w0, w1 in itertools.pairwise(t.waypoints)]
    return max(speeds, default=0.0)


def _endpoint_key(ep: Endpoint) -> tuple[str, ...]:
    """What makes two endpoints one link: a listener's kind and port, or where a link sends.

    Two listeners on one port collide whatever their bind address.
    """
    return (ep.kind, str(ep.port)) if ep.kind in ("udpin", "tcpin") else (ep.kind, ep.host, str(ep.port))


def _check_shared_endpoint(vehicles: list[VehicleConfig], i: int, ep: Endpoint,
                           seen: dict[tuple[str, ...], int], fail: Any) -> None:
    """Refuse ``vehicles[i]``'s endpoint if it conflicts with an earlier one; record it in ``seen``.

    Vehicles may share a ``udpin`` or ``udpout`` endpoint given as the same text (a router or a
    radio carries their sysids over it); the same link in other forms, a shared stream endpoint,
    or a ``udpout`` to a loopback port this station listens on are errors.
    """
    key, text = f"vehicles[{i}].endpoint", vehicles[i].endpoint
    ident = _endpoint_key(ep)
    j = seen.get(ident)
    if j is not None:
        if vehicles[j].endpoint.strip() != text.strip():
            fail(key, text, f"is the link of vehicles[{j}].endpoint = {vehicles[j].endpoint!r} in another "
                 "form; vehicles sharing an endpoint must give it as the same text")
        if ep.kind not in ("udpin", "udpout"):
            fail(key, text, f"is shared with vehicles[{j}].endpoint; only udpin and udpout endpoints can be "
                 "shared (one stream per vehicle)")
        return
    for j in seen.values():
        other = vehicles[j].parsed_endpoint()
        if other.port != ep.port or not (_is_local(ep.host) and _is_local(other.host)):
            continue
        if ep.kind == other.kind == "udpout":
            fail(key, text, f"sends to the address of vehicles[{j}].endpoint = {vehicles[j].endpoint!r} in "
                 "another form; vehicles sharing an endpoint must give it as the same text")
        if {ep.kind, other.kind} == {"udpin", "udpout"}:
            fail(key, text, f"and vehicles[{j}].endpoint = {vehicles[j].endpoint!r} are one loopback port "
                 "that the station would both listen on and send to")
    seen[ident] = i


def _validate(cfg: _FileSchema, raw: Any, where: str, base_dir: Path) -> DeploymentConfig:
    def fail(key: str, value: object, rule: str) -> NoReturn:
        raise ConfigError(where, key, value, rule)

    warnings: list[str] = []

    try:
        FleetKeys(cfg.fleet)
    except ValueError:
        fail("fleet", cfg.fleet, "must be a Zenoh key chunk: letters, digits, _ and - only")

    if not cfg.vehicles:
        fail("vehicles", [], "at least one vehicle is required")
    seen_sysid: dict[int, int] = {}
    seen_ep: dict[tuple[str, ...], int] = {}
    for i, v in enumerate(cfg.vehicles):
        if v.sysid in seen_sysid:
            fail(f"vehicles[{i}].sysid", v.sysid,
                 f"duplicates vehicles[{seen_sysid[v.sysid]}].sysid; sysids must be unique")
        seen_sysid[v.sysid] = i
        try:
            ep = parse_endpoint(v.endpoint)
        except ValueError as exc:
            fail(f"vehicles[{i}].endpoint", v.endpoint, str(exc))
        # parse_endpoint takes any host text, so MAVSDK's "udpin://HOST" slips through it.
        if not _valid_host(ep.host):
            fail(f"vehicles[{i}].endpoint", v.endpoint,
                 f"host {ep.host!r} is not an IP address or host name (pymavlink form is KIND:HOST:PORT, "
                 "without '//')")
        _check_shared_endpoint(cfg.vehicles, i, ep, seen_ep, fail)

    s = cfg.safety
    if not s.d2_m < s.d1_m:
        fail("safety.d2_m", s.d2_m, f"must be below safety.d1_m = {s.d1_m!r} (d2 < d1)")

    r = cfg.rates
    if r.setpoint_hz > r.loop_hz:
        fail("rates.setpoint_hz", r.setpoint_hz,
             f"must not exceed rates.loop_hz = {r.loop_hz!r}: setpoints are never resent, "
             "so at most one fresh setpoint per loop tick")

    if not cfg.zenoh.endpoints:
        fail("zenoh.endpoints", [], "at least one endpoint is required (multicast scouting is off)")
    for i, ep_text in enumerate(cfg.zenoh.endpoints):
        _check_zenoh_endpoint(where, f"zenoh.endpoints[{i}]", ep_text, cfg.zenoh.mode)
    zenoh_cfg, tls_info = _check_zenoh_security(cfg.zenoh, where, base_dir, warnings)

    scn_value = cfg.world.scenario
    scn_ref = str(_resolve(base_dir, scn_value)) if _looks_like_path(scn_value) else scn_value
    try:
        scenario = load_scenario(scn_ref)
    except ScenarioError as exc:
        fail("world.scenario", scn_value, str(exc))
    ceiling = scenario.workspace.max[2]
    altitude = max(s.h_m, s.min_altitude_m)
    if not altitude < ceiling:
        key = "safety.h_m" if s.h_m >= s.min_altitude_m else "safety.min_altitude_m"
        fail(key, getattr(s, key.split(".")[1]),
             f"the formation altitude max(h_m, min_altitude_m) = {altitude} m must be below the "
             f"geofence ceiling {ceiling} m of world.scenario {scenario.name!r}")

    target_speed = _target_top_speed(scenario)
    if s.v_max_m_s <= target_speed:
        warnings.append(
            f"safety.v_max_m_s: {s.v_max_m_s!r} m/s is not above the top speed {target_speed:.3g} m/s of "
            f"the target in world.scenario {scenario.name!r}; the team cannot keep formation"
        )

    key_file = cfg.signing.key_file
    signing_key: SigningKey | None = None
    if key_file is not None:
        key_path = _resolve(base_dir, key_file)
        try:
            signing_key = load_signing_key(key_path)
        except SigningKeyError as exc:
            fail("signing.key_file", key_file, str(exc))
        key_file = str(key_path)
    else:
        exposed = [i for i, v in enumerate(cfg.vehicles) if not _is_loopback(parse_endpoint(v.endpoint).host)]
        if exposed:
            warnings.append(
                f"signing.key_file: not set while vehicles[{exposed[0]}].endpoint = "
                f"{cfg.vehicles[exposed[0]].endpoint!r} is not on loopback; the links are unauthenticated"
            )

    shared = [i for i, v in enumerate(cfg.vehicles)
              if any(w.endpoint_key == v.endpoint_key for w in cfg.vehicles if w is not v)]
    if shared and cfg.links.clock_sync == "mavlink" and not TIMESYNC_HAS_TARGET:
        warnings.append(
            f"links.clock_sync: \"mavlink\" while vehicles[{shared[0]}].endpoint = "
            f"{cfg.vehicles[shared[0]].endpoint!r} is shared; this dialect's TIMESYNC has no target, and a "
            "router that routes by target (MAVProxy) gives the requests to one of its vehicles only: the "
            "others get no clock offset and their counts are held. Vehicles on GPS or NTP time: \"none\""
        )

    d = cfg.detection
    t_min = estimate_earliest_deadline(
        [v.cross_section_m2 for v in cfg.vehicles], beta_cps=d.beta_cps, a=d.a, alpha=d.alpha,
        d1_m=s.formation_d1_m, d2_m=s.formation_d2_m, vertical_m=altitude,
    )
    team = f"{len(cfg.vehicles)} vehicle(s) with d1 = {s.d1_m} m, d2 = {s.d2_m} m, altitude {altitude} m"
    if not math.isfinite(t_min):
        fail("detection.deadline_s", d.deadline_s,
             f"no deadline is feasible for {team}: the PFA constraint (3b) has no solution")
    if not d.deadline_s > t_min:
        fail("detection.deadline_s", d.deadline_s,
             f"must be above the earliest feasible deadline {t_min:.3g} s for {team} "
             "(an optimistic estimate: no formation decides sooner)")
    if d.deadline_s < (1.0 + DEADLINE_WARN_MARGIN) * t_min:
        warnings.append(
            f"detection.deadline_s: {d.deadline_s!r} is within {DEADLINE_WARN_MARGIN:.0%} of the "
            f"earliest feasible deadline {t_min:.3g} s for {team} (optimistic estimate); "
            "approach time may make it infeasible"
        )

    resolved_world = WorldConfig(scenario=scn_ref)
    resolved_signing = SigningConfig(key_file=key_file)
    fields = {name: getattr(cfg, name) for name in _FileSchema.__struct_fields__}
    fields.update(world=resolved_world, signing=resolved_signing, zenoh=zenoh_cfg)
    return DeploymentConfig(
        **fields,
        source=where,
        scenario=scenario,
        signing_key=signing_key,
        zenoh_certificate=tls_info,
        earliest_deadline_s=t_min,
        warnings=tuple(warnings),
        defaulted=_defaulted(raw),
    )


# --------------------------------------------------------------------------- rendering


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        # JSON string escapes are valid TOML basic-string escapes.
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"no TOML form for {type(value).__name__}")


def render_toml(cfg: DeploymentConfig) -> str:
    """The resolved configuration as TOML that ``load_config`` reads back to the same values.

    Defaults are marked ``# default``; the signing key appears as its file and
    fingerprint only, never its bytes.
    """
    data = cfg.file_sections()
    lines = [f"# resolved configuration of {cfg.source}"]
    lines.append(f"# earliest feasible deadline (optimistic estimate): {cfg.earliest_deadline_s:.4g} s")
    lines += [f"# warning: {w}" for w in cfg.warnings]
    shared = cfg.shared_endpoints
    lines += [f"# endpoint {ep} shared by sysids {', '.join(map(str, sysids))} (one socket, frames by sysid)"
              for ep, sysids in shared.items()]

    def entry(dotted: str, key: str, value: Any) -> str:
        line = f"{key} = {_toml_value(value)}"
        if dotted in cfg.defaulted:
            line += "  # default"
        return line

    sections = [(k, v) for k, v in data.items() if isinstance(v, dict)]
    for key, value in data.items():
        if not isinstance(value, dict | list):
            lines.append(entry(key, key, value))
    for i, vehicle in enumerate(data["vehicles"]):
        lines += ["", "[[vehicles]]"]
        others = [v.sysid for v in cfg.vehicles
                  if v.endpoint_key == cfg.vehicles[i].endpoint_key and v is not cfg.vehicles[i]]
        for k, v in vehicle.items():
            line = entry(f"vehicles[{i}].{k}", k, v)
            if k == "endpoint" and others:
                line += f"  # shared with sysid(s) {', '.join(map(str, others))}"
            lines.append(line)
    for name, section in sections:
        lines += ["", f"[{name}]"]
        if name == "zenoh":
            lines += [entry(f"{name}.{k}", k, v) for k, v in section.items() if v is not None]
            c = cfg.zenoh_certificate
            if cfg.zenoh.tls is None:
                lines.append("# plain session: no TLS credentials")
            elif c is not None:
                lines.append(f"# certificate {c.common_name!r} issued by {c.issuer!r}, valid until "
                             f"{c.not_after:%Y-%m-%d %H:%M} UTC, fingerprint {c.fingerprint}")
            continue
        if name == "signing":
            if cfg.signing_key is None:
                lines.append("# key_file not set: links are unsigned")
                continue
            lines.append(f"{entry('signing.key_file', 'key_file', section['key_file'])}"
                         f"  # fingerprint {cfg.signing_key.fingerprint}")
            continue
        for k, v in section.items():
            if v is not None:
                lines.append(entry(f"{name}.{k}", k, v))
            elif (name, k) == ("detection", "rule"):
                lines.append(f"# rule not set: {_toml_value(cfg.detection.decision_rule)}, as sequential = "
                             f"{_toml_value(cfg.detection.sequential)} says")
            else:
                lines.append(f"# {k} not set")
    return "\n".join(lines) + "\n"
