"""Planner (eq. 8 + feed-forward + bounded acceleration) flown through a double integrator."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs.core.navigation import NavigationFunction
from gcs.core.planner import (
    FleetPlanner,
    Planner,
    PlannerOutput,
    PlannerParams,
    ReferenceState,
    TargetEstimate,
    desired_velocity,
    formation_goals,
    reference_step,
    rotate_z,
)
from protocol.world import Scenario, load_scenario

DT = 0.01
KP, KD = 16.0, 8.0     # position loop of the stand-in vehicle (critically damped, 4 rad/s)


@pytest.fixture(scope="module")
def world() -> Scenario:
    return load_scenario("paper")


def _fly(x: np.ndarray, v: np.ndarray, pos_d: np.ndarray, vel_d: np.ndarray,
         acc_d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One step of a double integrator tracking the set-point with acceleration feed-forward."""
    a = acc_d + KP * (pos_d - x) + KD * (vel_d - v)
    return x + v * DT + 0.5 * a * DT * DT, v + a * DT


def _sample_free(world: Scenario, rng: np.random.Generator, n: int) -> np.ndarray:
    """Points in the geofence, 0.75 m from its walls and from every obstacle."""
    lo = np.add(world.workspace.min, 0.75)
    hi = np.subtract(world.workspace.max, 0.75)
    out = np.empty((0, 3))
    while len(out) < n:
        p = rng.uniform(lo, hi, (4 * n, 3))
        out = np.vstack([out, p[world.obstacle_distance(p) > 0.75]])
    return out[:n]


@pytest.mark.timeout(120)
def test_200_random_pairs_reach_static_goals_without_collision(world: Scenario) -> None:
    params = PlannerParams()
    nav = NavigationFunction(world, params.kappa, params.lam, params.lam_sq)
    rng = np.random.default_rng(2026)
    n = 200
    start, goal = _sample_free(world, rng, n), _sample_free(world, rng, n)
    x, v = start.copy(), np.zeros((n, 3))
    ref = ReferenceState(x.copy(), v.copy())
    reached = np.zeros(n, bool)
    min_clear = np.full(n, np.inf)
    max_acc = 0.0
    for _ in range(4000):
        ref, acc, _ = reference_step(nav, params, ref, DT, goal, np.zeros((n, 3)))
        max_acc = max(max_acc, float(np.linalg.norm(acc, axis=1).max()))
        x, v = _fly(x, v, ref.pos_enu, ref.vel_enu, acc)
        min_clear = np.minimum(min_clear, world.obstacle_distance(x))
        assert np.all(x >= world.workspace.min) and np.all(x <= world.workspace.max)
        reached |= np.linalg.norm(x - goal, axis=1) < 0.1
        if reached.all():
            break
    assert reached.all(), f"{(~reached).sum()} paths stalled: {start[~reached]} -> {goal[~reached]}"
    assert min_clear.min() > 0.0
    assert max_acc <= params.a_max * (1 + 1e-9)


@pytest.mark.parametrize("path", ["line", "circle"])
def test_moving_goal_is_tracked_without_lag(world: Scenario, path: str) -> None:
    planner = Planner(world, PlannerParams())
    speed = 1.8
    x, v = (np.array([-9.0, -6.0, 6.0]) if path == "line" else np.array([-8.0, -3.0, 6.0])), np.zeros(3)
    errors = []
    for k in range(1500):
        t = k * DT
        if path == "line":
            heading = np.array([0.6, 0.8, 0.0])
            g, gv = np.array([-9.0, -5.0, 6.0]) + speed * t * heading, speed * heading
            if g[1] > 8.0:
                break
        else:
            radius, centre = 3.0, np.array([-3.0, -1.5, 6.0])
            w = speed / radius
            g = centre + radius * np.array([math.cos(w * t), math.sin(w * t), 0.0])
            gv = speed * np.array([-math.sin(w * t), math.cos(w * t), 0.0])
        out = planner.step(DT, x, v, g, gv, np.zeros((0, 3)))
        x, v = _fly(x, v, out.pos_enu, out.vel_enu, out.acc_enu)
        errors.append(float(np.linalg.norm(x - g)))
    steady = np.array(errors[400 if path == "line" else 800:])     # after the approach
    assert len(steady) > 300
    assert steady.max() <= 0.1


def test_plain_eq8_would_lag_and_feed_forward_removes_it() -> None:
    # At the goal eq. (8) alone commands zero; with the feed-forward it commands the goal's velocity.
    gv = np.array([1.8, 0.0, 0.0])
    descent = np.array([1.0, 0.0, 0.0])
    np.testing.assert_allclose(desired_velocity(descent, 0.0, gv, 1.0, 3.0), gv)
    np.testing.assert_allclose(desired_velocity(descent, 0.0, np.zeros(3), 1.0, 3.0), 0.0)
    far = desired_velocity(descent, 10.0, gv, 1.0, 3.0)
    np.testing.assert_allclose(far, 3.0 * descent, rtol=1e-9)           # eq. (8) far away
    fast = desired_velocity(-descent, 0.2, np.array([5.0, 0.0, 0.0]), 1.0, 3.0)
    assert np.linalg.norm(fast) <= 3.0 + 1e-12                           # v_max holds


def test_setpoints_are_consistent_and_bounded(world: Scenario) -> None:
    params = PlannerParams(a_max=4.0)
    planner = Planner(world, params)
    x, v = np.array([-8.0, -3.0, 0.5]), np.zeros(3)
    goal = np.array([7.5, 4.0, 6.0])
    prev: PlannerOutput | None = None
    for _ in range(600):
        out = planner.step(DT, x, v, goal, np.zeros(3), np.zeros((0, 3)))
        assert np.linalg.norm(out.acc_enu) <= params.a_max * (1 + 1e-9)
        assert np.linalg.norm(out.vel_enu) <= params.v_max * (1 + 1e-9)
        assert out.yaw_enu == params.yaw_enu and 0.0 <= out.phi <= 1.0
        if prev is not None:
            # The velocity is the integral of the acceleration, the position of the velocity.
            np.testing.assert_allclose(out.vel_enu, prev.vel_enu + out.acc_enu * DT, atol=1e-12)
            np.testing.assert_allclose(out.pos_enu, prev.pos_enu + prev.vel_enu * DT
                                       + 0.5 * out.acc_enu * DT * DT, atol=1e-12)
        prev = out
        x, v = _fly(x, v, out.pos_enu, out.vel_enu, out.acc_enu)


def test_reference_is_reanchored_when_the_vehicle_falls_behind(world: Scenario) -> None:
    planner = Planner(world, PlannerParams(reanchor_m=1.0))
    goal = np.array([5.0, 5.0, 3.0])
    pos = np.array([-8.0, -3.0, 3.0])
    for _ in range(100):                       # the vehicle does not move (stuck on the ground)
        out = planner.step(DT, pos, np.zeros(3), goal, np.zeros(3), np.zeros((0, 3)))
    assert np.linalg.norm(out.pos_enu - pos) <= 1.0 + 3.0 * DT


def test_reference_started_inside_the_inflated_margin_is_pushed_out(world: Scenario) -> None:
    params = PlannerParams()
    planner = Planner(world, params)
    nav = planner.navigation
    pos = np.array([0.0, -4.0 + 0.8 + 0.1, 2.0])       # 10 cm from the box face at (0, -4)
    assert not nav.evaluate(pos, pos).free
    goal = np.array([0.0, 1.0, 2.0])
    x, v = pos.copy(), np.zeros(3)
    for _ in range(600):  # 6 s: the barrier pushes out at alpha_static |c|
        out = planner.step(DT, x, v, goal, np.zeros(3), np.zeros((0, 3)))
        assert np.all(np.isfinite(out.pos_enu)) and np.all(np.isfinite(out.acc_enu))
        x, v = _fly(x, v, out.pos_enu, out.vel_enu, out.acc_enu)
    assert nav.evaluate(x, goal).free
    assert world.obstacle_distance(x) > 0.0


@pytest.mark.parametrize("floor", [0.0, 0.45])
def test_the_floor_row_keeps_the_reference_above_min_altitude(world: Scenario, floor: float) -> None:
    # A goal below the floor (as in a crowd pressed down by its neighbours): with the row the
    # reference stops at min_altitude_m and stays; without it (the default) at phi's floor.
    params = PlannerParams(min_altitude_m=floor)
    planner = Planner(world, params)
    x, v = np.array([-3.0, 6.0, 2.5]), np.zeros(3)
    goal = np.array([-1.0, 6.0, 0.05])
    lowest = np.inf
    for _ in range(500):
        out = planner.step(DT, x, v, goal, np.zeros(3), np.zeros((0, 3)))
        lowest = min(lowest, float(out.pos_enu[2]))
        x, v = _fly(x, v, out.pos_enu, out.vel_enu, out.acc_enu)
    phi_floor = world.workspace.min[2] + params.floor_clearance_m
    if floor > 0.0:
        assert floor <= lowest < floor + 0.05
        assert out.pos_enu[2] == pytest.approx(floor + 0.02, abs=5e-3)      # resting at the row
    else:
        assert phi_floor <= lowest < phi_floor + 0.05


def test_params_validate_and_load_from_a_mapping() -> None:
    p = PlannerParams.from_mapping({"kappa": 14, "lam": 1e6, "lam_sq": 2.0, "k_phi": 0.8, "v_max": 2.5})
    assert (p.kappa, p.lam, p.lam_sq, p.k_phi, p.v_max) == (14.0, 1e6, 2.0, 0.8, 2.5)
    with pytest.raises(ValueError, match=r"unknown parameter.*kapa"):
        PlannerParams.from_mapping({"kapa": 14})
    with pytest.raises(ValueError, match="k_phi"):
        PlannerParams.from_mapping({"k_phi": "fast"})
    assert PlannerParams.from_mapping({"v_max": np.float32(2.0)}).v_max == 2.0
    for field, bad in (("v_max", -1.0), ("kappa", 0.5), ("a_max", math.inf), ("squircle_s", 1.0),
                       ("tau_s", 0.0), ("lam", float("nan")), ("min_altitude_m", -0.1)):
        with pytest.raises(ValueError, match=field):
            PlannerParams(**{field: bad})


def test_step_refuses_bad_input(world: Scenario) -> None:
    planner = Planner(world)
    ok = dict(pos_enu=np.array([0.0, 0.0, 3.0]), vel_enu=np.zeros(3), goal_enu=np.array([1.0, 1.0, 3.0]),
              goal_vel_enu=np.zeros(3), others_pos_enu=np.zeros((0, 3)))
    for dt in (0.0, -0.01, math.nan, 2.0, True):
        with pytest.raises(ValueError, match="dt"):
            planner.step(dt, **ok)
    for key, bad in (("pos_enu", [0.0, math.nan, 1.0]), ("goal_enu", [1.0, 2.0]),
                     ("goal_vel_enu", [math.inf, 0.0, 0.0]), ("others_pos_enu", np.zeros((2, 2)))):
        with pytest.raises(ValueError, match=key):
            planner.step(DT, **(ok | {key: bad}))
    out = planner.step(DT, **ok)               # and it still works after refusals
    assert np.all(np.isfinite(out.pos_enu))


def test_goal_inside_an_obstacle_stops_the_vehicle_outside_it(world: Scenario) -> None:
    planner = Planner(world)
    x, v = np.array([0.0, 0.0, 2.0]), np.zeros(3)
    goal = np.array([0.0, 4.0, 1.0])                  # inside the box at (0, 4)
    for _ in range(800):
        out = planner.step(DT, x, v, goal, np.zeros(3), np.zeros((0, 3)))
        assert np.all(np.isfinite(out.pos_enu)) and np.all(np.isfinite(out.acc_enu))
        x, v = _fly(x, v, out.pos_enu, out.vel_enu, out.acc_enu)
        assert world.obstacle_distance(x) > 0.0
    assert world.obstacle_distance(x) < 0.8   # held at the inflated face, as close as it may


def test_fleet_planner_matches_one_planner_per_vehicle(world: Scenario) -> None:
    """The batched cycle gives the per-vehicle planners' set-points, with neighbours near enough
    to engage the safety filter, a vehicle outside the batch and a re-anchor."""
    rng = np.random.default_rng(11)
    params = PlannerParams(d1_m=1.5)
    fleet = FleetPlanner(world, params)
    singles = {i: Planner(world, params, navigation=fleet.navigation) for i in (4, 7, 9)}
    ids = [4, 7, 9]
    x = np.array([[-3.0, 2.0, 1.0], [-2.0, 2.6, 1.2], [-2.6, 1.2, 0.9]])
    v = np.zeros((3, 3))
    outsider = np.array([[-2.5, 3.5, 1.0]])
    goal_vel = np.array([1.0, -0.5, 0.0])
    prev = None
    for k in range(150):
        goals = np.array([[2.0, -2.0, 0.8], [3.5, -2.0, 0.8], [2.7, -3.2, 0.8]]) + goal_vel * k * DT
        if k == 80:
            x[1] += [1.5, 0.0, 0.0]   # a gust: vehicle 7 leaves its reference behind
        # The neighbours' frames are where their references are heading at the start of the step:
        # the last set-point's velocity plus tau times its acceleration, or the measured velocity
        # where the reference is (re-)anchored.
        ref_vel = np.array([prev[j].vel_enu + params.tau_s * prev[j].acc_enu if prev is not None
                            and np.linalg.norm(prev[j].pos_enu - x[j]) <= params.reanchor_m else v[j]
                            for j in range(3)])
        target = (np.array([-2.4, 1.8, 0.0]) + goal_vel * k * DT, goal_vel, 0.65)
        outs = fleet.step(DT, ids, x, v, goals, np.tile(goal_vel, (3, 1)), outsider, target)
        for j, i in enumerate(ids):
            others = np.concatenate([np.delete(x, j, axis=0), outsider])
            others_vel = np.concatenate([np.delete(ref_vel, j, axis=0), np.zeros((1, 3))])
            one = singles[i].step(DT, x[j], v[j], goals[j], goal_vel, others, others_vel, target)
            np.testing.assert_allclose(outs[j].pos_enu, one.pos_enu, atol=1e-9)
            np.testing.assert_allclose(outs[j].vel_enu, one.vel_enu, atol=1e-9)
            np.testing.assert_allclose(outs[j].acc_enu, one.acc_enu, atol=1e-7)
            assert outs[j].phi == pytest.approx(one.phi, abs=1e-12)
        for j in range(3):
            x[j], v[j] = _fly(x[j], v[j], outs[j].pos_enu, outs[j].vel_enu, outs[j].acc_enu)
        x += rng.normal(0.0, 1e-3, x.shape)
        prev = outs
    with pytest.raises(ValueError, match="repeat"):
        fleet.step(DT, [1, 1], x[:2], v[:2], x[:2], v[:2])
    with pytest.raises(ValueError, match="shape"):
        fleet.step(DT, [1, 2], x, v[:2], x[:2], v[:2])



def test_fleet_planner_keeps_d2_from_a_moving_target_even_when_sent_onto_it(world: Scenario) -> None:
    params = PlannerParams()
    fleet = FleetPlanner(world, params)
    d2 = 0.65
    tgt, tgt_vel = np.array([-3.0, 6.0, 0.0]), np.array([1.2, 0.0, 0.0])
    x, v = np.array([[1.0, 6.0, 1.0]]), np.zeros((1, 3))
    closest = np.inf
    for _ in range(400):
        tgt = tgt + tgt_vel * DT
        goal = (tgt + np.array([0.0, 0.0, 0.3]))[None]   # a goal inside d2: the row must win
        out = fleet.step(DT, [1], x, v, goal, tgt_vel[None], None, (tgt, tgt_vel, d2))[0]
        closest = min(closest, float(np.linalg.norm(out.pos_enu - tgt)))
        x[0], v[0] = _fly(x[0], v[0], out.pos_enu, out.vel_enu, out.acc_enu)
    assert d2 - 0.02 <= closest < d2 + 0.1   # it came as close as allowed, and no closer
    with pytest.raises(ValueError, match="target"):
        fleet.step(DT, [1], x, v, x, v, None, (np.array([np.nan, 0.0, 0.0]), tgt_vel, d2))


def test_fleet_planner_keeps_each_members_reference_across_team_changes_and_resets(world: Scenario) -> None:
    """A member that sits out a cycle resumes from its own reference, not from its measured state;
    ``reset`` re-anchors only the members it names (or all)."""
    params = PlannerParams()
    fleet = FleetPlanner(world, params)
    x = np.array([[-3.0, 2.0, 1.0], [-1.0, 2.0, 1.0], [1.0, 2.0, 1.0]])
    goals = x + np.array([0.0, -2.0, 0.0])
    zero = np.zeros((3, 3))
    for _ in range(60):
        last = fleet.step(DT, [1, 2, 3], x, zero, goals, zero)
    ref = {i: out.pos_enu for i, out in zip([1, 2, 3], last, strict=True)}
    # The measurements lag the references by less than reanchor_m: references are kept.
    lagging = x + 0.5 * (np.array([ref[1], ref[2], ref[3]]) - x)
    gap = np.linalg.norm(lagging - np.array(list(ref.values())), axis=1)
    near = 2.0 * params.v_max * DT   # farther than one cycle can move a reference
    assert np.all(gap < params.reanchor_m) and np.all(gap > 4.0 * near)

    def moved_from(out, start) -> float:
        return float(np.linalg.norm(out.pos_enu - start))

    pair = fleet.step(DT, [2, 3], lagging[1:], zero[1:], goals[1:], zero[1:])
    assert all(moved_from(out, ref[i]) < near for out, i in zip(pair, [2, 3], strict=True))
    ref.update({2: pair[0].pos_enu, 3: pair[1].pos_enu})
    back = fleet.step(DT, [1, 2, 3], lagging, zero, goals, zero)
    assert all(moved_from(out, ref[i]) < near for out, i in zip(back, [1, 2, 3], strict=True))
    ref = {i: out.pos_enu for i, out in zip([1, 2, 3], back, strict=True)}
    fleet.reset([2])
    again = fleet.step(DT, [1, 2, 3], lagging, zero, goals, zero)
    assert moved_from(again[0], ref[1]) < near and moved_from(again[2], ref[3]) < near
    assert moved_from(again[1], lagging[1]) < near and moved_from(again[1], ref[2]) > 2.0 * near
    fleet.reset()
    fresh = fleet.step(DT, [1, 2, 3], lagging, zero, goals, zero)
    assert all(moved_from(out, lagging[j]) < near for j, out in enumerate(fresh))


def test_goal_acceleration_feed_forward_removes_the_lag_behind_a_circling_goal(world: Scenario) -> None:
    # A goal circling at 1.5 m/s on a 2 m radius (1.1 m/s^2): without its acceleration the velocity
    # smoothing lags by tau a and the reference settles some tau a / (1.13 k_phi v_max) off the goal.
    p = PlannerParams()
    nav = NavigationFunction(world, p.kappa, p.lam, p.lam_sq)
    radius, speed, centre = 2.0, 1.5, np.array([-3.0, -1.5, 6.0])
    w = speed / radius
    off = {}
    for feed in (False, True):
        ref = ReferenceState(centre[None] + [[radius, 0.0, 0.0]], np.array([[0.0, speed, 0.0]]))
        errors = []
        def goal(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            c, s_ = math.cos(w * t), math.sin(w * t)
            return (centre + radius * np.array([c, s_, 0.0]), speed * np.array([-s_, c, 0.0]),
                    -w * speed * np.array([c, s_, 0.0]))
        for k in range(900):
            g, gv, ga = goal((k + 1) * DT)   # the step takes the reference to (k + 1) DT
            ref, _, _ = reference_step(nav, p, ref, DT, g[None], gv[None],
                                       goal_acc_enu=ga[None] if feed else None)
            errors.append(float(np.linalg.norm(ref.pos_enu[0] - g)))
        off[feed] = max(errors[-300:])
    assert off[False] > 0.03
    assert off[True] < 0.005 and off[True] < off[False] / 8


def test_target_estimate_smooths_the_track_and_follows_its_course() -> None:
    rng = np.random.default_rng(3)
    est = TargetEstimate(0.3)
    radius, speed = 3.0, 1.5
    w = speed / radius
    errs_raw, errs = [], []
    for k in range(2600):             # 26 s at 100 Hz: more than two laps
        t = k * DT
        c, s_ = math.cos(w * t), math.sin(w * t)
        true = np.array([radius * c, radius * s_, 0.0])
        vel = speed * np.array([-s_, c, 0.0])
        noisy = true + np.array([*rng.normal(0.0, 0.05, 2), 0.0])
        est.update(t, noisy, vel)
        if k > 200:
            errs_raw.append(np.linalg.norm(noisy - true))
            errs.append(np.linalg.norm(est.state(t).pos_enu - true))
    assert np.sqrt(np.mean(np.square(errs))) < 0.2 * np.sqrt(np.mean(np.square(errs_raw)))
    st = est.state(t)
    assert st.heading_rad == pytest.approx(w * t, abs=0.02)          # accumulated, two laps and more
    assert st.turn_rate_rad_s == pytest.approx(w, abs=1e-3)
    assert st.frame_turn_rate_rad_s == pytest.approx(w, abs=1e-3)      # the frame turns as fast...
    assert st.heading_rad - st.frame_heading_rad == pytest.approx(w * est.frame_tau_s, abs=0.01)  # ...lagging
    np.testing.assert_allclose(st.acc_enu[:2], -w * speed * np.array([c, s_]), atol=2e-3)
    # Carried forward at most max_extrapolation_s; a jump restarts it; a slow target keeps its course.
    np.testing.assert_allclose(est.state(t + 10.0).pos_enu, st.pos_enu + st.vel_enu * 0.5)
    est.update(t + DT, np.array([20.0, 0.0, 0.0]), np.zeros(3))
    np.testing.assert_allclose(est.state(t + DT).pos_enu, [20.0, 0.0, 0.0])
    assert est.state(t + DT).heading_rad == pytest.approx(st.heading_rad, abs=0.02)
    with pytest.raises(ValueError, match="tau_s"):
        TargetEstimate(-1.0)
    with pytest.raises(ValueError, match="frame_tau_s"):
        TargetEstimate(0.3, frame_tau_s=0.0)


def test_formation_goals_are_the_motion_of_offsets_turning_about_the_target() -> None:
    est = TargetEstimate(0.0)
    est.update(0.0, [1.0, 2.0, 0.0], [1.5, 0.0, 0.0])
    target = est.state(0.0)
    offsets = np.array([[0.0, 0.0, 0.5], [1.5, 0.0, 0.5], [-0.75, 1.3, 0.5]])
    w, h = 0.5, 1e-4
    pos, vel, acc = formation_goals(target, offsets, w)
    np.testing.assert_allclose(pos, target.pos_enu + offsets)
    # Finite differences of g(t) = x_t + v_t t + R(w t) o.
    def g(t: float) -> np.ndarray:
        return target.pos_enu + target.vel_enu * t + rotate_z(offsets, w * t)
    np.testing.assert_allclose(vel, (g(h) - g(-h)) / (2 * h), atol=1e-6)
    np.testing.assert_allclose(acc, (g(h) - 2 * g(0.0) + g(-h)) / h**2, atol=1e-4)
    np.testing.assert_allclose(rotate_z(np.array([1.0, 0.0, 0.3]), math.pi / 2), [0.0, 1.0, 0.3], atol=1e-12)


def test_fleet_planner_keeps_the_separation_it_is_given_for_the_step(world: Scenario) -> None:
    # Two vehicles 1.55 m apart told to swap ends: with d1_m = 1.6 for the step the rows push them
    # apart at once; at the parameters' 1.5 m they may still close.
    fleet = FleetPlanner(world, PlannerParams(d1_m=1.5))
    pos = np.array([[-3.0, -1.5, 2.0], [-1.45, -1.5, 2.0]])
    goals = pos[::-1].copy()
    zero = np.zeros((2, 3))
    closing = {}
    for d1 in (None, 1.6):
        fleet.reset()
        outs = fleet.step(DT, [1, 2], pos, zero, goals, zero, d1_m=d1)
        closing[d1] = float(outs[0].vel_enu[0] - outs[1].vel_enu[0])
    assert closing[None] > 0.0 > closing[1.6]
    with pytest.raises(ValueError, match="d1_m"):
        fleet.step(DT, [1, 2], pos, zero, goals, zero, d1_m=-1.0)



def test_fleet_planner_widens_the_rows_by_the_members_tracking_lag(world: Scenario) -> None:
    # Two vehicles 2.2 m apart told to swap ends (no tie-break: they stop head-on), vehicle 1 on
    # its reference, vehicle 2 measured
    # 0.4 m below its own (thrown off it) every cycle: with lag_floor_m the measured pair keeps
    # d1 + 0.4 m, so that the pair is d1 apart once vehicle 2 is back on its reference; without,
    # the measured pair closes further.
    zero = np.zeros((2, 3))
    below = np.array([0.0, 0.0, 0.4])
    closest = {}
    for floor in (None, (1.5, 0.5)):
        fleet = FleetPlanner(world, PlannerParams(d1_m=1.5, keep_right=0.0))
        pos = np.array([[-3.0, -1.5, 2.0], [-0.8, -1.5, 2.4]])
        goals = np.array([[-0.8, -1.5, 2.0], [-3.0, -1.5, 2.0]])
        closest[floor] = np.inf
        for _ in range(300):
            outs = fleet.step(DT, [1, 2], pos, zero, goals, zero, lag_floor_m=floor)
            pos = np.array([outs[0].pos_enu, outs[1].pos_enu - below])
            closest[floor] = min(closest[floor], float(np.linalg.norm(pos[0] - pos[1])))
    assert closest[(1.5, 0.5)] >= 1.5 + 0.4 - 0.03 and closest[None] < closest[(1.5, 0.5)] - 0.2
    with pytest.raises(ValueError, match="lag_floor_m"):
        fleet.step(DT, [1, 2], pos, zero, goals, zero, lag_floor_m=(1.5, -0.5))


def test_fleet_planner_keeps_d2_plus_the_lag_from_the_target(world: Scenario) -> None:
    # A vehicle sent onto a standing target, 0.3 m farther from it than its reference every cycle:
    # with lag_floor_m the vehicle stays d2 + 0.3 m from the target, so that its reference (0.3 m
    # nearer) stays d2 from it.
    d2, lag = 0.5, 0.3
    tgt, zero = np.array([-3.0, 6.0, 1.0]), np.zeros(3)
    fleet = FleetPlanner(world, PlannerParams())
    x = np.array([[1.0, 6.0, 1.0]])
    closest = np.inf
    for _ in range(400):
        out = fleet.step(DT, [1], x, np.zeros((1, 3)), tgt[None], zero[None], None, (tgt, zero, d2),
                         lag_floor_m=(1.5, d2))[0]
        away = out.pos_enu - tgt
        x = (out.pos_enu + lag * away / np.linalg.norm(away))[None]
        closest = min(closest, float(np.linalg.norm(x[0] - tgt)))
    assert d2 + 0.3 - 0.03 <= closest < d2 + 0.3 + 0.1
