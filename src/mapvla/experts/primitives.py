"""Motion primitives: the step generators an expert's stages are made of.

A primitive is started once (``start``) when it becomes active, then asked for one action per step (``act``)
until it returns ``None``. The action space is LIBERO's OSC_POSE: ``a[:3]`` is a position delta (1.0 = 5 cm per
step, clipped to [-1, 1]), ``a[3:6]`` a rotation delta (1.0 = 0.5 rad), ``a[6]`` the gripper (:data:`OPEN`
-1, :data:`CLOSE` +1). Every motion is a P-controller on the simulator's true state with a speed limit; the
controllers close the loop at every step, so they follow objects that move and recover from pushes.

- :class:`MoveTo`: the end effector to a position, optionally with an :class:`Orient` rotation (eef frame);
- :class:`MovePose`: position and a pointing-down orientation of the grip site (finger axis heading + tilt);
- :class:`Twist`: turn a grasped knob about its axis;
- :class:`Gripper`: hold still while the gripper opens, closes or stays as it is.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from mapvla.experts.geometry import Vec, down_frame, rot_z, rotation_error, wrap
from mapvla.experts.scene import eef_mat, eef_pos, finger_angle, grip_mat, joint_qpos

if TYPE_CHECKING:
    from mapvla.envs.libero.env import LiberoEnv

OPEN, CLOSE = -1.0, 1.0

#: A point the expert aims for, computed from the scene.
Target = Callable[["LiberoEnv"], Vec]


class Primitive:
    """One step generator of an expert stage. ``act`` returns an action or ``None`` when finished."""

    def start(self, env: LiberoEnv) -> None:  # called once, when the primitive becomes active
        pass

    def act(self, env: LiberoEnv) -> Vec | None:
        raise NotImplementedError


@dataclass
class Orient:
    """A rotation action (for ``MoveTo.rotation``): P-control of the eef frame towards ``target(env)``, a 3x3
    world rotation. ``target`` is evaluated once, at the first call after :meth:`reset`, unless ``track``.

    ``gain`` is action per radian of error (1.0 action = 0.5 rad commanded per step); ``max_speed`` clips it.
    The default gain 2 commands the whole remaining error each step; the default clip limits a turn to
    0.25 rad a step.
    """

    target: Callable[[LiberoEnv], Vec]
    gain: float = 2.0
    max_speed: float = 0.5
    track: bool = False
    _goal: Vec | None = field(default=None, init=False, repr=False)

    def reset(self) -> None:
        self._goal = None

    def goal(self, env: LiberoEnv) -> Vec:
        if self._goal is None or self.track:
            self._goal = np.asarray(self.target(env), dtype=np.float64)
        return self._goal

    def error(self, env: LiberoEnv) -> float:
        """Angle (rad) between the gripper's orientation and the goal."""
        return float(np.linalg.norm(rotation_error(self.goal(env), eef_mat(env))))

    def __call__(self, env: LiberoEnv) -> Vec:
        err = rotation_error(self.goal(env), eef_mat(env))
        return np.clip(err * self.gain, -self.max_speed, self.max_speed)


@dataclass
class MoveTo(Primitive):
    """P-control of the end effector to a target position (optionally a rotation), gripper held.

    ``target`` is evaluated once at start unless ``track`` is set (then every step, for moving targets).
    Ends when within ``tol`` metres, or after ``max_steps``. ``gain`` is action per metre of error: the default
    12 moves at the speed limit while farther than 8 cm from the target (at ``max_speed`` 1) and slows down
    in proportion inside it.
    """

    target: Target
    gripper: float = OPEN
    gain: float = 12.0
    max_speed: float = 1.0
    tol: float = 0.01
    max_steps: int = 200
    track: bool = False
    rotation: Callable[[LiberoEnv], Vec] | None = None  # returns a 3-D rotation action each step
    #: with an :class:`Orient` rotation: also wait until the orientation error is below this (rad)
    rot_tol: float | None = None
    _goal: Vec | None = field(default=None, init=False, repr=False)
    _steps: int = field(default=0, init=False, repr=False)

    def start(self, env: LiberoEnv) -> None:
        if isinstance(self.rotation, Orient):
            self.rotation.reset()
        self._goal = np.asarray(self.target(env), dtype=np.float64)
        self._steps = 0

    def act(self, env: LiberoEnv) -> Vec | None:
        if self.track:
            self._goal = np.asarray(self.target(env), dtype=np.float64)
        err = self._goal - eef_pos(env)
        reached = np.linalg.norm(err) < self.tol
        if reached and self.rot_tol is not None and isinstance(self.rotation, Orient):
            reached = self.rotation.error(env) < self.rot_tol
        if reached or self._steps >= self.max_steps:
            return None
        self._steps += 1
        a = np.zeros(7)
        a[:3] = np.clip(err * self.gain, -self.max_speed, self.max_speed)
        if self.rotation is not None:
            a[3:6] = self.rotation(env)
        a[6] = self.gripper
        return a


@dataclass
class Gripper(Primitive):
    """Hold the arm still for ``steps`` steps with the gripper commanded to ``value``: :data:`CLOSE` or
    :data:`OPEN` to grasp or release (the default 12 steps let the fingers close on an object before the arm
    moves on), or the current command to wait in place."""

    value: float
    steps: int = 12
    _n: int = field(default=0, init=False, repr=False)

    def start(self, env: LiberoEnv) -> None:
        self._n = 0

    def act(self, env: LiberoEnv) -> Vec | None:
        if self._n >= self.steps:
            return None
        self._n += 1
        a = np.zeros(7)
        a[6] = self.value
        return a


@dataclass
class MovePose(Primitive):
    """P-control of the grip site to a position *and* a pointing-down orientation with a given finger angle.

    ``angle`` (evaluated at start, or every step with ``track``) is the finger axis' heading in the table
    plane; with ``symmetric`` the gripper takes the equivalent heading (mod pi) nearest its current one.
    ``tilt`` tilts the gripper about its finger axis (see :func:`~mapvla.experts.geometry.down_frame`). Ends
    when within ``tol`` metres and ``ang_tol`` radians, when ``until(env)`` holds, when stalled
    (``stall_steps``), or after ``max_steps``. A ``tol`` of 0 with ``until`` makes a push that ends on the
    scene's state (a joint's position), not on where the gripper got to.
    """

    target: Target
    angle: Callable[[LiberoEnv], float]
    gripper: float = OPEN
    tilt: float | Callable[[LiberoEnv], float] = 0.0
    until: Callable[[LiberoEnv], bool] | None = None
    gain: float = 12.0
    max_speed: float = 1.0
    tol: float = 0.01
    ang_tol: float = 0.06
    max_steps: int = 200
    track: bool = False
    symmetric: bool = True
    rot_gain: float = 1.5
    max_rot: float = 0.5
    stall_steps: int = 0  # > 0: also end once the gripper has moved < 1.5 mm over this many steps
    _goal: Vec | None = field(default=None, init=False, repr=False)
    _trail: list = field(default_factory=list, init=False, repr=False)
    _angle: float = field(default=0.0, init=False, repr=False)
    _tilt: float = field(default=0.0, init=False, repr=False)
    _steps: int = field(default=0, init=False, repr=False)

    def _resolve(self, env: LiberoEnv) -> None:
        self._goal = np.asarray(self.target(env), dtype=np.float64)
        self._tilt = float(self.tilt(env)) if callable(self.tilt) else float(self.tilt)
        a = float(self.angle(env))
        if self.symmetric:
            a = finger_angle(env) + wrap(a - finger_angle(env), np.pi)
        self._angle = a

    def start(self, env: LiberoEnv) -> None:
        self._resolve(env)
        self._steps = 0
        self._trail = []

    def _stalled(self, env: LiberoEnv) -> bool:
        if self.stall_steps <= 0:
            return False
        self._trail.append(eef_pos(env))
        if len(self._trail) <= self.stall_steps:
            return False
        self._trail.pop(0)
        # 1.5 mm over the window: pushing against something that does not give (a part at its end stop)
        return bool(np.linalg.norm(self._trail[-1] - self._trail[0]) < 0.0015)

    def act(self, env: LiberoEnv) -> Vec | None:
        if self.track:
            self._resolve(env)
        err = self._goal - eef_pos(env)
        rot = rotation_error(down_frame(self._angle, self._tilt), grip_mat(env))
        done = np.linalg.norm(err) < self.tol and np.linalg.norm(rot) < self.ang_tol
        if (self.until is not None and self.until(env)) or self._stalled(env):
            done = True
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
    ends once ``joint`` reaches ``goal`` (or ``max_steps``). The lead (about 20 degrees) is what makes the knob
    turn: commanding the knob's current angle would only hold it.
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
        rot = rotation_error(down_frame(self._a0 + turn), grip_mat(env))
        a[3:6] = np.clip(rot * 1.5, -0.6, 0.6)
        a[6] = self.gripper
        return a
