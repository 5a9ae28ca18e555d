"""Paired comparisons pooled over evaluation folders that ran on different machines, every pair formed inside
its own folder (:mod:`mapvla.experiments.pooling`; ``mapvla report --ablation-blocks`` puts the same table in
the report):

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

from mapvla.experiments.pooling import LADDER_PAIRS, read_blocks, render
from mapvla.experiments.pooling import pool as pool_blocks
from mapvla.shared.io import write_json

DEFAULT_PAIRS = tuple(f"{a}:{b}" for a, b in LADDER_PAIRS)


def _parse_pair(text: str) -> tuple[str, str]:
    a, sep, b = text.partition(":")
    if not sep or not a or not b:
        raise argparse.ArgumentTypeError(f"--pairs: {text!r} is not BASELINE:VARIANT (e.g. base:mapvla)")
    return a, b


def pool(folders: list[Path], pairs: list[tuple[str, str]]) -> list[dict]:
    """One row per comparison: the pooled figures, the pairs per folder and each folder's machines."""
    return pool_blocks(read_blocks(folders), pairs)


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
    try:  # read_blocks checks the folders (missing records, one given twice) before pooling
        rows = pool(a.folders, a.pairs)
    except ValueError as e:
        p.error(str(e))
    table = render(rows, [str(f) for f in a.folders])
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
