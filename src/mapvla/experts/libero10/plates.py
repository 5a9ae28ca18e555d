"""libero_10 tasks 4 and 6: mugs onto plates (and a pudding beside one)."""

from __future__ import annotations

import numpy as np

from mapvla.experts.expert import ScriptedExpert, Stage
from mapvla.experts.grasps import RIM_DEPTH, BoxGrasp, MugGrasp
from mapvla.experts.registry import register
from mapvla.experts.scene import body_pos, box_centre, box_half_height, site_pos
from mapvla.experts.stages import Style, grasp_stage, place_stage

#: Top of a plate's flat centre above its body origin.
PLATE_TOP = 0.006
#: Grasp depth below the rim of the white mug in task 6, deeper than the expert itself needs
#: (:data:`~mapvla.experts.grasps.RIM_DEPTH`): a cloned policy that closes a centimetre early still holds the
#: mug by 2 cm of its wall (docs/libero.md, "Grasp margin").
MARGIN_DEPTH_MUG = 0.03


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
            release=0.012,  # let go 1.2 cm above the plate top; the mug drops the rest of the way
            jitter_xy=0.008,  # well inside ``On``'s 3 cm
        ),
    ]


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
            # the region is a 10 cm square on the table: aim a little past its middle, away from the plate;
            # the height is the pudding's centre when it stands on the table (2 mm below the plate's origin)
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
