"""Prompt tuning: optimise soft prompts with the frozen policy's own flow-matching loss (the paper's Eq. 3).

Only the prompt bank receives gradients; the policy is put in eval mode with ``requires_grad=False`` and is
never stepped, so its weights stay bit-identical. All prompts of one granularity are tuned in one run:
each frame carries the index of its prompt (by stage label, task, or the single universal prompt), and
the loss of a batch is the mean of its samples' losses, so prompt ``V_k`` is optimised on exactly the
frames of stage ``k`` (the prompt is added to the prefix, ``P_k = P_base + V_k``, nothing else changes).

What makes the signal measurable and strong enough:

- **The base loss beside the prompted loss.** Every step also evaluates the frozen policy without a
  prompt on the same batch, noise and flow time (no gradient), so the log shows ``base_loss`` and
  ``loss`` as a paired difference rather than two noisy numbers.
- **Several flow draws per frame** (``flow_samples``), as policy training does, at the cost of one
  prefix pass per frame.
- **Batches balanced across stages** (``balance="stage"``): a batch draws its (task, stage) groups
  uniformly, then a frame within the group, so a short stage (a grasp) gets as many samples as a long
  transport and its prompt learns at the same pace. A prompt shared by several tasks (the universal one)
  then weighs each task by its number of stages; ``balance="task"`` draws a task uniformly first, then one
  of its (task, stage) groups, then a frame, so every task weighs the same and short stages still count.
- **Evaluation with fixed draws.** Every ``eval_every`` steps and at the end, each prompt's loss is
  measured on its evaluation frames (held-out demonstrations when given, else training frames) with
  noise and time fixed once from ``eval_seed``, beside the base loss on the very same draws.
  ``select="heldout"`` keeps each prompt at the step of its lowest held-out loss (step 0 is the zero
  prompt, i.e. the base policy, so a prompt that never helps stays at zero). Prompts are separate
  parameters with separate gradients, so selecting each at its own step is the same as stopping each
  at its own step. A stage prompt's held-out frames are few (a few dozen), so its own minimum partly fits
  their noise; ``select="heldout_shared"`` keeps every prompt of the call (one granularity) at the one
  step whose loss over all held-out frames together is lowest: one choice on thousands of frames instead
  of one per prompt on dozens.
- **A norm bound, as an option** (``prompt_bound``): the language tokens of the built-in policy are
  about an order of magnitude smaller than its image tokens, so an unconstrained prompt can swamp the
  instruction at no cost in image tokens. With ``prompt_bound > 0`` every token of every prompt is
  projected after each step onto ``||V_j|| <= prompt_bound * n_j``, ``n_j`` being the mean norm of the
  base prefix token ``j`` it is added to (measured on the training frames). The measured norms are
  recorded either way (:func:`norm_summary`).

Because the policy is frozen and the tuning batches carry no augmentation, ``P_base`` of a frame is a fixed
tensor: with ``cache_prefix`` it is computed once for every frame and reused (bit-identical to recomputing
it), which skips the vision encoder in every step.
"""

from __future__ import annotations

import hashlib
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from mapvla.data.frames import FrameSet
from mapvla.offline.prompts import SoftPromptBank
from mapvla.policies.base import PrefixEmbedding, VLAPolicy, config_hash
from mapvla.shared.checks import valid_noise_scale
from mapvla.shared.errors import InputError
from mapvla.shared.train_state import check_meta, has_run_state, load_run_state, save_run_state

BALANCE = ("stage", "task", "none")
# what a prompt is tuned on: "flow", the policy's own flow-matching loss (the paper's Eq. 3), or "chunk", the
# squared error of the chunk the sampler returns (its Euler steps kept differentiable; a policy offers it with
# ``sampled_chunk_loss_multi``). At noise scale 0 the flow loss is degenerate for tau > 0 (x_tau = tau * A
# reveals the target), so only "chunk" measures what the deterministic sampler does.
OBJECTIVES = ("flow", "chunk")
SELECT = ("last", "heldout", "heldout_shared")
HELDOUT_SELECT = ("heldout", "heldout_shared")  # the selections that need held-out frames
STATE_NAME = "tune_state"


@dataclass(frozen=True)
class TuneConfig:
    """Prompt tuning settings (see the module docstring for what each does)."""

    steps: int = 3000
    batch_size: int = 32
    # chosen by held-out loss on the ten-task base (benchmarks/tuning_lr.py, results/libero10x16/tuning_sweep):
    # at 3e-4 the held-out loss falls from the first evaluation on; at 1e-3 and 3e-3 it first rises, and at
    # 3e-3 it is still above the base after 500 steps
    lr: float = 3e-4
    weight_decay: float = 0.0
    warmup_steps: int = 100
    init_std: float = 0.0
    seed: int = 0
    flow_samples: int = 4  # (noise, time) draws per frame and step
    # the flow noise of every tuning and evaluation draw multiplied by this: 1 is the policy's own training
    # distribution; a prompt meant for a sampler run at ``--noise-scale S`` is tuned (and measured) at S, so it
    # learns the velocity field on the flow inputs that sampler visits (at S = 0: the segment from the prior's
    # mean to the action, where a prompt tuned at 1 has never been trained)
    noise_scale: float = 1.0
    objective: str = "flow"  # "flow" (the paper) or "chunk" (see OBJECTIVES)
    # "stage": (task, stage) groups drawn uniformly; "task": tasks uniformly, then their groups; "none": frames
    balance: str = "stage"
    log_base: bool = True  # also compute the base loss on every batch (same noise and time)
    eval_every: int = 0  # steps between evaluations with fixed draws (0: at the end only)
    eval_frames: int = 256  # evaluation frames per prompt, at most (evenly spaced)
    eval_flow_samples: int = 4
    eval_seed: int = 0
    # "heldout": each prompt kept at its lowest held-out loss; "heldout_shared": every prompt at the one step
    # of the lowest loss over all held-out frames
    select: str = "last"
    prompt_bound: float = 0.0  # > 0: ||V_j|| <= prompt_bound * mean ||P_base_j|| per token j (0: unbounded)
    cache_prefix: bool = True
    cache_dtype: str = "float32"  # "float16" halves the cache for large prefixes
    checkpoint_every: int = 500
    log_every: int = 50
    num_threads: int | None = None

    def __post_init__(self) -> None:
        if self.balance not in BALANCE:
            raise InputError(f"TuneConfig.balance is {self.balance!r}; choose one of {BALANCE}")
        if self.objective not in OBJECTIVES:
            raise InputError(f"TuneConfig.objective is {self.objective!r}; choose one of {OBJECTIVES}")
        if self.select not in SELECT:
            raise InputError(f"TuneConfig.select is {self.select!r}; choose one of {SELECT}")
        for name in ("steps", "batch_size", "flow_samples", "eval_frames", "eval_flow_samples", "log_every"):
            if getattr(self, name) < 1:
                raise InputError(f"TuneConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("eval_every", "warmup_steps", "checkpoint_every"):
            if getattr(self, name) < 0:
                raise InputError(f"TuneConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.lr <= 0:
            raise InputError(f"TuneConfig.lr must be > 0, got {self.lr}")
        if not valid_noise_scale(self.noise_scale):
            raise InputError(f"TuneConfig.noise_scale must be a finite number >= 0, got {self.noise_scale!r}")
        if self.prompt_bound < 0:
            raise InputError(f"TuneConfig.prompt_bound must be >= 0 (0: unbounded), got {self.prompt_bound}")
        if self.cache_dtype not in ("float32", "float16", "bfloat16"):
            raise InputError(f"TuneConfig.cache_dtype is {self.cache_dtype!r}; choose float32, float16 or bfloat16")


@dataclass
class TuneResult:
    """``prompts`` (P, m, d) as selected (``select``); ``last`` the prompts at the last step.

    ``report[p]`` is prompt ``p``'s evaluation: ``base_loss`` and ``prompted_loss`` on the same fixed draws,
    ``rel_change`` (prompted / base - 1), ``step`` (the step the prompt is taken from), ``frames``
    (training frames) and ``eval_frames``. ``eval_on`` says whether those are held-out or training frames.
    """

    prompts: torch.Tensor
    log: list[dict]
    seconds: float
    steps: int
    last: torch.Tensor | None = None
    eval_log: list[dict] = field(default_factory=list)
    report: list[dict] = field(default_factory=list)
    eval_on: str = "train"
    norms: dict = field(default_factory=dict)


def freeze(policy: VLAPolicy) -> None:
    policy.eval()  # type: ignore[attr-defined]
    for p in policy.parameters():
        p.requires_grad_(False)


class PrefixCache:
    """``embed_prefix`` of every frame, computed once (the policy is frozen and tuning uses no augmentation)."""

    def __init__(self, policy: VLAPolicy, frames: FrameSet, batch: int = 256, dtype: str = "float32", progress=True):
        n = len(frames)
        m, d = policy.prefix_shape
        self.tokens = torch.empty(n, m, d, dtype=getattr(torch, dtype))
        self.mask = torch.empty(n, m, dtype=torch.bool)
        with torch.no_grad():
            for s in tqdm(range(0, n, batch), desc="cache prefix", disable=not progress, leave=False):
                idx = np.arange(s, min(n, s + batch))
                b = frames.batch(idx, 1)
                inp = policy.prepare_arrays(b["images"], b["states"], b["instructions"])  # type: ignore[attr-defined]
                pre = policy.embed_prefix(inp)
                self.tokens[s : s + len(idx)] = pre.tokens.cpu().to(self.tokens.dtype)
                self.mask[s : s + len(idx)] = pre.mask.cpu()

    def __len__(self) -> int:
        return len(self.tokens)

    def get(self, idx: np.ndarray, device) -> PrefixEmbedding:
        t = torch.from_numpy(np.asarray(idx))
        return PrefixEmbedding(self.tokens[t].to(device=device, dtype=torch.float32), self.mask[t].to(device))


# ------------------------------------------------------------------------------------------------ losses
def losses_k(
    policy: VLAPolicy,
    prefix: PrefixEmbedding,
    inp,
    actions: torch.Tensor,
    noise: torch.Tensor,
    tau: torch.Tensor,
    mask: torch.Tensor | None,
    objective: str = "flow",
) -> torch.Tensor:
    """Per-sample losses (K, B) for ``K`` draws ``noise`` (K, B, H, A) and ``tau`` (K, B) (``objective="chunk"``:
    the sampled chunk's error from each draw; ``tau`` unused)."""
    if objective == "chunk":
        return policy.sampled_chunk_loss_multi(prefix, inp, actions, noise, mask)  # type: ignore[attr-defined]
    multi = getattr(policy, "flow_matching_loss_multi", None)
    if multi is not None:
        return multi(prefix, inp, actions, noise, tau, mask)
    return torch.stack(
        [policy.flow_matching_loss(prefix, inp, actions, noise[k], tau[k], mask) for k in range(len(tau))]
    )


def _prefix(policy, frames: FrameSet, idx: np.ndarray, cache: PrefixCache | None, device):
    b = frames.batch(idx, policy.action_horizon)
    inp = policy.prepare_arrays(b["images"], b["states"], b["instructions"])  # type: ignore[attr-defined]
    base = cache.get(idx, device) if cache is not None else policy.embed_prefix(inp)
    return b, inp, base


class FixedEval:
    """The evaluation frames of every prompt with fixed (noise, time) draws, and their base losses.

    ``idx`` are frame indices into ``frames`` (at most ``per_prompt`` per prompt, evenly spaced within it),
    ``rows`` their prompt rows. :meth:`frame_losses` returns one loss per frame (mean over the draws).
    """

    def __init__(
        self,
        policy: VLAPolicy,
        frames: FrameSet,
        rows: np.ndarray,
        num_prompts: int,
        per_prompt: int,
        draws: int,
        seed: int,
        cache: PrefixCache | None = None,
        noise_scale: float = 1.0,
        objective: str = "flow",
    ):
        if objective == "chunk" and noise_scale == 0:
            # the sampler starts at the prior's mean and never reads the flow time: every draw is the same
            # chunk, so one draw gives the same mean loss at a fraction of the work
            draws = 1
        rows = np.asarray(rows, dtype=np.int64)
        picks = []
        for p in range(num_prompts):
            own = np.flatnonzero(rows == p)
            if len(own):
                picks.append(
                    own[np.unique(np.linspace(0, len(own) - 1, min(len(own), per_prompt)).round().astype(int))]
                )
        self.policy, self.frames, self.cache, self.objective = policy, frames, cache, objective
        self.idx = np.concatenate(picks) if picks else np.zeros(0, dtype=np.int64)
        self.rows = rows[self.idx]
        # two folds of whole episodes, alternating within each task (the first and second held-out demo of a
        # task): a step chosen on one fold is measured on the other (crossfit_selection)
        ep = frames.episode[self.idx]
        rank = {}
        for t in np.unique(frames.task):
            for r, e in enumerate(np.unique(frames.episode[frames.task == t])):
                rank[int(e)] = r
        self.folds = np.array([rank[int(e)] % 2 for e in ep], dtype=np.int64)
        self.num_prompts = num_prompts
        gen = torch.Generator().manual_seed(seed)
        # noise has the shape of the frames' action chunks, as in the tuning batches
        h, a = policy.action_horizon, frames.actions.shape[1]
        # scaled after the draw, so evaluations at different scales see the same draws and times
        self.noise = torch.randn((draws, len(self.idx), h, a), generator=gen) * noise_scale
        self.tau = policy.sample_time(draws * len(self.idx), gen).view(draws, len(self.idx)).cpu()  # type: ignore[attr-defined]
        self.base = self.frame_losses(None)

    @torch.no_grad()
    def frame_losses(self, prompts: torch.Tensor | None, batch: int = 64) -> np.ndarray:
        """Per evaluation frame, the loss with ``prompts[row]`` added (``None``: the base prefix)."""
        dev = self.policy.device
        out = []
        for s in range(0, len(self.idx), batch):
            sel = self.idx[s : s + batch]
            b, inp, pre = _prefix(self.policy, self.frames, sel, self.cache, dev)
            if prompts is not None:
                pre = pre.add(prompts[torch.from_numpy(self.rows[s : s + batch])].to(dev))
            loss = losses_k(
                self.policy,
                pre,
                inp,
                b["actions"].to(dev),
                self.noise[:, s : s + len(sel)].to(dev),
                self.tau[:, s : s + len(sel)].to(dev),
                b["action_mask"].to(dev),
                self.objective,
            )
            out.append(loss.mean(0).cpu().numpy())
        return np.concatenate(out) if out else np.zeros(0)

    def per_prompt(self, losses: np.ndarray) -> np.ndarray:
        """Mean of per-frame ``losses`` for every prompt (NaN where a prompt has no evaluation frame)."""
        s = np.bincount(self.rows, weights=losses, minlength=self.num_prompts)
        c = np.bincount(self.rows, minlength=self.num_prompts)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(c > 0, s / np.maximum(c, 1), np.nan)

    def counts(self) -> np.ndarray:
        return np.bincount(self.rows, minlength=self.num_prompts)


# ------------------------------------------------------------------------------------------------ norms
def token_norms(cache: PrefixCache | None, policy: VLAPolicy, frames: FrameSet, limit: int = 512) -> np.ndarray:
    """Mean L2 norm of every base prefix token position (m,), over valid tokens of up to ``limit`` frames
    (evenly spaced); 0 where a position is never valid (padding)."""
    n = len(frames)
    idx = np.unique(np.linspace(0, n - 1, min(n, limit)).round().astype(np.int64))
    if cache is not None:
        pre = cache.get(idx, "cpu")
    else:
        with torch.no_grad():
            _, _, pre = _prefix(policy, frames, idx, None, policy.device)
    norms = pre.tokens.float().norm(dim=-1).cpu()
    mask = pre.mask.cpu().float()
    return (norms * mask).sum(0).div(mask.sum(0).clamp_min(1.0)).numpy()


def norm_summary(prompts: torch.Tensor, base_norms: np.ndarray, n_image: int | None) -> dict:
    """Prompt token norms against base prefix token norms, for image and language positions.

    ``n_image``: the number of leading image tokens (``None``: all positions reported together).
    Language positions that are never valid (padding) are left out.
    """
    p = prompts.detach().float().norm(dim=-1).mean(0).cpu().numpy()  # (m,) mean over prompts
    valid = base_norms > 0
    out = {}
    parts = (
        {"all": np.arange(len(p))}
        if n_image is None
        else {
            "image": np.arange(n_image),
            "language": np.arange(n_image, len(p)),
        }
    )
    for name, pos in parts.items():
        pos = pos[valid[pos]]
        if not len(pos):
            continue
        base, prompt = float(base_norms[pos].mean()), float(p[pos].mean())
        out[name] = {"base_token_norm": base, "prompt_token_norm": prompt, "ratio": prompt / base if base else None}
    return out


def _project(bank: SoftPromptBank, bound: torch.Tensor) -> None:
    """Scale each prompt token down to ``||V_j|| <= bound_j`` (no-op where it is inside)."""
    with torch.no_grad():
        n = bank.prompts.norm(dim=-1, keepdim=True)
        scale = torch.clamp(bound[None, :, None] / n.clamp_min(1e-12), max=1.0)
        bank.prompts.mul_(scale)


def _image_tokens(policy: VLAPolicy) -> int | None:
    cfg = getattr(policy, "config", None)
    if cfg is None or not hasattr(cfg, "tokens_per_camera") or not hasattr(cfg, "cameras"):
        return None
    return int(len(cfg.cameras) * cfg.tokens_per_camera)


class _Sampler:
    """Batch indices: frames uniformly, or groups uniformly then a frame uniformly within the group; with
    ``parents`` (one per frame, each group inside one parent) a parent uniformly, then one of its groups."""

    def __init__(self, n: int, groups: np.ndarray | None, parents: np.ndarray | None = None):
        self.n = n
        self.order = None
        self.parent_starts = None
        if groups is None:
            return
        if parents is None:
            order = np.argsort(groups, kind="stable")
            _, starts, sizes = np.unique(groups[order], return_index=True, return_counts=True)
        else:
            # frames sorted by (parent, group), so the groups of one parent are one run of the group list
            order = np.lexsort((groups, parents))
            pairs = np.stack([parents[order], groups[order]], axis=1)
            _, starts, sizes = np.unique(pairs, axis=0, return_index=True, return_counts=True)
            _, p_starts, p_sizes = np.unique(parents[order][starts], return_index=True, return_counts=True)
            self.parent_starts, self.parent_sizes = torch.from_numpy(p_starts), torch.from_numpy(p_sizes)
        self.order, self.starts, self.sizes = order, torch.from_numpy(starts), torch.from_numpy(sizes)

    def __call__(self, batch: int, gen: torch.Generator) -> np.ndarray:
        if self.order is None:
            return torch.randint(0, self.n, (batch,), generator=gen).numpy()
        if self.parent_starts is None:
            g = torch.randint(0, len(self.sizes), (batch,), generator=gen)
        else:
            p = torch.randint(0, len(self.parent_sizes), (batch,), generator=gen)
            u = torch.rand(batch, generator=gen, dtype=torch.float64)
            g = self.parent_starts[p] + (u * self.parent_sizes[p]).long()
        within = (torch.rand(batch, generator=gen, dtype=torch.float64) * self.sizes[g]).long()
        return self.order[(self.starts[g] + within).numpy()]


def _hash(a: np.ndarray | None) -> str | None:
    return None if a is None else hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()[:16]


# ------------------------------------------------------------------------------------------------ tuning
def tune_prompts(
    policy: VLAPolicy,
    frames: FrameSet,
    prompt_index: np.ndarray,
    num_prompts: int,
    config: TuneConfig = TuneConfig(),
    out_dir: str | os.PathLike | None = None,
    resume: bool = True,
    desc: str = "tune prompts",
    progress: bool = True,
    cache: PrefixCache | None = None,
    groups: np.ndarray | None = None,
    tasks: np.ndarray | None = None,
    heldout: FrameSet | None = None,
    heldout_index: np.ndarray | None = None,
    heldout_cache: PrefixCache | None = None,
    init: torch.Tensor | None = None,
) -> TuneResult:
    """Tune ``num_prompts`` soft prompts; frame ``n`` trains prompt ``prompt_index[n]``.

    ``init`` (num_prompts, m, d), when given, is where the prompts start instead of zero (a coarser
    granularity's prompts, :class:`~mapvla.offline.build.MemoryConfig` ``prompt_init="coarser"``); it is then the
    step-0 candidate of ``select="heldout"`` and the step-0 row of the evaluation log (the base loss stays the
    zero prompt's).

    ``groups`` (one integer per frame; default ``prompt_index``) are what ``balance="stage"`` balances
    batches over: pass the (task, stage) group of every frame. ``balance="task"`` also needs ``tasks``, the
    task of every frame (each group inside one task), and draws tasks uniformly before groups. ``heldout``
    frames with their prompt rows ``heldout_index`` are the evaluation frames (else the training frames are).
    With ``out_dir``,
    progress is checkpointed there (``tune_state.safetensors`` + ``.json``) every ``checkpoint_every``
    steps and a re-run resumes from it.
    """
    cfg = config
    prompt_index = np.asarray(prompt_index, dtype=np.int64)
    if prompt_index.shape != (len(frames),):
        raise InputError(f"prompt_index has shape {prompt_index.shape}, expected ({len(frames)},)")
    if len(frames) == 0:
        raise InputError("no frames to tune prompts on")
    if prompt_index.min() < 0 or prompt_index.max() >= num_prompts:
        raise InputError(f"prompt_index values must lie in 0..{num_prompts - 1}")
    if groups is not None:
        groups = np.asarray(groups, dtype=np.int64)
        if groups.shape != prompt_index.shape:
            raise InputError(f"groups has shape {groups.shape}, expected ({len(frames)},)")
    if cfg.balance == "task":
        if tasks is None:
            raise InputError("TuneConfig.balance='task' needs the task of every frame (tune_prompts(..., tasks=...))")
        tasks = np.asarray(tasks, dtype=np.int64)
        if tasks.shape != prompt_index.shape:
            raise InputError(f"tasks has shape {tasks.shape}, expected ({len(frames)},)")
        within = groups if groups is not None else prompt_index
        pairs = np.unique(np.stack([within, tasks], axis=1), axis=0)
        if len(np.unique(pairs[:, 0])) != len(pairs):
            raise InputError("balance='task' needs every group inside one task; a group spans several tasks")
    if heldout is not None:
        heldout_index = np.asarray(heldout_index, dtype=np.int64) if heldout_index is not None else None
        if heldout_index is None or heldout_index.shape != (len(heldout),):
            raise InputError(f"heldout frames need heldout_index of shape ({len(heldout)},)")
        if len(heldout_index) and (heldout_index.min() < 0 or heldout_index.max() >= num_prompts):
            raise InputError(f"heldout_index values must lie in 0..{num_prompts - 1}")
    elif cfg.select in HELDOUT_SELECT:
        raise InputError(f"TuneConfig.select={cfg.select!r} needs held-out frames (tune_prompts(..., heldout=...))")
    if cfg.objective == "chunk" and not callable(getattr(policy, "sampled_chunk_loss_multi", None)):
        raise InputError(
            f"TuneConfig.objective='chunk' needs a policy with sampled_chunk_loss_multi; {type(policy).__name__} "
            "has none (use objective='flow')"
        )
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    freeze(policy)
    device = policy.device
    bank = SoftPromptBank(num_prompts, policy.prefix_shape, cfg.init_std, cfg.seed).to(device)
    if init is not None:
        init = torch.as_tensor(init, dtype=torch.float32)
        if tuple(init.shape) != tuple(bank.prompts.shape):
            raise InputError(f"init prompts have shape {tuple(init.shape)}, expected {tuple(bank.prompts.shape)}")
        if not torch.isfinite(init).all():
            raise InputError("init prompts hold non-finite values")
        with torch.no_grad():
            bank.prompts.copy_(init.to(device))
    opt = torch.optim.AdamW(bank.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    meta = {
        "tune_config_hash": _tune_hash(cfg),
        "policy": policy.fingerprint(),
        "num_prompts": num_prompts,
        "index_hash": _hash(prompt_index),
        "groups_hash": _hash(groups),
        "heldout_hash": _hash(heldout_index),
        "frames": len(frames),
    }
    if init is not None:  # only when given, so a run state written before the option existed still resumes
        meta["init_hash"] = _hash(init.cpu().numpy())
    if cfg.balance == "task":  # likewise
        meta["tasks_hash"] = _hash(tasks)
    if cfg.cache_prefix and cache is None:
        cache = PrefixCache(policy, frames, dtype=cfg.cache_dtype, progress=progress)
    if heldout is not None and cfg.cache_prefix and heldout_cache is None:
        heldout_cache = PrefixCache(policy, heldout, dtype=cfg.cache_dtype, progress=progress)
    eval_on = "heldout" if heldout is not None else "train"
    ev_frames, ev_index, ev_cache = (
        (heldout, heldout_index, heldout_cache) if heldout is not None else (frames, prompt_index, cache)
    )
    ev = FixedEval(
        policy,
        ev_frames,
        ev_index,
        num_prompts,
        cfg.eval_frames,
        cfg.eval_flow_samples,
        cfg.eval_seed,
        ev_cache,
        cfg.noise_scale,
        cfg.objective,
    )
    base_pp = ev.per_prompt(ev.base)
    base_norms = token_norms(cache, policy, frames)
    bound = torch.from_numpy(cfg.prompt_bound * base_norms).float().to(device) if cfg.prompt_bound > 0 else None

    if bound is not None and init is not None:
        _project(bank, bound)

    step, log, eval_log = 0, [], []
    # the step-0 candidate of every prompt is where it starts: the zero prompt (the base policy, whose loss is
    # base_pp) or the given init
    best = bank.prompts.detach().clone()
    # per-frame evaluation losses at every evaluated step (row 0: the base), for the cross-fitted estimate
    history: list[np.ndarray] | None = [ev.base.astype(np.float32)]
    if init is None:
        start_pp = base_pp
    else:
        start_frames = ev.frame_losses(best)
        start_pp = ev.per_prompt(start_frames)
        history.append(start_frames.astype(np.float32))
    best_loss, best_step = start_pp.copy(), np.zeros(num_prompts, dtype=np.int64)
    state = Path(out_dir) if out_dir is not None else None
    # heldout_shared: the prompts at the step whose loss over all evaluation frames is lowest so far
    shared: torch.Tensor | None = None
    if state is not None and resume and has_run_state(state, STATE_NAME):
        step, log, eval_log, best, best_loss, best_step, history, shared = _load(state, bank, opt, gen, meta)
    else:
        eval_log.append(_eval_record(0, start_pp, base_pp, ev))
    # (a state without them was written by another select, whose config hash differs: never resumed here)
    shared = best.clone() if shared is None else shared
    shared_step = _shared_step(eval_log)

    sampler = _Sampler(
        len(frames),
        (groups if groups is not None else prompt_index) if cfg.balance in ("stage", "task") else None,
        tasks if cfg.balance == "task" else None,
    )
    k = cfg.flow_samples
    t0 = time.time()
    bar = tqdm(total=cfg.steps, initial=step, desc=desc, disable=not progress, dynamic_ncols=True)
    window: list[float] = []
    window_base: list[float] = []
    try:
        while step < cfg.steps:
            idx = sampler(cfg.batch_size, gen)
            b, inp, base = _prefix(policy, frames, idx, cache, device)
            noise = (torch.randn((k, *b["actions"].shape), generator=gen) * cfg.noise_scale).to(device)
            tau = policy.sample_time(k * cfg.batch_size, gen).view(k, cfg.batch_size).to(device)  # type: ignore[attr-defined]
            rows = torch.from_numpy(prompt_index[idx]).to(device)
            acts, mask = b["actions"].to(device), b["action_mask"].to(device)
            loss = losses_k(policy, base.add(bank(rows)), inp, acts, noise, tau, mask, cfg.objective).mean()
            if cfg.log_base:
                with torch.no_grad():
                    window_base.append(float(losses_k(policy, base, inp, acts, noise, tau, mask, cfg.objective).mean()))
            for g in opt.param_groups:
                g["lr"] = cfg.lr * min(1.0, (step + 1) / max(1, cfg.warmup_steps))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if bound is not None:
                _project(bank, bound)
            step += 1
            window.append(float(loss.detach()))
            bar.update(1)
            if step % cfg.log_every == 0 or step == cfg.steps:
                rec = {"step": step, "loss": float(np.mean(window))}
                if window_base:
                    rec["base_loss"] = float(np.mean(window_base))
                log.append(rec)
                bar.set_postfix(loss=f"{rec['loss']:.4f}", base=f"{rec.get('base_loss', float('nan')):.4f}")
                window, window_base = [], []
            if (cfg.eval_every and step % cfg.eval_every == 0) or step == cfg.steps:
                frame_loss = ev.frame_losses(bank.prompts.detach())
                now = ev.per_prompt(frame_loss)
                eval_log.append(_eval_record(step, now, base_pp, ev))
                if history is not None:
                    history.append(frame_loss.astype(np.float32))
                better = np.isfinite(now) & (now < best_loss)
                if better.any():
                    sel = torch.from_numpy(np.flatnonzero(better))
                    best[sel] = bank.prompts.detach()[sel].clone()
                    best_loss[better], best_step[better] = now[better], step
                if cfg.select == "heldout_shared" and _shared_step(eval_log) == step:
                    shared, shared_step = bank.prompts.detach().clone(), step
            if state is not None and ((cfg.checkpoint_every and step % cfg.checkpoint_every == 0) or step == cfg.steps):
                kept = shared if cfg.select == "heldout_shared" else None
                _save(state, step, bank, opt, gen, meta, log, eval_log, best, best_loss, best_step, history, kept)
    finally:
        bar.close()
    last = bank.prompts.detach().cpu().clone()
    counts = ev.counts()
    steps_of = np.full(num_prompts, step)
    chosen = last
    if cfg.select == "heldout":
        # a prompt without held-out frames has nothing to be selected on: it keeps its last step
        unseen = torch.from_numpy(counts == 0)
        chosen = torch.where(unseen[:, None, None], last, best.cpu())
        steps_of = np.where(counts == 0, step, best_step)
    elif cfg.select == "heldout_shared":
        chosen, steps_of = shared.cpu(), np.full(num_prompts, shared_step)
    if cfg.select == "last" and eval_log and eval_log[-1]["step"] == step:
        final = np.array([np.nan if x is None else x for x in eval_log[-1]["per_prompt"]], dtype=np.float64)
    else:
        final = ev.per_prompt(ev.frame_losses(chosen))
    frames_pp = np.bincount(prompt_index, minlength=num_prompts)
    cf = None
    if cfg.select in HELDOUT_SELECT and history is not None and len(history) > 1:
        cf = crossfit_selection(
            np.stack(history), ev.rows, ev.folds, num_prompts, shared=cfg.select == "heldout_shared"
        )
    report = []
    for p in range(num_prompts):
        b0, b1 = float(base_pp[p]), float(final[p])
        row = {
            "prompt": p,
            "base_loss": None if np.isnan(b0) else b0,
            "prompted_loss": None if np.isnan(b1) else b1,
            "rel_change": None if np.isnan(b0) or b0 == 0 else b1 / b0 - 1.0,
            "step": int(steps_of[p]),
            "frames": int(frames_pp[p]),
            "eval_frames": int(counts[p]),
            "prompt_norm": float(chosen[p].norm()),
        }
        if cf is not None:
            c_loss, c_base, c_n = float(cf[0][p]), float(cf[1][p]), int(cf[2][p])
            row.update(
                crossfit_base_loss=None if c_n == 0 else c_base,
                crossfit_loss=None if c_n == 0 else c_loss,
                crossfit_frames=c_n,
            )
        report.append(row)
    norms = norm_summary(chosen, base_norms, _image_tokens(policy))
    return TuneResult(
        prompts=chosen,
        log=log,
        seconds=time.time() - t0,
        steps=step,
        last=last,
        eval_log=eval_log,
        report=report,
        eval_on=eval_on,
        norms=norms,
    )


def crossfit_selection(
    history: np.ndarray, rows: np.ndarray, folds: np.ndarray, num_prompts: int, shared: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An honest estimate of choosing each prompt's step on the evaluation frames.

    ``history`` (E, N): the loss of every evaluation frame at each evaluated step, row 0 the base (the zero
    prompt); ``rows`` (N,) the frames' prompts; ``folds`` (N,) 0 / 1 (e.g. the first and second held-out
    demonstration of a task). Selecting a step by the lowest loss and reporting that loss on the same frames
    is optimistic (the minimum of noisy estimates); here the step is chosen on one fold and the loss
    measured on the other, both ways. With ``shared`` one step is chosen for all prompts, by the mean loss
    of all the choosing fold's frames (``select="heldout_shared"``). Returns per prompt the measured loss,
    the base loss on the same frames, and their frame count (NaN, NaN, 0 where a prompt has no frames in
    one of the folds).
    """
    history = np.asarray(history, dtype=np.float64)
    rows, folds = np.asarray(rows, dtype=np.int64), np.asarray(folds, dtype=np.int64)
    loss, base, count = np.zeros(num_prompts), np.zeros(num_prompts), np.zeros(num_prompts, dtype=np.int64)
    for f in (0, 1):
        pick, meas = folds == f, folds != f
        n_pick = np.bincount(rows[pick], minlength=num_prompts)
        n_meas = np.bincount(rows[meas], minlength=num_prompts)
        ok = (n_pick > 0) & (n_meas > 0)  # the same for both folds: the prompt has frames in each
        # the step of the lowest mean loss on the choosing fold (ties: the earliest): over all its frames when
        # shared, else per prompt
        if shared:
            step = np.full(num_prompts, np.argmin(history[:, pick].mean(axis=1)) if pick.any() else 0)
        else:
            sums = np.stack([np.bincount(rows[pick], weights=h[pick], minlength=num_prompts) for h in history])
            step = np.argmin(np.where(n_pick > 0, sums / np.maximum(n_pick, 1), np.inf), axis=0)
        m_idx = np.flatnonzero(meas)
        measured = np.bincount(rows[m_idx], weights=history[step[rows[m_idx]], m_idx], minlength=num_prompts)
        at_base = np.bincount(rows[m_idx], weights=history[0, m_idx], minlength=num_prompts)
        loss[ok] += measured[ok]
        base[ok] += at_base[ok]
        count[ok] += n_meas[ok]
    with np.errstate(invalid="ignore", divide="ignore"):
        return (
            np.where(count > 0, loss / np.maximum(count, 1), np.nan),
            np.where(count > 0, base / np.maximum(count, 1), np.nan),
            count,
        )


def _eval_record(step: int, now: np.ndarray, base: np.ndarray, ev: FixedEval) -> dict:
    w = ev.counts().astype(np.float64)
    ok = w > 0
    return {
        "step": step,
        "loss": float(np.sum(now[ok] * w[ok]) / w[ok].sum()) if ok.any() else None,
        "base_loss": float(np.sum(base[ok] * w[ok]) / w[ok].sum()) if ok.any() else None,
        "per_prompt": [None if np.isnan(x) else float(x) for x in now],
    }


def _shared_step(eval_log: list[dict]) -> int:
    """The evaluated step whose loss over all evaluation frames is lowest (ties: the earliest; 0 without any)."""
    scored = [(e["loss"], i) for i, e in enumerate(eval_log) if e.get("loss") is not None]
    return int(eval_log[min(scored)[1]]["step"]) if scored else 0


def _save(folder: Path, step, bank, opt, gen, meta, log, eval_log, best, best_loss, best_step, history, shared) -> None:
    tensors = {"prompts": bank.prompts.detach().cpu(), "best": best.detach().cpu()}
    if shared is not None:  # only under select="heldout_shared"
        tensors["shared"] = shared.detach().cpu()
    if history is not None:
        tensors["history"] = torch.from_numpy(np.stack(history).astype(np.float32))
    info = dict(
        meta,
        step=step,
        log=log,
        eval_log=eval_log,
        best_loss=[None if np.isnan(x) else float(x) for x in best_loss],
        best_step=[int(x) for x in best_step],
    )
    save_run_state(folder, STATE_NAME, tensors, opt, gen, info)


def _load(folder: Path, bank, opt, gen, meta):
    import json

    stored = json.loads((folder / f"{STATE_NAME}.json").read_text(encoding="utf-8"))
    keys = ("tune_config_hash", "policy", "num_prompts", "index_hash", "groups_hash", "heldout_hash", "frames")
    keys += ("init_hash", "tasks_hash")  # absent from both unless given (a state from before them still resumes)
    check_meta(folder, stored, meta, keys, "remove it or use another folder")
    t, info = load_run_state(folder, STATE_NAME, opt, gen)
    with torch.no_grad():
        bank.prompts.copy_(t["prompts"])
    best_loss = np.array([np.nan if x is None else x for x in info["best_loss"]], dtype=np.float64)
    # a state written before the per-frame history was kept resumes without the cross-fitted estimate
    history = [h.numpy() for h in t["history"]] if "history" in t else None
    shared = t["shared"].to(bank.prompts.device) if "shared" in t else None
    return (
        int(info["step"]),
        list(info.get("log", [])),
        list(info.get("eval_log", [])),
        t["best"].to(bank.prompts.device),
        best_loss,
        np.asarray(info["best_step"], dtype=np.int64),
        history,
        shared,
    )


def stage_losses(
    policy: VLAPolicy,
    frames: FrameSet,
    prompt_index: np.ndarray,
    prompts: torch.Tensor | None,
    frames_idx: np.ndarray,
    seed: int = 0,
    repeats: int = 4,
    noise_scale: float = 1.0,
    objective: str = "flow",
) -> float:
    """Mean flow-matching loss on ``frames_idx`` with fixed noise/time (``prompts=None``: the base prefix).

    The draws depend only on ``seed``, ``repeats`` and ``len(frames_idx)``: a base and a prompted call with
    the same arguments see the same noise and time.
    """
    gen = torch.Generator().manual_seed(seed)
    device = policy.device
    frames_idx = np.asarray(frames_idx, dtype=np.int64)
    n = len(frames_idx)
    noise = torch.randn((repeats, n, policy.action_horizon, frames.actions.shape[1]), generator=gen) * noise_scale
    tau = policy.sample_time(repeats * n, gen).view(repeats, n).cpu()  # type: ignore[attr-defined]
    losses = []
    with torch.no_grad():
        for s in range(0, n, 64):
            idx = frames_idx[s : s + 64]
            b, inp, prefix = _prefix(policy, frames, idx, None, device)
            if prompts is not None:
                prefix = prefix.add(prompts[torch.from_numpy(np.asarray(prompt_index)[idx])].to(device))
            losses.append(
                losses_k(
                    policy,
                    prefix,
                    inp,
                    b["actions"].to(device),
                    noise[:, s : s + len(idx)].to(device),
                    tau[:, s : s + len(idx)].to(device),
                    b["action_mask"].to(device),
                    objective,
                ).reshape(-1)
            )
    return float(torch.cat(losses).mean())


def _tune_hash(cfg: TuneConfig) -> str:
    """The config's hash as a resume check; ``noise_scale`` and ``objective`` at their defaults are left out, so a
    run state written before those settings existed still resumes."""
    d = asdict(cfg)
    for k in ("noise_scale", "objective"):
        if d[k] == TuneConfig.__dataclass_fields__[k].default:
            del d[k]
    return config_hash(d)


def tune_config_dict(cfg: TuneConfig) -> dict:
    return asdict(cfg)
