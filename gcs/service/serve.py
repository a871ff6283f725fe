"""``gcs serve``: the networked ground station (docs/architecture.md, "The tick").

The composition root around :class:`gcs.service.loop.ServeLoop`: ``serve`` builds
the real collaborators -- MAVLink links to the vehicles (:mod:`gcs.service.links`),
their bring-up and landing sequences (:mod:`gcs.service.bringup`), the Zenoh
session in and out (:mod:`protocol.topics`), the formation worker process
(:mod:`gcs.service.formation_worker`, so a long solve does not stall the loop)
and :class:`gcs.core.station.GroundStation` -- puts the loop's thread under the
configured scheduling, and runs the loop until it has decided (and landed, if so
configured) or is stopped. On Ctrl-C or SIGTERM (``install_signal_handlers``)
every vehicle lands where it is before the process exits.

Zenoh's transport events go to the ``Inbox`` too: losing the router is
logged as a WARNING at once and told to the station by the next tick, as is its
return; no router within ``_ROUTER_GRACE_S`` of the start is warned of as well.

On exit, before the links close, every link's counters are logged as one ``link-stats {json}``
line (``link_report``): what it received, by reason (``gcs.service.links.LinkStats``), the
frames it sent and the datagrams the kernel dropped on its socket, as ``sitl-sim`` logs its own;
and every shared endpoint's as one ``endpoint-stats {json}`` line (``endpoint_report``: strangers
by address and by sysid, its pins, the shared socket's kernel drops).

With a run directory the detection window's state is kept in it
(``gcs.rundir.LRT_STATE``, ``gcs.service.loop.StateFile``): a ``gcs serve`` started
again on the same directory resumes the window it finds there, if it is for the
same fleet and team and has not passed its deadline, and otherwise starts the LRT
from zero, saying why. The bring-up sequencers take over the vehicles still flying.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
import threading
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

from gcs.config import DeploymentConfig, VehicleConfig
from gcs.core.station import GroundStation
from gcs.rundir import LRT_STATE, tlog_name
from gcs.service.bringup import Fleet
from gcs.service.formation_worker import FormationWorker
from gcs.service.links import LinkConfig, VehicleLink, endpoint_report, open_links, start_links
from gcs.service.loop import SYSTEM_CLOCK, Clock, Inbox, ServeLoop, ServeResult, StateFile, ZenohPublisher
from protocol.session import open_session, safe_handler
from protocol.topics import CountBatch, TargetTrack

__all__ = ["install_signal_handlers", "link_report", "serve"]

log = logging.getLogger(__name__)

# The loop thread shares the GIL with the Zenoh callbacks, the bring-up threads and
# the formation worker's pipe thread; at the default 5 ms a thread woken for the tick can wait that
# long for the GIL. A short interval bounds that wait (a switch happens only when a
# thread is waiting, so it costs little).
_SWITCH_INTERVAL_S = 0.0005
# How long gcs serve waits for a router before warning that it has none: longer than a router
# on loopback or a LAN takes to answer, short against the minutes of a mission.
_ROUTER_GRACE_S = 2.0
def link_report(link: VehicleLink) -> dict[str, Any]:
    """One flat dict of a link's counters: what ``gcs serve`` logs as ``link-stats`` at exit.

    ``sysid``, ``endpoint``, ``peer`` (``host:port`` a ``udpin`` link answers, or None), every
    ``LinkStats`` counter (received, by reason), ``dropped`` (their sum of drops by the framer),
    ``link_losses``, ``setpoints_sent``, ``sent`` (frames handed to the socket, set-points and
    commands: pymavlink's ``total_packets_sent``) and ``kernel_drops`` (datagrams the kernel
    dropped unread on the link's socket, Linux ``SO_MEMINFO``; None elsewhere or on a stream
    link; on a shared endpoint, the shared socket's) and ``shared`` (whether the link is on a
    shared endpoint, whose own counters are in ``endpoint-stats``). Read it before the link
    closes: its socket's counters go with it.
    """
    st = link.stats()
    peer = link.peer
    out: dict[str, Any] = {"sysid": link.cfg.sysid, "endpoint": link.cfg.endpoint,
                           "peer": None if peer is None else f"{peer[0]}:{peer[1]}"}
    out.update(asdict(st))
    out["dropped"] = st.dropped
    out["link_losses"] = link.snapshot().link_losses
    out["setpoints_sent"] = link.setpoints_sent
    out["sent"] = link.frames_sent
    out["kernel_drops"] = link.kernel_drops()
    out["shared"] = link.shared is not None
    return out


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


def _link_config(cfg: DeploymentConfig, vehicle: VehicleConfig, out_dir: Path | None) -> LinkConfig:
    """The link to one of ``cfg``'s vehicles; its tlog goes to ``out_dir`` (None: no tlog).

    A vehicle on a shared endpoint signs on the link id of its sysid: one stream per vehicle,
    whichever vehicle the router hands a frame to (``gcs.service.links.SharedEndpoint``).
    """
    shared = vehicle.endpoint_key in {v.endpoint_key for v in cfg.vehicles if v is not vehicle}
    return LinkConfig(sysid=vehicle.sysid, endpoint=vehicle.endpoint, link_loss_s=cfg.safety.link_loss_s,
                      signing_key=cfg.signing_key, link_id=vehicle.sysid if shared else 0,
                      telemetry_hz=cfg.rates.telemetry_hz,
                      tlog_path=out_dir / tlog_name(vehicle.sysid) if out_dir is not None else None,
                      clock_sync=cfg.links.clock_sync == "mavlink")


def serve(cfg: DeploymentConfig, *, out_dir: Path | None = None, stop: threading.Event | None = None,
          link_factory: Callable[..., VehicleLink] = VehicleLink,
          clock: Clock = SYSTEM_CLOCK) -> ServeResult:
    """Run the ground station until it has decided (and landed, if so configured) or is stopped.

    Parameters
    ----------
    cfg : DeploymentConfig
        The deployment.
    out_dir : Path or None
        Where each vehicle's tlog and the detection window's state are written (created if
        missing); a window found there is resumed. None records and persists nothing.
    stop : threading.Event or None
        Set to end the loop (the vehicles then land); set when ``serve`` returns.
    link_factory : callable
        Opens a vehicle's link from its configuration, ``link_factory(link_config)``, or
        ``link_factory(link_config, shared=endpoint)`` for a vehicle on a shared endpoint
        (``gcs.service.links.open_links``); its telemetry must be stamped on
        ``clock.monotonic`` and its clock offset given against ``clock.wall``.
    clock : Clock
        The loop's time sources.
    """
    stop = stop or threading.Event()
    worker = FormationWorker()
    station = GroundStation(cfg.station, formation_worker=worker)
    keys = cfg.keys
    state_file = None
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        state_file = StateFile(out_dir / LRT_STATE, cfg.fleet)
        state_file.resume(station, clock.wall())
    else:
        log.info("no run directory (--out): the detection window is not persisted, and a restarted gcs "
                 "serve would start the LRT from zero")
    links = open_links([_link_config(cfg, v, out_dir) for v in cfg.vehicles], link_factory)
    fleet = Fleet(links, cfg.rates.setpoint_hz)
    switch_interval = sys.getswitchinterval()
    sys.setswitchinterval(_SWITCH_INTERVAL_S)
    restore_priority = _realtime_loop(cfg.rates.loop_realtime_priority)
    inbox = Inbox()
    # A client's session opens only once it has a router: the warning cannot wait for it.
    grace = threading.Timer(_ROUTER_GRACE_S, inbox.router_grace_over,
                            (_ROUTER_GRACE_S, ", ".join(cfg.zenoh.endpoints)))
    grace.daemon = True
    grace.start()
    try:
        with open_session(cfg.zenoh_session_config()) as session:
            # With history, the router already connected counts as connecting now.
            events = session.info.declare_transport_events_listener(inbox.on_transport, history=True)
            try:
                token = session.liveliness().declare_token(keys.alive("gcs"))
                session.declare_subscriber(keys.target_track, safe_handler(TargetTrack, inbox.on_track))
                session.declare_subscriber(keys.counts("*"), safe_handler(CountBatch, inbox.on_counts))
                publisher = ZenohPublisher(session, keys, cfg.sysids)
                loop = ServeLoop(fleet, station, publisher, inbox, rates=cfg.rates,
                                 on_decision=cfg.on_decision, reader=start_links(links), clock=clock,
                                 state_file=state_file, clock_sync=cfg.links.clock_sync)
                result = loop.run(stop)
                token.undeclare()
            finally:
                # Closing the session closes the router's transport: no loss to warn of.
                events.undeclare()
    finally:
        grace.cancel()
        stop.set()
        sys.setswitchinterval(switch_interval)
        restore_priority()
        worker.close()
        if state_file is not None:
            state_file.close()
        fleet.join(2.0)
        for shared in {id(link.shared): link.shared for link in links if link.shared is not None}.values():
            log.info("endpoint-stats %s", json.dumps(endpoint_report(shared)))
        for link in links:
            try:
                log.info("link-stats %s", json.dumps(link_report(link)))
            except Exception:  # a report must not keep the other links open
                log.exception("vehicle %d: no link-stats", link.cfg.sysid)
            link.close()
    log.info("loop ended: %d ticks, %d overruns", result.ticks, result.overruns)
    return result


def install_signal_handlers(stop: threading.Event) -> None:
    """SIGINT and SIGTERM end the loop (the vehicles then land)."""
    def handler(signum: int, _frame: object) -> None:
        log.warning("signal %d: stopping, landing every vehicle", signum)
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
