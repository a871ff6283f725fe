"""The ``gcs serve`` loop: one tick is send, read, observe, step, publish, decide.

docs/architecture.md, "The tick". ``ServeLoop.tick`` runs the six phases in this
order, each a method:

``_send``
    the setpoints the previous tick computed for this instant, at
    ``rates.setpoint_hz`` (``SendCadence``). Sending first makes a setpoint leave
    at the tick, not after a compute time that varies with the team and the
    machine's load; sending only what a tick has just produced means that if this
    process hangs the stream stops and each vehicle's own offboard-loss failsafe
    takes over.
``_read``
    what Zenoh delivered (``Inbox``: the newest target track, the count
    batches from a bounded queue per vehicle, whether the session has its
    router) and the vehicles' links, drained on the loop's own thread
    (``LinkReader.poll``) so that a fleet's telemetry does not queue behind the
    GIL; a snapshot of each vehicle.
``_observe``
    the data link's state when it changed (router lost or back), the new
    positions, the track and the batches into the station, each batch of a known
    vehicle first mapped from that vehicle's clock to the station's (below); which
    vehicles stream and which fly in the team (``Fleet``), and team members seen
    out of offboard to their bring-up sequencers.
``_step``
    ``GroundStation.step`` for the next tick's instant (telemetry and target
    carried forward one period).
``_publish``
    each vehicle's state, the formation and the detection on Zenoh, at 10 Hz.
``_decide``
    the decision: logged and published at once; with ``on_decision = "land"`` the
    planners fly the team back to where each vehicle hovered after take-off (keeping
    d1, clear of obstacles and of the target's path) and each lands there
    (``Fleet.land``); ``"hold"`` keeps the formation until the loop is stopped.

Vehicle clocks: with ``clock_sync = "mavlink"`` (``[links]``) a count batch of vehicle K is
stamped on K's clock, so ``_observe`` maps it by the offset K's link estimates
(``VehicleSnapshot.clock_offset_s``) through a ``gcs.core.timesync.BatchMapper``: ``t -
offset``, adjacent batches kept exactly adjacent, and batches held in order while K has no
estimate yet (at start, after a take-over, after K's clocks jumped), released once it has one.
Batches of sysids the fleet does not know go to the station unchanged, which refuses them. The
first estimate of each vehicle is logged; a vehicle heard for ``_CLOCK_WAIT_S`` without one is
warned of once (its batches are being held). With ``"none"`` the stamps are taken as they are.

After the six phases, with a ``StateFile`` (``gcs serve --out``), the open detection
window's state goes to the run directory about once a second and at once at the decision,
so that a restarted ``gcs serve`` resumes the same test (``StateFile.resume``).

The collaborators are passed in: the ``Fleet`` over its links and their
``LinkReader``, the ``GroundStation``, the ``ZenohPublisher``, the ``Inbox`` the
Zenoh subscribers and transport events fill, and the ``Clock``. ``gcs.service.serve.serve`` builds
the real ones; a test can build a loop of its own and call ``tick`` itself.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Collection, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import msgspec
import numpy as np
import zenoh

from gcs.config import RatesConfig
from gcs.core.planner import PlannerOutput
from gcs.core.station import BATCH_HZ, RATE_BURST, RATE_HEADROOM, GroundStation, StationState, StationStep
from gcs.core.timesync import BatchMapper
from gcs.service.bringup import Fleet
from gcs.service.links import LinkReader, VehicleSnapshot, reported_failure, send_setpoints
from protocol.mavlink import SetpointBatch, mavlink
from protocol.topics import CountBatch, Detection, FleetKeys, Formation, TargetTrack, VehicleState, encode

__all__ = [
    "COUNTS_QUEUE_PER_KEY", "SYSTEM_CLOCK", "Clock", "Inbox", "SendCadence", "ServeLoop", "ServeResult",
    "StateFile", "Tick", "ZenohPublisher",
]

log = logging.getLogger(__name__)

_RETURN_TIMEOUT_S = 60.0
_PUBLISH_HZ = 10.0
_REPORT_PERIOD_S = 5.0
_DROP_LOG_PERIOD_S = 5.0
_SAVE_PERIOD_S = 1.0  # the detection window's state: what a kill -9 may lose of it
_CLOCK_WAIT_S = 5.0  # a vehicle heard this long (s) without a clock offset is warned of

COUNTS_QUEUE_PER_KEY = 64
"""The most count batches the ``Inbox`` holds for one key (one vehicle) until the ticks take them.

A vehicle's batches come at 10 Hz and a tick takes them every 10 ms, so a queue holds one
at a time; a tick stalled for a second leaves ten in each (the bound is per key, so a
hundred vehicles need no more). The bound is six times that, room for the burst a sender's
link releases at once after a hiccup on top of a stall, yet a flood on one key holds no more
than this many batches of memory.
"""
# The most batches of one key the tick hands the station per second: ten times a vehicle's
# rate, so the backlog of a stall drains within a tenth of the stall, while a flood on one key
# takes a tenth of what the station folds (``gcs.core.station``, 10 a tick at 100 Hz) and the
# other keys' batches are not queued behind it there.
_COUNTS_TAKE_HZ = 100.0


@dataclass(frozen=True)
class Clock:
    """The loop's two time sources.

    Attributes
    ----------
    monotonic : callable
        Seconds on a monotonic clock: the tick's pacing, and the links' clock (their
        ``VehicleSnapshot.pos_time_s`` must be on it).
    wall : callable
        Seconds since the Unix epoch: the station's time, on the clock of the Zenoh
        payloads (target tracks, count batches) it joins with the telemetry.
    """

    monotonic: Callable[[], float] = time.monotonic
    wall: Callable[[], float] = time.time


SYSTEM_CLOCK = Clock()
"""``time.monotonic`` and ``time.time``: the clocks ``gcs serve`` runs on."""


@dataclass(frozen=True)
class ServeResult:
    """How ``gcs serve`` ended.

    Attributes
    ----------
    decision : str or None
        The detection's decision (``protocol.topics.Detection.decision``), None if the
        loop was stopped before deciding.
    decided_at_s : float or None
        When it was decided, s since the detection window opened.
    overruns : int
        Ticks that ended after the next one was due.
    ticks : int
        Ticks run.
    exit_code : int
        The process's exit status.
    """

    decision: str | None
    decided_at_s: float | None
    overruns: int
    ticks: int
    exit_code: int


@dataclass(frozen=True)
class Tick:
    """What one tick did.

    Attributes
    ----------
    t_s : float
        Its instant on ``Clock.monotonic``, s: read once, first, and used by every phase.
    step : StationStep
        What the station computed; its setpoints go out at the start of the next tick.
    active : tuple of int
        The team as the tick saw it: vehicles in OFFBOARD under our setpoints, link up.
    ended : bool
        The decision's sequence is over (every vehicle landing after the return home,
        or the return timed out): the loop stops.
    """

    t_s: float
    step: StationStep
    active: tuple[int, ...]
    ended: bool


@dataclass(frozen=True)
class _Reading:
    """What a tick read: each vehicle's snapshot by sysid, what Zenoh delivered, the router's state."""

    snaps: dict[int, VehicleSnapshot]
    track: TargetTrack | None
    batches: list[CountBatch]
    router_up: bool | None


class SendCadence:
    """Which loop ticks send setpoints, so that the stream averages ``setpoint_hz``.

    A tick sends if it falls within half a loop period of the next due time; each send
    moves that time on by 1/``setpoint_hz``. Behind by more (the first send, a stall) it
    restarts from the tick instead of sending a burst. At ``setpoint_hz == loop_hz``
    every tick sends.

    Parameters
    ----------
    setpoint_hz : float
        The stream's rate, Hz.
    loop_period_s : float
        The loop's period, s.
    """

    def __init__(self, setpoint_hz: float, loop_period_s: float) -> None:
        self._interval = 1.0 / setpoint_hz
        self._half = 0.5 * loop_period_s
        self._due = -float("inf")

    def due(self, t: float) -> bool:
        """True if the tick at ``t`` (monotonic s) sends; then the next due time moves on."""
        if t < self._due - self._half:
            return False
        self._due += self._interval
        if self._due <= t - self._half:
            self._due = t + self._interval
        return True


class Inbox:
    """What Zenoh delivered for the next tick: the target track, the count batches, the router's state.

    ``on_track`` and ``on_counts`` are subscriber callbacks (``protocol.session.safe_handler``'s
    ``on_payload``) and ``on_transport`` a transport-events listener's, all called on Zenoh's
    threads; ``router_grace_over`` is called on a timer's, ``take`` on the tick's.

    Only the newest track is kept. Count batches wait in a queue per key (one per vehicle's
    ``vehicle/<sysid>/counts``) of at most ``queue_per_key``; a batch that finds its key's
    queue full is dropped and counted for that key (``dropped``), with a rate-limited
    WARNING. ``take`` hands out at most ``per_key`` batches of each key, so a
    sender flooding one key fills that key's queue only, and neither loses nor holds up the
    other keys' batches, here or in the station's queue behind.

    The data link is up while the session has a router. Losing the last one is logged as a
    WARNING at once, one coming back as INFO, and ``take`` tells the tick which state the
    station should know.

    Parameters
    ----------
    queue_per_key : int
        The most count batches one key holds until the ticks take them.
    """

    def __init__(self, queue_per_key: int = COUNTS_QUEUE_PER_KEY) -> None:
        self._lock = threading.Lock()
        self._queue_per_key = queue_per_key
        self._track: TargetTrack | None = None
        # Each batch with its arrival number: ``take`` hands out several keys' in arrival order.
        self._batches: dict[str, deque[tuple[int, CountBatch]]] = {}
        self._arrivals = 0
        self._dropped: dict[str, int] = {}
        self._next_drop_log = -math.inf
        self._routers: set[str] = set()
        self._router_up: bool | None = None
        self._down_since: float | None = None
        self._closed = False

    def close(self) -> None:
        """Take no more batches: the mission is over (the landing that follows takes seconds)."""
        with self._lock:
            self._closed = True
            self._batches.clear()

    @property
    def dropped(self) -> dict[str, int]:
        """Count batches dropped so far, by key (a key that dropped none is absent)."""
        with self._lock:
            return dict(self._dropped)

    @property
    def router_up(self) -> bool | None:
        """Whether the session has a router: None until one connects or ``router_grace_over``."""
        with self._lock:
            return self._router_up

    def on_track(self, _key: str, track: TargetTrack) -> None:
        """A target track sample; only the newest one is kept."""
        with self._lock:
            self._track = track

    def on_counts(self, key: str, batch: CountBatch) -> None:
        """A detector's count batch on ``key``: queued, or dropped and counted if that key's queue is full."""
        with self._lock:
            if self._closed:
                return
            queue = self._batches.setdefault(key, deque())
            if len(queue) < self._queue_per_key:
                self._arrivals += 1
                queue.append((self._arrivals, batch))
                return
            self._dropped[key] = on_key = self._dropped.get(key, 0) + 1
            now = time.monotonic()
            if now < self._next_drop_log:
                return
            self._next_drop_log = now + _DROP_LOG_PERIOD_S
            total = sum(self._dropped.values())
        log.warning("Zenoh inbox: %s floods count batches faster than the loop takes them: its queue of %d "
                    "is full and the newest are dropped (%d on it so far, %d on every key; logged at most "
                    "every %.0f s)", key, self._queue_per_key, on_key, total, _DROP_LOG_PERIOD_S)

    def on_transport(self, event: zenoh.TransportEvent) -> None:
        """A transport of the session opened or closed (``SessionInfo.declare_transport_events_listener``).

        Only routers count; the state changes when the first one opens or the last one closes.
        """
        try:
            transport = event.transport
            if transport.whatami != zenoh.WhatAmI.ROUTER:
                return
            zid, opened = str(transport.zid), event.kind == zenoh.SampleKind.PUT
            now = time.monotonic()
            with self._lock:
                if not opened and zid not in self._routers:
                    return
                was = self._router_up
                if opened:
                    self._routers.add(zid)
                else:
                    self._routers.discard(zid)
                up = self._router_up = bool(self._routers)
                down_s = None if self._down_since is None else now - self._down_since
                if up:
                    self._down_since = None
                elif was:
                    self._down_since = now
        except Exception:
            # Never into Zenoh's thread; the next event sets the state again.
            log.exception("Zenoh transport event %r", event)
            return
        if up and not was:
            if down_s is None:
                log.info("Zenoh router connected (router %s)", zid)
            else:
                log.info("Zenoh router back after %.1f s without one: count batches and target track "
                         "come again (router %s)", down_s, zid)
        elif was and not up:
            log.warning("Zenoh router lost: no count batches or target track until it is back; the team "
                        "keeps its last formation around the target's last known position or holds "
                        "(safety.on_data_loss), keeping d1 and d2, and the station is told that its data "
                        "link is down (router %s)", zid)

    def router_grace_over(self, grace_s: float, where: str) -> None:
        """``grace_s`` after the session was asked for a router at ``where``: warn if none came."""
        with self._lock:
            if self._router_up is not None:
                return
            self._router_up = False
            self._down_since = time.monotonic() - grace_s
        log.warning("no Zenoh router at %s after %.0f s: no count batches or target track until one "
                    "answers; gcs serve keeps waiting for it", where, grace_s)

    def take(self, per_key: int) -> tuple[TargetTrack | None, list[CountBatch], bool | None]:
        """What the tick takes: the newest track, batches in arrival order, the router's state.

        Parameters
        ----------
        per_key : int
            The most batches taken of one key; the rest wait for the next take.

        Returns
        -------
        track : TargetTrack or None
            The newest track since the last take, None if none came.
        batches : list of CountBatch
            Up to ``per_key`` of each key's oldest batches.
        router_up : bool or None
            As the ``router_up`` property.
        """
        taken: list[tuple[int, CountBatch]] = []
        with self._lock:
            track, self._track = self._track, None
            for key, queue in list(self._batches.items()):
                taken.extend(queue.popleft() for _ in range(min(per_key, len(queue))))
                if not queue:
                    del self._batches[key]
            router_up = self._router_up
        taken.sort(key=lambda arrival: arrival[0])
        return track, [b for _, b in taken], router_up


class ZenohPublisher:
    """The loop's outputs on a Zenoh session, under the fleet's keys (``protocol.topics.FleetKeys``).

    Parameters
    ----------
    session : zenoh.Session
        An open session; the publishers live as long as it does.
    keys : FleetKeys
        The fleet's key expressions.
    sysids : iterable of int
        The vehicles whose state is published.
    """

    def __init__(self, session: zenoh.Session, keys: FleetKeys, sysids: Iterable[int]) -> None:
        # application/json: a REST-plugin client (gcs dashboard, zenohd) gets the payload decoded.
        json_enc = zenoh.Encoding.APPLICATION_JSON
        self._state = {s: session.declare_publisher(keys.state(s), encoding=json_enc) for s in sysids}
        self._formation = session.declare_publisher(keys.formation, encoding=json_enc)
        # The decision is in a detection: it waits out congestion instead of being dropped.
        self._detection = session.declare_publisher(keys.detection, encoding=json_enc,
                                                    congestion_control=zenoh.CongestionControl.BLOCK)

    def state(self, state: VehicleState) -> None:
        """Publish a vehicle's state under its ``vehicle/<sysid>/state``."""
        self._state[state.sysid].put(encode(state))

    def formation(self, formation: Formation) -> None:
        """Publish the team's formation."""
        self._formation.put(encode(formation))

    def detection(self, detection: Detection) -> None:
        """Publish the detection (waiting out congestion)."""
        self._detection.put(encode(detection))


class _SavedWindow(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The state file's content: format version, the fleet it is for and the station's window."""

    v: Literal[1]
    fleet: Annotated[str, msgspec.Meta(max_length=256)]  # a Zenoh key chunk; bounded for the log
    station: StationState


class StateFile:
    """The detection window's state in a run directory: written while the loop runs, resumed at start.

    ``save`` hands a state to a thread of this file's own, which encodes it, writes it to a
    temporary file beside ``path``, syncs it and renames it over ``path`` (``os.replace``): the
    loop never waits for the disk, and a reader (a restarted ``gcs serve``) finds either the
    last complete state or the one before, never half of one.

    Parameters
    ----------
    path : Path
        The state file (``gcs.rundir.LRT_STATE`` in the run directory).
    fleet : str
        The deployment's fleet: a state file of another fleet is not resumed.
    """

    def __init__(self, path: Path, fleet: str) -> None:
        self.path = path
        self._fleet = fleet
        self._cond = threading.Condition()
        self._pending: StationState | None = None
        self._closed = False
        self._failed = False
        self._thread = threading.Thread(target=self._run, name="lrt-state", daemon=True)
        self._thread.start()

    def resume(self, station: GroundStation, t: float) -> bool:
        """Resume ``station``'s detection window from the file at time ``t`` (s, Unix), if it fits.

        Logs which it did: resumed (statistic, batches, time left), or the LRT starts from zero
        and why (no file, unreadable, another fleet or team, expired). Whatever the file holds,
        this never raises: it is decoded into its type, checked, and refused with a warning.

        Parameters
        ----------
        station : GroundStation
            A station that has not opened a window yet.
        t : float
            Now, s on the station's (Unix) clock.

        Returns
        -------
        bool
            True if the window was resumed.
        """
        cfg = station.cfg
        # The most batches a window of this team can hold (the station's rate check), at a
        # generous size each: a file beyond it is not read into memory.
        limit = 65536 + 512 * len(cfg.sysids) * (RATE_HEADROOM * BATCH_HZ * (cfg.detection.deadline_s + 1.0)
                                                 + RATE_BURST)
        try:
            size = self.path.stat().st_size
        except FileNotFoundError:
            log.info("no %s: the LRT starts from zero", self.path)
            return False
        except OSError as exc:
            log.warning("%s refused (unreadable: %s): the LRT starts from zero", self.path, exc)
            return False
        try:
            if size > limit:
                raise ValueError(f"{size} bytes, more than a window of this team can hold")
            saved = msgspec.json.decode(self.path.read_bytes(), type=_SavedWindow)
            if saved.fleet != self._fleet:
                raise ValueError(f"for another fleet ({saved.fleet!r}, not {self._fleet!r})")
            status = station.resume(saved.station, t)
        except (OSError, msgspec.DecodeError, UnicodeDecodeError) as exc:
            log.warning("%s refused (unreadable: %s): the LRT starts from zero", self.path, exc)
            return False
        except Exception as exc:
            # Anything a file can make the checks raise (ValueError with the reason, or worse)
            # means the same: this window cannot be continued, and the mission must not crash.
            log.warning("%s refused (%s): the LRT starts from zero", self.path, exc)
            return False
        decided = "" if status.decision == "pending" else f"; decided {status.decision} already"
        log.info("resuming the detection window from %s: statistic %.3f after %d batches, %.1f s left%s",
                 self.path, status.statistic, status.batches, max(0.0, status.deadline_s - status.elapsed_s),
                 decided)
        return True

    def save(self, state: StationState) -> None:
        """Write ``state`` soon (on this file's thread); a newer one replaces one not written yet."""
        with self._cond:
            self._pending = state
            self._cond.notify()

    def close(self, timeout_s: float = 5.0) -> None:
        """Write the last state handed in, then end the thread (waiting up to ``timeout_s``, s)."""
        with self._cond:
            self._closed = True
            self._cond.notify()
        self._thread.join(timeout_s)

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._pending is None and not self._closed:
                    self._cond.wait()
                state, self._pending = self._pending, None
            if state is None:
                return
            try:
                self._write(state)
            except OSError as exc:
                if not self._failed:
                    log.warning("cannot write %s (%s): a restart would start the LRT from zero", self.path,
                                exc)
                self._failed = True
            else:
                if self._failed:
                    log.info("%s written again", self.path)
                self._failed = False

    def _write(self, state: StationState) -> None:
        data = msgspec.json.encode(_SavedWindow(v=1, fleet=self._fleet, station=state))
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            # On disk before the rename, so that a power cut leaves the old state, not an empty file.
            os.fsync(f.fileno())
        os.replace(tmp, self.path)


class ServeLoop:
    """The ground station's loop over its collaborators (see the module docstring).

    Parameters
    ----------
    fleet : Fleet
        The vehicles, their links and sequencers; ``run`` starts the sequencers.
    station : GroundStation
        The loop body.
    publisher : ZenohPublisher
        Where the state, formation and detection go.
    inbox : Inbox
        Where the target track and the count batches come from.
    rates : RatesConfig
        ``loop_hz`` and ``setpoint_hz``, Hz.
    on_decision : {"hold", "land"}
        What the team does once decided: hold the formation until stopped, or fly home and land.
    reader : LinkReader or None
        The reader of the fleet's UDP links, polled every tick (None when no link is UDP: each
        reads on a thread of its own).
    clock : Clock
        Time sources; the links must stamp their telemetry on ``clock.monotonic`` and give their
        clock offsets against ``clock.wall``.
    state_file : StateFile or None
        Where the detection window's state is persisted; None: nowhere.
    clock_sync : {"mavlink", "none"}
        ``"mavlink"``: count batches are mapped from their vehicle's clock by its link's offset
        estimate, and held until there is one; ``"none"``: taken as stamped (``[links]``).
    """

    def __init__(self, fleet: Fleet, station: GroundStation, publisher: ZenohPublisher, inbox: Inbox, *,
                 rates: RatesConfig, on_decision: Literal["hold", "land"], reader: LinkReader | None = None,
                 clock: Clock = SYSTEM_CLOCK, state_file: StateFile | None = None,
                 clock_sync: Literal["mavlink", "none"] = "mavlink") -> None:
        self._fleet = fleet
        self._station = station
        self._publisher = publisher
        self._inbox = inbox
        self._reader = reader
        self._clock = clock
        self._on_decision = on_decision
        self._period = 1.0 / rates.loop_hz
        self._cadence = SendCadence(rates.setpoint_hz, self._period)
        self._publish_every = max(1, int(rates.loop_hz / _PUBLISH_HZ))
        self._take_per_key = max(1, math.ceil(_COUNTS_TAKE_HZ / rates.loop_hz))
        # What the station was last told of its data link; it starts up.
        self._data_link_up = True
        self._pending: SetpointBatch | None = None
        self._sent_at: dict[int, float] = {}  # when each vehicle last got a set-point, monotonic s
        self._unsendable: set[int] = set()
        self._observed: dict[int, float] = {}
        self._last_tick = clock.monotonic()
        self._decided: StationStep | None = None
        self._returning_since: float | None = None
        self._ticks = 0
        self._overruns = 0
        self._state_file = state_file
        self._next_save = -math.inf
        self._saved_decision = False
        self._mapper = BatchMapper() if clock_sync == "mavlink" else None
        # Vehicles whose clock offset was never known, and since when each was heard.
        self._clock_unknown = set(fleet.links)
        self._heard_at: dict[int, float] = {}
        self._clock_warned: set[int] = set()

    def run(self, stop: threading.Event) -> ServeResult:
        """Bring the fleet up and tick at ``loop_hz`` until the decision's sequence ends or ``stop``.

        Then ``stop`` is set, every vehicle lands where it is, and each vehicle's last state
        is published.
        """
        self._fleet.start(stop)
        next_tick = last_report = self._clock.monotonic()
        busy: list[float] = []
        while not stop.is_set():
            tick = self.tick()
            if tick.ended:
                break
            now = self._clock.monotonic()
            busy.append(now - tick.t_s)
            if now - last_report > _REPORT_PERIOD_S:
                b = sorted(busy)
                router = {True: "up", False: "DOWN", None: "awaited"}[self._inbox.router_up]
                log.info("loop: %d ticks, %d overruns, tick compute p50 %.1f ms p99 %.1f ms, team %s, "
                         "Zenoh router %s, count batches dropped %d",
                         self._ticks, self._overruns, 1e3 * b[len(b) // 2], 1e3 * b[int(len(b) * 0.99)],
                         list(tick.active), router, sum(self._inbox.dropped.values()))
                busy.clear()
                last_report = now
            next_tick += self._period
            delay = next_tick - self._clock.monotonic()
            if delay < 0:
                # Late: count it and start the next tick now, without a backlog of
                # catch-up ticks (the planners integrate the real elapsed time).
                self._overruns += 1
                next_tick = self._clock.monotonic()
            else:
                stop.wait(delay)
        stop.set()
        self._inbox.close()
        self._fleet.land_all()
        wall = self._clock.wall()
        for link in self._fleet.links.values():
            self._publisher.state(_state_payload(wall, link.snapshot(), self._decided, False))
        det = self._decided.detection if self._decided else None
        return ServeResult(det.decision if det else None, det.decided_at_s if det else None,
                           self._overruns, self._ticks, 0)

    def tick(self) -> Tick:
        """One tick: send, read, observe, step, publish, decide.

        The clock is read once, first: every phase works with that instant (``Tick.t_s``).
        """
        now, wall = self._clock.monotonic(), self._clock.wall()
        self._send(now)
        reading = self._read()
        streaming, active = self._observe(now, wall, reading)
        step = self._step(now, wall, streaming, active)
        self._publish(now, wall, reading.snaps, step, active)
        ended = self._decide(now, step)
        self._persist(now)
        self._ticks += 1
        return Tick(now, step, tuple(active), ended)

    # ------------------------------------------------------------------ the phases

    def _send(self, now_s: float) -> None:
        """Send the setpoints the previous tick computed for this instant, if the cadence is due."""
        pending, self._pending = self._pending, None
        if pending is None or not self._cadence.due(now_s):
            return
        links = self._fleet.in_mission()
        refused = send_setpoints(pending, links)
        for sysid in pending.target_systems:
            if sysid in links and sysid not in refused:
                self._sent_at[sysid] = now_s
        for sysid in set(refused) - self._unsendable:
            log.error("vehicle %d: the station's set-point is not finite; sending it none "
                      "(its offboard failsafe acts if this lasts)", sysid)
        self._unsendable = set(refused)

    def _read(self) -> _Reading:
        """Take what Zenoh delivered, drain the links, snapshot every vehicle."""
        track, batches, router_up = self._inbox.take(self._take_per_key)
        if self._reader is not None:
            self._reader.poll()
        return _Reading({sysid: link.snapshot() for sysid, link in self._fleet.links.items()}, track, batches,
                        router_up)

    def _observe(self, now_s: float, wall_s: float, reading: _Reading) -> tuple[list[int], list[int]]:
        """Feed the station what was read; the vehicles streaming and those active (the team)."""
        snaps = reading.snaps
        # The data link first: batches of the tick the router came back in are its first data.
        if reading.router_up is not None and reading.router_up != self._data_link_up:
            self._data_link_up = reading.router_up
            self._station.data_link(reading.router_up, wall_s)
        if reading.track is not None:
            self._station.observe_target(reading.track)
        for sysid, s in snaps.items():
            # Each position once: telemetry comes at half the loop rate or less.
            if s.pos_enu is not None and s.vel_enu is not None and s.pos_time_s is not None \
                    and s.pos_time_s != self._observed.get(sysid):
                self._observed[sysid] = s.pos_time_s
                # On the station's (wall) clock: as old as it is on the links' clock.
                self._station.observe_vehicle(sysid, wall_s - (now_s - s.pos_time_s), s.pos_enu, s.vel_enu)
        self._add_counts(now_s, snaps, reading.batches)
        self._fleet.notice(snaps)
        return self._fleet.streaming(snaps), self._fleet.active(snaps)

    def _add_counts(self, now_s: float, snaps: Mapping[int, VehicleSnapshot],
                    batches: list[CountBatch]) -> None:
        """Every batch into the station, on its clock: mapped, or held until its vehicle's offset is known."""
        if self._mapper is None:
            for b in batches:
                self._station.add_counts(b)
            return
        if self._clock_unknown:
            self._watch_clocks(now_s, snaps)
        # Strangers' batches pass the mapper unchanged: the station refuses and counts them.
        offsets = {sysid: s.clock_offset_s for sysid, s in snaps.items()}
        for b in self._mapper.map(batches, offsets):
            self._station.add_counts(b)

    def _watch_clocks(self, now_s: float, snaps: Mapping[int, VehicleSnapshot]) -> None:
        """Log each vehicle's first clock offset; warn once of one heard for long without any."""
        for sysid in list(self._clock_unknown):
            s = snaps.get(sysid)
            if s is None or not s.discovered:
                continue
            off = s.clock_offset_s
            if off is not None:
                self._clock_unknown.discard(sysid)
                log.info("sysid %d: clock offset %+.3f s (vehicle %s the station)", sysid, off,
                         "ahead of" if off >= 0 else "behind")
                continue
            heard = self._heard_at.setdefault(sysid, now_s)
            if now_s - heard >= _CLOCK_WAIT_S and sysid not in self._clock_warned:
                self._clock_warned.add(sysid)
                held = self._mapper.held(sysid) if self._mapper is not None else 0
                log.warning("sysid %d: heard for %.0f s and no clock offset yet (no TIMESYNC answer or no "
                            "SYSTEM_TIME): its count batches are held (%d now) until there is one; if its "
                            "clock is the station's already, set links.clock_sync = \"none\"", sysid,
                            _CLOCK_WAIT_S, held)

    def _step(self, now_s: float, wall_s: float, streaming: list[int], active: list[int]) -> StationStep:
        """The station's tick for the next tick's instant; its setpoints wait for the next ``_send``."""
        # The planners integrate over the time that really passed, overruns included.
        dt = min(max(now_s - self._last_tick, 0.2 * self._period), 10 * self._period)
        self._last_tick = now_s
        step = self._station.step(wall_s + self._period, dt, streaming, active)
        if step.setpoints:
            self._pending = _setpoint_batch(step.setpoints)
        return step

    def _publish(self, now_s: float, wall_s: float, snaps: Mapping[int, VehicleSnapshot], step: StationStep,
                 active: Collection[int]) -> None:
        """Each vehicle's state, the formation and the detection, each at ``_PUBLISH_HZ``."""
        # The states go a share of the fleet per tick, so that no tick carries them all.
        phase = self._ticks % self._publish_every
        for k, (sysid, s) in enumerate(snaps.items()):
            if k % self._publish_every == phase:
                sent = self._sent_at.get(sysid)
                self._publisher.state(_state_payload(wall_s, s, step, sysid in active,
                                                     None if sent is None else now_s - sent))
        if phase == 0:
            if step.formation is not None:
                self._publisher.formation(step.formation)
            self._publisher.detection(step.detection)

    def _decide(self, now_s: float, step: StationStep) -> bool:
        """Act on the decision; True once its sequence is over and the loop should end."""
        if step.detection.decision != "pending" and self._decided is None:
            self._decided = step
            d = step.detection
            threshold = "none (not enough information)" if d.threshold is None else f"{d.threshold:.4g}"
            log.warning("DECISION: %s at %.1f s (statistic %.3f vs threshold %s; PFA <= %.2g, PMD <= %.2g)%s",
                        d.decision, d.decided_at_s or d.elapsed_s, d.statistic, threshold, d.pfa_bound,
                        d.pmd_bound, f": {d.reason}" if d.decision == "inconclusive" and d.reason else "")
            self._publisher.detection(d)
            if self._on_decision == "land":
                log.info("returning home to land")
                self._station.return_home()
                self._returning_since = now_s
                self._fleet.land([s for s in self._fleet.links if s not in step.team])
        if self._returning_since is None:
            return False
        self._fleet.land(step.at_home)
        if self._fleet.all_landing():
            return True
        if now_s - self._returning_since > _RETURN_TIMEOUT_S:
            log.warning("not every vehicle got home in %.0f s: landing where they are", _RETURN_TIMEOUT_S)
            return True
        return False


    def _persist(self, now_s: float) -> None:
        """Hand the window's state to the state file every ``_SAVE_PERIOD_S`` and at once at the decision."""
        if self._state_file is None:
            return
        decided = self._decided is not None and not self._saved_decision
        if now_s < self._next_save and not decided:
            return
        state = self._station.export_state()
        if state is None:
            return
        self._state_file.save(state)
        self._next_save = now_s + _SAVE_PERIOD_S
        self._saved_decision = self._decided is not None


def _setpoint_batch(setpoints: dict[int, PlannerOutput]) -> SetpointBatch:
    """A tick's set-points, packed for the next tick to send."""
    outs = list(setpoints.values())
    return SetpointBatch(list(setpoints), np.array([o.pos_enu for o in outs]),
                         np.array([o.vel_enu for o in outs]), np.array([o.acc_enu for o in outs]),
                         np.array([o.yaw_enu for o in outs]), mavlink.MAV_COMP_ID_AUTOPILOT1)


def _state_payload(t: float, snap: VehicleSnapshot, step: StationStep | None, active: bool,
                   setpoint_age_s: float | None = None) -> VehicleState:
    goal = step.goals.get(snap.sysid) if step else None
    return VehicleState(
        t=t, sysid=snap.sysid,
        pos_enu=snap.pos_enu or (0.0, 0.0, 0.0), vel_enu=snap.vel_enu or (0.0, 0.0, 0.0),
        yaw_enu=snap.yaw_enu or 0.0, armed=snap.armed, mode=snap.mode, link_up=snap.link_up,
        in_formation=bool(step and step.in_formation.get(snap.sysid, False)) and active,
        goal_enu=goal, phi=step.phi.get(snap.sysid) if step else None,
        setpoint_age_s=None if setpoint_age_s is None else round(setpoint_age_s, 3),
        failure=reported_failure(snap),
    )
