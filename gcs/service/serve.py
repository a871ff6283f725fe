"""``gcs serve``: the networked ground station (docs/architecture.md, "The tick").

The I/O shell around :class:`gcs.core.station.GroundStation`: MAVLink links to the
vehicles (:mod:`gcs.service.links`), Zenoh in and out (:mod:`protocol.topics`), a
bring-up sequencer per vehicle (arm, take-off, offboard through the command
protocol), the 100 Hz loop, the decision and what follows it.

Setpoints are sent only when the loop has just produced them: if this process
hangs, the stream stops and each vehicle's own offboard-loss failsafe takes
over. They go out at ``rates.setpoint_hz`` (every tick at the default, which
equals the loop rate; fewer for a radio link). Each tick first sends what the
previous tick computed and then computes the setpoints for the next tick's
instant (telemetry and target carried forward one period): the send leaves at
the tick, not after a compute time that varies with the team and the machine's
load. The tick reads the vehicles' links itself (``LinkReader.poll``), so 50
vehicles' telemetry does not queue behind the GIL. The formation is solved in a
process of its own (``gcs.service.formation_worker``), so a long solve does not stall the
loop.

On a decision with ``on_decision = "land"`` the planners fly the team
back to where each vehicle hovered after take-off (keeping d1 and clear of
obstacles and of the target's path) and each lands there; on Ctrl-C or
SIGTERM every vehicle lands where it is before the process exits.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from gcs.config import DeploymentConfig
from gcs.core.planner import PlannerOutput
from gcs.core.station import GroundStation, StationStep
from gcs.rundir import tlog_name
from gcs.service.formation_worker import FormationWorker
from gcs.service.links import LinkConfig, VehicleLink, VehicleSnapshot, send_setpoints, start_links
from protocol.mavlink import SetpointBatch, mavlink
from protocol.session import open_session, safe_handler
from protocol.topics import CountBatch, TargetTrack, VehicleState, encode

__all__ = ["SendCadence", "ServeResult", "serve"]

log = logging.getLogger(__name__)

_TAKEOFF_TIMEOUT_S = 30.0
_OFFBOARD_TIMEOUT_S = 5.0
_LAND_TIMEOUT_S = 40.0
_RETURN_TIMEOUT_S = 60.0
_STREAM_BEFORE_OFFBOARD = 10  # setpoints streamed before asking for OFFBOARD, as PX4 requires a stream
# The loop thread shares the GIL with the Zenoh callbacks, the bring-up threads and
# the formation worker's pipe thread; at the default 5 ms a thread woken for the tick can wait that
# long for the GIL. A short interval bounds that wait (a switch happens only when a
# thread is waiting, so it costs little).
_SWITCH_INTERVAL_S = 0.0005


def _realtime_loop(priority: int) -> Callable[[], None]:
    """Put the calling thread under SCHED_FIFO at ``priority`` (``rates.loop_realtime_priority``).

    Returns what drops the thread back to its old policy (reset-on-fork stays set: clearing it
    would need privilege). 0 leaves the thread alone, and so does a thread already real-time
    (set from outside, e.g. ``chrt`` or systemd's CPUSchedulingPolicy=): it is not lowered. A
    refusal (no CAP_SYS_NICE and too low an RTPRIO limit, or no SCHED_FIFO on this platform) is
    logged and the thread keeps its policy. SCHED_RESET_ON_FORK keeps the policy from the
    threads the loop's thread starts afterwards (Zenoh's runtime, the link reader, bring-up and
    landing threads): only the loop's own thread jumps the run queue.
    """
    if priority == 0:
        return lambda: None
    key = f"rates.loop_realtime_priority = {priority}"
    if not hasattr(os, "sched_setscheduler") or not hasattr(os, "SCHED_RESET_ON_FORK"):
        log.warning("%s: SCHED_FIFO is not available on this platform; the loop runs at normal "
                    "priority", key)
        return lambda: None
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    if policy & ~os.SCHED_RESET_ON_FORK in (os.SCHED_FIFO, os.SCHED_RR):
        log.warning("%s: the loop's thread already runs real-time (policy %d, priority %d, set "
                    "outside gcs serve); left as it is", key, policy & ~os.SCHED_RESET_ON_FORK,
                    param.sched_priority)
        return lambda: None
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(priority))
    except OSError as exc:
        log.warning("%s: refused by the system (%s; it needs CAP_SYS_NICE or an RTPRIO limit of at "
                    "least %d: `ulimit -r`, systemd's LimitRTPRIO=); the loop runs at normal priority",
                    key, exc.strerror, priority)
        return lambda: None
    log.info("loop thread: SCHED_FIFO, priority %d", priority)

    def restore() -> None:
        try:
            os.sched_setscheduler(0, policy | os.SCHED_RESET_ON_FORK, param)
        except OSError as exc:
            log.warning("the loop's thread stays under SCHED_FIFO: dropping back was refused (%s)",
                        exc.strerror)

    return restore


@dataclass(frozen=True)
class ServeResult:
    """How ``gcs serve`` ended."""

    decision: str | None
    decided_at_s: float | None
    overruns: int
    ticks: int
    exit_code: int


class _Vehicle:
    """Per-vehicle bring-up state shared by its sequencer thread and the loop."""

    def __init__(self, link: VehicleLink, setpoint_hz: float) -> None:
        self.link = link
        # Time for the stream PX4 wants before OFFBOARD, with margin at low setpoint rates.
        self.stream_wait_s = max(2.0, 2.0 * _STREAM_BEFORE_OFFBOARD / setpoint_hz)
        self.sysid = link.cfg.sysid
        self.ready = threading.Event()    # hovering; the loop may stream setpoints
        self.active = threading.Event()   # in OFFBOARD under our setpoints: part of the team
        self.done = threading.Event()     # mission over for this vehicle: landing, never brought up again
        self.dropped = threading.Event()  # the loop saw it leave OFFBOARD or lose its link (or it is done)
        self.thread: threading.Thread | None = None


def _setpoint_batch(setpoints: dict[int, PlannerOutput]) -> SetpointBatch:
    """A tick's set-points, packed for the next tick to send."""
    outs = list(setpoints.values())
    return SetpointBatch(list(setpoints), np.array([o.pos_enu for o in outs]),
                         np.array([o.vel_enu for o in outs]), np.array([o.acc_enu for o in outs]),
                         np.array([o.yaw_enu for o in outs]), mavlink.MAV_COMP_ID_AUTOPILOT1)


class SendCadence:
    """Which loop ticks send setpoints, so that the stream averages ``setpoint_hz``.

    A tick sends if it falls within half a loop period of the next due time; each send
    moves that time on by 1/``setpoint_hz``. Behind by more (the first send, a stall) it
    restarts from the tick instead of sending a burst. At ``setpoint_hz == loop_hz``
    every tick sends.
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


def _wait(cond: Callable[[], bool], timeout_s: float, stop: threading.Event) -> bool:
    deadline = time.monotonic() + timeout_s
    while not stop.is_set():
        if cond():
            return True
        if time.monotonic() > deadline:
            return False
        stop.wait(0.05)
    return False


def _bring_up(v: _Vehicle, stop: threading.Event) -> None:
    """Arm, take off and hand over to offboard; again whenever the vehicle drops out."""
    link = v.link
    while not stop.is_set() and not v.done.is_set():
        if not link.wait_until(lambda s: s.link_up, 0.5):
            continue
        snap = link.snapshot()
        if snap.mode == "OFFBOARD" and snap.armed:
            v.ready.set()
        else:
            v.active.clear()
            v.ready.clear()
            if not _airborne(snap):
                if not snap.armed:
                    out = link.arm()
                    if not out.ok:
                        log.warning("vehicle %d: arm %s; retrying", v.sysid, out.name)
                        stop.wait(1.0)
                        continue
                out = link.takeoff()
                if not out.ok:
                    log.warning("vehicle %d: take-off %s; retrying", v.sysid, out.name)
                    stop.wait(1.0)
                    continue
                # The ACK comes before the mode changes: first see the take-off start, then end.
                if not _wait(lambda: link.snapshot().mode == "AUTO.TAKEOFF", 5.0, stop) or \
                        not _wait(lambda: link.snapshot().mode == "AUTO.LOITER", _TAKEOFF_TIMEOUT_S, stop):
                    log.warning("vehicle %d: did not reach the take-off altitude; retrying", v.sysid)
                    continue
            v.ready.set()
            sent = link.setpoints_sent
            if not _wait(lambda sent=sent: link.setpoints_sent >= sent + _STREAM_BEFORE_OFFBOARD,
                         v.stream_wait_s, stop):
                continue
            out = link.offboard()
            if not out.ok or not _wait(lambda: link.snapshot().mode == "OFFBOARD", _OFFBOARD_TIMEOUT_S, stop):
                if out.ok and not stop.is_set():
                    log.warning("vehicle %d: offboard accepted, but still in %s after %.0f s; retrying",
                                v.sysid, link.snapshot().mode, _OFFBOARD_TIMEOUT_S)
                elif not out.ok:
                    log.warning("vehicle %d: offboard %s; retrying", v.sysid, out.name)
                v.ready.clear()
                stop.wait(0.5)
                continue
        log.info("vehicle %d: in offboard, joining the formation", v.sysid)
        v.dropped.clear()
        v.active.set()
        # The loop reads every snapshot each tick and sets ``dropped``; polling here instead
        # would wake 50 threads 20 times a second, each taking the GIL from the loop. The
        # check once a second covers a loop that is not running.
        while not stop.is_set() and not v.done.is_set():
            s = link.snapshot()
            if s.mode != "OFFBOARD" or not s.link_up:
                break
            if v.dropped.wait(1.0):
                v.dropped.clear()
        if v.done.is_set():
            break
        if not stop.is_set():
            log.warning("vehicle %d: left offboard (%s); leaving the formation", v.sysid,
                        link.snapshot().mode)
        v.active.clear()
        v.ready.clear()


def _start(fn: Callable[[_Vehicle], None], v: _Vehicle) -> threading.Thread:
    v.done.set()  # before the thread runs, so the next tick does not start a second one
    t = threading.Thread(target=fn, args=(v,), name=f"{fn.__name__}-{v.sysid}", daemon=True)
    t.start()
    return t


def _airborne(s: VehicleSnapshot) -> bool:
    return s.armed and s.landed_state in ("in_air", "takeoff") and s.mode in ("AUTO.LOITER", "OFFBOARD")


def _land(v: _Vehicle) -> None:
    """LAND one vehicle (if reachable and armed) and wait for it to disarm; ends its mission."""
    v.done.set()
    v.dropped.set()
    v.active.clear()
    v.ready.clear()
    snap = v.link.snapshot()
    if not snap.link_up or not snap.armed:
        return
    out = v.link.land()
    log.info("vehicle %d: land %s", v.sysid, out.name)
    v.link.wait_until(lambda s: not s.armed or not s.link_up, _LAND_TIMEOUT_S)


def _land_all(vehicles: list[_Vehicle]) -> None:
    """Land every vehicle whose landing has not started yet, in parallel; wait for them to disarm."""
    threads = [threading.Thread(target=_land, args=(v,), daemon=True) for v in vehicles
               if not v.done.is_set()]
    for t in threads:
        t.start()
    for t in threads:
        t.join(_LAND_TIMEOUT_S + 5)


def _state_payload(t: float, snap: VehicleSnapshot, step: StationStep | None, active: bool) -> VehicleState:
    goal = step.goals.get(snap.sysid) if step else None
    return VehicleState(
        t=t, sysid=snap.sysid,
        pos_enu=snap.pos_enu or (0.0, 0.0, 0.0), vel_enu=snap.vel_enu or (0.0, 0.0, 0.0),
        yaw_enu=snap.yaw_enu or 0.0, armed=snap.armed, mode=snap.mode, link_up=snap.link_up,
        in_formation=bool(step and step.in_formation.get(snap.sysid, False)) and active,
        goal_enu=goal, phi=step.phi.get(snap.sysid) if step else None,
    )


def serve(cfg: DeploymentConfig, *, out_dir: Path | None = None,
          stop: threading.Event | None = None) -> ServeResult:
    """Run the ground station until it has decided (and landed, if so configured) or is stopped."""
    stop = stop or threading.Event()
    worker = FormationWorker()
    station = GroundStation(cfg.station, formation_worker=worker)
    keys = cfg.keys
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
    links = [VehicleLink(LinkConfig(
        sysid=v.sysid, endpoint=v.endpoint, link_loss_s=cfg.safety.link_loss_s,
        signing_key=cfg.signing_key, telemetry_hz=cfg.rates.telemetry_hz,
        tlog_path=out_dir / tlog_name(v.sysid) if out_dir is not None else None,
    )) for v in cfg.vehicles]
    vehicles = [_Vehicle(link, cfg.rates.setpoint_hz) for link in links]
    lock = threading.Lock()
    inbox: dict[str, Any] = {"track": None, "batches": []}

    def on_track(_key: str, track: TargetTrack) -> None:
        with lock:
            inbox["track"] = track

    def on_counts(_key: str, batch: CountBatch) -> None:
        with lock:
            inbox["batches"].append(batch)

    period = 1.0 / cfg.rates.loop_hz
    cadence = SendCadence(cfg.rates.setpoint_hz, period)
    ticks = overruns = 0
    decided_step: StationStep | None = None
    returning_since: float | None = None
    landers: list[threading.Thread] = []
    switch_interval = sys.getswitchinterval()
    sys.setswitchinterval(_SWITCH_INTERVAL_S)
    restore_priority = _realtime_loop(cfg.rates.loop_realtime_priority)
    try:
        with open_session(cfg.zenoh_session_config()) as session:
            token = session.liveliness().declare_token(keys.alive("gcs"))
            session.declare_subscriber(keys.target_track, safe_handler(TargetTrack, on_track))
            session.declare_subscriber(keys.counts("*"), safe_handler(CountBatch, on_counts))
            pub_state = {v.sysid: session.declare_publisher(keys.state(v.sysid)) for v in vehicles}
            pub_formation = session.declare_publisher(keys.formation)
            pub_detection = session.declare_publisher(keys.detection,
                                                      congestion_control=zenoh.CongestionControl.BLOCK)
            reader = start_links(links)
            for v in vehicles:
                v.thread = threading.Thread(target=_bring_up, args=(v, stop), name=f"bringup-{v.sysid}",
                                            daemon=True)
                v.thread.start()
            next_tick = time.monotonic()
            last_report = last_tick = next_tick
            busy: list[float] = []
            pending: SetpointBatch | None = None
            unsendable: set[int] = set()
            observed: dict[int, float] = {}
            while not stop.is_set():
                now_wall = time.time()
                tick_start = time.monotonic()
                if pending is not None and cadence.due(tick_start):
                    sending = {v.sysid: v.link for v in vehicles if not v.done.is_set()}
                    refused = send_setpoints(pending, sending)
                    for sysid in set(refused) - unsendable:
                        log.error("vehicle %d: the station's set-point is not finite; sending it none "
                                  "(its offboard failsafe acts if this lasts)", sysid)
                    unsendable = set(refused)
                pending = None
                # The planners integrate over the time that really passed, overruns included.
                dt = min(max(tick_start - last_tick, 0.2 * period), 10 * period)
                last_tick = tick_start
                with lock:
                    track, batches = inbox["track"], inbox["batches"]
                    inbox["batches"] = []
                if reader is not None:
                    reader.poll()
                snaps = {v.sysid: v.link.snapshot() for v in vehicles}
                if track is not None:
                    station.observe_target(track)
                for sysid, s in snaps.items():
                    # Each position once: telemetry comes at half the loop rate or less.
                    if s.pos_enu is not None and s.vel_enu is not None and s.pos_time_s is not None \
                            and s.pos_time_s != observed.get(sysid):
                        observed[sysid] = s.pos_time_s
                        station.observe_vehicle(sysid, now_wall - (time.monotonic() - s.pos_time_s),
                                                s.pos_enu, s.vel_enu)
                for b in batches:
                    if b.sysid in snaps:
                        station.add_counts(b)
                streaming = [v.sysid for v in vehicles
                             if v.ready.is_set() and not v.done.is_set() and snaps[v.sysid].link_up]
                active = [v.sysid for v in vehicles
                          if v.active.is_set() and not v.done.is_set() and snaps[v.sysid].link_up]
                for v in vehicles:
                    s = snaps[v.sysid]
                    if v.active.is_set() and (s.mode != "OFFBOARD" or not s.link_up):
                        v.dropped.set()
                step = station.step(now_wall + period, dt, streaming, active)
                if step.setpoints:
                    pending = _setpoint_batch(step.setpoints)
                # Each vehicle's state at 10 Hz, a share of the fleet per tick (50 at once were a
                # 1.5 ms bump every tenth tick); the formation and the detection at 10 Hz.
                every = max(1, int(cfg.rates.loop_hz / 10))
                for k, v in enumerate(vehicles):
                    if k % every == ticks % every:
                        s = snaps[v.sysid]
                        pub_state[v.sysid].put(encode(_state_payload(now_wall, s, step, v.sysid in active)))
                if ticks % every == 0:
                    if step.formation is not None:
                        pub_formation.put(encode(step.formation))
                    pub_detection.put(encode(step.detection))
                ticks += 1
                if step.detection.decision != "pending" and decided_step is None:
                    decided_step = step
                    d = step.detection
                    log.warning("DECISION: %s at %.1f s (statistic %.3f vs threshold %.3f; "
                                "PFA <= %.2e, PMD <= %.2e)", d.decision, d.decided_at_s or d.elapsed_s,
                                d.statistic, d.threshold, d.pfa_bound, d.pmd_bound)
                    pub_detection.put(encode(d))
                    if cfg.on_decision == "land":
                        log.info("returning home to land")
                        station.return_home()
                        returning_since = time.monotonic()
                        for v in vehicles:
                            if v.sysid not in step.team:
                                landers.append(_start(_land, v))
                if returning_since is not None:
                    for v in vehicles:
                        if v.sysid in step.at_home and not v.done.is_set():
                            landers.append(_start(_land, v))
                    if all(v.done.is_set() for v in vehicles):
                        break
                    if time.monotonic() - returning_since > _RETURN_TIMEOUT_S:
                        log.warning("not every vehicle got home in %.0f s: landing where they are",
                                    _RETURN_TIMEOUT_S)
                        break
                now = time.monotonic()
                busy.append(now - tick_start)
                if now - last_report > 5.0:
                    b = sorted(busy)
                    log.info("loop: %d ticks, %d overruns, tick compute p50 %.1f ms p99 %.1f ms, team %s",
                             ticks, overruns, 1e3 * b[len(b) // 2], 1e3 * b[int(len(b) * 0.99)], active)
                    busy.clear()
                    last_report = now
                next_tick += period
                delay = next_tick - time.monotonic()
                if delay < 0:
                    # Late: count it and start the next tick now, without a backlog of
                    # catch-up ticks (the planners integrate the real elapsed time).
                    overruns += 1
                    next_tick = time.monotonic()
                else:
                    stop.wait(delay)
            stop.set()
            _land_all(vehicles)
            for t in landers:
                t.join(_LAND_TIMEOUT_S + 5)
            for sysid, s in {v.sysid: v.link.snapshot() for v in vehicles}.items():
                pub_state[sysid].put(encode(_state_payload(time.time(), s, decided_step, False)))
            token.undeclare()
    finally:
        stop.set()
        sys.setswitchinterval(switch_interval)
        restore_priority()
        worker.close()
        for v in vehicles:
            if v.thread is not None:
                v.thread.join(2.0)
        for link in links:
            link.close()
    log.info("loop ended: %d ticks, %d overruns", ticks, overruns)
    det = decided_step.detection if decided_step else None
    return ServeResult(det.decision if det else None, det.decided_at_s if det else None, overruns, ticks, 0)


def install_signal_handlers(stop: threading.Event) -> None:
    """SIGINT and SIGTERM end the loop (the vehicles then land)."""
    def handler(signum: int, _frame: object) -> None:
        log.warning("signal %d: stopping, landing every vehicle", signum)
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
