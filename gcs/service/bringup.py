"""The fleet's sequences around the loop: bring-up into offboard, and landing.

Each vehicle has a bring-up sequencer on a thread of its own: arm, take off, let
the loop stream setpoints, then ask for OFFBOARD through the command protocol
(ACK with retries), and start over whenever the vehicle drops out of offboard
or loses its link. Commands block for their exchange, so they never run on the
loop's thread; the loop learns what a sequencer reached from ``Fleet``
(``streaming``, ``active``) and tells it what the tick saw (``notice``).

Landing ends a vehicle's mission: it is never brought up again. ``Fleet.land``
starts landings while the loop runs (a vehicle home after the decision, or
outside the team at the decision); ``Fleet.land_all`` lands every other one where
it is and waits for all of them, when the loop has ended.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Collection, Mapping, Sequence

from gcs.service.links import VehicleLink, VehicleSnapshot

__all__ = ["Fleet"]

log = logging.getLogger(__name__)

_TAKEOFF_TIMEOUT_S = 30.0
_OFFBOARD_TIMEOUT_S = 5.0
_LAND_TIMEOUT_S = 40.0
_STREAM_BEFORE_OFFBOARD = 10  # setpoints streamed before asking for OFFBOARD, as PX4 requires a stream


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


class Fleet:
    """The team's vehicles over their links: one bring-up sequencer each, and their landings.

    Parameters
    ----------
    links : sequence of VehicleLink
        One link per vehicle, in the deployment's order; the caller starts reading them
        and closes them.
    setpoint_hz : float
        The loop's setpoint rate, Hz: how long a sequencer waits for the stream PX4
        wants before OFFBOARD.
    """

    def __init__(self, links: Sequence[VehicleLink], setpoint_hz: float) -> None:
        self._vehicles = [_Vehicle(link, setpoint_hz) for link in links]
        self._landings: list[threading.Thread] = []
        self.links: Mapping[int, VehicleLink] = {v.sysid: v.link for v in self._vehicles}
        """Every vehicle's link by sysid, in the deployment's order."""

    def start(self, stop: threading.Event) -> None:
        """Start every vehicle's bring-up sequencer; they run until ``stop`` or the vehicle's landing."""
        for v in self._vehicles:
            v.thread = threading.Thread(target=_bring_up, args=(v, stop), name=f"bringup-{v.sysid}",
                                        daemon=True)
            v.thread.start()

    def join(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` (s) for each bring-up sequencer to end (after ``stop``)."""
        for v in self._vehicles:
            if v.thread is not None:
                v.thread.join(timeout_s)

    # ------------------------------------------------------------------ what the loop asks

    def in_mission(self) -> dict[int, VehicleLink]:
        """The links of the vehicles not landing: those that get setpoints."""
        return {v.sysid: v.link for v in self._vehicles if not v.done.is_set()}

    def streaming(self, snaps: Mapping[int, VehicleSnapshot]) -> list[int]:
        """Vehicles hovering for the loop's setpoints (``snaps``: this tick's, by sysid), link up."""
        return [v.sysid for v in self._vehicles
                if v.ready.is_set() and not v.done.is_set() and snaps[v.sysid].link_up]

    def active(self, snaps: Mapping[int, VehicleSnapshot]) -> list[int]:
        """Vehicles in OFFBOARD under the loop's setpoints, link up: the team."""
        return [v.sysid for v in self._vehicles
                if v.active.is_set() and not v.done.is_set() and snaps[v.sysid].link_up]

    def notice(self, snaps: Mapping[int, VehicleSnapshot]) -> None:
        """Wake the sequencer of each team member that this tick saw out of OFFBOARD or off its link."""
        for v in self._vehicles:
            s = snaps[v.sysid]
            if v.active.is_set() and (s.mode != "OFFBOARD" or not s.link_up):
                v.dropped.set()

    # ------------------------------------------------------------------ landing

    def land(self, sysids: Collection[int]) -> None:
        """Start landing each of ``sysids`` whose landing has not started yet; returns at once."""
        for v in self._vehicles:
            if v.sysid in sysids and not v.done.is_set():
                v.done.set()  # before the thread runs, so the next tick does not start a second one
                t = threading.Thread(target=_land, args=(v,), name=f"land-{v.sysid}", daemon=True)
                t.start()
                self._landings.append(t)

    def all_landing(self) -> bool:
        """Whether every vehicle's landing has started."""
        return all(v.done.is_set() for v in self._vehicles)

    def land_all(self) -> None:
        """Land every vehicle not landing yet, in parallel, and wait for every landing to end."""
        self.land([v.sysid for v in self._vehicles])
        for t in self._landings:
            t.join(_LAND_TIMEOUT_S + 5)


def _wait(cond: Callable[[], bool], timeout_s: float, stop: threading.Event) -> bool:
    deadline = time.monotonic() + timeout_s
    while not stop.is_set():
        if cond():
            return True
        if time.monotonic() > deadline:
            return False
        stop.wait(0.05)
    return False


def _airborne(s: VehicleSnapshot) -> bool:
    return s.armed and s.landed_state in ("in_air", "takeoff") and s.mode in ("AUTO.LOITER", "OFFBOARD")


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
        # would wake every vehicle's thread 20 times a second, each taking the GIL from the
        # loop. The check once a second covers a loop that is not running.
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
