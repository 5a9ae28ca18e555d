"""The expert: a task's named stages, run in order.

An expert is a list of *stages* (the task's sub-goals, e.g. "grasp the soup", "soup into basket"), each a list
of *primitives* (:mod:`mapvla.experts.primitives`). The stage index at each step is recorded with the
demonstration, so stage labels come for free. Primitives read object poses and joint positions straight from
the simulator, so the expert needs no vision. Every expert is randomised by the ``rng`` it is reset with
(approach offsets, speeds, heights), so that demonstrations of one task are varied, as human ones are, yet
reproducible from the seed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from mapvla.experts.geometry import Vec
from mapvla.experts.primitives import OPEN, Primitive

if TYPE_CHECKING:
    from mapvla.envs.libero.env import LiberoEnv


@dataclass
class Stage:
    """A named sub-goal of a task and the primitives that achieve it, run in order."""

    name: str
    primitives: list[Primitive]


class ScriptedExpert:
    """Runs a task's stages in order; ``act`` returns ``(action, stage index)``; ``done`` when all ran.

    Subclasses set :attr:`suite` and :attr:`task_id` and implement :meth:`plan`, which builds the stages for
    one episode from the current scene and the episode's ``rng``. A primitive that ends at once (its target
    already reached) takes no step: ``act`` moves on to the next one within the same call. Once all stages
    ran, ``act`` holds still with the gripper open.
    """

    #: LIBERO suite and task id this expert solves.
    suite: str = "libero_10"
    task_id: int = -1

    def __init__(self) -> None:
        self.stages: list[Stage] = []
        self._stage = 0
        self._prim = 0
        self._started = False
        self.rng = np.random.default_rng(0)

    @property
    def stage_names(self) -> list[str]:
        return [s.name for s in self.stages]

    def plan(self, env: LiberoEnv, rng: np.random.Generator) -> list[Stage]:
        raise NotImplementedError

    def reset(self, env: LiberoEnv, rng: np.random.Generator) -> None:
        """Plan a new episode from the scene as it is now (after the environment's reset)."""
        self.rng = rng
        self.stages = self.plan(env, rng)
        self._stage = 0
        self._prim = 0
        self._started = False

    @property
    def done(self) -> bool:
        return self._stage >= len(self.stages)

    @property
    def stage(self) -> int:
        return min(self._stage, len(self.stages) - 1)

    def act(self, env: LiberoEnv) -> tuple[Vec, int]:
        while not self.done:
            prims = self.stages[self._stage].primitives
            if self._prim >= len(prims):
                self._stage += 1
                self._prim = 0
                self._started = False
                continue
            prim = prims[self._prim]
            if not self._started:
                prim.start(env)
                self._started = True
            a = prim.act(env)
            if a is None:
                self._prim += 1
                self._started = False
                continue
            return np.clip(a, -1.0, 1.0), self._stage
        a = np.zeros(7)
        a[6] = OPEN
        return a, len(self.stages) - 1
