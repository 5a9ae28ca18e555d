"""Tests of mapvla.offline.segmentation: RDP key poses, gripper events, stage labels, the task pipeline and
the agreement metrics, against brute-force references."""

from __future__ import annotations

import math
from fractions import Fraction
from itertools import combinations
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from mapvla.offline.agreement import adjusted_rand_index, evaluate_segmentation_settings, stage_agreement
from mapvla.offline.segmentation import gripper_events, rdp_keyposes, segment_distances, stage_labels
from mapvla.offline.task_segmentation import segment_task
from mapvla.shared.features import ALL_COLUMNS, StateFeatures

FAST = settings(max_examples=60, deadline=None)

# ---------------------------------------------------------------------------------------------- helpers


def point_segment_distance(p, a, b) -> float:
    """Distance of one point to the segment [a, b], written out scalar by scalar."""
    ab = [y - x for x, y in zip(a, b, strict=True)]
    ap = [y - x for x, y in zip(a, p, strict=True)]
    len2 = sum(v * v for v in ab)
    if len2 == 0:
        return math.sqrt(sum(v * v for v in ap))
    t = min(1.0, max(0.0, sum(u * v for u, v in zip(ap, ab, strict=True)) / len2))
    return math.sqrt(sum((u - t * v) ** 2 for u, v in zip(ap, ab, strict=True)))


def rdp_reference(points, eps, force=()):
    """Textbook recursive RDP (first farthest point on ties), run between forced anchors."""
    n = len(points)
    if n == 1:
        return [0]
    anchors = sorted({0, n - 1, *force})
    keep = set(anchors)

    def rec(s, e):
        if e - s < 2:
            return
        dists = [point_segment_distance(points[k], points[s], points[e]) for k in range(s + 1, e)]
        k = max(range(len(dists)), key=lambda x: (dists[x], -x))
        if dists[k] > eps:
            m = s + 1 + k
            keep.add(m)
            rec(s, m)
            rec(m, e)

    for s, e in zip(anchors[:-1], anchors[1:], strict=True):
        rec(s, e)
    return sorted(keep)


def trajectories(max_len=25, max_dim=3):
    return st.integers(1, max_len).flatmap(
        lambda n: st.integers(1, max_dim).flatmap(
            lambda d: hnp.arrays(np.float64, (n, d), elements=st.floats(-10, 10, width=32))
        )
    )


def piecewise_demo(rng, waypoints, steps, noise=0.0, grip=None):
    """8-D states moving linearly between waypoints (positions), zero orientation, gripper qpos from grip
    (1 = open, 0 = closed per waypoint segment)."""
    pos = []
    for (a, b), n in zip(zip(waypoints[:-1], waypoints[1:], strict=True), steps, strict=True):
        t = np.linspace(0, 1, n, endpoint=False)[:, None]
        pos.append(a + t * (b - a))
    pos.append(waypoints[-1][None])
    pos = np.concatenate(pos) + noise * rng.standard_normal((sum(steps) + 1, 3))
    states = np.zeros((len(pos), 8))
    states[:, :3] = pos
    if grip is None:
        width = np.full(len(pos), 0.04)
    else:
        width = np.concatenate([np.full(n, g) for n, g in zip(steps, grip, strict=True)] + [[grip[-1]]])
        width = 0.04 * width
    states[:, 6] = width
    states[:, 7] = -width
    return states


# ---------------------------------------------------------------------------------------------- RDP


@FAST
@given(trajectories(), st.floats(0.01, 5.0))
def test_rdp_matches_recursive_reference(points, eps):
    got = rdp_keyposes(points, eps).tolist()
    assert got == rdp_reference(points.tolist(), eps)


@FAST
@given(trajectories(max_len=40), st.floats(0.01, 5.0), st.data())
def test_rdp_every_other_point_within_epsilon(points, eps, data):
    n = len(points)
    force = data.draw(st.lists(st.integers(0, n - 1), max_size=4))
    kp = rdp_keyposes(points, eps, force=force)
    assert kp[0] == 0 and kp[-1] == n - 1
    assert np.all(np.diff(kp) > 0)
    assert set(force) <= set(kp.tolist())
    for s, e in zip(kp[:-1], kp[1:], strict=True):
        for k in range(s + 1, e):
            assert point_segment_distance(points[k], points[s], points[e]) <= eps + 1e-9
    assert kp.tolist() == rdp_reference(points.tolist(), eps, force)


@FAST
@given(st.integers(2, 300), st.integers(1, 6), st.integers(0, 2**31 - 1))
def test_rdp_straight_line_gives_endpoints(n, d, seed):
    rng = np.random.default_rng(seed)
    direction = rng.standard_normal(d)
    steps = rng.uniform(0, 1, n) * (rng.uniform(size=n) > 0.2)  # some zero-length steps
    points = rng.standard_normal(d) + np.cumsum(steps)[:, None] * direction
    assert rdp_keyposes(points, 1e-6).tolist() == [0, n - 1]


def test_rdp_segment_not_line_distance():
    # the middle point lies on the infinite line through the ends but beyond them: it is a key pose
    pts = np.array([[0.0, 0.0], [2.0, 0.0], [1.0, 0.0]])
    assert rdp_keyposes(pts, 0.5).tolist() == [0, 1, 2]
    np.testing.assert_allclose(segment_distances(pts[1:2], pts[0], pts[2]), [1.0])


def test_rdp_degenerate_segment_uses_point_distance():
    # a closed loop: first and last points coincide
    t = np.linspace(0, 2 * np.pi, 41)
    pts = np.stack([np.cos(t) - 1, np.sin(t)], axis=1)
    pts[-1] = pts[0]
    kp = rdp_keyposes(pts, 0.1)
    assert 20 in kp.tolist()  # the farthest point from the start, (-2, 0)
    np.testing.assert_allclose(segment_distances(pts[20:21], pts[0], pts[0]), [2.0])


def test_rdp_small_inputs():
    assert rdp_keyposes(np.zeros((1, 3)), 0.1).tolist() == [0]
    assert rdp_keyposes(np.zeros((2, 3)), 0.1).tolist() == [0, 1]
    assert rdp_keyposes(np.zeros((5, 2)), 0.1).tolist() == [0, 4]  # all points equal
    assert rdp_keyposes(np.zeros((5, 2)), 0.1, force=[2]).tolist() == [0, 2, 4]
    assert rdp_keyposes(np.zeros((5, 2)), 0.1, force=np.array([2, 2, 3])).tolist() == [0, 2, 3, 4]


def test_rdp_long_trajectory_no_recursion_limit():
    rng = np.random.default_rng(0)
    pts = np.cumsum(rng.standard_normal((100_000, 3)), axis=0)
    kp = rdp_keyposes(pts, 10.0)
    assert kp[0] == 0 and kp[-1] == 99_999 and np.all(np.diff(kp) > 0)
    # a slowly turning curve makes a deep chain of splits
    t = np.linspace(0, 1, 100_000)
    curve = np.stack([t, t**8], axis=1)
    kp = rdp_keyposes(curve, 1e-7)
    assert len(kp) > 100


@pytest.mark.parametrize(
    ("points", "eps", "match"),
    [
        (np.zeros((4, 2)), 0.0, "epsilon"),
        (np.zeros((4, 2)), -1.0, "epsilon"),
        (np.zeros((4, 2)), float("nan"), "epsilon"),
        (np.zeros((4, 2)), float("inf"), "epsilon"),
        (np.zeros((4, 2)), True, "epsilon"),
        (np.zeros((0, 2)), 0.1, "empty"),
        (np.zeros(4), 0.1, "2-D"),
        (np.zeros((4, 2, 1)), 0.1, "2-D"),
        (np.zeros((4, 0)), 0.1, "0 columns"),
        (np.array([[0.0, 1.0], [np.nan, 0.0]]), 0.1, "non-finite value .* step 1"),
        (np.array([[0.0, 1.0], [np.inf, 0.0]]), 0.1, "non-finite"),
    ],
)
def test_rdp_bad_input(points, eps, match):
    with pytest.raises(ValueError, match=match):
        rdp_keyposes(points, eps)


def test_rdp_bad_force():
    with pytest.raises(ValueError, match="outside"):
        rdp_keyposes(np.zeros((4, 2)), 0.1, force=[4])
    with pytest.raises(ValueError, match="outside"):
        rdp_keyposes(np.zeros((4, 2)), 0.1, force=[-1])
    with pytest.raises(ValueError, match="integer"):
        rdp_keyposes(np.zeros((4, 2)), 0.1, force=[1.5])


# ---------------------------------------------------------------------------------------------- gripper


def test_gripper_events_qpos_open_close_open():
    rng = np.random.default_rng(1)
    width = np.concatenate(
        [
            np.full(30, 0.08),
            np.linspace(0.08, 0.02, 6),
            np.full(40, 0.02),
            np.linspace(0.02, 0.08, 6),
            np.full(20, 0.08),
        ]
    )
    width = width + 1e-4 * rng.standard_normal(len(width))
    qpos = np.stack([width / 2, -width / 2], axis=1)
    ev = gripper_events(qpos)
    assert len(ev) == 2
    # the crossing of the middle (0.05) happens half way through each ramp
    assert 31 <= ev[0] <= 35 and 31 + 46 <= ev[1] <= 35 + 46
    np.testing.assert_array_equal(gripper_events(width), ev)
    np.testing.assert_array_equal(gripper_events(width[:, None]), ev)


def test_gripper_events_schmitt_trigger_matches_loop():
    rng = np.random.default_rng(2)
    for _ in range(50):
        g = np.cumsum(rng.standard_normal(60))
        thr, h = float(np.median(g)), float(rng.uniform(0, 1))
        state = g[0] >= thr
        expected = []
        for t in range(1, len(g)):
            new = True if g[t] > thr + h else False if g[t] < thr - h else state
            if new != state:
                expected.append(t)
            state = new
        assert gripper_events(g, thr, hysteresis=h).tolist() == expected


def test_gripper_events_chatter_suppressed_by_hysteresis():
    g = np.array([0.0, 1.0, 0.49, 0.51, 0.49, 0.51, 1.0, 0.0])
    assert gripper_events(g, 0.5, hysteresis=0.0).tolist() == [1, 2, 3, 4, 5, 7]
    assert gripper_events(g, 0.5, hysteresis=0.1).tolist() == [1, 7]


@given(
    levels=st.lists(st.floats(0.0, 0.05), min_size=1, max_size=4),
    ramp=st.integers(2, 8),
    hold=st.integers(12, 40),
    drift=st.floats(0.0, 0.003),
)
@FAST
def test_gripper_events_each_grasp_found_whatever_its_closed_width(levels, ramp, hold, drift):
    # open (0.08), then grasps that close to different widths (what is held decides), each released again;
    # a slow drift while closed (an object slipping) stays below a fast move and is no event
    pieces, ramps = [np.full(hold, 0.08)], []
    for w in levels:
        for a, b in ((0.08, w), (w, 0.08)):
            ramps.append(sum(len(x) for x in pieces))
            pieces.append(np.linspace(a, b, ramp + 1)[1:])
            flat = np.full(hold, b)
            if b == w:
                flat = flat + drift * np.linspace(0, 1, hold)
            pieces.append(flat)
    g = np.concatenate(pieces)
    ev = gripper_events(g)
    assert len(ev) == 2 * len(levels)
    for e, r in zip(ev, ramps, strict=True):
        assert r <= e <= r + ramp  # inside its ramp


def test_gripper_events_a_slow_drift_is_no_event():
    closed = np.concatenate([np.full(20, 0.08), np.linspace(0.08, 0.03, 6), np.linspace(0.03, 0.044, 20)])
    g = np.concatenate([closed, np.full(20, 0.044)])
    assert len(gripper_events(g)) == 1


def test_gripper_events_find_every_grasp_and_release_of_the_recorded_experts():
    # the committed dataset: task 5 (one grasp of the book) and task 6 (the mug closes to 6 mm, the pudding
    # box to 47 mm: one threshold over the whole trajectory used to miss the second grasp)
    from mapvla.data.lerobot import open_dataset

    ds = open_dataset(Path(__file__).resolve().parents[1] / "artifacts" / "data" / "libero10-t5t6")
    seen = {5: 0, 6: 0}
    for m in ds.iter_meta():
        ep = ds.episode(m.episode_index, images=False)
        cmd = np.flatnonzero(np.diff(np.sign(ep.actions[:, 6])) != 0) + 1
        ev = gripper_events(ep.states[:, 6:8])
        # every event follows its own command within 12 frames (in order), and only a command in the last
        # few frames of an episode (the fingers barely move before it ends) may go without an event
        assert len(ev) <= len(cmd), (m.episode_index, ev, cmd)
        lag = ev - cmd[: len(ev)]
        assert np.all((lag >= 0) & (lag <= 12)), (m.episode_index, ev, cmd)
        assert np.all(cmd[len(ev) :] + 6 >= len(ep.actions)), (m.episode_index, ev, cmd)
        seen[m.task_id] += len(ev)
    assert seen[5] >= 40 and seen[6] >= 40 * 3


def test_gripper_events_no_switch():
    assert gripper_events(np.full(50, 0.04)).size == 0
    assert gripper_events(np.full(50, 0.04) + 1e-4 * np.sin(np.arange(50))).size == 0  # below min_range
    assert gripper_events(np.array([0.03])).size == 0


@pytest.mark.parametrize(
    ("g", "match"),
    [
        (np.zeros((5, 3)), "shape"),
        (np.zeros((5, 2, 2)), "shape"),
        (np.zeros(0), "empty"),
        (np.array([0.0, np.nan]), "non-finite"),
    ],
)
def test_gripper_events_bad_input(g, match):
    with pytest.raises(ValueError, match=match):
        gripper_events(g)


# ---------------------------------------------------------------------------------------------- stages


def keypose_sets(max_n=60):
    return st.integers(1, max_n).flatmap(
        lambda n: st.tuples(st.just(n), st.sets(st.integers(0, n - 1), min_size=1).map(sorted))
    )


@FAST
@given(keypose_sets())
def test_stage_labels_properties(case):
    n, kp = case
    lab = stage_labels(n, kp)
    assert lab.shape == (n,) and lab.dtype == np.int64
    assert np.all(np.diff(lab) >= 0)
    assert lab[0] == 0 and lab[-1] == len(kp) - 1
    assert set(lab.tolist()) == set(range(len(kp)))
    for m, k in enumerate(kp):  # stage m holds key pose m and no other
        assert lab[k] == m
    # brute force with exact midpoints: frame t is in stage m when t >= (k[m-1] + k[m]) / 2
    for t in range(n):
        mids = [Fraction(a + b, 2) for a, b in zip(kp[:-1], kp[1:], strict=True)]
        assert lab[t] == sum(t >= mid for mid in mids)


def test_stage_labels_midpoint_rounding():
    assert stage_labels(5, [0, 4]).tolist() == [0, 0, 1, 1, 1]  # midpoint 2 on a frame: later stage
    assert stage_labels(4, [0, 3]).tolist() == [0, 0, 1, 1]  # midpoint 1.5: the gap is split evenly
    assert stage_labels(3, [0, 1, 2]).tolist() == [0, 1, 2]
    assert stage_labels(6, [2]).tolist() == [0] * 6
    assert stage_labels(1, [0]).tolist() == [0]


@pytest.mark.parametrize(
    ("n", "kp", "match"),
    [
        (5, [], "no key poses"),
        (5, [0, 5], "0..4"),
        (5, [-1, 2], "0..4"),
        (5, [2, 1], "increasing"),
        (5, [1, 1], "increasing"),
        (0, [0], "n_steps"),
        (5, [0.5], "integers"),
        (5, [[0, 1]], "1-D"),
    ],
)
def test_stage_labels_bad_input(n, kp, match):
    with pytest.raises(ValueError, match=match):
        stage_labels(n, kp)


# ---------------------------------------------------------------------------------------------- features


def test_state_features():
    s = np.arange(16.0).reshape(2, 8)
    f = StateFeatures.from_groups(position=2.0, gripper=0.5)
    assert f.columns == (0, 1, 2, 6, 7)
    np.testing.assert_array_equal(f.apply(s), s[:, [0, 1, 2, 6, 7]] * [2, 2, 2, 0.5, 0.5])
    np.testing.assert_array_equal(ALL_COLUMNS.apply(s), s)
    assert StateFeatures.from_dict(f.to_dict()) == f
    assert StateFeatures.from_dict(ALL_COLUMNS.to_dict()) == ALL_COLUMNS
    with pytest.raises(ValueError, match="column 7 but the states have only 3"):
        f.apply(np.zeros((2, 3)))
    for bad in [
        dict(columns=()),
        dict(columns=(1, 1)),
        dict(columns=(-1,)),
        dict(columns=(0,), scales=(0.0,)),
        dict(columns=(0, 1), scales=(1.0,)),
        dict(scales=(1.0,)),
    ]:
        with pytest.raises(ValueError, match="StateFeatures"):
            StateFeatures(**bad)
    with pytest.raises(ValueError, match="every group"):
        StateFeatures.from_groups(position=0.0)


# ---------------------------------------------------------------------------------------------- pipeline


def pick_place_demos(n_demos=6, seed=0):
    """Approach, descend, close, lift, carry, descend, open: waypoints jittered, speeds varied."""
    rng = np.random.default_rng(seed)
    demos, truth = [], []
    for _ in range(n_demos):
        base = np.array(
            [
                [0.0, 0.0, 0.3],
                [0.2, 0.1, 0.3],
                [0.2, 0.1, 0.05],
                [0.2, 0.1, 0.05],
                [0.2, 0.1, 0.3],
                [-0.1, 0.3, 0.3],
                [-0.1, 0.3, 0.1],
                [-0.1, 0.3, 0.1],
            ]
        )
        wp = base + rng.normal(0, 0.01, base.shape)
        steps = [int(rng.integers(15, 25)) for _ in range(len(wp) - 1)]
        grip = [1, 1, 0, 0, 0, 0, 1]  # closes at the third segment, opens at the last
        demos.append(piecewise_demo(rng, wp, steps, noise=0.001, grip=grip))
        sub = np.concatenate([np.full(sum(steps[:4]), 0), np.full(sum(steps[4:]) + 1, 1)])
        truth.append(sub)
    return demos, truth


def test_segment_task_pick_place():
    demos, truth = pick_place_demos()
    seg = segment_task(demos, 0.02)
    assert seg.num_stages == len(seg.keyposes) >= 5
    assert len(seg.labels) == len(demos)
    np.testing.assert_array_equal(seg.labels[seg.reference], stage_labels(len(demos[seg.reference]), seg.keyposes))
    assert set(seg.forced.tolist()) <= set(seg.keyposes.tolist()) and len(seg.forced) == 2
    for lab, d in zip(seg.labels, demos, strict=True):
        assert lab.shape == (len(d),) and np.all(np.diff(lab) >= 0)
        assert lab[0] == 0 and lab[-1] == seg.num_stages - 1
    ag = stage_agreement(truth, seg.labels, reference=seg.reference)
    assert ag.accuracy > 0.9
    d = seg.to_dict()
    assert d["settings"]["force_gripper"] is True and d["num_stages"] == seg.num_stages


def test_segment_task_settings_and_overrides():
    demos, _ = pick_place_demos(4, seed=3)
    seg = segment_task(demos, 0.02, reference=2, force_gripper=False, band=40, rule="shortest")
    assert seg.reference == 2 and seg.settings.reference == 2 and seg.forced.size == 0
    short = segment_task(demos, 0.02, rule="shortest", force_gripper=False)
    assert short.reference == int(np.argmin([len(d) for d in demos]))
    grip = [d[:, 6] - d[:, 7] for d in demos]
    seg_g = segment_task(demos, 0.02, gripper=grip, reference=0)
    seg_s = segment_task(demos, 0.02, reference=0)
    np.testing.assert_array_equal(seg_g.keyposes, seg_s.keyposes)
    # single demonstration: its own reference, labels = its stages
    one = segment_task(demos[:1], 0.02)
    assert one.reference == 0
    np.testing.assert_array_equal(one.labels[0], stage_labels(len(demos[0]), one.keyposes))
    # a straight-line task gives two stages (no gripper events)
    line = [np.linspace(0, 1, n)[:, None] * np.ones((1, 8)) for n in (30, 40, 35)]
    seg_line = segment_task(line, 0.01, features=ALL_COLUMNS, force_gripper=False)
    assert seg_line.num_stages == 2
    # one-step demonstrations are allowed: the reference has one stage or its single frame is matched
    tiny = segment_task([demos[0], demos[0][:1]], 0.02, reference=0)
    assert tiny.labels[1].shape == (1,)
    one_step = segment_task([demos[0][:1]], 0.02)
    assert one_step.num_stages == 1 and one_step.labels[0].tolist() == [0]


def test_segment_task_bad_input():
    demos, _ = pick_place_demos(3)
    with pytest.raises(ValueError, match=r"demos_states\[1\]: has 7 state columns"):
        segment_task([demos[0], demos[1][:, :7]], 0.02)
    bad = demos[1].copy()
    bad[5, 2] = np.nan
    with pytest.raises(ValueError, match=r"demos_states\[1\].*step 5"):
        segment_task([demos[0], bad], 0.02)
    with pytest.raises(ValueError, match=r"demos_states\[0\]: empty"):
        segment_task([np.zeros((0, 8))], 0.02)
    with pytest.raises(ValueError, match="no demonstrations"):
        segment_task([], 0.02)
    with pytest.raises(ValueError, match="epsilon"):
        segment_task(demos, 0.0)
    with pytest.raises(ValueError, match="force_gripper needs the gripper"):
        segment_task([d[:, :3] for d in demos], 0.02, features=ALL_COLUMNS)
    with pytest.raises(ValueError, match="rule"):
        segment_task(demos, 0.02, rule="best")
    with pytest.raises(ValueError, match="reference 5"):
        segment_task(demos, 0.02, reference=5)
    with pytest.raises(ValueError, match="gripper has 1 entries"):
        segment_task(demos, 0.02, gripper=[demos[0][:, 6]])


# ---------------------------------------------------------------------------------------------- agreement


def ari_reference(a, b) -> float:
    """Adjusted Rand index by counting pairs (Hubert and Arabie)."""
    n = len(a)
    pairs = list(combinations(range(n), 2))
    same_a = [a[i] == a[j] for i, j in pairs]
    same_b = [b[i] == b[j] for i, j in pairs]
    both = sum(x and y for x, y in zip(same_a, same_b, strict=True))
    sa, sb, total = sum(same_a), sum(same_b), len(pairs)
    expected = sa * sb / total if total else 0.0
    mx = (sa + sb) / 2
    return 1.0 if mx == expected else (both - expected) / (mx - expected)


@FAST
@given(st.lists(st.tuples(st.integers(0, 3), st.integers(0, 3)), min_size=1, max_size=30))
def test_adjusted_rand_index_matches_pair_counting(pairs):
    a = np.array([p[0] for p in pairs])
    b = np.array([p[1] for p in pairs])
    assert adjusted_rand_index(a, b) == pytest.approx(ari_reference(a, b), abs=1e-9)


def test_stage_agreement_figures():
    true = [np.array([0, 0, 0, 1, 1, 1]), np.array([0, 0, 1, 1, 1, 1])]
    ag = stage_agreement(true, true)
    assert ag.accuracy == 1.0 and ag.ari == pytest.approx(1.0) and ag.boundary_error == 0.0
    # a finer segmentation maps back perfectly (accuracy 1) but its ARI is below 1
    fine = [np.array([0, 1, 1, 2, 3, 3]), np.array([0, 1, 2, 2, 3, 3])]
    ag = stage_agreement(true, fine)
    assert ag.accuracy == 1.0 and ag.ari < 1.0 and ag.mapping == {0: 0, 1: 0, 2: 1, 3: 1}
    # one boundary off by one frame in the second demonstration
    off = [np.array([0, 0, 0, 1, 1, 1]), np.array([0, 0, 0, 1, 1, 1])]
    ag = stage_agreement(true, off)
    assert ag.accuracy == pytest.approx(11 / 12) and ag.boundary_error == pytest.approx(0.5)
    assert ag.per_demo_accuracy == [1.0, pytest.approx(5 / 6)]
    # mapping through the reference only
    ag = stage_agreement(true, off, reference=0)
    assert ag.mapping == {0: 0, 1: 1}
    # a single array is one demonstration; a constant labelling has no mapped transitions
    ag = stage_agreement(true[0], np.zeros(6, dtype=int))
    assert ag.accuracy == 0.5 and ag.boundary_error == 3.0
    with pytest.raises(ValueError, match="demonstration 0 has 6 annotations but 5"):
        stage_agreement(true[:1], [np.zeros(5, dtype=int)])
    with pytest.raises(ValueError, match="2 annotated demonstrations but 1"):
        stage_agreement(true, true[:1])


def test_evaluate_segmentation_settings_rows():
    demos, truth = pick_place_demos(4, seed=5)
    rows = evaluate_segmentation_settings(demos, truth, [0.01, 0.03], rule="shortest")
    assert [(r["epsilon"], r["force_gripper"]) for r in rows] == [
        (0.01, False),
        (0.01, True),
        (0.03, False),
        (0.03, True),
    ]
    for r in rows:
        assert 0 <= r["accuracy"] <= 1 and r["num_stages"] >= 2 and len(r["per_demo_accuracy"]) == 4
    with pytest.raises(ValueError, match="3 annotated demonstrations for 4"):
        evaluate_segmentation_settings(demos, truth[:3], [0.01])
