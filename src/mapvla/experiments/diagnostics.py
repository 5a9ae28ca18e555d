"""Diagnostics a researcher needs to trust a MAP-VLA result.

- :func:`retrieval_accuracy`: how well online retrieval recovers stages, leave one demonstration out, against
  the aligned labels and against the experts' own sub-goal annotations;
- :func:`segmentation_agreement`: how well RDP + DTW stages match the expert's sub-goals;
- :func:`record_videos`: rollouts with the current stage and alpha drawn on every frame, for a success and a
  failure;
- :func:`prompt_losses_on_demos`: a library's prompts against the base on demonstrations of one's choosing
  (ones that neither the base, the tuning nor its step selection saw give the honest held-out change).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from mapvla.eval.stats import cluster_bootstrap
from mapvla.offline.agreement import stage_agreement
from mapvla.offline.library import MemoryLibrary
from mapvla.online.retrieval import DEFAULT_RETRIEVAL_FEATURES, stage_retrieval_accuracy
from mapvla.shared.features import StateFeatures


def retrieval_accuracy(
    library: MemoryLibrary, features: StateFeatures | None = None, window: int | None = None
) -> dict:
    feats = features
    if feats is None:
        d = library.settings.get("retrieval_features")
        feats = StateFeatures.from_dict(d) if d else DEFAULT_RETRIEVAL_FEATURES
    w = int(window or library.settings.get("window", 10))
    out = {}
    for t in library.tasks:
        if t.num_demos < 2:
            continue
        acc = stage_retrieval_accuracy(
            t.states, t.labels, w, features=feats, true_stages=t.true_stages, reference=t.reference
        )
        out[t.key] = acc.to_dict()
    return out


def segmentation_agreement(library: MemoryLibrary) -> dict:
    out = {}
    for t in library.tasks:
        if t.true_stages is None:
            continue
        a = stage_agreement(t.true_stages, t.labels, reference=t.reference)
        out[t.key] = {
            "num_stages": t.num_stages,
            "expert_stages": a.num_expert_stages,
            "accuracy": a.accuracy,
            "ari": a.ari,
            "boundary_error_frames": a.boundary_error,
        }
    return out


def _overlay(img: np.ndarray, lines: list[str], scale: int = 3) -> np.ndarray:
    from PIL import Image, ImageDraw

    big = Image.fromarray(img).resize((img.shape[1] * scale, img.shape[0] * scale), Image.NEAREST)
    draw = ImageDraw.Draw(big)
    y = 4
    for line in lines:
        draw.rectangle([2, y - 1, 8 + 7 * len(line), y + 12], fill=(0, 0, 0))
        draw.text((5, y), line, fill=(255, 255, 255))
        y += 14
    return np.asarray(big)


def record_videos(policy_ck, library_dir, protocol, out_dir, count: int = 2, max_trials: int = 6) -> list[dict]:
    """Record MAP-VLA rollouts: with ``count`` 2, until a success and a failure are found (``max_trials`` per
    task at most); with ``count`` 1, the first episode."""
    from mapvla.data.lerobot import encode_video
    from mapvla.envs.libero.env import LiberoConfig, LiberoEnv
    from mapvla.eval.rollout import run_episode
    from mapvla.online.augmented import AugmentConfig, MemoryAugmentedPolicy
    from mapvla.policies import load_policy

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    policy = load_policy(policy_ck, device="cpu")
    library = MemoryLibrary.load(library_dir, fingerprint=policy.fingerprint())
    agent = MemoryAugmentedPolicy(policy, library, AugmentConfig(mode="mapvla"))
    # two videos: a success and a failure; one video: the first episode, whatever its outcome
    wanted = {True: count >= 1, False: count >= 2 or count == 1}
    made = []
    for task in protocol.tasks:
        if not any(wanted.values()):
            break
        env = LiberoEnv(LiberoConfig(suite=protocol.suite, task_id=task, image_size=protocol.image_size))
        try:
            for trial in range(max_trials):
                frames: list = []
                res = run_episode(
                    env,
                    agent,
                    task=task,
                    init_state=trial,
                    seed=protocol.seeds[0],
                    placement_seed=protocol.start_seed(task, trial),
                    replan=protocol.replan,
                    video=frames,
                )
                if not wanted.get(res.success):
                    continue
                wanted[res.success] = False
                if count == 1:
                    wanted = {True: False, False: False}
                rendered = []
                for step, (imgs, info) in enumerate(frames):
                    tile = np.concatenate([imgs["agentview"], imgs["wrist"]], axis=1)
                    lines = [f"task {task} step {step}", f"stage {info.get('stage', '-')}"]
                    if "alpha" in info:
                        lines.append(f"alpha {info['alpha']:.2f}")
                    rendered.append(_overlay(tile, lines))
                name = f"rollout_task{task}_trial{trial}_{'success' if res.success else 'failure'}.mp4"
                encode_video(np.stack(rendered), out / name)
                made.append({"file": name, "task": task, "trial": trial, "success": res.success, "steps": res.steps})
                if not any(wanted.values()):
                    break
        finally:
            env.close()
    return made


def library_diagnostics(library) -> dict:
    """Segmentation agreement and leave-one-demo-out stage-retrieval accuracy of a library (JSON-able):
    a :class:`MemoryLibrary`, or its folder."""
    lib = library if isinstance(library, MemoryLibrary) else MemoryLibrary.load(library)
    return {"segmentation": segmentation_agreement(lib), "retrieval": retrieval_accuracy(lib)}


#: evaluation frames per prompt, at most, by granularity (about the same frame count for each)
PROMPT_LOSS_FRAMES = {"stage": 40, "task": 300, "universal": 3000}


def prompt_losses_on_demos(
    policy,
    library: MemoryLibrary,
    episodes: list,
    per_prompt: dict[str, int] | None = None,
    draws: int = 4,
    seed: int = 123,
    resamples: int = 2000,
    noise_scale: float = 1.0,
    objective: str = "flow",
    granularities: tuple[str, ...] = ("stage", "task", "universal"),
) -> dict:
    """The flow-matching loss of the library's prompts against the base's on ``episodes`` (loaded with images),
    with the same fixed noise and flow time for both (the noise times ``noise_scale``: a library tuned at a
    scale is measured at it); with ``objective="chunk"`` the squared error of the chunk the sampler returns
    instead (what a prompt tuned with that objective was fitted to). Each episode is labelled with stages by
    alignment to its task's reference (found by task identity). Per granularity: frame means, the relative
    change with a 95% bootstrap interval over episodes (frames of one episode are not independent), how many
    prompts are below the base, and the change per task (a prompt shared by tasks can help some and hurt
    others). ``granularities`` limits the measurement to those the library has."""
    from mapvla.data.frames import FrameSet
    from mapvla.offline.build import MemoryConfig, label_heldout
    from mapvla.offline.tuning import FixedEval

    caps = {**PROMPT_LOSS_FRAMES, **(per_prompt or {})}
    pos, labels = label_heldout(library.tasks, episodes, MemoryConfig())
    frames = FrameSet.from_episodes(episodes, cameras=policy.config.cameras, resize=policy.frame_transform())
    task_pos, stage = pos[frames.episode], np.concatenate(labels)
    rng = np.random.default_rng(seed)
    out: dict = {"episodes": [int(e.episode_index) for e in episodes], "frames": len(frames)}
    if noise_scale != 1.0:  # absent at the default, so earlier files read the same
        out["noise_scale"] = float(noise_scale)
    if objective != "flow":  # likewise
        out["objective"] = objective
    for g in [g for g in ("stage", "task", "universal") if g in library.prompts and g in granularities]:
        lay = library.layout(g)
        ev = FixedEval(
            policy,
            frames,
            lay.index(task_pos, stage),
            lay.num_prompts,
            caps[g],
            draws,
            seed,
            noise_scale=noise_scale,
            objective=objective,
        )
        prompted, base = ev.frame_losses(library.prompts[g]), ev.base
        ep = frames.episode[ev.idx]
        members = [np.flatnonzero(ep == e) for e in np.unique(ep)]
        ratio = lambda m, p=prompted, b=base: p[m].mean() / b[m].mean() - 1  # noqa: E731
        ci = cluster_bootstrap(members, ratio, resamples, rng)
        pp, pb, ok = ev.per_prompt(prompted), ev.per_prompt(base), ev.counts() > 0
        rec = {
            "base_loss": float(base.mean()),
            "prompted_loss": float(prompted.mean()),
            "rel_change": float(prompted.mean() / base.mean() - 1),
            "ci95": ci,
            "eval_frames": int(len(ev.idx)),
            "prompts_evaluated": int(ok.sum()),
            "prompts_below_base": int(np.sum(pp[ok] < pb[ok])),
        }
        rec["per_task"] = {
            library.tasks[t].key: float(prompted[m].mean() / base[m].mean() - 1)
            for t in range(len(library.tasks))
            if (m := task_pos[ev.idx] == t).any()
        }
        out[g] = rec
    return out


def library_report_extras(library_dir) -> dict:
    """What the report takes from a memory library: its diagnostics (and their tables), the per-task action std
    of the ensemble's ``action_std`` option (by benchmark task id, for the recomputed-alpha table) and the
    tuning report when the library has one. ``mapvla report --library`` and ``mapvla run`` both use it."""
    from mapvla.online.augmented import task_action_std

    lib = MemoryLibrary.load(library_dir)
    diag = library_diagnostics(lib)
    extra = {
        "diagnostics": diag,
        "diagnostics_markdown": diagnostics_markdown(diag),
        "action_std": {int(t.task_id): task_action_std(t.actions).tolist() for t in lib.tasks if t.task_id is not None},
    }
    tuning = Path(library_dir) / "tuning_report.json"
    if tuning.exists():
        extra["tuning_report"] = json.loads(tuning.read_text(encoding="utf-8"))
    return extra


def diagnostics_markdown(diag: dict) -> str:
    """The tables of :func:`library_diagnostics` for the report."""

    def f(x) -> str:
        return "-" if x is None else f"{x:.3f}"

    rows = [
        "Stage labels against the experts' own sub-goal annotations, and online retrieval replayed on each "
        "demonstration with the others as memory (leave one demo out):",
        "",
        "| task | stages | expert sub-goals | stage accuracy (mapped) | ARI | boundary error (frames) "
        "| retrieval = aligned stage | within one | expert stage at retrieved frame |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    seg, ret = diag.get("segmentation", {}), diag.get("retrieval", {})
    for key in sorted(set(seg) | set(ret), key=str):
        s, r = seg.get(key, {}), ret.get(key, {})
        rows.append(
            f"| {key} | {s.get('num_stages', '-')} | {s.get('expert_stages', '-')} | {f(s.get('accuracy'))} "
            f"| {f(s.get('ari'))} | {f(s.get('boundary_error_frames'))} | {f(r.get('aligned'))} "
            f"| {f(r.get('aligned_within_one'))} | {f(r.get('expert'))} |"
        )
    return "\n".join(rows)
