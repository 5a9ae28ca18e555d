"""Choose the segmentation and retrieval defaults by measurement on expert demonstrations.

For every task of a dataset with expert sub-goal annotations:

1. segmentation: for each RDP tolerance epsilon, with and without forcing gripper open/close frames in as key
   poses, how well the RDP + DTW stages agree with the expert's sub-goals (mapped accuracy, adjusted Rand
   index, boundary error);
2. retrieval: for each choice of retrieval state features (eef position, + gripper, + orientation, scalings),
   leave-one-demonstration-out stage-retrieval accuracy against the aligned labels and the expert stages.

    python benchmarks/settings_selection.py --data runs/data/libero10 --out results/settings_selection.json
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import sys
import time

import numpy as np


def main(argv=None) -> None:
    from mapvla.data.lerobot import open_dataset
    from mapvla.offline.agreement import evaluate_segmentation_settings
    from mapvla.offline.task_segmentation import segment_task
    from mapvla.online.retrieval import stage_retrieval_accuracy
    from mapvla.shared.features import StateFeatures
    from mapvla.shared.provenance import machine_description

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True)
    p.add_argument("--tasks", type=int, nargs="*")
    p.add_argument("--demos", type=int, default=20, help="demos per task used (first N)")
    p.add_argument("--epsilons", type=float, nargs="+", default=[0.01, 0.02, 0.03, 0.05, 0.08])
    p.add_argument("--epsilon", type=float, default=0.03, help="epsilon used for the retrieval measurement")
    p.add_argument("--window", type=int, default=10)
    p.add_argument("--out", default="results/settings_selection.json")
    a = p.parse_args(argv)

    ds = open_dataset(a.data)
    tasks = a.tasks if a.tasks else sorted({m.task_id for m in ds.iter_meta()})
    features = {
        "position": StateFeatures.from_groups(position=1.0),
        "position+gripper": StateFeatures.from_groups(position=1.0, gripper=1.0),
        "position+gripper x5": StateFeatures.from_groups(position=1.0, gripper=5.0),
        "position+orientation x0.1+gripper": StateFeatures.from_groups(position=1.0, orientation=0.1, gripper=1.0),
        "all 8-D unscaled": StateFeatures(),
    }
    t0 = time.time()
    out = {"segmentation": {}, "retrieval": {}}
    for t in tasks:
        ids = ds.episodes_for_task(task_id=t)[: a.demos]
        eps = [ds.episode(i, images=False) for i in ids]
        states = [e.states.astype(np.float64) for e in eps]
        true = [e.stages for e in eps]
        grip = [e.gripper_qpos if e.gripper_qpos is not None else e.states[:, 6:8] for e in eps]
        rows = evaluate_segmentation_settings(states, true, a.epsilons, gripper=grip)
        for r in rows:
            r.pop("per_demo_accuracy", None)
        out["segmentation"][str(t)] = rows
        seg = segment_task(states, a.epsilon, gripper=grip)
        out["retrieval"][str(t)] = {}
        for name, f in features.items():
            acc = stage_retrieval_accuracy(
                states, seg.labels, a.window, features=f, true_stages=true, reference=seg.reference
            )
            d = acc.to_dict()
            d.pop("per_demo_aligned", None)
            out["retrieval"][str(t)][name] = d
        print(f"task {t}: done ({len(eps)} demos)", flush=True)

    def mean_over_tasks(section, key_fn, metric):
        acc: dict = {}
        for rows in section.values():
            for k, v in key_fn(rows):
                if v.get(metric) is not None:
                    acc.setdefault(k, []).append(v[metric])
        return {k: float(np.mean(v)) for k, v in acc.items()}

    seg_summary = mean_over_tasks(
        out["segmentation"],
        lambda rows: [(f"eps={r['epsilon']} gripper={r['force_gripper']}", r) for r in rows],
        "accuracy",
    )
    seg_ari = mean_over_tasks(
        out["segmentation"], lambda rows: [(f"eps={r['epsilon']} gripper={r['force_gripper']}", r) for r in rows], "ari"
    )
    ret_summary = {
        m: mean_over_tasks(out["retrieval"], lambda d: list(d.items()), m)
        for m in ("aligned", "aligned_within_one", "expert", "expert_mapped")
    }
    out["summary"] = {"segmentation_accuracy": seg_summary, "segmentation_ari": seg_ari, "retrieval": ret_summary}
    out["protocol"] = {
        "dataset": a.data,
        "tasks": tasks,
        "demos_per_task": a.demos,
        "epsilons": a.epsilons,
        "retrieval_epsilon": a.epsilon,
        "window": a.window,
    }
    out["command"] = "python benchmarks/settings_selection.py " + " ".join(sys.argv[1:] if argv is None else argv)
    out["date"] = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d")
    out["machine"] = machine_description()
    out["seconds"] = round(time.time() - t0, 1)
    os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
    with open(a.out, "w", encoding="utf-8") as f:
        json.dump(out, f, indent=1)
    print("segmentation (mean mapped accuracy / ARI over tasks):")
    for k in seg_summary:
        print(f"  {k:28s} {seg_summary[k]:.3f} / {seg_ari[k]:.3f}")
    print("retrieval (leave-one-demo-out):")
    for name in features:
        vals = " ".join(f"{m}={ret_summary[m].get(name, float('nan')):.3f}" for m in ret_summary)
        print(f"  {name:36s} {vals}")


if __name__ == "__main__":
    main()
