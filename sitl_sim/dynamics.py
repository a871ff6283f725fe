"""Rigid-body quadrotor dynamics (paper eq. 9), vectorised over N vehicles.

World frame ENU (z up, gravity −g e3), body frame FLU, SI units. For each vehicle

    m ẍ = −m g e3 + f R e3 − D ẋ                  (9a), D = diag(drag_n_s_m): linear drag
    Ṙ  = R Ω̂                                      (9b)
    J Ω̇ = M − Ω × J Ω                              (9c; the paper prints J Ω for J Ω̇)
    Ṫ_k = (T_k,cmd − T_k) / τ                      first-order motor lag, k = 1..4
    (f, M) = A T                                   rotor thrusts to thrust and moments

``R`` maps FLU body vectors to ENU world vectors. Inputs are a total thrust and a
body moment; ``QuadDynamics.mix`` turns them into rotor thrust commands clipped to
the rotor limits (the actuator limits), and the rotor thrusts are part of the state,
so the lag is integrated with everything else. The drag acts on the ENU velocity
(horizontal and vertical coefficients); at the tilts this mission flies it equals
rotor drag in the body plane to within cos(tilt).

The state of N vehicles is one float array ``X`` of shape (N, 22)::

    X[:, 0:3]   pos_enu (m)          X[:, 15:18] omega_flu (rad/s)
    X[:, 3:6]   vel_enu (m/s)        X[:, 18:22] rotor thrusts (N)
    X[:, 6:15]  R_enu_flu, row-major

With this state the right-hand side of (9) is a polynomial of degree two: linear
terms (ẋ, drag, moments from thrusts, motor lag) and products of two state
components (R_ik Ω_l in Ṙ, R_i3 T_k in the thrust, Ω_j Ω_k in the gyroscopic term).
``QuadDynamics`` spells each equation out once, as coefficient matrices, so one
evaluation for all N vehicles is Ẋ = X L + (X_a ⊙ X_b) B + u L_u + c — a handful of
whole-array operations whatever N is (tests/test_sitl_dynamics.py checks it against
the equations written out term by term).

After each RK4 step R is pulled back onto SO(3) by one Newton–Schulz polar step
R ← R (3I − RᵀR)/2, which squares the (already ~1e-13) orthogonality error, so it
never accumulates. Ground contact (z = 0 is the ground, never below) is resolved
after the step: a vehicle at or below z = 0 rests there, with its velocity, body
rates and tilt removed (legs and friction), keeping its yaw.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sitl_sim.airframe import Airframe

__all__ = [
    "STATE_DIM",
    "QuadDynamics",
    "StepResult",
    "make_state",
    "orthonormality_error",
    "yaw_of",
]

FloatArray = NDArray[np.float64]

STATE_DIM = 22
_P, _V, _R, _W, _T = slice(0, 3), slice(3, 6), slice(6, 15), slice(15, 18), slice(18, 22)

# hat(w).reshape(9) == w @ _HAT: the skew matrix as one matrix product.
_HAT = np.zeros((3, 9))
_HAT[2, 1], _HAT[1, 2] = -1.0, 1.0   # row 0: (0, -wz, wy)
_HAT[2, 3], _HAT[0, 5] = 1.0, -1.0   # row 1: (wz, 0, -wx)
_HAT[1, 6], _HAT[0, 7] = -1.0, 1.0   # row 2: (-wy, wx, 0)


def make_state(pos_enu: ArrayLike, vel_enu: ArrayLike | None = None, R_enu_flu: ArrayLike | None = None,
               omega_flu: ArrayLike | None = None, rotor_n: ArrayLike | None = None) -> FloatArray:
    """Pack N vehicles' state into an (N, 22) array; missing parts are zero (R: identity)."""
    p = np.atleast_2d(np.asarray(pos_enu, dtype=float))
    n = p.shape[0]
    X = np.zeros((n, STATE_DIM))
    X[:, _P] = p
    if vel_enu is not None:
        X[:, _V] = vel_enu
    X[:, _R] = np.eye(3).reshape(9) if R_enu_flu is None else np.asarray(R_enu_flu, float).reshape(n, 9)
    if omega_flu is not None:
        X[:, _W] = omega_flu
    if rotor_n is not None:
        X[:, _T] = rotor_n
    return X


def orthonormality_error(R: ArrayLike) -> FloatArray:
    """‖RᵀR − I‖ (Frobenius) of rotation matrices (..., 3, 3)."""
    m = np.asarray(R, dtype=float)
    return np.linalg.norm(np.swapaxes(m, -1, -2) @ m - np.eye(3), axis=(-2, -1))


def yaw_of(R: ArrayLike) -> FloatArray:
    """ENU yaw (rad, from east counter-clockwise) of body x of R_enu_flu (..., 3, 3)."""
    m = np.asarray(R, dtype=float)
    return np.arctan2(m[..., 1, 0], m[..., 0, 0])


@dataclass(frozen=True)
class StepResult:
    """What one step tells besides the new state.

    acc_enu: (N, 3) mean acceleration over the step, m/s² (Δv/Δt, contact included).
    on_ground: (N,) bool, resting on z = 0 after the step.
    impact_speed_m_s: (N,) downward speed at touch-down this step, 0 where none.
    touchdown: some vehicle is on the ground after the step (else impact_speed_m_s is all 0).
    """

    acc_enu: FloatArray
    on_ground: NDArray[np.bool_]
    impact_speed_m_s: FloatArray
    touchdown: bool = False


def _idx_rot(i: int, j: int) -> int:
    return 6 + 3 * i + j


_EPS = np.zeros((3, 3, 3))
_EPS[0, 1, 2] = _EPS[1, 2, 0] = _EPS[2, 0, 1] = 1.0
_EPS[0, 2, 1] = _EPS[2, 1, 0] = _EPS[1, 0, 2] = -1.0


class QuadDynamics:
    """Eq. (9) for one airframe; pure: arrays in, arrays out, no state of its own."""

    def __init__(self, airframe: Airframe) -> None:
        self.airframe = airframe
        A = airframe.allocation()
        self._A_T = A.T.copy()
        self._A_inv_T = np.linalg.inv(A).T.copy()
        self._tmin = airframe.rotor_thrust_min_n
        self._tmax = airframe.rotor_thrust_max_n
        m, g = airframe.mass_kg, airframe.gravity_m_s2
        J = np.asarray(airframe.inertia_kg_m2, float)
        D = np.asarray(airframe.drag_n_s_m, float)
        tau = airframe.motor_tau_s

        L = np.zeros((STATE_DIM, STATE_DIM))     # Ẋ_out += X_in L[in, out]
        Lu = np.zeros((4, STATE_DIM))            # Ẋ_out += u_k Lu[k, out]
        c = np.zeros(STATE_DIM)
        products: dict[tuple[int, int], NDArray[np.float64]] = {}

        def term(a: int, b: int, out: int, coef: float) -> None:
            key = (min(a, b), max(a, b))
            products.setdefault(key, np.zeros(STATE_DIM))[out] += coef

        for i in range(3):
            # (9a) ṗ = v;  v̇ = (f R e3 − D v)/m − g e3 with f = Σ_k T_k
            L[3 + i, i] = 1.0
            L[3 + i, 3 + i] = -D[i] / m
            for k in range(4):
                term(_idx_rot(i, 2), 18 + k, 3 + i, 1.0 / m)
            # (9b) Ṙ_ij = Σ_k R_ik Ω̂_kj, with Ω̂_kj = Σ_l Ω_l _HAT[l, 3k + j]
            for j in range(3):
                for k in range(3):
                    for l_ in range(3):
                        if _HAT[l_, 3 * k + j]:
                            term(_idx_rot(i, k), 15 + l_, _idx_rot(i, j), _HAT[l_, 3 * k + j])
            # (9c) Ω̇_i = (M_i − (Ω × JΩ)_i)/J_i with M = A[1:] T and (Ω × JΩ)_i = ε_ijk Ω_j J_k Ω_k
            for k in range(4):
                L[18 + k, 15 + i] = A[1 + i, k] / J[i]
            for j in range(3):
                for k in range(3):
                    if _EPS[i, j, k]:
                        term(15 + j, 15 + k, 15 + i, -_EPS[i, j, k] * J[k] / J[i])
        c[5] = -g
        for k in range(4):   # motor lag
            L[18 + k, 18 + k] = -1.0 / tau
            Lu[k, 18 + k] = 1.0 / tau
        keys = sorted(products)
        self._L, self._Lu, self._c = L, Lu, c
        self._ia = np.array([a for a, _ in keys])
        self._ib = np.array([b for _, b in keys])
        self._B = np.array([products[k] for k in keys])

    # ------------------------------------------------------------------ inputs

    def mix(self, thrust_n: ArrayLike, moment_flu: ArrayLike) -> FloatArray:
        """Rotor thrust commands (N, 4) for total thrust (N,) N and body moment (N, 3) N m.

        Each rotor is clipped to [rotor_thrust_min_n, rotor_thrust_max_n]; near the
        limits the achieved wrench therefore differs from the asked one, as on a real
        airframe.
        """
        w = np.concatenate([np.asarray(thrust_n, float).reshape(-1, 1),
                            np.asarray(moment_flu, float).reshape(-1, 3)], axis=1)
        return np.clip(w @ self._A_inv_T, self._tmin, self._tmax)

    def wrench(self, X: FloatArray) -> FloatArray:
        """Achieved (f, M_x, M_y, M_z) of the current rotor thrusts, (N, 4)."""
        return X[:, _T] @ self._A_T

    # ------------------------------------------------------------------ model

    def derivative(self, X: FloatArray, rotor_cmd: FloatArray) -> FloatArray:
        """Ẋ of eq. (9) with motor lag, (N, 22), for rotor commands (N, 4) N."""
        return self._rhs(X, rotor_cmd @ self._Lu + self._c)

    def _rhs(self, X: FloatArray, forcing: FloatArray) -> FloatArray:
        return X @ self._L + (X[:, self._ia] * X[:, self._ib]) @ self._B + forcing

    def step(self, X: FloatArray, rotor_cmd: FloatArray, dt: float) -> tuple[FloatArray, StepResult]:
        """One classical RK4 step of ``dt`` s with rotor commands held, then SO(3) and ground.

        Parameters
        ----------
        X : (N, 22) state (see the module docstring); not modified.
        rotor_cmd : (N, 4) rotor thrust commands, N (from ``mix``), held over the step.
        dt : step, s.
        """
        f = self._rhs
        u = rotor_cmd @ self._Lu + self._c     # the input is held over the step
        h2 = 0.5 * dt
        k = f(X, u)
        ksum = k.copy()
        k = f(X + h2 * k, u)
        ksum += 2.0 * k
        k = f(X + h2 * k, u)
        ksum += 2.0 * k
        k = f(X + dt * k, u)
        ksum += k
        Xn = X + (dt / 6.0) * ksum
        n = X.shape[0]
        R = Xn[:, _R].reshape(n, 3, 3)
        Xn[:, _R] = (1.5 * R - 0.5 * (R @ (np.swapaxes(R, 1, 2) @ R))).reshape(n, 9)

        ground = Xn[:, 2] <= 0.0
        impact = np.zeros(n)
        touchdown = bool(ground.any())
        if touchdown:
            airborne_before = X[:, 2] > 0.0
            impact = np.where(ground & airborne_before, np.maximum(-Xn[:, 5], 0.0), 0.0)
            g = Xn[ground]
            g[:, 2] = 0.0
            g[:, _V] = 0.0
            g[:, _W] = 0.0
            yaw = np.arctan2(g[:, 9], g[:, 6])
            c, s = np.cos(yaw), np.sin(yaw)
            z, o = np.zeros_like(c), np.ones_like(c)
            g[:, _R] = np.stack([c, -s, z, s, c, z, z, z, o], axis=1)
            Xn[ground] = g
        acc = (Xn[:, _V] - X[:, _V]) / dt
        return Xn, StepResult(acc_enu=acc, on_ground=ground, impact_speed_m_s=impact, touchdown=touchdown)
