"""The libero_10 experts: the registry, the microwave's planar geometry (pure), and the experts stepping in
the simulator (``libero`` marker)."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mapvla.experts import available_experts, get_expert
from mapvla.experts.geometry import pointing
from mapvla.experts.grasps import HAND_BOTTOM, HAND_HALF_THICK, HAND_LEN
from mapvla.experts.libero10.microwave import MW_DOOR_LEN, MW_HINGE, door_clear_x, hand_y_range

HAVE_LIBERO = importlib.util.find_spec("libero") is not None


def test_every_libero10_task_has_an_expert():
    assert available_experts() == [("libero_10", t) for t in range(10)]
    experts = [get_expert("libero_10", t) for t in range(10)]
    assert [e.task_id for e in experts] == list(range(10))
    assert get_expert("libero_10", 3) is not get_expert("libero_10", 3)  # a fresh expert per call


def test_unknown_expert_names_the_ones_that_exist():
    with pytest.raises(KeyError, match=r"no scripted expert for libero_90 task 0; experts exist for"):
        get_expert("libero_90", 0)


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
    d = pointing(0.0, t)
    n = np.cross(d, [1.0, 0.0, 0.0])  # across the hand, in the y-z plane
    n = n / np.linalg.norm(n)
    s = np.linspace(HAND_BOTTOM, HAND_LEN, 21)
    w = np.linspace(-HAND_HALF_THICK, HAND_HALF_THICK, 21)
    ys = [eef_y + (-d * si + n * wi)[1] for si in s for wi in w]
    assert np.isclose(min(ys), lo, atol=1e-9) and np.isclose(max(ys), hi, atol=1e-9)


# --------------------------------------------------------------------------- in the simulator


@pytest.mark.libero
@pytest.mark.skipif(not HAVE_LIBERO, reason="LIBERO is not installed")
def test_task0_expert_approaches_the_soup_and_the_two_gripper_frames_agree():
    from mapvla.envs.libero.env import LiberoConfig, LiberoEnv
    from mapvla.experts.scene import EEF_IN_GRIP, body_pos, eef_mat, eef_pos, grip_mat

    env = LiberoEnv(LiberoConfig(task_id=0, cameras=()))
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
        # the convention of mapvla.experts.scene: the eef frame is the grip site's turned by 90 degrees about z
        assert np.allclose(eef_mat(env), grip_mat(env) @ EEF_IN_GRIP, atol=1e-3)
    finally:
        env.close()


@pytest.mark.libero
@pytest.mark.skipif(not HAVE_LIBERO, reason="LIBERO is not installed")
def test_task2_expert_reaches_for_the_stove_knob():
    from mapvla.envs.libero.env import LiberoConfig, LiberoEnv
    from mapvla.experts.scene import eef_pos, geom_pos

    env = LiberoEnv(LiberoConfig(task_id=2, cameras=()))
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
        (1, ["grasp cream cheese", "put cream cheese in basket", "grasp butter", "put butter in basket"]),
        (3, ["grasp black bowl", "place bowl in drawer", "close drawer"]),
        (
            4,
            [
                "grasp white mug",
                "put white mug on left plate",
                "grasp yellow and white mug",
                "put yellow and white mug on right plate",
            ],
        ),
        (5, ["grasp book", "place book in back compartment of caddy"]),
        (
            6,
            [
                "grasp white mug",
                "put white mug on plate",
                "grasp chocolate pudding",
                "put chocolate pudding right of plate",
            ],
        ),
        (7, ["grasp alphabet soup", "put alphabet soup in basket", "grasp cream cheese", "put cream cheese in basket"]),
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
def test_experts_plan_named_stages(task, names):
    from mapvla.envs.libero.env import LiberoConfig, LiberoEnv

    env = LiberoEnv(LiberoConfig(task_id=task, cameras=()))
    try:
        expert = get_expert("libero_10", task)
        env.reset(init_state=0, render=False)
        expert.reset(env, np.random.default_rng(0))
        assert expert.stage_names == names
        action, stage = expert.act(env)
        assert action.shape == (7,) and stage == 0
    finally:
        env.close()
