"""libero_10 task 9: the yellow and white mug into the microwave, then close its door."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from mapvla.experts.expert import ScriptedExpert, Stage
from mapvla.experts.geometry import Vec, pointing, rot_z
from mapvla.experts.grasps import HAND_BOTTOM, HAND_HALF_THICK, HAND_HALF_WIDTH, HAND_LEN
from mapvla.experts.primitives import CLOSE, OPEN, Gripper, MovePose, Primitive
from mapvla.experts.registry import register
from mapvla.experts.scene import body_pos, eef_pos, finger_angle, frame_of, joint_qpos, local_point

if TYPE_CHECKING:
    from mapvla.envs.libero.env import LiberoEnv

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
#: Shoulder-to-wrist distance beyond which the tilted grasp of the handle is out of reach (arm stretched out).
MAX_TILTED_REACH = 0.712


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
        # fingertips forward by about 60 degrees: the hand then stays outside and above the 14 cm high cavity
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
    wrist = at - pointing(0.0, tilt) * 0.2
    return float(np.linalg.norm(wrist - body_pos(env, "robot0_link2")))


def across_handle(env: LiberoEnv) -> float:
    """Finger-axis heading across the mug's handle: the direction from the handle to the mug's body turned by
    -90 degrees, so that a positive tilt (:func:`~mapvla.experts.geometry.down_frame`) leans the fingertips
    towards the body."""
    to_body = frame_of(env, MUG) @ [-1.0, 0.0, 0.0]
    return float(np.arctan2(-to_body[0], to_body[1]))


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

    def heading(env):  # read once, at the approach: the descent and the lift keep the heading of the grasp
        if "a" not in memo:
            memo["a"] = across_handle(env)
        return memo["a"]

    def at(env):
        return local_point(env, MUG, point)

    def before(env):  # above the handle (the open fingers straddle its top bar on the way down)
        return at(env) - pointing(heading(env), tilt) * 0.01 + [0, 0, back]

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

    def carry(dz):
        def f(env):
            if "off" not in memo:
                mug = body_pos(env, MUG)
                memo["off"] = eef_pos(env) - mug
                memo["spot"] = np.array([spot_x, max(mug[1], 0.0) + spot_dy, mug[2] - 0.02])  # mug was lifted
            return memo["spot"] + memo["off"] + [0.0, 0.0, dz]

        return f

    return [
        # upright, across the handle: the heading the tilted grasp uses after this
        MovePose(lambda e: grip(e) + [0, 0, 0.08], across_handle, OPEN, max_speed=speed, tol=0.012, symmetric=False),
        MovePose(grip, across_handle, OPEN, max_speed=0.5 * speed, tol=0.006, max_steps=60, symmetric=False),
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
        d = pointing(memo["angle"], tilt)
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
            Gripper(CLOSE, steps=int(rng.integers(3, 6))),
            MovePose(
                lambda e: eef_pos(e) + [0, -0.06, 0.04], finger_angle, CLOSE, max_speed=speed, tol=0.015, max_steps=40
            ),
        ],
    )
