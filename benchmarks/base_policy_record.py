"""Write ``results/base_policy.json``: what the base policy is and what it measured, from the files that measured it.

Gathers, for one trained checkpoint:

- size and training (``checkpoint/config.json``: parameters, data, train config, command),
- training speed and wall time (the run's ``log.jsonl``: samples/s per logged interval, first and last loss),
- inference latency of one pass and of the batched dual pass (the JSON written by ``benchmarks/policy_speed.py``),
- success per task of the base variant under the evaluation protocol (an evaluation folder's ``episodes.jsonl``),
- optionally, success per replan interval (``--sweep``: evaluation folders of the same policy that differ in
  ``--protocol.replan``), the measurement that chooses the interval.

    python benchmarks/base_policy_record.py --run runs/t56/policy --speed results/policy_speed.json \
        --eval runs/t56/eval/main --sweep runs/t56/eval/replan1 runs/t56/eval/replan2 --out results/base_policy.json
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import sys
from pathlib import Path


def main(argv=None) -> None:
    import numpy as np

    from mapvla.eval.runner import read_episodes, summarize, variant_mean
    from mapvla.shared.provenance import machine_description

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", required=True, help="training run folder (checkpoint/, log.jsonl)")
    p.add_argument("--speed", required=True, help="JSON written by benchmarks/policy_speed.py")
    p.add_argument("--eval", required=True, help="evaluation folder holding episodes.jsonl and protocol.json")
    p.add_argument("--sweep", nargs="*", default=[], help="evaluation folders differing in the replan interval")
    p.add_argument("--variant", default="base")
    p.add_argument("--out", default="results/base_policy.json")
    a = p.parse_args(argv)

    run = Path(a.run)
    cfg = json.loads((run / "checkpoint" / "config.json").read_text())
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines() if line.strip()]
    if not log:
        raise SystemExit(f"{run / 'log.jsonl'}: no training log records")
    sps = [r["samples_per_s"] for r in log if "samples_per_s" in r]
    tr = cfg["training"]
    batch = tr["train_config"]["batch_size"]
    steps = tr["step"]
    speed = json.loads(Path(a.speed).read_text())

    def read_eval(folder: Path) -> tuple[list[dict], dict, dict]:
        """(episodes of the variant, their per-task cells, the folder's protocol)."""
        eps = [e for e in read_episodes(folder / "episodes.jsonl") if e.get("variant") == a.variant]
        if not eps:
            raise SystemExit(f"{folder}: no episodes of variant {a.variant!r}")
        prot = json.loads((folder / "protocol.json").read_text())["protocol"]
        return eps, summarize(eps)[a.variant], prot

    evals = {Path(a.eval): read_eval(Path(a.eval))}
    evals.update({Path(f): read_eval(Path(f)) for f in a.sweep})
    _, cells, protocol = evals[Path(a.eval)]
    mean, std, per_seed = variant_mean(cells)
    sweep = {}
    for folder, (eps, c, prot) in evals.items():
        sweep[str(prot["replan"])] = {
            "folder": str(folder),
            "mean": variant_mean(c)[0],
            "per_task": {str(t): {"successes": x.successes, "trials": x.trials} for t, x in c.items()},
            "tasks": prot["tasks"],
            "trials": prot["trials"],
            "seeds": prot["seeds"],
            "mean_policy_queries": float(np.mean([e.get("queries", 0) for e in eps])),
            "mean_episode_seconds": float(np.mean([e.get("wall_s", 0.0) for e in eps])),
            "mean_steps": float(np.mean([e["steps"] for e in eps])),
        }
    median_sps = float(np.median(sps)) if sps else None
    out = {
        "policy": cfg["policy"],
        "config": cfg["config"],
        "parameters": tr["parameters"],
        "prefix_shape_m_d": speed.get("prefix_shape"),
        "training": {
            "steps": steps,
            "batch_size": batch,
            "samples_per_s_median": median_sps,
            "wall_seconds_estimate": round(steps * batch / median_sps, 1) if median_sps else None,
            "loss_first_logged": log[0]["loss"],
            "loss_last_logged": log[-1]["loss"],
            "dataset": tr.get("dataset"),
            "tasks": tr.get("tasks"),
            "episodes": tr.get("episodes"),
            "frames": tr.get("frames"),
            "command": tr.get("command"),
            "train_config": tr["train_config"],
        },
        "inference": {
            "threads": speed["threads"],
            "single_pass_ms_median": speed["single_pass_ms_median"],
            "dual_pass_ms_median": speed["dual_pass_ms_median"],
            "dual_over_single": speed["dual_over_single"],
            "command": speed["command"],
        },
        "success": {
            "protocol": protocol,
            "mean": mean,
            "std_across_seeds": std,
            "per_seed_mean": {str(k): v for k, v in per_seed.items()},
            "per_task": {
                str(t): {
                    "success_rate": c.mean,
                    "successes": c.successes,
                    "trials": c.trials,
                    "std_across_seeds": c.std,
                    "partial_success_rate": c.partial,
                }
                for t, c in cells.items()
            },
        },
        "success_by_replan": dict(sorted(sweep.items(), key=lambda kv: int(kv[0]))),
        "command": "python benchmarks/base_policy_record.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "date": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "machine": machine_description(),
    }
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=2), encoding="utf-8")
    print(json.dumps({k: out[k] for k in ("parameters", "training", "inference")}, indent=2)[:3000])
    print(f"success: mean {mean:.3f} (std across seeds {std:.3f}); per task", {t: c.mean for t, c in cells.items()})


if __name__ == "__main__":
    main()
