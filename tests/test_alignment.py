"""Tests of mapvla.offline.alignment: DTW against a textbook dynamic programme and path enumeration, the
band, label alignment and the choice of the reference."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from mapvla.offline.alignment import (
    align_labels,
    dtw,
    dtw_cost,
    effective_band,
    medoid_costs,
    pairwise_distances,
    select_reference,
)
from mapvla.offline.segmentation import stage_labels

FAST = settings(max_examples=60, deadline=None)


def dist(p, q) -> float:
    return math.sqrt(sum((x - y) ** 2 for x, y in zip(p, q, strict=True)))


def dtw_reference(a, b, band=None):
    """Textbook O(n m) double loop; backtracking prefers (i-1, j-1), then (i-1, j), then (i, j-1)."""
    n, m = len(a), len(b)
    r = None if band is None else max(band, abs(n - m))
    inf = math.inf
    D = [[inf] * (m + 1) for _ in range(n + 1)]
    D[0][0] = 0.0
    for i in range(n):
        for j in range(m):
            if r is not None and abs(i - j) > r:
                continue
            D[i + 1][j + 1] = dist(a[i], b[j]) + min(D[i][j], D[i][j + 1], D[i + 1][j])
    i, j = n - 1, m - 1
    path = [(i, j)]
    while (i, j) != (0, 0):
        if i == 0:
            j -= 1
        elif j == 0:
            i -= 1
        else:
            d, u, le = D[i][j], D[i][j + 1], D[i + 1][j]
            if d <= u and d <= le:
                i, j = i - 1, j - 1
            elif u <= le:
                i -= 1
            else:
                j -= 1
        path.append((i, j))
    return D[n][m], path[::-1]


def all_paths(n, m):
    """Every warping path from (0, 0) to (n-1, m-1)."""

    def rec(i, j):
        if (i, j) == (n - 1, m - 1):
            yield [(i, j)]
            return
        for di, dj in ((1, 0), (0, 1), (1, 1)):
            if i + di < n and j + dj < m:
                for rest in rec(i + di, j + dj):
                    yield [(i, j), *rest]

    yield from rec(0, 0)


def path_cost(a, b, path) -> float:
    return sum(dist(a[i], b[j]) for i, j in path)


def check_path(path, n, m, r=None):
    assert path[0] == (0, 0) and path[-1] == (n - 1, m - 1)
    for (i0, j0), (i1, j1) in zip(path[:-1], path[1:], strict=True):
        assert (i1 - i0, j1 - j0) in {(1, 0), (0, 1), (1, 1)}
    if r is not None:
        assert all(abs(i - j) <= r for i, j in path)


def seq_pairs(max_len=12, max_dim=3, integers=False):
    elem = st.integers(-3, 3).map(float) if integers else st.floats(-5, 5, width=32)
    return st.integers(1, max_dim).flatmap(
        lambda d: st.tuples(
            hnp.arrays(np.float64, st.tuples(st.integers(1, max_len), st.just(d)), elements=elem),
            hnp.arrays(np.float64, st.tuples(st.integers(1, max_len), st.just(d)), elements=elem),
        )
    )


@FAST
@given(seq_pairs(), st.one_of(st.none(), st.integers(0, 6)))
def test_dtw_matches_textbook_dp(pair, band):
    a, b = pair
    cost, path = dtw(a, b, band=band)
    ref_cost, ref_path = dtw_reference(a.tolist(), b.tolist(), band)
    assert cost == pytest.approx(ref_cost, rel=1e-12, abs=1e-12)
    check_path(path, len(a), len(b), effective_band(band, len(a), len(b)))
    assert path_cost(a, b, path) == pytest.approx(cost, rel=1e-12, abs=1e-12)
    assert dtw_cost(a, b, band=band) == cost


@FAST
@given(seq_pairs(max_len=12, integers=True), st.one_of(st.none(), st.integers(0, 4)))
def test_dtw_path_tie_breaking_matches_reference(pair, band):
    # small integer coordinates give many equal-cost paths; the distances are exact square roots
    a, b = pair
    cost, path = dtw(a, b, band=band)
    ref_cost, ref_path = dtw_reference(a.tolist(), b.tolist(), band)
    assert cost == ref_cost
    assert path == ref_path


@FAST
@given(seq_pairs(max_len=5))
def test_dtw_is_the_cheapest_path(pair):
    a, b = pair
    cost, _ = dtw(a, b)
    best = min(path_cost(a, b, p) for p in all_paths(len(a), len(b)))
    assert cost == pytest.approx(best, rel=1e-12, abs=1e-12)


@FAST
@given(seq_pairs(max_len=5), st.integers(0, 3))
def test_dtw_band_is_the_cheapest_banded_path(pair, band):
    a, b = pair
    r = effective_band(band, len(a), len(b))
    cost, _ = dtw(a, b, band=band)
    best = min(path_cost(a, b, p) for p in all_paths(len(a), len(b)) if all(abs(i - j) <= r for i, j in p))
    assert cost == pytest.approx(best, rel=1e-12, abs=1e-12)


@FAST
@given(seq_pairs(max_len=20), st.one_of(st.none(), st.integers(0, 8)))
def test_dtw_symmetric(pair, band):
    a, b = pair
    c1, p1 = dtw(a, b, band=band)
    c2, p2 = dtw(b, a, band=band)
    assert c1 == c2
    check_path(p2, len(b), len(a))


@FAST
@given(seq_pairs(max_len=20))
def test_dtw_band_monotone(pair):
    a, b = pair
    n, m = len(a), len(b)
    costs = [dtw_cost(a, b, band=r) for r in range(0, max(n, m) + 1)]
    assert all(math.isfinite(c) for c in costs)  # the widened band always admits a path
    assert all(x >= y - 1e-9 for x, y in zip(costs[:-1], costs[1:], strict=True))
    assert costs[-1] == dtw_cost(a, b)


def test_dtw_band_zero_equal_lengths_is_diagonal():
    rng = np.random.default_rng(0)
    a, b = rng.standard_normal((7, 2)), rng.standard_normal((7, 2))
    cost, path = dtw(a, b, band=0)
    assert path == [(i, i) for i in range(7)]
    assert cost == pytest.approx(np.linalg.norm(a - b, axis=1).sum())
    assert effective_band(0, 7, 10) == 3 and effective_band(None, 3, 9) is None


def test_dtw_identity_and_repeated_states():
    rng = np.random.default_rng(1)
    a = np.repeat(rng.standard_normal((20, 3)), rng.integers(1, 4, 20), axis=0)  # static periods
    cost, path = dtw(a, a)
    assert cost == 0.0 and path == [(i, i) for i in range(len(a))]


def test_dtw_long_against_short_and_different_lengths():
    rng = np.random.default_rng(2)
    a, b = rng.standard_normal((40, 2)), rng.standard_normal((3, 2))
    for x, y in ((a, b), (b, a)):
        cost, path = dtw(x, y, band=1)
        ref_cost, ref_path = dtw_reference(x.tolist(), y.tolist(), 1)
        assert cost == pytest.approx(ref_cost) and path == ref_path
    assert dtw(a[:1], b[:1])[1] == [(0, 0)]


def test_dtw_large_is_fast_enough_and_exact_on_diagonal():
    rng = np.random.default_rng(3)
    a = np.cumsum(rng.standard_normal((520, 8)), axis=0)
    b = a[::2].repeat(2, axis=0)[:500] + 0.01
    cost, path = dtw(a, b, band=60)
    check_path(path, 520, 500, 60)
    assert cost == pytest.approx(path_cost(a, b, path))


def test_pairwise_distances():
    rng = np.random.default_rng(4)
    a, b = rng.standard_normal((5, 3)), rng.standard_normal((4, 3))
    np.testing.assert_allclose(pairwise_distances(a, b), np.linalg.norm(a[:, None] - b[None], axis=-1))
    assert np.all(np.diag(pairwise_distances(a, a)) == 0.0)


@pytest.mark.parametrize(
    ("a", "b", "band", "match"),
    [
        (np.zeros((3, 2)), np.zeros((3, 3)), None, "2 columns but b has 3"),
        (np.zeros((0, 2)), np.zeros((3, 2)), None, "dtw: a: empty"),
        (np.zeros((3, 2)), np.full((3, 2), np.nan), None, "dtw: b: non-finite"),
        (np.zeros(3), np.zeros((3, 1)), None, "2-D"),
        (np.zeros((3, 2)), np.zeros((3, 2)), -1, "band"),
        (np.zeros((3, 2)), np.zeros((3, 2)), True, "band"),
        (np.zeros((3, 2)), np.zeros((3, 2)), 1.5, "band"),
    ],
)
def test_dtw_bad_input(a, b, band, match):
    with pytest.raises(ValueError, match=match):
        dtw(a, b, band=band)


# ---------------------------------------------------------------------------------------------- labels


def align_reference(demo, ref, ref_labels, band=None):
    _, path = dtw_reference(demo.tolist(), ref.tolist(), band)
    matched: dict[int, list[int]] = {}
    for i, j in path:
        matched.setdefault(i, []).append(j)
    return [ref_labels[(min(js) + max(js)) // 2] for i, js in sorted(matched.items())]


def labelled_pair(max_len=15):
    return seq_pairs(max_len=max_len).flatmap(
        lambda p: st.tuples(
            st.just(p),
            st.sets(st.integers(0, len(p[1]) - 1), min_size=1).map(sorted),
        )
    )


@FAST
@given(labelled_pair(), st.one_of(st.none(), st.integers(0, 5)))
def test_align_labels_matches_reference_and_is_monotone(case, band):
    (demo, ref), kp = case
    ref_labels = stage_labels(len(ref), kp)
    lab = align_labels(demo, ref, ref_labels, band=band)
    assert lab.shape == (len(demo),)
    assert np.all(np.diff(lab) >= 0)
    assert set(lab.tolist()) <= set(ref_labels.tolist())
    assert lab.tolist() == align_reference(demo, ref, ref_labels.tolist(), band)


@FAST
@given(seq_pairs(max_len=30, integers=True), st.data())
def test_align_labels_self_alignment_is_identity(pair, data):
    ref = np.repeat(pair[0], 2, axis=0)  # repeated states on purpose
    kp = data.draw(st.sets(st.integers(0, len(ref) - 1), min_size=1).map(sorted))
    ref_labels = stage_labels(len(ref), kp)
    np.testing.assert_array_equal(align_labels(ref, ref, ref_labels), ref_labels)
    np.testing.assert_array_equal(align_labels(ref.copy(), ref, ref_labels, band=0), ref_labels)


def test_align_labels_bad_input():
    ref = np.zeros((5, 2))
    with pytest.raises(ValueError, match="non-decreasing"):
        align_labels(ref, ref, [0, 1, 0, 1, 1])
    with pytest.raises(ValueError, match="ref_labels has 4 entries but ref_states has 5"):
        align_labels(ref, ref, [0, 0, 1, 1])
    with pytest.raises(ValueError, match="demo_states has 3 columns"):
        align_labels(np.zeros((5, 3)), ref, [0] * 5)
    with pytest.raises(ValueError, match="integers"):
        align_labels(ref, ref, [0.5] * 5)


# ---------------------------------------------------------------------------------------------- reference


def demo_lists(max_demos=5, max_len=10):
    return st.integers(1, 2).flatmap(
        lambda d: st.lists(
            hnp.arrays(
                np.float64,
                st.tuples(st.integers(1, max_len), st.just(d)),
                elements=st.floats(-5, 5, width=32),
            ),
            min_size=1,
            max_size=max_demos,
        )
    )


@settings(max_examples=30, deadline=None)
@given(demo_lists(), st.one_of(st.none(), st.integers(0, 3)))
def test_medoid_matches_pairwise_dtw(demos, band):
    n = len(demos)
    ref = np.zeros((n, n))
    for i in range(n):
        for j in range(n):
            if i != j:
                ref[i, j] = dtw_reference(demos[i].tolist(), demos[j].tolist(), band)[0]
    got = medoid_costs(demos, band=band)
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12)
    sums = ref.sum(axis=1)
    choice = select_reference(demos, "medoid", band=band)
    assert sums[choice] <= sums.min() + 1e-9


def test_select_reference_rules_and_ties():
    rng = np.random.default_rng(5)
    base = np.cumsum(rng.standard_normal((30, 2)), axis=0)
    demos = [base + [5.0, 0.0], base, base, base + [0.0, 0.1]]
    assert select_reference(demos) == 1  # 1 and 2 tie: smaller index
    assert select_reference(demos, "shortest") == 0  # all the same length: first
    assert select_reference([base, base[:10], base[:10]], "shortest") == 1
    assert select_reference([base]) == 0
    with pytest.raises(ValueError, match="unknown rule"):
        select_reference(demos, "longest")
    with pytest.raises(ValueError, match=r"demos_states\[1\]: has 3 state columns"):
        select_reference([base, np.zeros((4, 3))])
    with pytest.raises(ValueError, match="no demonstrations"):
        select_reference([])
