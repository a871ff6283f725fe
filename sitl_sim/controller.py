"""Geometric tracking controller on SE(3) (paper eq. 10; Lee, Leok, McClamroch 2010), vectorised.

ENU world, FLU body, SI. For N vehicles with position x, velocity v, acceleration a,
attitude R (FLU→ENU) and body rate Ω, tracking a reference x_d(t) with derivatives
up to snap and a heading ψ_d(t):

    e_x = x − x_d,  e_v = v − v_d,  e_a = a − a_d
    F   = −k_x e_x − k_v e_v + m g e3 + m a_d + D v                          (10a, force)
    f   = F · R e3                                                          (10a)
    b3d = F/‖F‖, b1d = (cos ψ_d, sin ψ_d, 0), b2d = b3d × b1d/‖·‖, R_d = [b2d × b3d, b2d, b3d]
    Ω_d = (R_dᵀ Ṙ_d)∨,  Ω̇_d = (R_dᵀ R̈_d − Ω̂_d²)∨   (closed form below)
    e_R = ½ (R_dᵀ R − Rᵀ R_d)∨,  e_Ω = Ω − Rᵀ R_d Ω_d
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

Axes whose position setpoint is NaN are velocity-controlled: their position error
is zero (PX4's behaviour with a velocity setpoint). The commanded force is limited
to ``max_tilt_rad`` from vertical and to at least 10 % of the weight upward; where a
limit acts, the Ω_d/Ω̇_d feed-forward is dropped because it no longer describes R_d.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sitl_sim.airframe import Airframe

__all__ = ["ControlOutput", "GeometricController", "Reference", "vee"]

FloatArray = NDArray[np.float64]

# Levi-Civita symbol: a × b = ε_ijk a_j b_k as one einsum (faster than slicing for small N).
_EPS = np.zeros((3, 3, 3))
_EPS[0, 1, 2] = _EPS[1, 2, 0] = _EPS[2, 0, 1] = 1.0
_EPS[0, 2, 1] = _EPS[2, 1, 0] = _EPS[1, 0, 2] = -1.0


def _cross(a: FloatArray, b: FloatArray) -> FloatArray:
    return np.einsum("ijk,nj,nk->ni", _EPS, a, b)


def _cols(*vs: FloatArray) -> FloatArray:
    """(N, 3) vectors as the columns of (N, 3, k) matrices (np.stack is slow on small arrays)."""
    return np.array(vs).transpose(1, 2, 0)


def _rows(*xs: FloatArray) -> FloatArray:
    """(N,) arrays as the columns of an (N, k) array."""
    return np.array(xs).T


def _dot(a: FloatArray, b: FloatArray) -> FloatArray:
    return np.einsum("ij,ij->i", a, b)[:, None]


def vee(W: FloatArray) -> FloatArray:
    """so(3) → R³ of the skew part of (..., 3, 3) matrices."""
    return 0.5 * np.stack([W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0],
                           W[..., 1, 0] - W[..., 0, 1]], axis=-1)


def _unit_derivs(U: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """e = u/‖u‖ and its first two time derivatives from U = (u, u̇, ü), each (N, 3), stacked (3, N, 3).

    With n = ‖u‖: ṅ = u·u̇/n, n̈ = (u̇·u̇ + u·ü − ṅ²)/n, ė = (u̇ − e ṅ)/n, ë = (ü − 2ė ṅ − e n̈)/n;
    the dot products come from one Gram matrix.
    """
    u, du, ddu = U
    Ut = U.transpose(1, 0, 2)
    G = Ut @ U.transpose(1, 2, 0)
    n = np.sqrt(G[:, 0, 0])
    ndot = G[:, 0, 1] / n
    nddot = (G[:, 1, 1] + G[:, 0, 2] - ndot * ndot) / n
    inv = (1.0 / n)[:, None]
    ndot, nddot = ndot[:, None], nddot[:, None]
    e = u * inv
    de = (du - e * ndot) * inv
    dde = (ddu - 2.0 * de * ndot - e * nddot) * inv
    return e, de, dde


@dataclass(frozen=True)
class Reference:
    """A reference for N vehicles, ENU, SI; arrays (N, 3) or (N,).

    ``pos_enu`` may hold NaN (that axis is velocity-controlled); everything else must be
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
        g = airframe.gains
        self._kx = np.asarray(g.k_x, float)
        self._kv = np.asarray(g.k_v, float)
        self._kR = np.asarray(g.k_R, float)
        self._kW = np.asarray(g.k_Omega, float)
        self._m = airframe.mass_kg
        self._g = airframe.gravity_m_s2
        self._J = np.asarray(airframe.inertia_kg_m2, float)
        self._D = np.asarray(airframe.drag_n_s_m, float)
        self._tan_tilt = math.tan(airframe.max_tilt_rad)
        self._fz_min = 0.1 * airframe.weight_n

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
        m, R, W = self._m, R_enu_flu, omega_flu
        e_x = pos_enu - ref.pos_enu
        e_v = vel_enu - ref.vel_enu
        e_a = acc_enu - ref.acc_enu
        e_v_x, e_a_x = e_v, e_a          # derivatives of the (masked) position error
        pos_free = np.isnan(e_x)
        if pos_free.any():
            e_x = np.where(pos_free, 0.0, e_x)
            e_v_x = np.where(pos_free, 0.0, e_v)
            e_a_x = np.where(pos_free, 0.0, e_a)
        zero = np.zeros_like(e_a)
        # F, Ḟ, F̈ as one (3, N, 3) stack
        Fs = (m * np.array([ref.acc_enu, ref.jerk_enu, ref.snap_enu])
              - self._kx * np.array([e_x, e_v_x, e_a_x])
              - self._kv * np.array([e_v, e_a, zero])
              + self._D * np.array([vel_enu, acc_enu, zero]))
        Fs[0, :, 2] += m * self._g

        F = Fs[0]
        fz = np.maximum(F[:, 2], self._fz_min)
        fxy = np.hypot(F[:, 0], F[:, 1])
        fxy_max = self._tan_tilt * fz
        limited = (fz != F[:, 2]) | (fxy > fxy_max)
        if limited.any():
            scale = np.where(fxy > fxy_max, fxy_max / np.maximum(fxy, 1e-12), 1.0)
            Fs[0] = _rows(F[:, 0] * scale, F[:, 1] * scale, fz)
            Fs[1:, limited] = 0.0
            F = Fs[0]

        b3, db3, ddb3 = _unit_derivs(Fs)
        c, s = np.cos(ref.yaw_enu), np.sin(ref.yaw_enu)
        wy, ay = ref.yaw_rate, ref.yaw_acc
        zn = np.zeros_like(c)
        b1d = _rows(c, s, zn)
        h = _rows(-s, c, zn)          # d b1d / d yaw; ḃ1d = ψ̇ h, b̈1d = ψ̈ h − ψ̇² b1d
        b2 = _cross(b3, b1d)
        b2 /= np.sqrt(_dot(b2, b2))
        Rd = _cols(_cross(b2, b3), b2, b3)
        Q = np.swapaxes(Rd, 1, 2) @ _cols(db3, ddb3, b1d, h)   # Q[:, i, k]: b_i · (ḃ3, b̈3, b1d, h)
        # Ṙ_d = R_d Ω̂_d gives ḃ3 = Ω_y b1 − Ω_x b2; b2 ⊥ b1d for all t fixes Ω_z; one more
        # derivative of both gives Ω̇_d (derivation in the module docstring; b2·b1d = 0).
        Wx, Wy = -Q[:, 1, 0], Q[:, 0, 0]
        be1, be3, b2h = Q[:, 0, 2], Q[:, 2, 2], Q[:, 1, 3]
        Wz = (Wx * be3 + wy * b2h) / be1
        dWx = Wy * Wz - Q[:, 1, 1]
        dWy = Q[:, 0, 1] - Wx * Wz
        db2_db1d = wy * (Wx * Q[:, 2, 3] - Wz * Q[:, 0, 3])
        dWz = (Wx * Wy * be1 + (Wz * Wy + dWx) * be3 + 2.0 * db2_db1d + ay * b2h) / be1
        WdS = np.array([[Wx, Wy, Wz], [dWx, dWy, dWz]]).transpose(2, 1, 0)   # (N, 3, 2): Ω_d, Ω̇_d
        Wd, dWd = WdS[:, :, 0], WdS[:, :, 1]

        RtRd = np.swapaxes(R, 1, 2) @ Rd
        E = np.swapaxes(RtRd, 1, 2) - RtRd
        e_R = 0.5 * _rows(E[:, 2, 1], E[:, 0, 2], E[:, 1, 0])   # ½(R_dᵀR − RᵀR_d)∨ of a skew E
        WW = RtRd @ WdS                # Ω_d and Ω̇_d in the body frame
        Wd_b, dWd_b = WW[:, :, 0], WW[:, :, 1]
        # Ω × JΩ and Ω × (RᵀR_d Ω_d) in one product
        X2 = np.einsum("ijk,nj,nkm->nim", _EPS, W, _cols(W * self._J, Wd_b))
        M = (-self._kR * e_R - self._kW * (W - Wd_b) + X2[:, :, 0]
             - self._J * (X2[:, :, 1] - dWd_b))
        f = np.einsum("ij,ij->i", F, R[:, :, 2])
        return ControlOutput(thrust_n=f, moment_flu=M, R_d=Rd, omega_d=Wd, omega_dot_d=dWd,
                             e_x=e_x, e_R=e_R, limited=limited)
