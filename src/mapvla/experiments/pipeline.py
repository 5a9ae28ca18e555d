"""The whole pipeline, chained: collect -> train the base policy -> build the memory -> evaluate -> report.

Each step reuses what already exists in the work folder (or what the config points at: an existing
dataset, base checkpoint or memory library) and resumes what was interrupted. Presets:

- ``demo``: the committed ten-task base policy and memory library on the three libero_10 tasks where that base
  is weakest (3, 0, 7), base vs MAP-VLA, 10 trials per task, a small report (about 10 minutes on 2 cores,
  most of it simulation);
- ``default``: the experiments of the paper at the size this machine affords (the protocol is printed in
  every table of the report);
- ``full``: the paper's protocol (3 seeds x 50 trials per task) for every experiment.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from mapvla.eval.runner import Protocol, Variant, evaluate
from mapvla.offline.build import MemoryConfig
from mapvla.offline.tuning import TuneConfig
from mapvla.policies.pi0tiny.configuration import Pi0TinyConfig
from mapvla.policies.pi0tiny.training import TrainConfig
from mapvla.shared.errors import UserError

REPO = Path(__file__).resolve().parents[3]
# the ten-task generalist (16 demos per task, 2 held out; see docs/experiments.md) and its memory library
COMMITTED_POLICY = REPO / "artifacts" / "pi0tiny-libero10x16" / "checkpoint"
COMMITTED_LIBRARY = REPO / "artifacts" / "memory-libero10x16"
DEMO_TASKS = (3, 0, 7)
ABLATION_MODES = ("base", "universal", "task", "stage", "mapvla")
PERTURBATIONS = ("smudge", "defocus", "gray_table", "cold", "warm")


@dataclass(frozen=True)
class RunConfig:
    workdir: str = "runs/default"
    data: str | None = None  # an existing dataset folder; None: collect into <workdir>/data
    tasks: tuple[int, ...] = tuple(range(10))
    demos_per_task: int = 40
    collect_seed: int = 0
    image_size: int = 128
    workers: int = 2
    holdout_per_task: int = 4  # demos per task that no training and no prompt tuning sees (held-out losses)
    backend: str = "process"  # where evaluation and collection workers run: process, inline or ray
    ray_address: str | None = None  # backend ray: None starts a local Ray for the run; else a cluster address
    policy_checkpoint: str | None = None  # an existing base policy; None: train into <workdir>/policy
    library: str | None = None  # an existing memory library; None: build into <workdir>/memory
    policy: Pi0TinyConfig = field(default_factory=Pi0TinyConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    memory: MemoryConfig = field(default_factory=MemoryConfig)
    experiments: tuple[str, ...] = ("main", "perturbations", "fewshot")
    main_modes: tuple[str, ...] = ABLATION_MODES
    main: Protocol = field(default_factory=lambda: Protocol(trials=10, seeds=(7, 8, 9)))
    # extra variants run into the main folder on their own (smaller) protocol; they pair with the main run's
    # episodes on the same (task, init state, seed)
    ablation_modes: tuple[str, ...] = ()
    ablation: Protocol = field(default_factory=lambda: Protocol(trials=20, seeds=(7,)))
    perturbations: tuple[str, ...] = PERTURBATIONS
    perturbation_protocol: Protocol = field(default_factory=lambda: Protocol(trials=10, seeds=(7,)))
    fewshot: tuple[int, ...] = (10, 20)
    fewshot_protocol: Protocol = field(default_factory=lambda: Protocol(trials=10, seeds=(7,)))
    videos: int = 2  # diagnostic rollout videos (one success, one failure) per run; 0: none
    report: str | None = None  # report folder; None: <workdir>/report


#: The ten-task experiment at this machine's size: a generalist base on all ten tasks (held-out demos for
#: choosing its checkpoint and for logging the prompts' held-out loss), main table on openpi's protocol (50
#: init states, seed 7), the ablation on 20 init states, the perturbations on 5 and the few-shot base (10
#: demos per task) on 20. Prompts keep their last step: choosing each prompt's step on its few held-out frames
#: measured as noise (-4.4% in-sample, -0.3% cross-fitted; docs/policy.md).
DEFAULT_RUN = RunConfig(
    train=TrainConfig(steps=36000, warmup_steps=1000, eval_every=2000, select="heldout", checkpoint_every=1000),
    memory=MemoryConfig(tune=TuneConfig(select="last", eval_every=250)),
    main_modes=("base", "mapvla"),
    main=Protocol(trials=50, seeds=(7,)),
    ablation_modes=("universal", "task", "stage"),
    ablation=Protocol(trials=20, seeds=(7,)),
    perturbation_protocol=Protocol(trials=5, seeds=(7,)),
    fewshot=(10,),
    fewshot_protocol=Protocol(trials=20, seeds=(7,)),
)

PRESETS: dict[str, RunConfig] = {
    "default": DEFAULT_RUN,
    "full": RunConfig(
        workdir="runs/full",
        main=Protocol(trials=50, seeds=(7, 8, 9)),
        perturbation_protocol=Protocol(trials=50, seeds=(7, 8, 9)),
        fewshot_protocol=Protocol(trials=50, seeds=(7, 8, 9)),
    ),
    # the three tasks where the committed ten-task base is weakest (10%, 20%, 20% on init states 0-9, seed 7;
    # ties broken by task id; results/libero10x16), base vs MAP-VLA on those 30 pairs
    "demo": RunConfig(
        workdir="runs/demo",
        tasks=DEMO_TASKS,
        policy_checkpoint=str(COMMITTED_POLICY),
        library=str(COMMITTED_LIBRARY),
        experiments=("main",),
        main_modes=("base", "mapvla"),
        main=Protocol(tasks=DEMO_TASKS, trials=10, seeds=(7,)),
        videos=1,
    ),
}


def log(msg: str) -> None:
    print(f"[mapvla {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def _with_tasks(p: Protocol, tasks: tuple[int, ...]) -> Protocol:
    return dataclasses.replace(p, tasks=tuple(t for t in p.tasks if t in tasks))


def ensure_dataset(cfg: RunConfig) -> Path:
    if cfg.data is not None:
        path = Path(cfg.data)
        if not path.exists():
            raise UserError(
                f"dataset {path} does not exist; make it with: mapvla collect --tasks "
                f"{' '.join(map(str, cfg.tasks))} --demos-per-task {cfg.demos_per_task} --workers 2 --out {path}"
            )
        return path
    from mapvla.experts.collect import CollectConfig, collect

    out = Path(cfg.workdir) / "data"
    log(f"collecting {cfg.demos_per_task} demos x tasks {list(cfg.tasks)} into {out} (resumes if interrupted)")
    collect(
        CollectConfig(
            out=str(out),
            tasks=cfg.tasks,
            demos_per_task=cfg.demos_per_task,
            seed=cfg.collect_seed,
            image_size=cfg.image_size,
            workers=cfg.workers,
            backend=cfg.backend,
            ray_address=cfg.ray_address,
            command=" ".join(sys.argv),
        )
    )
    return out


def select_episodes(dataset, tasks: tuple[int, ...], per_task: int | None) -> list[int]:
    """The first ``per_task`` episodes (dataset order) of each task."""
    ids = []
    for t in tasks:
        eps = dataset.episodes_for_task(task_id=t)
        if not eps:
            raise ValueError(f"{dataset.root}: no episodes for task {t}")
        ids += eps if per_task is None else eps[:per_task]
    return ids


def training_split(dataset, tasks: tuple[int, ...], per_task: int | None, holdout_per_task: int):
    """The demonstrations training and prompt tuning use, and the held-out ones that neither ever sees.

    The held-out demos are fixed per task (the last ``holdout_per_task`` in dataset order, see
    :func:`mapvla.experiments.splits.split_episodes`), whatever ``per_task`` is: a few-shot run (the first
    ``per_task`` of the remaining demos) is measured on the same held-out demos as the full run."""
    from mapvla.experiments.splits import SplitError, split_episodes

    wanted = set(select_episodes(dataset, tasks, None))
    split = split_episodes([m for m in dataset.iter_meta() if m.episode_index in wanted], holdout_per_task)
    if per_task is not None:
        if isinstance(per_task, bool) or not isinstance(per_task, int) or per_task < 1:
            raise SplitError(f"demos per task must be an integer >= 1, got {per_task!r}")
        train = set(split.train_ids)
        keep = []
        for t in tasks:
            ids = [j for j in dataset.episodes_for_task(task_id=t) if j in train]
            if len(ids) < per_task:
                # taking fewer would label a 14-demo base "20-shot"
                raise SplitError(
                    f"{dataset.root}: {per_task} demos per task asked, task {t} has {len(ids)} for training "
                    f"({len(ids) + holdout_per_task} minus {holdout_per_task} held out); collect more or ask fewer"
                )
            keep += ids[:per_task]
        split = dataclasses.replace(split, train_ids=tuple(sorted(keep)))
    return split


def ensure_policy(cfg: RunConfig, dataset, out: Path, per_task: int | None = None) -> Path:
    """Train (or resume training) the base policy; returns the checkpoint folder."""
    from mapvla.policies.pi0tiny.processing import frame_resize
    from mapvla.policies.pi0tiny.training import train_policy

    # with held-out selection the policy is the checkpoint of the lowest held-out loss
    ck = out / ("checkpoint_best" if cfg.train.select == "heldout" else "checkpoint")
    state = out / "train_state" / "train_state.json"
    if ck.exists() and state.exists() and json.loads(state.read_text())["step"] >= cfg.train.steps:
        return ck
    split = training_split(dataset, cfg.tasks, per_task, cfg.holdout_per_task)
    ids = list(split.train_ids)
    log(f"loading {len(ids)} episodes at {cfg.policy.image_size}px for training")
    frames = dataset.load_frames(
        ids, resize=frame_resize(cfg.policy.image_size), cameras=cfg.policy.cameras, progress=True
    )
    heldout = None
    if cfg.train.eval_every > 0 and split.heldout_ids:
        heldout = dataset.load_frames(
            list(split.heldout_ids), resize=frame_resize(cfg.policy.image_size), cameras=cfg.policy.cameras
        )
    log(f"training the base policy on {len(frames)} frames into {out}")
    info = {
        "dataset": str(dataset.root),
        "episodes": len(ids),
        "frames": len(frames),
        "demos_per_task": per_task,
        "split": split.to_dict(),
    }
    train_policy(frames, out, cfg.policy, cfg.train, extra_info=info, heldout=heldout)
    return ck


def ensure_library(cfg: RunConfig, dataset, policy_ck: Path, out: Path, per_task: int | None = None) -> Path:
    from mapvla.offline.build import build_memory
    from mapvla.offline.library import LibraryError, MemoryLibrary
    from mapvla.policies import load_policy

    policy = load_policy(policy_ck, device="cpu")
    if (out / "library.json").exists():
        try:
            lib = MemoryLibrary.load(out, fingerprint=policy.fingerprint())
            if set(cfg.memory.granularities) <= set(lib.prompts):
                return out
        except LibraryError as e:
            log(f"rebuilding the memory library: {e}")
    split = training_split(dataset, cfg.tasks, per_task, cfg.holdout_per_task)
    log(f"building the memory library from {len(split.train_ids)} episodes into {out}")
    # the policy's own transform, as in training and online (not the decoder's scaling)
    fr = policy.frame_transform()
    episodes = [dataset.episode(i, images=True, resize=fr) for i in split.train_ids]
    heldout = [dataset.episode(i, images=True, resize=fr) for i in split.heldout_ids]
    build_memory(
        policy,
        episodes,
        out,
        cfg.memory,
        extra_settings={"dataset": str(dataset.root), "demos_per_task": per_task, "split": split.to_dict()},
        heldout=heldout or None,
    )
    return out


def run(cfg: RunConfig, command: str | None = None) -> dict:
    """Run the configured pipeline end to end; returns the report's JSON."""
    from mapvla.experiments.report import write_report

    command = command or " ".join(["mapvla"] + sys.argv[1:])
    work = Path(cfg.workdir)
    work.mkdir(parents=True, exist_ok=True)
    (work / "run_config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=2, default=str), encoding="utf-8")
    t0 = time.time()
    need_data = cfg.policy_checkpoint is None or cfg.library is None or "fewshot" in cfg.experiments
    dataset = None
    if need_data:
        from mapvla.data.lerobot import open_dataset

        dataset = open_dataset(ensure_dataset(cfg))
        if "fewshot" in cfg.experiments:
            # checked now, not after the main experiment's hours of evaluation
            for n in cfg.fewshot:
                training_split(dataset, cfg.tasks, n, cfg.holdout_per_task)
    policy_ck = Path(cfg.policy_checkpoint) if cfg.policy_checkpoint else ensure_policy(cfg, dataset, work / "policy")
    library = Path(cfg.library) if cfg.library else ensure_library(cfg, dataset, policy_ck, work / "memory")
    sections: dict[str, Path] = {}
    if "main" in cfg.experiments:
        variants = [Variant(m, str(policy_ck), m, None if m == "base" else str(library)) for m in cfg.main_modes]
        main_protocol = _with_tasks(cfg.main, cfg.tasks)
        log(f"evaluating {[v.name for v in variants]}: {main_protocol.describe()}")
        evaluate(
            variants,
            main_protocol,
            work / "eval" / "main",
            workers=cfg.workers,
            backend=cfg.backend,
            ray_address=cfg.ray_address,
        )
        if cfg.ablation_modes:
            variants = [Variant(m, str(policy_ck), m, str(library)) for m in cfg.ablation_modes]
            ablation_protocol = _with_tasks(cfg.ablation, cfg.tasks)
            log(f"evaluating the ablation {[v.name for v in variants]}: {ablation_protocol.describe()}")
            evaluate(
                variants,
                ablation_protocol,
                work / "eval" / "main",
                workers=cfg.workers,
                backend=cfg.backend,
                ray_address=cfg.ray_address,
            )
        sections["main"] = work / "eval" / "main"
    if "fewshot" in cfg.experiments:
        variants = []
        for n in cfg.fewshot:
            ck = ensure_policy(cfg, dataset, work / "fewshot" / f"{n}" / "policy", per_task=n)
            lib = ensure_library(cfg, dataset, ck, work / "fewshot" / f"{n}" / "memory", per_task=n)
            variants += [
                Variant(f"base@{n}shot", str(ck), "base"),
                Variant(f"mapvla@{n}shot", str(ck), "mapvla", str(lib)),
            ]
        log(f"evaluating few-shot variants: {_with_tasks(cfg.fewshot_protocol, cfg.tasks).describe()}")
        evaluate(
            variants,
            _with_tasks(cfg.fewshot_protocol, cfg.tasks),
            work / "eval" / "fewshot",
            workers=cfg.workers,
            backend=cfg.backend,
            ray_address=cfg.ray_address,
        )
        sections["fewshot"] = work / "eval" / "fewshot"
    if "perturbations" in cfg.experiments:
        variants = []
        for p in cfg.perturbations:
            variants += [
                Variant(f"base@{p}", str(policy_ck), "base", perturbation=p),
                Variant(f"mapvla@{p}", str(policy_ck), "mapvla", str(library), perturbation=p),
            ]
        log(f"evaluating perturbations: {_with_tasks(cfg.perturbation_protocol, cfg.tasks).describe()}")
        evaluate(
            variants,
            _with_tasks(cfg.perturbation_protocol, cfg.tasks),
            work / "eval" / "perturbations",
            workers=cfg.workers,
            backend=cfg.backend,
            ray_address=cfg.ray_address,
        )
        sections["perturbations"] = work / "eval" / "perturbations"
    report_dir = Path(cfg.report) if cfg.report else work / "report"
    extra = {"wall_seconds": round(time.time() - t0, 1), "run_config": dataclasses.asdict(cfg)}
    if "main" in cfg.experiments:
        from mapvla.experiments.diagnostics import library_report_extras

        extra.update(library_report_extras(library))
    if cfg.videos and "main" in cfg.experiments:
        from mapvla.experiments.diagnostics import record_videos

        extra["videos"] = record_videos(
            policy_ck, library, _with_tasks(cfg.main, cfg.tasks), report_dir, count=cfg.videos
        )
    data = write_report(report_dir, sections, command, extra=_jsonable(extra))
    log(f"report: {report_dir / 'report.md'}")
    return data


def _jsonable(d):
    return json.loads(json.dumps(d, default=str))


def default_tune() -> TuneConfig:
    return TuneConfig()
