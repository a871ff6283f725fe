"""Reading a run directory: the tlogs and ``zenoh.jsonl`` of a recorded run, as a ``RunData``.

``load_run`` reads every ``vehicle-<sysid>.tlog`` (HEARTBEAT, LOCAL_POSITION_NED,
EXTENDED_SYS_STATE of that vehicle) and the fleet's samples in ``zenoh.jsonl``
(target track, detection, formation, vehicle states, count batches, liveliness).
A missing or unreadable file is a ``RunDataError``; recoverable damage becomes a
warning in ``RunData.warnings``.

Time and frames
---------------
Every series is on the *receive* clock of the recording machine (the tlog
prefix and the recorder's ``t``, both Unix seconds), so MAVLink and Zenoh data
share one clock. Plots show seconds since the earliest recorded sample.
Positions are ENU metres in the fleet frame: LOCAL_POSITION_NED is converted
with ``protocol.frames.ned_to_enu``; the target track is ENU already.

The positions that the distances are made of (LOCAL_POSITION_NED, the target
track) are placed on that clock by the time their sender stamped them
(``time_boot_ms``; the track's ``t``) plus the sender's typical delay: the
median of receive time minus sender time over ``OFFSET_WINDOW_S`` around each
sample (``on_sender_clock``). Receive times alone put each sample where the
network's jitter and the receiver's stalls left it: two vehicles' positions a
stall delivered in one burst, or samples that jitter swapped, would be paired
with the wrong instants, and their distances with them (samples 20 ms apart
at 50 +- 20 ms of jitter; a stalled host delivering 0.5 s at once). A sender
clock that starts again (a reboot) or jumps by more than ``CLOCK_JUMP_S``
starts a new stretch with its own delay (a stall of the receiver, or samples
the network reordered, do not); a stretch whose sender clock does not keep pace
with the receive clock (within 10 % and 1 s) keeps its receive times.
"""

from __future__ import annotations

import itertools
import math
import re
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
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

__all__ = [
    "CLOCK_JUMP_S",
    "OFFSET_WINDOW_S",
    "BoolArray",
    "CountStats",
    "DetectionSeries",
    "FloatArray",
    "RunData",
    "RunDataError",
    "StateSeries",
    "TargetSeries",
    "VehicleSeries",
    "load_run",
    "on_sender_clock",
]

_TLOG_RE = re.compile(r"^vehicle-(\d+)\.tlog$")
_MAX_WARNINGS = 50

OFFSET_WINDOW_S = 5.0
"""Span of sender time (s) over which a sender's delay is taken (the median), centred on each sample."""
CLOCK_JUMP_S = 1.0
"""A sender clock that goes back, or runs ahead of the receive clock, by more than this (s) jumped."""
_OFFSET_STEP_S = 0.5  # the delay is taken every this many seconds of sender time, interpolated between

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


class RunDataError(ValueError):
    """A run directory that is missing a file, or holds one that cannot be read."""


# --------------------------------------------------------------------------- run data


@dataclass(frozen=True, eq=False)
class VehicleSeries:
    """What one vehicle's tlog says, on the receive clock (Unix s).

    ``pos_enu_m`` (n, 3) at ``t_s`` (n,) from LOCAL_POSITION_NED (placed by ``time_boot_ms``,
    ``on_sender_clock``); ``armed`` at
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
    """Target track: ENU position (m) at ``t_s`` (Unix s, the track's ``t`` on the receive clock)."""

    t_s: FloatArray
    pos_enu_m: FloatArray


@dataclass(frozen=True, eq=False)
class DetectionSeries:
    """LRT statistic, threshold and Chernoff bounds over receive time, and the last sample.

    ``threshold`` is NaN where the test had none (``feasible`` false); ``pmd_bound_projected``
    is NaN where the station projected none. ``data_link_up`` is whether each sample said the
    ground station had its data link.
    """

    t_s: FloatArray
    statistic: FloatArray
    threshold: FloatArray
    feasible: BoolArray
    pfa_bound: FloatArray
    pmd_bound: FloatArray
    pmd_bound_projected: FloatArray
    decision: tuple[str, ...]
    last: Detection | None
    data_link_up: BoolArray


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
    formation_d_m: FloatArray
    counts: Mapping[int, CountStats]
    liveliness: tuple[tuple[float, str, bool], ...]
    zenoh_samples: Mapping[str, int]
    zenoh_malformed: int
    warnings: tuple[str, ...] = field(default=())

    @property
    def sysids(self) -> list[int]:
        """The vehicles of the run (those with a tlog), in increasing order."""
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
    pos_sent: list[float] = []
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
                    pos_sent.append(msg.time_boot_ms / 1e3)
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
    t_s, pos_ned = _sorted_unique(on_sender_clock(pos_t, pos_sent),
                                  np.asarray(pos, dtype=float).reshape(-1, 3))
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
    tt, tpos = _sorted_unique(on_sender_clock([t for t, _ in tracks], [p.t for _, p in tracks]),
                              np.array([p.pos_enu for _, p in tracks], float).reshape(-1, 3))
    det = DetectionSeries(
        t_s=np.array([t for t, _ in dets], float),
        statistic=np.array([p.statistic for _, p in dets], float),
        threshold=np.array([math.nan if p.threshold is None else p.threshold for _, p in dets], float),
        feasible=np.array([p.feasible for _, p in dets], bool),
        pfa_bound=np.array([p.pfa_bound for _, p in dets], float),
        pmd_bound=np.array([p.pmd_bound for _, p in dets], float),
        pmd_bound_projected=np.array([math.nan if p.pmd_bound_projected is None else p.pmd_bound_projected
                                      for _, p in dets], float),
        decision=tuple(p.decision for _, p in dets),
        last=dets[-1][1] if dets else None,
        data_link_up=np.array([p.data_link_up for _, p in dets], bool),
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
        formation_d_m=np.array([[math.nan if d is None else d for d in (p.d1_m, p.d2_m)] for _, p in forms],
                               float).reshape(-1, 2),
        counts=count_stats, liveliness=tuple(sorted(live)), zenoh_samples=dict(sorted(by_kind.items())),
        zenoh_malformed=malformed, warnings=tuple(warnings),
    )


def _count_stats(batches: list[CountBatch]) -> CountStats:
    seqs = sorted({b.seq for b in batches})
    missing = sum(b - a - 1 for a, b in itertools.pairwise(seqs))
    return CountStats(batches=len(batches), counts=sum(b.counts for b in batches), missing_batches=missing)


def on_sender_clock(receive_s: Sequence[float], sent_s: Sequence[float]) -> FloatArray:
    """Receive times (s) of samples, replaced by their sender times plus the sender's typical delay.

    Parameters
    ----------
    receive_s : sequence of float
        When each sample arrived, receive clock (Unix s), in the order received.
    sent_s : sequence of float
        When its sender stamped it, sender clock (s, any origin), same order.

    Returns
    -------
    FloatArray
        One time per sample on the receive clock (Unix s): ``sent + delay``, the delay the
        median of ``receive - sent`` over ``OFFSET_WINDOW_S`` of sender time around it, per
        stretch of the sender's clock (module docstring); a stretch whose sender clock does not
        keep pace with the receive clock keeps its receive times.
    """
    recv = np.asarray(receive_s, dtype=float)
    sent = np.asarray(sent_s, dtype=float)
    out = recv.copy()
    if recv.size < 2 or sent.shape != recv.shape or not np.all(np.isfinite(sent)):
        return out
    # The sender's clock went back (a reboot) or ran ahead of ours by more than CLOCK_JUMP_S. A
    # receiver's stall (receive time runs ahead) and reordered samples (jitter) are not breaks.
    step_sent, step_recv = np.diff(sent), np.diff(recv)
    breaks = np.flatnonzero((step_sent < -CLOCK_JUMP_S) | (step_sent - step_recv > CLOCK_JUMP_S)) + 1
    for seg in np.split(np.arange(recv.size), breaks):
        if seg.size < 2:
            continue
        seg = seg[np.argsort(sent[seg], kind="stable")]
        s, r = sent[seg], recv[seg]
        span_s, span_r = s[-1] - s[0], r.max() - r.min()
        if abs(span_s - span_r) > 0.1 * span_r + CLOCK_JUMP_S:
            continue  # not a clock that runs with ours: keep the receive times
        d = r - s
        grid = np.arange(s[0], s[-1] + _OFFSET_STEP_S, _OFFSET_STEP_S)
        lo = np.searchsorted(s, grid - OFFSET_WINDOW_S / 2, side="left")
        hi = np.searchsorted(s, grid + OFFSET_WINDOW_S / 2, side="right")
        delay = np.array([np.median(d[a:b]) if b > a else np.nan for a, b in zip(lo, hi, strict=True)])
        ok = np.isfinite(delay)
        out[seg] = s + np.interp(s, grid[ok], delay[ok])
    return out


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
