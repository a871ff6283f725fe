"""Rigid-body quadrotor dynamics (paper eq. 9), vectorised over N vehicles.

World frame ENU (z up, gravity −g e3), body frame FLU, SI units. For each vehicle

    m ẍ = −m g e3 + f R e3 − D ẋ                  (9a), D = diag(drag_n_s_m): linear drag
    Ṙ  = R Ω̂                                      (9b)
    J Ω̇ = M − Ω × J Ω                              (9c; the paper prints J Ω for J Ω̇)
    Ṫ_k = (T_k,cmd − T_k) / τ                      first-order motor lag, k = 1..4
    (f, M) = A T                                   rotor thrusts to thrust and moments

``R`` maps FLU body vectors to ENU world vectors. Inputs are a total thrust and a
body moment; ``QuadDynamics.mix`` turns them into rotor thrust commands within the
rotor limits (the actuator limits; yaw gives way first, then thrust, as in PX4), and
the rotor thrusts are part of the state, so the lag is integrated with everything
else. The drag acts on the ENU velocity (horizontal and vertical coefficients); at
the tilts this mission flies it equals rotor drag in the body plane to within cos(tilt).

The state of N vehicles is one float array ``X`` of shape (N, 22)::

    X[:, 0:3]   pos_enu (m)          X[:, 15:18] omega_flu (rad/s)
    X[:, 3:6]   vel_enu (m/s)        X[:, 18:22] rotor thrusts (N)
    X[:, 6:15]  R_enu_flu, row-major

``QuadDynamics`` evaluates (9) for each vehicle in compiled scalar loops
(``sitl_sim.kernels``; tests/test_sitl_dynamics.py checks them against the equations
written out term by term), the same code the lockstep runs many steps of in one call.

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

from sitl_sim import kernels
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
        self.params = kernels.airframe_params(airframe)
        """The airframe's constants as ``sitl_sim.kernels`` reads them."""

    # ------------------------------------------------------------------ inputs

    def mix(self, thrust_n: ArrayLike, moment_flu: ArrayLike) -> FloatArray:
        """Rotor thrust commands (N, 4) for total thrust (N,) N and body moment (N, 3) N m (FLU).

        Within the rotor limits this is T = A⁻¹ (f, M), reproducing the wrench exactly. A
        wrench the rotors cannot make is desaturated with PX4's multirotor priorities (its
        mixer with airmode off, and the control allocator's desaturation): roll and pitch
        first, then thrust, yaw last. Per rotor, A⁻¹ (f, M) = u_f + u_rp + u_y, the collective,
        roll/pitch and yaw parts. The roll/pitch parts are scaled down only when their spread
        over the rotors exceeds the rotor range [rotor_thrust_min_n, rotor_thrust_max_n]; then
        the collective is shifted, up or down, by the least amount that brings u_f + u_rp
        inside the range (the total thrust gives way, not the attitude); last the largest
        fraction k ∈ [0, 1] of the yaw part that keeps every rotor inside the range is added.

        Why: clipping each rotor on its own turns a yaw demand beyond the airframe's (a
        quadrotor's yaw moment comes from drag torque, an order of magnitude weaker than its
        roll/pitch moments) or a collective near the top into lost roll/pitch moment and extra
        thrust, so the vehicle tips over while tracking a reference it could fly; yaw is the
        axis the vehicle can afford to lose for a moment.
        """
        w = np.concatenate([np.asarray(thrust_n, float).reshape(-1, 1),
                            np.asarray(moment_flu, float).reshape(-1, 3)], axis=1)
        cmd = np.empty((w.shape[0], 4))
        kernels.mix_rows(w, self.params, cmd)
        return cmd

    def wrench(self, X: FloatArray) -> FloatArray:
        """Achieved (f, M_x, M_y, M_z) = A T of the current rotor thrusts, (N, 4)."""
        return X[:, _T] @ self._A_T

    # ------------------------------------------------------------------ model

    def derivative(self, X: FloatArray, rotor_cmd: FloatArray) -> FloatArray:
        """Ẋ of eq. (9) with motor lag, (N, 22), for rotor commands (N, 4) N."""
        Xc = kernels.carray(X)
        out = np.empty_like(Xc)
        kernels.derivative_rows(Xc, kernels.carray(rotor_cmd), self.params, out)
        return out

    def step(self, X: FloatArray, rotor_cmd: FloatArray, dt: float) -> tuple[FloatArray, StepResult]:
        """One classical RK4 step of ``dt`` s with rotor commands held, then SO(3) and ground.

        Parameters
        ----------
        X : (N, 22) state (see the module docstring); not modified.
        rotor_cmd : (N, 4) rotor thrust commands, N (from ``mix``), held over the step.
        dt : step, s.
        """
        Xn = np.array(X, dtype=float, order="C")
        n = Xn.shape[0]
        acc = np.empty((n, 3))
        ground = np.empty(n, dtype=bool)
        impact = np.empty(n)
        kernels.step_rows(Xn, kernels.carray(rotor_cmd), self.params, float(dt),
                          acc, ground, impact)
        return Xn, StepResult(acc_enu=acc, on_ground=ground, impact_speed_m_s=impact,
                              touchdown=bool(ground.any()))
