"""The ground station's loop body, pure: one call per 10 ms tick, no sockets and no clocks.

``GroundStation`` joins the algorithms in the order of docs/architecture.md ("The tick"):
formation (eq. 4) for the current team around the target, assignment (eq. 5),
one navigation-function planner (eqs. 7, 8) per vehicle, and LRT fusion of the
count batches (eqs. 1-3) with the decision. ``gcs serve`` feeds it from MAVLink
and Zenoh; lockstep runs feed it from ``sitl_sim.lockstep``; both pass the
time in, on the same clock as the count batches' ``t0``/``t1``.

Team and re-planning: the *team* is the set of vehicles the caller reports as
active (link up, flying under our offboard setpoints). When it changes -- a
vehicle lost or back -- the formation is re-solved for the new team size in
that same tick (linearised about the surviving goals), so the others re-plan
immediately. Vehicles that are streaming but not yet active (being handed over
to offboard) are held where they were when they started streaming.

Formation rate: without a ``formation_worker`` the formation is solved inline,
every tick (lockstep runs: deterministic). With one (``gcs serve``), the tick
submits the newest target position to the worker's thread and takes its newest
finished formation, so a solve longer than the loop period (50 vehicles among
obstacles) never stalls the loop; the goals are the current target plus those
offsets (a ``gcs.core.formation.FormationService``, such as
``gcs.service.formation_worker``). A team change goes to the worker too (the
first formation of 50 vehicles takes seconds); until its formation arrives the
members that had a place keep it and the others hold where they are.

Formation frame and margins (beyond the paper): the goals are placed on a smoothed estimate
of the target (``planner.target_filter_s``, ``gcs.core.planner.TargetEstimate``), and with
``planner.formation_frame = "target"`` the offsets turn with the target's course (lagged by a
second): the optimum of eq. (4) without obstacles is any turn of it about the vertical through
the target, so one that fits beside a box the target circles keeps fitting, lap after lap,
where offsets fixed in ENU were pushed round by the QP's obstacle rows every lap and their
members queued behind each other. The QP is linearised about the last formation turned by the
target's turn since, and the goals get the formation's own motion (``formation_goals``) as
velocity and acceleration feed-forward. With ``safety.earn_margin`` the formation is designed
at d1 and d2 plus the margins the team has earned (``gcs.core.safety.TrackingBound``: from the
members' positions against the setpoints commanded for the same instant, while they hold
their goals), and the safety filter keeps d1 and d2 plus the worst error shown; a margin that
grows is taken at once, one that shrinks by 5 mm per 0.1 s, and before any is earned the
goals keep ``safety.tracking_margin_m``.

Detection window: with ``planner.window_opens = "formation"`` it opens once every member of
the team is within ``planner.formation_tolerance_m`` of its goal in the formation it will hold
(the margins earned and the goals no longer closing in on them), or ``planner.max_approach_s``
after the team's first tick, whichever comes first: the paper's T starts once "the MAV have
fallen into formation around their moving target", and the approach phase "does not
significantly contribute to the statistic". With ``"team"`` it opens at the first tick with a
non-empty team. The deadline counts from the opening; count batches from before it are
refused as ``before_window``. A count batch enters
the LRT with the mean SNR over its interval, computed from the vehicle's
recorded trajectory and the target track (for batch counts that is the exact
likelihood ratio of eq. (2c)'s Poisson rates), and the cross-section χ (eq. 1)
configured for its vehicle, never one the batch states. A batch the station
cannot place (no trajectory or track over its interval) is left out and counted
as a gap; one from before the window is refused and counted by the fusion.

Count batch checks (beyond the paper): anyone on the Zenoh network can publish
on ``vehicle/<sysid>/counts`` unless the router's access control stops them
(docs/architecture.md, "Zenoh key space"), and in peer mode there is no router.
So ``add_counts`` refuses, before a batch is queued, one

- ``unknown_sysid``: of a vehicle not in the configuration;
- ``cross_section``: stating a cross-section other than the one configured for that vehicle
  (None, not stated, passes);
- ``future``: ending later than the station's time plus ``CLOCK_TOLERANCE_S`` (the station's
  time is the latest ``t`` it was given: ``step``, ``observe_vehicle``, ``data_link``; the
  target track's is the sender's and does not count). Before any, every batch is in the future;
- ``overlap``: starting before the end of the last accepted interval of that detector (a copy
  of a genuine batch under another ``seq``; exactly adjacent intervals are fine). Out of order
  batches are refused the same way: on a Zenoh session one publisher's samples keep their
  order, and a lost one is a gap;
- ``rate``: beyond a token bucket on batch time, ``RATE_HEADROOM`` times the detectors'
  nominal ``BATCH_HZ`` with a burst of ``RATE_BURST``. Batch time, not arrival time: a backlog
  delivered at once after a network hiccup covers the time it covers and passes.

Each check is O(1) and keeps nothing of a refused batch; per vehicle the station keeps the end
of its last accepted interval and its tokens, so a flood costs its decoding and these
comparisons and never reaches the queue or the LRT. Refusals are counted by reason in the
``Detection`` payload (``refused``, with the LRT's own) and logged as warnings, at most one
line per reason per ``LOG_PERIOD_S`` of station time. What the checks cannot stop is a
forger who publishes the next interval of a vehicle before the vehicle does: first come,
first served; only authentication (the router's TLS and access control) tells them apart.

Missing data: the fusion tracks per team member the time its accepted batches cover
(``gcs.core.fusion``, "Missing data"); ``data_link(False, t)`` -- the service lost the Zenoh
router -- makes the time until ``data_link(True, t)`` missing for every member. Missing for
longer than ``detection.max_data_gap_s``, the deadline decision is "inconclusive".

Persisting the window: ``export_state`` gives the open window as plain data (``StationState``:
the fusion's ``gcs.core.fusion.FusionState``, the batch checks' per-detector state, the
refusal counts, where each vehicle hovered after take-off) and ``resume`` continues it in a
new station of the same team, so that a restarted ``gcs serve`` goes on with the same test.
The time the station was not running counts as time outside the team: no one flew the
formation, so no one owed data (as for a vehicle out of the team); the batches of that time
are gaps.
"""

from __future__ import annotations

import bisect
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import partial
from typing import Annotated, Literal

import msgspec
import numpy as np
from numpy.typing import NDArray

from gcs.core.assignment import Assigner
from gcs.core.detection import DetectionModel
from gcs.core.formation import FormationResult, FormationService, FormationSolver
from gcs.core.fusion import FusionState, FusionStatus, LrtFusion, mean_mu_over_interval
from gcs.core.params import StationConfig
from gcs.core.planner import (
    FleetPlanner,
    PlannerOutput,
    PlannerParams,
    TargetEstimate,
    TargetState,
    formation_goals,
    rotate_z,
)
from gcs.core.safety import TrackingBound
from protocol.topics import CountBatch, Detection, Formation, NonNeg, SysId, TargetTrack

__all__ = ["BATCH_HZ", "CLOCK_TOLERANCE_S", "LOG_PERIOD_S", "RATE_BURST", "RATE_HEADROOM", "GroundStation",
           "SourceState", "StationState", "StationStep"]

log = logging.getLogger(__name__)

Vec3 = tuple[float, float, float]
_SolverKey = tuple[int, float, float, float]  # team size, d1, d2, obstacle clearance (m)
_SHRINK_PERIOD_S = 0.1  # an earned margin shrinks by at most one quantum this often
# Goals keep this much more than the planner's inflation (plus the margin) from obstacles: within
# about v / alpha_static of the inflated obstacle the static barriers brake a member flying past
# it, and a formation circling a box lost its member on the box's side each lap (lockstep: 0.3-0.6 m
# off its goal; docs/benchmarks.md).
_GOAL_OBSTACLE_ROOM_M = 0.3
_MAX_SETPOINT_AGE_S = 0.2  # a member's last setpoint is carried at most this far to compare

_HISTORY_S = 60.0
_TRIM_SAMPLES = 4096  # samples past the history dropped at once (one list copy per this many)
_IN_FORMATION_M = 0.3
_MAX_EXTRAPOLATION_S = 0.1
_GRACE_S = 0.5  # batches still in flight at the deadline (10 Hz batches, one Zenoh hop)
# A fleet's detectors close their batches together; folding at most this many per tick spreads
# 50 vehicles' batches over 5 ticks instead of one long tick (capacity: 1000 batches/s).
_FOLDS_PER_TICK = 10
# Solving (3b) for the reported bounds costs more the more batches are folded, a large
# share of a tick late in a 50-vehicle window, so at most twice a second (the statistic is live;
# the decision itself always takes the bound of all the data).
_BOUND_PERIOD_S = 0.5
_EARLY_PMD = 0.01  # beta_e of the sequential rule (gcs.core.fusion), at most detection.max_pmd
_EARLY_PFA_SHARE = 0.9
"""alpha_e / alpha of the sequential rule: the deadline test adds a detection only when the statistic
ends in the narrow band between its threshold and the early one, so most of alpha is worth more to
the early rule (P_D 0.73 against 0.69 with alpha/2 on flown windows; docs/benchmarks.md, "Decision
rules on flown windows")."""

CLOCK_TOLERANCE_S = 0.5
"""How far (s) a count batch may end beyond the station's time: what is left of the vehicle's
clock offset after the service maps its stamps (docs/architecture.md, "Frames and units") and
the batch's hop."""
BATCH_HZ = 10.0
"""The detectors' nominal batch rate (Hz; docs/architecture.md, "Zenoh key space")."""
RATE_HEADROOM = 2.0
"""A detector may send this many times ``BATCH_HZ`` (per second of batch time) before ``rate`` refusals."""
RATE_BURST = 5.0
"""Tokens (batches) of a detector's bucket: the burst it may send over the rate."""
LOG_PERIOD_S = 5.0
"""At most one warning line per refusal reason per this many seconds of station time."""
# Two clocks' rounding of one instant: intervals closer than this are adjacent, not overlapping.
_ADJACENT_S = 1e-6


@dataclass(frozen=True)
class StationStep:
    """What one tick produced.

    ``setpoints`` holds a fresh setpoint for every streaming vehicle (send each
    exactly once); ``goals``/``phi``/``in_formation`` are per team member.
    """

    t: float
    setpoints: dict[int, PlannerOutput]
    goals: dict[int, Vec3]
    phi: dict[int, float]
    in_formation: dict[int, bool]
    formation: Formation | None
    detection: Detection
    team: tuple[int, ...]
    at_home: frozenset[int] = frozenset()


@dataclass
class _Track:
    """Time-stamped ENU positions (a bounded history), for interpolation.

    Kept in lists with the index of the oldest sample still in the history (``first``), the
    lists trimmed in bulk: ``window`` finds its ends by bisection, so its cost does not grow
    with how far behind the newest sample a count batch is (a loop behind its batches would
    otherwise walk ever more samples per batch, and fall further behind).
    """

    t: list[float] = field(default_factory=list)
    pos: list[Vec3] = field(default_factory=list)
    vel: list[Vec3] = field(default_factory=list)
    first: int = 0

    def add(self, t: float, pos: Sequence[float], vel: Sequence[float]) -> None:
        if self.t and t <= self.t[-1]:
            return
        self.t.append(t)
        self.pos.append((float(pos[0]), float(pos[1]), float(pos[2])))
        self.vel.append((float(vel[0]), float(vel[1]), float(vel[2])))
        self.first = bisect.bisect_left(self.t, t - _HISTORY_S, lo=self.first)
        if self.first > _TRIM_SAMPLES:
            del self.t[:self.first], self.pos[:self.first], self.vel[:self.first]
            self.first = 0

    def covers(self, t0: float, t1: float, slack: float) -> bool:
        return bool(self.t) and self.t[self.first] <= t0 + slack and self.t[-1] >= t1 - slack

    def window(self, t0: float, t1: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Times and positions over ``[t0, t1]`` plus one sample beyond each end where there is one."""
        lo = max(bisect.bisect_left(self.t, t0, lo=self.first) - 1, self.first)
        hi = min(bisect.bisect_right(self.t, t1, lo=lo) + 1, len(self.t))
        return np.asarray(self.t[lo:hi]), np.asarray(self.pos[lo:hi]).reshape(-1, 3)

    def latest(self) -> tuple[float, NDArray[np.float64], NDArray[np.float64]] | None:
        if not self.t:
            return None
        return self.t[-1], np.asarray(self.pos[-1]), np.asarray(self.vel[-1])


_Coordinate = Annotated[float, msgspec.Meta(ge=-1e12, le=1e12)]


class SourceState(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """What the batch checks keep of one detector, as plain data (``StationState``).

    Attributes
    ----------
    end_s : float or None
        End of its last accepted interval, s (station clock); None: none yet.
    tokens : float
        Tokens of its rate bucket, in [0, ``RATE_BURST``].
    """

    end_s: _Coordinate | None
    tokens: Annotated[float, msgspec.Meta(ge=0.0, le=RATE_BURST)]


class StationState(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """An open detection window of a ``GroundStation`` as plain data (``export_state``, ``resume``).

    Attributes
    ----------
    sysids : tuple of int
        The configured team it is for.
    cross_sections_m2 : tuple of float
        Their detectors' cross-sections χ (m², eq. 1), in the order of ``sysids``.
    saved_at_s : float
        The station's time at the export, s.
    fusion : FusionState
        The LRT (``gcs.core.fusion``).
    sources : dict
        The batch checks' state of each detector, by sysid.
    refused : dict
        The station's own refusals by reason (the LRT's are in ``fusion``).
    home_enu : dict
        Where each vehicle hovered after take-off (ENU, m), by sysid: where it returns to land.
    """

    sysids: tuple[SysId, ...]
    cross_sections_m2: tuple[Annotated[float, msgspec.Meta(gt=0.0, le=1e12)], ...]
    saved_at_s: _Coordinate
    fusion: FusionState
    sources: dict[SysId, SourceState]
    refused: dict[Literal["unknown_sysid", "cross_section", "future", "overlap", "rate"], NonNeg]
    home_enu: dict[SysId, tuple[_Coordinate, _Coordinate, _Coordinate]]


@dataclass(slots=True)
class _Source:
    """What the batch checks keep of one detector.

    Its configured χ (m², eq. 1), the end (s) of its last accepted interval and the tokens of its
    rate bucket.
    """

    chi_m2: float
    end: float = -math.inf
    tokens: float = RATE_BURST


class GroundStation:
    """The 100 Hz loop body of ``gcs serve`` for one deployment (see the module docstring)."""

    def __init__(self, cfg: StationConfig, *, formation_worker: FormationService | None = None) -> None:
        self.cfg = cfg
        self._worker = formation_worker
        self._team_gen = 0
        self._seen_seq = -1
        self._awaiting: tuple[int, tuple[int, ...]] | None = None
        self._offsets: dict[int, NDArray[np.float64]] = {}
        det, safety = cfg.detection, cfg.safety
        self.model = DetectionModel(chi_m2=cfg.cross_sections_m2[0], beta_cps=det.beta_cps,
                                    a=det.a, alpha=det.alpha)
        self._chi = dict(zip(cfg.sysids, cfg.cross_sections_m2, strict=True))
        self._floor = max(safety.h_m, safety.min_altitude_m)
        p = cfg.planner
        # The planners' floor sits the tracking margin above safety.min_altitude_m, so that a
        # vehicle tracking its reference stays above the minimum (crowds pressed vehicles down).
        self.planner_params = PlannerParams(kappa=p.kappa, lam=p.lam, lam_sq=p.lam_sq, k_phi=p.k_phi,
                                            v_max=safety.v_max_m_s, d1_m=safety.formation_d1_m,
                                            min_altitude_m=safety.min_altitude_m + safety.tracking_margin_m)
        self._planner = FleetPlanner(cfg.scenario, self.planner_params)
        # The SNR kernel of the count batches is compiled (or loaded from numba's cache) now, not
        # at the first batch inside the loop.
        mean_mu_over_interval(0.0, 1.0, np.zeros(1), np.zeros((1, 3)), np.zeros(1), np.ones((1, 3)),
                              self.model)
        # Inline: one solver per team size, re-designed in place when an earned margin moves
        # (FormationSolver.set_distances). With a worker: one per (team size, d1, d2, obstacle
        # clearance), built there and started from the goals flown (the margins are quantised).
        self._solvers: dict[int, FormationSolver] = {}
        self._designs: dict[int, _SolverKey] = {}
        self._builds: dict[_SolverKey, Callable[[], FormationSolver]] = {}
        self._solver_key: _SolverKey | None = None
        self._assigner = Assigner(margin=p.assignment_margin_m2)
        self._target_est = TargetEstimate(p.target_filter_s)
        self._turning = p.formation_frame == "target"
        # The course (rad) the offsets of self._last, self._offsets and each worker request are
        # expressed at: offsets turn with the target by its course since (formation_frame).
        self._last_heading = 0.0
        self._offsets_heading = 0.0
        self._submitted: dict[Vec3, float] = {}
        self._earned = (TrackingBound(safety.tracking_margin_m, safety.min_tracking_margin_m,
                                      in_formation_m=_IN_FORMATION_M)
                        if safety.earn_margin else None)
        self._design = (safety.tracking_margin_m, safety.tracking_margin_m)  # margins on d1, d2 now, m
        self._sent: dict[int, tuple[float, NDArray[np.float64], NDArray[np.float64]]] = {}
        self._design_changed_at = -math.inf
        self._team_since: float | None = None
        self._formed = False
        self._team: tuple[int, ...] = ()
        self._last: FormationResult | None = None
        self._assigned: FormationResult | None = None
        self._projected_for: tuple[object, ...] | None = None  # what the fusion's plan was made for
        self._weights: list[float] = []
        self._goals: dict[int, NDArray[np.float64]] = {}
        self._hold: dict[int, NDArray[np.float64]] = {}
        self._home: dict[int, NDArray[np.float64]] = {}
        self._returning = False
        self._tracks = {s: _Track() for s in cfg.sysids}
        self._target = _Track()
        self._fusion: LrtFusion | None = None
        self._window_start: float | None = None
        self._pending: list[CountBatch] = []
        self._sources = {s: _Source(chi) for s, chi in self._chi.items()}
        self._now = -math.inf
        self._refused: dict[str, int] = {}
        self._logged_at: dict[str, float] = {}
        self._link_up = True
        self._data_hold: dict[int, NDArray[np.float64]] = {}
        self._expected: tuple[int, ...] = ()

    # ------------------------------------------------------------------ inputs

    def observe_target(self, track: TargetTrack) -> None:
        """A target track sample (ENU, sender's clock)."""
        self._target.add(track.t, track.pos_enu, track.vel_enu)
        self._target_est.update(track.t, track.pos_enu, track.vel_enu)

    def observe_vehicle(self, sysid: int, t: float, pos_enu: Sequence[float],
                        vel_enu: Sequence[float]) -> None:
        """A vehicle's measured position (m) and velocity (m/s), ENU, at time ``t`` (s, station clock)."""
        if sysid in self._tracks:
            self._tracks[sysid].add(t, pos_enu, vel_enu)
            self._now = max(self._now, t)

    def add_counts(self, batch: CountBatch) -> str:
        """A detector count batch (eq. 1): checked, then folded into the LRT once it can be placed.

        Parameters
        ----------
        batch : CountBatch
            As received; its interval on the station's clock (s).

        Returns
        -------
        str
            ``"accepted"`` (queued for the LRT), or the reason it was refused: ``"unknown_sysid"``,
            ``"cross_section"``, ``"future"``, ``"overlap"`` or ``"rate"`` (module docstring).
        """
        why = self._check(batch)
        if why is None:
            self._pending.append(batch)
            return "accepted"
        n = self._refused[why] = self._refused.get(why, 0) + 1
        last = self._logged_at.get(why)
        # Station time, not a clock: pure, and a flood of one reason costs one line per period.
        # (Before the station has a time, -inf - -inf is nan: one line, then none until it has.)
        if last is None or self._now - last >= LOG_PERIOD_S:
            self._logged_at[why] = self._now
            log.warning("count batch of sysid %d refused (%s): seq %d over [%.3f, %.3f] s; %d refused "
                        "for this reason so far", batch.sysid, why, batch.seq, batch.t0, batch.t1, n)
        return why

    def data_link(self, up: bool, t: float) -> None:
        """The data link (the Zenoh router) is back (``up``) or lost at time ``t`` (s, station clock).

        While it is down the time counts as missing count data for every team member (see the
        module docstring), and the ``Detection`` payload says so (``data_link_up``).
        """
        self._now = max(self._now, t)
        if up == self._link_up:
            return
        self._link_up = up
        if self._fusion is not None:
            self._fusion.data_link(up, t)

    def return_home(self) -> None:
        """From now on fly the team back to where each vehicle hovered after take-off.

        The planners (obstacles, d1 between vehicles) fly the way back, so nobody lands
        where the target, or another vehicle, may pass; ``StationStep.at_home`` says who is there.
        """
        self._returning = True

    # ------------------------------------------------------------------ persisting

    def export_state(self) -> StationState | None:
        """The open detection window as plain data (module docstring); None before it opens."""
        if self._fusion is None:
            return None
        return StationState(
            sysids=self.cfg.sysids, cross_sections_m2=self.cfg.cross_sections_m2, saved_at_s=self._now,
            fusion=self._fusion.export_state(),
            sources={s: SourceState(end_s=None if src.end == -math.inf else src.end, tokens=src.tokens)
                     for s, src in self._sources.items()},
            refused=dict(self._refused),  # type: ignore[arg-type]
            home_enu={s: _v3(h) for s, h in self._home.items()})

    def resume(self, state: StationState, t: float) -> FusionStatus:
        """Continue the detection window ``state`` holds, at time ``t`` (s, station clock).

        Only before this station opened a window of its own. The time from ``state.saved_at_s``
        on counts as time outside the team (module docstring). ``state`` is checked whole
        before anything is taken from it.

        Parameters
        ----------
        state : StationState
            An earlier station's ``export_state``.
        t : float
            Now, s on the clock of ``step`` and the count batches.

        Returns
        -------
        FusionStatus
            The resumed test at ``t``: statistic, batches, time left.

        Raises
        ------
        ValueError
            The window is already open here, or ``state`` is for another team or other
            detectors, its window has passed its deadline (with the grace for batches in
            flight), it was saved outside its window or after ``t``, or its LRT does not fit
            (``LrtFusion.resume``); the message says which.
        """
        if self._fusion is not None:
            raise ValueError("this station's detection window is open already")
        if tuple(state.sysids) != self.cfg.sysids:
            raise ValueError(f"for another team (vehicles {list(state.sysids)}, not {list(self.cfg.sysids)})")
        if tuple(state.cross_sections_m2) != self.cfg.cross_sections_m2:
            raise ValueError(f"for other detectors (cross-sections {list(state.cross_sections_m2)} m^2)")
        start, deadline = state.fusion.start_s, state.fusion.deadline_s
        if t >= start + deadline + _GRACE_S:
            raise ValueError(f"expired: its window ended {t - start - deadline:.1f} s ago")
        if not start <= state.saved_at_s <= t + CLOCK_TOLERANCE_S:
            raise ValueError(f"saved at {state.saved_at_s!r} s, outside its window [{start!r}, now]")
        if set(state.sources) - set(self._sources) or set(state.home_enu) - set(self._sources):
            raise ValueError("it names vehicles outside the team")
        fusion = self._new_fusion(start)
        fusion.resume(state.fusion)
        # A new process: its data link is learnt afresh, and the team is no one's until it forms.
        fusion.data_link(True, state.saved_at_s)
        fusion.expect((), state.saved_at_s)
        self._fusion, self._window_start = fusion, start
        self._now = max(self._now, t)
        for s, src in state.sources.items():
            self._sources[s].end = -math.inf if src.end_s is None else src.end_s
            self._sources[s].tokens = src.tokens
        self._refused = dict(state.refused)
        self._home = {s: np.asarray(h, dtype=float) for s, h in state.home_enu.items()}
        return fusion.report(t)

    def _new_fusion(self, start_s: float) -> LrtFusion:
        det = self.cfg.detection
        return LrtFusion(self.model, det.deadline_s, start_s=start_s, rule=det.decision_rule,
                         exact_rho=det.exact_rho, grace_s=_GRACE_S, bound_period_s=_BOUND_PERIOD_S,
                         max_gap_s=det.max_data_gap_s, max_pmd=det.max_pmd,
                         early_pmd=min(_EARLY_PMD, det.max_pmd), early_pfa=_EARLY_PFA_SHARE * det.alpha)

    # ------------------------------------------------------------------ the tick

    def step(self, t: float, dt: float, streaming: Sequence[int], active: Sequence[int]) -> StationStep:
        """One tick at time ``t`` (s): new setpoints for ``streaming``, the formation of ``active``."""
        self._now = max(self._now, t)
        active_set = set(active)
        team = tuple(s for s in self.cfg.sysids if s in active_set and self._tracks[s].t)
        target_state = self._target_est.state(t)
        target = None if target_state is None else (target_state.pos_enu, target_state.vel_enu)
        if not team:
            self._team_since, self._formed = None, False
        elif self._team_since is None:
            self._team_since = t
        if team and self._window_start is None and target is not None and self._window_due(t):
            self._window_start = t
            self._fusion = self._new_fusion(t)
            if not self._link_up:
                self._fusion.data_link(False, t)
        if self._fusion is not None and team != self._expected:
            self._fusion.expect(team, t)
            self._expected = team
        self._fold_counts()
        formation_payload = None
        setpoints: dict[int, PlannerOutput] = {}
        goals: dict[int, Vec3] = {}
        phi: dict[int, float] = {}
        in_form: dict[int, bool] = {}
        at_home: set[int] = set()
        if self._returning:
            team = tuple(s for s in team if s in self._home)
        planned: tuple[int, ...] = ()
        placed: tuple[int, ...] = ()  # members at a place in a solved formation: the projection's
        # Without data the formation is as stale as the track: "continue" keeps the last one,
        # "hold" makes each member's goal the point where it was when the link went, so the
        # planners and their safety filter bring the team to a stop keeping d1 and d2.
        holding = not self._link_up and self.cfg.safety.on_data_loss == "hold" and not self._returning
        if not holding:
            self._data_hold.clear()
        # Each planned member's goal velocity and acceleration (m/s, m/s^2): still for a held or
        # a home goal, the formation's own motion about the target otherwise.
        goal_vel: dict[int, NDArray[np.float64]] = {}
        goal_acc: dict[int, NDArray[np.float64]] = {}
        in_formation_branch = False
        if team and holding:
            planned = team
            _, here, _ = self._latest(team)
            for k, s in enumerate(team):
                self._goals[s] = self._data_hold.setdefault(s, here[k].copy())
            formation_payload = Formation(t=t, sysids=list(team), status="holding: data link down",
                                          goals_enu=[_v3(self._goals[s]) for s in team])
        elif team and (target is not None or self._returning):
            if self._returning:
                planned = team
                for s in team:
                    self._goals[s] = self._home[s]
                formation_payload = Formation(t=t, sysids=list(team),
                                              goals_enu=[_v3(self._goals[s]) for s in team],
                                              status="returning home")
            else:
                assert target_state is not None
                tgt_pos = target_state.pos_enu
                in_formation_branch = True
                result = self._formation(team, target_state)
                heading = self._heading(target_state)
                if result is not None:
                    planned = team
                    if result is not self._assigned:
                        # Eq. (5) for each new formation (the worker's come at most 10 a second);
                        # in between, the offsets of the last one move (and turn) with the target.
                        turned = rotate_z(result.offsets, heading - self._last_heading)
                        perm = self._assigner.assign(self._latest(team)[1], tgt_pos + turned)
                        self._assigned = result
                        self._offsets = {s: result.offsets[perm[k]] for k, s in enumerate(team)}
                        self._offsets_heading = self._last_heading
                        self._weights = result.weights[perm].tolist()
                    placed = team
                else:
                    # The new team's formation is still being solved: the members that had a
                    # place keep it (a subset of a feasible formation is feasible), the rest hold.
                    planned = placed = tuple(s for s in team if s in self._offsets)
                if planned:
                    # Offsets as they are now: those of the formation's course, turned by the
                    # target's turn since (formation_frame = "target"; none for "world").
                    now = rotate_z(np.array([self._offsets[s] for s in planned]),
                                   heading - self._offsets_heading)
                    g_pos, g_vel, g_acc = formation_goals(
                        target_state, now, target_state.frame_turn_rate_rad_s if self._turning else 0.0)
                    for k, s in enumerate(planned):
                        self._goals[s], goal_vel[s], goal_acc[s] = g_pos[k], g_vel[k], g_acc[k]
                if result is not None:
                    formation_payload = Formation(
                        t=t, sysids=list(team), goals_enu=[_v3(self._goals[s]) for s in team],
                        weights=self._weights, status=result.status, solve_ms=result.solve_ms,
                        pmd_bound=float(result.pmd_bound), d1_m=result.d1_m, d2_m=result.d2_m)
                else:
                    formation_payload = Formation(
                        t=t, sysids=list(planned), status="re-planning",
                        goals_enu=[_v3(self._goals[s]) for s in planned])
        if self._fusion is not None:
            self._plan_projection(placed)
        if planned:
            t_meas, pos, vel = self._latest(planned)
            # Telemetry is a few ms to a frame old: carry it to now.
            pos = pos + vel * np.clip(t - t_meas, 0.0, _MAX_EXTRAPOLATION_S)[:, None]
            goal_arr = np.asarray([self._goals[s] for s in planned])
            zero = np.zeros(3)
            vel_arr = np.asarray([goal_vel.get(s, zero) for s in planned])
            acc_arr = np.asarray([goal_acc.get(s, zero) for s in planned])
            sep_d1, sep_d2 = self._filter_distances()
            if in_formation_branch:
                self._earn(t, planned, pos, goal_arr, target_state)
            # The safety filter keeps d1 and d2 plus the tracking error shown (or the fixed margin),
            # and at least d1 and d2 plus the members' tracking lags now.
            keep_off = None if target is None else (target[0], target[1], sep_d2)
            outs = self._planner.step(dt, planned, pos, vel, goal_arr, vel_arr, self._others(planned),
                                      keep_off, goal_acc_enu=acc_arr, d1_m=sep_d1,
                                      lag_floor_m=(self.cfg.safety.d1_m, self.cfg.safety.d2_m))
            dist_goal = np.linalg.norm(pos - goal_arr, axis=1)
            near_goal = (dist_goal < _IN_FORMATION_M).tolist()
            if in_formation_branch:
                # In formation: every member near its goal, in the formation it will hold (the
                # margins earned and the goals no longer closing in on them).
                earned = self._earned
                settled = earned is None or (earned.earned and self._design == earned.margins())
                self._formed = (planned == team and settled
                                and bool(np.all(dist_goal <= self.cfg.planner.formation_tolerance_m)))
            for k, (s, goal) in enumerate(zip(planned, goal_arr.tolist(), strict=True)):
                out = self._guard(outs[k])
                setpoints[s] = out
                self._sent[s] = (t, out.pos_enu, out.vel_enu)
                goals[s] = tuple(goal)
                phi[s] = float(out.phi)
                near = near_goal[k]
                in_form[s] = near and not self._returning
                if near and self._returning:
                    at_home.add(s)
        for s in streaming:
            if s in setpoints:
                continue
            latest = self._tracks[s].latest()
            if latest is None:
                continue
            if s not in self._hold:
                self._hold[s] = latest[1].copy()
                self._home.setdefault(s, latest[1].copy())
                self._planner.reset([s])
            hold = self._hold[s]
            setpoints[s] = self._guard(PlannerOutput(pos_enu=hold, vel_enu=np.zeros(3), acc_enu=np.zeros(3),
                                                     yaw_enu=self.planner_params.yaw_enu, phi=float("nan")))
        for s in list(self._hold):
            if s in planned or s not in streaming:
                del self._hold[s]
        return StationStep(t=t, setpoints=setpoints, goals=goals, phi=phi, in_formation=in_form,
                           formation=formation_payload, detection=self._detection(t), team=team,
                           at_home=frozenset(at_home))

    # ------------------------------------------------------------------ parts

    def _window_due(self, t: float) -> bool:
        """Whether the detection window opens at ``t`` (``planner.window_opens``, module docstring)."""
        p = self.cfg.planner
        if p.window_opens == "team" or self._formed:
            return True
        return self._team_since is not None and t - self._team_since >= p.max_approach_s

    def _earn(self, t: float, ids: tuple[int, ...], pos: NDArray[np.float64], goals: NDArray[np.float64],
              target: TargetState | None) -> None:
        """Feed the tracking bound one sample and re-design the formation when a margin moved.

        A margin that grows is taken at once (the errors shown are larger than the formation
        allows for); one that shrinks by one quantum (5 mm) per 0.1 s at most.
        """
        if self._earned is None or target is None:
            return
        # The setpoints commanded last, carried to t along their velocity: where each member
        # was told to be now (None for a member without one, or one too old).
        sent = [self._sent.get(s) for s in ids]
        if any(x is None or not 0.0 <= t - x[0] <= _MAX_SETPOINT_AGE_S for x in sent):
            return
        sp = np.array([x[1] + x[2] * (t - x[0]) for x in sent])  # type: ignore[index]
        m1, m2 = self._design
        s = self.cfg.safety
        self._earned.add(t, pos, sp, goals, target.pos_enu, s.d1_m + m1, s.d2_m + m2)
        earned = self._earned.margins()
        if earned == self._design:
            return
        # Up at once; down by one quantum per _SHRINK_PERIOD_S, so the goals close in at a few
        # centimetres a second and the move itself shows no tracking error.
        step = self._earned.step_m
        shrink = t - self._design_changed_at >= _SHRINK_PERIOD_S
        new = tuple(e if e >= m else (max(e, m - step) if shrink else m)
                    for e, m in zip(earned, self._design, strict=True))
        if new != self._design:
            if new[0] > m1 or new[1] > m2:
                log.info("tracking margins up to %.3f m on d1, %.3f m on d2 (worst errors shown "
                         "%.3f, %.3f m)", new[0], new[1], *self._earned.bounds())
            self._design, self._design_changed_at = new, t  # type: ignore[assignment]

    def _filter_distances(self) -> tuple[float, float]:
        """d1 and d2 (m) the safety filter keeps: plus the errors shown, or the fixed margin."""
        s = self.cfg.safety
        m1, m2 = self._design
        if self._earned is not None:
            # The goals are further than the worst error shown; the filter keeps the worst error
            # itself, so a vehicle that falls into it is stopped before d1 or d2, while at its
            # goal the filter's rows have room (they bound all the time in a formation designed
            # at their own distance: docs/benchmarks.md). Never beyond the goals themselves
            # (their margins shrink step by step; the filter's follow the errors at once).
            f1, f2 = self._earned.filter_margins()
            m1, m2 = min(f1, m1), min(f2, m2)
        return s.d1_m + m1, s.d2_m + m2

    def _design_key(self, n: int) -> _SolverKey:
        """The formation solver for ``n`` vehicles at the margins now: (n, d1, d2, obstacle clearance)."""
        s = self.cfg.safety
        m1, m2 = self._design
        # Goals stay outside the planner's inflated obstacles, by the tracking margin: a goal
        # the planner cannot reach sets its vehicle against its neighbours.
        return (n, round(s.d1_m + m1, 9), round(s.d2_m + m2, 9),
                round(self.planner_params.clearance_m + max(m1, m2) + _GOAL_OBSTACLE_ROOM_M, 9))

    @property
    def window_start_s(self) -> float | None:
        """When the detection window opened (s, station clock), or None before it did."""
        return self._window_start

    def _formation(self, team: tuple[int, ...], target: TargetState) -> FormationResult | None:
        """The team's formation (eq. 4), placed with ``target + offsets``.

        A new result when one was solved, else the last one again (the same object); None while a
        new team's first one is solved. ``self._last_heading`` is the target's course the
        result's offsets are expressed at.
        """
        n = len(team)
        target_pos = target.pos_enu
        heading = self._heading(target)
        key = self._design_key(n)
        solver: FormationSolver | Callable[[], FormationSolver]
        redesigned = False
        if self._worker is None:
            known = self._solvers.get(n)
            if known is None:
                known = self._solvers[n] = self._build(key)()
            elif self._designs[n] != key:
                known.set_distances(key[1], key[2], key[3])  # the next step starts from the last
            solver = known
            self._designs[n] = key
        else:
            # Built in the worker: building one takes longer than many ticks for a large team
            # (docs/benchmarks.md), a stall of the loop at every change of the team.
            solver = self._builds.setdefault(key, self._build(key))
            redesigned = key != self._solver_key
        self._solver_key = key
        # Linearised about the last formation turned by the target's turn since, or solved afresh
        # from it by a new solver (new margins): the goals move on continuously. Unturned and
        # unchanged, the solver's own last solution is the same point (and its warm start).
        prev = None
        if self._last is not None and (redesigned or heading != self._last_heading):
            prev = target_pos + rotate_z(self._last.offsets, heading - self._last_heading)
        if team != self._team:
            log.info("team is now %s: re-planning the formation for %d vehicle(s)", list(team), n)
            known = [self._goals[s] for s in team if s in self._goals]
            prev = np.asarray(known) if len(known) == n else None
            self._assigner.reset()
            self._team = team
            self._team_gen += 1
            self._offsets = {s: o for s, o in self._offsets.items() if s in team}
            if self._worker is None:
                result = solver.solve(target_pos, prev)
            else:
                # Solved on the worker too (a first formation of 50 takes seconds): until it is
                # there, step() keeps the members that had a place in it and holds the others.
                self._worker.cancel()
                self._awaiting = (self._team_gen, team)
                self._submit(self._awaiting, solver, target_pos, prev, heading)
                return None
        elif self._worker is None:
            result = solver.solve(target_pos, prev)
        else:
            wkey = (self._team_gen, team)
            done = self._worker.latest(wkey)
            if self._awaiting == wkey:
                if done is None:
                    return None
                self._awaiting = None
                log.info("formation for %d vehicle(s) ready: %s in %.0f ms, PMD bound %.3g", n,
                         done.result.status, done.result.solve_ms, done.result.pmd_bound)
            self._submit(wkey, solver, target_pos, prev, heading)
            if done is None or done.seq == self._seen_seq:
                assert self._last is not None  # this team's first result was taken before
                # Offsets of a feasible formation keep d1 and d2 wherever the target is (the
                # caller places them: positions_enu is where the target was when it was solved).
                return self._last
            self._seen_seq = done.seq
            result = done.result
            heading = self._submitted.get(_v3(done.target_pos_enu), heading)
        if result.fallback:
            log.warning("formation: %s (holding the last feasible formation)", result.status)
        self._last = result
        self._last_heading = heading
        return result

    def _plan_projection(self, placed: tuple[int, ...]) -> None:
        """Tell the fusion each placed member's SNR at its goal, when the placement changed.

        The offsets change only with a new formation or team, so the SNRs are worked out then,
        not on every tick.
        """
        last = self._projected_for
        if last is not None and last[0] is self._fusion and last[1] == placed and last[2] is self._assigned:
            return
        self._projected_for = (self._fusion, placed, self._assigned)
        assert self._fusion is not None
        self._fusion.plan([float(self.model.mu(np.linalg.norm(self._offsets[s]), self._chi[s]))
                           for s in placed])

    def _heading(self, target: TargetState) -> float:
        """The course (rad) the formation's offsets are turned to now (``planner.formation_frame``)."""
        return target.frame_heading_rad if self._turning else 0.0

    def _build(self, key: _SolverKey) -> Callable[[], FormationSolver]:
        """A picklable builder of the formation solver for ``key`` (n, d1, d2, obstacle clearance)."""
        return partial(FormationSolver, key[0], key[1], key[2], self._floor, self.model,
                       self.cfg.detection.deadline_s, obstacles=self.cfg.scenario.obstacles,
                       obstacle_clearance_m=key[3],
                       active_set=self.cfg.planner.formation_qp == "active-set")

    def _submit(self, key: tuple[int, tuple[int, ...]],
                solver: FormationSolver | Callable[[], FormationSolver], target_pos: NDArray[np.float64],
                prev: NDArray[np.float64] | None, heading: float) -> None:
        """A request to the worker, remembering the course its offsets will be expressed at."""
        assert self._worker is not None
        self._worker.submit(key, solver, target_pos, prev)
        self._submitted[_v3(target_pos)] = heading
        while len(self._submitted) > 64:
            self._submitted.pop(next(iter(self._submitted)))

    def _guard(self, out: PlannerOutput) -> PlannerOutput:
        """Never command below ``safety.min_altitude_m``: clamp the height, no further descent."""
        floor = self.cfg.safety.min_altitude_m
        if out.pos_enu[2] >= floor:
            return out
        pos, vel, acc = out.pos_enu.copy(), out.vel_enu.copy(), out.acc_enu.copy()
        pos[2] = floor
        vel[2] = max(vel[2], 0.0)
        acc[2] = max(acc[2], 0.0)
        return msgspec.structs.replace(out, pos_enu=pos, vel_enu=vel, acc_enu=acc)

    def _latest(self, ids: Sequence[int]) -> tuple[NDArray[np.float64], NDArray[np.float64],
                                                   NDArray[np.float64]]:
        """The newest samples of vehicles ``ids`` (each has one).

        Times (P,) s, positions (P, 3) m and velocities (P, 3) m/s.
        """
        tracks = [self._tracks[s] for s in ids]
        return (np.array([tr.t[-1] for tr in tracks]), np.array([tr.pos[-1] for tr in tracks]),
                np.array([tr.vel[-1] for tr in tracks]))

    def _others(self, team: tuple[int, ...]) -> NDArray[np.float64]:
        """Last known positions of the vehicles outside the team (kept d1 from, not planned)."""
        members = set(team)
        pts = [tr.pos[-1] for s, tr in self._tracks.items() if s not in members and tr.t]
        return np.asarray(pts) if pts else np.zeros((0, 3))

    def _fold_counts(self) -> None:
        if self._fusion is None or self._window_start is None:
            return
        keep: list[CountBatch] = []
        folded = 0
        for k, b in enumerate(self._pending):
            if folded == _FOLDS_PER_TICK:
                keep.extend(self._pending[k:])
                break
            folded += 1
            if b.t0 < self._window_start:
                self._fusion.add_batch(b, 1.0)  # refused and counted as "before_window"
                continue
            tr = self._tracks[b.sysid]
            slack = 0.2
            if not (tr.covers(b.t0, b.t1, slack) and self._target.covers(b.t0, b.t1, slack)):
                newest = min(tr.t[-1] if tr.t else -math.inf,
                             self._target.t[-1] if self._target.t else -math.inf)
                if newest < b.t1 and newest > b.t1 - 2.0:
                    keep.append(b)  # the trajectory for this interval has not all arrived yet
                else:
                    self._fusion.add_gap(b)
                continue
            self._fusion.add_batch_along(b, *tr.window(b.t0, b.t1), *self._target.window(b.t0, b.t1),
                                         chi_m2=self._chi[b.sysid])
        self._pending = keep

    def _check(self, batch: CountBatch) -> str | None:
        """The reason to refuse ``batch`` (module docstring), or None after taking it in.

        O(1); a refused batch changes nothing, so a forger cannot spend a genuine detector's tokens.
        """
        src = self._sources.get(batch.sysid)
        if src is None:
            return "unknown_sysid"
        chi = batch.cross_section_m2
        if chi is not None and not math.isclose(chi, src.chi_m2, rel_tol=1e-9):
            return "cross_section"
        if not batch.t1 <= self._now + CLOCK_TOLERANCE_S:
            return "future"
        if batch.t0 < src.end - _ADJACENT_S:
            return "overlap"
        # The bucket fills with the batch time the detector's intervals advance, so a backlog
        # of genuine batches passes and a flood of short intervals does not.
        earned = RATE_HEADROOM * BATCH_HZ * max(0.0, batch.t1 - src.end)
        tokens = min(RATE_BURST, src.tokens + earned)
        if tokens < 1.0:
            return "rate"
        src.tokens = tokens - 1.0
        src.end = batch.t1
        return None

    def _detection(self, t: float) -> Detection:
        if self._fusion is None or self._window_start is None:
            det = Detection(t=t, deadline_s=self.cfg.detection.deadline_s)
        else:
            det = self._fusion.status(t)
        # The station's reasons and the LRT's have different names, so one dict holds both.
        return msgspec.structs.replace(det, refused={**det.refused, **self._refused},
                                       data_link_up=self._link_up)


def _v3(a: NDArray[np.float64]) -> Vec3:
    return float(a[0]), float(a[1]), float(a[2])
