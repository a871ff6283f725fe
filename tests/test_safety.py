"""Inter-vehicle safety: the reciprocal barrier filter, alone and inside three planners."""

from __future__ import annotations

import math

import numpy as np
import pytest
import qpsolvers
from scipy import sparse

from gcs.core.navigation import NavigationFunction
from gcs.core.planner import Planner, PlannerParams, ReferenceState, reference_step
from gcs.core.safety import (
    TrackingBound,
    barrier_rows,
    fleet_vehicle_rows,
    inward_errors,
    project_velocity,
    vehicle_rows,
)
from protocol.world import Scenario, load_scenario

DT = 0.01
KP, KD = 16.0, 8.0


@pytest.fixture(scope="module")
def world() -> Scenario:
    return load_scenario("paper")


def _fly_team(world: Scenario, params: PlannerParams, starts: np.ndarray, goals: np.ndarray,
              steps: int) -> tuple[float, np.ndarray]:
    """Planners per vehicle, double integrators as vehicles; min pairwise distance and final errors."""
    nav = NavigationFunction(world, params.kappa, params.lam, params.lam_sq)
    planners = [Planner(world, params, navigation=nav) for _ in starts]
    x, v = starts.astype(float).copy(), np.zeros_like(starts, dtype=float)
    d_min = math.inf
    n = len(starts)
    for _ in range(steps):
        outs = [planners[i].step(DT, x[i], v[i], goals[i], np.zeros(3), np.delete(x, i, axis=0))
                for i in range(n)]
        for i, o in enumerate(outs):
            a = o.acc_enu + KP * (o.pos_enu - x[i]) + KD * (o.vel_enu - v[i])
            x[i], v[i] = x[i] + v[i] * DT + 0.5 * a * DT * DT, v[i] + a * DT
        d = min(np.linalg.norm(x[i] - x[j]) for i in range(n) for j in range(i))
        d_min = min(d_min, d)
    return d_min, np.linalg.norm(x - goals, axis=1)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("turn", [0.0, 0.3, 1.0])
def test_three_planners_with_crossing_paths_keep_d1(world: Scenario, turn: float) -> None:
    params = PlannerParams()
    centre = np.array([0.0, 0.0, 6.0])
    ang = np.deg2rad([90.0, 210.0, 330.0]) + turn
    u = np.stack([np.cos(ang), np.sin(ang), np.zeros(3)], axis=1)
    goals = centre + (1.5 / math.sqrt(3)) * u      # an equilateral triangle of side d1 = 1.5 m
    starts = centre - 4.0 * u                      # straight paths cross at the centre
    assert np.isclose(np.linalg.norm(goals[0] - goals[1]), params.d1_m)
    d_min, err = _fly_team(world, params, starts, goals, 1500)
    assert d_min >= params.d1_m - 0.05
    assert np.all(err < 0.1)


@pytest.mark.timeout(120)
def test_head_on_pair_swaps_without_deadlock(world: Scenario) -> None:
    params = PlannerParams()
    starts = np.array([[-4.0, 1.0, 5.0], [4.0, 1.0, 5.0]])
    d_min, err = _fly_team(world, params, starts, starts[::-1].copy(), 1500)
    assert d_min >= params.d1_m - 0.05
    assert np.all(err < 0.1)          # the keep-right turn breaks the symmetric dead-lock


def test_feasible_nominal_is_left_alone() -> None:
    A, b = vehicle_rows([0.0, 0.0, 3.0], [[5.0, 0.0, 3.0]], 1.5, 2.0, 20.0)
    v = np.array([-1.0, 0.5, 0.0])                   # moving away
    res = project_velocity(v, A, b, 3.0, keep_right=0.5)
    np.testing.assert_array_equal(res.vel_enu, v)
    assert res.active == 0 and res.residual_m_s == 0.0


def test_single_constraint_is_the_euclidean_projection() -> None:
    A, b = vehicle_rows([0.0, 0.0, 3.0], [[2.0, 0.0, 3.0]], 1.5, 2.0, 20.0)
    assert A.shape == (1, 3) and math.isclose(b[0], -0.5)       # u·v ≥ −(α/2)(2 − 1.5)
    v0 = np.array([3.0, 1.0, 0.0])
    res = project_velocity(v0, A, b, 10.0)
    np.testing.assert_allclose(res.vel_enu, [0.5, 1.0, 0.0], atol=1e-12)
    assert res.active == 1


@pytest.mark.filterwarnings("ignore::PendingDeprecationWarning")   # osqp's raise_error default
def test_filter_matches_a_qp_solver_on_random_problems() -> None:
    rng = np.random.default_rng(17)
    for _ in range(200):
        k = int(rng.integers(1, 7))
        A = rng.normal(size=(k, 3))
        b = -rng.uniform(0.0, 2.0, k)             # 0 is feasible, as for barriers with h ≥ 0
        v0 = rng.normal(scale=3.0, size=3)
        res = project_velocity(v0, A, b, 100.0, tol=1e-12, max_sweeps=10000)
        ref = qpsolvers.solve_qp(sparse.eye(3, format="csc"), -v0, sparse.csc_matrix(-A), -b, solver="osqp",
                                 eps_abs=1e-10, eps_rel=1e-10, polishing=True)
        assert ref is not None
        np.testing.assert_allclose(res.vel_enu, ref, atol=1e-5)
        assert np.all(A @ res.vel_enu >= b - 1e-9)


def test_batch_equals_single_problems() -> None:
    rng = np.random.default_rng(9)
    A = rng.normal(size=(20, 4, 3))
    b = -rng.uniform(0.0, 1.0, (20, 4))
    v0 = rng.normal(scale=2.0, size=(20, 3))
    batch = project_velocity(v0, A, b, 3.0, keep_right=0.5, n_reciprocal=2)
    for i in range(20):
        one = project_velocity(v0[i], A[i], b[i], 3.0, keep_right=0.5, n_reciprocal=2)
        np.testing.assert_allclose(batch.vel_enu[i], one.vel_enu, atol=1e-9)
    assert np.all(np.linalg.norm(batch.vel_enu, axis=1) <= 3.0 + 1e-12)


def test_keep_right_never_loosens_a_constraint() -> None:
    A, b = vehicle_rows([0.0, 0.0, 3.0], [[2.0, 0.0, 3.0], [0.0, 1.8, 3.0]], 1.5, 2.0, 20.0)
    res = project_velocity(np.array([3.0, 3.0, 0.0]), A, b, 3.0, keep_right=1.0, n_reciprocal=2)
    assert np.all(A @ res.vel_enu >= b - 1e-9)
    assert res.residual_m_s == 0.0


def test_rows_are_reciprocal_and_far_vehicles_ignored() -> None:
    p, q = np.array([1.0, 2.0, 3.0]), np.array([2.0, 3.0, 3.5])
    A_p, b_p = vehicle_rows(p, [q, q + 50.0], 1.5, 2.0, 10.0)
    A_q, b_q = vehicle_rows(q, [p], 1.5, 2.0, 10.0)
    assert len(b_p) == 1                           # the vehicle 50 m away is out of range
    np.testing.assert_allclose(A_p, -A_q)
    np.testing.assert_allclose(b_p, b_q)
    # Each takes half: if both move at their bound, the pair's distance obeys ḣ = −α h.
    assert math.isclose(-2 * b_p[0], 2.0 * (np.linalg.norm(p - q) - 1.5))


def test_static_rows_drop_far_barriers_and_bad_input_is_refused() -> None:
    A, b = barrier_rows([0.5, 9.0], [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], 3.0, 2.0)
    np.testing.assert_array_equal(A[1], 0.0)
    assert b[1] == -np.inf and math.isclose(b[0], -1.5)
    res = project_velocity([-3.0, 0.0, 0.0], A, b, 3.0)
    np.testing.assert_allclose(res.vel_enu, [-1.5, 0.0, 0.0])
    with pytest.raises(ValueError, match="non-finite"):
        project_velocity([math.nan, 0.0, 0.0], A, b, 3.0)


@pytest.mark.parametrize("with_frames", [False, True])
def test_fleet_rows_equal_per_vehicle_rows(with_frames: bool) -> None:
    rng = np.random.default_rng(0)
    p = rng.uniform(-5.0, 5.0, (6, 3))
    frames = rng.uniform(-3.0, 3.0, (6, 3)) if with_frames else None
    A, b = fleet_vehicle_rows(p, 1.5, 2.0, 6.0, frames)
    assert A.shape == (6, 5, 3) and b.shape == (6, 5)
    for i in range(6):
        others_frames = None if frames is None else np.delete(frames, i, axis=0)
        A1, b1 = vehicle_rows(p[i], np.delete(p, i, axis=0), 1.5, 2.0, 6.0, others_frames)
        active = np.isfinite(b[i])
        np.testing.assert_allclose(A[i][active], A1)
        np.testing.assert_allclose(b[i][active], b1)
        np.testing.assert_array_equal(A[i][~active], 0.0)


def test_a_neighbour_moving_away_may_be_followed_one_coming_closer_is_not_fled() -> None:
    p, ahead, behind = np.zeros(3), np.array([1.7, 0.0, 0.0]), np.array([-1.7, 0.0, 0.0])
    half_barrier = 0.5 * 2.0 * (1.7 - 1.5)
    # The one ahead moves on at 1 m/s: this vehicle may close on it at that speed plus half the barrier.
    A, b = vehicle_rows(p, [ahead], 1.5, 2.0, 20.0, [[1.0, 0.0, 0.0]])
    np.testing.assert_allclose(A, [[-1.0, 0.0, 0.0]])
    assert math.isclose(b[0], -half_barrier - 1.0)
    # The one behind comes at 2 m/s: this vehicle keeps only its half of the barrier, it need not run.
    A, b = vehicle_rows(p, [behind], 1.5, 2.0, 20.0, [[2.0, 0.0, 0.0]])
    np.testing.assert_allclose(A, [[1.0, 0.0, 0.0]])
    assert math.isclose(b[0], -half_barrier)


def test_a_vehicle_blocked_ahead_and_pressed_from_behind_can_stop() -> None:
    # The crowd's conflict: the vehicle ahead has stopped, the two behind still come at 2.5 m/s.
    # Asked to flee them at their speed and not to close on the one ahead, the rows had no common
    # point; now holding still meets them all (the ones behind must brake, by their own rows).
    p = np.array([0.0, 0.0, 1.0])
    others = np.array([[1.6, 0.0, 1.0], [-1.55, 0.5, 1.0], [-1.55, -0.5, 0.6]])
    frames = np.array([[0.0, 0.0, 0.0], [2.5, 0.0, 0.0], [2.5, 0.0, 0.0]])
    A, b = vehicle_rows(p, others, 1.5, 2.0, 20.0, frames)
    assert np.all(b <= 0.0)
    res = project_velocity(np.array([2.5, 0.0, 0.0]), A, b, 3.0, keep_right=0.5, n_reciprocal=3)
    assert res.residual_m_s < 1e-6
    assert np.all(A @ res.vel_enu >= b - 1e-6)
    assert res.vel_enu[0] <= -b[0] + 1e-6       # it does not close on the stopped vehicle faster than allowed


def test_in_a_safe_crowd_holding_still_meets_every_vehicle_row() -> None:
    # Any crowd at least d1 apart, any reference velocities: every row has b <= 0, so the rows are
    # jointly feasible (v = 0) and the filter leaves no residual.
    rng = np.random.default_rng(5)
    pts: list[np.ndarray] = []
    while len(pts) < 40:
        q = rng.uniform([-6.0, -6.0, 0.5], [6.0, 6.0, 3.5])
        if all(np.linalg.norm(q - o) >= 1.5 for o in pts):
            pts.append(q)
    x = np.array(pts)
    frames = rng.uniform(-3.0, 3.0, x.shape)
    A, b = fleet_vehicle_rows(x, 1.5, 2.0, 9.0, frames)
    assert np.all(b[np.isfinite(b)] <= 0.0)
    v0 = rng.uniform(-3.0, 3.0, x.shape)
    res = project_velocity(v0, A, b, 3.0, keep_right=0.5, n_reciprocal=b.shape[1], max_sweeps=10000)
    assert np.all(res.residual_m_s == 0.0)
    assert np.all(np.einsum("pkj,pj->pk", A, res.vel_enu) >= b - 1e-9)


@pytest.mark.timeout(120)
def test_formation_moving_at_target_speed_keeps_up_and_keeps_d1(world: Scenario) -> None:
    # Goals d1 apart around a target moving at 1.8 m/s: the reciprocal barriers, taken in the
    # goals' frame, neither hold the trailing vehicles back nor let the formation shrink.
    params = PlannerParams()
    nav = NavigationFunction(world, params.kappa, params.lam, params.lam_sq)
    ang = np.deg2rad([0.0, 120.0, 240.0])
    offsets = (params.d1_m / math.sqrt(3)) * np.stack([np.cos(ang), np.sin(ang), np.zeros(3)], axis=1)
    target_vel = np.array([1.8, 0.0, 0.0])
    planners = [Planner(world, params, navigation=nav) for _ in range(3)]
    # At 7 m the goals pass 1.4 m over the box at (6, 0), out of its barrier's way: this test is
    # about the vehicle rows (near an obstacle the static barrier slows the approach by design).
    start = np.array([-8.0, 2.0, 7.0])
    x = start + 2.0 * offsets + np.array([[-1.0, 0.0, 0.3], [-0.5, 0.3, -0.2], [0.3, 0.0, 0.0]])
    assert min(np.linalg.norm(x[i] - x[j]) for i in range(3) for j in range(i)) > params.d1_m
    v = np.zeros((3, 3))
    d_min, errors = math.inf, []
    for k in range(850):
        goals = start + target_vel * k * DT + offsets
        outs = [planners[i].step(DT, x[i], v[i], goals[i], target_vel, np.delete(x, i, axis=0))
                for i in range(3)]
        for i, o in enumerate(outs):
            a = o.acc_enu + KP * (o.pos_enu - x[i]) + KD * (o.vel_enu - v[i])
            x[i], v[i] = x[i] + v[i] * DT + 0.5 * a * DT * DT, v[i] + a * DT
        d_min = min(d_min, min(np.linalg.norm(x[i] - x[j]) for i in range(3) for j in range(i)))
        errors.append(np.linalg.norm(x - goals, axis=1).max())
    assert d_min >= params.d1_m - 0.05
    # Steady state after 6 s: the goals sit exactly d1 apart, on the barrier, so the last
    # decimetres of the approach close at the barrier's rate (alpha_vehicle = 1/s).
    assert max(errors[600:]) <= 0.1


@pytest.mark.timeout(120)
def test_batched_fleet_crossing_through_the_centre_keeps_d1(world: Scenario) -> None:
    # The vectorised cycle for large teams: every vehicle flies to the mirror image of its
    # start through the world's vertical axis, so all paths cross near the middle.
    params = PlannerParams()
    nav = NavigationFunction(world, params.kappa, params.lam, params.lam_sq)
    rng = np.random.default_rng(1)
    lo, hi = np.add(world.workspace.min, 1.0), np.subtract(world.workspace.max, 1.0)
    starts: list[np.ndarray] = []
    while len(starts) < 14:
        p = rng.uniform(lo, hi)
        mirror = np.array([-p[0], -p[1], p[2]])
        if (world.obstacle_distance(np.stack([p, mirror])).min() > 0.75
                and all(np.linalg.norm(p - q) > 2.0 and np.linalg.norm(mirror + q * [1, 1, -1]) > 2.0
                        for q in starts)):
            starts.append(p)
    x = np.array(starts)
    goals = x * [-1.0, -1.0, 1.0]
    n = len(x)
    v, zero = np.zeros((n, 3)), np.zeros((n, 3))
    ref = ReferenceState(x.copy(), v.copy())
    reach = params.d1_m + 5.0 * params.v_max / params.alpha_vehicle
    d_min = math.inf
    for _ in range(2500):
        A, b = fleet_vehicle_rows(x, params.d1_m, params.alpha_vehicle, reach, zero)
        ref, acc, _ = reference_step(nav, params, ref, DT, goals, zero, A, b)
        a = acc + KP * (ref.pos_enu - x) + KD * (ref.vel_enu - v)
        x, v = x + v * DT + 0.5 * a * DT * DT, v + a * DT
        dist = np.linalg.norm(x[:, None] - x[None], axis=-1) + np.eye(n) * 1e9
        d_min = min(d_min, float(dist.min()))
        assert world.obstacle_distance(x).min() > 0.0
    assert d_min >= params.d1_m - 0.05
    assert np.all(np.linalg.norm(x - goals, axis=1) < 0.1)


def _hildreth_oracle(v0: np.ndarray, A: np.ndarray, b: np.ndarray, max_sweeps: int,
                     tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Hildreth's sweeps on Python floats, one member at a time: the reference for the compiled kernel."""
    v_out, mu_out = v0.copy(), np.zeros(b.shape)
    for p in range(len(b)):
        if not np.any(A[p] @ v0[p] < b[p] - tol):
            continue
        v, mu = v0[p].tolist(), [0.0] * b.shape[1]
        rows = [(k, A[p, k].tolist(), float(A[p, k] @ A[p, k])) for k in range(b.shape[1])
                if A[p, k] @ A[p, k] > 0.0 and b[p, k] > -np.inf]
        for _ in range(max_sweeps):
            change = 0.0
            for k, a, n2 in rows:
                new = max(mu[k] + (b[p, k] - (a[0] * v[0] + a[1] * v[1] + a[2] * v[2])) / n2, 0.0)
                dm = new - mu[k]
                if dm != 0.0:
                    v = [v[j] + dm * a[j] for j in range(3)]
                    mu[k] = new
                    change = max(change, abs(dm) * math.sqrt(n2))
            if change < tol:
                break
        v_out[p], mu_out[p] = v, mu
    return v_out, mu_out


def _project_oracle(v0: np.ndarray, A: np.ndarray, b: np.ndarray, v_max: float, keep_right: float,
                    n_reciprocal: int, max_sweeps: int, tol: float) -> tuple[np.ndarray, ...]:
    """``project_velocity`` as it was before it was compiled: velocities, active counts, residuals."""
    v, mu = _hildreth_oracle(v0, A, b, max_sweeps, tol)
    if keep_right > 0.0 and np.any(mu > 0.0):
        t = np.stack([-A[..., 1], A[..., 0], np.zeros(A.shape[:-1])], axis=-1)
        sign = np.sign(np.einsum("pkj,pj->pk", t, v0))
        sign[:, :n_reciprocal] = 1.0
        sign = np.where(sign == 0.0, 1.0, sign)
        shifted = v0 + keep_right * np.einsum("pk,pkj->pj", mu * sign, t)
        v, mu = _hildreth_oracle(shifted, A, b, max_sweeps, tol)
    speed = np.linalg.norm(v, axis=1, keepdims=True)
    v = np.where(speed > v_max, v * (v_max / np.maximum(speed, 1e-300)), v)
    resid = np.max(b - np.einsum("pkj,pj->pk", A, v), axis=1, initial=0.0)
    return v, np.count_nonzero(mu > 0.0, axis=1), np.where(resid > tol, resid, 0.0)


@pytest.mark.parametrize(("max_sweeps", "keep_right"), [(3, 0.0), (100, 0.0), (100, 0.5)])
def test_compiled_projection_equals_the_python_oracle(max_sweeps: int, keep_right: float) -> None:
    # Feasible and conflicting rows (b > 0 as for vehicles already closer than d1), inactive
    # rows (b = −inf), zero rows and members that need no correction, in one batch.
    rng = np.random.default_rng(23)
    P, K = 64, 9
    A = rng.normal(size=(P, K, 3))
    b = rng.uniform(-2.0, 1.0, (P, K))
    b[rng.random((P, K)) < 0.2] = -np.inf
    A[rng.random((P, K)) < 0.1] = 0.0
    v0 = rng.normal(scale=3.0, size=(P, 3))
    v0[:8] = 0.0
    b[:8] = np.minimum(b[:8], -0.1)
    res = project_velocity(v0, A, b, 4.0, keep_right=keep_right, n_reciprocal=4, max_sweeps=max_sweeps)
    v_ref, active_ref, resid_ref = _project_oracle(v0, A, b, 4.0, keep_right, 4, max_sweeps, 1e-9)
    np.testing.assert_allclose(res.vel_enu, v_ref, rtol=0.0, atol=1e-12)
    np.testing.assert_array_equal(res.active, active_ref)
    np.testing.assert_allclose(res.residual_m_s, resid_ref, rtol=0.0, atol=1e-12)
    assert np.sum(active_ref) > P and np.count_nonzero(resid_ref) > 0   # engaged and conflicting rows
    np.testing.assert_array_equal(res.vel_enu[:8], 0.0)


def test_per_member_keep_right_equals_one_call_per_member() -> None:
    rng = np.random.default_rng(11)
    v0 = rng.normal(size=(6, 3))
    A = rng.normal(size=(6, 4, 3))
    b = rng.normal(size=(6, 4)) - 1.0
    gains = np.array([0.0, 0.5, 1.0, 0.25, 0.0, 2.0])
    batch = project_velocity(v0, A, b, 3.0, keep_right=gains, n_reciprocal=2)
    for i, g in enumerate(gains):
        one = project_velocity(v0[i], A[i], b[i], 3.0, keep_right=float(g), n_reciprocal=2)
        np.testing.assert_allclose(batch.vel_enu[i], one.vel_enu, atol=1e-12)
    with pytest.raises(ValueError, match="keep_right"):
        project_velocity(v0, A, b, 3.0, keep_right=-gains)


def test_inward_errors_are_the_distance_deficits_only_towards_target_or_neighbour() -> None:
    target = np.zeros(3)
    goals = np.array([[0.0, 0.0, 0.5], [1.5, 0.0, 0.5]])
    # Member 0 sinks 2 cm straight above the target; member 1 is 3 cm off across the pair.
    pos = goals + np.array([[0.0, 0.0, -0.02], [0.0, 0.03, 0.0]])
    r, r_pair = inward_errors(pos, goals, target)
    assert r[0] == pytest.approx(0.02)
    assert r[1] == 0.0                                   # further from the target: nothing
    assert r_pair[0, 1] == r_pair[1, 0] == 0.0           # the pair is further apart, not closer
    # Closing on each other by 4 cm counts exactly, and so does the true distance it leaves.
    pos = goals + np.array([[0.02, 0.0, 0.0], [-0.02, 0.0, 0.0]])
    _, r_pair = inward_errors(pos, goals, target)
    assert r_pair[0, 1] == pytest.approx(0.04)
    flown, designed = np.linalg.norm(pos[0] - pos[1]), np.linalg.norm(goals[0] - goals[1])
    assert flown == pytest.approx(designed - r_pair[0, 1])


def _samples(bound: TrackingBound, seconds: float, sink_m: float, t0: float = 0.0, dt: float = 0.01) -> float:
    """Feed ``seconds`` of a three-member formation whose top member sinks ``sink_m`` below its setpoint."""
    target = np.zeros(3)
    sp = np.array([[0.0, 0.0, 0.51], [1.5, 0.0, 0.5], [-0.75, 1.3, 0.5]])
    pos = sp + np.array([[0.0, 0.0, -sink_m], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    t = t0
    for _ in range(round(seconds / dt)):
        bound.add(t, pos, sp, sp, target, 1.6, 0.51)
        t += dt
    return t


def test_tracking_bound_earns_margins_from_the_errors_shown_and_keeps_them_without_samples() -> None:
    bound = TrackingBound(0.15, min_samples_s=2.0)
    assert bound.margins() == (0.15, 0.15) and not bound.earned
    assert bound.filter_margins() == pytest.approx((0.10, 0.10))  # what the cap implies
    t = _samples(bound, 1.0, 0.004)
    assert bound.margins() == (0.15, 0.15)                      # not enough samples yet
    t = _samples(bound, 2.0, 0.004, t)
    assert bound.earned
    assert bound.bounds() == pytest.approx((0.0, 0.004), abs=1e-4)  # the pairs barely move
    m_pair, m_target = bound.margins()
    assert m_target == pytest.approx(0.01)                      # 1.5 x 4 mm, quantised up to 5 mm
    assert m_pair == pytest.approx(0.10)                        # the filter's 5 cm floor plus 5 cm room
    assert bound.filter_margins() == pytest.approx((0.05, 0.004), abs=1e-4)
    # Time without samples does not age the bound; a worse error raises it at once.
    t = _samples(bound, 0.5, 0.04, t + 100.0)
    assert bound.bounds()[1] == pytest.approx(0.04) and bound.margins()[1] == pytest.approx(0.06)
    # Ten seconds of good tracking forget it.
    _samples(bound, 10.5, 0.004, t)
    assert bound.margins()[1] == pytest.approx(0.01)


def test_tracking_bound_ignores_members_off_their_goals_and_inactive_constraints() -> None:
    bound = TrackingBound(0.15, min_samples_s=0.0)
    target = np.zeros(3)
    sp = np.array([[0.0, 0.0, 0.51], [3.0, 0.0, 0.5]])
    goals = sp.copy()
    pos = sp + np.array([[0.0, 0.0, 0.0], [-0.1, 0.0, 0.0]])   # member 1 10 cm towards the target...
    for k in range(50):
        bound.add(0.01 * k, pos, sp, goals, target, 1.6, 0.51)
    assert bound.bounds() == (0.0, 0.0)                         # ...but 3 m away: owes nothing to d2
    goals[0, 2] += 0.5                                          # member 0 0.5 m off its goal
    pos[0, 2] -= 0.05
    for k in range(50, 100):
        bound.add(0.01 * k, pos, sp, goals, target, 1.6, 0.51)
    assert bound.bounds() == (0.0, 0.0)


@pytest.mark.parametrize("kwargs", [{"cap_m": -0.1}, {"cap_m": 0.1, "floor_m": 0.2},
                                    {"cap_m": 0.1, "gain": 0.5}, {"cap_m": 0.1, "window_s": 0.0},
                                    {"cap_m": 0.1, "step_m": 0.0}, {"cap_m": 0.1, "min_samples_s": 20.0},
                                    {"cap_m": math.nan}])
def test_tracking_bound_refuses_bad_parameters(kwargs: dict) -> None:
    with pytest.raises(ValueError, match="TrackingBound"):
        TrackingBound(**kwargs)

