"""Rotation conversions, 6D, poses and validation: hand-computed cases, scipy parity, round-trip properties."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from lap.language_action import geometry as geo

ORDERS = [a + b + c for a in "xyz" for b in "xyz" for c in "xyz" if a != b and b != c]
ALL_ORDERS = ORDERS + [o.upper() for o in ORDERS]

_quat_components = arrays(np.float64, 4, elements=st.floats(-1, 1, allow_nan=False))
unit_quats = _quat_components.filter(lambda q: np.linalg.norm(q) > 0.1).map(lambda q: q / np.linalg.norm(q))
rotations = unit_quats.map(geo.quat_to_matrix)


def _rz(deg: float) -> np.ndarray:
    c, s = np.cos(np.deg2rad(deg)), np.sin(np.deg2rad(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


# -- hand-computed -----------------------------------------------------------------------------------


def test_canonical_xyz_is_rz_ry_rx():
    roll, pitch, yaw = 0.3, -0.2, 1.1
    R = geo.euler_to_matrix(np.array([roll, pitch, yaw]), "xyz")
    expected = (
        geo.euler_to_matrix(np.array([0, 0, yaw]))
        @ geo.euler_to_matrix(np.array([0, pitch, 0]))
        @ geo.euler_to_matrix(np.array([roll, 0, 0]))
    )
    np.testing.assert_allclose(R, expected, atol=1e-15)
    np.testing.assert_allclose(geo.euler_to_matrix(np.array([0, 0, np.pi / 2])), _rz(90), atol=1e-15)
    # +90 degrees of yaw maps the base x axis onto +y (left).
    np.testing.assert_allclose(_rz(90) @ [1, 0, 0], [0, 1, 0], atol=1e-15)


def test_quaternion_hand_cases_and_layouts():
    s = np.sqrt(0.5)
    q_xyzw = np.array([0, 0, s, s])  # 90 degrees about z
    np.testing.assert_allclose(geo.quat_to_matrix(q_xyzw), _rz(90), atol=1e-15)
    np.testing.assert_allclose(geo.quat_to_matrix(np.array([s, 0, 0, s]), layout="wxyz"), _rz(90), atol=1e-15)
    np.testing.assert_allclose(geo.matrix_to_quat(_rz(90), layout="wxyz"), [s, 0, 0, s], atol=1e-15)
    # Canonical sign: w >= 0, and for 180 degrees (w = 0) the first nonzero vector component is positive.
    np.testing.assert_allclose(geo.matrix_to_quat(geo.quat_to_matrix(-q_xyzw)), q_xyzw, atol=1e-15)
    np.testing.assert_allclose(geo.matrix_to_quat(np.diag([-1.0, 1, -1])), [0, 1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(geo.matrix_to_quat(np.diag([-1.0, -1, 1])), [0, 0, 1, 0], atol=1e-15)


def test_axis_angle_near_zero_and_pi():
    for angle in (0.0, 1e-12, 1e-6, 1e-3):
        v = np.array([angle, 0, 0])
        np.testing.assert_allclose(geo.axis_angle_to_matrix(v), Rotation.from_rotvec(v).as_matrix(), atol=1e-15)
        np.testing.assert_allclose(geo.matrix_to_axis_angle(geo.axis_angle_to_matrix(v)), v, atol=1e-15)
    axis = np.array([1.0, 2.0, -2.0]) / 3.0
    for angle in (np.pi, np.pi - 1e-9, np.pi - 1e-5):
        R = geo.axis_angle_to_matrix(axis * angle)
        v = geo.matrix_to_axis_angle(R)
        assert np.linalg.norm(v) == pytest.approx(angle, abs=1e-12)
        np.testing.assert_allclose(geo.axis_angle_to_matrix(v), R, atol=1e-12)


def test_180_degree_rotations_round_trip():
    for R in (np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1]), geo.FLIP_X):
        np.testing.assert_allclose(geo.quat_to_matrix(geo.matrix_to_quat(R)), R, atol=1e-15)
        np.testing.assert_allclose(geo.axis_angle_to_matrix(geo.matrix_to_axis_angle(R)), R, atol=1e-15)
        np.testing.assert_allclose(geo.euler_to_matrix(geo.matrix_to_euler(R)), R, atol=1e-15)
    np.testing.assert_allclose(geo.matrix_to_euler(geo.FLIP_X), [np.pi, 0, 0], atol=1e-15)
    np.testing.assert_allclose(geo.matrix_to_axis_angle(geo.FLIP_X), [np.pi, 0, 0], atol=1e-15)


@pytest.mark.parametrize("pitch", [np.pi / 2, -np.pi / 2])
def test_gimbal_lock_is_deterministic(pitch):
    # At pitch +-90 degrees only roll -+ yaw is defined: yaw is set to 0 and roll carries the rest.
    R = geo.euler_to_matrix(np.array([0.4, pitch, 0.3]))
    angles = geo.matrix_to_euler(R)
    assert angles[2] == 0.0
    assert angles[1] == pytest.approx(pitch, abs=1e-12)
    expected_roll = 0.4 - 0.3 if pitch > 0 else 0.4 + 0.3
    assert angles[0] == pytest.approx(expected_roll, abs=1e-12)
    np.testing.assert_allclose(geo.euler_to_matrix(angles), R, atol=1e-15)


@pytest.mark.parametrize("order", ALL_ORDERS)
def test_gimbal_lock_every_order(order):
    middle = [np.pi / 2, -np.pi / 2] if order[0].lower() != order[2].lower() else [0.0, np.pi]
    for b in middle:
        R = geo.euler_to_matrix(np.array([0.7, b, -0.2]), order)
        angles = geo.matrix_to_euler(R, order)
        assert angles[2] == 0.0
        np.testing.assert_allclose(geo.euler_to_matrix(angles, order), R, atol=1e-14)


def test_rot6d_layout_is_first_two_columns():
    R = geo.euler_to_matrix(np.array([0.1, 0.2, 0.3]))
    np.testing.assert_array_equal(geo.matrix_to_rot6d(R), [*R[:, 0], *R[:, 1]])
    # Gram-Schmidt: a non-orthogonal, unnormalized pair decodes to the nearest frame with column 1 kept.
    np.testing.assert_allclose(geo.rot6d_to_matrix(np.array([2.0, 0, 0, 1.0, 3.0, 0])), np.eye(3), atol=1e-15)
    s = geo.state10(np.array([1.0, 2, 3]), R, np.array(0.5))
    assert s.shape == (10,) and s[-1] == 0.5
    np.testing.assert_array_equal(s[3:9], geo.matrix_to_rot6d(R))


def test_poses():
    R = geo.euler_to_matrix(np.array([0.3, -0.1, 0.8]))
    T0 = geo.make_pose(np.array([1.0, 2, 3]), R)
    T1 = geo.make_pose(np.array([0.5, -1, 2]), _rz(30))
    pos, rot = geo.split_pose(T0)
    np.testing.assert_array_equal(pos, [1, 2, 3])
    np.testing.assert_array_equal(rot, R)
    np.testing.assert_allclose(T0 @ geo.relative_pose(T0, T1), T1, atol=1e-14)
    np.testing.assert_allclose(geo.relative_pose(T0, T0), np.eye(4), atol=1e-14)
    assert geo.make_pose(np.zeros((5, 3)), np.eye(3)).shape == (5, 4, 4)


# -- validation ----------------------------------------------------------------------------------------


def test_validation_names_bad_element():
    x = np.zeros((3, 4))
    x[2, 1] = np.nan
    with pytest.raises(ValueError, match=r"ee_quat\[2, 1\]: expected a finite number"):
        geo.validate_finite(x, name="ee_quat")
    q = np.tile([0, 0, 0, 1.0], (4, 1))
    q[3] = [0, 0, 0, 2.0]
    with pytest.raises(ValueError, match=r"quaternion \(xyzw\)\[3\]: expected a unit quaternion.*got \|q\| = 2"):
        geo.quat_to_matrix(q)
    geo.validate_quaternion(np.array([0, 0, 0, 1.0005]))  # within the default 1e-3
    R = np.tile(np.eye(3), (3, 1, 1))
    R[1, 0, 0] = 1.1
    with pytest.raises(ValueError, match=r"ee_rot\[1\]: expected a rotation matrix"):
        geo.validate_rotation(R, name="ee_rot")
    with pytest.raises(ValueError, match=r"det = -1"):
        geo.validate_rotation(np.diag([1.0, 1, -1]))
    with pytest.raises(ValueError, match=r"expected shape \[\.\.\., 3, 3\], got \[4, 4\]"):
        geo.validate_rotation(np.eye(4))
    with pytest.raises(ValueError, match="zero or parallel"):
        geo.rot6d_to_matrix(np.array([1.0, 0, 0, 2.0, 0, 0]))
    with pytest.raises(ValueError, match="euler order"):
        geo.euler_to_matrix(np.zeros(3), "xYz")
    with pytest.raises(ValueError, match="layout"):
        geo.matrix_to_quat(np.eye(3), layout="wxzy")


# -- parity with scipy over every order, batched -------------------------------------------------------


@pytest.mark.parametrize("order", ALL_ORDERS)
def test_euler_matches_scipy(order):
    angles = np.random.default_rng(0).uniform(-np.pi, np.pi, (500, 3))
    R = geo.euler_to_matrix(angles, order)
    np.testing.assert_allclose(R, Rotation.from_euler(order, angles).as_matrix(), atol=1e-14)
    ours = geo.matrix_to_euler(R, order)
    np.testing.assert_allclose(geo.euler_to_matrix(ours, order), R, atol=1e-13)
    np.testing.assert_allclose(ours, Rotation.from_matrix(R).as_euler(order), atol=1e-9)


def test_batched_shapes_any_leading_axes():
    angles = np.random.default_rng(1).uniform(-1, 1, (2, 3, 5, 3))
    R = geo.euler_to_matrix(angles)
    assert R.shape == (2, 3, 5, 3, 3)
    assert geo.matrix_to_quat(R).shape == (2, 3, 5, 4)
    assert geo.matrix_to_axis_angle(R).shape == (2, 3, 5, 3)
    assert geo.rot6d_to_matrix(geo.matrix_to_rot6d(R)).shape == R.shape
    np.testing.assert_allclose(geo.matrix_to_euler(R), angles, atol=1e-14)


# -- round-trip properties to 1e-9 ---------------------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(R=rotations, layout=st.sampled_from(["xyzw", "wxyz"]))
def test_quaternion_round_trip(R, layout):
    q = geo.matrix_to_quat(R, layout)
    np.testing.assert_allclose(geo.quat_to_matrix(q, layout), R, atol=1e-9)
    np.testing.assert_allclose(geo.matrix_to_quat(geo.quat_to_matrix(q, layout), layout), q, atol=1e-9)
    assert q[3 if layout == "xyzw" else 0] >= 0


@settings(max_examples=200, deadline=None)
@given(R=rotations)
def test_axis_angle_and_6d_round_trip(R):
    v = geo.matrix_to_axis_angle(R)
    assert np.linalg.norm(v) <= np.pi + 1e-12
    np.testing.assert_allclose(geo.axis_angle_to_matrix(v), R, atol=1e-9)
    np.testing.assert_allclose(geo.rot6d_to_matrix(geo.matrix_to_rot6d(R)), R, atol=1e-9)
    geo.validate_rotation(R, atol=1e-9)


@settings(max_examples=300, deadline=None)
@given(R=rotations, order=st.sampled_from(ALL_ORDERS))
def test_euler_round_trip(R, order):
    angles = geo.matrix_to_euler(R, order)
    # Within ~1e-8 rad of gimbal lock the middle angle comes from asin/acos of a value near +-1, whose precision
    # is sqrt(machine epsilon) ~ 1.5e-8: the matrix is then rebuilt to ~1e-9, not 1e-12 (hypothesis found one).
    np.testing.assert_allclose(geo.euler_to_matrix(angles, order), R, atol=2e-8)
    np.testing.assert_allclose(geo.matrix_to_euler(geo.euler_to_matrix(angles, order), order), angles, atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(
    angles=arrays(np.float64, 3, elements=st.floats(-3.1, 3.1)),
    order=st.sampled_from(ALL_ORDERS),
)
def test_euler_angles_round_trip_away_from_lock(angles, order):
    proper = order[0].lower() == order[2].lower()
    b = angles[1]
    if proper:
        angles = np.array([angles[0], abs(b) if 0.01 < abs(b) < np.pi - 0.01 else 1.0, angles[2]])
    else:
        angles = np.array([angles[0], b / 2 if abs(b / 2) < np.pi / 2 - 0.01 else 0.3, angles[2]])
    np.testing.assert_allclose(geo.matrix_to_euler(geo.euler_to_matrix(angles, order), order), angles, atol=1e-9)
