"""The open-loop score of the ensemble's choice: summaries against brute force, the replay on a real tiny policy."""

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import synthetic_episodes
from mapvla.experiments.chunk_choice import (
    SOURCES,
    chunk_choice_markdown,
    chunk_choice_on_demos,
    derived_errors,
    replay_choices,
    summarize_choices,
)
from mapvla.offline.build import MemoryConfig, build_memory
from mapvla.offline.tuning import TuneConfig
from mapvla.shared.errors import InputError


def _arrays(rng, n_eps, per_ep, n_tasks=2):
    n = n_eps * per_ep
    e_base = rng.uniform(0.1, 2.0, n)
    e_prompted = rng.uniform(0.1, 2.0, n)
    ep = np.repeat(np.arange(n_eps), per_ep)
    return {
        "episode": ep,
        "task": ep % n_tasks,
        "frame": np.tile(np.arange(per_ep) * 5, n_eps),
        "stage": np.zeros(n, int),
        "distance": rng.uniform(0, 1, n),
        "alpha": rng.uniform(0, 1, n),
        "e_base": e_base,
        "e_prompted": e_prompted,
        "e_blend": rng.uniform(0.1, 2.0, n),
        "e_oracle": np.minimum(e_base, e_prompted),
        "e_reference": rng.uniform(0.1, 2.0, n),
        "d_mem": rng.uniform(0, 1, n),
        "d_base": rng.uniform(0, 1, n),
        "d_mem_arm": rng.uniform(0, 1, n),
        "d_base_arm": rng.uniform(0, 1, n),
        "d_mem_cons": rng.uniform(0, 1, n),
        "d_base_cons": rng.uniform(0, 1, n),
        "e_consensus": rng.uniform(0.1, 2.0, n),
        "d_chunks": rng.uniform(0, 0.2, n),
        "task_keys": np.asarray([f"t{k}" for k in range(n_tasks)]),
    }


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), n_eps=st.integers(2, 6), per_ep=st.integers(1, 12), ties=st.booleans())
def test_summary_matches_brute_force(seed, n_eps, per_ep, ties):
    rng = np.random.default_rng(seed)
    a = _arrays(rng, n_eps, per_ep)
    if ties:  # some queries whose two chunks are equally far from the truth: no oracle choice to agree with
        a["e_prompted"][::3] = a["e_base"][::3]
        a["e_oracle"] = np.minimum(a["e_base"], a["e_prompted"])
    s = summarize_choices(a, resamples=50, bins=3)
    n = len(a["episode"])
    assert s["queries"] == n and s["episodes"] == list(range(n_eps))
    for src in SOURCES:
        assert s["error"][src]["mean"] == pytest.approx(sum(a[f"e_{src}"]) / n)
        assert s["error"][src]["rel_to_base"] == pytest.approx(sum(a[f"e_{src}"]) / sum(a["e_base"]) - 1)
    agree = total = better = 0
    agree_arm = agree_cons = 0
    for q in range(n):
        if a["e_prompted"][q] == a["e_base"][q]:
            continue
        total += 1
        oracle = a["e_prompted"][q] < a["e_base"][q]
        better += oracle
        agree += (a["alpha"][q] > 0.5) == oracle
        agree_arm += (a["d_mem_arm"][q] < a["d_base_arm"][q]) == oracle
        agree_cons += (a["d_mem_cons"][q] < a["d_base_cons"][q]) == oracle
    c = s["choice"]
    if total:
        assert c["agreement"] == pytest.approx(agree / total)
        assert c["agreement_arm_only"] == pytest.approx(agree_arm / total)
        assert c["agreement_consensus"] == pytest.approx(agree_cons / total)
        assert c["prompted_better"] == pytest.approx(better / total)
        lo, hi = c["agreement_ci95"]
        assert (math.isnan(lo) and math.isnan(hi)) or lo <= hi
    assert c["leans_prompted"] == pytest.approx(np.mean(a["alpha"] > 0.5))
    # the derived choices, query by query
    for q in range(n):
        hard = a["e_prompted"][q] if a["d_mem"][q] < a["d_base"][q] else a["e_base"][q]
        x = a["d_base_cons"][q] - a["d_mem_cons"][q]
        al = 1 / (1 + math.exp(-x))
        bc = al * a["e_prompted"][q] + (1 - al) * a["e_base"][q] - al * (1 - al) * a["d_chunks"][q]
        assert derived_errors(a)["hard"][q] == pytest.approx(hard)
        assert derived_errors(a)["blend_consensus"][q] == pytest.approx(bc)
    assert s["error"]["hard"]["mean"] == pytest.approx(np.mean(derived_errors(a)["hard"]))
    # the distance bins partition the queries; per-task counts too
    assert sum(r["queries"] for r in s["by_retrieval_distance"]) == n
    assert sum(v["queries"] for v in s["per_task"].values()) == n
    for k, v in s["per_task"].items():
        idx = a["task"] == int(k[1:])
        assert v["rel_prompted"] == pytest.approx(a["e_prompted"][idx].sum() / a["e_base"][idx].sum() - 1)


@pytest.fixture(scope="module")
def setup(trained_tiny, tmp_path_factory):
    eps = synthetic_episodes(n_episodes=6)
    cfg = MemoryConfig(epsilon=0.05, window=4, tune=TuneConfig(steps=30, batch_size=8, lr=3e-2, warmup_steps=2))
    lib = build_memory(trained_tiny.policy, eps, tmp_path_factory.mktemp("lib"), cfg, progress=False)
    heldout = synthetic_episodes(n_episodes=4, seed=1)  # other block positions: demonstrations the memory lacks
    return trained_tiny.policy, lib, eps, heldout


def test_replay_records_consistent_queries(setup):
    policy, lib, _, heldout = setup
    a = replay_choices(policy, lib, heldout, replan=4)
    h = policy.action_horizon
    # a query every 4 frames, those with h demonstrator actions after them
    per_ep = len([t for t in range(0, 24, 4) if t + h <= 24])
    assert len(a["frame"]) == per_ep * len(heldout)
    assert set(a["frame"]) == {t for t in range(0, 24, 4) if t + h <= 24}
    np.testing.assert_allclose(a["e_oracle"], np.minimum(a["e_base"], a["e_prompted"]))
    # the blend is a convex combination: its squared error is at most the worse chunk's
    assert np.all(a["e_blend"] <= np.maximum(a["e_base"], a["e_prompted"]) + 1e-9)
    # alpha is the paper's softmax of the recorded distances to the reference
    d = a["d_base"] - a["d_mem"]
    expected = [1 / (1 + math.exp(-x)) if x >= 0 else math.exp(x) / (1 + math.exp(x)) for x in d]
    np.testing.assert_allclose(a["alpha"], expected, rtol=1e-6, atol=1e-12)
    assert np.all(a["d_mem_arm"] <= a["d_mem"] + 1e-12)
    # the blend's error follows from the two chunks' errors and distance (what the derived choices rely on)
    blend = (
        a["alpha"] * a["e_prompted"] + (1 - a["alpha"]) * a["e_base"] - a["alpha"] * (1 - a["alpha"]) * a["d_chunks"]
    )
    np.testing.assert_allclose(a["e_blend"], blend, rtol=1e-4, atol=1e-7)
    # reproducible: the noise is seeded by the episode
    b = replay_choices(policy, lib, heldout, replan=4)
    for k in ("e_base", "e_prompted", "e_blend", "alpha", "distance"):
        np.testing.assert_array_equal(a[k], b[k])


def test_summary_and_markdown(setup):
    policy, lib, _, heldout = setup
    d = chunk_choice_on_demos(policy, lib, heldout, replan=4, resamples=100)
    assert d["replan"] == 4 and d["horizon"] == policy.action_horizon
    assert d["error"]["oracle"]["rel_to_base"] <= min(0.0, d["error"]["prompted"]["rel_to_base"]) + 1e-12
    md = chunk_choice_markdown(d)
    assert "oracle choice" in md and md.count("\n| ") >= len(SOURCES) + 2
    assert d["noise_scale"] == 1.0 and "scaled" not in md


def test_replay_at_noise_scale_zero_does_not_depend_on_the_episode_seed(setup):
    """noise_scale 0: every sample starts at the prior's mean, so a held-out episode replayed under another
    seed gives the same chunks, and the settings name the scale."""
    policy, lib, _, heldout = setup
    ep = heldout[0]
    other = dataclasses.replace(ep, episode_index=ep.episode_index + 100)
    a = replay_choices(policy, lib, [ep], replan=4, noise_scale=0.0)
    b = replay_choices(policy, lib, [other], replan=4, noise_scale=0.0)
    np.testing.assert_allclose(a["e_base"], b["e_base"], rtol=1e-6)
    one = replay_choices(policy, lib, [ep], replan=4)
    two = replay_choices(policy, lib, [other], replan=4)
    assert not np.allclose(one["e_base"], two["e_base"], rtol=1e-3)
    d = chunk_choice_on_demos(policy, lib, [ep], replan=4, resamples=50, noise_scale=0.0)
    assert d["noise_scale"] == 0.0 and "initial noise scaled by 0" in chunk_choice_markdown(d)


def test_refuses_the_librarys_own_demonstrations(setup):
    policy, lib, eps, heldout = setup
    with pytest.raises(InputError, match=r"episode 2 is demonstration \d+ of the library's task"):
        replay_choices(policy, lib, [heldout[0], eps[2]])
    no_images = synthetic_episodes(n_episodes=1, seed=3)[0]
    no_images.images = None
    with pytest.raises(InputError, match="needs its images"):
        replay_choices(policy, lib, [no_images])
    with pytest.raises(InputError, match="replan"):
        replay_choices(policy, lib, heldout, replan=0)


def test_consensus_of_one_demo_is_the_retrieved_reference(setup, monkeypatch):
    """With one demonstration in the consensus, it is the nearest of the per-demonstration winners: the
    reference the full method retrieves over all demonstrations at once."""
    import mapvla.experiments.chunk_choice as cc

    policy, lib, _, heldout = setup
    monkeypatch.setattr(cc, "CONSENSUS_DEMOS", 1)
    a = replay_choices(policy, lib, heldout, replan=4)
    np.testing.assert_allclose(a["e_consensus"], a["e_reference"], rtol=1e-12)
    np.testing.assert_allclose(a["d_mem_cons"], a["d_mem"], rtol=1e-9)
    monkeypatch.setattr(cc, "CONSENSUS_DEMOS", 3)
    b = replay_choices(policy, lib, heldout, replan=4)
    assert not np.allclose(b["e_consensus"], b["e_reference"])  # an average of three demos is another chunk
