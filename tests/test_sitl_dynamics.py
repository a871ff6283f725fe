"""Rigid-body dynamics (eq. 9): exact solutions, invariants, SO(3), motor lag, limits, ground."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from protocol.frames import quat_to_rotmat
from sitl_sim.airframe import AirframeError, load_airframe, parse_airframe
from sitl_sim.dynamics import QuadDynamics, make_state, orthonormality_error, yaw_of

AF = load_airframe("firefly")
DT = 1.0 / 500.0


def _rotz(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_firefly_airframe_is_the_papers() -> None:
    assert AF.mass_kg == 1.56779
    assert AF.inertia_kg_m2 == (0.0347563, 0.0458929, 0.0977)
    assert AF.gains.k_x == (6.0, 6.0, 6.0) and AF.gains.k_v == (4.7, 4.7, 4.7)
    assert AF.gains.k_R == (3.0, 3.0, 0.15) and AF.gains.k_Omega == (0.52, 0.52, 0.18)
    A = AF.allocation()
    np.testing.assert_allclose(A @ np.full(4, 2.0), [8.0, 0.0, 0.0, 0.0], atol=1e-12)


def test_bad_airframe_files_are_refused_with_the_key() -> None:
    good = (b'name = "x"\nmass_kg = 1.0\ninertia_kg_m2 = [0.01, 0.01, 0.02]\narm_length_m = 0.2\n'
            b'rotor_thrust_max_n = 5.0\nmoment_coeff_m = 0.016\nmotor_tau_s = 0.02\n')
    assert parse_airframe(good).mass_kg == 1.0
    with pytest.raises(AirframeError, match="mass_kg"):
        parse_airframe(good.replace(b"mass_kg = 1.0", b"mass_kg = -1.0"))
    with pytest.raises(AirframeError, match="lift"):
        parse_airframe(good.replace(b"rotor_thrust_max_n = 5.0", b"rotor_thrust_max_n = 2.0"))
    with pytest.raises(AirframeError, match="unknown"):
        parse_airframe(good + b"wingspan = 3.0\n")
    with pytest.raises(AirframeError, match="gains"):
        parse_airframe(good + b"[gains]\nk_x = [1.0, 0.0, 1.0]\n")
    with pytest.raises(AirframeError, match="unknown airframe"):
        load_airframe("no-such-frame")


def test_free_fall_is_exact_and_stops_at_the_ground() -> None:
    dyn = QuadDynamics(dataclasses.replace(AF, drag_n_s_m=(0.0, 0.0, 0.0)))
    X = make_state([[0.0, 0.0, 5.0], [1.0, 2.0, 3.0]])
    cmd = np.zeros((2, 4))
    g = AF.gravity_m_s2
    for _ in range(300):
        X, res = dyn.step(X, cmd, DT)
    t = 300 * DT
    # RK4 integrates the quadratic exactly
    np.testing.assert_allclose(X[:, 2], [5.0 - 0.5 * g * t * t, 3.0 - 0.5 * g * t * t], atol=1e-9)
    np.testing.assert_allclose(res.acc_enu, [[0.0, 0.0, -g]] * 2, atol=1e-9)
    touch = []
    for _ in range(1000):
        X, res = dyn.step(X, cmd, DT)
        touch.append(res.impact_speed_m_s)
        assert (X[:, 2] >= 0.0).all()
    assert res.on_ground.all()
    np.testing.assert_allclose(X[:, 3:6], 0.0)
    impacts = np.array(touch).max(axis=0)
    np.testing.assert_allclose(impacts, np.sqrt(2 * g * np.array([5.0, 3.0])), rtol=0.01)


def test_linear_drag_decays_velocity_exponentially() -> None:
    dyn = QuadDynamics(AF)
    hover = np.full((1, 4), AF.weight_n / 4)
    X = make_state([[0.0, 0.0, 5.0]], vel_enu=[[2.0, 0.0, 0.0]], R_enu_flu=_rotz(0.0)[None], rotor_n=hover)
    for _ in range(500):
        X, _ = dyn.step(X, hover, DT)
    t = 500 * DT
    assert X[0, 3] == pytest.approx(2.0 * math.exp(-AF.drag_n_s_m[0] / AF.mass_kg * t), rel=1e-9)


def test_hover_thrust_is_an_equilibrium_and_more_lifts_off() -> None:
    dyn = QuadDynamics(AF)
    hover = np.full((1, 4), AF.weight_n / 4)
    X = make_state([[0.0, 0.0, 2.0]], R_enu_flu=_rotz(0.7)[None], rotor_n=hover)
    for _ in range(500):
        X, res = dyn.step(X, hover, DT)
    np.testing.assert_allclose(X[0, :3], [0.0, 0.0, 2.0], atol=1e-12)
    assert yaw_of(X[:, 6:15].reshape(1, 3, 3))[0] == pytest.approx(0.7, abs=1e-12)
    G = make_state([[0.0, 0.0, 0.0]])
    lift = np.full((1, 4), 1.1 * AF.weight_n / 4)
    for _ in range(50):
        G, res = dyn.step(G, lift, DT)
    assert G[0, 2] > 0.0 and not res.on_ground[0]


def test_motor_lag_is_first_order_and_mixer_respects_limits() -> None:
    dyn = QuadDynamics(AF)
    X = make_state([[0.0, 0.0, 5.0]])
    cmd = np.array([[1.0, 2.0, 3.0, 4.0]])
    for _ in range(10):
        X, _ = dyn.step(X, cmd, DT)
    t = 10 * DT
    np.testing.assert_allclose(X[0, 18:22], cmd[0] * (1 - math.exp(-t / AF.motor_tau_s)), rtol=1e-5)
    T = dyn.mix([100.0, 0.0], [[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
    assert T.min() >= AF.rotor_thrust_min_n and T.max() <= AF.rotor_thrust_max_n
    np.testing.assert_allclose(T[0], AF.rotor_thrust_max_n)
    w = dyn.wrench(make_state([[0, 0, 1]], rotor_n=dyn.mix([10.0], [[0.1, -0.2, 0.05]])))
    np.testing.assert_allclose(w[0], [10.0, 0.1, -0.2, 0.05], atol=1e-12)


def test_torque_free_tumbling_conserves_momentum_and_stays_on_so3_for_10_minutes() -> None:
    # Eight bodies tumbling fast about all axes (near the unstable middle axis too), vectorised,
    # 10 simulated minutes. Torque-free and weightless (g = 0) so the exact invariants are known:
    # world-frame angular momentum R J Ω and kinetic energy ½ Ωᵀ J Ω.
    af = dataclasses.replace(AF, gravity_m_s2=1e-30, drag_n_s_m=(0.0, 0.0, 0.0))
    dyn = QuadDynamics(af)
    rng = np.random.default_rng(7)
    n = 8
    omega = rng.normal(0.0, 1.5, (n, 3))
    omega[0] = [0.01, 3.0, 0.01]
    X = make_state(np.tile([0.0, 0.0, 1e6], (n, 1)), omega_flu=omega)
    J = np.asarray(af.inertia_kg_m2)

    def invariants(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        R = X[:, 6:15].reshape(n, 3, 3)
        w = X[:, 15:18]
        return (R @ (J * w)[:, :, None])[:, :, 0], 0.5 * np.sum(J * w * w, axis=1)

    L0, E0 = invariants(X)
    zero = np.zeros((n, 4))
    dt = 1.0 / 25.0   # 20x coarser than physics_hz: RK4's own drift off SO(3) per step is larger
    for _ in range(round(600.0 / dt)):
        X, _ = dyn.step(X, zero, dt)
    R = X[:, 6:15].reshape(n, 3, 3)
    assert orthonormality_error(R).max() <= 1e-9
    L1, E1 = invariants(X)
    np.testing.assert_allclose(L1, L0, rtol=1e-3, atol=1e-5)
    np.testing.assert_allclose(E1, E0, rtol=3e-3)


def _eq9_term_by_term(X: np.ndarray, rotor_cmd: np.ndarray) -> np.ndarray:
    """Eq. (9) with motor lag written out the plain way, one vehicle at a time (the reference)."""
    m, g = AF.mass_kg, AF.gravity_m_s2
    J = np.diag(AF.inertia_kg_m2)
    D = np.diag(AF.drag_n_s_m)
    A = AF.allocation()
    out = np.empty_like(X)
    for n, x in enumerate(X):
        v, R, w, T = x[3:6], x[6:15].reshape(3, 3), x[15:18], x[18:22]
        f, M = (A @ T)[0], (A @ T)[1:]
        W = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
        out[n, 0:3] = v
        out[n, 3:6] = (f * R[:, 2] - D @ v) / m - np.array([0.0, 0.0, g])
        out[n, 6:15] = (R @ W).reshape(9)
        out[n, 15:18] = np.linalg.solve(J, M - np.cross(w, J @ w))
        out[n, 18:22] = (rotor_cmd[n] - T) / AF.motor_tau_s
    return out


def test_polynomial_right_hand_side_is_eq_9_term_by_term() -> None:
    dyn = QuadDynamics(AF)
    rng = np.random.default_rng(12)
    q = rng.normal(size=(20, 4))
    q /= np.linalg.norm(q, axis=1)[:, None]
    X = make_state(rng.normal(0, 3, (20, 3)), vel_enu=rng.normal(0, 3, (20, 3)), R_enu_flu=quat_to_rotmat(q),
                   omega_flu=rng.normal(0, 4, (20, 3)), rotor_n=rng.uniform(0, 9, (20, 4)))
    cmd = rng.uniform(0, 9, (20, 4))
    np.testing.assert_allclose(dyn.derivative(X, cmd), _eq9_term_by_term(X, cmd), rtol=1e-12, atol=1e-10)


def test_rows_are_independent() -> None:
    dyn = QuadDynamics(AF)
    rng = np.random.default_rng(3)
    X = make_state(rng.uniform(1, 5, (5, 3)), vel_enu=rng.normal(size=(5, 3)),
                   omega_flu=rng.normal(size=(5, 3)), rotor_n=rng.uniform(2, 5, (5, 4)))
    cmd = rng.uniform(0, 9, (5, 4))
    together, _ = dyn.step(X, cmd, DT)
    for i in range(5):
        alone, _ = dyn.step(X[i:i + 1], cmd[i:i + 1], DT)
        np.testing.assert_allclose(together[i], alone[0], rtol=0, atol=1e-14)


def test_integrator_converges_at_fourth_order() -> None:
    # A thrusting, tumbling vehicle for 1 s with rotor lag in play; halving the step must cut the
    # error about 16-fold (RK4), measured against a 4000 Hz solution.
    dyn = QuadDynamics(AF)
    rng = np.random.default_rng(5)
    X0 = make_state([[0.0, 0.0, 50.0]], vel_enu=[[1.0, -2.0, 0.5]], omega_flu=[[2.0, -1.0, 3.0]],
                    rotor_n=[[3.0, 4.0, 3.5, 4.5]])
    cmd = rng.uniform(2.0, 6.0, (1, 4))

    def run(hz: int) -> np.ndarray:
        X = X0
        for _ in range(hz):
            X, _ = dyn.step(X, cmd, 1.0 / hz)
        return X[0]

    ref = run(4000)
    errs = [np.abs(run(hz) - ref).max() for hz in (125, 250, 500)]
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert (orders > 3.7).all() and (orders < 4.5).all(), (errs, orders)


def _achieved(dyn: QuadDynamics, thrust: float, moment: list[float]) -> np.ndarray:
    T = dyn.mix([thrust], [moment])
    assert AF.rotor_thrust_min_n <= T.min() and T.max() <= AF.rotor_thrust_max_n
    return dyn.wrench(make_state([[0.0, 0.0, 1.0]], rotor_n=T))[0]


def test_mixer_reproduces_a_wrench_within_the_rotor_limits_exactly() -> None:
    dyn = QuadDynamics(AF)
    rng = np.random.default_rng(7)
    for _ in range(50):
        f = rng.uniform(8.0, 28.0)
        M = rng.uniform(-1, 1, 3) * [0.3, 0.3, 0.05]
        np.testing.assert_allclose(_achieved(dyn, f, M.tolist()), [f, *M], atol=1e-12)


def test_mixer_gives_up_yaw_before_roll() -> None:
    # 1 N m of yaw is several times what drag torque can make; the roll moment must survive whole
    # (clipping each rotor on its own kept 0-15 % of it), the yaw one keeps the largest part that fits.
    dyn = QuadDynamics(AF)
    w = _achieved(dyn, 15.0, [0.6, 0.0, 1.0])
    np.testing.assert_allclose(w[:3], [15.0, 0.6, 0.0], atol=1e-12)
    assert 0.05 < w[3] < 1.0
    T = dyn.mix([15.0], [[0.6, 0.0, 1.0]])[0]
    assert np.isclose(T, AF.rotor_thrust_min_n).any() or np.isclose(T, AF.rotor_thrust_max_n).any()
    w_neg = _achieved(dyn, 15.0, [0.6, 0.0, -1.0])
    np.testing.assert_allclose(w_neg[:3], [15.0, 0.6, 0.0], atol=1e-12)
    assert w_neg[3] == pytest.approx(-w[3])


def test_mixer_lowers_the_collective_to_keep_roll_near_full_thrust() -> None:
    dyn = QuadDynamics(AF)
    f_max = 4 * AF.rotor_thrust_max_n
    w = _achieved(dyn, 0.97 * f_max, [0.5, -0.2, 0.0])
    np.testing.assert_allclose(w[1:], [0.5, -0.2, 0.0], atol=1e-12)
    assert 0.8 * f_max < w[0] < 0.97 * f_max
    # a roll demand beyond the airframe is scaled down, never sign-flipped or mixed into pitch
    w = _achieved(dyn, 18.0, [50.0, 0.0, 0.0])
    assert w[1] > 1.0 and w[2] == pytest.approx(0.0, abs=1e-12) and w[3] == pytest.approx(0.0, abs=1e-12)


def test_warm_up_compiles_every_public_kernel() -> None:
    import sitl_sim
    from sitl_sim import kernels

    sitl_sim.warm_up()
    public = [getattr(kernels, name) for name in kernels.__all__]
    jitted = [k for k in public if hasattr(k, "signatures")]
    assert len(jitted) == 7
    assert all(k.signatures for k in jitted), [k.__name__ for k in jitted if not k.signatures]
