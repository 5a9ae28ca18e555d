"""The blend's chunk gap in closed loop (report.blend_gap_stats) and scripts/blend_gap.py."""

from __future__ import annotations

import json
import statistics

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import load_script
from mapvla.eval.runner import EPISODES
from mapvla.experiments.report import blend_gap_stats, per_task_successes

blend_gap = load_script("blend_gap")

_pos = st.floats(0.01, 50.0, allow_nan=False, allow_infinity=False)


@st.composite
def _episodes(draw):
    eps = []
    for i in range(draw(st.integers(1, 6))):
        q = draw(st.integers(0, 5))
        eps.append(
            dict(
                variant=draw(st.sampled_from(["mapvla+x", "mapvla+y"])),
                task=draw(st.integers(0, 2)),
                trial=i,
                seed=7,
                success=draw(st.booleans()),
                alphas=draw(st.lists(st.floats(0, 1), min_size=q, max_size=q)),
                d_mem=draw(st.lists(_pos, min_size=q, max_size=q)),
                d_base=draw(st.lists(_pos, min_size=q, max_size=q)),
                retrieval_distance=draw(st.lists(_pos, min_size=q, max_size=q)),
            )
        )
    return eps


def _brute_gap(eps):
    """One query at a time, in plain Python: the median relative gap (None without queries)."""
    gaps = [abs(m - b) / b for e in eps for m, b in zip(e["d_mem"], e["d_base"], strict=True)]
    return statistics.median(gaps) if gaps else None


@settings(max_examples=60, deadline=None)
@given(_episodes())
def test_blend_gap_matches_a_query_by_query_count(eps):
    s = blend_gap_stats(eps, "mapvla+x")
    mine = [e for e in eps if e["variant"] == "mapvla+x"]
    assert s["episodes"] == len(mine)
    assert s["queries"] == sum(len(e["alphas"]) for e in mine)
    for split, rows in (
        ("all", mine),
        ("failed", [e for e in mine if not e["success"]]),
        ("succeeded", [e for e in mine if e["success"]]),
    ):
        want = _brute_gap(rows)
        assert (s["gap"][split] is None) == (want is None)
        if want is not None:
            assert s["gap"][split] == pytest.approx(want, rel=1e-12)
    alphas = [a for e in mine for a in e["alphas"]]
    if alphas:
        assert s["alpha_mean"] == pytest.approx(sum(alphas) / len(alphas))
        assert s["alpha_above_0.9"] == pytest.approx(sum(a > 0.9 for a in alphas) / len(alphas))
    else:
        assert s["alpha_mean"] is None and s["alpha_above_0.9"] is None


def test_equal_chunks_have_no_gap_and_the_other_variant_is_ignored():
    eps = [
        dict(
            variant="mapvla",
            task=0,
            trial=0,
            seed=7,
            success=True,
            alphas=[0.5, 0.5],
            d_mem=[2.0, 4.0],
            d_base=[2.0, 4.0],
            retrieval_distance=[0.1, 0.3],
        ),
        dict(
            variant="other",
            task=0,
            trial=0,
            seed=7,
            success=False,
            alphas=[1.0],
            d_mem=[0.0],
            d_base=[9.0],
            retrieval_distance=[5.0],
        ),
    ]
    s = blend_gap_stats(eps, "mapvla")
    assert s["gap"] == {"all": 0.0, "failed": None, "succeeded": 0.0}
    assert s["d_base_median"] == {"failed": None, "succeeded": 3.0}
    assert s["retrieval_distance_median"] == pytest.approx(0.2)
    assert per_task_successes(eps, "other", [0, 1]) == ([0, 0], 0, 1)


def _write(folder, recs):
    folder.mkdir()
    with open(folder / EPISODES, "w") as f:
        for r in recs:
            f.write(json.dumps(r) + "\n")


def _rec(variant, task, trial, success, q=0, dm=1.0, db=2.0):
    return dict(
        variant=variant,
        task=task,
        trial=trial,
        seed=7,
        success=success,
        alphas=[0.6] * q,
        d_mem=[dm] * q,
        d_base=[db] * q,
        retrieval_distance=[0.1] * q,
    )


def test_script_pools_folders_and_lists_successes_per_task(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    _write(a, [_rec("mapvla", 0, 30, True, q=3, dm=1.0, db=2.0), _rec("base", 0, 30, False)])
    _write(b, [_rec("mapvla", 1, 45, False, q=1, dm=3.0, db=2.0), _rec("base", 1, 45, True)])
    js, md = tmp_path / "g.json", tmp_path / "g.md"
    argv = [
        str(a),
        str(b),
        "--variants",
        "mapvla",
        "--per-task",
        "base",
        "mapvla",
        "--json",
        str(js),
        "--markdown",
        str(md),
    ]
    assert blend_gap.main(argv) == 0
    out = json.loads(js.read_text())
    # queries: three with gap 0.5 (a), one with gap 0.5 (b)
    assert out["blend"]["mapvla"]["queries"] == 4
    assert out["blend"]["mapvla"]["gap"] == {"all": 0.5, "failed": 0.5, "succeeded": 0.5}
    assert out["per_task"]["base"] == {"per_task": {"0": 0, "1": 1}, "successes": 1, "episodes": 2}
    text = capsys.readouterr().out
    assert "- mapvla: 1 0 (1 of 2)" in text and "init 30-45" in text
    assert md.read_text().startswith("Generated ")
    # --init keeps one block: its gap alone
    assert blend_gap.main([str(a), str(b), "--variants", "mapvla", "--init", "30", "39", "--json", str(js)]) == 0
    assert json.loads(js.read_text())["blend"]["mapvla"]["queries"] == 3


def test_script_refusals_name_the_problem(tmp_path, capsys):
    a = tmp_path / "a"
    _write(a, [_rec("mapvla", 0, 30, True, q=2), _rec("base", 0, 30, False)])
    for argv, words in (
        ([str(a), "--variants", "base"], "--variants base: no episode with logged queries"),
        ([str(a), "--variants", "mapvla", "--per-task", "stage"], "--per-task: no episode of stage"),
        ([str(a), "--variants", "mapvla", "--init", "40", "30"], "FIRST is after LAST"),
        ([str(tmp_path / "none"), "--variants", "mapvla"], "no episodes.jsonl"),
        ([str(a), "--variants", "mapvla", "--init", "40", "49"], "on init 40-49"),
    ):
        with pytest.raises(SystemExit) as ex:
            blend_gap.main(argv)
        assert ex.value.code == 2
        assert words in capsys.readouterr().err


def test_an_episode_in_two_folders_is_refused(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    _write(a, [_rec("mapvla", 0, 30, True, q=2)])
    _write(b, [_rec("mapvla", 0, 30, False, q=2)])
    with pytest.raises(SystemExit):
        blend_gap.main([str(a), str(b), "--variants", "mapvla"])
    assert "is also in" in capsys.readouterr().err
