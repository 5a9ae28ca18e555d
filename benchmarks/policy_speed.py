"""Speed of the built-in policy: training samples/s, and one chunk with one pass vs the batched dual pass.

The dual pass is what MAP-VLA runs at every query: base prefix and prefix + V_k in one batch of two, sharing
the vision encoder (the prefix embedding is computed once) and the same noise. The ratio dual / single is the
figure that matters; both are measured in the same run, with ``--threads`` torch threads.

    python benchmarks/policy_speed.py --threads 1 --out results/policy_speed.json
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import sys
import time


def main(argv=None) -> None:
    import numpy as np
    import torch

    from mapvla.policies.base import PrefixEmbedding
    from mapvla.policies.pi0tiny import Pi0TinyConfig, Pi0TinyPolicy
    from mapvla.shared.provenance import machine_description

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--checkpoint", default=None, help="measure this checkpoint's config instead of the default")
    p.add_argument("--out", default="results/policy_speed.json")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    if a.checkpoint:
        policy = Pi0TinyPolicy.from_pretrained(a.checkpoint)
        cfg = policy.config
    else:
        cfg = Pi0TinyConfig()
        policy = Pi0TinyPolicy(cfg)
    rng = np.random.default_rng(0)
    n_params = sum(x.numel() for x in policy.parameters())

    # training step
    policy.train()
    b = a.batch
    imgs = {c: rng.integers(0, 255, (b, cfg.image_size, cfg.image_size, 3), dtype=np.uint8) for c in cfg.cameras}
    inp = policy.prepare_arrays(imgs, rng.normal(size=(b, 8)).astype(np.float32), ["put the bowl in the drawer"] * b)
    acts = torch.randn(b, cfg.action_horizon, 7)
    opt = torch.optim.AdamW(policy.parameters(), 1e-4)
    times = []
    for i in range(8):
        t0 = time.perf_counter()
        loss = policy.flow_matching_loss(
            policy.embed_prefix(inp), inp, acts, torch.randn_like(acts), policy.sample_time(b)
        ).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if i >= 2:
            times.append(time.perf_counter() - t0)
    train_sps = b / float(np.median(times))

    # inference: single pass vs batched dual pass (incl. the vision encoder, as at a real query)
    policy.eval()
    obs_imgs = {c: rng.integers(0, 255, (1, 128, 128, 3), dtype=np.uint8) for c in cfg.cameras}
    v = torch.randn(policy.prefix_shape) * 0.05
    single, dual = [], []
    with torch.no_grad():
        for i in range(a.repeats + 3):
            inp1 = policy.prepare_arrays(obs_imgs, np.zeros((1, 8), np.float32), ["put the bowl in the drawer"])
            noise = torch.randn(1, cfg.action_horizon, 7)
            t0 = time.perf_counter()
            policy.sample_actions(policy.embed_prefix(inp1), inp1, noise)
            t1 = time.perf_counter()
            base = policy.embed_prefix(inp1)
            both = PrefixEmbedding(torch.cat([base.tokens, base.tokens + v]), torch.cat([base.mask, base.mask]))
            policy.sample_actions(both, inp1.repeat(2), noise.repeat(2, 1, 1))
            t2 = time.perf_counter()
            if i >= 3:
                single.append(t1 - t0)
                dual.append(t2 - t1)
    s_med, d_med = float(np.median(single)) * 1e3, float(np.median(dual)) * 1e3
    out = {
        "config": {k: getattr(cfg, k) for k in ("image_size", "conv_channels", "width", "depth", "action_horizon")},
        "prefix_shape": list(policy.prefix_shape),
        "parameters": n_params,
        "threads": a.threads,
        "train_batch": b,
        "train_samples_per_s": train_sps,
        "single_pass_ms_median": s_med,
        "dual_pass_ms_median": d_med,
        "dual_over_single": d_med / s_med,
        "command": "python benchmarks/policy_speed.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "date": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "machine": machine_description(),
        "load_average_at_end": os.getloadavg(),
    }
    print(json.dumps(out, indent=2))
    os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
    with open(a.out, "w", encoding="utf-8") as f:
        json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
