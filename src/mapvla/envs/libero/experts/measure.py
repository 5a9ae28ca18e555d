"""Measure scripted experts over a suite's evaluation init states and record the table.

    python -m mapvla.envs.libero.experts.measure --tasks 0 1 2 --trials 50 --out results/experts.json

Each task's entry is written as soon as the task finishes (so a killed run keeps what it measured) and merged
into the existing file: measuring a few tasks again replaces only their entries.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import subprocess
import sys
import time

import numpy as np
from tqdm import tqdm

from mapvla.envs.libero.env import LiberoConfig, LiberoEnv
from mapvla.envs.libero.experts.registry import get_expert
from mapvla.envs.libero.experts.run import run_expert


def machine_description() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    mem = ""
    try:
        with open("/proc/meminfo", encoding="utf-8") as f:
            kb = int(f.readline().split()[1])
            mem = f", {kb / 2**20:.0f} GiB"
    except (OSError, ValueError, IndexError):
        pass
    return f"{cpu}, {os.cpu_count()} cores{mem}, {platform.system()} {platform.release()}, no GPU"


def code_version() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=5)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def measure_task(suite: str, task_id: int, trials: int, seed: int = 0) -> dict:
    env = LiberoEnv(LiberoConfig(suite=suite, task_id=task_id))
    expert = get_expert(suite, task_id)
    trials = min(trials, env.num_init_states)
    steps, successes, failures = [], 0, []
    for i in tqdm(range(trials), desc=f"{suite} task {task_id}", leave=False):
        ep = run_expert(env, expert, np.random.default_rng([seed, task_id, i]), init_state=i)
        if ep.success:
            successes += 1
            steps.append(ep.steps)
        else:
            failures.append({"init_state": i, "goal_progress": env.goal_progress(), "error": ep.error})
    env.close()
    return {
        "task_id": task_id,
        "instruction": env.instruction,
        "expert": type(expert).__name__,
        "stages": expert.stage_names,
        "trials": trials,
        "successes": successes,
        "success_rate": successes / trials,
        "mean_steps": float(np.mean(steps)) if steps else None,
        "max_steps": int(np.max(steps)) if steps else None,
        "failures": failures,
    }


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", default="libero_10")
    p.add_argument("--tasks", type=int, nargs="+", required=True)
    p.add_argument("--trials", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="results/experts.json")
    a = p.parse_args(argv)
    data = {}
    if os.path.exists(a.out):
        with open(a.out, encoding="utf-8") as f:
            data = json.load(f)
    data.setdefault("tasks", {})
    for t in a.tasks:
        t0 = time.time()
        entry = measure_task(a.suite, t, a.trials, a.seed)
        entry["wall_seconds"] = round(time.time() - t0, 1)
        entry["date"] = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d")
        entry["command"] = "python -m mapvla.envs.libero.experts.measure " + " ".join(
            sys.argv[1:] if argv is None else argv
        )
        entry["code_version"] = code_version()
        data["tasks"][str(t)] = entry
        data["suite"] = a.suite
        data["protocol"] = (
            "trial i starts from the suite's evaluation init state i; 10 wait steps; "
            "success = the task's goal holds within the suite's max steps"
        )
        data["machine"] = machine_description()
        os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
        tmp = a.out + ".tmp"
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(data, f, indent=2)
        os.replace(tmp, a.out)
        print(f"task {t}: {entry['successes']}/{entry['trials']} mean steps {entry['mean_steps']}", flush=True)


if __name__ == "__main__":
    main()
