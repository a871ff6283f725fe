"""Geometric controller (eq. 10, in full) on the eq. (9) dynamics: derivatives, hover, tracking."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.frames import quat_to_rotmat
from protocol.world import load_scenario
from sitl_sim.airframe import load_airframe
from sitl_sim.controller import GeometricController, Reference, vee
from sitl_sim.lockstep import LockstepSim, SimConfig

PAPER = load_scenario("paper")
FIREFLY = load_airframe()


def _sin_derivs(amp: float, k: float, t: np.ndarray, phase: float = 0.0) -> np.ndarray:
    """amp sin(k t + phase) and its first four time derivatives, shape (5, len(t))."""
    return np.stack([amp * k**n * np.sin(k * t + phase + n * math.pi / 2) for n in range(5)])


def figure_eight(t: np.ndarray, v_max: float = 2.0, centre=(0.0, 0.0, 3.0)) -> dict[str, np.ndarray]:
    """Gerono lemniscate x = A sin wt, y = B/2 sin 2wt, peak speed v_max (at the crossing), yaw swinging."""
    A, B = 2.5, 1.5
    w = v_max / math.hypot(A, B)
    x = _sin_derivs(A, w, t)
    y = _sin_derivs(B / 2, 2 * w, t)
    z = np.zeros_like(x)
    xyz = np.stack([x, y, z], axis=-1)          # (5, T, 3)
    xyz[0] += centre
    yaw = _sin_derivs(0.5, w, t)
    return {"pos": xyz[0], "vel": xyz[1], "acc": xyz[2], "jerk": xyz[3], "snap": xyz[4],
            "yaw": yaw[0], "yaw_rate": yaw[1], "yaw_acc": yaw[2], "period": 2 * math.pi / w}


def helix(t: np.ndarray, speed: float = 2.0, radius: float = 2.0, climb: float = 0.3,
          centre=(0.0, 0.0, 1.5)) -> dict[str, np.ndarray]:
    """Circle of ``radius`` climbing at ``climb`` m/s, at constant ``speed``; yaw along the path."""
    w = math.sqrt(speed**2 - climb**2) / radius
    x = _sin_derivs(radius, w, t, math.pi / 2)
    y = _sin_derivs(radius, w, t)
    z = np.zeros_like(x)
    z[0] = climb * t
    z[1] = climb
    xyz = np.stack([x, y, z], axis=-1)
    xyz[0] += centre
    return {"pos": xyz[0], "vel": xyz[1], "acc": xyz[2], "jerk": xyz[3], "snap": xyz[4],
            "yaw": w * t + math.pi, "yaw_rate": np.full_like(t, w), "yaw_acc": np.zeros_like(t),
            "period": 2 * math.pi / w}


def _ref(tr: dict[str, np.ndarray], sl=slice(None)) -> Reference:
    return Reference(pos_enu=tr["pos"][sl], vel_enu=tr["vel"][sl], acc_enu=tr["acc"][sl],
                     jerk_enu=tr["jerk"][sl], snap_enu=tr["snap"][sl], yaw_enu=tr["yaw"][sl],
                     yaw_rate=tr["yaw_rate"][sl], yaw_acc=tr["yaw_acc"][sl])


@pytest.mark.parametrize("traj", [figure_eight, helix])
def test_commanded_rate_and_its_derivative_are_the_derivatives_of_r_d(traj) -> None:
    # On the reference with no drag, F = m (a_d + g e3) exactly, so Ω_d and Ω̇_d must be the
    # true derivatives of R_d(t): check them against central differences, vectorised over
    # 200 instants treated as 200 vehicles.
    af = dataclasses.replace(FIREFLY, drag_n_s_m=(0.0, 0.0, 0.0))
    ctl = GeometricController(af)
    t = np.linspace(0.0, 12.0, 200)
    h = 1e-4
    outs = []
    for dt in (-h, 0.0, h):
        tr = traj(t + dt)
        R = np.broadcast_to(np.eye(3), (len(t), 3, 3))
        outs.append(ctl(tr["pos"], tr["vel"], tr["acc"], R, np.zeros((len(t), 3)), _ref(tr)))
    lo, mid, hi = outs
    W_fd = vee(np.swapaxes(mid.R_d, 1, 2) @ (hi.R_d - lo.R_d) / (2 * h))
    dW_fd = (hi.omega_d - lo.omega_d) / (2 * h)
    assert not mid.limited.any()
    assert np.abs(mid.omega_d).max() > 0.3   # the test means something: the rates are not small
    np.testing.assert_allclose(mid.omega_d, W_fd, atol=1e-6)
    np.testing.assert_allclose(mid.omega_dot_d, dW_fd, atol=1e-5)
    # R_d is a rotation with the commanded heading
    np.testing.assert_allclose(np.swapaxes(mid.R_d, 1, 2) @ mid.R_d, np.broadcast_to(np.eye(3), (200, 3, 3)),
                               atol=1e-12)


def test_hover_holds_within_1_cm() -> None:
    sim = LockstepSim(SimConfig(n_vehicles=3, scenario=PAPER))
    sim.set_armed(None, True)
    goal = sim.pos_enu + np.array([0.0, 0.0, 2.5])
    sim.reset_state(None, goal + np.array([0.3, -0.2, -0.4]))   # start off the setpoint
    sim.set_setpoints(goal, 0.0, 0.0, [0.0, 1.0, -2.0])
    sim.step(5.0)
    worst = 0.0
    for _ in range(30):
        sim.step(0.1)
        worst = max(worst, float(np.linalg.norm(sim.pos_enu - goal, axis=1).max()))
    assert worst <= 0.01
    np.testing.assert_allclose(sim.yaw_enu, [0.0, 1.0, -2.0], atol=0.01)


def test_tracks_2_m_s_trajectories_with_feed_forward() -> None:
    # Three vehicles in one lockstep (rows are independent): figure-eight with the reference
    # jerk/snap given, the same without them (the MAVLink case: no feed-forward of either),
    # and a climbing helix at a constant 2 m/s. One full lap of the longer path.
    cases = [(figure_eight, True), (figure_eight, False), (helix, True)]
    sim = LockstepSim(SimConfig(n_vehicles=3, scenario=PAPER,
                                spawns_enu=((0.0, -2.0, 0.0), (-2.0, -2.0, 0.0), (2.0, -2.0, 0.0))))
    sim.set_armed(None, True)
    ctl = GeometricController(sim.cfg.airframe)
    for i, (traj, _) in enumerate(cases):
        tr0 = traj(np.zeros(1))
        start = ctl(tr0["pos"], tr0["vel"], tr0["acc"], np.eye(3)[None], np.zeros((1, 3)), _ref(tr0))
        sim.reset_state(i, tr0["pos"], tr0["vel"], start.R_d, start.omega_d)
    dt = 1.0 / sim.cfg.control_hz
    n = round(max(traj(np.zeros(1))["period"] for traj, _ in cases) / dt)
    err = np.empty((n, 3))
    speed = np.empty((n, 3))
    for k in range(n):
        for i, (traj, explicit) in enumerate(cases):
            tr = traj(np.array([k * dt]))
            kw = {"jerk_enu": tr["jerk"], "snap_enu": tr["snap"]} if explicit else {}
            sim.set_setpoints(tr["pos"], tr["vel"], tr["acc"], tr["yaw"], tr["yaw_rate"], idx=[i], **kw)
            err[k, i] = np.linalg.norm(sim.pos_enu[i] - tr["pos"][0])
            speed[k, i] = np.linalg.norm(tr["vel"][0])
        sim.step(dt)
    assert not sim.pop_contacts()
    assert speed.max(axis=0) == pytest.approx([2.0, 2.0, 2.0], rel=1e-9)
    rms = np.sqrt(np.mean(err**2, axis=0))
    full = [0, 2]
    assert (rms[full] <= 0.05).all(), rms
    assert (err.max(axis=0)[full] <= 0.10).all(), err.max(axis=0)
    # without jerk/snap the body rate lags the reference: centimetres, not millimetres
    assert rms[1] <= 0.08 and err[:, 1].max() <= 0.15 and rms[1] > 10 * rms[0], (rms, err.max(axis=0))


@settings(max_examples=60, deadline=None, derandomize=True)
@given(st.integers(0, 2**32 - 1), st.floats(0.0, 30.0))
def test_output_is_finite_and_r_d_a_rotation_for_any_finite_state(seed: int, scale: float) -> None:
    # Large errors, tumbling attitudes, violent references: the controller never divides by
    # zero (the tilt limit keeps ‖F‖ and b1·b1d away from 0), whatever the state.
    rng = np.random.default_rng(seed)
    n = 16
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1)[:, None]
    w, x, y, z = q.T
    R = np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
                  np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
                  np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], axis=1)
    pos_d = rng.normal(0, scale, (n, 3))
    pos_d[rng.random((n, 3)) < 0.2] = np.nan
    ref = Reference(pos_enu=pos_d, vel_enu=rng.normal(0, scale, (n, 3)), acc_enu=rng.normal(0, scale, (n, 3)),
                    jerk_enu=rng.normal(0, scale, (n, 3)), snap_enu=rng.normal(0, scale, (n, 3)),
                    yaw_enu=rng.uniform(-10, 10, n), yaw_rate=rng.normal(0, scale, n),
                    yaw_acc=rng.normal(0, scale, n))
    out = GeometricController(FIREFLY)(rng.normal(0, scale, (n, 3)), rng.normal(0, scale, (n, 3)),
                                       rng.normal(0, scale, (n, 3)), R, rng.normal(0, scale, (n, 3)), ref)
    for a in (out.thrust_n, out.moment_flu, out.R_d, out.omega_d, out.omega_dot_d):
        assert np.all(np.isfinite(a))
    np.testing.assert_allclose(np.swapaxes(out.R_d, 1, 2) @ out.R_d, np.broadcast_to(np.eye(3), (n, 3, 3)),
                               atol=1e-9)
    tilt = np.arccos(np.clip(out.R_d[:, 2, 2], -1, 1))
    assert tilt.max() <= FIREFLY.max_tilt_rad + 1e-9


# ----------------------------------------------------------------------------- the numpy oracle
# Eq. (10) as whole-array numpy: a second, independent transcription of the module docstring
# (the attitude error by axis and angle) that the compiled per-vehicle code must reproduce.

_EPS = np.zeros((3, 3, 3))
_EPS[0, 1, 2] = _EPS[1, 2, 0] = _EPS[2, 0, 1] = 1.0
_EPS[0, 2, 1] = _EPS[2, 1, 0] = _EPS[1, 0, 2] = -1.0


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ijk,nj,nk->ni", _EPS, a, b)


def _cols(*vs: np.ndarray) -> np.ndarray:
    return np.array(vs).transpose(1, 2, 0)


def _unit_derivs(U: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    u, du, ddu = U
    n = np.linalg.norm(u, axis=1)
    ndot = np.einsum("ij,ij->i", u, du) / n
    nddot = (np.einsum("ij,ij->i", du, du) + np.einsum("ij,ij->i", u, ddu) - ndot**2) / n
    e = u / n[:, None]
    de = (du - e * ndot[:, None]) / n[:, None]
    dde = (ddu - 2.0 * de * ndot[:, None] - e * nddot[:, None]) / n[:, None]
    return e, de, dde


def _axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotation matrices exp(angle axis^) for unit axes (n, 3), by Rodrigues' formula."""
    K = np.einsum("ijk,nj->nik", _EPS, axis)   # K v = axis × v
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def _tilt_heading_error(E: np.ndarray) -> np.ndarray:
    """The controller's e_R from E = RᵀR_d (n, 3, 3), by axis and angle: tilt first, then heading."""
    d = E[:, :, 2]
    e3 = np.broadcast_to([0.0, 0.0, 1.0], d.shape)
    k = _cross(e3, d)
    k /= np.linalg.norm(k, axis=1)[:, None]
    alpha = np.arccos(np.clip(d[:, 2], -1.0, 1.0))
    Z = np.swapaxes(_axis_angle(k, alpha), 1, 2) @ E   # what is left: a rotation about e3
    np.testing.assert_allclose(Z[:, :, 2], e3, atol=1e-9)
    psi = np.arctan2(Z[:, 1, 0], Z[:, 0, 0])
    e = -2.0 * np.sin(alpha / 2)[:, None] * k
    e[:, 2] = -2.0 * np.sin(psi / 2)
    return e


def _eq10_numpy(af, pos, vel, acc, R, W, ref: Reference) -> dict[str, np.ndarray]:
    g = af.gains
    kx, kv, kR, kW = (np.asarray(v, float) for v in (g.k_x, g.k_v, g.k_R, g.k_Omega))
    m, J, D = af.mass_kg, np.asarray(af.inertia_kg_m2), np.asarray(af.drag_n_s_m)
    e_x, e_v, e_a = pos - ref.pos_enu, vel - ref.vel_enu, acc - ref.acc_enu
    free = np.isnan(e_x)
    e_x, e_v_x, e_a_x = (np.where(free, 0.0, a) for a in (e_x, e_v, e_a))
    zero = np.zeros_like(e_a)
    Fs = (m * np.array([ref.acc_enu, ref.jerk_enu, ref.snap_enu]) - kx * np.array([e_x, e_v_x, e_a_x])
          - kv * np.array([e_v, e_a, zero]) + D * np.array([vel, acc, zero]))
    Fs[0, :, 2] += m * af.gravity_m_s2
    F = Fs[0]
    fz = np.maximum(F[:, 2], 0.1 * af.weight_n)
    fxy = np.hypot(F[:, 0], F[:, 1])
    fxy_max = math.tan(af.max_tilt_rad) * fz
    limited = (fz != F[:, 2]) | (fxy > fxy_max)
    scale = np.where(fxy > fxy_max, fxy_max / np.maximum(fxy, 1e-12), 1.0)
    Fs[0] = np.where(limited[:, None], np.stack([F[:, 0] * scale, F[:, 1] * scale, fz], axis=1), F)
    Fs[1:, limited] = 0.0
    F = Fs[0]
    b3, db3, ddb3 = _unit_derivs(Fs)
    c, s = np.cos(ref.yaw_enu), np.sin(ref.yaw_enu)
    wy, ay = ref.yaw_rate, ref.yaw_acc
    b1d = np.stack([c, s, 0 * c], axis=1)
    h = np.stack([-s, c, 0 * c], axis=1)
    b2 = _cross(b3, b1d)
    b2 /= np.linalg.norm(b2, axis=1)[:, None]
    Rd = _cols(_cross(b2, b3), b2, b3)
    Q = np.swapaxes(Rd, 1, 2) @ _cols(db3, ddb3, b1d, h)
    Wx, Wy = -Q[:, 1, 0], Q[:, 0, 0]
    be1, be3, b2h = Q[:, 0, 2], Q[:, 2, 2], Q[:, 1, 3]
    Wz = (Wx * be3 + wy * b2h) / be1
    dWx = Wy * Wz - Q[:, 1, 1]
    dWy = Q[:, 0, 1] - Wx * Wz
    dWz = (Wx * Wy * be1 + (Wz * Wy + dWx) * be3 + 2.0 * wy * (Wx * Q[:, 2, 3] - Wz * Q[:, 0, 3])
           + ay * b2h) / be1
    Wd, dWd = np.stack([Wx, Wy, Wz], axis=1), np.stack([dWx, dWy, dWz], axis=1)
    RtRd = np.swapaxes(R, 1, 2) @ Rd
    e_R = _tilt_heading_error(RtRd)
    Wd_b = (RtRd @ Wd[:, :, None])[:, :, 0]
    dWd_b = (RtRd @ dWd[:, :, None])[:, :, 0]
    M = -kR * e_R - kW * (W - Wd_b) + _cross(W, J * W) - J * (_cross(W, Wd_b) - dWd_b)
    f = np.einsum("ij,ij->i", F, R[:, :, 2])
    return {"thrust_n": f, "moment_flu": M, "R_d": Rd, "omega_d": Wd, "omega_dot_d": dWd, "e_x": e_x,
            "e_R": e_R, "limited": limited}


def test_compiled_controller_equals_the_numpy_transcription() -> None:
    # Random states and references, some far enough off to hit the tilt and thrust limits,
    # some with velocity-controlled (NaN) axes, with drag: every output of the controller.
    rng = np.random.default_rng(21)
    n = 400
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1)[:, None]
    R = quat_to_rotmat(q)
    scale = np.repeat([0.3, 3.0, 20.0, 60.0], n // 4)[:, None]
    pos_d = rng.normal(0, 1, (n, 3)) * scale
    pos_d[rng.random((n, 3)) < 0.15] = np.nan
    ref = Reference(pos_enu=pos_d, vel_enu=rng.normal(0, 1, (n, 3)) * scale,
                    acc_enu=rng.normal(0, 1, (n, 3)) * scale, jerk_enu=rng.normal(0, 1, (n, 3)) * scale,
                    snap_enu=rng.normal(0, 1, (n, 3)) * scale, yaw_enu=rng.uniform(-4, 4, n),
                    yaw_rate=rng.normal(0, 1, n), yaw_acc=rng.normal(0, 1, n))
    state = [rng.normal(0, 1, (n, 3)) * scale for _ in range(3)]
    W = rng.normal(0, 2, (n, 3))
    out = GeometricController(FIREFLY)(*state, R, W, ref)
    expect = _eq10_numpy(FIREFLY, *state, R, W, ref)
    assert expect["limited"].any() and not expect["limited"].all()
    np.testing.assert_array_equal(out.limited, expect["limited"])
    for key in ("thrust_n", "moment_flu", "R_d", "omega_d", "omega_dot_d", "e_x", "e_R"):
        np.testing.assert_allclose(getattr(out, key), expect[key], rtol=1e-9, atol=1e-9, err_msg=key)


# ----------------------------------------------------------------------------- heading steps

BIG = load_scenario("big")
_YAW_STEPS_DEG = sorted({*range(-180, 181, 20), -179, -90, -1, 1, 90, 179, 180})


def test_attitude_error_is_2_sin_half_angle_of_a_heading_error_up_to_a_half_turn() -> None:
    # At hover R_d is a pure heading; the error of a body turned by θ from it must be
    # 2 sin(θ/2) about body z for every θ, nonzero at ±π where sin θ is not.
    theta = np.radians(np.array([-180.0, -179.0, -120.0, -1.0, 0.0, 1.0, 90.0, 179.0, 180.0]))
    n = len(theta)
    psi_d = np.full(n, 0.7)
    c, s = np.cos(psi_d - theta), np.sin(psi_d - theta)
    R = np.zeros((n, 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    pos = np.tile([0.0, 0.0, 3.0], (n, 1))
    zero = np.zeros((n, 3))
    ref = Reference(pos_enu=pos, vel_enu=zero, acc_enu=zero, jerk_enu=zero, snap_enu=zero, yaw_enu=psi_d,
                    yaw_rate=np.zeros(n), yaw_acc=np.zeros(n))
    out = GeometricController(FIREFLY)(pos, zero, zero, R, zero, ref)
    np.testing.assert_allclose(out.e_R[:, :2], 0.0, atol=1e-12)
    np.testing.assert_allclose(np.abs(out.e_R[:, 2]), 2.0 * np.abs(np.sin(theta / 2)), atol=1e-9)
    turning = (np.abs(theta) < math.pi) & (theta != 0)
    # the turn asked for is the short way: towards the setpoint
    assert np.all(np.sign(out.moment_flu[turning, 2]) == np.sign(theta[turning]))
    assert np.all(np.abs(out.moment_flu[np.abs(theta) == math.pi, 2]) > 0.2)


def _heading(R: np.ndarray) -> np.ndarray:
    """The heading eq. (10) holds, rad ENU: level and normal to the body's y axis (yaw when level)."""
    return np.arctan2(-R[:, 0, 1], R[:, 1, 1])


@pytest.mark.parametrize("speed", [0.0, 5.0], ids=["heading-alone", "with-5-m-s-velocity-step"])
def test_heading_steps_of_every_size_and_sign_are_tracked_without_losing_altitude(speed: float) -> None:
    # One vehicle per step, all in one lockstep (rows are independent), hovering at 5 m with
    # headings drawn at random; then each is told its heading plus the step, and with a speed
    # a velocity in a random direction too (the altitude held by position). The heading must
    # converge whatever the step, ±180° included, and the vehicle must neither sink nor fly
    # against the commanded velocity on the way.
    rng = np.random.default_rng(20)
    steps = np.radians(np.array(_YAW_STEPS_DEG, dtype=float))
    n = len(steps)
    spawns = np.array([[3.0 * (k % 6) - 7.5, 3.0 * (k // 6) - 7.5, 0.0] for k in range(n)])
    sim = LockstepSim(SimConfig(n_vehicles=n, scenario=BIG, spawns_enu=spawns))
    sim.set_armed(None, True)
    hover = spawns + np.array([0.0, 0.0, 5.0])
    yaw0 = rng.uniform(-math.pi, math.pi, n)
    c, s = np.cos(yaw0), np.sin(yaw0)
    R0 = np.zeros((n, 3, 3))
    R0[:, 0, 0], R0[:, 0, 1], R0[:, 1, 0], R0[:, 1, 1], R0[:, 2, 2] = c, -s, s, c, 1.0
    sim.reset_state(None, hover, R_enu_flu=R0)
    sim.set_setpoints(hover, 0.0, 0.0, yaw0)
    sim.step(1.0)
    np.testing.assert_allclose(np.angle(np.exp(1j * (sim.yaw_enu - yaw0))), 0.0, atol=1e-6)
    course = rng.uniform(-math.pi, math.pi, n)
    v_cmd = speed * np.stack([np.cos(course), np.sin(course), np.zeros(n)], axis=1)
    pos_cmd = hover.copy()
    if speed:
        pos_cmd[:, :2] = np.nan
    yaw_cmd = yaw0 + steps
    sim.set_setpoints(pos_cmd, v_cmd, 0.0, yaw_cmd)
    z_err = 0.0
    against = math.inf
    err_t = []
    for _ in range(400):
        sim.step(0.02)
        z_err = max(z_err, float(np.abs(sim.pos_enu[:, 2] - 5.0).max()))
        if speed:
            against = min(against, float(np.min(np.einsum("ij,ij->i", sim.vel_enu, v_cmd)) / speed))
        err_t.append(np.abs(np.angle(np.exp(1j * (_heading(sim.R_enu_flu) - yaw_cmd)))))
    err = np.degrees(np.array(err_t))
    assert not sim.pop_contacts()
    assert err[-1].max() <= 0.5, dict(zip(_YAW_STEPS_DEG, err[-1].round(2), strict=True))
    # the airframe's yaw gains (k_R,z / J_z) settle in about 5 s: at 4 s within 5 % of any step
    assert np.all(err[int(4.0 / 0.02)] <= 0.05 * np.abs(np.array(_YAW_STEPS_DEG)) + 0.05), err[200].round(2)
    # the short way round: the error never grows past the step (a half turn may go either way)
    # by more than the heading a 45° tilt onto a diagonal course sweeps through on the way
    # (up to 8°, with a zero step too)
    slack = 10.0 if speed else 0.5
    assert np.all(err.max(axis=0) <= np.abs(np.array(_YAW_STEPS_DEG)) + slack), err.max(axis=0).round(2)
    assert z_err <= 0.15, z_err
    np.testing.assert_allclose(np.angle(np.exp(1j * (sim.yaw_enu - yaw_cmd))), 0.0, atol=math.radians(0.5))
    if speed:
        assert against >= -0.05, against
        np.testing.assert_allclose(sim.vel_enu, v_cmd, atol=0.05)
