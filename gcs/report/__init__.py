"""Run reports: load a recorded run directory, summarise it, render the paper's Fig. 5 and 6.

A run directory (written by ``gcs demo`` / ``gcs serve`` with ``gcs.service.recorder``
and the link manager) holds::

    vehicle-<sysid>.tlog   every MAVLink message received from that vehicle (pymavlink tlog:
                           8-byte big-endian Unix µs + the raw packet)
    zenoh.jsonl            every Zenoh sample of the fleet (gcs.service.recorder)

and ``render`` adds ``summary.json``, ``top_view.png`` (Fig. 5),
``inter_vehicle.png`` (Fig. 6a), ``vehicle_target.png`` (Fig. 6b),
``navigation.png`` (Fig. 6c), ``detection.png``, one self-contained
``report.html``, and ``scenario.json`` (the world the run was judged in, so
the directory re-renders on any machine). ``gcs report DIR`` calls ``render``
again on a finished run.

Time and frames
---------------
Every series is timed by its *receive* time on the recording machine (the
tlog prefix and the recorder's ``t``, both Unix seconds), so MAVLink and Zenoh
data share one clock. Plots show seconds since the earliest recorded sample.
Positions are ENU metres in the fleet frame: LOCAL_POSITION_NED is converted
with ``protocol.frames.ned_to_enu``; the target track is ENU already.

Distances (the safety constraints 3d and 3e)
--------------------------------------------
Vehicle and target positions are interpolated linearly onto one uniform grid
(``dt_s``, default 20 ms) over the span of the vehicles' telemetry; a grid
time more than ``max_gap_s`` (default 1 s) from telemetry on either side —
before the first sample, after the last, or inside a link outage — has no
position, so no distance is made up across a gap. On that grid:

- a vehicle is **airborne** when its last EXTENDED_SYS_STATE said in air,
  taking off or landing, or when its last HEARTBEAT said armed and it is more
  than ``AIRBORNE_MIN_Z_M`` = 0.1 m above the fleet origin (ENU z);
- ``min_inter_vehicle_m`` is the smallest distance between two vehicles
  *while both are airborne* (d1, eq. 3d, binds in the air only: vehicles may
  stand closer on the ground); ``min_inter_vehicle_all_m`` counts every time;
- ``min_vehicle_target_m`` is the smallest vehicle-target distance at *any*
  time (d2, eq. 3e, always binds); ``min_vehicle_target_airborne_m`` counts
  airborne vehicles only.

The decision fields of the summary come from the last ``detection`` sample.
"""

from __future__ import annotations

import base64
import html
import itertools
import json
import math
import re
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Rectangle
from numpy.typing import NDArray

from gcs.rundir import ZENOH_LOG
from protocol.frames import ned_to_enu
from protocol.mavlink import decode_heartbeat, mavlink
from protocol.topics import (
    CountBatch,
    DecodeError,
    Detection,
    Formation,
    TargetTrack,
    VehicleState,
    decode,
    payload_kind,
)
from protocol.world import Box, Cylinder, Scenario, Sphere, load_scenario

__all__ = [
    "AIRBORNE_MIN_Z_M",
    "DEFAULT_D1_M",
    "DEFAULT_D2_M",
    "DEFAULT_DT_S",
    "DEFAULT_MAX_GAP_S",
    "PLOT_FILES",
    "REPORT_FILE",
    "SCENARIO_FILE",
    "SUMMARY_FILE",
    "SUMMARY_VERSION",
    "CountStats",
    "DetectionSeries",
    "RunData",
    "RunDataError",
    "RunGeometry",
    "StateSeries",
    "TargetSeries",
    "VehicleSeries",
    "airborne_mask",
    "hold_on_grid",
    "interpolate_on_grid",
    "load_run",
    "render",
    "render_html",
    "run_geometry",
    "summarize",
    "summary_line",
]

SUMMARY_VERSION = 1
SUMMARY_FILE = "summary.json"
REPORT_FILE = "report.html"
SCENARIO_FILE = "scenario.json"
PLOT_FILES = ("top_view.png", "inter_vehicle.png", "vehicle_target.png", "navigation.png", "detection.png")

AIRBORNE_MIN_Z_M = 0.1
"""Height (m, ENU z above the fleet origin) above which an armed vehicle counts as airborne."""
DEFAULT_DT_S = 0.02
DEFAULT_MAX_GAP_S = 1.0
DEFAULT_D1_M = 1.5
"""The paper's inter-vehicle safety distance d1 (m, §III), used when neither caller nor run gives one."""
DEFAULT_D2_M = 0.5
"""The paper's vehicle-target safety distance d2 (m, §III)."""
DEFAULT_SCENARIO = "paper"

_MAX_GRID_POINTS = 2_000_000
_TLOG_RE = re.compile(r"^vehicle-(\d+)\.tlog$")
_AIRBORNE_LANDED = (
    mavlink.MAV_LANDED_STATE_IN_AIR,
    mavlink.MAV_LANDED_STATE_TAKEOFF,
    mavlink.MAV_LANDED_STATE_LANDING,
)
_MAX_WARNINGS = 50

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


class RunDataError(ValueError):
    """A run directory that is missing a file, or holds one that cannot be read."""


# --------------------------------------------------------------------------- run data


@dataclass(frozen=True, eq=False)
class VehicleSeries:
    """What one vehicle's tlog says, timed by receive time (Unix s).

    ``pos_enu_m`` (n, 3) at ``t_s`` (n,) from LOCAL_POSITION_NED; ``armed`` at
    ``heartbeat_t_s`` from HEARTBEAT; ``landed_state`` (MAV_LANDED_STATE) at
    ``landed_t_s`` from EXTENDED_SYS_STATE.
    """

    sysid: int
    t_s: FloatArray
    pos_enu_m: FloatArray
    heartbeat_t_s: FloatArray
    armed: BoolArray
    landed_t_s: FloatArray
    landed_state: NDArray[np.int64]


@dataclass(frozen=True, eq=False)
class StateSeries:
    """The ground station's view of one vehicle (``vehicle/<sysid>/state``) over receive time (Unix s).

    ``phi`` is the navigation-function value (eq. 7), NaN where the planner gave none.
    """

    sysid: int
    t_s: FloatArray
    phi: FloatArray
    in_formation: BoolArray
    link_up: BoolArray


@dataclass(frozen=True, eq=False)
class TargetSeries:
    """Target track: ENU position (m) at receive time ``t_s`` (Unix s)."""

    t_s: FloatArray
    pos_enu_m: FloatArray


@dataclass(frozen=True, eq=False)
class DetectionSeries:
    """LRT statistic, threshold and Chernoff bounds over receive time, and the last sample."""

    t_s: FloatArray
    statistic: FloatArray
    threshold: FloatArray
    pfa_bound: FloatArray
    pmd_bound: FloatArray
    decision: tuple[str, ...]
    last: Detection | None


@dataclass(frozen=True)
class CountStats:
    """Detector count batches of one vehicle: how many, total counts, batches missing by ``seq``."""

    batches: int = 0
    counts: int = 0
    missing_batches: int = 0


@dataclass(frozen=True, eq=False)
class RunData:
    """Everything ``load_run`` read from a run directory."""

    directory: Path
    fleet: str | None
    vehicles: Mapping[int, VehicleSeries]
    states: Mapping[int, StateSeries]
    target: TargetSeries
    detection: DetectionSeries
    formation_t_s: FloatArray
    formation_pmd_bound: FloatArray
    counts: Mapping[int, CountStats]
    liveliness: tuple[tuple[float, str, bool], ...]
    zenoh_samples: Mapping[str, int]
    zenoh_malformed: int
    warnings: tuple[str, ...] = field(default=())

    @property
    def sysids(self) -> list[int]:
        return sorted(self.vehicles)

    @property
    def t0_s(self) -> float:
        """Earliest receive time in the run (Unix s); the zero of every plot."""
        starts = [s.t_s[0] for s in self.vehicles.values() if s.t_s.size]
        starts += [s.heartbeat_t_s[0] for s in self.vehicles.values() if s.heartbeat_t_s.size]
        starts += [a[0] for a in (self.target.t_s, self.detection.t_s, self.formation_t_s) if a.size]
        starts += [s.t_s[0] for s in self.states.values() if s.t_s.size]
        return float(min(starts)) if starts else 0.0


# --------------------------------------------------------------------------- loading


def load_run(directory: str | Path, fleet: str | None = None) -> RunData:
    """Read the tlogs and ``zenoh.jsonl`` of a run directory.

    Parameters
    ----------
    directory : str or Path
        The run directory.
    fleet : str, optional
        Keep only samples of this fleet; by default the fleet most samples belong to.

    Raises
    ------
    RunDataError
        The directory, every ``vehicle-<sysid>.tlog`` or ``zenoh.jsonl`` is
        missing, or a file cannot be read at all; the message names the file.
        Recoverable damage (a truncated last line, an empty tlog) becomes a
        warning in ``RunData.warnings`` instead.
    """
    d = Path(directory)
    if not d.is_dir():
        raise RunDataError(f"run directory {str(d)!r} does not exist or is not a directory")
    tlogs = sorted((int(m.group(1)), p) for p in d.iterdir() if (m := _TLOG_RE.match(p.name)))
    if not tlogs:
        raise RunDataError(f"run directory {str(d)!r} holds no vehicle-<sysid>.tlog: no telemetry to report")
    zpath = d / ZENOH_LOG
    if not zpath.is_file():
        raise RunDataError(f"{str(zpath)!r} is missing: the run's Zenoh samples were not recorded")
    warnings: list[str] = []
    vehicles = {sysid: _read_tlog(path, sysid, warnings) for sysid, path in tlogs}
    return _read_zenoh(zpath, d, fleet, vehicles, warnings)


def _read_tlog(path: Path, sysid: int, warnings: list[str]) -> VehicleSeries:
    from pymavlink import mavutil  # protocol.mavlink (imported above) selected MAVLink 2 + common

    size = path.stat().st_size
    pos_t: list[float] = []
    pos: list[tuple[float, float, float]] = []
    hb_t: list[float] = []
    armed: list[bool] = []
    land_t: list[float] = []
    landed: list[int] = []
    foreign = 0
    if size:
        try:
            conn = mavutil.mavlink_connection(str(path))
        except Exception as exc:
            raise RunDataError(f"{str(path)!r} cannot be opened as a tlog: {exc}") from None
        try:
            while True:
                msg = conn.recv_match(type=["HEARTBEAT", "LOCAL_POSITION_NED", "EXTENDED_SYS_STATE"])
                if msg is None:
                    break
                if msg.get_srcSystem() != sysid:
                    foreign += 1
                    continue
                kind = msg.get_type()
                t = float(msg._timestamp)
                if kind == "LOCAL_POSITION_NED":
                    pos_t.append(t)
                    pos.append((msg.x, msg.y, msg.z))
                elif kind == "HEARTBEAT":
                    if msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
                        continue  # a companion component, not the autopilot
                    hb_t.append(t)
                    armed.append(decode_heartbeat(msg).armed)
                else:
                    land_t.append(t)
                    landed.append(int(msg.landed_state))
        except Exception as exc:
            raise RunDataError(f"{str(path)!r} is corrupt: reading it failed with {exc!r}") from None
        finally:
            conn.close()
    if size and not (pos_t or hb_t or land_t):
        raise RunDataError(
            f"{str(path)!r} ({size} bytes) holds no HEARTBEAT, LOCAL_POSITION_NED or EXTENDED_SYS_STATE "
            f"from sysid {sysid}: corrupt, or not this vehicle's tlog")
    if not size:
        _warn(warnings, f"{path.name} is empty: vehicle {sysid} was never heard")
    elif not pos_t:
        _warn(warnings, f"{path.name} has no LOCAL_POSITION_NED: no positions for vehicle {sysid}")
    if foreign:
        _warn(warnings, f"{path.name}: {foreign} messages from other systems ignored")
    t_s, pos_ned = _sorted_unique(pos_t, np.asarray(pos, dtype=float).reshape(-1, 3))
    hb_ts, armed_a = _sorted_unique(hb_t, np.asarray(armed, dtype=bool))
    land_ts, landed_a = _sorted_unique(land_t, np.asarray(landed, dtype=np.int64))
    return VehicleSeries(sysid=sysid, t_s=t_s, pos_enu_m=ned_to_enu(pos_ned), heartbeat_t_s=hb_ts,
                         armed=armed_a, landed_t_s=land_ts, landed_state=landed_a)


class _Record(msgspec.Struct):
    t: float
    key: str
    payload: msgspec.Raw = msgspec.Raw()
    alive: bool | None = None
    error: str | None = None
    deleted: bool = False


_record_decoder = msgspec.json.Decoder(_Record)
_FLEET_OF_KEY = re.compile(r"^radswarm/([^/]+)/")


def _read_zenoh(path: Path, directory: Path, fleet: str | None, vehicles: dict[int, VehicleSeries],
                warnings: list[str]) -> RunData:
    try:
        lines = path.read_bytes().splitlines()
    except OSError as exc:
        raise RunDataError(f"{str(path)!r} cannot be read: {exc.strerror}") from None
    records: list[_Record] = []
    bad_lines: list[int] = []
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            records.append(_record_decoder.decode(line))
        except msgspec.DecodeError:
            bad_lines.append(n)
    if bad_lines and not records:
        raise RunDataError(f"{str(path)!r} is corrupt: none of its {len(bad_lines)} lines is a record")
    if bad_lines:
        where = "the last line (truncated)" if bad_lines == [len(lines)] else \
            f"lines {', '.join(map(str, bad_lines[:10]))}{' ...' if len(bad_lines) > 10 else ''}"
        _warn(warnings, f"{path.name}: {len(bad_lines)} unreadable line(s) skipped: {where}")
    fleets = Counter(m.group(1) for r in records if (m := _FLEET_OF_KEY.match(r.key)))
    if fleet is None and fleets:
        fleet = fleets.most_common(1)[0][0]
        if len(fleets) > 1:
            _warn(warnings, f"{path.name}: samples of fleets {sorted(fleets)}; reporting {fleet!r}")
    prefix = f"radswarm/{fleet}/"

    tracks: list[tuple[float, TargetTrack]] = []
    dets: list[tuple[float, Detection]] = []
    forms: list[tuple[float, Formation]] = []
    states: dict[int, list[tuple[float, VehicleState]]] = {}
    counts: dict[int, list[CountBatch]] = {}
    live: list[tuple[float, str, bool]] = []
    by_kind: Counter[str] = Counter()
    kinds: dict[str, type | None] = {}
    malformed = 0
    invalid = 0
    for r in records:
        if not r.key.startswith(prefix):
            continue
        if r.alive is not None:
            live.append((r.t, r.key.rsplit("/", 1)[-1], r.alive))
            continue
        if r.error is not None:
            malformed += 1
            continue
        if not len(r.payload):
            continue
        if r.key not in kinds:
            kinds[r.key] = payload_kind(r.key, fleet or "")
        kind = kinds[r.key]
        if kind is None:
            by_kind["other"] += 1
            continue
        p = decode(r.payload, kind)
        if isinstance(p, DecodeError):
            invalid += 1
            continue
        by_kind[kind.__name__] += 1
        if isinstance(p, TargetTrack):
            tracks.append((r.t, p))
        elif isinstance(p, Detection):
            dets.append((r.t, p))
        elif isinstance(p, Formation):
            forms.append((r.t, p))
        elif isinstance(p, VehicleState):
            states.setdefault(p.sysid, []).append((r.t, p))
        elif isinstance(p, CountBatch):
            counts.setdefault(p.sysid, []).append(p)
    if invalid:
        _warn(warnings, f"{path.name}: {invalid} recorded payload(s) fail their schema and were skipped")
    if malformed:
        _warn(warnings, f"{path.name}: {malformed} malformed sample(s) were recorded by the recorder")
    if not tracks:
        _warn(warnings, f"{path.name}: no target/track samples: no vehicle-target distances")
    if not dets:
        _warn(warnings, f"{path.name}: no detection samples: no decision")

    tracks.sort(key=lambda x: x[0])
    dets.sort(key=lambda x: x[0])
    forms.sort(key=lambda x: x[0])
    tt, tpos = _sorted_unique([t for t, _ in tracks],
                              np.array([p.pos_enu for _, p in tracks], float).reshape(-1, 3))
    det = DetectionSeries(
        t_s=np.array([t for t, _ in dets], float),
        statistic=np.array([p.statistic for _, p in dets], float),
        threshold=np.array([p.threshold for _, p in dets], float),
        pfa_bound=np.array([p.pfa_bound for _, p in dets], float),
        pmd_bound=np.array([p.pmd_bound for _, p in dets], float),
        decision=tuple(p.decision for _, p in dets),
        last=dets[-1][1] if dets else None,
    )
    state_series = {}
    for sysid, rows in sorted(states.items()):
        rows.sort(key=lambda x: x[0])
        state_series[sysid] = StateSeries(
            sysid=sysid, t_s=np.array([t for t, _ in rows], float),
            phi=np.array([math.nan if p.phi is None else p.phi for _, p in rows], float),
            in_formation=np.array([p.in_formation for _, p in rows], bool),
            link_up=np.array([p.link_up for _, p in rows], bool))
    count_stats = {sysid: _count_stats(batches) for sysid, batches in sorted(counts.items())}
    return RunData(
        directory=directory, fleet=fleet, vehicles=vehicles, states=state_series,
        target=TargetSeries(t_s=tt, pos_enu_m=tpos), detection=det,
        formation_t_s=np.array([t for t, _ in forms], float),
        formation_pmd_bound=np.array([math.nan if p.pmd_bound is None else p.pmd_bound for _, p in forms],
                                     float),
        counts=count_stats, liveliness=tuple(sorted(live)), zenoh_samples=dict(sorted(by_kind.items())),
        zenoh_malformed=malformed, warnings=tuple(warnings),
    )


def _count_stats(batches: list[CountBatch]) -> CountStats:
    seqs = sorted({b.seq for b in batches})
    missing = sum(b - a - 1 for a, b in itertools.pairwise(seqs))
    return CountStats(batches=len(batches), counts=sum(b.counts for b in batches), missing_batches=missing)


def _sorted_unique(t: Sequence[float], values: NDArray[Any]) -> tuple[FloatArray, NDArray[Any]]:
    """Sort by time; of samples with equal times keep the last received."""
    ta = np.asarray(t, dtype=float)
    if ta.size == 0:
        return ta, values
    order = np.argsort(ta, kind="stable")
    ta, values = ta[order], values[order]
    keep = np.append(ta[1:] != ta[:-1], True)
    return ta[keep], values[keep]


def _warn(warnings: list[str], text: str) -> None:
    if len(warnings) < _MAX_WARNINGS:
        warnings.append(text)


# --------------------------------------------------------------------------- geometry (pure)


def interpolate_on_grid(t_s: FloatArray, values: FloatArray, grid_s: FloatArray,
                        max_gap_s: float) -> FloatArray:
    """Linear interpolation of samples (n, k) onto ``grid_s`` (m,), NaN where there is no data.

    A grid time gets no value when it lies before the first or after the last
    sample, or between two samples more than ``max_gap_s`` apart. ``t_s`` must
    be increasing.
    """
    out = np.full((grid_s.size, values.shape[1]), np.nan)
    if t_s.size == 0:
        return out
    if t_s.size == 1:
        near = np.abs(grid_s - t_s[0]) <= max_gap_s / 2
        out[near] = values[0]
        return out
    for k in range(values.shape[1]):
        out[:, k] = np.interp(grid_s, t_s, values[:, k])
    lo = np.clip(np.searchsorted(t_s, grid_s, side="right") - 1, 0, t_s.size - 2)
    gap = t_s[lo + 1] - t_s[lo]
    on_sample = (grid_s == t_s[lo]) | (grid_s == t_s[lo + 1])
    bad = (grid_s < t_s[0]) | (grid_s > t_s[-1]) | ((gap > max_gap_s) & ~on_sample)
    out[bad] = np.nan
    return out


def hold_on_grid(t_s: FloatArray, values: NDArray[Any], grid_s: FloatArray, default: Any) -> NDArray[Any]:
    """Zero-order hold: at each grid time the last sample at or before it, ``default`` before the first."""
    idx = np.searchsorted(t_s, grid_s, side="right") - 1
    out = np.full(grid_s.shape, default, dtype=values.dtype if values.size else np.asarray(default).dtype)
    ok = idx >= 0
    if values.size:
        out[ok] = values[idx[ok]]
    return out


def airborne_mask(z_enu_m: FloatArray, armed: BoolArray, landed_state: NDArray[np.int64]) -> BoolArray:
    """Airborne: landed state in air / taking off / landing, or armed and above ``AIRBORNE_MIN_Z_M``.

    Parameters
    ----------
    z_enu_m : array
        Height above the fleet origin (m, ENU z); NaN where unknown.
    armed : array of bool
        HEARTBEAT armed flag.
    landed_state : array of int
        MAV_LANDED_STATE from EXTENDED_SYS_STATE (UNDEFINED where none was received).
    """
    in_air = np.isin(landed_state, _AIRBORNE_LANDED)
    with np.errstate(invalid="ignore"):
        high = np.nan_to_num(z_enu_m, nan=-np.inf) > AIRBORNE_MIN_Z_M
    return in_air | (armed & high)


@dataclass(frozen=True, eq=False)
class RunGeometry:
    """Positions and distances on the common grid (``grid_s``: Unix s, shape (m,)).

    ``pos_enu_m`` (N, m, 3) per vehicle in ``sysids`` order, ``airborne`` (N, m);
    ``target_enu_m`` (m, 3); ``pairs`` (P, 2) sysids with ``inter_m`` (P, m) and
    ``both_airborne`` (P, m); ``vehicle_target_m`` (N, m). NaN where unknown.
    """

    grid_s: FloatArray
    sysids: tuple[int, ...]
    pos_enu_m: FloatArray
    airborne: BoolArray
    target_enu_m: FloatArray
    pairs: NDArray[np.int64]
    inter_m: FloatArray
    both_airborne: BoolArray
    vehicle_target_m: FloatArray
    dt_s: float


def run_geometry(run: RunData, dt_s: float = DEFAULT_DT_S,
                 max_gap_s: float = DEFAULT_MAX_GAP_S) -> RunGeometry:
    """Interpolate every vehicle and the target onto one grid and compute the distances of (3d), (3e)."""
    if not (math.isfinite(dt_s) and dt_s > 0):
        raise ValueError(f"dt_s = {dt_s!r}: must be a positive number of seconds")
    if not (math.isfinite(max_gap_s) and max_gap_s > 0):
        raise ValueError(f"max_gap_s = {max_gap_s!r}: must be a positive number of seconds")
    sysids = tuple(run.sysids)
    spans = [(v.t_s[0], v.t_s[-1]) for v in run.vehicles.values() if v.t_s.size]
    if spans:
        start, end = min(a for a, _ in spans), max(b for _, b in spans)
        n = math.floor((end - start) / dt_s + 1e-9) + 1
        if n > _MAX_GRID_POINTS:
            raise RunDataError(
                f"{str(run.directory)!r}: telemetry spans {end - start:.0f} s, too long for a {dt_s} s grid "
                "(a corrupt tlog timestamp?); pass a larger dt_s")
        grid = start + dt_s * np.arange(n)
    else:
        grid = np.zeros(0)
    pos = np.stack([interpolate_on_grid(run.vehicles[s].t_s, run.vehicles[s].pos_enu_m, grid, max_gap_s)
                    for s in sysids]) if sysids else np.zeros((0, grid.size, 3))
    air = np.zeros((len(sysids), grid.size), bool)
    for i, s in enumerate(sysids):
        v = run.vehicles[s]
        armed = hold_on_grid(v.heartbeat_t_s, v.armed, grid, False)
        landed = hold_on_grid(v.landed_t_s, v.landed_state, grid, mavlink.MAV_LANDED_STATE_UNDEFINED)
        air[i] = airborne_mask(pos[i, :, 2], armed, landed) & np.isfinite(pos[i, :, 0])
    target = interpolate_on_grid(run.target.t_s, run.target.pos_enu_m, grid, max_gap_s)
    pairs = np.array([(i, j) for i in range(len(sysids)) for j in range(i + 1, len(sysids))],
                     dtype=np.int64).reshape(-1, 2)
    inter = np.linalg.norm(pos[pairs[:, 0]] - pos[pairs[:, 1]], axis=-1)
    both = air[pairs[:, 0]] & air[pairs[:, 1]]
    vt = np.linalg.norm(pos - target[None], axis=-1)
    sys_arr = np.asarray(sysids, dtype=np.int64)
    return RunGeometry(grid_s=grid, sysids=sysids, pos_enu_m=pos, airborne=air, target_enu_m=target,
                       pairs=sys_arr[pairs], inter_m=inter.reshape(len(pairs), grid.size),
                       both_airborne=both.reshape(len(pairs), grid.size),
                       vehicle_target_m=vt.reshape(len(sysids), grid.size),
                       dt_s=dt_s)


def _argmin(values: FloatArray, mask: BoolArray | None = None) -> tuple[int, int] | None:
    """Index (row, column) of the smallest finite value where ``mask``; None if there is none."""
    v = np.where(np.isfinite(values) & (True if mask is None else mask), values, np.inf)
    if v.size == 0 or not np.isfinite(v.min()):
        return None
    r, c = np.unravel_index(int(np.argmin(v)), v.shape)
    return int(r), int(c)


# --------------------------------------------------------------------------- summary (pure)


def _num(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def summarize(run: RunData, d1_m: float, d2_m: float, *, scenario: str | None = None,
              dt_s: float = DEFAULT_DT_S, max_gap_s: float = DEFAULT_MAX_GAP_S,
              geometry: RunGeometry | None = None) -> dict[str, Any]:
    """The run's summary (``summary.json``): decision, bounds, safety-distance minima, bookkeeping.

    Parameters
    ----------
    run : RunData
        From ``load_run``.
    d1_m, d2_m : float
        Safety distances (m) of eqs. (3d) and (3e) the run is judged against; 0 < d2 < d1.
    scenario : str, optional
        Scenario name or path, recorded so ``gcs report`` can re-render with it.
    dt_s, max_gap_s : float
        Grid step and longest interpolated telemetry gap (s), see the module docstring.
    geometry : RunGeometry, optional
        ``run_geometry(run, dt_s, max_gap_s)`` if already computed.

    Returns
    -------
    dict
        JSON-ready (non-finite numbers are None). ``radioactive`` is None when
        the run has not decided (``decision`` is then ``"pending"``, or
        ``"none"`` without any detection sample). Times ``*_at_s`` of minima
        are seconds since ``t0_unix_s``; ``decided_at_s`` is the ground
        station's own.
    """
    _check_distances(d1_m, d2_m)
    g = geometry if geometry is not None else run_geometry(run, dt_s, max_gap_s)
    t0 = run.t0_s
    last = run.detection.last
    decision = last.decision if last is not None else "none"
    radioactive = {"radioactive": True, "not_radioactive": False}.get(decision)

    def at(col: int) -> float:
        return round(float(g.grid_s[col] - t0), 6)

    out: dict[str, Any] = {
        "v": SUMMARY_VERSION,
        "fleet": run.fleet,
        "scenario": scenario,
        "n_vehicles": len(g.sysids),
        "sysids": list(g.sysids),
        "d1_m": float(d1_m),
        "d2_m": float(d2_m),
        "radioactive": radioactive,
        "decision": decision,
        "decided_at_s": _num(last.decided_at_s) if last is not None else None,
        "pmd_bound": _num(last.pmd_bound) if last is not None else None,
        "pfa_bound": _num(last.pfa_bound) if last is not None else None,
        "statistic": _num(last.statistic) if last is not None else None,
        "threshold": _num(last.threshold) if last is not None else None,
        "deadline_s": _num(last.deadline_s) if last is not None else None,
        "elapsed_s": _num(last.elapsed_s) if last is not None else None,
        "gaps": last.gaps if last is not None else None,
        "formation_pmd_bound": float(fin[-1]) if (fin := run.formation_pmd_bound[
            np.isfinite(run.formation_pmd_bound)]).size else None,
    }

    both = _argmin(g.inter_m, g.both_airborne)
    anyt = _argmin(g.inter_m)
    vt = _argmin(g.vehicle_target_m)
    vt_air = _argmin(g.vehicle_target_m, g.airborne)
    out["min_inter_vehicle_m"] = float(g.inter_m[both]) if both else None
    out["min_inter_vehicle_pair"] = [int(x) for x in g.pairs[both[0]]] if both else None
    out["min_inter_vehicle_at_s"] = at(both[1]) if both else None
    out["min_inter_vehicle_all_m"] = float(g.inter_m[anyt]) if anyt else None
    out["min_vehicle_target_m"] = float(g.vehicle_target_m[vt]) if vt else None
    out["min_vehicle_target_sysid"] = g.sysids[vt[0]] if vt else None
    out["min_vehicle_target_at_s"] = at(vt[1]) if vt else None
    out["min_vehicle_target_airborne_m"] = float(g.vehicle_target_m[vt_air]) if vt_air else None
    with np.errstate(invalid="ignore"):
        d1_bad = np.any((g.inter_m < d1_m) & g.both_airborne, axis=0)
        d2_bad = np.any(g.vehicle_target_m < d2_m, axis=0)
    out["d1_violated_s"] = round(float(d1_bad.sum()) * g.dt_s, 3)
    out["d2_violated_s"] = round(float(d2_bad.sum()) * g.dt_s, 3)
    out["d1_ok"] = None if both is None else bool(out["min_inter_vehicle_m"] >= d1_m)
    out["d2_ok"] = None if vt is None else bool(out["min_vehicle_target_m"] >= d2_m)
    out["airborne_rule"] = (f"landed_state in_air/takeoff/landing, or armed and z > {AIRBORNE_MIN_Z_M} m; "
                            "d1 counted while both vehicles are airborne, d2 at all times")
    out["t0_unix_s"] = t0
    ends = [a[-1] for a in (run.target.t_s, run.detection.t_s, run.formation_t_s) if a.size]
    ends += [v.t_s[-1] for v in run.vehicles.values() if v.t_s.size]
    ends += [v.heartbeat_t_s[-1] for v in run.vehicles.values() if v.heartbeat_t_s.size]
    out["duration_s"] = round(max(ends) - t0, 6) if ends else 0.0
    out["grid_dt_s"] = g.dt_s
    out["max_gap_s"] = max_gap_s

    vehicles: dict[str, Any] = {}
    for i, s in enumerate(g.sysids):
        v = run.vehicles[s]
        c = run.counts.get(s, CountStats())
        hb_gaps, pos_gaps = np.diff(v.heartbeat_t_s), np.diff(v.t_s)
        z = v.pos_enu_m[:, 2]
        st = run.states.get(s)
        link = st.link_up if st is not None else np.zeros(0, bool)
        vehicles[str(s)] = {
            "positions": int(v.t_s.size),
            "heartbeats": int(v.heartbeat_t_s.size),
            "airborne_s": round(float(g.airborne[i].sum()) * g.dt_s, 3),
            "max_altitude_m": float(np.nanmax(z)) if np.isfinite(z).any() else None,
            "max_heartbeat_gap_s": round(float(hb_gaps.max()), 6) if hb_gaps.size else None,
            "max_position_gap_s": round(float(pos_gaps.max()), 6) if pos_gaps.size else None,
            "link_losses": int(np.sum(link[:-1] & ~link[1:])),
            "count_batches": c.batches,
            "counts": c.counts,
            "missing_count_batches": c.missing_batches,
        }
    out["vehicles"] = vehicles
    nodes: dict[str, dict[str, int]] = {}
    for _, node, alive in run.liveliness:
        entry = nodes.setdefault(node, {"appeared": 0, "disappeared": 0})
        entry["appeared" if alive else "disappeared"] += 1
    out["liveliness"] = nodes
    out["zenoh_samples"] = dict(run.zenoh_samples)
    out["zenoh_malformed"] = run.zenoh_malformed
    out["warnings"] = list(run.warnings)
    return out


def summary_line(summary: Mapping[str, Any]) -> str:
    """One line saying what a run decided and how close the vehicles came (for terminals and logs)."""
    def m(key: str) -> str:
        v = summary.get(key)
        return "n/a" if v is None else f"{v:.2f} m"

    decision = summary.get("decision", "none")
    if decision in ("radioactive", "not_radioactive"):
        at = summary.get("decided_at_s")
        head = f"decided {'RADIOACTIVE' if decision == 'radioactive' else 'NOT radioactive'}" + (
            f" at {at:.1f} s" if at is not None else "")
        pfa, pmd = (math.nan if summary.get(k) is None else summary[k] for k in ("pfa_bound", "pmd_bound"))
        bounds = f"PFA <= {pfa:.2g}, PMD <= {pmd:.2g}"
    else:
        head, bounds = "no decision", f"detection {decision}"
    return (f"{head} ({bounds}); min inter-vehicle {m('min_inter_vehicle_m')} airborne "
            f"(d1 {summary.get('d1_m')} m), min vehicle-target {m('min_vehicle_target_m')} "
            f"(d2 {summary.get('d2_m')} m)")


def _check_distances(d1_m: float, d2_m: float) -> None:
    for name, v in (("d1_m", d1_m), ("d2_m", d2_m)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{name} = {v!r}: must be a positive distance in metres")
    if not d2_m < d1_m:
        raise ValueError(f"d2_m = {d2_m!r}: must be below d1_m = {d1_m!r} (d2 < d1)")


# --------------------------------------------------------------------------- plots

_FIG_SIZE = (7.0, 4.2)
_PNG_META = {"Software": None}


def _color(i: int) -> str:
    return f"C{i % 10}"


def _rel(t: FloatArray, t0: float) -> FloatArray:
    return t - t0


def _no_data(ax: Any, text: str) -> None:
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", color="0.4")


def _save(fig: Figure, path: Path, bottom: float = 0.1) -> Path:
    # Fixed margins: matplotlib's constrained layout costs ~40 % more per figure and the sizes are fixed.
    fig.subplots_adjust(left=0.12, right=0.97, bottom=bottom, top=0.93, hspace=0.12)
    fig.savefig(path, format="png", dpi=110, metadata=_PNG_META)
    return path


def _plot_top_view(run: RunData, g: RunGeometry, scenario: Scenario, path: Path) -> Path:
    """Fig. 5: target and vehicle trajectories in the x-y plane (ENU m), obstacles and geofence."""
    fig = Figure(figsize=(6.4, 7.0))
    ax = fig.add_subplot()
    ws = scenario.workspace
    ax.add_patch(Rectangle((ws.min[0], ws.min[1]), ws.max[0] - ws.min[0], ws.max[1] - ws.min[1],
                           fill=False, ls="--", ec="0.5", label="geofence"))
    for k, ob in enumerate(scenario.obstacles):
        kw = {"fc": "0.75", "ec": "0.35", "label": "obstacles" if k == 0 else None}
        if isinstance(ob, Box):
            ax.add_patch(Rectangle((ob.center[0] - ob.size[0] / 2, ob.center[1] - ob.size[1] / 2),
                                   ob.size[0], ob.size[1], **kw))
        elif isinstance(ob, (Cylinder, Sphere)):
            ax.add_patch(Circle((ob.center[0], ob.center[1]), ob.radius, **kw))
    tp = run.target.pos_enu_m
    if tp.size:
        ax.plot(tp[:, 0], tp[:, 1], color="k", lw=2.0, label="target")
        ax.plot(tp[0, 0], tp[0, 1], "o", color="k", ms=5)
    for i, s in enumerate(g.sysids):
        p = run.vehicles[s].pos_enu_m
        if not p.size:
            continue
        ax.plot(p[:, 0], p[:, 1], ls="--", color=_color(i), lw=1.3, label=f"MAV {s}")
        ax.plot(p[0, 0], p[0, 1], "o", color=_color(i), ms=5)
        ax.plot(p[-1, 0], p[-1, 1], "x", color=_color(i), ms=7)
    ax.set_xlim(ws.min[0] - 0.5, ws.max[0] + 0.5)
    ax.set_ylim(ws.min[1] - 0.5, ws.max[1] + 0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_title(f"Top view, scenario {scenario.name!r} (cf. Fig. 5); o start, x end")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.08), ncol=6, fontsize=8, frameon=False)
    return _save(fig, path, bottom=0.14)


def _distance_plot(t: FloatArray, series: list[tuple[str, FloatArray, BoolArray]], limit: float,
                   limit_name: str, title: str, path: Path, empty: str) -> Path:
    fig = Figure(figsize=_FIG_SIZE)
    ax = fig.add_subplot()
    for i, (label, d, counted) in enumerate(series):
        ax.plot(t, d, color=_color(i), lw=0.8, alpha=0.35)
        ax.plot(t, np.where(counted, d, np.nan), color=_color(i), lw=1.5, label=label)
    ax.axhline(limit, color="k", ls="--", lw=1.2, label=f"{limit_name} = {limit:g} m")
    if not series or not any(np.isfinite(d).any() for _, d, _ in series):
        _no_data(ax, empty)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("distance (m)")
    ax.set_ylim(bottom=0.0)
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8)
    return _save(fig, path)


def _plot_inter_vehicle(run: RunData, g: RunGeometry, d1_m: float, path: Path) -> Path:
    """Fig. 6a: pairwise vehicle distances (m) against d1; faint where a vehicle is on the ground."""
    series = [(f"MAV {a}-{b}", g.inter_m[k], g.both_airborne[k]) for k, (a, b) in enumerate(g.pairs)]
    return _distance_plot(_rel(g.grid_s, run.t0_s), series, d1_m, "d1",
                          "Inter-vehicle distance (cf. Fig. 6a); faint: not both airborne", path,
                          "fewer than two vehicles")


def _plot_vehicle_target(run: RunData, g: RunGeometry, d2_m: float, path: Path) -> Path:
    """Fig. 6b: each vehicle's distance to the target (m) against d2; faint while on the ground."""
    series = [(f"MAV {s}", g.vehicle_target_m[i], g.airborne[i]) for i, s in enumerate(g.sysids)]
    return _distance_plot(_rel(g.grid_s, run.t0_s), series, d2_m, "d2",
                          "Vehicle-target distance (cf. Fig. 6b); faint: on the ground", path,
                          "no target track recorded")


def _plot_navigation(run: RunData, g: RunGeometry, path: Path) -> Path:
    """Fig. 6c: navigation-function value phi (eq. 7) of each vehicle's planner over time."""
    fig = Figure(figsize=_FIG_SIZE)
    ax = fig.add_subplot()
    drawn = False
    order = {s: i for i, s in enumerate(g.sysids)}
    for s, st in run.states.items():
        if np.isfinite(st.phi).any():
            ax.plot(_rel(st.t_s, run.t0_s), st.phi, color=_color(order.get(s, len(order) + s)),
                    lw=1.3, label=f"MAV {s}")
            drawn = True
    if drawn:
        ax.legend(loc="upper right", fontsize=8)
    else:
        _no_data(ax, "no navigation-function values recorded")
    ax.set_ylim(-0.02, 1.05)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("navigation function phi")
    ax.set_title("Navigation function (cf. Fig. 6c)")
    return _save(fig, path)


def _decided_at(run: RunData) -> tuple[float, str] | None:
    """Receive time of the first sample that carries a decision, and the decision."""
    for t, d in zip(run.detection.t_s, run.detection.decision, strict=True):
        if d != "pending":
            return float(t), d
    return None


def _plot_detection(run: RunData, path: Path) -> Path:
    """LRT statistic against its threshold (eqs. 2-3), PFA and PMD bounds on a log axis, decision time."""
    det = run.detection
    fig = Figure(figsize=(7.0, 5.6))
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    t = _rel(det.t_s, run.t0_s)
    if det.t_s.size:
        ax1.plot(t, det.statistic, color="C0", lw=1.5, label="LRT statistic")
        ax1.plot(t, det.threshold, color="C1", ls="--", lw=1.2, label="threshold")
        ax2.semilogy(t, np.where(det.pfa_bound > 0, det.pfa_bound, np.nan), color="C2", label="PFA bound")
        ax2.semilogy(t, np.where(det.pmd_bound > 0, det.pmd_bound, np.nan), color="C3", label="PMD bound")
        decided = _decided_at(run)
        if decided is not None:
            td, what = decided
            for ax in (ax1, ax2):
                ax.axvline(td - run.t0_s, color="k", ls=":", lw=1.2,
                           label=f"decided {what.replace('_', ' ')} at {td - run.t0_s:.1f} s")
        ax1.legend(loc="upper left", fontsize=8)
        ax2.legend(loc="upper right", fontsize=8)
    else:
        _no_data(ax1, "no detection samples recorded")
    ax1.set_ylabel("statistic")
    ax1.set_title("Detection: likelihood-ratio test and Chernoff bounds")
    ax2.set_ylabel("bound")
    ax2.set_xlabel("time (s)")
    return _save(fig, path)


# --------------------------------------------------------------------------- HTML


_CAPTIONS = {
    "top_view.png": "Fig. 5: target and vehicle trajectories (x-y, ENU m), obstacles and geofence",
    "inter_vehicle.png": "Fig. 6a: inter-vehicle distances against d1",
    "vehicle_target.png": "Fig. 6b: vehicle-target distances against d2",
    "navigation.png": "Fig. 6c: navigation-function values",
    "detection.png": "LRT statistic against threshold; PFA and PMD bounds; decision time",
}


def _cell(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.3f}" if abs(v) >= 1e6 else f"{v:.6g}"
    if isinstance(v, (dict, list)):
        return html.escape(json.dumps(v, sort_keys=True))
    return html.escape("—" if v is None else str(v))


def render_html(summary: Mapping[str, Any], images: Sequence[tuple[str, bytes]]) -> str:
    """One self-contained page: the summary tables and the PNGs as base64 data URIs (no external assets)."""
    decision = summary.get("decision", "none")
    headline = {"radioactive": "decided: RADIOACTIVE", "not_radioactive": "decided: not radioactive"}.get(
        decision, "no decision")
    scalars = [(k, v) for k, v in summary.items() if k not in ("vehicles", "warnings")]
    rows = "\n".join(f"<tr><th>{html.escape(k)}</th><td>{_cell(v)}</td></tr>" for k, v in scalars)
    veh = summary.get("vehicles") or {}
    cols = sorted({c for entry in veh.values() for c in entry})
    vrows = "\n".join(
        "<tr><th>" + html.escape(s) + "</th>" + "".join(f"<td>{_cell(e.get(c))}</td>" for c in cols) + "</tr>"
        for s, e in veh.items())
    vhead = "".join(f"<th>{html.escape(c)}</th>" for c in cols)
    warns = "".join(f"<li>{html.escape(str(w))}</li>" for w in summary.get("warnings") or [])
    figs = "\n".join(
        f'<figure><img alt="{html.escape(name)}" src="data:image/png;base64,'
        f'{base64.b64encode(png).decode("ascii")}"><figcaption>{html.escape(_CAPTIONS.get(name, name))}'
        '</figcaption></figure>'
        for name, png in images)
    return f"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>radswarm run: {html.escape(headline)}</title>
<style>
body {{ font-family: sans-serif; margin: 1.5em; color: #222; }}
table {{ border-collapse: collapse; margin-bottom: 1.5em; }}
th, td {{ border: 1px solid #ccc; padding: 2px 8px; text-align: left; font-size: 90%; }}
figure {{ display: inline-block; margin: 0.5em; }}
img {{ max-width: 100%; }}
</style>
</head>
<body>
<h1>radswarm run: {html.escape(headline)}</h1>
<h2>Summary</h2>
<table>
{rows}
</table>
<h2>Vehicles</h2>
<table>
<tr><th>sysid</th>{vhead}</tr>
{vrows}
</table>
<h2>Warnings</h2>
<ul>{warns or "<li>none</li>"}</ul>
<h2>Plots</h2>
{figs}
</body>
</html>
"""


# --------------------------------------------------------------------------- render (I/O)


def _previous_summary(d: Path) -> dict[str, Any]:
    p = d / SUMMARY_FILE
    if not p.is_file():
        return {}
    try:
        prev = json.loads(p.read_text())
    except (OSError, ValueError):
        return {}
    return prev if isinstance(prev, dict) else {}


def _json_safe(obj: Any) -> Any:
    """Infinite floats (a target phase that lasts for ever) as the strings ``"inf"``/``"-inf"``."""
    if isinstance(obj, float) and math.isinf(obj):
        return "inf" if obj > 0 else "-inf"
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_json_safe(v) for v in obj]
    return obj


def _load_saved_scenario(path: Path) -> Scenario:
    try:
        # strict=False reads the "inf" strings of _json_safe back as floats.
        return msgspec.json.decode(path.read_bytes(), type=Scenario, strict=False)
    except (OSError, msgspec.DecodeError) as exc:
        raise RunDataError(f"{str(path)!r} is corrupt: {exc}; pass the scenario explicitly") from None


def render(directory: str | Path, scenario: Scenario | str | Path | None = None,
           d1_m: float | None = None, d2_m: float | None = None, *,
           extra: Mapping[str, Any] | None = None, fleet: str | None = None,
           dt_s: float = DEFAULT_DT_S, max_gap_s: float = DEFAULT_MAX_GAP_S) -> list[Path]:
    """Write ``summary.json``, the five PNGs and ``report.html`` of a run directory.

    Parameters
    ----------
    directory : str or Path
        The run directory (tlogs and ``zenoh.jsonl``).
    scenario : Scenario, str or Path, optional
        The world flown (a Scenario, a built-in name or a scenario file). It is
        saved as ``scenario.json`` in the run directory, so the run re-renders
        anywhere. Default: that saved world, else the one the run's
        ``summary.json`` names, else ``"paper"``.
    d1_m, d2_m : float, optional
        Safety distances (m) of eqs. (3d), (3e). Default: the existing
        summary's, else the paper's 1.5 and 0.5.
    extra : mapping, optional
        Further JSON-ready fields for the summary (e.g. loop overruns, wall
        time). Computed fields win over them; fields of an existing summary
        that this function does not compute are kept, so re-rendering with
        ``gcs report`` does not lose what the live run added.
    fleet, dt_s, max_gap_s
        See ``load_run`` and ``run_geometry``.

    Returns
    -------
    list of Path
        The files written, ``summary.json`` first and ``report.html`` last
        (``scenario.json`` is written too, and not listed).

    Raises
    ------
    RunDataError
        An incomplete or corrupt run directory (the message names the file).
    protocol.world.ScenarioError, ValueError
        An unknown scenario; bad distances.
    """
    d = Path(directory)
    prev = _previous_summary(d) if d.is_dir() else {}
    saved = d / SCENARIO_FILE
    if scenario is None and saved.is_file():
        scn, scn_name = _load_saved_scenario(saved), prev.get("scenario")
    else:
        if scenario is None:
            scenario = prev.get("scenario") or DEFAULT_SCENARIO
        if isinstance(scenario, Scenario):
            scn, scn_name = scenario, scenario.name
        else:
            scn, scn_name = load_scenario(scenario), str(scenario)
    d1 = float(d1_m if d1_m is not None else prev.get("d1_m", DEFAULT_D1_M))
    d2 = float(d2_m if d2_m is not None else prev.get("d2_m", DEFAULT_D2_M))
    _check_distances(d1, d2)
    run = load_run(d, fleet)
    g = run_geometry(run, dt_s, max_gap_s)
    computed = summarize(run, d1, d2, scenario=scn_name, dt_s=dt_s, max_gap_s=max_gap_s, geometry=g)
    summary = {**{k: v for k, v in prev.items() if k not in computed}, **(extra or {}), **computed}
    summary_path = d / SUMMARY_FILE
    summary_path.write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    saved.write_bytes(msgspec.json.format(msgspec.json.encode(_json_safe(msgspec.to_builtins(scn))),
                                          indent=2) + b"\n")
    pngs = [
        _plot_top_view(run, g, scn, d / PLOT_FILES[0]),
        _plot_inter_vehicle(run, g, d1, d / PLOT_FILES[1]),
        _plot_vehicle_target(run, g, d2, d / PLOT_FILES[2]),
        _plot_navigation(run, g, d / PLOT_FILES[3]),
        _plot_detection(run, d / PLOT_FILES[4]),
    ]
    page = d / REPORT_FILE
    page.write_text(render_html(summary, [(p.name, p.read_bytes()) for p in pngs]), encoding="utf-8")
    return [summary_path, *pngs, page]
