"""Compare two evaluation folders episode by episode: which common episodes are identical, and where the others
part (the first query whose logged retrieval distance, stage, ensemble distances or alpha differ, and by how
much), with the machine and software each side ran on.

    python scripts/compare_evals.py results/libero10x16/eval runs/demo/eval/main
    python scripts/compare_evals.py A B --variants base mapvla --show 20 --json drift.json

A changed program usually parts at query 0 by far more than rounding; a rerun on another CPU or another
torch / mujoco build parts by a few units in the last digits and then grows over the rollout.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import asdict
from pathlib import Path

from mapvla.eval.drift import compare_episodes, drift_summary
from mapvla.eval.runner import EPISODES, read_episodes
from mapvla.experiments.report import episode_machine
from mapvla.shared.io import write_json


def _where(eps: list[dict]) -> str:
    machines = sorted({episode_machine(e) for e in eps})
    soft = sorted({str(e.get("software", "unrecorded")) for e in eps})
    return f"machine {'; '.join(machines)}; software {'; '.join(soft)}"


def _g(x: float | None) -> str:
    # a relative difference exists only where the runs part at a value both logged (not where one log ends)
    return "n/a" if x is None else f"{x:.2g}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("a", type=Path, help="evaluation folder (holds episodes.jsonl)")
    p.add_argument("b", type=Path)
    p.add_argument("--variants", nargs="+", help="only these variants (default: all)")
    p.add_argument("--show", type=int, default=10, help="list this many differing episodes (default 10)")
    p.add_argument("--json", type=Path, help="also write the summary and every episode's drift here")
    a = p.parse_args(argv)
    for f in (a.a, a.b):
        if not (f / EPISODES).is_file():
            p.error(f"{f}: no {EPISODES} (not an evaluation folder)")
    keep = (lambda e: e["variant"] in a.variants) if a.variants else (lambda e: True)
    ea = [e for e in read_episodes(a.a / EPISODES) if keep(e)]
    eb = [e for e in read_episodes(a.b / EPISODES) if keep(e)]
    drifts = compare_episodes(ea, eb)
    if not drifts:
        p.error(f"{a.a} and {a.b} share no episode (variant, task, seed, init state)")
    keys = {d.key for d in drifts}
    print(f"A {a.a}: {_where([e for e in ea if (e['variant'], e['task'], e['seed'], e['trial']) in keys])}")
    print(f"B {a.b}: {_where([e for e in eb if (e['variant'], e['task'], e['seed'], e['trial']) in keys])}")
    s = drift_summary(drifts)
    print(
        f"{s['common']} common episodes: {s['identical']} identical, {s['same_outcome_only']} with the same outcome "
        f"and no per-query value to compare, {s['outcome_differs']} with another outcome "
        f"(success differs in {s['success_differs']}; successes A {s['successes'][0]}, B {s['successes'][1]})"
    )
    if s["outcome_only"]:
        print(
            f"{s['outcome_only']} of them share no logged per-query value (e.g. base records older than chunk_sum): "
            "compared on their outcome alone"
        )
    if s["first_query_median"] is not None:
        print(
            f"episodes that part: {s['parted']}, at query 0 in {s['parted_at_query_0']}; first "
            f"differing query median {s['first_query_median']}; relative difference there median "
            f"{_g(s['relative_at_first_median'])}, max {_g(s['relative_at_first_max'])}"
        )
    for d in [d for d in drifts if not d.identical][: a.show]:
        v, t, seed, trial = d.key
        where = "no per-query field differs" if d.first_query is None else f"query {d.first_query}, {d.field}"
        vals = f" {d.values[0]!r} vs {d.values[1]!r}" if d.values else ""
        print(f"  {v} task {t} seed {seed} init {trial}: {where}{vals}; success {d.success[0]} vs {d.success[1]}")
    if a.json:
        write_json(a.json, {"a": str(a.a), "b": str(a.b), "summary": s, "episodes": [asdict(d) for d in drifts]})
    return 0


if __name__ == "__main__":
    sys.exit(main())
