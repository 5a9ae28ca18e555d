"""Reading a closed-loop screen (an evaluation folder) into the success counts :mod:`mapvla.offline.gate` needs,
and writing the gated library.

A screen is a plain ``mapvla evaluate`` run of the base and of every prompt granularity of one library, on init
states kept out of every evaluation, e.g.::

    mapvla evaluate --policy P --library L --modes base universal task stage --protocol.first_trial 40 \\
        --protocol.trials 5 --out runs/screen
    mapvla gate-prompts --library L --screen runs/screen --out L-gated

Everything the gate relies on is checked before it decides: one variant per arm, all of this library (by the
content digest the evaluation recorded; for older folders, the recorded path or a byte-identical folder there),
one policy, one sampler, no perturbation, and every arm on the same (task, init state, seed) triples of every
library task.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

from mapvla.eval.runner import EPISODES, PROTOCOL, read_episodes
from mapvla.eval.stats import pair_key
from mapvla.offline.gate import LEVELS, Rate, gate_prompts
from mapvla.offline.library import ARRAYS, MANIFEST, MemoryLibrary, library_digest
from mapvla.shared.errors import InputError


class ScreenError(InputError):
    """A screen folder the gate cannot rely on (its message names the folder, the variant or the field)."""


def _same_library(variant: Mapping, library: Path, digest: str) -> bool:
    """Whether a screen variant ran ``library`` (whose content digest is ``digest``): by the digest the evaluation
    recorded, or, for folders written before it was recorded, by the path or a byte-identical folder there."""
    recorded_digest = variant.get("library_sha256")
    if recorded_digest is not None:
        return recorded_digest == digest
    recorded = variant.get("library")
    if recorded is None:
        return False
    rec = Path(recorded)
    if rec.resolve() == library.resolve():
        return True
    return (rec / MANIFEST).is_file() and (rec / ARRAYS).is_file() and library_digest(rec) == digest


def read_screen(
    folder: str | os.PathLike, library_path: str | os.PathLike, library: MemoryLibrary
) -> tuple[dict[str, dict[int, Rate]], dict]:
    """``(screen[arm][task position] -> Rate, provenance)`` of a screen folder for ``library``."""
    folder, library_path = Path(folder), Path(library_path)
    proto_path, eps_path = folder / PROTOCOL, folder / EPISODES
    if not proto_path.is_file() or not eps_path.is_file():
        raise ScreenError(
            f"--screen {folder}: not an evaluation folder (needs {PROTOCOL} and {EPISODES}); make one with "
            f"mapvla evaluate --library {library_path} --modes base universal task stage --out {folder} "
            "on init states no evaluation uses"
        )
    try:
        meta = json.loads(proto_path.read_text(encoding="utf-8"))
        variants, protocol = meta["variants"], meta["protocol"]
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError) as e:
        raise ScreenError(f"{proto_path}: not a mapvla evaluation protocol ({e})") from e
    levels = [g for g in LEVELS if g in library.prompts]
    digest = library_digest(library_path)
    arms: dict[str, dict] = {}
    for arm in ("base", *levels):
        found = [
            v
            for v in variants
            if v.get("mode") == arm
            and v.get("perturbation", "none") == "none"
            and v.get("prompts", "library") == "library"
            and v.get("server") is None
            and (arm == "base" or _same_library(v, library_path, digest))
        ]
        if not found:
            others = sorted({str(v.get("library")) for v in variants if v.get("mode") == arm})
            raise ScreenError(
                f"{proto_path}: no unperturbed {arm!r} variant"
                + (f" of library {library_path} (its {arm} variants use {others})" if arm != "base" and others else "")
                + f"; the gate needs base and {', '.join(levels)}"
            )
        if len(found) > 1:
            raise ScreenError(
                f"{proto_path}: {len(found)} {arm!r} variants ({', '.join(v['name'] for v in found)}); a screen "
                "holds one per arm"
            )
        arms[arm] = found[0]
    for field in ("policy", "noise_scale"):
        seen = {arm: v.get(field, 1.0 if field == "noise_scale" else None) for arm, v in arms.items()}
        if len(set(map(str, seen.values()))) > 1:
            raise ScreenError(f"{proto_path}: the screen's arms differ in {field}: {seen}")

    keys: dict[str, dict[tuple, bool]] = {arm: {} for arm in arms}
    by_name = {v["name"]: arm for arm, v in arms.items()}
    failed = 0
    for rec in read_episodes(eps_path):
        arm = by_name.get(rec.get("variant"))
        if arm is None:
            continue
        if rec.get("error"):
            failed += 1
            continue
        keys[arm][pair_key(rec)] = bool(rec["success"])
    if failed:
        raise ScreenError(f"{eps_path}: {failed} episodes of the screen's arms could not be run; rerun the evaluation")
    # the tasks come from the episodes, not from protocol.json (which keeps only the latest request's)
    positions: dict[int, int] = {}
    for tid in sorted({k[0] for k in keys["base"]}):
        try:
            positions[tid] = library.task_position(tid)
        except KeyError:
            continue  # a screened task the library does not hold is not gated
    uncovered = [t.key for i, t in enumerate(library.tasks) if i not in positions.values()]
    if uncovered:
        raise ScreenError(
            f"{eps_path}: the screen's base episodes cover tasks {sorted({k[0] for k in keys['base']})}, "
            f"leaving out library tasks {uncovered}"
        )
    sets = {arm: set(k) for arm, k in keys.items()}
    ref = sets["base"]
    for arm, s in sets.items():
        if s != ref:
            raise ScreenError(
                f"{eps_path}: arm {arms[arm]['name']!r} ran {len(s)} episodes, {len(s - ref)} without a base "
                f"partner and {len(ref - s)} base episodes without one of its own; finish the screen first"
            )
    screen: dict[str, dict[int, Rate]] = {}
    for arm, outcomes in keys.items():
        per: dict[int, list[bool]] = {}
        for (task, _init, _seed), ok in outcomes.items():
            if task in positions:
                per.setdefault(positions[task], []).append(ok)
        # every library task is in per: the base covers them all and every arm ran the base's triples
        screen[arm] = {p: Rate(sum(v), len(v)) for p, v in per.items()}
    inits = sorted({k[1] for k in ref})
    seeds = sorted({k[2] for k in ref})
    provenance = {
        "screen": str(folder),
        "suite": protocol.get("suite"),
        # what the init states are: the suite's fixed ones, or sampled placements (mapvla.eval.runner)
        "placements": protocol.get("placements", "suite"),
        "init_states": inits,
        "seeds": seeds,
        "episodes_per_arm": len(ref),
        "variants": {arm: v["name"] for arm, v in arms.items()},
        "policy": arms["base"].get("policy"),
        "noise_scale": float(arms["base"].get("noise_scale", 1.0)),
    }
    return screen, provenance


def gate_library(
    library_path: str | os.PathLike,
    screen_folder: str | os.PathLike,
    out: str | os.PathLike,
    min_deficit: float,
    command: str | None = None,
) -> tuple[MemoryLibrary, list, dict[str, dict[int, Rate]]]:
    """Gate ``library_path``'s prompts on a screen and write the gated library to ``out``."""
    library_path, out = Path(library_path), Path(out)
    if not 0 < min_deficit <= 1:
        raise ScreenError(f"--min-deficit must be in (0, 1] (a success-rate difference), got {min_deficit}")
    if out.resolve() == library_path.resolve():
        raise ScreenError(f"--out {out} is the source library; the gate writes a new one")
    if (out / MANIFEST).exists():
        raise ScreenError(f"--out {out} already holds a library; choose another folder or remove it")
    library = MemoryLibrary.load(library_path)
    if "gate" in library.settings:
        raise ScreenError(f"{library_path / MANIFEST}: this library is already gated (settings.gate); gate its source")
    screen, provenance = read_screen(screen_folder, library_path, library)
    prompts, decisions = gate_prompts(library, screen, min_deficit)
    settings = dict(library.settings)
    settings["gate"] = {
        "source": str(library_path),
        "min_deficit": min_deficit,
        **provenance,
        "rates": {
            arm: {library.tasks[p].key: [r.successes, r.trials] for p, r in sorted(per.items())}
            for arm, per in screen.items()
        },
        "decisions": [dict(d.to_dict(), task=None if d.task is None else library.tasks[d.task].key) for d in decisions],
        "command": command,
    }
    gated = MemoryLibrary(fingerprint=library.fingerprint, settings=settings, tasks=library.tasks, prompts=prompts)
    gated.save(out)
    return gated, decisions, screen


def render_decisions(library: MemoryLibrary, decisions: Sequence, screen: Mapping[str, Mapping[int, Rate]]) -> str:
    """A markdown table: each task's screen successes per arm and what the gate kept."""
    arms = [a for a in ("base", *LEVELS) if a in screen]
    kept = {(d.level, d.task): d for d in decisions}
    lines = [
        "| task | " + " | ".join(arms) + " | task prompt | stage prompts |",
        "|---|" + "---|" * (len(arms) + 2),
    ]
    for p, t in enumerate(library.tasks):
        cells = [f"{screen[a][p].successes}/{screen[a][p].trials}" for a in arms]
        what = []
        for level in ("task", "stage"):
            d = kept.get((level, p))
            what.append("-" if d is None else ("kept" if d.kept else f"-> {d.replaced_by}"))
        lines.append(f"| {t.key} | " + " | ".join(cells) + " | " + " | ".join(what) + " |")
    u = kept.get(("universal", None))
    if u is not None:
        lines.append("")
        lines.append(
            f"universal prompt: {'kept' if u.kept else 'replaced by the base (zeros)'} "
            f"(screen {100 * u.rate:.0f}% vs base {100 * u.parent_rate:.0f}%, pooled)"
        )
    return "\n".join(lines)


# ------------------------------------------------------------------------ the gated arms, from their sources
def changed_tasks(gate: Mapping, level: str) -> set[str]:
    """Task keys whose ``level`` arm (task, stage or mapvla: mapvla uses the stage prompts) the gate changed,
    from a gated library's ``settings.gate``."""
    if level not in ("universal", "task", "stage", "mapvla"):
        raise ValueError(f"level {level!r}: one of universal, task, stage, mapvla")
    prompts = "stage" if level == "mapvla" else level
    if prompts == "universal":
        replaced = any(d["level"] == "universal" and not d["kept"] for d in gate["decisions"])
        return set(gate["rates"]["base"]) if replaced else set()
    return {d["task"] for d in gate["decisions"] if d["level"] == prompts and not d["kept"]}


def compose_gated_arm(
    episodes: Sequence[Mapping],
    gate: Mapping,
    level: str,
    source: str,
    gated: str,
    task_ids: Mapping[str, int],
    name: str | None = None,
) -> tuple[list[dict], dict]:
    """The gated library's ``level`` arm on every task: the ``gated`` variant's episodes where the gate changed
    the task's prompts, elsewhere the ``source`` variant's (the ungated library, the same prompts) or, on pairs
    the source has not run, the gated variant's.

    Returns the records (renamed ``name``, default ``gated``; each with ``composed_from``) and a check on the
    tasks both variants ran although the gate left them alone: pairs and outcome agreements (at noise scale 0 a
    rollout is a function of its prompts, init state and seed, so they should agree). A changed task without
    gated episodes raises ``ScreenError``."""
    name = name or gated
    changed = {task_ids[k] for k in changed_tasks(gate, level)}
    src = {pair_key(r): r for r in episodes if r.get("variant") == source and not r.get("error")}
    gat = {pair_key(r): r for r in episodes if r.get("variant") == gated and not r.get("error")}
    missing = sorted({k[0] for k in src if k[0] in changed} - {k[0] for k in gat})
    if missing:
        raise ScreenError(
            f"the gate changed the {level} prompts of tasks {missing}, but {gated!r} has no episodes there"
        )
    out = []
    for key in sorted(set(src) | set(gat)):
        # where the gate changed the prompts only the gated variant's episodes count; elsewhere both variants
        # ran the same prompts, and the source's episode (the one earlier comparisons used) is taken first
        use = gat.get(key) if key[0] in changed else src.get(key, gat.get(key))
        if use is None:
            continue  # a changed task's pair the gated variant has not run (yet)
        out.append(dict(use, variant=name, composed_from=use["variant"]))
    both = [k for k in gat if k in src and k[0] not in changed]
    agree = sum(bool(gat[k]["success"]) == bool(src[k]["success"]) for k in both)
    same_steps = sum(gat[k].get("steps") == src[k].get("steps") for k in both)
    return out, {"repeat_pairs": len(both), "same_outcome": agree, "same_steps": same_steps}
