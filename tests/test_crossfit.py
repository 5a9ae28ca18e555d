"""The cross-fitted estimate of per-prompt step selection, against a brute-force reference."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from mapvla.offline.tuning import crossfit_selection


def brute(history, rows, folds, num_prompts):
    """Per prompt and fold: the step with the lowest mean loss on that fold (the earliest on ties), its loss
    and the base's summed over the other fold's frames; NaN without frames in both folds."""
    loss, base, count = np.full(num_prompts, np.nan), np.full(num_prompts, np.nan), np.zeros(num_prompts, int)
    for p in range(num_prompts):
        f0, f1 = (rows == p) & (folds == 0), (rows == p) & (folds == 1)
        if not f0.any() or not f1.any():
            continue
        tot, tot_b, n = 0.0, 0.0, 0
        for pick, meas in ((f0, f1), (f1, f0)):
            means = [history[e, pick].mean() for e in range(len(history))]
            e_star = min(range(len(history)), key=lambda e: (means[e], e))
            tot += history[e_star, meas].sum()
            tot_b += history[0, meas].sum()
            n += int(meas.sum())
        loss[p], base[p], count[p] = tot / n, tot_b / n, n
    return loss, base, count


@settings(max_examples=200, deadline=None)
@given(
    st.integers(1, 5),  # evaluated steps (row 0 is the base)
    st.integers(1, 4),  # prompts
    st.lists(st.tuples(st.integers(0, 3), st.integers(0, 1), st.integers(0, 6)), min_size=1, max_size=30),
    st.integers(0, 2**31 - 1),
)
def test_matches_brute_force(steps, num_prompts, frames, seed):
    rows = np.array([r % num_prompts for r, _, _ in frames])
    folds = np.array([f for _, f, _ in frames])
    rng = np.random.default_rng(seed)
    # small integers make ties between steps common: the earliest step must win them
    history = rng.integers(0, 4, size=(steps + 1, len(frames))).astype(np.float64)
    got = crossfit_selection(history, rows, folds, num_prompts)
    want = brute(history, rows, folds, num_prompts)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w, equal_nan=True)


def test_unbiased_where_selecting_on_the_same_frames_is_not():
    """Prompts that do nothing (every step's losses are the base's plus noise): choosing each prompt's step by
    its lowest loss and reporting that loss shows a gain that is not there; the cross-fitted estimate does not."""
    rng = np.random.default_rng(0)
    prompts, per_fold, steps = 400, 6, 6
    rows = np.repeat(np.arange(prompts), 2 * per_fold)
    folds = np.tile(np.repeat([0, 1], per_fold), prompts)
    base = rng.gamma(4.0, 0.05, size=len(rows))
    history = np.stack([base] + [base + rng.normal(0, 0.05, len(rows)) for _ in range(steps)])
    loss, b, n = crossfit_selection(history, rows, folds, prompts)
    assert (n == 2 * per_fold).all()
    honest = loss.mean() / b.mean() - 1
    sums = np.stack([np.bincount(rows, weights=h, minlength=prompts) for h in history]) / (2 * per_fold)
    in_sample = sums.min(axis=0).mean() / sums[0].mean() - 1
    assert in_sample < -0.05  # the minimum of noisy estimates: a large spurious gain
    assert abs(honest) < 0.01 and honest > in_sample + 0.04


def test_a_real_gain_survives_the_cross_fit():
    rng = np.random.default_rng(1)
    rows, folds = np.repeat(np.arange(50), 8), np.tile([0, 0, 0, 0, 1, 1, 1, 1], 50)
    base = rng.gamma(4.0, 0.05, size=len(rows))
    better = base * 0.9 + rng.normal(0, 0.005, len(rows))  # step 1 is 10% better everywhere
    loss, b, _ = crossfit_selection(np.stack([base, better]), rows, folds, 50)
    assert loss.mean() / b.mean() - 1 < -0.08


def test_prompts_without_frames_in_both_folds_have_no_estimate():
    history = np.array([[1.0, 1.0, 1.0], [0.5, 0.5, 0.5]])
    loss, base, n = crossfit_selection(history, np.array([0, 0, 1]), np.array([0, 1, 0]), 3)
    assert loss[0] == 0.5 and base[0] == 1.0 and n[0] == 2
    assert np.isnan(loss[1]) and np.isnan(loss[2]) and n[1] == n[2] == 0


def brute_shared(history, rows, folds, num_prompts):
    """One step for every prompt per fold: the lowest mean loss over all that fold's frames (earliest on ties);
    each prompt measured on its frames of the other fold; NaN without frames in both folds."""
    loss, base, count = np.full(num_prompts, np.nan), np.full(num_prompts, np.nan), np.zeros(num_prompts, int)
    e_star = {}
    for f in (0, 1):
        pick = folds == f
        if not pick.any():
            e_star[f] = 0
            continue
        means = [history[e, pick].mean() for e in range(len(history))]
        e_star[f] = min(range(len(history)), key=lambda e: (means[e], e))
    for p in range(num_prompts):
        f0, f1 = (rows == p) & (folds == 0), (rows == p) & (folds == 1)
        if not f0.any() or not f1.any():
            continue
        tot = history[e_star[0], f1].sum() + history[e_star[1], f0].sum()
        n = int(f0.sum() + f1.sum())
        loss[p], base[p], count[p] = tot / n, history[0, f0 | f1].sum() / n, n
    return loss, base, count


@settings(max_examples=200, deadline=None)
@given(
    st.integers(1, 5),
    st.integers(1, 4),
    st.lists(st.tuples(st.integers(0, 3), st.integers(0, 1), st.integers(0, 6)), min_size=1, max_size=30),
    st.integers(0, 2**31 - 1),
)
def test_shared_step_matches_brute_force(steps, num_prompts, frames, seed):
    rows = np.array([r % num_prompts for r, _, _ in frames])
    folds = np.array([f for _, f, _ in frames])
    history = np.random.default_rng(seed).integers(0, 4, size=(steps + 1, len(frames))).astype(np.float64)
    got = crossfit_selection(history, rows, folds, num_prompts, shared=True)
    want = brute_shared(history, rows, folds, num_prompts)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w, equal_nan=True)


def test_one_shared_step_fits_far_less_noise_than_one_step_per_prompt():
    """Null prompts (every step is the base plus noise), a few frames each: the in-sample gain of choosing one
    step per prompt is large and spurious; one step chosen over all frames together barely moves."""
    rng = np.random.default_rng(0)
    prompts, frames_each, steps = 150, 38, 10
    rows = np.repeat(np.arange(prompts), frames_each)
    base = rng.gamma(4.0, 0.05, size=len(rows))
    history = np.stack([base] + [base + rng.normal(0, 0.05, len(rows)) for _ in range(steps)])
    sums = np.stack([np.bincount(rows, weights=h, minlength=prompts) for h in history]) / frames_each
    per_prompt = sums.min(axis=0).mean() / sums[0].mean() - 1
    shared = history.mean(axis=1).min() / history[0].mean() - 1
    assert per_prompt < -0.03 and shared > -0.005
