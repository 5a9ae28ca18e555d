"""Training the built-in policy on demonstration frames: seeded, augmented, checkpointed, resumable.

A run folder holds ``checkpoint/`` (the policy to use: EMA weights, safetensors + JSON), ``train_state/``
(raw weights, EMA, optimizer moments, RNG state, step: what resume needs, written by
:mod:`mapvla.shared.train_state`), ``log.jsonl`` and ``loss.png``. With held-out frames and
``eval_every``, ``eval_log.jsonl`` records the EMA policy's flow-matching loss on them (fixed noise and
flow time, so successive evaluations differ only by the weights), and with ``select="heldout"``
``checkpoint_best/`` keeps the checkpoint of the lowest held-out loss beside the last one.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from mapvla.data.frames import FrameSet, random_shift
from mapvla.policies.base import config_hash
from mapvla.policies.pi0tiny.augment import RECIPES, augment_cameras
from mapvla.policies.pi0tiny.configuration import Pi0TinyConfig
from mapvla.policies.pi0tiny.modeling import Pi0TinyPolicy
from mapvla.policies.pi0tiny.processing import Normalizer
from mapvla.shared.errors import InputError
from mapvla.shared.io import append_jsonl
from mapvla.shared.train_state import RunStateError, check_meta, has_run_state, load_run_state, save_run_state

__all__ = ["TrainConfig", "RunStateError", "train_policy", "heldout_loss", "fixed_draws", "read_log"]

SELECT = ("last", "heldout")
STATE_NAME = "train_state"


@dataclass(frozen=True)
class TrainConfig:
    """Base-policy training. ``augment`` names a recipe of :mod:`mapvla.policies.pi0tiny.augment`
    (``"openpi"``: crop/rotation/colour jitter as pi0-family LIBERO training; ``"none"``); ``shift_pad``
    adds the older random-shift augmentation (pixels at the policy's image size; 0: off). A run of the
    committed checkpoint's era used ``augment="none", shift_pad=4``.

    ``eval_every`` (steps, 0: off) evaluates the EMA policy on held-out frames (at most ``eval_frames`` of
    them, evenly spaced, ``eval_flow_samples`` fixed (noise, time) draws each from ``eval_seed``);
    ``select`` picks what ``checkpoint_best/`` holds: ``"last"`` (no such folder) or ``"heldout"`` (the
    checkpoint of the lowest held-out loss, which needs ``eval_every > 0``).
    """

    steps: int = 20000
    batch_size: int = 32
    lr: float = 3e-4
    weight_decay: float = 1e-4
    warmup_steps: int = 500
    min_lr_ratio: float = 0.05
    grad_clip: float = 1.0
    ema_decay: float = 0.999
    augment: str = "openpi"
    shift_pad: int = 0
    flow_samples: int = 4  # (noise, time) draws per observation and step, sharing one prefix pass
    seed: int = 0
    checkpoint_every: int = 1000
    log_every: int = 50
    eval_every: int = 0
    eval_frames: int = 512
    eval_flow_samples: int = 4
    eval_seed: int = 0
    select: str = "last"
    num_threads: int | None = None  # torch threads; None: all cores
    device: str = "auto"  # "auto": cuda when available, else cpu

    def __post_init__(self) -> None:
        if self.augment not in RECIPES:
            raise InputError(f"TrainConfig.augment is {self.augment!r}; choose one of {sorted(RECIPES)}")
        if self.select not in SELECT:
            raise InputError(f"TrainConfig.select is {self.select!r}; choose one of {SELECT}")
        if self.select == "heldout" and self.eval_every <= 0:
            raise InputError("TrainConfig.select='heldout' needs eval_every > 0 (held-out losses to select on)")
        for name in ("steps", "batch_size", "flow_samples", "checkpoint_every", "log_every"):
            if getattr(self, name) < 1:
                raise InputError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("eval_every", "shift_pad", "warmup_steps"):
            if getattr(self, name) < 0:
                raise InputError(f"TrainConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.eval_frames < 1 or self.eval_flow_samples < 1:
            raise InputError("TrainConfig.eval_frames and eval_flow_samples must be >= 1")


def pick_device(name: str = "auto") -> torch.device:
    from mapvla.policies import resolve_device

    return torch.device(resolve_device(name))


def lr_at(step: int, cfg: TrainConfig) -> float:
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    p = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    return cfg.lr * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * min(1.0, p))))


# what a resumed run must share with the stored one, by the name its error message uses
_RESUME_KEYS = {"policy config": "policy_config_hash", "train config": "train_config_hash", "data": "data_hash"}


def _save_train_state(folder: Path, step: int, policy, ema, opt, gen: torch.Generator, meta: dict) -> None:
    tensors = {f"model.{k}": v.detach().cpu() for k, v in policy.state_dict().items()}
    tensors.update({f"ema.{k}": v.detach().cpu() for k, v in ema.items()})
    save_run_state(folder, STATE_NAME, tensors, opt, gen, dict(meta, step=step))


def _load_train_state(folder: Path, policy, ema, opt, gen: torch.Generator, meta: dict) -> tuple[int, dict]:
    info = json.loads((folder / f"{STATE_NAME}.json").read_text(encoding="utf-8"))
    check_meta(
        folder,
        {k: info.get(v) for k, v in _RESUME_KEYS.items()},
        {k: meta.get(v) for k, v in _RESUME_KEYS.items()},
        list(_RESUME_KEYS),
        "use a new output folder or --no-resume",
    )
    t, info = load_run_state(folder, STATE_NAME, opt, gen)
    policy.load_state_dict({k[6:]: v for k, v in t.items() if k.startswith("model.")})
    for k in ema:
        ema[k].copy_(t[f"ema.{k}"])
    return int(info["step"]), info


def fixed_draws(policy: Pi0TinyPolicy, n: int, k: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``k`` (noise, time) draws for each of ``n`` frames from one seed: noise (k, n, H, A), time (k, n)."""
    gen = torch.Generator().manual_seed(seed)
    cfg = policy.config
    noise = torch.randn((k, n, cfg.action_horizon, cfg.action_dim), generator=gen)
    tau = policy.sample_time(k * n, gen).view(k, n).cpu()
    return noise, tau


@torch.no_grad()
def heldout_loss(
    policy: Pi0TinyPolicy,
    frames: FrameSet,
    idx: np.ndarray,
    noise: torch.Tensor,
    tau: torch.Tensor,
    batch: int = 64,
) -> float:
    """Mean flow-matching loss of ``policy`` on frames ``idx`` with the given draws (no augmentation)."""
    device = policy.device
    was_training = policy.training
    policy.eval()
    total, count = 0.0, 0
    try:
        for s in range(0, len(idx), batch):
            sel = np.asarray(idx[s : s + batch])
            b = frames.batch(sel, policy.action_horizon)
            inp = policy.prepare_arrays(b["images"], b["states"], b["instructions"])
            prefix = policy.embed_prefix(inp)
            loss = policy.flow_matching_loss_multi(
                prefix,
                inp,
                b["actions"].to(device),
                noise[:, s : s + len(sel)].to(device),
                tau[:, s : s + len(sel)].to(device),
                b["action_mask"].to(device),
            )
            total += float(loss.sum())
            count += loss.numel()
    finally:
        policy.train(was_training)
    return total / max(1, count)


def data_fingerprint(frames: FrameSet) -> str:
    import hashlib

    h = hashlib.sha256()
    h.update(np.ascontiguousarray(frames.states).tobytes())
    h.update(np.ascontiguousarray(frames.actions).tobytes())
    h.update(json.dumps(frames.instructions).encode())
    return h.hexdigest()[:16]


def train_policy(
    frames: FrameSet,
    out_dir: str | os.PathLike,
    policy_config: Pi0TinyConfig = Pi0TinyConfig(),
    train_config: TrainConfig = TrainConfig(),
    resume: bool = True,
    extra_info: dict | None = None,
    progress: bool = True,
    heldout: FrameSet | None = None,
) -> Pi0TinyPolicy:
    """Train from scratch (or resume ``out_dir``) and return the EMA policy (also saved in ``out_dir/checkpoint``).

    ``heldout`` frames (demonstrations the training never samples) are needed by ``eval_every > 0``.
    """
    cfg, pcfg = train_config, policy_config
    out = Path(out_dir)
    for name, fs in (("frames", frames), ("heldout frames", heldout)):
        if fs is None:
            continue
        if fs.image_size != pcfg.image_size:
            raise InputError(f"{name} are {fs.image_size}px, the policy config wants {pcfg.image_size}px")
        missing = [c for c in pcfg.cameras if c not in fs.images]
        if missing:
            raise InputError(f"{name} have no images for camera(s) {missing}")
    if cfg.eval_every > 0 and (heldout is None or len(heldout) == 0):
        raise InputError("TrainConfig.eval_every > 0 needs held-out frames (train_policy(..., heldout=...))")
    out.mkdir(parents=True, exist_ok=True)
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    device = pick_device(cfg.device)
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    policy = Pi0TinyPolicy(pcfg, Normalizer.fit(frames.states), Normalizer.fit(frames.actions)).to(device)
    policy.train()
    params = [p for p in policy.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    ema = {k: v.detach().clone() for k, v in policy.state_dict().items()}
    meta = {
        "policy_config_hash": config_hash(pcfg),
        "train_config_hash": config_hash(cfg),
        "data_hash": data_fingerprint(frames),
        "policy_config": asdict(pcfg),
        "train_config": asdict(cfg),
    }
    if heldout is not None and cfg.eval_every > 0:
        meta["heldout_hash"] = data_fingerprint(heldout)
    state_dir = out / STATE_NAME
    log_path, eval_path = out / "log.jsonl", out / "eval_log.jsonl"
    step, best = 0, {"loss": None, "step": None}
    if resume and has_run_state(state_dir, STATE_NAME):
        step, info = _load_train_state(state_dir, policy, ema, opt, gen, meta)
        best = dict(info.get("best", best))
    else:
        for p in (log_path, eval_path):
            if p.exists():
                p.unlink()
    evaluator = _HeldoutEvaluator(policy, heldout, cfg) if cfg.eval_every > 0 else None
    n_params = sum(p.numel() for p in params)
    bar = tqdm(total=cfg.steps, initial=step, desc="train policy", disable=not progress, dynamic_ncols=True)
    t_start, samples, run_loss = time.time(), 0, []
    log = open(log_path, "a", encoding="utf-8")  # noqa: SIM115 - closed in finally
    elog = open(eval_path, "a", encoding="utf-8") if evaluator else None  # noqa: SIM115 - closed in finally
    try:
        while step < cfg.steps:
            idx = torch.randint(0, len(frames), (cfg.batch_size,), generator=gen).numpy()
            b = frames.batch(idx, pcfg.action_horizon)
            inp = policy.prepare_arrays(b["images"], b["states"], b["instructions"])
            if cfg.augment != "none":
                inp.images = augment_cameras(inp.images, cfg.augment, gen)
            if cfg.shift_pad > 0:
                inp.images = {c: random_shift(v, cfg.shift_pad, gen) for c, v in inp.images.items()}
            k = cfg.flow_samples
            noise = torch.randn((k, *b["actions"].shape), generator=gen).to(device)
            tau = policy.sample_time(k * cfg.batch_size, gen).view(k, cfg.batch_size)
            prefix = policy.embed_prefix(inp)
            acts, mask = b["actions"].to(device), b["action_mask"].to(device)
            if k == 1:
                loss = policy.flow_matching_loss(prefix, inp, acts, noise[0], tau[0], mask).mean()
            else:
                loss = policy.flow_matching_loss_multi(prefix, inp, acts, noise, tau, mask).mean()
            for g in opt.param_groups:
                g["lr"] = lr_at(step, cfg)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            opt.step()
            step += 1
            d = min(cfg.ema_decay, (1 + step) / (10 + step))
            with torch.no_grad():
                for name, v in policy.state_dict().items():
                    if v.dtype.is_floating_point:
                        ema[name].mul_(d).add_(v.detach(), alpha=1 - d)
                    else:
                        ema[name].copy_(v)
            samples += cfg.batch_size
            run_loss.append(float(loss.detach()))
            bar.update(1)
            if step % cfg.log_every == 0 or step == cfg.steps:
                rate = samples / max(1e-9, time.time() - t_start)
                rec = {
                    "step": step,
                    "loss": float(np.mean(run_loss)),
                    "lr": lr_at(step - 1, cfg),
                    "samples_per_s": rate,
                }
                append_jsonl(log, rec)
                bar.set_postfix(loss=f"{rec['loss']:.4f}", sps=f"{rate:.0f}")
                run_loss = []
            improved = False
            if evaluator is not None and (step % cfg.eval_every == 0 or step == cfg.steps):
                h = evaluator(ema)
                improved = best["loss"] is None or h < best["loss"]
                if improved:
                    best = {"loss": h, "step": step}
                append_jsonl(elog, {"step": step, "heldout_loss": h, "best_step": best["step"]})
            if step % cfg.checkpoint_every == 0 or step == cfg.steps or (improved and cfg.select == "heldout"):
                # the checkpoints first, the run state last: a crash in between repeats these steps
                _save_policy(out / "checkpoint", policy, ema, step, n_params, meta, extra_info, best)
                if improved and cfg.select == "heldout":
                    _copy_checkpoint(out / "checkpoint", out / "checkpoint_best")
                _save_train_state(state_dir, step, policy, ema, opt, gen, dict(meta, best=best))
                plot_loss(log_path, out / "loss.png")
    finally:
        log.close()
        if elog is not None:
            elog.close()
        bar.close()
    final = Pi0TinyPolicy.from_pretrained(out / "checkpoint", device=device)
    return final


class _HeldoutEvaluator:
    """The EMA weights' loss on (at most ``eval_frames``, evenly spaced) held-out frames, fixed draws."""

    def __init__(self, policy: Pi0TinyPolicy, heldout: FrameSet, cfg: TrainConfig):
        n = len(heldout)
        self.idx = np.unique(np.linspace(0, n - 1, min(n, cfg.eval_frames)).round().astype(np.int64))
        self.frames = heldout
        self.noise, self.tau = fixed_draws(policy, len(self.idx), cfg.eval_flow_samples, cfg.eval_seed)
        self.shadow = Pi0TinyPolicy(policy.config, policy.state_norm, policy.action_norm).to(policy.device)

    def __call__(self, ema: dict) -> float:
        self.shadow.load_state_dict(ema)
        return heldout_loss(self.shadow, self.frames, self.idx, self.noise, self.tau)


def _copy_checkpoint(src: Path, dst: Path) -> None:
    """Replace ``dst`` by a copy of ``src`` (copied beside it, then swapped in by rename)."""
    tmp = dst.with_name(dst.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    shutil.copytree(src, tmp)
    old = dst.with_name(dst.name + ".old")
    if dst.exists():
        if old.exists():
            shutil.rmtree(old)
        os.replace(dst, old)
    os.replace(tmp, dst)
    if old.exists():
        shutil.rmtree(old)


def _save_policy(
    folder: Path, policy: Pi0TinyPolicy, ema: dict, step: int, n_params: int, meta: dict, extra, best: dict
) -> None:
    shadow = Pi0TinyPolicy(policy.config, policy.state_norm, policy.action_norm)
    shadow.load_state_dict({k: v.cpu() for k, v in ema.items()})
    info = {
        "step": step,
        "parameters": n_params,
        "train_config": meta["train_config"],
        "data_hash": meta["data_hash"],
        "weights": "ema",
    }
    if best.get("loss") is not None:
        info["heldout"] = {"best_loss": best["loss"], "best_step": best["step"]}
    info.update(extra or {})
    shadow.save_pretrained(folder, training=info)


def read_log(path: str | os.PathLike) -> list[dict]:
    p = Path(path)
    if not p.exists():
        return []
    return [json.loads(line) for line in p.read_text(encoding="utf-8").splitlines() if line.strip()]


def plot_loss(log_path: str | os.PathLike, png: str | os.PathLike) -> None:
    recs = read_log(log_path)
    if not recs:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=110)
    ax.plot([r["step"] for r in recs], [r["loss"] for r in recs], lw=1.2)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("flow-matching loss")
    ax.set_title("base policy training")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png)
    plt.close(fig)
