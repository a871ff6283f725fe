"""ENU/FLU <-> NED/FRD conversions (protocol/frames.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from protocol.frames import (
    attitude_ned_frd_to_enu_flu,
    enu_to_ned,
    enu_to_ned_xyz,
    flu_to_frd,
    frd_to_flu,
    geodetic_to_ned,
    ned_to_enu,
    ned_to_enu_xyz,
    ned_to_geodetic,
    quat_enu_flu_to_ned_frd,
    quat_mul,
    quat_ned_frd_to_enu_flu,
    quat_normalize,
    quat_rotate,
    quat_to_euler,
    quat_to_rotmat,
    rotmat_to_quat,
    wrap_pi,
    yaw_enu_to_ned,
    yaw_ned_to_enu,
    yawrate_enu_to_ned,
    yawrate_ned_to_enu,
)

finite = st.floats(-1e4, 1e4, allow_nan=False, allow_infinity=False)
vec3 = arrays(np.float64, 3, elements=finite)
vecs = st.integers(1, 8).flatmap(lambda n: arrays(np.float64, (n, 3), elements=finite))
unit = st.floats(-1, 1, allow_nan=False)
quats = arrays(np.float64, 4, elements=unit).filter(lambda q: np.linalg.norm(q) > 0.1).map(quat_normalize)


def same_rotation(q1: np.ndarray, q2: np.ndarray, tol: float = 1e-9) -> bool:
    return bool(abs(abs(float(np.dot(q1, q2))) - 1.0) < tol)


@given(vec3)
def test_enu_ned_round_trip_single(v: np.ndarray) -> None:
    assert np.array_equal(ned_to_enu(enu_to_ned(v)), v)
    assert np.array_equal(enu_to_ned(ned_to_enu(v)), v)


@given(vecs)
def test_enu_ned_round_trip_batch(v: np.ndarray) -> None:
    out = enu_to_ned(v)
    assert out.shape == v.shape
    assert np.array_equal(ned_to_enu(out), v)
    for row_in, row_out in zip(v, out, strict=True):
        assert np.array_equal(enu_to_ned(row_in), row_out)


@given(vecs)
def test_flu_frd_round_trip(v: np.ndarray) -> None:
    assert np.array_equal(frd_to_flu(flu_to_frd(v)), v)


def test_known_axes() -> None:
    assert enu_to_ned([1.0, 0.0, 0.0]).tolist() == [0.0, 1.0, 0.0]  # east
    assert enu_to_ned([0.0, 1.0, 0.0]).tolist() == [1.0, 0.0, 0.0]  # north
    assert enu_to_ned([0.0, 0.0, 2.0]).tolist() == [0.0, 0.0, -2.0]  # up is -down
    assert flu_to_frd([0.0, 1.0, 1.0]).tolist() == [0.0, -1.0, -1.0]


def test_wrong_shape_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="3 components"):
        enu_to_ned([1.0, 2.0])
    with pytest.raises(ValueError, match="quaternions"):
        quat_enu_flu_to_ned_frd([1.0, 0.0, 0.0])


@given(quats, vec3)
def test_rotation_in_enu_flu_equals_converted_rotation_in_ned_frd(q: np.ndarray, v_flu: np.ndarray) -> None:
    world_enu = quat_rotate(q, v_flu)
    q_ned = quat_enu_flu_to_ned_frd(q)
    world_ned = quat_rotate(q_ned, flu_to_frd(v_flu))
    np.testing.assert_allclose(enu_to_ned(world_enu), world_ned, atol=1e-7 * (1 + np.abs(v_flu).max()))


@given(quats)
def test_quaternion_round_trip(q: np.ndarray) -> None:
    back = quat_ned_frd_to_enu_flu(quat_enu_flu_to_ned_frd(q))
    assert same_rotation(back, q)
    assert back[0] >= 0.0


@given(quats)
def test_rotmat_quat_round_trip(q: np.ndarray) -> None:
    R = quat_to_rotmat(q)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert same_rotation(rotmat_to_quat(R), q)


def test_batched_quaternions() -> None:
    rng = np.random.default_rng(7)
    q = quat_normalize(rng.normal(size=(5, 4)))
    out = quat_enu_flu_to_ned_frd(q)
    assert out.shape == (5, 4)
    for i in range(5):
        assert same_rotation(out[i], quat_enu_flu_to_ned_frd(q[i]))
    assert rotmat_to_quat(quat_to_rotmat(q)).shape == (5, 4)


@given(st.floats(-math.pi, math.pi, allow_nan=False))
def test_yaw_conversion_matches_quaternion_conversion(yaw_enu: float) -> None:
    q_enu = np.array([math.cos(yaw_enu / 2), 0.0, 0.0, math.sin(yaw_enu / 2)])
    roll, pitch, yaw_ned = quat_to_euler(quat_enu_flu_to_ned_frd(q_enu))
    assert abs(roll) < 1e-9 and abs(pitch) < 1e-9
    assert abs(wrap_pi(yaw_ned - yaw_enu_to_ned(yaw_enu))) < 1e-9
    assert abs(wrap_pi(yaw_ned_to_enu(yaw_enu_to_ned(yaw_enu)) - yaw_enu)) < 1e-12


def test_yaw_known_values() -> None:
    # Nose east: ENU yaw 0, NED heading 90 degrees.
    assert yaw_enu_to_ned(0.0) == pytest.approx(math.pi / 2)
    # Nose north: ENU yaw 90 degrees, NED heading 0.
    assert yaw_enu_to_ned(math.pi / 2) == pytest.approx(0.0)
    assert yawrate_enu_to_ned(0.3) == -0.3
    assert yawrate_ned_to_enu(-0.3) == 0.3


@settings(max_examples=50)
@given(arrays(np.float64, 3, elements=st.floats(-5000, 5000, allow_nan=False)))
def test_geodetic_round_trip(pos_ned: np.ndarray) -> None:
    lla = ned_to_geodetic(pos_ned, 47.397742, 8.545594, 488.0)
    np.testing.assert_allclose(geodetic_to_ned(lla, 47.397742, 8.545594, 488.0), pos_ned, atol=1e-6)


def test_geodetic_known_offset() -> None:
    lat, lon, alt = ned_to_geodetic([111.19492664455873, 0.0, -10.0], 0.0, 0.0, 100.0)
    assert lat == pytest.approx(0.001, abs=1e-9)
    assert lon == pytest.approx(0.0, abs=1e-12)
    assert alt == pytest.approx(110.0)
    assert ned_to_geodetic([0.0, 0.0, 0.0], 10.0, 20.0, 0.0).tolist() == [10.0, 20.0, 0.0]


def test_quat_mul_identity_and_inverse() -> None:
    q = quat_normalize([0.3, -0.2, 0.9, 0.1])
    ident = np.array([1.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(quat_mul(q, ident), q)
    np.testing.assert_allclose(quat_mul(q, q * [1, -1, -1, -1]), ident, atol=1e-15)


@given(vec3)
def test_per_message_vector_forms_match_the_array_forms(v: np.ndarray) -> None:
    assert ned_to_enu_xyz(*v) == tuple(ned_to_enu(v).tolist())
    assert enu_to_ned_xyz(*v) == tuple(enu_to_ned(v).tolist())
    assert all(type(c) is float for c in ned_to_enu_xyz(*v))


@given(arrays(np.float64, 4, elements=unit).filter(lambda q: np.linalg.norm(q) > 0.1))
def test_per_message_attitude_matches_the_array_forms(q_ned_frd: np.ndarray) -> None:
    q, yaw = attitude_ned_frd_to_enu_flu(*q_ned_frd)
    expected = quat_ned_frd_to_enu_flu(q_ned_frd)
    np.testing.assert_allclose(q, expected, atol=1e-12)
    assert wrap_pi(yaw - quat_to_euler(expected)[2]) == pytest.approx(0.0, abs=1e-12)


def test_per_message_attitude_refuses_a_zero_quaternion() -> None:
    with pytest.raises(ValueError, match="attitude quaternion"):
        attitude_ned_frd_to_enu_flu(0.0, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="attitude quaternion"):
        attitude_ned_frd_to_enu_flu(math.nan, 0.0, 0.0, 1.0)


@pytest.mark.parametrize("angle", [0.0, 3.5, -3.5, 7.0, math.pi, -math.pi, 100.0])
def test_scalar_angles_take_the_array_path_s_values(angle: float) -> None:
    assert wrap_pi(angle) == pytest.approx(float(wrap_pi(np.array([angle]))[0]), abs=1e-12)
    assert yaw_enu_to_ned(angle) == pytest.approx(float(yaw_enu_to_ned(np.array([angle]))[0]), abs=1e-12)
    assert yaw_ned_to_enu(angle) == pytest.approx(float(yaw_ned_to_enu(np.array([angle]))[0]), abs=1e-12)
    assert yawrate_enu_to_ned(angle) == -angle and yawrate_ned_to_enu(angle) == -angle
