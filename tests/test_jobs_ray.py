"""The Ray backend on a local Ray: same log as the process backend, assets shipped once, faults, resume."""

from __future__ import annotations

import os
from collections import Counter
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")

from mapvla.jobs import Runner, read_jsonl  # noqa: E402
from mapvla.jobs.ray_pool import pack_assets, unpack_assets  # noqa: E402
from ray_workers import FakeJob, FakeUnit, value_of  # noqa: E402

TESTS = str(Path(__file__).resolve().parent)


@pytest.fixture(scope="module")
def local_ray():
    """One small local Ray for the module (starting one costs seconds); its workers import this folder's
    modules, as the process backend's workers do."""
    old = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = TESTS + (os.pathsep + old if old else "")
    ray.init(num_cpus=2, include_dashboard=False, object_store_memory=100 * 2**20, configure_logging=False)
    yield
    ray.shutdown()
    if old is None:
        os.environ.pop("PYTHONPATH", None)
    else:
        os.environ["PYTHONPATH"] = old


def units(n: int, groups: int = 2) -> list[FakeUnit]:
    return [FakeUnit(f"u{i:02d}", i % groups) for i in range(n)]


def strip(recs):
    """Records without what depends on where and when they ran."""
    drop = {"pid", "time", "built", "done_by_worker"}
    return sorted(({k: v for k, v in r.items() if k not in drop} for r in recs), key=lambda r: r["key"])


def test_ray_gives_the_process_backends_records_and_ships_assets_once(local_ray, tmp_path, monkeypatch):
    blob = tmp_path / "blob.bin"
    blob.write_bytes(os.urandom(4096))
    job = FakeJob(str(tmp_path), blob=str(blob))
    puts = []
    real_put = ray.put
    monkeypatch.setattr(ray, "put", lambda obj, **kw: puts.append(obj) or real_put(obj, **kw))
    a = Runner(job, backend="ray", workers=2, progress=False).run(units(6), tmp_path / "ray.jsonl")
    assert len(puts) == 1 and puts[0]["files"] == {"blob.bin": blob.read_bytes()}  # once for the run, not per unit
    b = Runner(job, backend="process", workers=2, progress=False).run(units(6), tmp_path / "proc.jsonl")
    assert strip(read_jsonl(tmp_path / "ray.jsonl")) == strip(read_jsonl(tmp_path / "proc.jsonl"))
    assert len(a.records) == len(b.records) == 6 and len({r["pid"] for r in a.records}) == 2
    # the actors read the asset from their own unpacked copy, with the same content
    assert {r["blob_sha"] for r in a.records} == {r["blob_sha"] for r in b.records}


def test_run_started_on_process_finishes_on_ray(local_ray, tmp_path):
    log = tmp_path / "log.jsonl"
    Runner(FakeJob(str(tmp_path)), backend="process", workers=2, progress=False).run(units(3), log)
    stats = Runner(FakeJob(str(tmp_path)), backend="ray", workers=2, progress=False).run(units(7), log)
    assert stats.skipped == 3 and len(stats.records) == 4
    assert Counter(r["key"] for r in read_jsonl(log)) == Counter(f"u{i:02d}" for i in range(7))


def test_killed_actor_mid_unit_is_retried_and_recorded_once(local_ray, tmp_path):
    plan = {"u02": "kill_once", "u04": "kill"}
    log = tmp_path / "log.jsonl"
    stats = Runner(FakeJob(str(tmp_path), plan), backend="ray", workers=2, retries=1, progress=False).run(units(6), log)
    recs = read_jsonl(log)
    assert Counter(r["key"] for r in recs) == Counter(f"u{i:02d}" for i in range(6))
    by = {r["key"]: r for r in recs}
    assert by["u02"]["value"] == value_of("u02")
    assert "its worker died" in by["u04"]["error"] and "actor died" in by["u04"]["error"].lower()
    assert (stats.retried, stats.errors) == (2, 1)


def test_interrupted_ray_run_resumes_without_loss_or_duplicates(local_ray, tmp_path):
    log = tmp_path / "log.jsonl"
    n = []

    def stop(rec):
        n.append(rec)
        if len(n) == 2:
            raise KeyboardInterrupt

    job = FakeJob(str(tmp_path), sleep=0.05)
    with pytest.raises(KeyboardInterrupt):
        Runner(job, backend="ray", workers=2, progress=False).run(units(8), log, on_record=stop)
    assert len(read_jsonl(log)) == 2
    Runner(job, backend="ray", workers=2, progress=False).run(units(8), log)
    assert Counter(r["key"] for r in read_jsonl(log)) == Counter(f"u{i:02d}" for i in range(8))


def test_pack_and_unpack_assets(tmp_path):
    d = tmp_path / "ckpt"
    (d / "sub").mkdir(parents=True)
    (d / "config.json").write_text("{}")
    (d / "sub" / "w.bin").write_bytes(b"\x00\x01" * 100)
    f = tmp_path / "one.txt"
    f.write_text("x")
    packed = pack_assets({"ckpt": str(d), "one": str(f)})
    paths = unpack_assets(packed, tmp_path / "store")
    assert (Path(paths["ckpt"]) / "sub" / "w.bin").read_bytes() == b"\x00\x01" * 100
    assert Path(paths["one"]).read_text() == "x" and Path(paths["one"]).name == "one.txt"
    again = unpack_assets(packed, tmp_path / "store")  # already there: reused, not written twice
    assert again == paths and len(list((tmp_path / "store").iterdir())) == 2
    (d / "config.json").write_text('{"changed": 1}')
    assert pack_assets({"ckpt": str(d)})["ckpt"]["digest"] != packed["ckpt"]["digest"]
    with pytest.raises(FileNotFoundError, match="asset 'x'"):
        pack_assets({"x": str(tmp_path / "missing")})
