"""Retrieval latency and segmentation time on synthetic long-horizon demonstrations, on one CPU thread.

Measures, in one run:

- retrieval latency of :class:`mapvla.online.Retriever` at 38 and 50 demonstrations of ~520 steps, 8-D
  states, W = 10: median and p99 per query over held-out trajectories replayed with online stage tracking,
  and the same with no stage restriction (every candidate searched: the worst case);
- the same queries answered by a straightforward per-window Python loop (and by a stage-sorted
  window-matrix product, the other vectorised layout) in the same run, with the speed-up ratio and a check
  that all answers agree;
- segmentation + alignment of 50 demonstrations end to end (:func:`mapvla.offline.segment_task`, reference by
  medoid and by shortest);
- leave-one-out stage retrieval accuracy for a few feature settings (synthetic data: informative only).

Run from the repository root::

    .venv/bin/python benchmarks/retrieval_benchmark.py

It prints a table and writes ``results/retrieval_benchmark.json``.
"""

from __future__ import annotations

import os

for _var in (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "NUMEXPR_NUM_THREADS",
):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import shlex  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from mapvla.offline import (  # noqa: E402
    ALL_COLUMNS,
    StateFeatures,
    align_labels,
    segment_task,
    select_reference,
    stage_agreement,
)
from mapvla.online import DEFAULT_RETRIEVAL_FEATURES, Retriever, retrieve, stage_retrieval_accuracy  # noqa: E402

W = 10
STEPS = 520
TARGET_MS = 21.6 / 100  # 100x faster than the paper's 21.6 ms per retrieval

# ------------------------------------------------------------------------------------- synthetic task

# A two-object pick-and-place task (like LIBERO-10's "put both X and Y in the basket"): per segment the
# target position (None: stay), the gripper width at its end, the expert stage, a nominal duration.
_OPEN, _CLOSED = 0.08, 0.035


def _task_segments(obj_a, obj_b, basket):
    up = np.array([0.0, 0.0, 0.15])
    return [
        (obj_a + up, _OPEN, 0, 45),
        (obj_a, _OPEN, 0, 30),
        (None, _CLOSED, 0, 12),
        (obj_a + up, _CLOSED, 0, 25),
        (basket + up, _CLOSED, 1, 50),
        (basket + up / 3, _CLOSED, 1, 20),
        (None, _OPEN, 1, 10),
        (basket + up, _OPEN, 1, 20),
        (obj_b + up, _OPEN, 2, 50),
        (obj_b, _OPEN, 2, 30),
        (None, _CLOSED, 2, 12),
        (obj_b + up, _CLOSED, 2, 25),
        (basket + up, _CLOSED, 3, 50),
        (basket + up / 3, _CLOSED, 3, 20),
        (None, _OPEN, 3, 10),
        (basket + up, _OPEN, 3, 20),
    ]


def synthetic_demo(rng: np.random.Generator, steps: int = STEPS):
    """One demonstration: (T, 8) states (pos, axis-angle, gripper qpos), per-frame expert stages.

    Minimum-jerk motion between jittered waypoints, durations varied per segment, the gripper width ramping
    smoothly while the arm holds still, a slowly varying orientation, 0.5 mm position noise."""
    obj_a = np.array([0.10, -0.15, 0.02]) + rng.normal(0, 0.02, 3) * [1, 1, 0]
    obj_b = np.array([-0.05, -0.20, 0.02]) + rng.normal(0, 0.02, 3) * [1, 1, 0]
    basket = np.array([0.05, 0.20, 0.05]) + rng.normal(0, 0.01, 3) * [1, 1, 0]
    segs = _task_segments(obj_a, obj_b, basket)
    dur = np.array([s[3] for s in segs], dtype=float) * rng.uniform(0.75, 1.25, len(segs))
    total = int(round(steps * rng.uniform(0.94, 1.06)))
    dur = np.maximum(4, np.round(dur / dur.sum() * (total - 1))).astype(int)
    pos = [np.array([0.0, 0.0, 0.35])]
    width = [_OPEN]
    stages = [0]
    for (target, w_end, stage, _), n in zip(segs, dur, strict=True):
        tau = np.arange(1, n + 1) / n
        s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5  # minimum jerk
        p0, w0 = pos[-1], width[-1]
        p1 = p0 if target is None else target
        pos.extend(p0 + s[:, None] * (p1 - p0))
        width.extend(w0 + s * (w_end - w0))
        stages.extend([stage] * n)
    pos = np.asarray(pos) + rng.normal(0, 5e-4, (len(pos), 3))
    width = np.asarray(width)
    t = np.linspace(0, 1, len(pos))
    yaw = 0.3 * np.sin(2 * np.pi * t + rng.uniform(0, 0.3))
    rot = np.stack([np.full_like(t, np.pi - 0.05), 0.05 * np.cos(3 * t), yaw], axis=1)
    states = np.concatenate([pos, rot, np.stack([width / 2, -width / 2], axis=1)], axis=1)
    return states, np.asarray(stages)


# ------------------------------------------------------------------------------------- baselines


def loop_query(feats, labels, window_feat, stage):
    """A straightforward per-window Python loop over every candidate (same definition as retrieve)."""
    w = len(window_feat)
    for restrict in (True, False):
        best = None
        for i, f in enumerate(feats):
            lab = labels[i]
            for j in range(len(f)):
                if restrict and abs(int(lab[j]) - stage) > 1:
                    continue
                if j >= w - 1:
                    cand = f[j - w + 1 : j + 1]
                else:
                    cand = np.concatenate([np.repeat(f[:1], w - 1 - j, axis=0), f[: j + 1]])
                c = float(np.sqrt(((window_feat - cand) ** 2).sum()))
                if best is None or c < best[3]:
                    best = (i, j, int(lab[j]), c)
        if best is not None:
            return best
    raise RuntimeError("no candidates")


class WindowMatrix:
    """All candidate windows as one (N, W*d) matrix sorted by stage; a query is one matrix-vector product
    over the rows of stages k-1..k+1 (the squared norms precomputed). Answers by the approximate distance
    only (no exact tie-breaking); here to compare layouts."""

    def __init__(self, feats, labels, w):
        rows, labs, ids = [], [], []
        for i, f in enumerate(feats):
            idx = np.maximum(0, np.arange(len(f))[:, None] + np.arange(1 - w, 1)[None, :])
            rows.append(f[idx].reshape(len(f), -1))
            labs.append(labels[i])
            ids.append(np.stack([np.full(len(f), i), np.arange(len(f))], axis=1))
        x = np.concatenate(rows)
        lab = np.concatenate(labs)
        order = np.lexsort((np.concatenate(ids)[:, 1], np.concatenate(ids)[:, 0], lab))
        self.x = np.ascontiguousarray(x[order])
        self.lab = lab[order]
        self.ids = np.concatenate(ids)[order]
        self.norm = np.einsum("ij,ij->i", self.x, self.x)

    def query(self, window_feat, stage):
        lo = np.searchsorted(self.lab, stage - 1, side="left")
        hi = np.searchsorted(self.lab, stage + 1, side="right")
        if lo >= hi:
            lo, hi = 0, len(self.lab)
        q = window_feat.reshape(-1)
        d = self.norm[lo:hi] - 2.0 * (self.x[lo:hi] @ q)
        k = lo + int(np.argmin(d))
        return int(self.ids[k, 0]), int(self.ids[k, 1]), int(self.lab[k])


# ------------------------------------------------------------------------------------- measurement


def machine_info() -> dict:
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu_model": cpu,
        "cpu_cores": os.cpu_count(),
        "numpy": np.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "threads": {k: os.environ[k] for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")},
    }


def utc_date() -> str:
    try:
        return subprocess.run(["date", "-u"], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return time.strftime("%a %b %d %H:%M:%S UTC %Y", time.gmtime())


def percentiles_ms(times) -> dict:
    t = np.asarray(times) * 1e3
    return {
        "median_ms": float(np.median(t)),
        "p99_ms": float(np.percentile(t, 99)),
        "mean_ms": float(t.mean()),
        "n": int(len(t)),
    }


def latency_at(n_demos, demos, labels, probes, features, n_loop, rng):
    feats = [features.apply(d) for d in demos[:n_demos]]
    labs = labels[:n_demos]
    t0 = time.perf_counter()
    ret = Retriever(demos[:n_demos], labs, W, features=features)
    build_s = time.perf_counter() - t0
    wm = WindowMatrix(feats, labs, W)

    # queries: held-out trajectories replayed with online stage tracking
    queries = []
    for p in probes:
        stage = 0
        rows = np.maximum(0, np.arange(len(p))[:, None] + np.arange(1 - W, 1)[None, :])
        for t in range(len(p)):
            res = ret.query(p[rows[t]], stage)
            queries.append((p[rows[t]], stage))
            stage = res.stage
    for _ in range(2):  # warm up
        ret.query(*queries[0])
    fast, fast_cpu, fast_all, fast_all_cpu, matrix = [], [], [], [], []
    answers = []
    for win, stage in queries:
        c0 = time.thread_time()
        t0 = time.perf_counter()
        res = ret.query(win, stage)
        fast.append(time.perf_counter() - t0)
        fast_cpu.append(time.thread_time() - c0)
        answers.append(res)
    worst_stage = int(max(lab.max() for lab in labs)) + 10  # no label within one: every candidate searched
    for win, _ in queries:
        c0 = time.thread_time()
        t0 = time.perf_counter()
        ret.query(win, worst_stage)
        fast_all.append(time.perf_counter() - t0)
        fast_all_cpu.append(time.thread_time() - c0)
    same_wm = 0
    for (win, stage), res in zip(queries, answers, strict=True):
        wf = features.apply(win)
        t0 = time.perf_counter()
        got = wm.query(wf, stage)
        matrix.append(time.perf_counter() - t0)
        same_wm += got == (res.demo, res.index, res.stage)
    # the Python loop on a random subset of the same queries
    pick = rng.choice(len(queries), size=min(n_loop, len(queries)), replace=False)
    loop, loop_cpu, agree = [], [], 0
    for k in pick:
        win, stage = queries[k]
        wf = features.apply(win)
        c0 = time.thread_time()
        t0 = time.perf_counter()
        ref = loop_query(feats, labs, wf, stage)
        loop.append(time.perf_counter() - t0)
        loop_cpu.append(time.thread_time() - c0)
        agree += tuple(answers[k]) == ref
    # the stateless mapvla.retrieve (a user's first call: it prepares the windows on every call)
    stateless, stateless_cpu, stateless_agree = [], [], 0
    for k in pick:
        win, stage = queries[k]
        c0 = time.thread_time()
        t0 = time.perf_counter()
        got = retrieve(win, demos[:n_demos], labs, stage, features=features)
        stateless.append(time.perf_counter() - t0)
        stateless_cpu.append(time.thread_time() - c0)
        stateless_agree += got == answers[k]
    stats = percentiles_ms(fast)
    cpu_stats = percentiles_ms(fast_cpu)
    loop_stats = percentiles_ms(loop)
    loop_cpu_stats = percentiles_ms(loop_cpu)
    k_stages = int(max(lab.max() for lab in labs)) + 1
    return {
        "demos": n_demos,
        "steps_per_demo_mean": float(np.mean([len(d) for d in demos[:n_demos]])),
        "candidates": ret.num_candidates,
        "stages": k_stages,
        "feature_dim": ret.feature_dim,
        "window": W,
        "retriever_build_s": build_s,
        "retriever": stats,
        "retriever_cpu_time": cpu_stats,
        "retriever_all_candidates": percentiles_ms(fast_all),
        "retriever_all_candidates_cpu_time": percentiles_ms(fast_all_cpu),
        "window_matrix": percentiles_ms(matrix),
        "window_matrix_same_answer": same_wm / len(queries),
        "stateless_retrieve": percentiles_ms(stateless),
        "stateless_retrieve_cpu_time": percentiles_ms(stateless_cpu),
        "stateless_retrieve_agrees": f"{stateless_agree}/{len(pick)}",
        "python_loop": loop_stats,
        "python_loop_cpu_time": loop_cpu_stats,
        "python_loop_agrees": f"{agree}/{len(pick)}",
        "speedup_vs_loop_median": loop_stats["median_ms"] / stats["median_ms"],
        "speedup_vs_loop_median_cpu_time": loop_cpu_stats["median_ms"] / cpu_stats["median_ms"],
        "target_median_ms": TARGET_MS,
        "meets_target": stats["median_ms"] < TARGET_MS,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--probes", type=int, default=3, help="held-out trajectories replayed per setting")
    ap.add_argument("--loop-queries", type=int, default=30, help="queries timed with the Python loop")
    ap.add_argument("--epsilon", type=float, default=0.01, help="RDP tolerance (metres of eef position)")
    ap.add_argument("--out", default="results/retrieval_benchmark.json")
    args = ap.parse_args(argv)

    load_before = os.getloadavg()
    rng = np.random.default_rng(args.seed)
    pairs = [synthetic_demo(rng) for _ in range(50 + args.probes)]
    demos = [p[0] for p in pairs[:50]]
    truth = [p[1] for p in pairs[:50]]
    probes = [p[0] for p in pairs[50:]]

    # ---- segmentation + alignment, 50 demonstrations (wall-clock and CPU time of this thread)
    timings = {}

    def timed(name, fn):
        c0, t0 = time.thread_time(), time.perf_counter()
        out = fn()
        timings[name] = {"wall_s": time.perf_counter() - t0, "cpu_s": time.thread_time() - c0}
        return out

    seg = timed("segment_task_medoid", lambda: segment_task(demos, args.epsilon, rule="medoid"))
    seg_short = timed("segment_task_shortest", lambda: segment_task(demos, args.epsilon, rule="shortest"))
    feats = [seg.settings.features.apply(d) for d in demos]
    timed("select_reference_medoid", lambda: select_reference(feats, "medoid"))
    timed(
        "align_49",
        lambda: [
            align_labels(f, feats[seg.reference], seg.labels[seg.reference])
            for i, f in enumerate(feats)
            if i != seg.reference
        ],
    )
    agreement = stage_agreement(truth, seg.labels, reference=seg.reference)

    # ---- retrieval latency (labels of the 38-demo memory come from its own segmentation)
    seg38 = segment_task(demos[:38], args.epsilon, rule="medoid")
    latency = {}
    for name, feats_setting in (("all_8d", ALL_COLUMNS), ("default", DEFAULT_RETRIEVAL_FEATURES)):
        rows = {}
        for n_demos, labs in ((38, seg38.labels), (50, seg.labels)):
            rows[str(n_demos)] = latency_at(n_demos, demos, labs, probes, feats_setting, args.loop_queries, rng)
        latency[name] = rows

    # ---- leave-one-out stage retrieval accuracy (synthetic: informative only)
    loo = {}
    for name, f in (
        ("position", StateFeatures.from_groups(position=1.0)),
        ("position+gripper", StateFeatures.from_groups(position=1.0, gripper=1.0)),
        ("all_8d", ALL_COLUMNS),
    ):
        acc = stage_retrieval_accuracy(
            demos[:38], seg38.labels, W, features=f, true_stages=truth[:38], reference=seg38.reference
        )
        loo[name] = {k: v for k, v in acc.to_dict().items() if k != "per_demo_aligned"}

    result = {
        "command": shlex.join([os.path.relpath(sys.executable), *sys.argv]),
        "date": utc_date(),
        "machine": machine_info(),
        "load_average_before": list(load_before),
        "load_average_after": list(os.getloadavg()),
        "settings": {
            "window": W,
            "steps": STEPS,
            "epsilon": args.epsilon,
            "seed": args.seed,
            "probes": args.probes,
            "loop_queries": args.loop_queries,
        },
        "segmentation_50": {
            "timings": timings,
            "num_stages": seg.num_stages,
            "num_stages_shortest": seg_short.num_stages,
            "forced_gripper_events": len(seg.forced),
            "agreement_with_expert_stages": {
                k: v for k, v in agreement.to_dict().items() if k not in ("per_demo_accuracy", "mapping")
            },
        },
        "latency": latency,
        "stage_retrieval_accuracy_38_loo": loo,
    }

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")

    print(f"{result['date']}  {result['machine']['cpu_model']}  numpy {np.__version__}  1 thread")
    print(f"load average before/after: {load_before[0]:.2f} / {result['load_average_after'][0]:.2f}")
    print()
    print("per query, ms (wall = perf_counter, cpu = thread CPU time); all-cand = no stage restriction;")
    print(
        "win-matrix = stage-sorted window-matrix product; stateless = mapvla.retrieve (prepares the windows each call);"
    )
    print("loop = per-window Python loop; x = loop / Retriever")
    cols = [
        "features",
        "demos",
        "cand",
        "K",
        "wall med",
        "wall p99",
        "cpu med",
        "cpu p99",
        "all-cand",
        "win-mat",
        "stateless",
        "loop wall",
        "loop cpu",
        "x wall",
        "x cpu",
        "<0.216",
    ]
    widths = [8, 5, 6, 3, 8, 8, 8, 8, 8, 8, 9, 9, 9, 6, 6, 6]
    print(" ".join(f"{c:>{w}s}" for c, w in zip(cols, widths, strict=True)))
    for name, rows in latency.items():
        for n, r in rows.items():
            vals = [
                name,
                n,
                str(r["candidates"]),
                str(r["stages"]),
                f"{r['retriever']['median_ms']:.4f}",
                f"{r['retriever']['p99_ms']:.3f}",
                f"{r['retriever_cpu_time']['median_ms']:.4f}",
                f"{r['retriever_cpu_time']['p99_ms']:.3f}",
                f"{r['retriever_all_candidates']['median_ms']:.4f}",
                f"{r['window_matrix']['median_ms']:.4f}",
                f"{r['stateless_retrieve']['median_ms']:.2f}",
                f"{r['python_loop']['median_ms']:.2f}",
                f"{r['python_loop_cpu_time']['median_ms']:.2f}",
                f"{r['speedup_vs_loop_median']:.0f}",
                f"{r['speedup_vs_loop_median_cpu_time']:.0f}",
                str(r["meets_target"]),
            ]
            print(" ".join(f"{v:>{w}s}" for v, w in zip(vals, widths, strict=True)))
    s = result["segmentation_50"]
    print()
    tm = s["timings"]
    print("segmentation + alignment, 50 demos of ~520 steps (wall s / CPU s):")
    for name in ("segment_task_medoid", "segment_task_shortest", "select_reference_medoid", "align_49"):
        print(f"  {name:24s} {tm[name]['wall_s']:7.2f} / {tm[name]['cpu_s']:7.2f}")
    print(f"  K = {s['num_stages']} stages, {s['forced_gripper_events']} forced gripper events")
    ag = s["agreement_with_expert_stages"]
    print(
        f"agreement with expert stages: accuracy {ag['accuracy']:.3f}, ARI {ag['ari']:.3f}, "
        f"boundary error {ag['boundary_error']:.1f} frames"
    )
    print("leave-one-out stage retrieval (38 demos, synthetic):")
    for name, a in loo.items():
        print(
            f"  {name:17s} aligned {a['aligned']:.3f}  within one {a['aligned_within_one']:.3f}  "
            f"expert {a['expert']:.3f}  expert (mapped) {a['expert_mapped']:.3f}"
        )
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
