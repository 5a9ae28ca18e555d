"""Uncertainty of success rates and of paired differences between variants.

Evaluation is paired: every variant runs the same (task, init state, seed) with the same policy noise,
so the comparison of two variants is a comparison of matched episodes. Three tools:

- :func:`wilson` — the Wilson score interval of one success rate (good at small ``n`` and near 0 or 1,
  where the normal approximation gives intervals outside [0, 1]);
- :func:`paired_bootstrap` — a percentile interval of the mean paired difference, resampling matched
  pairs within each task (stratified), so every resample keeps the design's task mix;
- :func:`mcnemar_exact` — the exact two-sided McNemar test on the discordant pairs (base fails and the
  variant succeeds, or the reverse): under "no difference" each discordant pair goes either way with
  probability 1/2;
- :func:`cluster_bootstrap` — a percentile interval of any statistic of grouped observations (queries or
  frames of one episode are not independent), resampling whole groups;
- :func:`pairs_for_power` — how many pairs a paired design needs to see a given difference, at a given
  share of discordant pairs (the planning side of the two above).

:func:`compare_variants` pairs two variants' episode records by (task, init state, seed) and returns all
of it; episodes without a partner are counted and left out. :func:`compare_pooled` does the same over
several blocks (each run on one machine), forming every pair inside its block.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass

import numpy as np

__all__ = [
    "wilson",
    "paired_bootstrap",
    "cluster_bootstrap",
    "mcnemar_exact",
    "pairs_for_power",
    "PairedComparison",
    "compare_variants",
    "compare_pairs",
    "compare_pooled",
    "paired_outcomes",
    "pair_key",
]


def cluster_bootstrap(
    groups: list[np.ndarray], stat, resamples: int, rng: np.random.Generator, confidence: float = 0.95
) -> list[float]:
    """Percentile interval of ``stat(indices)`` over resampled ``groups`` (arrays of observation indices, one
    per cluster, e.g. the frames of one episode), drawn with replacement from ``rng``. Resamples where the
    statistic is undefined (nan: e.g. no observation of the kind it counts) are left out; all of them: nan."""
    if not groups:
        raise ValueError("cluster_bootstrap: need at least one group")
    _z(confidence)  # validates it
    vals = []
    for _ in range(resamples):
        pick = rng.integers(0, len(groups), len(groups))
        vals.append(stat(np.concatenate([groups[i] for i in pick])))
    vals = np.asarray(vals, dtype=np.float64)
    vals = vals[np.isfinite(vals)]
    if len(vals) == 0:
        return [float("nan"), float("nan")]
    tail = 50 * (1 - confidence)
    lo, hi = np.percentile(vals, [tail, 100 - tail])
    return [float(lo), float(hi)]


def wilson(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion; ``(0, 1)`` when ``n == 0``."""
    if n < 0 or successes < 0 or successes > n:
        raise ValueError(f"wilson: need 0 <= successes <= n, got {successes} of {n}")
    if n == 0:
        return 0.0, 1.0
    z = _z(confidence)
    p = successes / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    # at p = 0 or 1 the bound is exactly 0 or 1; clip rounding
    return max(0.0, centre - half) if successes else 0.0, min(1.0, centre + half) if successes < n else 1.0


def _z(confidence: float) -> float:
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    from statistics import NormalDist

    return NormalDist().inv_cdf(0.5 + confidence / 2)


def paired_bootstrap(
    diffs: np.ndarray,
    strata: np.ndarray | None = None,
    *,
    resamples: int = 10000,
    confidence: float = 0.95,
    seed: int = 0,
) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of paired differences ``diffs`` (one per matched pair).

    With ``strata`` (one label per pair, e.g. the task), pairs are resampled within each stratum with its
    own count, and the statistic is the mean over all pairs, as in the design."""
    d = np.asarray(diffs, dtype=np.float64)
    if d.ndim != 1 or d.size == 0:
        raise ValueError(f"paired_bootstrap: need a non-empty 1-D array of differences, got shape {d.shape}")
    _z(confidence)
    rng = np.random.default_rng(seed)
    s = np.zeros(d.size, dtype=np.int64) if strata is None else np.unique(np.asarray(strata), return_inverse=True)[1]
    if s.shape != d.shape:
        raise ValueError(f"paired_bootstrap: {s.size} strata labels for {d.size} differences")
    totals = np.zeros(resamples)
    for k in np.unique(s):
        dk = d[s == k]
        idx = rng.integers(0, dk.size, size=(resamples, dk.size))
        totals += dk[idx].sum(axis=1)
    means = totals / d.size
    a = (1 - confidence) / 2
    return float(np.quantile(means, a)), float(np.quantile(means, 1 - a))


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value for ``b`` pairs (0 -> 1) against ``c`` pairs (1 -> 0)."""
    if b < 0 or c < 0:
        raise ValueError(f"mcnemar_exact: counts must be >= 0, got {b}, {c}")
    n = b + c
    if n == 0:
        return 1.0
    k = min(b, c)
    # P(X <= k) for X ~ Binomial(n, 1/2), doubled; summed in log space so large n does not overflow
    logs = [math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1) - n * math.log(2) for i in range(k + 1)]
    m = max(logs)
    tail = math.exp(m) * sum(math.exp(x - m) for x in logs)
    return min(1.0, 2 * tail)


def pairs_for_power(discordant: float, difference: float, *, alpha: float = 0.05, power: float = 0.8) -> int:
    """Pairs needed for a two-sided paired test of level ``alpha`` to detect ``difference`` (variant minus
    baseline success, as a fraction) with probability ``power``, when a share ``discordant`` of the pairs
    disagree (better + worse over pairs).

    Connor's normal approximation for McNemar's test (Biometrics 43, 1987):
    ``n = (z_a sqrt(q) + z_b sqrt(q - d^2))^2 / d^2``. The exact test is slightly conservative: at this
    ``n`` its power is a few points under ``power`` (0.76-0.78 for 0.8 in the tests' cases)."""
    q, d = float(discordant), abs(float(difference))
    if not 0 < q <= 1:
        raise ValueError(f"pairs_for_power: discordant share must be in (0, 1], got {discordant}")
    if not 0 < d <= q:
        raise ValueError(f"pairs_for_power: need 0 < |difference| <= discordant share, got {difference} with {q}")
    if not 0 < power < 1:
        raise ValueError(f"pairs_for_power: power must be in (0, 1), got {power}")
    za, zb = _z(1 - alpha), _z(2 * power - 1)  # two-sided level alpha; one-sided quantile for the power
    return math.ceil((za * math.sqrt(q) + zb * math.sqrt(q - d * d)) ** 2 / (d * d))


def pair_key(rec: Mapping) -> tuple[int, int, int]:
    """The identity of an episode across variants: (task, init state, seed)."""
    task = rec["task"] if "task" in rec else rec["task_id"]
    init = rec["init_state"] if "init_state" in rec else rec["trial"]
    return int(task), int(init), int(rec["seed"])


@dataclass
class PairedComparison:
    baseline: str
    variant: str
    pairs: int
    baseline_success: float
    variant_success: float
    difference: float  # variant - baseline, in [-1, 1]
    ci_low: float
    ci_high: float
    confidence: float
    improved: int  # baseline failed, variant succeeded
    worsened: int  # baseline succeeded, variant failed
    mcnemar_p: float
    unpaired: int  # episodes of either variant without a partner (left out)

    def to_dict(self) -> dict:
        return asdict(self)


def paired_outcomes(
    episodes: Iterable[Mapping], baseline: str, variant: str
) -> tuple[dict[tuple, tuple[bool, bool]], int]:
    """``{(task, init state, seed): (baseline success, variant success)}`` over the episodes both variants ran,
    and the count of episodes of either variant without a partner. Records with an ``error`` (the episode could
    not be run) are left out, with their partner."""
    by: dict[str, dict[tuple, bool]] = {baseline: {}, variant: {}}
    for rec in episodes:
        v = rec.get("variant")
        if v in by and not rec.get("error"):
            by[v][pair_key(rec)] = bool(rec["success"])
    common = sorted(set(by[baseline]) & set(by[variant]))
    unpaired = len(by[baseline]) + len(by[variant]) - 2 * len(common)
    return {k: (by[baseline][k], by[variant][k]) for k in common}, unpaired


def compare_pairs(
    pairs: Mapping[tuple, tuple[bool, bool]],
    baseline: str,
    variant: str,
    *,
    unpaired: int = 0,
    confidence: float = 0.95,
    resamples: int = 10000,
    seed: int = 0,
) -> PairedComparison | None:
    """The paired comparison of matched outcomes ``{key: (baseline success, variant success)}``, keys starting
    with the task (the bootstrap's stratum); ``None`` if there are none."""
    if not pairs:
        return None
    common = sorted(pairs)
    b0 = np.array([pairs[k][0] for k in common], dtype=np.float64)
    v1 = np.array([pairs[k][1] for k in common], dtype=np.float64)
    tasks = np.array([k[0] for k in common])
    lo, hi = paired_bootstrap(v1 - b0, tasks, resamples=resamples, confidence=confidence, seed=seed)
    improved = int(np.sum((b0 == 0) & (v1 == 1)))
    worsened = int(np.sum((b0 == 1) & (v1 == 0)))
    return PairedComparison(
        baseline=baseline,
        variant=variant,
        pairs=len(common),
        baseline_success=float(b0.mean()),
        variant_success=float(v1.mean()),
        difference=float((v1 - b0).mean()),
        ci_low=lo,
        ci_high=hi,
        confidence=confidence,
        improved=improved,
        worsened=worsened,
        mcnemar_p=mcnemar_exact(improved, worsened),
        unpaired=unpaired,
    )


def compare_variants(
    episodes: Iterable[Mapping],
    baseline: str,
    variant: str,
    *,
    confidence: float = 0.95,
    resamples: int = 10000,
    seed: int = 0,
) -> PairedComparison | None:
    """Pair ``variant``'s episodes with ``baseline``'s on (task, init state, seed); ``None`` if none pair.

    Records with an ``error`` (the episode could not be run) are left out, with their partner."""
    pairs, unpaired = paired_outcomes(episodes, baseline, variant)
    return compare_pairs(
        pairs, baseline, variant, unpaired=unpaired, confidence=confidence, resamples=resamples, seed=seed
    )


def compare_pooled(
    blocks: Mapping[str, Iterable[Mapping]],
    baseline: str,
    variant: str,
    *,
    confidence: float = 0.95,
    resamples: int = 10000,
    seed: int = 0,
) -> tuple[PairedComparison | None, dict[str, int]]:
    """One paired comparison over several blocks of episodes (name -> records), each pair formed inside one block.

    A block is what ran together on one machine: across CPUs the same (task, init state, seed) is not the same
    rollout (rounding enters at the first policy query), so a pair is exact only within a block, and pooling
    pairs of several blocks keeps every pair exact where pooling their records would not. The same (task, init
    state, seed) paired in two blocks is refused (it would count twice). Returns the comparison and the pairs
    each block contributed."""
    pooled: dict[tuple, tuple[bool, bool]] = {}
    where: dict[tuple, str] = {}
    counts: dict[str, int] = {}
    unpaired = 0
    for name, eps in blocks.items():
        pairs, u = paired_outcomes(eps, baseline, variant)
        for k in pairs:
            if k in where:
                raise ValueError(
                    f"{baseline} vs {variant}: task {k[0]}, init state {k[1]}, seed {k[2]} is paired in both "
                    f"{where[k]} and {name}; pool blocks whose pairs do not overlap"
                )
            where[k] = name
        pooled.update(pairs)
        counts[name] = len(pairs)
        unpaired += u
    c = compare_pairs(
        pooled, baseline, variant, unpaired=unpaired, confidence=confidence, resamples=resamples, seed=seed
    )
    return c, counts
