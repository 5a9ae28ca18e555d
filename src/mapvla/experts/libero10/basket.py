"""libero_10 tasks 0, 1 and 7: two objects into the basket."""

from __future__ import annotations

import numpy as np

from mapvla.experts.expert import ScriptedExpert, Stage
from mapvla.experts.geometry import Vec
from mapvla.experts.grasps import box_grasp, can_grasp
from mapvla.experts.registry import register
from mapvla.experts.scene import body_pos, site_pos
from mapvla.experts.stages import Style, grasp_stage, place_stage

#: Basket geometry above its body origin: top of the bottom panel, top of the rim.
BASKET_FLOOR, BASKET_RIM = 0.022, 0.146


def basket_slot(env, side: float, rng: np.random.Generator) -> Vec:
    """A point on the basket floor in one half of it (``side`` -1 or +1 along world y)."""
    c = site_pos(env, "basket_1_contain_region")
    floor = body_pos(env, "basket_1")[2] + BASKET_FLOOR
    # 2-3 cm off the middle: each object lands in its own half, clear of the rim
    dx, dy = rng.uniform(-0.015, 0.015), side * rng.uniform(0.02, 0.03)
    return np.array([c[0] + dx, c[1] + dy, floor])


def into_basket(env, obj: str, label: str, side: float, rng, style: Style, grasp) -> list[Stage]:
    """Grasp ``obj`` (``grasp``: ``(point, yaw)`` callables) and drop it into one half of the basket from
    just above the rim (the fingers never enter the basket, so they cannot catch on its walls)."""
    # the object's origin is let go 2.5 cm above the rim's height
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
            carry=drop + 0.05,  # carried 5 cm higher than the drop, over the rim
            release=drop,
        ),
    ]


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
