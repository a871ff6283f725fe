"""The fleet link manager: one MAVLink link per vehicle (docs/architecture.md, "Links").

Each ``VehicleLink`` owns a pymavlink connection and keeps a snapshot of what the
vehicle says (HEARTBEAT, LOCAL_POSITION_NED, ATTITUDE_QUATERNION,
EXTENDED_SYS_STATE), queues COMMAND_ACKs for the command protocol and notices
link loss after ``link_loss_s`` with no frame from its autopilot, and position loss after
``position_loss_s`` of other frames with no LOCAL_POSITION_NED (PX4 sends none while its
estimate is invalid). ``reported_failure`` reads from a snapshot the failure a vehicle
reports. Telemetry is converted to ENU at this edge through ``protocol.frames``.

Reading: the UDP links of a fleet are read by one ``LinkReader``. While a loop
calls ``LinkReader.poll`` every tick, that call drains every link on the loop's
own thread; when the loop stops polling (before it starts, after it ends, or if
it stalls) the reader's thread takes over, waiting on all the sockets at once.
A UDP read never blocks, so no link can hold up another. Vehicles behind one router
share one endpoint (``SharedEndpoint``, ``open_links``): one socket, read once for all of
them, each datagram's frames handed to the link of their sysid. Reading on the loop's
thread is what lets 50 vehicles (~4500 messages a second) keep their heartbeats:
a reader thread needs the GIL for every datagram, and while the loop computes
it gets it only once per switch interval, so it falls behind, messages queue
in the sockets and links are declared lost (measured: all 50 at once, and a
thread per link is no better). A link over a stream (TCP, serial) can block in
pymavlink's reconnect, so it keeps a thread of its own.

Framing: every datagram is parsed on its own by ``protocol.mavlink.parse_datagram`` (the
framer ``sitl-sim`` uses too), so a bad or partial frame never swallows the frames of the
next datagram; a stream link keeps pymavlink's stream parser, which resynchronises on the
next marker. What is dropped is counted by reason in the link's ``LinkStats``
(``VehicleLink.stats``), reported at most every 10 s while it grows, and never raised.

Pinning: a ``udpin`` link answers one address only, the source of the first valid
HEARTBEAT of its vehicle's autopilot (signed, with a signing key); datagrams from any other
address are counted (``stranger``) and dropped unanswered. It moves to another address on
such a heartbeat from there once the link is lost, or, with a signing key, on a signed one
at any time. pymavlink's own udpin would add every sender to the addresses it sends to, so
these links read with ``recvfrom`` and write with ``sendto`` themselves. A shared endpoint
pins once for all its vehicles, the router's address (``SharedEndpoint``).

Commands (arm, take-off, offboard, land) block the calling thread for the
exchange (ACK with retries), so the 100 Hz loop never calls them directly; it
only sends set-points (``send_setpoints`` for the fleet, ``VehicleLink.send_setpoint``
for one), which never blocks. While the link is up it sends the ground station's own
HEARTBEAT (``MAV_TYPE_GCS``) once a second, as QGroundControl and MAVSDK do.

The vehicle's clock: with ``LinkConfig.clock_sync`` on, once the vehicle is heard (link up)
and has told its Unix time (a SYSTEM_TIME; without one no round trip could give an offset),
the link sends a TIMESYNC request every second (``tc1 = 0``, ``ts1`` = its monotonic clock in
ns) and feeds each answer and each SYSTEM_TIME to a ``gcs.core.timesync.ClockEstimator``;
``VehicleSnapshot.clock_offset_s`` is the vehicle's Unix clock minus the station's. Only an
answer whose ``ts1`` is that of a request this link sent within the last
``_TIMESYNC_MATCH_S`` s, and not answered yet, counts (the others are counted as
``stale_timesync``), so neither a stranger (not answered: pinning) nor a replay moves the
estimate; a forger on the vehicle's own address who sees the requests is stopped only by
signing.
"""

from __future__ import annotations

import logging
import queue
import selectors
import socket
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from dataclasses import replace as replace_dataclass
from pathlib import Path
from typing import Any

import msgspec
from msgspec.structs import replace

from gcs.core.timesync import ClockEstimator
from gcs.service.recorder import TlogWriter
from protocol.frames import attitude_ned_frd_to_enu_flu, ned_to_enu_xyz, yaw_ned_to_enu
from protocol.mavlink import (
    TIMESYNC_HAS_TARGET,
    CommandOutcome,
    FrameStats,
    Px4AutoSubMode,
    Px4MainMode,
    Setpoint,
    SetpointBatch,
    SigningKey,
    SigningStats,
    accept_frame,
    command_long,
    connect,
    could_hold_heartbeat,
    decode_heartbeat,
    is_timesync_request,
    kernel_drops,
    mavlink,
    parse_datagram,
    parse_endpoint,
    setpoint_to_msg,
    setup_signing,
    shared_connection,
    system_segments,
    timesync_request,
)

__all__ = [
    "EndpointStats",
    "LinkConfig",
    "LinkReader",
    "LinkStats",
    "SharedEndpoint",
    "VehicleLink",
    "VehicleSnapshot",
    "endpoint_report",
    "open_links",
    "reported_failure",
    "send_setpoints",
    "start_links",
]

log = logging.getLogger(__name__)

_LANDED_STATES = {
    mavlink.MAV_LANDED_STATE_UNDEFINED: "undefined",
    mavlink.MAV_LANDED_STATE_ON_GROUND: "on_ground",
    mavlink.MAV_LANDED_STATE_IN_AIR: "in_air",
    mavlink.MAV_LANDED_STATE_TAKEOFF: "takeoff",
    mavlink.MAV_LANDED_STATE_LANDING: "landing",
}

_DRAIN_MAX = 64
"""Datagrams taken from one link per pass of its reader, so a flooded link cannot starve the others."""
_POLLED_S = 0.05
"""A ``LinkReader``'s thread leaves reading to ``poll`` while it was called this recently."""
_REPORT_S = 10.0
"""A link logs what it dropped at most this often (s), and only when something was."""
_CHECK_S = 0.1
"""A link is checked for heartbeat loss (and its drops reported) this often (s)."""
_UDP_MAX = 65535
"""Largest UDP datagram read (bytes)."""
_AUTOPILOT = mavlink.MAV_COMP_ID_AUTOPILOT1
_TIMESYNC_PERIOD_S = 1.0
_HEARTBEAT_PERIOD_S = 1.0
"""The ground station's own HEARTBEAT to each vehicle, 1 Hz as MAVLink's heartbeat protocol asks."""
"""A link asks its vehicle's clock this often (s), as PX4's own TIMESYNC does."""
_TIMESYNC_MATCH_S = 3.0
_POSITION_LOSS_FRAMES = 10
"""Frames of the autopilot, none a position, that make a silence of positions a position loss: after a
stall, the burst of what was delayed holds a position (the densest stream) among its first few frames."""
"""An answer counts only for a request sent at most this long ago (s); round trips over 1 s are
rejected by the estimator anyway."""


@dataclass(frozen=True)
class LinkConfig:
    """One vehicle's link: expected sysid, pymavlink endpoint, loss timeout, optional signing."""

    sysid: int
    endpoint: str
    link_loss_s: float = 3.5
    signing_key: SigningKey | None = None
    link_id: int = 0
    tlog_path: Path | None = None
    """Where to record every message received from the vehicle (pymavlink tlog, MAVExplorer reads it)."""
    telemetry_hz: float = 50.0
    """Rate asked for LOCAL_POSITION_NED when the link comes up: the planners' feedback."""
    attitude_hz: float = 10.0
    """Rate asked for ATTITUDE_QUATERNION and ATTITUDE: only the published state (10 Hz) uses them."""
    clock_sync: bool = True
    """Estimate the vehicle's clock offset (TIMESYNC at 1 Hz, SYSTEM_TIME); False sends no TIMESYNC."""
    position_loss_s: float = 1.0
    """No LOCAL_POSITION_NED for this long while other frames of the autopilot arrive (at least
    ``_POSITION_LOSS_FRAMES``): position lost."""


@dataclass
class LinkStats(FrameStats):
    """Receive counters of one vehicle link, by reason (what ``VehicleLink.stats`` returns).

    The framer's counters (``protocol.mavlink.FrameStats``: ``messages``, ``garbage``,
    ``truncated``, ``bad_crc``, ``unknown_id``, ``malformed``, ``rejected_signature``) count
    what came from the address the link answers; a datagram is counted there or as a
    stranger's, never both.

    Attributes
    ----------
    datagrams : int
        UDP datagrams read, strangers' included (0 on a stream link); on a shared endpoint, the
        runs of this vehicle's frames it was handed (``SharedEndpoint``).
    stranger : int
        Datagrams from an address a ``udpin`` link does not answer, dropped; until the first
        heartbeat pins the link, every datagram is a stranger's (those are not reported in
        the log once it pins: the vehicle's telemetry before its heartbeat is among them). On a
        shared endpoint the endpoint counts them (``EndpointStats``), and this stays 0.
    wrong_sysid : int
        Valid messages from another system than the link's sysid, ignored.
    unsigned : int
        Of ``rejected_signature``, the frames refused for carrying no signature (signing on).
    bad_value : int
        Valid messages whose content cannot be used (a zero attitude quaternion), ignored.
    pins : int
        Times the link chose the address it answers: its first heartbeat and each move (on a
        shared endpoint, the endpoint's ``pins``, and this stays 0).
    stale_timesync : int
        TIMESYNC answers whose ``ts1`` is that of no request this link sent in the last few
        seconds, or of one already answered: ignored.
    """

    datagrams: int = 0
    stranger: int = 0
    wrong_sysid: int = 0
    unsigned: int = 0
    bad_value: int = 0
    pins: int = 0
    stale_timesync: int = 0

    def add_frames(self, other: LinkStats) -> None:
        """Add ``other``'s framer counters and ``unsigned`` to this one's."""
        for f in fields(FrameStats):
            setattr(self, f.name, getattr(self, f.name) + getattr(other, f.name))
        self.unsigned += other.unsigned


_REPORTED = ("garbage", "truncated", "bad_crc", "unknown_id", "malformed", "rejected_signature", "unsigned",
             "stranger", "wrong_sysid", "bad_value", "stale_timesync")
"""The ``LinkStats`` counters a link reports in its log when they grow."""


class VehicleSnapshot(msgspec.Struct, frozen=True):
    """What the ground station last heard from one vehicle (ENU/FLU, SI, monotonic seconds).

    A frozen struct, not a dataclass: the loop takes one per vehicle per tick, and one is
    built whenever the vehicle said something (a frozen dataclass's constructor costs several times
    as much; docs/benchmarks.md).
    """

    sysid: int
    link_up: bool = False
    discovered: bool = False
    last_heartbeat_s: float | None = None
    mode: str = "UNKNOWN"
    armed: bool = False
    landed_state: str = "undefined"
    system_status: int = mavlink.MAV_STATE_UNINIT
    """The HEARTBEAT's MAV_STATE (PX4: CRITICAL in a failsafe, FLIGHT_TERMINATION once terminated)."""
    position_lost: bool = False
    """No LOCAL_POSITION_NED for ``LinkConfig.position_loss_s`` while the autopilot kept speaking."""
    pos_enu: tuple[float, float, float] | None = None
    vel_enu: tuple[float, float, float] | None = None
    pos_time_s: float | None = None
    q_enu_flu: tuple[float, float, float, float] | None = None
    yaw_enu: float | None = None
    statustext: tuple[str, ...] = ()
    rejected_packets: int = 0
    """Frames refused by signing (``LinkStats.rejected_signature``)."""
    bad_packets: int = 0
    """Frames from the vehicle's address dropped as broken or unusable (``LinkStats``: garbage, truncated,
    bad_crc, unknown_id, malformed and bad_value)."""
    link_losses: int = 0
    clock_offset_s: float | None = None
    """The vehicle's Unix clock minus the station's, s (positive: ahead); None until estimated."""


_FAILED_STATES = {
    mavlink.MAV_STATE_CRITICAL: "critical",
    mavlink.MAV_STATE_EMERGENCY: "emergency",
    mavlink.MAV_STATE_FLIGHT_TERMINATION: "flight_termination",
}


def reported_failure(s: VehicleSnapshot) -> str | None:
    """The failure a vehicle reports, or None.

    ``"flight_termination"``, ``"emergency"``, ``"critical"`` (its HEARTBEAT's MAV_STATE: PX4
    says CRITICAL while a failsafe acts) or ``"position_lost"``; only while its link is up (a
    lost link is a failure of its own, ``link_up``).
    """
    if not s.link_up:
        return None
    state = _FAILED_STATES.get(s.system_status)
    if state is not None:
        return state
    return "position_lost" if s.position_lost else None


class _PinnedPeer:
    """Where a ``udpin`` link sends: the one address its vehicle speaks from (see the module docstring).

    Stands in for the connection as pymavlink's ``file``, so that its own sends (commands)
    go here too, instead of to every address that ever sent the socket a datagram.
    """

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.addr: tuple[str, int] | None = None

    def write(self, buf: bytes) -> None:
        """Send one packed frame to the pinned address; before a heartbeat pinned one, nowhere."""
        addr = self.addr
        if addr is None:
            return
        try:
            self.sock.sendto(buf, addr)
        except OSError as exc:
            # ICMP port-unreachable from an earlier send, or a full buffer: as pymavlink's own
            # udpin, the link stays usable and the frame is lost.
            log.debug("send to %s: %s", addr, exc)


class VehicleLink:
    """A MAVLink link to one vehicle.

    ``start`` begins reading it (a ``LinkReader`` of its own, or its own thread for
    a stream link); ``start_links`` reads many UDP links on one thread. ``clock`` is
    the monotonic time source (injectable so tests and lockstep runs can drive it),
    ``wall`` the Unix one the clock offset is given against (the loop's ``Clock.wall``).
    A ``udpin`` link answers only the address it pinned (see the module docstring).
    """

    def __init__(self, cfg: LinkConfig, clock: Callable[[], float] = time.monotonic,
                 wall: Callable[[], float] = time.time, *, shared: SharedEndpoint | None = None) -> None:
        self.cfg = cfg
        self._clock = clock
        self._wall = wall
        endpoint = parse_endpoint(cfg.endpoint)
        self._shared = shared
        if shared is None:
            self._conn = connect(endpoint)
            self._pinned = _PinnedPeer(self._conn.port) if endpoint.kind == "udpin" else None
        else:
            self._conn = shared._connection(cfg)
            self._pinned = shared._pinned
        if self._pinned is not None:
            self._conn.mav.file = self._pinned
        self._out: Any = self._pinned or self._conn
        self._stats = LinkStats()
        self._reported = LinkStats()
        self._tlog = TlogWriter(cfg.tlog_path) if cfg.tlog_path is not None else None
        self._signing: SigningStats | None = None
        if cfg.signing_key is not None:
            self._signing = setup_signing(self._conn, cfg.signing_key, link_id=cfg.link_id)
        self._lock = threading.Lock()
        self._send_lock = threading.Lock()
        self._cmd_lock = threading.Lock()
        self._acks: queue.Queue[Any] = queue.Queue()
        self._changed = threading.Condition(self._lock)
        # What changes at the telemetry rate lives in plain attributes and is merged into the
        # (immutable) snapshot only when someone asks, not copied into a new one per message.
        self._base = VehicleSnapshot(sysid=cfg.sysid)
        self._pos_enu: tuple[float, ...] | None = None
        self._vel_enu: tuple[float, ...] | None = None
        self._pos_time_s: float | None = None
        self._q_enu_flu: tuple[float, ...] | None = None
        self._yaw_enu: float | None = None
        self._setpoints_sent = 0
        self._euler_wanted = False
        self._statustext: list[str] = []
        self._version = 0
        self._cached: tuple[tuple[int, int], VehicleSnapshot] | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._reader: LinkReader | None = None
        self._t0 = clock()
        self._reported_at = self._t0
        self._vehicle_clock = ClockEstimator()
        self._clock_jumps = 0
        self._timesync_sent: dict[int, float] = {}   # ts1 (ns) -> when sent (s, ``clock``)
        self._next_timesync = -float("inf")
        self._next_heartbeat = -float("inf")
        self._heard_s = -float("inf")  # the last frame of the vehicle's autopilot (``clock``)
        self._frames_since_pos = 0   # frames of the autopilot since its last LOCAL_POSITION_NED
        self._tells_time = False   # a SYSTEM_TIME with a Unix time came
        if shared is not None:
            shared._add(self)

    # ------------------------------------------------------------------ lifecycle

    @property
    def datagram(self) -> bool:
        """True for a UDP link: reading it never blocks, so it can share a ``LinkReader``."""
        sock = getattr(self._conn, "port", None)
        return isinstance(sock, socket.socket) and sock.type == socket.SOCK_DGRAM

    @property
    def shared(self) -> SharedEndpoint | None:
        """The endpoint this link shares with other vehicles' links; None when it has a socket of its own."""
        return self._shared

    def start(self) -> VehicleLink:
        """Begin reading this link (for a fleet, ``start_links`` reads all UDP links on one thread).

        A link on a shared endpoint joins the reader of the endpoint's other links if one reads them.
        """
        if self._reader is None and self._thread is None:
            if self._shared is not None and self._shared._reader is not None:
                self._shared._reader.add(self)
            elif self.datagram:
                LinkReader([self]).start()
            else:
                self._thread = threading.Thread(target=self._read_loop, name=f"link-{self.cfg.sysid}",
                                                daemon=True)
                self._thread.start()
        return self

    def close(self) -> None:
        """Stop reading this link, then close its tlog and its connection."""
        self._stop.set()
        if self._reader is not None:
            self._reader.remove(self)
        if self._thread is not None and self._thread.is_alive():
            self._thread.join(2.0)
        if self._tlog is not None:
            self._tlog.close()
        self._conn.close()

    def __enter__(self) -> VehicleLink:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ state

    def snapshot(self) -> VehicleSnapshot:
        """Current view of the vehicle, with link loss evaluated now."""
        with self._lock:
            self._check_loss_locked()
            return self._snapshot_locked()

    @property
    def setpoints_sent(self) -> int:
        """Set-points sent on this link so far.

        Not part of the snapshot: it changes every tick, and the loop's snapshot of each vehicle
        is rebuilt only when the vehicle said something.
        """
        with self._lock:
            return self._setpoints_sent

    @property
    def frames_sent(self) -> int:
        """Frames handed to the socket so far: set-points, commands, heartbeats (pymavlink's count)."""
        return int(self._conn.mav.total_packets_sent)

    def kernel_drops(self) -> int | None:
        """Datagrams the kernel dropped unread on this link's socket (Linux); None elsewhere or on streams."""
        return kernel_drops(getattr(self._conn, "port", None))

    def stats(self) -> LinkStats:
        """A copy of this link's receive counters (see ``LinkStats``)."""
        return replace_dataclass(self._stats)

    @property
    def peer(self) -> tuple[str, int] | None:
        """The (host, port) a ``udpin`` link answers; None before its first heartbeat or on other links."""
        return self._pinned.addr if self._pinned is not None else None

    def _snapshot_locked(self) -> VehicleSnapshot:
        st = self._stats
        rejected = st.rejected_signature
        bad = st.garbage + st.truncated + st.bad_crc + st.unknown_id + st.malformed + st.bad_value
        key = (self._version, rejected, bad)
        if self._cached is None or self._cached[0] != key:
            snap = replace(self._base, pos_enu=self._pos_enu, vel_enu=self._vel_enu,
                           pos_time_s=self._pos_time_s, q_enu_flu=self._q_enu_flu, yaw_enu=self._yaw_enu,
                           statustext=tuple(self._statustext[-20:]), rejected_packets=rejected,
                           bad_packets=bad)
            self._cached = (key, snap)
        return self._cached[1]

    def wait_until(self, cond: Callable[[VehicleSnapshot], bool], timeout_s: float) -> bool:
        """Block until ``cond(snapshot)`` holds or ``timeout_s`` passes; True if it held."""
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while True:
                self._check_loss_locked()
                if cond(self._snapshot_locked()):
                    return True
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._changed.wait(min(remaining, 0.1))

    def check_loss(self) -> None:
        """Declare the link lost if its autopilot has been silent for ``link_loss_s``; log new drops.

        Called by the link's reader every 0.1 s. What the link dropped since its last report
        (``LinkStats``, by reason) is logged at most every 10 s, the first time 10 s after the
        link was made, and only if anything was.
        """
        with self._lock:
            self._check_loss_locked()
        self._report_drops()
        self._ask_time()
        self._say_alive()

    def _ask_time(self) -> None:
        """Send a TIMESYNC request if one is due: every ``_TIMESYNC_PERIOD_S`` while the link is up.

        Only to a vehicle that has sent its Unix time (module docstring).
        """
        if not self.cfg.clock_sync or not self._tells_time:
            return
        now = self._clock()
        with self._lock:
            if not self._base.link_up or now < self._next_timesync:
                return
            self._next_timesync = now + _TIMESYNC_PERIOD_S
            for ts1, sent in list(self._timesync_sent.items()):
                if now - sent > _TIMESYNC_MATCH_S:
                    del self._timesync_sent[ts1]
            ts1 = round(now * 1e9)
            self._timesync_sent[ts1] = now
        msg = timesync_request(ts1, self.cfg.sysid, _AUTOPILOT)
        with self._send_lock:
            self._conn.mav.send(msg)

    def _say_alive(self) -> None:
        """Send the station's HEARTBEAT if one is due: every ``_HEARTBEAT_PERIOD_S`` while the link is up.

        As QGroundControl and MAVSDK do: an autopilot tells from it that its ground station is
        there (PX4's GCS-loss failsafe) and keeps its link to this address, also in the quiet
        seconds between a command's answer and the set-point stream.
        """
        now = self._clock()
        with self._lock:
            if not self._base.link_up or now < self._next_heartbeat:
                return
            self._next_heartbeat = now + _HEARTBEAT_PERIOD_S
        msg = self._conn.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                              mavlink.MAV_STATE_ACTIVE)
        with self._send_lock:
            self._conn.mav.send(msg)

    def _report_drops(self) -> None:
        now = self._clock()
        if now - self._reported_at < _REPORT_S:
            return
        st, last = self._stats, self._reported
        grown = [(name, getattr(st, name) - getattr(last, name)) for name in _REPORTED
                 if getattr(st, name) != getattr(last, name)]
        if not grown:
            return
        log.warning("vehicle %d: dropped in the last %.0f s: %s (answering %s)", self.cfg.sysid,
                    now - self._reported_at, ", ".join(f"{name} {n}" for name, n in grown),
                    _address(self.peer) if self._pinned is not None else self.cfg.endpoint)
        self._reported, self._reported_at = replace_dataclass(st), now

    def _check_loss_locked(self) -> None:
        s = self._base
        if s.link_up and s.last_heartbeat_s is not None and \
                self._clock() - max(s.last_heartbeat_s, self._heard_s) > self.cfg.link_loss_s:
            log.warning("vehicle %d: link lost (nothing heard from its autopilot for %.1f s)", self.cfg.sysid,
                        self.cfg.link_loss_s)
            self._base = replace(s, link_up=False, link_losses=s.link_losses + 1)
            self._version += 1
            self._changed.notify_all()
        elif s.link_up and not s.position_lost and self._pos_time_s is not None and \
                self._frames_since_pos >= _POSITION_LOSS_FRAMES and \
                self._heard_s - self._pos_time_s > self.cfg.position_loss_s:
            # Measured by the autopilot's other frames, not the clock: a stalled link (or station)
            # delays positions and everything else alike, and is no position loss.
            log.warning("vehicle %d: position lost (no LOCAL_POSITION_NED for %.1f s while its autopilot "
                        "speaks)", self.cfg.sysid, self.cfg.position_loss_s)
            self._base = replace(s, position_lost=True)
            self._version += 1
            self._changed.notify_all()

    # ------------------------------------------------------------------ reading

    def _selectable(self) -> Any:
        """The socket a ``LinkReader`` waits on."""
        return self._conn.port

    def _receive(self, msg: Any) -> None:
        """Record and handle one valid message; one whose content breaks the handler is counted."""
        if self._tlog is not None:
            self._tlog.write(msg)
        try:
            self._handle(msg)
        except Exception as exc:  # hostile values must not stop the reader, which serves every link
            self._stats.bad_value += 1
            log.debug("vehicle %d: %s not handled: %r", self.cfg.sysid, msg.get_type(), exc)

    def read_one(self) -> bool:
        """Take one datagram already received on this link, if there is one; never blocks, never raises.

        The datagram is parsed on its own (``protocol.mavlink.parse_datagram``: CRC, signature,
        counted by reason); on a ``udpin`` link, one from another address than the pinned one
        is a stranger's (see the module docstring). pymavlink's bookkeeping of every message
        for ``recv_match`` (``post_message``: a third of the cost of a message) is left out,
        since these links are read only here. False when there was nothing to read.
        """
        try:
            data, addr = self._conn.port.recvfrom(_UDP_MAX)
        except (BlockingIOError, InterruptedError):
            return False
        except OSError as exc:
            # A UDP socket reports ICMP port-unreachable from an earlier send
            # as an error on recv; the link is still usable.
            log.debug("vehicle %d: recv: %s", self.cfg.sysid, exc)
            return True
        self._stats.datagrams += 1
        pinned = self._pinned
        if pinned is None or addr == pinned.addr:
            msgs = self._parse(data, self._stats)
        else:
            msgs = self._from_stranger(pinned, data, addr)
        for msg in msgs:
            self._receive(msg)
        return True

    def _take(self, data: bytes) -> None:
        """Parse and handle the frames of this vehicle a shared endpoint read (``SharedEndpoint``)."""
        self._stats.datagrams += 1
        for msg in self._parse(data, self._stats):
            self._receive(msg)

    def _up_now(self) -> bool:
        """Whether the link is up, with link loss evaluated now."""
        with self._lock:
            self._check_loss_locked()
            return self._base.link_up

    def _parse(self, data: bytes, stats: LinkStats) -> list[Any]:
        """``parse_datagram`` into ``stats``, with the unsigned frames signing refused counted too."""
        signing = self._signing
        if signing is None:
            return parse_datagram(self._conn.mav, data, stats)
        before = signing.rejected_unsigned
        msgs = parse_datagram(self._conn.mav, data, stats)
        stats.unsigned += signing.rejected_unsigned - before
        return msgs

    def _from_stranger(self, pinned: _PinnedPeer, data: bytes, addr: tuple[str, int]) -> list[Any]:
        """The messages of a datagram from an address this link does not answer: none, unless it re-pins.

        It may re-pin only while the link is down (never up yet, or lost) or, with a
        signing key, at any time; then only by a heartbeat of the vehicle's autopilot (signed
        when signing is on). Anything else is a stranger's, counted and dropped; a datagram
        whose headers hold no such heartbeat is dropped unparsed, so a flood costs little and
        moves no signing state.
        """
        signed = self._signing is not None
        with self._lock:
            self._check_loss_locked()
            may_pin = signed or not self._base.link_up
        if not may_pin or not could_hold_heartbeat(data, self.cfg.sysid, _AUTOPILOT, signed=signed):
            self._stats.stranger += 1
            return []
        scratch = LinkStats()
        msgs = self._parse(data, scratch)
        if not any(self._pins(m) for m in msgs):
            self._stats.stranger += 1
            return []
        self._stats.add_frames(scratch)
        self._pin(pinned, addr)
        return msgs

    def _pins(self, msg: Any) -> bool:
        """Whether ``msg`` may pin this link: a HEARTBEAT of its vehicle's autopilot (signed, with a key)."""
        return (msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == self.cfg.sysid
                and msg.get_srcComponent() == _AUTOPILOT and (self._signing is None or msg.get_signed()))

    def _pin(self, pinned: _PinnedPeer, addr: tuple[str, int]) -> None:
        before, pinned.addr = pinned.addr, (addr[0], addr[1])
        self._stats.pins += 1
        sysid, where = self.cfg.sysid, _address(addr)
        if before is None:
            # The vehicle's own telemetry sent before this heartbeat was a stranger's too: counted, but
            # not reported as an intrusion.
            self._reported.stranger = self._stats.stranger
            log.info("vehicle %d: answering %s, where its heartbeat comes from", sysid, where)
        else:
            why = "signed heartbeat" if self._signing else "heartbeat after link loss"
            log.warning("vehicle %d: answering %s instead of %s (%s)", sysid, where, _address(before), why)

    def _read_loop(self) -> None:
        """Read a stream link (TCP) with pymavlink's stream parser until ``close``."""
        checked = -float("inf")
        while not self._stop.is_set():
            try:
                msg = self._conn.recv_match(blocking=True, timeout=_CHECK_S)
            except OSError as exc:
                log.debug("vehicle %d: recv: %s", self.cfg.sysid, exc)
                msg = None
            except Exception as exc:  # a pymavlink bug on hostile bytes must not end the link's reading
                self._stats.malformed += 1
                log.debug("vehicle %d: parser raised %r", self.cfg.sysid, exc)
                msg = None
            if msg is not None and accept_frame(msg, self._stats):
                self._receive(msg)
            now = time.monotonic()
            if now - checked >= _CHECK_S:
                checked = now
                self.check_loss()

    def _handle(self, msg: Any) -> None:
        kind = msg.get_type()
        if msg.get_srcSystem() != self.cfg.sysid:
            self._stats.wrong_sysid += 1
            return
        now = self._clock()
        if msg.get_srcComponent() == mavlink.MAV_COMP_ID_AUTOPILOT1:
            # Any frame of the autopilot says the link lives: at 20 % loss three 1 Hz heartbeats
            # in a row go missing about once in two minutes, while 30 position frames a second
            # still arrive.
            self._heard_s = now
            self._frames_since_pos += 1
        if kind == "COMMAND_ACK":
            self._acks.put(msg)
            return
        with self._changed:
            if kind == "LOCAL_POSITION_NED":
                self._pos_enu = ned_to_enu_xyz(msg.x, msg.y, msg.z)
                self._vel_enu = ned_to_enu_xyz(msg.vx, msg.vy, msg.vz)
                self._pos_time_s = now
                self._frames_since_pos = 0
                if self._base.position_lost:
                    log.info("vehicle %d: position back", self.cfg.sysid)
                    self._base = replace(self._base, position_lost=False)
            elif kind == "ATTITUDE_QUATERNION":
                if self._euler_wanted:
                    # The quaternion flows: ATTITUDE (the fallback for yaw) is not needed any more.
                    self._euler_wanted = False
                    self._set_interval(mavlink.MAVLINK_MSG_ID_ATTITUDE, -1.0)
                try:
                    self._q_enu_flu, self._yaw_enu = attitude_ned_frd_to_enu_flu(msg.q1, msg.q2, msg.q3,
                                                                                 msg.q4)
                except ValueError:
                    self._stats.bad_value += 1
            elif kind == "ATTITUDE":
                if self._q_enu_flu is not None:
                    return
                self._yaw_enu = float(yaw_ned_to_enu(msg.yaw))
            elif kind == "HEARTBEAT" and msg.get_srcComponent() == mavlink.MAV_COMP_ID_AUTOPILOT1:
                hb = decode_heartbeat(msg)
                s = self._base
                if not s.link_up:
                    log.info("vehicle %d: link up (%s)", self.cfg.sysid, hb.mode)
                    self._request_telemetry()
                self._base = replace(s, link_up=True, discovered=True, last_heartbeat_s=now, mode=hb.mode,
                                     armed=hb.armed, system_status=hb.system_status)
            elif kind == "EXTENDED_SYS_STATE":
                self._base = replace(self._base,
                                     landed_state=_LANDED_STATES.get(msg.landed_state, "undefined"))
            elif kind == "STATUSTEXT":
                text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
                self._statustext.append(text)
                del self._statustext[:-20]
                log.info("vehicle %d says: %s", self.cfg.sysid, text)
            elif kind == "TIMESYNC":
                if not self._timesync_answer_locked(msg, now):
                    return
            elif kind == "SYSTEM_TIME":
                if not self.cfg.clock_sync or not self._vehicle_clock.add_system_time(
                        msg.time_unix_usec / 1e6, msg.time_boot_ms / 1e3):
                    return
                self._tells_time = True
                if not self._new_offset_locked():
                    return
            else:
                return
            self._version += 1
            self._changed.notify_all()

    def _timesync_answer_locked(self, msg: Any, now: float) -> bool:
        """Take a TIMESYNC answer to one of this link's requests; True if the offset changed."""
        if not self.cfg.clock_sync or is_timesync_request(msg):
            # The vehicle's own requests are for its companion computer; this link answers none.
            return False
        if TIMESYNC_HAS_TARGET and msg.target_system not in (0, self._conn.mav.srcSystem):
            return False
        sent = self._timesync_sent.pop(int(msg.ts1), None)
        if sent is None or now - sent > _TIMESYNC_MATCH_S:
            self._stats.stale_timesync += 1
            return False
        return self._vehicle_clock.add_round_trip(sent, msg.tc1 / 1e9, now) and self._new_offset_locked()

    def _new_offset_locked(self) -> bool:
        """Put the estimator's offset into the snapshot; True if it changed."""
        est = self._vehicle_clock
        jumps = est.jumps
        offset = est.offset_s(self._wall() - self._clock())
        if jumps != self._clock_jumps:
            self._clock_jumps = jumps
            log.info("vehicle %d: its clocks jumped (a reboot, a clock set, time dropped): its offset is "
                     "estimated again", self.cfg.sysid)
        if offset == self._base.clock_offset_s:
            return False
        self._base = replace(self._base, clock_offset_s=offset)
        return True

    def _request_telemetry(self) -> None:
        """Ask for position at ``telemetry_hz``, attitude at ``attitude_hz``, no GLOBAL_POSITION_INT.

        PX4 sends 30 Hz of each by default; the planners want position as often as
        they can get it, attitude only feeds the 10 Hz published state, and the
        station flies in the local frame (GLOBAL_POSITION_INT, 10 Hz, is a tenth of
        a 50-vehicle fleet's messages, read and dropped). ATTITUDE is asked for too,
        for a vehicle that does not send ATTITUDE_QUATERNION, and switched off at the
        first quaternion. Fire and forget from whichever thread reads the link: the
        ACK goes to the command queue and is drained by the next command; a vehicle
        that refuses keeps its rate.
        """
        self._euler_wanted = True
        for msg_id, interval_us in ((mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 1e6 / self.cfg.telemetry_hz),
                                    (mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, 1e6 / self.cfg.attitude_hz),
                                    (mavlink.MAVLINK_MSG_ID_ATTITUDE, 1e6 / self.cfg.attitude_hz),
                                    (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, -1.0)):
            self._set_interval(msg_id, interval_us)

    def _set_interval(self, msg_id: int, interval_us: float) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL, fire and forget (-1: stop the message)."""
        with self._send_lock:
            self._conn.mav.command_long_send(self.cfg.sysid, mavlink.MAV_COMP_ID_AUTOPILOT1,
                                             mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                             float(msg_id), interval_us, 0, 0, 0, 0, 0)

    # ------------------------------------------------------------------ commands

    def _recv_ack(self, timeout: float) -> Any:
        try:
            return self._acks.get(timeout=timeout)
        except queue.Empty:
            return None

    def command(self, command: int, params: tuple[float, ...] = (), *, retries: int = 3,
                timeout_s: float = 0.5) -> CommandOutcome:
        """COMMAND_LONG with retries (one exchange at a time per link); blocks until the final ACK."""
        with self._cmd_lock:
            while not self._acks.empty():
                self._acks.get_nowait()
            sender = _LockedSender(self._conn, self._send_lock)
            return command_long(sender, self.cfg.sysid, mavlink.MAV_COMP_ID_AUTOPILOT1, command, params,
                                retries=retries, timeout_s=timeout_s, recv_ack=self._recv_ack)

    def arm(self, arm: bool = True) -> CommandOutcome:
        """Arm the vehicle (disarm with ``arm=False``): MAV_CMD_COMPONENT_ARM_DISARM."""
        return self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0 if arm else 0.0,))

    def takeoff(self) -> CommandOutcome:
        """Take off to the vehicle's MIS_TAKEOFF_ALT (PX4 semantics: NaN parameters)."""
        return self.command(mavlink.MAV_CMD_NAV_TAKEOFF)

    def land(self) -> CommandOutcome:
        """Land where the vehicle is: MAV_CMD_NAV_LAND (PX4 semantics: NaN parameters)."""
        return self.command(mavlink.MAV_CMD_NAV_LAND)

    def set_mode(self, main: int, sub: int = 0) -> CommandOutcome:
        """Switch to PX4 custom main mode ``main``, sub-mode ``sub``: MAV_CMD_DO_SET_MODE."""
        flags = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        return self.command(mavlink.MAV_CMD_DO_SET_MODE, (float(flags), float(main), float(sub)))

    def offboard(self) -> CommandOutcome:
        """Switch to PX4's OFFBOARD mode, where the vehicle follows the set-points sent."""
        return self.set_mode(Px4MainMode.OFFBOARD)

    def hold(self) -> CommandOutcome:
        """Switch to PX4's AUTO.LOITER mode: the vehicle holds its position."""
        return self.set_mode(Px4MainMode.AUTO, Px4AutoSubMode.LOITER)

    # ------------------------------------------------------------------ setpoints

    def send_setpoint(self, sp: Setpoint) -> None:
        """Send one SET_POSITION_TARGET_LOCAL_NED now (ENU in, NED on the wire); never blocks long."""
        if not sp.is_finite():
            raise ValueError(f"refusing to send a non-finite setpoint to vehicle {self.cfg.sysid}: {sp}")
        msg = setpoint_to_msg(sp, self.cfg.sysid, mavlink.MAV_COMP_ID_AUTOPILOT1, self._time_boot_ms())
        with self._send_lock:
            self._conn.mav.send(msg)
        with self._lock:
            self._setpoints_sent += 1

    def send_from(self, batch: SetpointBatch, k: int) -> None:
        """Send row ``k`` of a fleet's ``batch`` now; never blocks long.

        ``batch`` is a ``protocol.mavlink.SetpointBatch`` whose row ``k`` has this vehicle as its
        target system; the frame sent is the same as ``send_setpoint``'s.

        Raises ValueError for a row the batch refuses (not finite, or not a float32).
        """
        with self._send_lock:
            self._out.write(batch.frame(k, self._conn.mav, self._time_boot_ms()))
        with self._lock:
            self._setpoints_sent += 1

    def _time_boot_ms(self) -> int:
        """Milliseconds since this link started: the ``time_boot_ms`` of its set-points."""
        return int((self._clock() - self._t0) * 1000)


def _address(addr: tuple[str, int] | None) -> str:
    """``host:port`` for a log line; "nobody" before a link pinned one."""
    return "nobody" if addr is None else f"{addr[0]}:{addr[1]}"


def send_setpoints(batch: SetpointBatch, links: Mapping[int, VehicleLink]) -> list[int]:
    """Send each row of a fleet's ``batch`` to the link of its target system; never blocks long.

    ``links`` maps sysid to link; rows for vehicles not in it are skipped.

    Returns the sysids of the rows refused (not finite): those vehicles get nothing, so that
    their own failsafe acts if it lasts, and the others get theirs.
    """
    refused = []
    for k, sysid in enumerate(batch.target_systems):
        link = links.get(sysid)
        if link is None:
            continue
        if batch.ok[k]:
            link.send_from(batch, k)
        else:
            refused.append(sysid)
    return refused


class _LockedSender:
    """The slice of a pymavlink connection ``command_long`` uses, with sends serialised."""

    def __init__(self, conn: Any, lock: threading.Lock) -> None:
        self._conn = conn
        self._lock = lock
        self.mav = self

    @property
    def srcSystem(self) -> int:  # noqa: N802 - pymavlink's attribute name
        return self._conn.mav.srcSystem

    def command_long_send(self, *args: Any) -> None:
        with self._lock:
            self._conn.mav.command_long_send(*args)


class LinkReader:
    """Reads many UDP links: by ``poll`` from a loop, else on a thread of its own.

    The links of a ``SharedEndpoint`` are read through it (one socket for all of them), and
    all by the same reader.

    The thread waits on all the links' sockets and drains the ready ones, unless
    ``poll`` ran within the last 50 ms (see the module docstring). Either way each
    link is checked for heartbeat loss every 0.1 s. The thread ends when the last
    link is removed (``VehicleLink.close``) or on ``close``.
    """

    def __init__(self, links: Sequence[VehicleLink]) -> None:
        bad = [link.cfg.sysid for link in links if not link.datagram]
        if bad:
            raise ValueError(f"LinkReader reads UDP links only; vehicle(s) {bad} are not")
        self._links: list[VehicleLink] = list(links)
        self._selector = selectors.DefaultSelector()
        # Held while links are being read, so a link closes only between two reads.
        self._busy = threading.Lock()
        self._closed = False
        self._wake = threading.Event()
        self._polled_at = -float("inf")
        self._checked_at = -float("inf")
        self._thread = threading.Thread(target=self._run, name="links", daemon=True)
        self._endpoints: dict[SharedEndpoint, int] = {}   # -> links of it this reader reads
        for link in links:
            if link._shared is not None and link._shared._reader not in (None, self):
                raise ValueError(f"vehicle {link.cfg.sysid}: its shared endpoint {link._shared.endpoint} is "
                                 "read by another LinkReader")
        for link in self._links:
            self._register(link)

    def _register(self, link: VehicleLink) -> None:
        """Read ``link``: its socket, or its shared endpoint's once for all of the endpoint's links."""
        link._reader = self
        shared = link._shared
        if shared is None:
            self._selector.register(link._selectable(), selectors.EVENT_READ, link)
            return
        if shared not in self._endpoints:
            shared._reader = self
            self._selector.register(shared.socket, selectors.EVENT_READ, shared)
        self._endpoints[shared] = self._endpoints.get(shared, 0) + 1

    def add(self, link: VehicleLink) -> None:
        """Read ``link`` too (a UDP link not read by any other reader)."""
        if not link.datagram:
            raise ValueError(f"LinkReader reads UDP links only; vehicle {link.cfg.sysid} is not")
        with self._busy:
            if link not in self._links:
                self._links.append(link)
                self._register(link)

    def start(self) -> LinkReader:
        """Start the reading thread; returns this reader."""
        self._thread.start()
        return self

    def remove(self, link: VehicleLink) -> None:
        """Stop reading ``link`` (before its socket closes); the last one ends the thread."""
        with self._busy:
            if link in self._links:
                self._links.remove(link)
                link._reader = None
                shared = link._shared
                if shared is None:
                    self._selector.unregister(link._selectable())
                else:
                    self._endpoints[shared] -= 1
                    if not self._endpoints[shared]:
                        del self._endpoints[shared]
                        self._selector.unregister(shared.socket)
                        shared._reader = None
            if not self._links:
                self._closed = True
                self._wake.set()
        if self._closed and self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(2.0)

    def close(self) -> None:
        """End the reading thread (waiting up to 2 s for it); the links stay open."""
        with self._busy:
            self._closed = True
            self._wake.set()
        if self._thread.is_alive():
            self._thread.join(2.0)

    def poll(self) -> None:
        """Read every link with data now, on the calling thread (a loop calls this once per tick)."""
        with self._busy:
            self._polled_at = time.monotonic()
            self._read_locked(self._selector.select(0))
            self._check_locked(self._polled_at)

    def _read_locked(self, ready: list[tuple[selectors.SelectorKey, int]]) -> None:
        """One datagram from each ready link, then again from those still ready.

        At most ``_DRAIN_MAX`` rounds. Asking ``epoll`` again (one call for all the links) is cheaper than
        reading each link until its socket says it is empty (an exception per link).
        """
        for _ in range(_DRAIN_MAX):
            if not ready:
                return
            for key, _ in ready:
                source = key.data   # a VehicleLink, or a SharedEndpoint for all of its links
                if source._reader is self:
                    source.read_one()
            ready = self._selector.select(0)

    def _check_locked(self, now: float) -> None:
        if now - self._checked_at >= 0.1:
            self._checked_at = now
            for link in self._links:
                link.check_loss()
            for shared in self._endpoints:
                shared.check()

    def _run(self) -> None:
        while not self._closed:
            if time.monotonic() - self._polled_at < _POLLED_S:
                self._wake.wait(_POLLED_S)
                continue
            events = self._selector.select(timeout=_POLLED_S)
            with self._busy:
                self._read_locked(events)
                self._check_locked(time.monotonic())
        self._selector.close()


@dataclass
class EndpointStats(FrameStats):
    """Receive counters of a ``SharedEndpoint``: what reached none of its vehicles' links.

    The framer's counters (``protocol.mavlink.FrameStats``) count only datagrams from the
    router that hold no whole frame; frames of a known sysid are counted by its link
    (``LinkStats``).

    Attributes
    ----------
    datagrams : int
        UDP datagrams read, strangers' included.
    stranger : int
        Datagrams from an address the endpoint does not answer, dropped; before the first
        heartbeat pins it every datagram is one (those are not reported in the log).
    stranger_sysids : dict of int to int
        Frames from the answered address of systems that are none of the endpoint's
        vehicles, by sysid; dropped unparsed and never answered.
    pins : int
        Times the endpoint chose the address it answers.
    """

    datagrams: int = 0
    stranger: int = 0
    stranger_sysids: dict[int, int] = field(default_factory=dict)
    pins: int = 0


_ENDPOINT_REPORTED = ("garbage", "truncated", "stranger")
"""The ``EndpointStats`` counters an endpoint reports in its log when they grow (and ``stranger_sysids``)."""


class SharedEndpoint:
    """One UDP endpoint that several vehicles' links share: a router or a mesh radio before them.

    MAVProxy, mavlink-router or a radio carry several sysids over one address. The endpoint owns
    the socket; each ``VehicleLink`` on it (``VehicleLink(cfg, shared=endpoint)``, or
    ``open_links``) keeps its own pymavlink connection over that socket: its parser, its signing
    state (key, link id, timestamps) and its sequence numbers, so every vehicle is verified with
    its own key and signs its own stream. Each datagram is cut by its frames' source systems
    (``protocol.mavlink.system_segments``) and each run handed to the link of that sysid, which
    parses it as its own datagram; runs of other sysids are counted by sysid
    (``EndpointStats.stranger_sysids``) and dropped unparsed. Link loss, clock estimation,
    tlogs and ``LinkStats`` stay per vehicle.

    Pinning (``udpin``): the endpoint answers one address for all its vehicles, the source of
    the first valid HEARTBEAT of any of its vehicles' autopilots (signed, for a vehicle with a
    signing key). It moves on such a heartbeat from another address once every one of its
    vehicles' links is down, or at any time on a heartbeat signed with that vehicle's key;
    everything else from another address is a stranger's, counted and dropped unanswered. A
    ``udpout`` endpoint sends to its address and reads every datagram, as a ``udpout`` link.

    Parameters
    ----------
    endpoint : str
        The endpoint every one of its links has in its ``LinkConfig`` (``udpin:`` or ``udpout:``).
    """

    def __init__(self, endpoint: str) -> None:
        ep = parse_endpoint(endpoint)
        if ep.kind not in ("udpin", "udpout"):
            raise ValueError(f"endpoint {endpoint!r}: only udpin and udpout endpoints can be shared")
        self.endpoint = endpoint
        self._parsed = ep
        self._conn = connect(ep)
        self.socket: socket.socket = self._conn.port
        self._pinned = _PinnedPeer(self.socket) if ep.kind == "udpin" else None
        self._write: Callable[[bytes], None] = (self._pinned.write if self._pinned is not None
                                                 else self._conn.write)
        self._links: dict[int, VehicleLink] = {}
        self._opened = 0   # connections handed out and not released yet
        self._stats = EndpointStats()
        self._reported = EndpointStats()
        self._reported_at = time.monotonic()
        self._reader: LinkReader | None = None

    def __repr__(self) -> str:
        return f"SharedEndpoint({self.endpoint!r}, sysids={self.sysids})"

    @property
    def sysids(self) -> list[int]:
        """The sysids of the links on this endpoint, in the order they joined."""
        return list(self._links)

    @property
    def peer(self) -> tuple[str, int] | None:
        """The (host, port) a ``udpin`` endpoint answers; None before its first heartbeat, or ``udpout``."""
        return self._pinned.addr if self._pinned is not None else None

    def stats(self) -> EndpointStats:
        """A copy of this endpoint's own receive counters (see ``EndpointStats``)."""
        out = replace_dataclass(self._stats)
        out.stranger_sysids = dict(self._stats.stranger_sysids)
        return out

    def kernel_drops(self) -> int | None:
        """Datagrams the kernel dropped unread on the shared socket (Linux); None elsewhere."""
        return kernel_drops(self.socket)

    def _connection(self, cfg: LinkConfig) -> Any:
        """A pymavlink connection of its own on the shared socket, for the link of ``cfg``."""
        if parse_endpoint(cfg.endpoint) != self._parsed:
            raise ValueError(f"vehicle {cfg.sysid}: endpoint {cfg.endpoint!r} is not {self.endpoint!r}")
        if cfg.sysid in self._links:
            raise ValueError(f"vehicle {cfg.sysid} already has a link on {self.endpoint}")
        for other in self._links.values():
            if (cfg.signing_key is not None and other.cfg.signing_key == cfg.signing_key
                    and other.cfg.link_id == cfg.link_id):
                # A router may hand a vehicle another's frames (MAVProxy sends a frame without a
                # target, as a HEARTBEAT, to its first vehicle): with one key and one link id the
                # two timestamp counters would make one stream, and the vehicle would refuse its
                # own frames as replays.
                raise ValueError(f"vehicles {other.cfg.sysid} and {cfg.sysid} on {self.endpoint} sign with "
                                 f"one key and one link id ({cfg.link_id}); give each its own link_id")
        self._opened += 1
        return shared_connection(self.socket, self._write, address=self.endpoint, release=self._release)

    def _add(self, link: VehicleLink) -> None:
        self._links[link.cfg.sysid] = link

    def _release(self) -> None:
        """One link's connection closed: drop closed links; the last one closes the socket."""
        self._links = {k: v for k, v in self._links.items() if not v._stop.is_set()}
        self._opened -= 1
        if self._opened <= 0:
            self._conn.close()

    def read_one(self) -> bool:
        """Take one datagram from the shared socket, if there is one, and hand its frames out by sysid.

        Never blocks, never raises; False when there was nothing to read.
        """
        try:
            data, addr = self.socket.recvfrom(_UDP_MAX)
        except (BlockingIOError, InterruptedError):
            return False
        except OSError as exc:
            log.debug("endpoint %s: recv: %s", self.endpoint, exc)
            return True
        self._stats.datagrams += 1
        segments = system_segments(data)
        done = -1
        pinned = self._pinned
        if pinned is not None and addr != pinned.addr:
            done = self._try_pin(pinned, segments, addr)
            if done < 0:
                self._stats.stranger += 1
                return True
        for i, seg in enumerate(segments):
            if i == done:
                continue
            link = self._links.get(seg.sysid) if seg.sysid is not None else None
            if link is not None:
                link._take(seg.data)
            elif seg.sysid is None:
                # No whole frame: counted by the framer as garbage or truncated, no link's parser touched.
                parse_datagram(self._conn.mav, seg.data, self._stats)
            else:
                known = self._stats.stranger_sysids
                known[seg.sysid] = known.get(seg.sysid, 0) + seg.frames
        return True

    def _try_pin(self, pinned: _PinnedPeer, segments: list[Any], addr: tuple[str, int]) -> int:
        """Pin to ``addr`` if a segment holds a heartbeat that may move the endpoint; its index, else -1.

        That segment's messages are handled here (its frames moved its link's signing state).
        """
        links = list(self._links.values())
        any_up = any(link._up_now() for link in links)
        for i, seg in enumerate(segments):
            link = self._links.get(seg.sysid) if seg.sysid is not None else None
            if link is None:
                continue
            signed = link._signing is not None
            if (any_up and not signed) or not could_hold_heartbeat(seg.data, link.cfg.sysid, _AUTOPILOT,
                                                                   signed=signed):
                continue
            scratch = LinkStats()
            msgs = link._parse(seg.data, scratch)
            if not any(link._pins(m) for m in msgs):
                continue
            link._stats.datagrams += 1
            link._stats.add_frames(scratch)
            self._pin(pinned, addr, link)
            for msg in msgs:
                link._receive(msg)
            return i
        return -1

    def _pin(self, pinned: _PinnedPeer, addr: tuple[str, int], by: VehicleLink) -> None:
        before, pinned.addr = pinned.addr, (addr[0], addr[1])
        self._stats.pins += 1
        where = _address(addr)
        if before is None:
            # Its vehicles' telemetry before this heartbeat was a stranger's too: counted, not reported.
            self._reported.stranger = self._stats.stranger
            log.info("endpoint %s (vehicles %s): answering %s, where vehicle %d's heartbeat comes from",
                     self.endpoint, ", ".join(map(str, self.sysids)), where, by.cfg.sysid)
        else:
            why = "signed heartbeat" if by._signing else "heartbeat after every link was lost"
            log.warning("endpoint %s: answering %s instead of %s (vehicle %d's %s)", self.endpoint, where,
                        _address(before), by.cfg.sysid, why)

    def check(self) -> None:
        """Log what the endpoint dropped since its last report, at most every 10 s and only if anything."""
        now = time.monotonic()
        if now - self._reported_at < _REPORT_S:
            return
        st, last = self._stats, self._reported
        grown = [f"{name} {getattr(st, name) - getattr(last, name)}" for name in _ENDPOINT_REPORTED
                 if getattr(st, name) != getattr(last, name)]
        grown += [f"sysid {k} {n - last.stranger_sysids.get(k, 0)} frames"
                  for k, n in sorted(st.stranger_sysids.items()) if n != last.stranger_sysids.get(k, 0)]
        if not grown:
            return
        log.warning("endpoint %s: dropped in the last %.0f s: %s (answering %s)", self.endpoint,
                    now - self._reported_at, ", ".join(grown),
                    _address(self.peer) if self._pinned is not None else self.endpoint)
        self._reported, self._reported_at = self.stats(), now


def endpoint_report(shared: SharedEndpoint) -> dict[str, Any]:
    """One flat dict of a shared endpoint's counters: what ``gcs serve`` logs as ``endpoint-stats`` at exit.

    ``endpoint``, ``sysids`` (its vehicles), ``peer`` (``host:port`` it answers, or None), every
    ``EndpointStats`` counter (``stranger_sysids`` keyed by sysid as text) and ``kernel_drops``
    (of the shared socket). Read it before the last of its links closes.
    """
    st = shared.stats()
    peer = shared.peer
    out: dict[str, Any] = {"endpoint": shared.endpoint, "sysids": shared.sysids,
                           "peer": None if peer is None else f"{peer[0]}:{peer[1]}"}
    out.update(asdict(st))
    out["stranger_sysids"] = {str(k): n for k, n in sorted(st.stranger_sysids.items())}
    out["kernel_drops"] = shared.kernel_drops()
    return out


def open_links(cfgs: Sequence[LinkConfig], factory: Callable[..., VehicleLink] = VehicleLink
               ) -> list[VehicleLink]:
    """Open the links of a fleet: vehicles whose endpoints are the same share one ``SharedEndpoint``.

    Parameters
    ----------
    cfgs : sequence of LinkConfig
        One per vehicle. Endpoints are the same when they parse the same (``udp:`` is ``udpin:``).
    factory : callable
        Opens one link: ``factory(cfg)``, and ``factory(cfg, shared=endpoint)`` on a shared one
        (``VehicleLink`` or a subclass).

    Returns
    -------
    list of VehicleLink
        In the order of ``cfgs``; closing every one of a shared endpoint's links closes its socket.
    """
    groups: dict[Any, list[LinkConfig]] = {}
    for cfg in cfgs:
        groups.setdefault(parse_endpoint(cfg.endpoint), []).append(cfg)
    shared = {ep: SharedEndpoint(members[0].endpoint) for ep, members in groups.items() if len(members) > 1}
    links: list[VehicleLink] = []
    try:
        for cfg in cfgs:
            ep = shared.get(parse_endpoint(cfg.endpoint))
            links.append(factory(cfg) if ep is None else factory(cfg, shared=ep))
    except BaseException:
        for link in links:
            link.close()
        for ep in shared.values():
            if ep._opened == 0:
                ep._conn.close()
        raise
    return links


def start_links(links: Sequence[VehicleLink]) -> LinkReader | None:
    """Start reading a fleet's links: every UDP link on one ``LinkReader``, others on their own threads."""
    shared = [link for link in links if link.datagram]
    for link in links:
        if not link.datagram:
            link.start()
    return LinkReader(shared).start() if shared else None
