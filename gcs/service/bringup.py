"""The fleet's sequences around the loop: bring-up into offboard, and landing.

Each vehicle has a bring-up sequencer on a thread of its own: arm, take off, let
the loop stream setpoints, then ask for OFFBOARD through the command protocol
(ACK with retries), and start over whenever the vehicle drops out of offboard,
loses its link or reports a failure. Commands block for their exchange, so they never
run on the loop's thread; the loop learns what a sequencer reached from ``Fleet``
(``streaming``, ``active``) and tells it what the tick saw (``notice``).

Reported failures (``gcs.service.links.reported_failure``): a vehicle whose HEARTBEAT says
MAV_STATE_CRITICAL, EMERGENCY or FLIGHT_TERMINATION (PX4: a failsafe acting, a flight
terminated) or whose position stopped while its autopilot speaks leaves the team in the tick
that sees it, whatever its mode, and is neither streamed to nor brought up again until it
reports none: a vehicle PX4 is saving is not taken back from its failsafe.

Take-over: a ground station may start against a team already flying (a restarted
``gcs serve``), and a vehicle's first message may be any of its streams. So before
it commands anything, a sequencer learns the vehicle's state -- heartbeat (mode,
armed), landed state (EXTENDED_SYS_STATE) and position -- waiting up to
``_LEARN_TIMEOUT_S`` after link up for all three. Without a landed state by then it
decides from armed and altitude (airborne when armed and more than
``_AIRBORNE_ALT_M`` up), and says so. An airborne vehicle in Hold, Land or Offboard
is taken over where it is: no arming, no take-off, the loop streams hold setpoints
at its position and it is switched to OFFBOARD. Only a vehicle on the ground is
armed and taken off. The decision depends on that state alone, not on the order
its messages came in.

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

from gcs.service.links import VehicleLink, VehicleSnapshot, reported_failure
from protocol.mavlink import mavlink

__all__ = ["Fleet"]

log = logging.getLogger(__name__)

_TAKEOFF_TIMEOUT_S = 30.0
_OFFBOARD_TIMEOUT_S = 5.0
_LAND_TIMEOUT_S = 40.0
_STREAM_BEFORE_OFFBOARD = 10  # setpoints streamed before asking for OFFBOARD, as PX4 requires a stream
# Long enough for every stream of a PX4 vehicle to have spoken once after link up (EXTENDED_SYS_STATE
# comes at 2 Hz, a heartbeat at 1 Hz), short against a vehicle's offboard-loss failsafe.
_LEARN_TIMEOUT_S = 3.0
# A vehicle without a landed state is airborne when armed and higher than this above the ground
# (ENU z = 0): above a vehicle standing on its feet, and no higher than the default altitude floor
# (safety.min_altitude_m) the team flies above.
_AIRBORNE_ALT_M = 0.3
_FLYING_STATES = ("in_air", "takeoff", "landing")
# Modes an airborne vehicle is taken over from; any other (RTL, an operator's) is left alone.
_TAKEOVER_MODES = ("AUTO.LOITER", "AUTO.LAND", "OFFBOARD")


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
        self.failure: str | None = None   # the failure it reports, as the loop last saw it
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
        """Vehicles hovering for the loop's setpoints (``snaps``: this tick's, by sysid), fit to fly."""
        return [v.sysid for v in self._vehicles
                if v.ready.is_set() and not v.done.is_set() and _fit(snaps[v.sysid])]

    def active(self, snaps: Mapping[int, VehicleSnapshot]) -> list[int]:
        """Vehicles in OFFBOARD under the loop's setpoints, link up, no failure reported: the team."""
        return [v.sysid for v in self._vehicles
                if v.active.is_set() and not v.done.is_set() and _fit(snaps[v.sysid])]

    def notice(self, snaps: Mapping[int, VehicleSnapshot]) -> None:
        """Wake the sequencer of each team member this tick saw out of OFFBOARD, off its link or failed.

        A failure a vehicle starts or stops reporting is logged here, once.
        """
        for v in self._vehicles:
            s = snaps[v.sysid]
            failure = reported_failure(s)
            if failure != v.failure:
                if failure is not None:
                    log.warning("vehicle %d: reports %s (%s, mode %s, %s): out of the team while it does",
                                v.sysid, failure.replace("_", " "), _state_name(s.system_status), s.mode,
                                "armed" if s.armed else "disarmed")
                else:
                    log.info("vehicle %d: reports no failure any more", v.sysid)
                v.failure = failure
            if v.active.is_set() and (s.mode != "OFFBOARD" or not s.link_up or failure is not None):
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


def _fit(s: VehicleSnapshot) -> bool:
    """Link up and no failure reported: a vehicle the station may fly."""
    return s.link_up and reported_failure(s) is None


def _state_name(system_status: int) -> str:
    entry = mavlink.enums["MAV_STATE"].get(system_status)
    return entry.name if entry is not None else f"MAV_STATE {system_status}"


def _known(s: VehicleSnapshot) -> bool:
    """Whether the snapshot holds all a take-over decides on: heartbeat, landed state, position."""
    return s.link_up and s.landed_state != "undefined" and s.pos_enu is not None


def _airborne(s: VehicleSnapshot) -> bool | None:
    """Whether the vehicle flies: by its landed state, else by armed and altitude; None if unknown.

    A disarmed vehicle is on the ground whatever else it says. ``"undefined"`` is no landed
    state (none received, or the vehicle does not know); then an armed vehicle flies when it is
    more than ``_AIRBORNE_ALT_M`` (m) up, and without a position that cannot be told.
    """
    if not s.armed:
        return False
    if s.landed_state != "undefined":
        return s.landed_state in _FLYING_STATES
    if s.pos_enu is None:
        return None
    return s.pos_enu[2] > _AIRBORNE_ALT_M


def _learn(v: _Vehicle, stop: threading.Event) -> VehicleSnapshot:
    """The vehicle's snapshot once it holds a heartbeat, a landed state and a position.

    Waits up to ``_LEARN_TIMEOUT_S`` (s) for them; after that the snapshot as it is, with
    what is missing logged.
    """
    link = v.link
    if _wait(lambda: _known(link.snapshot()) or not link.snapshot().link_up, _LEARN_TIMEOUT_S, stop):
        return link.snapshot()
    snap = link.snapshot()
    if snap.link_up and snap.landed_state == "undefined":
        alt = "no position" if snap.pos_enu is None else f"{snap.pos_enu[2]:.2f} m up"
        log.warning("vehicle %d: no landed state (EXTENDED_SYS_STATE) %.0f s after link up: deciding "
                    "from armed and altitude (%s, %s)", v.sysid, _LEARN_TIMEOUT_S,
                    "armed" if snap.armed else "disarmed", alt)
    return snap


def _take_over(v: _Vehicle, stop: threading.Event) -> bool:
    """Get the vehicle hovering for the loop's setpoints; True once it is (False: try again).

    An airborne vehicle is taken where it is (in Hold or Land; from a take-off once it holds);
    one on the ground is armed if needed and taken off.
    """
    link = v.link
    snap = _learn(v, stop)
    if not snap.link_up or stop.is_set():
        return False
    flying = _airborne(snap)
    if flying is None:
        log.warning("vehicle %d: armed in %s, with neither landed state nor position: not commanding "
                    "it until they are known", v.sysid, snap.mode)
        stop.wait(1.0)
        return False
    if not flying:
        return _take_off(v, snap, stop)
    how = f"landed state {snap.landed_state}" if snap.landed_state != "undefined" else "armed and altitude"
    alt = f"{snap.pos_enu[2]:.2f} m" if snap.pos_enu is not None else "unknown altitude"
    if snap.mode == "AUTO.TAKEOFF":
        # Someone's take-off (an earlier ground station's): let it end in Hold, then take it.
        log.info("vehicle %d: airborne in AUTO.TAKEOFF (%s, %s): waiting for it to hold", v.sysid, how, alt)
        if not _wait(lambda: link.snapshot().mode != "AUTO.TAKEOFF", _TAKEOFF_TIMEOUT_S, stop):
            return False
        return _take_over(v, stop)
    if snap.mode not in _TAKEOVER_MODES:
        log.warning("vehicle %d: airborne in %s (%s, %s): not taking it from that mode; waiting for "
                    "Hold, Land or Offboard", v.sysid, snap.mode, how, alt)
        _wait(lambda: link.snapshot().mode != snap.mode or not link.snapshot().link_up, 5.0, stop)
        return False
    if snap.mode == "AUTO.LAND":
        log.warning("vehicle %d: landing (AUTO.LAND) but still airborne at %s (%s): taking it over in "
                    "place, without arming or take-off", v.sysid, alt, how)
    else:
        log.info("vehicle %d: airborne in %s at %s (%s): taking it over in place, without arming or "
                 "take-off", v.sysid, snap.mode, alt, how)
    return True


def _take_off(v: _Vehicle, snap: VehicleSnapshot, stop: threading.Event) -> bool:
    """Arm (unless armed) and take off a vehicle on the ground; True once it holds at altitude."""
    link = v.link
    # Disarmed decides alone: the landed state may still be the one heard before a link loss.
    if not snap.armed:
        why = "disarmed"
    elif snap.landed_state != "undefined":
        why = f"armed, landed state {snap.landed_state}"
    else:
        why = "armed, by altitude"
    log.info("vehicle %d: on the ground (%s): arming and taking off", v.sysid, why)
    if not snap.armed:
        out = link.arm()
        if not out.ok:
            log.warning("vehicle %d: arm %s; retrying", v.sysid, out.name)
            stop.wait(1.0)
            return False
    out = link.takeoff()
    if not out.ok:
        log.warning("vehicle %d: take-off %s; retrying", v.sysid, out.name)
        stop.wait(1.0)
        return False
    # The ACK comes before the mode changes: first see the take-off start, then end.
    if not _wait(lambda: link.snapshot().mode == "AUTO.TAKEOFF", 5.0, stop) or \
            not _wait(lambda: link.snapshot().mode == "AUTO.LOITER", _TAKEOFF_TIMEOUT_S, stop):
        log.warning("vehicle %d: did not reach the take-off altitude; retrying", v.sysid)
        return False
    return True


def _bring_up(v: _Vehicle, stop: threading.Event) -> None:
    """Take over or take off, then hand over to offboard; again whenever the vehicle drops out."""
    link = v.link
    while not stop.is_set() and not v.done.is_set():
        if not link.wait_until(_fit, 0.5):
            continue
        snap = link.snapshot()
        if snap.mode == "OFFBOARD" and snap.armed:
            # Already under a setpoint stream: nothing to command, whatever else it says.
            v.ready.set()
        else:
            v.active.clear()
            v.ready.clear()
            if not _take_over(v, stop):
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
            if s.mode != "OFFBOARD" or not _fit(s):
                break
            if v.dropped.wait(1.0):
                v.dropped.clear()
        if v.done.is_set():
            break
        if not stop.is_set():
            s = link.snapshot()
            failure = reported_failure(s)
            if failure is not None:
                log.warning("vehicle %d: %s (mode %s); leaving the formation", v.sysid,
                            failure.replace("_", " "), s.mode)
            else:
                log.warning("vehicle %d: left offboard (%s); leaving the formation", v.sysid, s.mode)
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
    failure = reported_failure(snap)
    if failure is not None:
        # Its autopilot is saving it (a failsafe, a termination): a LAND would override that.
        log.info("vehicle %d: reports %s: left to its autopilot, not commanded to land", v.sysid,
                 failure.replace("_", " "))
        v.link.wait_until(lambda s: not s.armed or not s.link_up, _LAND_TIMEOUT_S)
        return
    out = v.link.land()
    log.info("vehicle %d: land %s", v.sysid, out.name)
    v.link.wait_until(lambda s: not s.armed or not s.link_up, _LAND_TIMEOUT_S)
