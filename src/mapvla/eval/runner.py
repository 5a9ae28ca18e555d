"""Parallel, resumable evaluation of policy variants on a benchmark suite.

Every episode is one unit ``(variant, task, seed, trial)``; trial ``i`` starts from the suite's evaluation
init state ``i``. Units are grouped into small packages of one task (so a worker builds each simulator
once) and handed to worker processes as they free up. Each finished episode is appended to
``episodes.jsonl`` at once; a re-run skips the units already there, so a killed evaluation resumes where it
stopped.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import queue as queue_mod
import time
import traceback
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm


@dataclass(frozen=True)
class Variant:
    """One evaluated configuration: a policy, optionally a memory library, a mode and a perturbation."""

    name: str
    policy: str
    mode: str = "base"
    library: str | None = None
    perturbation: str = "none"
    temperature: float = 1.0


@dataclass(frozen=True)
class Protocol:
    suite: str = "libero_10"
    tasks: tuple[int, ...] = tuple(range(10))
    trials: int = 10  # trials per task and seed: init states 0..trials-1
    seeds: tuple[int, ...] = (7, 8, 9)
    replan: int = 5
    max_steps: int | None = None  # None: the suite's limit (520 for libero_10)
    image_size: int = 128
    num_wait_steps: int = 10

    def describe(self) -> str:
        return (
            f"{self.suite}, tasks {list(self.tasks)}, {self.trials} trials per task and seed (init states "
            f"0..{self.trials - 1}), seeds {list(self.seeds)}, replan every {self.replan} steps, "
            f"max steps {self.max_steps or 'suite default'}, {self.num_wait_steps} wait steps, "
            f"{self.image_size}px renders"
        )


@dataclass(frozen=True)
class Unit:
    variant: str
    task: int
    seed: int
    trial: int

    @property
    def key(self) -> str:
        return f"{self.variant}|{self.task}|{self.seed}|{self.trial}"


def read_episodes(path: str | os.PathLike) -> list[dict]:
    """The episodes recorded so far (a torn last line from a kill is ignored)."""
    p = Path(path)
    if not p.exists():
        return []
    out = []
    for line in p.read_text(encoding="utf-8").splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def plan_units(variants: Sequence[Variant], protocol: Protocol) -> list[Unit]:
    return [
        Unit(v.name, t, s, i)
        for v in variants
        for t in protocol.tasks
        for s in protocol.seeds
        for i in range(protocol.trials)
    ]


def _packages(units: list[Unit], size: int) -> list[list[Unit]]:
    by: dict[tuple, list[Unit]] = {}
    for u in units:
        by.setdefault((u.task, u.variant, u.seed), []).append(u)
    pk = []
    for key in sorted(by):
        us = by[key]
        pk += [us[i : i + size] for i in range(0, len(us), size)]
    # interleave tasks so that all workers stay busy until the end, while each package keeps one task
    pk.sort(key=lambda p: (p[0].trial, p[0].task))
    return pk


def evaluate(
    variants: Sequence[Variant],
    protocol: Protocol,
    out_dir: str | os.PathLike,
    workers: int = 2,
    package_size: int = 5,
    progress: bool = True,
) -> list[dict]:
    """Run every unit not yet in ``out_dir/episodes.jsonl``; return all recorded episodes."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = [v.name for v in variants]
    if len(set(names)) != len(names):
        raise ValueError(f"variant names must be unique: {names}")
    for v in variants:
        if not Path(v.policy).exists():
            raise FileNotFoundError(f"variant {v.name!r}: policy checkpoint {v.policy} does not exist")
        if v.library is not None and not Path(v.library).exists():
            raise FileNotFoundError(f"variant {v.name!r}: memory library {v.library} does not exist")
    path = out / "episodes.jsonl"
    done = {Unit(e["variant"], e["task"], e["seed"], e["trial"]).key for e in read_episodes(path) if "variant" in e}
    todo = [u for u in plan_units(variants, protocol) if u.key not in done]
    (out / "protocol.json").write_text(
        json.dumps({"protocol": asdict(protocol), "variants": [asdict(v) for v in variants]}, indent=2),
        encoding="utf-8",
    )
    if todo:
        _run(todo, {v.name: v for v in variants}, protocol, path, workers, package_size, progress)
    return read_episodes(path)


def _run(todo, variants, protocol, path, workers, package_size, progress) -> None:
    packages = _packages(todo, package_size)
    bar = tqdm(total=len(todo), desc="evaluate", disable=not progress, dynamic_ncols=True)
    with open(path, "a", encoding="utf-8") as f:
        if workers <= 1:
            import torch

            threads = torch.get_num_threads()
            torch.set_num_threads(1)  # as in the workers: one thread per simulator, no spin-waiting on a busy CPU
            state: dict = {}
            for pk in packages:
                for rec in _run_package(pk, variants, protocol, state):
                    _write(f, rec, bar)
            _close_state(state)
            torch.set_num_threads(threads)
        else:
            ctx = mp.get_context("spawn")
            tasks_q, results_q = ctx.Queue(), ctx.Queue()
            for pk in packages:
                tasks_q.put(pk)
            procs = []
            for _ in range(min(workers, len(packages))):
                tasks_q.put(None)
                p = ctx.Process(target=_worker, args=(tasks_q, results_q, variants, protocol), daemon=True)
                p.start()
                procs.append(p)
            remaining = len(todo)
            try:
                while remaining > 0:
                    try:
                        rec = results_q.get(timeout=5.0)
                    except queue_mod.Empty:
                        if not any(p.is_alive() for p in procs):
                            raise RuntimeError("all evaluation workers died; see their output above") from None
                        continue
                    if rec.get("worker_error"):
                        raise RuntimeError(f"evaluation worker failed:\n{rec['worker_error']}")
                    _write(f, rec, bar)
                    remaining -= 1
            finally:
                for p in procs:
                    if p.is_alive():
                        p.terminate()
                    p.join(timeout=10)
    bar.close()


def _write(f, rec: dict, bar) -> None:
    f.write(json.dumps(rec) + "\n")
    f.flush()
    bar.update(1)
    if "success" in rec:
        bar.set_postfix(last=f"{rec['variant']} t{rec['task']} {'ok' if rec['success'] else 'fail'}")


def _worker(tasks_q, results_q, variants, protocol) -> None:
    os.environ.setdefault("LP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    state: dict = {}
    try:
        while True:
            pk = tasks_q.get()
            if pk is None:
                break
            for rec in _run_package(pk, variants, protocol, state):
                results_q.put(rec)
    except Exception:
        results_q.put({"worker_error": traceback.format_exc()})
    finally:
        _close_state(state)


def _close_state(state: dict) -> None:
    env = state.get("env")
    if env is not None:
        env.close()


def _run_package(pk: list[Unit], variants: dict, protocol: Protocol, state: dict) -> Iterable[dict]:
    """Run a package of units of one (task, variant, seed). ``state`` caches the env and loaded models."""
    from mapvla.envs.libero.env import LiberoConfig, LiberoEnv
    from mapvla.envs.perturbations import get_perturbation
    from mapvla.eval.rollout import run_episode
    from mapvla.offline.library import MemoryLibrary
    from mapvla.online.augmented import AugmentConfig, MemoryAugmentedPolicy
    from mapvla.policies import load_policy

    task = pk[0].task
    var: Variant = variants[pk[0].variant]
    if state.get("task") != task:
        _close_state(state)
        cfg = LiberoConfig(
            suite=protocol.suite,
            task_id=task,
            image_size=protocol.image_size,
            max_steps=protocol.max_steps,
            num_wait_steps=protocol.num_wait_steps,
        )
        state["env"] = LiberoEnv(cfg)
        state["task"] = task
    env = state["env"]
    env.perturbation = get_perturbation(var.perturbation)
    models = state.setdefault("models", {})
    if var.policy not in models:
        models[var.policy] = load_policy(var.policy, device="cpu")
    policy = models[var.policy]
    libs = state.setdefault("libraries", {})
    library = None
    if var.library is not None:
        if var.library not in libs:
            libs[var.library] = MemoryLibrary.load(var.library, fingerprint=policy.fingerprint())
        library = libs[var.library]
    agent = MemoryAugmentedPolicy(policy, library, AugmentConfig(mode=var.mode, temperature=var.temperature))
    task_key = task if library is not None else None
    for u in pk:
        res = run_episode(
            env,
            agent,
            task=task_key,
            init_state=u.trial,
            seed=u.seed,
            replan=protocol.replan,
            max_steps=protocol.max_steps,
        )
        rec = {"variant": u.variant, "task": u.task, "seed": u.seed, "trial": u.trial, "time": time.time()}
        rec.update(res.to_dict())
        yield rec


# ------------------------------------------------------------------------------------------- summaries


@dataclass
class Cell:
    """Success of one variant on one task: mean over all trials, per-seed rates and their spread."""

    trials: int
    successes: int
    per_seed: dict[int, float] = field(default_factory=dict)
    partial: float = 0.0

    @property
    def mean(self) -> float:
        return self.successes / self.trials if self.trials else float("nan")

    @property
    def std(self) -> float:
        """Standard deviation across seeds of the per-seed success rates (population std, as numpy's default)."""
        vals = list(self.per_seed.values())
        return float(np.std(vals)) if len(vals) > 1 else 0.0


def summarize(episodes: list[dict]) -> dict[str, dict[int, Cell]]:
    acc: dict[str, dict[int, dict]] = {}
    for e in episodes:
        if "variant" not in e:
            continue
        d = acc.setdefault(e["variant"], {}).setdefault(e["task"], {"n": 0, "s": 0, "p": 0, "seeds": {}})
        d["n"] += 1
        d["s"] += int(bool(e["success"]))
        d["p"] += int(bool(e.get("partial")))
        sd = d["seeds"].setdefault(e["seed"], [0, 0])
        sd[0] += 1
        sd[1] += int(bool(e["success"]))
    out: dict[str, dict[int, Cell]] = {}
    for v, tasks in acc.items():
        out[v] = {}
        for t, d in sorted(tasks.items()):
            out[v][t] = Cell(
                trials=d["n"],
                successes=d["s"],
                per_seed={s: c[1] / c[0] for s, c in sorted(d["seeds"].items())},
                partial=d["p"] / d["n"],
            )
    return out


def variant_mean(cells: dict[int, Cell]) -> tuple[float, float, dict[int, float]]:
    """Mean success over tasks, std across seeds of the per-seed task-averaged success, per-seed means."""
    seeds = sorted({s for c in cells.values() for s in c.per_seed})
    per_seed = {s: float(np.mean([c.per_seed[s] for c in cells.values() if s in c.per_seed])) for s in seeds}
    mean = float(np.mean([c.mean for c in cells.values()])) if cells else float("nan")
    std = float(np.std(list(per_seed.values()))) if len(per_seed) > 1 else 0.0
    return mean, std, per_seed
