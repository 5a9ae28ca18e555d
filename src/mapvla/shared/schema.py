"""The observation schema every layer speaks: camera names, state and action sizes, one observation."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["CAMERAS", "STATE_DIM", "ACTION_DIM", "Observation"]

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
