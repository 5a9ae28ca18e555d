"""Privileged-state scripted experts: the building blocks.

An expert is a list of *stages* (the task's sub-goals, e.g. "grasp the soup", "soup into basket"), each a list
of *primitives* (move to a pose, close the gripper, wait). Primitives read object poses and joint positions
straight from the simulator, so the expert needs no vision. Every expert is randomised by the ``rng`` it is
reset with (approach offsets, speeds, heights), so that demonstrations of one task are varied, as human ones
are, yet reproducible from the seed.

The action space is LIBERO's OSC_POSE: ``a[:3]`` is a position delta (1.0 = 5 cm per step, clipped to
[-1, 1]), ``a[3:6]`` a rotation delta (1.0 = 0.5 rad), ``a[6]`` the gripper (-1 open, +1 closed).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from mapvla.envs.libero.env import LiberoEnv

OPEN, CLOSE = -1.0, 1.0

Vec = np.ndarray
Target = Callable[["LiberoEnv"], Vec]


def body_pos(env: LiberoEnv, name: str) -> Vec:
    """World position of an object (robosuite observable ``<name>_pos``) or of any MuJoCo body."""
    key = f"{name}_pos"
    if key in env.raw_obs:
        return np.asarray(env.raw_obs[key], dtype=np.float64).copy()
    sim = env.sim
    return np.asarray(sim.data.body_xpos[sim.model.body_name2id(name)], dtype=np.float64).copy()


def site_pos(env: LiberoEnv, name: str) -> Vec:
    sim = env.sim
    return np.asarray(sim.data.site_xpos[sim.model.site_name2id(name)], dtype=np.float64).copy()


def joint_qpos(env: LiberoEnv, name: str) -> float:
    sim = env.sim
    return float(sim.data.qpos[sim.model.get_joint_qpos_addr(name)])


def eef_pos(env: LiberoEnv) -> Vec:
    return np.asarray(env.raw_obs["robot0_eef_pos"], dtype=np.float64).copy()


def gripper_width(env: LiberoEnv) -> float:
    q = env.raw_obs["robot0_gripper_qpos"]
    return float(q[0] - q[1])


# --------------------------------------------------------------------------- orientation helpers
#
# Rotations are 3x3 matrices in the world frame; quaternions are (x, y, z, w) as robosuite writes them.
# The gripper points down when its frame is ``TOP_DOWN`` (180 degrees about world x, the robot's start
# orientation up to a few degrees); ``top_down(yaw)`` turns that about world z. The fingers close along the
# gripper frame's y axis, so at yaw 0 they close along world y.

TOP_DOWN = np.diag([1.0, -1.0, -1.0])


def quat_to_mat(quat: Vec) -> Vec:
    """(x, y, z, w) quaternion -> rotation matrix."""
    x, y, z, w = np.asarray(quat, dtype=np.float64) / np.linalg.norm(quat)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rot_z(angle: float) -> Vec:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_axis(axis: Vec, angle: float) -> Vec:
    """Rotation by ``angle`` about the unit vector ``axis`` (Rodrigues)."""
    k = np.asarray(axis, dtype=np.float64)
    k = k / np.linalg.norm(k)
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


def rotvec_of(mat: Vec) -> Vec:
    """Rotation matrix -> rotation vector (axis times angle, angle in [0, pi])."""
    m = np.asarray(mat, dtype=np.float64)
    cos = np.clip((np.trace(m) - 1.0) / 2.0, -1.0, 1.0)
    angle = float(np.arccos(cos))
    v = np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])
    if angle < 1e-9:
        return 0.5 * v
    if np.pi - angle < 1e-6:  # half turn: the axis is the dominant column of (m + I) / 2
        b = (m + np.eye(3)) / 2.0
        axis = b[:, int(np.argmax(np.diag(b)))]
        return axis / np.linalg.norm(axis) * angle
    return v / (2.0 * np.sin(angle)) * angle


def rotation_error(target: Vec, current: Vec) -> Vec:
    """World-frame rotation vector that turns ``current`` into ``target`` (``target = R(err) @ current``)."""
    return rotvec_of(np.asarray(target) @ np.asarray(current).T)


def top_down(yaw: float = 0.0) -> Vec:
    """Gripper pointing down, turned by ``yaw`` about world z (yaw 0: fingers close along world y)."""
    return rot_z(yaw) @ TOP_DOWN


def wrap_half_turn(angle: float) -> float:
    """Wrap an angle to [-pi/2, pi/2): a parallel gripper is the same after half a turn."""
    return float((angle + np.pi / 2) % np.pi - np.pi / 2)


#: Top-down yaws the wrist reaches comfortably (its last joint starts near the middle of its range).
YAW_RANGE = (-2.4, 1.9)


def closing_yaw(direction: Vec, near: float | None = None) -> float:
    """Top-down yaw at which the fingers close along the horizontal ``direction``: in [-pi/2, pi/2), or,
    given ``near``, the equivalent yaw (half turns apart) within :data:`YAW_RANGE` closest to ``near``."""
    yaw = wrap_half_turn(float(np.arctan2(direction[1], direction[0])) - np.pi / 2)
    if near is None:
        return yaw
    options = [y for y in (yaw - np.pi, yaw, yaw + np.pi) if YAW_RANGE[0] <= y <= YAW_RANGE[1]]
    return float(min(options, key=lambda y: abs(y - near)))


def eef_mat(env: LiberoEnv) -> Vec:
    return quat_to_mat(env.raw_obs["robot0_eef_quat"])


def eef_yaw(env: LiberoEnv) -> float:
    """Heading of the gripper frame's x axis about world z (0 at the start orientation)."""
    m = eef_mat(env)
    return float(np.arctan2(m[1, 0], m[0, 0]))


def body_mat(env: LiberoEnv, name: str) -> Vec:
    """World orientation of an object (its ``<name>_quat`` observable) or of any MuJoCo body."""
    key = f"{name}_quat"
    if key in env.raw_obs:
        return quat_to_mat(env.raw_obs[key])
    sim = env.sim
    return np.asarray(sim.data.body_xmat[sim.model.body_name2id(name)], dtype=np.float64).reshape(3, 3).copy()


@dataclass
class Orient:
    """A rotation action (for ``MoveTo.rotation``): P-control of the gripper towards ``target(env)``, a 3x3
    world rotation. ``target`` is evaluated once, at the first call after :meth:`reset`, unless ``track``.

    ``gain`` is action per radian of error (1.0 action = 0.5 rad commanded per step); ``max_speed`` clips it.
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


class Primitive:
    """One step generator of an expert stage. ``act`` returns an action or ``None`` when finished."""

    def start(self, env: LiberoEnv) -> None:  # called once, when the primitive becomes active
        pass

    def act(self, env: LiberoEnv) -> Vec | None:
        raise NotImplementedError


@dataclass
class MoveTo(Primitive):
    """P-control of the end effector to a target position (optionally a fixed yaw delta), gripper held.

    ``target`` is evaluated once at start unless ``track`` is set (then every step, for moving targets).
    Ends when within ``tol`` metres, or after ``max_steps``.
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
    """Hold still and open or close the gripper for ``steps`` steps."""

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
class Rotate(Primitive):
    """Rotate the end effector with a constant rotation action until ``done(env)`` or ``max_steps``."""

    rotation: Vec
    gripper: float = OPEN
    done: Callable[[LiberoEnv], bool] | None = None
    max_steps: int = 40
    _n: int = field(default=0, init=False, repr=False)

    def start(self, env: LiberoEnv) -> None:
        self._n = 0

    def act(self, env: LiberoEnv) -> Vec | None:
        if self._n >= self.max_steps or (self.done is not None and self.done(env)):
            return None
        self._n += 1
        a = np.zeros(7)
        a[3:6] = self.rotation
        a[6] = self.gripper
        return a


@dataclass
class Stage:
    name: str
    primitives: list[Primitive]


class ScriptedExpert:
    """Runs a task's stages in order; ``act`` returns ``(action, stage index)``; ``done`` when all ran.

    Subclasses implement :meth:`plan`, which builds the stages for one episode from the current scene and
    the episode's ``rng``.
    """

    #: LIBERO suite and task id this expert solves.
    suite: str = "libero_10"
    task_id: int = -1

    def __init__(self) -> None:
        self.stages: list[Stage] = []
        self._stage = 0
        self._prim = 0
        self._started = False
        self.rng = np.random.default_rng(0)

    @property
    def stage_names(self) -> list[str]:
        return [s.name for s in self.stages]

    def plan(self, env: LiberoEnv, rng: np.random.Generator) -> list[Stage]:
        raise NotImplementedError

    def reset(self, env: LiberoEnv, rng: np.random.Generator) -> None:
        self.rng = rng
        self.stages = self.plan(env, rng)
        self._stage = 0
        self._prim = 0
        self._started = False

    @property
    def done(self) -> bool:
        return self._stage >= len(self.stages)

    @property
    def stage(self) -> int:
        return min(self._stage, len(self.stages) - 1)

    def act(self, env: LiberoEnv) -> tuple[Vec, int]:
        while not self.done:
            prims = self.stages[self._stage].primitives
            if self._prim >= len(prims):
                self._stage += 1
                self._prim = 0
                self._started = False
                continue
            prim = prims[self._prim]
            if not self._started:
                prim.start(env)
                self._started = True
            a = prim.act(env)
            if a is None:
                self._prim += 1
                self._started = False
                continue
            return np.clip(a, -1.0, 1.0), self._stage
        a = np.zeros(7)
        a[6] = OPEN
        return a, len(self.stages) - 1


# --------------------------------------------------------------------------- common skills


def jitter(rng: np.random.Generator, scale: float, dim: int = 3) -> Vec:
    return rng.uniform(-scale, scale, size=dim)


def pick_and_place(
    obj: str,
    place: Target,
    rng: np.random.Generator,
    *,
    grasp_dz: float = 0.0,
    hover: float = 0.10,
    carry_z: float = 0.25,
    release_z: float = 0.15,
    grasp_name: str | None = None,
    place_name: str | None = None,
) -> list[Stage]:
    """Two stages: grasp ``obj`` (approach from above, descend, close, lift) and place it at ``place``.

    Heights: the grasp point is ``grasp_dz`` above the object's body origin; the object is carried at
    ``carry_z`` and released at ``release_z`` above the place point (so it clears rims on the way).
    Each episode draws small offsets, heights and a speed from ``rng``.
    """
    speed = rng.uniform(0.7, 1.0)
    gain = rng.uniform(10.0, 14.0)
    off = np.concatenate([jitter(rng, 0.006, 2), [0.0]])
    approach = np.concatenate([jitter(rng, 0.02, 2), [0.0]])
    hov = hover + rng.uniform(-0.02, 0.03)
    carry = carry_z + rng.uniform(-0.01, 0.03)
    release = release_z + rng.uniform(-0.01, 0.01)
    memo: dict[str, Vec] = {}

    def above_obj(env):
        return body_pos(env, obj) + off + approach + [0, 0, hov + grasp_dz]

    def at_obj(env):
        return body_pos(env, obj) + off + [0, 0, grasp_dz]

    def place_point(env):
        if "place" not in memo:
            memo["place"] = np.asarray(place(env), dtype=np.float64)
        return memo["place"]

    def lifted(env):
        return eef_pos(env) * [1, 1, 0] + [0, 0, place_point(env)[2] + carry]

    def above_place(env):
        return place_point(env) + [0, 0, carry]

    def lowered(env):
        return place_point(env) + [0, 0, release]

    def retreat(env):
        return eef_pos(env) + [0, 0, 0.08]

    grasp = Stage(
        grasp_name or f"grasp {obj}",
        [
            MoveTo(above_obj, OPEN, gain=gain, max_speed=speed, tol=0.015),
            MoveTo(at_obj, OPEN, gain=gain, max_speed=0.6 * speed, tol=0.008, max_steps=80),
            Gripper(CLOSE, steps=int(rng.integers(10, 14))),
            MoveTo(lifted, CLOSE, gain=gain, max_speed=speed, tol=0.02, max_steps=60),
        ],
    )
    put = Stage(
        place_name or f"place {obj}",
        [
            MoveTo(above_place, CLOSE, gain=gain, max_speed=speed, tol=0.015),
            MoveTo(lowered, CLOSE, gain=gain, max_speed=0.6 * speed, tol=0.01, max_steps=60),
            Gripper(OPEN, steps=int(rng.integers(8, 12))),
            MoveTo(retreat, OPEN, gain=gain, max_speed=speed, tol=0.02, max_steps=40),
        ],
    )
    return [grasp, put]


# --------------------------------------------------------------------------- oriented grasp and place
#
# ``pick_and_place`` above keeps the start orientation and places the gripper; the skills below also turn the
# gripper (``yaw``) and place the *object*: while carrying they servo the held object's reference point (for
# example the body origin that LIBERO's goal predicates test) onto the goal, so an off-centre grasp (a mug
# held by its rim) still lands where it should.


@dataclass(frozen=True)
class Style:
    """One episode's motion style: speed limit and P gain (drawn once per episode, shared by its stages)."""

    speed: float
    gain: float

    @classmethod
    def draw(cls, rng: np.random.Generator) -> Style:
        return cls(speed=float(rng.uniform(0.7, 1.0)), gain=float(rng.uniform(10.0, 14.0)))


def yaw_orient(yaw: Callable[[LiberoEnv], float], gain: float = 2.0, max_speed: float = 0.5) -> Orient:
    """An :class:`Orient` to the top-down orientation turned by ``yaw(env)`` (evaluated once per use)."""
    return Orient(lambda env: top_down(yaw(env)), gain=gain, max_speed=max_speed)


def grasp_stage(
    name: str,
    grasp_point: Target,
    rng: np.random.Generator,
    style: Style,
    *,
    yaw: Callable[[LiberoEnv], float] | None = None,
    hover: float = 0.10,
    lift: float = 0.10,
    approach: float = 0.02,
    offset: float = 0.004,
    descend_speed: float = 0.6,
    close_steps: tuple[int, int] = (10, 14),
    rot_tol: float = 0.06,
    clear_of: str | None = None,
    pregrasp: float = 0.035,
) -> Stage:
    """Approach ``grasp_point`` from above (turned to ``yaw`` on the way), descend, close, lift by ``lift``.

    The descent first lines the gripper up over the grasp point ``pregrasp`` (plus a little) above it, then
    goes straight down, so an approach from off to the side cannot bring a finger down on the object.

    ``grasp_point(env)`` is where the gripper site should be when the fingers close; it is evaluated at the
    start of each primitive (so it follows an object nudged on the way), the approach point at every step
    (objects may still be settling when an episode starts). With ``clear_of`` (the grasped object's name)
    the approach point is raised above the other objects around the grasp point, so the fingers do not come
    down on a tall neighbour, and on the way there the gripper keeps above what lies under it.
    Randomised per episode: a small offset of the grasp point, the approach point's offset and height, the
    lift height, the closing time.
    """
    off = np.concatenate([jitter(rng, offset, 2), [0.0]])
    appr = np.concatenate([jitter(rng, approach, 2), [0.0]])
    hov = hover + rng.uniform(-0.02, 0.03)
    lift_h = lift + rng.uniform(-0.01, 0.03)
    pre_h = pregrasp + rng.uniform(0.0, 0.015)
    memo: dict[str, Vec] = {}

    def rot(track: bool = False) -> Orient | None:
        if yaw is None:
            return None
        o = yaw_orient(yaw)
        o.track = track
        return o

    def above(env):
        p = grasp_point(env) + off + appr + [0, 0, hov]
        if clear_of is not None:
            p[2] = max(p[2], clear_height(env, clear_of, p - [0, 0, hov]) + 0.04)
            # on the way, stay above whatever is under the gripper (a basket's rim, say)
            p[2] = max(p[2], gripper_floor(env, eef_pos(env), eef_mat(env)[:, 1], clear_of, margin=0.02))
        return p

    def over(env):
        return grasp_point(env) + off + [0, 0, min(pre_h, hov)]

    def at(env):
        memo["grasp"] = grasp_point(env) + off
        return memo["grasp"]

    def lifted(env):
        return eef_pos(env) * [1, 1, 0] + [0, 0, memo["grasp"][2] + lift_h]

    return Stage(
        name,
        [
            MoveTo(
                above,
                OPEN,
                gain=style.gain,
                max_speed=style.speed,
                tol=0.015,
                rotation=rot(track=True),
                rot_tol=None if yaw is None else rot_tol,
                max_steps=150,
                track=True,
            ),
            MoveTo(
                over,
                OPEN,
                gain=style.gain,
                max_speed=descend_speed * style.speed,
                tol=0.006,
                max_steps=80,
                rotation=rot(),
            ),
            MoveTo(
                at,
                OPEN,
                gain=style.gain,
                max_speed=descend_speed * style.speed,
                tol=0.008,
                max_steps=100,
                rotation=rot(),
            ),
            Gripper(CLOSE, steps=int(rng.integers(*close_steps))),
            MoveTo(lifted, CLOSE, gain=style.gain, max_speed=style.speed, tol=0.02, max_steps=60, rotation=rot()),
        ],
    )


def place_stage(
    name: str,
    held: Target,
    goal: Target,
    rng: np.random.Generator,
    style: Style,
    *,
    carry: float = 0.15,
    release: float = 0.02,
    yaw: Callable[[LiberoEnv], float] | None = None,
    jitter_xy: float = 0.0,
    descend_speed: float = 0.5,
    retreat: float = 0.08,
    open_steps: tuple[int, int] = (8, 12),
    place_tol: float = 0.008,
    max_hold_dist: float = 0.15,
    clear_of: str | None = None,
) -> Stage:
    """Carry the held object so that its reference point ``held(env)`` reaches ``goal(env)`` and let go.

    The object is raised (straight up) until ``held`` is ``carry`` above the goal, moved across at that
    height, lowered until ``held`` is ``release`` above the goal, released, and the gripper backs off upwards
    by ``retreat``. ``goal`` is evaluated once (when the stage starts); ``jitter_xy`` adds a random offset.
    With ``clear_of`` (the held object's name) the release point is raised where the open gripper would
    otherwise come down on a neighbour (then the object drops the rest of the way).
    If ``held`` is farther than ``max_hold_dist`` from the gripper (the grasp failed), the moves end at once.
    Randomised per episode: carry and release heights, the goal offset, the opening time.
    """
    carry_h = carry + rng.uniform(-0.01, 0.03)
    release_h = release + rng.uniform(-0.003, 0.006)
    goal_off = np.concatenate([jitter(rng, jitter_xy, 2), [0.0]]) if jitter_xy > 0 else np.zeros(3)
    memo: dict[str, Vec] = {}

    def goal_point(env):
        if "goal" not in memo:
            memo["goal"] = np.asarray(goal(env), dtype=np.float64) + goal_off
        return memo["goal"]

    def servo(dz: float, rise_only: bool = False, keep_clear: bool = False):
        def target(env):
            ref = held(env)
            if np.linalg.norm(ref - eef_pos(env)) > max_hold_dist:
                return eef_pos(env)  # the object is not in the hand: stop here (the stage then lets go)
            err = goal_point(env) + [0, 0, dz] - ref
            if rise_only:
                err[:2] = 0.0
                err[2] = max(err[2], 0.0)
            goal = eef_pos(env) + err
            if keep_clear and clear_of is not None:
                if "floor" not in memo:  # once, at the start of the descent (the goal is fixed by then)
                    memo["floor"] = np.array([gripper_floor(env, goal, eef_mat(env)[:, 1], clear_of)])
                goal[2] = max(goal[2], float(memo["floor"][0]))
            return goal

        return target

    def rot() -> Orient | None:
        return None if yaw is None else yaw_orient(yaw)

    def up(env):
        return eef_pos(env) + [0, 0, retreat]

    return Stage(
        name,
        [
            MoveTo(
                servo(carry_h, rise_only=True),
                CLOSE,
                gain=style.gain,
                max_speed=style.speed,
                tol=0.02,
                max_steps=60,
                track=True,
                rotation=rot(),
            ),
            MoveTo(
                servo(carry_h),
                CLOSE,
                gain=style.gain,
                max_speed=style.speed,
                tol=0.015,
                max_steps=150,
                track=True,
                rotation=rot(),
            ),
            MoveTo(
                servo(release_h, keep_clear=True),
                CLOSE,
                gain=style.gain,
                max_speed=descend_speed * style.speed,
                tol=place_tol,
                max_steps=80,
                track=True,
                rotation=rot(),
            ),
            Gripper(OPEN, steps=int(rng.integers(*open_steps))),
            MoveTo(up, OPEN, gain=style.gain, max_speed=style.speed, tol=0.02, max_steps=40),
        ],
    )


# --------------------------------------------------------------------------- clearance of a top-down grasp
#
# A top-down grasp is chosen among candidates (grasp point, closing axis) by how far the open gripper stays
# from other objects when it sits at the grasp point. The gripper is modelled by three boxes in its own frame
# (``a`` across the closing axis, ``b`` along it, ``z`` up from the gripper site), measured from the Panda
# collision meshes: the two open fingers and the hand above them.

GRIPPER_PARTS = np.array(
    [
        [[-0.009, -0.065, -0.010], [0.013, -0.039, 0.045]],  # finger
        [[-0.009, 0.039, -0.010], [0.013, 0.065, 0.045]],  # finger
        [[-0.026, -0.100, 0.030], [0.037, 0.104, 0.123]],  # hand
    ]
)
ROBOT_PREFIXES = ("robot0_", "gripper0_", "mount0_")


def obstacle_boxes(env: LiberoEnv, exclude: str | None, z_lo: float, z_hi: float = np.inf) -> np.ndarray:
    """World AABBs ``(n, 2, 3)`` of collision geoms (not the robot's, not in ``exclude``'s body tree, nothing
    larger than a metre) that reach into the height band ``[z_lo, z_hi]``."""
    import mujoco

    m, d = env.sim.model._model, env.sim.data._data
    skip_root = -1
    if exclude is not None:
        skip_root = int(m.body_rootid[env.robosuite_env.obj_body_id[exclude]])
    boxes = []
    for g in range(m.ngeom):
        if not (m.geom_contype[g] or m.geom_conaffinity[g]):
            continue
        b = int(m.geom_bodyid[g])
        if int(m.body_rootid[b]) == skip_root:
            continue
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or ""
        if name.startswith(ROBOT_PREFIXES):
            continue
        rot = d.geom_xmat[g].reshape(3, 3)
        centre = d.geom_xpos[g] + rot @ m.geom_aabb[g][:3]
        half = np.abs(rot) @ m.geom_aabb[g][3:]
        lo, hi = centre - half, centre + half
        if hi[2] < z_lo or lo[2] > z_hi or np.any(half > 0.5):  # floor, walls, table tops
            continue
        boxes.append([lo, hi])
    return np.asarray(boxes, dtype=np.float64).reshape(-1, 2, 3)


def box_distance_xy(points: Vec, boxes: np.ndarray) -> np.ndarray:
    """Horizontal distance ``(n_points, n_boxes)`` from points ``(n, >=2)`` to AABBs (0 inside)."""
    pts = np.atleast_2d(points)[:, None, :2]
    gap = np.maximum(np.maximum(boxes[None, :, 0, :2] - pts, pts - boxes[None, :, 1, :2]), 0.0)
    return np.linalg.norm(gap, axis=-1)


def gripper_clearance(point: Vec, axis: Vec, boxes: np.ndarray, grid: int = 5) -> float:
    """Smallest horizontal distance from the open gripper at ``point`` (fingers closing along ``axis``) to
    the obstacle boxes that overlap each gripper part in height (inf when none do)."""
    if len(boxes) == 0:
        return float("inf")
    b = np.asarray(axis, dtype=np.float64) * [1, 1, 0]
    b = b / np.linalg.norm(b)
    a = np.array([-b[1], b[0], 0.0])
    best = np.inf
    t = np.linspace(0.0, 1.0, grid)
    for lo, hi in GRIPPER_PARTS:
        z0, z1 = point[2] + lo[2], point[2] + hi[2]
        near = boxes[(boxes[:, 1, 2] >= z0) & (boxes[:, 0, 2] <= z1)]
        if len(near) == 0:
            continue
        ua = lo[0] + (hi[0] - lo[0]) * t
        ub = lo[1] + (hi[1] - lo[1]) * t
        pts = point[None, None, :] + ua[:, None, None] * a + ub[None, :, None] * b
        best = min(best, float(box_distance_xy(pts.reshape(-1, 3), near).min()))
    return best


def choose_grasp(
    env: LiberoEnv,
    obj: str | None,
    candidates: list[tuple[Vec, Vec, float]],
    *,
    want: float = 0.015,
) -> tuple[Vec, Vec]:
    """Pick among ``(point, closing axis, cost)`` candidates: the cheapest one whose gripper clearance
    reaches ``want`` (metres), else the one with the largest clearance. The gripper descends vertically,
    so everything above the fingertips counts as an obstacle."""
    if not candidates:
        raise ValueError(f"{obj}: no grasp candidates")
    z_lo = min(float(p[2]) for p, _, _ in candidates) + GRIPPER_PARTS[:, 0, 2].min() + 0.002
    boxes = obstacle_boxes(env, obj, z_lo)
    best, best_score = None, -np.inf
    for p, u, cost in candidates:
        clear = gripper_clearance(np.asarray(p, dtype=np.float64), u, boxes)
        score = min(clear, want) - cost
        if score > best_score:
            best, best_score = (np.asarray(p, dtype=np.float64), np.asarray(u, dtype=np.float64)), score
    return best


def clear_height(env: LiberoEnv, obj: str | None, point: Vec, radius: float = 0.12) -> float:
    """Top of the tallest obstacle within ``radius`` (horizontally) of ``point``; -inf when there is none."""
    boxes = obstacle_boxes(env, obj, float(point[2]) - 0.005)
    if len(boxes) == 0:
        return -np.inf
    near = box_distance_xy(point, boxes)[0] < radius
    return float(boxes[near, 1, 2].max()) if np.any(near) else -np.inf


def gripper_floor(env: LiberoEnv, point: Vec, axis: Vec, exclude: str | None, margin: float = 0.01) -> float:
    """Lowest gripper-site height at ``point`` (xy; fingers closing along ``axis``) at which every gripper
    part stays ``margin`` above the obstacles under it (other than ``exclude``'s body tree); -inf if none."""
    boxes = obstacle_boxes(env, exclude, -np.inf)
    if len(boxes) == 0:
        return -np.inf
    b = np.asarray(axis, dtype=np.float64) * [1, 1, 0]
    b = b / np.linalg.norm(b)
    a = np.array([-b[1], b[0], 0.0])
    t = np.linspace(0.0, 1.0, 5)
    floor = -np.inf
    for lo, hi in GRIPPER_PARTS:
        ua = lo[0] + (hi[0] - lo[0]) * t
        ub = lo[1] + (hi[1] - lo[1]) * t
        pts = np.asarray(point)[None, None, :] + ua[:, None, None] * a + ub[None, :, None] * b
        under = (box_distance_xy(pts.reshape(-1, 3), boxes) < 0.005).any(axis=0)
        if np.any(under):
            floor = max(floor, float(boxes[under, 1, 2].max()) - lo[2] + margin)
    return floor
