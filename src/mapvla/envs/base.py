"""The benchmark-environment interface.

A simulator plugs into mapvla by implementing :class:`Env`: reset to an evaluation init state (or a fresh
placement drawn from a seed), step one action, observe the 8-D robot state and, only when asked, the camera
images. Everything above this file (data collection, evaluation, the experiments) talks to this interface.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from mapvla.shared.schema import ACTION_DIM, CAMERAS, STATE_DIM, Observation

__all__ = ["CAMERAS", "STATE_DIM", "ACTION_DIM", "Observation", "StepResult", "Env"]


@dataclass
class StepResult:
    observation: Observation
    success: bool
    info: dict = field(default_factory=dict)


@runtime_checkable
class Env(Protocol):
    """A manipulation task the policy is evaluated on (one task of a suite)."""

    suite: str
    task_id: int
    instruction: str
    max_steps: int

    @property
    def num_init_states(self) -> int: ...

    def reset(self, init_state: int | None = None, seed: int | None = None, render: bool = True) -> Observation:
        """Start an episode: from evaluation init state ``init_state``, or a fresh placement drawn with ``seed``."""
        ...

    def step(self, action: np.ndarray, render: bool = False) -> StepResult: ...

    def render(self) -> dict[str, np.ndarray]: ...

    def success(self) -> bool: ...

    def goal_progress(self) -> list[bool]:
        """Which of the task's goal conjuncts hold now (in the order the task states them)."""
        ...

    def close(self) -> None: ...
