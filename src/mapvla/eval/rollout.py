"""One evaluation episode: a (memory-augmented) policy acting in an :class:`~mapvla.envs.base.Env`.

The usual protocol: the policy predicts a chunk of ``H`` actions and the first ``replan`` of them are
executed before it is queried again. Images are rendered only on the steps where the policy is queried
(or every step when a video is recorded). Every executed step's robot state reaches the retrieval window.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import numpy as np

from mapvla.envs.base import Env
from mapvla.online.augmented import MemoryAugmentedPolicy


@dataclass
class EpisodeResult:
    success: bool
    steps: int
    partial: bool  # the first goal conjunct held at some step (the paper's "partial success")
    goals_reached: list[bool]  # each goal conjunct held at some step
    queries: int
    stages: list[int] = field(default_factory=list)  # current stage after each query (retrieval modes)
    alphas: list[float] = field(default_factory=list)  # ensembling weight per query (mapvla mode)
    # per query (mapvla mode): squared distance of the memory / base chunk to the reference actions, whole
    # chunk and gripper column alone; and the retrieval distance (retrieval modes)
    d_mem: list[float] = field(default_factory=list)
    d_base: list[float] = field(default_factory=list)
    d_mem_gripper: list[float] = field(default_factory=list)
    d_base_gripper: list[float] = field(default_factory=list)
    # per query: the same two distances split by action dimension (A values each)
    d_mem_dims: list[list[float]] = field(default_factory=list)
    d_base_dims: list[list[float]] = field(default_factory=list)
    retrieval_distance: list[float] = field(default_factory=list)
    retrieval_ms: list[float] = field(default_factory=list)
    policy_ms: list[float] = field(default_factory=list)
    # per query, every variant: the sum of the returned chunk, a fingerprint of what the policy did that lets two
    # runs of the same episode be compared query by query (mapvla.eval.drift), the base's included
    chunk_sum: list[float] = field(default_factory=list)
    true_stages: list[int] = field(default_factory=list)  # unused by rollouts; filled by diagnostics
    error: str | None = None
    wall_s: float = 0.0

    def to_dict(self) -> dict:
        return asdict(self)


def run_episode(
    env: Env,
    agent: MemoryAugmentedPolicy,
    *,
    task: str | int | None,
    init_state: int,
    seed: int,
    placement_seed: int | None = None,
    replan: int = 5,
    max_steps: int | None = None,
    video: list | None = None,
) -> EpisodeResult:
    """Run one trial from evaluation init state ``init_state``, or, with ``placement_seed``, from the fresh
    object placement LIBERO's reset draws with that seed (``init_state`` then only keys the policy's noise).
    With ``video`` (a list), append one frame per step as ``(images, info)`` where ``info`` has the current
    stage and alpha."""
    from mapvla.envs.libero.env import SimulatorError

    t0 = time.time()
    max_steps = env.max_steps if max_steps is None else max_steps
    if placement_seed is None:
        obs = env.reset(init_state=init_state, seed=seed, render=True)
    else:
        obs = env.reset(init_state=None, seed=placement_seed, render=True)
    agent.reset(task, seed=seed * 100003 + init_state)
    n_goals = len(env.goal_progress())
    reached = [False] * n_goals
    res = EpisodeResult(success=False, steps=0, partial=False, goals_reached=reached, queries=0)
    queue: list[np.ndarray] = []
    try:
        while res.steps < max_steps:
            if not queue:
                chunk = agent.act(obs)
                queue = list(chunk[: max(1, replan)])
                res.chunk_sum.append(float(np.asarray(chunk, dtype=np.float64).sum()))
                info = agent.last_info
                res.queries += 1
                if "stage" in info:
                    res.stages.append(info["stage"])
                if "alpha" in info:
                    res.alphas.append(info["alpha"])
                    for key in ("d_mem", "d_base", "d_mem_gripper", "d_base_gripper"):
                        getattr(res, key).append(info[key])
                    for key in ("d_mem_dims", "d_base_dims"):
                        if key in info:  # a remote agent of an older server may not send them
                            getattr(res, key).append(info[key])
                if "distance" in info:
                    res.retrieval_distance.append(info["distance"])
                res.retrieval_ms.append(info.get("retrieval_ms", 0.0))
                res.policy_ms.append(info.get("policy_ms", 0.0))
            else:
                agent.observe(obs.state)
            action = queue.pop(0)
            render = not queue or video is not None
            step = env.step(action, render=render)
            obs = step.observation
            res.steps += 1
            for g, ok in enumerate(env.goal_progress()):
                reached[g] = reached[g] or ok
            if video is not None:
                video.append((obs.images, dict(agent.last_info)))
            if step.success:
                res.success = True
                break
    except SimulatorError as e:
        res.error = str(e)
    res.partial = bool(reached[0]) if reached else False
    res.goals_reached = reached
    res.wall_s = time.time() - t0
    return res
