"""The in-memory form of one demonstration, whatever file format it came from."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mapvla.shared.schema import ACTION_DIM, STATE_DIM

#: A step whose action moves less than this (position and rotation) with an unchanged gripper command, while
#: the fingers are at rest, is a no-op.
NOOP_TOL = 1e-4
#: Fingers whose joint positions changed by more than this (m) over the last step are still moving.
FINGER_REST_TOL = 1e-4


def is_noop(action: np.ndarray, prev_gripper: float | None, finger_motion: float = 0.0) -> bool:
    """A step that changes nothing: no arm motion, the same gripper command as before, the fingers at rest.

    The finger condition matters for scripted experts, which hold still while the gripper closes or opens
    (robosuite moves the fingers over a dozen steps): dropping those steps, as the usual no-op filter for
    human LIBERO demos does, leaves demonstrations that close and lift at once, and a policy cloned from
    them lifts with open fingers. ``finger_motion``: largest change of a finger joint over the last step
    (0 where it is not known: the rule for human demos).
    """
    small = np.linalg.norm(action[:6]) < NOOP_TOL
    same_command = prev_gripper is None or action[6] == prev_gripper
    return bool(small and same_command and finger_motion <= FINGER_REST_TOL)


class EpisodeError(ValueError):
    """An episode whose arrays disagree (lengths, shapes, non-finite values)."""


@dataclass
class Episode:
    """One demonstration: per-frame arrays of equal length ``T``.

    ``states`` is the robot state observed *before* ``actions`` was applied: in mapvla's own data the 8-D
    eef position, axis-angle and gripper qpos with 7-D actions; datasets made elsewhere keep their own sizes.
    ``images`` maps camera name (``"agentview"``, ``"wrist"``) to ``(T, H, W, 3)`` uint8, or is ``None`` when
    the images were not loaded. ``stages`` are the expert's own sub-goal annotations (the
    ground truth that segmentation and retrieval are measured against), when the source has them.
    """

    instruction: str
    states: np.ndarray
    actions: np.ndarray
    task_index: int = 0  # index of the instruction in the dataset's task table
    suite: str | None = None
    task_id: int | None = None  # the benchmark's own task id (e.g. 0..9 in libero_10)
    eef_pos: np.ndarray | None = None
    eef_quat: np.ndarray | None = None
    gripper_qpos: np.ndarray | None = None
    images: dict[str, np.ndarray] | None = None
    stages: np.ndarray | None = None
    stage_names: list[str] | None = None
    meta: dict = field(default_factory=dict)
    episode_index: int = -1

    def __len__(self) -> int:
        return int(self.states.shape[0])

    def validate(
        self, where: str = "episode", *, state_dim: int | None = STATE_DIM, action_dim: int | None = ACTION_DIM
    ) -> Episode:
        """Check shapes and finiteness; raise :class:`EpisodeError` naming the field that is wrong.

        ``state_dim`` / ``action_dim``: the per-frame sizes required (mapvla's 8 and 7 by default; a dataset's
        own sizes when it was read from one; ``None``: any size).
        """
        t = len(self.states) if self.states.ndim >= 1 else -1
        if self.states.ndim != 2 or (state_dim is not None and self.states.shape[1] != state_dim):
            raise EpisodeError(f"{where}: states must be (T, {state_dim or 'D'}), got {self.states.shape}")
        if self.actions.ndim != 2 or (action_dim is not None and self.actions.shape[1] != action_dim):
            raise EpisodeError(f"{where}: actions must be (T, {action_dim or 'D'}), got {self.actions.shape}")
        if t == 0:
            raise EpisodeError(f"{where}: empty episode (0 frames)")
        checks: list[tuple[str, np.ndarray | None, tuple]] = [
            ("actions", self.actions, tuple(self.actions.shape[1:])),
            ("eef_pos", self.eef_pos, (3,)),
            ("eef_quat", self.eef_quat, (4,)),
            ("gripper_qpos", self.gripper_qpos, (2,)),
            ("stages", self.stages, ()),
        ]
        for cam, img in (self.images or {}).items():
            checks.append((f"images[{cam}]", img, img.shape[1:]))
        for name, arr, tail in checks:
            if arr is None:
                continue
            if len(arr) != t:
                raise EpisodeError(f"{where}: {name} has {len(arr)} frames but states has {t}")
            if tuple(arr.shape[1:]) != tuple(tail):
                raise EpisodeError(f"{where}: {name} has per-frame shape {arr.shape[1:]}, expected {tail}")
        for name in ("states", "actions", "eef_pos", "eef_quat", "gripper_qpos"):
            arr = getattr(self, name)
            if arr is not None and not np.all(np.isfinite(arr)):
                bad = int(np.argwhere(~np.isfinite(arr))[0][0])
                raise EpisodeError(f"{where}: {name} has a non-finite value at frame {bad}")
        names = self.stage_names
        if self.stages is not None and names is not None and len(self.stages):  # noqa: SIM102
            if self.stages.min() < 0 or self.stages.max() >= len(names):
                raise EpisodeError(f"{where}: stage annotations out of range 0..{len(self.stage_names) - 1}")
        return self
