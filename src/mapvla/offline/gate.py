"""A closed-loop gate on a library's prompts: a finer prompt is kept only where it does not lose to its coarser
parent in rollouts on a screen of init states that no evaluation uses.

Why: a prompt's held-out loss (or chunk error) is measured on demonstration states, and a prompt can lower it
while the policy, driven by that prompt, fails on the states it reaches itself (on the ten-task base a task
prompt with a held-out chunk error 1.7% below the base's succeeded in 3 of 20 episodes against the base's 14;
``docs/experiments.md``). The gate reads success counts per task and arm of a screen and walks the prompt
hierarchy coarse to fine:

- ``universal`` (one prompt for every task) against the base, pooled over the tasks: replaced by zeros (the
  base prefix) when its success rate is ``min_deficit`` or more below the base's;
- each task's ``task`` prompt against what its task now has one level up (the universal prompt, or zeros when
  that was replaced): replaced by it when ``min_deficit`` or more below;
- each task's ``stage`` prompts (as one arm: a rollout uses all of them) against the task's gated ``task``
  prompt: every stage row replaced by it when ``min_deficit`` or more below.

A replaced prompt's screen rate is its replacement's (the same tensor, measured as that arm), so each level is
compared with what the level above really kept. The rule is written before the screen is read; the screen's
init states must stay out of every evaluation of the gated library (``mapvla evaluate`` notes an overlap).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass

import numpy as np
import torch

from mapvla.offline.library import LibraryError, MemoryLibrary

LEVELS = ("universal", "task", "stage")  # coarse to fine; "base" is the level above universal


@dataclass(frozen=True)
class Rate:
    """Screen successes of one arm on one task."""

    successes: int
    trials: int

    def __post_init__(self) -> None:
        if self.trials < 1 or not 0 <= self.successes <= self.trials:
            raise ValueError(f"a screen rate needs 0 <= successes <= trials and trials >= 1, got {self}")

    @property
    def rate(self) -> float:
        return self.successes / self.trials


def _pooled(rates: Mapping[int, Rate]) -> float:
    return sum(r.successes for r in rates.values()) / sum(r.trials for r in rates.values())


@dataclass(frozen=True)
class Decision:
    """What the gate did at one level for one task (``task`` None: the universal level, pooled)."""

    level: str
    task: int | None
    kept: bool
    rate: float  # this level's own screen rate
    parent: str  # what it was compared with: "base", "universal" or "task" (as gated)
    parent_rate: float
    replaced_by: str | None  # "base" (zeros), "universal" or "task", when not kept

    def to_dict(self) -> dict:
        return asdict(self)


def gate_prompts(
    library: MemoryLibrary, screen: Mapping[str, Mapping[int, Rate]], min_deficit: float
) -> tuple[dict[str, torch.Tensor], list[Decision]]:
    """The gated prompt banks and every decision.

    ``screen[arm][task position]`` is a :class:`Rate` for arm ``"base"`` and for every granularity the library
    holds; every arm covers every task of the library. ``min_deficit`` (in (0, 1]): how far below its parent's
    rate a prompt must fall to be replaced."""
    if not 0 < min_deficit <= 1:
        raise ValueError(f"min_deficit must be in (0, 1], got {min_deficit}")
    levels = [g for g in LEVELS if g in library.prompts]
    n = len(library.tasks)
    for arm in ("base", *levels):
        if arm not in screen:
            raise LibraryError(f"the screen has no {arm!r} arm (it needs base and {', '.join(levels)})")
        missing = [t for t in range(n) if t not in screen[arm]]
        if missing:
            raise LibraryError(f"the screen's {arm!r} arm lacks task positions {missing} of the library")
    prompts = {g: p.clone() for g, p in library.prompts.items()}
    zeros = torch.zeros_like(next(iter(library.prompts.values()))[0])
    decisions: list[Decision] = []
    # what each task has at the level above the one being gated: (name, tensor, screen rate)
    above = {t: ("base", zeros, screen["base"][t].rate) for t in range(n)}

    if "universal" in prompts:
        own, parent = _pooled(screen["universal"]), _pooled(screen["base"])
        kept = parent - own < min_deficit
        decisions.append(Decision("universal", None, kept, own, "base", parent, None if kept else "base"))
        if kept:
            above = {t: ("universal", prompts["universal"][0], screen["universal"][t].rate) for t in range(n)}
        else:
            prompts["universal"][0] = zeros

    for level in ("task", "stage"):
        if level not in prompts:
            continue
        layout = library.layout(level)
        for t in range(n):
            name, tensor, parent_rate = above[t]
            own = screen[level][t].rate
            kept = parent_rate - own < min_deficit
            decisions.append(Decision(level, t, kept, own, name, parent_rate, None if kept else name))
            rows = [int(r) for r in np.atleast_1d(layout.index(t, np.arange(library.tasks[t].num_stages)))]
            rows = sorted(set(rows))  # the task level maps every stage to its one row
            if kept:
                above[t] = (level, prompts[level][rows[0]], own)
            else:
                for r in rows:
                    prompts[level][r] = tensor
    return prompts, decisions
