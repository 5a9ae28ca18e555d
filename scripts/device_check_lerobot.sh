#!/usr/bin/env bash
# Device check of the LeRobot adapter on a GPU (a few minutes): a reduced random-weight PI0 built and loaded on
# CUDA, one chunk, the batched dual pass against one pass (synchronised timings), and a few prompt-tuning steps
# whose loss must be finite and whose policy weights must stay bit-identical.
#
#   bash scripts/device_check_lerobot.sh            # needs .venv-lerobot (bash scripts/bootstrap_lerobot.sh)
#   PYTHON=/path/to/python3.12 OUT=/tmp/check bash scripts/device_check_lerobot.sh
#   DEVICE=cpu bash scripts/device_check_lerobot.sh   # a dry run of the script itself, with the CPU tests' sizes
#
# Writes $OUT/device_check_lerobot.json (default OUT: results) and exits non-zero if a check fails.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PY="${PYTHON:-$ROOT/.venv-lerobot/bin/python}"
OUT_DIR="${OUT:-$ROOT/results}"
mkdir -p "$OUT_DIR"
cd "$ROOT"
"$PY" - "$OUT_DIR/device_check_lerobot.json" <<'EOF'
import json, os, sys, tempfile, time
from pathlib import Path

import numpy as np
import torch

from mapvla.data.frames import FrameSet
from mapvla.offline.tuning import TuneConfig, tune_prompts
from mapvla.policies import load_policy
from mapvla.policies.base import PrefixEmbedding, tensor_hash
from mapvla.policies.lerobot.reduced import ReducedSize, build_reduced_checkpoint, dataset_stats

dev = os.environ.get("DEVICE", "cuda")
if dev.startswith("cuda"):
    assert torch.cuda.is_available(), "no CUDA device visible"
    sync = torch.cuda.synchronize
else:
    sync = lambda: None  # noqa: E731
rng = np.random.default_rng(0)
stats = dataset_stats(rng.normal(size=(256, 8)), rng.normal(size=(256, 7)))
# larger than the CPU tests' model: a GPU has room; still random weights and the stand-in vocabulary
big = dict(width=512, depth=6, mlp_dim=2048, expert_width=256, expert_depth=6, expert_mlp_dim=1024,
           head_dim=64, vision_width=256, vision_depth=4, vision_heads=8, vision_mlp_dim=1024, patch_size=14)
size = ReducedSize(**big) if dev.startswith("cuda") else ReducedSize()
res_px = 224 if dev.startswith("cuda") else 32
report = {"device": torch.cuda.get_device_name(0) if dev.startswith("cuda") else dev, "size": size.__dict__}
with tempfile.TemporaryDirectory() as tmp:
    t0 = time.perf_counter()
    folder = build_reduced_checkpoint("pi0", Path(tmp) / "pi0", stats, size=size, chunk_size=50,
                                      image_size=res_px, max_lang_tokens=48, num_steps=10)
    policy = load_policy(folder, device=dev)
    report["build_and_load_s"] = time.perf_counter() - t0
    report["parameters"] = sum(p.numel() for p in policy.parameters())
    imgs = {c: rng.integers(0, 255, (1, 128, 128, 3), dtype=np.uint8) for c in ("agentview", "wrist")}
    state = rng.normal(size=(1, 8)).astype(np.float32)
    text = ["put the white mug on the plate"]
    v = 0.05 * torch.randn(policy.prefix_shape, device=dev)
    single, dual = [], []
    with torch.no_grad():
        for i in range(12):
            noise = torch.randn(1, 50, 7, device=dev)
            sync(); t0 = time.perf_counter()
            inp = policy.prepare_arrays(imgs, state, text)
            base = policy.embed_prefix(inp)
            a1 = policy.sample_actions(base, inp, noise)
            sync(); t1 = time.perf_counter()
            inp = policy.prepare_arrays(imgs, state, text)
            base = policy.embed_prefix(inp)
            both = PrefixEmbedding(torch.cat([base.tokens, base.tokens + v]), torch.cat([base.mask, base.mask]))
            a2 = policy.sample_actions(both, inp.repeat(2), noise.repeat(2, 1, 1))
            sync(); t2 = time.perf_counter()
            if i >= 2:
                single.append(t1 - t0); dual.append(t2 - t1)
    report["chunk_shape"] = list(a1.shape)
    report["single_ms_median"] = float(np.median(single)) * 1e3
    report["dual_ms_median"] = float(np.median(dual)) * 1e3
    report["dual_over_single"] = report["dual_ms_median"] / report["single_ms_median"]
    report["dual_base_matches_single_max_abs"] = float((a2[:1] - a1).abs().max())
    # a few tuning steps on synthetic frames
    n = 16
    frames = FrameSet(images={c: rng.integers(0, 255, (n, 128, 128, 3), dtype=np.uint8) for c in ("agentview", "wrist")},
                      states=rng.normal(size=(n, 8)).astype(np.float32), actions=rng.normal(size=(n, 7)).astype(np.float32),
                      episode=np.zeros(n, np.int64), frame=np.arange(n), task=np.zeros(n, np.int64), instructions=text)
    before = tensor_hash(policy.lerobot.state_dict())
    t0 = time.perf_counter()
    res = tune_prompts(policy, frames, np.zeros(n, np.int64), 1,
                       TuneConfig(steps=10, batch_size=8, lr=1e-2, warmup_steps=1, log_every=5, checkpoint_every=10**6),
                       progress=False)
    sync()
    report["tuning_10_steps_s"] = time.perf_counter() - t0
    report["tuning_log"] = res.log
    report["weights_unchanged"] = tensor_hash(policy.lerobot.state_dict()) == before
    if dev.startswith("cuda"):
        report["peak_gpu_memory_gib"] = torch.cuda.max_memory_allocated() / 2**30
ok = (report["weights_unchanged"] and all(np.isfinite(r["loss"]) for r in report["tuning_log"])
      and report["dual_base_matches_single_max_abs"] < 1e-2)
report["ok"] = bool(ok)
Path(sys.argv[1]).write_text(json.dumps(report, indent=2))
print(json.dumps(report, indent=2))
sys.exit(0 if ok else 1)
EOF
