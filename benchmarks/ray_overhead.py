"""What the Ray backend costs against the process pool on one machine.

Three measurements, all with the same number of workers (2 by default):

1. the time to start a local Ray (``ray.init`` until a first actor answers) and to stop it;
2. the dispatch cost per unit of a job that does nothing (``--noop-units`` units): the round trip lead ->
   worker -> lead and the log append, per backend;
3. a real LIBERO evaluation slice (``--episodes`` short episodes of the committed tiny policy, tasks 5 and
   6, ``--max-steps`` policy steps): wall time per episode, and the overhead per episode, i.e. the worker
   time not spent inside episodes (``(wall * workers - sum of episode wall_s) / episodes``: start-up,
   simulator builds, dispatch, idle tail). The ray run includes starting and stopping its local Ray.

The machine's load average is written with the results: on a shared machine the figures are only
comparable within one run of this script.

    python benchmarks/ray_overhead.py --out results/ray_overhead.json
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class NoopUnit:
    name: str
    group: int = 0

    @property
    def key(self) -> str:
        return self.name


@dataclass(frozen=True)
class NoopJob:
    """A job whose units do nothing: what remains of a run is the runner's own cost."""

    def open(self):
        return NoopWorker()

    def error_record(self, unit, message):
        return {"key": unit.key, "error": message}

    def record_key(self, record):
        return record.get("key")


class NoopWorker:
    def run(self, unit):
        return {"key": unit.key, "pid": os.getpid()}

    def close(self):
        pass


def machine() -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            cpu = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), cpu)
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(), "system": platform.platform()}


def ray_start_time() -> dict:
    import ray

    from mapvla.jobs.ray_pool import LOCAL_OBJECT_STORE_BYTES

    t0 = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, object_store_memory=LOCAL_OBJECT_STORE_BYTES, configure_logging=False)
    t_init = time.perf_counter() - t0

    @ray.remote(num_cpus=1)
    class Ping:
        def ping(self):
            return os.getpid()

    ray.get(Ping.remote().ping.remote())
    t_actor = time.perf_counter() - t0
    t1 = time.perf_counter()
    ray.shutdown()
    return {
        "init_s": round(t_init, 2),
        "init_and_first_actor_s": round(t_actor, 2),
        "shutdown_s": round(time.perf_counter() - t1, 2),
    }


def noop_dispatch(backend: str, workers: int, units: int, tmp: Path) -> dict:
    from mapvla.jobs import Runner

    log = tmp / f"noop-{backend}.jsonl"
    arrivals: list[float] = []
    t0 = time.perf_counter()
    stats = Runner(NoopJob(), backend=backend, workers=workers, progress=False).run(
        [NoopUnit(f"u{i}", i % 2) for i in range(units)], log, on_record=lambda r: arrivals.append(time.perf_counter())
    )
    wall = time.perf_counter() - t0
    steady = (arrivals[-1] - arrivals[0]) / (len(arrivals) - 1)  # between records: start-up excluded
    return {
        "units": len(stats.records),
        "wall_s": round(wall, 2),
        "start_to_first_record_s": round(arrivals[0] - t0, 2),
        "ms_per_unit_steady": round(1000 * steady, 2),
    }


def libero_slice(backend: str, workers: int, episodes: int, max_steps: int, tmp: Path) -> dict:
    from mapvla.eval.runner import Protocol, Variant, evaluate

    per_task = episodes // 2
    proto = Protocol(tasks=(5, 6), trials=per_task, seeds=(7,), max_steps=max_steps, image_size=64)
    variant = Variant("base", str(ROOT / "artifacts" / "pi0tiny-libero10" / "checkpoint"), "base")
    t0 = time.perf_counter()
    eps = evaluate([variant], proto, tmp / f"eval-{backend}", workers, False, backend=backend)
    wall = time.perf_counter() - t0
    inside = sum(e["wall_s"] for e in eps)
    return {
        "episodes": len(eps),
        "errors": sum(1 for e in eps if e.get("error")),
        "wall_s": round(wall, 1),
        "wall_s_per_episode": round(wall / len(eps), 2),
        "episode_wall_s_mean": round(inside / len(eps), 2),
        "overhead_s_per_episode": round((wall * workers - inside) / len(eps), 2),
        "outcomes": sorted((e["task"], e["trial"], e["success"], e["steps"]) for e in eps),
    }


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--max-steps", type=int, default=10)
    p.add_argument("--noop-units", type=int, default=200)
    p.add_argument("--skip-libero", action="store_true")
    p.add_argument("--out", default=str(ROOT / "results" / "ray_overhead.json"))
    a = p.parse_args(argv)
    from mapvla.shared.io import write_json

    result: dict = {
        "command": "python benchmarks/ray_overhead.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": machine(),
        "load_average_before": [round(x, 2) for x in os.getloadavg()],
        "workers": a.workers,
    }
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        result["ray_start"] = ray_start_time()
        print("ray start:", result["ray_start"], flush=True)
        result["noop_dispatch"] = {b: noop_dispatch(b, a.workers, a.noop_units, tmp) for b in ("process", "ray")}
        print("no-op dispatch:", result["noop_dispatch"], flush=True)
        if not a.skip_libero:
            from mapvla.eval.runner import suite_init_states

            suite_init_states("libero_10")  # the lead's one-time suite lookup, paid here, not by the first backend
            result["libero_slice"] = {
                "what": f"{a.episodes} episodes of the committed tiny policy (base), libero_10 tasks 5 and 6, "
                f"max {a.max_steps} policy steps, 64 px renders; a local Ray is started within the ray run",
                **{b: libero_slice(b, a.workers, a.episodes, a.max_steps, tmp) for b in ("process", "ray")},
            }
            s = result["libero_slice"]
            s["same_outcomes"] = s["process"]["outcomes"] == s["ray"]["outcomes"]
            s["ray_minus_process_s_per_episode"] = round(
                s["ray"]["wall_s_per_episode"] - s["process"]["wall_s_per_episode"], 2
            )
            print("libero slice:", {k: v for k, v in s.items() if k not in ("process", "ray")}, flush=True)
    result["load_average_after"] = [round(x, 2) for x in os.getloadavg()]
    write_json(a.out, result)
    print(f"wrote {a.out}")
    return result


if __name__ == "__main__":
    main()
