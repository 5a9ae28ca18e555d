"""The ablation ladder of a gated library (``mapvla gate-prompts``) inside one evaluation folder, each gated arm
composed from its source library's arm on the tasks the gate left alone and from the gated variant where it
changed the prompts (:func:`mapvla.experiments.screen.compose_gated_arm`):

    python scripts/gated_ladder.py results/libero10x16/lr3e-4/eval-b \\
        --gated artifacts/memory-libero10x16-c2f-chunk0-gated --source-tag c2f0 --gated-tag gate --suffix +ns0 \\
        --init 0 19 --markdown results/.../gated_ladder.md

Several folders pool their episodes (blocks of other init states; an episode in two folders is refused).
``--universal NAME`` puts another variant on the universal rung (a universal prompt tuned apart and rolled out
beside the ladder) in place of the gated library's own; ``--against VARIANT ...`` adds the gated MAP-VLA arm
against other variants (another library's MAP-VLA on the same pairs). Every comparison is paired on (task, init state,
seed); the repeat check counts, on tasks the gate left alone but the gated variant also ran, how often the two
variants' episodes agree. Below the table: every arm's successes per task.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import sys
from pathlib import Path

from mapvla.eval.runner import summarize
from mapvla.eval.stats import compare_variants
from mapvla.experiments.pooling import pooled_episodes
from mapvla.experiments.screen import ScreenError, changed_tasks, compose_gated_arm
from mapvla.offline.library import MANIFEST
from mapvla.shared.errors import InputError
from mapvla.shared.io import write_json, write_text


def _pts(x: float) -> str:
    return f"{100 * x:+.1f}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("folders", type=Path, nargs="+", help="evaluation folders (episodes.jsonl), pooled")
    p.add_argument("--gated", type=Path, required=True, help="the gated library (its library.json holds the gate)")
    p.add_argument("--source-tag", required=True, help="--tag of the source library's variants (task+TAG...)")
    p.add_argument("--gated-tag", required=True, help="--tag of the gated library's variants")
    p.add_argument("--suffix", default="", help="what follows the tag in every name (e.g. +ns0)")
    p.add_argument("--base", default=None, help="the base variant (default: base + suffix)")
    p.add_argument("--universal", default=None, help="the universal rung's variant (default: the gated one)")
    p.add_argument("--init", type=int, nargs=2, metavar=("FIRST", "LAST"), help="only these init states")
    p.add_argument(
        "--against", nargs="*", default=[], metavar="VARIANT", help="also compare the gated MAP-VLA arm with these"
    )
    p.add_argument("--json", type=Path)
    p.add_argument("--markdown", type=Path)
    a = p.parse_args(argv)
    try:
        manifest = json.loads((a.gated / MANIFEST).read_text(encoding="utf-8"))
        gate, tasks = manifest["settings"]["gate"], manifest["tasks"]
    except (OSError, KeyError, json.JSONDecodeError) as e:
        p.error(f"--gated {a.gated}: not a gated library ({e})")
    ids = {t["key"]: int(t["task_id"]) for t in tasks}
    try:
        eps = pooled_episodes(a.folders, tuple(a.init) if a.init else None)
    except InputError as e:
        p.error(str(e))
    base = a.base or f"base{a.suffix}"
    src = {lvl: f"{lvl}+{a.source_tag}{a.suffix}" for lvl in ("universal", "task", "stage", "mapvla")}
    gat = {lvl: f"{lvl}+{a.gated_tag}{a.suffix}" for lvl in ("universal", "task", "stage", "mapvla")}
    arms = {"base": base}
    records = [r for r in eps if r.get("variant") == base]
    checks = {}
    for lvl in ("universal", "task", "stage", "mapvla"):
        try:
            composed, checks[lvl] = compose_gated_arm(eps, gate, lvl, src[lvl], gat[lvl], ids, name=f"{lvl}+gated")
        except ScreenError as e:
            p.error(str(e))
        arms[lvl] = f"{lvl}+gated"
        records += composed
    if a.universal is not None:
        if not any(r.get("variant") == a.universal for r in eps):
            p.error(f"--universal {a.universal}: no episodes of that variant in {[str(f) for f in a.folders]}")
        arms["universal"] = a.universal
        records += [r for r in eps if r.get("variant") == a.universal]
    records += [r for r in eps if r.get("variant") == src["task"]]
    pairs = [
        ("base", "universal"),
        ("universal", "task"),
        ("task", "stage"),
        ("stage", "mapvla"),
        ("base", "stage"),
        ("base", "mapvla"),
    ]
    rows = []
    for x, y in pairs:
        c = compare_variants(records, arms[x], arms[y])
        rows.append((f"{y} vs {x}", c))
    records += [r for r in eps if r.get("variant") in (src["stage"], src["mapvla"])]
    for lvl in ("task", "stage", "mapvla"):
        rows.append((f"{lvl}, gated vs ungated", compare_variants(records, src[lvl], arms[lvl])))
    for other in a.against:
        if not any(r.get("variant") == other for r in eps):
            p.error(f"--against {other}: no episodes of that variant in {[str(f) for f in a.folders]}")
        records += [r for r in eps if r.get("variant") == other]
        rows.append((f"gated MAP-VLA vs {other}", compare_variants(records, other, arms["mapvla"])))
    lines = [
        f"Gated ladder, {', '.join(map(str, a.folders))}"
        + (f", init {a.init[0]}-{a.init[1]}" if a.init else "")
        + f" ({_dt.date.today()})",
        "",
        f"`python scripts/gated_ladder.py {' '.join(sys.argv[1:] if argv is None else argv)}`",
        "",
        "arms: " + ", ".join(f"{k} = {v}" for k, v in arms.items()),
        "changed by the gate: "
        + "; ".join(f"{lvl}: {sorted(changed_tasks(gate, lvl)) or 'none'}" for lvl in ("universal", "task", "stage")),
        "",
        "| comparison | pairs | success | difference [95% paired bootstrap] | better / worse | McNemar p |",
        "|---|---|---|---|---|---|",
    ]
    out = []
    for label, c in rows:
        if c is None:
            lines.append(f"| {label} | 0 | - | - | - | - |")
            continue
        n = c.pairs
        lines.append(
            f"| {label} | {n} | {round(c.variant_success * n)} vs {round(c.baseline_success * n)} | "
            f"{_pts(c.difference)} [{_pts(c.ci_low)}, {_pts(c.ci_high)}] | {c.improved} / {c.worsened} | "
            f"{c.mcnemar_p:.2g} |"
        )
        out.append(dict(c.to_dict(), label=label))
    lines.append("")
    lines.append(
        "repeat check (tasks left alone that the gated variant also ran): "
        + "; ".join(
            f"{k}: {v['same_outcome']}/{v['repeat_pairs']} same outcome, {v['same_steps']} same length"
            for k, v in checks.items()
        )  # fmt: skip
    )
    cells = summarize(records)
    per_task = {
        name: {t: [c.successes, c.trials] for t, c in cells.get(name, {}).items()}
        for name in dict.fromkeys([*arms.values(), src["task"], src["stage"], src["mapvla"], *a.against])
        if name in cells
    }
    lines += ["", "successes per task (successes/episodes):"]
    for name, counts in per_task.items():
        total = [sum(v[0] for v in counts.values()), sum(v[1] for v in counts.values())]
        row = " ".join(f"{t}:{s}/{n}" for t, (s, n) in counts.items())
        lines.append(f"- {name}: {row} (total {total[0]}/{total[1]})")
    text = "\n".join(lines)
    print(text)
    if a.markdown:
        write_text(a.markdown, text + "\n")
    if a.json:
        write_json(
            a.json,
            {
                "folders": [str(f) for f in a.folders],
                "arms": arms,
                "rows": out,
                "per_task": {k: {str(t): v for t, v in c.items()} for k, c in per_task.items()},
                "repeat_check": checks,
                "gate": gate,
            },
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
