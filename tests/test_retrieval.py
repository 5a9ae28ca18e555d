"""Tests of mapvla.online.retrieval against a brute-force per-window loop: padding, the stage constraint and
its fallback, tie-breaking, the precomputed Retriever, reference actions and the leave-one-out figures."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mapvla.online.retrieval import (
    DEFAULT_RETRIEVAL_FEATURES,
    RetrievalResult,
    Retriever,
    pad_window,
    reference_chunk,
    retrieve,
    stage_retrieval_accuracy,
)
from mapvla.shared.features import ALL_COLUMNS, StateFeatures

FAST = settings(max_examples=50, deadline=None)


def brute_force(window, demos, labels, stage, features=ALL_COLUMNS):
    """Per-window Python loop: every frame of every demonstration, in (demo, frame) order, strict < keeps
    the first of equal costs; no candidate within one stage -> all candidates."""
    q = features.apply(np.asarray(window, dtype=np.float64))
    w = len(q)
    for restrict in (True, False):
        best = None
        for i, d in enumerate(demos):
            f = features.apply(np.asarray(d, dtype=np.float64))
            for j in range(len(f)):
                if restrict and abs(int(labels[i][j]) - stage) > 1:
                    continue
                cand = np.stack([f[max(0, j - w + 1 + r)] for r in range(w)])
                c = float(np.sqrt(((q - cand) ** 2).sum()))
                if best is None or c < best[3]:
                    best = (i, j, int(labels[i][j]), c)
        if best is not None:
            return best
    raise AssertionError("no candidates")


@st.composite
def tasks(draw, max_demos=4, max_len=25, quantised=False):
    """Random demonstrations (lengths from 1), labels non-decreasing or arbitrary, a window and a stage."""
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    n_demo = draw(st.integers(1, max_demos))
    dim = draw(st.integers(1, 4))
    w = draw(st.integers(1, 8))
    demos, labels = [], []
    for _ in range(n_demo):
        t = int(rng.integers(1, max_len + 1))
        if quantised:
            d = rng.integers(-2, 3, (t, dim)).astype(np.float64)  # many exact ties
        else:
            d = np.cumsum(rng.standard_normal((t, dim)), axis=0)
        demos.append(d)
        if draw(st.booleans()):
            labels.append(np.sort(rng.integers(0, 5, t)))
        else:
            labels.append(rng.integers(0, 5, t))
    if draw(st.booleans()) and n_demo > 1:  # an exact copy of a demonstration: ties across demos
        demos[-1] = demos[0].copy()
        labels[-1] = labels[0].copy()
    src = demos[int(rng.integers(n_demo))]
    if draw(st.booleans()):  # a window cut from a demonstration (distance 0 exists)
        j = int(rng.integers(len(src)))
        window = pad_window(src[: j + 1], w)
    else:
        window = rng.integers(-2, 3, (w, dim)).astype(np.float64) if quantised else rng.standard_normal((w, dim))
    stage = draw(st.integers(-2, 7))
    return demos, labels, window, stage


@FAST
@given(tasks())
def test_retrieve_matches_brute_force(task):
    demos, labels, window, stage = task
    got = retrieve(window, demos, labels, stage, features=ALL_COLUMNS)
    assert isinstance(got, RetrievalResult)
    assert tuple(got) == brute_force(window, demos, labels, stage)


@FAST
@given(tasks())
def test_retriever_matches_brute_force(task):
    demos, labels, window, stage = task
    r = Retriever(demos, labels, len(window), features=ALL_COLUMNS)
    got = r.query(window, stage)
    assert tuple(got) == brute_force(window, demos, labels, stage)
    assert got == retrieve(window, demos, labels, stage, features=ALL_COLUMNS)


@FAST
@given(tasks(quantised=True))
def test_retriever_ties_match_brute_force(task):
    demos, labels, window, stage = task
    r = Retriever(demos, labels, len(window), features=ALL_COLUMNS)
    assert tuple(r.query(window, stage)) == brute_force(window, demos, labels, stage)


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_retriever_many_queries_large_offsets(seed):
    # states far from the origin and nearly equal windows stress the |x|^2 + |q|^2 - 2 x.q screening
    rng = np.random.default_rng(seed)
    demos = [1e3 + np.cumsum(rng.standard_normal((40, 3)) * 1e-3, axis=0) for _ in range(3)]
    labels = [np.minimum(np.arange(40) // 10, 3) for _ in range(3)]
    r = Retriever(demos, labels, 5, features=ALL_COLUMNS)
    for _ in range(10):
        d = demos[int(rng.integers(3))]
        j = int(rng.integers(40))
        window = pad_window(d[: j + 1], 5) + rng.standard_normal((5, 3)) * 1e-6
        stage = int(rng.integers(0, 4))
        assert tuple(r.query(window, stage)) == brute_force(window, demos, labels, stage)


def test_tie_breaking_smallest_demo_then_frame():
    flat = np.zeros((6, 2))
    demos = [flat + 1.0, flat.copy(), flat.copy()]
    labels = [np.zeros(6, dtype=int)] * 3
    window = np.zeros((3, 2))
    res = retrieve(window, demos, labels, 0, features=ALL_COLUMNS)
    assert (res.demo, res.index, res.distance) == (1, 0, 0.0)
    assert Retriever(demos, labels, 3, features=ALL_COLUMNS).query(window, 0) == res


def test_stage_constraint_and_fallback():
    # two identical halves: only the stage decides which one is retrieved
    half = np.cumsum(np.ones((10, 1)), axis=0)
    demo = np.concatenate([half, half])
    labels = [np.repeat([0, 3], 10)]
    window = pad_window(half[:6], 3)
    r = Retriever([demo], labels, 3, features=ALL_COLUMNS)
    assert r.query(window, 0)[:2] == (0, 5)
    assert r.query(window, 4)[:2] == (0, 15)  # |3 - 4| <= 1
    assert r.query(window, 2)[:2] == (0, 15)
    # from stage 1 only label 0 is within one stage; from stage 6 no label is: all candidates compete
    assert r.query(window, 1)[:2] == (0, 5)
    res = r.query(window, 6)
    assert res[:2] == (0, 5) and res == retrieve(window, [demo], labels, 6, features=ALL_COLUMNS)


def test_window_longer_than_every_demo():
    demos = [np.array([[0.0], [1.0]]), np.array([[5.0]])]
    labels = [np.array([0, 1]), np.array([0])]
    window = pad_window(np.array([[0.0], [1.0]]), 6)
    np.testing.assert_array_equal(window[:, 0], [0, 0, 0, 0, 0, 1])
    res = retrieve(window, demos, labels, 0, features=ALL_COLUMNS)
    assert res == RetrievalResult(0, 1, 1, 0.0)
    assert Retriever(demos, labels, 6, features=ALL_COLUMNS).query(window, 0) == res


def test_pad_window():
    h = np.arange(8.0).reshape(4, 2)
    np.testing.assert_array_equal(pad_window(h, 2), h[2:])
    np.testing.assert_array_equal(pad_window(h, 4), h)
    np.testing.assert_array_equal(pad_window(h, 6), h[[0, 0, 0, 1, 2, 3]])
    np.testing.assert_array_equal(pad_window(h[:1], 3), h[[0, 0, 0]])
    with pytest.raises(ValueError, match="empty"):
        pad_window(np.zeros((0, 2)), 3)
    with pytest.raises(ValueError, match="window size"):
        pad_window(h, 0)


def test_features_select_and_scale():
    rng = np.random.default_rng(0)
    demos = [rng.standard_normal((30, 8)) for _ in range(3)]
    labels = [np.zeros(30, dtype=int)] * 3
    window = rng.standard_normal((4, 8))
    feats = StateFeatures(columns=(0, 1, 2, 6), scales=(1.0, 1.0, 1.0, 10.0))
    res = retrieve(window, demos, labels, 0, features=feats)
    assert tuple(res) == brute_force(window, demos, labels, 0, features=feats)
    assert Retriever(demos, labels, 4, features=feats).query(window, 0) == res
    # the default uses position and gripper only: orientation does not matter
    moved = [d.copy() for d in demos]
    for d in moved:
        d[:, 3:6] += 7.0
    assert retrieve(window, moved, labels, 0) == retrieve(window, demos, labels, 0)
    assert DEFAULT_RETRIEVAL_FEATURES.columns == (0, 1, 2, 6, 7)


def test_bad_input():
    demos = [np.zeros((5, 3)), np.zeros((6, 3))]
    labels = [np.zeros(5, dtype=int), np.zeros(6, dtype=int)]
    w = np.zeros((2, 3))
    with pytest.raises(ValueError, match=r"demo_states\[1\] has 4 state columns but the window has 3"):
        retrieve(w, [demos[0], np.zeros((6, 4))], labels, 0, features=ALL_COLUMNS)
    with pytest.raises(ValueError, match=r"demo_states\[1\]: has 4 state columns"):
        Retriever([demos[0], np.zeros((6, 4))], labels, 2, features=ALL_COLUMNS)
    with pytest.raises(ValueError, match=r"demo_labels\[1\] has 5 labels but demo_states\[1\] has 6"):
        retrieve(w, demos, [labels[0], labels[0]], 0, features=ALL_COLUMNS)
    with pytest.raises(ValueError, match="1 label arrays for 2"):
        Retriever(demos, labels[:1], 2, features=ALL_COLUMNS)
    with pytest.raises(ValueError, match="window: non-finite"):
        retrieve(np.full((2, 3), np.nan), demos, labels, 0, features=ALL_COLUMNS)
    with pytest.raises(ValueError, match=r"demo_states\[0\]: empty"):
        retrieve(w, [np.zeros((0, 3))], [np.zeros(0, dtype=int)], 0, features=ALL_COLUMNS)
    with pytest.raises(ValueError, match="current_stage"):
        retrieve(w, demos, labels, 0.5, features=ALL_COLUMNS)
    r = Retriever(demos, labels, 2, features=ALL_COLUMNS)
    with pytest.raises(ValueError, match=r"window must be \(2, 3\)"):
        r.query(np.zeros((3, 3)), 0)
    with pytest.raises(ValueError, match="window: non-finite"):
        r.query(np.full((2, 3), np.inf), 0)
    with pytest.raises(ValueError, match="current_stage"):
        r.query(np.zeros((2, 3)), None)
    with pytest.raises(ValueError, match="column 7 but the states have only 3"):
        Retriever(demos, labels, 2)  # default features need the 8-D state
    with pytest.raises(ValueError, match="window size"):
        Retriever(demos, labels, 0, features=ALL_COLUMNS)
    with pytest.raises(ValueError, match="no demonstrations"):
        Retriever([], [], 2)


def test_reference_actions():
    acts = [np.arange(10.0).reshape(5, 2), np.arange(6.0).reshape(3, 2)]
    states = [np.zeros((5, 1)), np.zeros((3, 1))]
    labels = [np.zeros(5, dtype=int), np.zeros(3, dtype=int)]
    r = Retriever(states, labels, 2, features=ALL_COLUMNS, demo_actions=acts)
    np.testing.assert_array_equal(r.reference_actions(0, 1, 3), acts[0][1:4])
    np.testing.assert_array_equal(r.reference_actions(1, 2, 3), acts[1][[2, 2, 2]])
    np.testing.assert_array_equal(reference_chunk(acts[0], 3, 4), acts[0][[3, 4, 4, 4]])
    with pytest.raises(ValueError, match="no demo_actions"):
        Retriever(states, labels, 2, features=ALL_COLUMNS).reference_actions(0, 0, 2)
    np.testing.assert_array_equal(
        Retriever(states, labels, 2, features=ALL_COLUMNS).reference_actions(0, 0, 2, acts), acts[0][:2]
    )
    with pytest.raises(ValueError, match="outside 0..4"):
        r.reference_actions(0, 5, 2)
    with pytest.raises(ValueError, match="horizon"):
        r.reference_actions(0, 0, 0)
    with pytest.raises(ValueError, match="demo 2 is outside"):
        r.reference_actions(2, 0, 2)
    with pytest.raises(ValueError, match=r"demo_actions\[1\] has 2 steps"):
        Retriever(states, labels, 2, features=ALL_COLUMNS, demo_actions=[acts[0], acts[1][:2]])


def test_replay_tracks_the_stage():
    rng = np.random.default_rng(3)
    demos = [np.cumsum(rng.standard_normal((30, 2)), axis=0) for _ in range(3)]
    labels = [np.minimum(np.arange(30) // 8, 3) for _ in range(3)]
    r = Retriever(demos, labels, 4, features=ALL_COLUMNS)
    probe = demos[1] + 0.05 * rng.standard_normal((30, 2))
    results = r.replay(probe)
    stage = 0
    for t, res in enumerate(results):
        expected = retrieve(pad_window(probe[: t + 1], 4), demos, labels, stage, features=ALL_COLUMNS)
        assert res == expected
        stage = res.stage


def test_stage_retrieval_accuracy():
    rng = np.random.default_rng(4)
    base = np.cumsum(rng.standard_normal((40, 8)), axis=0)
    demos = [base.copy() for _ in range(3)]
    labels = [np.minimum(np.arange(40) // 10, 3) for _ in range(3)]
    truth = [np.minimum(np.arange(40) // 20, 1) for _ in range(3)]
    acc = stage_retrieval_accuracy(demos, labels, 5, true_stages=truth, reference=0)
    assert acc.aligned == 1.0 and acc.aligned_within_one == 1.0 and acc.steps == 120
    assert acc.expert == 1.0 and acc.expert_mapped == 1.0 and acc.per_demo_aligned == [1.0] * 3
    noisy = [base + 3.0 * rng.standard_normal(base.shape) for _ in range(4)]
    labs = labels + labels[:1]
    acc = stage_retrieval_accuracy(noisy, labs, 5, features=ALL_COLUMNS)
    # brute-force reference: leave one demo out, replay it step by step through the stateless retrieve
    hits = near = 0
    for h in range(4):
        others = [i for i in range(4) if i != h]
        stage = 0
        for t in range(40):
            win = pad_window(noisy[h][: t + 1], 5)
            r = retrieve(win, [noisy[i] for i in others], [labs[i] for i in others], stage, features=ALL_COLUMNS)
            stage = r.stage
            hits += stage == labs[h][t]
            near += abs(stage - labs[h][t]) <= 1
    assert acc.aligned == hits / 160 and acc.aligned_within_one == near / 160
    assert acc.aligned < 1.0 and acc.expert is None  # the noise makes some steps miss
    assert acc.to_dict()["steps"] == 160
    with pytest.raises(ValueError, match="at least 2"):
        stage_retrieval_accuracy(demos[:1], labels[:1], 5)
    with pytest.raises(ValueError, match=r"true_stages\[1\] has 39 entries"):
        stage_retrieval_accuracy(demos, labels, 5, true_stages=[truth[0], truth[1][:39], truth[2]])
