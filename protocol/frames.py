"""Frame conversions between the inside (ENU world, FLU body) and the wire (NED world, FRD body).

This module is the only place in radswarm where a NED or FRD quantity is turned
into ENU/FLU or back. Everything is SI (metres, m/s, m/s², radians).

Vectors are arrays of shape ``(3,)`` or ``(N, 3)`` (any leading shape works: the
last axis holds the components). Quaternions are scalar-first ``(w, x, y, z)``,
as MAVLink sends them in ATTITUDE_QUATERNION, and rotate body vectors into the
world frame: ``v_world = q ⊗ v_body ⊗ q*``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "EARTH_RADIUS_M",
    "attitude_ned_frd_to_enu_flu",
    "enu_to_ned",
    "enu_to_ned_xyz",
    "flu_to_frd",
    "frd_to_flu",
    "geodetic_to_ned",
    "ned_to_enu",
    "ned_to_enu_xyz",
    "ned_to_geodetic",
    "quat_conj",
    "quat_enu_flu_to_ned_frd",
    "quat_mul",
    "quat_ned_frd_to_enu_flu",
    "quat_normalize",
    "quat_rotate",
    "quat_to_euler",
    "quat_to_rotmat",
    "rotmat_to_quat",
    "wrap_pi",
    "yaw_enu_to_ned",
    "yaw_ned_to_enu",
    "yawrate_enu_to_ned",
    "yawrate_ned_to_enu",
]

EARTH_RADIUS_M = 6_371_000.0
"""Mean Earth radius used for the local tangent-plane projection (as PX4's map projection)."""

FloatArray = NDArray[np.float64]

# ENU <-> NED swaps x/y and flips z; the map is its own inverse and a proper
# rotation (pi about (1, 1, 0)/sqrt 2), which is why quaternions convert too.
_Q_NED_FROM_ENU = np.array([0.0, math.sqrt(0.5), math.sqrt(0.5), 0.0])
# FLU <-> FRD is pi about the body x axis.
_Q_FLU_FROM_FRD = np.array([0.0, 1.0, 0.0, 0.0])
# Both maps are signed permutations of the components; indexing with a constant
# permutation and multiplying by constant signs is what the 50 Hz per-vehicle
# telemetry and 100 Hz setpoints on each side of the wire can afford.
_ENU_NED_PERM = np.array([1, 0, 2])
_ENU_NED_SIGN = np.array([1.0, 1.0, -1.0])
_FLU_FRD_SIGN = np.array([1.0, -1.0, -1.0])


def _vec(v: ArrayLike) -> FloatArray:
    a = np.asarray(v, dtype=np.float64)
    if a.shape[-1:] != (3,):
        raise ValueError(f"expected vectors with 3 components on the last axis, got shape {a.shape}")
    return a


def enu_to_ned(v_enu: ArrayLike) -> FloatArray:
    """Position, velocity or acceleration from ENU world to NED world, shape (..., 3)."""
    return _vec(v_enu)[..., _ENU_NED_PERM] * _ENU_NED_SIGN


def ned_to_enu(v_ned: ArrayLike) -> FloatArray:
    """Position, velocity or acceleration from NED world to ENU world, shape (..., 3)."""
    return _vec(v_ned)[..., _ENU_NED_PERM] * _ENU_NED_SIGN


def ned_to_enu_xyz(x: float, y: float, z: float) -> tuple[float, float, float]:
    """One NED vector, given by its components, as an ENU tuple (m, m/s or m/s²).

    The per-message form of :func:`ned_to_enu`: a link converts every telemetry
    message of every vehicle, and building an array for three numbers costs more
    than the swap itself.
    """
    return float(y), float(x), -float(z)


def enu_to_ned_xyz(x: float, y: float, z: float) -> tuple[float, float, float]:
    """One ENU vector, given by its components, as an NED tuple (per setpoint: :func:`enu_to_ned`)."""
    return float(y), float(x), -float(z)


def flu_to_frd(v_flu: ArrayLike) -> FloatArray:
    """Body vector (e.g. angular velocity) from FLU to FRD, shape (..., 3)."""
    return _vec(v_flu) * _FLU_FRD_SIGN


def frd_to_flu(v_frd: ArrayLike) -> FloatArray:
    """Body vector (e.g. angular velocity) from FRD to FLU, shape (..., 3)."""
    return _vec(v_frd) * _FLU_FRD_SIGN


def _quat(q: ArrayLike) -> FloatArray:
    a = np.asarray(q, dtype=np.float64)
    if a.shape[-1:] != (4,):
        raise ValueError(f"expected quaternions (w, x, y, z) on the last axis, got shape {a.shape}")
    return a


def quat_mul(q: ArrayLike, r: ArrayLike) -> FloatArray:
    """Hamilton product ``q ⊗ r`` of scalar-first quaternions, shape (..., 4)."""
    a, b = _quat(q), _quat(r)
    w1, x1, y1, z1 = np.moveaxis(a, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def quat_conj(q: ArrayLike) -> FloatArray:
    """Conjugate (the inverse of a unit quaternion), shape (..., 4)."""
    a = _quat(q)
    return a * np.array([1.0, -1.0, -1.0, -1.0])


def quat_normalize(q: ArrayLike) -> FloatArray:
    """Unit quaternion with a non-negative scalar part (a canonical sign)."""
    a = _quat(q)
    n = np.sqrt((a * a).sum(axis=-1, keepdims=True))
    if not n.all():
        raise ValueError("cannot normalise a zero quaternion")
    return a * (np.where(a[..., :1] < 0.0, -1.0, 1.0) / n)


def quat_rotate(q: ArrayLike, v: ArrayLike) -> FloatArray:
    """Rotate body vectors ``v`` into the world frame by unit quaternion ``q``."""
    return np.einsum("...ij,...j->...i", quat_to_rotmat(q), _vec(v))


def quat_to_rotmat(q: ArrayLike) -> FloatArray:
    """Rotation matrix (body to world) of a unit quaternion, shape (..., 3, 3)."""
    a = _quat(q)
    w, x, y, z = np.moveaxis(a, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def rotmat_to_quat(R: ArrayLike) -> FloatArray:
    """Unit quaternion (w >= 0) of rotation matrices, shape (..., 3, 3) -> (..., 4).

    Uses the numerically stable branch selection of Shepperd's method.
    """
    m = np.asarray(R, dtype=np.float64)
    if m.shape[-2:] != (3, 3):
        raise ValueError(f"expected 3x3 matrices, got shape {m.shape}")
    flat = m.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for k, r in enumerate(flat):
        tr = r[0, 0] + r[1, 1] + r[2, 2]
        diag = (tr, r[0, 0], r[1, 1], r[2, 2])
        i = int(np.argmax(diag))
        if i == 0:
            s = 2.0 * math.sqrt(max(1.0 + tr, 0.0))
            out[k] = (0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s,
                      (r[1, 0] - r[0, 1]) / s)
        elif i == 1:
            s = 2.0 * math.sqrt(max(1.0 + r[0, 0] - r[1, 1] - r[2, 2], 0.0))
            out[k] = ((r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s,
                      (r[0, 2] + r[2, 0]) / s)
        elif i == 2:
            s = 2.0 * math.sqrt(max(1.0 + r[1, 1] - r[0, 0] - r[2, 2], 0.0))
            out[k] = ((r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s,
                      (r[1, 2] + r[2, 1]) / s)
        else:
            s = 2.0 * math.sqrt(max(1.0 + r[2, 2] - r[0, 0] - r[1, 1], 0.0))
            out[k] = ((r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s,
                      (r[1, 2] + r[2, 1]) / s, 0.25 * s)
    return quat_normalize(out).reshape((*m.shape[:-2], 4))


def _sandwich_matrix(a: FloatArray, b: FloatArray) -> FloatArray:
    """The 4x4 matrix of the linear map ``q -> a ⊗ q ⊗ b`` (its columns: the images of the basis)."""
    return np.stack([quat_mul(quat_mul(a, e), b) for e in np.eye(4)], axis=-1)


_M_ENU_FLU_TO_NED_FRD = _sandwich_matrix(_Q_NED_FROM_ENU, _Q_FLU_FROM_FRD)
_M_NED_FRD_TO_ENU_FLU = _sandwich_matrix(quat_conj(_Q_NED_FROM_ENU), quat_conj(_Q_FLU_FROM_FRD))


def quat_enu_flu_to_ned_frd(q_enu_flu: ArrayLike) -> FloatArray:
    """Attitude (FLU body -> ENU world) as the wire's (FRD body -> NED world), w >= 0."""
    return quat_normalize(_quat(q_enu_flu) @ _M_ENU_FLU_TO_NED_FRD.T)


def quat_ned_frd_to_enu_flu(q_ned_frd: ArrayLike) -> FloatArray:
    """Attitude from the wire's (FRD body -> NED world) to (FLU body -> ENU world), w >= 0."""
    return quat_normalize(_quat(q_ned_frd) @ _M_NED_FRD_TO_ENU_FLU.T)


_ROWS_NED_FRD_TO_ENU_FLU = tuple(tuple(float(c) for c in row) for row in _M_NED_FRD_TO_ENU_FLU)


def attitude_ned_frd_to_enu_flu(w: float, x: float, y: float, z: float,
                                ) -> tuple[tuple[float, float, float, float], float]:
    """One wire attitude quaternion, by components, as (FLU body -> ENU world), w >= 0, and its yaw.

    The per-message form of :func:`quat_ned_frd_to_enu_flu` followed by the yaw of
    :func:`quat_to_euler` (rad, ENU: from east, counter-clockwise): a link converts every
    ATTITUDE_QUATERNION of every vehicle, and arrays for four numbers cost ten times the
    arithmetic.

    Raises
    ------
    ValueError
        For a zero (or non-finite) quaternion.
    """
    q = [r0 * w + r1 * x + r2 * y + r3 * z for r0, r1, r2, r3 in _ROWS_NED_FRD_TO_ENU_FLU]
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if not (n > 0.0 and math.isfinite(n)):
        raise ValueError(f"cannot use the attitude quaternion {(w, x, y, z)}")
    f = (-1.0 if q[0] < 0.0 else 1.0) / n
    qw, qx, qy, qz = q[0] * f, q[1] * f, q[2] * f, q[3] * f
    return (qw, qx, qy, qz), math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))


def quat_to_euler(q: ArrayLike) -> FloatArray:
    """Roll, pitch, yaw (intrinsic Z-Y-X) of a unit quaternion, shape (..., 3), radians.

    Applied to an NED/FRD quaternion this gives the angles of MAVLink's ATTITUDE.
    """
    a = _quat(q)
    w, x, y, z = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def wrap_pi(angle: ArrayLike) -> FloatArray | float:
    """Wrap angles to [-pi, pi)."""
    if isinstance(angle, float | int):
        return (float(angle) + math.pi) % (2 * math.pi) - math.pi
    a = np.asarray(angle, dtype=np.float64)
    w = (a + math.pi) % (2 * math.pi) - math.pi
    return float(w) if w.ndim == 0 else w


def yaw_enu_to_ned(yaw_enu: ArrayLike) -> FloatArray | float:
    """Heading from ENU (from east, counter-clockwise) to NED (from north, clockwise), rad."""
    if isinstance(yaw_enu, float | int):
        return wrap_pi(math.pi / 2 - yaw_enu)
    return wrap_pi(math.pi / 2 - np.asarray(yaw_enu, dtype=np.float64))


def yaw_ned_to_enu(yaw_ned: ArrayLike) -> FloatArray | float:
    """Heading from NED (from north, clockwise) to ENU (from east, counter-clockwise), rad."""
    if isinstance(yaw_ned, float | int):
        return wrap_pi(math.pi / 2 - yaw_ned)
    return wrap_pi(math.pi / 2 - np.asarray(yaw_ned, dtype=np.float64))


def yawrate_enu_to_ned(rate_enu: ArrayLike) -> FloatArray | float:
    """Yaw rate about ENU up to yaw rate about NED down, rad/s."""
    if isinstance(rate_enu, float | int):
        return -float(rate_enu)
    r = -np.asarray(rate_enu, dtype=np.float64)
    return float(r) if r.ndim == 0 else r


def yawrate_ned_to_enu(rate_ned: ArrayLike) -> FloatArray | float:
    """Yaw rate about NED down to yaw rate about ENU up, rad/s."""
    if isinstance(rate_ned, float | int):
        return -float(rate_ned)
    r = -np.asarray(rate_ned, dtype=np.float64)
    return float(r) if r.ndim == 0 else r


def ned_to_geodetic(
    pos_ned: ArrayLike, lat0_deg: float, lon0_deg: float, alt0_m: float
) -> FloatArray:
    """Local NED position about an origin to (lat deg, lon deg, alt m AMSL), shape (..., 3).

    Azimuthal equidistant projection on a sphere, the projection PX4 uses for its
    local frame, so GLOBAL_POSITION_INT agrees with a PX4 vehicle's.
    """
    p = _vec(pos_ned)
    lat0, lon0 = math.radians(lat0_deg), math.radians(lon0_deg)
    x = p[..., 0] / EARTH_RADIUS_M
    y = p[..., 1] / EARTH_RADIUS_M
    c = np.sqrt(x * x + y * y)
    sin_c, cos_c = np.sin(c), np.cos(c)
    with np.errstate(invalid="ignore", divide="ignore"):
        lat = np.where(
            c > 0,
            np.arcsin(cos_c * math.sin(lat0) + x * sin_c * math.cos(lat0) / np.where(c > 0, c, 1)),
            lat0,
        )
        lon = np.where(
            c > 0,
            lon0
            + np.arctan2(
                y * sin_c,
                c * math.cos(lat0) * cos_c - x * math.sin(lat0) * sin_c,
            ),
            lon0,
        )
    return np.stack([np.degrees(lat), np.degrees(lon), alt0_m - p[..., 2]], axis=-1)


def geodetic_to_ned(
    lla: ArrayLike, lat0_deg: float, lon0_deg: float, alt0_m: float
) -> FloatArray:
    """(lat deg, lon deg, alt m AMSL) to local NED about an origin; inverse of ``ned_to_geodetic``."""
    g = _vec(lla)
    lat0, lon0 = math.radians(lat0_deg), math.radians(lon0_deg)
    lat, lon = np.radians(g[..., 0]), np.radians(g[..., 1])
    cos_dlon = np.cos(lon - lon0)
    arg = np.clip(math.sin(lat0) * np.sin(lat) + math.cos(lat0) * np.cos(lat) * cos_dlon, -1, 1)
    c = np.arccos(arg)
    k = np.where(c > 0, c / np.where(np.sin(c) > 0, np.sin(c), 1.0), 1.0)
    north = k * (math.cos(lat0) * np.sin(lat) - math.sin(lat0) * np.cos(lat) * cos_dlon)
    east = k * np.cos(lat) * np.sin(lon - lon0)
    return np.stack(
        [north * EARTH_RADIUS_M, east * EARTH_RADIUS_M, alt0_m - g[..., 2]], axis=-1
    )
