"""The networked SITL: ``LockstepSim`` paced by the wall clock behind PX4-like MAVLink links.

One process runs N vehicles: the lockstep simulation, one ``Autopilot`` per
vehicle and two UDP links per vehicle, as PX4 SITL (vehicle *i*, sysid
``first_sysid + i``, sends its offboard-API link to ``host:base_port + i`` and
its GCS link to ``host:gcs_port``; each link pins the ground station that speaks
to it and answers no one else, ``sitl_sim.endpoint``).
Detector counts (``radswarm/<fleet>/vehicle/<sysid>/counts``, 10 Hz, ``t0``/``t1``
in Unix seconds of the vehicle's clock) and the target track (``radswarm/<fleet>/target/track``,
``track_hz``) go out on Zenoh through ``protocol.topics``.

Real time: simulated time follows ``time.monotonic()``. The loop steps the
simulation in ``1/loop_hz`` increments. When it falls behind (a stall of the
process: garbage collection, a busy machine) it steps the missed time, at most
``max_catchup_steps`` steps per pass with the links served in between, so the
detectors keep counting through the hiccup and the count batches stay contiguous
in Unix time, as a real detector's would. Only a backlog beyond ``max_backlog_s``
is dropped (the clock jumps; counted in ``NodeStats.overruns`` and
``dropped_sim_s`` and logged), so a process that cannot keep up never spirals.
Vehicle time (``time_boot_ms``, failsafe timers) is simulated time.

Clocks: every vehicle's Unix clock is the simulated time plus one offset, the host's
Unix time when the loop started plus ``NodeConfig.clock_offset_s`` (a vehicle whose
clock is off by that much; ``sitl-sim --clock-offset``), moved by any dropped backlog.
The count batches' ``t0``/``t1`` and SYSTEM_TIME's ``time_unix_usec`` are on it, and
each ``Autopilot`` is told it (``Autopilot.set_unix_offset``) whenever it changes.
The target track (``TargetTrack.t``) is the external tracking system's, so it stays on
the host's clock without ``clock_offset_s``.

Injected failures (``sitl_sim.autopilot.failures``): a vehicle's ``TickOutput.rotor_effectiveness``
goes to ``LockstepSim.set_rotor_effectiveness`` whenever it changes, and its ``link_loss``
decides, datagram by datagram and each way, what a failed link loses (a seeded stream per
vehicle, from ``seed`` and the sysid). An INJECT_FAILURE of the MAVLink signal and its answer
always get through (``passes_link_failure``): they stand for PX4's console.

Real time comes before the links: each tick the node reads at most
``recv_budget`` datagrams in all and ``link_budget`` from any one link (shared
fairly among the links that have data), so a flood costs a bounded share of the
tick and the physics step always runs. A link that used its whole budget is not
polled again until the next tick (counted in ``NodeStats.throttled``); what it
leaves waits in its socket, and once the socket's buffer is full the kernel
drops the rest (``LinkStats.kernel_drops``), at no cost to this process.

The Zenoh session is a peer that connects to the given endpoints (the fleet's
router): it opens without the router and joins it when it comes up. Samples
published while no router is reachable are lost on the wire; their sequence
numbers let subscribers see the gap. Each vehicle speaks as node ``vehicle-<sysid>``
and the target's tracker as ``tracker`` (liveliness ``alive/<node>``). With
``zenoh_credentials`` (a directory of ``gcs certs`` files) each of them opens its own
session over mutual TLS with its own certificate, so the router's access control
lets a vehicle publish only its own counts, as on a field network where every
vehicle is its own host; without, one plain session speaks for all of them.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import selectors
import time
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from protocol.mavlink import SigningKey, mavlink
from protocol.session import TlsFiles, open_session, session_config
from protocol.topics import FleetKeys, encode
from protocol.world import Scenario
from sitl_sim.autopilot import (
    Autopilot,
    AutopilotConfig,
    passes_link_failure,
)
from sitl_sim.endpoint import PEER_LOSS_S, LinkStats, MavEndpoint
from sitl_sim.fleet import AutopilotFleet, apply_setpoints
from sitl_sim.lockstep import Contact, DetectorModel, LockstepSim, SimConfig

__all__ = ["MAX_CLOCK_OFFSET_S", "NodeConfig", "NodeStats", "SitlNode"]

log = logging.getLogger(__name__)

MAX_CLOCK_OFFSET_S = 1e6
"""The largest ``NodeConfig.clock_offset_s`` either way, s (11.6 days: any real clock error)."""

_SEVERITY_LOG = {
    mavlink.MAV_SEVERITY_EMERGENCY: logging.CRITICAL, mavlink.MAV_SEVERITY_ALERT: logging.CRITICAL,
    mavlink.MAV_SEVERITY_CRITICAL: logging.ERROR, mavlink.MAV_SEVERITY_ERROR: logging.ERROR,
    mavlink.MAV_SEVERITY_WARNING: logging.WARNING, mavlink.MAV_SEVERITY_NOTICE: logging.INFO,
    mavlink.MAV_SEVERITY_INFO: logging.INFO, mavlink.MAV_SEVERITY_DEBUG: logging.DEBUG,
}


@dataclass(frozen=True)
class NodeConfig:
    """Everything ``sitl-sim`` needs to run a fleet (ports as PX4 SITL by default).

    ``zenoh_connect``: Zenoh endpoints to connect to; empty: no Zenoh at all.
    ``zenoh_credentials``: a directory with ``ca.pem`` and ``<node>.pem``/``<node>.key`` for the
    nodes ``vehicle-<sysid>`` and ``tracker`` (``gcs certs``): mutual TLS, a session per node.
    ``bind_host``: local address the links bind (their ports are ephemeral).
    ``detector``: the detectors and source of eq. (1) (``hot`` overrides its ``hot``).
    ``target_epoch``: Unix time (s) at which the target started its path; processes given the
    same epoch simulate the same target. None: when this process starts.
    ``recv_budget``/``link_budget``: datagrams read per tick by the whole node / from one link
    (see the module docstring). ``peer_loss_s``: silence of a link's pinned ground station after
    which another may pin it (``MavEndpoint``). ``clock_offset_s``: how far (s) every vehicle's
    Unix clock runs ahead of the host's (negative: behind), at most ``MAX_CLOCK_OFFSET_S`` either
    way; the target track stays on the host's clock (see the module docstring).
    """

    n_vehicles: int
    scenario: Scenario
    first_sysid: int = 1
    host: str = "127.0.0.1"
    base_port: int = 14540
    gcs_port: int = 14550
    bind_host: str = "0.0.0.0"
    signing_key: SigningKey | None = None
    fleet: str = "default"
    hot: bool = True
    detector: DetectorModel = field(default_factory=DetectorModel)
    seed: int = 0
    zenoh_connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    zenoh_credentials: Path | None = None
    target_epoch: float | None = None
    loop_hz: float = 100.0
    track_hz: float = 25.0
    max_catchup_steps: int = 10
    max_backlog_s: float = 1.0
    recv_budget: int = 256
    link_budget: int = 128
    peer_loss_s: float = PEER_LOSS_S
    clock_offset_s: float = 0.0

    def __post_init__(self) -> None:
        if self.n_vehicles < 1:
            raise ValueError(f"n_vehicles = {self.n_vehicles}: need at least one vehicle")
        last = self.first_sysid + self.n_vehicles - 1
        if self.first_sysid < 1 or last > 254:
            raise ValueError(f"sysids {self.first_sysid}..{last} must lie in 1..254")
        lo, hi = self.offboard_port(0), self.offboard_port(self.n_vehicles - 1)
        if lo < 1 or hi > 65535:
            raise ValueError(f"offboard ports {lo}..{hi} leave 1..65535 (base_port {self.base_port})")
        if not 1 <= self.gcs_port <= 65535:
            raise ValueError(f"gcs_port {self.gcs_port} outside 1..65535")
        if not (math.isfinite(self.loop_hz) and self.loop_hz > 0 and self.track_hz > 0):
            raise ValueError("loop_hz and track_hz must be positive")
        if not (math.isfinite(self.max_backlog_s) and self.max_backlog_s >= 0):
            raise ValueError(f"max_backlog_s = {self.max_backlog_s}: must be finite and >= 0")
        if self.max_catchup_steps < 1:
            raise ValueError(f"max_catchup_steps = {self.max_catchup_steps}: must be >= 1")
        if self.recv_budget < 1 or self.link_budget < 1:
            raise ValueError(f"recv_budget = {self.recv_budget}, link_budget = {self.link_budget}: "
                             "must be >= 1")
        if not (math.isfinite(self.peer_loss_s) and self.peer_loss_s > 0):
            raise ValueError(f"peer_loss_s = {self.peer_loss_s}: must be finite and > 0")
        if not (math.isfinite(self.clock_offset_s) and abs(self.clock_offset_s) <= MAX_CLOCK_OFFSET_S):
            raise ValueError(f"clock_offset_s = {self.clock_offset_s}: must be finite and within "
                             f"+-{MAX_CLOCK_OFFSET_S:g} s")
        FleetKeys(self.fleet)

    def offboard_port(self, k: int) -> int:
        """Remote port of vehicle ``k``'s offboard link: base_port + (sysid - 1), as PX4's 14540 + i."""
        return self.base_port + self.first_sysid - 1 + k


@dataclass
class NodeStats:
    """Counters of a running node.

    ``max_lag_s``: the largest backlog of simulated behind wall time seen, s (caught up when
    at most ``NodeConfig.max_backlog_s``); ``overruns``/``dropped_sim_s``: backlogs beyond that,
    dropped. ``throttled``: times a link used its whole read budget of a tick.
    """

    loops: int = 0
    steps: int = 0
    max_lag_s: float = 0.0
    overruns: int = 0
    dropped_sim_s: float = 0.0
    throttled: int = 0
    received: int = 0
    count_batches: int = 0
    tracks: int = 0
    contacts: int = 0
    publish_errors: int = 0
    links: dict[str, LinkStats] = field(default_factory=dict)

    def link_report(self) -> list[dict[str, Any]]:
        """One flat dict of counters per link (with the signing counters when signing is on)."""
        out = []
        for name, st in self.links.items():
            d: dict[str, Any] = {"name": name}
            d.update({k: v for k, v in vars(st).items() if k != "signing"})
            d["dropped"] = st.dropped
            if st.signing is not None:
                sg = st.signing
                d.update(accepted_signed=sg.accepted_signed, accepted_unsigned=sg.accepted_unsigned,
                         rejected_unsigned=sg.rejected_unsigned,
                         rejected_bad_signature=sg.rejected_bad_signature, rejected_replay=sg.rejected_replay)
            out.append(d)
        return out


class SitlNode:
    """The networked runner (see the module docstring). Use as a context manager, then ``run``."""

    def __init__(self, cfg: NodeConfig) -> None:
        self.cfg = cfg
        self.stats = NodeStats()
        target_t0 = 0.0 if cfg.target_epoch is None else max(0.0, time.time() - cfg.target_epoch)
        self.sim = LockstepSim(SimConfig(
            n_vehicles=cfg.n_vehicles, scenario=cfg.scenario, first_sysid=cfg.first_sysid, seed=cfg.seed,
            detector=dataclasses.replace(cfg.detector, hot=cfg.hot), target_t0_s=target_t0))
        self._dt = round(self.sim.cfg.physics_hz / cfg.loop_hz) / self.sim.cfg.physics_hz
        self.autopilots = [
            Autopilot(AutopilotConfig.from_scenario(cfg.scenario, int(sid), self.sim.spawns_enu[k]))
            for k, sid in enumerate(self.sim.sysids)
        ]
        self._keys = FleetKeys(cfg.fleet)
        self._stack = ExitStack()
        self._links: list[tuple[MavEndpoint, MavEndpoint]] = []
        self._sel = selectors.DefaultSelector()
        self._budget: list[int] = []       # reads left this tick, per link (selector key data[1])
        self._tick_left = cfg.recv_budget  # reads left this tick, the whole node
        self._parked: list[selectors.SelectorKey] = []
        self._zenoh: Any = None
        self._pub_counts: dict[int, Any] = {}
        self._pub_track: Any = None
        self._tokens: list[Any] = []
        self.fleet = AutopilotFleet(self.sim, self.autopilots)
        # One seeded stream per vehicle decides which datagrams an intermittent link loses.
        self._link_rng = [np.random.default_rng([cfg.seed, int(sid)]) for sid in self.sim.sysids]
        self._unix_offset = 0.0
        self._next_track = 0.0
        self._opened = False

    # ------------------------------------------------------------------ lifecycle

    def __enter__(self) -> SitlNode:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def open(self) -> None:
        """Bind every link and open the Zenoh session (``ValueError``/``OSError`` if a link cannot)."""
        cfg = self.cfg
        try:
            for k, sid in enumerate(self.sim.sysids):
                off = MavEndpoint(f"sysid {sid} offboard", (cfg.bind_host, 0),
                                  (cfg.host, cfg.offboard_port(k)), int(sid), key=cfg.signing_key, link_id=0,
                                  peer_loss_s=cfg.peer_loss_s)
                self._stack.callback(off.close)
                gcs = MavEndpoint(f"sysid {sid} gcs", (cfg.bind_host, 0), (cfg.host, cfg.gcs_port), int(sid),
                                  key=cfg.signing_key, link_id=1, peer_loss_s=cfg.peer_loss_s)
                self._stack.callback(gcs.close)
                self._links.append((off, gcs))
                for ep in (off, gcs):
                    self.stats.links[ep.name] = ep.stats
                    self._sel.register(ep, selectors.EVENT_READ, (k, len(self._budget)))
                    self._budget.append(cfg.link_budget)
            self._stack.callback(self._sel.close)
            if cfg.zenoh_connect:
                self._zenoh = self._session("tracker")
                self._stack.callback(self._undeclare)
                for sid in self.sim.sysids:
                    node = f"vehicle-{int(sid)}"
                    session = self._zenoh if cfg.zenoh_credentials is None else self._session(node)
                    self._pub_counts[int(sid)] = session.declare_publisher(
                        self._keys.counts(int(sid)), encoding="application/json")
                    self._tokens.append(session.liveliness().declare_token(self._keys.alive(node)))
                self._pub_track = self._zenoh.declare_publisher(
                    self._keys.target_track, encoding="application/json")
                self._tokens.append(self._zenoh.liveliness().declare_token(self._keys.alive("tracker")))
        except BaseException:
            self._stack.close()
            raise
        self._opened = True

    def _session(self, node: str) -> Any:
        """A Zenoh session of this process speaking as ``node`` (its own certificate, if any)."""
        creds = self.cfg.zenoh_credentials
        tls = None if creds is None else TlsFiles(ca=str(creds / "ca.pem"), cert=str(creds / f"{node}.pem"),
                                                   key=str(creds / f"{node}.key"))
        return self._stack.enter_context(open_session(session_config("peer", connect=self.cfg.zenoh_connect,
                                                                     tls=tls)))

    def _undeclare(self) -> None:
        for p in (*self._pub_counts.values(), self._pub_track, *self._tokens):
            if p is not None:
                try:
                    p.undeclare()
                except Exception as exc:
                    log.debug("undeclare: %s", exc)

    def close(self) -> None:
        """Undeclare the Zenoh publishers and tokens, close the sessions and unbind every link."""
        self._stack.close()
        self._opened = False

    # ------------------------------------------------------------------ the loop

    def run(self, should_stop: Callable[[], bool]) -> NodeStats:
        """Run in real time until ``should_stop()`` is true (checked every loop, <= 1/loop_hz s)."""
        if not self._opened:
            raise RuntimeError("SitlNode.run before open()")
        dt = self._dt
        t0 = time.monotonic()
        self._unix_offset = time.time() - self.sim.t
        self._tell_clocks()
        while not should_stop():
            now = time.monotonic()
            self._receive_ready(0.0)
            behind = (now - t0) - self.sim.t
            self.stats.max_lag_s = max(self.stats.max_lag_s, behind)
            excess = int((behind - self.cfg.max_backlog_s) / dt)
            if excess > 0:
                skip = excess * dt
                t0 += skip
                self._unix_offset += skip
                self._tell_clocks()
                behind -= skip
                self.stats.overruns += 1
                self.stats.dropped_sim_s += skip
                log.warning("%.3f s behind real time: %.3f s of simulated time dropped (count batches "
                            "and the target track jump by it)", behind + skip, skip)
            steps = min(int(behind / dt + 1e-9), self.cfg.max_catchup_steps)
            for _ in range(steps):
                self._step(dt)
            if steps:
                # One budget per pass that stepped, not per step: catching up reads no more.
                self._new_tick()
            self.stats.loops += 1
            wait = t0 + self.sim.t + dt - time.monotonic()
            self._receive_ready(max(0.0, min(wait, dt)))
        return self.stats

    def _tell_clocks(self) -> None:
        """Give every autopilot its Unix clock's offset from its time since boot (module docstring)."""
        for ap in self.autopilots:
            ap.set_unix_offset(self._unix_offset + self.cfg.clock_offset_s)

    def _new_tick(self) -> None:
        """Give every link and the node their read budgets again; poll the links parked meanwhile."""
        self._tick_left = self.cfg.recv_budget
        for i in range(len(self._budget)):
            self._budget[i] = self.cfg.link_budget
        for key in self._parked:
            self._sel.register(key.fileobj, selectors.EVENT_READ, key.data)
        self._parked.clear()

    def _receive_ready(self, timeout: float) -> None:
        """Serve the links that have data, within this tick's budgets; wait at most ``timeout`` s."""
        if self._tick_left <= 0:
            # The tick's reads are spent; what arrives meanwhile waits in the sockets.
            if timeout > 0:
                time.sleep(timeout)
            return
        ready = self._sel.select(timeout)
        for key, _ in ready:
            ep: MavEndpoint = key.fileobj  # type: ignore[assignment]
            k, i = key.data
            # An even share of what the node has left, so one flooded link cannot take it all.
            n = min(self._budget[i], -(-self._tick_left // len(ready)))
            if n <= 0:
                continue
            before = ep.stats.datagrams
            msgs = ep.receive(n)
            used = ep.stats.datagrams - before
            self._tick_left -= used
            self._budget[i] -= used
            if self._budget[i] <= 0:
                # Likely more waiting: an unregistered socket cannot wake the selector until the next tick.
                self._sel.unregister(ep)
                self._parked.append(key)
                self.stats.throttled += 1
            self._handle(ep, k, msgs)

    def _lost(self, k: int, ep: MavEndpoint) -> bool:
        """Whether a datagram on vehicle ``k``'s link ``ep`` is lost to an injected link failure."""
        p = self.autopilots[k].link_loss[ep.link_id]
        return p > 0.0 and (p >= 1.0 or self._link_rng[k].random() < p)

    def _send(self, k: int, ep: MavEndpoint, msgs: list[Any]) -> None:
        for m in msgs:
            if not self._lost(k, ep):
                ep.send(m)

    def _handle(self, ep: MavEndpoint, k: int, msgs: list[Any]) -> None:
        ap = self.autopilots[k]
        self.stats.received += len(msgs)
        now = self.sim.t
        for m in msgs:
            console = passes_link_failure(m)
            if not console and self._lost(k, ep):
                continue
            try:
                replies = ap.handle(m, now, link=ep)
            except Exception:
                # One bad message must not stop the fleet; it is logged with its content.
                log.exception("%s: handling %s failed", ep.name, m)
                continue
            if console:
                ep.send_all(replies)
            else:
                self._send(k, ep, replies)

    def _step(self, dt: float) -> None:
        sim = self.sim
        outs = self.fleet.tick()
        for k, (ap, out) in enumerate(zip(self.autopilots, outs, strict=True)):
            off, gcs = self._links[k]
            self._send(k, off, out.messages)
            self._send(k, gcs, out.messages)
            for link, m in ap.pop_directed():
                # A mission transfer's retries go to the link of its partner only.
                for ep in (off, gcs) if link is None else (link,):
                    self._send(k, ep, [m])
            for line in ap.pop_log():
                log.log(_SEVERITY_LOG.get(line.severity, logging.INFO), "sysid %d t=%.3f: %s", ap.sysid,
                        line.t, line.text)
        try:
            apply_setpoints(sim, [o.setpoint for o in outs])
        except ValueError as exc:
            # The autopilots only hand out finite setpoints; should one slip through, the fleet
            # keeps the previous setpoints instead of stopping.
            log.error("setpoints refused by the simulation, previous ones held: %s", exc)
        sim.step(dt)
        self.stats.steps += 1
        self._contacts(sim.pop_contacts())
        self._publish(sim)

    def _contacts(self, contacts: Sequence[Contact]) -> None:
        for c in contacts:
            self.stats.contacts += 1
            k = int(c.sysid) - self.cfg.first_sysid
            x, y, z = c.pos_enu
            text = f"Contact: {c.kind} at ({x:.2f}, {y:.2f}, {z:.2f}) ENU: {c.detail}"
            if 0 <= k < len(self.autopilots):
                # Logged with the vehicle's other log lines on the next step, and sent as STATUSTEXT.
                self.autopilots[k].notify(text, mavlink.MAV_SEVERITY_CRITICAL, now_s=c.t)
            else:
                log.error("sysid %d t=%.3f: %s", c.sysid, c.t, text)

    def _publish(self, sim: LockstepSim) -> None:
        batches = sim.pop_count_batches()
        if self._zenoh is None:
            return
        off = self._unix_offset
        # The detectors are the vehicles': their clock, which may be off the host's.
        vehicle_off = off + self.cfg.clock_offset_s
        for b in batches:
            pub = self._pub_counts.get(b.sysid)
            if pub is None:
                continue
            try:
                pub.put(encode(msgspec.structs.replace(b, t0=b.t0 + vehicle_off, t1=b.t1 + vehicle_off)))
                self.stats.count_batches += 1
            except Exception as exc:
                self.stats.publish_errors += 1
                log.warning("publishing counts of sysid %d failed: %s", b.sysid, exc)
        if sim.t + 1e-9 >= self._next_track:
            self._next_track = sim.t + 1.0 / self.cfg.track_hz
            tr = sim.target_track()
            try:
                # The tracker is a system of its own, on the host's clock.
                self._pub_track.put(encode(msgspec.structs.replace(tr, t=tr.t + off)))
                self.stats.tracks += 1
            except Exception as exc:
                self.stats.publish_errors += 1
                log.warning("publishing the target track failed: %s", exc)

