"""Experts for the libero_10 tasks with articulated objects (tasks 2, 3, 8, 9)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from mapvla.envs.libero.experts.base import (
    CLOSE,
    OPEN,
    Gripper,
    Primitive,
    ScriptedExpert,
    Stage,
    Target,
    Vec,
    body_pos,
    eef_pos,
    joint_qpos,
    site_pos,
)
from mapvla.envs.libero.experts.registry import register

if TYPE_CHECKING:
    from mapvla.envs.libero.env import LiberoEnv

#: OSC_POSE scales a rotation action of 1.0 to 0.5 rad.
ROT_SCALE = 0.5
GRIP_SITE = "gripper0_grip_site"

# --------------------------------------------------------------------------- geometry helpers


def eef_mat(env: LiberoEnv) -> np.ndarray:
    """Orientation of the grip site (the frame the OSC controller servos). Its local x is the finger axis."""
    sim = env.sim
    return np.asarray(sim.data.site_xmat[sim.model.site_name2id(GRIP_SITE)], dtype=np.float64).reshape(3, 3).copy()


def body_mat(env: LiberoEnv, name: str) -> np.ndarray:
    sim = env.sim
    return np.asarray(sim.data.body_xmat[sim.model.body_name2id(name)], dtype=np.float64).reshape(3, 3).copy()


def down_mat(finger_angle: float) -> np.ndarray:
    """Grip-site orientation pointing straight down with the finger axis at ``finger_angle`` in the table plane.

    The robot starts at ``finger_angle = pi/2`` (fingers closing along world y).
    """
    c, s = np.cos(finger_angle), np.sin(finger_angle)
    return np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])


def finger_angle(env: LiberoEnv) -> float:
    r = eef_mat(env)
    return float(np.arctan2(r[1, 0], r[0, 0]))


def wrap(a: float, period: float = 2 * np.pi) -> float:
    """Wrap an angle to ``[-period/2, period/2)``."""
    return float((a + period / 2) % period - period / 2)


def axis_angle(r: np.ndarray) -> Vec:
    """Rotation matrix -> axis-angle 3-vector."""
    cos = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    ang = np.arccos(cos)
    if ang < 1e-6:
        return np.zeros(3)
    if np.pi - ang < 1e-4:  # 180 degrees: axis from the symmetric part
        m = (r + np.eye(3)) / 2.0
        axis = m[np.argmax(np.diag(m))]
        return axis / np.linalg.norm(axis) * ang
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2.0 * np.sin(ang))
    return axis * ang


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_of(r: np.ndarray) -> float:
    """Heading of a body's local x axis in the table plane."""
    return float(np.arctan2(r[1, 0], r[0, 0]))


def orient_action(env: LiberoEnv, angle: float, gain: float = 1.2, max_rot: float = 0.4) -> Vec:
    """Rotation action that turns the gripper towards pointing down with its finger axis at ``angle``."""
    err = axis_angle(down_mat(angle) @ eef_mat(env).T)
    return np.clip(err * gain / ROT_SCALE * ROT_SCALE, -max_rot, max_rot) / ROT_SCALE * ROT_SCALE


def orient_error(env: LiberoEnv, angle: float) -> float:
    return float(np.linalg.norm(axis_angle(down_mat(angle) @ eef_mat(env).T)))


# --------------------------------------------------------------------------- primitives


@dataclass
class MovePose(Primitive):
    """P-control of the gripper to a position *and* a pointing-down orientation with a given finger angle.

    ``angle`` (evaluated at start, or every step with ``track``) is the finger axis' heading in the table
    plane; with ``symmetric`` the gripper takes the equivalent heading (mod pi) nearest its current one.
    Ends when within ``tol`` metres and ``ang_tol`` radians, or after ``max_steps``.
    """

    target: Target
    angle: Callable[[LiberoEnv], float]
    gripper: float = OPEN
    gain: float = 12.0
    max_speed: float = 1.0
    tol: float = 0.01
    ang_tol: float = 0.06
    max_steps: int = 200
    track: bool = False
    symmetric: bool = True
    rot_gain: float = 1.5
    max_rot: float = 0.5
    _goal: Vec | None = field(default=None, init=False, repr=False)
    _angle: float = field(default=0.0, init=False, repr=False)
    _steps: int = field(default=0, init=False, repr=False)

    def _resolve(self, env: LiberoEnv) -> None:
        self._goal = np.asarray(self.target(env), dtype=np.float64)
        a = float(self.angle(env))
        if self.symmetric:
            a = finger_angle(env) + wrap(a - finger_angle(env), np.pi)
        self._angle = a

    def start(self, env: LiberoEnv) -> None:
        self._resolve(env)
        self._steps = 0

    def act(self, env: LiberoEnv) -> Vec | None:
        if self.track:
            self._resolve(env)
        err = self._goal - eef_pos(env)
        rot = axis_angle(down_mat(self._angle) @ eef_mat(env).T)
        done = np.linalg.norm(err) < self.tol and np.linalg.norm(rot) < self.ang_tol
        if done or self._steps >= self.max_steps:
            return None
        self._steps += 1
        a = np.zeros(7)
        a[:3] = np.clip(err * self.gain, -self.max_speed, self.max_speed)
        a[3:6] = np.clip(rot * self.rot_gain, -self.max_rot, self.max_rot)
        a[6] = self.gripper
        return a


@dataclass
class Twist(Primitive):
    """Turn a grasped knob about a vertical axis: the gripper's heading and its position both follow the knob.

    Each step the target is the grasp point rotated about ``axis`` by the knob's progress plus a ``lead``;
    ends once ``joint`` reaches ``goal`` (or ``max_steps``).
    """

    joint: str
    axis: Target
    goal: float
    direction: float = 1.0
    lead: float = 0.35
    gripper: float = CLOSE
    gain: float = 12.0
    max_steps: int = 80
    _p0: Vec | None = field(default=None, init=False, repr=False)
    _c: Vec | None = field(default=None, init=False, repr=False)
    _a0: float = field(default=0.0, init=False, repr=False)
    _q0: float = field(default=0.0, init=False, repr=False)
    _steps: int = field(default=0, init=False, repr=False)

    def start(self, env: LiberoEnv) -> None:
        self._p0 = eef_pos(env)
        self._c = np.asarray(self.axis(env), dtype=np.float64)
        self._a0 = finger_angle(env)
        self._q0 = joint_qpos(env, self.joint)
        self._steps = 0

    def act(self, env: LiberoEnv) -> Vec | None:
        q = joint_qpos(env, self.joint)
        if self.direction * (q - self.goal) >= 0 or self._steps >= self.max_steps:
            return None
        self._steps += 1
        turn = (q - self._q0) + self.direction * self.lead
        goal = self._c + rot_z(turn) @ (self._p0 - self._c)
        a = np.zeros(7)
        a[:3] = np.clip((goal - eef_pos(env)) * self.gain, -1.0, 1.0)
        rot = axis_angle(down_mat(self._a0 + turn) @ eef_mat(env).T)
        a[3:6] = np.clip(rot * 1.5, -0.6, 0.6)
        a[6] = self.gripper
        return a


@dataclass
class Hold(Primitive):
    """Hold the gripper where it is (optionally at a heading) for ``steps`` steps."""

    steps: int
    gripper: float = OPEN

    def start(self, env: LiberoEnv) -> None:
        self._n = 0

    def act(self, env: LiberoEnv) -> Vec | None:
        if self._n >= self.steps:
            return None
        self._n += 1
        a = np.zeros(7)
        a[6] = self.gripper
        return a


__all__ = [
    "CLOSE",
    "OPEN",
    "Gripper",
    "MovePose",
    "Twist",
    "body_mat",
    "body_pos",
    "site_pos",
    "register",
    "ScriptedExpert",
    "Stage",
]
