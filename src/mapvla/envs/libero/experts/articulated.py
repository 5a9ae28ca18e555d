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
    return (
        np.asarray(sim.data.site_xmat[sim.model.site_name2id(GRIP_SITE)], dtype=np.float64)
        .reshape(3, 3)
        .copy()
    )


def body_mat(env: LiberoEnv, name: str) -> np.ndarray:
    """Orientation of a MuJoCo body, or of an object (its ``<name>_main`` body)."""
    sim = env.sim
    names = sim.model.body_names
    body = name if name in names else f"{name}_main"
    return np.asarray(sim.data.body_xmat[sim.model.body_name2id(body)], dtype=np.float64).reshape(3, 3).copy()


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


def geom_pos(env: LiberoEnv, name: str) -> Vec:
    sim = env.sim
    return np.asarray(sim.data.geom_xpos[sim.model.geom_name2id(name)], dtype=np.float64).copy()


def local_point(env: LiberoEnv, body: str, offset: Vec) -> Vec:
    """World position of a point given in a body's frame."""
    return body_pos(env, body) + body_mat(env, body) @ np.asarray(offset, dtype=np.float64)


# --------------------------------------------------------------------------- skills


def turn_knob(
    rng: np.random.Generator,
    *,
    joint: str,
    body: str,
    grip_geom: str,
    goal: float,
    name: str,
    grasp_z: float,
) -> Stage:
    """Grasp a knob's grip from above, twist it about its vertical axis until ``joint`` reaches ``goal``."""
    speed = rng.uniform(0.7, 1.0)
    hover = rng.uniform(0.06, 0.10)
    off = np.concatenate([rng.uniform(-0.004, 0.004, 2), [grasp_z + rng.uniform(-0.003, 0.003)]])
    approach = np.concatenate([rng.uniform(-0.02, 0.02, 2), [0.0]])

    def grip(env):
        return geom_pos(env, grip_geom) * [1, 1, 0] + off

    def heading(env):
        return yaw_of(body_mat(env, body))

    return Stage(
        name,
        [
            MovePose(lambda e: grip(e) + approach + [0, 0, hover], heading, OPEN, max_speed=speed, tol=0.012),
            MovePose(grip, heading, OPEN, max_speed=0.5 * speed, tol=0.005, max_steps=60),
            Gripper(CLOSE, steps=int(rng.integers(10, 14))),
            Twist(joint, lambda e: body_pos(e, body), goal=goal, lead=rng.uniform(0.3, 0.45), max_steps=90),
            Gripper(OPEN, steps=int(rng.integers(6, 10))),
            MovePose(
                lambda e: eef_pos(e) + [0, 0, rng.uniform(0.06, 0.1)],
                finger_angle,
                OPEN,
                max_speed=speed,
                tol=0.02,
                max_steps=40,
            ),
        ],
    )


def grasp_handle(
    rng: np.random.Generator,
    *,
    obj: str,
    handle: Vec,
    name: str,
    lift: float = 0.12,
    jitter: float = 0.003,
) -> Stage:
    """Grasp ``obj`` by a handle: ``handle`` is the grasp point in the object's frame; the fingers close along
    the object's local x axis (across a handle that lies in its local y-z plane)."""
    speed = rng.uniform(0.7, 1.0)
    hover = rng.uniform(0.07, 0.11)
    point = np.asarray(handle, dtype=np.float64) + [
        0.0,
        rng.uniform(-jitter, jitter),
        rng.uniform(-jitter, jitter),
    ]
    approach = np.concatenate([rng.uniform(-0.015, 0.015, 2), [0.0]])
    lift_z = lift + rng.uniform(-0.01, 0.03)

    def at(env):
        return local_point(env, obj, point)

    def heading(env):
        return yaw_of(body_mat(env, obj))

    def rise(env):  # first clear whatever the gripper just let go of
        p = eef_pos(env)
        return np.array([p[0], p[1], max(p[2], at(env)[2] + hover)])

    return Stage(
        name,
        [
            MovePose(rise, finger_angle, OPEN, max_speed=speed, tol=0.015, max_steps=40),
            MovePose(lambda e: at(e) + approach + [0, 0, hover], heading, OPEN, max_speed=speed, tol=0.012),
            MovePose(at, heading, OPEN, max_speed=0.5 * speed, tol=0.006, max_steps=70),
            Gripper(CLOSE, steps=int(rng.integers(10, 14))),
            MovePose(
                lambda e: eef_pos(e) + [0, 0, lift_z],
                finger_angle,
                CLOSE,
                max_speed=speed,
                tol=0.02,
                max_steps=50,
            ),
        ],
    )


def place_held(
    rng: np.random.Generator,
    *,
    obj: str,
    target: Target,
    release: float,
    name: str,
    carry: float = 0.12,
) -> Stage:
    """Carry a grasped ``obj`` so that its body origin comes to ``target`` + ``release`` (height), open, retreat.

    The grasp offset (object origin relative to the gripper) is measured when the stage starts.
    """
    speed = rng.uniform(0.7, 1.0)
    carry_z = carry + rng.uniform(-0.01, 0.03)
    rel = release + rng.uniform(0.0, 0.01)
    memo: dict[str, Vec] = {}

    def offset(env):
        if "off" not in memo:
            memo["off"] = body_pos(env, obj) - eef_pos(env)
            memo["target"] = np.asarray(target(env), dtype=np.float64)
        return memo["off"]

    def above(env):
        off = offset(env)
        return memo["target"] - off + [0, 0, carry_z + rel]

    def lowered(env):
        off = offset(env)
        return memo["target"] - off + [0, 0, rel]

    up = rng.uniform(0.08, 0.12)

    def retreat(env):
        return eef_pos(env) + [0, 0, up]

    return Stage(
        name,
        [
            MovePose(above, finger_angle, CLOSE, max_speed=speed, tol=0.015),
            MovePose(lowered, finger_angle, CLOSE, max_speed=0.5 * speed, tol=0.008, max_steps=70),
            Gripper(OPEN, steps=int(rng.integers(8, 12))),
            MovePose(retreat, finger_angle, OPEN, max_speed=speed, tol=0.01, max_steps=50),
        ],
    )


# --------------------------------------------------------------------------- task experts

STOVE_ON = 0.5  # FlatStove.turn_on: joint >= 0.5 rad
MOKA_HANDLE = (0.0, 0.068, 0.04)  # grasp point on a moka pot's handle, in the pot's frame


@register
class StoveOnMokaPot(ScriptedExpert):
    """Task 2: turn on the stove (twist its knob past 0.5 rad) and put the moka pot on it."""

    task_id = 2

    def plan(self, env, rng: np.random.Generator) -> list[Stage]:
        def cook(env):
            return site_pos(env, "flat_stove_1_cook_region") + np.concatenate(
                [rng.uniform(-0.015, 0.015, 2), [0.0]]
            )

        burner_top = 0.025  # burner plate top above the cook region site
        return [
            turn_knob(
                rng,
                joint="flat_stove_1_button",
                body="flat_stove_1_button",
                grip_geom="flat_stove_1_g19",
                goal=rng.uniform(0.75, 1.0),
                name="turn on stove",
                grasp_z=0.94,
            ),
            grasp_handle(rng, obj="moka_pot_1", handle=MOKA_HANDLE, name="grasp moka pot"),
            place_held(
                rng,
                obj="moka_pot_1",
                target=cook,
                release=burner_top + 0.066 + 0.012,
                name="place moka pot on stove",
            ),
        ]


@register
class BothMokaPotsOnStove(ScriptedExpert):
    """Task 8: put both moka pots on the stove (which must be on: all evaluation init states start with the
    knob already past 0.5 rad, so the knob is turned only if it starts below that).

    The pots go side by side on the 15 cm cook region, offset diagonally so that the hand lowering the second
    pot clears the first one's lid and handle.
    """

    task_id = 8

    def plan(self, env, rng: np.random.Generator) -> list[Stage]:
        jit = rng.uniform(-0.008, 0.008, 4)
        slots = {
            "moka_pot_1": np.array([-0.045 + jit[0], 0.035 + jit[1], 0.0]),
            "moka_pot_2": np.array([0.045 + jit[2], -0.035 + jit[3], 0.0]),
        }
        release = 0.025 + 0.066 + 0.012
        stages = []
        if joint_qpos(env, "flat_stove_1_button") < STOVE_ON:
            stages.append(
                turn_knob(
                    rng,
                    joint="flat_stove_1_button",
                    body="flat_stove_1_button",
                    grip_geom="flat_stove_1_g19",
                    goal=rng.uniform(0.75, 1.0),
                    name="turn on stove",
                    grasp_z=0.94,
                )
            )
        for i, pot in enumerate(["moka_pot_1", "moka_pot_2"]):

            def slot(env, pot=pot):
                return site_pos(env, "flat_stove_1_cook_region") + slots[pot]

            which = ["first", "second"][i]
            stages.append(grasp_handle(rng, obj=pot, handle=MOKA_HANDLE, name=f"grasp {which} moka pot"))
            stages.append(
                place_held(
                    rng, obj=pot, target=slot, release=release, name=f"place {which} moka pot on stove"
                )
            )
        return stages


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
