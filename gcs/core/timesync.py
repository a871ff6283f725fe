"""Vehicle clocks on the ground station's: the offset estimate, and count batches mapped by it.

Pure: numbers in, numbers out; no sockets and no clock reads (docs/architecture.md, "Links").
A vehicle stamps its count batches (``CountBatch.t0``/``t1``) on its own Unix clock, which in
the field can be seconds off the station's; ``gcs.service.links.VehicleLink`` feeds one
``ClockEstimator`` per vehicle from MAVLink, and ``gcs.service.loop.ServeLoop`` maps every
batch through a ``BatchMapper`` before the station checks it (``gcs.core.station``, whose
``future`` and ``overlap`` checks read the station's clock).

The estimate
------------
Four clocks, in seconds: the vehicle's time since boot ``b`` (TIMESYNC's ``tc1``,
SYSTEM_TIME's ``time_boot_ms``), its Unix clock ``b + U``, the station's monotonic clock
``b + B`` and the station's Unix clock, its monotonic clock plus ``W``. Then

    offset = (vehicle Unix) - (station Unix) = U - B - W.

- ``U`` from SYSTEM_TIME, exactly: both its fields are one instant. The newest counts.
- ``B`` from TIMESYNC round trips: a request sent at station monotonic ``m_s``, answered at
  vehicle boot time ``b``, its answer received at ``m_r``, brackets ``B`` in
  ``[m_s - b, m_r - b]``; the midpoint is off by at most half the round trip, whatever the
  two legs' asymmetry. As NTP does, the estimator keeps the last ``window`` round trips and
  uses the one with the smallest round trip; one longer than ``max_rtt_s`` is rejected.
- ``W`` is the station's to pass in (``offset_s``): it moves when the station's Unix clock is
  set, and the estimate follows at once.

A jump: a round trip whose bracket does not meet the bracket in use (beyond
``STEP_TOLERANCE_S`` of drift) means the vehicle's boot clock jumped against the station's (a
reboot, a simulator that dropped time); the older round trips and ``U`` belong to the time
before it and are forgotten. A SYSTEM_TIME whose ``U`` moved by more than
``STEP_TOLERANCE_S`` forgets the round trips likewise. Until both are known again the offset
is None, so a batch is never mapped by half of an old estimate.

The mapping
-----------
``BatchMapper.map`` gives each batch of a vehicle the station's clock, ``t - offset``, with
two rules:

- Adjacent batches stay adjacent: a batch that starts where the vehicle's previous one
  ended (within ``ADJACENT_S``) starts exactly where that one's mapped interval ended, and
  the offset applied moves toward the estimate by at most ``slew`` of the batch's length
  (10 %: 10 ms of a 0.1 s batch), so an estimate that moves by a millisecond never opens a
  gap or makes a genuine batch overlap its predecessor (which the station would refuse). A
  gap on the vehicle's clock is kept as it is. An estimate farther than ``step_s`` from the
  offset applied is taken at once (the vehicle's clock was stepped); a batch that would
  then start before the previous mapped one ended starts where it ended.
- No estimate, no mapping: a vehicle's batches are held, in order, until its offset is
  known, then released in that order; at most ``hold_max`` per vehicle, the oldest dropped
  beyond that (counted, and warned of at the 1st, 10th, 100th ... drop).

A batch that does not move forward (starting before the vehicle's previous one ended: a
copy, or out of order) is mapped by the offset applied and changes nothing, so a replay
cannot disturb the mapping of the genuine batches after it; the station refuses it as an
overlap. Batches of a sysid the caller gives no entry for pass unchanged.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from msgspec.structs import replace

from protocol.topics import CountBatch

__all__ = [
    "ADJACENT_S",
    "HOLD_MAX",
    "MAX_RTT_S",
    "SLEW",
    "STEP_S",
    "STEP_TOLERANCE_S",
    "WINDOW",
    "BatchMapper",
    "ClockEstimator",
]

log = logging.getLogger(__name__)

WINDOW = 8
"""Round trips an estimator keeps (at 1 Hz, the last 8 s): the smallest of them is used."""
MAX_RTT_S = 1.0
"""A TIMESYNC round trip longer than this (s) is rejected: its midpoint could be 0.5 s off."""
STEP_TOLERANCE_S = 0.25
"""How far (s) a sample may stray from the one in use before it counts as a jump of the vehicle's
clocks. A crystal drifts 0.8 ms over a window of round trips (100 ppm) and SYSTEM_TIME rounds to
1 ms, but a vehicle's clock can also stall for a moment against the station's: a busy autopilot
answers late, and a simulator that falls behind real time runs its clock behind until it catches
up. A reboot or a clock being set moves it by seconds. Within this the estimate follows the
round trip of smallest delay, and a batch mapped by it is at most this far off (the station's
``CLOCK_TOLERANCE_S`` is 0.5 s)."""
ADJACENT_S = 1e-6
"""Batches closer than this (s) on the vehicle's clock are adjacent (the station's own tolerance)."""
SLEW = 0.1
"""The most the offset applied to adjacent batches moves per second of batch time (s/s)."""
STEP_S = 0.2
"""An estimate this far (s) from the offset applied is taken at once instead of slewed to."""
HOLD_MAX = 200
"""The most batches held per vehicle until its offset is known (20 s of 10 Hz batches)."""

_LOGGED_COUNTS = frozenset(10**k for k in range(19))


@dataclass(frozen=True, slots=True)
class _RoundTrip:
    """One TIMESYNC round trip as the bracket of B (station monotonic minus vehicle boot, s)."""

    lo_s: float
    hi_s: float

    @property
    def rtt_s(self) -> float:
        return self.hi_s - self.lo_s

    def meets(self, other: _RoundTrip, tolerance_s: float) -> bool:
        return self.lo_s - tolerance_s <= other.hi_s and other.lo_s - tolerance_s <= self.hi_s


class ClockEstimator:
    """One vehicle's clock against the station's, from TIMESYNC and SYSTEM_TIME (module docstring).

    Parameters
    ----------
    window : int
        How many of the last round trips are kept; the one with the smallest round trip is used.
    max_rtt_s : float
        Round trips longer than this (s) are rejected.
    """

    def __init__(self, window: int = WINDOW, max_rtt_s: float = MAX_RTT_S) -> None:
        if window < 1:
            raise ValueError(f"window = {window}: must be >= 1")
        if not (math.isfinite(max_rtt_s) and max_rtt_s > 0):
            raise ValueError(f"max_rtt_s = {max_rtt_s}: must be finite and > 0")
        self._max_rtt_s = max_rtt_s
        self._trips: deque[_RoundTrip] = deque(maxlen=window)
        self._best: _RoundTrip | None = None
        self._unix_minus_boot_s: float | None = None
        self.jumps = 0
        """Jumps of the vehicle's clocks seen (each forgot the samples before it)."""

    def add_round_trip(self, sent_s: float, vehicle_boot_s: float, received_s: float) -> bool:
        """A TIMESYNC round trip: request sent, answered, answer received.

        Parameters
        ----------
        sent_s : float
            When the request left, s on the station's monotonic clock.
        vehicle_boot_s : float
            The answer's ``tc1``: the vehicle's time since boot when it answered, s.
        received_s : float
            When the answer arrived, s on the station's monotonic clock.

        Returns
        -------
        bool
            True if the round trip was taken; False if rejected (not finite, negative or longer
            than ``max_rtt_s``).
        """
        if not (math.isfinite(sent_s) and math.isfinite(vehicle_boot_s) and math.isfinite(received_s)):
            return False
        if not 0.0 <= received_s - sent_s <= self._max_rtt_s:
            return False
        trip = _RoundTrip(sent_s - vehicle_boot_s, received_s - vehicle_boot_s)
        if self._best is not None and not trip.meets(self._best, STEP_TOLERANCE_S):
            # The vehicle's boot clock jumped against ours: what came before is of another epoch.
            self._forget(unix=True)
        self._trips.append(trip)
        self._best = min(self._trips, key=lambda r: r.rtt_s)
        return True

    def add_system_time(self, vehicle_unix_s: float, vehicle_boot_s: float) -> bool:
        """A SYSTEM_TIME: the vehicle's Unix time and its time since boot at one instant.

        Parameters
        ----------
        vehicle_unix_s : float
            ``time_unix_usec`` in s; 0 (the vehicle has no Unix time) is ignored.
        vehicle_boot_s : float
            ``time_boot_ms`` in s.

        Returns
        -------
        bool
            True if taken; False if ignored (no Unix time, or not finite).
        """
        if not (math.isfinite(vehicle_unix_s) and math.isfinite(vehicle_boot_s)) or vehicle_unix_s <= 0.0:
            return False
        u = vehicle_unix_s - vehicle_boot_s
        if self._unix_minus_boot_s is not None and abs(u - self._unix_minus_boot_s) > STEP_TOLERANCE_S:
            self._forget(unix=False)
        self._unix_minus_boot_s = u
        return True

    def _forget(self, *, unix: bool) -> None:
        self.jumps += 1
        self._trips.clear()
        self._best = None
        if unix:
            self._unix_minus_boot_s = None

    @property
    def boot_to_monotonic_s(self) -> float | None:
        """B: station monotonic minus vehicle boot time, s; None before a round trip.

        The midpoint of the bracket of the round trip in use.
        """
        b = self._best
        return None if b is None else 0.5 * (b.lo_s + b.hi_s)

    @property
    def round_trip_s(self) -> float | None:
        """The round trip (s) of the sample in use: B is within half of it; None before one."""
        return None if self._best is None else self._best.rtt_s

    @property
    def unix_minus_boot_s(self) -> float | None:
        """U: the vehicle's Unix clock minus its time since boot, s; None before a SYSTEM_TIME."""
        return self._unix_minus_boot_s

    def offset_s(self, wall_minus_monotonic_s: float) -> float | None:
        """The vehicle's Unix clock minus the station's, s (positive: the vehicle is ahead).

        Parameters
        ----------
        wall_minus_monotonic_s : float
            W: the station's Unix clock minus its monotonic clock, s, now.

        Returns
        -------
        float or None
            ``U - B - W``; None until both a round trip and a SYSTEM_TIME are known.
        """
        b, u = self.boot_to_monotonic_s, self._unix_minus_boot_s
        if b is None or u is None:
            return None
        return u - b - wall_minus_monotonic_s


@dataclass(slots=True)
class _Run:
    """Where a vehicle's mapped batches stand: its last forward batch's end (vehicle and mapped, s)."""

    end_s: float
    end_mapped_s: float
    applied_s: float


class BatchMapper:
    """Count batches from their vehicles' clocks to the station's (module docstring, "The mapping").

    Parameters
    ----------
    hold_max : int
        The most batches held per vehicle while its offset is unknown.
    slew : float
        The most the offset applied to adjacent batches moves per second of batch time, s/s,
        in [0, 0.5].
    step_s : float
        An estimate farther than this (s) from the offset applied is taken at once.
    """

    def __init__(self, hold_max: int = HOLD_MAX, slew: float = SLEW, step_s: float = STEP_S) -> None:
        if hold_max < 1:
            raise ValueError(f"hold_max = {hold_max}: must be >= 1")
        if not 0.0 <= slew <= 0.5:
            raise ValueError(f"slew = {slew}: must be in [0, 0.5]")
        if not (math.isfinite(step_s) and step_s >= 0.0):
            raise ValueError(f"step_s = {step_s}: must be finite and >= 0")
        self._hold_max = hold_max
        self._slew = slew
        self._step_s = step_s
        self._held: dict[int, deque[CountBatch]] = {}
        self._runs: dict[int, _Run] = {}
        self._dropped: dict[int, int] = {}

    def map(self, batches: Iterable[CountBatch], offsets: Mapping[int, float | None]) -> list[CountBatch]:
        """The batches ready for the station, each on the station's clock, in order per vehicle.

        Parameters
        ----------
        batches : iterable of CountBatch
            Newly received batches, on their vehicles' clocks.
        offsets : mapping of int to float or None
            Each known vehicle's clock offset (s, vehicle minus station; None: not known yet),
            by sysid. Batches of a sysid not in it pass unchanged.

        Returns
        -------
        list of CountBatch
            The batches held for vehicles whose offset is now known (oldest first), then the new
            ones that need not wait; a vehicle's come in the order they were received.
        """
        out: list[CountBatch] = []
        for sysid, held in self._held.items():
            off = offsets.get(sysid)
            if held and off is not None:
                out.extend(self._map_one(b, off) for b in held)
                held.clear()
        for b in batches:
            if b.sysid not in offsets:
                out.append(b)
                continue
            off = offsets[b.sysid]
            if off is None:
                self._hold(b)
            else:
                out.append(self._map_one(b, off))
        return out

    def held(self, sysid: int) -> int:
        """How many of ``sysid``'s batches wait for its offset."""
        held = self._held.get(sysid)
        return 0 if held is None else len(held)

    @property
    def dropped(self) -> dict[int, int]:
        """Batches dropped from a full hold so far, by sysid (a vehicle that dropped none is absent)."""
        return dict(self._dropped)

    def _hold(self, b: CountBatch) -> None:
        held = self._held.setdefault(b.sysid, deque())
        if len(held) >= self._hold_max:
            held.popleft()
            n = self._dropped[b.sysid] = self._dropped.get(b.sysid, 0) + 1
            if n in _LOGGED_COUNTS:
                log.warning("sysid %d: no clock offset yet: %d count batches held, the oldest dropped "
                            "(%d so far)", b.sysid, len(held), n)
        held.append(b)

    def _map_one(self, b: CountBatch, offset_s: float) -> CountBatch:
        run = self._runs.get(b.sysid)
        if run is not None and b.t0 < run.end_s - ADJACENT_S:
            # Not forward: mapped as the run stands, which it leaves alone.
            return replace(b, t0=b.t0 - run.applied_s, t1=b.t1 - run.applied_s)
        if run is None or abs(offset_s - run.applied_s) > self._step_s:
            applied = offset_s
            t0, t1 = b.t0 - applied, b.t1 - applied
            if run is not None and t0 < run.end_mapped_s < t1:
                t0 = run.end_mapped_s
        else:
            room = self._slew * (b.t1 - b.t0)
            applied = run.applied_s + min(max(offset_s - run.applied_s, -room), room)
            # The start on the offset the previous batch ended with, the end on the new one.
            t0 = run.end_mapped_s if b.t0 <= run.end_s + ADJACENT_S else b.t0 - run.applied_s
            # An empty batch a rounding before the previous end must not come out inverted.
            t1 = max(b.t1 - applied, t0)
        self._runs[b.sysid] = _Run(b.t1, t1, applied)
        return replace(b, t0=t0, t1=t1)
