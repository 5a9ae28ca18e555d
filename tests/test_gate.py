"""The closed-loop prompt gate: its rule against a plain reference, the screen reader's checks, the command."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from mapvla.cli import _screen_overlap_note, main
from mapvla.eval.runner import Protocol, Variant, _write_protocol
from mapvla.experiments.screen import ScreenError, gate_library, read_screen
from mapvla.offline.gate import Rate, gate_prompts
from mapvla.offline.library import LibraryError, MemoryLibrary, TaskMemory

M, D = 3, 4


def make_library(stages=(2, 3, 1), seed=0) -> MemoryLibrary:
    gen = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    tasks = []
    for i, k in enumerate(stages):
        n = 6 * k
        tasks.append(
            TaskMemory(
                key=f"libero_10/{i}",
                instruction=f"task {i}",
                states=[rng.normal(size=(n, 8)).astype(np.float32)],
                actions=[rng.normal(size=(n, 7)).astype(np.float32)],
                labels=[np.repeat(np.arange(k), 6)],
                num_stages=k,
                reference=0,
                keyposes=np.arange(k + 1),
                suite="libero_10",
                task_id=i,
            )
        )
    # every row distinct and nonzero, so a row says where it came from
    prompts = {
        "universal": torch.rand((1, M, D), generator=gen) + 1,
        "task": torch.rand((len(stages), M, D), generator=gen) + 2,
        "stage": torch.rand((sum(stages), M, D), generator=gen) + 3,
    }
    return MemoryLibrary(fingerprint={"prefix_shape": [M, D]}, settings={"window": 4}, tasks=tasks, prompts=prompts)


def reference_gate(lib: MemoryLibrary, rates: dict[str, list[float]], pooled: dict[str, float], md: float):
    """The rule written out per task, level by level, without the incremental bookkeeping."""
    zeros = torch.zeros(M, D)
    u_kept = pooled["base"] - pooled["universal"] < md
    U = lib.prompts["universal"][0] if u_kept else zeros
    out = {"universal": U[None].clone(), "task": [], "stage": []}
    for t, task in enumerate(lib.tasks):
        rate_u = rates["universal"][t] if u_kept else rates["base"][t]
        t_kept = rate_u - rates["task"][t] < md
        T = lib.prompts["task"][t] if t_kept else U
        rate_t = rates["task"][t] if t_kept else rate_u
        s_kept = rate_t - rates["stage"][t] < md
        first = sum(x.num_stages for x in lib.tasks[:t])
        for k in range(task.num_stages):
            out["stage"].append(lib.prompts["stage"][first + k] if s_kept else T)
        out["task"].append(T)
    return {"universal": out["universal"], "task": torch.stack(out["task"]), "stage": torch.stack(out["stage"])}


@settings(max_examples=200, deadline=None)
@given(
    counts=st.lists(st.lists(st.integers(0, 5), min_size=4, max_size=4), min_size=3, max_size=3),
    md=st.sampled_from([0.01, 0.2, 0.3, 0.5, 1.0]),
)
def test_gate_matches_the_rule_written_out(counts, md):
    lib = make_library()
    arms = ("base", "universal", "task", "stage")
    screen = {a: {t: Rate(counts[t][j], 5) for t in range(3)} for j, a in enumerate(arms)}
    rates = {a: [screen[a][t].rate for t in range(3)] for a in arms}
    pooled = {a: sum(counts[t][j] for t in range(3)) / 15 for j, a in enumerate(arms)}
    got, decisions = gate_prompts(lib, screen, md)
    want = reference_gate(lib, rates, pooled, md)
    for g in ("universal", "task", "stage"):
        assert torch.equal(got[g], want[g]), g
    assert len(decisions) == 1 + 3 + 3
    # the source library is left as it was
    assert torch.equal(lib.prompts["stage"], make_library().prompts["stage"])


def test_a_collapsing_task_prompt_falls_back_and_its_stages_follow():
    lib = make_library()
    five = {t: Rate(4, 5) for t in range(3)}
    screen = {"base": five, "universal": five, "task": {**five, 1: Rate(1, 5)}, "stage": dict(five)}
    screen["stage"][1] = Rate(2, 5)  # above the failed task prompt, but 2 below the universal it fell back to
    got, decisions = gate_prompts(lib, screen, 0.3)
    assert torch.equal(got["task"][1], lib.prompts["universal"][0])
    assert torch.equal(got["task"][0], lib.prompts["task"][0])
    assert torch.equal(got["stage"][2], lib.prompts["universal"][0])  # task 1's stages are rows 2-4
    assert torch.equal(got["stage"][4], lib.prompts["universal"][0])
    assert torch.equal(got["stage"][1], lib.prompts["stage"][1])
    d = {(x.level, x.task): x for x in decisions}
    assert d[("task", 1)].replaced_by == "universal" and d[("stage", 1)].parent == "universal"
    assert d[("stage", 1)].parent_rate == 0.8 and not d[("stage", 1)].kept


def test_gate_refuses_a_screen_without_every_arm_and_task():
    lib = make_library()
    five = {t: Rate(4, 5) for t in range(3)}
    with pytest.raises(LibraryError, match="no 'stage' arm"):
        gate_prompts(lib, {"base": five, "universal": five, "task": five}, 0.3)
    with pytest.raises(LibraryError, match=r"'task' arm lacks task positions \[1, 2\]"):
        gate_prompts(lib, {"base": five, "universal": five, "task": {0: Rate(1, 5)}, "stage": five}, 0.3)
    with pytest.raises(ValueError, match="min_deficit"):
        gate_prompts(lib, {"base": five, "universal": five, "task": five, "stage": five}, 0.0)


# ----------------------------------------------------------------------------------------- the screen folder
def write_screen(
    folder: Path,
    library: str,
    outcomes: dict[str, dict[int, list[bool]]],
    first: int = 40,
    placements: str = "suite",
    **extra,
):
    folder.mkdir(parents=True, exist_ok=True)
    variants = [
        Variant(name="base+ns0", policy="ckpt", mode="base", noise_scale=0.0),
        *(
            Variant(name=f"{g}+x+ns0", policy="ckpt", mode=g, library=extra.get(g, library), noise_scale=0.0)
            for g in ("universal", "task", "stage")
        ),
    ]
    n = max(len(v) for per in outcomes.values() for v in per.values())
    tasks = tuple(sorted(next(iter(outcomes.values()))))
    protocol = Protocol(tasks=tasks, trials=n, seeds=(7,), first_trial=first, placements=placements)
    _write_protocol(folder, variants, protocol)
    names = {"base": "base+ns0", **{g: f"{g}+x+ns0" for g in ("universal", "task", "stage")}}
    with open(folder / "episodes.jsonl", "w") as f:
        for arm, per in outcomes.items():
            for task, oks in per.items():
                for i, ok in enumerate(oks):
                    rec = {"variant": names[arm], "task": task, "seed": 7, "trial": first + i, "success": ok}
                    f.write(json.dumps(rec) + "\n")


def all_arms(per_task: dict[int, list[bool]], **override) -> dict[str, dict[int, list[bool]]]:
    out = {a: {t: list(v) for t, v in per_task.items()} for a in ("base", "universal", "task", "stage")}
    for arm, per in override.items():
        out[arm].update(per)
    return out


@pytest.fixture()
def saved(tmp_path):
    lib = make_library()
    path = tmp_path / "lib"
    lib.save(path)
    return lib, path


def test_gate_library_end_to_end(saved, tmp_path):
    lib, path = saved
    ok = [True, True, True, True, False]
    write_screen(tmp_path / "screen", str(path), all_arms({0: ok, 1: ok, 2: ok}, task={1: [False] * 4 + [True]}))
    gated, decisions, screen = gate_library(path, tmp_path / "screen", tmp_path / "gated", 0.3, command="x")
    back = MemoryLibrary.load(tmp_path / "gated")
    assert torch.equal(back.prompts["task"][1], lib.prompts["universal"][0])
    assert torch.equal(back.prompts["task"][0], lib.prompts["task"][0])
    assert torch.equal(back.prompts["stage"], lib.prompts["stage"])  # stage (4/5) is 3/5 above the 1/5 task prompt
    g = back.settings["gate"]
    assert g["init_states"] == [40, 41, 42, 43, 44] and g["seeds"] == [7] and g["episodes_per_arm"] == 15
    assert g["rates"]["task"]["libero_10/1"] == [1, 5] and g["noise_scale"] == 0.0
    assert [d["task"] for d in g["decisions"] if not d["kept"]] == ["libero_10/1"]
    # a byte-identical copy of the library counts as the screened one; a different library does not
    shutil.copytree(path, tmp_path / "copy")
    gate_library(tmp_path / "copy", tmp_path / "screen", tmp_path / "gated2", 0.3)
    make_library(seed=1).save(tmp_path / "other")
    with pytest.raises(ScreenError, match="no unperturbed 'universal' variant of library"):
        gate_library(tmp_path / "other", tmp_path / "screen", tmp_path / "gated3", 0.3)
    with pytest.raises(ScreenError, match="already holds a library"):
        gate_library(path, tmp_path / "screen", tmp_path / "gated", 0.3)
    with pytest.raises(ScreenError, match="already gated"):
        gate_library(tmp_path / "gated", tmp_path / "screen", tmp_path / "gated4", 0.3)
    with pytest.raises(ScreenError, match="is the source library"):
        gate_library(path, tmp_path / "screen", path, 0.3)
    # the screen recorded the library's content digest: a moved copy is still recognised, an older screen
    # without the digest only by its recorded path (or a byte-identical folder there)
    shutil.move(tmp_path / "copy", tmp_path / "moved")
    shutil.move(path, tmp_path / "away")
    gate_library(tmp_path / "moved", tmp_path / "screen", tmp_path / "gated5", 0.3)
    meta = json.loads((tmp_path / "screen" / "protocol.json").read_text())
    for v in meta["variants"]:
        v.pop("library_sha256", None)
    (tmp_path / "screen" / "protocol.json").write_text(json.dumps(meta))
    with pytest.raises(ScreenError, match="no unperturbed 'universal' variant of library"):
        gate_library(tmp_path / "moved", tmp_path / "screen", tmp_path / "gated6", 0.3)
    shutil.move(tmp_path / "away", path)
    gate_library(tmp_path / "moved", tmp_path / "screen", tmp_path / "gated6", 0.3)


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda o: o["stage"][2].pop(), r"'stage\+x\+ns0' ran 14 episodes, 0 without a base partner and 1 base"),
        (lambda o: [o[a].pop(2) for a in o], r"leaving out library tasks \[.libero_10/2.\]"),
    ],
)
def test_read_screen_refuses_an_unfinished_screen(saved, tmp_path, edit, match):
    lib, path = saved
    outcomes = all_arms({0: [True] * 5, 1: [False] * 5, 2: [True, False] * 2 + [True]})
    edit(outcomes)
    write_screen(tmp_path / "screen", str(path), outcomes)
    with pytest.raises(ScreenError, match=match):
        read_screen(tmp_path / "screen", path, lib)


def test_read_screen_refuses_errors_and_foreign_folders(saved, tmp_path):
    lib, path = saved
    with pytest.raises(ScreenError, match="not an evaluation folder"):
        read_screen(tmp_path / "nothing", path, lib)
    write_screen(tmp_path / "screen", str(path), all_arms({t: [True] * 5 for t in range(3)}))
    with open(tmp_path / "screen" / "episodes.jsonl", "a") as f:
        f.write(json.dumps({"variant": "task+x+ns0", "task": 0, "seed": 7, "trial": 45, "error": "died"}) + "\n")
    with pytest.raises(ScreenError, match="1 episodes of the screen's arms could not be run"):
        read_screen(tmp_path / "screen", path, lib)


def test_cli_gate_prompts(saved, tmp_path, capsys):
    lib, path = saved
    write_screen(tmp_path / "screen", str(path), all_arms({t: [True] * 5 for t in range(3)}, stage={2: [False] * 5}))
    main(["gate-prompts", "--library", str(path), "--screen", str(tmp_path / "screen"), "--out", str(tmp_path / "g")])
    out = capsys.readouterr().out
    assert "| libero_10/2 | 5/5 | 5/5 | 5/5 | 0/5 | kept | -> task |" in out
    assert "1 of 7 prompts replaced" in out and "init states 40..44" in out
    with pytest.raises(SystemExit) as e:
        args = ["--library", str(path), "--screen", str(tmp_path / "screen"), "--out", str(tmp_path / "h")]
        main(["gate-prompts", *args, "--min-deficit", "1.5"])
    assert e.value.code == 2
    assert "error: --min-deficit must be in (0, 1]" in capsys.readouterr().err
    # an evaluation on the screened init states is noted; one beside them is not
    proto = Protocol(trials=10, first_trial=35, seeds=(7,))
    note = _screen_overlap_note(str(tmp_path / "g"), ["stage"], proto)
    assert note is not None and "[40, 41, 42, 43, 44]" in note and "not held out" in note
    assert _screen_overlap_note(str(tmp_path / "g"), ["stage"], Protocol(trials=20, first_trial=0)) is None
    assert _screen_overlap_note(str(tmp_path / "g"), ["base"], proto) is None
    assert _screen_overlap_note(str(tmp_path / "g"), ["stage"], Protocol(trials=10, first_trial=35, seeds=(8,))) is None
    assert _screen_overlap_note(str(path), ["stage"], proto) is None  # an ungated library
    assert back_settings(tmp_path / "g")["placements"] == "suite"
    # a screen on sampled placements: recorded as such, and only a sampled evaluation of those trials overlaps
    write_screen(tmp_path / "sampled", str(path), all_arms({t: [True] * 5 for t in range(3)}), placements="sampled")
    main(["gate-prompts", "--library", str(path), "--screen", str(tmp_path / "sampled"), "--out", str(tmp_path / "s")])
    assert "screen: sampled placements 40..44" in capsys.readouterr().out
    assert back_settings(tmp_path / "s")["placements"] == "sampled"
    assert _screen_overlap_note(str(tmp_path / "s"), ["stage"], proto) is None  # suite init states 35..44
    sampled = Protocol(trials=10, first_trial=35, placements="sampled")
    note = _screen_overlap_note(str(tmp_path / "s"), ["stage"], sampled)
    assert note is not None and "gated on sampled placements [40, 41, 42, 43, 44]" in note


def back_settings(folder: Path) -> dict:
    return MemoryLibrary.load(folder).settings["gate"]


def test_compose_gated_arm_takes_changed_tasks_from_the_gated_variant():
    from mapvla.experiments.screen import changed_tasks, compose_gated_arm

    gate = {
        "rates": {"base": {"a/0": [1, 5], "a/1": [1, 5], "a/2": [1, 5]}},
        "decisions": [
            {"level": "universal", "task": None, "kept": True},
            {"level": "task", "task": "a/1", "kept": False},
            {"level": "task", "task": "a/0", "kept": True},
            {"level": "stage", "task": "a/2", "kept": False},
        ],
    }
    assert changed_tasks(gate, "task") == {"a/1"} and changed_tasks(gate, "mapvla") == {"a/2"}
    assert changed_tasks(gate, "universal") == set()
    ids = {"a/0": 0, "a/1": 1, "a/2": 2}

    def rec(v, t, i, ok, steps=100):
        return {"variant": v, "task": t, "trial": i, "seed": 7, "success": ok, "steps": steps}

    eps = [rec("task+src", t, i, False) for t in range(3) for i in range(4)]
    eps += [rec("task+g", 1, i, True) for i in range(4)]  # the changed task
    eps += [rec("task+g", 0, 0, False), rec("task+g", 0, 1, True, 90)]  # a repeat of an unchanged task
    eps += [rec("task+g", 0, 9, True)]  # a pair the source has not run: the gated variant's, same prompts
    out, check = compose_gated_arm(eps, gate, "task", "task+src", "task+g", ids, name="task+gated")
    assert len(out) == 13 and {r["variant"] for r in out} == {"task+gated"}
    assert [r["composed_from"] for r in out if r["trial"] == 9] == ["task+g"]
    assert [r["success"] for r in out if r["task"] == 1] == [True] * 4
    assert {r["composed_from"] for r in out if r["task"] != 1 and r["trial"] < 9} == {"task+src"}
    assert check == {"repeat_pairs": 2, "same_outcome": 1, "same_steps": 1}
    with pytest.raises(ScreenError, match=r"changed the stage prompts of tasks \[2\]"):
        compose_gated_arm(eps, gate, "stage", "task+src", "task+g", ids)


def test_gated_ladder_script(saved, tmp_path, capsys):
    from conftest import load_script

    lib, path = saved
    ok = [True, True, True, True, False]
    write_screen(tmp_path / "screen", str(path), all_arms({0: ok, 1: ok, 2: ok}, task={1: [False] * 5}))
    gate_library(path, tmp_path / "screen", tmp_path / "gated", 0.3)
    folder = tmp_path / "eval"
    folder.mkdir()
    with open(folder / "episodes.jsonl", "w") as f:
        for t in range(3):
            for i in range(10):
                for v, ok in [("base+ns0", i < 5), ("universal+x+ns0", i < 6), ("task+x+ns0", i < 6 and t != 1)]:
                    f.write(json.dumps({"variant": v, "task": t, "trial": i, "seed": 7, "success": ok}) + "\n")
                for v in ("stage+x+ns0", "mapvla+x+ns0"):
                    f.write(json.dumps({"variant": v, "task": t, "trial": i, "seed": 7, "success": i < 7}) + "\n")
                if t == 1:  # the gated task prompt is the universal one: it succeeds where universal did
                    f.write(
                        json.dumps({"variant": "task+g+ns0", "task": t, "trial": i, "seed": 7, "success": i < 6}) + "\n"
                    )
    script = load_script("gated_ladder")
    args = [
        str(folder),
        "--gated",
        str(tmp_path / "gated"),
        "--source-tag",
        "x",
        "--gated-tag",
        "g",
        "--suffix",
        "+ns0",
    ]
    assert script.main([*args, "--json", str(tmp_path / "l.json")]) == 0
    out = capsys.readouterr().out
    assert "| task vs universal | 30 | 18 vs 18 | +0.0" in out  # gated: task 1 falls back to universal
    assert "| task, gated vs ungated | 30 | 18 vs 12 | +20.0" in out
    assert "changed by the gate: universal: none; task: ['libero_10/1']; stage: none" in out
    rows = json.loads((tmp_path / "l.json").read_text())["rows"]
    assert rows[0]["label"] == "universal vs base" and rows[0]["pairs"] == 30
    assert "- task+gated: 0:6/10 1:6/10 2:6/10 (total 18/30)" in out
    # the gate left the stage prompts alone: gated and ungated stage and MAP-VLA arms are the same episodes
    assert "| stage, gated vs ungated | 30 | 21 vs 21 | +0.0" in out
    assert "| mapvla, gated vs ungated | 30 | 21 vs 21 | +0.0" in out
    # --against: the gated MAP-VLA arm against another variant on the same pairs, or a one-line refusal
    assert script.main([*args, "--against", "base+ns0"]) == 0
    assert "| gated MAP-VLA vs base+ns0 | 30 | 21 vs 15 | +20.0" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        script.main([*args, "--against", "mapvla+other+ns0"])
    assert "--against mapvla+other+ns0: no episodes of that variant" in capsys.readouterr().err
    # the same episodes split over two folders pool to the same ladder; an episode in both is refused
    lo, hi = tmp_path / "lo", tmp_path / "hi"
    lines = (folder / "episodes.jsonl").read_text().splitlines()
    for d, keep in ((lo, lambda r: r["trial"] < 4), (hi, lambda r: r["trial"] >= 4)):
        d.mkdir()
        (d / "episodes.jsonl").write_text("\n".join(x for x in lines if keep(json.loads(x))) + "\n")
    assert script.main([str(lo), str(hi), *args[1:], "--json", str(tmp_path / "p.json")]) == 0
    pooled = json.loads((tmp_path / "p.json").read_text())
    assert [r["difference"] for r in pooled["rows"]] == [r["difference"] for r in rows]
    capsys.readouterr()
    with pytest.raises(SystemExit):
        script.main([str(lo), str(folder), *args[1:]])
    assert "is also in" in capsys.readouterr().err
    # another variant on the universal rung: the task rung is measured against it
    for d, trials in ((lo, range(4)), (hi, range(4, 10))):
        with open(d / "episodes.jsonl", "a") as f:
            for t in range(3):
                for i in trials:
                    rec = {"variant": "universal+u", "task": t, "trial": i, "seed": 7, "success": i < 5}
                    f.write(json.dumps(rec) + "\n")
    assert script.main([str(lo), str(hi), *args[1:], "--universal", "universal+u"]) == 0
    out = capsys.readouterr().out
    assert "| universal vs base | 30 | 15 vs 15 | +0.0" in out and "| task vs universal | 30 | 18 vs 15 | +10.0" in out
    with pytest.raises(SystemExit):
        script.main([str(lo), *args[1:], "--universal", "universal+none"])
    assert "no episodes of that variant" in capsys.readouterr().err
