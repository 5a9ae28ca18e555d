"""libero_10 task 5: the book into the back compartment of the desk caddy."""

from __future__ import annotations

import numpy as np

from mapvla.experts.expert import ScriptedExpert, Stage
from mapvla.experts.grasps import BoxGrasp, clear_height, closing_yaw
from mapvla.experts.primitives import CLOSE, OPEN, Gripper, MoveTo
from mapvla.experts.registry import register
from mapvla.experts.scene import box_centre, box_half_height, eef_pos, eef_yaw, site_pos
from mapvla.experts.stages import Style, grasp_stage, yaw_orient

BACK_SLOT = "desk_caddy_1_back_contain_region"
#: Grasp depth below the book's top, deeper than the expert itself needs (1.6 cm): a cloned policy that closes
#: a centimetre early still holds the book by 2 cm of it (docs/libero.md, "Grasp margin").
MARGIN_DEPTH_BOOK = 0.035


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
        lift = 0.2 + rng.uniform(0.0, 0.02)  # high, before the book is carried over the caddy's walls
        memo: dict[str, float] = {}

        def slot(env):
            return site_pos(env, BACK_SLOT) + off

        def across_slot(env):
            return closing_yaw(np.array([1.0, 0.0, 0.0]), near=eef_yaw(env))

        def wall_top(env):  # the tallest part of the caddy around the slot (its back wall)
            if "wall" not in memo:
                memo["wall"] = clear_height(env, book, slot(env) - [0, 0, 0.08], radius=0.05)
            return memo["wall"]

        def over_slot(env):  # book centred over the slot, its bottom 3 cm clear of the caddy's walls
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
                    # turned before lowering: the book's thickness must run across the narrow slot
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
