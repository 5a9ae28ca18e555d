"""Prompt-tuning learning rate, step count and norm bound, chosen by held-out loss.

The fixed held-out demonstrations of every task (:mod:`mapvla.experiments.splits`: the last
``--holdout`` of each task in dataset order) are labelled with stages by alignment to their task's
reference and never tuned on. For every (learning rate, prompt bound) pair the prompts of one
granularity are tuned on the other demonstrations, and every ``--eval-every`` steps each prompt's
held-out flow-matching loss is measured with fixed noise and flow time, beside the frozen base
policy's loss on the same draws. The table gives the frame-weighted mean relative change
(prompted / base - 1) at each evaluation step; the choice is the (lr, bound, step) with the lowest
held-out loss. That number is measured on the set it was chosen on, so it is optimistic: confirm a
choice on other demonstrations (or other seeds) before quoting it.

    python benchmarks/tuning_lr.py --data artifacts/data/libero10-t5t6 \\
        --policy artifacts/pi0tiny-libero10/checkpoint --demos-per-task 12 --holdout 4 \\
        --lrs 3e-4 1e-3 3e-3 --steps 200 --eval-every 50 --out results/tuning_lr.json
"""

from __future__ import annotations

import argparse
import datetime as _dt
import platform
import sys
import time
from pathlib import Path


def main(argv=None) -> int:
    import torch

    from mapvla.data.lerobot import open_dataset
    from mapvla.experiments.splits import split_episodes
    from mapvla.offline.build import MemoryConfig, prepare_tuning
    from mapvla.offline.prompts import GRANULARITIES, PromptLayout
    from mapvla.offline.tuning import PrefixCache, TuneConfig, tune_prompts
    from mapvla.policies import load_policy
    from mapvla.shared.io import write_json

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="a mapvla/LeRobot dataset folder")
    ap.add_argument("--policy", required=True, help="a policy checkpoint folder")
    ap.add_argument("--tasks", type=int, nargs="*", default=None, help="benchmark task ids (default: all)")
    ap.add_argument("--demos-per-task", type=int, default=None, help="first N episodes of each task (default: all)")
    ap.add_argument("--holdout", type=int, default=4, help="held-out demonstrations per task (the last ones)")
    ap.add_argument("--granularity", choices=GRANULARITIES, default="stage")
    ap.add_argument("--lrs", type=float, nargs="+", default=[3e-4, 1e-3, 3e-3])
    ap.add_argument("--bounds", type=float, nargs="+", default=[0.0], help="prompt_bound values (0: unbounded)")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--eval-every", type=int, default=50)
    ap.add_argument("--eval-frames", type=int, default=64, help="held-out frames per prompt, at most")
    ap.add_argument(
        "--batch",
        type=int,
        nargs="+",
        default=[32],
        help="batch sizes; each after the first runs for the same number of frames as the first "
        "(steps and eval interval scaled by first / batch)",
    )
    ap.add_argument("--flow-samples", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default="results/tuning_lr.json")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    t0 = time.time()

    ds = open_dataset(a.data)
    metas = list(ds.iter_meta())
    tasks = set(a.tasks) if a.tasks else {m.task_id for m in metas}
    chosen = []
    for t in sorted(tasks, key=lambda x: (x is None, x)):
        own = sorted((m for m in metas if m.task_id == t), key=lambda m: m.episode_index)
        chosen += own if a.demos_per_task is None else own[: a.demos_per_task]
    split = split_episodes(chosen, a.holdout)
    policy = load_policy(a.policy, device="cpu")
    fr = policy.frame_transform()
    train = [ds.episode(i, images=True, resize=fr) for i in split.train_ids]
    held = [ds.episode(i, images=True, resize=fr) for i in split.heldout_ids]
    ts = prepare_tuning(policy, train, MemoryConfig(), heldout=held)
    frames, hframes = ts.frames, ts.heldout_frames
    f_task, f_stage, h_task, h_stage = ts.frame_task, ts.frame_stage, ts.heldout_task, ts.heldout_stage
    stages, groups = ts.stages_per_task, ts.frame_group
    lay = PromptLayout(a.granularity, stages)
    cache = PrefixCache(policy, frames, progress=False)
    hcache = PrefixCache(policy, hframes, progress=False)
    print(
        f"{len(train)} tuning and {len(held)} held-out demonstrations ({len(frames)} / {len(hframes)} frames), "
        f"{lay.num_prompts} {a.granularity} prompts; setup {time.time() - t0:.0f} s"
    )

    runs = []
    combos = []
    for batch in a.batch:
        # the same number of tuning frames for every batch size: a batch that covers every prompt (the stage
        # granularity has ~150) takes proportionally fewer steps
        scale = a.batch[0] / batch
        steps, every = max(1, round(a.steps * scale)), max(1, round(a.eval_every * scale))
        combos += [(batch, steps, every, lr, bound) for lr in a.lrs for bound in a.bounds]
    for batch, steps, every, lr, bound in combos:
        cfg = TuneConfig(
            steps=steps,
            batch_size=batch,
            lr=lr,
            warmup_steps=min(100, steps // 10),
            seed=a.seed,
            flow_samples=a.flow_samples,
            eval_every=every,
            eval_frames=a.eval_frames,
            prompt_bound=bound,
            log_every=max(1, every),
        )
        t1 = time.time()
        res = tune_prompts(
            policy,
            frames,
            lay.index(f_task, f_stage),
            lay.num_prompts,
            cfg,
            progress=False,
            cache=cache,
            groups=groups,
            heldout=hframes,
            heldout_index=lay.index(h_task, h_stage),
            heldout_cache=hcache,
        )
        curve = [{"step": e["step"], "heldout_loss": e["loss"], "base_loss": e["base_loss"]} for e in res.eval_log]
        train_curve = [r for r in res.log if "base_loss" in r]
        runs.append(
            {
                "lr": lr,
                "batch": batch,
                "steps": steps,
                "prompt_bound": bound,
                "seconds": round(time.time() - t1, 1),
                "heldout": curve,
                "train": train_curve,
                "norms": res.norms,
            }
        )
    best = min(
        ((r, e) for r in runs for e in r["heldout"]),
        key=lambda re: re[1]["heldout_loss"],
    )
    frames_seen = [e["step"] * runs[0]["batch"] for e in runs[0]["heldout"]]
    head = f"{'batch':>6} {'lr':>8} {'bound':>6} | " + " ".join(f"{f:>8d}" for f in frames_seen) + " | train@end"
    print("held-out loss, relative change vs the base on the same draws (%), by tuning frames seen")
    print(head)
    print("-" * len(head))
    for r in runs:
        cells = " ".join(f"{100 * (e['heldout_loss'] / e['base_loss'] - 1):+8.2f}" for e in r["heldout"])
        tr = r["train"][-1] if r["train"] else None
        tr_s = f"{100 * (tr['loss'] / tr['base_loss'] - 1):+.2f}" if tr else "n/a"
        print(f"{r['batch']:6d} {r['lr']:8.0e} {r['prompt_bound']:6.2f} | {cells} | {tr_s} ({r['seconds']:.0f} s)")
    r, e = best
    rel = e["heldout_loss"] / e["base_loss"] - 1
    print(
        f"lowest held-out loss: batch {r['batch']}, lr {r['lr']:g}, bound {r['prompt_bound']:g}, step {e['step']} "
        f"({e['heldout_loss']:.4f} vs base {e['base_loss']:.4f}, {100 * rel:+.2f}%; step 0 is the base itself)"
    )
    out = {
        "command": "python " + " ".join([Path(sys.argv[0]).as_posix(), *sys.argv[1:]]),
        "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "machine": {"platform": platform.platform(), "threads": a.threads},
        "data": a.data,
        "policy": a.policy,
        "split": split.to_dict(),
        "granularity": a.granularity,
        "num_prompts": lay.num_prompts,
        "frames": {"tune": len(frames), "heldout": len(hframes)},
        "runs": runs,
        "choice": {
            "batch": r["batch"],
            "lr": r["lr"],
            "prompt_bound": r["prompt_bound"],
            "step": e["step"],
            "heldout_loss": e["heldout_loss"],
            "base_loss": e["base_loss"],
            "rel_change": rel,
            "note": "chosen and measured on the same held-out frames: optimistic",
        },
        "seconds": round(time.time() - t0, 1),
    }
    write_json(a.out, out)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
