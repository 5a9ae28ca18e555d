"""Experts for the pick-and-place tasks of libero_10 (tasks 0, 1, 4, 5, 6, 7)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapvla.envs.libero.experts.base import (
    CLOSE,
    OPEN,
    Gripper,
    MoveTo,
    ScriptedExpert,
    Stage,
    Style,
    Vec,
    body_mat,
    body_pos,
    choose_grasp,
    clear_height,
    closing_yaw,
    eef_pos,
    eef_yaw,
    grasp_stage,
    place_stage,
    site_pos,
    yaw_orient,
)
from mapvla.envs.libero.experts.registry import register

# --------------------------------------------------------------------------- object geometry


def collision_geoms(env, obj: str) -> list[int]:
    """MuJoCo ids of the collision geoms on an object's root body."""
    bid = env.robosuite_env.obj_body_id[obj]
    m = env.sim.model
    return [g for g in range(m.ngeom) if m.geom_bodyid[g] == bid and (m.geom_contype[g] or m.geom_conaffinity[g])]


def box_geom(env, obj: str) -> tuple[Vec, Vec, Vec]:
    """``(centre, axes, half_sizes)`` of a single-box object (axes are the columns of a world rotation)."""
    geoms = collision_geoms(env, obj)
    if not geoms:
        raise ValueError(f"{obj}: no collision geom on its body")
    g = geoms[0]
    d, m = env.sim.data, env.sim.model
    centre = np.asarray(d.geom_xpos[g], dtype=np.float64).copy()
    axes = np.asarray(d.geom_xmat[g], dtype=np.float64).reshape(3, 3).copy()
    return centre, axes, np.asarray(m.geom_size[g][:3], dtype=np.float64).copy()


def box_half_height(env, obj: str) -> float:
    _, axes, half = box_geom(env, obj)
    return float(np.abs(axes[2]) @ half)


def box_centre(env, obj: str) -> Vec:
    return box_geom(env, obj)[0]


# --------------------------------------------------------------------------- grasps and placements


OPEN_GAP = 0.076  # distance between the open finger pads


class PlannedGrasp:
    """A top-down grasp chosen by :func:`choose_grasp` among :meth:`candidates` (``(point, closing axis,
    cost)``). ``point`` and ``yaw`` share one plan, made again when ``replan_s`` of simulated time have
    passed (objects may still move when an episode starts)."""

    replan_s = 0.2

    def __init__(self, obj: str):
        self.obj = obj
        self._time: float | None = None
        self._plan: tuple[Vec, Vec] | None = None

    def candidates(self, env) -> list[tuple[Vec, Vec, float]]:
        raise NotImplementedError

    def plan(self, env) -> tuple[Vec, Vec]:
        t = float(env.sim.data.time)
        if self._plan is not None and self._time is not None and 0.0 <= t - self._time < self.replan_s:
            return self._plan
        self._plan = choose_grasp(env, self.obj, self.candidates(env))
        self._time = t
        return self._plan

    def point(self, env) -> Vec:
        return self.plan(env)[0]

    def yaw(self, env) -> float:
        return closing_yaw(self.plan(env)[1], near=eef_yaw(env))


class BoxGrasp(PlannedGrasp):
    """Top-down grasp of a box-shaped object across its narrow side, chosen to keep the open gripper clear
    of neighbours: the grasp may slide along either horizontal axis and turn by up to ``max_turn`` (rad)
    while the box still fits between the fingers. ``dz``: grasp height above the box's centre (at least
    1.2 cm above its bottom)."""

    def __init__(self, obj: str, dz: float = 0.002, max_turn: float = 0.35):
        super().__init__(obj)
        self.dz, self.max_turn = dz, max_turn

    def candidates(self, env) -> list[tuple[Vec, Vec, float]]:
        centre, axes, half = box_geom(env, self.obj)
        horizontal = sorted((i for i in range(3) if abs(axes[2, i]) < 0.7), key=lambda k: half[k])
        short, long_ = horizontal[0], horizontal[-1]
        u, v = axes[:, short] * [1, 1, 0], axes[:, long_] * [1, 1, 0]
        u, v = u / np.linalg.norm(u), v / np.linalg.norm(v)
        w, length = 2 * half[short], 2 * half[long_]
        base = centre + [0, 0, max(0.0, 0.012 - box_half_height(env, self.obj)) + self.dz]
        cands = []
        for turn in np.linspace(-self.max_turn, self.max_turn, 7):
            span = w * np.cos(turn) + length * abs(np.sin(turn))  # box extent along the turned axis
            if span > OPEN_GAP - 0.012:
                continue
            ut = np.cos(turn) * u + np.sin(turn) * v
            s_max = max(0.0, (OPEN_GAP - span) / 2 - 0.006)
            t_max = max(0.0, length / 2 - 0.018)
            for s in np.linspace(-s_max, s_max, 5):
                for tt in np.linspace(-t_max, t_max, 5):
                    cost = 0.05 * (abs(s) + abs(tt)) + 0.004 * abs(turn)
                    cands.append((base + s * u + tt * v, ut, cost))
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


#: How far below a mug's rim the gripper site closes, by default.
RIM_DEPTH = 0.016
#: Grasp depths below the top (book, task 5) and below the rim (white mug, task 6) that leave a cloned policy
#: margin: one that closes a centimetre early still holds the object by 2 cm of it. Deeper than the experts
#: themselves need (1.6 cm); docs/libero.md, "Grasp margin".
MARGIN_DEPTH_BOOK = 0.035
MARGIN_DEPTH_MUG = 0.03

#: Top of a plate's flat centre above its body origin.
PLATE_TOP = 0.006


def mug_shape(obj: str) -> MugShape:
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

    def cup_centre(self, env) -> Vec:
        rot = body_mat(env, self.obj)
        return body_pos(env, self.obj) + rot @ [*self.shape.centre, 0.0]

    def candidates(self, env) -> list[tuple[Vec, Vec, float]]:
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
            cands.append((p, u, 0.004 * abs(phi)))
        return cands


def mug_on_plate(
    env, mug: str, label: str, plate: str, plate_label: str, rng, style: Style, depth: float = RIM_DEPTH
) -> list[Stage]:
    """Grasp a mug by its rim (``depth`` below it) and set it down centred on a plate (LIBERO's ``On`` wants
    the mug's body origin within 3 cm of the plate's, the mug touching the plate)."""
    g = MugGrasp(mug, depth=depth)

    def plate_centre(env):
        return body_pos(env, plate) + [0, 0, PLATE_TOP]

    return [
        grasp_stage(f"grasp {label}", g.point, rng, style, yaw=g.yaw, lift=0.10, clear_of=mug, hover=0.08),
        place_stage(
            f"put {label} on {plate_label}",
            lambda env: body_pos(env, mug),
            plate_centre,
            rng,
            style,
            carry=0.14,
            release=0.012,
            jitter_xy=0.008,
        ),
    ]


#: Basket geometry above its body origin: top of the bottom panel, top of the rim.
BASKET_FLOOR, BASKET_RIM = 0.022, 0.146


def basket_slot(env, side: float, rng: np.random.Generator) -> Vec:
    """A point on the basket floor in one half of it (``side`` -1 or +1 along world y)."""
    c = site_pos(env, "basket_1_contain_region")
    floor = body_pos(env, "basket_1")[2] + BASKET_FLOOR
    dx, dy = rng.uniform(-0.015, 0.015), side * rng.uniform(0.02, 0.03)
    return np.array([c[0] + dx, c[1] + dy, floor])


def into_basket(env, obj: str, label: str, side: float, rng, style: Style, grasp) -> list[Stage]:
    """Grasp ``obj`` (``grasp``: ``(point, yaw)`` callables) and drop it into one half of the basket from
    just above the rim (the fingers never enter the basket, so they cannot catch on its walls)."""
    drop = BASKET_RIM - BASKET_FLOOR + 0.025
    point, yaw = grasp
    return [
        grasp_stage(f"grasp {label}", point, rng, style, yaw=yaw, lift=0.12, clear_of=obj),
        place_stage(
            f"put {label} in basket",
            lambda env: body_pos(env, obj),
            lambda env: basket_slot(env, side, rng),
            rng,
            style,
            carry=drop + 0.05,
            release=drop,
        ),
    ]


def box_grasp(obj: str):
    g = BoxGrasp(obj)
    return g.point, g.yaw


class CanGrasp(PlannedGrasp):
    """Top-down grasp of an upright can (a round object) at its body origin, mid-height: any closing axis
    holds it, so the axis is turned (from world y) to keep the open gripper clear of neighbours."""

    def __init__(self, obj: str, dz: float = 0.0, max_turn: float = np.pi / 2):
        super().__init__(obj)
        self.dz, self.max_turn = dz, max_turn

    def candidates(self, env) -> list[tuple[Vec, Vec, float]]:
        p = body_pos(env, self.obj) + [0, 0, self.dz]
        cands = []
        for turn in np.linspace(-self.max_turn, self.max_turn, 13)[1:]:  # -90 and +90 degrees are the same
            u = np.array([-np.sin(turn), np.cos(turn), 0.0])
            cands.append((p, u, 0.004 * abs(turn)))
        return cands


def can_grasp(obj: str):
    g = CanGrasp(obj)
    return g.point, g.yaw


# --------------------------------------------------------------------------- experts


@register
class SoupAndSauceInBasket(ScriptedExpert):
    """Task 0: put both the alphabet soup and the tomato sauce in the basket.

    Each can is grasped upright at mid-height (the closing axis turned away from neighbours) and dropped
    from just above the rim into its own half of the basket.
    """

    task_id = 0

    def plan(self, env, rng: np.random.Generator) -> list[Stage]:
        style = Style.draw(rng)
        side = float(rng.choice([-1.0, 1.0]))
        return into_basket(
            env, "alphabet_soup_1", "alphabet soup", side, rng, style, can_grasp("alphabet_soup_1")
        ) + into_basket(env, "tomato_sauce_1", "tomato sauce", -side, rng, style, can_grasp("tomato_sauce_1"))


@register
class CreamCheeseAndButterInBasket(ScriptedExpert):
    """Task 1: put both the cream cheese box and the butter in the basket.

    Both boxes lie flat; each is grasped across its narrow side (the grasp slides or turns a little where
    the open gripper would hit a neighbour: the milk and orange juice cartons stand close to the cream
    cheese) and dropped from just above the rim into its own half of the basket (the halves are drawn per
    episode), so that the second box does not come to rest on the first without touching the basket.
    """

    task_id = 1

    def plan(self, env, rng: np.random.Generator) -> list[Stage]:
        style = Style.draw(rng)
        side = float(rng.choice([-1.0, 1.0]))
        return into_basket(
            env, "cream_cheese_1", "cream cheese", side, rng, style, box_grasp("cream_cheese_1")
        ) + into_basket(env, "butter_1", "butter", -side, rng, style, box_grasp("butter_1"))


@register
class SoupAndCreamCheeseInBasket(ScriptedExpert):
    """Task 7: put both the alphabet soup and the cream cheese box in the basket.

    The can is grasped upright at mid-height, the box across its narrow side; each is dropped from just
    above the rim into its own half of the basket.
    """

    task_id = 7

    def plan(self, env, rng: np.random.Generator) -> list[Stage]:
        style = Style.draw(rng)
        side = float(rng.choice([-1.0, 1.0]))
        return into_basket(
            env, "alphabet_soup_1", "alphabet soup", side, rng, style, can_grasp("alphabet_soup_1")
        ) + into_basket(env, "cream_cheese_1", "cream cheese", -side, rng, style, box_grasp("cream_cheese_1"))


@register
class MugsOnPlates(ScriptedExpert):
    """Task 4: put the white mug on the left plate and the yellow and white mug on the right plate.

    Each mug is grasped by its rim, away from the handle (one finger inside the cup), and servoed so that
    its body origin, which LIBERO's ``On`` tests against the plate's within 3 cm, comes down over the
    plate's centre.
    """

    task_id = 4

    def plan(self, env, rng: np.random.Generator) -> list[Stage]:
        style = Style.draw(rng)
        return mug_on_plate(env, "porcelain_mug_1", "white mug", "plate_1", "left plate", rng, style) + (
            mug_on_plate(env, "white_yellow_mug_1", "yellow and white mug", "plate_2", "right plate", rng, style)
        )


@register
class MugOnPlatePuddingRight(ScriptedExpert):
    """Task 6: put the white mug on the plate and the chocolate pudding to the right of the plate.

    The mug as in task 4. The pudding goes to LIBERO's ``plate_right_region`` (a 10 cm square on the table;
    ``On`` wants the pudding inside it and touching the table, not the plate), aimed a little past the
    square's middle, away from the plate. Its release point is raised where the open hand, 20 cm long along
    the closing axis, would otherwise come down on the mug just placed.
    """

    task_id = 6

    def plan(self, env, rng: np.random.Generator) -> list[Stage]:
        style = Style.draw(rng)
        obj = "chocolate_pudding_1"
        g = BoxGrasp(obj)
        half_h = box_half_height(env, obj)

        def right_of_plate(env):
            # the region is a 10 cm square on the table: aim a little past its middle, away from the plate
            c = site_pos(env, "living_room_table_plate_right_region")
            return np.array([c[0], c[1] + 0.018, body_pos(env, "plate_1")[2] - 0.002 + half_h])

        mug = mug_on_plate(env, "porcelain_mug_1", "white mug", "plate_1", "plate", rng, style, depth=MARGIN_DEPTH_MUG)
        return mug + [
            grasp_stage("grasp chocolate pudding", g.point, rng, style, yaw=g.yaw, lift=0.10, clear_of=obj),
            place_stage(
                "put chocolate pudding right of plate",
                lambda env: box_centre(env, obj),
                right_of_plate,
                rng,
                style,
                carry=0.12,
                release=0.012,
                jitter_xy=0.01,
                clear_of=obj,
            ),
        ]


BACK_SLOT = "desk_caddy_1_back_contain_region"


@register
class BookInCaddyBack(ScriptedExpert):
    """Task 5: pick up the book and place it in the back compartment of the caddy.

    The book stands on the table; it is grasped from above across its thickness, lifted clear of the caddy,
    turned so that its thickness runs across the slot (world x), lowered into the back compartment until the
    fingertips are just above the back wall, and let go.

    What LIBERO tests: ``In book desk_caddy_1_back_contain_region`` holds when the book's body origin (the
    middle of its bottom face) lies inside the region's box; for a region (a site) the contact test always
    passes. The box's floor is 1.5 mm *above* the compartment's real floor, so a book standing on that floor
    does not satisfy the goal: the goal holds while the book is being lowered into the compartment (its
    bottom up to 13 cm above the floor), which ends the episode before the book is let go.
    """

    task_id = 5

    def plan(self, env, rng: np.random.Generator) -> list[Stage]:
        style = Style.draw(rng)
        book = "black_book_1"
        half_h = box_half_height(env, book)
        g = BoxGrasp(book, dz=half_h - MARGIN_DEPTH_BOOK + rng.uniform(-0.003, 0.003))
        off = np.concatenate([rng.uniform(-0.003, 0.003, 2), [0.0]])
        clear = 0.015 + rng.uniform(0.0, 0.01)  # fingertips above the back wall when lowered
        lift = 0.2 + rng.uniform(0.0, 0.02)
        memo: dict[str, float] = {}

        def slot(env):
            return site_pos(env, BACK_SLOT) + off

        def across_slot(env):
            return closing_yaw(np.array([1.0, 0.0, 0.0]), near=eef_yaw(env))

        def wall_top(env):  # the tallest part of the caddy around the slot (its back wall)
            if "wall" not in memo:
                memo["wall"] = clear_height(env, book, slot(env) - [0, 0, 0.08], radius=0.05)
            return memo["wall"]

        def over_slot(env):  # book centred over the slot, its bottom clear of the caddy's walls
            c = box_centre(env, book)
            err = slot(env) - c
            err[2] = wall_top(env) + 0.03 - (c[2] - half_h)
            return eef_pos(env) + err

        def into_slot(env):  # lower until the fingertips are just above the back wall
            err = slot(env) - box_centre(env, book)
            err[2] = wall_top(env) + 0.01 + clear - eef_pos(env)[2]
            return eef_pos(env) + err

        def up(env):
            return eef_pos(env) + [0, 0, 0.1]

        return [
            grasp_stage("grasp book", g.point, rng, style, yaw=g.yaw, lift=lift, clear_of=book, hover=0.06),
            Stage(
                "place book in back compartment of caddy",
                [
                    MoveTo(
                        over_slot,
                        CLOSE,
                        gain=style.gain,
                        max_speed=style.speed,
                        tol=0.01,
                        max_steps=150,
                        track=True,
                        rotation=yaw_orient(across_slot),
                        rot_tol=0.05,
                    ),
                    MoveTo(
                        into_slot,
                        CLOSE,
                        gain=style.gain,
                        max_speed=0.4 * style.speed,
                        tol=0.006,
                        max_steps=100,
                        track=True,
                        rotation=yaw_orient(across_slot),
                    ),
                    Gripper(OPEN, steps=int(rng.integers(8, 12))),
                    MoveTo(up, OPEN, gain=style.gain, max_speed=style.speed, tol=0.02, max_steps=40),
                ],
            ),
        ]
