"""Training the built-in policy on demonstration frames: seeded, checkpointed, resumable.

A run folder holds ``checkpoint/`` (the policy to use: EMA weights, safetensors + JSON), ``train_state/``
(raw weights, EMA, optimizer moments, RNG state, step: what resume needs), ``log.jsonl`` and ``loss.png``.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from mapvla.data.frames import FrameSet, random_shift
from mapvla.policies.base import config_hash
from mapvla.policies.pi0tiny.configuration import Pi0TinyConfig
from mapvla.policies.pi0tiny.modeling import Pi0TinyPolicy
from mapvla.policies.pi0tiny.processing import Normalizer


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 20000
    batch_size: int = 32
    lr: float = 3e-4
    weight_decay: float = 1e-4
    warmup_steps: int = 500
    min_lr_ratio: float = 0.05
    grad_clip: float = 1.0
    ema_decay: float = 0.999
    shift_pad: int = 4  # random-shift augmentation in pixels (at the policy's image size)
    flow_samples: int = 4  # (noise, time) draws per observation and step, sharing one prefix pass
    seed: int = 0
    checkpoint_every: int = 1000
    log_every: int = 50
    num_threads: int | None = None  # torch threads; None: all cores
    device: str = "auto"  # "auto": cuda when available, else cpu


def pick_device(name: str = "auto") -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def lr_at(step: int, cfg: TrainConfig) -> float:
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    p = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    return cfg.lr * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * min(1.0, p))))


class RunStateError(ValueError):
    pass


def _save_train_state(folder: Path, step: int, policy, ema, opt, gen: torch.Generator, meta: dict) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in policy.state_dict().items()}
    tensors.update({f"ema.{k}": v.detach().cpu().contiguous() for k, v in ema.items()})
    opt_state = opt.state_dict()
    for pid, st in opt_state["state"].items():
        for name, val in st.items():
            tensors[f"opt.{pid}.{name}"] = torch.as_tensor(val).detach().cpu().contiguous()
    tensors["rng"] = gen.get_state()
    save_file(tensors, str(folder / "train_state.safetensors.tmp"))
    info = dict(meta, step=step, param_groups=opt_state["param_groups"])
    (folder / "train_state.json.tmp").write_text(json.dumps(info, indent=2), encoding="utf-8")
    os.replace(folder / "train_state.safetensors.tmp", folder / "train_state.safetensors")
    os.replace(folder / "train_state.json.tmp", folder / "train_state.json")


def _load_train_state(folder: Path, policy, ema, opt, gen: torch.Generator, meta: dict) -> int:
    info = json.loads((folder / "train_state.json").read_text(encoding="utf-8"))
    for key in ("policy_config_hash", "train_config_hash", "data_hash"):
        if info.get(key) != meta.get(key):
            raise RunStateError(
                f"{folder}: the run was started with a different {key.replace('_hash', '').replace('_', ' ')} "
                f"({info.get(key)} != {meta.get(key)}); use a new output folder or --no-resume"
            )
    t = load_file(str(folder / "train_state.safetensors"))
    policy.load_state_dict({k[6:]: v for k, v in t.items() if k.startswith("model.")})
    for k in ema:
        ema[k].copy_(t[f"ema.{k}"])
    state: dict = {}
    for k, v in t.items():
        if k.startswith("opt."):
            _, pid, name = k.split(".", 2)
            state.setdefault(int(pid), {})[name] = v
    opt.load_state_dict({"state": state, "param_groups": info["param_groups"]})
    gen.set_state(t["rng"])
    return int(info["step"])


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
) -> Pi0TinyPolicy:
    """Train from scratch (or resume ``out_dir``) and return the EMA policy (also saved in ``out_dir/checkpoint``)."""
    cfg, pcfg = train_config, policy_config
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    if frames.image_size != pcfg.image_size:
        raise ValueError(f"frames are {frames.image_size}px, the policy config wants {pcfg.image_size}px")
    missing = [c for c in pcfg.cameras if c not in frames.images]
    if missing:
        raise ValueError(f"frames have no images for camera(s) {missing}")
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
    state_dir = out / "train_state"
    log_path = out / "log.jsonl"
    step = 0
    if resume and (state_dir / "train_state.json").exists():
        step = _load_train_state(state_dir, policy, ema, opt, gen, meta)
    elif log_path.exists():
        log_path.unlink()
    n_params = sum(p.numel() for p in params)
    bar = tqdm(total=cfg.steps, initial=step, desc="train policy", disable=not progress, dynamic_ncols=True)
    t_start, samples, run_loss = time.time(), 0, []
    log = open(log_path, "a", encoding="utf-8")  # noqa: SIM115 - closed in finally
    try:
        while step < cfg.steps:
            idx = torch.randint(0, len(frames), (cfg.batch_size,), generator=gen).numpy()
            b = frames.batch(idx, pcfg.action_horizon)
            inp = policy.prepare_arrays(b["images"], b["states"], b["instructions"])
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
                for k, v in policy.state_dict().items():
                    if v.dtype.is_floating_point:
                        ema[k].mul_(d).add_(v.detach(), alpha=1 - d)
                    else:
                        ema[k].copy_(v)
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
                log.write(json.dumps(rec) + "\n")
                log.flush()
                bar.set_postfix(loss=f"{rec['loss']:.4f}", sps=f"{rate:.0f}")
                run_loss = []
            if step % cfg.checkpoint_every == 0 or step == cfg.steps:
                _save_train_state(state_dir, step, policy, ema, opt, gen, meta)
                _save_policy(out, policy, ema, step, n_params, meta, extra_info)
                plot_loss(log_path, out / "loss.png")
    finally:
        log.close()
        bar.close()
    final = Pi0TinyPolicy.from_pretrained(out / "checkpoint", device=device)
    return final


def _save_policy(out: Path, policy: Pi0TinyPolicy, ema: dict, step: int, n_params: int, meta: dict, extra) -> None:
    shadow = Pi0TinyPolicy(policy.config, policy.state_norm, policy.action_norm)
    shadow.load_state_dict({k: v.cpu() for k, v in ema.items()})
    info = {
        "step": step,
        "parameters": n_params,
        "train_config": meta["train_config"],
        "data_hash": meta["data_hash"],
        "weights": "ema",
    }
    info.update(extra or {})
    shadow.save_pretrained(out / "checkpoint", training=info)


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
