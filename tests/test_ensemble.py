"""Tests of mapvla.online.ensemble: the weighting against its direct formula, stability for huge distances,
batches, temperature and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from mapvla.online.ensemble import chunk_sq_distance, ensemble, stable_sigmoid

FAST = settings(max_examples=80, deadline=None)


def chunks(shape, lo=-2.0, hi=2.0):
    return hnp.arrays(np.float64, shape, elements=st.floats(lo, hi, width=32))


@st.composite
def triples(draw, lo=-2.0, hi=2.0):
    h = draw(st.integers(1, 5))
    a = draw(st.integers(1, 7))
    return tuple(draw(chunks((h, a), lo, hi)) for _ in range(3))


@FAST
@given(triples(), st.floats(0.1, 10.0))
def test_matches_direct_formula(t, temperature):
    a_mem, a_base, a_ref = t
    d_mem = float(((a_mem - a_ref) ** 2).sum())
    d_base = float(((a_base - a_ref) ** 2).sum())
    # e_mem / (e_mem + e_base) with e = exp(-d / T), written as 1 / (1 + e_base / e_mem) so that the reference
    # itself does not divide 0 by 0 when both exponentials underflow
    x = (d_mem - d_base) / temperature
    expected = 0.0 if x > 700 else 1.0 / (1.0 + math.exp(x))
    action, alpha = ensemble(a_mem, a_base, a_ref, temperature)
    assert isinstance(alpha, float)
    assert alpha == pytest.approx(expected, rel=1e-9, abs=1e-12)
    np.testing.assert_allclose(action, alpha * a_mem + (1 - alpha) * a_base, rtol=1e-12, atol=1e-12)
    assert chunk_sq_distance(a_mem, a_ref) == pytest.approx(d_mem)


@FAST
@given(triples(-1e6, 1e6))
def test_large_values_stay_finite(t):
    a_mem, a_base, a_ref = t
    action, alpha = ensemble(a_mem, a_base, a_ref)
    assert np.all(np.isfinite(action))
    d_mem, d_base = chunk_sq_distance(a_mem, a_ref), chunk_sq_distance(a_base, a_ref)
    # the softmax of the two distances written out with Python floats, each branch overflow-free
    x = float(d_base - d_mem)
    expected = 1.0 / (1.0 + math.exp(-x)) if x >= 0 else math.exp(x) / (1.0 + math.exp(x))
    assert alpha == pytest.approx(expected, rel=1e-9, abs=1e-300)
    if d_base - d_mem > 40:
        assert alpha == 1.0
    elif d_mem - d_base > 40:
        # the mirror of the case above: alpha = sigmoid(-x) is tiny but not exactly 0 (exp(-49) ~ 5e-22 is a
        # normal float), while 1 - alpha rounds to exactly 1
        assert 1.0 - alpha == 1.0 and alpha <= math.exp(-40)


def test_equal_distances_give_exactly_half():
    ref = np.zeros((4, 7))
    mem = np.full((4, 7), 3.0)
    base = -mem  # same distance, other side
    action, alpha = ensemble(mem, base, ref)
    assert alpha == 0.5
    np.testing.assert_array_equal(action, np.zeros((4, 7)))
    # equal and enormous distances: exp() of both underflows, the logistic form does not care
    assert ensemble(mem * 1e4, base * 1e4, ref)[1] == 0.5
    assert ensemble(mem * 1e200, base * 1e200, ref)[1] == 0.5  # the squares overflow float64


def test_huge_distances_saturate():
    ref = np.zeros((2, 3))
    near = np.full((2, 3), 1e3)
    far = np.full((2, 3), 2e3)
    action, alpha = ensemble(near, far, ref)
    assert alpha == 1.0
    np.testing.assert_array_equal(action, near)
    assert ensemble(far, near, ref)[1] == 0.0
    assert ensemble(np.full((2, 3), 1e200), np.full((2, 3), 2e200), ref)[1] == 1.0
    assert ensemble(np.full((2, 3), 3e200), np.full((2, 3), 2e200), ref)[1] == 0.0
    s = stable_sigmoid(np.array([-1e308, -800.0, 0.0, 800.0, 1e308]))
    np.testing.assert_array_equal(s, [0.0, 0.0, 0.5, 1.0, 1.0])


@FAST
@given(st.integers(1, 5), st.integers(1, 4), st.integers(1, 3), st.integers(0, 2**32 - 1))
def test_batch_equals_per_chunk(b, h, a, seed):
    rng = np.random.default_rng(seed)
    mem, base, ref = (rng.standard_normal((b, h, a)) for _ in range(3))
    action, alpha = ensemble(mem, base, ref, temperature=2.0)
    assert alpha.shape == (b,) and action.shape == (b, h, a)
    for k in range(b):
        act_k, al_k = ensemble(mem[k], base[k], ref[k], temperature=2.0)
        assert alpha[k] == al_k
        np.testing.assert_array_equal(action[k], act_k)
    # one reference chunk for the whole batch
    _, alpha1 = ensemble(mem, base, ref[0])
    np.testing.assert_array_equal(alpha1, [ensemble(mem[k], base[k], ref[0])[1] for k in range(b)])


def test_bad_input():
    x = np.zeros((4, 7))
    with pytest.raises(ValueError, match=r"a_mem has shape \(4, 7\) but a_base has shape \(4, 6\)"):
        ensemble(x, np.zeros((4, 6)), x)
    with pytest.raises(ValueError, match=r"a_ref has shape \(3, 7\), expected \(4, 7\)"):
        ensemble(x, x, np.zeros((3, 7)))
    with pytest.raises(ValueError, match=r"expected \(2, 4, 7\) or \(4, 7\)"):
        ensemble(np.zeros((2, 4, 7)), np.zeros((2, 4, 7)), np.zeros((3, 4, 7)))
    with pytest.raises(ValueError, match="shape"):
        ensemble(np.zeros(7), np.zeros(7), np.zeros(7))
    with pytest.raises(ValueError, match="empty"):
        ensemble(np.zeros((0, 7)), np.zeros((0, 7)), np.zeros((0, 7)))
    with pytest.raises(ValueError, match="a_base has a non-finite"):
        ensemble(x, np.full((4, 7), np.nan), x)
    for t in (0.0, -1.0, float("inf"), float("nan"), True, "1"):
        with pytest.raises(ValueError, match="temperature"):
            ensemble(x, x, x, temperature=t)


@FAST
@given(triples(), st.floats(0.1, 10.0), st.data())
def test_scale_matches_the_distance_of_scaled_chunks(t, temperature, data):
    a_mem, a_base, a_ref = t
    scale = data.draw(hnp.arrays(np.float64, (a_mem.shape[1],), elements=st.floats(0.05, 5.0)))
    d_mem = float((((a_mem - a_ref) / scale) ** 2).sum())
    d_base = float((((a_base - a_ref) / scale) ** 2).sum())
    x = (d_mem - d_base) / temperature
    expected = 0.0 if x > 700 else 1.0 / (1.0 + math.exp(x))
    action, alpha = ensemble(a_mem, a_base, a_ref, temperature, scale=scale)
    assert alpha == pytest.approx(expected, rel=1e-9, abs=1e-12)
    # the blend itself stays in action units
    np.testing.assert_allclose(action, alpha * a_mem + (1 - alpha) * a_base, rtol=1e-12, atol=1e-12)


@FAST
@given(triples(), st.floats(0.2, 3.0))
def test_a_uniform_scale_is_a_temperature(t, c):
    a_mem, a_base, a_ref = t
    _, by_scale = ensemble(a_mem, a_base, a_ref, scale=np.full(a_mem.shape[1], c))
    _, by_temperature = ensemble(a_mem, a_base, a_ref, temperature=c * c)
    assert by_scale == pytest.approx(by_temperature, rel=1e-9, abs=1e-12)


def test_scale_can_flip_the_choice():
    # the memory chunk is right on the arm and wrong on the gripper: plain distance prefers the base; weighting
    # the gripper down (its demonstrations' std is large) prefers the memory chunk
    ref = np.zeros((4, 2))
    mem = np.array([[0.0, 1.0]] * 4)
    base = np.array([[0.5, 0.0]] * 4)
    _, plain = ensemble(mem, base, ref)
    _, scaled = ensemble(mem, base, ref, scale=np.array([0.1, 2.0]))
    assert plain < 0.5 < scaled


@pytest.mark.parametrize("scale", [np.ones(3), np.array([1.0, 0.0]), np.array([1.0, np.nan]), np.array([-1.0, 1.0])])
def test_bad_scale_is_refused(scale):
    x = np.zeros((2, 2))
    with pytest.raises(ValueError, match="scale"):
        ensemble(x, x, x, scale=scale)
