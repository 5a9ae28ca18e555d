"""Success-rate statistics against brute-force references: Wilson bounds, exact McNemar, the paired bootstrap."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mapvla.eval.stats import (
    cluster_bootstrap,
    compare_pooled,
    compare_variants,
    mcnemar_exact,
    paired_bootstrap,
    pairs_for_power,
    wilson,
)

FAST = settings(max_examples=60, deadline=None)


@given(n=st.integers(1, 300), data=st.data())
@FAST
def test_wilson_bounds_solve_the_score_equation(n, data):
    k = data.draw(st.integers(0, n))
    lo, hi = wilson(k, n)
    p = k / n
    z = 1.959963984540054
    assert 0 <= lo <= p <= hi <= 1
    # each interior bound q solves |p - q| = z * sqrt(q (1 - q) / n)
    for q in (lo, hi):
        if 0 < q < 1:
            assert abs(abs(p - q) - z * math.sqrt(q * (1 - q) / n)) < 1e-9
    if k == 0:
        assert lo == 0
    if k == n:
        assert hi == 1


def test_wilson_known_values_and_errors():
    lo, hi = wilson(19, 20)
    assert lo == pytest.approx(0.7639, abs=1e-4) and hi == pytest.approx(0.9911, abs=1e-4)
    assert wilson(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError, match="successes <= n"):
        wilson(5, 4)


@given(b=st.integers(0, 40), c=st.integers(0, 40))
@FAST
def test_mcnemar_exact_matches_the_binomial_sum(b, c):
    n = b + c
    if n == 0:
        assert mcnemar_exact(b, c) == 1.0
        return
    k = min(b, c)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n
    assert mcnemar_exact(b, c) == pytest.approx(min(1.0, 2 * tail), rel=1e-9)
    assert mcnemar_exact(b, c) == mcnemar_exact(c, b)


def test_mcnemar_large_counts_do_not_overflow():
    assert 0 < mcnemar_exact(400, 500) < 0.01


def _exact_mcnemar_power(n: int, q: float, d: float, alpha: float = 0.05) -> float:
    """Brute force: P(exact McNemar p < alpha) over D ~ Bin(n, q) discordant pairs, better ~ Bin(D, (q + d) / 2q)."""
    r = (q + d) / (2 * q)
    total = 0.0
    for D in range(n + 1):
        p_d = math.comb(n, D) * q**D * (1 - q) ** (n - D)
        if p_d < 1e-13:
            continue
        total += p_d * sum(
            math.comb(D, b) * r**b * (1 - r) ** (D - b) for b in range(D + 1) if mcnemar_exact(b, D - b) < alpha
        )
    return total


@pytest.mark.parametrize("q, d", [(0.25, 0.1), (0.3, 0.12), (0.2, 0.1), (0.4, 0.15), (0.5, 0.25)])
def test_pairs_for_power_gives_the_exact_test_about_the_asked_power(q, d):
    n = pairs_for_power(q, d)
    assert 0.745 <= _exact_mcnemar_power(n, q, d) <= 0.82  # the exact test is a little conservative
    assert _exact_mcnemar_power(n // 2, q, d) < 0.6  # and half as many pairs fall well short
    assert pairs_for_power(q, -d) == n  # the sign of the difference does not matter


@given(q=st.floats(0.05, 1.0), data=st.data())
@FAST
def test_pairs_for_power_shrinks_with_the_difference_and_grows_with_discordance(q, data):
    d = data.draw(st.floats(0.01, q))
    n = pairs_for_power(q, d)
    assert n >= 1
    if d / 2 >= 0.005:
        assert pairs_for_power(q, d / 2) >= n
    if q < 0.99 and d <= q:
        assert pairs_for_power(min(1.0, q + 0.01), d) >= n
    assert pairs_for_power(q, d, power=0.9) >= n


def test_pairs_for_power_bad_input():
    with pytest.raises(ValueError, match="discordant share"):
        pairs_for_power(0.0, 0.1)
    with pytest.raises(ValueError, match="difference"):
        pairs_for_power(0.1, 0.2)  # a difference larger than the discordant share is impossible
    with pytest.raises(ValueError, match="power"):
        pairs_for_power(0.3, 0.1, power=1.0)


def test_paired_bootstrap_contains_the_mean_and_shrinks_with_n():
    rng = np.random.default_rng(0)
    small = rng.choice([-1, 0, 0, 1, 1], size=40).astype(float)
    big = rng.choice([-1, 0, 0, 1, 1], size=1000).astype(float)
    lo_s, hi_s = paired_bootstrap(small, seed=1)
    lo_b, hi_b = paired_bootstrap(big, seed=1)
    assert lo_s <= small.mean() <= hi_s and lo_b <= big.mean() <= hi_b
    assert hi_b - lo_b < hi_s - lo_s


def test_paired_bootstrap_stratified_keeps_strata_sizes():
    # two strata with constant differences: every stratified resample has the same mean
    d = np.array([1.0] * 10 + [0.0] * 30)
    s = np.array([0] * 10 + [1] * 30)
    lo, hi = paired_bootstrap(d, s, resamples=500)
    assert lo == pytest.approx(0.25) and hi == pytest.approx(0.25)
    lo_u, hi_u = paired_bootstrap(d, resamples=500)  # unstratified: the mix varies
    assert hi_u - lo_u > 0.1


def test_paired_bootstrap_bad_input():
    with pytest.raises(ValueError, match="non-empty"):
        paired_bootstrap(np.zeros(0))
    with pytest.raises(ValueError, match="strata"):
        paired_bootstrap(np.zeros(3), np.zeros(2))


@FAST
@given(sizes=st.lists(st.integers(1, 4), min_size=1, max_size=3), data=st.data())
def test_cluster_bootstrap_stays_inside_the_exhaustive_resample_range(sizes, data):
    # brute force: with g groups every resample is one of g**g picks; the interval lies within their range
    import itertools

    vals = np.asarray(data.draw(st.lists(st.floats(-5, 5), min_size=sum(sizes), max_size=sum(sizes))))
    bounds = np.cumsum([0, *sizes])
    groups = [np.arange(bounds[i], bounds[i + 1]) for i in range(len(sizes))]
    exhaustive = [
        vals[np.concatenate([groups[i] for i in pick])].mean()
        for pick in itertools.product(range(len(groups)), repeat=len(groups))
    ]
    lo, hi = cluster_bootstrap(groups, lambda m: vals[m].mean(), 300, np.random.default_rng(0))
    assert min(exhaustive) - 1e-9 <= lo <= hi <= max(exhaustive) + 1e-9


def test_cluster_bootstrap_resamples_whole_groups_and_skips_undefined_statistics():
    # every group holds one even and one odd index: any resample of whole groups is half even, while a
    # resample of single indices would not be
    groups = [np.array([2 * i, 2 * i + 1]) for i in range(20)]
    lo, hi = cluster_bootstrap(groups, lambda m: np.mean(m % 2 == 0), 200, np.random.default_rng(1))
    assert lo == hi == 0.5
    nan_when_first_group_missing = lambda m: 1.0 if 0 in m else float("nan")  # noqa: E731
    assert cluster_bootstrap(groups, nan_when_first_group_missing, 200, np.random.default_rng(2)) == [1.0, 1.0]
    assert np.isnan(cluster_bootstrap(groups, lambda m: float("nan"), 10, np.random.default_rng(3))).all()
    with pytest.raises(ValueError, match="at least one group"):
        cluster_bootstrap([], np.mean, 10, np.random.default_rng(0))


def _rec(variant, task, trial, seed, success, **kw):
    return dict(variant=variant, task=task, trial=trial, seed=seed, success=success, **kw)


def test_compare_variants_pairs_by_task_init_state_and_seed():
    eps = []
    for t in range(2):
        for i in range(10):
            eps.append(_rec("base", t, i, 7, i < 5))
            eps.append(_rec("mapvla", t, i, 7, i < 7))
    eps.append(_rec("mapvla", 0, 99, 7, True))  # no partner
    eps.append(_rec("base", 1, 3, 8, True))  # other seed: no partner
    eps.append(_rec("mapvla", 1, 0, 7, False, error="simulator"))  # a record with an error does not count
    c = compare_variants(eps, "base", "mapvla", resamples=2000)
    assert c.pairs == 20 and c.unpaired == 2
    assert c.improved == 4 and c.worsened == 0
    assert c.difference == pytest.approx(0.2)
    assert c.ci_low <= 0.2 <= c.ci_high
    assert c.mcnemar_p == pytest.approx(2 / 16)
    assert compare_variants(eps, "base", "nothing") is None


@given(
    outcomes=st.lists(st.tuples(st.booleans(), st.booleans(), st.integers(0, 2)), min_size=1, max_size=60),
    ntasks=st.integers(1, 4),
)
@FAST
def test_pooled_blocks_with_disjoint_pairs_give_the_comparison_of_their_union(outcomes, ntasks):
    # each pair lands in block 0, 1 or 2 (each its own machine); pooled, the figures are those of all pairs at once
    blocks = {"a": [], "b": [], "c": []}
    union = []
    for i, (b, v, where) in enumerate(outcomes):
        recs = [_rec("base", i % ntasks, i, 7, b), _rec("stage", i % ntasks, i, 7, v)]
        blocks["abc"[where]] += recs
        union += recs
    pooled, counts = compare_pooled(blocks, "base", "stage", resamples=500)
    ref = compare_variants(union, "base", "stage", resamples=500)
    assert pooled == ref
    assert sum(counts.values()) == len(outcomes)
    assert counts == {k: sum(1 for *_, w in outcomes if "abc"[w] == k) for k in "abc"}


def test_pooled_blocks_never_pair_episodes_of_two_blocks():
    # the base ran init state 0 on one machine, the variant on another: not a pair, although their keys match
    blocks = {
        "xeon": [_rec("base", 0, 0, 7, False), _rec("base", 0, 1, 7, False), _rec("stage", 0, 1, 7, True)],
        "epyc": [_rec("stage", 0, 0, 7, True)],
    }
    c, counts = compare_pooled(blocks, "base", "stage", resamples=200)
    assert counts == {"xeon": 1, "epyc": 0}
    assert c.pairs == 1 and c.unpaired == 2
    # merged into one list, the same records would make two pairs
    assert compare_variants([e for eps in blocks.values() for e in eps], "base", "stage").pairs == 2
    assert compare_pooled({"x": [_rec("base", 0, 0, 7, True)]}, "base", "stage")[0] is None


def test_pooled_blocks_refuse_a_pair_that_two_blocks_hold():
    both = [_rec("base", 3, 4, 7, True), _rec("stage", 3, 4, 7, False)]
    with pytest.raises(ValueError, match="task 3, init state 4, seed 7 is paired in both a and b"):
        compare_pooled({"a": both, "b": list(both)}, "base", "stage")
