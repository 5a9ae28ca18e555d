"""Reusable stage builders: grasp, place, carry, turn a knob.

Each builder returns one :class:`~mapvla.experts.expert.Stage` (a named list of primitives) and draws its
episode's randomisation from ``rng`` when it is called (approach offsets, heights, speeds), so a task expert's
plan is reproducible from its seed and its stages vary from episode to episode as human demonstrations do.
Targets are callables of the scene, evaluated when a primitive starts (or every step where it tracks).

Two families, by the gripper frame they servo (see :mod:`mapvla.experts.scene`):

- eef frame (:class:`~mapvla.experts.primitives.MoveTo`): :func:`grasp_stage` and :func:`place_stage`, the
  top-down pick-and-place skills; they turn the gripper to a yaw and servo the *held object's* reference point
  onto the goal, so an off-centre grasp (a mug held by its rim) still lands where it should.
- grip site frame (:class:`~mapvla.experts.primitives.MovePose`): :func:`grasp_at`, :func:`grasp_handle`,
  :func:`place_held`, :func:`turn_knob`, for handles, knobs and the articulated tasks, where the finger axis
  heading (and a tilt about it) matters.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from mapvla.experts.expert import Stage
from mapvla.experts.geometry import Vec, down_frame
from mapvla.experts.geometry import heading as heading_of
from mapvla.experts.grasps import clear_height, gripper_floor
from mapvla.experts.primitives import CLOSE, OPEN, Gripper, MovePose, MoveTo, Orient, Target, Twist
from mapvla.experts.scene import body_pos, eef_mat, eef_pos, finger_angle, frame_of, geom_pos, local_point

if TYPE_CHECKING:
    from mapvla.envs.libero.env import LiberoEnv


def jitter(rng: np.random.Generator, scale: float, dim: int = 3) -> Vec:
    """A uniform offset in ``[-scale, scale]`` per coordinate."""
    return rng.uniform(-scale, scale, size=dim)


@dataclass(frozen=True)
class Style:
    """One episode's motion style: speed limit and P gain (drawn once per episode, shared by its stages)."""

    speed: float
    gain: float

    @classmethod
    def draw(cls, rng: np.random.Generator) -> Style:
        # 1.0 is the action limit (5 cm a step); the range varies the pace between demonstrations
        return cls(speed=float(rng.uniform(0.7, 1.0)), gain=float(rng.uniform(10.0, 14.0)))


def yaw_orient(yaw: Callable[[LiberoEnv], float], gain: float = 2.0, max_speed: float = 0.5) -> Orient:
    """An :class:`~mapvla.experts.primitives.Orient` to the top-down eef orientation at heading ``yaw(env)``
    (evaluated once per use)."""
    return Orient(lambda env: down_frame(yaw(env)), gain=gain, max_speed=max_speed)


# --------------------------------------------------------------------------- eef frame: pick and place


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
            # 4 cm over the tallest neighbour within a hand's length: the open fingers reach 1 cm below the
            # grip site, so they pass 3 cm above it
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
            # the approach tracks (objects settle in the first steps) and waits for the yaw: turning the wrist
            # on the way down could sweep a finger into the object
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
            # lined up over the grasp point (to 6 mm) before the straight descent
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
            # straight up first, so the held object does not drag across whatever it stood beside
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
            # lowered slower (``descend_speed``): a held object swings when the hand stops abruptly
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


# --------------------------------------------------------------------------- grip site frame: handles and knobs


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

    def knob_heading(env):
        return heading_of(frame_of(env, body))

    return Stage(
        name,
        [
            MovePose(lambda e: grip(e) + approach + [0, 0, hover], knob_heading, OPEN, max_speed=speed, tol=0.012),
            # to 5 mm: the fin is thin, and the closing fingers must straddle it
            MovePose(grip, knob_heading, OPEN, max_speed=0.5 * speed, tol=0.005, max_steps=60),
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
        heading=lambda env: heading_of(frame_of(env, obj)),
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
            # then hold still (tol 0) at a lower gain until the object stops swinging over the target, at most
            # 15 steps (0.75 s)
            MovePose(lowered, finger_angle, CLOSE, track=True, until=settled, gain=8.0, tol=0.0, max_steps=15),
            Gripper(OPEN, steps=int(rng.integers(8, 12))),
            MovePose(retreat, finger_angle, OPEN, max_speed=speed, tol=0.01, max_steps=50),
        ],
    )
