"""Memory prompt construction end to end: segment, align, tune prompts, store the memory library.

For every task: pick the reference demonstration, find its key poses (RDP), put stage boundaries at the
midpoints, align every demonstration to it (DTW) to label every frame with a stage. Then tune the soft
prompts of the requested granularities (``stage`` for MAP-VLA; ``task`` and ``universal`` for the
ablation) with the frozen policy's own loss, and store everything as a :class:`MemoryLibrary`.

Held-out demonstrations (``heldout=``) are never tuned on: they get stage labels by DTW alignment to
their task's reference (the same transfer every memory demonstration gets) and are the frames each
prompt's loss is evaluated on, beside the base policy's loss on the same fixed noise and time.
``tuning_report.json`` beside the library holds that evaluation per task, stage and granularity.

Tuning is checkpointed under ``<out>/tuning/<granularity>/``; re-running the build resumes it. Each
granularity is tuned with its own seed (:func:`granularity_seed`), so their batches and draws differ and
their losses do not co-move by construction.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from mapvla.data.episode import Episode
from mapvla.data.frames import FrameSet
from mapvla.offline.alignment import align_labels
from mapvla.offline.library import MemoryLibrary, TaskMemory, library_digest
from mapvla.offline.prompts import GRANULARITIES, PromptLayout
from mapvla.offline.task_segmentation import segment_task
from mapvla.offline.tuning import HELDOUT_SELECT, PrefixCache, TuneConfig, tune_prompts
from mapvla.policies.base import VLAPolicy
from mapvla.shared.errors import InputError
from mapvla.shared.features import DEFAULT_RETRIEVAL_FEATURES, DEFAULT_SEGMENTATION_FEATURES, StateFeatures
from mapvla.shared.io import write_json

PROMPT_INIT = ("zero", "coarser")


@dataclass(frozen=True)
class MemoryConfig:
    epsilon: float = 0.03  # RDP tolerance in segmentation-feature units (metres of eef position)
    reference_rule: str = "medoid"
    force_gripper: bool = True
    band: int | None = None
    segmentation_features: StateFeatures = DEFAULT_SEGMENTATION_FEATURES
    retrieval_features: StateFeatures = DEFAULT_RETRIEVAL_FEATURES
    window: int = 10
    granularities: tuple[str, ...] = ("stage", "task", "universal")
    tune: TuneConfig = field(default_factory=TuneConfig)
    # where the prompts start: "zero" (each granularity from the base policy, the paper) or "coarser" (the
    # granularities tuned coarse to fine, a task prompt starting at the universal one and a stage prompt at its
    # task's, so a stage, with its few frames, only learns what its task's prompt has not)
    prompt_init: str = "zero"
    # the granularities ``tune.prompt_bound`` applies to (empty: every one). A universal prompt serves every
    # task and must not move the instruction far; a stage prompt may need to: bound the first, free the others
    bound_granularities: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        # InputError (a ValueError): the command line answers a bad --memory.* option in one line
        bad = [g for g in self.granularities if g not in GRANULARITIES]
        if bad:
            raise InputError(f"unknown prompt granularities {bad}; choose from {GRANULARITIES}")
        bad = [g for g in self.bound_granularities if g not in self.granularities]
        if bad:
            raise InputError(
                f"MemoryConfig.bound_granularities names {bad}, not among the tuned granularities {self.granularities}"
            )
        if self.bound_granularities and self.tune.prompt_bound <= 0:
            raise InputError(
                "MemoryConfig.bound_granularities needs a bound: set tune.prompt_bound > 0 (--memory.tune.prompt_bound)"
            )
        if self.prompt_init not in PROMPT_INIT:
            raise InputError(f"MemoryConfig.prompt_init is {self.prompt_init!r}; choose one of {PROMPT_INIT}")
        if self.epsilon <= 0:
            raise InputError(f"epsilon must be > 0, got {self.epsilon}")
        if self.window < 1:
            raise InputError(f"window must be >= 1, got {self.window}")


def prompt_bound_of(config: MemoryConfig, granularity: str) -> float:
    """The norm bound of one granularity's prompts: ``tune.prompt_bound`` where ``bound_granularities`` is
    empty or names it, else 0 (unbounded)."""
    if config.bound_granularities and granularity not in config.bound_granularities:
        return 0.0
    return config.tune.prompt_bound


def task_key(ep: Episode) -> str:
    if ep.suite is not None and ep.task_id is not None:
        return f"{ep.suite}/{ep.task_id}"
    return ep.instruction


def group_by_task(episodes: Sequence[Episode]) -> dict[str, list[Episode]]:
    """Episodes grouped by task, tasks ordered by benchmark id (or first appearance)."""
    groups: dict[str, list[Episode]] = {}
    for ep in episodes:
        groups.setdefault(task_key(ep), []).append(ep)

    def order(k: str):
        ep = groups[k][0]
        return (ep.task_id if ep.task_id is not None else 10**9, k)

    return {k: groups[k] for k in sorted(groups, key=order)}


def segment_tasks(episodes: Sequence[Episode], config: MemoryConfig) -> list[TaskMemory]:
    """Segmentation and alignment of every task (no prompts yet)."""
    tasks = []
    for key, eps in group_by_task(episodes).items():
        for ep in eps:
            ep.validate(f"task {key!r} episode {ep.episode_index}")
        states = [ep.states.astype(np.float64) for ep in eps]
        grip = [ep.gripper_qpos if ep.gripper_qpos is not None else ep.states[:, 6:8] for ep in eps]
        try:
            seg = segment_task(
                states,
                config.epsilon,
                rule=config.reference_rule,
                force_gripper=config.force_gripper,
                gripper=grip,
                band=config.band,
                features=config.segmentation_features,
            )
        except ValueError as e:
            raise ValueError(f"task {key!r}: segmentation failed: {e}") from e
        have_true = all(ep.stages is not None for ep in eps)
        tasks.append(
            TaskMemory(
                key=key,
                instruction=eps[0].instruction,
                states=[ep.states.astype(np.float32) for ep in eps],
                actions=[ep.actions.astype(np.float32) for ep in eps],
                labels=[np.asarray(lab, dtype=np.int64) for lab in seg.labels],
                num_stages=int(seg.num_stages),
                reference=int(seg.reference),
                keyposes=np.asarray(seg.keyposes, dtype=np.int64),
                suite=eps[0].suite,
                task_id=eps[0].task_id,
                episode_ids=[ep.episode_index for ep in eps],
                true_stages=[ep.stages.astype(np.int64) for ep in eps] if have_true else None,
            )
        )
    return tasks


def coarser_init(granularity: str, tuned: dict, stages_per_task) -> torch.Tensor | None:
    """The start of ``granularity``'s prompts from the nearest coarser granularity already in ``tuned``: every
    task prompt at the universal one; every stage prompt at its task's prompt (or the universal one). None where
    there is nothing coarser (the universal prompt, or no coarser granularity requested)."""
    counts = [int(k) for k in stages_per_task]
    if granularity == "task" and "universal" in tuned:
        return tuned["universal"].expand(len(counts), -1, -1).clone()
    if granularity == "stage":
        if "task" in tuned:
            return tuned["task"].repeat_interleave(torch.tensor(counts), dim=0).clone()
        if "universal" in tuned:
            return tuned["universal"].expand(sum(counts), -1, -1).clone()
    return None


def start_granularities(start: MemoryLibrary, config: MemoryConfig, where: str) -> list[str]:
    """The granularities a build takes from another library ``start`` (``where``: its path, for errors): every
    one ``start`` holds that this build does not tune and that is coarser than the finest it tunes, so its
    finer prompts start there and the library it writes holds the whole ladder. Refuses, in one line, a build
    that does not start coarse to fine or a library that brings nothing to start from."""
    if config.prompt_init != "coarser":
        raise InputError(
            f"{where}: a library to start from needs --memory.prompt_init coarser (finer prompts start at its prompts)"
        )
    finest = max(GRANULARITIES.index(g) for g in config.granularities)
    take = [g for g in GRANULARITIES[:finest] if g in start.prompts and g not in config.granularities]
    if not take:
        raise InputError(
            f"{where} holds prompts {sorted(start.prompts)}: none coarser than {list(config.granularities)} and not "
            "tuned here, so nothing to start from"
        )
    return take


def started_prompts(
    start: MemoryLibrary,
    config: MemoryConfig,
    where: str,
    task_keys: Sequence[str],
    stages_per_task: Sequence[int] | None = None,
) -> dict[str, torch.Tensor]:
    """The prompts of :func:`start_granularities`, once their task table is checked against this build's: task
    keys in order (for task or stage prompts), stages per task (for stage prompts; checked once
    ``stages_per_task`` is known, after segmentation)."""
    take = start_granularities(start, config, where)
    mine, theirs = list(task_keys), [t.key for t in start.tasks]
    # a universal prompt serves any task; a task or stage prompt belongs to its row of the task table
    if set(take) - {"universal"} and mine != theirs:
        raise InputError(f"{where}: its tasks {theirs} are not this build's tasks {mine} (same keys, same order)")
    if "stage" in take and stages_per_task is not None:
        a, b = [int(k) for k in stages_per_task], [t.num_stages for t in start.tasks]
        if a != b:
            raise InputError(f"{where}: stages per task {b}, this build's segmentation gives {a}")
    return {g: start.prompts[g].detach().clone().float() for g in take}


def granularity_seed(seed: int, granularity: str) -> int:
    """The tuning seed of one granularity: ``seed + 1000 * position`` in :data:`GRANULARITIES`."""
    return int(seed) + 1000 * GRANULARITIES.index(granularity)


def label_heldout(
    tasks: Sequence[TaskMemory], heldout: Sequence[Episode], config: MemoryConfig
) -> tuple[np.ndarray, list[np.ndarray]]:
    """Task position and stage labels of every held-out episode, aligned to its task's reference."""
    keys = [t.key for t in tasks]
    pos, labels = [], []
    for ep in heldout:
        key = task_key(ep)
        if key not in keys:
            raise InputError(
                f"held-out episode {ep.episode_index}: task {key!r} is not among the memory's tasks {keys}"
            )
        ep.validate(f"held-out episode {ep.episode_index}")
        t = keys.index(key)
        task = tasks[t]
        feat = config.segmentation_features
        ref_states = task.states[task.reference].astype(np.float64)
        ref = feat.apply(ref_states, f"task {key!r} reference")
        demo = feat.apply(ep.states.astype(np.float64), f"held-out episode {ep.episode_index}")
        pos.append(t)
        labels.append(align_labels(demo, ref, task.labels[task.reference], band=config.band))
    return np.asarray(pos, dtype=np.int64), labels


def prompt_names(layout: PromptLayout, tasks: Sequence[TaskMemory]) -> list[dict]:
    """What each prompt row of ``layout`` stands for: ``{"task": key or None, "stage": k or None}``."""
    if layout.granularity == "universal":
        return [{"task": None, "stage": None}]
    if layout.granularity == "task":
        return [{"task": t.key, "stage": None} for t in tasks]
    return [{"task": t.key, "stage": k} for t in tasks for k in range(t.num_stages)]


@dataclass(frozen=True)
class TuningSet:
    """What prompt tuning runs on: the segmented tasks and, per frame of the memory's and the held-out
    demonstrations, the task position and stage label that index a prompt of any granularity."""

    tasks: list[TaskMemory]
    frames: FrameSet
    frame_task: np.ndarray
    frame_stage: np.ndarray
    # (task, stage) group of every frame: batches are balanced over these whatever the granularity
    frame_group: np.ndarray
    segmentation_seconds: float
    heldout_frames: FrameSet | None = None
    heldout_task: np.ndarray | None = None
    heldout_stage: np.ndarray | None = None

    @property
    def stages_per_task(self) -> tuple[int, ...]:
        return tuple(t.num_stages for t in self.tasks)


def prepare_tuning(
    policy: VLAPolicy,
    episodes: Sequence[Episode],
    config: MemoryConfig = MemoryConfig(),
    frames: FrameSet | None = None,
    heldout: Sequence[Episode] = (),
) -> TuningSet:
    """Segment ``episodes`` by task, label every frame with its stage, and label ``heldout`` episodes by
    alignment to their task's reference (the same transfer every memory demonstration gets)."""
    t0 = time.time()
    grouped = group_by_task(episodes)
    ordered = [ep for eps in grouped.values() for ep in eps]
    tasks = segment_tasks(ordered, config)
    t_seg = time.time() - t0
    cams = policy.config.cameras  # type: ignore[attr-defined]
    # the policy's transform of stored frames (idempotent on frames that already went through it)
    transform = policy.frame_transform()
    if frames is None:
        frames = FrameSet.from_episodes(ordered, cams, resize=transform)
    if len(frames.episode_ids) != len(ordered) or any(
        a != b.episode_index for a, b in zip(frames.episode_ids, ordered, strict=True)
    ):
        raise ValueError("frames must hold the same episodes in task order (build them from group_by_task)")
    ep_task = np.concatenate([np.full(len(eps), t, dtype=np.int64) for t, eps in enumerate(grouped.values())])
    frame_task = ep_task[frames.episode]
    frame_stage = np.concatenate([lab for t in tasks for lab in t.labels])
    assert len(frame_stage) == len(frames)
    frame_group = PromptLayout("stage", tuple(t.num_stages for t in tasks)).index(frame_task, frame_stage)
    ho = {}
    if heldout:
        ho_pos, ho_labels = label_heldout(tasks, heldout, config)
        ho_frames = FrameSet.from_episodes(list(heldout), cams, resize=transform)
        ho = {
            "heldout_frames": ho_frames,
            "heldout_task": ho_pos[ho_frames.episode],
            "heldout_stage": np.concatenate(ho_labels),
        }
    return TuningSet(tasks, frames, frame_task, frame_stage, frame_group, t_seg, **ho)


def build_memory(
    policy: VLAPolicy,
    episodes: Sequence[Episode],
    out_dir: str | Path,
    config: MemoryConfig = MemoryConfig(),
    frames: FrameSet | None = None,
    progress: bool = True,
    extra_settings: dict | None = None,
    heldout: Sequence[Episode] | None = None,
    start: MemoryLibrary | None = None,
    start_path: str | Path | None = None,
) -> MemoryLibrary:
    """Build (or resume building) the memory library for ``policy`` from ``episodes`` (with images).

    ``heldout`` episodes (with images; tasks among ``episodes``' tasks) are the evaluation frames of
    prompt tuning; ``TuneConfig.select="heldout"`` or ``"heldout_shared"`` needs them. ``start`` (loaded
    from ``start_path``): a library for the same policy whose coarser prompts this build starts from
    instead of tuning them again (:func:`started_prompts`; recorded in the settings with the library's
    digest). Writes ``library.*``, ``tuning_log.json`` and ``tuning_report.json`` in ``out_dir``.
    """
    out = Path(out_dir)
    heldout = list(heldout or [])
    if config.tune.select in HELDOUT_SELECT and not heldout:
        raise InputError(
            f"TuneConfig.select={config.tune.select!r} needs held-out demonstrations (build_memory(..., heldout=...))"
        )
    mine = {ep.episode_index for ep in episodes}
    both = sorted(mine & {ep.episode_index for ep in heldout})
    if both:
        raise InputError(f"episodes {both[:10]} are both memory and held-out demonstrations")
    where = str(start_path) if start_path is not None else "the library to start from"
    if start is not None:  # every check that needs no segmentation, before any work
        start.check_policy(policy.fingerprint(), where=where)
        started_prompts(start, config, where, list(group_by_task(episodes)))
    out.mkdir(parents=True, exist_ok=True)
    ts = prepare_tuning(policy, episodes, config, frames=frames, heldout=heldout)
    tasks, frames, stages_per_task = ts.tasks, ts.frames, ts.stages_per_task
    ho_frames = ts.heldout_frames

    prompts, tune_log, report = {}, {}, {}
    started = {} if start is None else started_prompts(start, config, where, [t.key for t in tasks], stages_per_task)
    prompts.update(started)
    cache = (
        PrefixCache(policy, frames, dtype=config.tune.cache_dtype, progress=progress)
        if config.tune.cache_prefix
        else None
    )
    ho_cache = (
        PrefixCache(policy, ho_frames, dtype=config.tune.cache_dtype, progress=progress)
        if config.tune.cache_prefix and ho_frames is not None
        else None
    )
    order = list(config.granularities)
    if config.prompt_init == "coarser":  # coarse to fine, so each starts at the one above it
        order.sort(key=GRANULARITIES.index)
    for g in order:
        lay = PromptLayout(g, stages_per_task)
        tcfg = replace(config.tune, seed=granularity_seed(config.tune.seed, g), prompt_bound=prompt_bound_of(config, g))
        init = coarser_init(g, prompts, stages_per_task) if config.prompt_init == "coarser" else None
        res = tune_prompts(
            policy,
            frames,
            lay.index(ts.frame_task, ts.frame_stage),
            lay.num_prompts,
            tcfg,
            out_dir=out / "tuning" / g,
            desc=f"tune {g} prompts ({lay.num_prompts})",
            progress=progress,
            cache=cache,
            groups=ts.frame_group,
            tasks=ts.frame_task,
            heldout=ho_frames,
            heldout_index=None if ho_frames is None else lay.index(ts.heldout_task, ts.heldout_stage),
            heldout_cache=ho_cache,
            init=init,
        )
        prompts[g] = res.prompts
        tune_log[g] = {
            "num_prompts": lay.num_prompts,
            "seed": tcfg.seed,
            "prompt_bound": tcfg.prompt_bound,
            "seconds": round(res.seconds, 1),
            "log": res.log,
            "eval_log": res.eval_log,
        }
        report[g] = granularity_report(res, prompt_names(lay, tasks))
    settings = {
        "epsilon": config.epsilon,
        "reference_rule": config.reference_rule,
        "force_gripper": config.force_gripper,
        "band": config.band,
        "segmentation_features": config.segmentation_features.to_dict(),
        "retrieval_features": config.retrieval_features.to_dict(),
        "window": config.window,
        "prompt_init": config.prompt_init,
        **({"bound_granularities": list(config.bound_granularities)} if config.bound_granularities else {}),
        "horizon": policy.action_horizon,
        "state_layout": "eef_pos(3) axis_angle(3) gripper_qpos(2)",
        "tune": asdict(config.tune),
        "segmentation_seconds": round(ts.segmentation_seconds, 2),
        "frames": len(frames),
        "heldout_episodes": [ep.episode_index for ep in heldout],
    }
    if started:
        settings["started_from"] = {
            "library": where,
            "digest": library_digest(start_path) if start_path is not None else None,
            "granularities": list(started),
        }
    settings.update(extra_settings or {})
    lib = MemoryLibrary(fingerprint=policy.fingerprint(), settings=settings, tasks=tasks, prompts=prompts)
    lib.save(out)
    write_json(out / "tuning_log.json", tune_log, indent=1)
    write_json(
        out / "tuning_report.json",
        {
            "eval_on": "heldout" if heldout else "train",
            "heldout_episodes": [ep.episode_index for ep in heldout],
            "tune": asdict(config.tune),
            "granularities": report,
        },
    )
    return lib


def _weighted_change(rows: list[dict], weight: str, base: str, prompted: str) -> dict | None:
    """Frame-weighted mean base and prompted loss of ``rows`` (weights ``row[weight]``) and their relative change."""
    w = np.array([r[weight] for r in rows], dtype=np.float64)
    if not rows or w.sum() <= 0:
        return None
    b = float(np.dot(w, [r[base] for r in rows]) / w.sum())
    p = float(np.dot(w, [r[prompted] for r in rows]) / w.sum())
    return {"base_loss": b, "prompted_loss": p, "rel_change": p / b - 1.0 if b else None}


def granularity_report(res, names: list[dict]) -> dict:
    """One granularity's part of ``tuning_report.json``: every prompt's losses and a frame-weighted mean."""
    rows = [dict(n, **r) for n, r in zip(names, res.report, strict=True)]
    ok = [r for r in rows if r["base_loss"] is not None and r["prompted_loss"] is not None]
    mean = _weighted_change(ok, "eval_frames", "base_loss", "prompted_loss")
    # the same with each prompt's step chosen on one held-out fold and measured on the other (unbiased by
    # the choice): prompts with frames in both folds
    cf = [r for r in rows if r.get("crossfit_frames")]
    crossfit = _weighted_change(cf, "crossfit_frames", "crossfit_base_loss", "crossfit_loss")
    if crossfit is not None:
        crossfit.update(prompts=len(cf), below_base=sum(r["crossfit_loss"] < r["crossfit_base_loss"] for r in cf))
    return {
        "eval_on": res.eval_on,
        "steps": res.steps,
        "mean": mean,
        "crossfit": crossfit,
        "prompts": rows,
        "norms": res.norms,
    }
