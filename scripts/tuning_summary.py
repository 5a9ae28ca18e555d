"""A memory library's prompt tuning in one screen: per granularity, the held-out loss against the base at every
evaluation step (the tuning log), and the kept prompts' held-out loss with a percentile-bootstrap interval over
prompts (each prompt weighted by its held-out frames).

    python scripts/tuning_summary.py artifacts/memory-libero10x16-lr3e-4
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def summarize(library: Path, resamples: int = 5000, seed: int = 0) -> list[str]:
    rep = json.loads((library / "tuning_report.json").read_text())
    log = json.loads((library / "tuning_log.json").read_text())
    t = rep["tune"]
    out = [f"{library}: lr {t['lr']}, {t['steps']} steps, select {t['select']}, measured on {rep['eval_on']}"]
    rng = np.random.default_rng(seed)
    for g, r in rep["granularities"].items():
        ev = log.get(g, {}).get("eval_log", [])
        steps = " ".join(f"{e['step']}:{100 * (e['loss'] / e['base_loss'] - 1):+.2f}%" for e in ev)
        # a prompt whose stage no held-out frame reaches (after alignment) has no held-out loss: left out, counted
        pr = [p for p in r["prompts"] if p.get("base_loss") is not None and p.get("prompted_loss") is not None]
        unmeasured = len(r["prompts"]) - len(pr)
        w = np.array([p.get("eval_frames", 1) for p in pr], float)
        base = np.array([p["base_loss"] for p in pr])
        tuned = np.array([p["prompted_loss"] for p in pr])
        idx = rng.integers(0, len(pr), (resamples, len(pr)))
        boot = (w[idx] * tuned[idx]).sum(1) / (w[idx] * base[idx]).sum(1) - 1
        lo, hi = np.percentile(boot, [2.5, 97.5])
        n = r["norms"]
        out += [
            f"{g}: held-out vs base by step {steps or '(no evaluation log)'}",
            f"  kept prompts {100 * r['mean']['rel_change']:+.2f}% [{100 * lo:+.2f}, {100 * hi:+.2f}] "
            f"(bootstrap over {len(pr)} prompts), below the base {int((tuned < base).sum())}/{len(pr)}"
            f"{f' ({unmeasured} without held-out frames)' if unmeasured else ''}; "
            f"prompt / base token norm: image {n['image']['ratio']:.4f}, language {n['language']['ratio']:.4f}",
        ]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("library", type=Path)
    a = ap.parse_args(argv)
    for name in ("tuning_report.json", "tuning_log.json"):
        if not (a.library / name).is_file():
            print(f"error: {a.library / name} is missing (a library built by mapvla build-memory has it)")
            return 2
    print("\n".join(summarize(a.library)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
