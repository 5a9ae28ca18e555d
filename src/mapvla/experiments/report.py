"""The experiment report: markdown + JSON + plots, from the evaluation records.

Every table states the protocol it was measured under; every figure comes from ``episodes.jsonl`` files
written by :mod:`mapvla.eval.runner`.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import re
from collections.abc import Collection, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mapvla.eval.runner import Cell, read_episodes, summarize, variant_mean
from mapvla.eval.stats import compare_pairs, compare_variants, paired_outcomes, pairs_for_power, wilson
from mapvla.experiments.pooling import episode_machine
from mapvla.shared.errors import InputError
from mapvla.shared.io import write_json
from mapvla.shared.provenance import machine_description

ABLATION = ("base", "universal", "task", "stage", "mapvla")
ABLATION_LABELS = {
    "base": "Base VLA",
    "universal": "Universal prompt",
    "task": "Task prompt",
    "stage": "Stage prompt",
    "mapvla": "MAP-VLA",
}
PERTURBATIONS = ("smudge", "defocus", "gray_table", "cold", "warm")


@dataclass
class Section:
    name: str
    protocol: dict
    cells: dict[str, dict[int, Cell]]
    episodes: list[dict] = field(default_factory=list)


def load_section(name: str, folder: str | os.PathLike) -> Section | None:
    folder = Path(folder)
    eps = read_episodes(folder / "episodes.jsonl")
    if not eps:
        return None
    proto = {}
    if (folder / "protocol.json").exists():
        proto = json.loads((folder / "protocol.json").read_text(encoding="utf-8"))
    return Section(name, proto, summarize(eps), eps)


def pct(x: float) -> str:
    return "n/a" if x is None or not np.isfinite(x) else f"{100 * x:.1f}%"


def _coverage(episodes: list[dict]) -> tuple[list[int], list[int], list[int]]:
    """Tasks, init states and seeds that ``episodes`` cover."""
    return tuple(sorted({int(e[k]) for e in episodes}) for k in ("task", "trial", "seed"))  # type: ignore[return-value]


def _protocol_line(sec: Section, variants: list[str] | None = None) -> str:
    """The protocol of the section's episodes (of ``variants``, default all): tasks, init states and seeds
    as the episodes cover them (a folder extended by several requests keeps only the last one in
    ``protocol.json``), the rest from the folder's protocol."""
    p = sec.protocol.get("protocol", {})
    eps = [e for e in sec.episodes if variants is None or e["variant"] in variants]
    if not p or not eps:
        return ""
    from mapvla.eval.runner import Protocol

    fields = {k: tuple(v) if isinstance(v, list) else v for k, v in p.items() if k in Protocol.__dataclass_fields__}
    tasks, trials, seeds = _coverage(eps)
    contiguous = trials == list(range(trials[0], trials[-1] + 1))
    fields.update(tasks=tuple(tasks), seeds=tuple(seeds), trials=len(trials), first_trial=trials[0])
    fields["init_states"] = () if contiguous else tuple(trials)
    return (
        f"*Protocol: {Protocol(**fields).describe()}. "
        "Brackets: 95% Wilson interval over the episodes; ± (only with several seeds): standard deviation "
        "across seeds of the per-seed success rate.*"
    )


def _paragraph(text: str) -> list[str]:
    """``text`` and a blank line, or nothing for an empty text."""
    return [text, ""] if text else []


def models_line(protocol: dict, names: Collection[str]) -> str:
    """Which policy checkpoint and which memory library the variants ``names`` ran with, from a folder's
    ``protocol.json`` (a report can join sections evaluated with different libraries)."""
    groups: dict[tuple[str, str | None], list[str]] = {}
    for v in protocol.get("variants", []):
        if v.get("name") in names:
            groups.setdefault((v.get("policy") or "?", v.get("library")), []).append(v["name"])
    if not groups:
        return ""
    parts = []
    for (policy, library), names in groups.items():
        memory = f"memory `{library}`" if library else "no memory"
        parts.append(f"policy `{policy}`, {memory} ({', '.join(names)})")
    return f"*Models: {'; '.join(parts)}.*"


def pooled_perturbation_pairs(sec: Section, perturbations: tuple[str, ...] = PERTURBATIONS):
    """Base vs MAP-VLA over every perturbation together: one pair per (task, init state, seed, perturbation),
    each formed inside its perturbation (``base@p`` with ``mapvla@p``); ``None`` without pairs."""
    pooled: dict[tuple, tuple[bool, bool]] = {}
    unpaired = 0
    names = []
    for p in perturbations:
        pairs, u = paired_outcomes(sec.episodes, f"base@{p}", f"mapvla@{p}")
        if pairs:
            names.append(p)
        unpaired += u
        # the task stays the key's first field: the bootstrap resamples within each task
        pooled.update({(*k, p): v for k, v in pairs.items()})
    c = compare_pairs(pooled, "base@pooled", "mapvla@pooled", unpaired=unpaired)
    return c, names


def fewshot_pairs(names: list[str]) -> list[tuple[str, str]]:
    """Each few-shot variant against the base trained on the same demonstrations: ``mapvla@10shot`` with
    ``base@10shot`` (what ``mapvla run`` names them); a variant without a suffix against ``base``."""
    pairs = []
    for v in names:
        mode, at, suffix = v.partition("@")
        if mode == "base":
            continue
        baseline = f"base@{suffix}" if at else "base"
        if baseline in names:
            pairs.append((baseline, v))
    return pairs


def block_rows(sec: Section, base: str, var: str, labels: dict[str, str], size: int = 10) -> tuple[str, dict]:
    """The paired comparison on each block of ``size`` consecutive init states (0-9, 10-19, ...): whether
    the difference holds across the slices a folder was extended by. Empty with fewer than two blocks."""
    from mapvla.eval.stats import compare_variants

    trials = sorted({int(e["trial"]) for e in sec.episodes if e["variant"] in (base, var)})
    starts = sorted({t // size * size for t in trials})
    if len(starts) < 2:
        return "", {}
    rows = [
        f"By block of {size} init states ({labels.get(var, var)} vs {labels.get(base, base)}, same pairs as above):",
        "",
        "| init states | pairs | baseline | variant | difference | 95% CI | better / worse | McNemar p |",
        "|---|---|---|---|---|---|---|---|",
    ]
    out = {}
    for s0 in starts:
        c = compare_variants([e for e in sec.episodes if s0 <= int(e["trial"]) < s0 + size], base, var)
        if c is None:
            continue
        out[f"{s0}-{s0 + size - 1}"] = c.to_dict()
        rows.append(f"| {s0}-{s0 + size - 1} | {_comparison_cells(c)}")
    return "\n".join(rows), out


def perturbation_cameras_note(names: list[str]) -> str:
    """Which cameras each perturbation changes, read from the perturbations themselves."""
    from mapvla.envs.perturbations import get_perturbation

    parts = []
    for name in names:
        pert = get_perturbation(name)
        if getattr(pert, "mode", "pixels") != "pixels" or not hasattr(pert, "cameras"):
            parts.append(f"{name}: the scene (every camera sees it)")
        else:
            parts.append(f"{name}: the {' and '.join(pert.cameras)} camera's pixels")
    lens = [n for n in names if n in ("smudge", "defocus")]
    why = (
        f" {' and '.join(lens)} are lens faults, on the third-person camera only by default (a dirty or "
        "out-of-focus lens is one camera's fault; the wrist view stays clean, as on a robot whose other camera "
        "is fine)."
        if lens
        else ""
    )
    return f"*What each perturbation changes: {'; '.join(parts)}.{why}*" if parts else ""


def common_units(sec: Section, variants: list[str]) -> Section:
    """The section restricted to the (task, init state, seed) that every one of ``variants`` ran (and to those
    variants), so that their success rates are over the same episodes."""
    have = [v for v in variants if v in sec.cells]
    keys = None
    for v in have:
        k = {(e["task"], e["trial"], e["seed"]) for e in sec.episodes if e["variant"] == v}
        keys = k if keys is None else keys & k
    eps = [e for e in sec.episodes if e["variant"] in have and (e["task"], e["trial"], e["seed"]) in (keys or set())]
    from mapvla.eval.runner import summarize

    return Section(sec.name, sec.protocol, summarize(eps), eps)


def option_groups(sec: Section, variants: list[str]) -> list[list[str]]:
    """``variants`` grouped by the set of (task, init state, seed) each ran, in order of first appearance."""
    groups: dict[frozenset, list[str]] = {}
    for v in variants:
        units = frozenset((e["task"], e["trial"], e["seed"]) for e in sec.episodes if e["variant"] == v)
        groups.setdefault(units, []).append(v)
    return list(groups.values())


def power_markdown(
    comparisons: dict[str, dict], labels: dict[str, str] | None = None, step: float = 0.02
) -> tuple[str, dict]:
    """How many pairs each comparison would need (80% power, two-sided 5%) at its observed share of
    discordant pairs: to see its observed difference, and to see a difference of ``step`` (the paper's
    ablation rungs are 0.5-2.4 points apart). Says whether a ladder that does not climb could have."""
    labels = labels or {}
    rows = [
        "| Comparison | pairs | discordant | observed | pairs for the observed difference "
        f"| pairs for {100 * step:.0f} points |",
        "|---|---|---|---|---|---|",
    ]
    out = {}
    for name, c in comparisons.items():
        q = (c["improved"] + c["worsened"]) / c["pairs"] if c["pairs"] else 0.0
        if q == 0:
            continue
        d = c["difference"]
        seen = pairs_for_power(q, d) if 0 < abs(d) <= q else None
        rung = pairs_for_power(q, step) if step <= q else None
        out[name] = {"pairs": c["pairs"], "discordant": q, "difference": d, "pairs_observed": seen, "pairs_step": rung}
        var, base = name.split(" vs ")
        rows.append(
            f"| {labels.get(var, var)} vs {labels.get(base, base)} | {c['pairs']} | {100 * q:.0f}% | "
            f"{100 * d:+.1f} pts | {seen if seen is not None else '–'} | {rung if rung is not None else '–'} |"
        )
    if not out:
        return "", out
    note = (
        "*Power: pairs a paired comparison needs to detect a difference with 80% probability at two-sided 5%, "
        "at the discordant share it showed (better + worse over pairs); Connor's normal approximation to "
        "McNemar's test (`mapvla.eval.stats.pairs_for_power`). A step whose pairs run above the pairs it had "
        "is unresolved by design, not evidence of no difference.*"
    )
    return "\n".join(rows) + "\n\n" + note, out


def tagged_prompt_variants(sec: Section) -> list[str]:
    """``universal+NAME``, ``task+NAME``, ``stage+NAME`` in the section, ordered by ablation rung then name
    (perturbed variants, ``NAME@perturbation``, belong to the perturbation section; a scaled sampler's,
    ``NAME+nsS``, to :func:`noise_scale_families`)."""
    rung = {m: i for i, m in enumerate(ABLATION)}
    found = [
        v
        for v in sec.cells
        if "+" in v
        and "@" not in v
        and v.split("+", 1)[0] in ("universal", "task", "stage")
        and not _NOISE_SCALE.search(v)
    ]
    return sorted(found, key=lambda v: (rung[v.split("+", 1)[0]], v))


#: the suffix ``mapvla evaluate --noise-scale S`` gives every variant (the base included): ``NAME+nsS``
_NOISE_SCALE = re.compile(r"\+ns([0-9][0-9.e+-]*)$")


def noise_scale_families(sec: Section) -> dict[str, list[str]]:
    """Variants run with a scaled sampler (``NAME+nsS``, no perturbation), by scale ``S`` (as named), each
    list in ablation order (``base+nsS`` first) then by name."""
    rung = {m: i for i, m in enumerate(ABLATION)}
    fams: dict[str, list[str]] = {}
    for v in sec.cells:
        m = _NOISE_SCALE.search(v)
        if m and "@" not in v:
            fams.setdefault(m.group(1), []).append(v)
    return {
        s: sorted(vs, key=lambda v: (rung.get(v.split("+", 1)[0], len(rung)), v))
        for s, vs in sorted(fams.items(), key=lambda kv: float(kv[0]))
    }


def noise_scale_pairs(variants: list[str], cells) -> list[tuple[str, str]]:
    """The comparisons of one scale's family: every variant against that scale's base, each ablation rung
    against the one below it (of those present), every option or tag of a mode against that mode's plain
    variant at the same scale (``stage+TAG+nsS`` against ``stage+nsS``: another library at the same sampler),
    and every variant against itself at the policy's own sampler (the name without ``+nsS``) where that ran too."""
    scaled_base = next((v for v in variants if v.split("+", 1)[0] == "base"), None)
    pairs = [(scaled_base, v) for v in variants if scaled_base and v != scaled_base]
    rungs = [v for v in variants if v.split("+", 1)[0] in ABLATION and v.count("+") == 1]
    pairs += [(a, b) for a, b in zip(rungs, rungs[1:], strict=False) if (a, b) not in pairs]
    plain = {v.split("+", 1)[0]: v for v in rungs}
    pairs += [
        (u, v)
        for v in variants
        if v.count("+") > 1 and (u := plain.get(v.split("+", 1)[0])) is not None and (u, v) not in pairs
    ]
    pairs += [(u, v) for v in variants if (u := _NOISE_SCALE.sub("", v)) in cells]
    return pairs


def _n_seeds(cells: dict[int, Cell]) -> int:
    return len({s for c in cells.values() for s in c.per_seed})


def _rate(successes: int, trials: int) -> str:
    """``95.0% (19/20) [76-99]``: rate, counts and the 95% Wilson interval in points."""
    if not trials:
        return "–"
    lo, hi = wilson(successes, trials)
    return f"{pct(successes / trials)} ({successes}/{trials}) [{100 * lo:.0f}–{100 * hi:.0f}]"


def task_table(sec: Section, variants: list[str], labels: dict[str, str] | None = None) -> str:
    """Success per task and on average, with counts and Wilson intervals; the spread across seeds only
    where there are several seeds (one seed has no spread to report)."""
    labels = labels or {}
    variants = [v for v in variants if v in sec.cells]
    tasks = sorted({t for v in variants for t in sec.cells[v]})
    head = "| Method | " + " | ".join(f"Task {t}" for t in tasks) + " | Avg |"
    sep = "|---|" + "---|" * (len(tasks) + 1)
    rows = [head, sep]
    for v in variants:
        c = sec.cells[v]
        mean, std, _ = variant_mean(c)
        several = _n_seeds(c) > 1
        cells = []
        for t in tasks:
            if t not in c:
                cells.append("–")
                continue
            cells.append(_rate(c[t].successes, c[t].trials) + (f" ± {pct(c[t].std)}" if several else ""))
        n, s = sum(x.trials for x in c.values()), sum(x.successes for x in c.values())
        avg = _rate(s, n) if abs(s / n - mean) < 1e-9 else f"{pct(mean)} (task mean)"
        rows.append(
            f"| {labels.get(v, v)} | "
            + " | ".join(cells)
            + f" | **{avg}**"
            + (f" ± {pct(std)}" if several else "")
            + " |"
        )
    return "\n".join(rows)


def summary_table(sec: Section, variants: list[str], labels: dict[str, str] | None = None) -> str:
    labels = labels or {}
    rows = ["| Variant | Success (episodes) [95% Wilson] | Std across seeds | Episodes |", "|---|---|---|---|"]
    for v in variants:
        if v not in sec.cells:
            continue
        mean, std, _ = variant_mean(sec.cells[v])
        n = sum(c.trials for c in sec.cells[v].values())
        s = sum(c.successes for c in sec.cells[v].values())
        spread = f"± {pct(std)}" if _n_seeds(sec.cells[v]) > 1 else "– (one seed)"
        rows.append(f"| {labels.get(v, v)} | {_rate(s, n)} | {spread} | {n} |")
    return "\n".join(rows)


def _comparison_cells(c, bold: bool = False) -> str:
    """The cells of a paired comparison's table row after its first (pairs ... McNemar p)."""
    diff = f"{100 * c.difference:+.1f} pts"
    return (
        f"{c.pairs} | {pct(c.baseline_success)} | {pct(c.variant_success)} | {f'**{diff}**' if bold else diff} | "
        f"[{100 * c.ci_low:+.1f}, {100 * c.ci_high:+.1f}] | {c.improved} / {c.worsened} | {c.mcnemar_p:.3g} |"
    )


def paired_rows(sec: Section, pairs: list[tuple[str, str]], labels: dict[str, str] | None = None) -> tuple[str, dict]:
    """The paired comparison table (same task, init state and seed) and its JSON."""
    labels = labels or {}
    rows = [
        "| Comparison | pairs | baseline | variant | difference | 95% CI (paired bootstrap) | better / worse "
        "| McNemar p |",
        "|---|---|---|---|---|---|---|---|",
    ]
    out = {}
    apart = []
    for base, var in pairs:
        c = compare_variants(sec.episodes, base, var)
        if c is None:
            continue
        key = f"{var} vs {base}"
        out[key] = c.to_dict()
        machines = {v: variant_machines(sec.episodes, v) for v in (base, var)}
        out[key]["machines"] = machines
        if len(set(machines[base]) | set(machines[var])) > 1:
            apart.append(
                f"{labels.get(var, var)} vs {labels.get(base, base)} "
                f"({'; '.join(machines[var])} against {'; '.join(machines[base])})"
            )
        rows.append(f"| {labels.get(var, var)} vs {labels.get(base, base)} | {_comparison_cells(c, bold=True)}")
    note = (
        "*Pairs: the same (task, init state, seed) and policy noise under both variants. Interval: percentile "
        "bootstrap of the mean paired difference, resampling pairs within each task (10,000 resamples). "
        "McNemar: exact two-sided test on the discordant pairs (better / worse).*"
    )
    if apart:
        # across CPUs the same episode's simulation and policy arithmetic part by float rounding, so a pair
        # whose two sides ran on two machines shares its init state, seed and noise but not its exact path
        note += (
            "\n\n*Sides that ran on different (or unrecorded) machines: "
            + "; ".join(apart)
            + ". Such pairs share init state, seed and policy noise, not the exact simulation (episodes part "
            "by floating-point rounding across CPUs), so their pairing is looser than same-machine pairs.*"
        )
    return ("\n".join(rows) + "\n\n" + note) if out else "", out


def variant_machines(episodes: list[dict], variant: str) -> list[str]:
    """The machines a variant's episode records name."""
    return sorted({episode_machine(e) for e in episodes if e["variant"] == variant})


def latency_stats(episodes: list[dict]) -> dict:
    """Per variant: query count, retrieval and policy time (median, p99), the machines its episodes ran on
    (``unrecorded`` for records older than the field) and the median 1-minute load average at episode end."""
    out = {}
    by: dict[str, dict[str, list]] = {}
    for e in episodes:
        d = by.setdefault(e["variant"], {"retrieval": [], "policy": [], "machines": set(), "load": []})
        d["retrieval"] += e.get("retrieval_ms", [])
        d["policy"] += e.get("policy_ms", [])
        d["machines"].add(episode_machine(e))
        if e.get("load1") is not None:
            d["load"].append(float(e["load1"]))
    for v, d in by.items():
        r, p = np.asarray(d["retrieval"]), np.asarray(d["policy"])
        out[v] = {
            "queries": int(len(p)),
            "retrieval_ms_median": float(np.median(r)) if len(r) else None,
            "retrieval_ms_p99": float(np.percentile(r, 99)) if len(r) else None,
            "policy_ms_median": float(np.median(p)) if len(p) else None,
            "policy_ms_p99": float(np.percentile(p, 99)) if len(p) else None,
            "machines": sorted(d["machines"]),
            "load1_median": float(np.median(d["load"])) if d["load"] else None,
        }
    return out


def dual_pass_ratio(lat: dict) -> tuple[float | None, str]:
    """MAP-VLA's median policy time over the base's, and why there is none where both have timings: episodes
    that ran on different machines do not compare (records without a machine are taken as the run's one
    machine). Without base and MAP-VLA timings there is nothing to say: ``(None, "")``."""
    if "base" not in lat or "mapvla" not in lat or not lat["base"]["policy_ms_median"]:
        return None, ""
    mb, mm = lat["base"]["machines"], lat["mapvla"]["machines"]
    if mb != mm or len(mb) > 1:
        return None, f"base and MAP-VLA episodes ran on different machines ({'; '.join(sorted(set(mb) | set(mm)))})"
    return lat["mapvla"]["policy_ms_median"] / lat["base"]["policy_ms_median"], ""


def alpha_stats(episodes: list[dict], variant: str = "mapvla") -> dict:
    a = np.asarray([x for e in episodes if e["variant"] == variant for x in e.get("alphas", [])])
    if not len(a):
        return {}
    hist, edges = np.histogram(a, bins=10, range=(0, 1))
    return {
        "queries": int(len(a)),
        "mean": float(a.mean()),
        "fraction_above_0.99": float(np.mean(a > 0.99)),
        "fraction_below_0.01": float(np.mean(a < 0.01)),
        "histogram": hist.tolist(),
        "bin_edges": edges.tolist(),
    }


def _ensemble_arrays(episodes: list[dict], variant: str) -> tuple[np.ndarray, ...] | None:
    """Per MAP-VLA query: alpha, d_mem, d_base and their gripper-column parts (None without any)."""
    keys = ("alphas", "d_mem", "d_base", "d_mem_gripper", "d_base_gripper")
    rows = [q for e in episodes if e["variant"] == variant for q in zip(*(e.get(k, []) for k in keys), strict=False)]
    if not rows:
        return None
    return tuple(np.asarray(x, dtype=np.float64) for x in zip(*rows, strict=True))


def ensemble_stats(episodes: list[dict], variant: str = "mapvla") -> dict:
    """What alpha was made of: the distances of the two chunks to the reference actions, per query.

    ``gripper_share`` is the part of ``|d_base - d_mem|`` that comes from the gripper column alone: near 1
    means alpha moves only when the two chunks disagree on opening or closing the gripper."""
    arrays = _ensemble_arrays(episodes, variant)
    if arrays is None:
        return {}
    a, dm, db, gm, gb = arrays
    gap = np.abs(db - dm)
    share = np.divide(np.abs(gb - gm), gap, out=np.zeros_like(gap), where=gap > 0)
    decisive = np.abs(a - 0.5) > 0.4
    return {
        "queries": int(len(a)),
        "d_mem_median": float(np.median(dm)),
        "d_base_median": float(np.median(db)),
        "memory_closer_fraction": float(np.mean(dm < db)),
        "alpha_between_0.1_and_0.9": float(np.mean((a > 0.1) & (a < 0.9))),
        "gripper_share_median": float(np.median(share)),
        "decisive_queries": int(decisive.sum()),
        "decisive_gripper_share_median": float(np.median(share[decisive])) if decisive.any() else None,
    }


def blend_gap_stats(episodes: list[dict], variant: str) -> dict:
    """How far apart the blend's two chunks were, per MAP-VLA query of ``variant``, split by episode outcome.

    ``gap`` is the median of ``|d_mem - d_base| / d_base`` (the prompted chunk's distance to the reference
    actions against the base chunk's, relative to the base's): near 0, alpha sits at 0.5 and the blend
    executes the base chunk whatever the prompt did. Each split (all, failed, succeeded) pools the queries of
    its episodes; a split without queries is None. Episodes of other variants, or without queries, are ignored.
    """
    eps = [e for e in episodes if e.get("variant") == variant]

    def cat(key: str, rows: list[dict]) -> np.ndarray:
        parts = [np.asarray(e.get(key, []), dtype=np.float64) for e in rows]
        return np.concatenate(parts) if parts else np.zeros(0)

    def gap(rows: list[dict]) -> float | None:
        dm, db = cat("d_mem", rows), cat("d_base", rows)
        return float(np.median(np.abs(dm - db) / np.maximum(db, 1e-9))) if len(db) else None

    def med(key: str, rows: list[dict]) -> float | None:
        x = cat(key, rows)
        return float(np.median(x)) if len(x) else None

    failed = [e for e in eps if not e.get("success")]
    succeeded = [e for e in eps if e.get("success")]
    alphas = cat("alphas", eps)
    return {
        "episodes": len(eps),
        "queries": int(len(alphas)),
        "gap": {"all": gap(eps), "failed": gap(failed), "succeeded": gap(succeeded)},
        "d_base_median": {"failed": med("d_base", failed), "succeeded": med("d_base", succeeded)},
        "alpha_mean": float(alphas.mean()) if len(alphas) else None,
        "alpha_above_0.9": float(np.mean(alphas > 0.9)) if len(alphas) else None,
        "retrieval_distance_median": med("retrieval_distance", eps),
    }


def blend_gap_markdown(rows: dict[str, dict]) -> str:
    """A table of :func:`blend_gap_stats` per variant (``{variant: stats}``)."""

    def f(x: float | None, digits: int) -> str:
        return "-" if x is None else f"{x:.{digits}f}"

    lines = [
        "| variant | episodes | queries | median abs(d_mem - d_base) / d_base: all, failed, succeeded | "
        "median d_base: failed, succeeded | mean alpha (prompted) | alpha > 0.9 | median retrieval distance |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for v, s in rows.items():
        g, d = s["gap"], s["d_base_median"]
        lines.append(
            f"| {v} | {s['episodes']} | {s['queries']} | {f(g['all'], 3)}, {f(g['failed'], 3)}, "
            f"{f(g['succeeded'], 3)} | {f(d['failed'], 2)}, {f(d['succeeded'], 2)} | {f(s['alpha_mean'], 2)} | "
            f"{f(s['alpha_above_0.9'], 3)} | {f(s['retrieval_distance_median'], 3)} |"
        )
    return "\n".join(lines) + "\n"


def per_task_successes(episodes: list[dict], variant: str, tasks: Sequence[int]) -> tuple[list[int], int, int]:
    """``(successes per task in ``tasks`` order, successes, episodes)`` of ``variant`` (from :func:`summarize`)."""
    cells = summarize([e for e in episodes if e.get("variant") == variant]).get(variant, {})
    per = [cells[t].successes if t in cells else 0 for t in tasks]
    return per, sum(c.successes for c in cells.values()), sum(c.trials for c in cells.values())


# The ensemble options recomputed on the logged queries: (label, temperature, per-dimension weighting)
ENSEMBLE_OPTIONS = (
    ("paper (T = 1)", 1.0, "none"),
    ("T = 0.1", 0.1, "none"),
    ("T = 10", 10.0, "none"),
    ("action_std (T = 1)", 1.0, "action_std"),
    ("gripper column dropped (T = 1)", 1.0, "no_gripper"),
)


def ensemble_options(
    episodes: list[dict], action_std: dict[int, list[float]] | None = None, variant: str = "mapvla"
) -> list[dict]:
    """Alpha recomputed under each of :data:`ENSEMBLE_OPTIONS` on the very chunks a run logged.

    Every MAP-VLA query logs its two chunks' squared distances to the reference per action dimension
    (``d_mem_dims``, ``d_base_dims``); a temperature ``T`` and per-dimension weights ``w`` give
    ``alpha = sigmoid(sum_a w_a (d_base_a - d_mem_a) / T)`` exactly, without rerunning the policy. What it
    cannot say is how a rollout would go on from a different blend (that needs its own evaluation, e.g.
    ``mapvla evaluate --normalize none action_std``). ``action_std``: per benchmark task, the std of each
    action dimension over the library's demonstrations (the weights are ``1 / std^2``); queries of a task
    without one are left out of that option. Per option: the queries it covers, mean alpha, the fraction in
    which the memory chunk gets the larger weight, the fraction of decisive queries (alpha < 0.1 or > 0.9),
    and of those the fraction the gripper column decides (it carries over half of the weighted gap).
    """
    rows = [
        (int(e.get("task", -1)), np.asarray(dm, dtype=np.float64), np.asarray(db, dtype=np.float64))
        for e in episodes
        if e.get("variant") == variant
        for dm, db in zip(e.get("d_mem_dims", []), e.get("d_base_dims", []), strict=False)
    ]
    if not rows:
        return []
    from mapvla.online.ensemble import stable_sigmoid

    out = []
    for label, temperature, weighting in ENSEMBLE_OPTIONS:
        gaps, grips = [], []
        for task, dm, db in rows:
            w = np.ones_like(dm)
            if weighting == "action_std":
                if not action_std or task not in action_std:
                    continue
                w = 1.0 / np.square(np.asarray(action_std[task], dtype=np.float64))
            elif weighting == "no_gripper":
                w[-1] = 0.0
            diff = (db - dm) * w
            gaps.append(diff.sum())
            grips.append(diff[-1])
        if not gaps:
            continue
        gap, grip = np.asarray(gaps), np.asarray(grips)
        alpha = stable_sigmoid(gap / temperature)
        decisive = np.abs(alpha - 0.5) > 0.4
        by_gripper = np.abs(grip) > 0.5 * np.abs(gap)
        out.append(
            {
                "option": label,
                "temperature": temperature,
                "weighting": weighting,
                "queries": int(len(gap)),
                "alpha_mean": float(alpha.mean()),
                "memory_favoured": float(np.mean(alpha > 0.5)),
                "decisive": float(np.mean(decisive)),
                "decisive_by_gripper": float(np.mean(by_gripper[decisive])) if decisive.any() else None,
            }
        )
    return out


def ensemble_options_markdown(rows: list[dict]) -> str:
    lines = [
        "Alpha recomputed on the same logged queries under other ensemble settings (the chunks are the run's; "
        "how the rollouts would continue is not simulated). Decisive: alpha < 0.1 or > 0.9; by gripper: the "
        "gripper column carries over half of the weighted distance gap.",
        "",
        "| Setting | queries | mean alpha | memory favoured | decisive | decisive by gripper |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        g = r["decisive_by_gripper"]
        lines.append(
            f"| {r['option']} | {r['queries']} | {r['alpha_mean']:.3f} | {100 * r['memory_favoured']:.1f}% | "
            f"{100 * r['decisive']:.1f}% | " + ("–" if g is None else f"{100 * g:.1f}%") + " |"
        )
    return "\n".join(lines)


def plot_ensemble(episodes: list[dict], path: Path, variant: str = "mapvla") -> bool:
    """Histogram of d_base - d_mem (whole chunk) and of its gripper-column part."""
    arrays = _ensemble_arrays(episodes, variant)
    if arrays is None:
        return False
    _, dm, db, gm, gb = arrays
    plt = _plt()
    whole, grip = db - dm, gb - gm
    lim = float(np.percentile(np.abs(whole), 99)) or 1.0
    fig, ax = plt.subplots(figsize=(6, 3.2))
    bins = np.linspace(-lim, lim, 41)
    ax.hist(np.clip(whole, -lim, lim), bins=bins, alpha=0.6, label="whole chunk")
    ax.hist(np.clip(grip, -lim, lim), bins=bins, alpha=0.6, label="gripper column")
    ax.set_xlabel("d_base - d_mem (alpha > 0.5 where positive)")
    ax.set_ylabel("queries")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def stage_jump_stats(episodes: list[dict], variant: str) -> dict:
    changes, backs, queries = 0, 0, 0
    for e in episodes:
        if e["variant"] != variant:
            continue
        s = [0] + list(e.get("stages", []))
        d = np.diff(s)
        changes += int(np.sum(d != 0))
        backs += int(np.sum(d < 0))
        queries += len(s) - 1
    if not queries:
        return {}
    return {
        "queries": queries,
        "stage_changes_per_query": changes / queries,
        "backward_jumps_per_query": backs / queries,
    }


def partial_table(sec: Section, variants: list[str], two_part: list[int], labels=None) -> str:
    labels = labels or {}
    rows = [
        "| Task | " + " | ".join(f"{labels.get(v, v)} partial | {labels.get(v, v)} complete" for v in variants) + " |"
    ]
    rows.append("|---|" + "---|---|" * len(variants))
    evaluated = {t for v in variants for t in sec.cells.get(v, {})}
    for t in [t for t in two_part if t in evaluated]:
        cells = []
        for v in variants:
            c = sec.cells.get(v, {}).get(t)
            cells += [pct(c.partial), pct(c.mean)] if c else ["–", "–"]
        rows.append(f"| {t} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


# ---------------------------------------------------------------------------------------------- plots


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_tasks(sec: Section, variants: list[str], path: Path, labels=None, title="") -> None:
    plt = _plt()
    labels = labels or {}
    variants = [v for v in variants if v in sec.cells]
    tasks = sorted({t for v in variants for t in sec.cells[v]})
    x = np.arange(len(tasks) + 1)
    w = 0.8 / max(1, len(variants))
    fig, ax = plt.subplots(figsize=(max(6, 0.9 * len(x) + 2), 3.6), dpi=120)
    for k, v in enumerate(variants):
        c = sec.cells[v]
        mean, std, _ = variant_mean(c)
        ys = [c[t].mean if t in c else np.nan for t in tasks] + [mean]
        es = [c[t].std if t in c else 0 for t in tasks] + [std]
        ax.bar(
            x + (k - (len(variants) - 1) / 2) * w,
            np.asarray(ys) * 100,
            w,
            yerr=np.asarray(es) * 100,
            label=labels.get(v, v),
            capsize=2,
        )
    ax.set_xticks(x, [f"T{t}" for t in tasks] + ["avg"])
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=8, ncol=min(5, len(variants)))
    ax.set_title(title, fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_summary(sec: Section, variants: list[str], path: Path, labels=None, title="") -> None:
    plt = _plt()
    labels = labels or {}
    variants = [v for v in variants if v in sec.cells]
    means, stds = zip(*[variant_mean(sec.cells[v])[:2] for v in variants], strict=True) if variants else ((), ())
    fig, ax = plt.subplots(figsize=(max(4, 1.2 * len(variants) + 1), 3.4), dpi=120)
    ax.bar(range(len(variants)), np.asarray(means) * 100, yerr=np.asarray(stds) * 100, capsize=3, color="#4c72b0")
    for i, m in enumerate(means):
        ax.text(i, m * 100 + 2, f"{100 * m:.1f}", ha="center", fontsize=8)
    ax.set_xticks(range(len(variants)), [labels.get(v, v) for v in variants], rotation=20, fontsize=8)
    ax.set_ylabel("mean success (%)")
    ax.set_ylim(0, 105)
    ax.set_title(title, fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_alpha(stats: dict, path: Path) -> None:
    if not stats:
        return
    plt = _plt()
    fig, ax = plt.subplots(figsize=(4.5, 3), dpi=120)
    edges = np.asarray(stats["bin_edges"])
    ax.bar(edges[:-1], stats["histogram"], width=np.diff(edges), align="edge", edgecolor="k", color="#dd8452")
    ax.set_xlabel("alpha (weight of the memory-prompted chunk)")
    ax.set_ylabel("queries")
    ax.set_title("ensembling weight over all MAP-VLA queries", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------- report


def machine() -> str:
    return machine_description()


def tuning_report_markdown(rep: dict) -> str:
    """The prompt-tuning table from a library's ``tuning_report.json``: per granularity, the frame-weighted
    base and prompted flow-matching loss on the evaluation frames (held-out demos where there are some),
    how many prompts beat the base, and the prompt norms against the prefix-token norms."""
    on = rep.get("eval_on", "train")
    where = "held-out demonstrations" if on == "heldout" else "the tuning frames (no held-out demos)"
    lines = [
        f"Prompt tuning, measured on {where} with fixed noise and flow time (`tuning_report.json`):",
        "",
        "| Granularity | prompts | base loss | prompted loss | change | prompts below base | "
        "change, step chosen on the other fold | prompt / token norm (image, language) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    any_cf = False
    for g in ("universal", "task", "stage"):
        r = rep.get("granularities", {}).get(g)
        if not r:
            continue
        rows = [
            x for x in r.get("prompts", []) if x.get("base_loss") is not None and x.get("prompted_loss") is not None
        ]
        below = sum(x["prompted_loss"] < x["base_loss"] for x in rows)
        m = r.get("mean") or {}
        norms = r.get("norms") or {}
        ratio = ", ".join(
            f"{norms[k]['ratio']:.2f}" if norms.get(k, {}).get("ratio") is not None else "–"
            for k in ("image", "language")
        )
        change = m.get("rel_change")
        cf = r.get("crossfit") or {}
        any_cf = any_cf or bool(cf)
        cf_cell = (
            f"{100 * cf['rel_change']:+.1f}% ({cf['below_base']}/{cf['prompts']} below) | "
            if cf.get("rel_change") is not None
            else "– | "
        )
        lines.append(
            f"| {g} | {len(r.get('prompts', []))} | "
            + (f"{m['base_loss']:.4f} | {m['prompted_loss']:.4f} | " if m else "– | – | ")
            + (f"{100 * change:+.1f}% | " if change is not None else "– | ")
            + f"{below}/{len(rows)} | {cf_cell}{ratio} |"
        )
    sel = (rep.get("tune") or {}).get("select")
    if sel in ("heldout", "heldout_shared"):
        chosen = (
            "Each prompt's step is chosen by its lowest loss on these frames"
            if sel == "heldout"
            else "One step per granularity is chosen by the lowest loss over all these frames"
        )
        lines += [
            "",
            f"*{chosen} (step 0 is the base or the coarser start), so "
            '"change" is measured where it was chosen and leans optimistic. '
            + (
                '"Step chosen on the other fold": the step chosen on one held-out demonstration per task and '
                "the loss measured on the other, both ways: the estimate the choice does not bias.*"
                if any_cf
                else "This library predates the cross-fitted estimate (rebuild it to get one).*"
            ),
        ]
    return "\n".join(lines)


_PROMPT_LOSS_FIELDS = ("base_loss", "prompted_loss", "rel_change", "ci95", "prompts_below_base", "prompts_evaluated")


def load_prompt_losses(path: str | os.PathLike) -> dict:
    """A ``mapvla diagnose --policy --data --out`` file, checked for what the report's table reads."""
    f = Path(path)
    try:
        doc = json.loads(f.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{f}: no such file (write it with mapvla diagnose --policy P --data D --out {f})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(f"{f}: not a JSON file ({e})") from None
    pl = doc.get("prompt_losses") if isinstance(doc, dict) else None
    if not isinstance(pl, dict):
        raise InputError(f"{f}: no 'prompt_losses' (mapvla diagnose writes it only with --policy and --data)")
    grans = [g for g in ("universal", "task", "stage") if isinstance(pl.get(g), dict)]
    if not grans:
        raise InputError(f"{f}: 'prompt_losses' holds no universal, task or stage entry")
    for g in grans:
        missing = [k for k in _PROMPT_LOSS_FIELDS if k not in pl[g]]
        if missing:
            raise InputError(f"{f}: prompt_losses.{g} lacks {', '.join(missing)}")
    return {"file": str(f), "prompt_losses": pl}


def _ranges(values) -> str:
    """Sorted integers as runs: ``[0, 1, 2, 5, 7, 8]`` -> ``"0-2, 5, 7-8"``."""
    vs = sorted({int(v) for v in values})
    runs: list[list[int]] = []
    for v in vs:
        if runs and v == runs[-1][1] + 1:
            runs[-1][1] = v
        else:
            runs.append([v, v])
    return ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in runs)


def load_chunk_choice(path: str | os.PathLike) -> dict:
    """A ``mapvla diagnose --chunk-choice --out`` file, checked for what the report reads."""
    from mapvla.experiments.chunk_choice import SOURCES

    f = Path(path)
    try:
        doc = json.loads(f.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(
            f"{f}: no such file (write it with mapvla diagnose --policy P --data D --chunk-choice --out {f})"
        ) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(f"{f}: not a JSON file ({e})") from None
    cc = doc.get("chunk_choice") if isinstance(doc, dict) else None
    if not isinstance(cc, dict):
        raise InputError(f"{f}: no 'chunk_choice' (mapvla diagnose writes it only with --chunk-choice)")
    missing = [
        k
        for k in ("episodes", "queries", "replan", "horizon", "error", "choice", "by_retrieval_distance")
        if k not in cc
    ]
    missing += [f"error.{s}" for s in SOURCES if s not in cc.get("error", {})]
    if missing:
        raise InputError(f"{f}: chunk_choice lacks {', '.join(missing)}")
    return cc


def prompt_losses_markdown(runs: list[dict]) -> str:
    """The prompts against the base on demonstrations measured apart from the library (``mapvla diagnose
    --policy --data --out``): per file and granularity, the frame means, the relative change with its 95%
    bootstrap interval over episodes, and how many prompts are below the base. Nothing here chose a step, so
    on demonstrations that neither training nor tuning saw this is the unbiased figure."""
    lines = [
        "The prompts on demonstrations measured apart from the library (`mapvla diagnose --policy --data`; same "
        "fixed noise and flow time for prompt and base; interval: bootstrap over episodes):",
        "",
        "| Demonstrations | episodes | granularity | base loss | prompted loss | change (95% CI) | "
        "prompts below base |",
        "|---|---|---|---|---|---|---|",
    ]
    for run in runs:
        pl = run["prompt_losses"]
        for g in ("universal", "task", "stage"):
            r = pl.get(g)
            if not r:
                continue
            lo, hi = r["ci95"]
            lines.append(
                f"| `{pl.get('dataset', run.get('file', '?'))}` | {len(pl.get('episodes', []))} | {g} | "
                f"{r['base_loss']:.4f} | {r['prompted_loss']:.4f} | {100 * r['rel_change']:+.1f}% "
                f"[{100 * lo:+.1f}, {100 * hi:+.1f}] | {r['prompts_below_base']}/{r['prompts_evaluated']} |"
            )
    return "\n".join(lines)


#: the sections that need their own evaluation folder: number, title, what makes them
MISSING_SECTIONS = (
    (
        3,
        "Visual perturbations",
        "no perturbation folder was given (`mapvla evaluate --modes base mapvla --perturbations NAME ...` into a "
        "folder, then `mapvla report --perturbations FOLDER`).",
    ),
    (
        4,
        "Few-shot",
        "no few-shot folder was given (`mapvla train` and `mapvla build-memory` with `--demos-per-task N`, "
        "evaluated into a folder, then `mapvla report --fewshot FOLDER`; `mapvla run` does all of it).",
    ),
)


def check_blocks(folders: list[str | os.PathLike]) -> None:
    """``--ablation-blocks``: refuse a folder without records or one given twice, before any work starts."""
    from mapvla.experiments.pooling import check_folders

    try:
        check_folders(folders)
    except InputError as e:
        raise InputError(f"--ablation-blocks: {e}") from None


def _folder_models(folder: str, names: set[str]) -> str:
    p = Path(folder) / "protocol.json"
    if not p.is_file():
        return ""
    return models_line(json.loads(p.read_text(encoding="utf-8")), names)


def pooled_ablation_markdown(blocks: dict[str, list[dict]]) -> tuple[str, dict]:
    """The ablation's ladder over several folders, one per machine, every pair formed inside its folder
    (:mod:`mapvla.experiments.pooling`), with the pairs each step would need."""
    from mapvla.experiments.pooling import LADDER_PAIRS, pool, render

    try:
        rows = pool(blocks, LADDER_PAIRS)
    except ValueError as e:
        raise InputError(f"--ablation-blocks: {e}") from None
    folders = list(blocks)
    comparisons = {f"{r['variant']} vs {r['baseline']}": r["comparison"] for r in rows if r["comparison"]}
    pw_md, pw = power_markdown(comparisons, ABLATION_LABELS)
    lines = [
        f"### The ablation pooled over {len(folders)} folder(s), one machine each",
        "",
        "*Every pair is formed inside one folder (the same machine, so the two episodes of a pair part only by the "
        "variant); the bootstrap resamples pairs within each task. Pairs per folder in brackets, in the order of "
        "the folders below.*",
        "",
    ]
    for i, f in enumerate(folders):
        cov = _coverage([e for e in blocks[f] if e.get("variant") in ABLATION])
        models = _folder_models(f, {e.get("variant") for e in blocks[f]})
        lines.append(
            f"- folder {i + 1}, `{f}`: tasks {cov[0]}, init states {cov[1][0]}-{cov[1][-1]}, seeds {cov[2]}"
            + (f"; {models.strip('*')}" if models else "")
            if cov[1]
            else f"- folder {i + 1}, `{f}`: no ablation episodes"
        )
    lines += ["", render(rows, folders, ABLATION_LABELS), ""]
    if pw_md:
        lines += [pw_md, ""]
    return "\n".join(lines).rstrip(), {"folders": folders, "rows": rows, "power": pw}


def write_report(
    out_dir: str | os.PathLike,
    sections: dict[str, str | os.PathLike],
    command: str,
    extra: dict | None = None,
    two_part_tasks: tuple[int, ...] = (0, 1, 2, 3, 4, 6, 7, 9),
    ablation_blocks: list[str | os.PathLike] | None = None,
) -> dict:
    """Write ``report.md``, ``experiment.json`` and plots into ``out_dir`` from evaluation folders.

    ``sections`` maps a section name (``main``, ``perturbations``, ``fewshot``) to its evaluation folder.
    ``ablation_blocks``: folders of one more ablation, one per machine (:func:`pooled_ablation_markdown`).
    """
    pooled_blocks = None
    if ablation_blocks:
        from mapvla.experiments.pooling import read_blocks

        check_blocks(ablation_blocks)
        pooled_blocks = read_blocks(ablation_blocks)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    loaded = {k: s for k, s in ((k, load_section(k, f)) for k, f in sections.items()) if s is not None}
    extra = extra or {}
    date = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    md = ["# MAP-VLA on LIBERO-Long: experiment report", ""]
    md += [f"Generated {date} on {machine()} by `{command}`.", ""]
    data: dict = {"command": command, "date": date, "machine": machine(), "sections": {}}
    data.update({k: v for k, v in extra.items() if not k.endswith("markdown")})
    if extra.get("markdown"):
        md += [extra["markdown"], ""]

    blocks: dict[int, list[str]] = {}
    head = md
    if "main" in loaded:
        sec = loaded["main"]
        md = blocks.setdefault(1, [])
        # the table over the episodes both arms ran: a folder whose base also ran init states that MAP-VLA did
        # not (for another variant) would otherwise compare two rates over different episodes
        main_sec = common_units(sec, ["base", "mapvla"]) if {"base", "mapvla"} <= set(sec.cells) else sec
        arms = sum(1 for e in sec.episodes if e["variant"] in ("base", "mapvla"))
        md += ["## 1. Main result: base policy vs MAP-VLA", "", _protocol_line(main_sec, ["base", "mapvla"]), ""]
        md += _paragraph(models_line(sec.protocol, {"base", "mapvla"} & set(sec.cells)))
        if len(main_sec.episodes) < arms:
            md += [
                f"*Over the (task, init state, seed) that both ran: {arms - len(main_sec.episodes)} episodes of one "
                "arm without a partner (run for another variant) are left out of this table.*",
                "",
            ]
        md += [task_table(main_sec, ["base", "mapvla"], ABLATION_LABELS), ""]
        paired_md, paired = paired_rows(sec, [("base", "mapvla")], ABLATION_LABELS)
        if paired_md:
            md += [paired_md, ""]
        data["paired_main"] = paired
        blocks_md, by_block = block_rows(sec, "base", "mapvla", ABLATION_LABELS)
        if blocks_md:
            md += [blocks_md, ""]
            data["paired_main_by_block"] = by_block
        # variants of the full method with another ensemble setting (``mapvla+action_std``), run into the same
        # folder: paired with the base and with the paper's MAP-VLA on the same episodes
        options = sorted(
            v for v in sec.cells if v.startswith("mapvla+") and "@" not in v and not _NOISE_SCALE.search(v)
        )
        if options:
            md += [
                "Other settings of MAP-VLA (`+action_std`: the ensemble distance over the demos' action std; "
                "`+random`: every prompt replaced by a random one of the same norm per token, a control; any other "
                "`+NAME`: `mapvla evaluate --tag NAME`, another library, policy or temperature, named in the folder's "
                "`protocol.json`), on the same (task, init state, seed):",
                "",
            ]
            # an option usually runs on a slice of the main pairs, and options on different slices: one table per
            # slice, each over the units that its options, the base and MAP-VLA all ran
            for group in option_groups(sec, options):
                opt_sec = common_units(sec, ["base", "mapvla", *group])
                md += [_protocol_line(opt_sec), "", task_table(opt_sec, ["base", "mapvla", *group], ABLATION_LABELS)]
                md += [""]
            opt_md, opt = paired_rows(
                sec, [(b, v) for v in options for b in ("base", "mapvla") if b in sec.cells], ABLATION_LABELS
            )
            if opt_md:
                md += [opt_md, ""]
            data["paired_ensemble_options"] = opt
        plot_tasks(main_sec, ["base", "mapvla"], out / "main_per_task.png", ABLATION_LABELS, "success per task")
        md += ["![per task](main_per_task.png)", ""]
        md = blocks.setdefault(2, [])
        md += ["## 2. Ablation", ""]
        if any(v in sec.cells for v in ABLATION[1:4]):
            # every variant over the same episodes: the ablation usually runs on a slice of the main run's pairs
            ab_sec = common_units(sec, list(ABLATION))
            present = [v for v in ABLATION if v in ab_sec.cells]
            md += [_protocol_line(ab_sec), ""]
            if len(ab_sec.episodes) < len(sec.episodes):
                md += [
                    "*On the (task, init state, seed) that every variant below ran; the base and MAP-VLA rows are "
                    "the main run's episodes on those pairs.*",
                    "",
                ]
            md += [summary_table(ab_sec, present, ABLATION_LABELS), ""]
            # against the base, and each step of the ladder against the one below it
            steps = [("base", v) for v in present[1:]] + [
                (a, b) for a, b in zip(present[1:], present[2:], strict=False)
            ]
            ab_md, ab = paired_rows(ab_sec, steps, ABLATION_LABELS)
            if ab_md:
                md += [ab_md, ""]
            data["paired_ablation"] = ab
            pw_md, pw = power_markdown(ab, ABLATION_LABELS)
            if pw_md:
                md += [pw_md, ""]
            data["ablation_power"] = pw
            md += [task_table(ab_sec, present, ABLATION_LABELS), ""]
            plot_summary(ab_sec, present, out / "ablation.png", ABLATION_LABELS, "ablation")
            md += ["![ablation](ablation.png)", ""]
        else:
            md += [
                "No universal, task or stage prompt episodes in this folder (`mapvla evaluate --modes universal "
                "task stage` on the same protocol adds them).",
                "",
            ]
        tagged = tagged_prompt_variants(sec)
        if tagged:
            md += [
                "Single-prompt variants of another library (`mapvla evaluate --tag NAME`, named in the folder's "
                "`protocol.json`), each against the base, the same mode of the committed library and the full "
                "method of its own library, on the same (task, init state, seed):",
                "",
            ]
            order = ["base"]
            pairs = []
            for v in tagged:
                mode, name = v.split("+", 1)
                order += [x for x in (mode, v, f"mapvla+{name}") if x not in order]
                pairs += [("base", v), (mode, v), (v, f"mapvla+{name}")]
            tag_sec = common_units(sec, order)
            md += [_protocol_line(tag_sec), "", summary_table(tag_sec, order, ABLATION_LABELS), ""]
            # each comparison over every pair its two variants ran (the summary above over the common ones)
            tag_md, tag = paired_rows(sec, [p for p in pairs if p[0] in sec.cells and p[1] in sec.cells])
            if tag_md:
                md += [tag_md, ""]
            data["paired_tagged_prompts"] = tag
        for scale, fam in noise_scale_families(sec).items():
            md += [
                f"### A scaled sampler: initial flow noise x {scale}",
                "",
                f"`mapvla evaluate --noise-scale {scale}`: every pass of every variant samples from {scale} times "
                "the same noise draw (0: from the prior's mean, so one sample no longer depends on the draw). "
                "Each variant against the base at that scale, the rungs against each other, and each against "
                "itself at the policy's own sampler, on the same (task, init state, seed):",
                "",
            ]
            # each row over its own episodes: members stopped early (a few pairs) would otherwise shrink every
            # row to the units all of them ran; the paired rows below use the units each pair shares
            md += [
                _protocol_line(sec),
                "",
                "Each row over the episodes that variant ran (the last column); the paired rows below use the "
                "units both arms of a pair ran.",
                "",
                summary_table(sec, fam, ABLATION_LABELS),
                "",
            ]
            pairs = noise_scale_pairs(fam, sec.cells)
            ns_md, ns = paired_rows(sec, pairs)
            if ns_md:
                md += [ns_md, ""]
            data.setdefault("paired_noise_scale", {})[scale] = ns
        md = blocks.setdefault(6, [])
        md += ["## 6. Partial and complete success (two-part tasks)", "", _protocol_line(main_sec), ""]
        md += [
            "Partial = the first goal conjunct held at some step of the episode; complete = task success.",
            "",
        ]
        md += [partial_table(main_sec, ["base", "mapvla"], list(two_part_tasks), ABLATION_LABELS), ""]
        lat = latency_stats(sec.episodes)
        md = blocks.setdefault(5, [])
        md += ["## 5. Latency inside rollouts", "", _protocol_line(sec), ""]
        md += [
            "| Variant | queries | retrieval median (ms) | retrieval p99 (ms) | policy median (ms) | policy p99 (ms) "
            "| machine | load (median) |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for v in ABLATION:
            if v in lat and lat[v]["queries"]:
                s = lat[v]
                f = [
                    s["retrieval_ms_median"],
                    s["retrieval_ms_p99"],
                    s["policy_ms_median"],
                    s["policy_ms_p99"],
                ]
                load = "–" if s["load1_median"] is None else f"{s['load1_median']:.1f}"
                md.append(
                    f"| {ABLATION_LABELS[v]} | {s['queries']} | "
                    + " | ".join("–" if x is None else f"{x:.2f}" for x in f)
                    + f" | {'; '.join(s['machines'])} | {load} |"
                )
        md += [
            "",
            "*Timings compare only between rows run on one machine under one load (the machine and the 1-minute "
            "load average at episode end, where the records carry them; older records: unrecorded).*",
        ]
        ratio, why = dual_pass_ratio(lat)
        if ratio is not None:
            md += [
                "",
                f"Dual pass (MAP-VLA) / single pass (base), median policy time per query: **{ratio:.2f}x** "
                "(both passes in one batched call; single-threaded worker processes).",
            ]
            data["dual_pass_ratio"] = ratio
        elif why:
            md += ["", f"No dual-pass ratio: {why}."]
        md += [""]
        al = alpha_stats(sec.episodes)
        jumps = {v: stage_jump_stats(sec.episodes, v) for v in ("stage", "mapvla")}
        md = blocks.setdefault(7, [])
        md += ["## 7. Diagnostics", ""]
        if al:
            md += [
                f"Alpha over {al['queries']} MAP-VLA queries: mean {al['mean']:.3f}, "
                f"{100 * al['fraction_above_0.99']:.1f}% above 0.99, "
                f"{100 * al['fraction_below_0.01']:.1f}% below 0.01.",
                "",
            ]
            plot_alpha(al, out / "alpha_hist.png")
            md += ["![alpha](alpha_hist.png)", ""]
        ens = ensemble_stats(sec.episodes)
        if ens:
            dec = ens["decisive_gripper_share_median"]
            md += [
                f"Ensemble distances over {ens['queries']} MAP-VLA queries: median d_mem {ens['d_mem_median']:.3g}, "
                f"median d_base {ens['d_base_median']:.3g}; the memory chunk is the closer one to the reference in "
                f"{100 * ens['memory_closer_fraction']:.1f}% of queries; alpha lies in (0.1, 0.9) in "
                f"{100 * ens['alpha_between_0.1_and_0.9']:.1f}%. Share of |d_base - d_mem| from the gripper column: "
                f"median {ens['gripper_share_median']:.2f} over all queries"
                + (
                    f", {dec:.2f} over the {ens['decisive_queries']} queries with alpha < 0.1 or > 0.9."
                    if dec is not None
                    else "."
                ),
                "",
            ]
            if plot_ensemble(sec.episodes, out / "ensemble_distances.png"):
                md += ["![ensemble distances](ensemble_distances.png)", ""]
        data["ensemble"] = ens
        options = ensemble_options(sec.episodes, extra.get("action_std"))
        if options:
            md += [ensemble_options_markdown(options), ""]
        data["ensemble_options"] = options
        for v, j in jumps.items():
            if j:
                md += [
                    f"- {ABLATION_LABELS[v]}: stage changes per query {j['stage_changes_per_query']:.3f}, "
                    f"backward jumps per query {j['backward_jumps_per_query']:.3f}."
                ]
        md += [""]
        data["sections"]["main"] = _section_json(sec)
        data["latency"] = lat
        data["alpha"] = al
        data["stage_jumps"] = jumps

    if pooled_blocks:
        md = blocks.setdefault(2, ["## 2. Ablation", ""])
        pooled_md, pooled = pooled_ablation_markdown(pooled_blocks)
        md += [pooled_md, ""]
        data["pooled_ablation"] = pooled

    if "perturbations" in loaded:
        sec = loaded["perturbations"]
        md = blocks.setdefault(3, [])
        md += [
            "## 3. Visual perturbations",
            "",
            _protocol_line(sec),
            "",
            *_paragraph(models_line(sec.protocol, sec.cells)),
        ]
        # a folder extended for one perturbation covers more init states there than the protocol line's union
        cover = {
            p: _coverage([e for e in sec.episodes if e["variant"].endswith(f"@{p}")])[1]
            for p in PERTURBATIONS
            if f"base@{p}" in sec.cells
        }
        if len({tuple(c) for c in cover.values()}) > 1:
            parts = [f"{p} {c[0]}-{c[-1]} ({len(c)})" for p, c in cover.items()]
            md += [f"*Init states per perturbation (first-last, count): {'; '.join(parts)}.*", ""]
        rows = ["| Perturbation | Base | MAP-VLA | abs. gain | rel. gain |", "|---|---|---|---|---|"]
        for p in PERTURBATIONS:
            b, m = sec.cells.get(f"base@{p}"), sec.cells.get(f"mapvla@{p}")
            if not b or not m:
                continue
            bm, _, _ = variant_mean(b)
            mm, _, _ = variant_mean(m)
            bn, bsucc = sum(c.trials for c in b.values()), sum(c.successes for c in b.values())
            mn, msucc = sum(c.trials for c in m.values()), sum(c.successes for c in m.values())
            rel = f"{(mm - bm) / bm * 100:+.1f}%" if bm > 0 else "n/a (base 0%)"
            rows.append(f"| {p} | {_rate(bsucc, bn)} | {_rate(msucc, mn)} | {100 * (mm - bm):+.1f} | {rel} |")
        md += ["\n".join(rows), ""]
        md += [perturbation_cameras_note([p for p in PERTURBATIONS if f"base@{p}" in sec.cells]), ""]
        pp_md, pp = paired_rows(sec, [(f"base@{p}", f"mapvla@{p}") for p in PERTURBATIONS])
        pooled, pooled_names = pooled_perturbation_pairs(sec)
        if pp_md and pooled is not None and len(pooled_names) > 1:
            # one perturbation's pairs (50 at 10 tasks x 5 init states) resolve only large effects; pooled over
            # the perturbations, the same pairs ask whether the memory helps under visual change at all
            label = f"MAP-VLA vs base, {len(pooled_names)} perturbations pooled"
            row = f"| {label} | {_comparison_cells(pooled, bold=True)}"
            table, _, note = pp_md.partition("\n\n")
            pp_md = table + "\n" + row + "\n\n" + note
            pp_md += (
                "\n\n*Pooled: every pair of every perturbation above, one pair per (task, init state, seed, "
                "perturbation); the bootstrap resamples them within each task.*"
            )
            pp["pooled"] = dict(pooled.to_dict(), perturbations=pooled_names)
        if pp_md:
            md += [pp_md, ""]
        data["paired_perturbations"] = pp
        names = [f"{v}@{p}" for p in PERTURBATIONS for v in ("base", "mapvla")]
        plot_summary(sec, names, out / "perturbations.png", title="success under visual perturbations")
        md += ["![perturbations](perturbations.png)", ""]
        data["sections"]["perturbations"] = _section_json(sec)

    if "fewshot" in loaded:
        sec = loaded["fewshot"]
        md = blocks.setdefault(4, [])
        md += ["## 4. Few-shot", "", _protocol_line(sec), "", *_paragraph(models_line(sec.protocol, sec.cells))]
        md += ["Base policy trained, and memory built, from only N demonstrations per task.", ""]
        names = [v for v in sorted(sec.cells)]
        md += [summary_table(sec, names), "", task_table(sec, names), ""]
        fs_md, fs = paired_rows(sec, fewshot_pairs(names), ABLATION_LABELS)
        if fs_md:
            md += [fs_md, ""]
        data["paired_fewshot"] = fs
        plot_summary(sec, names, out / "fewshot.png", title="few-shot")
        md += ["![few-shot](fewshot.png)", ""]
        data["sections"]["fewshot"] = _section_json(sec)

    if extra.get("tuning_report"):
        blocks.setdefault(7, ["## 7. Diagnostics", ""]).extend([tuning_report_markdown(extra["tuning_report"]), ""])
    if extra.get("prompt_losses"):
        blocks.setdefault(7, ["## 7. Diagnostics", ""]).extend([prompt_losses_markdown(extra["prompt_losses"]), ""])
    if extra.get("chunk_choice"):
        from mapvla.experiments.chunk_choice import chunk_choice_markdown

        for cc in extra["chunk_choice"]:
            lib = f"library `{cc['library']}`, " if cc.get("library") else ""
            blocks.setdefault(7, ["## 7. Diagnostics", ""]).extend(
                [
                    f"The ensemble's choice, open loop (`mapvla diagnose --chunk-choice`; {lib}demonstrations "
                    f"`{cc.get('dataset', '?')}`, episodes {_ranges(cc['episodes'])}):",
                    "",
                    chunk_choice_markdown(cc),
                ]
            )
    if extra.get("diagnostics_markdown"):
        blocks.setdefault(7, ["## 7. Diagnostics", ""]).extend([extra["diagnostics_markdown"], ""])
    if extra.get("videos"):
        lines = ["MAP-VLA rollout videos (current stage and alpha drawn on every frame):", ""]
        for v in extra["videos"]:
            outcome = "success" if v.get("success") else "failure"
            lines.append(
                f"- [{v['file']}]({v['file']}): task {v['task']}, trial {v['trial']}, {outcome}, {v['steps']} steps"
            )
        blocks.setdefault(7, ["## 7. Diagnostics", ""]).extend(lines + [""])
    # the numbers stay those of a full report (the docs cite them); a section without its folder says what
    # makes it instead of leaving a gap in the numbering
    if "main" in loaded:
        for k, title, how in MISSING_SECTIONS:
            if k not in blocks:
                blocks[k] = [f"## {k}. {title}", "", f"Not in this report: {how}", ""]
    for k in sorted(blocks):
        head += blocks[k]
    (out / "report.md").write_text("\n".join(head) + "\n", encoding="utf-8")
    write_json(out / "experiment.json", data)
    return data


def _section_json(sec: Section) -> dict:
    variants = {}
    for v, cells in sec.cells.items():
        mean, std, per_seed = variant_mean(cells)
        variants[v] = {
            "success_mean": mean,
            "success_std_across_seeds": std,
            "per_seed_mean": {str(s): x for s, x in per_seed.items()},
            "wilson_95": list(wilson(sum(c.successes for c in cells.values()), sum(c.trials for c in cells.values()))),
            "tasks": {
                str(t): {
                    "wilson_95": list(wilson(c.successes, c.trials)),
                    "success_mean": c.mean,
                    "success_std_across_seeds": c.std,
                    "trials": c.trials,
                    "successes": c.successes,
                    "per_seed": {str(s): x for s, x in c.per_seed.items()},
                    "partial_success": c.partial,
                }
                for t, c in cells.items()
            },
        }
    return {"protocol": sec.protocol, "variants": variants}
