"""Experts for the libero_10 tasks with articulated objects (tasks 2, 3, 8, 9).

Besides the building blocks of :mod:`~mapvla.envs.libero.experts.base`, these need the gripper's full
orientation: :class:`MovePose` servos position and orientation together, the latter as a finger-axis heading
plus a tilt about the finger axis (fingertips leading), which lets the hand reach into the microwave and push
the drawer flush. Orientations here are those of the grip site (``gripper0_grip_site``, the frame the OSC
controller servos; its x axis is the finger axis), which is turned 90 degrees about z from the frame of
``robot0_eef_quat``. Scene geometry (handles, walls, the door) is read live from the simulator: restoring an
evaluation init state does not pin the fixtures, whose placement is drawn again at every reset.

Gripper geometry used for clearances (Panda hand, from its collision meshes): the hand spans 10.5 cm either
side of the grip site along the finger axis, 3.5 cm across it, and from 2.4 to 12.6 cm behind it along the
fingers; the fingertips end 1.4 cm beyond it.
"""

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
    rot_axis,
    rot_z,
    rotvec_of,
    site_pos,
)
from mapvla.envs.libero.experts.registry import register

if TYPE_CHECKING:
    from mapvla.envs.libero.env import LiberoEnv

GRIP_SITE = "gripper0_grip_site"

# --------------------------------------------------------------------------- geometry helpers


def grip_mat(env: LiberoEnv) -> np.ndarray:
    """Orientation of the grip site (the frame the OSC controller servos). Its local x is the finger axis."""
    sim = env.sim
    return np.asarray(sim.data.site_xmat[sim.model.site_name2id(GRIP_SITE)], dtype=np.float64).reshape(3, 3).copy()


def frame_of(env: LiberoEnv, name: str) -> np.ndarray:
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
    r = grip_mat(env)
    return float(np.arctan2(r[1, 0], r[0, 0]))


def wrap(a: float, period: float = 2 * np.pi) -> float:
    """Wrap an angle to ``[-period/2, period/2)``."""
    return float((a + period / 2) % period - period / 2)


def yaw_of(r: np.ndarray) -> float:
    """Heading of a body's local x axis in the table plane."""
    return float(np.arctan2(r[1, 0], r[0, 0]))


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
        return bool(np.linalg.norm(self._trail[-1] - self._trail[0]) < 0.0015)

    def act(self, env: LiberoEnv) -> Vec | None:
        if self.track:
            self._resolve(env)
        err = self._goal - eef_pos(env)
        rot = rotvec_of(gripper_mat(self._angle, self._tilt) @ grip_mat(env).T)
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
        rot = rotvec_of(down_mat(self._a0 + turn) @ grip_mat(env).T)
        a[3:6] = np.clip(rot * 1.5, -0.6, 0.6)
        a[6] = self.gripper
        return a


@dataclass
class Hold(Primitive):
    """Hold the gripper where it is for ``steps`` steps."""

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
    return body_pos(env, body) + frame_of(env, body) @ np.asarray(offset, dtype=np.float64)


# --------------------------------------------------------------------------- skills


def turn_knob(
    rng: np.random.Generator,
    *,
    joint: str,
    body: str,
    grip_geom: str,
    goal: float,
    name: str,
    grasp_dz: float = 0.01,
) -> Stage:
    """Grasp a knob's grip (the box geom ``grip_geom``, a fin across the knob's body ``body``) from above,
    ``grasp_dz`` above its centre, and twist it about its vertical axis until ``joint`` reaches ``goal``.

    The fingers close across the fin: along the knob body's local x axis.
    """
    speed = rng.uniform(0.7, 1.0)
    hover = rng.uniform(0.06, 0.10)
    off = np.concatenate([rng.uniform(-0.004, 0.004, 2), [grasp_dz + rng.uniform(-0.003, 0.003)]])
    approach = np.concatenate([rng.uniform(-0.02, 0.02, 2), [0.0]])
    up = rng.uniform(0.06, 0.1)

    def grip(env):
        return geom_pos(env, grip_geom) + off

    def heading(env):
        return yaw_of(frame_of(env, body))

    return Stage(
        name,
        [
            MovePose(lambda e: grip(e) + approach + [0, 0, hover], heading, OPEN, max_speed=speed, tol=0.012),
            MovePose(grip, heading, OPEN, max_speed=0.5 * speed, tol=0.005, max_steps=60),
            Gripper(CLOSE, steps=int(rng.integers(10, 14))),
            Twist(joint, lambda e: body_pos(e, body), goal=goal, lead=rng.uniform(0.3, 0.45), max_steps=90),
            Gripper(OPEN, steps=int(rng.integers(6, 10))),
            MovePose(lambda e: eef_pos(e) + [0, 0, up], finger_angle, OPEN, max_speed=speed, tol=0.02, max_steps=40),
        ],
    )


def grasp_at(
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
    return grasp_at(
        rng,
        at=lambda env: local_point(env, obj, point),
        heading=lambda env: yaw_of(frame_of(env, obj)),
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

    The grasp offset (object origin relative to the gripper) is measured when the stage starts; while
    lowering, the target follows the object's actual position, and the gripper opens once the object is
    within a few millimetres of the target (or after a short wait).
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

    def lowered(env):  # closed loop on the object itself: a grasped object swings and turns a little
        offset(env)
        return memo["target"] - (body_pos(env, obj) - eef_pos(env)) + [0, 0, rel]

    def settled(env):
        return bool(np.linalg.norm((body_pos(env, obj) - memo["target"])[:2]) < 0.006)

    up = rng.uniform(0.08, 0.12)

    def retreat(env):
        return eef_pos(env) + [0, 0, up]

    return Stage(
        name,
        [
            MovePose(above, finger_angle, CLOSE, max_speed=speed, tol=0.015),
            MovePose(lowered, finger_angle, CLOSE, track=True, max_speed=0.5 * speed, tol=0.008, max_steps=70),
            MovePose(lowered, finger_angle, CLOSE, track=True, until=settled, gain=8.0, tol=0.0, max_steps=15),
            Gripper(OPEN, steps=int(rng.integers(8, 12))),
            MovePose(retreat, finger_angle, OPEN, max_speed=speed, tol=0.01, max_steps=50),
        ],
    )


# --------------------------------------------------------------------------- task experts

STOVE_ON = 0.5  # FlatStove.turn_on: joint >= 0.5 rad
MOKA_HANDLE = (0.0, 0.068, 0.04)  # grasp point on a moka pot's handle, in the pot's frame
MOKA_SPACING = 0.105  # centre to centre, for two pots side by side (bodies about 7 cm across, plus handles)
COOK_HALF = 0.075  # the cook region's half size: On() wants the pot's origin within it


@register
class StoveOnMokaPot(ScriptedExpert):
    """Task 2: turn on the stove and put the moka pot on it.

    The knob (``flat_stove_1_button``, a hinge about z; off at 0 in every init state, on at >= 0.5 rad) is
    grasped across its fin and twisted counter-clockwise to 0.75-1 rad (it coasts a little further once let
    go). The pot is grasped by its handle and set down on the burner (``On`` wants its origin within 7.5 cm
    of the cook region's centre, in contact with the stove).

    Measured: 50/50 evaluation init states, 254 steps on average (``results/experts.json``); 10/10 seeds.
    """

    task_id = 2

    def plan(self, env, rng: np.random.Generator) -> list[Stage]:
        def cook(env):
            return site_pos(env, "flat_stove_1_cook_region") + np.concatenate([rng.uniform(-0.015, 0.015, 2), [0.0]])

        burner_top = 0.025  # burner plate top above the cook region site
        return [
            turn_knob(
                rng,
                joint="flat_stove_1_button",
                body="flat_stove_1_button",
                grip_geom="flat_stove_1_g19",
                goal=rng.uniform(0.75, 1.0),
                name="turn on stove",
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
    """Task 8: put both moka pots on the stove; the stove must be on too (the third goal conjunct).

    Every evaluation init state (and every fresh placement seen) starts with the knob already on (0.52 to
    2.05 rad), so the expert leaves it alone; it turns it on first only if it starts below 0.5 rad. The pots
    go side by side on the 15 cm cook region, offset diagonally so that the hand lowering the second pot
    clears the first one's lid and handle; the second slot moves away from the first pot if that one ended
    up closer than planned. Both are carried high enough to pass over a pot already on the stove.

    Measured: 50/50 evaluation init states, 314 steps on average; 10/10 seeds. A pot set down can rock for a
    step or two, so ``On`` may flicker just after the success step.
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
                )
            )

        def first_slot(env):
            return site_pos(env, "flat_stove_1_cook_region") + slots["moka_pot_1"]

        def second_slot(env):
            """The nominal slot, moved away from where the first pot actually ended up if that is too close."""
            centre = site_pos(env, "flat_stove_1_cook_region")
            slot = centre + slots["moka_pot_2"]
            first = body_pos(env, "moka_pot_1")
            away = (slot - first) * [1, 1, 0]
            gap = np.linalg.norm(away)
            if 1e-6 < gap < MOKA_SPACING:
                slot = slot + away / gap * (MOKA_SPACING - gap)
            lim = COOK_HALF - 0.017
            slot[:2] = centre[:2] + np.clip(slot[:2] - centre[:2], -lim, lim)
            return slot

        for i, (pot, slot) in enumerate([("moka_pot_1", first_slot), ("moka_pot_2", second_slot)]):
            which = ["first", "second"][i]
            stages.append(grasp_handle(rng, obj=pot, handle=MOKA_HANDLE, name=f"grasp {which} moka pot"))
            stages.append(
                place_held(
                    rng, obj=pot, target=slot, release=release, carry=0.16, name=f"place {which} moka pot on stove"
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
    The drawer is then pushed shut by its handle (see :func:`push_drawer`); ``Close`` wants the joint strictly
    above 0, i.e. flush with the middle drawer.

    Measured: 49/50 evaluation init states, 350 steps on average (up to 436); 10/10 seeds. Failure (init
    state 43): the drawer opened least (its front wall furthest out) and the bowl came to rest with its near
    side on the wall's top edge and its far rim against the middle drawer's handle, so it neither swung
    under the handle nor slid in; let go there, it lay tilted, its rim caught under the cabinet and the
    drawer jammed a few centimetres short of shut. An active tilt of the bowl (far side down, about 18
    degrees) would clear that squeeze, at the cost of a hand that leans towards the cabinet front.
    """

    task_id = 3

    def plan(self, env, rng: np.random.Generator) -> list[Stage]:
        bowl = "akita_black_bowl_1"
        grasp = np.asarray(BOWL_GRASP) + [rng.uniform(-0.003, 0.002), 0.0, rng.uniform(-0.003, 0.003)]
        return [
            grasp_at(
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
    tilt_mag = rng.uniform(np.radians(52), np.radians(62))
    speed = rng.uniform(0.6, 0.9)
    branch: dict[str, float] = {}

    def x_axis(env):
        """Finger axis along x, whichever of its two headings the gripper is nearer to (turning the wrist by
        half a turn flings the arm about); the tilt's sign then makes the fingertips lead towards +y."""
        if "a" not in branch:
            branch["a"] = 0.0 if abs(wrap(finger_angle(env))) <= np.pi / 2 else np.pi
            branch["tilt"] = tilt_mag if branch["a"] == 0.0 else -tilt_mag
        return branch["a"]

    def tilt(env):
        x_axis(env)
        return branch["tilt"]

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
        return lambda env: face(env) + [0.0, offset, 0.0] - finger_dir(x_axis(env), tilt(env)) * tip

    def q(env):
        return joint_qpos(env, DRAWER_JOINT)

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


# Microwave (task 9), in the frame of its main body: the opening faces -y.
MICROWAVE = "microwave_1_main"
MW_DOOR = "microwave_1_microdoorroot"  # the door's body: its origin is the hinge, it turns with the door
MW_JOINT = "microwave_1_microjoint"
MW_OPENING_Y = -0.088  # front plane of the cavity; the closed door lies just in front of it
MW_FLOOR_Z = 0.024
MW_PANEL_X = 0.0875  # the control panel (front, +x of the cavity) starts here
MW_HINGE = (-0.1725, -0.088)
MW_DOOR_LEN = 0.259
MW_DOOR_TOP = 0.1885  # top edge of the door
MW_DOOR_HANDLE = (0.2375, -0.054, 0.0)  # door handle bar (vertical capsule, radius 0.01), in the door's frame
MW_CLOSED = -0.005  # Microwave.is_close: joint > -0.005 (range -2.094 .. 0)
# The yellow-white mug, in its own frame: the handle sticks out along +x (every init state has it pointing
# towards -y in the world, i.e. at the microwave's opening).
MUG = "white_yellow_mug_1"
MUG_RING = (-0.0185, 0.0, 0.0)  # centre of the mug's round body
MUG_HANDLE_TOP = (0.056, 0.0, 0.081)  # on the handle's top bar
MAX_TILTED_REACH = 0.712
HAND_HALF_WIDTH = 0.105  # half the Panda hand's extent along the finger axis
HAND_HALF_THICK = 0.035  # ... and across it
HAND_BOTTOM, HAND_LEN = 0.024, 0.126  # the hand spans this far behind the grip site, along the fingers


def mw_point(env: LiberoEnv, p: Vec) -> Vec:
    return local_point(env, MICROWAVE, p)


@register
class MugInMicrowaveAndClose(ScriptedExpert):
    """Task 9: put the yellow and white mug in the microwave and close it.

    The door starts open (joint -2.0 to -1.3 rad; closed is > -0.005). The cavity is 14 cm high and the mug
    10 cm, so a hand above the mug cannot enter: the mug is grasped by its handle (which points at the
    opening) with the gripper tilted about its finger axis, fingertips forward, so the hand trails outside
    and above the opening while the mug goes in. Along x the 21 cm wide hand must then pass between the open
    door and the control panel. The door is closed by pushing its handle along its arc, the gripper's finger
    axis turning with the door so the thin side of the hand faces it.

    A mug standing far from the robot is out of reach of the tilted grasp (the arm would be stretched out);
    it is first moved closer with an upright grasp of its handle (inside the "grasp mug" stage).

    Measured: 49/50 evaluation init states, 376 steps on average (one success took all 520); 10/10 seeds. Failure (init
    state 37): the door is open least of all (-1.32 rad, so its inner face slants across the front of the
    opening and the hand has to pass it well to the right) and the mug stands furthest from the robot; with
    the gripper tilted, that path is at the edge of the arm's reach, the carry stalls and the episode runs
    out of steps before the mug is in. Opening the door wider first would avoid it.
    """

    task_id = 9

    def plan(self, env, rng: np.random.Generator) -> list[Stage]:
        tilt = rng.uniform(np.radians(58), np.radians(63))
        far = tilted_grasp_reach(env, tilt) > MAX_TILTED_REACH
        return [
            grasp_mug_handle(rng, tilt=tilt, reposition=far, name="grasp mug"),
            mug_into_microwave(rng, tilt=tilt, name="place mug in microwave"),
            close_door(rng, name="close microwave"),
        ]


def tilted_grasp_reach(env: LiberoEnv, tilt: float) -> float:
    """Distance from the robot's shoulder to (roughly) its wrist when hovering over the mug's handle with the
    gripper tilted: past about 0.71 m the arm is stretched out and the pose is not reached."""
    at = local_point(env, MUG, MUG_HANDLE_TOP) + [0.0, 0.0, 0.065]
    wrist = at - finger_dir(0.0, tilt) * 0.2
    return float(np.linalg.norm(wrist - body_pos(env, "robot0_link2")))


def grasp_mug_handle(rng: np.random.Generator, *, tilt: float, reposition: bool, name: str) -> Stage:
    """Grasp the mug's handle from behind and above, the fingers tilted by ``tilt`` towards the mug's body.

    With ``reposition`` (the mug stands too far for the tilted grasp) the mug is first picked up by its handle
    with the gripper upright, set down closer to the robot and the microwave, and let go.
    """
    speed = rng.uniform(0.7, 1.0)
    point = np.asarray(MUG_HANDLE_TOP) + [rng.uniform(-0.004, 0.004), 0.0, rng.uniform(-0.003, 0.002)]
    back = rng.uniform(0.05, 0.08)
    lift = rng.uniform(0.10, 0.13)
    rng_dx = rng.uniform(-0.03, 0.03)
    memo: dict[str, float] = {}

    def heading(env):  # finger axis across the handle, tilt towards the mug's body
        if "a" not in memo:
            to_body = frame_of(env, MUG) @ [-1.0, 0.0, 0.0]
            memo["a"] = float(np.arctan2(-to_body[0], to_body[1]))
        return memo["a"]

    def at(env):
        return local_point(env, MUG, point)

    def before(env):  # above the handle (the open fingers straddle its top bar on the way down)
        return at(env) - finger_dir(heading(env), tilt) * 0.01 + [0, 0, back]

    def clear(env):  # away from the open door (which reaches towards the robot's start) before turning
        p = at(env) + [rng_dx, -0.13, 0.0]
        return np.array([p[0], p[1], max(eef_pos(env)[2], 1.16)])

    kw = dict(tilt=tilt, symmetric=False)
    return Stage(
        name,
        [
            MovePose(clear, finger_angle, OPEN, max_speed=speed, tol=0.03, max_steps=60),
            *(move_mug_closer(rng) if reposition else []),
            MovePose(before, heading, OPEN, max_speed=speed, tol=0.012, ang_tol=0.08, max_steps=150, **kw),
            MovePose(at, heading, OPEN, max_speed=0.5 * speed, tol=0.005, max_steps=70, **kw),
            Gripper(CLOSE, steps=int(rng.integers(10, 14))),
            MovePose(
                lambda e: eef_pos(e) + [0, 0, lift], heading, CLOSE, max_speed=speed, tol=0.015, max_steps=50, **kw
            ),
        ],
    )


def move_mug_closer(rng: np.random.Generator) -> list[Primitive]:
    """Upright grasp of the mug's handle, carry the mug to a spot the tilted grasp reaches, set it down."""
    speed = rng.uniform(0.7, 1.0)
    spot_x, spot_dy = rng.uniform(-0.045, -0.03), rng.uniform(0.005, 0.02)
    memo: dict[str, Vec] = {}

    def grip(env):
        return local_point(env, MUG, MUG_HANDLE_TOP)

    def across(env):  # finger axis across the handle: the heading the tilted grasp uses after this
        to_body = frame_of(env, MUG) @ [-1.0, 0.0, 0.0]
        return float(np.arctan2(-to_body[0], to_body[1]))

    def carry(dz):
        def f(env):
            if "off" not in memo:
                mug = body_pos(env, MUG)
                memo["off"] = eef_pos(env) - mug
                memo["spot"] = np.array([spot_x, max(mug[1], 0.0) + spot_dy, mug[2] - 0.02])  # mug was lifted
            return memo["spot"] + memo["off"] + [0.0, 0.0, dz]

        return f

    return [
        MovePose(lambda e: grip(e) + [0, 0, 0.08], across, OPEN, max_speed=speed, tol=0.012, symmetric=False),
        MovePose(grip, across, OPEN, max_speed=0.5 * speed, tol=0.006, max_steps=60, symmetric=False),
        Gripper(CLOSE, steps=int(rng.integers(10, 14))),
        MovePose(lambda e: eef_pos(e) + [0, 0, 0.02], finger_angle, CLOSE, max_speed=speed, tol=0.008, max_steps=20),
        MovePose(carry(0.02), finger_angle, CLOSE, max_speed=0.7 * speed, tol=0.008, max_steps=60),
        MovePose(carry(0.005), finger_angle, CLOSE, max_speed=0.4 * speed, tol=0.006, max_steps=30),
        Gripper(OPEN, steps=int(rng.integers(8, 12))),
        MovePose(lambda e: eef_pos(e) + [0, 0, 0.06], finger_angle, OPEN, max_speed=speed, tol=0.01, max_steps=30),
    ]


def door_clear_x(theta: float, y_lo: float, y_hi: float) -> float:
    """Cavity frame: the largest x of the open door's inner face over ``[y_lo, y_hi]`` (the hinge's x if the
    door is not there)."""
    hx, hy = MW_HINGE
    s, c = np.sin(theta), np.cos(theta)
    if s > -1e-3:
        return hx
    r_lo = np.clip((y_hi - hy) / s, 0.0, MW_DOOR_LEN)  # distance along the door at y_hi (nearer the hinge)
    r_hi = np.clip((y_lo - hy) / s, 0.0, MW_DOOR_LEN)
    if r_hi <= r_lo:
        return hx
    return float(hx + max(r_lo * c, r_hi * c))


def hand_y_range(eef_y: float, tilt: float) -> tuple[float, float]:
    """y extent of the hand of a gripper tilted by ``tilt`` towards +y (its grip site at ``eef_y``)."""
    sn, cs = np.sin(tilt), np.cos(tilt)
    return eef_y - HAND_LEN * sn - HAND_HALF_THICK * cs, eef_y - HAND_BOTTOM * sn + HAND_HALF_THICK * cs


def mug_into_microwave(rng: np.random.Generator, *, tilt: float, name: str) -> Stage:
    """Carry the mug (held by its handle, gripper tilted) in front of the opening, slide it in just above the
    cavity's floor, set it down, let go and back out.

    Waypoints are planned in the cavity frame when the stage starts: along x the hand must stay clear of the
    open door's inner face (which slants across the front of the opening when the door is open less than
    90 degrees) and, once it reaches the opening, of the control panel.
    """
    speed = rng.uniform(0.7, 1.0)
    ring_y = rng.uniform(0.006, 0.014)  # cavity frame: far enough in for the door, short of the back wall
    hover = rng.uniform(0.010, 0.016)  # mug bottom above the cavity floor while sliding in
    front_y, mid_y = rng.uniform(-0.23, -0.20), rng.uniform(-0.135, -0.12)
    jx = rng.uniform(-0.3, 0.3)
    memo: dict = {}

    def setup(env):
        if "pts" in memo:
            return
        r_mw = frame_of(env, MICROWAVE)
        off = r_mw.T @ (eef_pos(env) - local_point(env, MUG, MUG_RING))  # gripper from the mug's ring centre
        memo["angle"] = finger_angle(env)
        theta = joint_qpos(env, MW_JOINT)
        panel_hi = MW_PANEL_X - HAND_HALF_WIDTH - 0.006

        def x_min(eef_y):
            return door_clear_x(theta, *hand_y_range(eef_y, tilt)) + HAND_HALF_WIDTH + 0.008

        y_in = ring_y + off[1]
        lo = x_min(y_in)
        x_in = (lo + panel_hi) / 2 + jx * (panel_hi - lo) / 2 if lo < panel_hi else panel_hi
        z_in = MW_FLOOR_Z + hover + off[2]
        local = [
            (max(x_in, x_min(front_y)), front_y, z_in + 0.02),
            (max(x_in, x_min(mid_y)), mid_y, z_in),
            (x_in, y_in, z_in),
            (x_in, y_in, MW_FLOOR_Z + 0.004 + off[2]),
        ]
        memo["pts"] = [mw_point(env, p) for p in local]

    def waypoint(i):
        def f(env):
            setup(env)
            return memo["pts"][i]

        return f

    def angle(env):
        setup(env)
        return memo["angle"]

    def out(env):
        d = finger_dir(memo["angle"], tilt)
        return eef_pos(env) - d * 0.06 + [0, -0.05, 0.02]

    def pose(target, grip, sp, tol, steps, stall=0):
        return MovePose(
            target, angle, grip, tilt=tilt, max_speed=sp, tol=tol, max_steps=steps, symmetric=False, stall_steps=stall
        )

    return Stage(
        name,
        [
            pose(waypoint(0), CLOSE, speed, 0.015, 150, stall=15),
            pose(waypoint(1), CLOSE, 0.7 * speed, 0.01, 60, stall=15),
            pose(waypoint(2), CLOSE, 0.5 * speed, 0.008, 80),
            pose(waypoint(3), CLOSE, 0.4 * speed, 0.006, 40),
            Gripper(OPEN, steps=int(rng.integers(8, 12))),
            pose(out, OPEN, 0.6 * speed, 0.015, 50),
        ],
    )


def close_door(rng: np.random.Generator, *, name: str) -> Stage:
    """Swing the microwave door shut by pushing its handle from outside, following the door's arc.

    The gripper starts on the door's inner side (in front of the opening), so it first goes over the door's
    top edge to the outer side.
    """
    speed = rng.uniform(0.7, 1.0)
    over_z = MW_DOOR_TOP + rng.uniform(0.05, 0.07)
    dz = rng.uniform(-0.03, 0.03)
    lead = rng.uniform(0.15, 0.25)
    gap = 0.01 + 0.013  # handle radius + half a finger, from the handle's axis to the grip site
    goal = MW_CLOSED + rng.uniform(0.002, 0.004)

    def theta(env):
        return joint_qpos(env, MW_JOINT)

    def outside(env, extra, turn=0.0):
        """Grip site on the outer side of the door handle, with the door turned further by ``turn``."""
        hinge = body_pos(env, MW_DOOR)
        r = frame_of(env, MW_DOOR) @ rot_z(turn)
        handle = hinge + r @ MW_DOOR_HANDLE
        outward = r @ [0.0, -1.0, 0.0]
        return handle + outward * (gap + extra) + [0.0, 0.0, dz]

    def over(env, p):  # above the door's top edge
        return np.array([p[0], p[1], max(p[2], mw_point(env, [0, 0, over_z])[2])])

    def along(env, turn=0.0):
        """Finger axis along the door, so the hand's thin side faces it; of the two equivalent headings the one
        pointing from the door's free end to its hinge, which keeps the wrist's last joint within its range
        as the door turns shut (the other one runs into it)."""
        d = frame_of(env, MW_DOOR) @ rot_z(turn) @ [-1.0, 0.0, 0.0]
        return float(np.arctan2(d[1], d[0]))

    return Stage(
        name,
        [
            Gripper(CLOSE, steps=int(rng.integers(6, 10))),
            MovePose(
                lambda e: over(e, eef_pos(e)), along, CLOSE, symmetric=False, max_speed=speed, tol=0.02, max_steps=60
            ),
            MovePose(
                lambda e: over(e, outside(e, 0.07)),
                along,
                CLOSE,
                symmetric=False,
                max_speed=speed,
                tol=0.015,
                max_steps=100,
            ),
            MovePose(
                lambda e: outside(e, 0.06), along, CLOSE, symmetric=False, max_speed=speed, tol=0.012, max_steps=60
            ),
            MovePose(
                lambda e: outside(e, 0.005),
                along,
                CLOSE,
                symmetric=False,
                max_speed=0.5 * speed,
                tol=0.008,
                max_steps=60,
            ),
            MovePose(
                lambda e: outside(e, -0.005, lead),
                lambda e: along(e, lead),
                CLOSE,
                symmetric=False,
                track=True,
                until=lambda e: theta(e) >= goal,
                stall_steps=15,
                max_speed=0.7 * speed,
                tol=0.0,
                ang_tol=0.0,
                max_steps=160,
            ),
            Hold(int(rng.integers(3, 6)), CLOSE),
            MovePose(
                lambda e: eef_pos(e) + [0, -0.06, 0.04], finger_angle, CLOSE, max_speed=speed, tol=0.015, max_steps=40
            ),
        ],
    )
