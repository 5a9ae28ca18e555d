"""The memory-augmented wrapper on a real (tiny) policy and library."""

import math

import numpy as np
import pytest
import torch

from conftest import synthetic_episodes
from mapvla.envs.base import Observation
from mapvla.offline.build import MemoryConfig, build_memory
from mapvla.offline.tuning import TuneConfig
from mapvla.online.augmented import AugmentConfig, MemoryAugmentedPolicy
from mapvla.online.ensemble import ensemble


@pytest.fixture(scope="module")
def setup(trained_tiny, tmp_path_factory):
    eps = synthetic_episodes(n_episodes=6)
    cfg = MemoryConfig(epsilon=0.05, window=4, tune=TuneConfig(steps=30, batch_size=8, lr=3e-2, warmup_steps=2))
    lib = build_memory(trained_tiny.policy, eps, tmp_path_factory.mktemp("lib"), cfg, progress=False)
    return trained_tiny.policy, lib, eps


def obs_of(ep, t):
    return Observation(state=ep.states[t], instruction=ep.instruction, images={c: v[t] for c, v in ep.images.items()})


@pytest.mark.parametrize("mode", ["base", "universal", "task", "stage", "mapvla"])
def test_every_mode_runs(setup, mode):
    policy, lib, eps = setup
    agent = MemoryAugmentedPolicy(policy, lib, AugmentConfig(mode=mode))
    ep = eps[0]
    agent.reset(lib.tasks[0].key, seed=3)
    for t in range(0, len(ep), 4):
        for s in range(max(0, t - 3), t):
            agent.observe(ep.states[s])
        chunk = agent.act(obs_of(ep, t))
        assert chunk.shape == (policy.action_horizon, 7) and np.all(np.isfinite(chunk))
    if mode in ("stage", "mapvla"):
        assert "stage" in agent.last_info and agent.last_info["retrieval_ms"] >= 0
    if mode == "mapvla":
        # alpha is the paper's softmax of the two logged distances (temperature 1), recomputed here
        info = agent.last_info
        d = info["d_base"] - info["d_mem"]
        expected = 1.0 / (1.0 + math.exp(-d)) if d >= 0 else math.exp(d) / (1.0 + math.exp(d))
        assert info["alpha"] == pytest.approx(expected, rel=1e-6, abs=1e-12)
        assert 0.0 <= info["d_mem_gripper"] <= info["d_mem"] + 1e-9


def test_mapvla_is_the_blend_of_stage_and_base_under_the_same_noise(setup):
    policy, lib, eps = setup
    ep = eps[1]
    key = lib.tasks[lib.task_position(ep.instruction)].key
    out = {}
    for mode in ("base", "stage", "mapvla"):
        agent = MemoryAugmentedPolicy(policy, lib, AugmentConfig(mode=mode))
        agent.reset(key, seed=11)
        for t in range(6):
            agent.observe(ep.states[t])
        out[mode] = (agent.act(obs_of(ep, 6)), dict(agent.last_info))
    ref_agent = MemoryAugmentedPolicy(policy, lib, AugmentConfig(mode="stage"))
    ref_agent.reset(key, seed=11)
    for t in range(6):
        ref_agent.observe(ep.states[t])
    ref_agent.act(obs_of(ep, 6))
    r = ref_agent.retriever()
    info = out["mapvla"][1]
    a_ref = r.reference_actions(info["demo"], info["index"], policy.action_horizon)
    expect, alpha = ensemble(out["stage"][0], out["base"][0], a_ref)
    np.testing.assert_allclose(out["mapvla"][0], expect, atol=1e-5)
    assert alpha == pytest.approx(info["alpha"], abs=1e-6)


def test_zero_prompts_give_alpha_one_half(setup):
    policy, lib, eps = setup
    import copy

    lib0 = copy.deepcopy(lib)
    lib0.prompts = {g: torch.zeros_like(p) for g, p in lib.prompts.items()}
    agent = MemoryAugmentedPolicy(policy, lib0, AugmentConfig(mode="mapvla"))
    agent.reset(lib0.tasks[0].key, seed=0)
    base = MemoryAugmentedPolicy(policy, None, AugmentConfig(mode="base"))
    base.reset(None, seed=0)
    o = obs_of(eps[0], 0)
    np.testing.assert_allclose(agent.act(o), base.act(o), atol=1e-5)
    assert agent.last_info["alpha"] == pytest.approx(0.5, abs=1e-6)


def test_stage_moves_at_most_one_per_query_and_reset_clears(setup):
    policy, lib, eps = setup
    agent = MemoryAugmentedPolicy(policy, lib, AugmentConfig(mode="stage"))
    ep = eps[0]
    agent.reset(lib.tasks[0].key)
    assert agent.stage == 0
    prev = 0
    for t in range(len(ep)):
        agent.act(obs_of(ep, t))
        assert abs(agent.stage - prev) <= 1
        prev = agent.stage
    assert agent.stage == lib.tasks[0].num_stages - 1  # replaying a demo ends in the last stage
    agent.reset(lib.tasks[0].key)
    assert agent.stage == 0 and agent.history == []


def test_mode_errors(setup):
    policy, lib, _ = setup
    with pytest.raises(ValueError, match="needs a memory library"):
        MemoryAugmentedPolicy(policy, None, AugmentConfig(mode="stage"))
    with pytest.raises(ValueError, match="unknown mode"):
        AugmentConfig(mode="oracle")
    agent = MemoryAugmentedPolicy(policy, lib, AugmentConfig(mode="task"))
    with pytest.raises(ValueError, match="needs the task"):
        agent.reset(None)


@pytest.mark.parametrize("mode", ["universal", "task", "stage", "mapvla"])
def test_prompt_of_the_reset_task_is_used_when_task_ids_do_not_start_at_zero(trained_tiny, tmp_path, mode):
    """Regression: the wrapper once looked the prompt up by the task's position in the library, which a task
    with benchmark id equal to that position shadowed (a library of tasks 5 and 6 failed on task 0)."""
    import dataclasses

    policy = trained_tiny.policy
    eps = [dataclasses.replace(e, task_id=e.task_id + 5) for e in synthetic_episodes(n_episodes=6)]
    cfg = MemoryConfig(epsilon=0.05, window=4, tune=TuneConfig(steps=5, batch_size=8, warmup_steps=1))
    lib = build_memory(policy, eps, tmp_path / "lib", cfg, progress=False)
    assert [t.task_id for t in lib.tasks] == [5, 6]
    for g in lib.prompts:  # make every prompt distinct and large, so using the wrong one changes the chunk
        lib.prompts[g] = torch.randn_like(lib.prompts[g]) * 3.0
    ep = next(e for e in eps if e.task_id == 6)
    agent = MemoryAugmentedPolicy(policy, lib, AugmentConfig(mode=mode))
    agent.reset(6, seed=1)
    chunk = agent.act(obs_of(ep, 0))
    by_key = MemoryAugmentedPolicy(policy, lib, AugmentConfig(mode=mode))
    by_key.reset(lib.tasks[1].key, seed=1)
    np.testing.assert_array_equal(chunk, by_key.act(obs_of(ep, 0)))
    other = MemoryAugmentedPolicy(policy, lib, AugmentConfig(mode=mode))
    other.reset(5, seed=1)
    if mode != "universal":
        assert not np.array_equal(chunk, other.act(obs_of(ep, 0)))


def test_action_std_option_weights_each_dimension_and_logs_per_dimension_distances(setup):
    from mapvla.online.augmented import task_action_std

    policy, lib, eps = setup
    ep = eps[2]
    key = lib.tasks[lib.task_position(ep.instruction)].key
    infos = {}
    for norm in ("none", "action_std"):
        agent = MemoryAugmentedPolicy(policy, lib, AugmentConfig(mode="mapvla", normalize=norm))
        agent.reset(key, seed=4)
        for t in range(5):
            agent.observe(ep.states[t])
        agent.act(obs_of(ep, 5))
        infos[norm] = dict(agent.last_info)
    plain, scaled = infos["none"], infos["action_std"]
    dm, db = np.asarray(scaled["d_mem_dims"]), np.asarray(scaled["d_base_dims"])
    assert dm.shape == (7,) and dm.sum() == pytest.approx(scaled["d_mem"]) and db[-1] == scaled["d_base_gripper"]
    # same noise, so the same chunks and distances; only the weighting of the dimensions differs
    np.testing.assert_allclose(plain["d_mem_dims"], scaled["d_mem_dims"])
    w = 1.0 / task_action_std(lib.tasks[lib.task_position(key)].actions) ** 2
    x = float(((db - dm) * w).sum())
    assert scaled["alpha"] == pytest.approx(1.0 / (1.0 + math.exp(-x)), rel=1e-6, abs=1e-12)
    with pytest.raises(ValueError, match="normalize"):
        AugmentConfig(normalize="zscore")


def test_task_action_std_floors_constant_columns():
    from mapvla.online.augmented import task_action_std

    a = [np.array([[0.0, 1.0], [2.0, 1.0]]), np.array([[4.0, 1.0]])]
    np.testing.assert_allclose(task_action_std(a), [np.std([0.0, 2.0, 4.0]), 1e-3])


def test_random_prompt_keeps_every_token_norm_and_nothing_else():
    from mapvla.online.augmented import random_prompt_like

    v = torch.randn(6, 16)
    v[2] = 0.0  # a token the tuning left at zero
    r = random_prompt_like(v, seed=5)
    torch.testing.assert_close(r.norm(dim=-1), v.norm(dim=-1))
    assert torch.equal(r[2], torch.zeros(16))
    torch.testing.assert_close(random_prompt_like(v, seed=5), r)  # fixed by its seed
    assert not torch.allclose(random_prompt_like(v, seed=6), r)
    cos = torch.nn.functional.cosine_similarity(r[[0, 1, 3, 4, 5]], v[[0, 1, 3, 4, 5]], dim=-1)
    assert cos.abs().max() < 0.9  # another direction (16-D Gaussian: |cos| < 0.9 with near certainty)


@pytest.mark.parametrize("mode", ["stage", "mapvla"])
def test_random_prompt_control_replaces_the_library_prompt(setup, mode):
    """The control runs the same pipeline with a same-norm random prompt: a different chunk than the library's
    prompt gives, and the same control prompt in every episode."""
    policy, lib, eps = setup
    ep = eps[0]
    key = lib.tasks[lib.task_position(ep.instruction)].key
    out = {}
    for prompts in ("library", "random", "random"):
        agent = MemoryAugmentedPolicy(policy, lib, AugmentConfig(mode=mode, prompts=prompts))
        agent.reset(key, seed=2)
        for t in range(6):
            agent.observe(ep.states[t])
        out.setdefault(prompts, []).append(agent.act(obs_of(ep, 6)))
        stage = agent.stage
    assert np.abs(out["library"][0] - out["random"][0]).max() > 1e-4
    np.testing.assert_array_equal(out["random"][0], out["random"][1])
    a = MemoryAugmentedPolicy(policy, lib, AugmentConfig(mode=mode, prompts="random"))
    a.reset(key, seed=0)
    lib_v = lib.prompt("stage", key, stage)
    torch.testing.assert_close(a._prompt("stage", stage).norm(dim=-1), lib_v.norm(dim=-1))
    with pytest.raises(ValueError, match="unknown prompts 'shuffled'"):
        AugmentConfig(prompts="shuffled")


def test_independent_noise_keeps_the_base_pass_and_draws_the_prompted_one_apart(setup):
    """noise="independent": the base pass still gets the base mode's noise query after query (the pairing with
    the base arm holds), the prompted pass its own draw, so the prompted chunk differs from the shared-noise one."""
    policy, lib, eps = setup
    ep = eps[1]
    key = lib.tasks[lib.task_position(ep.instruction)].key
    queries = range(0, 12, 4)

    def run(cfg):
        agent = MemoryAugmentedPolicy(policy, lib, cfg)
        agent.reset(key, seed=5)
        out = []
        for t in queries:
            chunk = agent.act(obs_of(ep, t))
            out.append(dict(agent.last_chunks, chunk=chunk))
        return out

    base = run(AugmentConfig(mode="base"))
    shared = run(AugmentConfig(mode="mapvla"))
    independent = run(AugmentConfig(mode="mapvla", noise="independent"))
    for q in range(len(queries)):
        np.testing.assert_allclose(shared[q]["base"], base[q]["chunk"], atol=1e-5)
        np.testing.assert_allclose(independent[q]["base"], base[q]["chunk"], atol=1e-5)
        assert not np.allclose(independent[q]["prompted"], shared[q]["prompted"], atol=1e-4)
    with pytest.raises(ValueError, match="unknown noise"):
        AugmentConfig(noise="fresh")


def test_zero_prompts_control_is_the_base_policy_in_every_pass(setup):
    """prompts="zero": the stage mode's chunk is the base's (same noise); with independent noise the full
    method's prompted pass is the base policy under the second draw (nothing learnt is left in it)."""
    policy, lib, eps = setup
    ep = eps[0]
    key = lib.tasks[lib.task_position(ep.instruction)].key
    outs = {}
    for name, cfg in {
        "base": AugmentConfig(mode="base"),
        "stage0": AugmentConfig(mode="stage", prompts="zero"),
        "ind0": AugmentConfig(mode="mapvla", prompts="zero", noise="independent"),
        "ind": AugmentConfig(mode="mapvla", noise="independent"),
    }.items():
        agent = MemoryAugmentedPolicy(policy, lib, cfg)
        agent.reset(key, seed=9)
        outs[name] = (agent.act(obs_of(ep, 4)), dict(agent.last_chunks))
    np.testing.assert_allclose(outs["stage0"][0], outs["base"][0], atol=1e-5)
    np.testing.assert_allclose(outs["ind0"][1]["base"], outs["base"][0], atol=1e-5)
    # the same second draw with and without the prompt: the prompt is all that differs
    assert not np.allclose(outs["ind0"][1]["prompted"], outs["ind"][1]["prompted"], atol=1e-4)
    assert not np.allclose(outs["ind0"][1]["prompted"], outs["base"][0], atol=1e-4)


def test_noise_scale_multiplies_every_pass_initial_noise(setup):
    """noise_scale s: the chunk is the policy sampled from s times the unscaled draw (the draws are unchanged, so
    a scaled arm stays paired); s = 0 makes every pass independent of the episode seed; a bad s is refused."""
    policy, lib, eps = setup
    ep = eps[1]
    key = lib.tasks[lib.task_position(ep.instruction)].key
    obs = obs_of(ep, 4)

    def act(cfg, seed):
        agent = MemoryAugmentedPolicy(policy, lib, cfg)
        agent.reset(key, seed=seed)
        return agent.act(obs), dict(agent.last_chunks)

    inp = policy.prepare([obs])
    draw = torch.randn((1, policy.action_horizon, policy.action_dim), generator=torch.Generator().manual_seed(3))
    want = policy.sample_actions(policy.embed_prefix(inp), inp, 0.5 * draw)[0].cpu().numpy()
    np.testing.assert_allclose(act(AugmentConfig(mode="base", noise_scale=0.5), 3)[0], want, atol=1e-5)
    assert not np.allclose(act(AugmentConfig(mode="base"), 3)[0], want, atol=1e-4)
    for cfg in (
        AugmentConfig(mode="stage", noise_scale=0.0),
        AugmentConfig(mode="mapvla", noise="independent", noise_scale=0.0),
    ):
        a, b = act(cfg, 1), act(cfg, 2)
        np.testing.assert_allclose(a[0], b[0], atol=1e-6)
    # independent noise at s = 0: the two passes differ only by the prompt, as shared noise at s = 0
    ind = act(AugmentConfig(mode="mapvla", noise="independent", noise_scale=0.0), 4)[1]
    sh = act(AugmentConfig(mode="mapvla", noise_scale=0.0), 4)[1]
    np.testing.assert_allclose(ind["prompted"], sh["prompted"], atol=1e-6)
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="noise_scale must be finite and >= 0"):
            AugmentConfig(noise_scale=bad)


def test_first_pass_prompted_makes_both_passes_stage_prompted_samples(setup):
    """first_pass="prompted": the first pass is the stage-prompted sample under the base noise (the stage mode's
    chunk), the second the prompted sample under the second draw; with noise="shared" both passes coincide."""
    policy, lib, eps = setup
    ep = eps[1]
    key = lib.tasks[lib.task_position(ep.instruction)].key

    def act(cfg):
        agent = MemoryAugmentedPolicy(policy, lib, cfg)
        agent.reset(key, seed=6)
        for t in range(4):
            agent.observe(ep.states[t])
        return agent.act(obs_of(ep, 4)), dict(agent.last_chunks)

    stage = act(AugmentConfig(mode="stage"))[0]
    both = act(AugmentConfig(mode="mapvla", noise="independent", first_pass="prompted"))[1]
    ind = act(AugmentConfig(mode="mapvla", noise="independent"))[1]
    np.testing.assert_allclose(both["base"], stage, atol=1e-5)
    np.testing.assert_allclose(both["prompted"], ind["prompted"], atol=1e-5)
    assert not np.allclose(both["base"], ind["base"], atol=1e-4)
    shared = act(AugmentConfig(mode="mapvla", first_pass="prompted"))
    np.testing.assert_allclose(shared[1]["base"], shared[1]["prompted"], atol=1e-5)
    np.testing.assert_allclose(shared[0], stage, atol=1e-5)
    with pytest.raises(ValueError, match="unknown first_pass 'memory'"):
        AugmentConfig(first_pass="memory")
    with pytest.raises(ValueError, match="first_pass 'prompted' concerns mapvla mode"):
        AugmentConfig(mode="stage", first_pass="prompted")
