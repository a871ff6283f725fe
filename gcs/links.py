"""The fleet link manager: one MAVLink link per vehicle (DESIGN.md).

Each ``VehicleLink`` owns a pymavlink connection and a reader thread that keeps
a snapshot of what the vehicle says (HEARTBEAT, LOCAL_POSITION_NED,
ATTITUDE_QUATERNION, EXTENDED_SYS_STATE), queues COMMAND_ACKs for the command
protocol and notices link loss after ``link_loss_s`` of heartbeat silence.
Telemetry is converted to ENU at this edge through ``protocol.frames``.

Commands (arm, take-off, offboard, land) block the calling thread for the
exchange (ACK with retries), so the 100 Hz loop never calls them directly; it
only calls ``send_setpoint``, which never blocks.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from gcs.recorder import TlogWriter
from protocol.frames import ned_to_enu, quat_ned_frd_to_enu_flu, quat_to_euler, yaw_ned_to_enu
from protocol.mavlink import (
    CommandOutcome,
    Px4AutoSubMode,
    Px4MainMode,
    Setpoint,
    SigningKey,
    SigningStats,
    command_long,
    connect,
    decode_heartbeat,
    mavlink,
    setpoint_to_msg,
    setup_signing,
)

__all__ = ["LinkConfig", "VehicleLink", "VehicleSnapshot"]

log = logging.getLogger(__name__)

_LANDED_STATES = {
    mavlink.MAV_LANDED_STATE_UNDEFINED: "undefined",
    mavlink.MAV_LANDED_STATE_ON_GROUND: "on_ground",
    mavlink.MAV_LANDED_STATE_IN_AIR: "in_air",
    mavlink.MAV_LANDED_STATE_TAKEOFF: "takeoff",
    mavlink.MAV_LANDED_STATE_LANDING: "landing",
}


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
    """Rate asked for LOCAL_POSITION_NED and ATTITUDE_QUATERNION when the link comes up."""


@dataclass(frozen=True)
class VehicleSnapshot:
    """What the ground station last heard from one vehicle (ENU/FLU, SI, monotonic seconds)."""

    sysid: int
    link_up: bool = False
    discovered: bool = False
    last_heartbeat_s: float | None = None
    mode: str = "UNKNOWN"
    armed: bool = False
    landed_state: str = "undefined"
    pos_enu: tuple[float, float, float] | None = None
    vel_enu: tuple[float, float, float] | None = None
    pos_time_s: float | None = None
    q_enu_flu: tuple[float, float, float, float] | None = None
    yaw_enu: float | None = None
    statustext: tuple[str, ...] = ()
    rejected_packets: int = 0
    bad_packets: int = 0
    setpoints_sent: int = 0
    link_losses: int = 0


def _triple(a: Any) -> tuple[float, float, float]:
    v = np.asarray(a, dtype=float)
    return float(v[0]), float(v[1]), float(v[2])


@dataclass
class _State:
    snap: VehicleSnapshot
    statustext: list[str] = field(default_factory=list)


class VehicleLink:
    """A MAVLink link to one vehicle, with its reader thread.

    ``clock`` is the monotonic time source (injectable so tests and lockstep runs
    can drive it).
    """

    def __init__(self, cfg: LinkConfig, clock: Callable[[], float] = time.monotonic) -> None:
        self.cfg = cfg
        self._clock = clock
        self._conn = connect(cfg.endpoint)
        self._tlog = TlogWriter(cfg.tlog_path) if cfg.tlog_path is not None else None
        self._signing: SigningStats | None = None
        if cfg.signing_key is not None:
            self._signing = setup_signing(self._conn, cfg.signing_key, link_id=cfg.link_id)
        self._lock = threading.Lock()
        self._send_lock = threading.Lock()
        self._cmd_lock = threading.Lock()
        self._acks: queue.Queue[Any] = queue.Queue()
        self._state = _State(VehicleSnapshot(sysid=cfg.sysid))
        self._changed = threading.Condition(self._lock)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read_loop, name=f"link-{cfg.sysid}", daemon=True)
        self._t0 = clock()

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> VehicleLink:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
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
            snap = self._state.snap
            rejected = self._signing.rejected if self._signing else 0
            return replace(snap, statustext=tuple(self._state.statustext[-20:]), rejected_packets=rejected)

    def wait_until(self, cond: Callable[[VehicleSnapshot], bool], timeout_s: float) -> bool:
        """Block until ``cond(snapshot)`` holds or ``timeout_s`` passes; True if it held."""
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while True:
                self._check_loss_locked()
                if cond(self._state.snap):
                    return True
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._changed.wait(min(remaining, 0.1))

    def _check_loss_locked(self) -> None:
        s = self._state.snap
        if s.link_up and s.last_heartbeat_s is not None and \
                self._clock() - s.last_heartbeat_s > self.cfg.link_loss_s:
            log.warning("vehicle %d: link lost (no heartbeat for %.1f s)", self.cfg.sysid,
                        self.cfg.link_loss_s)
            self._state.snap = replace(s, link_up=False, link_losses=s.link_losses + 1)

    # ------------------------------------------------------------------ reader

    def _read_loop(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self._conn.recv_match(blocking=True, timeout=0.1)
            except OSError as exc:
                # A UDP socket reports ICMP port-unreachable from an earlier send
                # as an error on recv; the link is still usable.
                log.debug("vehicle %d: recv: %s", self.cfg.sysid, exc)
                continue
            if msg is not None:
                if self._tlog is not None:
                    self._tlog.write(msg)
                self._handle(msg)
            else:
                with self._lock:
                    self._check_loss_locked()

    def _handle(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            with self._lock:
                s = self._state.snap
                self._state.snap = replace(s, bad_packets=s.bad_packets + 1)
            return
        if msg.get_srcSystem() != self.cfg.sysid:
            return
        if kind == "COMMAND_ACK":
            self._acks.put(msg)
            return
        now = self._clock()
        with self._changed:
            s = self._state.snap
            if kind == "HEARTBEAT" and msg.get_srcComponent() == mavlink.MAV_COMP_ID_AUTOPILOT1:
                hb = decode_heartbeat(msg)
                if not s.link_up:
                    log.info("vehicle %d: link up (%s)", self.cfg.sysid, hb.mode)
                    self._request_telemetry()
                s = replace(s, link_up=True, discovered=True, last_heartbeat_s=now, mode=hb.mode,
                            armed=hb.armed)
            elif kind == "LOCAL_POSITION_NED":
                s = replace(s, pos_enu=_triple(ned_to_enu([msg.x, msg.y, msg.z])),
                            vel_enu=_triple(ned_to_enu([msg.vx, msg.vy, msg.vz])), pos_time_s=now)
            elif kind == "ATTITUDE_QUATERNION":
                q = quat_ned_frd_to_enu_flu([msg.q1, msg.q2, msg.q3, msg.q4])
                yaw = float(quat_to_euler(q)[2])
                s = replace(s, q_enu_flu=(float(q[0]), float(q[1]), float(q[2]), float(q[3])), yaw_enu=yaw)
            elif kind == "ATTITUDE" and s.q_enu_flu is None:
                s = replace(s, yaw_enu=float(yaw_ned_to_enu(msg.yaw)))
            elif kind == "EXTENDED_SYS_STATE":
                s = replace(s, landed_state=_LANDED_STATES.get(msg.landed_state, "undefined"))
            elif kind == "STATUSTEXT":
                text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
                self._state.statustext.append(text)
                log.info("vehicle %d says: %s", self.cfg.sysid, text)
            else:
                return
            self._state.snap = s
            self._changed.notify_all()

    def _request_telemetry(self) -> None:
        """Ask for position and attitude at ``telemetry_hz`` (PX4 sends 30 Hz by default).

        Fire and forget from the reader thread: the ACK goes to the command queue
        and is drained by the next command; a vehicle that refuses keeps its rate.
        """
        interval_us = 1e6 / self.cfg.telemetry_hz
        with self._send_lock:
            for msg_id in (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                           mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION):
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
        return self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0 if arm else 0.0,))

    def takeoff(self) -> CommandOutcome:
        """Take off to the vehicle's MIS_TAKEOFF_ALT (PX4 semantics: NaN parameters)."""
        return self.command(mavlink.MAV_CMD_NAV_TAKEOFF)

    def land(self) -> CommandOutcome:
        return self.command(mavlink.MAV_CMD_NAV_LAND)

    def set_mode(self, main: int, sub: int = 0) -> CommandOutcome:
        flags = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        return self.command(mavlink.MAV_CMD_DO_SET_MODE, (float(flags), float(main), float(sub)))

    def offboard(self) -> CommandOutcome:
        return self.set_mode(Px4MainMode.OFFBOARD)

    def hold(self) -> CommandOutcome:
        return self.set_mode(Px4MainMode.AUTO, Px4AutoSubMode.LOITER)

    # ------------------------------------------------------------------ setpoints

    def send_setpoint(self, sp: Setpoint) -> None:
        """Send one SET_POSITION_TARGET_LOCAL_NED now (ENU in, NED on the wire); never blocks long."""
        if not sp.is_finite():
            raise ValueError(f"refusing to send a non-finite setpoint to vehicle {self.cfg.sysid}: {sp}")
        ms = int((self._clock() - self._t0) * 1000)
        msg = setpoint_to_msg(sp, self.cfg.sysid, mavlink.MAV_COMP_ID_AUTOPILOT1, ms)
        with self._send_lock:
            self._conn.mav.send(msg)
        with self._lock:
            s = self._state.snap
            self._state.snap = replace(s, setpoints_sent=s.setpoints_sent + 1)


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
