"""A recorded run's ``zenoh.jsonl`` as the dashboard's events: ``gcs dashboard --replay RUN_DIR``.

Each line of the recording (``gcs.service.recorder``) becomes the event the live server would
have sent for that sample, in the Zenoh REST plugin's format (``gcs.dashboard.server.rest_sample``):

- ``payload``: ``PUT`` with the JSON object as ``value``, encoding ``application/json``;
- ``raw`` (a payload the recorder could not decode): ``PUT`` with the base64 of its text, as the
  REST plugin shows bytes that do not parse;
- ``alive``: ``PUT`` (true) or ``DELETE`` (false) of the liveliness token, no value;
- ``deleted``: ``DELETE``.

``timestamp`` is the recorder's receive time ``t`` as a Zenoh timestamp (``<NTP64>/<id>``, the
Unix seconds in the upper 32 bits), so a page reads the recording's clock the way it reads a
router's.

Playback is per client and chosen on the stream's URL: ``GET /<keyexpr>?t=<s>&speed=<x>`` with
``Accept: text/event-stream`` sends every event before ``t`` seconds into the recording at once
(the page rebuilds its trails and plots from them), then the rest at ``speed`` times the recorded
pace, and stays open (keep-alive comments) at the end, so that ``EventSource`` does not reconnect
and start again. Seeking or pausing is closing the stream and opening another at the new ``t``.
"""

from __future__ import annotations

import base64
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec
import zenoh

from gcs.rundir import ZENOH_LOG

__all__ = [
    "MAX_SPEED",
    "Recording",
    "ReplayError",
    "ReplayEvent",
    "load_recording",
    "zenoh_timestamp",
]

MAX_SPEED = 1000.0
"""Fastest playback, times the recorded pace."""
_MAX_WARNINGS = 20
_REPLAY_ID = "0"  # the "router id" half of a replayed timestamp: no router stamped it


class ReplayError(ValueError):
    """A run directory that cannot be replayed: missing, unreadable, or without a sample of the fleet."""


@dataclass(frozen=True, eq=False)
class ReplayEvent:
    """One recorded sample as a dashboard event.

    Attributes
    ----------
    t : float
        The recorder's receive time, Unix seconds.
    kind : str
        ``"PUT"`` or ``"DELETE"``.
    obj : dict
        The REST plugin's object: ``key``, ``value``, ``encoding``, ``timestamp``.
    key_expr : zenoh.KeyExpr
        The sample's key, for matching a stream's key expression.
    """

    t: float
    kind: str
    obj: dict[str, Any]
    key_expr: zenoh.KeyExpr


@dataclass(frozen=True, eq=False)
class Recording:
    """The events of a run directory's ``zenoh.jsonl``, in receive-time order.

    Attributes
    ----------
    path : Path
        The ``zenoh.jsonl`` read.
    fleet : str
        The fleet whose keys were replayed (``radswarm/<fleet>/...``).
    events : tuple of ReplayEvent
        Sorted by ``t`` (stable: lines of one instant keep their order).
    skipped : int
        Lines that were not replayed (malformed, or outside the fleet).
    warnings : tuple of str
        Why lines were skipped (the first few, each naming its line).
    """

    path: Path
    fleet: str
    events: tuple[ReplayEvent, ...]
    skipped: int = 0
    warnings: tuple[str, ...] = ()

    @property
    def start(self) -> float:
        """Receive time of the first event (Unix s)."""
        return self.events[0].t

    @property
    def duration(self) -> float:
        """Seconds from the first event to the last."""
        return self.events[-1].t - self.events[0].t

    def index_at(self, offset_s: float) -> int:
        """Index of the first event at or after ``offset_s`` seconds into the recording."""
        t = self.start + offset_s
        lo, hi = 0, len(self.events)
        while lo < hi:
            mid = (lo + hi) // 2
            if self.events[mid].t < t:
                lo = mid + 1
            else:
                hi = mid
        return lo

    def snapshot(self, key_expr: zenoh.KeyExpr, offset_s: float | None = None) -> list[dict[str, Any]]:
        """The latest sample per key ``key_expr`` intersects at ``offset_s`` (None: the end), by key."""
        end = len(self.events) if offset_s is None else self.index_at(offset_s)
        latest: dict[str, dict[str, Any]] = {}
        for ev in self.events[:end]:
            if ev.kind == "DELETE":
                latest.pop(ev.obj["key"], None)
            elif key_expr.intersects(ev.key_expr):
                latest[ev.obj["key"]] = ev.obj
        return [latest[k] for k in sorted(latest)]

    def summary(self) -> dict[str, Any]:
        """What ``GET /replay.json`` answers: the recording's span and size."""
        return {"start": self.start, "duration": self.duration, "events": len(self.events),
                "fleet": self.fleet, "skipped": self.skipped}


def zenoh_timestamp(t: float) -> str:
    """Unix time ``t`` (s) as Zenoh prints a timestamp: the NTP64 integer, ``/``, an id in hex."""
    whole = math.floor(t)
    frac = min(int((t - whole) * 2**32), 2**32 - 1)
    return f"{(whole << 32) | frac}/{_REPLAY_ID}"


_FLEET_PREFIX = "radswarm/"


def _event(rec: dict[str, Any], line_no: int) -> tuple[float, str, dict[str, Any]] | str:
    """The event of one recorded line, or why it has none."""
    t, key = rec.get("t"), rec.get("key")
    if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t):
        return f"line {line_no}: no finite receive time t"
    if not isinstance(key, str) or not key.startswith(_FLEET_PREFIX):
        return f"line {line_no}: no radswarm key"
    stamp = zenoh_timestamp(float(t))
    if "payload" in rec:
        return float(t), "PUT", {"key": key, "value": rec["payload"], "encoding": "application/json",
                                 "timestamp": stamp}
    if isinstance(rec.get("raw"), str):
        b64 = base64.b64encode(rec["raw"].encode()).decode("ascii")
        return float(t), "PUT", {"key": key, "value": b64, "encoding": "application/json", "timestamp": stamp}
    if isinstance(rec.get("alive"), bool):
        return float(t), "PUT" if rec["alive"] else "DELETE", {
            "key": key, "value": None, "encoding": "zenoh/bytes", "timestamp": stamp}
    if rec.get("deleted") is True:
        return float(t), "DELETE", {"key": key, "value": None, "encoding": "zenoh/bytes", "timestamp": stamp}
    return f"line {line_no}: neither payload, raw, alive nor deleted"


def load_recording(run_dir: str | Path, fleet: str | None = None) -> Recording:
    """Read ``run_dir/zenoh.jsonl`` for replay.

    Parameters
    ----------
    run_dir : str or Path
        A run directory (``gcs serve --record``, ``gcs demo``).
    fleet : str, optional
        The fleet to replay; default: the fleet of the first recorded key.

    Returns
    -------
    Recording
        The fleet's events; lines that do not parse, or belong to another fleet, are skipped and
        counted.

    Raises
    ------
    ReplayError
        The directory or its ``zenoh.jsonl`` is missing or unreadable, or it holds no sample of
        the fleet.
    """
    d = Path(run_dir)
    if not d.is_dir():
        raise ReplayError(f"{d}: no such run directory")
    path = d / ZENOH_LOG
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ReplayError(f"{path}: missing (a run directory of gcs serve --record or gcs demo has one)"
                          ) from None
    except OSError as exc:
        raise ReplayError(f"{path}: cannot read: {exc.strerror or exc}") from None
    parsed: list[tuple[float, str, dict[str, Any], zenoh.KeyExpr]] = []
    warnings: list[str] = []
    skipped = 0

    def skip(why: str) -> None:
        nonlocal skipped
        skipped += 1
        if len(warnings) < _MAX_WARNINGS:
            warnings.append(why)

    decoder = msgspec.json.Decoder()
    for line_no, line in enumerate(data.splitlines(), 1):
        if not line.strip():
            continue
        try:
            rec = decoder.decode(line)
        except msgspec.DecodeError as exc:
            skip(f"line {line_no}: not JSON: {exc}")
            continue
        if not isinstance(rec, dict):
            skip(f"line {line_no}: not a JSON object")
            continue
        ev = _event(rec, line_no)
        if isinstance(ev, str):
            skip(ev)
            continue
        key = ev[2]["key"]
        if fleet is None:
            fleet = key.split("/")[1]
        if not key.startswith(f"{_FLEET_PREFIX}{fleet}/"):
            skip(f"line {line_no}: key {key} is not of fleet {fleet}")
            continue
        try:
            ke = zenoh.KeyExpr(key)
        except Exception:  # zenoh raises its own error type for a key that does not parse
            skip(f"line {line_no}: key {key!r} is not a key expression")
            continue
        parsed.append((*ev, ke))
    if not parsed:
        what = f"no sample of fleet {fleet}" if fleet else "no sample"
        raise ReplayError(f"{path}: {what} to replay ({skipped} line(s) skipped)")
    parsed.sort(key=lambda e: e[0])
    events = tuple(ReplayEvent(*ev) for ev in parsed)
    assert fleet is not None
    return Recording(path=path, fleet=fleet, events=events, skipped=skipped, warnings=tuple(warnings))
