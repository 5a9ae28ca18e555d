"""The ``mapvla`` command line.

    mapvla run --preset demo                  # the whole pipeline, short (committed policy + memory)
    mapvla run --preset default               # every experiment of the paper at this machine's size
    mapvla collect --tasks 0 1 --demos-per-task 40 --out data/libero10
    mapvla train --data data/libero10 --out runs/x/policy
    mapvla build-memory --policy runs/x/policy/checkpoint --data data/libero10 --out runs/x/memory
    mapvla evaluate --policy ... --library ... --modes base mapvla --out runs/x/eval
    mapvla report --main runs/x/eval/main --out runs/x/report
    mapvla experts --tasks 0 1 2 --trials 50
    mapvla diagnose --library runs/x/memory
    mapvla gate-prompts --library runs/x/memory --screen runs/x/screen --out runs/x/memory-gated
    mapvla serve --policy ... --library ... --port 8000   # openpi's websocket protocol

Configs are dataclasses; every field can be overridden, e.g. ``--train.steps 2000 --policy.width 96``
(see ``mapvla <command> --help``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from mapvla.config import add_dataclass_args, dataclass_from_args
from mapvla.shared.errors import UserError


def _policy_train_args(p: argparse.ArgumentParser) -> None:
    from mapvla.policies.pi0tiny.configuration import Pi0TinyConfig
    from mapvla.policies.pi0tiny.training import TrainConfig

    add_dataclass_args(p, Pi0TinyConfig, "policy")
    add_dataclass_args(p, TrainConfig, "train")


def _open_dataset(path: str):
    """Open a dataset folder, or answer in one line what it is not and which command makes one."""
    from mapvla.data.lerobot import open_dataset

    if not Path(path).exists():
        raise UserError(
            f"--data {path}: no such folder; make a dataset with: mapvla collect --tasks 0 1 2 3 4 5 6 7 8 9 "
            f"--demos-per-task 40 --workers 2 --out {path}"
        )
    return open_dataset(path)


def cmd_train(a: argparse.Namespace) -> None:
    from mapvla.experiments.pipeline import training_split
    from mapvla.policies import resolve_device
    from mapvla.policies.pi0tiny.configuration import Pi0TinyConfig
    from mapvla.policies.pi0tiny.processing import frame_resize
    from mapvla.policies.pi0tiny.training import TrainConfig, train_policy

    pcfg = dataclass_from_args(Pi0TinyConfig, a, "policy")
    tcfg = dataclass_from_args(TrainConfig, a, "train")
    resolve_device(tcfg.device)  # an unusable device is refused before the frames load
    ds = _open_dataset(a.data)
    tasks = tuple(a.tasks) if a.tasks else tuple(sorted({m.task_id for m in ds.iter_meta()}))
    split = training_split(ds, tasks, a.demos_per_task, a.holdout_per_task)
    ids = list(split.train_ids)
    frames = ds.load_frames(ids, resize=frame_resize(pcfg.image_size), cameras=pcfg.cameras, progress=True)
    heldout = None
    if tcfg.eval_every > 0:
        if not split.heldout_ids:
            raise UserError("--train.eval_every needs held-out demonstrations: give --holdout-per-task >= 1")
        heldout = ds.load_frames(list(split.heldout_ids), resize=frame_resize(pcfg.image_size), cameras=pcfg.cameras)
    info = {
        "dataset": str(Path(a.data)),
        "episodes": len(ids),
        "frames": len(frames),
        "tasks": list(tasks),
        "demos_per_task": a.demos_per_task,
        "split": split.to_dict(),
        "command": a.command_line,
    }
    train_policy(frames, a.out, pcfg, tcfg, resume=not a.no_resume, extra_info=info, heldout=heldout)
    print(f"checkpoint: {Path(a.out) / 'checkpoint'}")


def cmd_build_memory(a: argparse.Namespace) -> None:
    from mapvla.experiments.pipeline import training_split
    from mapvla.offline.build import MemoryConfig, build_memory, start_granularities
    from mapvla.policies import load_policy, resolve_device

    mcfg = dataclass_from_args(MemoryConfig, a, "memory")
    policy = load_policy(a.policy, device=resolve_device(a.device))
    start = None
    if a.start_from:
        from mapvla.offline.library import MemoryLibrary

        start = MemoryLibrary.load(a.start_from, fingerprint=policy.fingerprint())
        start_granularities(start, mcfg, a.start_from)  # before the dataset's images are read
    ds = _open_dataset(a.data)
    tasks = tuple(a.tasks) if a.tasks else tuple(sorted({m.task_id for m in ds.iter_meta()}))
    split = training_split(ds, tasks, a.demos_per_task, a.holdout_per_task)
    # the policy's own transform, as in training and online (not the decoder's scaling)
    fr = policy.frame_transform()
    episodes = [ds.episode(i, images=True, resize=fr) for i in split.train_ids]
    heldout = [ds.episode(i, images=True, resize=fr) for i in split.heldout_ids]
    settings = {"dataset": str(a.data), "command": a.command_line, "split": split.to_dict()}
    lib = build_memory(
        policy,
        episodes,
        a.out,
        mcfg,
        extra_settings=settings,
        heldout=heldout or None,
        progress=not a.no_progress,
        start=start,
        start_path=a.start_from,
    )
    print(
        f"memory library: {a.out} ({len(lib.tasks)} tasks, prompts: "
        + ", ".join(f"{g} {tuple(p.shape)}" for g, p in lib.prompts.items())
        + ")"
    )


def _check_tag(a: argparse.Namespace) -> str | None:
    """``--tag``: a name suffix for the memory-mode variants (``mapvla+TAG``), so that another library or
    policy is its own paired variant in a folder that already holds ``mapvla``."""
    import re

    from mapvla.online.augmented import NOISE, NORMALIZE, PROMPTS

    tag = getattr(a, "tag", None)
    if tag is None:
        return None
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", tag):
        raise UserError(f"--tag {tag!r}: letters, digits, '_', '.' and '-' only (it becomes part of variant names)")
    if tag in (*NORMALIZE, *PROMPTS, *NOISE, "both"):
        raise UserError(
            f"--tag {tag!r}: reserved (a --normalize, --prompts, --noise or --first-pass setting of that name exists)"
        )
    if re.fullmatch(r"ns[0-9].*", tag):
        raise UserError(f"--tag {tag!r}: reserved (nsS names a --noise-scale S variant)")
    if all(m == "base" for m in a.modes):
        raise UserError("--tag names the memory-mode variants (mapvla+TAG); --modes base has none")
    return tag


def _evaluate_variants(a: argparse.Namespace) -> list:
    """The paired variants of ``mapvla evaluate``: every (perturbation, mode), and for the full method every
    ensemble distance option (a non-default one is a variant of its own, ``mapvla+action_std``)."""
    from mapvla.eval.runner import Variant

    tag = _check_tag(a)

    noise = getattr(a, "noise", "shared")
    scale = float(getattr(a, "noise_scale", 1.0))
    first_pass = getattr(a, "first_pass", "base")
    from mapvla.shared.checks import valid_noise_scale

    if not valid_noise_scale(scale):
        raise UserError(f"--noise-scale {scale:g}: must be a finite number >= 0 (1: the policy's own sampler)")

    def name(mode: str, norm: str, pert: str, prompts: str = "library") -> str:
        n = mode if norm == "none" else f"{mode}+{norm}"
        n = n if prompts == "library" else f"{n}+{prompts}"
        # both passes prompted: named "+both" (the first pass is the base in the paper's method)
        n = n if first_pass == "base" or mode != "mapvla" else f"{n}+both"
        n = n if noise == "shared" or mode != "mapvla" else f"{n}+{noise}"
        n = n if tag is None or mode == "base" else f"{n}+{tag}"
        # a scaled sampler changes every mode, the base included: each is its own paired variant (base+ns0.5)
        n = n if scale == 1.0 else f"{n}+ns{scale:g}"
        return n if pert == "none" else f"{n}@{pert}"

    if a.server is not None:  # the server holds the policy, its memory and its ensemble setting
        return [
            Variant(name(m, "none", p), a.policy or "", m, None, p, a.temperature, server=a.server)
            for p in a.perturbations
            for m in a.modes
        ]
    if a.library is None and any(m != "base" for m in a.modes):
        raise UserError(f"modes {[m for m in a.modes if m != 'base']} need --library (a memory library folder)")
    return [
        Variant(
            name(m, n, p, pr),
            a.policy,
            m,
            None if m == "base" else a.library,
            p,
            a.temperature,
            normalize=n,
            prompts=pr,
            noise=noise if m == "mapvla" else "shared",
            noise_scale=scale,
            first_pass=first_pass if m == "mapvla" else "base",
        )
        for p in a.perturbations
        for m in a.modes
        for n in (a.normalize if m == "mapvla" else ["none"])
        for pr in (["library"] if m == "base" else a.prompts)
    ]


def _noted_library(library: str | None, modes: list) -> tuple[Path | None, dict | None]:
    """``(manifest path, settings)`` of the library that ``mapvla evaluate``'s notes read; settings None when no
    mode uses the library or its manifest is unreadable (the loader's checks name that problem)."""
    from mapvla.offline.library import MANIFEST

    if library is None or all(m == "base" for m in modes):
        return None, None
    manifest = Path(library) / MANIFEST
    try:
        return manifest, json.loads(manifest.read_text()).get("settings") or {}
    except (OSError, ValueError, AttributeError):
        return manifest, None


def _scale_mismatch_note(library: str | None, modes: list, scale: float) -> str | None:
    """A one-line note when a library's prompts were tuned for another sampler than the one evaluated.

    Prompts tuned at noise scale S are fitted to the chunks the sampler returns at S (``--memory.tune.noise_scale``);
    evaluated at another scale they are a cross-scale control, which is a legitimate run but easy to start by
    mistake (the variant name carries the evaluated scale only). Libraries built before the field was recorded
    were tuned at 1. Unreadable metadata is left to the loader, which names the problem."""
    manifest, settings = _noted_library(library, modes)
    if settings is None:
        return None
    try:
        tuned = float((settings.get("tune") or {}).get("noise_scale", 1.0))
    except (ValueError, TypeError, AttributeError):
        return None
    if tuned == scale:
        return None
    return (
        f"note: {manifest}: prompts tuned at noise scale {tuned:g} "
        f"(settings.tune.noise_scale), evaluated at --noise-scale {scale:g}: a cross-scale control"
    )


def _screen_overlap_note(library: str | None, modes: list, protocol) -> str | None:
    """A one-line note when a gated library (``mapvla gate-prompts``) is evaluated on init states its gate was
    screened on: there its prompts were chosen by these very episodes' outcomes, so the run is not held out."""
    from mapvla.eval.runner import placements_noun

    manifest, settings = _noted_library(library, modes)
    if settings is None:
        return None
    try:
        gate = settings.get("gate")
        screened = {int(i) for i in gate["init_states"]}
        seeds = {int(s) for s in gate["seeds"]}
        placements = gate.get("placements", "suite")
    except (ValueError, TypeError, AttributeError, KeyError):
        return None
    if placements != protocol.placements:  # sampled placement i is not the suite's init state i
        return None
    both = sorted(screened & set(protocol.trial_ids()))
    if not both or not seeds & set(protocol.seeds):
        return None
    return (
        f"note: {manifest}: prompts gated on {placements_noun(placements)} {both} (settings.gate.init_states), "
        "which this run also "
        "evaluates: those episodes are not held out"
    )


def cmd_evaluate(a: argparse.Namespace) -> None:
    from mapvla.eval.runner import Protocol, evaluate, summarize, variant_mean
    from mapvla.policies import resolve_device

    proto = dataclass_from_args(Protocol, a, "protocol")
    if a.server is None and a.policy is None:
        raise UserError("--policy is required (or --server ws://HOST:PORT to evaluate a running server)")
    if a.server is not None and a.normalize != ["none"]:
        raise UserError("--normalize is the server's setting with --server (mapvla serve --normalize ...)")
    if a.server is not None and a.noise != "shared":
        raise UserError("--noise independent is evaluated in process, not through --server")
    if a.server is not None and a.noise_scale != 1.0:
        raise UserError("--noise-scale is evaluated in process, not through --server")
    if a.first_pass != "base" and (a.server is not None or "mapvla" not in a.modes):
        raise UserError(
            "--first-pass concerns the mapvla mode's two passes, evaluated in process"
            + ("; not through --server" if a.server is not None else "; --modes has no mapvla")
        )
    if a.noise != "shared" and "mapvla" not in a.modes:
        raise UserError("--noise concerns the mapvla mode's two passes; --modes has no mapvla")
    if a.server is not None and a.prompts != ["library"]:
        other = " ".join(x for x in a.prompts if x != "library")
        raise UserError(f"--prompts {other} is evaluated in process, not through --server")
    variants = _evaluate_variants(a)
    for note in (
        _scale_mismatch_note(a.library, a.modes, float(a.noise_scale)),
        _screen_overlap_note(a.library, a.modes, proto),
    ):
        if note is not None:
            print(f"mapvla evaluate: {note}", file=sys.stderr)
    device = resolve_device(a.device)
    eps = evaluate(
        variants,
        proto,
        a.out,
        workers=a.workers,
        backend=a.backend,
        ray_address=a.ray_address,
        retries=a.retries,
        device=device,
        progress=not a.no_progress,
    )
    from mapvla.eval.stats import wilson

    for v, cells in summarize(eps).items():
        mean, std, per_seed = variant_mean(cells)
        n = sum(c.trials for c in cells.values())
        s = sum(c.successes for c in cells.values())
        lo, hi = wilson(s, n)
        spread = f", ± {100 * std:.1f} across {len(per_seed)} seeds" if len(per_seed) > 1 else ""
        print(f"{v:24s} success {100 * mean:5.1f}% ({s}/{n} episodes, 95% CI {100 * lo:.0f}-{100 * hi:.0f}{spread})")


def cmd_gate_prompts(a: argparse.Namespace) -> None:
    from mapvla.eval.runner import placements_noun
    from mapvla.experiments.screen import gate_library, render_decisions

    gated, decisions, screen = gate_library(a.library, a.screen, a.out, a.min_deficit, command=a.command_line)
    print(render_decisions(gated, decisions, screen))
    g = gated.settings["gate"]
    replaced = sum(not d.kept for d in decisions)
    noun = placements_noun(g.get("placements", "suite"))
    print(
        f"gated library: {a.out} ({replaced} of {len(decisions)} prompts replaced; screen: {noun} "
        f"{g['init_states'][0]}..{g['init_states'][-1]}, seeds {g['seeds']}, {g['episodes_per_arm']} episodes per arm; "
        f"keep these {noun} out of its evaluations)"
    )


def cmd_report(a: argparse.Namespace) -> None:
    from mapvla.experiments.report import check_blocks, load_chunk_choice, load_prompt_losses, write_report

    sections = {k: getattr(a, k) for k in ("main", "perturbations", "fewshot") if getattr(a, k)}
    # checked before the library's diagnostics run (they take a while)
    losses = [load_prompt_losses(f) for f in a.prompt_losses or []]
    choices = [load_chunk_choice(f) for f in a.chunk_choice or []]
    if a.ablation_blocks:
        check_blocks(a.ablation_blocks)
    extra = {}
    if a.library:
        from mapvla.experiments.diagnostics import library_report_extras

        extra = library_report_extras(a.library)
    if losses:
        extra["prompt_losses"] = losses
    if choices:
        extra["chunk_choice"] = choices
    write_report(a.out, sections, a.command_line, extra=extra, ablation_blocks=a.ablation_blocks)
    print(f"report: {Path(a.out) / 'report.md'}")


def cmd_run(a: argparse.Namespace) -> None:
    from mapvla.experiments.pipeline import PRESETS, RunConfig, run

    base = PRESETS[a.preset]
    cfg = dataclass_from_args(RunConfig, a, "run", base)
    run(cfg, a.command_line)


def cmd_diagnose(a: argparse.Namespace) -> None:
    from mapvla.experiments.diagnostics import library_diagnostics

    if (a.data is None) != (a.policy is None):
        raise UserError("--data and --policy go together (the prompts' losses on those demonstrations)")
    if a.chunk_choice and a.data is None:
        raise UserError("--chunk-choice replays demonstrations: give them with --data and --policy")
    if a.replan < 1:
        raise UserError(f"--replan must be >= 1, got {a.replan}")
    from mapvla.shared.checks import valid_noise_scale

    if not valid_noise_scale(a.noise_scale):
        raise UserError(f"--noise-scale {a.noise_scale:g}: must be a finite number >= 0")
    from mapvla.offline.library import MemoryLibrary

    lib = MemoryLibrary.load(a.library)  # once, for both the diagnostics and the prompt losses
    out = library_diagnostics(lib)
    if a.data is not None:
        from mapvla.experiments.diagnostics import prompt_losses_on_demos
        from mapvla.policies import load_policy, resolve_device

        policy = load_policy(a.policy, device=resolve_device(a.device))
        lib.check_policy(policy.fingerprint(), where=str(a.library))  # as MemoryLibrary.load(fingerprint=) says it
        ds = _open_dataset(a.data)
        ids = list(a.episodes) if a.episodes else list(ds.episode_indices)
        eps = [ds.episode(i, images=True, resize=policy.frame_transform()) for i in ids]
        # by default what the prompts were tuned on: at noise scale 0 the flow loss is degenerate (x_tau reveals
        # the target), so a chunk-tuned library is measured on its chunks
        objective = a.objective or str((lib.settings.get("tune") or {}).get("objective", "flow"))
        losses = prompt_losses_on_demos(
            policy, lib, eps, noise_scale=a.noise_scale, objective=objective, granularities=tuple(a.granularities)
        )
        out["prompt_losses"] = dict(losses, dataset=str(a.data))
        if a.chunk_choice:
            from mapvla.experiments.chunk_choice import chunk_choice_markdown, chunk_choice_on_demos

            cc = chunk_choice_on_demos(
                policy, lib, eps, replan=a.replan, noise=a.noise, prompts=a.prompts, noise_scale=a.noise_scale
            )
            cc = dict(cc, dataset=str(a.data), library=str(a.library), policy=str(a.policy))
            out["chunk_choice"] = cc
            print(chunk_choice_markdown(cc), file=sys.stderr)
    print(json.dumps(out, indent=2))
    if a.out:
        Path(a.out).write_text(json.dumps(out, indent=2), encoding="utf-8")


def _collect_args(s: argparse.ArgumentParser) -> None:
    from mapvla.data.lerobot import VideoConfig
    from mapvla.experts.collect import CollectConfig
    from mapvla.shared.schema import CAMERAS

    s.add_argument("--tasks", type=int, nargs="+", required=True)
    s.add_argument("--demos-per-task", type=int, default=40)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--suite", default="libero_10")
    s.add_argument("--image-size", type=int, default=128)
    s.add_argument("--cameras", nargs="+", default=list(CAMERAS))
    s.add_argument("--workers", type=int, default=2, help="worker processes (0: run in this process)")
    s.add_argument("--max-attempts", type=int, default=None, help="per task (default 2 * demos + 10)")
    s.add_argument("--give-up-after", type=int, default=20)
    s.add_argument("--max-steps", type=int, default=None, help="expert step cap (default: the suite's)")
    s.add_argument(
        "--action-noise",
        type=float,
        default=CollectConfig.action_noise,
        help="std of the perturbation of executed position actions (recorded actions stay the expert's); 0: off",
    )
    s.add_argument("--keep-failed", action="store_true", help="also keep unsuccessful episodes")
    s.add_argument("--no-sim-states", action="store_true", help="do not save per-frame simulator states")
    s.add_argument("--crf", type=int, default=VideoConfig.crf)
    s.add_argument("--gop", type=int, default=VideoConfig.gop)
    s.add_argument("--assemble-only", action="store_true", help="rebuild the dataset from the staged episodes")
    s.add_argument("--clean-staging", action="store_true", help="delete the staging folder after assembly")
    s.add_argument("--out", required=True)
    s.add_argument("--no-progress", action="store_true")
    s.add_argument(
        "--backend",
        choices=["inline", "process", "ray"],
        default=CollectConfig.backend,
        help="where the workers run (default: process)",
    )
    s.add_argument(
        "--ray.address", "--ray-address", dest="ray_address", default=None, help="backend ray: a cluster address"
    )
    s.add_argument(
        "--retries", type=int, default=CollectConfig.retries, help="extra runs of an attempt whose worker died"
    )
    s.add_argument("--task-backend", default=CollectConfig.task_backend, help="module:Class running one task (tests)")


def cmd_collect(a: argparse.Namespace) -> None:
    import shutil
    import time
    from dataclasses import replace

    from mapvla.data.lerobot import VideoConfig
    from mapvla.experts.collect import STAGING, CollectConfig, assemble, collect

    config = CollectConfig(
        out=a.out,
        tasks=tuple(a.tasks),
        demos_per_task=a.demos_per_task,
        seed=a.seed,
        suite=a.suite,
        image_size=a.image_size,
        cameras=tuple(a.cameras),
        workers=a.workers,
        max_attempts=a.max_attempts,
        give_up_after=a.give_up_after,
        max_steps=a.max_steps,
        action_noise=a.action_noise,
        keep_failed=a.keep_failed,
        sim_states=not a.no_sim_states,
        video=replace(VideoConfig(), crf=a.crf, gop=a.gop),
        progress=not a.no_progress,
        task_backend=a.task_backend,
        backend=a.backend,
        ray_address=a.ray_address,
        retries=a.retries,
        command=a.command_line,
    )
    t0 = time.time()
    manifest = assemble(a.out, config=config) if a.assemble_only else collect(config)
    if a.clean_staging:
        shutil.rmtree(Path(a.out) / STAGING, ignore_errors=True)
    size = manifest["size"]
    print(
        f"{a.out}: {size['episodes']} episodes, {size['frames']} frames, {size['bytes'] / 2**20:.1f} MiB "
        f"({size['bytes_per_frame']} bytes/frame); attempts {manifest['attempts']}, success rate "
        f"{manifest['attempt_success_rate']}; {time.time() - t0:.0f} s; PSNR {manifest['psnr_db']}",
        flush=True,
    )
    for t, s in manifest["tasks"].items():
        print(f"  task {t}: kept {s['kept']}/{s['target']}, attempts {s['attempts']}, successes {s['successes']}")


def _experts_args(s: argparse.ArgumentParser) -> None:
    s.add_argument("--suite", default="libero_10")
    s.add_argument("--tasks", type=int, nargs="+", required=True, help="task ids whose expert is measured")
    s.add_argument("--trials", type=int, default=50, help="init states 0..trials-1 of each task")
    s.add_argument("--seed", type=int, default=0, help="seed of the fixture placements and the expert's motion")
    s.add_argument("--out", default="results/experts.json", help="results file (figures are merged into it)")


def cmd_experts(a: argparse.Namespace) -> None:
    from mapvla.experts.measure import measure_experts

    measure_experts(a.suite, a.tasks, a.trials, a.seed, a.out, a.command_line)


def _convert_hdf5_args(s: argparse.ArgumentParser) -> None:
    s.add_argument("files", nargs="+", help="LIBERO *_demo.hdf5 files (one task each)")
    s.add_argument("--out", required=True, help="dataset folder to write")
    s.add_argument("--suite", default=None, help="suite the files belong to (default: from the file names)")
    s.add_argument("--task-ids", type=int, nargs="*", default=None, help="task id of each file, in order")
    s.add_argument("--drop-noops", action="store_true", help="drop no-op steps (the OpenVLA rule for human demos)")
    s.add_argument("--align", default="shift", choices=["shift", "none"], help="state/action alignment of the files")
    s.add_argument("--overwrite", action="store_true", help="replace an existing dataset folder")


def cmd_convert_hdf5(a: argparse.Namespace) -> None:
    from mapvla.data.hdf5 import convert_libero_hdf5

    summary = convert_libero_hdf5(
        a.files,
        a.out,
        suite=a.suite,
        task_ids=a.task_ids,
        align=a.align,
        drop_noops=a.drop_noops,
        overwrite=a.overwrite,
    )
    print(json.dumps(summary, indent=2))


def _missing_extra(extra: str, e: ImportError) -> None:
    raise UserError(f"this command needs the {extra!r} extra ({e}); install it with: pip install 'mapvla[{extra}]'")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="mapvla", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser("run", help="the whole pipeline: collect, train, build memory, evaluate, report")
    from mapvla.experiments.pipeline import PRESETS, RunConfig

    s.add_argument("--preset", choices=sorted(PRESETS), default="demo", help="starting configuration (default: demo)")
    add_dataclass_args(s, RunConfig, "run")
    s.set_defaults(func=cmd_run)

    s = sub.add_parser("collect", help="collect scripted-expert demonstrations on LIBERO (parallel, resumable)")
    _collect_args(s)
    s.set_defaults(func=cmd_collect)

    s = sub.add_parser("experts", help="measure the scripted experts over the evaluation init states")
    _experts_args(s)
    s.set_defaults(func=cmd_experts)

    s = sub.add_parser("convert-hdf5", help="convert LIBERO HDF5 demo files to a LeRobot v3.0 dataset")
    _convert_hdf5_args(s)
    s.set_defaults(func=cmd_convert_hdf5)

    s = sub.add_parser("train", help="train the built-in pi0-style base policy on a dataset")
    s.add_argument("--data", required=True, help="LeRobot v3.0 dataset folder")
    s.add_argument("--out", required=True, help="run folder (checkpoint/, train_state/, log.jsonl, loss.png)")
    s.add_argument("--tasks", type=int, nargs="*", help="benchmark task ids to train on (default: all)")
    s.add_argument("--demos-per-task", type=int, default=None, help="first N demos of each task (few-shot)")
    s.add_argument(
        "--holdout-per-task", type=int, default=4, help="last N demos of each task held out (0: none; held-out loss)"
    )
    s.add_argument("--no-resume", action="store_true", help="start over even if the run folder has a state")
    _policy_train_args(s)
    s.set_defaults(func=cmd_train)

    s = sub.add_parser("build-memory", help="segment, align and tune prompts; write the memory library")
    s.add_argument("--policy", required=True, help="policy checkpoint folder")
    s.add_argument("--data", required=True, help="LeRobot v3.0 dataset folder")
    s.add_argument("--out", required=True, help="memory library folder")
    s.add_argument("--tasks", type=int, nargs="*")
    s.add_argument("--demos-per-task", type=int, default=None)
    s.add_argument(
        "--holdout-per-task", type=int, default=4, help="last N demos of each task held out of tuning (its eval)"
    )
    s.add_argument("--device", default="cpu", help="torch device for the policy: cpu (default), cuda[:N], mps, auto")
    s.add_argument("--no-progress", action="store_true", help="no progress bars (logs of background runs)")
    s.add_argument(
        "--start-from",
        default=None,
        metavar="LIBRARY",
        help="a library for the same policy: take its prompts coarser than the finest tuned here instead of "
        "tuning them (needs --memory.prompt_init coarser; e.g. its universal prompt for --memory.granularities "
        "task stage)",
    )
    from mapvla.offline.build import MemoryConfig

    add_dataclass_args(s, MemoryConfig, "memory")
    s.set_defaults(func=cmd_build_memory)

    s = sub.add_parser("evaluate", help="evaluate policy variants on a suite (parallel, resumable)")
    s.add_argument("--policy", help="policy checkpoint folder (or a LeRobot pretrained folder)")
    s.add_argument("--library", default=None)
    s.add_argument(
        "--modes",
        nargs="+",
        default=["base", "mapvla"],
        choices=["base", "universal", "task", "stage", "mapvla"],
    )
    s.add_argument("--perturbations", nargs="+", default=["none"])
    from mapvla.offline.tuning import OBJECTIVES
    from mapvla.online.augmented import FIRST_PASS, NOISE, NORMALIZE, PROMPTS

    s.add_argument("--temperature", type=float, default=1.0, help="ensembling temperature (mapvla; paper: 1)")
    s.add_argument(
        "--normalize",
        nargs="+",
        default=["none"],
        choices=NORMALIZE,
        help="ensemble distance (mapvla): none (the paper) and/or action_std (each dimension over the demos' "
        "action std); several give one paired variant each",
    )
    s.add_argument(
        "--noise",
        default="shared",
        choices=NOISE,
        help="mapvla's two passes: one noise draw for both (the default: the blend compares the prompts) or one "
        "each (the blend also chooses between two samples); independent makes the variant mapvla+independent",
    )
    s.add_argument(
        "--first-pass",
        default="base",
        choices=FIRST_PASS,
        help="mapvla's first pass: the base prefix (the paper) or prompted (a control: both passes get the stage "
        "prompt; with --noise independent --temperature 1e9, the stage prompt's two samples averaged); prompted "
        "makes the variant mapvla+both",
    )
    s.add_argument(
        "--noise-scale",
        type=float,
        default=1.0,
        help="the policy's initial flow noise multiplied by this, in every mode (1: its own sampler; 0: every "
        "sample from the prior's mean); another value makes every variant NAME+nsVALUE (base+ns0.5)",
    )
    s.add_argument(
        "--prompts",
        nargs="+",
        default=["library"],
        choices=PROMPTS,
        help="prompts of the memory modes: library (the tuned ones) and/or random (a control: each prompt a random "
        "direction of the same norm per token); several give one paired variant each (e.g. mapvla+random)",
    )
    s.add_argument(
        "--tag",
        default=None,
        help="suffix of the memory-mode variant names (mapvla+TAG, stage+TAG): another library or policy as its "
        "own paired variant in a folder that already holds mapvla",
    )
    s.add_argument("--workers", type=int, default=2, help="parallel workers, one CPU thread each (0: in this process)")
    s.add_argument("--backend", choices=["process", "inline", "ray"], default="process", help="where workers run")
    s.add_argument(
        "--ray.address", "--ray-address", dest="ray_address", default=None, help="existing Ray cluster (default: local)"
    )
    s.add_argument(
        "--retries", type=int, default=2, help="reruns of an episode whose worker died (then an error record)"
    )
    s.add_argument("--server", default=None, help="ws://HOST:PORT of a mapvla serve: evaluate through the socket")
    s.add_argument(
        "--device", default="cpu", help="torch device of every worker's policy: cpu (default), cuda[:N], mps, auto"
    )
    s.add_argument("--out", required=True, help="evaluation folder (episodes.jsonl is appended to)")
    s.add_argument("--no-progress", action="store_true", help="no progress bar (logs of background runs)")
    from mapvla.eval.runner import Protocol

    add_dataclass_args(s, Protocol, "protocol")
    s.set_defaults(func=cmd_evaluate)

    s = sub.add_parser(
        "gate-prompts",
        help="keep each finer prompt only where it does not lose to its coarser one in a closed-loop screen",
    )
    s.add_argument("--library", required=True, help="the memory library to gate")
    s.add_argument(
        "--screen",
        required=True,
        help="an evaluation folder with the base and every granularity of --library (mapvla evaluate --modes base "
        "universal task stage) on init states no evaluation uses",
    )
    s.add_argument("--out", required=True, help="folder of the gated library (new)")
    s.add_argument(
        "--min-deficit",
        type=float,
        default=0.3,
        help="a prompt is replaced by its coarser one when its screen success rate is this much below (in (0, 1]; "
        "0.3: 2 of 5 episodes per task)",
    )
    s.set_defaults(func=cmd_gate_prompts)

    s = sub.add_parser("report", help="write report.md, experiment.json and plots from evaluation folders")
    s.add_argument("--main")
    s.add_argument("--perturbations")
    s.add_argument("--fewshot")
    s.add_argument("--library", help="memory library: adds its segmentation and retrieval diagnostics")
    s.add_argument(
        "--ablation-blocks",
        nargs="+",
        metavar="FOLDER",
        help="one more ablation evaluated in blocks, one folder per machine: its ladder pooled pair by pair, each "
        "pair inside its folder (section 2)",
    )
    s.add_argument(
        "--prompt-losses",
        nargs="+",
        metavar="FILE",
        help="files of mapvla diagnose --policy --data --out: the prompts' losses on those demonstrations",
    )
    s.add_argument(
        "--chunk-choice",
        nargs="+",
        metavar="FILE",
        help="files of mapvla diagnose --chunk-choice --out: the ensemble's choice scored open loop",
    )
    s.add_argument("--out", required=True)
    s.set_defaults(func=cmd_report)

    s = sub.add_parser("serve", help="serve a policy (with its memory) over openpi's websocket protocol")
    try:
        from mapvla.serving import command as serve_command
    except ImportError as e:  # the serve extra (msgpack, websockets) is optional: say so when it is used
        s.add_argument("rest", nargs=argparse.REMAINDER)
        s.set_defaults(func=lambda a, e=e: _missing_extra("serve", e))
    else:
        serve_command.add_arguments(s)
        s.set_defaults(func=serve_command.run)

    s = sub.add_parser(
        "diagnose",
        help="segmentation agreement and stage-retrieval accuracy of a library; with --policy and --data, "
        "its prompts' losses on those demos",
    )
    s.add_argument("--library", required=True)
    s.add_argument("--out")
    s.add_argument("--policy", help="with --data: the library's policy, for its prompts' losses on those demos")
    s.add_argument("--data", help="demonstrations (a dataset folder) to measure the prompts on")
    s.add_argument("--episodes", type=int, nargs="*", help="episode indices of --data (default: all)")
    s.add_argument("--device", default="cpu", help="torch device for the policy (cpu, cuda[:N], mps, auto)")
    s.add_argument(
        "--chunk-choice",
        action="store_true",
        help="with --data (held-out demos): replay them open loop through the full method and score the "
        "ensemble's choice between base and prompted chunk against the demonstrator's actions",
    )
    s.add_argument("--replan", type=int, default=5, help="--chunk-choice: frames between queries (as evaluated)")
    s.add_argument(
        "--noise",
        choices=NOISE,
        default="shared",
        help="--chunk-choice: one noise draw for the base and prompted passes (the default) or one each",
    )
    s.add_argument(
        "--prompts",
        choices=PROMPTS,
        default="library",
        help="--chunk-choice: the library's prompts (the default) or a control (random: same-norm random ones; "
        "zero: none, so that only the choice between two samples is left)",
    )
    s.add_argument(
        "--noise-scale",
        type=float,
        default=1.0,
        help="the policy's flow noise multiplied by this, in the prompts' losses (--data) and in --chunk-choice's "
        "samples (1: its own sampler; 0: none; a library tuned at S is measured at S)",
    )
    s.add_argument(
        "--objective",
        choices=OBJECTIVES,
        default=None,
        help="the prompts' losses (--data): flow (the flow-matching loss) or chunk (the squared error of the "
        "sampled chunk); default: the objective the library's prompts were tuned with",
    )
    s.add_argument(
        "--granularities",
        nargs="+",
        choices=("universal", "task", "stage"),
        default=["universal", "task", "stage"],
        help="the prompts' losses (--data): only these granularities (default: all the library has)",
    )
    s.set_defaults(func=cmd_diagnose)
    return p


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser().parse_args(argv)
    args.command_line = " ".join(["mapvla", *argv])  # recorded in what the command writes (its provenance)
    try:
        args.func(args)
    except UserError as e:
        # a mistake in what was asked for or handed in: one line that names it, no traceback
        print(f"mapvla {args.command}: error: {e}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()
