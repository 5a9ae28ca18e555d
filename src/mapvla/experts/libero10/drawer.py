"""libero_10 task 3: the black bowl into the open bottom drawer, then close the drawer."""

from __future__ import annotations

import numpy as np

from mapvla.experts.expert import ScriptedExpert, Stage
from mapvla.experts.geometry import Vec, pointing, wrap
from mapvla.experts.primitives import CLOSE, OPEN, Gripper, MovePose
from mapvla.experts.registry import register
from mapvla.experts.scene import body_pos, eef_pos, finger_angle, geom_box, joint_qpos
from mapvla.experts.stages import grasp_at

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
        # down with the bowl's far rim 4 mm in front of the middle drawer's handle (the tightest spot) ...
        y_desc = handle_lo[1] - BOWL_RADIUS - 0.004 + j_desc
        # ... then forward, at least 1.2 cm, to clear the drawer's front wall by 4 mm, but never nearer than 6 mm to
        # the cabinet front (the drawer must still close over it)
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
            # slowly down to 2.6 cm above resting: if the near side catches on the front wall, the bowl swings
            # about the grasp instead of being jammed onto it
            MovePose(eef_at("desc", 0.026), finger_angle, CLOSE, max_speed=0.35 * speed, tol=0.006, max_steps=70),
            MovePose(slide, finger_angle, CLOSE, max_speed=0.3 * speed, tol=0.005, max_steps=40),
            # let go 7 mm above resting on the floor: low enough that the bowl lands flat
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
    first = rng.uniform(0.085, 0.10)  # the upright stroke ends this far (m) from shut
    goal = DRAWER_CLOSED + rng.uniform(0.004, 0.007)  # a few mm past the threshold (the range ends at 0.01)

    def face(env):  # middle of the handle bar's front face
        lo, hi = geom_box(env, DRAWER_HANDLE)
        return np.array([(lo[0] + hi[0]) / 2 + dx, lo[1], (lo[2] + hi[2]) / 2 + dz])

    def upright(offset):  # grip site 1.4 cm in front of the handle's face at ``offset`` 0
        return lambda env: face(env) + [0.0, -0.014 + offset, 0.0]

    def tilted(offset):
        return lambda env: face(env) + [0.0, offset, 0.0] - pointing(x_axis(env), tilt(env)) * tip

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
            # push towards a point 2.5 cm past the handle: the target stays ahead of the hand, and the stroke
            # ends on the drawer's joint (tol 0) or when the drawer stops giving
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
