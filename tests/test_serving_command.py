"""The ``serve`` command: argument checks before any loading, server construction, ``python -m mapvla.serving``."""

import argparse
import subprocess
import sys
from pathlib import Path

import pytest

from mapvla.serving.command import add_arguments, build_server
from mapvla.shared.errors import InputError

ART = Path(__file__).resolve().parents[1] / "artifacts"
POLICY = str(ART / "pi0tiny-libero10" / "checkpoint")
LIBRARY = str(ART / "memory-libero10")


def parse(*argv):
    return add_arguments(argparse.ArgumentParser()).parse_args(list(argv))


def test_defaults():
    a = parse("--policy", POLICY)
    assert (a.mode, a.host, a.port, a.unknown_task, a.library) == ("mapvla", "127.0.0.1", 8000, "error", None)


@pytest.mark.parametrize(
    "argv, words",
    [
        (["--policy", "/nonexistent/ckpt", "--mode", "base"], "--policy /nonexistent/ckpt: not a policy checkpoint"),
        (["--policy", POLICY], "--mode mapvla needs --library"),
        (["--policy", POLICY, "--library", "/nonexistent/lib"], "--library /nonexistent/lib: no such folder"),
        (["--policy", POLICY, "--mode", "base", "--port", "70000"], "--port 70000"),
        (["--policy", POLICY, "--mode", "base", "--threads", "0"], "--threads 0"),
        (["--policy", POLICY, "--mode", "base", "--client-replan", "0"], "--client-replan 0"),
        (["--policy", POLICY, "--mode", "base", "--temperature", "0"], "--temperature 0"),
        (["--policy", POLICY, "--mode", "base", "--device", "cuda:99"], r"--device cuda:99: torch sees \d+ CUDA"),
    ],
)
def test_mistakes_are_named_before_loading(argv, words):
    with pytest.raises(InputError, match=words):
        build_server(parse(*argv))


def test_bad_choices_are_refused_by_the_parser():
    with pytest.raises(SystemExit):
        parse("--policy", POLICY, "--mode", "memory")
    with pytest.raises(SystemExit):
        parse("--policy", POLICY, "--unknown-task", "ignore")


def test_build_server_from_arguments():
    server = build_server(
        parse("--policy", POLICY, "--library", LIBRARY, "--mode", "stage", "--port", "0", "--unknown-task", "base")
    )
    assert server.metadata["mode"] == "stage" and server.metadata["unknown_task"] == "base"
    assert server.config.port == 0 and server.config.host == "127.0.0.1"
    server.start()
    try:
        assert server.port > 0 and server.url == f"ws://127.0.0.1:{server.port}"
    finally:
        server.shutdown()


def test_python_dash_m_entry_point():
    r = subprocess.run(
        [sys.executable, "-m", "mapvla.serving", "--policy", "/nonexistent", "--mode", "base"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2
    assert (
        r.stderr.strip()
        == "mapvla serve: error: --policy /nonexistent: not a policy checkpoint folder (no config.json)"
    )
