"""The experts' rotation maths (``mapvla.experts.geometry``) against brute-force references: quaternion <->
matrix <-> rotation vector round trips, the error a P-controller commands, and the pointing-down frames both
gripper frames are described with."""

from __future__ import annotations

import numpy as np
from hypothesis import example, given, settings
from hypothesis import strategies as st

from mapvla.experts.geometry import (
    TOP_DOWN,
    down_frame,
    heading,
    mat_to_quat,
    pointing,
    quat_to_mat,
    rot_axis,
    rot_z,
    rotation_error,
    rotvec_of,
    rotvec_to_mat,
    wrap,
)

unit = st.floats(-1.0, 1.0, allow_nan=False)
angle = st.floats(-np.pi, np.pi, allow_nan=False)
tilt = st.floats(-1.4, 1.4, allow_nan=False)
quats = st.tuples(unit, unit, unit, unit).filter(lambda q: np.linalg.norm(q) > 0.1)
# rotation vectors with angles short of a half turn (where the vector is unique)
rotvecs = (
    st.tuples(unit, unit, unit)
    .filter(lambda v: np.linalg.norm(v) > 1e-3)
    .map(lambda v: np.asarray(v) / np.linalg.norm(v))
)


def hamilton(p, q):
    """Quaternion product of ``(x, y, z, w)`` quaternions."""
    (x1, y1, z1, w1), (x2, y2, z2, w2) = p, q
    return np.array(
        [
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        ]
    )


def rotate_by_quat(q, v):
    """Brute-force reference: ``q v q*`` with the vector as a pure quaternion."""
    q = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    conj = q * [-1, -1, -1, 1]
    return hamilton(hamilton(q, [*v, 0.0]), conj)[:3]


def expm_skew(v, terms=40):
    """Brute-force reference: the matrix exponential of the skew matrix of ``v`` by its Taylor series."""
    k = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    out, term = np.eye(3), np.eye(3)
    for n in range(1, terms):
        term = term @ k / n
        out = out + term
    return out


# --------------------------------------------------------------------------- quaternions


@settings(max_examples=100, deadline=None)
@given(quats)
def test_quat_to_mat_rotates_like_the_quaternion_product(q):
    r = quat_to_mat(q)
    for i, e in enumerate(np.eye(3)):
        assert np.allclose(r[:, i], rotate_by_quat(q, e), atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(quats)
def test_mat_to_quat_inverts_quat_to_mat_up_to_sign(q):
    q = np.asarray(q) / np.linalg.norm(q)
    back = mat_to_quat(quat_to_mat(q))
    assert np.isclose(np.linalg.norm(back), 1.0) and back[3] >= 0
    assert np.allclose(back, q, atol=1e-9) or np.allclose(back, -q, atol=1e-9)


def test_quat_to_mat_known_rotations():
    assert np.allclose(quat_to_mat([0, 0, 0, 1]), np.eye(3))
    assert np.allclose(quat_to_mat([1, 0, 0, 0]), TOP_DOWN)  # the robot's start orientation (about)
    s = np.sqrt(0.5)
    assert np.allclose(quat_to_mat([0, 0, s, s]), rot_z(np.pi / 2))
    assert np.allclose(quat_to_mat([0, 0, 2 * s, 2 * s]), rot_z(np.pi / 2))  # any norm


# --------------------------------------------------------------------------- rotation vectors


@settings(max_examples=100, deadline=None)
@given(rotvecs, st.floats(0.0, np.pi - 1e-3))
def test_rotvec_to_mat_is_the_exponential_of_the_skew_matrix(axis, theta):
    v = axis * theta
    assert np.allclose(rotvec_to_mat(v), expm_skew(v), atol=1e-10)
    assert np.allclose(rot_axis(axis * 7.0, theta), expm_skew(v), atol=1e-10)  # the axis' length is ignored


@settings(max_examples=100, deadline=None)
@given(rotvecs, st.floats(0.0, np.pi - 1e-3))
def test_rotvec_round_trips_through_the_matrix_and_the_quaternion(axis, theta):
    v = axis * theta
    r = rotvec_to_mat(v)
    assert np.allclose(r @ r.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(r), 1.0)
    assert np.allclose(rotvec_of(r), v, atol=1e-6)
    q = mat_to_quat(r)  # a rotation by theta about k is (sin(theta/2) k, cos(theta/2))
    assert np.allclose(q, [*(np.sin(theta / 2) * axis), np.cos(theta / 2)], atol=1e-9)
    assert np.allclose(rotvec_of(quat_to_mat(q)), v, atol=1e-6)


def test_rotvec_of_half_turn_and_identity():
    v = rotvec_of(rot_axis([0, 1, 0], np.pi))
    assert np.isclose(np.linalg.norm(v), np.pi)
    assert np.allclose(np.abs(v / np.pi), [0, 1, 0], atol=1e-6)
    assert np.allclose(rotvec_of(np.eye(3)), 0.0)
    assert np.allclose(rotvec_to_mat(np.zeros(3)), np.eye(3))


@settings(max_examples=60, deadline=None)
@given(quats)
def test_rotvec_matches_the_states_axis_angle(q):
    """The 8-D state's axis-angle (robosuite's conversion, in ``mapvla.envs.libero.env``) is the same rotation
    vector as the experts' for quaternions with ``w >= 0`` short of a half turn."""
    from mapvla.envs.libero.env import quat2axisangle

    q = np.asarray(q) / np.linalg.norm(q)
    q = -q if q[3] < 0 else q
    if q[3] < 1e-3 or np.linalg.norm(q[:3]) < 1e-6:
        return
    assert np.allclose(quat2axisangle(q), rotvec_of(quat_to_mat(q)), atol=1e-6)


@settings(max_examples=300, deadline=None)
@given(rotvecs, angle, rotvecs, angle)
# within 1e-5 of a half turn, where dividing the skew part by sin(angle) was off by 5e-5 (a half turn itself
# needs no skip: either direction is the same rotation)
@example(np.array([0.0, 0.4472136, -0.89442719]), 1e-05, np.array([0.61492995, 0.53806371, 0.57649683]), np.pi)
@example(np.array([1.0, 0.0, 0.0]), 0.0, np.array([0.0, 0.6, 0.8]), np.pi)
def test_rotation_error_turns_current_into_target(a1, t1, a2, t2):
    current = rot_axis(a1, t1) @ TOP_DOWN
    target = rot_axis(a2, t2) @ TOP_DOWN
    err = rotation_error(target, current)
    assert np.linalg.norm(err) <= np.pi + 1e-12
    assert np.allclose(rotvec_to_mat(err) @ current, target, atol=1e-6)


# --------------------------------------------------------------------------- pointing-down frames


@settings(max_examples=100, deadline=None)
@given(angle, tilt)
def test_down_frame_is_a_rotation_tilting_the_z_axis_as_documented(h, t):
    r = down_frame(h, t)
    assert np.allclose(r @ r.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(r), 1.0)
    x_axis = np.array([np.cos(h), np.sin(h), 0.0])
    assert np.allclose(r[:, 0], x_axis, atol=1e-9)  # the tilt axis does not move
    assert np.isclose(wrap(heading(r) - h), 0.0, atol=1e-9)
    lead = np.array([-np.sin(h), np.cos(h), 0.0])  # the x axis turned by +90 degrees
    assert np.allclose(pointing(h, t), np.sin(t) * lead - np.cos(t) * np.array([0, 0, 1.0]), atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(st.floats(-7.0, 7.0, allow_nan=False))
def test_down_frame_is_half_a_turn_about_x_then_the_heading_about_z(h):
    # exact equality: the expert's behaviour was recorded with this construction
    assert np.array_equal(down_frame(h), rot_z(h) @ TOP_DOWN)
    assert np.array_equal(down_frame(h), rot_z(h) @ rot_axis([1, 0, 0], np.pi).round(12))


def test_down_frame_at_the_robots_start():
    # the grip site's frame at the robot's start pose (fingers closing along world y), from the simulator
    start = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    assert np.allclose(down_frame(np.pi / 2), start, atol=1e-12)
    assert np.array_equal(down_frame(0.0), TOP_DOWN)
    assert np.allclose(pointing(0.3), [0, 0, -1])


def test_rot_axis_convention_used_for_tilts():
    # rot_axis turns +y towards +z about +x: what makes a positive tilt lift the fingertips forward
    assert np.allclose(rot_axis([1, 0, 0], np.pi / 2) @ [0, 1, 0], [0, 0, 1], atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(st.floats(-30, 30, allow_nan=False), st.sampled_from([np.pi, 2 * np.pi]))
def test_wrap(a, period):
    w = wrap(a, period)
    assert -period / 2 - 1e-9 <= w < period / 2 + 1e-9
    k = (a - w) / period
    assert np.isclose(k, round(k), atol=1e-6)  # the same angle up to whole periods
