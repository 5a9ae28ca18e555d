"""The observation schema every layer speaks: camera names, state and action sizes, one observation."""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

__all__ = ["CAMERAS", "STATE_DIM", "ACTION_DIM", "Observation", "TaskIdentity", "normalize_text"]

#: Names of the two cameras every policy in mapvla sees, in a fixed order.
CAMERAS: tuple[str, ...] = ("agentview", "wrist")

#: The 8-D robot state used throughout: eef position (3), eef orientation as axis-angle (3), gripper qpos (2).
STATE_DIM = 8
ACTION_DIM = 7


@dataclass
class Observation:
    """One observation of the robot and the scene.

    ``state`` is the 8-D robot state; ``images`` maps camera name to an HxWx3 uint8 image (already in the
    policy's orientation) and is ``None`` on steps that were not rendered. ``raw`` keeps the raw simulator
    quantities (eef position and quaternion, gripper qpos) that the state was made from.
    """

    state: np.ndarray
    instruction: str
    images: dict[str, np.ndarray] | None = None
    raw: dict[str, np.ndarray] = field(default_factory=dict)


def normalize_text(text: str) -> str:
    """An instruction as compared across sources (a library's tasks, an environment's BDDL, a client's prompt):
    lower case, punctuation dropped, words joined by single spaces."""
    return " ".join(re.findall(r"[a-z0-9]+", str(text).lower()))


@dataclass(frozen=True)
class TaskIdentity:
    """What a task *is*, as the environment reports it: the instruction stated by the scene's own task
    file (not a registry's copy of it) and the scene it is played in.

    ``suite`` and ``task_id`` say where the task was found; they are not its identity (a suite derived from
    another may reorder or change tasks under the same ids). Two identities name the same task when their
    normalised instructions agree and, where both know it, their scenes agree.
    """

    instruction: str
    scene: str | None = None
    suite: str | None = None
    task_id: int | None = None

    def same_task(self, instruction: str, scene: str | None = None) -> bool:
        if normalize_text(instruction) != normalize_text(self.instruction):
            return False
        return scene is None or self.scene is None or scene == self.scene
