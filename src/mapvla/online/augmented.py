"""Memory-augmented action generation: a wrapper that gives any :class:`VLAPolicy` the memory library.

At each policy query (the paper's online loop): (a) observe, (b) retrieve the best-matching window of
the task's demonstrations within one stage of the current stage, which sets the current stage and gives
reference actions, (c) run the frozen policy twice in one batched call (base prefix and prefix + V_k,
the *same* noise for both, so the blend compares prompts rather than random draws), (d) blend the two chunks
with alpha = softmax(-||A_mem - A_ref||^2, -||A_base - A_ref||^2).

The same wrapper runs the paper's ablation variants (``mode``): ``base`` (the policy alone), ``universal``
(one prompt for everything), ``task`` (one prompt per task), ``stage`` (retrieved stage prompt, no
ensembling) and ``mapvla`` (the full method).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from mapvla.offline.library import MemoryLibrary
from mapvla.online.ensemble import ensemble
from mapvla.online.retrieval import DEFAULT_RETRIEVAL_FEATURES, Retriever, pad_window
from mapvla.policies.base import PrefixEmbedding, VLAPolicy
from mapvla.shared.checks import valid_noise_scale
from mapvla.shared.features import StateFeatures
from mapvla.shared.schema import Observation, TaskIdentity

MODES = ("base", "universal", "task", "stage", "mapvla")
# how the ensemble measures the two chunks' distances to the reference actions: "none" is the paper's plain
# squared L2; "action_std" divides every action dimension by the std of that dimension over the task's
# demonstration actions in the library (a documented option, never the default)
NORMALIZE = ("none", "action_std")
# where the prompts come from: "library" (the tuned ones: the method) or "random" (a control: every prompt
# replaced by a random direction with the same norm per token, fixed per (granularity, task, stage); zero
# prompts stay zero). The control keeps the size of the perturbation and the ensemble's reference-guided
# choice between two chunks, and takes away what the tuning learned. "zero" (a control: no prompt at all)
# leaves, with independent noise, the reference-guided choice between two samples of the base policy
PROMPTS = ("library", "random", "zero")
# the noise of mapvla mode's two passes: "shared" (one draw for both, the same as the base mode's: the blend then
# compares the prompts, not two random draws) or "independent" (the prompted pass gets its own draw, from a
# second generator, so the base pass keeps the base mode's noise: the blend then also chooses between samples)
NOISE = ("shared", "independent")
# mapvla mode's first pass: "base" (the paper: the frozen policy's own prefix) or "prompted" (a control: the
# first pass gets the stage prompt too, so both passes are prompted samples; with noise="independent" and a
# plain average it is the stage prompt at the full method's compute, two samples averaged)
FIRST_PASS = ("base", "prompted")
# the initial noise of every flow sample is drawn as usual and multiplied by ``noise_scale`` (a sampling
# temperature of the policy, applied to every pass of every mode): 1 is the policy's own sampler; 0 starts
# every sample at the prior's mean, so the chunk no longer depends on the draw. The draws themselves are
# unchanged, so a scaled variant stays paired with the unscaled one (same generator sequence per episode).


@dataclass(frozen=True)
class AugmentConfig:
    mode: str = "mapvla"
    window: int | None = None  # W; None: the library's setting
    temperature: float = 1.0  # alpha = softmax(-d / temperature); 1.0 is the paper's formula
    num_steps: int | None = None  # Euler steps; None: the policy's default
    normalize: str = "none"  # ensemble distance: "none" (the paper) or "action_std" (see NORMALIZE)
    prompts: str = "library"  # "library" (the method) or "random" (a control, see PROMPTS)
    noise: str = "shared"  # mapvla mode's two passes: "shared" or "independent" (see NOISE)
    noise_scale: float = 1.0  # initial flow noise multiplied by this (1: the policy's sampler; see NOISE)
    first_pass: str = "base"  # mapvla mode's first pass: "base" (the paper) or "prompted" (see FIRST_PASS)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"unknown mode {self.mode!r}; choose one of {MODES}")
        if self.temperature <= 0:
            raise ValueError("temperature must be > 0")
        if self.normalize not in NORMALIZE:
            raise ValueError(f"unknown normalize {self.normalize!r}; choose one of {NORMALIZE}")
        if self.prompts not in PROMPTS:
            raise ValueError(f"unknown prompts {self.prompts!r}; choose one of {PROMPTS}")
        if self.noise not in NOISE:
            raise ValueError(f"unknown noise {self.noise!r}; choose one of {NOISE}")
        if self.first_pass not in FIRST_PASS:
            raise ValueError(f"unknown first_pass {self.first_pass!r}; choose one of {FIRST_PASS}")
        if self.first_pass != "base" and self.mode != "mapvla":
            raise ValueError(f"first_pass {self.first_pass!r} concerns mapvla mode's two passes, not {self.mode!r}")
        if not valid_noise_scale(self.noise_scale):
            raise ValueError(f"noise_scale must be finite and >= 0, got {self.noise_scale!r}")


#: offset of the second generator's seed (``noise="independent"``): any fixed value apart from the episode seeds
_SECOND_NOISE = 0x9E3779B9


def random_prompt_like(prompt: torch.Tensor, seed: int) -> torch.Tensor:
    """A random prompt with ``prompt``'s norm at every token position (``(m, d)``): Gaussian directions from
    ``seed``; a token whose prompt is zero stays zero."""
    g = torch.Generator().manual_seed(int(seed))
    r = torch.randn(prompt.shape, generator=g, dtype=torch.float32)
    norm = prompt.detach().float().norm(dim=-1, keepdim=True)
    return (r / r.norm(dim=-1, keepdim=True).clamp_min(1e-12) * norm).to(prompt.dtype)


class MemoryAugmentedPolicy:
    """Per-episode state: the current stage and the robot-state history. Call :meth:`reset` per episode."""

    def __init__(self, policy: VLAPolicy, library: MemoryLibrary | None, config: AugmentConfig = AugmentConfig()):
        self.policy = policy
        self.library = library
        self.config = config
        if config.mode != "base":
            if library is None:
                raise ValueError(f"mode {config.mode!r} needs a memory library")
            library.check_policy(policy.fingerprint())
            need = {"universal": "universal", "task": "task", "stage": "stage", "mapvla": "stage"}[config.mode]
            if need not in library.prompts:
                raise ValueError(
                    f"mode {config.mode!r} needs {need!r} prompts; the library has {sorted(library.prompts)}"
                )
        self.window = int(config.window or (library.settings.get("window", 10) if library else 10))
        feats = library.settings.get("retrieval_features") if library else None
        self.features = StateFeatures.from_dict(feats) if feats else DEFAULT_RETRIEVAL_FEATURES
        self._retrievers: dict[int, Retriever] = {}
        self._scales: dict[int, np.ndarray] = {}
        self.task_pos: int | None = None
        self.stage = 0
        self.history: list[np.ndarray] = []
        self.generator = torch.Generator().manual_seed(0)
        self.generator2 = torch.Generator().manual_seed(_SECOND_NOISE)
        self.last_info: dict = {}
        # the mapvla mode's two chunks and the reference of the last query, for open-loop diagnostics
        # (mapvla.experiments.chunk_choice); kept out of last_info, which is logged and sent to clients
        self.last_chunks: dict[str, np.ndarray] = {}

    def _prompt(self, granularity: str, stage: int) -> torch.Tensor:
        """The prompt of the current task at ``stage`` (the library's, or its random control)."""
        v = self.library.prompt(granularity, self.library.tasks[self.task_pos].key, stage)
        if self.config.prompts == "zero":
            return torch.zeros_like(v)
        if self.config.prompts == "random":
            # one fixed direction per (granularity, task, stage): the same control prompt in every episode
            pos = 0 if granularity == "universal" else self.task_pos
            v = random_prompt_like(v, 7919 * ("universal", "task", "stage").index(granularity) + 1009 * pos + stage)
        return v

    @property
    def uses_retrieval(self) -> bool:
        return self.config.mode in ("stage", "mapvla")

    # ------------------------------------------------------------------ episode
    def reset(self, task: str | int | TaskIdentity | None = None, seed: int = 0) -> None:
        """Start an episode of ``task``: what the task is (a :class:`~mapvla.shared.schema.TaskIdentity`, as
        an environment reports it: matched by instruction and scene), or a library key, instruction or
        benchmark id; may be None for ``base``."""
        self.task_pos = None
        if self.config.mode != "base":
            if task is None:
                raise ValueError(f"mode {self.config.mode!r} needs the task to reset to")
            self.task_pos = self.library.task_position(task)
        self.stage = 0
        self.history = []
        self.generator = torch.Generator().manual_seed(int(seed))
        self.generator2 = torch.Generator().manual_seed(_SECOND_NOISE + int(seed))
        self.last_info = {}
        self.last_chunks = {}

    def observe(self, state: np.ndarray) -> None:
        """Record the robot state of a step executed without a policy query (keeps the retrieval window dense)."""
        self.history.append(np.asarray(state, dtype=np.float32))

    def retriever(self) -> Retriever:
        pos = self.task_pos
        if pos not in self._retrievers:
            t = self.library.tasks[pos]
            self._retrievers[pos] = Retriever(
                t.states, t.labels, window=self.window, features=self.features, demo_actions=t.actions
            )
        return self._retrievers[pos]

    def action_scale(self) -> np.ndarray | None:
        """The ensemble's per-dimension scale for the current task (None: the paper's plain distance)."""
        if self.config.normalize == "none":
            return None
        pos = self.task_pos
        if pos not in self._scales:
            self._scales[pos] = task_action_std(self.library.tasks[pos].actions)
        return self._scales[pos]

    # ------------------------------------------------------------------ one query
    @torch.no_grad()
    def act(self, observation: Observation) -> np.ndarray:
        """Append the observation's state to the history and return an action chunk (H, action_dim)."""
        self.history.append(np.asarray(observation.state, dtype=np.float32))
        mode = self.config.mode
        info: dict = {"mode": mode}
        t0 = time.perf_counter()
        ref = None
        if self.uses_retrieval:
            r = self.retriever()
            win = pad_window(np.stack(self.history[-self.window :]), self.window)
            i, j, stage, dist = r.query(win, self.stage)
            info.update(prev_stage=self.stage, stage=int(stage), demo=int(i), index=int(j), distance=float(dist))
            self.stage = int(stage)
            ref = r.reference_actions(i, j, self.policy.action_horizon)
        info["retrieval_ms"] = (time.perf_counter() - t0) * 1e3

        t1 = time.perf_counter()
        pol = self.policy
        inp = pol.prepare([observation])
        base = pol.embed_prefix(inp)
        scale = float(self.config.noise_scale)
        noise = torch.randn((1, pol.action_horizon, pol.action_dim), generator=self.generator) * scale
        noise = noise.to(pol.device)
        steps = self.config.num_steps
        if mode == "base":
            chunk = pol.sample_actions(base, inp, noise, steps)[0]
        elif mode in ("universal", "task", "stage"):
            v = self._prompt(mode, self.stage if mode == "stage" else 0).to(pol.device)
            chunk = pol.sample_actions(base.add(v), inp, noise, steps)[0]
        else:
            v = self._prompt("stage", self.stage).to(pol.device)
            prompted = base.tokens + v.to(base.tokens.dtype)
            first = prompted if self.config.first_pass == "prompted" else base.tokens
            both = PrefixEmbedding(torch.cat([first, prompted]), torch.cat([base.mask, base.mask]))
            if self.config.noise == "shared":
                noises = noise.repeat(2, 1, 1)
            else:
                second = torch.randn((1, pol.action_horizon, pol.action_dim), generator=self.generator2) * scale
                noises = torch.cat([noise, second.to(pol.device)])
            out = pol.sample_actions(both, inp.repeat(2), noises, steps).cpu().numpy()
            a_base, a_mem = out[0], out[1]
            self.last_chunks = {"base": a_base, "prompted": a_mem, "reference": ref}
            chunk, alpha = ensemble(a_mem, a_base, ref, temperature=self.config.temperature, scale=self.action_scale())
            # the distances behind alpha (plain squared L2): whole chunk, gripper column alone (the last action
            # dimension) and per action dimension, logged so that the report can show whether alpha moves only
            # when the chunks disagree on the gripper, and recompute alpha under another temperature or scale
            dm = np.sum((a_mem - ref) ** 2, axis=0, dtype=np.float64)
            db = np.sum((a_base - ref) ** 2, axis=0, dtype=np.float64)
            info.update(
                alpha=float(alpha),
                d_mem=float(dm.sum()),
                d_base=float(db.sum()),
                d_mem_gripper=float(dm[-1]),
                d_base_gripper=float(db[-1]),
                d_mem_dims=dm.tolist(),
                d_base_dims=db.tolist(),
            )
        info["policy_ms"] = (time.perf_counter() - t1) * 1e3
        self.last_info = info
        if isinstance(chunk, torch.Tensor):
            chunk = chunk.cpu().numpy()
        return np.asarray(chunk, dtype=np.float32)


def task_action_std(actions, floor: float = 1e-3) -> np.ndarray:
    """Per-dimension std of a task's demonstration actions (``[(T_i, A)]``), at least ``floor``: the scale of
    the ``action_std`` ensemble option. The floor keeps a dimension the demonstrations never move (a constant
    column) from dividing by zero; it is far below the std of any dimension the experts use."""
    a = np.concatenate([np.asarray(x, dtype=np.float64) for x in actions], axis=0)
    return np.maximum(a.std(axis=0), floor)
