"""Geometric tracking controller on SE(3) (paper eq. 10; Lee, Leok, McClamroch 2010), vectorised.

ENU world, FLU body, SI. For N vehicles with position x, velocity v, acceleration a,
attitude R (FLU→ENU) and body rate Ω, tracking a reference x_d(t) with derivatives
up to snap and a heading ψ_d(t):

    e_x = x − x_d,  e_v = v − v_d,  e_a = a − a_d
    F   = −k_x e_x − k_v e_v + m g e3 + m a_d + D v                          (10a, force)
    f   = F · R e3                                                          (10a)
    b3d = F/‖F‖, b1d = (cos ψ_d, sin ψ_d, 0), b2d = b3d × b1d/‖·‖, R_d = [b2d × b3d, b2d, b3d]
    Ω_d = (R_dᵀ Ṙ_d)∨,  Ω̇_d = (R_dᵀ R̈_d − Ω̂_d²)∨   (closed form below)
    e_R = (e_tilt, e_ψ) (below),  e_Ω = Ω − Rᵀ R_d Ω_d
    M   = −k_R e_R − k_Ω e_Ω + Ω × JΩ − J (Ω̂ Rᵀ R_d Ω_d − Rᵀ R_d Ω̇_d)        (10b, in full)

The paper's (10b) and its code drop the last term and set Ω_d = 0; here Ṙ_d and R̈_d
are computed in closed form by differentiating the construction of R_d, using

    Ḟ = −k_x e_v − k_v e_a + m j_d + D a
    F̈ = −k_x e_a + m s_d

with the reference jerk j_d and snap s_d (``Reference``), from which ḃ3 and b̈3 follow
by differentiating b3 = F/‖F‖. With b_i the columns of R_d, Ṙ_d = R_d Ω̂_d gives
ḃ3 = Ω_y b1 − Ω_x b2, so Ω_x = −b2·ḃ3 and Ω_y = b1·ḃ3; differentiating the yaw
constraint b2·b1d = 0 gives Ω_z = (Ω_x (b3·b1d) + b2·ḃ1d)/(b1·b1d). One more time
derivative of the same two relations, with R_dᵀb̈_i = Ω_d × (Ω_d × e_i) + Ω̇_d × e_i,
gives Ω̇_d:

    Ω̇_x = Ω_y Ω_z − b2·b̈3,   Ω̇_y = b1·b̈3 − Ω_x Ω_z,
    Ω̇_z = [Ω_x Ω_y (b1·b1d) + (Ω_z Ω_y + Ω̇_x)(b3·b1d) + 2 ḃ2·ḃ1d + b2·b̈1d] / (b1·b1d),
    ḃ2 = −Ω_z b1 + Ω_x b3.

The tilt limit keeps b1·b1d >= cos(max_tilt) > 0, so nothing divides by zero. Two
terms of F̈ are dropped because they need the vehicle's own jerk, which no sensor
gives: −k_v ė_a and D ȧ; both are small next to m s_d on smooth references.
``D v`` feeds the airframe's modelled linear drag forward (it cancels the drag of
eq. 9), so the position loop does not need an integrator to track at speed.

The attitude error is tilt-prioritised (after Brescianini and D'Andrea, "Tilt-prioritized
quadrocopter attitude control", IEEE TCST 2020), not the paper's ½ (R_dᵀ R − Rᵀ R_d)∨:
that one is sin θ times the axis of the rotation θ from R_d to R, so it vanishes at every
half turn (a 180° heading step asks for no moment at all) and, near one, the roll and
pitch it asks for point the wrong way. With d = Rᵀ b3d = (d_x, d_y, d_z) the desired thrust
axis in the body frame, α its angle from e3 and ψ ∈ (−π, π] the heading error that is left
once the body is tilted onto b3d by the shortest rotation Q (ψ = atan2 of the (1,0), (0,0)
entries of Qᵀ Rᵀ R_d):

    e_tilt = (d_y, −d_x) / cos(α/2)    (= 2 sin(α/2) times the tilt axis, body x and y)
    e_ψ    = −2 sin(ψ/2)               (body z)

Both agree with the paper's e_R to first order, neither vanishes short of a zero error,
and the tilt part does not depend on the heading error: a body turning about its own z
keeps its thrust axis, so a heading change of any size does not cost thrust direction or
altitude. With the thrust axis exactly reversed (d_z = −1) the tilt is a roll of π.

Axes whose position setpoint is NaN are velocity-controlled: their position error
is zero (PX4's behaviour with a velocity setpoint); where the velocity setpoint is NaN
too, the axis is acceleration-controlled: no velocity error either, only m a_d and the
drag feed-forward (PX4's acceleration setpoint). The commanded force is limited
to ``max_tilt_rad`` from vertical and to at least 10 % of the weight upward; where a
limit acts, the Ω_d/Ω̇_d feed-forward is dropped because it no longer describes R_d.

``GeometricController`` evaluates all this per vehicle in compiled scalar code
(``sitl_sim.kernels``), the code the lockstep runs inside its physics loop;
tests/test_sitl_controller.py checks it against a plain numpy transcription.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sitl_sim import kernels
from sitl_sim.airframe import Airframe

__all__ = ["ControlOutput", "GeometricController", "Reference", "vee"]

FloatArray = NDArray[np.float64]

def vee(W: FloatArray) -> FloatArray:
    """so(3) → R³ of the skew part of (..., 3, 3) matrices."""
    return 0.5 * np.stack([W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0],
                           W[..., 1, 0] - W[..., 0, 1]], axis=-1)


@dataclass(frozen=True)
class Reference:
    """A reference for N vehicles, ENU, SI; arrays (N, 3) or (N,).

    ``pos_enu`` may hold NaN (that axis is velocity-controlled), and ``vel_enu`` where
    ``pos_enu`` does (acceleration-controlled); everything else must be
    finite. ``jerk_enu``/``snap_enu`` are the derivatives of ``acc_enu``, ``yaw_acc`` of
    ``yaw_rate`` (rad/s²); ``yaw_enu`` is from east, counter-clockwise.
    """

    pos_enu: FloatArray
    vel_enu: FloatArray
    acc_enu: FloatArray
    jerk_enu: FloatArray
    snap_enu: FloatArray
    yaw_enu: FloatArray
    yaw_rate: FloatArray
    yaw_acc: FloatArray


@dataclass(frozen=True)
class ControlOutput:
    """Thrust f (N,) N, moment (N, 3) N m (FLU), and the internals for tests and logs."""

    thrust_n: FloatArray
    moment_flu: FloatArray
    R_d: FloatArray
    omega_d: FloatArray
    omega_dot_d: FloatArray
    e_x: FloatArray
    e_R: FloatArray  # noqa: N815 (the paper's symbol)
    limited: NDArray[np.bool_]


class GeometricController:
    """Eq. (10) in full for one airframe and its gains; pure (holds constants only)."""

    def __init__(self, airframe: Airframe) -> None:
        self.airframe = airframe
        self.params = kernels.airframe_params(airframe)
        """The airframe's constants and gains as ``sitl_sim.kernels`` reads them."""

    def __call__(self, pos_enu: FloatArray, vel_enu: FloatArray, acc_enu: FloatArray,
                 R_enu_flu: FloatArray, omega_flu: FloatArray, ref: Reference) -> ControlOutput:
        """Thrust and moment for N vehicles.

        Parameters
        ----------
        pos_enu, vel_enu, acc_enu : (N, 3) measured position (m), velocity (m/s), acceleration (m/s²).
        R_enu_flu : (N, 3, 3) attitude, body FLU to world ENU.
        omega_flu : (N, 3) body rates, rad/s.
        ref : the reference (``Reference``).
        """
        pos = kernels.carray(pos_enu)
        n = pos.shape[0]
        X = np.zeros((n, 22))
        X[:, 6:15] = np.reshape(R_enu_flu, (n, 9))
        X[:, 15:18] = omega_flu
        r = np.empty((n, kernels.REF_DIM))
        r[:, 0:3], r[:, 3:6], r[:, 6:9] = ref.pos_enu, ref.vel_enu, ref.acc_enu
        r[:, 9:12], r[:, 12:15] = ref.jerk_enu, ref.snap_enu
        r[:, 15], r[:, 16], r[:, 17] = ref.yaw_enu, ref.yaw_rate, ref.yaw_acc
        out = np.empty((n, kernels.CTRL_OUT_DIM))
        kernels.control_rows(pos, kernels.carray(vel_enu), kernels.carray(acc_enu), X, r, self.params, out)
        return ControlOutput(thrust_n=out[:, 0], moment_flu=out[:, 1:4], R_d=out[:, 4:13].reshape(n, 3, 3),
                             omega_d=out[:, 13:16], omega_dot_d=out[:, 16:19], e_x=out[:, 19:22],
                             e_R=out[:, 22:25], limited=out[:, 25] != 0.0)
