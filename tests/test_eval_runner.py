"""Evaluation on the job runner: checks before any worker starts, folder identity, init-state slices, and
small real LIBERO runs (resume, backend equivalence, a policy server as the agent)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mapvla.eval.runner import (
    EPISODES,
    EvalJob,
    EvaluationError,
    Protocol,
    Unit,
    Variant,
    check_evaluation,
    evaluate,
    placement_seed,
    plan_units,
    protocol_identity,
    read_episodes,
    summarize,
    variant_mean,
)
from mapvla.shared.errors import InputError
from mapvla.shared.provenance import machine_description, software_versions

ROOT = Path(__file__).resolve().parents[1]
POLICY = str(ROOT / "artifacts" / "pi0tiny-libero10" / "checkpoint")
LIBRARY = str(ROOT / "artifacts" / "memory-libero10")
COUNTS = (50,) * 10  # init states per task of libero_10
TIMING = {"time", "wall_s", "retrieval_ms", "policy_ms", "load1"}  # where and when, not what

BASE = Variant("base", POLICY, "base")
MAPVLA = Variant("mapvla", POLICY, "mapvla", LIBRARY)


def check(variants=(BASE,), out=None, **protocol):
    check_evaluation(list(variants), Protocol(**{"tasks": (5, 6), **protocol}), out, init_states=COUNTS)


@pytest.mark.parametrize(
    ("protocol", "message"),
    [
        ({"tasks": (11,)}, r"protocol.tasks: task 11 is out of range for libero_10 \(0..9\)"),
        ({"tasks": (-1,)}, r"task -1 is out of range"),
        ({"tasks": ()}, r"protocol.tasks: empty"),
        ({"trials": 0}, r"protocol.trials: 0; must be >= 1"),
        ({"trials": 60}, r"protocol.trials: 60 from first_trial 0 reaches init state 59, but libero_10 task 5 has 50"),
        ({"trials": 5, "first_trial": 46}, r"reaches init state 50, .* \(0..49\)"),
        ({"init_states": (3, 50)}, r"protocol.init_states: \[3, 50\] reaches init state 50"),
        ({"init_states": (3, 3)}, r"repeats an init state"),
        ({"seeds": ()}, r"protocol.seeds: empty"),
        ({"replan": 0}, r"protocol.replan: 0; must be >= 1"),
        ({"max_steps": 0}, r"protocol.max_steps: 0"),
        ({"first_trial": -2}, r"protocol.first_trial: -2"),
        ({"placements": "random"}, r"protocol.placements: 'random' is unknown; allowed: suite, sampled"),
    ],
)
def test_protocol_mistakes_are_one_line_errors(protocol, message):
    with pytest.raises(EvaluationError, match=message) as e:
        check(**protocol)
    assert "\n" not in str(e.value) and isinstance(e.value, InputError) and isinstance(e.value, ValueError)


def test_variant_mistakes_are_one_line_errors(tmp_path):
    cases = [
        ([BASE, Variant("base", POLICY)], r"variant names must be unique; repeated: \['base'\]"),
        ([Variant("x", POLICY, "fancy")], r"variant 'x': mode 'fancy' is unknown; allowed: base, universal"),
        ([Variant("x", str(tmp_path / "nope"))], r"variant 'x': policy checkpoint .*nope does not exist"),
        ([Variant("x", POLICY, "mapvla")], r"variant 'x': mode 'mapvla' needs a memory library"),
        ([Variant("x", POLICY, "stage", str(tmp_path))], r"variant 'x': .*not a memory library|missing"),
        ([Variant("x", POLICY, perturbation="fog")], r"variant 'x': unknown perturbation 'fog'"),
        ([Variant("x", POLICY, temperature=0.0)], r"temperature 0.0; must be > 0"),
        ([Variant("x", POLICY, normalize="zscore")], r"variant 'x': normalize 'zscore' is unknown; allowed: none"),
        ([Variant("x", POLICY, noise="fresh")], r"variant 'x': noise 'fresh' is unknown; allowed: shared"),
        ([Variant("x", POLICY, noise="independent")], r"noise 'independent' concerns mapvla mode's two passes"),
        ([Variant("x", "", server="http://host:1")], r"server 'http://host:1'; must be a ws:// or wss:// URL"),
        ([Variant("x", POLICY, first_pass="twice")], r"variant 'x': first_pass 'twice' is unknown; allowed: base"),
        ([Variant("x", POLICY, first_pass="prompted")], r"first_pass 'prompted' concerns mapvla mode's two passes"),
        ([Variant("x", POLICY, noise_scale=-0.5)], r"variant 'x': noise_scale -0.5; must be a finite number >= 0"),
        ([Variant("x", POLICY, noise_scale=float("nan"))], r"variant 'x': noise_scale nan; must be a finite"),
        ([Variant("x", "", server="ws://h:1", noise_scale=0.0)], r"noise_scale 0.0 is evaluated in process"),
        ([], r"variants: none given"),
    ]
    for variants, message in cases:
        with pytest.raises(EvaluationError, match=message):
            check(variants)


def test_a_library_lacking_a_task_is_refused_before_any_work():
    check([MAPVLA])  # tasks 5 and 6 are in it
    # found by what the task is (the scene's instruction), and the message lists what the library has
    with pytest.raises(
        EvaluationError,
        match=r"protocol.tasks: task 0 of libero_10.*no task of the memory library is 'put both the alphabet soup"
        r".*library has: 'pick up the book",
    ):
        check([BASE, MAPVLA], tasks=(5, 0))
    check([BASE], tasks=(0,))  # the base policy needs no library


def test_init_state_selection():
    assert Protocol(trials=3).trial_ids() == [0, 1, 2]
    assert Protocol(trials=3, first_trial=10).trial_ids() == [10, 11, 12]
    assert Protocol(trials=3, init_states=(7, 2)).trial_ids() == [7, 2]  # an explicit list wins
    units = plan_units([BASE], Protocol(tasks=(5,), seeds=(7, 8), trials=2, first_trial=4))
    assert [u.key for u in units] == ["base|5|7|4", "base|5|7|5", "base|5|8|4", "base|5|8|5"]
    assert {u.group for u in units} == {5}
    # pair by pair: both arms of an init state before the next one (a stopped run leaves whole pairs)
    two = plan_units([BASE, Variant("mapvla", "p", "mapvla", "l")], Protocol(tasks=(1, 2), seeds=(7,), trials=2))
    assert [u.key for u in two[:4]] == ["base|1|7|0", "mapvla|1|7|0", "base|1|7|1", "mapvla|1|7|1"]
    assert len(two) == 8 and [u.group for u in two] == [1] * 4 + [2] * 4
    assert "init states 4..5" in Protocol(trials=2, first_trial=4).describe()


def test_sampled_placements_reach_past_the_suites_init_states():
    from mapvla.experts.collect import attempt_seed

    check(placements="sampled", trials=200, first_trial=40)  # no suite limit: placement i is drawn, not stored
    with pytest.raises(EvaluationError, match="reaches init state 239"):
        check(placements="suite", trials=200, first_trial=40)
    assert "sampled placements 40..239" in Protocol(trials=200, first_trial=40, placements="sampled").describe()
    seeds = {(t, i): placement_seed(t, i) for t in range(10) for i in range(500)}
    assert len(set(seeds.values())) == len(seeds) and all(0 <= s < 2**31 for s in seeds.values())
    assert seeds[(3, 7)] == placement_seed(3, 7)  # a function of (task, trial) alone: every variant and seed agree
    # never a demonstration's placement, whatever seed the collection ran with
    collected = {attempt_seed(c, t, a) for c in range(4) for t in range(10) for a in range(500)}
    assert not collected & set(seeds.values())


def test_the_worker_starts_a_sampled_trial_from_its_placement(monkeypatch):
    import mapvla.envs.perturbations as perturbations
    import mapvla.eval.rollout as rollout
    from mapvla.eval.rollout import EpisodeResult
    from mapvla.eval.runner import EvalWorker

    calls = []

    def fake_run_episode(env, agent, **kw):
        calls.append(kw)
        return EpisodeResult(success=True, steps=1, partial=True, goals_reached=[True], queries=1)

    monkeypatch.setattr(rollout, "run_episode", fake_run_episode)
    monkeypatch.setattr(perturbations, "get_perturbation", lambda name: None)
    for placements, expected in (("sampled", placement_seed(5, 12)), ("suite", None)):
        worker = EvalWorker(EvalJob((BASE,), Protocol(tasks=(5,), placements=placements)))
        monkeypatch.setattr(worker, "_env", lambda task: type("E", (), {"identity": "t"})())
        monkeypatch.setattr(worker, "_agent", lambda v: (object(), False))
        rec = worker.run(Unit("base", 5, 7, 12))
        assert calls[-1]["placement_seed"] == expected and calls[-1]["init_state"] == 12 and calls[-1]["seed"] == 7
        assert (rec["trial"], rec["success"]) == (12, True)


def _folder_with_one_episode(out: Path, protocol: Protocol, variants=(BASE,)) -> None:
    from mapvla.eval.runner import _write_protocol

    out.mkdir(parents=True, exist_ok=True)
    _write_protocol(out, list(variants), protocol)
    rec = EvalJob(tuple(variants), protocol).error_record(Unit("base", 5, 7, 0), "x")
    (out / EPISODES).write_text(json.dumps(rec) + "\n")


def test_a_folder_of_another_protocol_is_refused(tmp_path):
    out = tmp_path / "eval"
    _folder_with_one_episode(out, Protocol(tasks=(5, 6), replan=5))
    check(out=out, replan=5)  # the same protocol: resumes
    check(out=out, replan=5, trials=20, tasks=(5,), seeds=(1,))  # more trials, other tasks or seeds: extends
    check(out=out, max_steps=520)  # None is the suite's 520: the same protocol
    with pytest.raises(EvaluationError, match=r"another protocol \(protocol.replan: stored 5, now 1\)"):
        check(out=out, replan=1)
    with pytest.raises(EvaluationError, match=r"protocol.image_size: stored 128, now 64"):
        check(out=out, image_size=64)
    # trial i of sampled placements is another start than the suite's init state i: never one folder
    with pytest.raises(EvaluationError, match=r"protocol.placements: stored 'suite', now 'sampled'"):
        check(out=out, placements="sampled")
    with pytest.raises(EvaluationError, match=r"variant 'base' was evaluated there with another mode"):
        check([Variant("base", POLICY, "task", LIBRARY)], out=out)
    check([BASE, MAPVLA], out=out)  # a new variant joins the folder
    # a folder with episodes and no protocol.json cannot be trusted
    (out / "protocol.json").unlink()
    with pytest.raises(EvaluationError, match="no protocol.json"):
        check(out=out)


def test_a_library_changed_in_place_is_refused(tmp_path):
    import shutil

    from mapvla.offline.library import MemoryLibrary, library_digest

    lib = tmp_path / "lib"
    shutil.copytree(LIBRARY, lib)
    mine = Variant("mapvla", POLICY, "mapvla", str(lib))
    out = tmp_path / "eval"
    _folder_with_one_episode(out, Protocol(tasks=(5, 6)), variants=(BASE, mine))
    stored = {v["name"]: v for v in json.loads((out / "protocol.json").read_text())["variants"]}
    assert stored["mapvla"]["library_sha256"] == library_digest(lib) and "library_sha256" not in stored["base"]
    check([BASE, mine], out=out)  # the same content: resumes
    # rebuilt in place with other prompts: the path is the same, the episodes would not be
    edited = MemoryLibrary.load(lib)
    edited.prompts["stage"] = edited.prompts["stage"] + 1.0
    edited.save(lib)
    with pytest.raises(EvaluationError, match=r"variant 'mapvla' was evaluated there with other content at library"):
        check([BASE, mine], out=out)
    # a folder written before the digest was recorded resumes as before
    meta = json.loads((out / "protocol.json").read_text())
    for v in meta["variants"]:
        v.pop("library_sha256", None)
    (out / "protocol.json").write_text(json.dumps(meta))
    check([BASE, mine], out=out)


def test_a_library_is_hashed_once_per_content(tmp_path, monkeypatch):
    import shutil

    import mapvla.offline.library as library
    from mapvla.offline.library import MemoryLibrary

    lib = tmp_path / "lib"
    shutil.copytree(LIBRARY, lib)
    calls = []
    real = library.library_digest
    monkeypatch.setattr(library, "library_digest", lambda p: calls.append(p) or real(p))
    variants = [Variant(m, POLICY, m, str(lib)) for m in ("task", "stage", "mapvla")]
    out = tmp_path / "eval"
    _folder_with_one_episode(out, Protocol(tasks=(5, 6)), variants=(BASE, *variants))
    check([BASE, *variants], out=out)
    assert len(calls) == 1  # three variants, a protocol write and a folder check: one read of the files
    edited = MemoryLibrary.load(lib)
    edited.prompts["stage"] = edited.prompts["stage"] + 1.0
    edited.save(lib)
    with pytest.raises(EvaluationError, match="other content at library"):
        check([BASE, *variants], out=out)
    assert len(calls) == 2  # changed files are hashed again


def test_protocol_json_of_an_older_run_is_understood(tmp_path):
    from dataclasses import asdict

    out = tmp_path / "old"
    out.mkdir()
    old = {"protocol": {**asdict(Protocol(tasks=(5,), replan=5)), "tasks": [5], "seeds": [7]}, "variants": []}
    # fields an older version lacked
    del old["protocol"]["first_trial"], old["protocol"]["init_states"], old["protocol"]["placements"]
    (out / "protocol.json").write_text(json.dumps(old))
    (out / EPISODES).write_text(json.dumps({"variant": "base", "task": 5, "seed": 7, "trial": 0, "success": 1}) + "\n")
    check(out=out)
    with pytest.raises(EvaluationError, match="protocol.placements: stored 'suite', now 'sampled'"):
        check(out=out, placements="sampled")
    # a stored identity written before placements existed: its episodes ran from the suite's init states
    ident = protocol_identity(old["protocol"])
    del ident["placements"]
    (out / "protocol.json").write_text(json.dumps({**old, "identity": ident}))
    check(out=out)
    with pytest.raises(EvaluationError, match="protocol.placements: stored 'suite', now 'sampled'"):
        check(out=out, placements="sampled")
    with pytest.raises(EvaluationError, match="protocol.suite: stored 'libero_10', now 'libero_90'"):
        check_evaluation([BASE], Protocol(suite="libero_90", tasks=(5,)), out, init_states=COUNTS)
    assert protocol_identity(old["protocol"])["max_steps"] == 520


def test_job_assets_and_records():
    job = EvalJob((BASE, MAPVLA, Variant("remote", "", server="ws://h:1")), Protocol())
    assert job.assets() == {f"policy:{POLICY}": POLICY, f"library:{LIBRARY}": LIBRARY}
    moved = job.with_assets({f"policy:{POLICY}": "/w/p", f"library:{LIBRARY}": "/w/l"})
    assert [(v.policy, v.library) for v in moved.variants] == [("/w/p", None), ("/w/p", "/w/l"), ("", None)]
    rec = job.error_record(Unit("mapvla", 5, 7, 3), "died")
    assert (rec["success"], rec["steps"], rec["error"]) == (False, 0, "died")
    assert job.record_key(rec) == "mapvla|5|7|3" and job.record_key({"other": 1}) is None
    cells = summarize([rec, {**rec, "trial": 4, "success": True}])
    assert cells["mapvla"][5].trials == 2 and cells["mapvla"][5].successes == 1


def brute_force_variant_mean(eps):
    tasks = sorted({e["task"] for e in eps})
    seeds = sorted({e["seed"] for e in eps})
    task_means = [np.mean([e["success"] for e in eps if e["task"] == t]) for t in tasks]
    per_seed = {}
    for s in seeds:
        rates = [
            np.mean([e["success"] for e in eps if e["task"] == t and e["seed"] == s])
            for t in tasks
            if any(e["task"] == t and e["seed"] == s for e in eps)
        ]
        per_seed[s] = float(np.mean(rates))
    return float(np.mean(task_means)), (float(np.std(list(per_seed.values()))) if len(seeds) > 1 else 0.0), per_seed


def test_summaries_match_a_brute_force_reference():
    rng = np.random.default_rng(0)
    eps = [
        {"variant": "v", "task": t, "seed": s, "trial": i, "success": bool(rng.random() < 0.4)}
        for t in (0, 3)
        for s in (7, 8, 9)
        for i in range(int(rng.integers(1, 6)))
    ]
    mean, std, per_seed = variant_mean(summarize(eps)["v"])
    ref = brute_force_variant_mean(eps)
    assert mean == pytest.approx(ref[0]) and std == pytest.approx(ref[1])
    assert per_seed == pytest.approx(ref[2])


# ----------------------------------------------------------------------------------------------- LIBERO
def strip(eps):
    return sorted(
        ({k: v for k, v in e.items() if k not in TIMING} for e in eps), key=lambda e: (e["variant"], e["task"])
    )


@pytest.mark.libero
def test_evaluate_checks_first_runs_and_resumes_in_libero(tmp_path):
    out = tmp_path / "eval"
    proto = Protocol(tasks=(5,), trials=1, first_trial=3, seeds=(7,), max_steps=10, image_size=32)
    with pytest.raises(EvaluationError, match="task 12 is out of range"):
        evaluate([BASE], Protocol(tasks=(12,)), out, workers=0, progress=False)
    assert not out.exists()  # nothing was started or written
    eps = evaluate([BASE, MAPVLA], proto, out, workers=0, progress=False)
    assert sorted((e["variant"], e["trial"], e["steps"]) for e in eps) == [("base", 3, 10), ("mapvla", 3, 10)]
    assert all(e["queries"] == 2 for e in eps)  # replan 5: queries at steps 0 and 5
    assert all(len(e["chunk_sum"]) == 2 and all(np.isfinite(e["chunk_sum"])) for e in eps)
    # the base and the full method ran the same first observation with the same noise: their chunks differ
    # only by what memory added
    base, full = sorted(eps, key=lambda e: e["variant"])
    assert base["chunk_sum"][0] != full["chunk_sum"][0]
    mem = next(e for e in eps if e["variant"] == "mapvla")
    assert len(mem["d_mem_dims"]) == 2 and all(len(d) == 7 for d in mem["d_mem_dims"] + mem["d_base_dims"])
    assert sum(mem["d_mem_dims"][0]) == pytest.approx(mem["d_mem"][0])
    assert all(e["machine"] == machine_description() and e["load1"] >= 0 for e in eps)
    assert all(e["software"] == software_versions() and e["software"]["mujoco"] != "absent" for e in eps)
    again = evaluate([BASE, MAPVLA], proto, out, workers=0, progress=False)
    assert len(again) == 2 and len(read_episodes(out / EPISODES)) == 2
    stored = json.loads((out / "protocol.json").read_text())
    assert stored["identity"]["max_steps"] == 10 and {v["name"] for v in stored["variants"]} == {"base", "mapvla"}
    with pytest.raises(EvaluationError, match="another protocol"):
        evaluate([BASE], Protocol(tasks=(5,), trials=1, max_steps=10, image_size=32, replan=2), out, workers=0)


@pytest.mark.libero
@pytest.mark.slow
def test_backends_give_identical_episodes_in_libero(tmp_path):
    pytest.importorskip("ray")
    proto = Protocol(tasks=(5, 6), trials=1, seeds=(7,), max_steps=20, image_size=32)
    runs = {}
    for backend, workers in (("inline", 1), ("process", 2), ("ray", 2)):
        runs[backend] = strip(evaluate([MAPVLA], proto, tmp_path / backend, workers, False, backend=backend))
    assert len(runs["inline"]) == 2 and all(e["error"] is None for e in runs["inline"])
    assert runs["process"] == runs["inline"] and runs["ray"] == runs["inline"]


@pytest.mark.libero
def test_a_policy_server_gives_the_in_process_episodes(tmp_path):
    pytest.importorskip("mapvla.serving.client")
    from mapvla.offline.library import MemoryLibrary
    from mapvla.policies import load_policy
    from mapvla.serving.server import PolicyServer, ServerConfig
    from mapvla.serving.session import SessionConfig

    policy = load_policy(POLICY, device="cpu")
    library = MemoryLibrary.load(LIBRARY, fingerprint=policy.fingerprint())
    proto = Protocol(tasks=(5,), trials=1, seeds=(7,), max_steps=12, image_size=64)  # a server takes >= 64 px
    local = evaluate([MAPVLA], proto, tmp_path / "local", workers=0, progress=False)
    with PolicyServer(policy, library, SessionConfig(mode="mapvla"), ServerConfig(port=0)).start() as server:
        remote = evaluate(
            [Variant("mapvla", "", "mapvla", server=server.url)], proto, tmp_path / "remote", workers=0, progress=False
        )
    assert strip(remote) == strip(local)
