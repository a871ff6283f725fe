"""The ground station's parameters as typed values, with no I/O: what ``gcs.core`` is configured by.

The deployment file (``gcs.config``) is made of these sections and adds what only the
edges use (links, Zenoh, signing, rates). ``StationConfig`` is the part the loop body
(``gcs.core.station.GroundStation``) takes: the team, the detection model, the safety
distances, the planner gains and the obstacle world. Every range is checked when a
section is decoded (``msgspec``), so a value out of range never reaches an algorithm.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import msgspec

from protocol.world import Scenario

__all__ = [
    "HEARTBEAT_PERIOD_S",
    "DetectionConfig",
    "PlannerConfig",
    "SafetyConfig",
    "Section",
    "StationConfig",
    "finite",
]

HEARTBEAT_PERIOD_S = 1.0
"""PX4 sends HEARTBEAT at 1 Hz; a link-loss timeout must be longer than one period."""


def finite(lo: float | None = None, hi: float | None = None, *, gt: bool = True,
         lt: bool = False) -> Any:
    """A float annotated with its range: ``gt`` / ``lt`` choose strict bounds. Bounds keep out inf/nan."""
    kw: dict[str, float] = {}
    if lo is not None:
        kw["gt" if gt else "ge"] = lo
    if hi is not None:
        kw["lt" if lt else "le"] = hi
    return Annotated[float, msgspec.Meta(**kw)]


class Section(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """A configuration section: frozen, and an unknown key is an error."""


class DetectionConfig(Section, frozen=True):
    """Detector and source model and the decision rule (eqs. 1-3).

    Attributes
    ----------
    beta_cps : float
        Background count rate β (counts/s), in (0, 1e6].
    a : float
        Source intensity a of the hot hypothesis (eq. 1; 1.7e4 ≈ 5 µCi Cf-252), in (0, 1e12].
    alpha : float
        Bound on the probability of false alarm, in (0, 1).
    deadline_s : float
        Decision deadline T (s) after the team reaches formation, in (0, 3600].
    sequential : bool
        Also decide before the deadline once the evidence guarantees the bounds (Ville's
        stops on the LR, ``gcs.core.fusion``). Read only without ``rule``: then true is
        ``rule = "sequential"`` and false ``rule = "deadline"``.
    rule : {"sequential", "deadline", "exact"} or None
        The decision rule (``gcs.core.fusion``): ``"deadline"`` the paper's test at T alone,
        ``"sequential"`` Ville's stops and the deadline test at the rest of alpha,
        ``"exact"`` the LR on a lattice against boundaries from its exact null law, spending
        alpha (t/T)^exact_rho (``gcs.core.exact``; beyond the paper). None (the default): the
        one ``sequential`` says. ``rule = "sequential"`` with ``sequential = false`` is an error.
    exact_rho : float
        Spending exponent of the exact rule, in (0, 100]: 1 spends alpha evenly over the
        window, larger keeps more of it for the deadline.
    max_data_gap_s : float
        Longest stretch (s) of the detection window a team member's count batches may be missing
        for, in (0, 3600]; beyond it the deadline decision is "inconclusive", never a verdict
        (the bounds of eq. 3 hold for the data the LRT got, not for the formation's full exposure).
    max_pmd : float
        Largest PMD bound, in (0, 1], with which the deadline decision may be "not radioactive";
        above it the decision is "inconclusive" (the window held too little information to clear
        the target).
    """

    beta_cps: finite(0.0, 1e6) = 0.00583
    a: finite(0.0, 1e12) = 1.7e4
    alpha: finite(0.0, 1.0, lt=True) = 1e-3
    deadline_s: finite(0.0, 3600.0) = 50.0
    sequential: bool = True
    max_data_gap_s: finite(0.0, 3600.0) = 2.0
    max_pmd: finite(0.0, 1.0) = 0.05
    rule: Literal["sequential", "deadline", "exact"] | None = None
    exact_rho: finite(0.0, 100.0) = 1.0

    def __post_init__(self) -> None:
        if self.rule == "sequential" and not self.sequential:
            raise msgspec.ValidationError(
                "rule = 'sequential' contradicts sequential = false - at `$.detection.rule`")

    @property
    def decision_rule(self) -> Literal["sequential", "deadline", "exact"]:
        """The rule in force: ``rule``, or without it the one ``sequential`` says."""
        if self.rule is not None:
            return self.rule
        return "sequential" if self.sequential else "deadline"


class SafetyConfig(Section, frozen=True):
    """Separations, speeds and the link-loss timeout.

    Attributes
    ----------
    d1_m : float
        Minimum inter-vehicle distance d1 (m, eq. 3d), in (0, 100].
    d2_m : float
        Minimum vehicle-target distance d2 (m, eq. 3e), in (0, 100]; d2 < d1.
    h_m : float
        Formation height above the target h (m, eq. 4d), in [0, 100].
    v_max_m_s : float
        Planner speed limit v_max (m/s, eq. 8), in (0, 30].
    min_altitude_m : float
        Altitude floor (m above the fleet origin, ENU z), in [0, 100].
    link_loss_s : float
        A vehicle silent this long (s) is lost, in (1, 60] (longer than the 1 s heartbeat).
    tracking_margin_m : float
        Added to d1 and d2 when the formation is designed (m), in [0, 5]: the formation's goals
        sit this much beyond the safety distances, so a vehicle that tracks its goal to within
        the margin never breaks them (the QP's own constraints are active at the optimum). With
        ``earn_margin`` it is the margin before the team has earned one, and the largest.
    earn_margin : bool
        Earn the margins in flight (``gcs.core.safety.TrackingBound``): from how far the members
        holding their goals fly inside their setpoints' separations over the last 10 s (B1 for
        pairs, B2 towards the target), the goals keep d2 + 1.5 B2 and d1 + max(B1, 5 cm) + 5 cm,
        between ``min_tracking_margin_m`` and ``tracking_margin_m``, and the safety filter keeps
        d1 + max(B1, 5 cm) and d2 + B2. Before 10 s of formation flight: ``tracking_margin_m``.
        False: the fixed ``tracking_margin_m`` on the goals and in the filter alike.
    min_tracking_margin_m : float
        Smallest margin the team can earn (m), in [0, 1], at most ``tracking_margin_m``. 1 cm: the
        top detector hovers at d2 plus it and dipped 4.6 mm below (lockstep campaign, 80 runs:
        closest 0.5004 m with 5 mm), so 5 mm left too little of d2.
    on_data_loss : {"continue", "hold"}
        While the Zenoh router is lost (no count batches, no target track): ``"continue"`` keeps
        the last formation around the target's last known position; ``"hold"`` holds every
        vehicle where it was when the link went. Both keep d1 and d2.
    """

    d1_m: finite(0.0, 100.0) = 1.5
    d2_m: finite(0.0, 100.0) = 0.5
    h_m: finite(0.0, 100.0, gt=False) = 0.5
    v_max_m_s: finite(0.0, 30.0) = 3.0
    min_altitude_m: finite(0.0, 100.0, gt=False) = 0.3
    link_loss_s: finite(HEARTBEAT_PERIOD_S, 60.0) = 3.5
    tracking_margin_m: finite(0.0, 5.0, gt=False) = 0.15
    earn_margin: bool = True
    min_tracking_margin_m: finite(0.0, 1.0, gt=False) = 0.01
    on_data_loss: Literal["continue", "hold"] = "continue"

    def __post_init__(self) -> None:
        if self.min_tracking_margin_m > self.tracking_margin_m:
            # The path in msgspec's own form, so gcs.config names the key (the section is the
            # deployment file's [safety]; decoded alone the path still says which key).
            raise msgspec.ValidationError(
                f"must be at most tracking_margin_m = {self.tracking_margin_m!r} - at "
                "`$.safety.min_tracking_margin_m`")

    @property
    def formation_d1_m(self) -> float:
        """Inter-vehicle distance the formation is designed for (m): d1 plus the tracking margin.

        With ``earn_margin`` the distance before a margin is earned, and the largest.
        """
        return self.d1_m + self.tracking_margin_m

    @property
    def formation_d2_m(self) -> float:
        """Vehicle-target distance the formation is designed for (m): d2 plus the tracking margin."""
        return self.d2_m + self.tracking_margin_m



class PlannerConfig(Section, frozen=True):
    """Navigation-function planner parameters (eqs. 7-8); v_max comes from ``safety``.

    Attributes
    ----------
    kappa : float
        Exponent κ of eq. (7), in [1, 1000].
    lam : float
        Obstacle weight λ of eq. (7) (λ_sp = 1e16 in the authors' code for 8 obstacles), in (0, 1e300].
    lam_sq : float
        Squircle-to-sphere switch parameter λ_sq, in (0, 1e300]. The default is the authors'
        value for the paper's world, 4e5 (``gcs.core.planner``'s own default is 1); lockstep runs
        with either value are compared in docs/benchmarks.md.
    k_phi : float
        Gain k_φ (1/m) of the erf slow-down in eq. (8), in (0, 100].
    assignment_margin_m2 : float
        Hysteresis of the assignment (eq. 5), m²: goals are swapped between vehicles only when
        that lowers the summed squared distances by more than this, in [0, 100]. Every swap
        sends vehicles across each other's paths, so small gains are not worth one.
    formation_frame : {"target", "world"}
        ``"target"``: the formation's offsets turn with the target's course (the optimum of eq. 4
        without obstacles is any turn of it about the vertical through the target), so a formation
        that fits beside an obstacle the target circles keeps fitting; ``"world"``: the offsets
        stay fixed in ENU between re-solves (eq. 4 as the paper solves it).
    target_filter_s : float
        Time constant (s) of the smoothing of the target track's position the goals are placed
        on, in [0, 10] (``gcs.core.planner.TargetEstimate``); 0: each track sample as it comes.
    window_opens : {"formation", "team"}
        When the detection window, and with it the deadline T, starts: ``"formation"`` once every
        member of the team is within ``formation_tolerance_m`` of its goal (the paper's T, which
        starts once "the MAV have fallen into formation around their moving target"), or
        ``max_approach_s`` after the team's first tick, whichever comes first; ``"team"``: at the
        team's first tick (the approach counts against the deadline).
    formation_tolerance_m : float
        Distance (m) from its goal within which a member counts as in formation for the window's
        opening, in (0, 10].
    max_approach_s : float
        The window opens at the latest this long (s) after the team's first tick, in (0, 3600].
    formation_qp : {"osqp", "active-set"}
        How the formation QP's warm cycles are solved among obstacles (``gcs.core.formation``,
        "Two QP methods"): ``"osqp"``, a warm OSQP workspace; ``"active-set"``, DAQP from the last
        cycle's active set, faster for large teams at the same PMD bound (docs/benchmarks.md,
        "Formation update"). Without obstacles OSQP is the faster.
    """

    kappa: finite(1.0, 1000.0, gt=False) = 50.0
    lam: finite(0.0, 1e300) = 1e16
    lam_sq: finite(0.0, 1e300) = 4e5
    k_phi: finite(0.0, 100.0) = 1.0
    assignment_margin_m2: finite(0.0, 100.0, gt=False) = 2.0
    formation_frame: Literal["target", "world"] = "target"
    target_filter_s: finite(0.0, 10.0, gt=False) = 0.3
    window_opens: Literal["formation", "team"] = "formation"
    formation_tolerance_m: finite(0.0, 10.0) = 0.2
    max_approach_s: finite(0.0, 3600.0) = 30.0
    formation_qp: Literal["osqp", "active-set"] = "osqp"


class StationConfig(msgspec.Struct, frozen=True, kw_only=True):
    """What the loop body needs of a deployment.

    Attributes
    ----------
    sysids : tuple of int
        The team's MAVLink system ids, in file order.
    cross_sections_m2 : tuple of float
        Each vehicle's detector cross-section χ (m², eq. 1), in the order of ``sysids``.
    detection : DetectionConfig
        Source and detector model and the decision rule (eqs. 1-3).
    safety : SafetyConfig
        Separations (eq. 3d, 3e), height (4d), speed limit (8), altitude floor.
    planner : PlannerConfig
        Navigation-function gains (eqs. 7, 8) and the assignment's hysteresis (eq. 5).
    scenario : Scenario
        The obstacle world and geofence (``protocol.world``).
    """

    sysids: tuple[int, ...]
    cross_sections_m2: tuple[float, ...]
    detection: DetectionConfig
    safety: SafetyConfig
    planner: PlannerConfig
    scenario: Scenario

    def __post_init__(self) -> None:
        if not self.sysids or len(self.sysids) != len(self.cross_sections_m2):
            raise ValueError("StationConfig needs one cross-section per sysid, and at least one vehicle")
