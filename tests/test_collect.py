"""Demonstration collection: seeds, staging, resume, failures, the manifest; and one real LIBERO run."""

from __future__ import annotations

import importlib.util
import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest

from mapvla.cli import main
from mapvla.data.lerobot import dataset_checksum, open_dataset
from mapvla.envs.libero.env import SimulatorError
from mapvla.experts.collect import (
    ATTEMPTS_JSON,
    MANIFEST,
    STAGING,
    CollectConfig,
    CollectError,
    assemble,
    attempt_seed,
    collect,
)
from mapvla.experts.record import ExpertEpisode

HAVE_LIBERO = importlib.util.find_spec("libero") is not None


class FakeBackend:
    """A task whose outcome per attempt is scripted by env seed: 'ok', 'fail', 'crash' (simulator error),
    'interrupt' (KeyboardInterrupt, as from Ctrl-C). Task 7 never succeeds; task 99 cannot be built."""

    plan: dict[int, str] = {}
    calls: list[tuple[int, int]] = []
    noise: list[float] = []

    def __init__(self, suite, task_id, image_size, cameras, max_steps):
        if task_id == 99:
            raise KeyError("no scripted expert for libero_10 task 99")
        self.task, self.size, self.cameras = task_id, image_size, list(cameras)
        self.instruction = f"fake task {task_id}"
        self.expert_name = "FakeExpert"

    def run(self, env_seed, rng, action_noise=0.0):
        # the kill plan travels in the environment: worker processes import this module afresh
        kills = dict(k.split("=") for k in os.environ.get("FAKE_COLLECT_KILL", "").split(",") if k)
        if str(env_seed) in kills:
            mark = Path(os.environ["FAKE_COLLECT_MARKS"]) / str(env_seed)
            if kills[str(env_seed)] == "always" or not mark.exists():
                mark.touch()
                os.kill(os.getpid(), signal.SIGKILL)  # as a hard simulator crash takes its worker down
        FakeBackend.calls.append((self.task, env_seed))
        FakeBackend.noise.append(action_noise)
        what = FakeBackend.plan.get(env_seed, "fail" if self.task == 7 else "ok")
        if what == "crash":
            raise SimulatorError(f"libero_10 task {self.task}: simulator failed: boom")
        if what == "interrupt":
            raise KeyboardInterrupt
        t = int(rng.integers(6, 10))
        r = np.random.default_rng(env_seed)
        return ExpertEpisode(
            success=what == "ok",
            steps=t + 3,
            stage_names=["grasp", "place"],
            states=r.normal(size=(t, 8)).astype(np.float32),
            actions=r.uniform(-1, 1, (t, 7)).astype(np.float32),
            stages=(np.arange(t) >= t // 2).astype(np.int64),
            eef_pos=r.normal(size=(t, 3)).astype(np.float32),
            eef_quat=r.normal(size=(t, 4)).astype(np.float32),
            gripper_qpos=r.normal(size=(t, 2)).astype(np.float32),
            sim_states=[np.full(5, float(k) + env_seed % 97) for k in range(t)],
            goal_progress=[[k > t // 2, False] for k in range(t)],
        )

    def render(self, sim_states):
        yy, xx = np.mgrid[0 : self.size, 0 : self.size]
        out = {}
        for c, cam in enumerate(self.cameras):
            frames = []
            for s in sim_states:
                v = float(s[0])
                img = np.stack([(xx * 4 + v * 7) % 256, (yy * 4 + 40 * c) % 256, np.full_like(xx, 90 + c * 50)], -1)
                frames.append(img.astype(np.uint8))
            out[cam] = np.stack(frames)
        return out

    def close(self):
        pass


BACKEND = f"{FakeBackend.__module__}:FakeBackend"


@pytest.fixture(autouse=True)
def _reset_fake():
    FakeBackend.plan = {}
    FakeBackend.calls = []
    FakeBackend.noise = []
    yield


def config(out, **kw) -> CollectConfig:
    base = dict(
        out=str(out),
        tasks=(0, 1),
        demos_per_task=3,
        seed=0,
        image_size=16,
        workers=0,
        task_backend=BACKEND,
        progress=False,
    )
    base.update(kw)
    return CollectConfig(**base)


def test_attempt_seeds_are_deterministic_and_distinct():
    seeds = {attempt_seed(s, t, a) for s in range(3) for t in range(10) for a in range(100)}
    assert len(seeds) == 3000 and all(0 <= x < 2**31 for x in seeds)
    assert attempt_seed(0, 3, 5) == attempt_seed(0, 3, 5) != attempt_seed(1, 3, 5)


def test_collect_keeps_successes_and_records_failures(tmp_path):
    s = lambda a: attempt_seed(0, 0, a)  # noqa: E731
    FakeBackend.plan = {s(1): "fail", s(2): "crash"}
    manifest = collect(config(tmp_path / "ds"))
    ds = open_dataset(tmp_path / "ds")
    assert len(ds) == 6
    assert set(FakeBackend.noise) == {CollectConfig.action_noise}  # the executed-action noise reaches the expert
    t0 = ds.episodes_for_task(task_id=0)
    assert [ds.meta(i).seed for i in t0] == [s(0), s(3), s(4)]  # attempt 1 failed, attempt 2 crashed
    assert [ds.meta(i).meta["attempt"] for i in t0] == [0, 3, 4]
    assert all(m.success for m in ds.iter_meta()) and ds.meta(0).instruction == "fake task 0"
    ep = ds.episode(t0[1])
    assert ep.stage_names == ["grasp", "place"] and ep.images["wrist"].shape[1:] == (16, 16, 3)
    ex = ds.extras(t0[1])
    assert ex["sim_states"].shape == (len(ep), 5) and ex["goal_progress"].dtype == np.uint8

    attempts = json.loads((tmp_path / "ds" / ATTEMPTS_JSON).read_text())
    assert [(r["task"], r["attempt"]) for r in attempts] == [(0, a) for a in range(5)] + [(1, a) for a in range(3)]
    crash = attempts[2]
    assert not crash["success"] and "SimulatorError" in crash["error"] and "boom" in crash["error"]
    assert not attempts[1]["success"] and attempts[1]["error"] is None and attempts[1]["steps"] > 0

    t = manifest["tasks"]["0"]
    assert (t["kept"], t["attempts"], t["successes"], t["errors"], t["success_rate"]) == (3, 5, 3, 1, 0.6)
    assert manifest["attempts"] == 8 and manifest["attempt_success_rate"] == 0.75
    assert manifest["checksum_sha256"] == dataset_checksum(tmp_path / "ds")
    assert manifest["size"]["episodes"] == 6 and manifest["size"]["bytes_per_frame"] > 0
    assert manifest["psnr_db"]["agentview"]["episodes"] == 6
    for key in ("command", "code_version", "date", "machine", "software", "timing", "seed_rule"):
        assert key in manifest
    assert json.loads((tmp_path / "ds" / MANIFEST).read_text())["checksum_sha256"] == manifest["checksum_sha256"]
    assert manifest["software"]["mujoco"] != "absent" and manifest["runs"][-1]["software"] == manifest["software"]


def test_manifest_names_the_code_the_run_started_with(tmp_path, monkeypatch):
    # a collection takes hours; commits landing meanwhile must not relabel the code that ran
    import mapvla.experts.collect as collect_module

    # the checkout moves on once the first attempt has run (inline workers: the attempts run in this process)
    monkeypatch.setattr(
        collect_module, "code_version", lambda: "committed-later" if FakeBackend.calls else "started-with"
    )
    manifest = collect(config(tmp_path / "ds", tasks=(0,), demos_per_task=1))
    assert manifest["code_version"] == manifest["runs"][-1]["code_version"] == "started-with"
    # assembling alone reads the version then: nothing ran
    assert assemble(tmp_path / "ds")["runs"][-1]["code_version"] == "committed-later"


def test_rerun_skips_finished_attempts_and_extends(tmp_path):
    out = tmp_path / "ds"
    first = collect(config(out))
    n = len(FakeBackend.calls)
    again = collect(config(out))
    assert len(FakeBackend.calls) == n  # nothing ran again
    assert again["checksum_sha256"] == first["checksum_sha256"]
    assert len(again["runs"]) == 2 and again["runs"][1]["new_attempts"] == 0
    more = collect(config(out, tasks=(1,), demos_per_task=5))
    assert FakeBackend.calls[n:] == [(1, attempt_seed(0, 1, a)) for a in (3, 4)]
    ds = open_dataset(out)
    assert len(ds.episodes_for_task(task_id=0)) == 3 and len(ds.episodes_for_task(task_id=1)) == 5
    assert more["tasks"]["1"]["kept"] == 5


def test_interrupted_run_resumes_to_the_same_dataset(tmp_path):
    FakeBackend.plan = {attempt_seed(0, 1, 1): "interrupt"}
    with pytest.raises(KeyboardInterrupt):
        collect(config(tmp_path / "a"))
    staged = sorted(p.name for p in (tmp_path / "a" / STAGING).glob("task-*/attempt-*"))
    assert len(staged) == 4  # task 0's three and task 1's first survived
    assert not (tmp_path / "a/meta/info.json").exists()
    FakeBackend.plan = {}
    calls = len(FakeBackend.calls)
    resumed = collect(config(tmp_path / "a"))
    assert [c[0] for c in FakeBackend.calls[calls:]] == [1, 1]  # only task 1's attempts 1 and 2
    fresh = collect(config(tmp_path / "b"))
    # a mismatch names its files (one fresh-clone run saw the checksums differ once; this says where)
    assert resumed["checksum_sha256"] == fresh["checksum_sha256"], _differing_files(tmp_path / "a", tmp_path / "b")


def _differing_files(a: Path, b: Path) -> list[str]:
    """The files of two datasets whose contents differ, over the files the dataset checksum covers."""
    import hashlib

    from mapvla.data.lerobot.paths import _CHECKSUM_EXCLUDE, _dataset_files

    def digests(root: Path) -> dict[str, str]:
        return {
            p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in _dataset_files(root, _CHECKSUM_EXCLUDE)
        }

    da, db = digests(a), digests(b)
    return sorted(k for k in da.keys() | db.keys() if da.get(k) != db.get(k))


def test_attempt_cap_and_broken_expert(tmp_path):
    s = lambda a: attempt_seed(0, 0, a)  # noqa: E731
    FakeBackend.plan = {s(0): "fail", s(2): "fail"}
    manifest = collect(config(tmp_path / "ds", tasks=(0, 7), max_attempts=4, give_up_after=5))
    t0, t7 = manifest["tasks"]["0"], manifest["tasks"]["7"]
    assert (t0["attempts"], t0["kept"]) == (4, 2)  # capped at 4 attempts, 2 of 3 demos
    assert (t7["attempts"], t7["kept"], t7["successes"]) == (4, 0, 0)
    manifest = collect(config(tmp_path / "ds2", tasks=(7, 1), demos_per_task=30, give_up_after=5))
    assert manifest["tasks"]["7"]["attempts"] == 5  # gave up: no success in the first 5 attempts
    assert manifest["tasks"]["1"]["kept"] == 30


def test_task_that_cannot_be_built(tmp_path):
    manifest = collect(config(tmp_path / "ds", tasks=(99, 0)))
    assert manifest["tasks"]["99"]["attempts"] == 1 and manifest["tasks"]["0"]["kept"] == 3
    rec = json.loads((tmp_path / "ds" / ATTEMPTS_JSON).read_text())[-1]
    assert "no scripted expert" in rec["error"]
    with pytest.raises(CollectError, match="no episodes were collected"):
        collect(config(tmp_path / "none", tasks=(99,)))


def test_keep_failed_and_settings_mismatch(tmp_path):
    FakeBackend.plan = {attempt_seed(0, 0, 0): "fail"}
    collect(config(tmp_path / "ds", tasks=(0,), keep_failed=True))
    ds = open_dataset(tmp_path / "ds")
    assert [m.success for m in ds.iter_meta()] == [False, True, True]
    with pytest.raises(CollectError, match="image_size: staged 16 vs now 32"):
        collect(config(tmp_path / "ds", tasks=(0,), keep_failed=True, image_size=32))
    with pytest.raises(CollectError, match="no collection staged"):
        assemble(tmp_path / "elsewhere")


def test_killed_worker_attempt_is_retried_then_recorded_and_collection_goes_on(tmp_path, monkeypatch):
    s = lambda a: attempt_seed(0, 0, a)  # noqa: E731
    monkeypatch.setenv("FAKE_COLLECT_KILL", f"{s(1)}=once,{s(2)}=always")
    monkeypatch.setenv("FAKE_COLLECT_MARKS", str(tmp_path))
    manifest = collect(config(tmp_path / "ds", tasks=(0,), workers=2, retries=1))
    attempts = {r["attempt"]: r for r in json.loads((tmp_path / "ds" / ATTEMPTS_JSON).read_text())}
    assert sorted(attempts) == [0, 1, 2, 3]  # each attempt recorded once
    assert attempts[1]["staged"] and attempts[1]["success"]  # killed once, then done again
    assert not attempts[2]["success"] and "failed 2 times, its worker died" in attempts[2]["error"]
    ds = open_dataset(tmp_path / "ds")
    assert [ds.meta(i).meta["attempt"] for i in range(len(ds))] == [0, 1, 3]
    assert manifest["tasks"]["0"]["kept"] == 3
    # the same dataset as a collection where attempt 2 simply failed (the killed run left nothing behind)
    monkeypatch.delenv("FAKE_COLLECT_KILL")
    FakeBackend.plan = {s(2): "crash"}
    assert collect(config(tmp_path / "ref", tasks=(0,)))["checksum_sha256"] == manifest["checksum_sha256"]


def test_unknown_runner_backend_is_refused_first(tmp_path):
    with pytest.raises(CollectError, match="backend: 'dask' is unknown; allowed: inline, process, ray"):
        collect(config(tmp_path / "ds", backend="dask", workers=2))
    with pytest.raises(CollectError, match="retries: -1"):
        collect(config(tmp_path / "ds", retries=-1))
    assert not (tmp_path / "ds").exists()


def test_cli(tmp_path, capsys):
    out = tmp_path / "cli"
    argv = [
        "--tasks",
        "0",
        "--demos-per-task",
        "2",
        "--image-size",
        "16",
        "--workers",
        "0",
        "--out",
        str(out),
    ]
    main(["collect", *argv, "--task-backend", BACKEND, "--no-progress"])
    manifest = json.loads((out / "mapvla" / "manifest.json").read_text())
    assert manifest["size"]["episodes"] == 2
    assert "2 episodes" in capsys.readouterr().out
    assert manifest["command"].startswith("mapvla collect --tasks 0")
    main(["collect", *argv, "--task-backend", BACKEND, "--no-progress", "--assemble-only"])
    again = json.loads((out / "mapvla" / "manifest.json").read_text())
    assert again["checksum_sha256"] == manifest["checksum_sha256"]


# ----------------------------------------------------------------------------------------------- LIBERO
@pytest.mark.libero
@pytest.mark.skipif(not HAVE_LIBERO, reason="LIBERO is not installed")
def test_libero_two_episode_collection(tmp_path):
    cfg = CollectConfig(
        out=str(tmp_path / "libero"),
        tasks=(0,),
        demos_per_task=2,
        image_size=32,
        workers=1,  # one spawned worker process: the real parallel path
        max_steps=12,  # a short cap: the episodes are unsuccessful, kept for the test
        keep_failed=True,
        progress=False,
    )
    manifest = collect(cfg)
    assert manifest["tasks"]["0"]["kept"] == 2
    ds = open_dataset(tmp_path / "libero")
    assert len(ds) == 2 and "alphabet soup" in ds.tasks[0]
    ep = ds.episode(1)
    assert 0 < len(ep) <= 12 and ep.images["agentview"].shape[1:] == (32, 32, 3) and ep.task_id == 0
    assert ep.meta["seed"] == attempt_seed(0, 0, 1) and ep.stage_names
    ex = ds.extras(1)
    assert ex["sim_states"].shape[0] == len(ep) and ex["sim_states"].dtype == np.float64
    np.testing.assert_allclose(ep.states[:, :3], ep.eef_pos, atol=1e-6)
    assert manifest["psnr_db"]["wrist"]["min"] > 30
    # each episode's final state, rendered live and again after restoring it, gave identical images
    check = manifest["rerender_check"]
    assert (check["episodes_checked"], check["max_abs_diff"]) == (2, 0)
