"""Running a scripted expert for one episode, with the recording that data collection needs."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mapvla.data.episode import is_noop
from mapvla.envs.base import Observation
from mapvla.envs.libero.env import LiberoEnv, SimulatorError
from mapvla.experts.expert import ScriptedExpert


@dataclass(frozen=True)
class ActionNoise:
    """Perturbation of the *executed* position action, while the expert's own action is what is recorded.

    The noise is an AR(1) process (correlation ``rho`` per step, stationary std ``std`` in action units; 1.0 =
    5 cm per step), scaled by the expert's commanded speed (``min(1, |a_pos| / full_speed)``), so it vanishes
    when the expert holds still (grasping, releasing) and near the end of fine approaches. The closed-loop
    expert corrects the drift, so demonstrations show recoveries from states a little off the nominal path:
    the usual remedy for compounding errors of policies cloned from scripted experts. Rotation and gripper
    are never perturbed. Off (``std=0``) by default here; data collection turns it on.
    """

    std: float = 0.0
    rho: float = 0.8
    full_speed: float = 0.5

    def __post_init__(self) -> None:
        if self.std < 0 or not 0 <= self.rho < 1 or self.full_speed <= 0:
            raise ValueError(f"ActionNoise: need std >= 0, 0 <= rho < 1, full_speed > 0; got {self}")

    def perturb(self, action: np.ndarray, state: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """One step: returns the executed action and the new noise state (3,)."""
        state = self.rho * state + np.sqrt(1 - self.rho**2) * self.std * rng.standard_normal(3)
        speed = min(1.0, float(np.linalg.norm(action[:3])) / self.full_speed)
        executed = np.array(action, dtype=np.float64, copy=True)
        executed[:3] = np.clip(executed[:3] + speed * state, -1.0, 1.0)
        return executed, state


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


def placement_seed(rng: np.random.Generator) -> int:
    """A reset seed derived from ``rng`` without advancing its stream: the first draw of its next spawned child
    (``Generator.spawn`` counts the children on the generator's seed sequence, so a generator used for several
    episodes gives each its own seed)."""
    return int(rng.spawn(1)[0].integers(2**31))


def reset_for_episode(env: LiberoEnv, *, init_state: int | None, seed: int) -> Observation:
    """``env.reset(init_state, seed)``: with a seed, LIBERO's reset no longer depends on the episodes the
    environment ran before (:meth:`~mapvla.envs.libero.env.LiberoEnv.reset` drops the joint samplers that
    earlier resets left behind, and the seed pins the fixture placement)."""
    return env.reset(init_state=init_state, seed=seed, render=False)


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
    noise: ActionNoise = ActionNoise(),
) -> ExpertEpisode:
    """Run ``expert`` for one episode. Stops ``extra_steps`` after success (or at ``max_steps``).

    The episode starts from evaluation init state ``init_state``, or (``None``) from a fresh object placement
    drawn by LIBERO's reset with ``seed``. It is a function of its arguments alone, not of the episodes that
    ran before in ``env`` or in the process: see :func:`reset_for_episode`. Without ``seed``, the reset is
    seeded from a child of ``rng`` (``rng.spawn``), which leaves ``rng``'s own draws as they were.

    With ``noise``, the executed position action is perturbed (see :class:`ActionNoise`); the recorded action
    is always the expert's own. The noise draws from ``rng`` after the expert's plan, so a zero-noise run and
    a noisy run of the same seed share the plan's randomisation.
    """
    max_steps = env.max_steps if max_steps is None else max_steps
    if seed is None:
        seed = placement_seed(rng)
    obs = reset_for_episode(env, init_state=init_state, seed=seed)
    expert.reset(env, rng)
    rec: dict[str, list] = {k: [] for k in ("s", "a", "k", "p", "q", "g", "sim", "goal")}
    success, steps, after, prev_g, error = False, 0, 0, None, None
    prev_fingers = np.asarray(obs.raw["gripper_qpos"], dtype=np.float64)
    finger_motion = 0.0
    n = np.zeros(3)
    noise_rng = np.random.default_rng(rng.integers(2**63)) if noise.std > 0 else None
    while steps < max_steps:
        action, stage = expert.act(env)
        keep = not (drop_noops and is_noop(action, prev_g, finger_motion))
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
        executed = action
        if noise_rng is not None:
            executed, n = noise.perturb(action, n, noise_rng)
        try:
            res = env.step(executed)
        except SimulatorError as e:
            error = str(e)
            break
        obs = res.observation
        fingers = np.asarray(obs.raw["gripper_qpos"], dtype=np.float64)
        finger_motion, prev_fingers = float(np.max(np.abs(fingers - prev_fingers))), fingers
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
