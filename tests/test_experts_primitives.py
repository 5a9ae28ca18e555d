"""Motion primitives and the stage runner, on stand-in environments that carry only what they read."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from mapvla.experts import ScriptedExpert, Stage
from mapvla.experts.geometry import TOP_DOWN, down_frame, mat_to_quat, wrap
from mapvla.experts.primitives import CLOSE, OPEN, Gripper, MovePose, MoveTo, Orient, Primitive
from mapvla.experts.scene import EEF_IN_GRIP, eef_mat, eef_yaw, finger_angle


class FakeEnv:
    """The observables the eef-frame primitives read."""

    def __init__(self, pos=(0.0, 0.0, 0.0), mat=TOP_DOWN):
        self.raw_obs = {"robot0_eef_pos": np.asarray(pos, float), "robot0_eef_quat": mat_to_quat(np.asarray(mat))}


class FakeSim:
    """Just the grip site's pose, which is all MovePose reads besides the eef position."""

    def __init__(self, mat: np.ndarray):
        self.model = SimpleNamespace(site_name2id=lambda name: 0)
        self.data = SimpleNamespace(site_xmat=np.asarray(mat, dtype=np.float64).reshape(1, 9))


def grip_env(pos, mat):
    return SimpleNamespace(sim=FakeSim(mat), raw_obs={"robot0_eef_pos": np.asarray(pos, dtype=np.float64)})


# --------------------------------------------------------------------------- eef frame: Orient and MoveTo


def test_orient_acts_towards_the_target_and_saturates():
    env = FakeEnv(mat=down_frame(0.0))
    o = Orient(lambda e: down_frame(0.3), gain=2.0, max_speed=0.5)
    a = o(env)
    assert np.allclose(a, [0, 0, 0.5])  # 0.6 rad/s wanted about world z, clipped to 0.5
    assert np.isclose(o.error(env), 0.3)
    small = Orient(lambda e: down_frame(-0.1), gain=2.0, max_speed=0.5)
    assert np.allclose(small(env), [0, 0, -0.2])


def test_orient_evaluates_target_once_unless_tracking():
    calls = []

    def target(e):
        calls.append(1)
        return down_frame(0.1 * len(calls))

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
    env = FakeEnv(pos=(0.1, 0.2, 0.3), mat=down_frame(0.0))
    here = lambda e: np.array([0.1, 0.2, 0.3])  # noqa: E731
    plain = MoveTo(here, rotation=Orient(lambda e: down_frame(0.5)))
    plain.start(env)
    assert plain.act(env) is None  # position reached: done, orientation ignored
    strict = MoveTo(here, rotation=Orient(lambda e: down_frame(0.5)), rot_tol=0.05)
    strict.start(env)
    a = strict.act(env)
    assert a is not None and np.allclose(a[:3], 0) and a[5] > 0
    env.raw_obs["robot0_eef_quat"] = mat_to_quat(down_frame(0.49))
    assert strict.act(env) is None


def test_move_to_is_p_control_with_a_speed_limit_and_a_step_budget():
    env = FakeEnv(pos=(0.0, 0.0, 0.0))
    m = MoveTo(lambda e: np.array([0.01, -0.5, 0.0]), CLOSE, gain=10.0, max_speed=0.8, tol=0.001, max_steps=3)
    m.start(env)
    a = m.act(env)
    assert np.allclose(a[:3], [0.1, -0.8, 0.0]) and a[6] == CLOSE and np.allclose(a[3:6], 0.0)
    m.act(env), m.act(env)
    assert m.act(env) is None  # the budget is spent, though the target is not reached


def test_the_fake_env_namespace_is_enough_for_orient():
    # Orient and MoveTo only read raw_obs: a bare namespace works as well (no simulator needed)
    env = SimpleNamespace(raw_obs=FakeEnv().raw_obs)
    assert np.allclose(Orient(lambda e: TOP_DOWN)(env), 0.0, atol=1e-9)
    assert np.isclose(eef_yaw(SimpleNamespace(raw_obs=FakeEnv(mat=down_frame(0.7)).raw_obs)), 0.7)


# --------------------------------------------------------------------------- grip site frame: MovePose


def test_finger_angle_reads_the_finger_axis_heading():
    for a in (-2.0, 0.0, 0.7, 3.0):
        assert np.isclose(wrap(finger_angle(grip_env([0, 0, 0], down_frame(a, 0.4))) - a), 0.0, atol=1e-9)


def test_the_eef_frame_closes_along_its_y_axis_the_grip_site_along_its_x_axis():
    grip = down_frame(0.4)
    eef = grip @ EEF_IN_GRIP
    env = SimpleNamespace(raw_obs=FakeEnv(mat=eef).raw_obs)
    assert np.allclose(np.abs(eef_mat(env)[:, 1] @ grip[:, 0]), 1.0)  # one closing axis
    assert np.isclose(wrap(eef_yaw(env) - (0.4 - np.pi / 2)), 0.0)  # the eef x axis is the finger axis turned -90


def test_move_pose_turns_towards_the_tilted_target_and_finishes_there():
    here = [0.1, 0.0, 1.0]
    env = grip_env(here, down_frame(0.0))
    p = MovePose(lambda e: np.array(here), lambda e: 0.0, CLOSE, tilt=0.5, symmetric=False, ang_tol=0.01)
    p.start(env)
    a = p.act(env)
    assert a is not None and np.allclose(a[:3], 0.0) and a[6] == CLOSE
    assert a[3] > 0 and np.allclose(a[4:6], 0.0, atol=1e-9)  # about +x: fingertips towards +y
    env.sim.data.site_xmat[0] = down_frame(0.0, 0.5).reshape(9)
    assert p.act(env) is None


def test_move_pose_symmetric_takes_the_nearer_equivalent_heading():
    env = grip_env([0, 0, 1.0], down_frame(3.0))
    p = MovePose(lambda e: np.array([0, 0, 1.0]), lambda e: 0.0)  # 0 and pi close the same way
    p.start(env)
    a = p.act(env)
    assert a is not None and 0.0 < a[5] < 0.25  # turns by ~0.14 rad towards pi, not by 3 rad back to 0


def test_move_pose_ends_when_the_scene_says_so_or_when_stalled():
    env = grip_env([0, 0, 1.0], down_frame(0.0))
    far = lambda e: np.array([1.0, 0, 1.0])  # noqa: E731
    flag = {"done": False}
    p = MovePose(far, lambda e: 0.0, tol=0.0, until=lambda e: flag["done"], symmetric=False)
    p.start(env)
    assert p.act(env) is not None
    flag["done"] = True
    assert p.act(env) is None
    s = MovePose(far, lambda e: 0.0, tol=0.0, stall_steps=3, symmetric=False)
    s.start(env)
    assert all(s.act(env) is not None for _ in range(3))  # the window fills up
    assert s.act(env) is None  # the gripper has not moved in 3 steps: pushing against something


# --------------------------------------------------------------------------- Gripper and the stage runner


@pytest.mark.parametrize("value", [OPEN, CLOSE])
def test_gripper_holds_the_arm_still_for_its_steps(value):
    g = Gripper(value, steps=4)
    for _ in range(2):  # restartable: ``start`` rewinds it
        g.start(None)
        actions = [g.act(None) for _ in range(4)]
        assert all(np.array_equal(a, [0, 0, 0, 0, 0, 0, value]) for a in actions)
        assert g.act(None) is None


class Count(Primitive):
    def __init__(self, n: int, tag: float):
        self.n, self.tag, self.i = n, tag, 0

    def start(self, env):
        self.i = 0

    def act(self, env):
        if self.i >= self.n:
            return None
        self.i += 1
        return np.full(7, self.tag)


class TwoStages(ScriptedExpert):
    def plan(self, env, rng):
        return [Stage("a", [Count(2, 0.1), Count(0, 9.0), Count(1, 0.2)]), Stage("b", [Count(1, 5.0)])]


def test_expert_runs_stages_in_order_skipping_empty_primitives_and_clipping():
    ex = TwoStages()
    ex.reset(None, np.random.default_rng(0))
    assert ex.stage_names == ["a", "b"] and not ex.done
    got = [ex.act(None) for _ in range(4)]
    assert [s for _, s in got] == [0, 0, 0, 1]
    assert [a[0] for a, _ in got] == [0.1, 0.1, 0.2, 1.0]  # 5.0 clipped to the action range
    a, s = ex.act(None)
    assert ex.done and s == 1 and np.array_equal(a, [0, 0, 0, 0, 0, 0, OPEN])  # then holds still, open
