"""Measure scripted experts over a suite's evaluation init states and record the table.

    python -m mapvla.experts.measure --tasks 0 1 2 --trials 50 --out results/experts.json

Each task's entry is written as soon as the task finishes (so a killed run keeps what it measured) and merged
into the existing file: measuring a few tasks again replaces only their entries.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import sys
import time

import numpy as np
from tqdm import tqdm

from mapvla.envs.libero.env import LiberoConfig, LiberoEnv
from mapvla.experts.record import run_expert
from mapvla.experts.registry import available_experts, get_expert
from mapvla.shared.errors import InputError
from mapvla.shared.io import write_json
from mapvla.shared.provenance import code_version, machine_description


def measure_task(suite: str, task_id: int, trials: int, seed: int = 0) -> dict:
    """Run the task's expert from init states ``0 .. trials - 1`` (at most the suite's number of them), trial
    ``i`` with the generator ``default_rng([seed, task_id, i])``, no action noise; the table entry."""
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


def measure_experts(suite: str, tasks, trials: int, seed: int, out: str, command: str) -> dict:
    """Measure each task's expert over its first ``trials`` init states and merge the figures into ``out``
    (written after every task: a killed run keeps what it measured). Bad requests are refused before any
    simulator starts."""
    have = [t for s, t in available_experts() if s == suite]
    bad = [t for t in tasks if t not in have]
    if bad:
        raise InputError(f"--tasks: no scripted expert for {suite} task(s) {bad}; experts exist for tasks {have}")
    if trials < 1:
        raise InputError(f"--trials must be at least 1, got {trials}")
    data = {}
    if os.path.exists(out):
        with open(out, encoding="utf-8") as f:
            data = json.load(f)
    data.setdefault("tasks", {})
    for t in tasks:
        t0 = time.time()
        entry = measure_task(suite, t, trials, seed)
        entry["wall_seconds"] = round(time.time() - t0, 1)
        entry["date"] = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d")
        entry["command"] = command
        entry["code_version"] = code_version()
        data["tasks"][str(t)] = entry
        data["suite"] = suite
        data["protocol"] = (
            "trial i starts from the suite's evaluation init state i, fixtures placed from a seed derived from "
            "(seed, task, i); 10 wait steps; "
            "success = the task's goal holds within the suite's max steps"
        )
        data["machine"] = machine_description()
        write_json(out, data)
        print(f"task {t}: {entry['successes']}/{entry['trials']} mean steps {entry['mean_steps']}", flush=True)
    return data


if __name__ == "__main__":  # python -m mapvla.experts.measure ... is mapvla experts ...
    from mapvla.cli import main

    main(["experts", *sys.argv[1:]])
