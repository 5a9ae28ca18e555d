"""How far apart the blend's two chunks were in closed loop, per MAP-VLA variant, and every named variant's
successes per task (:func:`mapvla.experiments.report.blend_gap_stats`):

    python scripts/blend_gap.py results/libero10x16/lr3e-4/gated-30 \\
        --variants mapvla+c2fub05+ns0 mapvla+gate+ns0 --per-task base+ns0 stage+c2fub05+ns0 mapvla+c2fub05+ns0 \\
        --markdown results/libero10x16/lr3e-4/one-chain-ub/blend_30-39.md

``d_mem`` and ``d_base`` are the logged distances of the prompted and the base chunk to the memory's reference
actions at every query; where their gap is small, alpha sits near 0.5 and the blend executes the base chunk
plus a little. Several folders pool their episodes (an episode in two folders is refused); ``--init`` keeps
only init states in a range.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import sys
from pathlib import Path

from mapvla.experiments.pooling import pooled_episodes
from mapvla.experiments.report import blend_gap_markdown, blend_gap_stats, per_task_successes
from mapvla.shared.errors import InputError
from mapvla.shared.io import write_json, write_text


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("folders", type=Path, nargs="+", help="evaluation folders (episodes.jsonl), pooled")
    p.add_argument("--variants", nargs="+", required=True, help="MAP-VLA variants (their queries log d_mem, d_base)")
    p.add_argument("--per-task", nargs="*", default=[], help="variants whose successes per task are listed below")
    p.add_argument("--init", type=int, nargs=2, metavar=("FIRST", "LAST"), help="only these init states")
    p.add_argument("--json", type=Path)
    p.add_argument("--markdown", type=Path)
    a = p.parse_args(argv)
    if a.init and a.init[0] > a.init[1]:
        p.error(f"--init {a.init[0]} {a.init[1]}: FIRST is after LAST")
    try:
        eps = pooled_episodes(a.folders, tuple(a.init) if a.init else None)
    except InputError as e:
        p.error(str(e))
    present = {e.get("variant") for e in eps}
    for v in a.variants:
        if not any(e.get("variant") == v and e.get("d_base") for e in eps):
            p.error(
                f"--variants {v}: no episode with logged queries in {', '.join(map(str, a.folders))}"
                + ("" if a.init is None else f" on init {a.init[0]}-{a.init[1]}")
            )
    missing = [v for v in a.per_task if v not in present]
    if missing:
        p.error(f"--per-task: no episode of {', '.join(missing)} in {', '.join(map(str, a.folders))}")
    stats = {v: blend_gap_stats(eps, v) for v in a.variants}
    tasks = sorted({int(e["task"]) for e in eps})
    inits = sorted({int(e["trial"]) for e in eps if e.get("variant") in a.variants})
    seeds = sorted({int(e["seed"]) for e in eps if e.get("variant") in a.variants})
    where = f"init {inits[0]}-{inits[-1]}, seed{'s' if len(seeds) > 1 else ''} {' '.join(map(str, seeds))}"
    out = [
        f"MAP-VLA queries ({where}): d_mem, d_base = each chunk's distance to the memory's reference actions\n",
        blend_gap_markdown(stats),
    ]
    per = {}
    if a.per_task:
        out.append(f"successes per task (tasks {' '.join(map(str, tasks))}) and in all\n")
        for v in a.per_task:
            counts, ok, n = per_task_successes(eps, v, tasks)
            per[v] = {"per_task": dict(zip(tasks, counts, strict=True)), "successes": ok, "episodes": n}
            out.append(f"- {v}: {' '.join(map(str, counts))} ({ok} of {n})")
        out.append("")
    text = "\n".join(out)
    print(text)
    if a.markdown:
        date = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
        command = " ".join(["python scripts/blend_gap.py", *(argv if argv is not None else sys.argv[1:])])
        write_text(a.markdown, f"Generated {date} by `{command}`.\n\n{text}")
    if a.json:
        write_json(a.json, {"folders": [str(f) for f in a.folders], "init": a.init, "blend": stats, "per_task": per})
    return 0


if __name__ == "__main__":
    sys.exit(main())
