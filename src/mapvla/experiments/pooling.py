"""Paired comparisons pooled over evaluation folders that ran on different machines, every pair formed inside
its own folder.

Across CPUs the same (task, init state, seed) is not the same rollout (rounding enters at the first policy query
and grows; docs/experiments.md, "Reproducibility across machines"), so a pair is exact only when both of its
episodes ran on one machine. An evaluation that outlives one machine is a set of blocks, one folder per machine;
:func:`pool` pools their pairs (paired bootstrap stratified by task, exact McNemar,
:func:`mapvla.eval.stats.compare_pooled`) without ever pairing an episode of one folder with one of another. A
(task, init state, seed) paired in two folders is refused (it would count twice); a folder whose two arms of a
comparison ran on different arithmetic (:func:`arithmetic_key`: CPU and software, not the kernel's release label)
is flagged. Used by ``mapvla report --ablation-blocks`` and
``scripts/pool_blocks.py``.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path

from mapvla.eval.runner import EPISODES, read_episodes
from mapvla.eval.stats import compare_pooled, pair_key, paired_outcomes
from mapvla.shared.errors import InputError

#: the ablation's rungs against the base, then each rung against the one below it
LADDER_PAIRS: tuple[tuple[str, str], ...] = (
    ("base", "universal"),
    ("base", "task"),
    ("base", "stage"),
    ("base", "mapvla"),
    ("universal", "task"),
    ("task", "stage"),
    ("stage", "mapvla"),
)

UNRECORDED = "unrecorded"


def episode_machine(episode: Mapping) -> str:
    """The machine an episode record names (``unrecorded`` for records older than the field)."""
    return str(episode.get("machine") or UNRECORDED)


# the kernel's release in a machine description (``..., Linux 7.3.0-fc-v793, no GPU``)
_KERNEL = re.compile(r", Linux [^,]*")


def arithmetic_key(episode: Mapping) -> str:
    """What decides an episode's floating-point arithmetic: the machine description without the kernel's
    release label, and the recorded software versions. The kernel does not enter a rollout's arithmetic (the
    CPU's vector extensions it exposes are in the description): eval-b's 50 base episodes of init 0-4 rerun
    under another kernel label came out identical to the last chunk sum (results/libero10x16/lr3e-4/kernel-recheck)."""
    machine = _KERNEL.sub("", episode_machine(episode))
    software = episode.get("software")
    return machine if software is None else f"{machine} | {json.dumps(software, sort_keys=True)}"


def _paired(eps: Sequence[Mapping], baseline: str, variant: str) -> list[Mapping]:
    pairs, _ = paired_outcomes(eps, baseline, variant)
    return [e for e in eps if e.get("variant") in (baseline, variant) and pair_key(e) in pairs]


def block_machines(eps: Sequence[Mapping], baseline: str, variant: str) -> list[str]:
    """The machines the paired episodes of one folder ran on (both arms, only the episodes that pair)."""
    return sorted({episode_machine(e) for e in _paired(eps, baseline, variant)})


def check_folders(folders: Sequence[str | os.PathLike]) -> None:
    """Refuse a folder without episode records, or one given twice (its pairs would count twice)."""
    for f in folders:
        if not (Path(f) / EPISODES).is_file():
            raise InputError(f"{f}: no {EPISODES} (not an evaluation folder)")
    if len({str(f) for f in folders}) != len(folders):
        raise InputError("a folder is given twice: its pairs would count twice")


def read_blocks(folders: Sequence[str | os.PathLike]) -> dict[str, list[dict]]:
    """Each folder's episode records, by the folder's name as given (checked by :func:`check_folders`)."""
    check_folders(folders)
    return {str(f): read_episodes(Path(f) / EPISODES) for f in folders}


def pooled_episodes(folders: Sequence[str | os.PathLike], init: tuple[int, int] | None = None) -> list[dict]:
    """Every folder's episode records in one list, only init states ``init[0]..init[1]`` when given. An episode
    (variant, task, init state, seed) found twice, in one folder or two, is refused: pooled, it would count twice."""
    eps, seen = [], {}
    for folder, records in read_blocks(folders).items():
        for r in records:
            if init is not None and not init[0] <= int(r.get("init_state", r.get("trial"))) <= init[1]:
                continue
            key = (r.get("variant"), *pair_key(r))
            if key in seen:
                raise InputError(f"{folder}: episode {key} (variant, task, init state, seed) is also in {seen[key]}")
            seen[key] = folder
            eps.append(r)
    return eps


def pool(blocks: Mapping[str, Sequence[Mapping]], pairs: Sequence[tuple[str, str]]) -> list[dict]:
    """One row per comparison (baseline, variant): the pooled figures, the pairs per folder and each folder's
    machines; ``mixed_machines`` names a folder whose pairs ran on more than one arithmetic (CPU or software; a
    kernel label alone does not count). Raises ``ValueError`` when a (task, init state, seed) pairs in two folders."""
    rows = []
    for baseline, variant in pairs:
        c, counts = compare_pooled(blocks, baseline, variant)
        # each folder's paired episodes, found once for both the machines named and the exactness check
        paired = {name: _paired(eps, baseline, variant) for name, eps in blocks.items() if counts[name]}
        machines = {name: sorted({episode_machine(e) for e in p}) for name, p in paired.items()}
        rows.append(
            {
                "baseline": baseline,
                "variant": variant,
                "pairs_per_folder": counts,
                "machines": machines,
                "mixed_machines": [name for name, p in paired.items() if len({arithmetic_key(e) for e in p}) > 1],
                "comparison": None if c is None else c.to_dict(),
            }
        )
    return rows


def _pts(x: float) -> str:
    return f"{100 * x:+.1f}"


def render(rows: list[dict], folders: Sequence[str], labels: Mapping[str, str] | None = None) -> str:
    """The markdown table of :func:`pool`'s rows, then each folder's machines, then a warning for a folder whose
    arms ran on more than one machine."""
    labels = labels or {}
    out = [
        "| comparison | pairs (per folder) | success | difference [95% paired bootstrap] | better / worse "
        "| McNemar p |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        c = r["comparison"]
        name = f"{labels.get(r['variant'], r['variant'])} vs {labels.get(r['baseline'], r['baseline'])}"
        per = " + ".join(str(r["pairs_per_folder"][str(f)]) for f in folders)
        if c is None:
            out.append(f"| {name} | 0 ({per}) | | no pairs | | |")
            continue
        n = c["pairs"]
        out.append(
            f"| {name} | {n} ({per}) | "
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
            f"\nWARNING: the arms of a comparison in {', '.join(mixed)} ran on more than one machine (CPU or "
            "software): those pairs are not exact (split the folder by machine)"
        )
    return "\n".join(out)
