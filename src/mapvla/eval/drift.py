"""Where two runs of the same episodes part: the first query at which their logged values differ.

Two evaluation folders that ran the same (variant, task, seed, init state) should log the same episode; on
another CPU or another build of torch / mujoco they can drift apart (floating-point kernels differ in the last
bits, and a 520-step rollout amplifies that). :func:`compare_episodes` finds, per common episode, the first
per-query value that differs and by how much, so a drift can be told from a changed program: a changed program
usually differs at query 0 by far more than rounding.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["PER_QUERY", "EpisodeDrift", "compare_episodes", "drift_summary"]

#: per-query fields of an episode record, in the order the online step computes them: retrieval (from the robot
#: state: the simulation), then the policy's chunks, the ensemble and the returned chunk's sum (every variant
#: logs the last; older records lack it)
PER_QUERY = ("retrieval_distance", "stages", "d_mem", "d_base", "alphas", "chunk_sum")
OUTCOME = ("success", "steps", "partial", "queries")


@dataclass(frozen=True)
class EpisodeDrift:
    key: tuple  # (variant, task, seed, trial)
    identical: bool  # every outcome and per-query field equal
    outcome_differs: bool  # success, steps, partial or queries differ
    success: tuple[bool, bool]  # the episode's success in each run
    first_query: int | None  # the first query at which any per-query field differs
    field: str | None  # the first field (in PER_QUERY order) that differs there
    values: tuple[float, float] | None  # its two values at that query
    relative: float | None  # |a - b| / max(|a|, |b|) there
    values_compared: int = 0  # per-query values both records logged (0: the outcome alone was compared)


def _key(r: dict) -> tuple:
    return (r["variant"], r["task"], r["seed"], r["trial"])


def compare_episodes(a: list[dict], b: list[dict]) -> list[EpisodeDrift]:
    """One :class:`EpisodeDrift` per episode present in both lists (matched by variant, task, seed, trial).

    Only the per-query fields both records carry are compared."""
    other = {_key(r): r for r in b}
    out = []
    for r in a:
        k = _key(r)
        if k not in other:
            continue
        s = other[k]
        outcome = any(r.get(f) != s.get(f) for f in OUTCOME)
        first, field, values, compared = None, None, None, 0
        for f in PER_QUERY:
            if f not in r or f not in s:
                # a field one side never logged (records older than it) says nothing about the simulation
                continue
            x, y = r[f] or [], s[f] or []
            compared += min(len(x), len(y))
            i = next((i for i, (u, v) in enumerate(zip(x, y, strict=False)) if u != v), None)
            if i is None and len(x) != len(y):
                i = min(len(x), len(y))
            if i is not None and (first is None or i < first):
                first, field = i, f
                values = (x[i], y[i]) if i < min(len(x), len(y)) else None
        rel = None
        if values is not None:
            scale = max(abs(values[0]), abs(values[1]))
            rel = abs(values[0] - values[1]) / scale if scale > 0 else 0.0
        success = (bool(r.get("success")), bool(s.get("success")))
        out.append(
            EpisodeDrift(k, not outcome and first is None, outcome, success, first, field, values, rel, compared)
        )
    return out


def drift_summary(drifts: list[EpisodeDrift]) -> dict:
    """Counts over the common episodes: identical, outcome differs, and the first differing query's spread.

    ``identical`` counts only episodes with per-query values compared: two records that logged none (base records
    older than ``chunk_sum``) and agree in outcome are ``same_outcome_only``, not evidence of an identical run."""
    parted = [d for d in drifts if d.first_query is not None]
    rels = sorted(d.relative for d in parted if d.relative is not None)
    return {
        "common": len(drifts),
        "identical": sum(d.identical and d.values_compared > 0 for d in drifts),
        "same_outcome_only": sum(d.identical and d.values_compared == 0 for d in drifts),
        "parted": len(parted),
        "outcome_only": sum(d.values_compared == 0 for d in drifts),
        "outcome_differs": sum(d.outcome_differs for d in drifts),
        "success_differs": sum(d.success[0] != d.success[1] for d in drifts),
        "successes": [sum(d.success[0] for d in drifts), sum(d.success[1] for d in drifts)],
        "parted_at_query_0": sum(d.first_query == 0 for d in parted),
        "first_query_median": sorted(d.first_query for d in parted)[len(parted) // 2] if parted else None,
        "relative_at_first_median": rels[len(rels) // 2] if rels else None,
        "relative_at_first_max": rels[-1] if rels else None,
    }
