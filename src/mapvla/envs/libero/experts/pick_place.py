"""Experts for the pick-and-place tasks of libero_10 (tasks 0, 1, 4, 5, 6, 7)."""

from __future__ import annotations

import numpy as np

from mapvla.envs.libero.experts.base import (
    ScriptedExpert,
    Stage,
    Style,
    Vec,
    body_pos,
    closing_yaw,
    grasp_stage,
    pick_and_place,
    place_stage,
    site_pos,
)
from mapvla.envs.libero.experts.registry import register

# --------------------------------------------------------------------------- object geometry


def collision_geoms(env, obj: str) -> list[int]:
    """MuJoCo ids of the collision geoms on an object's root body."""
    bid = env.robosuite_env.obj_body_id[obj]
    m = env.sim.model
    return [
        g for g in range(m.ngeom) if m.geom_bodyid[g] == bid and (m.geom_contype[g] or m.geom_conaffinity[g])
    ]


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


def box_top(env, obj: str) -> float:
    centre, axes, half = box_geom(env, obj)
    return float(centre[2] + np.abs(axes[2]) @ half)


def box_half_height(env, obj: str) -> float:
    _, axes, half = box_geom(env, obj)
    return float(np.abs(axes[2]) @ half)


def box_thin_axis(env, obj: str) -> Vec:
    """The box's shortest horizontal axis (the direction to close the fingers along)."""
    _, axes, half = box_geom(env, obj)
    horizontal = [i for i in range(3) if abs(axes[2, i]) < 0.7]
    i = min(horizontal, key=lambda k: half[k])
    return axes[:, i]


def box_centre(env, obj: str) -> Vec:
    return box_geom(env, obj)[0]


def box_yaw(obj: str):
    return lambda env: closing_yaw(box_thin_axis(env, obj))


# --------------------------------------------------------------------------- experts


@register
class SoupAndSauceInBasket(ScriptedExpert):
    """Task 0: put both the alphabet soup and the tomato sauce in the basket."""

    task_id = 0

    def plan(self, env, rng: np.random.Generator) -> list[Stage]:
        def basket(env):
            return body_pos(env, "basket_1") + np.concatenate([rng.uniform(-0.02, 0.02, 2), [0.0]])

        return pick_and_place("alphabet_soup_1", basket, rng, grasp_dz=0.0) + pick_and_place(
            "tomato_sauce_1", basket, rng, grasp_dz=0.0
        )


def basket_slot(env, obj: str, side: float, rng: np.random.Generator, height: float) -> Vec:
    """A drop point in one half of the basket (``side`` -1 or +1 along world y) for ``obj``'s centre."""
    c = site_pos(env, "basket_1_contain_region")
    floor = body_pos(env, "basket_1")[2] + 0.022  # top of the basket's bottom panel
    return np.array([c[0] + rng.uniform(-0.015, 0.015), c[1] + side * rng.uniform(0.022, 0.032), floor + height])


def box_into_basket(env, obj: str, label: str, side: float, rng, style: Style) -> list[Stage]:
    """Grasp a flat box across its narrow side and drop it into one half of the basket."""
    half_h = box_half_height(env, obj)

    def grasp_point(env):
        return box_centre(env, obj) + [0, 0, max(0.0, 0.012 - half_h) + 0.002]

    return [
        grasp_stage(f"grasp {label}", grasp_point, rng, style, yaw=box_yaw(obj), lift=0.12),
        place_stage(
            f"put {label} in basket",
            lambda env: box_centre(env, obj),
            lambda env: basket_slot(env, obj, side, rng, half_h),
            rng,
            style,
            carry=0.16,
            release=0.035,
        ),
    ]


def can_into_basket(env, obj: str, label: str, side: float, rng, style: Style) -> list[Stage]:
    """Grasp an upright can at mid-height and drop it into one half of the basket."""
    half_h = 0.038

    return [
        grasp_stage(f"grasp {label}", lambda env: body_pos(env, obj), rng, style, lift=0.12),
        place_stage(
            f"put {label} in basket",
            lambda env: body_pos(env, obj),
            lambda env: basket_slot(env, obj, side, rng, half_h),
            rng,
            style,
            carry=0.17,
            release=0.03,
        ),
    ]


@register
class CreamCheeseAndButterInBasket(ScriptedExpert):
    """Task 1: put both the cream cheese box and the butter in the basket."""

    task_id = 1

    def plan(self, env, rng: np.random.Generator) -> list[Stage]:
        style = Style.draw(rng)
        side = float(rng.choice([-1.0, 1.0]))
        return box_into_basket(env, "cream_cheese_1", "cream cheese", side, rng, style) + box_into_basket(
            env, "butter_1", "butter", -side, rng, style
        )


@register
class SoupAndCreamCheeseInBasket(ScriptedExpert):
    """Task 7: put both the alphabet soup and the cream cheese box in the basket."""

    task_id = 7

    def plan(self, env, rng: np.random.Generator) -> list[Stage]:
        style = Style.draw(rng)
        side = float(rng.choice([-1.0, 1.0]))
        return can_into_basket(env, "alphabet_soup_1", "alphabet soup", side, rng, style) + box_into_basket(
            env, "cream_cheese_1", "cream cheese", -side, rng, style
        )
