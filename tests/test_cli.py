"""The command line: the variants ``mapvla evaluate`` pairs, and ``--device`` checked before any work."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from mapvla.cli import _evaluate_variants, _scale_mismatch_note, build_parser, main
from mapvla.eval.runner import EvalJob, Protocol, Variant
from mapvla.policies import resolve_device
from mapvla.shared.errors import InputError, UserError

ROOT = Path(__file__).resolve().parents[1]
POLICY = str(ROOT / "artifacts" / "pi0tiny-libero10" / "checkpoint")
LIBRARY = str(ROOT / "artifacts" / "memory-libero10")


def evaluate_args(*argv):
    return build_parser().parse_args(["evaluate", "--out", "unused", *argv])


def test_variants_pair_every_mode_option_and_perturbation():
    a = evaluate_args(
        "--policy", POLICY, "--library", LIBRARY, "--modes", "base", "stage", "mapvla",
        "--normalize", "none", "action_std", "--perturbations", "none", "smudge",
    )  # fmt: skip
    vs = _evaluate_variants(a)
    names = [v.name for v in vs]
    assert names == [
        "base", "stage", "mapvla", "mapvla+action_std",
        "base@smudge", "stage@smudge", "mapvla@smudge", "mapvla+action_std@smudge",
    ]  # fmt: skip
    by = {v.name: v for v in vs}
    assert by["base"].library is None and by["stage"].library == LIBRARY
    assert by["mapvla+action_std@smudge"].normalize == "action_std" and by["stage@smudge"].normalize == "none"
    assert by["mapvla@smudge"].perturbation == "smudge" and all(v.server is None for v in vs)


def test_server_variants_hold_no_policy_or_library():
    a = evaluate_args("--server", "ws://127.0.0.1:9", "--modes", "base", "mapvla")
    vs = _evaluate_variants(a)
    assert [(v.name, v.server, v.library, v.policy) for v in vs] == [
        ("base", "ws://127.0.0.1:9", None, ""),
        ("mapvla", "ws://127.0.0.1:9", None, ""),
    ]


def test_memory_modes_without_a_library_are_refused():
    with pytest.raises(UserError, match=r"modes \['task', 'mapvla'\] need --library"):
        _evaluate_variants(evaluate_args("--policy", POLICY, "--modes", "base", "task", "mapvla"))


def test_resolve_device():
    assert resolve_device("cpu") == "cpu"
    assert resolve_device("auto") == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(InputError, match=r"--device 'potato': not a torch device"):
        resolve_device("potato")
    with pytest.raises(InputError, match=r"--device cuda:99: torch sees \d+ CUDA device\(s\)"):
        resolve_device("cuda:99")


@pytest.mark.parametrize(
    "argv",
    [
        ["evaluate", "--policy", POLICY, "--modes", "base", "--protocol.tasks", "5", "--protocol.trials", "1"],
        ["build-memory", "--policy", POLICY, "--data", "nowhere"],
        ["train", "--data", "nowhere", "--train.device"],
    ],
)
def test_a_bad_device_is_one_line_before_any_work(argv, tmp_path, capsys):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as e:
        device = ["cuda:99"] if argv[-1] == "--train.device" else ["--device", "cuda:99"]
        main([*argv, *device, "--out", str(out)])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"mapvla {argv[0]}: error: --device cuda:99: torch sees") and "\n" not in err
    assert not out.exists()  # nothing written


def test_evaluation_workers_load_the_policy_on_the_chosen_device(monkeypatch):
    seen = []

    def fake_load(path, device=None):
        seen.append((path, device))
        raise RuntimeError("stop here")

    monkeypatch.setattr("mapvla.policies.load_policy", fake_load)
    job = EvalJob((Variant("base", POLICY, "base"),), Protocol(tasks=(5,), trials=1, seeds=(7,)), device="meta")
    with pytest.raises(RuntimeError, match="stop here"):
        job.open()._agent(job.variants[0])
    assert seen == [(POLICY, "meta")]
    assert EvalJob(job.variants, job.protocol).device == "cpu"  # the default, as before


def test_prompt_control_variants():
    a = evaluate_args(
        "--policy", POLICY, "--library", LIBRARY, "--modes", "base", "mapvla", "--prompts", "library", "random"
    )
    assert [(v.name, v.prompts) for v in _evaluate_variants(a)] == [
        ("base", "library"),
        ("mapvla", "library"),
        ("mapvla+random", "random"),
    ]
    with pytest.raises(SystemExit):  # not a choice
        evaluate_args("--policy", POLICY, "--prompts", "shuffled")


def test_prompt_control_is_checked_and_part_of_a_variant_identity(tmp_path):
    import json

    from mapvla.eval.runner import EvaluationError, check_evaluation

    proto = Protocol(tasks=(5,), trials=1, seeds=(7,))
    with pytest.raises(EvaluationError, match="prompts 'random' needs a mode with prompts, not 'base'"):
        check_evaluation([Variant("b", POLICY, "base", prompts="random")], proto, init_states=[50] * 10)
    with pytest.raises(EvaluationError, match="prompts 'noise' is unknown; allowed: library, random"):
        check_evaluation([Variant("m", POLICY, "mapvla", LIBRARY, prompts="noise")], proto, init_states=[50] * 10)
    # a folder whose "mapvla" ran the library's prompts refuses a "mapvla" with the random control
    (tmp_path / "episodes.jsonl").write_text(json.dumps({"variant": "mapvla", "task": 5, "seed": 7, "trial": 0}) + "\n")
    old = {k: v for k, v in Variant("mapvla", POLICY, "mapvla", LIBRARY).__dict__.items() if k != "prompts"}
    (tmp_path / "protocol.json").write_text(json.dumps({"protocol": {}, "variants": [old]}))  # written before the field
    check_evaluation([Variant("mapvla", POLICY, "mapvla", LIBRARY)], proto, tmp_path, init_states=[50] * 10)
    with pytest.raises(EvaluationError, match="mapvla"):
        check_evaluation(
            [Variant("mapvla", POLICY, "mapvla", LIBRARY, prompts="random")], proto, tmp_path, init_states=[50] * 10
        )


def _bad_prompt_losses(tmp_path):
    bad = tmp_path / "losses.json"
    bad.write_text('{"segmentation": {}}')
    return ["--prompt-losses", str(bad)], [str(bad), "prompt_losses"]


def _missing_ablation_block(tmp_path):
    missing = tmp_path / "no-such-eval"
    return ["--ablation-blocks", str(missing)], [str(missing), "no episodes.jsonl"]


def _bad_chunk_choice(tmp_path):
    bad = tmp_path / "choice.json"
    bad.write_text('{"chunk_choice": {"episodes": [1], "queries": 3}}')
    return ["--chunk-choice", str(bad)], [str(bad), "chunk_choice lacks", "error.oracle"]


@pytest.mark.parametrize("bad_input", [_bad_prompt_losses, _missing_ablation_block, _bad_chunk_choice])
def test_report_checks_its_inputs_before_the_library_diagnostics(tmp_path, capsys, monkeypatch, bad_input):
    import mapvla.experiments.diagnostics as diagnostics

    def no_work(*a, **k):
        raise AssertionError("the library's diagnostics ran before the bad input was refused")

    monkeypatch.setattr(diagnostics, "library_report_extras", no_work)
    args, named = bad_input(tmp_path)
    with pytest.raises(SystemExit) as e:
        main(["report", "--library", LIBRARY, *args, "--out", str(tmp_path / "r")])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and all(x in err for x in named)
    assert not (tmp_path / "r").exists()


def test_a_tag_names_the_memory_mode_variants_only():
    a = evaluate_args(
        "--policy", POLICY, "--library", LIBRARY, "--modes", "base", "stage", "mapvla",
        "--prompts", "library", "random", "--perturbations", "none", "smudge", "--tag", "lr3e-4",
    )  # fmt: skip
    names = [v.name for v in _evaluate_variants(a)]
    assert names == [
        "base", "stage+lr3e-4", "stage+random+lr3e-4", "mapvla+lr3e-4", "mapvla+random+lr3e-4",
        "base@smudge", "stage+lr3e-4@smudge", "stage+random+lr3e-4@smudge", "mapvla+lr3e-4@smudge",
        "mapvla+random+lr3e-4@smudge",
    ]  # fmt: skip


def test_independent_noise_is_a_variant_of_the_full_method_only(capsys):
    a = evaluate_args(
        "--policy", POLICY, "--library", LIBRARY, "--modes", "base", "stage", "mapvla", "--noise", "independent",
    )  # fmt: skip
    vs = {v.name: v for v in _evaluate_variants(a)}
    assert list(vs) == ["base", "stage", "mapvla+independent"]
    assert vs["mapvla+independent"].noise == "independent" and vs["stage"].noise == vs["base"].noise == "shared"
    argv = ["evaluate", "--policy", POLICY, "--modes", "base", "--noise", "independent", "--out", "x"]
    with pytest.raises(SystemExit):
        main(argv)
    assert "--modes has no mapvla" in capsys.readouterr().err


@pytest.mark.parametrize(
    "tag, modes, message",
    [
        ("a b", ["mapvla"], "letters, digits"),
        ("x@y", ["mapvla"], "letters, digits"),
        ("random", ["mapvla"], "reserved"),
        ("action_std", ["mapvla"], "reserved"),
        ("independent", ["mapvla"], "reserved"),
        ("both", ["mapvla"], "--first-pass setting"),
        ("ns0.5", ["mapvla"], "--noise-scale S variant"),
        ("new", ["base"], "--modes base has none"),
    ],
)
def test_a_bad_tag_is_refused(tag, modes, message):
    a = evaluate_args("--policy", POLICY, "--library", LIBRARY, "--modes", *modes, "--tag", tag)
    with pytest.raises(UserError, match=message):
        _evaluate_variants(a)


def test_a_tagged_library_is_its_own_variant_beside_mapvla(tmp_path):
    """The folder refuses a second mapvla with another library; with --tag the other library is mapvla+TAG."""
    import json

    from mapvla.eval.runner import EvaluationError, _write_protocol, check_evaluation

    proto, n_init = Protocol(tasks=(5,), trials=1, seeds=(7,)), [50] * 10
    first = _evaluate_variants(evaluate_args("--policy", POLICY, "--library", LIBRARY, "--modes", "base", "mapvla"))
    (tmp_path / "episodes.jsonl").write_text(json.dumps({"variant": "mapvla", "task": 5, "seed": 7, "trial": 0}) + "\n")
    _write_protocol(tmp_path, first, proto)
    policy16 = str(ROOT / "artifacts" / "pi0tiny-libero10x16" / "checkpoint")
    lib16 = str(ROOT / "artifacts" / "memory-libero10x16")
    again = _evaluate_variants(evaluate_args("--policy", policy16, "--library", lib16, "--modes", "mapvla"))
    with pytest.raises(EvaluationError, match="variant 'mapvla' was evaluated there with another policy"):
        check_evaluation(again, proto, tmp_path, init_states=n_init)
    argv = ("--policy", policy16, "--library", lib16, "--modes", "mapvla", "--tag", "x")
    tagged = _evaluate_variants(evaluate_args(*argv))
    assert [v.name for v in tagged] == ["mapvla+x"] and tagged[0].library == lib16
    check_evaluation(tagged, proto, tmp_path, init_states=n_init)


def test_a_noise_scale_names_every_variant_the_base_included(capsys):
    a = evaluate_args(
        "--policy", POLICY, "--library", LIBRARY, "--modes", "base", "stage", "mapvla", "--noise-scale", "0.5",
        "--tag", "T1", "--perturbations", "none", "smudge",
    )  # fmt: skip
    vs = {v.name: v for v in _evaluate_variants(a)}
    assert list(vs) == [
        "base+ns0.5", "stage+T1+ns0.5", "mapvla+T1+ns0.5", "base+ns0.5@smudge", "stage+T1+ns0.5@smudge",
        "mapvla+T1+ns0.5@smudge",
    ]  # fmt: skip
    assert {v.noise_scale for v in vs.values()} == {0.5}
    assert [v.name for v in _evaluate_variants(evaluate_args("--policy", POLICY, "--modes", "base"))] == ["base"]
    a = evaluate_args("--policy", POLICY, "--modes", "base", "--noise-scale", "-1")
    with pytest.raises(UserError, match="--noise-scale -1: must be a finite number >= 0"):
        _evaluate_variants(a)
    argv = ["evaluate", "--server", "ws://localhost:1", "--modes", "base", "--noise-scale", "0", "--out", "x"]
    with pytest.raises(SystemExit):
        main(argv)
    assert "--noise-scale is evaluated in process" in capsys.readouterr().err


def test_a_library_tuned_for_another_sampler_is_noted(tmp_path):
    import json

    def library(tune):
        d = tmp_path / f"lib{len(list(tmp_path.iterdir()))}"
        d.mkdir()
        (d / "library.json").write_text(json.dumps({"settings": {"tune": tune} if tune is not None else {}}))
        return str(d)

    at0 = library({"noise_scale": 0.0})
    note = _scale_mismatch_note(at0, ["base", "mapvla"], 1.0)
    assert note is not None and "tuned at noise scale 0 " in note and "--noise-scale 1:" in note and at0 in note
    assert _scale_mismatch_note(at0, ["stage"], 0.0) is None
    assert _scale_mismatch_note(at0, ["base"], 1.0) is None  # the base reads no prompt
    old = library(None)  # built before the field: tuned at 1
    assert _scale_mismatch_note(old, ["task"], 1.0) is None
    assert "tuned at noise scale 1 " in _scale_mismatch_note(old, ["task"], 0.5)
    assert _scale_mismatch_note(str(tmp_path / "missing"), ["task"], 0.5) is None  # left to the loader
    # the committed library was tuned at the policy's own sampler
    assert _scale_mismatch_note(LIBRARY, ["mapvla"], 1.0) is None


def test_first_pass_prompted_is_a_variant_of_the_full_method_only(capsys):
    a = evaluate_args(
        "--policy", POLICY, "--library", LIBRARY, "--modes", "base", "stage", "mapvla", "--first-pass", "prompted",
        "--noise", "independent", "--temperature", "1e9", "--tag", "T1e9",
    )  # fmt: skip
    vs = {v.name: v for v in _evaluate_variants(a)}
    assert list(vs) == ["base", "stage+T1e9", "mapvla+both+independent+T1e9"]
    assert vs["mapvla+both+independent+T1e9"].first_pass == "prompted"
    assert vs["stage+T1e9"].first_pass == vs["base"].first_pass == "base"
    for extra, message in (
        (["--policy", POLICY, "--modes", "stage", "--library", LIBRARY], "--modes has no mapvla"),
        (["--server", "ws://localhost:1", "--modes", "mapvla"], "not through --server"),
    ):
        with pytest.raises(SystemExit):
            main(["evaluate", "--first-pass", "prompted", "--out", "x", *extra])
        assert message in capsys.readouterr().err


def test_background_commands_can_run_without_progress_bars():
    p = build_parser()
    for argv in (
        ["build-memory", "--policy", POLICY, "--data", "d", "--out", "o"],
        ["evaluate", "--policy", POLICY, "--out", "o"],
        ["collect", "--tasks", "0", "--out", "o"],
    ):
        assert p.parse_args(argv).no_progress is False
        assert p.parse_args([*argv, "--no-progress"]).no_progress is True


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--memory.bound_granularities", "universal"], "MemoryConfig.bound_granularities needs a bound"),
        (["--memory.window", "0"], "window must be >= 1, got 0"),
        (["--start-from", LIBRARY], f"{LIBRARY}: a library to start from needs --memory.prompt_init coarser"),
        (
            ["--start-from", LIBRARY, "--memory.prompt_init", "coarser"],
            f"{LIBRARY} holds prompts ['stage', 'task', 'universal']: none coarser than",
        ),
    ],
)
def test_a_bad_memory_option_is_one_line_before_any_work(extra, message, tmp_path, capsys):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as e:
        main(["build-memory", "--policy", POLICY, "--data", "nowhere", "--out", str(out), *extra])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"mapvla build-memory: error: {message}") and "\n" not in err
    assert not out.exists()
