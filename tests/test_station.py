"""gcs/core/station.py, the loop body, driven directly (pure: no sockets, no clock)."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import msgspec
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs.config import DeploymentConfig, load_config
from gcs.core.station import GroundStation, StationStep
from protocol.topics import CountBatch, TargetTrack

ROOT = Path(__file__).resolve().parent.parent
DT = 0.01


@pytest.fixture(scope="module")
def cfg() -> DeploymentConfig:
    return load_config(ROOT / "configs" / "sim.toml")


def _with(cfg: DeploymentConfig, section: str, **values: object) -> DeploymentConfig:
    return msgspec.structs.replace(cfg, **{section: msgspec.structs.replace(getattr(cfg, section), **values)})


@pytest.fixture(scope="module")
def cfg_team(cfg: DeploymentConfig) -> DeploymentConfig:
    """The detection window opens at the team's first tick (the count-placement tests count from it)."""
    return _with(cfg, "planner", window_opens="team")


def _feed(gs: GroundStation, t: float, pos: dict[int, np.ndarray], target: np.ndarray) -> None:
    gs.observe_target(TargetTrack(t=t, pos_enu=tuple(target), vel_enu=(0.0, 0.0, 0.0)))
    for s, p in pos.items():
        gs.observe_vehicle(s, t, p, (0.0, 0.0, 0.0))


def _hover(cfg: DeploymentConfig) -> dict[int, np.ndarray]:
    return {s: np.array([*cfg.scenario.spawns[k][:2], 2.5]) for k, s in enumerate(cfg.sysids)}


def test_streaming_vehicles_hold_then_the_team_gets_a_formation(cfg: DeploymentConfig) -> None:
    gs = GroundStation(cfg.station)
    pos = _hover(cfg)
    target = np.array([5.0, -3.0, 0.0])
    _feed(gs, 0.0, pos, target)
    step = gs.step(0.0, DT, streaming=[1, 2, 3], active=[])
    assert step.team == () and step.formation is None
    for s in (1, 2, 3):
        np.testing.assert_allclose(step.setpoints[s].pos_enu, pos[s])
        np.testing.assert_allclose(step.setpoints[s].vel_enu, 0.0)
    _feed(gs, DT, pos, target)
    step = gs.step(DT, DT, streaming=[1, 2, 3], active=[1, 2, 3])
    assert step.team == (1, 2, 3) and step.formation is not None
    goals = np.asarray(step.formation.goals_enu)
    assert step.formation.sysids == [1, 2, 3]
    d_goal_target = np.linalg.norm(goals - target, axis=1)
    assert d_goal_target.min() >= cfg.safety.formation_d2_m - 1e-6
    pair = [np.linalg.norm(goals[i] - goals[j]) for i, j in ((0, 1), (0, 2), (1, 2))]
    assert min(pair) >= cfg.safety.formation_d1_m - 1e-6
    assert step.detection.decision == "pending" and step.detection.deadline_s == cfg.detection.deadline_s


def test_a_lost_vehicle_leaves_the_formation_in_the_same_tick(cfg: DeploymentConfig) -> None:
    gs = GroundStation(cfg.station)
    pos = _hover(cfg)
    target = np.array([5.0, -3.0, 0.0])
    t = 0.0
    for _ in range(3):
        _feed(gs, t, pos, target)
        step = gs.step(t, DT, [1, 2, 3], [1, 2, 3])
        t += DT
    assert step.formation.sysids == [1, 2, 3]
    _feed(gs, t, pos, target)
    step = gs.step(t, DT, [1, 2], [1, 2])
    assert step.formation.sysids == [1, 2] and set(step.setpoints) == {1, 2}
    goals = np.asarray(step.formation.goals_enu)
    assert np.linalg.norm(goals[0] - goals[1]) >= cfg.safety.formation_d1_m - 1e-6


def test_return_home_flies_back_to_the_hover_points(cfg: DeploymentConfig) -> None:
    gs = GroundStation(cfg.station)
    hover = _hover(cfg)
    target = np.array([5.0, -3.0, 0.0])
    _feed(gs, 0.0, hover, target)
    gs.step(0.0, DT, [1, 2, 3], [])
    away = {s: p + np.array([3.0, 0.0, -1.5]) for s, p in hover.items()}
    _feed(gs, DT, away, target)
    gs.step(DT, DT, [1, 2, 3], [1, 2, 3])
    gs.return_home()
    _feed(gs, 2 * DT, away, target)
    step = gs.step(2 * DT, DT, [1, 2, 3], [1, 2, 3])
    assert step.formation.status == "returning home" and step.at_home == frozenset()
    for s in (1, 2, 3):
        np.testing.assert_allclose(step.goals[s], hover[s])
    _feed(gs, 3 * DT, hover, target)
    step = gs.step(3 * DT, DT, [1, 2, 3], [1, 2, 3])
    assert step.at_home == frozenset({1, 2, 3})


def test_setpoints_never_go_below_the_altitude_floor(cfg: DeploymentConfig) -> None:
    gs = GroundStation(cfg.station)
    low = {s: np.array([*cfg.scenario.spawns[k][:2], 0.05]) for k, s in enumerate(cfg.sysids)}
    target = np.array([5.0, -3.0, 0.0])
    for k in range(50):
        _feed(gs, k * DT, low, target)
        step = gs.step(k * DT, DT, [1, 2, 3], [1, 2, 3] if k else [])
        for out in step.setpoints.values():
            assert out.pos_enu[2] >= cfg.safety.min_altitude_m - 1e-12
            assert out.pos_enu[2] > cfg.safety.min_altitude_m or out.vel_enu[2] >= 0.0


def _flown_for_3_s(cfg: DeploymentConfig, t: float) -> GroundStation:
    """A station whose team hovered from ``t`` for 3 s (trajectories to place batches along)."""
    gs = GroundStation(cfg.station)
    pos = _hover(cfg)
    target = np.array([5.0, -3.0, 0.0])
    for k in range(60):
        _feed(gs, t + k * 0.05, pos, target)
        gs.step(t + k * 0.05, 0.05, [1, 2, 3], [1, 2, 3])
    return gs


def test_counts_are_placed_along_the_trajectory_and_unplaceable_ones_are_gaps(
        cfg_team: DeploymentConfig) -> None:
    cfg = cfg_team
    t = 100.0
    gs = _flown_for_3_s(cfg, t)
    # Vehicle 2's telemetry stops for 2.5 s; its detector's batches still come.
    pos, target = _hover(cfg), np.array([5.0, -3.0, 0.0])
    for k in range(1, 51):
        _feed(gs, t + 2.95 + 0.05 * k, {1: pos[1], 3: pos[3]}, target)
        gs.step(t + 2.95 + 0.05 * k, 0.05, [1, 2, 3], [1, 2, 3])
    assert gs.add_counts(CountBatch(sysid=1, seq=0, t0=t + 1.0, t1=t + 1.1, counts=1)) == "accepted"  # placed
    gs.add_counts(CountBatch(sysid=2, seq=0, t0=t + 5.0, t1=t + 5.1, counts=0))   # no trajectory: gap
    gs.add_counts(CountBatch(sysid=3, seq=0, t0=t - 50.0, t1=t - 49.9, counts=0))  # before the window
    step = gs.step(t + 5.5, 0.05, [1, 2, 3], [1, 2, 3])
    d = step.detection
    assert d.gaps == 1
    assert d.refused == {"before_window": 1}
    assert d.statistic > 0.0  # one count where mu > 1
    assert d.elapsed_s == pytest.approx(5.5, abs=1e-9)


def test_a_batch_reads_only_its_window_of_the_history_and_interpolates_the_same() -> None:
    from gcs.core.station import _Track

    rng = np.random.default_rng(7)
    tr = _Track()
    times = np.cumsum(rng.uniform(0.005, 0.02, 3000))
    pos = rng.normal(size=(3000, 3))
    for t, p in zip(times, pos, strict=True):
        tr.add(float(t), p, (0.0, 0.0, 0.0))
    for t0 in (times[100] + 0.001, times[-50], times[-1] - 0.05, times[-1] + 0.5):
        t1 = t0 + 0.1
        wt, wp = tr.window(t0, t1)
        assert len(wt) < 40 and np.all(np.diff(wt) > 0)
        ts = np.linspace(t0, t1, 17)
        for k in range(3):
            np.testing.assert_array_equal(np.interp(ts, wt, wp[:, k]), np.interp(ts, times, pos[:, k]))


def test_a_burst_of_batches_is_folded_over_a_few_ticks_and_none_is_lost(cfg_team: DeploymentConfig) -> None:
    t = 100.0
    gs = _flown_for_3_s(cfg_team, t)
    for s in range(25):   # what 25 detectors closing their batches together would send
        gs.add_counts(CountBatch(sysid=1 + s % 3, seq=s // 3, t0=t + 1.0 + 0.1 * (s // 3),
                                 t1=t + 1.1 + 0.1 * (s // 3), counts=1))
    left, stats = [], []
    for k in range(4):
        d = gs.step(t + 3.0 + k * 0.01, 0.01, [1, 2, 3], [1, 2, 3]).detection
        left.append(len(gs._pending))
        stats.append(d.statistic)
    assert left == [15, 5, 0, 0]
    assert stats[0] < stats[1] < stats[2] == stats[3]
    assert d.gaps == 0


def _fly_ideal(cfg: DeploymentConfig, seconds: float,
               target_at: Callable[[float], tuple[np.ndarray, np.ndarray]],
               dt: float = 0.02) -> list[tuple[float, StationStep, GroundStation]]:
    """A station whose team flies its setpoints exactly (each vehicle where it was told to be).

    ``target_at(t)`` gives the target's (position, velocity); the team starts hovering at its
    spawn points. Returns every ``StationStep``.
    """
    gs = GroundStation(cfg.station)
    state = {s: (p, np.zeros(3)) for s, p in _hover(cfg).items()}
    steps = []
    for k in range(round(seconds / dt)):
        t = k * dt
        pos, vel = target_at(t)
        gs.observe_target(TargetTrack(t=t, pos_enu=tuple(pos), vel_enu=tuple(vel)))
        for s, (p, v) in state.items():
            gs.observe_vehicle(s, t, p, v)
        step = gs.step(t, dt, [1, 2, 3], [1, 2, 3])
        state = {s: (o.pos_enu, o.vel_enu) for s, o in step.setpoints.items()}
        steps.append((t, step, gs))
    return steps


def _line(t: float) -> tuple[np.ndarray, np.ndarray]:
    return np.array([4.0 - 0.5 * t, -3.0, 0.0]), np.array([-0.5, 0.0, 0.0])


@pytest.mark.timeout(60)
def test_the_window_opens_once_the_team_holds_the_formation_it_earned(cfg: DeploymentConfig) -> None:
    steps = _fly_ideal(cfg, 20.0, _line)
    opened = [t for t, step, _ in steps if step.detection.elapsed_s > 0.0]
    gs = steps[-1][2]
    start = gs.window_start_s
    assert start is not None and opened
    # Not at the team's first tick: after ten seconds of samples in formation, with the margins
    # earned and the goals settled on them.
    assert 10.0 < start < 18.0
    assert all(step.detection.decision == "pending" and step.detection.elapsed_s == 0.0
               for t, step, _ in steps if t < start)
    # The goals it then holds are the paper's d2 (the top detector) plus the least margin, and d1
    # plus the filter's floor and room: the few millimetres by which these vehicles, stepped to
    # their last setpoint, lag the new one are all the error they show.
    goals = np.asarray(steps[-1][1].formation.goals_enu)
    target = _line(steps[-1][0])[0]
    top = np.linalg.norm(goals - target, axis=1).min()
    assert top == pytest.approx(cfg.safety.d2_m + cfg.safety.min_tracking_margin_m, abs=1e-3)
    pair = min(np.linalg.norm(goals[i] - goals[j]) for i, j in ((0, 1), (0, 2), (1, 2)))
    assert pair == pytest.approx(cfg.safety.d1_m + 0.1, abs=2e-3)
    assert steps[-1][1].formation.pmd_bound < 0.5 * steps[0][1].formation.pmd_bound


@pytest.mark.timeout(60)
def test_the_window_opens_at_the_first_tick_or_after_the_longest_approach(cfg: DeploymentConfig) -> None:
    at_once = _fly_ideal(_with(cfg, "planner", window_opens="team"), 0.1, _line)
    assert at_once[-1][2].window_start_s == 0.0
    # A fixed margin, nothing to earn: open as soon as every member is within the tolerance.
    fixed = _fly_ideal(_with(cfg, "safety", earn_margin=False), 8.0, _line)
    start = fixed[-1][2].window_start_s
    assert start is not None and 1.0 < start < 8.0
    goals = np.asarray(fixed[-1][1].formation.goals_enu)
    target = _line(fixed[-1][0])[0]
    assert np.linalg.norm(goals - target, axis=1).min() >= cfg.safety.formation_d2_m - 1e-6
    # A team that never gets there: the window opens max_approach_s after its first tick.
    gs = GroundStation(_with(cfg, "planner", max_approach_s=0.5).station)
    far = _hover(cfg)
    for k in range(40):
        _feed(gs, k * 0.02, far, np.array([5.0, -3.0, 0.0]))
        gs.step(k * 0.02, 0.02, [1, 2, 3], [1, 2, 3])
    assert gs.window_start_s == pytest.approx(0.5, abs=0.021)


@pytest.mark.timeout(60)
def test_the_formation_turns_with_the_target_it_circles(cfg: DeploymentConfig) -> None:
    radius, speed, centre = 2.5, 1.0, np.array([2.0, -3.0, 0.0])
    w = speed / radius

    def circle(t: float) -> tuple[np.ndarray, np.ndarray]:
        c, s_ = math.cos(w * t), math.sin(w * t)
        return centre + radius * np.array([c, s_, 0.0]), speed * np.array([-s_, c, 0.0])

    # In the open (the paper's boxes would reshape the formation as it passes them).
    free = _with(_with(cfg, "safety", earn_margin=False), "scenario", obstacles=[])
    steps = _fly_ideal(free, 14.0, circle)
    angles = []
    for t, step, _ in steps[-300:]:
        goals = np.asarray(step.formation.goals_enu)
        o = goals - circle(t)[0]
        far = o[np.argmax(np.linalg.norm(o[:, :2], axis=1))]
        angles.append(math.atan2(far[1], far[0]) - w * t)        # in the target's frame
    turned = np.unwrap(angles)
    assert np.ptp(turned) < 0.02          # fixed in the target's frame while it turns 1.2 rad



@settings(max_examples=300)
@given(st.lists(st.floats(0.0, 100.0, allow_nan=False), min_size=1, max_size=60, unique=True),
       st.floats(-5.0, 105.0, allow_nan=False), st.floats(0.0, 20.0, allow_nan=False))
def test_a_tracks_window_is_its_samples_over_the_interval_and_one_beyond_each_end(
        times: list[float], t0: float, length: float) -> None:
    # What the count batches are folded along (gcs.core.station._Track.window, found by bisection):
    # every sample in [t0, t1], the last one before t0 and the first one after t1 where they exist.
    from gcs.core.station import _Track

    track = _Track()
    for t in sorted(times):
        track.add(t, (t, 2.0 * t, 0.0), (0.0, 0.0, 0.0))
    t1 = t0 + length
    kept = [t for t in track.t[track.first:]]
    before = [t for t in kept if t < t0][-1:]
    after = [t for t in kept if t > t1][:1]
    want = before + [t for t in kept if t0 <= t <= t1] + after
    ts, ps = track.window(t0, t1)
    assert ts.tolist() == want
    assert ps.shape == (len(want), 3) and ps[:, 1].tolist() == [2.0 * t for t in want]


def test_a_track_keeps_the_last_minute_and_trims_in_bulk() -> None:
    from gcs.core.station import _HISTORY_S, _Track

    track = _Track()
    for k in range(20000):  # 400 s at 50 Hz
        track.add(0.02 * k, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    newest = track.t[-1]
    assert track.t[track.first] >= newest - _HISTORY_S > track.t[track.first] - 0.021
    assert len(track.t) < 3000 + 4097  # the minute, and at most one bulk trim's worth more
    assert track.covers(newest - 10.0, newest, 0.0) and not track.covers(newest - 70.0, newest, 0.0)
