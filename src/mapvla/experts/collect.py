"""Collect successful scripted-expert demonstrations of LIBERO tasks into a LeRobot v3.0 dataset.

    python -m mapvla.experts.collect --tasks 0 1 --demos-per-task 40 --seed 0 --image-size 128 \
        --workers 2 --out DIR [--backend ray [--ray-address ADDRESS]]

Each attempt starts from a fresh object placement drawn by LIBERO's own reset with a seed derived from
``(seed, task, attempt)`` (:func:`attempt_seed`), never from the suite's evaluation init states. The expert
runs without rendering while the flattened simulator state of every kept step is recorded (no-op steps
dropped); only a successful episode is then rendered, by restoring each recorded state, and encoded.

Resumable: every finished attempt is written at once under ``DIR/mapvla/staging/`` (successful episodes as a
folder of safetensors + JSON + one mp4 per camera, written to a temporary name and renamed; every attempt as
a line of ``attempts.jsonl``). A re-run with the same settings skips what is there and carries on; the dataset
is then (re)assembled from the staged episodes. A simulator error is recorded as a failed attempt with its
message; attempts per task are capped, and a task whose first ``give_up_after`` attempts all fail is
abandoned.

The attempts run on :mod:`mapvla.jobs` (backends ``inline``, ``process``, ``ray``; each worker keeps its task's
simulator between attempts). An attempt whose worker dies (a hard simulator crash, a killed process) is run
again up to ``retries`` times, then recorded as a failed attempt with the reason, and collection goes on.
On a cluster, workers write the staged episodes themselves: ``out`` must be on a disk every node shares.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import importlib
import importlib.util
import json
import os
import shutil
import sys
import time
import traceback
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from mapvla.data.episode import Episode
from mapvla.data.lerobot import (
    DatasetWriter,
    VideoConfig,
    dataset_checksum,
    decode_video,
    encode_video,
    psnr,
)
from mapvla.envs.base import CAMERAS
from mapvla.shared.errors import InputError
from mapvla.shared.io import write_json
from mapvla.shared.provenance import code_version, machine_description, software_versions

STAGING = "mapvla/staging"
MANIFEST = "mapvla/manifest.json"
ATTEMPTS_JSON = "mapvla/attempts.json"
FPS = 20
SEED_RULE = (
    "env seed = SeedSequence([seed, task, attempt]).generate_state(1)[0] & 0x7fffffff; "
    "expert rng = default_rng([seed, task, attempt, 1]); evaluation init states are never used"
)
#: Settings that change what an attempt produces: a staging folder is only resumed with the same values.
INVARIANTS = (
    "suite",
    "seed",
    "image_size",
    "cameras",
    "max_steps",
    "keep_failed",
    "sim_states",
    "video",
    "action_noise",
)


class CollectError(InputError, RuntimeError):
    """A collection that cannot start or resume as asked."""


@dataclass(frozen=True)
class CollectConfig:
    out: str
    tasks: tuple[int, ...]
    demos_per_task: int = 40
    seed: int = 0
    suite: str = "libero_10"
    image_size: int = 128
    cameras: tuple[str, ...] = CAMERAS
    workers: int = 2  # parallel workers; 0: run in this process (backend "inline")
    max_attempts: int | None = None  # per task; None: 2 * demos_per_task + 10
    give_up_after: int = 20  # abandon a task whose first this-many attempts all failed
    max_steps: int | None = None  # expert step cap (None: the suite's limit)
    action_noise: float = 0.2  # std of the executed-action perturbation (ActionNoise); 0: clean executions
    keep_failed: bool = False  # also keep unsuccessful episodes (debugging, tests)
    sim_states: bool = True  # save per-frame simulator states in mapvla/episodes/
    video: VideoConfig = VideoConfig()
    task_backend: str = "mapvla.experts.collect:LiberoBackend"  # module:Class running one task (tests swap it)
    backend: str = "process"  # where the workers run: "inline", "process" or "ray" (see mapvla.jobs)
    ray_address: str | None = None  # backend "ray": None starts a local Ray for the run; else a cluster address
    retries: int = 2  # extra runs of an attempt whose worker died, before it is recorded as failed
    progress: bool = True
    command: str | None = None

    def attempt_cap(self) -> int:
        return self.max_attempts if self.max_attempts is not None else 2 * self.demos_per_task + 10

    def invariants(self) -> dict:
        d = asdict(self)
        return {k: (list(d[k]) if isinstance(d[k], tuple) else d[k]) for k in INVARIANTS}


def attempt_seed(seed: int, task: int, attempt: int) -> int:
    """The environment seed of attempt ``attempt`` of ``task`` (deterministic, distinct, < 2**31)."""
    return int(np.random.SeedSequence([int(seed), int(task), int(attempt)]).generate_state(1)[0] & 0x7FFFFFFF)


def expert_rng(seed: int, task: int, attempt: int) -> np.random.Generator:
    """The random generator that varies the expert's motion in that attempt."""
    return np.random.default_rng([int(seed), int(task), int(attempt), 1])


# ------------------------------------------------------------------------------------------------ backend
class LiberoBackend:
    """One LIBERO task and its scripted expert, built once per worker process and task."""

    def __init__(self, suite: str, task_id: int, image_size: int, cameras: Sequence[str], max_steps: int | None):
        from mapvla.envs.libero.env import LiberoConfig, LiberoEnv
        from mapvla.experts.registry import get_expert

        self.expert = get_expert(suite, task_id)  # fails fast (KeyError) when the task has no expert
        self.env = LiberoEnv(LiberoConfig(suite=suite, task_id=task_id, image_size=image_size, cameras=tuple(cameras)))
        self.instruction = self.env.instruction
        self.max_steps = max_steps

    @property
    def expert_name(self) -> str:
        return type(self.expert).__name__

    def run(self, env_seed: int, rng: np.random.Generator, action_noise: float = 0.0):
        """One expert episode from the placement of ``env_seed`` (an ``ExpertEpisode`` with sim states);
        ``action_noise`` perturbs the executed actions (see :class:`~mapvla.experts.record.ActionNoise`)."""
        from mapvla.experts.record import ActionNoise, run_expert

        return run_expert(
            self.env,
            self.expert,
            rng,
            seed=env_seed,
            max_steps=self.max_steps,
            record=True,
            noise=ActionNoise(std=action_noise),
        )

    def render(self, sim_states: Sequence[np.ndarray]) -> dict[str, np.ndarray]:
        """Camera images at each recorded state (restored, then rendered); camera -> (T, H, W, 3) uint8."""
        frames: dict[str, list[np.ndarray]] = {}
        for s in sim_states:
            self.env.set_sim_state(s)
            for cam, img in self.env.render().items():
                frames.setdefault(cam, []).append(img)
        return {c: np.stack(v) for c, v in frames.items()}

    def live_frame(self) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """The current simulator state and its live render, to check re-rendering against. (``forward()``
        first: MuJoCo's step leaves body poses one substep behind ``qpos``; restoring a state runs it too.)"""
        state = self.env.get_sim_state()
        self.env.sim.forward()
        return state, self.env.render()

    def close(self) -> None:
        self.env.close()


def _load_backend_class(spec: str):
    module, _, name = spec.partition(":")
    if not name:
        raise CollectError(f"backend {spec!r} must be 'module:Class'")
    return getattr(importlib.import_module(module), name)


# ------------------------------------------------------------------------------------------------ worker
@dataclass(frozen=True)
class CollectUnit:
    """One attempt, as a :mod:`mapvla.jobs` unit: the job description a worker runs."""

    job: dict

    @property
    def key(self) -> str:
        return f"{self.job['task']}|{self.job['attempt']}"

    @property
    def group(self) -> int:
        return self.job["task"]  # attempts of one task share a worker's simulator


@dataclass(frozen=True)
class CollectJob:
    """Collection as a :class:`mapvla.jobs.Job` (what a unit does is all in the unit's job description)."""

    max_backends: int = 1  # task environments kept alive per worker (each holds ~1-3 GB)

    def open(self) -> CollectWorker:
        return CollectWorker(self.max_backends)

    def error_record(self, unit: CollectUnit, message: str) -> dict:
        job = unit.job
        return {
            "task": job["task"],
            "attempt": job["attempt"],
            "seed": job["env_seed"],
            "success": False,
            "steps": 0,
            "frames": 0,
            "staged": False,
            "error": message,
        }

    def record_key(self, record) -> str | None:
        return f"{record['task']}|{record['attempt']}" if "attempt" in record else None


class CollectWorker:
    """A worker's task backends (simulator + expert), the least recently used closed first."""

    def __init__(self, max_backends: int = 1):
        if os.environ.get("CUDA_VISIBLE_DEVICES") == "" and "MUJOCO_EGL_DEVICE_ID" not in os.environ:
            # robosuite picks its EGL device from CUDA_VISIBLE_DEVICES and fails on an empty value; the workers
            # use no CUDA, so let it try every EGL device instead
            del os.environ["CUDA_VISIBLE_DEVICES"]
        self.max_backends = max_backends
        self.backends: OrderedDict[tuple, object] = OrderedDict()

    def backend(self, job: dict):
        key = (
            job["task_backend"],
            job["suite"],
            job["task"],
            job["image_size"],
            tuple(job["cameras"]),
            job["max_steps"],
        )
        if key in self.backends:
            self.backends.move_to_end(key)
            return self.backends[key]
        cls = _load_backend_class(job["task_backend"])
        backend = cls(job["suite"], job["task"], job["image_size"], job["cameras"], job["max_steps"])
        self.backends[key] = backend
        while len(self.backends) > self.max_backends:
            _, old = self.backends.popitem(last=False)
            _close_quietly(old)
        return backend

    def drop(self, job: dict) -> None:
        """Close the task's backend (its simulator may be in a bad state); the next attempt builds it again."""
        for key in [k for k in self.backends if k[2] == job["task"]]:
            _close_quietly(self.backends.pop(key))

    def run(self, unit: CollectUnit) -> dict:
        return run_attempt(self, unit.job)

    def close(self) -> None:
        for b in self.backends.values():
            _close_quietly(b)
        self.backends.clear()


def _close_quietly(backend) -> None:
    with contextlib.suppress(Exception):  # teardown of GL contexts is noisy
        backend.close()


def run_attempt(worker: CollectWorker, job: dict) -> dict:
    """Run one attempt (in a worker); stage the episode if it is kept. Returns the attempt record."""
    t0, c0 = time.time(), time.process_time()
    rec = {
        "task": job["task"],
        "attempt": job["attempt"],
        "seed": job["env_seed"],
        "success": False,
        "steps": 0,
        "frames": 0,
        "error": None,
        "staged": False,
        "pid": os.getpid(),
    }
    try:
        backend = worker.backend(job)
    except Exception as e:  # noqa: BLE001 - a task that cannot be built is recorded, not raised
        rec.update(error=f"building the task failed: {type(e).__name__}: {e}", fatal=True)
        rec["seconds"] = round(time.time() - t0, 3)
        return rec
    try:
        rng = expert_rng(job["seed"], job["task"], job["attempt"])
        if job.get("action_noise"):
            ep = backend.run(job["env_seed"], rng, action_noise=job["action_noise"])
        else:
            ep = backend.run(job["env_seed"], rng)
    except Exception as e:  # noqa: BLE001 - a crash mid-episode is a failed attempt
        rec["error"] = f"{type(e).__name__}: {e}"
        rec["traceback"] = traceback.format_exc(limit=6)[-2000:]
        rec["seconds"] = round(time.time() - t0, 3)
        worker.drop(job)  # rebuild the simulator after a crash
        return rec
    t_run = time.time() - t0
    rec.update(success=bool(ep.success), steps=int(ep.steps), frames=int(len(ep.actions)), error=ep.error)
    rec["run_seconds"] = round(t_run, 3)
    if ep.error is not None:
        worker.drop(job)
    if (ep.success or job["keep_failed"]) and len(ep.actions) > 0 and ep.error is None:
        try:
            timing = _stage_episode(job, backend, ep)
            rec.update(timing)
            rec["staged"] = True
        except Exception as e:  # noqa: BLE001 - rendering or writing failed: record it, keep going
            rec["error"] = f"staging failed: {type(e).__name__}: {e}"
            rec["success"] = False
            worker.drop(job)
    rec["seconds"] = round(time.time() - t0, 3)
    rec["cpu_seconds"] = round(time.process_time() - c0, 3)
    return rec


def _stage_episode(job: dict, backend, ep) -> dict:
    from safetensors.numpy import save_file

    final = Path(job["staging"]) / f"task-{job['task']:02d}" / f"attempt-{job['attempt']:05d}"
    tmp = final.parent / f".tmp-{final.name}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    t0, c0 = time.time(), time.process_time()
    probe = backend.live_frame() if hasattr(backend, "live_frame") else None
    images = backend.render(ep.sim_states)
    rerender_diff = None
    if probe is not None:  # the final state, rendered live and again after restoring: must be identical
        again = backend.render([probe[0]])
        rerender_diff = max(int(np.abs(again[c][0].astype(int) - probe[1][c].astype(int)).max()) for c in again)
    t_render, c_render = time.time() - t0, time.process_time() - c0
    video = VideoConfig(**job["video"])
    quality = {}
    t0 = time.time()
    for cam in job["cameras"]:
        path = tmp / f"{cam}.mp4"
        encode_video(images[cam], path, FPS, video)
        quality[cam] = round(psnr(decode_video(path, fps=FPS), images[cam]), 3)
    t_encode = time.time() - t0
    arrays = {
        "states": ep.states,
        "actions": ep.actions,
        "stages": ep.stages,
        "eef_pos": ep.eef_pos,
        "eef_quat": ep.eef_quat,
        "gripper_qpos": ep.gripper_qpos,
    }
    if job["sim_states"]:
        arrays["sim_states"] = np.stack(ep.sim_states).astype(np.float64)
        if ep.goal_progress:
            arrays["goal_progress"] = np.asarray(ep.goal_progress, dtype=np.uint8)
    save_file({k: np.ascontiguousarray(v) for k, v in arrays.items()}, str(tmp / "arrays.safetensors"))
    info = {
        "task": job["task"],
        "attempt": job["attempt"],
        "suite": job["suite"],
        "seed": job["env_seed"],
        "instruction": backend.instruction,
        "expert": getattr(backend, "expert_name", type(backend).__name__),
        "stage_names": list(ep.stage_names),
        "success": bool(ep.success),
        "steps": int(ep.steps),
        "frames": int(len(ep.actions)),
        "image_size": job["image_size"],
        "cameras": list(job["cameras"]),
        "psnr_db": quality,
        "rerender_max_abs_diff": rerender_diff,
        "render_seconds": round(t_render, 3),
        "render_cpu_seconds": round(c_render, 3),
        "encode_seconds": round(t_encode, 3),
    }
    with open(tmp / "episode.json", "w", encoding="utf-8") as f:
        json.dump(info, f, indent=2)
    if final.exists():  # a stale copy from an interrupted run: this one replaces it
        shutil.rmtree(final)
    os.rename(tmp, final)
    return {
        "render_seconds": info["render_seconds"],
        "render_cpu_seconds": info["render_cpu_seconds"],
        "encode_seconds": info["encode_seconds"],
        "psnr_db": quality,
        "rerender_max_abs_diff": rerender_diff,
    }


# ------------------------------------------------------------------------------------------------ staging
@dataclass
class _TaskState:
    task: int
    target: int
    cap: int
    staged: dict[int, dict] = field(default_factory=dict)  # attempt -> episode.json of staged episodes
    records: dict[int, dict] = field(default_factory=dict)  # attempt -> attempt record (all attempts)
    inflight: set[int] = field(default_factory=set)
    abandoned: str | None = None
    crashes: dict[int, int] = field(default_factory=dict)

    @property
    def kept(self) -> int:
        return len(self.staged)

    def done(self) -> bool:
        return self.abandoned is not None or self.kept >= self.target

    def next_attempt(self) -> int | None:
        if self.done() or self.kept + len(self.inflight) >= self.target:
            return None
        a = 0
        while a in self.records or a in self.staged or a in self.inflight:
            a += 1
        return a if a < self.cap else None


def _read_staging(staging: Path, config: CollectConfig) -> dict:
    """Staging settings; checks (or records) that this run's settings match those it was started with."""
    cfg_path = staging / "config.json"
    now = config.invariants()
    if cfg_path.exists():
        saved = json.loads(cfg_path.read_text())
        diff = {k: (saved["invariants"].get(k), now[k]) for k in now if saved["invariants"].get(k) != now[k]}
        if diff:
            lines = ", ".join(f"{k}: staged {a!r} vs now {b!r}" for k, (a, b) in diff.items())
            raise CollectError(
                f"{staging}: was collected with other settings ({lines}); use the same settings to resume, "
                f"or another --out"
            )
    else:
        saved = {"invariants": now, "targets": {}}
    for t in config.tasks:
        saved["targets"][str(t)] = config.demos_per_task
    write_json(cfg_path, saved)
    return saved


def _scan_staged(staging: Path) -> dict[int, dict[int, dict]]:
    out: dict[int, dict[int, dict]] = {}
    for task_dir in sorted(staging.glob("task-*")):
        for ep_dir in sorted(task_dir.glob("attempt-*")):
            info_path = ep_dir / "episode.json"
            if not info_path.exists():
                continue
            info = json.loads(info_path.read_text())
            info["dir"] = str(ep_dir)
            out.setdefault(int(info["task"]), {})[int(info["attempt"])] = info
    return out


def _read_attempts(staging: Path) -> list[dict]:
    path = staging / "attempts.jsonl"
    if not path.exists():
        return []
    recs = []
    with open(path, encoding="utf-8") as f:
        for line in f:
            line = line.strip()
            if line:
                try:
                    recs.append(json.loads(line))
                except json.JSONDecodeError:
                    continue  # a line cut by an interruption
    return recs


# ------------------------------------------------------------------------------------------------- main loop
def collect(config: CollectConfig) -> dict:
    """Collect (or resume) and assemble the dataset in ``config.out``; returns the manifest."""
    if config.demos_per_task < 0:
        raise CollectError(f"demos_per_task must be >= 0, got {config.demos_per_task}")
    if not config.tasks:
        raise CollectError("no tasks given")
    from mapvla.jobs import BACKENDS

    if config.backend not in BACKENDS:
        raise CollectError(f"backend: {config.backend!r} is unknown; allowed: {', '.join(BACKENDS)}")
    if config.retries < 0:
        raise CollectError(f"retries: {config.retries}; must be >= 0")
    if config.backend == "ray" and importlib.util.find_spec("ray") is None:
        raise CollectError("backend 'ray' needs Ray, which is not installed: pip install 'mapvla[ray]'")
    if config.ray_address is not None and config.backend != "ray":
        raise CollectError(f"ray_address {config.ray_address!r} needs backend 'ray' (backend is {config.backend!r})")
    t_start = time.time()
    # read before any work: the run's code is what was imported now, not what the checkout holds hours later
    provenance = {"code_version": code_version(), "software": software_versions()}
    out = Path(config.out)
    staging = out / STAGING
    saved = _read_staging(staging, config)
    for leftover in staging.glob("task-*/.tmp-*"):  # episodes cut off while being written
        shutil.rmtree(leftover, ignore_errors=True)
    staged = _scan_staged(staging)
    records = _read_attempts(staging)
    states: dict[int, _TaskState] = {}
    for t in config.tasks:
        st = _TaskState(task=t, target=config.demos_per_task, cap=config.attempt_cap())
        st.staged = dict(staged.get(t, {}))
        for r in records:
            if r["task"] == t:
                st.records[int(r["attempt"])] = r
        for a in st.staged:  # staged but its record was lost to an interruption
            lost = {"task": t, "attempt": a, "seed": st.staged[a]["seed"], "success": st.staged[a]["success"]}
            st.records.setdefault(a, {**lost, "staged": True, "recovered": True})
        no_success = st.kept == 0 and not any(r.get("success") for r in st.records.values())
        if no_success and len(st.records) >= config.give_up_after:
            st.abandoned = f"no success in the first {len(st.records)} attempts"
        states[t] = st
    # an attempt whose staged folder is missing but which succeeded must run again (its data is gone)
    for st in states.values():
        for a in [a for a, r in st.records.items() if r.get("staged") and a not in st.staged]:
            del st.records[a]

    new_records = _run_jobs(config, states, staging)
    manifest = assemble(
        out,
        config=config,
        saved=saved,
        new_records=new_records,
        wall_seconds=time.time() - t_start,
        provenance=provenance,
    )
    return manifest


def _job(config: CollectConfig, task: int, attempt: int, staging: Path) -> dict:
    return {
        "task": task,
        "attempt": attempt,
        "seed": config.seed,
        "env_seed": attempt_seed(config.seed, task, attempt),
        "suite": config.suite,
        "image_size": config.image_size,
        "cameras": list(config.cameras),
        "max_steps": config.max_steps,
        "action_noise": config.action_noise,
        "keep_failed": config.keep_failed,
        "sim_states": config.sim_states,
        "video": asdict(config.video),
        "task_backend": config.task_backend,
        "staging": str(staging),
    }


class _AttemptSource:
    """The next attempt for a free worker (a :class:`mapvla.jobs.UnitSource`): of the task it worked on last
    if that task still needs attempts, else of the first task no other worker is on, else of any task."""

    def __init__(self, config: CollectConfig, states: dict[int, _TaskState], staging: Path):
        self.config, self.states, self.staging = config, states, staging

    def next(self, prefer, held) -> CollectUnit | None:
        tasks = self.config.tasks
        order = ([prefer] if prefer in tasks else []) + [t for t in tasks if t not in held and t != prefer]
        order += [t for t in tasks if t in held and t != prefer]
        for t in order:
            st = self.states[t]
            a = st.next_attempt()
            if a is not None:
                st.inflight.add(a)
                return CollectUnit(_job(self.config, t, a, self.staging))
        return None


def _run_jobs(config: CollectConfig, states: dict[int, _TaskState], staging: Path) -> list[dict]:
    from tqdm import tqdm

    from mapvla.jobs import Runner

    total = sum(st.target for st in states.values())
    bar = tqdm(
        total=total,
        initial=min(total, sum(min(st.kept, st.target) for st in states.values())),
        desc=f"collecting {config.suite} tasks {list(config.tasks)}",
        unit="demo",
        disable=not config.progress,
        dynamic_ncols=True,
    )
    new_records: list[dict] = []
    counts = {"attempts": 0, "failed": 0}

    def handle(rec: dict) -> None:  # in the lead, after the runner appended the record to attempts.jsonl
        st = states[rec["task"]]
        st.inflight.discard(rec["attempt"])
        st.records[rec["attempt"]] = rec
        new_records.append(rec)
        counts["attempts"] += 1
        if rec.get("staged"):
            ep_dir = staging / f"task-{rec['task']:02d}" / f"attempt-{rec['attempt']:05d}"
            info = json.loads((ep_dir / "episode.json").read_text())
            info["dir"] = str(ep_dir)
            st.staged[rec["attempt"]] = info
            if st.kept <= st.target:
                bar.update(1)
        else:
            counts["failed"] += 1
        if rec.get("fatal"):
            st.abandoned = rec["error"]
            bar.write(f"task {st.task}: abandoned: {rec['error']}")
        elif (
            st.kept == 0
            and len(st.records) >= config.give_up_after
            and st.abandoned is None
            and not any(r.get("success") for r in st.records.values())
        ):
            st.abandoned = f"no success in the first {len(st.records)} attempts"
            bar.write(f"task {st.task}: abandoned: {st.abandoned}")
        if rec.get("error") and not rec.get("fatal"):
            bar.write(f"task {rec['task']} attempt {rec['attempt']}: {rec['error'][:200]}")
        bar.set_postfix(attempts=counts["attempts"], failed=counts["failed"])

    backend = "inline" if config.workers <= 0 else config.backend
    runner = Runner(
        CollectJob(),
        backend=backend,
        workers=max(1, config.workers),
        retries=config.retries,
        ray_address=config.ray_address,
        progress=False,  # the bar above counts kept demonstrations, not attempts
    )
    try:
        runner.run(
            _AttemptSource(config, states, staging), staging / "attempts.jsonl", on_record=handle, sort_keys=True
        )
    finally:
        bar.close()
    return new_records


# ------------------------------------------------------------------------------------------------ assembly
def _selected(staging: Path, targets: dict[str, int]) -> list[dict]:
    staged = _scan_staged(staging)
    out = []
    for t in sorted(int(k) for k in targets):
        eps = [staged[t][a] for a in sorted(staged.get(t, {}))]
        out.extend(eps[: int(targets[str(t)])])
    return out


def assemble(
    out: str | os.PathLike,
    *,
    config: CollectConfig | None = None,
    saved: dict | None = None,
    new_records: Sequence[dict] = (),
    wall_seconds: float = 0.0,
    provenance: dict | None = None,
) -> dict:
    """(Re)build the dataset in ``out`` from its staged episodes, and write the manifest and attempts table.

    Every task ever staged in ``out`` is included, with the first ``demos_per_task`` episodes (by attempt) of
    the latest run that asked for it, tasks in increasing id. ``provenance`` (``code_version``, ``software``) is
    what the run read when it started; without it (``--assemble-only``) they are read now.
    """
    from safetensors.numpy import load_file

    out = Path(out)
    staging = out / STAGING
    if saved is None:
        cfg_path = staging / "config.json"
        if not cfg_path.exists():
            raise CollectError(f"{out}: no collection staged there ({cfg_path} is missing)")
        saved = json.loads(cfg_path.read_text())
    inv = saved["invariants"]
    video = VideoConfig(**inv["video"])
    episodes = _selected(staging, saved["targets"])
    if not episodes:
        raise CollectError(f"{out}: no episodes were collected; see {staging / 'attempts.jsonl'}")
    t0 = time.time()
    description = {"collection": {"suite": inv["suite"], "seed": inv["seed"], "manifest": MANIFEST}}
    with DatasetWriter(out, cameras=inv["cameras"], video=video, overwrite=True, description=description) as w:
        for info in episodes:
            d = Path(info["dir"])
            arr = load_file(str(d / "arrays.safetensors"))
            meta = {
                "seed": info["seed"],
                "success": info["success"],
                "attempt": info["attempt"],
                "steps": info["steps"],
                "expert": info.get("expert"),
                "psnr_db": info.get("psnr_db"),
            }
            ep = Episode(
                instruction=info["instruction"],
                states=arr["states"],
                actions=arr["actions"],
                suite=info["suite"],
                task_id=int(info["task"]),
                eef_pos=arr["eef_pos"],
                eef_quat=arr["eef_quat"],
                gripper_qpos=arr["gripper_qpos"],
                stages=arr["stages"],
                stage_names=info["stage_names"],
                meta=meta,
            )
            extras = {k: arr[k] for k in ("sim_states", "goal_progress") if k in arr}
            w.add_episode(ep, videos={c: d / f"{c}.mp4" for c in inv["cameras"]}, extras=extras or None)
        summary = w.close()
    t_assemble = time.time() - t0

    records = _read_attempts(staging)
    by_key = {}
    for r in records:
        by_key[(r["task"], r["attempt"])] = r
    all_records = [by_key[k] for k in sorted(by_key)]
    write_json(out / ATTEMPTS_JSON, all_records)
    manifest = _manifest(
        out, saved, episodes, all_records, new_records, summary, config, wall_seconds, t_assemble, provenance
    )
    write_json(out / MANIFEST, manifest)
    return manifest


def _manifest(
    out, saved, episodes, records, new_records, summary, config, wall_seconds, t_assemble, provenance
) -> dict:
    inv = saved["invariants"]
    tasks = {}
    for t in sorted(int(k) for k in saved["targets"]):
        recs = [r for r in records if r["task"] == t]
        kept = [e for e in episodes if int(e["task"]) == t]
        succ = sum(1 for r in recs if r.get("success"))
        times = [r["seconds"] for r in recs if r.get("staged") and "seconds" in r]
        cpu = [r["cpu_seconds"] for r in recs if r.get("staged") and "cpu_seconds" in r]
        tasks[str(t)] = {
            "instruction": kept[0]["instruction"] if kept else None,
            "target": int(saved["targets"][str(t)]),
            "kept": len(kept),
            "attempts": len(recs),
            "successes": succ,
            "errors": sum(1 for r in recs if r.get("error")),
            "success_rate": round(succ / len(recs), 4) if recs else None,
            "mean_frames": round(float(np.mean([e["frames"] for e in kept])), 1) if kept else None,
            "seconds_per_kept_episode": round(float(np.mean(times)), 2) if times else None,
            "cpu_seconds_per_kept_episode": round(float(np.mean(cpu)), 2) if cpu else None,
        }
    staged_recs = [r for r in records if r.get("staged") and "seconds" in r]
    frames_rendered = sum(r.get("frames", 0) for r in staged_recs)
    render_s = sum(r.get("render_seconds", 0.0) for r in staged_recs)
    render_cpu = sum(r.get("render_cpu_seconds", 0.0) for r in staged_recs)
    worker_s = sum(r.get("seconds", 0.0) for r in records)
    worker_cpu = sum(r.get("cpu_seconds", 0.0) for r in records)
    n_ep, n_frames, nbytes = summary["episodes"], summary["frames"], summary["bytes"]
    prev = {}
    mpath = out / MANIFEST
    if mpath.exists():
        try:
            prev = json.loads(mpath.read_text())
        except json.JSONDecodeError:
            prev = {}
    run = {
        "command": (config.command if config and config.command else None) or " ".join(sys.argv),
        "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "code_version": provenance["code_version"] if provenance else code_version(),
        "machine": machine_description(),
        "software": provenance["software"] if provenance else software_versions(),
        "workers": config.workers if config else None,
        "tasks": list(config.tasks) if config else None,
        "new_attempts": len(new_records),
        "new_episodes": sum(1 for r in new_records if r.get("staged")),
        "wall_seconds": round(wall_seconds, 1),
    }
    runs = list(prev.get("runs", [])) + [run]
    return {
        "dataset": str(out),
        "suite": inv["suite"],
        "seed": inv["seed"],
        "settings": inv,
        "seed_rule": SEED_RULE,
        "command": run["command"],
        "code_version": run["code_version"],
        "date": run["date"],
        "machine": run["machine"],
        "software": run["software"],
        "tasks": tasks,
        "attempts": len(records),
        "attempt_success_rate": round(sum(1 for r in records if r.get("success")) / len(records), 4)
        if records
        else None,
        "timing": {
            "wall_seconds_this_run": round(wall_seconds, 1),
            "assemble_seconds": round(t_assemble, 1),
            "worker_seconds_all_attempts": round(worker_s, 1),
            "worker_seconds_per_kept_episode": round(worker_s / n_ep, 2) if n_ep else None,
            "worker_cpu_seconds_per_kept_episode": round(worker_cpu / n_ep, 2) if n_ep else None,
            "render_ms_per_frame_all_cameras": _per(1000 * render_s, frames_rendered),
            "render_cpu_ms_per_frame_all_cameras": _per(1000 * render_cpu, frames_rendered),
        },
        "size": {
            "episodes": n_ep,
            "frames": n_frames,
            "bytes": nbytes,
            "bytes_per_episode": round(nbytes / n_ep) if n_ep else None,
            "bytes_per_frame": round(nbytes / n_frames, 1) if n_frames else None,
        },
        "psnr_db": summary.get("psnr_db"),
        "rerender_check": _rerender_summary(episodes),
        "checksum_sha256": dataset_checksum(out),
        "runs": runs,
    }


def _per(total: float, n: int) -> float | None:
    return round(total / n, 1) if n else None


def _rerender_summary(episodes: list[dict]) -> dict:
    diffs = [e["rerender_max_abs_diff"] for e in episodes if e.get("rerender_max_abs_diff") is not None]
    return {
        "what": "final state of each episode rendered live (after forward) vs after restoring it",
        "episodes_checked": len(diffs),
        "max_abs_diff": max(diffs) if diffs else None,
    }


# ------------------------------------------------------------------------------------------------ CLI
if __name__ == "__main__":  # python -m mapvla.experts.collect ... is mapvla collect ...
    from mapvla.cli import main

    main(["collect", *sys.argv[1:]])
