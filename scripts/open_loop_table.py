"""The held-out open-loop table of several libraries side by side, from ``mapvla diagnose --out`` files:

    python scripts/open_loop_table.py \\
        --row c2f-ub05 results/libero10x16/lr3e-4/one-chain-ub/c2f-ub05_heldout.json \\
        --row c2f-ub05-last results/libero10x16/lr3e-4/select-last/c2f-ub05-last_heldout.json

One row per library and granularity: the prompted loss's change against the base on the same frames and draws
with its bootstrap interval, how many prompts are below the base, how many tasks the prompt makes worse, and
the largest per-task change. A second file after the first (``--row NAME FILE FILE2``) overrides the
granularities it holds (e.g. task and stage measured again in a later diagnosis).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from mapvla.shared.io import write_text

LEVELS = ("universal", "task", "stage")


def load(files: list[str]) -> dict:
    """The ``prompt_losses`` of the first file, granularities of later files replacing the first's."""
    out: dict = {}
    for i, f in enumerate(files):
        try:
            losses = json.loads(Path(f).read_text(encoding="utf-8"))["prompt_losses"]
        except (OSError, json.JSONDecodeError, KeyError, TypeError) as e:
            raise ValueError(f"{f}: not a `mapvla diagnose --out` file with prompt_losses ({e})") from e
        out.update({k: v for k, v in losses.items() if i == 0 or k in LEVELS})
    return out


def rows(name: str, losses: dict) -> list[str]:
    lines = []
    for g in LEVELS:
        x = losses.get(g)
        if not isinstance(x, dict) or x.get("rel_change") is None:
            continue
        pt = x["per_task"]
        big = max(pt, key=pt.get)
        lo, hi = x["ci95"]
        lines.append(
            f"| {name} | {g} | {100 * x['rel_change']:+.1f}% [{100 * lo:+.1f}, {100 * hi:+.1f}] | "
            f"{x['prompts_below_base']} / {x['prompts_evaluated']} | {sum(v > 0 for v in pt.values())} of "
            f"{len(pt)} | {100 * pt[big]:+.1f}% ({big}) |"
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--row", nargs="+", action="append", required=True, metavar="NAME FILE", help="a library's row")
    p.add_argument("--markdown", type=Path)
    a = p.parse_args(argv)
    lines = [
        "| library | prompt | change [95% CI] | prompts below the base | tasks made worse | largest per-task change |",
        "|---|---|---|---|---|---|",
    ]
    for row in a.row:
        if len(row) < 2:
            p.error(f"--row {' '.join(row)}: give a name and at least one diagnose file")
        try:
            losses = load(row[1:])
        except ValueError as e:
            p.error(str(e))
        got = rows(row[0], losses)
        if not got:
            p.error(f"--row {row[0]}: {', '.join(row[1:])} hold no prompt losses of {', '.join(LEVELS)}")
        lines += got
    text = "\n".join(lines) + "\n"
    print(text, end="")
    if a.markdown:
        command = " ".join(["python scripts/open_loop_table.py", *(argv if argv is not None else sys.argv[1:])])
        write_text(a.markdown, f"Held-out chunk error against the base (`{command}`).\n\n{text}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
