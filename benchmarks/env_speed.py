"""LIBERO simulation speed on this machine: steps per second with and without images.

Measures, in one process on one task, physics-only steps, steps rendering both cameras every step, every
5th step (a policy query every 5 steps), and the cost of one camera image with the rendering options
(MSAA, reflections). Ratios are against physics-only steps measured in the same run.

    python benchmarks/env_speed.py --task 0 --steps 100 --out results/env_speed.json
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import sys
import time

os.environ.setdefault("LP_NUM_THREADS", "1")


def main(argv=None) -> None:
    import numpy as np

    from mapvla.envs.libero.env import LiberoConfig, LiberoEnv
    from mapvla.shared.provenance import machine_description

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", type=int, default=0)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--out", default="results/env_speed.json")
    a = p.parse_args(argv)
    rng = np.random.default_rng(0)
    res: dict = {}

    def run(env, render_every: int | None) -> float:
        env.reset(init_state=0, render=False)
        t0 = time.perf_counter()
        for s in range(a.steps):
            act = np.concatenate([rng.uniform(-0.3, 0.3, 6), [-1.0]])
            env.step(act, render=render_every is not None and s % render_every == 0)
        return a.steps / (time.perf_counter() - t0)

    for name, cfg in {
        "default (no MSAA, no reflections)": LiberoConfig(task_id=a.task),
        "reflections on": LiberoConfig(task_id=a.task, reflections=True),
        "MSAA + reflections (LIBERO's own settings)": LiberoConfig(task_id=a.task, reflections=True, msaa=True),
    }.items():
        env = LiberoEnv(cfg)
        t0 = time.perf_counter()
        env.reset(init_state=0, render=False)
        reset_s = time.perf_counter() - t0
        row = {"reset_s": reset_s, "physics_steps_per_s": run(env, None)}
        row["render_every_step_steps_per_s"] = run(env, 1)
        row["render_every_5_steps_per_s"] = run(env, 5)
        env.reset(init_state=0, render=False)
        t0 = time.perf_counter()
        for _ in range(20):
            env.render()
        row["ms_per_camera_image"] = (time.perf_counter() - t0) / 20 / len(cfg.cameras) * 1e3
        row["slowdown_render_every_step"] = row["physics_steps_per_s"] / row["render_every_step_steps_per_s"]
        res[name] = row
        env.close()
        print(name, json.dumps({k: round(v, 2) for k, v in row.items()}), flush=True)
    out = {
        "task": a.task,
        "steps": a.steps,
        "image_size": 128,
        "results": res,
        "command": "python benchmarks/env_speed.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "date": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "machine": machine_description(),
        "load_average_at_end": os.getloadavg(),
    }
    os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
    with open(a.out, "w", encoding="utf-8") as f:
        json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
