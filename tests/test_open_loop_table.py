"""scripts/open_loop_table.py: diagnose files side by side."""

from __future__ import annotations

import json

import pytest

from conftest import load_script

table = load_script("open_loop_table")


def _diag(path, **levels):
    losses = {"episodes": [1, 2], "frames": 10}
    for g, (change, per_task) in levels.items():
        losses[g] = {
            "rel_change": change,
            "ci95": [change - 0.01, change + 0.01],
            "prompts_below_base": 1,
            "prompts_evaluated": 2,
            "per_task": per_task,
        }
    path.write_text(json.dumps({"prompt_losses": losses}))
    return str(path)


def test_rows_and_override(tmp_path, capsys):
    a = _diag(tmp_path / "a.json", universal=(-0.03, {"t0": 0.01, "t1": -0.05}), stage=(-0.2, {"t0": -0.1, "t1": -0.3}))
    b = _diag(tmp_path / "b.json", stage=(-0.05, {"t0": 0.02, "t1": -0.1}))
    md = tmp_path / "t.md"
    assert table.main(["--row", "L", a, b, "--row", "M", a, "--markdown", str(md)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[2] == "| L | universal | -3.0% [-4.0, -2.0] | 1 / 2 | 1 of 2 | +1.0% (t0) |"
    # the second file's stage row replaces the first's
    assert out[3] == "| L | stage | -5.0% [-6.0, -4.0] | 1 / 2 | 1 of 2 | +2.0% (t0) |"
    assert out[5] == "| M | stage | -20.0% [-21.0, -19.0] | 1 / 2 | 0 of 2 | -10.0% (t0) |"
    assert md.read_text().startswith("Held-out chunk error")


def test_refusals(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    empty = _diag(tmp_path / "e.json")
    for argv, words in (
        (["--row", "L", str(bad)], "not a `mapvla diagnose --out` file"),
        (["--row", "L"], "give a name and at least one diagnose file"),
        (["--row", "L", empty], "hold no prompt losses"),
    ):
        with pytest.raises(SystemExit):
            table.main(argv)
        assert words in capsys.readouterr().err
