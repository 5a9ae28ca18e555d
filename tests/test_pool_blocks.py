"""scripts/pool_blocks.py: paired comparisons pooled over folders, pairs formed inside each folder."""

from __future__ import annotations

import json

import pytest

from conftest import load_script
from mapvla.eval.runner import EPISODES

pool_blocks = load_script("pool_blocks")


def _write(folder, recs):
    folder.mkdir()
    with open(folder / EPISODES, "w") as f:
        for r in recs:
            f.write(json.dumps(r) + "\n")


def _rec(variant, task, trial, success, machine):
    return dict(variant=variant, task=task, trial=trial, seed=7, success=success, machine=machine)


def test_pools_two_machines_and_names_them(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    # folder a: init 0-3, the stage prompt wins 3 pairs; folder b: init 4-5 plus a stage episode of init 0, whose
    # base ran only in a (not a pair)
    _write(
        a,
        [_rec("base", 0, i, False, "xeon") for i in range(4)] + [_rec("stage", 0, i, i < 3, "xeon") for i in range(4)],
    )
    _write(
        b, [_rec("base", 0, i, i == 4, "epyc") for i in (4, 5)] + [_rec("stage", 0, i, 0, "epyc") for i in (0, 4, 5)]
    )
    out = tmp_path / "pool.json"
    md = tmp_path / "pooled.md"
    assert pool_blocks.main([str(a), str(b), "--pairs", "base:stage", "--json", str(out), "--markdown", str(md)]) == 0
    text = capsys.readouterr().out
    assert text.strip() in md.read_text() and "--pairs base:stage" in md.read_text()
    assert "| stage vs base | 6 (4 + 2) | 3 vs 1 | +33.3 [" in text
    assert "| 3 / 1 |" in text
    assert f"folder 1, {a}: xeon" in text and f"folder 2, {b}: epyc" in text
    assert "WARNING" not in text
    row = json.loads(out.read_text())["rows"][0]
    assert row["pairs_per_folder"] == {str(a): 4, str(b): 2}
    assert row["comparison"]["improved"] == 3 and row["comparison"]["worsened"] == 1


def test_flags_a_folder_whose_arms_ran_on_two_machines(tmp_path, capsys):
    a = tmp_path / "a"
    _write(a, [_rec("base", 0, 0, False, "xeon"), _rec("stage", 0, 0, True, "epyc")])
    assert pool_blocks.main([str(a), "--pairs", "base:stage"]) == 0
    assert f"WARNING: the arms of a comparison in {a} ran on more than one machine" in capsys.readouterr().out


def test_a_kernel_label_alone_does_not_flag_a_folder_but_software_does(tmp_path, capsys):
    cpu = "AMD EPYC (family 26, model 2, stepping 1, AVX-512), 2 cores, 24 GiB, Linux {}, no GPU"
    sw = {"torch": "2.13.0+cpu", "mujoco": "3.17.0"}
    old, new = cpu.format("6.18.44-fc-v5701"), cpu.format("7.3.0-fc-v793")
    a, b = tmp_path / "a", tmp_path / "b"
    _write(a, [dict(_rec("base", 0, 0, False, old), software=sw), dict(_rec("stage", 0, 0, True, new), software=sw)])
    assert pool_blocks.main([str(a), "--pairs", "base:stage"]) == 0
    text = capsys.readouterr().out
    assert "WARNING" not in text and f"folder 1, {a}: {old}; {new}" in text  # both labels still named
    later = dict(sw, torch="2.14.0+cpu")
    _write(b, [dict(_rec("base", 0, 0, False, old), software=sw), dict(_rec("stage", 0, 0, True, old), software=later)])
    assert pool_blocks.main([str(b), "--pairs", "base:stage"]) == 0
    assert f"WARNING: the arms of a comparison in {b} ran on more than one machine (CPU or software)" in (
        capsys.readouterr().out
    )


def test_bad_input_is_one_line(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    recs = [_rec("base", 1, 2, True, "m"), _rec("stage", 1, 2, True, "m")]
    _write(a, recs)
    _write(b, recs)
    with pytest.raises(SystemExit):
        pool_blocks.main([str(a), str(b), "--pairs", "base:stage"])
    assert "task 1, init state 2, seed 7 is paired in both" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        pool_blocks.main([str(a), str(tmp_path / "none")])
    assert "none: no episodes.jsonl (not an evaluation folder)" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        pool_blocks.main([str(a), "--pairs", "base-stage"])
    assert "is not BASELINE:VARIANT" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        pool_blocks.main([str(a), str(a)])
    assert "given twice" in capsys.readouterr().err
