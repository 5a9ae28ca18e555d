"""Prompt tuning: optimise soft prompts with the frozen policy's own flow-matching loss (the paper's Eq. 3).

Only the prompt bank receives gradients; the policy is put in eval mode with ``requires_grad=False`` and is
never stepped, so its weights stay bit-identical. All prompts are tuned in one run: each frame carries the
index of its prompt (by stage label, task, or the single universal prompt), and the loss of a batch is the
mean of its samples' losses, so prompt ``V_k`` is optimised on exactly the frames of stage ``k``.

Because the policy is frozen and the tuning batches carry no augmentation, ``P_base`` of a frame is a fixed
tensor: with ``cache_prefix`` it is computed once for every frame and reused (bit-identical to recomputing
it), which skips the vision encoder in every step.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from mapvla.data.frames import FrameSet
from mapvla.offline.prompts import SoftPromptBank
from mapvla.policies.base import PrefixEmbedding, VLAPolicy, config_hash


@dataclass(frozen=True)
class TuneConfig:
    steps: int = 3000
    batch_size: int = 32
    lr: float = 3e-3
    weight_decay: float = 0.0
    warmup_steps: int = 100
    init_std: float = 0.0
    seed: int = 0
    cache_prefix: bool = True
    cache_dtype: str = "float32"  # "float16" halves the cache for large prefixes
    checkpoint_every: int = 500
    log_every: int = 50
    num_threads: int | None = None


@dataclass
class TuneResult:
    prompts: torch.Tensor  # (P, m, d)
    log: list[dict]
    seconds: float
    steps: int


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

    def get(self, idx: np.ndarray, device) -> PrefixEmbedding:
        t = torch.from_numpy(np.asarray(idx))
        return PrefixEmbedding(self.tokens[t].to(device=device, dtype=torch.float32), self.mask[t].to(device))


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
) -> TuneResult:
    """Tune ``num_prompts`` soft prompts; frame ``n`` trains prompt ``prompt_index[n]``.

    With ``out_dir``, progress is checkpointed there (``tune_state.safetensors`` + ``.json``) every
    ``checkpoint_every`` steps and a re-run resumes from it.
    """
    cfg = config
    prompt_index = np.asarray(prompt_index, dtype=np.int64)
    if prompt_index.shape != (len(frames),):
        raise ValueError(f"prompt_index has shape {prompt_index.shape}, expected ({len(frames)},)")
    if len(frames) == 0:
        raise ValueError("no frames to tune prompts on")
    if prompt_index.min() < 0 or prompt_index.max() >= num_prompts:
        raise ValueError(f"prompt_index values must lie in 0..{num_prompts - 1}")
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    freeze(policy)
    device = policy.device
    horizon = policy.action_horizon
    bank = SoftPromptBank(num_prompts, policy.prefix_shape, cfg.init_std, cfg.seed).to(device)
    opt = torch.optim.AdamW(bank.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    meta = {
        "tune_config_hash": config_hash(cfg),
        "policy": policy.fingerprint(),
        "num_prompts": num_prompts,
        "index_hash": hashlib.sha256(prompt_index.tobytes()).hexdigest()[:16],
        "frames": len(frames),
    }
    step, log = 0, []
    state = Path(out_dir) if out_dir is not None else None
    if state is not None and resume and (state / "tune_state.json").exists():
        step, log = _load(state, bank, opt, gen, meta)
    if cfg.cache_prefix and cache is None:
        cache = PrefixCache(policy, frames, dtype=cfg.cache_dtype, progress=progress)
    t0 = time.time()
    bar = tqdm(total=cfg.steps, initial=step, desc=desc, disable=not progress, dynamic_ncols=True)
    window: list[float] = []
    try:
        while step < cfg.steps:
            idx = torch.randint(0, len(frames), (cfg.batch_size,), generator=gen).numpy()
            b = frames.batch(idx, horizon)
            inp = policy.prepare_arrays(b["images"], b["states"], b["instructions"])  # type: ignore[attr-defined]
            base = cache.get(idx, device) if cache is not None else policy.embed_prefix(inp)
            noise = torch.randn(b["actions"].shape, generator=gen).to(device)
            tau = policy.sample_time(cfg.batch_size, gen)  # type: ignore[attr-defined]
            rows = torch.from_numpy(prompt_index[idx]).to(device)
            prefix = base.add(bank(rows))
            loss = policy.flow_matching_loss(
                prefix, inp, b["actions"].to(device), noise, tau, b["action_mask"].to(device)
            ).mean()
            for g in opt.param_groups:
                g["lr"] = cfg.lr * min(1.0, (step + 1) / max(1, cfg.warmup_steps))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            window.append(float(loss.detach()))
            bar.update(1)
            if step % cfg.log_every == 0 or step == cfg.steps:
                log.append({"step": step, "loss": float(np.mean(window))})
                bar.set_postfix(loss=f"{log[-1]['loss']:.4f}")
                window = []
            if state is not None and (step % cfg.checkpoint_every == 0 or step == cfg.steps):
                _save(state, step, bank, opt, gen, meta, log)
    finally:
        bar.close()
    return TuneResult(prompts=bank.prompts.detach().cpu().clone(), log=log, seconds=time.time() - t0, steps=step)


def _save(folder: Path, step, bank, opt, gen, meta, log) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    t = {"prompts": bank.prompts.detach().cpu().contiguous(), "rng": gen.get_state()}
    st = opt.state_dict()
    for pid, s in st["state"].items():
        for name, val in s.items():
            t[f"opt.{pid}.{name}"] = torch.as_tensor(val).detach().cpu().contiguous()
    save_file(t, str(folder / "tune_state.safetensors.tmp"))
    info = dict(meta, step=step, log=log, param_groups=st["param_groups"])
    (folder / "tune_state.json.tmp").write_text(json.dumps(info, indent=1), encoding="utf-8")
    os.replace(folder / "tune_state.safetensors.tmp", folder / "tune_state.safetensors")
    os.replace(folder / "tune_state.json.tmp", folder / "tune_state.json")


def _load(folder: Path, bank, opt, gen, meta) -> tuple[int, list]:
    info = json.loads((folder / "tune_state.json").read_text(encoding="utf-8"))
    for key in ("tune_config_hash", "policy", "num_prompts", "index_hash", "frames"):
        if info.get(key) != meta.get(key):
            raise ValueError(
                f"{folder}: a tuning run with a different {key} is stored here; remove it or use another folder"
            )
    t = load_file(str(folder / "tune_state.safetensors"))
    with torch.no_grad():
        bank.prompts.copy_(t["prompts"])
    state: dict = {}
    for k, v in t.items():
        if k.startswith("opt."):
            _, pid, name = k.split(".", 2)
            state.setdefault(int(pid), {})[name] = v
    opt.load_state_dict({"state": state, "param_groups": info["param_groups"]})
    gen.set_state(t["rng"])
    return int(info["step"]), list(info.get("log", []))


def stage_losses(
    policy: VLAPolicy,
    frames: FrameSet,
    prompt_index: np.ndarray,
    prompts: torch.Tensor | None,
    frames_idx: np.ndarray,
    seed: int = 0,
    repeats: int = 4,
) -> float:
    """Mean flow-matching loss on ``frames_idx`` with fixed noise/time (``prompts=None``: the base prefix)."""
    gen = torch.Generator().manual_seed(seed)
    device = policy.device
    losses = []
    with torch.no_grad():
        for _ in range(repeats):
            for s in range(0, len(frames_idx), 64):
                idx = frames_idx[s : s + 64]
                b = frames.batch(idx, policy.action_horizon)
                inp = policy.prepare_arrays(b["images"], b["states"], b["instructions"])  # type: ignore[attr-defined]
                prefix = policy.embed_prefix(inp)
                if prompts is not None:
                    prefix = prefix.add(prompts[torch.from_numpy(prompt_index[idx])].to(device))
                noise = torch.randn(b["actions"].shape, generator=gen).to(device)
                tau = policy.sample_time(len(idx), gen)  # type: ignore[attr-defined]
                losses.append(
                    policy.flow_matching_loss(
                        prefix, inp, b["actions"].to(device), noise, tau, b["action_mask"].to(device)
                    )
                )
    return float(torch.cat(losses).mean())


def tune_config_dict(cfg: TuneConfig) -> dict:
    return asdict(cfg)
