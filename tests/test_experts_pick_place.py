"""The pick-and-place experts' building blocks: orientation maths and grasp clearance (pure), and task 0's
expert stepping in the simulator (``libero`` marker)."""

from __future__ import annotations

import importlib.util
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mapvla.envs.libero.experts.base import (
    TOP_DOWN,
    YAW_RANGE,
    MoveTo,
    Orient,
    box_distance_xy,
    closing_yaw,
    gripper_clearance,
    quat_to_mat,
    rot_axis,
    rot_z,
    rotation_error,
    rotvec_of,
    top_down,
    wrap_half_turn,
)

HAVE_LIBERO = importlib.util.find_spec("libero") is not None

unit = st.floats(-1.0, 1.0, allow_nan=False)
angle = st.floats(-np.pi + 1e-3, np.pi - 1e-3, allow_nan=False)


def mat_to_quat(m: np.ndarray) -> np.ndarray:
    """(x, y, z, w) from a rotation matrix (a reference for the tests: Shepperd's method)."""
    m = np.asarray(m, dtype=np.float64)
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        q = [0.0, 0.0, 0.0, (m[k, j] - m[j, k]) / s]
        q[i], q[j], q[k] = s / 4, (m[j, i] + m[i, j]) / s, (m[k, i] + m[i, k]) / s
    return np.asarray(q)


class FakeEnv:
    """Just the observables the primitives read."""

    def __init__(self, pos=(0.0, 0.0, 0.0), mat=TOP_DOWN):
        self.raw_obs = {"robot0_eef_pos": np.asarray(pos, float), "robot0_eef_quat": mat_to_quat(np.asarray(mat))}


# --------------------------------------------------------------------------- orientation maths


@settings(max_examples=60, deadline=None)
@given(unit, unit, unit, st.floats(0.0, np.pi, allow_nan=False))
def test_quat_to_mat_round_trips(x, y, z, theta):
    axis = np.array([x, y, z]) + [0, 0, 1e-3]
    r = rot_axis(axis, theta)
    assert np.allclose(quat_to_mat(mat_to_quat(r)), r, atol=1e-9)


def test_quat_to_mat_known_rotations():
    assert np.allclose(quat_to_mat([0, 0, 0, 1]), np.eye(3))
    assert np.allclose(quat_to_mat([1, 0, 0, 0]), TOP_DOWN)  # the robot's start orientation (about)
    s = np.sqrt(0.5)
    assert np.allclose(quat_to_mat([0, 0, s, s]), rot_z(np.pi / 2))


@settings(max_examples=60, deadline=None)
@given(unit, unit, unit, st.floats(0.0, np.pi - 1e-3))
def test_rotvec_of_inverts_rot_axis(x, y, z, theta):
    axis = np.array([x, y, z])
    if np.linalg.norm(axis) < 1e-3:
        axis = np.array([0.0, 0.0, 1.0])
    axis = axis / np.linalg.norm(axis)
    r = rot_axis(axis, theta)
    assert np.allclose(r @ r.T, np.eye(3), atol=1e-9)
    assert np.allclose(rotvec_of(r), axis * theta, atol=1e-6)


def test_rotvec_of_half_turn():
    v = rotvec_of(rot_axis([0, 1, 0], np.pi))
    assert np.isclose(np.linalg.norm(v), np.pi)
    assert np.allclose(np.abs(v / np.pi), [0, 1, 0], atol=1e-6)


@settings(max_examples=60, deadline=None)
@given(angle, angle, unit, unit, unit)
def test_rotation_error_turns_current_into_target(a, b, x, y, z):
    axis = np.array([x, y, z]) + [0, 0, 1e-3]
    current = rot_axis(axis, a) @ TOP_DOWN
    target = rot_z(b) @ TOP_DOWN
    err = rotation_error(target, current)
    assert np.allclose(rot_axis(err, np.linalg.norm(err)) @ current, target, atol=1e-6) or np.allclose(
        target, current, atol=1e-6
    )


@settings(max_examples=100, deadline=None)
@given(st.floats(-20.0, 20.0, allow_nan=False))
def test_wrap_half_turn(a):
    w = wrap_half_turn(a)
    assert -np.pi / 2 - 1e-9 <= w < np.pi / 2 + 1e-9
    k = (a - w) / np.pi
    assert np.isclose(k, round(k), atol=1e-6)  # the same up to half turns


@settings(max_examples=100, deadline=None)
@given(angle, st.one_of(st.none(), st.floats(-3.0, 3.0, allow_nan=False)))
def test_closing_yaw_makes_fingers_close_along_direction(phi, near):
    d = np.array([np.cos(phi), np.sin(phi), 0.0])
    yaw = closing_yaw(d, near=near)
    closing_axis = top_down(yaw)[:, 1]  # the gripper frame's y axis
    assert np.isclose(abs(closing_axis @ d), 1.0, atol=1e-9)
    if near is None:
        assert -np.pi / 2 - 1e-9 <= yaw < np.pi / 2 + 1e-9
    else:
        assert YAW_RANGE[0] - 1e-9 <= yaw <= YAW_RANGE[1] + 1e-9
        options = [y for y in (yaw - np.pi, yaw, yaw + np.pi) if YAW_RANGE[0] <= y <= YAW_RANGE[1]]
        assert abs(yaw - near) <= min(abs(o - near) for o in options) + 1e-9


def test_top_down_yaw_zero_closes_along_world_y():
    assert np.allclose(np.abs(top_down(0.0)[:, 1]), [0, 1, 0])
    assert np.allclose(top_down(0.0)[:, 2], [0, 0, -1])  # pointing down


# --------------------------------------------------------------------------- Orient and MoveTo(rot_tol)


def test_orient_acts_towards_the_target_and_saturates():
    env = FakeEnv(mat=top_down(0.0))
    o = Orient(lambda e: top_down(0.3), gain=2.0, max_speed=0.5)
    a = o(env)
    assert np.allclose(a, [0, 0, 0.5])  # 0.6 rad/s wanted about world z, clipped to 0.5
    assert np.isclose(o.error(env), 0.3)
    small = Orient(lambda e: top_down(-0.1), gain=2.0, max_speed=0.5)
    assert np.allclose(small(env), [0, 0, -0.2])


def test_orient_evaluates_target_once_unless_tracking():
    calls = []

    def target(e):
        calls.append(1)
        return top_down(0.1 * len(calls))

    env = FakeEnv()
    o = Orient(target)
    o(env), o(env), o.error(env)
    assert len(calls) == 1
    o.reset()
    o(env)
    assert len(calls) == 2
    t = Orient(target, track=True)
    t(env), t(env)
    assert len(calls) == 4


def test_move_to_waits_for_orientation_when_rot_tol_is_set():
    env = FakeEnv(pos=(0.1, 0.2, 0.3), mat=top_down(0.0))
    here = lambda e: np.array([0.1, 0.2, 0.3])  # noqa: E731
    plain = MoveTo(here, rotation=Orient(lambda e: top_down(0.5)))
    plain.start(env)
    assert plain.act(env) is None  # position reached: done, orientation ignored (the old behaviour)
    strict = MoveTo(here, rotation=Orient(lambda e: top_down(0.5)), rot_tol=0.05)
    strict.start(env)
    a = strict.act(env)
    assert a is not None and np.allclose(a[:3], 0) and a[5] > 0
    env.raw_obs["robot0_eef_quat"] = mat_to_quat(top_down(0.49))
    assert strict.act(env) is None


# --------------------------------------------------------------------------- grasp clearance


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(unit, unit), min_size=1, max_size=5), st.tuples(unit, unit, unit, unit))
def test_box_distance_xy_matches_brute_force(points, box):
    x0, x1 = sorted(box[:2])
    y0, y1 = sorted(box[2:])
    boxes = np.array([[[x0, y0, 0.0], [x1, y1, 1.0]]])
    pts = np.array([[px, py, 0.5] for px, py in points])
    got = box_distance_xy(pts, boxes)[:, 0]
    gx, gy = np.meshgrid(np.linspace(x0, x1, 201), np.linspace(y0, y1, 201))
    for p, g in zip(pts, got, strict=True):
        brute = np.sqrt((gx - p[0]) ** 2 + (gy - p[1]) ** 2).min()
        assert g <= brute + 1e-9 and brute - g < 0.011  # the grid is 0.01 fine at most


def test_gripper_clearance_sees_a_neighbour_on_the_closing_axis_only():
    point = np.array([0.0, 0.0, 0.45])
    # a tall box 8 cm away along +y, 4 cm wide in x
    boxes = np.array([[[-0.02, 0.08, 0.40], [0.02, 0.12, 0.60]]])
    along_y = gripper_clearance(point, np.array([0.0, 1.0, 0.0]), boxes)
    along_x = gripper_clearance(point, np.array([1.0, 0.0, 0.0]), boxes)
    assert along_y < 0.0 + 1e-9 or along_y < along_x  # the hand (10 cm along the closing axis) reaches it
    assert along_x > 0.03
    low = np.array([[[-0.02, 0.08, 0.0], [0.02, 0.12, 0.40]]])  # below the fingertips: no obstacle
    assert gripper_clearance(point, np.array([0.0, 1.0, 0.0]), low) == float("inf")


# --------------------------------------------------------------------------- in the simulator


@pytest.mark.libero
@pytest.mark.skipif(not HAVE_LIBERO, reason="LIBERO is not installed")
def test_task0_expert_approaches_the_soup():
    from mapvla.envs.libero.env import LiberoConfig, LiberoEnv
    from mapvla.envs.libero.experts import get_expert
    from mapvla.envs.libero.experts.base import body_pos, eef_pos

    env = LiberoEnv(LiberoConfig(task_id=0))
    try:
        expert = get_expert("libero_10", 0)
        env.reset(init_state=0, render=False)
        expert.reset(env, np.random.default_rng(0))
        assert expert.stage_names[0].startswith("grasp")
        d0 = np.linalg.norm((eef_pos(env) - body_pos(env, "alphabet_soup_1"))[:2])
        for _ in range(40):
            action, stage = expert.act(env)
            assert action.shape == (7,) and np.all(np.abs(action) <= 1.0) and stage == 0
            env.step(action)
        d1 = np.linalg.norm((eef_pos(env) - body_pos(env, "alphabet_soup_1"))[:2])
        assert d1 < 0.5 * d0 and d1 < 0.05
    finally:
        env.close()


@pytest.mark.libero
@pytest.mark.slow
@pytest.mark.skipif(not HAVE_LIBERO, reason="LIBERO is not installed")
@pytest.mark.parametrize("task", [1, 4, 5, 6, 7])
def test_pick_place_experts_plan_named_stages(task):
    from mapvla.envs.libero.env import LiberoConfig, LiberoEnv
    from mapvla.envs.libero.experts import get_expert

    env = LiberoEnv(LiberoConfig(task_id=task))
    try:
        expert = get_expert("libero_10", task)
        env.reset(init_state=0, render=False)
        expert.reset(env, np.random.default_rng(0))
        names = expert.stage_names
        assert len(names) == (2 if task == 5 else 4)
        assert all(n.startswith(("grasp", "put", "place")) for n in names)
        assert len(set(names)) == len(names)
        action, stage = expert.act(env)
        assert action.shape == (7,) and stage == 0
    finally:
        env.close()


def test_fake_env_namespace_is_enough_for_orient():
    # Orient and MoveTo only read raw_obs: a bare namespace works as well (no simulator needed)
    env = SimpleNamespace(raw_obs=FakeEnv().raw_obs)
    assert np.allclose(Orient(lambda e: TOP_DOWN)(env), 0.0, atol=1e-9)
