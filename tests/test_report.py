"""The report's tables from synthetic episode records: counts, Wilson intervals, paired comparisons, no fake spread."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mapvla.eval.stats import pairs_for_power
from mapvla.experiments.report import dual_pass_ratio, latency_stats, write_report
from mapvla.shared.errors import InputError


def _write(folder, records):
    folder.mkdir(parents=True)
    with open(folder / "episodes.jsonl", "w", encoding="utf-8") as f:
        for r in records:
            f.write(json.dumps(r) + "\n")


def _episodes(seeds=(7,)):
    out = []
    for seed in seeds:
        for task in (0, 1):
            for trial in range(10):
                for variant, wins in (("base", 5), ("universal", 5), ("task", 6), ("stage", 6), ("mapvla", 8)):
                    out.append(
                        dict(variant=variant, task=task, seed=seed, trial=trial, success=trial < wins, partial=True)
                    )
    return out


def test_one_seed_report_has_intervals_and_a_paired_difference_but_no_spread(tmp_path):
    _write(tmp_path / "main", _episodes())
    data = write_report(tmp_path / "report", {"main": tmp_path / "main"}, "pytest")
    md = (tmp_path / "report" / "report.md").read_text()
    assert "± 0.0" not in md  # one seed has no spread across seeds
    assert "50.0% (5/10) [24–76]" in md  # per-task rate, counts, Wilson interval
    assert "80.0% (16/20)" in md
    main = data["paired_main"]["mapvla vs base"]
    assert main["pairs"] == 20 and main["improved"] == 6 and main["worsened"] == 0
    assert main["difference"] == pytest.approx(0.3)
    assert main["ci_low"] > 0 and main["mcnemar_p"] == pytest.approx(2 / 2**6)
    assert "+30.0 pts" in md
    ab = data["paired_ablation"]
    # each variant against the base, and each step of the ladder against the one below it
    assert set(ab) == {"universal vs base", "task vs base", "stage vs base", "mapvla vs base"} | {
        "task vs universal", "stage vs task", "mapvla vs stage"
    }  # fmt: skip
    assert ab["universal vs base"]["difference"] == 0 and ab["universal vs base"]["mcnemar_p"] == 1.0
    assert ab["task vs universal"]["difference"] == pytest.approx(0.1) and ab["stage vs task"]["difference"] == 0
    assert ab["mapvla vs stage"]["difference"] == pytest.approx(0.2)
    # what each comparison would need to be resolved at its discordant share (0% for universal vs base: none)
    pw = data["ablation_power"]
    assert "universal vs base" not in pw and pw["mapvla vs stage"]["discordant"] == pytest.approx(0.2)
    assert pw["mapvla vs stage"]["pairs_observed"] == pairs_for_power(0.2, 0.2)
    assert pw["task vs universal"]["pairs_step"] == pairs_for_power(0.1, 0.02) > 20
    assert "pairs for 2 points" in md
    saved = json.loads((tmp_path / "report" / "experiment.json").read_text())
    assert saved["sections"]["main"]["variants"]["base"]["tasks"]["0"]["wilson_95"][0] == pytest.approx(
        0.2366, abs=1e-3
    )


def test_ablation_on_a_slice_compares_every_variant_on_the_same_episodes(tmp_path):
    """Base and MAP-VLA on init states 0-9, universal / task / stage on 0-4 only: the ablation section is over
    the 0-4 slice for every variant (the main section over all of 0-9), and each protocol line says which."""
    eps = [e for e in _episodes() if e["variant"] in ("base", "mapvla") or e["trial"] < 5]
    _write(tmp_path / "main", eps)
    (tmp_path / "main" / "protocol.json").write_text(  # the last request only: init states 0-4
        json.dumps({"protocol": {"suite": "libero_10", "tasks": [0, 1], "trials": 5, "seeds": [7], "first_trial": 0}})
    )
    data = write_report(tmp_path / "report", {"main": tmp_path / "main"}, "pytest")
    md = (tmp_path / "report" / "report.md").read_text()
    main, ablation = md.split("## 2. Ablation")[0], md.split("## 2. Ablation")[1].split("## ")[0]
    assert "10 trials per task and seed (init states 0..9)" in main
    assert "5 trials per task and seed (init states 0..4)" in ablation and "init states 0..9" not in ablation
    assert data["paired_main"]["mapvla vs base"]["pairs"] == 20
    ab = data["paired_ablation"]
    assert {c["pairs"] for c in ab.values()} == {10}  # 2 tasks x init states 0-4
    # base wins trials 0-4, MAP-VLA too: on that slice they are equal, whatever the main run says
    assert ab["mapvla vs base"]["difference"] == 0 and "100.0% (10/10)" in ablation


def test_no_ablation_variant_says_so_instead_of_repeating_the_main_table(tmp_path):
    _write(tmp_path / "main", [e for e in _episodes() if e["variant"] in ("base", "mapvla")])
    data = write_report(tmp_path / "report", {"main": tmp_path / "main"}, "pytest")
    ablation = (tmp_path / "report" / "report.md").read_text().split("## 2. Ablation")[1].split("## ")[0]
    assert "No universal, task or stage prompt episodes" in ablation and "|" not in ablation
    assert "paired_ablation" not in data and not (tmp_path / "report" / "ablation.png").exists()


def test_sections_keep_their_numbers_and_a_missing_one_says_what_makes_it(tmp_path):
    _write(tmp_path / "main", _episodes())
    write_report(tmp_path / "report", {"main": tmp_path / "main"}, "pytest")
    md = (tmp_path / "report" / "report.md").read_text()
    heads = [line.split(".")[0] for line in md.splitlines() if line.startswith("## ")]
    assert heads == [f"## {k}" for k in range(1, 8)]  # in order, none skipped
    assert "Not in this report: no perturbation folder" in md.split("## 3.")[1].split("## ")[0]
    assert "`mapvla report --fewshot FOLDER`" in md.split("## 4.")[1].split("## ")[0]
    # with the folder given the section is the real one
    pert = [dict(e, variant=f"{e['variant']}@cold") for e in _episodes() if e["variant"] in ("base", "mapvla")]
    _write(tmp_path / "pert", pert)
    write_report(tmp_path / "r2", {"main": tmp_path / "main", "perturbations": tmp_path / "pert"}, "pytest")
    md = (tmp_path / "r2" / "report.md").read_text()
    assert "no perturbation folder" not in md and "| cold |" in md and "no few-shot folder" in md


def test_several_seeds_show_the_spread_across_seeds(tmp_path):
    eps = _episodes(seeds=(7, 8))
    for e in eps:  # seed 8: the base wins one more per task
        if e["seed"] == 8 and e["variant"] == "base" and e["trial"] == 5:
            e["success"] = True
    _write(tmp_path / "main", eps)
    data = write_report(tmp_path / "report", {"main": tmp_path / "main"}, "pytest")
    md = (tmp_path / "report" / "report.md").read_text()
    assert "± 5.0%" in md  # base per seed: 50% and 60%
    assert data["paired_main"]["mapvla vs base"]["pairs"] == 40


def test_ensemble_distances_reach_the_report(tmp_path):
    eps = _episodes()
    for e in eps:
        if e["variant"] == "mapvla":
            # two queries: the memory chunk is closer once (by the gripper alone), farther once (by the arm)
            e.update(
                alphas=[0.99, 0.3],
                d_mem=[1.0, 3.0],
                d_base=[6.0, 2.0],
                d_mem_gripper=[0.0, 0.5],
                d_base_gripper=[5.0, 0.5],
            )
    _write(tmp_path / "main", eps)
    data = write_report(tmp_path / "report", {"main": tmp_path / "main"}, "pytest")
    ens = data["ensemble"]
    assert ens["queries"] == 40
    assert ens["memory_closer_fraction"] == pytest.approx(0.5)
    assert ens["decisive_queries"] == 20 and ens["decisive_gripper_share_median"] == pytest.approx(1.0)
    assert ens["gripper_share_median"] == pytest.approx(0.5)
    assert (tmp_path / "report" / "ensemble_distances.png").is_file()


def test_ensemble_options_recompute_alpha_from_the_logged_dimensions(tmp_path):
    eps = _episodes()
    for e in eps:
        if e["variant"] == "mapvla":
            # query 1: the memory chunk wins by the gripper alone (gap 5); query 2: the base wins on the arm by 1
            e.update(d_mem_dims=[[1.0, 0.0], [2.5, 0.5]], d_base_dims=[[1.0, 5.0], [1.5, 0.5]])
    _write(tmp_path / "main", eps)
    std = {0: [0.5, 2.0], 1: [0.5, 2.0]}
    data = write_report(tmp_path / "report", {"main": tmp_path / "main"}, "pytest", extra={"action_std": std})
    opts = {r["option"]: r for r in data["ensemble_options"]}
    paper = opts["paper (T = 1)"]
    assert paper["queries"] == 40 and paper["memory_favoured"] == pytest.approx(0.5)
    # sigmoid(5) ~ 0.993 is decisive and gripper-driven; sigmoid(-1) ~ 0.27 is not decisive
    assert paper["decisive"] == pytest.approx(0.5) and paper["decisive_by_gripper"] == pytest.approx(1.0)
    # a lower temperature makes the arm query decisive too; dropping the gripper leaves only the arm query
    assert opts["T = 0.1"]["decisive"] == pytest.approx(1.0)
    assert opts["T = 0.1"]["decisive_by_gripper"] == pytest.approx(0.5)
    nog = opts["gripper column dropped (T = 1)"]
    assert nog["memory_favoured"] == pytest.approx(0.0) and nog["decisive"] == pytest.approx(0.0)
    # 1/std^2 = (4, 0.25): gaps 1.25 (gripper) and -4 (arm): only the arm query is decisive
    st = opts["action_std (T = 1)"]
    assert st["decisive"] == pytest.approx(0.5) and st["decisive_by_gripper"] == pytest.approx(0.0)
    assert "decisive by gripper" in (tmp_path / "report" / "report.md").read_text()


def test_tuning_report_table(tmp_path):
    rep = {
        "eval_on": "heldout",
        "granularities": {
            "stage": {
                "mean": {"base_loss": 0.4, "prompted_loss": 0.3, "rel_change": -0.25},
                "prompts": [
                    {"base_loss": 0.4, "prompted_loss": 0.3},
                    {"base_loss": 0.4, "prompted_loss": 0.5},
                    {"base_loss": None, "prompted_loss": None},
                ],
                "norms": {"image": {"ratio": 0.03}, "language": {"ratio": 0.26}},
            }
        },
    }
    write_report(tmp_path / "r", {}, "pytest", extra={"tuning_report": rep})
    md = (tmp_path / "r" / "report.md").read_text()
    assert "measured on held-out demonstrations" in md
    assert "| stage | 3 | 0.4000 | 0.3000 | -25.0% | 1/2 | – | 0.03, 0.26 |" in md
    # with the cross-fitted estimate and held-out step selection: its column, and the note on the bias
    rep["tune"] = {"select": "heldout"}
    rep["granularities"]["stage"]["crossfit"] = {"rel_change": 0.02, "below_base": 1, "prompts": 2}
    write_report(tmp_path / "r2", {}, "pytest", extra={"tuning_report": rep})
    md = (tmp_path / "r2" / "report.md").read_text()
    assert "| stage | 3 | 0.4000 | 0.3000 | -25.0% | 1/2 | +2.0% (1/2 below) | 0.03, 0.26 |" in md
    assert "measured where it was chosen and leans optimistic" in md and "both ways" in md


def test_ensemble_option_variants_are_paired_with_base_and_mapvla(tmp_path):
    eps = [e for e in _episodes() if e["variant"] in ("base", "mapvla")]
    eps += [{**e, "variant": "mapvla+action_std", "success": e["trial"] < 9} for e in eps if e["variant"] == "base"]
    _write(tmp_path / "main", eps)
    data = write_report(tmp_path / "report", {"main": tmp_path / "main"}, "pytest")
    opt = data["paired_ensemble_options"]
    assert set(opt) == {"mapvla+action_std vs base", "mapvla+action_std vs mapvla"}
    assert opt["mapvla+action_std vs base"]["difference"] == pytest.approx(0.4)  # 9/10 vs 5/10 per task
    assert opt["mapvla+action_std vs mapvla"]["difference"] == pytest.approx(0.1)  # 9/10 vs 8/10
    assert "Other settings of MAP-VLA" in (tmp_path / "report" / "report.md").read_text()
    # an option run on a slice (init states 0-4): its table covers that slice for every variant
    eps = [e for e in eps if e["variant"] != "mapvla+action_std" or e["trial"] < 5]
    _write(tmp_path / "slice", eps)
    write_report(tmp_path / "r2", {"main": tmp_path / "slice"}, "pytest")
    opts = (tmp_path / "r2" / "report.md").read_text().split("Other settings of MAP-VLA")[1].split("| Comparison")[0]
    assert "(5/10)" not in opts and "| Base VLA | 100.0% (5/5)" in opts  # base over init states 0-4 only
    # two options on different slices (0-4 and 0-9): a table each, neither shrunk to the other's slice
    eps += [{**e, "variant": "mapvla+lr", "success": e["trial"] < 9} for e in eps if e["variant"] == "base"]
    _write(tmp_path / "two", eps)
    write_report(tmp_path / "r3", {"main": tmp_path / "two"}, "pytest")
    opts = (tmp_path / "r3" / "report.md").read_text().split("Other settings of MAP-VLA")[1].split("| Comparison")[0]
    assert "| mapvla+action_std | 100.0% (5/5)" in opts and "| mapvla+lr | 90.0% (9/10)" in opts
    assert "| Base VLA | 100.0% (5/5)" in opts and "| Base VLA | 50.0% (5/10)" in opts


def test_tagged_stage_prompts_are_paired_with_base_stage_and_their_own_full_method(tmp_path):
    """A rebuilt library run as ``stage+NAME`` / ``mapvla+NAME``: the ablation section pairs the tagged stage
    prompt with the base, the committed library's stage prompt and the full method of its own library."""
    eps = _episodes()
    base = [e for e in eps if e["variant"] == "base"]
    eps += [{**e, "variant": "stage+lr", "success": e["trial"] < 7} for e in base if e["trial"] < 8]
    eps += [{**e, "variant": "mapvla+lr", "success": e["trial"] < 9} for e in base]
    _write(tmp_path / "main", eps)
    (tmp_path / "main" / "protocol.json").write_text(
        json.dumps({"protocol": {"suite": "libero_10", "tasks": [0, 1], "trials": 10, "seeds": [7], "first_trial": 0}})
    )
    data = write_report(tmp_path / "report", {"main": tmp_path / "main"}, "pytest")
    tag = data["paired_tagged_prompts"]
    assert set(tag) == {"stage+lr vs base", "stage+lr vs stage", "mapvla+lr vs stage+lr"}
    assert tag["stage+lr vs base"]["pairs"] == 16  # 2 tasks x the init states 0-7 it ran
    assert tag["stage+lr vs base"]["difference"] == pytest.approx(2 / 8)  # 7/8 vs 5/8 per task
    assert tag["stage+lr vs stage"]["difference"] == pytest.approx(1 / 8)  # 7/8 vs 6/8
    assert tag["mapvla+lr vs stage+lr"]["difference"] == pytest.approx(1 / 8)  # 8/8 vs 7/8 on init states 0-7
    ablation = (tmp_path / "report" / "report.md").read_text().split("## 2. Ablation")[1].split("## ")[0]
    summary = ablation.split("Single-prompt variants of another library")[1]
    assert "init states 0..7" in summary and "| stage+lr | 87.5% (14/16)" in summary
    # a perturbed variant is not a tagged prompt
    _write(tmp_path / "pert", [*eps, *({**e, "variant": "stage+lr@cold"} for e in base)])
    assert set(write_report(tmp_path / "r2", {"main": tmp_path / "pert"}, "pytest")["paired_tagged_prompts"]) == set(
        tag
    )


def test_a_scaled_sampler_is_its_own_family_paired_with_its_base_and_its_unscaled_self(tmp_path):
    """``NAME+ns0`` variants: their section pairs each with ``base+ns0``, the rungs with each other and each with
    the same variant at the policy's own sampler, a tagged variant with its mode's plain one at that scale; they
    are not read as tagged prompts or ensemble options."""
    eps = _episodes()
    base = [e for e in eps if e["variant"] == "base"]
    wins = {"base+ns0": 7, "stage+ns0": 8, "mapvla+ns0": 9, "mapvla+T1+ns0": 6}
    for v, w in wins.items():
        eps += [{**e, "variant": v, "success": e["trial"] < w} for e in base]
    # a member stopped early (half the units) does not shrink the other rows of the family's table
    eps += [{**e, "variant": "task+ns0", "success": True} for e in base if e["trial"] < 5]
    _write(tmp_path / "main", eps)
    data = write_report(tmp_path / "report", {"main": tmp_path / "main"}, "pytest")
    ns = data["paired_noise_scale"]["0"]
    assert set(ns) == {
        "stage+ns0 vs base+ns0", "mapvla+ns0 vs base+ns0", "mapvla+T1+ns0 vs base+ns0", "mapvla+ns0 vs stage+ns0",
        "mapvla+T1+ns0 vs mapvla+ns0", "base+ns0 vs base", "stage+ns0 vs stage", "mapvla+ns0 vs mapvla",
        "task+ns0 vs base+ns0", "stage+ns0 vs task+ns0", "task+ns0 vs task",
    }  # fmt: skip
    assert ns["task+ns0 vs base+ns0"]["pairs"] == 10
    assert ns["mapvla+T1+ns0 vs mapvla+ns0"]["difference"] == pytest.approx(-0.3)  # 6/10 vs 9/10
    assert ns["stage+ns0 vs base+ns0"]["difference"] == pytest.approx(0.1)  # 8/10 vs 7/10 per task
    assert ns["base+ns0 vs base"]["difference"] == pytest.approx(0.2)  # 7/10 vs 5/10
    assert ns["mapvla+ns0 vs mapvla"]["difference"] == pytest.approx(0.1)  # 9/10 vs 8/10
    assert "paired_tagged_prompts" not in data
    assert not any("ns0" in k for k in data.get("paired_ensemble_options", {}))
    md = (tmp_path / "report" / "report.md").read_text()
    assert "### A scaled sampler: initial flow noise x 0" in md and "| base+ns0 | 70.0% (14/20)" in md
    assert "| task+ns0 | 100.0% (10/10)" in md


def test_perturbation_table_says_which_cameras_each_perturbation_changes(tmp_path):
    eps = [
        dict(e, variant=f"{e['variant']}@{p}")
        for e in _episodes()
        if e["variant"] in ("base", "mapvla")
        for p in ("smudge", "cold")
    ]
    _write(tmp_path / "pert", eps)
    write_report(tmp_path / "report", {"perturbations": tmp_path / "pert"}, "pytest")
    section = (tmp_path / "report" / "report.md").read_text().split("## 3. Visual perturbations")[1]
    assert "smudge: the agentview camera's pixels; cold: the scene (every camera sees it)." in section
    assert "lens faults, on the third-person camera only by default" in section


def test_main_result_by_block_of_init_states(tmp_path):
    """Two blocks of init states: MAP-VLA gains 3 pairs per task in block 0-9 and loses 1 in block 10-19."""
    eps = _episodes()
    for e in _episodes():
        if e["variant"] in ("base", "mapvla"):
            wins = 5 if e["variant"] == "base" else 4
            eps.append(dict(e, trial=e["trial"] + 10, success=e["trial"] < wins))
    _write(tmp_path / "main", eps)
    data = write_report(tmp_path / "report", {"main": tmp_path / "main"}, "pytest")
    by = data["paired_main_by_block"]
    assert set(by) == {"0-9", "10-19"} and by["0-9"]["pairs"] == by["10-19"]["pairs"] == 20
    assert by["0-9"]["difference"] == pytest.approx(0.3) and by["10-19"]["difference"] == pytest.approx(-0.1)
    assert data["paired_main"]["mapvla vs base"]["pairs"] == 40
    md = (tmp_path / "report" / "report.md").read_text()
    assert "| 10-19 | 20 | 50.0% | 40.0% | -10.0 pts |" in md
    # one block: no block table
    _write(tmp_path / "one", _episodes())
    assert "paired_main_by_block" not in write_report(tmp_path / "r1", {"main": tmp_path / "one"}, "pytest")


def _prompt_losses():
    rec = dict(
        base_loss=0.2243,
        prompted_loss=0.2270,
        rel_change=0.0119,
        ci95=[-0.0057, 0.0315],
        eval_frames=4683,
        prompts_evaluated=143,
        prompts_below_base=58,
    )
    return {"prompt_losses": {"episodes": list(range(20)), "frames": 6626, "stage": rec, "dataset": "d/fresh"}}


def test_prompt_losses_on_other_demos_reach_the_report(tmp_path):
    from mapvla.experiments.report import load_prompt_losses

    f = tmp_path / "fresh.json"
    f.write_text(json.dumps(_prompt_losses()))
    write_report(tmp_path / "r", {}, "pytest", extra={"prompt_losses": [load_prompt_losses(f)]})
    md = (tmp_path / "r" / "report.md").read_text()
    assert "| `d/fresh` | 20 | stage | 0.2243 | 0.2270 | +1.2% [-0.6, +3.1] | 58/143 |" in md
    data = json.loads((tmp_path / "r" / "experiment.json").read_text())
    assert data["prompt_losses"][0]["prompt_losses"]["stage"]["prompts_below_base"] == 58


@pytest.mark.parametrize(
    "content, message",
    [
        (None, "no such file"),
        ("{not json", "not a JSON file"),
        (json.dumps({"segmentation": {}}), "no 'prompt_losses'"),
        (json.dumps({"prompt_losses": {"episodes": []}}), "no universal, task or stage entry"),
        (json.dumps({"prompt_losses": {"stage": {"base_loss": 1.0}}}), "prompt_losses.stage lacks prompted_loss"),
    ],
)
def test_a_bad_prompt_losses_file_is_named_in_one_line(tmp_path, content, message):
    from mapvla.experiments.report import load_prompt_losses
    from mapvla.shared.errors import InputError

    f = tmp_path / "x.json"
    if content is not None:
        f.write_text(content)
    with pytest.raises(InputError, match=message) as e:
        load_prompt_losses(f)
    assert str(f) in str(e.value) and "\n" not in str(e.value)


def _chunk_choice_doc():
    from mapvla.experiments.chunk_choice import SOURCES, summarize_choices

    rng = np.random.default_rng(0)
    n = 40
    a = {f"e_{s}": rng.uniform(0.5, 1.5, n) for s in SOURCES}
    a["e_oracle"] = np.minimum(a["e_base"], a["e_prompted"])
    a.update({k: rng.uniform(0, 1, n) for k in ("distance", "alpha", "d_mem", "d_base", "d_mem_arm", "d_base_arm")})
    a.update({k: rng.uniform(0, 1, n) for k in ("d_mem_cons", "d_base_cons", "d_chunks")})
    a.update(episode=np.repeat([3, 4, 5, 9], 10), task=np.repeat([0, 0, 1, 1], 10), task_keys=np.asarray(["a", "b"]))
    cc = summarize_choices(a, resamples=50)
    return {"chunk_choice": {"replan": 5, "horizon": 8, "dataset": "d/held", **cc}}, cc


def test_chunk_choice_reaches_the_diagnostics(tmp_path):
    from mapvla.experiments.report import _ranges, load_chunk_choice

    assert _ranges([9, 3, 4, 5]) == "3-5, 9" and _ranges([1]) == "1"
    doc, cc = _chunk_choice_doc()
    f = tmp_path / "choice.json"
    f.write_text(json.dumps(doc))
    other = dict(doc["chunk_choice"], library="lib/b", dataset="d/other")
    g = tmp_path / "choice-b.json"
    g.write_text(json.dumps({"chunk_choice": other}))
    write_report(tmp_path / "r", {}, "pytest", extra={"chunk_choice": [load_chunk_choice(f), load_chunk_choice(g)]})
    md = (tmp_path / "r" / "report.md").read_text()
    assert "## 7. Diagnostics" in md and "demonstrations `d/held`, episodes 3-5, 9" in md
    assert "library `lib/b`, demonstrations `d/other`" in md
    r = cc["error"]["prompted"]
    lo, hi = (f"{100 * x:+.1f}%" for x in r["ci95"])
    assert f"| prompted chunk (stage prompt) | {r['mean']:.4f} | {100 * r['rel_to_base']:+.1f}% [{lo}, {hi}] |" in md
    assert f"agrees with the oracle's choice in {100 * cc['choice']['agreement']:.1f}%" in md
    with pytest.raises(InputError, match="no 'chunk_choice'"):
        f.write_text(json.dumps({"prompt_losses": {}}))
        load_chunk_choice(f)


def _timed(variant, machine, policy_ms, load=None):
    rec = dict(variant=variant, task=0, seed=7, trial=0, success=True, partial=True, policy_ms=policy_ms)
    rec["retrieval_ms"] = [0.5] * len(policy_ms) if variant == "mapvla" else []
    if machine is not None:
        rec.update(machine=machine, load1=load)
    return rec


def test_latency_says_where_each_variant_ran_and_compares_only_one_machine(tmp_path):
    same = [_timed("base", "cpu A", [10.0, 20.0, 30.0], 1.0), _timed("mapvla", "cpu A", [26.0, 13.0, 39.0], 3.0)]
    lat = latency_stats(same)
    assert lat["base"]["machines"] == ["cpu A"] and lat["mapvla"]["load1_median"] == 3.0
    assert dual_pass_ratio(lat) == (pytest.approx(1.3), "")
    # records older than the field count as the run's one machine, and say so
    old = latency_stats([_timed("base", None, [10.0]), _timed("mapvla", None, [12.0])])
    assert old["base"]["machines"] == ["unrecorded"] and old["base"]["load1_median"] is None
    assert dual_pass_ratio(old)[0] == pytest.approx(1.2)
    mixed = [_timed("base", "cpu A", [10.0], 1.0), _timed("mapvla", "cpu B", [12.0], 1.0)]
    ratio, why = dual_pass_ratio(latency_stats(mixed))
    assert ratio is None and "different machines (cpu A; cpu B)" in why
    split = [_timed("base", "cpu A", [10.0]), _timed("base", "cpu B", [30.0]), _timed("mapvla", "cpu A", [12.0])]
    assert dual_pass_ratio(latency_stats(split))[0] is None
    _write(tmp_path / "main", mixed)
    data = write_report(tmp_path / "report", {"main": tmp_path / "main"}, "pytest")
    md = (tmp_path / "report" / "report.md").read_text()
    assert "| cpu A | 1.0 |" in md and "No dual-pass ratio: base and MAP-VLA episodes ran on different machines" in md
    assert "dual_pass_ratio" not in json.dumps(data)


def test_paired_rows_say_when_the_two_sides_ran_on_different_machines(tmp_path):
    eps = _episodes()
    for e in eps:  # the ablation modes on a second machine, base and MAP-VLA from a run older than the field
        if e["variant"] in ("universal", "task", "stage"):
            e["machine"] = "cpu B"
    _write(tmp_path / "main", eps)
    data = write_report(tmp_path / "report", {"main": tmp_path / "main"}, "pytest")
    md = (tmp_path / "report" / "report.md").read_text()
    ab = data["paired_ablation"]
    assert ab["stage vs base"]["machines"] == {"base": ["unrecorded"], "stage": ["cpu B"]}
    assert ab["stage vs task"]["machines"] == {"task": ["cpu B"], "stage": ["cpu B"]}
    note = next(line for line in md.splitlines() if line.startswith("*Sides that ran on different"))
    assert "Stage prompt vs Base VLA (cpu B against unrecorded)" in note
    assert "Stage prompt vs Task prompt" not in note and "MAP-VLA vs Base VLA" not in note
    # one machine throughout: no such note
    _write(tmp_path / "same", _episodes())
    write_report(tmp_path / "report2", {"main": tmp_path / "same"}, "pytest")
    assert "Sides that ran on different" not in (tmp_path / "report2" / "report.md").read_text()


def test_perturbations_are_pooled_pair_by_pair_and_the_section_names_its_library(tmp_path):
    # smudge: MAP-VLA wins 3 more of 20 pairs; cold: 2 more; pooled 5 of 40 pairs, each pair inside its perturbation
    eps = []
    for p, gain in (("smudge", 3), ("cold", 2)):
        for task in (0, 1):
            for trial in range(10):
                eps.append(dict(variant=f"base@{p}", task=task, seed=7, trial=trial, success=trial < 4))
                wins = 4 + gain if task == 0 else 4
                eps.append(dict(variant=f"mapvla@{p}", task=task, seed=7, trial=trial, success=trial < wins))
    _write(tmp_path / "pert", eps)
    variants = [
        dict(name=f"{m}@{p}", policy="ck", mode=m, library="lib-a" if m == "mapvla" else None)
        for p in ("smudge", "cold")
        for m in ("base", "mapvla")
    ]
    (tmp_path / "pert" / "protocol.json").write_text(json.dumps({"variants": variants}))
    data = write_report(tmp_path / "report", {"perturbations": tmp_path / "pert"}, "pytest")
    pooled = data["paired_perturbations"]["pooled"]
    assert pooled["pairs"] == 40 and pooled["improved"] == 5 and pooled["worsened"] == 0
    assert pooled["perturbations"] == ["smudge", "cold"]
    assert pooled["difference"] == pytest.approx(5 / 40)
    section = (tmp_path / "report" / "report.md").read_text().split("## 3. Visual perturbations")[1]
    assert "| MAP-VLA vs base, 2 perturbations pooled | 40 |" in section
    assert "memory `lib-a` (mapvla@smudge, mapvla@cold)" in section
    assert "policy `ck`, no memory (base@smudge, base@cold)" in section
    assert "Init states per perturbation" not in section  # both cover init states 0-9
    # smudge extended past cold's init states: the section says which init states each one has
    more = [dict(e, trial=e["trial"] + 10) for e in eps if e["variant"].endswith("@smudge")]
    _write(tmp_path / "ext", eps + more)
    write_report(tmp_path / "r-ext", {"perturbations": tmp_path / "ext"}, "pytest")
    text = (tmp_path / "r-ext" / "report.md").read_text()
    assert "*Init states per perturbation (first-last, count): smudge 0-19 (20); cold 0-9 (10).*" in text
    # one perturbation alone has no pooled row
    _write(tmp_path / "one", [e for e in eps if e["variant"].endswith("@cold")])
    data = write_report(tmp_path / "r1", {"perturbations": tmp_path / "one"}, "pytest")
    assert "pooled" not in data["paired_perturbations"]
    assert "pooled" not in (tmp_path / "r1" / "report.md").read_text()


def test_fewshot_variants_pair_with_the_base_trained_on_the_same_demos(tmp_path):
    eps = []
    for n, wins in ((10, 3), (20, 5)):
        for trial in range(10):
            eps.append(dict(variant=f"base@{n}shot", task=0, seed=7, trial=trial, success=trial < 2))
            eps.append(dict(variant=f"mapvla@{n}shot", task=0, seed=7, trial=trial, success=trial < wins))
    _write(tmp_path / "fs", eps)
    data = write_report(tmp_path / "report", {"fewshot": tmp_path / "fs"}, "pytest")
    fs = data["paired_fewshot"]
    assert sorted(fs) == ["mapvla@10shot vs base@10shot", "mapvla@20shot vs base@20shot"]
    assert fs["mapvla@10shot vs base@10shot"]["improved"] == 1
    assert fs["mapvla@20shot vs base@20shot"]["difference"] == pytest.approx(0.3)


def _ladder_block(trials, machine, wins):
    return [
        dict(variant=v, task=0, seed=7, trial=t, success=t - trials[0] < wins[v], machine=machine)
        for v in wins
        for t in trials
    ]


def test_an_ablation_in_blocks_is_pooled_pair_by_pair_in_section_two(tmp_path):
    wins = {"base": 2, "universal": 3, "task": 4, "stage": 5, "mapvla": 6}
    _write(tmp_path / "a", _ladder_block(range(0, 10), "xeon", wins))
    # the second machine reran init 0-9 of the base and universal prompt: pairs inside b, never across
    _write(
        tmp_path / "b",
        _ladder_block(range(10, 20), "epyc", wins) + _ladder_block(range(0, 10), "epyc", {"base": 1, "universal": 1}),
    )
    with pytest.raises(Exception, match="is paired in both"):
        write_report(tmp_path / "r0", {}, "pytest", ablation_blocks=[tmp_path / "a", tmp_path / "b"])
    # drop folder a's universal episodes: universal vs base pairs only inside b (init 0-19)
    a = [e for e in _ladder_block(range(0, 10), "xeon", wins) if e["variant"] != "universal"]
    (tmp_path / "a" / "episodes.jsonl").unlink()
    (tmp_path / "a").rmdir()
    _write(tmp_path / "a", a)
    data = write_report(
        tmp_path / "r", {"main": tmp_path / "a"}, "pytest", ablation_blocks=[tmp_path / "a", tmp_path / "b"]
    )
    rows = {f"{r['variant']} vs {r['baseline']}": r for r in data["pooled_ablation"]["rows"]}
    assert rows["universal vs base"]["pairs_per_folder"] == {str(tmp_path / "a"): 0, str(tmp_path / "b"): 20}
    assert rows["stage vs base"]["comparison"]["pairs"] == 20
    assert rows["stage vs base"]["comparison"]["improved"] == 6  # 3 per folder
    # base 0-9 of folder b (1 win) pairs with b's universal 0-9 (1 win); base 10-19 (2) with universal 10-19 (3)
    assert rows["universal vs base"]["comparison"]["improved"] == 1
    md = (tmp_path / "r" / "report.md").read_text()
    section = md.split("## 2. Ablation")[1].split("## 3.")[0]
    assert "### The ablation pooled over 2 folder(s), one machine each" in section
    assert "| Stage prompt vs Base VLA | 20 (10 + 10) | 10 vs 4 |" in section
    assert f"folder 2, {tmp_path / 'b'}: epyc" in section
    assert "WARNING" not in section


def test_ablation_blocks_are_checked_before_any_work(tmp_path):
    from mapvla.shared.errors import InputError

    _write(tmp_path / "a", _ladder_block(range(0, 2), "m", {"base": 1, "stage": 2}))
    with pytest.raises(InputError, match="no episodes.jsonl"):
        write_report(tmp_path / "r", {}, "pytest", ablation_blocks=[tmp_path / "a", tmp_path / "nope"])
    with pytest.raises(InputError, match="given twice"):
        write_report(tmp_path / "r", {}, "pytest", ablation_blocks=[tmp_path / "a", tmp_path / "a"])
    assert not (tmp_path / "r").exists()


def test_main_table_is_over_the_episodes_both_arms_ran(tmp_path):
    # the base also ran init states 10-19 (for the universal prompt); MAP-VLA only 0-9
    eps = [dict(variant="base", task=0, seed=7, trial=t, success=t >= 10) for t in range(20)]
    eps += [dict(variant="universal", task=0, seed=7, trial=t, success=False) for t in range(20)]
    eps += [dict(variant="mapvla", task=0, seed=7, trial=t, success=t < 3) for t in range(10)]
    _write(tmp_path / "main", eps)
    data = write_report(tmp_path / "report", {"main": tmp_path / "main"}, "pytest")
    md = (tmp_path / "report" / "report.md").read_text()
    main = md.split("## 1.")[1].split("## 2.")[0]
    assert "10 episodes of one arm without a partner" in main
    assert "0/10" in main and "3/10" in main and "10/20" not in main
    assert data["paired_main"]["mapvla vs base"]["pairs"] == 10
