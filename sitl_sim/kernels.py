"""Compiled per-vehicle loops behind the SITL's physics, controller and lockstep (numba).

This module is the one implementation of eq. (9) (``QuadDynamics``), eq. (10)
(``GeometricController``) and the obstacle signed distances (``ObstacleField``); the
equations, frames and units are written out in the docstrings of those public classes
(sitl_sim/dynamics.py, sitl_sim/controller.py, sitl_sim/lockstep.py) and the tests check
these loops against plain transcriptions of the equations. Everything here is scalar
code over one vehicle at a time, so that ``advance`` can run many physics steps of N
vehicles in one call: numpy's per-call overhead (~1 µs per operation, hundreds of
operations per step) is what limited the lockstep before.

Layouts (all float64, C order):

- state row (22): pos_enu 0:3, vel_enu 3:6, R_enu_flu row-major 6:15, omega_flu 15:18,
  rotor thrusts 18:22 (``sitl_sim.dynamics``);
- reference row (27): pos 0:3 (NaN: velocity-controlled axis), vel 3:6 (NaN, with a NaN
  position: acceleration-controlled axis), acc 6:9, jerk 9:12, snap 12:15, yaw 15, yaw
  rate 16, yaw acceleration 17 (``Reference``); then the kind of reference 18 (0 the
  position path above, 1 attitude, 2 body rates), the desired attitude q (w, x, y, z;
  FLU body to ENU world) 19:23, the body rates Ω_d 23:26 (rad/s, in the desired body
  frame: feed-forward with an attitude, the rates flown without) and the collective
  thrust 26 (N) of the attitude and body-rate paths (``_attitude_row``);
- airframe parameters (``PARAM_DIM``): see ``airframe_params``;
- control output row (``CTRL_OUT_DIM``): thrust 0, moment 1:4, R_d row-major 4:13,
  Ω_d 13:16, Ω̇_d 16:19, e_x 19:22, e_R 22:25, limited 25 (0/1);
- obstacle row (7): kind (0 box, 1 vertical cylinder, 2 sphere), centre 1:4, then
  box half-extents 4:7 | cylinder radius 4 and half-height 5 | sphere radius 4.

All functions are pure: arrays in, arrays (or the ``out`` arguments) out. They are
compiled on first use and cached beside this file (``__pycache__``), so later
processes load machine code instead of compiling.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

from sitl_sim.airframe import Airframe

__all__ = [
    "CTRL_OUT_DIM",
    "EV_DIM",
    "OBSTACLE_DIM",
    "PARAM_DIM",
    "REF_DIM",
    "advance",
    "airframe_params",
    "carray",
    "control_rows",
    "derivative_rows",
    "mix_rows",
    "obstacle_distances",
    "step_rows",
    "update_setpoints",
]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

REF_DIM = 27
CTRL_OUT_DIM = 26
OBSTACLE_DIM = 7
EV_DIM = 6

# airframe parameter vector
_M, _G, _J, _D, _TAU, _TMIN, _TMAX = 0, 1, 2, 5, 8, 9, 10
_AINV, _A = 11, 27            # 4x4 row-major each
_KX, _KV, _KR, _KW = 43, 46, 49, 52
_TAN_TILT, _FZ_MIN = 55, 56
PARAM_DIM = 57
# reference row: the attitude and body-rate paths
_KIND, _QD, _WD, _THRUST = 18, 19, 23, 26
_KIND_POSITION, _KIND_ATTITUDE = 0.0, 1.0
_SCRATCH = 33

_jit = numba.njit(cache=True, error_model="numpy")
# Helpers called only from compiled code need no Python entry point; skipping those wrappers
# saves a good part of the first (cold-cache) compile.
_inner = numba.njit(cache=True, error_model="numpy", no_cpython_wrapper=True, no_cfunc_wrapper=True)


def carray(a: object) -> FloatArray:
    """``a`` as a writeable C-ordered float64 array, copied only when it is not one already.

    Every kernel argument goes through this, so each kernel compiles for one array type
    (numba specialises on layout and on read-only-ness).
    """
    if isinstance(a, np.ndarray) and a.dtype == np.float64 and a.flags.c_contiguous and a.flags.writeable:
        return a
    return np.array(a, dtype=np.float64, order="C")


def airframe_params(airframe: Airframe) -> FloatArray:
    """The airframe's constants as the flat parameter vector the kernels read (SI)."""
    p = np.zeros(PARAM_DIM)
    A = airframe.allocation()
    g = airframe.gains
    p[_M], p[_G] = airframe.mass_kg, airframe.gravity_m_s2
    p[_J:_J + 3] = airframe.inertia_kg_m2
    p[_D:_D + 3] = airframe.drag_n_s_m
    p[_TAU] = airframe.motor_tau_s
    p[_TMIN], p[_TMAX] = airframe.rotor_thrust_min_n, airframe.rotor_thrust_max_n
    p[_AINV:_AINV + 16] = np.linalg.inv(A).reshape(16)
    p[_A:_A + 16] = A.reshape(16)
    p[_KX:_KX + 3], p[_KV:_KV + 3] = g.k_x, g.k_v
    p[_KR:_KR + 3], p[_KW:_KW + 3] = g.k_R, g.k_Omega
    p[_TAN_TILT] = math.tan(airframe.max_tilt_rad)
    p[_FZ_MIN] = 0.1 * airframe.weight_n
    return p


# ----------------------------------------------------------------------------- eq. (9)


@_inner
def _rhs(x, cmd, p, out):
    """Ẋ of eq. (9) with motor lag for one state row ``x`` and rotor commands ``cmd``."""
    m = p[_M]
    f = 0.0
    M0 = 0.0
    M1 = 0.0
    M2 = 0.0
    for k in range(4):
        T = x[18 + k]
        f += p[_A + k] * T
        M0 += p[_A + 4 + k] * T
        M1 += p[_A + 8 + k] * T
        M2 += p[_A + 12 + k] * T
    wx, wy, wz = x[15], x[16], x[17]
    for i in range(3):
        out[i] = x[3 + i]
        out[3 + i] = (f * x[6 + 3 * i + 2] - p[_D + i] * x[3 + i]) / m
        # (9b) row i of R Ω̂, Ω̂ = [[0, -wz, wy], [wz, 0, -wx], [-wy, wx, 0]]
        r0, r1, r2 = x[6 + 3 * i], x[7 + 3 * i], x[8 + 3 * i]
        out[6 + 3 * i] = r1 * wz - r2 * wy
        out[7 + 3 * i] = -r0 * wz + r2 * wx
        out[8 + 3 * i] = r0 * wy - r1 * wx
    out[5] -= p[_G]
    Jx, Jy, Jz = p[_J], p[_J + 1], p[_J + 2]
    # (9c) J Ω̇ = M − Ω × JΩ
    out[15] = (M0 - (wy * Jz * wz - wz * Jy * wy)) / Jx
    out[16] = (M1 - (wz * Jx * wx - wx * Jz * wz)) / Jy
    out[17] = (M2 - (wx * Jy * wy - wy * Jx * wx)) / Jz
    tau = p[_TAU]
    for k in range(4):
        out[18 + k] = (cmd[k] - x[18 + k]) / tau


@_inner
def _step_row(x, cmd, p, dt, k1, ks, xt):
    """One RK4 step of row ``x`` in place, SO(3) re-projection, ground; returns (on_ground, impact)."""
    airborne = x[2] > 0.0
    h2 = 0.5 * dt
    _rhs(x, cmd, p, k1)
    for i in range(22):
        ks[i] = k1[i]
        xt[i] = x[i] + h2 * k1[i]
    _rhs(xt, cmd, p, k1)
    for i in range(22):
        ks[i] += 2.0 * k1[i]
        xt[i] = x[i] + h2 * k1[i]
    _rhs(xt, cmd, p, k1)
    for i in range(22):
        ks[i] += 2.0 * k1[i]
        xt[i] = x[i] + dt * k1[i]
    _rhs(xt, cmd, p, k1)
    c6 = dt / 6.0
    for i in range(22):
        x[i] += c6 * (ks[i] + k1[i])
    # R ← R (3I − RᵀR)/2: one Newton–Schulz polar step
    for i in range(9):
        xt[i] = x[6 + i]
    for i in range(3):
        for j in range(3):
            s = 0.0
            for k in range(3):
                s += xt[3 * k + i] * xt[3 * k + j]
            xt[9 + 3 * i + j] = s          # (RᵀR)_ij
    for i in range(3):
        for j in range(3):
            s = 0.0
            for k in range(3):
                s += xt[3 * i + k] * xt[9 + 3 * k + j]
            x[6 + 3 * i + j] = 1.5 * xt[3 * i + j] - 0.5 * s
    impact = 0.0
    ground = x[2] <= 0.0
    if ground:
        if airborne:
            impact = max(-x[5], 0.0)
        x[2] = 0.0
        for i in range(3, 6):
            x[i] = 0.0
        for i in range(15, 18):
            x[i] = 0.0
        yaw = math.atan2(x[9], x[6])
        c, s = math.cos(yaw), math.sin(yaw)
        x[6], x[7], x[8] = c, -s, 0.0
        x[9], x[10], x[11] = s, c, 0.0
        x[12], x[13], x[14] = 0.0, 0.0, 1.0
    return ground, impact


@_jit
def derivative_rows(X: FloatArray, cmd: FloatArray, p: FloatArray, out: FloatArray) -> None:
    """Ẋ of eq. (9) for every row of ``X`` (N, 22) with rotor commands ``cmd`` (N, 4), into ``out``."""
    for n in range(X.shape[0]):
        _rhs(X[n], cmd[n], p, out[n])


@_jit
def step_rows(X: FloatArray, cmd: FloatArray, p: FloatArray, dt: float, acc: FloatArray,
              on_ground: BoolArray, impact: FloatArray) -> None:
    """``_step_row`` for every row of ``X`` (N, 22) in place; acc (N, 3), on_ground, impact (N,) out."""
    k1 = np.empty(22)
    ks = np.empty(22)
    xt = np.empty(22)
    v0 = np.empty(3)
    for n in range(X.shape[0]):
        x = X[n]
        for i in range(3):
            v0[i] = x[3 + i]
        on_ground[n], impact[n] = _step_row(x, cmd[n], p, dt, k1, ks, xt)
        for i in range(3):
            acc[n, i] = (x[3 + i] - v0[i]) / dt


@_inner
def _mix_row(f, m0, m1, m2, p, cmd):
    """Rotor commands for wrench (f, M) with PX4's priorities: thrust and roll/pitch, then yaw.

    Per rotor k, A⁻¹ (f, M) splits into a collective part f a_k0, a roll/pitch part
    u_k = M_x a_k1 + M_y a_k2 and a yaw part y_k = M_z a_k3. The roll/pitch parts are
    scaled down only when their spread exceeds the rotor range; the collective is then
    shifted (up or down) so that collective plus roll/pitch fits; last the largest fraction
    of the yaw part that fits is added. ``cmd`` (4,) N.
    """
    tmin, tmax = p[_TMIN], p[_TMAX]
    lo = math.inf
    hi = -math.inf
    for k in range(4):
        b = _AINV + 4 * k
        u = m0 * p[b + 1] + m1 * p[b + 2]
        cmd[k] = u
        lo = min(lo, u)
        hi = max(hi, u)
    span = hi - lo
    scale = (tmax - tmin) / span if span > tmax - tmin else 1.0
    lo = math.inf
    hi = -math.inf
    for k in range(4):
        u = f * p[_AINV + 4 * k] + scale * cmd[k]
        cmd[k] = u
        lo = min(lo, u)
        hi = max(hi, u)
    shift = 0.0
    if lo < tmin:
        shift = tmin - lo
    elif hi > tmax:
        shift = tmax - hi
    ky = 1.0
    for k in range(4):
        cmd[k] += shift
        y = m2 * p[_AINV + 4 * k + 3]
        if y > 0.0:
            ky = min(ky, (tmax - cmd[k]) / y)
        elif y < 0.0:
            ky = min(ky, (tmin - cmd[k]) / y)
    ky = max(ky, 0.0)
    for k in range(4):
        c = cmd[k] + ky * m2 * p[_AINV + 4 * k + 3]
        cmd[k] = min(max(c, tmin), tmax)


@_jit
def mix_rows(wrench: FloatArray, p: FloatArray, cmd: FloatArray) -> None:
    """Rotor commands ``cmd`` (N, 4) N for wrenches (N, 4) (f, M_flu), desaturated (``QuadDynamics.mix``)."""
    for n in range(wrench.shape[0]):
        w = wrench[n]
        _mix_row(w[0], w[1], w[2], w[3], p, cmd[n])


# ----------------------------------------------------------------------------- eq. (10)


@_inner
def _attitude_error(E, out):
    """e_R of ``GeometricController`` (tilt in body x, y; heading in body z) into out[22:25].

    ``E`` is RᵀR_d row-major: d = E e3 is the desired thrust axis and u = E e1 the desired
    forward axis, both in the current body frame. The tilt part is the shortest rotation Q
    taking e3 to d (angle α), the heading part the rotation ψ about d left after it
    (Qᵀ E = Rz(ψ)); each enters as 2 sin(angle/2), so neither vanishes at a half turn.
    """
    dx, dy, dz = E[2], E[5], E[8]
    ux, uy, uz = E[0], E[3], E[6]
    c2sq = 0.5 * (1.0 + dz)
    if c2sq > 1e-12:
        c2 = math.sqrt(c2sq)
        etx = dy / c2
        ety = -dx / c2
        # Qᵀ u with Qᵀ the rotation about w = d × e3 taking d to e3: c u + w × u + w (w·u)/(1 + c)
        wx, wy = dy, -dx
        wu = (wx * ux + wy * uy) / (1.0 + dz)
        z00 = ux * dz + wy * uz + wx * wu
        z10 = uy * dz - wx * uz + wy * wu
    else:
        # Thrust axis exactly reversed: every horizontal axis is a shortest tilt; roll about body x.
        etx = -2.0
        ety = 0.0
        z00 = ux
        z10 = -uy
    out[22] = etx
    out[23] = ety
    out[24] = -2.0 * math.sin(0.5 * math.atan2(z10, z00))


@_inner
def _moments(x, Wb, dWb, p, out):
    """Eq. (10)'s moment, into ``out[1:4]``: −k_R e_R − k_Ω (Ω − Ω_d) + Ω × JΩ − J (Ω × Ω_d − Ω̇_d).

    ``Wb``, ``dWb``: Ω_d and Ω̇_d in the body frame (RᵀR_d Ω_d, RᵀR_d Ω̇_d); e_R is ``out[22:25]``.
    """
    w0, w1, w2 = x[15], x[16], x[17]
    J0, J1, J2 = p[_J], p[_J + 1], p[_J + 2]
    # Ω × JΩ and Ω × (RᵀR_d Ω_d)
    g0 = w1 * J2 * w2 - w2 * J1 * w1
    g1 = w2 * J0 * w0 - w0 * J2 * w2
    g2 = w0 * J1 * w1 - w1 * J0 * w0
    q0 = w1 * Wb[2] - w2 * Wb[1]
    q1 = w2 * Wb[0] - w0 * Wb[2]
    q2 = w0 * Wb[1] - w1 * Wb[0]
    out[1] = -p[_KR] * out[22] - p[_KW] * (w0 - Wb[0]) + g0 - J0 * (q0 - dWb[0])
    out[2] = -p[_KR + 1] * out[23] - p[_KW + 1] * (w1 - Wb[1]) + g1 - J1 * (q1 - dWb[1])
    out[3] = -p[_KR + 2] * out[24] - p[_KW + 2] * (w2 - Wb[2]) + g2 - J2 * (q2 - dWb[2])


@_inner
def _control_row(pos, vel, acc, x, ref, p, out, sc):
    """Eq. (10) for one vehicle: state row ``x`` (R at 6:15, Ω at 15:18), reference row ``ref``.

    ``sc`` is scratch space (``_SCRATCH`` floats), so the loop allocates nothing.
    """
    m = p[_M]
    F = sc[0:3]
    dF = sc[3:6]
    ddF = sc[6:9]
    for i in range(3):
        ex = pos[i] - ref[i]
        ev = vel[i] - ref[3 + i]
        ea = acc[i] - ref[6 + i]
        evx, eax, eav = ev, ea, ea
        if math.isnan(ex):
            ex = 0.0
            evx = 0.0
            eax = 0.0
        if math.isnan(ev):
            # an acceleration-controlled axis (no position, no velocity): no velocity loop either
            ev = 0.0
            evx = 0.0
            eav = 0.0
        out[19 + i] = ex
        kx, kv, D = p[_KX + i], p[_KV + i], p[_D + i]
        F[i] = m * ref[6 + i] - kx * ex - kv * ev + D * vel[i]
        dF[i] = m * ref[9 + i] - kx * evx - kv * eav + D * acc[i]
        ddF[i] = m * ref[12 + i] - kx * eax
    F[2] += m * p[_G]
    fz = max(F[2], p[_FZ_MIN])
    fxy = math.hypot(F[0], F[1])
    fxy_max = p[_TAN_TILT] * fz
    limited = (fz != F[2]) or (fxy > fxy_max)
    if limited:
        scale = fxy_max / max(fxy, 1e-12) if fxy > fxy_max else 1.0
        F[0] *= scale
        F[1] *= scale
        F[2] = fz
        for i in range(3):
            dF[i] = 0.0
            ddF[i] = 0.0
    # b3 = F/‖F‖ and its two time derivatives
    n2 = F[0] * F[0] + F[1] * F[1] + F[2] * F[2]
    nrm = math.sqrt(n2)
    ndot = (F[0] * dF[0] + F[1] * dF[1] + F[2] * dF[2]) / nrm
    nddot = (dF[0] * dF[0] + dF[1] * dF[1] + dF[2] * dF[2]
             + F[0] * ddF[0] + F[1] * ddF[1] + F[2] * ddF[2] - ndot * ndot) / nrm
    inv = 1.0 / nrm
    b3 = sc[9:12]
    db3 = sc[12:15]
    ddb3 = sc[15:18]
    for i in range(3):
        b3[i] = F[i] * inv
        db3[i] = (dF[i] - b3[i] * ndot) * inv
        ddb3[i] = (ddF[i] - 2.0 * db3[i] * ndot - b3[i] * nddot) * inv
    c, s = math.cos(ref[15]), math.sin(ref[15])
    wy_, ay_ = ref[16], ref[17]
    # b2 = b3 × b1d / ‖·‖ with b1d = (c, s, 0); b1 = b2 × b3
    b2x, b2y, b2z = -b3[2] * s, b3[2] * c, b3[0] * s - b3[1] * c
    nb = math.sqrt(b2x * b2x + b2y * b2y + b2z * b2z)
    b2x /= nb
    b2y /= nb
    b2z /= nb
    b1x = b2y * b3[2] - b2z * b3[1]
    b1y = b2z * b3[0] - b2x * b3[2]
    b1z = b2x * b3[1] - b2y * b3[0]
    Rd = out[4:13]
    Rd[0], Rd[1], Rd[2] = b1x, b2x, b3[0]
    Rd[3], Rd[4], Rd[5] = b1y, b2y, b3[1]
    Rd[6], Rd[7], Rd[8] = b1z, b2z, b3[2]
    b1_db3 = b1x * db3[0] + b1y * db3[1] + b1z * db3[2]
    b2_db3 = b2x * db3[0] + b2y * db3[1] + b2z * db3[2]
    b1_ddb3 = b1x * ddb3[0] + b1y * ddb3[1] + b1z * ddb3[2]
    b2_ddb3 = b2x * ddb3[0] + b2y * ddb3[1] + b2z * ddb3[2]
    be1 = b1x * c + b1y * s
    be3 = b3[0] * c + b3[1] * s
    b2h = -b2x * s + b2y * c
    b1h = -b1x * s + b1y * c
    b3h = -b3[0] * s + b3[1] * c
    Wx = -b2_db3
    Wy = b1_db3
    Wz = (Wx * be3 + wy_ * b2h) / be1
    dWx = Wy * Wz - b2_ddb3
    dWy = b1_ddb3 - Wx * Wz
    db2_db1d = wy_ * (Wx * b3h - Wz * b1h)
    dWz = (Wx * Wy * be1 + (Wz * Wy + dWx) * be3 + 2.0 * db2_db1d + ay_ * b2h) / be1
    out[13], out[14], out[15] = Wx, Wy, Wz
    out[16], out[17], out[18] = dWx, dWy, dWz
    # RᵀR_d, e_R (``_attitude_error``), Ω_d and Ω̇_d in the body frame
    RtRd = sc[18:27]
    for i in range(3):
        for j in range(3):
            RtRd[3 * i + j] = (x[6 + i] * Rd[j] + x[9 + i] * Rd[3 + j] + x[12 + i] * Rd[6 + j])
    _attitude_error(RtRd, out)
    Wb = sc[27:30]
    dWb = sc[30:33]
    for i in range(3):
        Wb[i] = RtRd[3 * i] * Wx + RtRd[3 * i + 1] * Wy + RtRd[3 * i + 2] * Wz
        dWb[i] = RtRd[3 * i] * dWx + RtRd[3 * i + 1] * dWy + RtRd[3 * i + 2] * dWz
    _moments(x, Wb, dWb, p, out)
    out[0] = F[0] * x[8] + F[1] * x[11] + F[2] * x[14]
    out[25] = 1.0 if limited else 0.0


@_inner
def _attitude_row(x, ref, p, out, sc):
    """The attitude loop of eq. (10) alone, for one vehicle whose reference row is of kind 1 or 2.

    Kind 1 (attitude): R_d is the reference's q, e_R its tilt-first error (``_attitude_error``)
    and Ω_d (desired body frame) a feed-forward; kind 2 (body rates): R_d = R, so e_R = 0 and
    the rate loop tracks Ω_d. M = −k_R e_R − k_Ω (Ω − Rᵀ R_d Ω_d) + Ω × JΩ − J (Ω × Rᵀ R_d Ω_d)
    (Ω̇_d = 0); the thrust is the reference's collective thrust, along body z whatever the tilt,
    as PX4 flies its attitude setpoints. ``out`` as ``_control_row``'s (e_x 0, limited 0).
    """
    Rd = out[4:13]
    if ref[_KIND] == _KIND_ATTITUDE:
        w, qx, qy, qz = ref[_QD], ref[_QD + 1], ref[_QD + 2], ref[_QD + 3]
        n2 = w * w + qx * qx + qy * qy + qz * qz
        s2 = 2.0 / n2
        Rd[0] = 1.0 - s2 * (qy * qy + qz * qz)
        Rd[1] = s2 * (qx * qy - w * qz)
        Rd[2] = s2 * (qx * qz + w * qy)
        Rd[3] = s2 * (qx * qy + w * qz)
        Rd[4] = 1.0 - s2 * (qx * qx + qz * qz)
        Rd[5] = s2 * (qy * qz - w * qx)
        Rd[6] = s2 * (qx * qz - w * qy)
        Rd[7] = s2 * (qy * qz + w * qx)
        Rd[8] = 1.0 - s2 * (qx * qx + qy * qy)
    else:
        for i in range(9):
            Rd[i] = x[6 + i]
    RtRd = sc[18:27]
    for i in range(3):
        for j in range(3):
            RtRd[3 * i + j] = (x[6 + i] * Rd[j] + x[9 + i] * Rd[3 + j] + x[12 + i] * Rd[6 + j])
    if ref[_KIND] == _KIND_ATTITUDE:
        _attitude_error(RtRd, out)
    else:
        for i in range(3):
            out[22 + i] = 0.0
    Wb = sc[27:30]
    dWb = sc[30:33]
    for i in range(3):
        Wb[i] = RtRd[3 * i] * ref[_WD] + RtRd[3 * i + 1] * ref[_WD + 1] + RtRd[3 * i + 2] * ref[_WD + 2]
        dWb[i] = 0.0
        out[13 + i] = ref[_WD + i]
        out[16 + i] = 0.0
        out[19 + i] = 0.0
    _moments(x, Wb, dWb, p, out)
    out[0] = ref[_THRUST]
    out[25] = 0.0


@_jit
def control_rows(pos: FloatArray, vel: FloatArray, acc: FloatArray, X: FloatArray, ref: FloatArray,
                 p: FloatArray, out: FloatArray) -> None:
    """Eq. (10) for N vehicles: pos/vel/acc (N, 3), state rows X (N, 22), ref (N, 27) → out (N, 26)."""
    sc = np.empty(_SCRATCH)
    for n in range(X.shape[0]):
        _control_row(pos[n], vel[n], acc[n], X[n], ref[n], p, out[n], sc)


# ----------------------------------------------------------------------------- contacts


@_inner
def _obstacle_sdf(o, x, y, z):
    dx, dy, dz = x - o[1], y - o[2], z - o[3]
    kind = o[0]
    if kind == 2.0:
        return math.sqrt(dx * dx + dy * dy + dz * dz) - o[4]
    if kind == 1.0:
        q0 = math.hypot(dx, dy) - o[4]
        q1 = abs(dz) - o[5]
        a0, a1 = max(q0, 0.0), max(q1, 0.0)
        return math.sqrt(a0 * a0 + a1 * a1) + min(max(q0, q1), 0.0)
    q0, q1, q2 = abs(dx) - o[4], abs(dy) - o[5], abs(dz) - o[6]
    a0, a1, a2 = max(q0, 0.0), max(q1, 0.0), max(q2, 0.0)
    return math.sqrt(a0 * a0 + a1 * a1 + a2 * a2) + min(max(q0, max(q1, q2)), 0.0)


@_jit
def obstacle_distances(points: FloatArray, obstacles: FloatArray, out: FloatArray) -> None:
    """Signed distances (N, K) m from points (N, 3) ENU to obstacle rows (K, 7), into ``out``."""
    for n in range(points.shape[0]):
        for k in range(obstacles.shape[0]):
            out[n, k] = _obstacle_sdf(obstacles[k], points[n, 0], points[n, 1], points[n, 2])


# ----------------------------------------------------------------------------- lockstep


@_jit
def advance(X: FloatArray, acc: FloatArray, on_ground: BoolArray, cmd: FloatArray, armed: BoolArray,
            ref: FloatArray, p: FloatArray, k: int, n_steps: int, ctrl_every: int, batch_every: int,
            contact_every: int, h: float, pos_buf: FloatArray, obstacles: FloatArray, body_radius: float,
            ws: FloatArray, hysteresis: float, hard_landing: float, in_obstacle: BoolArray,
            deepest: FloatArray, outside: BoolArray, ev: FloatArray, eff: FloatArray) -> tuple[int, bool]:
    """Run up to ``n_steps`` lockstep physics steps of N vehicles in place, from step count ``k``.

    Each step: every ``ctrl_every`` steps eq. (10) (or its attitude loop alone, for a
    reference row of kind 1 or 2) and the mixer recompute ``cmd`` for armed rows (0 for
    disarmed), each rotor's command times its effectiveness ``eff`` (N, 4): 1 a healthy
    rotor, 0 a stopped one, in between one that makes only that share of the thrust it is
    commanded (the mixer does not know); one ``_step_row`` per vehicle; the position at the step end goes
    to ``pos_buf[(k - 1) % batch_every]``; every ``contact_every`` steps obstacle (with
    ``hysteresis`` m to leave) and geofence (``ws`` = min 0:3, max 3:6) contacts are checked.
    While a vehicle is in an obstacle contact, ``deepest[n]`` holds (deepest penetration so
    far, m; index of the obstacle it was in). Stops after the step that fills ``pos_buf``
    (a count batch closes) or that has an event: ``ev[n]`` = (impact speed if above
    ``hard_landing``, else 0; obstacle index of a new obstacle contact or -1; its depth, m;
    1 for a new geofence exit; obstacle index of the deepest point of a contact that ended
    (the body ``hysteresis`` clear) or -1; that deepest penetration, m). Returns (steps run,
    any event).
    """
    n = X.shape[0]
    k1 = np.empty(22)
    ks = np.empty(22)
    xt = np.empty(22)
    v0 = np.empty(3)
    co = np.empty(CTRL_OUT_DIM)
    sc = np.empty(_SCRATCH)
    n_obs = obstacles.shape[0]
    for s in range(n_steps):
        if k % ctrl_every == 0:
            for i in range(n):
                if armed[i]:
                    x = X[i]
                    if ref[i, _KIND] == _KIND_POSITION:
                        _control_row(x[0:3], x[3:6], acc[i], x, ref[i], p, co, sc)
                    else:
                        _attitude_row(x, ref[i], p, co, sc)
                    _mix_row(co[0], co[1], co[2], co[3], p, cmd[i])
                    for j in range(4):
                        cmd[i, j] *= eff[i, j]
                else:
                    for j in range(4):
                        cmd[i, j] = 0.0
        event = False
        for i in range(n):
            x = X[i]
            for j in range(3):
                v0[j] = x[3 + j]
            g, imp = _step_row(x, cmd[i], p, h, k1, ks, xt)
            on_ground[i] = g
            for j in range(3):
                acc[i, j] = (x[3 + j] - v0[j]) / h
            ev[i, 0] = 0.0
            ev[i, 1] = -1.0
            ev[i, 2] = 0.0
            ev[i, 3] = 0.0
            ev[i, 4] = -1.0
            ev[i, 5] = 0.0
            if imp > hard_landing:
                ev[i, 0] = imp
                event = True
        k += 1
        jb = (k - 1) % batch_every
        for i in range(n):
            for j in range(3):
                pos_buf[jb, i, j] = X[i, j]
        if k % contact_every == 0:
            for i in range(n):
                px, py, pz = X[i, 0], X[i, 1], X[i, 2]
                if n_obs > 0:
                    dmin = np.inf
                    jmin = 0
                    for o in range(n_obs):
                        d = _obstacle_sdf(obstacles[o], px, py, pz) - body_radius
                        if d < dmin:
                            dmin = d
                            jmin = o
                    if dmin < 0.0 and not in_obstacle[i]:
                        ev[i, 1] = jmin
                        ev[i, 2] = -dmin
                        deepest[i, 0] = -dmin
                        deepest[i, 1] = jmin
                        event = True
                    elif dmin < 0.0 and -dmin > deepest[i, 0]:
                        deepest[i, 0] = -dmin
                        deepest[i, 1] = jmin
                    inside = (dmin < 0.0) or (in_obstacle[i] and dmin < hysteresis)
                    if in_obstacle[i] and not inside:
                        ev[i, 4] = deepest[i, 1]
                        ev[i, 5] = deepest[i, 0]
                        event = True
                    in_obstacle[i] = inside
                out = (px < ws[0] - 1e-6 or px > ws[3] + 1e-6 or py < ws[1] - 1e-6 or py > ws[4] + 1e-6
                       or ((pz < ws[2] - 1e-6 or pz > ws[5] + 1e-6) and pz > 0.0))
                if out and not outside[i]:
                    ev[i, 3] = 1.0
                    event = True
                outside[i] = out
        if event or jb == batch_every - 1:
            return s + 1, event
    return n_steps, False


@_inner
def _has_inf(a):
    for v in a.flat:  # noqa: SIM110 (numba compiles no generator expressions)
        if math.isinf(v):
            return True
    return False


@_jit
def update_setpoints(ref: FloatArray, yaw_hold: BoolArray, given: BoolArray, rows: NDArray[np.int64],
                     X: FloatArray, pos: FloatArray, vel: FloatArray, acc: FloatArray, yaw: FloatArray,
                     yaw_rate: FloatArray, jerk: FloatArray, snap: FloatArray) -> int:
    """Write position-path setpoints of vehicles ``rows`` into ``ref`` (N, 27); the yaw acceleration is 0.

    The rules are ``LockstepSim.set_setpoints``'s (sitl_sim/lockstep.py). Inputs are (k, 3)
    / (k,) in row order. Returns -1, or the index (0 pos, 1 vel, 2 acc, 3 yaw, 4 yaw_rate,
    5 jerk, 6 snap) of the first input with an infinite value, in which case nothing is
    written.
    """
    if _has_inf(pos):
        return 0
    if _has_inf(vel):
        return 1
    if _has_inf(acc):
        return 2
    if _has_inf(yaw):
        return 3
    if _has_inf(yaw_rate):
        return 4
    if _has_inf(jerk):
        return 5
    if _has_inf(snap):
        return 6
    for r in range(rows.shape[0]):
        row = rows[r]
        rf = ref[row]
        y = yaw[r]
        hold = math.isnan(y)
        if hold:
            # latch the heading when holding starts, so a stream of NaN yaws holds one heading
            y = rf[15] if yaw_hold[row] else math.atan2(X[row, 9], X[row, 6])
        yaw_hold[row] = hold
        for i in range(3):
            rf[i] = pos[r, i]
            # NaN velocity, acceleration, jerk, snap: 0 (no feed-forward); but NaN position and
            # velocity with an acceleration: the axis is acceleration-controlled (NaN velocity)
            v, a, je, sn = vel[r, i], acc[r, i], jerk[r, i], snap[r, i]
            if math.isnan(v):
                v = math.nan if math.isnan(pos[r, i]) and not math.isnan(a) else 0.0
            rf[3 + i] = v
            rf[6 + i] = 0.0 if math.isnan(a) else a
            rf[9 + i] = 0.0 if math.isnan(je) else je
            rf[12 + i] = 0.0 if math.isnan(sn) else sn
        yr = yaw_rate[r]
        rf[15] = y
        rf[16] = 0.0 if math.isnan(yr) else yr
        rf[17] = 0.0
        rf[_KIND] = _KIND_POSITION
        given[row] = True
    return -1
