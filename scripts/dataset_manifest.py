"""Describe a dataset that is too large to commit, so that its command rebuilds it and a rebuild can be checked.

    python scripts/dataset_manifest.py runs/data/libero10 artifacts/data/libero10.manifest.json
    python scripts/dataset_manifest.py runs/data/libero10 artifacts/data/libero10.manifest.json --verify

The manifest holds what the collection recorded (command, seeds and seed rule, code version, machine, attempt
counts, the whole-dataset checksum) and, per episode, its task, length and a SHA-256 of its recorded arrays
(states, actions, stage labels: the bytes as the reader returns them), plus a SHA-256 of every file of the
dataset. ``--verify`` recomputes all of it for the folder given and lists every difference (exit 1), so a
rebuild can be told bit-identical or located to the episodes and files that differ.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import numpy as np

from mapvla.data.lerobot import open_dataset
from mapvla.shared.io import write_json

KEEP = (
    "command",
    "suite",
    "seed",
    "seed_rule",
    "code_version",
    "date",
    "machine",
    "software",
    "attempts",
    "attempt_success_rate",
    "checksum_sha256",
    "size",
    "settings",
)


def _sha(*arrays: np.ndarray) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str((a.dtype.str, a.shape)).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def describe(root: Path) -> dict:
    ds = open_dataset(root)
    collected = (
        json.loads((root / "mapvla" / "manifest.json").read_text())
        if (root / "mapvla" / "manifest.json").exists()
        else {}
    )
    episodes = []
    for m in ds.iter_meta():
        ep = ds.episode(m.episode_index, images=False)
        stages = ep.stages if ep.stages is not None else np.zeros(0, np.int64)
        episodes.append(
            {
                "episode_index": m.episode_index,
                "task_id": m.task_id,
                "length": m.length,
                "seed": m.seed,
                "arrays_sha256": _sha(ep.states, ep.actions, np.asarray(stages)),
            }
        )
    files = {}
    for f in sorted(p for p in root.rglob("*") if p.is_file() and "staging" not in p.relative_to(root).parts):
        files[str(f.relative_to(root))] = hashlib.sha256(f.read_bytes()).hexdigest()
    return {
        "dataset": root.name,
        "collection": {k: collected[k] for k in KEEP if k in collected},
        "episodes": episodes,
        "files": files,
    }


def compare(want: dict, got: dict) -> list[str]:
    diffs = []
    a = {e["episode_index"]: e for e in want["episodes"]}
    b = {e["episode_index"]: e for e in got["episodes"]}
    for i in sorted(set(a) | set(b)):
        if a.get(i) != b.get(i):
            diffs.append(f"episode {i}: manifest {a.get(i)} vs folder {b.get(i)}")
    for f in sorted(set(want["files"]) | set(got["files"])):
        if want["files"].get(f) != got["files"].get(f):
            diffs.append(
                f"file {f}: {'differs' if f in want['files'] and f in got['files'] else 'missing on one side'}"
            )
    return diffs


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", type=Path)
    p.add_argument("manifest", type=Path)
    p.add_argument("--verify", action="store_true", help="check the folder against an existing manifest")
    a = p.parse_args(argv)
    if not (a.dataset / "meta" / "info.json").exists():
        p.error(f"{a.dataset}: not a dataset (no meta/info.json)")
    if a.verify and not a.manifest.is_file():
        p.error(f"{a.manifest}: no such manifest to verify against (write it first: drop --verify)")
    got = describe(a.dataset)
    if not a.verify:
        write_json(a.manifest, got)
        print(f"{a.manifest}: {len(got['episodes'])} episodes, {len(got['files'])} files")
        return 0
    want = json.loads(a.manifest.read_text())
    diffs = compare(want, got)
    for d in diffs:
        print(d)
    if diffs:
        # the same command and seeds on another CPU or another mujoco build can drift: say where each side ran
        for side, m in (("manifest", want), ("folder", got)):
            c = m.get("collection", {})
            print(f"{side}: collected on {c.get('machine', 'unrecorded')}; software {c.get('software', 'unrecorded')}")
        if not any(d.startswith("episode ") for d in diffs):
            # what a policy or a memory is built from is the same; what differs is how it is stored
            print(
                "every episode's arrays (states, actions, stages), length and seed match the manifest; only file "
                "bytes differ (video encoding, statistics, provenance)"
            )
    print(f"{a.dataset}: {'identical to' if not diffs else f'{len(diffs)} differences from'} {a.manifest}")
    return 1 if diffs else 0


if __name__ == "__main__":
    sys.exit(main())
