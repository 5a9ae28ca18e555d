"""The articulated-task experts (libero_10 tasks 2, 3, 8, 9): their geometry helpers (pure) and task 2's
expert stepping in the simulator (``libero`` marker)."""

from __future__ import annotations

import importlib.util
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mapvla.envs.libero.experts.articulated import (
    HAND_BOTTOM,
    HAND_HALF_THICK,
    HAND_LEN,
    MW_DOOR_LEN,
    MW_HINGE,
    MovePose,
    door_clear_x,
    down_mat,
    finger_angle,
    finger_dir,
    gripper_mat,
    hand_y_range,
    wrap,
)
from mapvla.envs.libero.experts.base import CLOSE, rot_axis

HAVE_LIBERO = importlib.util.find_spec("libero") is not None

angle = st.floats(-np.pi, np.pi, allow_nan=False)
tilt = st.floats(-1.4, 1.4, allow_nan=False)


class FakeSim:
    """Just the grip site's pose, which is all MovePose reads besides the eef position."""

    def __init__(self, mat: np.ndarray):
        self.model = SimpleNamespace(site_name2id=lambda name: 0)
        self.data = SimpleNamespace(site_xmat=np.asarray(mat, dtype=np.float64).reshape(1, 9))


def fake_env(pos, mat):
    return SimpleNamespace(sim=FakeSim(mat), raw_obs={"robot0_eef_pos": np.asarray(pos, dtype=np.float64)})


# --------------------------------------------------------------------------- orientation conventions


def test_down_mat_matches_the_robot_start_and_points_down():
    # the grip site's frame at the robot's start pose (fingers closing along world y), from the simulator
    start = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    assert np.allclose(down_mat(np.pi / 2), start, atol=1e-12)
    assert np.allclose(finger_dir(0.3), [0, 0, -1])


@settings(max_examples=80, deadline=None)
@given(angle, tilt)
def test_gripper_mat_is_a_rotation_tilting_the_fingers_as_documented(a, t):
    r = gripper_mat(a, t)
    assert np.allclose(r @ r.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(r), 1.0)
    axis = np.array([np.cos(a), np.sin(a), 0.0])
    assert np.allclose(r[:, 0], axis, atol=1e-9)  # the finger axis does not move
    lead = np.array([-np.sin(a), np.cos(a), 0.0])  # the finger axis turned by +90 degrees
    assert np.allclose(finger_dir(a, t), np.sin(t) * lead - np.cos(t) * np.array([0, 0, 1.0]), atol=1e-9)


@settings(max_examples=80, deadline=None)
@given(st.floats(-30, 30, allow_nan=False), st.sampled_from([np.pi, 2 * np.pi]))
def test_wrap(a, period):
    w = wrap(a, period)
    assert -period / 2 - 1e-9 <= w < period / 2 + 1e-9
    k = (a - w) / period
    assert np.isclose(k, round(k), atol=1e-6)


def test_finger_angle_reads_the_finger_axis_heading():
    for a in (-2.0, 0.0, 0.7, 3.0):
        assert np.isclose(wrap(finger_angle(fake_env([0, 0, 0], gripper_mat(a, 0.4))) - a), 0.0, atol=1e-9)


def test_move_pose_turns_towards_the_tilted_target_and_finishes_there():
    here = [0.1, 0.0, 1.0]
    env = fake_env(here, down_mat(0.0))
    p = MovePose(lambda e: np.array(here), lambda e: 0.0, CLOSE, tilt=0.5, symmetric=False, ang_tol=0.01)
    p.start(env)
    a = p.act(env)
    assert a is not None and np.allclose(a[:3], 0.0) and a[6] == CLOSE
    assert a[3] > 0 and np.allclose(a[4:6], 0.0, atol=1e-9)  # about +x: fingertips towards +y
    env.sim.data.site_xmat[0] = gripper_mat(0.0, 0.5).reshape(9)
    assert p.act(env) is None


def test_move_pose_symmetric_takes_the_nearer_equivalent_heading():
    env = fake_env([0, 0, 1.0], down_mat(3.0))
    p = MovePose(lambda e: np.array([0, 0, 1.0]), lambda e: 0.0)  # 0 and pi close the same way
    p.start(env)
    a = p.act(env)
    assert a is not None and 0.0 < a[5] < 0.25  # turns by ~0.14 rad towards pi, not by 3 rad back to 0


# --------------------------------------------------------------------------- microwave geometry


def brute_door_x(theta, y_lo, y_hi, n=4001):
    r = np.linspace(0.0, MW_DOOR_LEN, n)
    x = MW_HINGE[0] + r * np.cos(theta)
    y = MW_HINGE[1] + r * np.sin(theta)
    inside = (y >= y_lo) & (y <= y_hi)
    return float(x[inside].max()) if inside.any() else MW_HINGE[0]


@settings(max_examples=100, deadline=None)
@given(st.floats(-2.09, -0.05), st.floats(-0.45, 0.0), st.floats(0.001, 0.3))
def test_door_clear_x_matches_brute_force(theta, y_lo, span):
    y_hi = y_lo + span
    got = door_clear_x(theta, y_lo, y_hi)
    want = brute_door_x(theta, y_lo, y_hi)
    assert want - 1e-9 <= got < want + 2e-3  # the brute force samples the door every 0.065 mm


def test_door_clear_x_open_wider_than_square_never_reaches_past_the_hinge():
    assert np.isclose(door_clear_x(-2.0, -0.4, 0.0), MW_HINGE[0])
    assert door_clear_x(-1.3, -0.4, 0.0) > MW_HINGE[0] + 0.05  # a door open less than 90 degrees slants in


@settings(max_examples=60, deadline=None)
@given(st.floats(-0.3, 0.3), st.floats(0.0, 1.4))
def test_hand_y_range_brackets_the_tilted_hand(eef_y, t):
    lo, hi = hand_y_range(eef_y, t)
    d = finger_dir(0.0, t)
    n = np.cross(d, [1.0, 0.0, 0.0])  # across the hand, in the y-z plane
    n = n / np.linalg.norm(n)
    s = np.linspace(HAND_BOTTOM, HAND_LEN, 21)
    w = np.linspace(-HAND_HALF_THICK, HAND_HALF_THICK, 21)
    ys = [eef_y + (-d * si + n * wi)[1] for si in s for wi in w]
    assert np.isclose(min(ys), lo, atol=1e-9) and np.isclose(max(ys), hi, atol=1e-9)


def test_rot_axis_convention_used_for_tilts():
    # base.rot_axis turns +y towards +z about +x: what makes a positive tilt lift the fingertips forward
    assert np.allclose(rot_axis([1, 0, 0], np.pi / 2) @ [0, 1, 0], [0, 0, 1], atol=1e-12)


# --------------------------------------------------------------------------- in the simulator


@pytest.mark.libero
@pytest.mark.skipif(not HAVE_LIBERO, reason="LIBERO is not installed")
def test_task2_expert_reaches_for_the_stove_knob():
    from mapvla.envs.libero.env import LiberoConfig, LiberoEnv
    from mapvla.envs.libero.experts import get_expert
    from mapvla.envs.libero.experts.articulated import geom_pos
    from mapvla.envs.libero.experts.base import eef_pos

    env = LiberoEnv(LiberoConfig(task_id=2))
    try:
        expert = get_expert("libero_10", 2)
        env.reset(init_state=0, render=False)
        expert.reset(env, np.random.default_rng(0))
        assert expert.stage_names == ["turn on stove", "grasp moka pot", "place moka pot on stove"]
        fin = geom_pos(env, "flat_stove_1_g19")
        d0 = np.linalg.norm((eef_pos(env) - fin)[:2])
        for _ in range(40):
            action, stage = expert.act(env)
            assert action.shape == (7,) and np.all(np.abs(action) <= 1.0) and stage == 0
            env.step(action)
        d1 = np.linalg.norm((eef_pos(env) - fin)[:2])
        assert d1 < 0.5 * d0 and d1 < 0.03
        assert eef_pos(env)[2] < fin[2] + 0.12  # hovering over the knob or on its way down
    finally:
        env.close()


@pytest.mark.libero
@pytest.mark.slow
@pytest.mark.skipif(not HAVE_LIBERO, reason="LIBERO is not installed")
@pytest.mark.parametrize(
    "task, names",
    [
        (3, ["grasp black bowl", "place bowl in drawer", "close drawer"]),
        (
            8,
            [
                "grasp first moka pot",
                "place first moka pot on stove",
                "grasp second moka pot",
                "place second moka pot on stove",
            ],
        ),
        (9, ["grasp mug", "place mug in microwave", "close microwave"]),
    ],
)
def test_articulated_experts_plan_named_stages(task, names):
    from mapvla.envs.libero.env import LiberoConfig, LiberoEnv
    from mapvla.envs.libero.experts import get_expert

    env = LiberoEnv(LiberoConfig(task_id=task))
    try:
        expert = get_expert("libero_10", task)
        env.reset(init_state=0, render=False)
        expert.reset(env, np.random.default_rng(0))
        assert expert.stage_names == names
        action, stage = expert.act(env)
        assert action.shape == (7,) and stage == 0
    finally:
        env.close()
