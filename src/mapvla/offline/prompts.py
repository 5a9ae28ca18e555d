"""Soft prompts: learnable ``(m, d)`` tensors added element-wise to a frozen policy's prefix embeddings.

``P_k = P_base + V_k`` (the paper's Eq. 2). Three granularities, for the paper's ablation:

- ``universal``: one prompt shared by every task and stage;
- ``task``: one prompt per task, used over the whole trajectory;
- ``stage``: one prompt per (task, stage), retrieved online (MAP-VLA's memory prompts).

A :class:`PromptLayout` maps (task, stage) to a row of the prompt bank, so all prompts of all tasks are
tuned in one run, each training sample picking its prompt by label.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

GRANULARITIES = ("universal", "task", "stage")


@dataclass(frozen=True)
class PromptLayout:
    """Rows of a prompt bank. ``stages_per_task[t]`` is task t's stage count K_t (used by ``stage`` only)."""

    granularity: str
    stages_per_task: tuple[int, ...]

    def __post_init__(self) -> None:
        if self.granularity not in GRANULARITIES:
            raise ValueError(f"unknown prompt granularity {self.granularity!r}; choose one of {GRANULARITIES}")
        if not self.stages_per_task or min(self.stages_per_task) < 1:
            raise ValueError(f"every task needs at least one stage, got {self.stages_per_task}")

    @property
    def num_tasks(self) -> int:
        return len(self.stages_per_task)

    @property
    def num_prompts(self) -> int:
        if self.granularity == "universal":
            return 1
        if self.granularity == "task":
            return self.num_tasks
        return int(sum(self.stages_per_task))

    @property
    def offsets(self) -> np.ndarray:
        return np.concatenate([[0], np.cumsum(self.stages_per_task)[:-1]]).astype(np.int64)

    def index(self, task: int | np.ndarray, stage: int | np.ndarray) -> np.ndarray:
        """Prompt row(s) for task position(s) ``task`` and stage label(s) ``stage``."""
        task = np.asarray(task, dtype=np.int64)
        stage = np.asarray(stage, dtype=np.int64)
        if np.any((task < 0) | (task >= self.num_tasks)):
            raise IndexError(f"task position out of range 0..{self.num_tasks - 1}")
        if self.granularity == "universal":
            return np.zeros(np.broadcast(task, stage).shape, dtype=np.int64)
        if self.granularity == "task":
            return np.broadcast_to(task, np.broadcast(task, stage).shape).copy()
        k = np.asarray(self.stages_per_task)[task]
        if np.any((stage < 0) | (stage >= k)):
            raise IndexError("stage label out of range for its task")
        return self.offsets[task] + stage


class SoftPromptBank(nn.Module):
    """``num_prompts`` soft prompts of shape (m, d), initialised at zero (so tuning starts at the base policy)."""

    def __init__(self, num_prompts: int, prefix_shape: tuple[int, int], init_std: float = 0.0, seed: int = 0):
        super().__init__()
        m, d = prefix_shape
        data = torch.zeros(num_prompts, m, d)
        if init_std > 0:
            data.normal_(0.0, init_std, generator=torch.Generator().manual_seed(seed))
        self.prompts = nn.Parameter(data)

    @property
    def prefix_shape(self) -> tuple[int, int]:
        return tuple(self.prompts.shape[1:])  # type: ignore[return-value]

    def forward(self, index: torch.Tensor) -> torch.Tensor:
        """(B,) prompt rows -> (B, m, d)."""
        return self.prompts[index]
