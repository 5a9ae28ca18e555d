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


def rot_axis(u: Vec, a: float) -> np.ndarray:
    """Rotation by ``a`` about the unit axis ``u`` (Rodrigues)."""
    u = np.asarray(u, dtype=np.float64)
    k = np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])
    return np.eye(3) + np.sin(a) * k + (1.0 - np.cos(a)) * (k @ k)


def gripper_mat(angle: float, tilt: float = 0.0) -> np.ndarray:
    """:func:`down_mat` tilted by ``tilt`` about the finger axis (positive tilts the fingertips towards the
    finger axis rotated by +90 degrees, e.g. towards +y for ``angle = 0``)."""
    r = down_mat(angle)
    if tilt == 0.0:
        return r
    return rot_axis([np.cos(angle), np.sin(angle), 0.0], tilt) @ r


def finger_dir(angle: float, tilt: float = 0.0) -> Vec:
    """Unit vector along the fingers (from the hand to the fingertips)."""
    return gripper_mat(angle, tilt)[:, 2]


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
    ``tilt`` tilts the gripper about its finger axis (see :func:`gripper_mat`). Ends when within ``tol``
    metres and ``ang_tol`` radians, when ``until(env)`` holds, when stalled (``stall_steps``), or after
    ``max_steps``.
    """

    target: Target
    angle: Callable[[LiberoEnv], float]
    gripper: float = OPEN
    tilt: float = 0.0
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
        self._trail = []

    def _stalled(self, env: LiberoEnv) -> bool:
        if self.stall_steps <= 0:
            return False
        self._trail.append(eef_pos(env))
        if len(self._trail) <= self.stall_steps:
            return False
        self._trail.pop(0)
        return bool(np.linalg.norm(self._trail[-1] - self._trail[0]) < 0.0015)

    def act(self, env: LiberoEnv) -> Vec | None:
        if self.track:
            self._resolve(env)
        err = self._goal - eef_pos(env)
        rot = axis_angle(gripper_mat(self._angle, self.tilt) @ eef_mat(env).T)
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


def geom_box(env: LiberoEnv, name: str) -> tuple[Vec, Vec]:
    """World-axis-aligned bounds ``(lo, hi)`` of a box geom."""
    sim = env.sim
    g = sim.model.geom_name2id(name)
    r = np.asarray(sim.data.geom_xmat[g], dtype=np.float64).reshape(3, 3)
    half = np.abs(r) @ np.asarray(sim.model.geom_size[g], dtype=np.float64)
    c = np.asarray(sim.data.geom_xpos[g], dtype=np.float64)
    return c - half, c + half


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


def grasp_stage(
    rng: np.random.Generator,
    *,
    at: Target,
    heading: Callable[[LiberoEnv], float],
    name: str,
    lift: float = 0.12,
    hover: float = 0.09,
) -> Stage:
    """Grasp at the point ``at(env)`` with the finger axis at ``heading(env)``: rise clear of whatever the
    gripper last touched, hover above the point, descend, close, lift."""
    speed = rng.uniform(0.7, 1.0)
    hov = hover + rng.uniform(-0.02, 0.02)
    approach = np.concatenate([rng.uniform(-0.015, 0.015, 2), [0.0]])
    lift_z = lift + rng.uniform(-0.01, 0.03)

    def rise(env):
        p = eef_pos(env)
        return np.array([p[0], p[1], max(p[2], at(env)[2] + hov)])

    return Stage(
        name,
        [
            MovePose(rise, finger_angle, OPEN, max_speed=speed, tol=0.015, max_steps=40),
            MovePose(lambda e: at(e) + approach + [0, 0, hov], heading, OPEN, max_speed=speed, tol=0.012),
            MovePose(at, heading, OPEN, max_speed=0.5 * speed, tol=0.006, max_steps=70),
            Gripper(CLOSE, steps=int(rng.integers(10, 14))),
            MovePose(
                lambda e: eef_pos(e) + [0, 0, lift_z], finger_angle, CLOSE, max_speed=speed, tol=0.02, max_steps=50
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
    point = np.asarray(handle, dtype=np.float64) + [0.0, rng.uniform(-jitter, jitter), rng.uniform(-jitter, jitter)]
    return grasp_stage(
        rng,
        at=lambda env: local_point(env, obj, point),
        heading=lambda env: yaw_of(body_mat(env, obj)),
        name=name,
        lift=lift,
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


# Bottom drawer of the white cabinet (task 3): box geoms of the drawer and of the fixed cabinet above it.
DRAWER_JOINT = "white_cabinet_1_bottom_level"
DRAWER_FLOOR = "white_cabinet_1_g38"
DRAWER_FRONT_WALL = "white_cabinet_1_g35"  # inner front wall of the drawer box
DRAWER_HANDLE = "white_cabinet_1_g40"  # the bottom drawer's handle bar
MIDDLE_HANDLE = "white_cabinet_1_g29"  # the (closed) middle drawer's handle bar, just above the open drawer
CABINET_FRONT = "white_cabinet_1_g22"  # front of the middle drawer: the plane the bottom drawer closes flush with
DRAWER_CLOSED = 0.0  # WhiteCabinet.is_close: joint > 0.0 (its range ends at 0.01)
BOWL_RADIUS = 0.054
BOWL_GRASP = (0.043, 0.0, 0.037)  # grasp point on the bowl's rim (+x side), from the bowl's origin


@register
class BowlInDrawerAndClose(ScriptedExpert):
    """Task 3: put the black bowl in the (open) bottom drawer of the cabinet and close it.

    The bottom drawer starts open (joint -0.16 to -0.14 m; closed is > 0). The bowl is grasped by its far (+x)
    rim. The open part of the drawer is barely wider than the bowl: lowered straight down, the bowl's rim
    must pass in front of the middle drawer's handle, which puts its near side over the drawer's front wall.
    So the bowl goes down just in front of that handle; if its near side lands on the wall, the bowl swings
    about the grasp (far side down, under the handle), is slid forward into the drawer and set down flat.
    The drawer is then pushed shut by its handle (see :func:`push_drawer`).
    """

    task_id = 3

    def plan(self, env, rng: np.random.Generator) -> list[Stage]:
        bowl = "akita_black_bowl_1"
        grasp = np.asarray(BOWL_GRASP) + [rng.uniform(-0.003, 0.002), 0.0, rng.uniform(-0.003, 0.003)]
        return [
            grasp_stage(
                rng, at=lambda e: body_pos(e, bowl) + grasp, heading=lambda e: 0.0, name="grasp black bowl", lift=0.12
            ),
            bowl_into_drawer(rng, bowl=bowl, name="place bowl in drawer"),
            push_drawer(rng, name="close drawer"),
        ]


def bowl_into_drawer(rng: np.random.Generator, *, bowl: str, name: str) -> Stage:
    """Lower a grasped bowl into the open bottom drawer (see :class:`BowlInDrawerAndClose`)."""
    speed = rng.uniform(0.7, 1.0)
    jx = rng.uniform(-0.012, 0.012)
    j_desc, j_final = rng.uniform(-0.002, 0.002, 2)
    high = rng.uniform(0.11, 0.15)
    memo: dict[str, Vec] = {}

    def plan_points(env):
        if "off" in memo:
            return
        floor_lo, floor_hi = geom_box(env, DRAWER_FLOOR)
        _, wall_hi = geom_box(env, DRAWER_FRONT_WALL)
        handle_lo, _ = geom_box(env, MIDDLE_HANDLE)
        front_lo, _ = geom_box(env, CABINET_FRONT)
        x = (floor_lo[0] + floor_hi[0]) / 2 + jx
        y_desc = handle_lo[1] - BOWL_RADIUS - 0.004 + j_desc
        y_final = min(front_lo[1] - BOWL_RADIUS - 0.006, max(wall_hi[1] + BOWL_RADIUS + 0.004, y_desc + 0.012))
        floor = floor_hi[2] - 0.002  # bowl origin when it rests on the drawer floor
        memo["off"] = eef_pos(env) - body_pos(env, bowl)  # gripper relative to the bowl
        memo["desc"] = np.array([x, y_desc, floor])
        memo["final"] = np.array([x, y_final + j_final, floor])

    def eef_at(key, dz):
        def f(env):
            plan_points(env)
            return memo[key] + memo["off"] + [0.0, 0.0, dz]

        return f

    def slide(env):  # forward by the planned amount from wherever the bowl got to
        return eef_pos(env) + [0.0, memo["final"][1] - memo["desc"][1], 0.0]

    up = rng.uniform(0.08, 0.12)
    return Stage(
        name,
        [
            MovePose(eef_at("desc", high), finger_angle, CLOSE, max_speed=speed, tol=0.01),
            MovePose(eef_at("desc", 0.026), finger_angle, CLOSE, max_speed=0.35 * speed, tol=0.006, max_steps=70),
            MovePose(slide, finger_angle, CLOSE, max_speed=0.3 * speed, tol=0.005, max_steps=40),
            MovePose(eef_at("final", 0.007), finger_angle, CLOSE, max_speed=0.3 * speed, tol=0.005, max_steps=50),
            Gripper(OPEN, steps=int(rng.integers(8, 12))),
            MovePose(lambda e: eef_pos(e) + [0, 0, up], finger_angle, OPEN, max_speed=speed, tol=0.01, max_steps=40),
        ],
    )


def push_drawer(rng: np.random.Generator, *, name: str) -> Stage:
    """Close the bottom drawer by pushing its handle bar with the closed gripper, in two strokes.

    The first stroke pushes with the gripper upright (finger axis along x, so the hand is thin along the push)
    until the drawer is about 9 cm from shut; further on, an upright hand would hit the middle drawer's front
    and handle, and the forearm the cabinet's top. For the last stroke the gripper tilts about its finger
    axis so that the fingertips lead, and pushes until the joint passes the closed threshold. (Tilting near
    the drawer's open position instead swings the robot's wrist into the wine rack.)
    """
    tilt = rng.uniform(np.radians(52), np.radians(62))
    speed = rng.uniform(0.6, 0.9)
    d = finger_dir(0.0, tilt)
    tip = 0.012  # grip site to fingertip along the fingers
    dx = rng.uniform(-0.02, 0.02)
    dz = rng.uniform(-0.003, 0.003)
    first = rng.uniform(0.085, 0.10)
    goal = DRAWER_CLOSED + rng.uniform(0.004, 0.007)

    def face(env):  # middle of the handle bar's front face
        lo, hi = geom_box(env, DRAWER_HANDLE)
        return np.array([(lo[0] + hi[0]) / 2 + dx, lo[1], (lo[2] + hi[2]) / 2 + dz])

    def upright(offset):
        return lambda env: face(env) + [0.0, -0.014 + offset, 0.0]

    def tilted(offset):
        return lambda env: face(env) + [0.0, offset, 0.0] - d * tip

    def q(env):
        return joint_qpos(env, DRAWER_JOINT)

    x_axis = lambda env: 0.0  # noqa: E731 - the finger axis stays along x throughout
    kw = dict(symmetric=False, ang_tol=0.08)
    pre = rng.uniform(0.03, 0.05)
    return Stage(
        name,
        [
            Gripper(CLOSE, steps=int(rng.integers(6, 10))),
            MovePose(lambda e: upright(-pre)(e) + [0, 0, 0.06], x_axis, CLOSE, max_speed=speed, tol=0.012, **kw),
            MovePose(upright(-0.01), x_axis, CLOSE, max_speed=0.6 * speed, tol=0.006, max_steps=60, **kw),
            MovePose(
                upright(0.025),
                x_axis,
                CLOSE,
                track=True,
                until=lambda e: q(e) >= -first,
                stall_steps=12,
                max_speed=0.6 * speed,
                tol=0.0,
                max_steps=120,
                **kw,
            ),
            MovePose(
                lambda e: eef_pos(e) + [0, -0.02, 0.03],
                x_axis,
                CLOSE,
                tilt=tilt,
                max_speed=speed,
                tol=0.01,
                max_steps=60,
                **kw,
            ),
            MovePose(tilted(-0.012), x_axis, CLOSE, tilt=tilt, max_speed=0.6 * speed, tol=0.006, max_steps=60, **kw),
            MovePose(
                tilted(0.02),
                x_axis,
                CLOSE,
                tilt=tilt,
                track=True,
                until=lambda e: q(e) >= goal,
                stall_steps=15,
                max_speed=0.5 * speed,
                tol=0.0,
                max_steps=100,
                **kw,
            ),
            MovePose(
                lambda e: eef_pos(e) + [0, -0.06, 0.05],
                x_axis,
                OPEN,
                tilt=tilt,
                max_speed=speed,
                tol=0.015,
                max_steps=40,
                **kw,
            ),
        ],
    )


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
