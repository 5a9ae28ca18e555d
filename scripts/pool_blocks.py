"""Paired comparisons pooled over evaluation folders that ran on different machines, every pair formed inside
its own folder.

Across CPUs the same (task, init state, seed) is not the same rollout (rounding enters at the first policy query
and grows; docs/experiments.md, "Reproducibility across machines"), so a pair is exact only when both of its
episodes ran on one machine. An evaluation that outlives one machine is a set of blocks, one folder per machine;
this pools their pairs (paired bootstrap stratified by task, exact McNemar) without ever pairing an episode of
one folder with one of another:

    python scripts/pool_blocks.py results/libero10x16/lr3e-4/eval results/libero10x16/lr3e-4/eval-b \\
        --pairs base:universal base:task base:stage base:mapvla universal:task task:stage stage:mapvla

A (task, init state, seed) paired in two folders is refused (it would count twice); a folder whose two arms of a
comparison name different machines is flagged.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import sys
from pathlib import Path

from mapvla.eval.runner import EPISODES, read_episodes
from mapvla.eval.stats import compare_pooled, pair_key, paired_outcomes
from mapvla.experiments.report import episode_machine
from mapvla.shared.io import write_json

#: the ablation's rungs against the base, then each rung against the one below it
DEFAULT_PAIRS = (
    "base:universal",
    "base:task",
    "base:stage",
    "base:mapvla",
    "universal:task",
    "task:stage",
    "stage:mapvla",
)


def _parse_pair(text: str) -> tuple[str, str]:
    a, sep, b = text.partition(":")
    if not sep or not a or not b:
        raise argparse.ArgumentTypeError(f"--pairs: {text!r} is not BASELINE:VARIANT (e.g. base:mapvla)")
    return a, b


def block_machines(eps: list[dict], baseline: str, variant: str) -> list[str]:
    """The machines the paired episodes of one folder ran on (both arms, only the episodes that pair)."""
    pairs, _ = paired_outcomes(eps, baseline, variant)
    return sorted({episode_machine(e) for e in eps if e.get("variant") in (baseline, variant) and pair_key(e) in pairs})


def pool(folders: list[Path], pairs: list[tuple[str, str]]) -> list[dict]:
    """One row per comparison: the pooled figures, the pairs per folder and each folder's machines."""
    blocks = {str(f): read_episodes(f / EPISODES) for f in folders}
    rows = []
    for baseline, variant in pairs:
        c, counts = compare_pooled(blocks, baseline, variant)
        machines = {name: block_machines(eps, baseline, variant) for name, eps in blocks.items() if counts[name]}
        rows.append(
            {
                "baseline": baseline,
                "variant": variant,
                "pairs_per_folder": counts,
                "machines": machines,
                "mixed_machines": [name for name, m in machines.items() if len(m) > 1],
                "comparison": None if c is None else c.to_dict(),
            }
        )
    return rows


def _pts(x: float) -> str:
    return f"{100 * x:+.1f}"


def render(rows: list[dict], folders: list[Path]) -> str:
    out = [
        "| comparison | pairs (per folder) | success | difference [95% paired bootstrap] | better / worse "
        "| McNemar p |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        c = r["comparison"]
        per = " + ".join(str(r["pairs_per_folder"][str(f)]) for f in folders)
        if c is None:
            out.append(f"| {r['variant']} vs {r['baseline']} | 0 ({per}) | | no pairs | | |")
            continue
        n = c["pairs"]
        out.append(
            f"| {r['variant']} vs {r['baseline']} | {n} ({per}) | "
            f"{round(c['variant_success'] * n)} vs {round(c['baseline_success'] * n)} | "
            f"{_pts(c['difference'])} [{_pts(c['ci_low'])}, {_pts(c['ci_high'])}] | "
            f"{c['improved']} / {c['worsened']} | {c['mcnemar_p']:.2g} |"
        )
    for i, f in enumerate(folders):
        ms = sorted({m for r in rows for m in r["machines"].get(str(f), [])})
        out.append(f"\nfolder {i + 1}, {f}: {'; '.join(ms) or 'no pairs'}")
    mixed = sorted({name for r in rows for name in r["mixed_machines"]})
    if mixed:
        out.append(
            f"\nWARNING: the arms of a comparison in {', '.join(mixed)} ran on more than one machine: "
            "those pairs are not exact (split the folder by machine)"
        )
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "folders", type=Path, nargs="+", help="evaluation folders (each holds episodes.jsonl), one per machine"
    )
    p.add_argument(
        "--pairs",
        type=_parse_pair,
        nargs="+",
        default=[_parse_pair(x) for x in DEFAULT_PAIRS],
        metavar="BASELINE:VARIANT",
        help=f"comparisons (default: {' '.join(DEFAULT_PAIRS)})",
    )
    p.add_argument("--json", type=Path, help="also write every row here")
    p.add_argument("--markdown", type=Path, help="also write the table here, headed by the command and the date")
    a = p.parse_args(argv)
    for f in a.folders:
        if not (f / EPISODES).is_file():
            p.error(f"{f}: no {EPISODES} (not an evaluation folder)")
    if len(set(a.folders)) != len(a.folders):
        p.error("a folder is given twice: its pairs would count twice")
    try:
        rows = pool(a.folders, a.pairs)
    except ValueError as e:
        p.error(str(e))
    table = render(rows, a.folders)
    print(table)
    if a.markdown:
        date = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
        command = " ".join(["python scripts/pool_blocks.py", *(argv if argv is not None else sys.argv[1:])])
        head = f"# Paired comparisons pooled over {len(a.folders)} folder(s)\n\nGenerated {date} by `{command}`.\n"
        note = "Every pair is formed inside one folder (one machine); the bootstrap resamples pairs within each task.\n"
        a.markdown.parent.mkdir(parents=True, exist_ok=True)
        a.markdown.write_text(f"{head}\n{note}\n{table}\n")
    if a.json:
        write_json(a.json, {"folders": [str(f) for f in a.folders], "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
