"""The experts' success measurement refuses a bad request in one line, before any simulator starts."""

from __future__ import annotations

import pytest

from mapvla.cli import main


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--tasks", "3", "11"], "--tasks: no scripted expert for libero_10 task(s) [11]; experts exist for tasks [0,"),
        (["--suite", "libero_90", "--tasks", "0"], "no scripted expert for libero_90 task(s) [0]"),
        (["--tasks", "0", "--trials", "0"], "--trials must be at least 1, got 0"),
    ],
)
def test_bad_requests_are_refused_before_any_work(argv, message, tmp_path, capsys):
    out = tmp_path / "experts.json"
    with pytest.raises(SystemExit) as e:
        main(["experts", *argv, "--out", str(out)])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert message in err[-1]
    assert not out.exists()
