"""Where to grasp: a model of the open Panda gripper, its clearance from neighbours, and grasp planners.

A top-down grasp is chosen among candidates (grasp point, closing axis, cost) by how far the open gripper stays
from other objects when it sits at the grasp point (:func:`choose_grasp`). The planners below generate the
candidates for the object shapes of libero_10: boxes (:class:`BoxGrasp`), upright cans (:class:`CanGrasp`),
mugs held by the rim (:class:`MugGrasp`). A planner's ``point`` and ``yaw`` are what the eef-frame stage
builders of :mod:`mapvla.experts.stages` take.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from mapvla.experts.geometry import Vec, wrap
from mapvla.experts.scene import body_mat, body_pos, box_geom, box_half_height, eef_yaw, obstacle_boxes

if TYPE_CHECKING:
    from mapvla.envs.libero.env import LiberoEnv

# --------------------------------------------------------------------------- the gripper

#: The open gripper as three boxes ``[lo, hi]`` in its own frame (``a`` across the closing axis, ``b`` along it,
#: ``z`` up from the gripper site), measured from the Panda collision meshes: the two open fingers, the hand.
GRIPPER_PARTS = np.array(
    [
        [[-0.009, -0.065, -0.010], [0.013, -0.039, 0.045]],  # finger
        [[-0.009, 0.039, -0.010], [0.013, 0.065, 0.045]],  # finger
        [[-0.026, -0.100, 0.030], [0.037, 0.104, 0.123]],  # hand
    ]
)
#: Distance between the open finger pads: an object wider than this (less a margin) cannot be grasped across.
OPEN_GAP = 0.076
#: The Panda hand relative to the grip site: half its extent along the finger axis, half its thickness across
#: it, and the span it occupies behind the grip site along the fingers (from, length).
HAND_HALF_WIDTH = 0.105
HAND_HALF_THICK = 0.035
HAND_BOTTOM, HAND_LEN = 0.024, 0.126

#: Top-down eef yaws the wrist reaches comfortably (its last joint starts near the middle of its range).
YAW_RANGE = (-2.4, 1.9)


def closing_yaw(direction: Vec, near: float | None = None) -> float:
    """Top-down eef yaw at which the fingers close along the horizontal ``direction``: in [-pi/2, pi/2), or,
    given ``near``, the equivalent yaw (half turns apart) within :data:`YAW_RANGE` closest to ``near``.

    The eef frame closes along its y axis, which lies 90 degrees behind its x axis' heading."""
    yaw = wrap(float(np.arctan2(direction[1], direction[0])) - np.pi / 2, np.pi)
    if near is None:
        return yaw
    options = [y for y in (yaw - np.pi, yaw, yaw + np.pi) if YAW_RANGE[0] <= y <= YAW_RANGE[1]]
    return float(min(options, key=lambda y: abs(y - near)))


# --------------------------------------------------------------------------- clearance


def box_distance_xy(points: Vec, boxes: np.ndarray) -> np.ndarray:
    """Horizontal distance ``(n_points, n_boxes)`` from points ``(n, >=2)`` to AABBs (0 inside)."""
    pts = np.atleast_2d(points)[:, None, :2]
    gap = np.maximum(np.maximum(boxes[None, :, 0, :2] - pts, pts - boxes[None, :, 1, :2]), 0.0)
    return np.linalg.norm(gap, axis=-1)


def _part_points(point: Vec, a: Vec, b: Vec, lo: Vec, hi: Vec, grid: int) -> np.ndarray:
    """A ``grid`` x ``grid`` sample of a gripper part's horizontal footprint, in world coordinates."""
    t = np.linspace(0.0, 1.0, grid)
    ua = lo[0] + (hi[0] - lo[0]) * t
    ub = lo[1] + (hi[1] - lo[1]) * t
    return (np.asarray(point)[None, None, :] + ua[:, None, None] * a + ub[None, :, None] * b).reshape(-1, 3)


def _closing_frame(axis: Vec) -> tuple[Vec, Vec]:
    """Horizontal unit vectors ``(a, b)``: ``b`` along the closing axis, ``a`` across it."""
    b = np.asarray(axis, dtype=np.float64) * [1, 1, 0]
    b = b / np.linalg.norm(b)
    return np.array([-b[1], b[0], 0.0]), b


def gripper_clearance(point: Vec, axis: Vec, boxes: np.ndarray, grid: int = 5) -> float:
    """Smallest horizontal distance from the open gripper at ``point`` (fingers closing along ``axis``) to
    the obstacle boxes that overlap each gripper part in height (inf when none do)."""
    if len(boxes) == 0:
        return float("inf")
    a, b = _closing_frame(axis)
    best = np.inf
    for lo, hi in GRIPPER_PARTS:
        z0, z1 = point[2] + lo[2], point[2] + hi[2]
        near = boxes[(boxes[:, 1, 2] >= z0) & (boxes[:, 0, 2] <= z1)]
        if len(near) == 0:
            continue
        best = min(best, float(box_distance_xy(_part_points(point, a, b, lo, hi, grid), near).min()))
    return best


def gripper_floor(env: LiberoEnv, point: Vec, axis: Vec, exclude: str | None, margin: float = 0.01) -> float:
    """Lowest gripper-site height at ``point`` (xy; fingers closing along ``axis``) at which every gripper
    part stays ``margin`` above the obstacles under it (other than ``exclude``'s body tree); -inf if none."""
    boxes = obstacle_boxes(env, exclude, -np.inf)
    if len(boxes) == 0:
        return -np.inf
    a, b = _closing_frame(axis)
    floor = -np.inf
    for lo, hi in GRIPPER_PARTS:
        pts = _part_points(point, a, b, lo, hi, 5)
        under = (box_distance_xy(pts, boxes) < 0.005).any(axis=0)  # 5 mm: a box grazed by the footprint counts
        if np.any(under):
            floor = max(floor, float(boxes[under, 1, 2].max()) - lo[2] + margin)
    return floor


def clear_height(env: LiberoEnv, obj: str | None, point: Vec, radius: float = 0.12) -> float:
    """Top of the tallest obstacle within ``radius`` (horizontally) of ``point``; -inf when there is none.

    The default radius is a little more than the open hand's half length (10.4 cm) along its closing axis."""
    boxes = obstacle_boxes(env, obj, float(point[2]) - 0.005)
    if len(boxes) == 0:
        return -np.inf
    near = box_distance_xy(point, boxes)[0] < radius
    return float(boxes[near, 1, 2].max()) if np.any(near) else -np.inf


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
    # 2 mm above the lowest fingertip: the table under the object is no obstacle
    z_lo = min(float(p[2]) for p, _, _ in candidates) + GRIPPER_PARTS[:, 0, 2].min() + 0.002
    boxes = obstacle_boxes(env, obj, z_lo)
    best, best_score = None, -np.inf
    for p, u, cost in candidates:
        clear = gripper_clearance(np.asarray(p, dtype=np.float64), u, boxes)
        # clearance beyond ``want`` earns nothing: then the cost (distance from the nominal grasp) decides
        score = min(clear, want) - cost
        if score > best_score:
            best, best_score = (np.asarray(p, dtype=np.float64), np.asarray(u, dtype=np.float64)), score
    return best


# --------------------------------------------------------------------------- planners


class PlannedGrasp:
    """A top-down grasp chosen by :func:`choose_grasp` among :meth:`candidates` (``(point, closing axis,
    cost)``). ``point`` and ``yaw`` share one plan, made again when ``replan_s`` of simulated time have
    passed (objects may still move when an episode starts)."""

    replan_s = 0.2

    def __init__(self, obj: str):
        self.obj = obj
        self._time: float | None = None
        self._plan: tuple[Vec, Vec] | None = None

    def candidates(self, env: LiberoEnv) -> list[tuple[Vec, Vec, float]]:
        raise NotImplementedError

    def plan(self, env: LiberoEnv) -> tuple[Vec, Vec]:
        t = float(env.sim.data.time)
        if self._plan is not None and self._time is not None and 0.0 <= t - self._time < self.replan_s:
            return self._plan
        self._plan = choose_grasp(env, self.obj, self.candidates(env))
        self._time = t
        return self._plan

    def point(self, env: LiberoEnv) -> Vec:
        return self.plan(env)[0]

    def yaw(self, env: LiberoEnv) -> float:
        return closing_yaw(self.plan(env)[1], near=eef_yaw(env))


class BoxGrasp(PlannedGrasp):
    """Top-down grasp of a box-shaped object across its narrow side, chosen to keep the open gripper clear
    of neighbours: the grasp may slide along either horizontal axis and turn by up to ``max_turn`` (rad)
    while the box still fits between the fingers. ``dz``: grasp height above the box's centre (at least
    1.2 cm above its bottom)."""

    def __init__(self, obj: str, dz: float = 0.002, max_turn: float = 0.35):
        super().__init__(obj)
        self.dz, self.max_turn = dz, max_turn

    def candidates(self, env: LiberoEnv) -> list[tuple[Vec, Vec, float]]:
        centre, axes, half = box_geom(env, self.obj)
        horizontal = sorted((i for i in range(3) if abs(axes[2, i]) < 0.7), key=lambda k: half[k])
        short, long_ = horizontal[0], horizontal[-1]
        u, v = axes[:, short] * [1, 1, 0], axes[:, long_] * [1, 1, 0]
        u, v = u / np.linalg.norm(u), v / np.linalg.norm(v)
        w, length = 2 * half[short], 2 * half[long_]
        # a flat box (butter, 2 cm) is grasped at least 1.2 cm above its bottom, so the fingertips (1 cm below
        # the grip site) stay off the table
        base = centre + [0, 0, max(0.0, 0.012 - box_half_height(env, self.obj)) + self.dz]
        cands = []
        for turn in np.linspace(-self.max_turn, self.max_turn, 7):
            span = w * np.cos(turn) + length * abs(np.sin(turn))  # box extent along the turned axis
            if span > OPEN_GAP - 0.012:  # 6 mm per side for the fingers to come down without touching
                continue
            ut = np.cos(turn) * u + np.sin(turn) * v
            s_max = max(0.0, (OPEN_GAP - span) / 2 - 0.006)
            t_max = max(0.0, length / 2 - 0.018)  # keep the pads (about 2 cm wide) on the box
            for s in np.linspace(-s_max, s_max, 5):
                for tt in np.linspace(-t_max, t_max, 5):
                    # off-centre grasps tip the box as it is lifted: penalise the offset (per metre) and the turn
                    cost = 0.05 * (abs(s) + abs(tt)) + 0.004 * abs(turn)
                    cands.append((base + s * u + tt * v, ut, cost))
        return cands


class CanGrasp(PlannedGrasp):
    """Top-down grasp of an upright can (a round object) at its body origin, mid-height: any closing axis
    holds it, so the axis is turned (from world y) to keep the open gripper clear of neighbours."""

    def __init__(self, obj: str, dz: float = 0.0, max_turn: float = np.pi / 2):
        super().__init__(obj)
        self.dz, self.max_turn = dz, max_turn

    def candidates(self, env: LiberoEnv) -> list[tuple[Vec, Vec, float]]:
        p = body_pos(env, self.obj) + [0, 0, self.dz]
        cands = []
        for turn in np.linspace(-self.max_turn, self.max_turn, 13)[1:]:  # -90 and +90 degrees are the same
            u = np.array([-np.sin(turn), np.cos(turn), 0.0])
            cands.append((p, u, 0.004 * abs(turn)))  # prefer the start orientation: less wrist turning
        return cands


@dataclass(frozen=True)
class MugShape:
    """A mug in its body frame: cup centre (x, y), rim radius (to the middle of the wall), rim height above
    the body origin, and the horizontal direction of the handle. Read off the collision geoms."""

    centre: tuple[float, float]
    radius: float
    top: float
    handle: tuple[float, float]


MUGS = {
    "porcelain_mug": MugShape(centre=(0.015, 0.0), radius=0.041, top=0.109, handle=(-1.0, 0.0)),
    "white_yellow_mug": MugShape(centre=(-0.018, 0.0), radius=0.042, top=0.103, handle=(1.0, 0.0)),
}

#: How far below a mug's rim the gripper site closes, by default: deep enough that the pads (about 2 cm
#: tall) hold the wall over most of their height, shallow enough that the inner finger clears the cup's floor.
RIM_DEPTH = 0.016


def mug_shape(obj: str) -> MugShape:
    """The :class:`MugShape` of a mug object (``porcelain_mug_1`` -> ``porcelain_mug``)."""
    kind = obj.rsplit("_", 1)[0]
    if kind not in MUGS:
        raise KeyError(f"no rim geometry for mug {obj!r}; known mugs: {sorted(MUGS)}")
    return MUGS[kind]


class MugGrasp(PlannedGrasp):
    """Top-down grasp of a mug's rim, one finger inside the cup, closing radially. The rim point is chosen
    within ``spread`` (rad) of the side opposite the handle, keeping the open gripper clear of neighbours.
    ``depth``: how far below the rim the gripper site closes."""

    def __init__(self, obj: str, depth: float = RIM_DEPTH, spread: float = 1.2):
        super().__init__(obj)
        self.shape, self.depth, self.spread = mug_shape(obj), depth, spread

    def cup_centre(self, env: LiberoEnv) -> Vec:
        rot = body_mat(env, self.obj)
        return body_pos(env, self.obj) + rot @ [*self.shape.centre, 0.0]

    def candidates(self, env: LiberoEnv) -> list[tuple[Vec, Vec, float]]:
        rot = body_mat(env, self.obj)
        centre = self.cup_centre(env)
        handle = rot @ [*self.shape.handle, 0.0]
        away = float(np.arctan2(-handle[1], -handle[0]))
        top = body_pos(env, self.obj)[2] + self.shape.top
        cands = []
        for phi in np.linspace(-self.spread, self.spread, 9):
            u = np.array([np.cos(away + phi), np.sin(away + phi), 0.0])
            p = centre + self.shape.radius * u
            p[2] = top - self.depth
            # the side opposite the handle balances the mug best in the hand: a small cost per radian off it
            cands.append((p, u, 0.004 * abs(phi)))
        return cands


def box_grasp(obj: str):
    """``(point, yaw)`` callables of a :class:`BoxGrasp` of ``obj``."""
    g = BoxGrasp(obj)
    return g.point, g.yaw


def can_grasp(obj: str):
    """``(point, yaw)`` callables of a :class:`CanGrasp` of ``obj``."""
    g = CanGrasp(obj)
    return g.point, g.yaw
