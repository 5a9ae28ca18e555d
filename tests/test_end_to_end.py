"""The real pipeline on real (tiny) data: a 3-demo LIBERO dataset collected by ``mapvla collect``.

tests/data/libero10_tiny was made with
``mapvla collect --tasks 0 --demos-per-task 3 --seed 123 --image-size 32 --workers 0 --no-sim-states
--clean-staging --out tests/data/libero10_tiny``.
"""

from pathlib import Path

import numpy as np
import pytest

from mapvla.data.lerobot import open_dataset
from mapvla.envs.base import Observation
from mapvla.offline.build import MemoryConfig, build_memory
from mapvla.offline.library import MemoryLibrary
from mapvla.offline.tuning import TuneConfig
from mapvla.online.augmented import AugmentConfig, MemoryAugmentedPolicy
from mapvla.policies import load_policy
from mapvla.policies.pi0tiny import Pi0TinyConfig
from mapvla.policies.pi0tiny.processing import frame_resize
from mapvla.policies.pi0tiny.training import TrainConfig, read_log, train_policy

DATA = Path(__file__).parent / "data" / "libero10_tiny"
CFG = Pi0TinyConfig(
    image_size=16,
    conv_channels=(8, 16),
    width=32,
    expert_width=32,
    depth=2,
    heads=2,
    action_horizon=4,
    max_lang_tokens=8,
    vocab_size=64,
    num_inference_steps=3,
)


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    root = tmp_path_factory.mktemp("e2e")
    ds = open_dataset(DATA)
    frames = ds.load_frames(resize=frame_resize(CFG.image_size), cameras=CFG.cameras)
    train_policy(
        frames,
        root / "policy",
        CFG,
        TrainConfig(steps=60, batch_size=16, lr=2e-3, warmup_steps=5, checkpoint_every=60, log_every=10),
        progress=False,
    )
    policy = load_policy(root / "policy" / "checkpoint", device="cpu")
    episodes = [ds.episode(i, images=True, resize=policy.frame_transform()) for i in ds.episode_indices]
    build_memory(
        policy,
        episodes,
        root / "memory",
        MemoryConfig(tune=TuneConfig(steps=20, batch_size=8)),
        progress=False,
    )
    return root, ds, policy, episodes


def test_prompt_losses_on_demonstrations(pipeline, tmp_path):
    """``mapvla diagnose --policy --data``: the library's prompts against the base on given demos, same draws."""
    import json

    from mapvla.cli import main

    root = pipeline[0]
    out = tmp_path / "d.json"
    argv = ["diagnose", "--library", str(root / "memory"), "--policy", str(root / "policy" / "checkpoint")]
    main([*argv, "--data", str(DATA), "--episodes", "0", "2", "--out", str(out)])
    pl = json.loads(out.read_text())["prompt_losses"]
    assert pl["episodes"] == [0, 2] and set(pl) >= {"stage", "task", "universal", "frames"}
    st = pl["stage"]
    assert st["rel_change"] == pytest.approx(st["prompted_loss"] / st["base_loss"] - 1, rel=1e-4)
    assert st["ci95"][0] <= st["rel_change"] <= st["ci95"][1] and st["ci95"][0] < st["ci95"][1]
    assert st["prompts_evaluated"] > 0 and set(st["per_task"]) == {"libero_10/0"}
    assert "noise_scale" not in pl and "objective" not in pl  # the library was tuned on the flow loss
    # per task for every granularity (the universal prompt is one prompt across tasks)
    assert all(set(pl[g]["per_task"]) == {"libero_10/0"} for g in ("stage", "task", "universal"))
    u = pl["universal"]
    assert u["per_task"]["libero_10/0"] == pytest.approx(u["rel_change"], rel=1e-4)  # one task: the same ratio
    # at a noise scale (a library tuned at S is measured at S): recorded, and other losses on the same frames
    main([*argv, "--data", str(DATA), "--episodes", "0", "2", "--noise-scale", "0", "--out", str(out)])
    pl0 = json.loads(out.read_text())["prompt_losses"]
    assert pl0["noise_scale"] == 0.0 and pl0["stage"]["eval_frames"] == st["eval_frames"]
    assert pl0["stage"]["base_loss"] != pytest.approx(st["base_loss"], rel=1e-3)
    # the sampled chunk's error instead of the flow loss: recorded, on the same frames, another loss
    main([*argv, "--data", str(DATA), "--episodes", "0", "2", "--objective", "chunk", "--out", str(out)])
    plc = json.loads(out.read_text())["prompt_losses"]
    assert plc["objective"] == "chunk" and plc["stage"]["eval_frames"] == st["eval_frames"]
    assert plc["stage"]["base_loss"] != pytest.approx(st["base_loss"], rel=1e-3)
    main([*argv, "--data", str(DATA), "--episodes", "0", "--granularities", "universal", "--out", str(out)])
    plu = json.loads(out.read_text())["prompt_losses"]
    assert "universal" in plu and "stage" not in plu and "task" not in plu
    with pytest.raises(SystemExit):  # --data without --policy: one line, exit 2
        main(["diagnose", "--library", str(root / "memory"), "--data", str(DATA)])


def test_chunk_choice_on_a_heldout_demonstration(pipeline, tmp_path, capsys):
    """``mapvla diagnose --chunk-choice``: a memory of demos 0 and 1, demo 2 replayed open loop through it; the
    library's own demos are refused in one line."""
    import json

    from mapvla.cli import main

    root, _, policy, episodes = pipeline
    build_memory(
        policy, episodes[:2], tmp_path / "mem", MemoryConfig(tune=TuneConfig(steps=10, batch_size=8)), progress=False
    )
    out = tmp_path / "d.json"
    ck = str(root / "policy" / "checkpoint")
    argv = ["diagnose", "--library", str(tmp_path / "mem"), "--policy", ck, "--data", str(DATA), "--chunk-choice"]
    main([*argv, "--episodes", "2", "--out", str(out)])
    cc = json.loads(out.read_text())["chunk_choice"]
    assert cc["library"] == str(tmp_path / "mem") and cc["policy"] == ck
    assert cc["episodes"] == [2] and cc["replan"] == 5 and cc["queries"] == len(range(0, len(episodes[2]) - 3, 5))
    from mapvla.experiments.chunk_choice import DERIVED, SOURCES

    assert set(cc["error"]) == set(SOURCES + DERIVED)
    assert "oracle choice" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([*argv, "--episodes", "1"])
    assert "episode 1 is demonstration 1 of the library's task" in capsys.readouterr().err


def test_dataset_is_real_libero(pipeline):
    _, ds, _, episodes = pipeline
    assert len(ds) == 3 and all(ep.task_id == 0 and ep.suite == "libero_10" for ep in episodes)
    assert all(ep.stages is not None and ep.stage_names for ep in episodes)


def test_training_learns(pipeline):
    root = pipeline[0]
    log = read_log(root / "policy" / "log.jsonl")
    assert log[-1]["loss"] < log[0]["loss"]


def test_library_round_trip_and_replay(pipeline):
    root, _, policy, episodes = pipeline
    lib = MemoryLibrary.load(root / "memory", fingerprint=policy.fingerprint())
    task = lib.tasks[0]
    assert task.num_demos == 3 and task.num_stages >= 2 and task.true_stages is not None
    agent = MemoryAugmentedPolicy(policy, lib, AugmentConfig(mode="mapvla"))
    ep = episodes[0]
    agent.reset(0, seed=0)
    alphas = []
    for t in range(len(ep)):
        if t % 5:
            agent.observe(ep.states[t])
            continue
        obs = Observation(ep.states[t], ep.instruction, {c: v[t] for c, v in ep.images.items()})
        chunk = agent.act(obs)
        assert chunk.shape == (CFG.action_horizon, 7) and np.all(np.isfinite(chunk))
        info = agent.last_info
        alphas.append(info["alpha"])
        # alpha is the paper's softmax of the logged distances (T = 1): memory weight 1 / (1 + e^(d_mem - d_base))
        assert info["alpha"] == pytest.approx(1 / (1 + np.exp(info["d_mem"] - info["d_base"])), rel=1e-6, abs=1e-9)
        assert sum(info["d_mem_dims"]) == pytest.approx(info["d_mem"]) and info["d_base_dims"][-1] == pytest.approx(
            info["d_base_gripper"]
        )
    assert agent.stage == task.num_stages - 1  # replaying a demonstration reaches its last stage
    assert len(set(np.round(alphas, 6))) > 1  # the weight moves with the chunks' agreement, it is not constant


@pytest.mark.libero
def test_evaluate_resume_and_report_in_libero(pipeline, tmp_path):
    from mapvla.eval.runner import Protocol, Variant, evaluate, read_episodes
    from mapvla.experiments.report import write_report

    root = pipeline[0]
    variants = [
        Variant("base", str(root / "policy" / "checkpoint"), "base"),
        Variant("mapvla", str(root / "policy" / "checkpoint"), "mapvla", str(root / "memory")),
    ]
    proto = Protocol(tasks=(0,), trials=1, seeds=(7,), max_steps=12, image_size=32)
    eps = evaluate(variants, proto, tmp_path / "eval", workers=0, progress=False)
    assert sorted(e["variant"] for e in eps) == ["base", "mapvla"]
    assert all(e["steps"] == 12 and e["queries"] == 3 for e in eps)  # replan 5: queries at steps 0, 5, 10
    mv = next(e for e in eps if e["variant"] == "mapvla")
    assert len(mv["alphas"]) == 3 and len(mv["stages"]) == 3
    again = evaluate(variants, proto, tmp_path / "eval", workers=0, progress=False)  # resume: nothing left
    assert len(again) == 2 and len(read_episodes(tmp_path / "eval" / "episodes.jsonl")) == 2
    data = write_report(tmp_path / "report", {"main": tmp_path / "eval"}, "pytest")
    assert "main" in data["sections"] and (tmp_path / "report" / "report.md").exists()


@pytest.mark.libero
def test_a_fewshot_run_trains_its_own_base_and_memory_and_pairs_them(pipeline, tmp_path):
    from mapvla.eval.runner import Protocol, read_episodes
    from mapvla.experiments.pipeline import RunConfig, run

    root = pipeline[0]
    cfg = RunConfig(
        workdir=str(tmp_path / "run"),
        data=str(DATA),
        tasks=(0,),
        holdout_per_task=1,  # 3 demos: 2 for training, 1 held out
        workers=0,
        policy_checkpoint=str(root / "policy" / "checkpoint"),
        library=str(root / "memory"),
        policy=CFG,
        train=TrainConfig(steps=10, batch_size=8, warmup_steps=2, checkpoint_every=10, log_every=5),
        memory=MemoryConfig(tune=TuneConfig(steps=5, batch_size=4)),
        experiments=("fewshot",),
        fewshot=(1,),
        fewshot_protocol=Protocol(tasks=(0,), trials=1, seeds=(7,), max_steps=6, image_size=32),
        videos=0,
    )
    data = run(cfg, command="pytest")
    info = (tmp_path / "run" / "fewshot" / "1" / "policy" / "checkpoint" / "config.json").read_text()
    assert '"demos_per_task": 1' in info  # the few-shot base saw one demo of the task
    lib = (tmp_path / "run" / "fewshot" / "1" / "memory" / "library.json").read_text()
    assert '"demos_per_task": 1' in lib
    eps = read_episodes(tmp_path / "run" / "eval" / "fewshot" / "episodes.jsonl")
    assert sorted(e["variant"] for e in eps) == ["base@1shot", "mapvla@1shot"]
    assert list(data["paired_fewshot"]) == ["mapvla@1shot vs base@1shot"]


def test_library_diagnostics_reach_the_report(pipeline, tmp_path):
    from mapvla.experiments.diagnostics import diagnostics_markdown, library_diagnostics
    from mapvla.experiments.report import write_report

    root = pipeline[0]
    diag = library_diagnostics(root / "memory")
    key = next(iter(diag["segmentation"]))
    seg, ret = diag["segmentation"][key], diag["retrieval"][key]
    assert seg["num_stages"] >= 2 and 0 <= seg["accuracy"] <= 1
    # the library's own demos retrieve their own stages well (leave-one-demo-out): a broken retrieval or
    # a label misalignment drops this far below
    assert ret["aligned"] >= 0.6 and ret["aligned_within_one"] >= 0.95, ret  # retrieval is never far off
    md = diagnostics_markdown(diag)
    assert md.count("\n|") == 3  # header, rule, one task
    data = write_report(tmp_path / "r", {}, "pytest", extra={"diagnostics": diag, "diagnostics_markdown": md})
    text = (tmp_path / "r" / "report.md").read_text()
    assert "## 7. Diagnostics" in text and f"| {key} | {seg['num_stages']} |" in text
    assert data["diagnostics"]["segmentation"][key]["num_stages"] == seg["num_stages"]


def test_report_links_rollout_videos(tmp_path):
    from mapvla.experiments.report import write_report

    videos = [{"file": "rollout_task5_trial0_failure.mp4", "task": 5, "trial": 0, "success": False, "steps": 520}]
    write_report(tmp_path, {}, "pytest", extra={"videos": videos})
    text = (tmp_path / "report.md").read_text()
    assert "[rollout_task5_trial0_failure.mp4](rollout_task5_trial0_failure.mp4): task 5, trial 0, failure" in text


def test_library_report_extras_carry_diagnostics_action_std_and_tuning(pipeline):
    from mapvla.experiments.diagnostics import library_diagnostics, library_report_extras
    from mapvla.offline.library import MemoryLibrary
    from mapvla.online.augmented import task_action_std

    root = pipeline[0]
    extra = library_report_extras(root / "memory")
    assert extra["diagnostics"] == library_diagnostics(root / "memory")
    lib = MemoryLibrary.load(root / "memory")
    # the pipeline's memory holds libero_10 task 0: its std per action dimension, keyed by the benchmark id
    assert extra["action_std"] == {int(t.task_id): task_action_std(t.actions).tolist() for t in lib.tasks}
    assert list(extra["action_std"]) == [0] and len(extra["action_std"][0]) == 7
    assert ("tuning_report" in extra) == (root / "memory" / "tuning_report.json").exists()
