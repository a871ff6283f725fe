"""Rigid-body quadrotor dynamics (paper eq. 9), vectorised over N vehicles.

World frame ENU (z up, gravity −g e3), body frame FLU, SI units. For each vehicle

    m ẍ = −m g e3 + f R e3 + F_drag               (9a), F_drag = −R D Rᵀ ẋ (linear drag)
    Ṙ  = R Ω̂                                      (9b)
    J Ω̇ = M − Ω × J Ω                              (9c; the paper prints J Ω for J Ω̇)
    Ṫ_k = (T_k,cmd − T_k) / τ                      first-order motor lag, k = 1..4
    (f, M) = A T                                   rotor thrusts to thrust and moments

``R`` maps FLU body vectors to ENU world vectors. Inputs are a total thrust and a
body moment; ``QuadDynamics.mix`` turns them into rotor thrust commands clipped to
the rotor limits (the actuator limits), and the rotor thrusts are part of the state,
so the lag is integrated with everything else.

The state of N vehicles is one float array ``X`` of shape (N, 22)::

    X[:, 0:3]   pos_enu (m)          X[:, 15:18] omega_flu (rad/s)
    X[:, 3:6]   vel_enu (m/s)        X[:, 18:22] rotor thrusts (N)
    X[:, 6:15]  R_enu_flu, row-major

packed so that one RK4 step is a handful of whole-array operations whatever N is.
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


class QuadDynamics:
    """Eq. (9) for one airframe; pure: arrays in, arrays out, no state of its own."""

    def __init__(self, airframe: Airframe) -> None:
        self.airframe = airframe
        self._A_T = airframe.allocation().T.copy()
        self._A_inv_T = np.linalg.inv(airframe.allocation()).T.copy()
        self._m = airframe.mass_kg
        self._g = airframe.gravity_m_s2
        self._J = np.asarray(airframe.inertia_kg_m2, float)
        self._D = np.asarray(airframe.drag_n_s_m, float)
        self._inv_tau = 1.0 / airframe.motor_tau_s
        scale = np.concatenate([[1.0 / self._m], 1.0 / self._J])
        self._A_T_scaled = self._A_T * scale
        self._negD_m = -self._D / self._m
        self._g_vec = np.array([0.0, 0.0, self._g])
        self._tmin = airframe.rotor_thrust_min_n
        self._tmax = airframe.rotor_thrust_max_n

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
        """Ẋ of eq. (9) with motor lag, (N, 22)."""
        n = X.shape[0]
        R = X[:, _R].reshape(n, 3, 3)
        w = X[:, _W]
        T = X[:, _T]
        # rotor thrusts to (f/m, M/J): the allocation is pre-scaled so no division is needed here
        fm = T @ self._A_T_scaled
        vR = (X[:, None, _V] @ R)[:, 0, :]           # (Rᵀ v)ᵀ: velocity in body axes
        Fb_m = vR * self._negD_m                      # body drag / m ...
        Fb_m[:, 2] += fm[:, 0]                        # ... plus thrust / m along +z_b
        acc = (R @ Fb_m[:, :, None])[:, :, 0] - self._g_vec
        H = (w @ _HAT).reshape(n, 3, 3)
        wdot = fm[:, 1:] - (H @ (w * self._J)[:, :, None])[:, :, 0] / self._J
        return np.concatenate([X[:, _V], acc, (R @ H).reshape(n, 9), wdot,
                               (rotor_cmd - T) * self._inv_tau], axis=1)

    def step(self, X: FloatArray, rotor_cmd: FloatArray, dt: float) -> tuple[FloatArray, StepResult]:
        """One classical RK4 step of ``dt`` s with rotor commands held, then SO(3) and ground.

        Parameters
        ----------
        X : (N, 22) state (see the module docstring); not modified.
        rotor_cmd : (N, 4) rotor thrust commands, N (from ``mix``), held over the step.
        dt : step, s.
        """
        f = self.derivative
        h2 = 0.5 * dt
        k = f(X, rotor_cmd)
        ksum = k.copy()
        k = f(X + h2 * k, rotor_cmd)
        ksum += 2.0 * k
        k = f(X + h2 * k, rotor_cmd)
        ksum += 2.0 * k
        k = f(X + dt * k, rotor_cmd)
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
