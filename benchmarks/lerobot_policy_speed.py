"""LeRobot PI0 / PI05 / SmolVLA through mapvla's adapter: one chunk with one pass vs MAP-VLA's batched dual pass.

At every query MAP-VLA samples two chunks under the same noise, with the base prefix and with prefix + V_k, in
one batch of two (:mod:`mapvla.online.augmented`). This measures, per policy, the median time of

- ``single``: prepare + embed the prefix + sample one chunk (batch 1),
- ``dual``:   prepare + embed the prefix once + sample both chunks in one batch of 2,

and their ratio, which is the figure that matters. Times include the vision encoder, as at a real query; on a GPU
every measurement is closed by ``torch.cuda.synchronize()``. Without ``--checkpoint``, reduced random-weight
checkpoints (:mod:`mapvla.policies.lerobot.reduced`) are built in a temporary folder; with it, a real LeRobot folder
is measured. Runs in the LeRobot environment (``.venv-lerobot``, Python >= 3.12)::

    .venv-lerobot/bin/python benchmarks/lerobot_policy_speed.py --threads 1
    .venv-lerobot/bin/python benchmarks/lerobot_policy_speed.py --checkpoint /models/pi05_libero --device cuda
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path


def machine() -> str:
    import torch

    cpu = platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            cpu = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), cpu)
    except OSError:
        pass
    gpu = f", {torch.cuda.get_device_name(0)}" if torch.cuda.is_available() else ""
    return f"{cpu}, {os.cpu_count()} cores{gpu}"


def measure(policy, repeats: int, sync) -> dict:
    import numpy as np
    import torch

    from mapvla.policies.base import PrefixEmbedding

    rng = np.random.default_rng(0)
    feats = policy.config.input_features
    images = {}
    for cam, key in policy.adapter.camera_map.items():
        _, h, w = feats[key].shape
        images[cam] = rng.integers(0, 255, (1, h, w, 3), dtype=np.uint8)
    state = rng.normal(size=(1, policy.adapter.state_dim)).astype(np.float32)
    text = ["put the white mug on the plate and put the chocolate pudding to the right of the plate"]
    v = 0.05 * torch.randn(policy.prefix_shape, generator=torch.Generator().manual_seed(0)).to(policy.device)
    single, dual = [], []
    with torch.no_grad():
        for i in range(repeats + 2):  # two warm-up rounds
            noise = torch.randn(1, policy.action_horizon, policy.action_dim).to(policy.device)
            sync()
            t0 = time.perf_counter()
            inp = policy.prepare_arrays(images, state, text)
            policy.sample_actions(policy.embed_prefix(inp), inp, noise)
            sync()
            t1 = time.perf_counter()
            inp = policy.prepare_arrays(images, state, text)
            base = policy.embed_prefix(inp)
            both = PrefixEmbedding(torch.cat([base.tokens, base.tokens + v]), torch.cat([base.mask, base.mask]))
            policy.sample_actions(both, inp.repeat(2), noise.repeat(2, 1, 1))
            sync()
            t2 = time.perf_counter()
            if i >= 2:
                single.append(t1 - t0)
                dual.append(t2 - t1)
    s, d = float(np.median(single)) * 1e3, float(np.median(dual)) * 1e3
    return {
        "parameters": sum(p.numel() for p in policy.parameters()),
        "prefix_shape": list(policy.prefix_shape),
        "action_horizon": policy.action_horizon,
        "num_steps": policy.adapter.num_steps or policy._default_steps(),
        "single_pass_ms_median": s,
        "dual_pass_ms_median": d,
        "dual_over_single": d / s,
    }


def main(argv=None) -> None:
    import torch

    from mapvla.policies.lerobot import load_lerobot_policy
    from mapvla.policies.lerobot.reduced import build_reduced_checkpoint, dataset_stats

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", default=None, help="a LeRobot pretrained folder (default: reduced checkpoints)")
    p.add_argument("--types", nargs="+", default=["pi0", "pi05", "smolvla"], help="reduced types to build")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--out", default=None, help="also write the JSON here")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    cuda = str(a.device).startswith("cuda")
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        if a.checkpoint:
            folders = {Path(a.checkpoint).name: Path(a.checkpoint)}
        else:
            import numpy as np

            rng = np.random.default_rng(0)
            stats = dataset_stats(rng.normal(size=(256, 8)), rng.normal(size=(256, 7)))
            folders = {t: build_reduced_checkpoint(t, Path(tmp) / t, stats) for t in a.types}
        for name, folder in folders.items():
            policy = load_lerobot_policy(folder, device=a.device)
            results[name] = measure(policy, a.repeats, sync)
            del policy
    out = {
        "policies": results,
        "reduced_random_weights": a.checkpoint is None,
        "device": a.device,
        "threads": a.threads,
        "command": "python benchmarks/lerobot_policy_speed.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "date": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "machine": machine(),
        "load_average_at_end": os.getloadavg(),
    }
    print(json.dumps(out, indent=2))
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(out, indent=2), encoding="utf-8")


if __name__ == "__main__":
    main()
