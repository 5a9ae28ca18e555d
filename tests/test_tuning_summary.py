"""scripts/tuning_summary.py on a hand-made tuning report: the weighted mean, its interval, the per-step line."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from conftest import load_script

ROOT = Path(__file__).resolve().parents[1]


def _script():
    return load_script("tuning_summary")


def test_summary_reports_the_weighted_change_its_interval_and_the_log(tmp_path, capsys):
    norms = {"image": {"ratio": 0.01}, "language": {"ratio": 0.1}}
    prompts = [  # two frames at -10%, one at +10%: weighted -10/3 %
        {"base_loss": 1.0, "prompted_loss": 0.9, "eval_frames": 2, "rel_change": -0.1},
        {"base_loss": 1.0, "prompted_loss": 1.1, "eval_frames": 1, "rel_change": 0.1},
        # a stage no held-out frame reaches: no held-out loss, left out of the figures and counted
        {"base_loss": None, "prompted_loss": None, "eval_frames": 0, "rel_change": None},
    ]
    rep = {
        "eval_on": "heldout",
        "tune": {"lr": 3e-4, "steps": 10, "select": "last"},
        "granularities": {"stage": {"mean": {"rel_change": -0.1 / 3}, "prompts": prompts, "norms": norms}},
    }
    log = {
        "stage": {"eval_log": [{"step": 0, "loss": 2.0, "base_loss": 2.0}, {"step": 10, "loss": 1.9, "base_loss": 2.0}]}
    }
    (tmp_path / "tuning_report.json").write_text(json.dumps(rep))
    (tmp_path / "tuning_log.json").write_text(json.dumps(log))
    mod = _script()
    lines = mod.summarize(tmp_path)
    assert "0:+0.00% 10:-5.00%" in lines[1]
    assert "-3.33% [-10.00, +10.00]" in lines[2] and "below the base 1/2 (1 without held-out frames)" in lines[2]
    assert mod.main([str(tmp_path / "missing")]) == 2
    assert "tuning_report.json is missing" in capsys.readouterr().out


def test_summary_of_the_committed_library_matches_its_report():
    lib = ROOT / "artifacts" / "memory-libero10x16-lr3e-4"
    rep = json.loads((lib / "tuning_report.json").read_text())
    line = _script().summarize(lib)[2]
    assert f"{100 * rep['granularities']['stage']['mean']['rel_change']:+.2f}%" in line
    assert line.split("[")[1].split(",")[0] != line.split(",")[1].split("]")[0]  # an interval, not a point
    assert pytest.approx(-0.0158, abs=5e-4) == rep["granularities"]["stage"]["mean"]["rel_change"]
