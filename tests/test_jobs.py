"""The job runner on the inline and process backends: logging, resume, the crash policy, scheduling."""

from __future__ import annotations

import json
from collections import Counter

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mapvla.jobs import JobsError, ListSource, Runner, read_jsonl, repair_tail
from ray_workers import FakeJob, FakeUnit, value_of


def units(n: int, groups: int = 2) -> list[FakeUnit]:
    return [FakeUnit(f"u{i:02d}", i % groups) for i in range(n)]


def keys(path) -> list[str]:
    return [r["key"] for r in read_jsonl(path)]


def test_inline_run_logs_every_unit_and_resume_skips_them(tmp_path):
    job = FakeJob(str(tmp_path))
    log = tmp_path / "log.jsonl"
    stats = Runner(job, backend="inline", progress=False).run(units(6), log)
    assert sorted(keys(log)) == [f"u{i:02d}" for i in range(6)] and len(stats.records) == 6
    assert all(r["value"] == value_of(r["key"]) for r in read_jsonl(log))
    again = Runner(job, backend="inline", progress=False).run(units(8), log)
    assert (again.skipped, len(again.records)) == (6, 2) and sorted(r["key"] for r in again.records) == ["u06", "u07"]
    assert Counter(keys(log)) == Counter(f"u{i:02d}" for i in range(8))


def test_inline_worker_keeps_its_state_and_finishes_a_group_first(tmp_path):
    stats = Runner(FakeJob(str(tmp_path)), backend="inline", progress=False).run(units(6, 3), tmp_path / "l.jsonl")
    # one worker: every group built once, units of a group in a row
    assert stats.records[-1]["built"] == [0, 1, 2]
    assert [r["group"] for r in stats.records] == [0, 0, 1, 1, 2, 2]


def test_raised_unit_is_retried_then_recorded_as_error_and_the_run_goes_on(tmp_path):
    plan = {"u01": "raise_once", "u02": "raise"}
    log = tmp_path / "log.jsonl"
    stats = Runner(FakeJob(str(tmp_path), plan), backend="inline", retries=2, progress=False).run(units(4), log)
    recs = {r["key"]: r for r in read_jsonl(log)}
    assert sorted(recs) == ["u00", "u01", "u02", "u03"] and len(read_jsonl(log)) == 4
    assert recs["u01"]["value"] == value_of("u01")  # second try succeeded
    assert "failed 3 times" in recs["u02"]["error"] and "scripted failure of u02" in recs["u02"]["error"]
    assert (stats.retried, stats.errors) == (3, 1)  # u01 once, u02 twice; then u02's error record
    # an error record counts as done: a resumed run does not try it again
    assert Runner(FakeJob(str(tmp_path), plan), backend="inline", progress=False).run(units(4), log).skipped == 4


def test_no_retries(tmp_path):
    stats = Runner(FakeJob(str(tmp_path), {"u00": "raise_once"}), backend="inline", retries=0, progress=False).run(
        units(2), tmp_path / "l.jsonl"
    )
    assert stats.errors == 1 and "failed 1 times" in stats.records[0]["error"]


def test_interrupted_run_resumes_without_loss_or_duplicates(tmp_path):
    log = tmp_path / "log.jsonl"
    seen = []

    def stop_after_three(rec):
        seen.append(rec["key"])
        if len(seen) == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        Runner(FakeJob(str(tmp_path)), backend="inline", progress=False).run(units(7), log, on_record=stop_after_three)
    assert len(read_jsonl(log)) == 3
    with open(log, "a") as f:  # a record torn by a kill mid-write
        f.write('{"key": "u99", "val')
    stats = Runner(FakeJob(str(tmp_path)), backend="inline", progress=False).run(units(7), log)
    assert stats.skipped == 3 and len(stats.records) == 4
    assert Counter(keys(log)) == Counter(f"u{i:02d}" for i in range(7))  # no loss, no duplicate, no fragment


def test_repair_tail(tmp_path):
    p = tmp_path / "a.jsonl"
    p.write_text('{"a": 1}\n{"a": 2}\n{"a"')
    repair_tail(p)
    assert p.read_text() == '{"a": 1}\n{"a": 2}\n'
    repair_tail(p)
    assert p.read_text() == '{"a": 1}\n{"a": 2}\n'
    p.write_text('{"a"')
    repair_tail(p)
    assert p.read_text() == ""


def test_sorted_keys_and_fsynced_lines(tmp_path):
    log = tmp_path / "l.jsonl"
    Runner(FakeJob(str(tmp_path)), backend="inline", progress=False).run(units(1), log, sort_keys=True)
    line = log.read_text().splitlines()[0]
    assert list(json.loads(line)) == sorted(json.loads(line))


def test_bad_runner_settings_are_refused():
    job = FakeJob("/nonexistent")
    with pytest.raises(JobsError, match="backend 'dask' is unknown; allowed: inline, process, ray"):
        Runner(job, backend="dask")
    with pytest.raises(JobsError, match="workers must be >= 1"):
        Runner(job, backend="process", workers=0)
    with pytest.raises(JobsError, match="retries must be >= 0"):
        Runner(job, retries=-1)
    with pytest.raises(JobsError, match="ray_address"):
        Runner(job, backend="process", ray_address="auto")


# -------------------------------------------------------------------------- scheduling (property test)
def brute_force_assign(groups: list[int], prefer, held) -> int:
    """The group the scheduling rule picks: the preferred one if pending, else the first pending group not
    held by another worker, else the pending group with the most units (the first such one on ties)."""
    pending = list(dict.fromkeys(groups))
    if prefer in pending:
        return prefer
    free = [g for g in pending if g not in held]
    if free:
        return free[0]
    counts = Counter(groups)
    return max(pending, key=lambda g: counts[g])


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.integers(0, 4), min_size=1, max_size=25),
    st.one_of(st.none(), st.integers(0, 5)),
    st.sets(st.integers(0, 5), max_size=4),
)
def test_list_source_follows_the_scheduling_rule(groups, prefer, held):
    src = ListSource([FakeUnit(f"k{i}", g) for i, g in enumerate(groups)])
    unit = src.next(prefer, held)
    assert unit.group == brute_force_assign(groups, prefer, held)
    # the first pending unit of that group, in the order given
    assert unit.name == f"k{groups.index(unit.group)}"
    assert len(src) == len(groups) - 1


@settings(max_examples=50, deadline=None)
@given(st.lists(st.integers(0, 3), min_size=0, max_size=20))
def test_list_source_hands_out_every_unit_once(groups):
    src = ListSource([FakeUnit(f"k{i}", g) for i, g in enumerate(groups)])
    out, prefer = [], None
    while (u := src.next(prefer, ())) is not None:
        out.append(u.name)
        prefer = u.group
    assert sorted(out) == sorted(f"k{i}" for i in range(len(groups)))


# -------------------------------------------------------------------------- process backend
def test_process_backend_uses_every_worker_for_a_few_units(tmp_path):
    job = FakeJob(str(tmp_path), sleep=0.3)
    stats = Runner(job, backend="process", workers=2, progress=False).run(units(2, 1), tmp_path / "l.jsonl")
    assert stats.workers == 2 and len({r["pid"] for r in stats.records}) == 2


def test_process_backend_retries_a_killed_worker_and_records_once(tmp_path):
    plan = {"u01": "kill_once", "u03": "kill"}
    log = tmp_path / "log.jsonl"
    stats = Runner(FakeJob(str(tmp_path), plan), backend="process", workers=2, retries=1, progress=False).run(
        units(5), log
    )
    recs = read_jsonl(log)
    assert Counter(r["key"] for r in recs) == Counter(f"u{i:02d}" for i in range(5))
    by = {r["key"]: r for r in recs}
    assert by["u01"]["value"] == value_of("u01")
    assert "its worker died" in by["u03"]["error"] and "exited with code -9" in by["u03"]["error"]
    assert (stats.retried, stats.errors) == (2, 1) and stats.workers == 2 + 3  # three replacements
    assert {r["value"] for r in recs if "value" in r} == {value_of(k) for k in by if k != "u03"}
