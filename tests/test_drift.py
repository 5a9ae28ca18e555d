"""Where two runs of the same episodes part: the first differing query, against a brute-force scan."""

from __future__ import annotations

import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import load_script
from mapvla.eval.drift import PER_QUERY, compare_episodes, drift_summary


def _rec(trial, values, success=False, variant="mapvla"):
    r = dict(variant=variant, task=3, seed=7, trial=trial, success=success, steps=520, partial=False, queries=4)
    r.update({f: list(values[f]) for f in PER_QUERY})
    return r


def _values(x=0.25):
    return {f: [x * (i + 1) for i in range(4)] for f in PER_QUERY}


def test_identical_and_parted_episodes_are_told_apart():
    a = [_rec(0, _values()), _rec(1, _values()), _rec(2, _values())]
    v = _values()
    v["d_base"][2] += 1e-7  # the simulation agrees, one ensemble distance drifts at query 2
    v["alphas"][3] = 0.9
    b = [_rec(0, _values()), _rec(1, v, success=True), _rec(5, _values())]  # trial 5: not in a
    d = {x.key[3]: x for x in compare_episodes(a, b)}
    assert set(d) == {0, 1}
    assert d[0].identical and d[0].first_query is None
    one = d[1]
    assert not one.identical and one.outcome_differs and one.success == (False, True)
    assert (one.first_query, one.field) == (2, "d_base") and one.values == (0.75, 0.75 + 1e-7)
    assert one.relative == pytest.approx(1e-7 / (0.75 + 1e-7))
    s = drift_summary(list(d.values()))
    assert (s["common"], s["identical"], s["success_differs"], s["parted_at_query_0"]) == (2, 1, 1, 0)
    assert s["successes"] == [0, 1] and s["first_query_median"] == 2


def test_a_shorter_log_parts_where_it_ends():
    a, b = _rec(0, _values()), _rec(0, _values())
    b["stages"] = b["stages"][:2]
    (d,) = compare_episodes([a], [b])
    assert (d.first_query, d.field, d.values) == (2, "stages", None) and not d.identical


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.tuples(st.sampled_from(PER_QUERY), st.integers(0, 5), st.floats(-2, 2)), max_size=6),
)
def test_first_differing_query_matches_a_brute_force_scan(changes):
    a = _rec(0, {f: [0.5] * 6 for f in PER_QUERY})
    b = json.loads(json.dumps(a))
    for f, i, x in changes:
        b[f][i] = x
    (d,) = compare_episodes([a], [b])
    # brute force: every (query, field position) that differs, the smallest by query then field order
    diffs = [(i, PER_QUERY.index(f)) for f in PER_QUERY for i in range(6) if a[f][i] != b[f][i]]
    if not diffs:
        assert d.identical and d.first_query is None
    else:
        i, k = min(diffs)
        assert (d.first_query, d.field) == (i, PER_QUERY[k]) and d.values == (a[PER_QUERY[k]][i], b[PER_QUERY[k]][i])


def _script():
    return load_script("compare_evals")


def _folder(path, records):
    path.mkdir()
    (path / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))


def test_script_reports_where_each_side_ran_and_the_parting_query(tmp_path, capsys):
    v = _values()
    v["d_mem"][0] *= 1 + 5e-7
    _folder(tmp_path / "a", [dict(_rec(0, _values()), machine="cpu X"), dict(_rec(1, _values()), machine="cpu X")])
    _folder(tmp_path / "b", [dict(_rec(0, _values()), machine="cpu Y"), dict(_rec(1, v), machine="cpu Y")])
    mod = _script()
    assert mod.main([str(tmp_path / "a"), str(tmp_path / "b"), "--json", str(tmp_path / "d.json")]) == 0
    out = capsys.readouterr().out
    assert "machine cpu X; software unrecorded" in out and "machine cpu Y" in out
    assert "2 common episodes: 1 identical" in out and "at query 0 in 1" in out
    assert "mapvla task 3 seed 7 init 1: query 0, d_mem" in out
    assert json.loads((tmp_path / "d.json").read_text())["summary"]["identical"] == 1


def test_script_refuses_a_folder_without_episodes_in_one_line(tmp_path, capsys):
    (tmp_path / "a").mkdir()
    _folder(tmp_path / "b", [_rec(0, _values())])
    mod = _script()
    with pytest.raises(SystemExit) as e:
        mod.main([str(tmp_path / "a"), str(tmp_path / "b")])
    assert e.value.code == 2
    assert "no episodes.jsonl (not an evaluation folder)" in capsys.readouterr().err


def test_script_reads_runs_whose_logs_part_only_by_length(tmp_path, capsys):
    # the only difference is a shorter per-query log (one side logged fewer fields or queries): no relative
    # difference exists, and the summary says so instead of failing on it
    short = _rec(0, _values())
    short["stages"] = short["stages"][:2]
    _folder(tmp_path / "a", [_rec(0, _values())])
    _folder(tmp_path / "b", [short])
    assert _script().main([str(tmp_path / "a"), str(tmp_path / "b")]) == 0
    out = capsys.readouterr().out
    assert "relative difference there median n/a, max n/a" in out
    assert "query 2, stages" in out


def test_a_field_only_one_side_logged_is_not_a_parting():
    # records older than chunk_sum lack it: the runs part where a field both logged differs, not at query 0
    old, new = _rec(0, _values()), _rec(0, _values())
    del old["chunk_sum"]
    new["d_mem"][2] += 0.5
    (d,) = compare_episodes([old], [new])
    assert (d.first_query, d.field) == (2, "d_mem")
    (same,) = compare_episodes([old], [_rec(0, _values())])
    assert same.identical and same.values_compared == 4 * (len(PER_QUERY) - 1)
    # a base record logs empty ensemble lists; without chunk_sum on one side nothing per query is compared
    blank = {f: [] for f in PER_QUERY}
    b_old, b_new = _rec(0, blank, variant="base"), _rec(0, dict(blank, chunk_sum=[1.0, 2.0]), variant="base")
    del b_old["chunk_sum"]
    (base,) = compare_episodes([b_old], [b_new])
    assert base.identical and base.values_compared == 0
    s = drift_summary([same, base])
    assert s["outcome_only"] == 1
    # the base pair agrees in all it could compare, its outcome: not counted as an identical run
    assert (s["identical"], s["same_outcome_only"], s["parted"]) == (1, 1, 0)
