"""Record a run: every Zenoh sample of a fleet into ``zenoh.jsonl``, MAVLink into tlogs.

One line per sample, appended and flushed as it arrives (``t`` is the
recorder's receive time, Unix seconds, the clock the tlogs use)::

    {"t": 1765700000.12, "key": "radswarm/default/formation", "payload": {...}}
    {"t": 1765700000.13, "key": "radswarm/default/alive/gcs", "alive": true}
    {"t": 1765700000.14, "key": "radswarm/default/detection", "raw": "{brok", "error": "..."}
    {"t": 1765700000.15, "key": "radswarm/default/formation", "deleted": true}

``payload`` is the JSON object exactly as it arrived (unknown fields kept).
Payloads on the keys of ``protocol.topics`` are checked against their schema;
one that does not decode, is not a JSON object or is not UTF-8 is recorded as
``raw`` text (undecodable bytes replaced) with the reason in ``error``, so
nothing is lost and nothing raises into Zenoh's thread. Liveliness tokens
under ``radswarm/<fleet>/alive/*`` are recorded as they appear (including
those already alive when the recorder starts) and disappear.

``TlogWriter`` writes a vehicle's ``vehicle-<sysid>.tlog`` in pymavlink's
format (8-byte big-endian Unix µs, then the raw packet as received, signature
included). It exists because pymavlink 2.4.50's ``setup_logfile`` writes
nothing on UDP links: ``mavudp.recv_msg`` bypasses the logging in
``mavfile.recv_msg``. A link calls ``write(msg)`` for every message it parses.
"""

from __future__ import annotations

import logging
import math
import os
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import msgspec
import zenoh

from gcs.rundir import ZENOH_LOG
from protocol.topics import DecodeError, FleetKeys, decode, payload_kind

__all__ = ["Recorder", "RecorderStats", "TlogWriter"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RecorderStats:
    """Counters of a recorder: lines written per sort, and lines that could not be written."""

    samples: int = 0
    malformed: int = 0
    liveliness: int = 0
    deleted: int = 0
    write_failures: int = 0


class Recorder:
    """Append every sample of ``radswarm/<fleet>/**`` and its liveliness tokens to ``out_dir/zenoh.jsonl``.

    Parameters
    ----------
    session : zenoh.Session
        An open session (the caller owns it and closes it after the recorder).
    fleet : str
        Fleet name, the key chunk after ``radswarm/``.
    out_dir : str or Path
        Run directory; created if missing. An existing ``zenoh.jsonl`` is appended to.
    clock : callable, optional
        Receive-time source, Unix seconds (default ``time.time``, as the tlogs).

    Use as a context manager, or call ``close()``. Callbacks that arrive after
    ``close()`` are dropped (the file is closed), never raised.
    """

    def __init__(self, session: zenoh.Session, fleet: str, out_dir: str | Path, *,
                 clock: Callable[[], float] = time.time) -> None:
        self._keys = FleetKeys(fleet)
        self._clock = clock
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        self.path = out / ZENOH_LOG
        self._lock = threading.Lock()
        self._counts = {"samples": 0, "malformed": 0, "liveliness": 0, "deleted": 0, "write_failures": 0}
        self._file: Any = open(self.path, "ab")  # noqa: SIM115 - closed in close(), lives across callbacks
        self._subs: list[Any] = []
        try:
            self._subs.append(session.declare_subscriber(self._keys.everything, self._on_sample))
            self._subs.append(session.liveliness().declare_subscriber(
                self._keys.alive("*"), self._on_liveliness, history=True))
        except Exception:
            self.close()
            raise

    # ------------------------------------------------------------------ lifecycle

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        """Undeclare the subscribers and close the file (idempotent)."""
        subs, self._subs = self._subs, []
        for sub in subs:
            try:
                sub.undeclare()
            except Exception as exc:  # the session may already be closed
                log.debug("undeclaring a recorder subscriber: %s", exc)
        with self._lock:
            if self._file is not None:
                self._file.close()
                self._file = None

    @property
    def closed(self) -> bool:
        """True once the file is closed (``close``)."""
        return self._file is None

    @property
    def stats(self) -> RecorderStats:
        """A copy of the counters so far: lines written per sort, and write failures."""
        with self._lock:
            return RecorderStats(**self._counts)

    # ------------------------------------------------------------------ callbacks

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            t = self._clock()
            key = str(sample.key_expr)
            if sample.kind == zenoh.SampleKind.DELETE:
                self._write({"t": t, "key": key, "deleted": True}, "deleted")
                return
            record = self._payload_record(t, key, sample.payload.to_bytes())
            self._write(record, "malformed" if "error" in record else "samples")
        except Exception:
            log.exception("recorder dropped a sample")
            self._count("write_failures")

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        try:
            alive = sample.kind == zenoh.SampleKind.PUT
            self._write({"t": self._clock(), "key": str(sample.key_expr), "alive": alive}, "liveliness")
        except Exception:
            log.exception("recorder dropped a liveliness change")
            self._count("write_failures")

    def _payload_record(self, t: float, key: str, data: bytes) -> dict[str, Any]:
        def malformed(reason: str) -> dict[str, Any]:
            return {"t": t, "key": key, "raw": data.decode("utf-8", "replace"), "error": reason}

        try:
            obj = msgspec.json.decode(data)
        except msgspec.DecodeError as exc:
            return malformed(f"not JSON: {exc}")
        if not isinstance(obj, dict):
            return malformed(f"payload is a JSON {type(obj).__name__}, expected an object")
        kind = payload_kind(key, self._keys.fleet)
        if kind is not None:
            checked = decode(data, kind)
            if isinstance(checked, DecodeError):
                return malformed(str(checked))
        return {"t": t, "key": key, "payload": obj}

    def _write(self, record: dict[str, Any], counter: str) -> None:
        line = msgspec.json.encode(record) + b"\n"
        with self._lock:
            if self._file is None:
                return
            try:
                self._file.write(line)
                self._file.flush()
            except OSError as exc:
                self._counts["write_failures"] += 1
                if self._counts["write_failures"] == 1:
                    log.error("cannot write %s: %s (further failures are only counted)", self.path, exc)
                return
            self._counts[counter] += 1

    def _count(self, counter: str) -> None:
        with self._lock:
            self._counts[counter] += 1


# --------------------------------------------------------------------------- tlogs


class TlogWriter:
    """Append received MAVLink messages to a pymavlink tlog, thread-safely; never raises from ``write``.

    Parameters
    ----------
    path : str or Path
        The tlog file, appended to: a restarted ``gcs serve`` on the same run directory keeps
        the first run's records before its own (a tlog is a plain sequence of stamped frames).
    clock : callable, optional
        Receive-time source, Unix seconds (default ``time.time``, as pymavlink and the recorder).

    Each record is ``struct.pack(">Q", usec & ~3)`` followed by ``msg.get_msgbuf()``,
    exactly what pymavlink writes (the two low bits carry a link number, 0 here)
    and what ``mavutil.mavlink_connection(path)`` and MAVExplorer read.
    ``BAD_DATA`` pseudo-messages are skipped, as pymavlink does. The file is
    flushed at most every ``flush_interval_s`` (and on ``close``), so a killed
    process loses at most that much of the end of the log.
    """

    def __init__(self, path: str | os.PathLike[str], *, clock: Callable[[], float] = time.time,
                 flush_interval_s: float = 0.25) -> None:
        self.path = Path(path)
        self._clock = clock
        self._flush_interval_s = flush_interval_s
        self._last_flush = -math.inf
        self._lock = threading.Lock()
        self._file: Any = open(self.path, "ab")  # noqa: SIM115 - closed in close(), used across threads
        self.messages = 0
        self.write_failures = 0

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def write(self, msg: Any) -> None:
        """Record one parsed message (a pymavlink ``MAVLink_message``) at the current receive time."""
        try:
            if msg.get_type() == "BAD_DATA":
                return
            now = self._clock()
            record = struct.pack(">Q", int(now * 1e6) & ~3) + bytes(msg.get_msgbuf())
        except Exception:
            log.exception("tlog %s: cannot serialise a message", self.path)
            self.write_failures += 1
            return
        with self._lock:
            if self._file is None:
                return
            try:
                self._file.write(record)
                if now - self._last_flush >= self._flush_interval_s:
                    self._file.flush()
                    self._last_flush = now
            except OSError as exc:
                self.write_failures += 1
                if self.write_failures == 1:
                    log.error("cannot write %s: %s (further failures are only counted)", self.path, exc)
                return
            self.messages += 1

    def close(self) -> None:
        """Close the file (idempotent); later writes are dropped."""
        with self._lock:
            if self._file is not None:
                self._file.close()
                self._file = None
