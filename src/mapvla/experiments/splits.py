"""The fixed held-out demonstrations of every task: what no policy training and no prompt tuning sees.

Rule: within each task (grouped by benchmark ``task_id``, else by dataset ``task_index``), the episodes
are taken in dataset order (ascending ``episode_index``) and the **last** ``holdout_per_task`` of them are
held out; the others are the training demonstrations. The rule depends on nothing but the episodes'
indices and tasks, so the same dataset gives the same split on every machine and in every run, and a
dataset extended by collecting more episodes keeps its earlier training episodes in training (the
held-out set moves to the newest episodes, which is why it is stated by rule and recorded by index).

The default ``holdout_per_task=4`` holds out 4 of 40 demonstrations per task (10%).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Protocol

from mapvla.shared.errors import InputError

DEFAULT_HOLDOUT_PER_TASK = 4


class SplitError(InputError):
    """A split that cannot be made (a task with too few demonstrations, a bad count)."""


class _Meta(Protocol):
    episode_index: int
    task_index: int
    task_id: int | None


@dataclass(frozen=True)
class Split:
    """Training and held-out episode indices (each ascending) and the held-out indices per task."""

    train_ids: tuple[int, ...]
    heldout_ids: tuple[int, ...]
    heldout_by_task: dict[int, tuple[int, ...]]
    holdout_per_task: int

    def to_dict(self) -> dict:
        return {
            "rule": "last holdout_per_task episodes of each task in dataset order",
            "holdout_per_task": self.holdout_per_task,
            "train_ids": list(self.train_ids),
            "heldout_ids": list(self.heldout_ids),
            "heldout_by_task": {str(k): list(v) for k, v in self.heldout_by_task.items()},
        }


def _task_of(m: _Meta) -> int:
    return int(m.task_id) if m.task_id is not None else int(m.task_index)


def split_episodes(metas: Iterable[_Meta], holdout_per_task: int = DEFAULT_HOLDOUT_PER_TASK) -> Split:
    """Split episodes (anything with ``episode_index``, ``task_index``, ``task_id``) by the rule above.

    Raises :class:`SplitError` when ``holdout_per_task`` is negative or a task has no more than
    ``holdout_per_task`` demonstrations (it would keep none for training).
    """
    if isinstance(holdout_per_task, bool) or not isinstance(holdout_per_task, int) or holdout_per_task < 0:
        raise SplitError(f"holdout_per_task must be an integer >= 0, got {holdout_per_task!r}")
    by_task: dict[int, list[int]] = {}
    seen: set[int] = set()
    for m in metas:
        idx = int(m.episode_index)
        if idx in seen:
            raise SplitError(f"episode_index {idx} appears twice")
        seen.add(idx)
        by_task.setdefault(_task_of(m), []).append(idx)
    if not by_task:
        raise SplitError("no episodes to split")
    train: list[int] = []
    held: dict[int, tuple[int, ...]] = {}
    for task in sorted(by_task):
        ids = sorted(by_task[task])
        if len(ids) <= holdout_per_task:
            raise SplitError(
                f"task {task} has {len(ids)} demonstrations; holding out {holdout_per_task} needs at least "
                f"{holdout_per_task + 1} (lower holdout_per_task, or collect more)"
            )
        cut = len(ids) - holdout_per_task
        train += ids[:cut]
        held[task] = tuple(ids[cut:])
    return Split(
        train_ids=tuple(sorted(train)),
        heldout_ids=tuple(sorted(i for v in held.values() for i in v)),
        heldout_by_task=held,
        holdout_per_task=holdout_per_task,
    )
