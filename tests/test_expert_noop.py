"""Which expert steps a recorded demonstration drops: only steps that change nothing (``is_noop``).

A scripted expert holds still while the fingers close; those steps must stay in the demonstration, or a
policy cloned from it learns to lift the moment it commands the close (the fingers still open)."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mapvla.data.episode import FINGER_REST_TOL, NOOP_TOL, is_noop

HAVE_LIBERO = importlib.util.find_spec("libero") is not None

HOLD_CLOSED = np.array([0, 0, 0, 0, 0, 0, 1.0])


def test_a_step_that_changes_nothing_is_a_noop():
    assert is_noop(HOLD_CLOSED, prev_gripper=1.0, finger_motion=0.0)
    assert is_noop(HOLD_CLOSED, prev_gripper=None)  # the first step: no command to compare with


def test_holding_still_while_the_fingers_move_is_kept():
    assert not is_noop(HOLD_CLOSED, prev_gripper=1.0, finger_motion=0.003)


def test_a_new_gripper_command_or_an_arm_motion_is_kept():
    assert not is_noop(HOLD_CLOSED, prev_gripper=-1.0, finger_motion=0.0)
    moving = HOLD_CLOSED.copy()
    moving[2] = 0.2
    assert not is_noop(moving, prev_gripper=1.0, finger_motion=0.0)


@given(
    arm=st.lists(st.floats(-1, 1, allow_nan=False), min_size=6, max_size=6),
    grip=st.sampled_from([-1.0, 1.0]),
    prev=st.sampled_from([None, -1.0, 1.0]),
    motion=st.floats(0, 0.01, allow_nan=False),
)
def test_noop_is_the_conjunction_of_its_three_conditions(arm, grip, prev, motion):
    action = np.array([*arm, grip])
    expected = np.linalg.norm(action[:6]) < NOOP_TOL and (prev is None or grip == prev) and motion <= FINGER_REST_TOL
    assert is_noop(action, prev, motion) == expected


@pytest.mark.libero
@pytest.mark.skipif(not HAVE_LIBERO, reason="LIBERO is not installed")
def test_recorded_grasp_keeps_the_frames_in_which_the_fingers_close():
    from mapvla.envs.libero.env import LiberoConfig, LiberoEnv
    from mapvla.experts import get_expert, run_expert

    env = LiberoEnv(LiberoConfig(task_id=5))
    try:
        ep = run_expert(env, get_expert("libero_10", 5), np.random.default_rng(0), init_state=0, record=True)
    finally:
        env.close()
    assert ep.success
    close = int(np.argmax(ep.actions[:, 6] > 0))
    lift = close + int(np.argmax(ep.actions[close:, 2] > 0.1))
    fingers = ep.states[close : lift + 1, 6]
    # between the close command and the lift, the demonstration shows the fingers closing on the book
    assert lift - close >= 5
    assert fingers[0] > 0.035 and fingers[-1] < 0.02
    assert np.all(np.diff(fingers) <= 1e-4)
