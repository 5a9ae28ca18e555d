"""libero_10 tasks 2 and 8: the stove knob and the moka pots."""

from __future__ import annotations

import numpy as np

from mapvla.experts.expert import ScriptedExpert, Stage
from mapvla.experts.registry import register
from mapvla.experts.scene import body_pos, joint_qpos, site_pos
from mapvla.experts.stages import grasp_handle, place_held, turn_knob

STOVE_ON = 0.5  # FlatStove.turn_on: joint >= 0.5 rad
MOKA_HANDLE = (0.0, 0.068, 0.04)  # grasp point on a moka pot's handle, in the pot's frame
MOKA_SPACING = 0.105  # centre to centre, for two pots side by side (bodies about 7 cm across, plus handles)
COOK_HALF = 0.075  # the cook region's half size: On() wants the pot's origin within it
BURNER_TOP = 0.025  # burner plate top above the cook region site
MOKA_BASE = 0.066  # a moka pot's origin above its base (its main collision box reaches 6.6 cm below the origin)
#: A pot is let go with its base this far above the burner (plus up to 1 cm drawn per episode) and drops the
#: rest of the way: the hand never pushes the pot onto the burner
MOKA_DROP = 0.012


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
                release=BURNER_TOP + MOKA_BASE + MOKA_DROP,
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
        release = BURNER_TOP + MOKA_BASE + MOKA_DROP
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
