"""Running a scripted expert: one episode, with the recording that data collection needs."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mapvla.envs.libero.env import LiberoEnv, SimulatorError
from mapvla.envs.libero.experts.base import ScriptedExpert

#: A step whose action moves less than this (position and rotation) with an unchanged gripper is a no-op.
NOOP_TOL = 1e-4


@dataclass
class ExpertEpisode:
    """What one expert episode produced. Arrays are per kept step (no-op steps dropped when recording)."""

    success: bool
    steps: int  # environment steps taken (after the wait steps)
    stage_names: list[str]
    states: np.ndarray  # (T, 8) state *before* each action
    actions: np.ndarray  # (T, 7)
    stages: np.ndarray  # (T,) expert stage index at each kept step
    eef_pos: np.ndarray  # (T, 3)
    eef_quat: np.ndarray  # (T, 4)
    gripper_qpos: np.ndarray  # (T, 2)
    sim_states: list[np.ndarray] = field(default_factory=list)  # (T,) flattened MuJoCo states, if recorded
    goal_progress: list[list[bool]] = field(default_factory=list)  # per kept step, if recorded
    error: str | None = None


def is_noop(action: np.ndarray, prev_gripper: float | None) -> bool:
    small = np.linalg.norm(action[:6]) < NOOP_TOL
    return bool(small and (prev_gripper is None or action[6] == prev_gripper))


def run_expert(
    env: LiberoEnv,
    expert: ScriptedExpert,
    rng: np.random.Generator,
    *,
    init_state: int | None = None,
    seed: int | None = None,
    max_steps: int | None = None,
    record: bool = False,
    drop_noops: bool = True,
    extra_steps: int = 5,
) -> ExpertEpisode:
    """Run ``expert`` for one episode. Stops ``extra_steps`` after success (or at ``max_steps``)."""
    max_steps = env.max_steps if max_steps is None else max_steps
    obs = env.reset(init_state=init_state, seed=seed, render=False)
    expert.reset(env, rng)
    rec: dict[str, list] = {k: [] for k in ("s", "a", "k", "p", "q", "g", "sim", "goal")}
    success, steps, after, prev_g, error = False, 0, 0, None, None
    while steps < max_steps:
        action, stage = expert.act(env)
        keep = not (drop_noops and is_noop(action, prev_g))
        if record and keep:
            rec["s"].append(obs.state)
            rec["a"].append(action.astype(np.float32))
            rec["k"].append(stage)
            rec["p"].append(obs.raw["eef_pos"])
            rec["q"].append(obs.raw["eef_quat"])
            rec["g"].append(obs.raw["gripper_qpos"])
            rec["sim"].append(env.get_sim_state())
            rec["goal"].append(env.goal_progress())
        prev_g = action[6]
        try:
            res = env.step(action)
        except SimulatorError as e:
            error = str(e)
            break
        obs = res.observation
        steps += 1
        if res.success:
            success = True
        if success:
            after += 1
            if after >= extra_steps:
                break
        elif expert.done:
            # plan finished without success: give the scene a moment to settle, then stop
            after += 1
            if after >= 30:
                break

    def arr(key, shape, dtype=np.float32):
        return np.asarray(rec[key], dtype=dtype) if rec[key] else np.zeros((0, *shape), dtype=dtype)

    return ExpertEpisode(
        success=success,
        steps=steps,
        stage_names=expert.stage_names,
        states=arr("s", (8,)),
        actions=arr("a", (7,)),
        stages=arr("k", (), np.int64),
        eef_pos=arr("p", (3,)),
        eef_quat=arr("q", (4,)),
        gripper_qpos=arr("g", (2,)),
        sim_states=rec["sim"],
        goal_progress=rec["goal"],
        error=error,
    )
