"""Memory library: building, saving, loading, and refusing what does not match."""

import copy
import json

import numpy as np
import pytest
import torch

from conftest import synthetic_episodes
from mapvla.offline.build import MemoryConfig, build_memory, group_by_task
from mapvla.offline.library import LibraryError, MemoryLibrary
from mapvla.offline.tuning import TuneConfig


@pytest.fixture(scope="module")
def built(trained_tiny, tmp_path_factory):
    out = tmp_path_factory.mktemp("library")
    eps = synthetic_episodes(n_episodes=6)
    cfg = MemoryConfig(epsilon=0.05, window=4, tune=TuneConfig(steps=20, batch_size=8, warmup_steps=2))
    lib = build_memory(trained_tiny.policy, eps, out, cfg, progress=False)
    return lib, out, eps


def test_build_structure(built, trained_tiny):
    lib, out, eps = built
    groups = group_by_task(eps)
    assert [t.key for t in lib.tasks] == list(groups)
    for t, g in zip(lib.tasks, groups.values(), strict=True):
        assert t.num_demos == len(g)
        for lab, ep in zip(t.labels, g, strict=True):
            assert len(lab) == len(ep) and np.all(np.diff(lab) >= 0)
            assert lab.max() < t.num_stages
    m, d = trained_tiny.policy.prefix_shape
    assert lib.prompts["universal"].shape == (1, m, d)
    assert lib.prompts["task"].shape == (len(lib.tasks), m, d)
    assert lib.prompts["stage"].shape == (sum(t.num_stages for t in lib.tasks), m, d)
    assert lib.settings["window"] == 4


def test_round_trip(built, trained_tiny):
    lib, out, _ = built
    back = MemoryLibrary.load(out, fingerprint=trained_tiny.policy.fingerprint())
    for g in lib.prompts:
        assert torch.equal(lib.prompts[g], back.prompts[g])
    for a, b in zip(lib.tasks, back.tasks, strict=True):
        assert a.key == b.key and a.num_stages == b.num_stages and a.reference == b.reference
        for x, y in zip(a.states + a.actions + a.labels, b.states + b.actions + b.labels, strict=True):
            assert np.array_equal(x, y)
    assert back.settings == json.loads(json.dumps(lib.settings))


def test_rebuild_resumes_tuning(built, trained_tiny):
    lib, out, eps = built
    cfg = MemoryConfig(epsilon=0.05, window=4, tune=TuneConfig(steps=20, batch_size=8, warmup_steps=2))
    again = build_memory(trained_tiny.policy, eps, out, cfg, progress=False)
    for g in lib.prompts:
        assert torch.equal(lib.prompts[g], again.prompts[g])


def test_refuses_other_policy(built, trained_tiny):
    _, out, _ = built
    other = copy.deepcopy(trained_tiny.policy)
    with torch.no_grad():
        next(other.parameters()).add_(1.0)
    with pytest.raises(LibraryError, match="weights_hash"):
        MemoryLibrary.load(out, fingerprint=other.fingerprint())
    fp = dict(trained_tiny.policy.fingerprint(), prefix_shape=[3, 4], policy="pi0")
    with pytest.raises(LibraryError, match=r"policy: library 'pi0tiny' vs policy 'pi0'.*prefix_shape"):
        MemoryLibrary.load(out, fingerprint=fp)


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda m: m.update(format_version=2), "format_version 2"),
        (lambda m: m.update(format="other"), "not a mapvla memory library"),
        (lambda m: m.pop("tasks"), "missing field 'tasks'"),
        (lambda m: m["tasks"].append(dict(m["tasks"][0], key="extra")), "missing tensor 'task2.lengths'"),
    ],
)
def test_bad_manifest(built, tmp_path, edit, match):
    import shutil

    _, out, _ = built
    dst = tmp_path / "lib"
    shutil.copytree(out, dst)
    man = json.loads((dst / "library.json").read_text())
    edit(man)
    (dst / "library.json").write_text(json.dumps(man))
    with pytest.raises(LibraryError, match=match):
        MemoryLibrary.load(dst)


def test_truncated_and_missing_files(built, tmp_path):
    import shutil

    _, out, _ = built
    dst = tmp_path / "lib"
    shutil.copytree(out, dst)
    arr = dst / "library.safetensors"
    arr.write_bytes(arr.read_bytes()[: len(arr.read_bytes()) // 2])
    with pytest.raises(LibraryError, match="truncated or corrupt"):
        MemoryLibrary.load(dst)
    (dst / "library.json").write_text("{not json")
    with pytest.raises(LibraryError, match="corrupt manifest"):
        MemoryLibrary.load(dst)
    arr.unlink()
    with pytest.raises(LibraryError, match="missing library.safetensors"):
        MemoryLibrary.load(dst)
    with pytest.raises(LibraryError, match="not a memory library folder"):
        MemoryLibrary.load(tmp_path / "nothing")


def test_single_demo_task_builds(trained_tiny, tmp_path):
    eps = synthetic_episodes(n_episodes=2, n_tasks=2)  # one demo per task
    cfg = MemoryConfig(epsilon=0.05, window=4, granularities=("stage",), tune=TuneConfig(steps=2, batch_size=4))
    lib = build_memory(trained_tiny.policy, eps, tmp_path, cfg, progress=False)
    assert all(t.num_demos == 1 and t.reference == 0 for t in lib.tasks)


def test_prompt_lookup_errors(built):
    lib, _, _ = built
    with pytest.raises(KeyError, match="not in the memory library"):
        lib.prompt("stage", "no such task", 0)
    with pytest.raises(IndexError):
        lib.prompt("stage", lib.tasks[0].key, lib.tasks[0].num_stages)
