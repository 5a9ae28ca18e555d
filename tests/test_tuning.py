"""Prompt tuning on a real (tiny, trained) policy: only prompts learn, the policy stays bit-identical."""

import copy
from dataclasses import replace

import numpy as np
import pytest
import torch

from mapvla.data.frames import FrameSet
from mapvla.offline.prompts import PromptLayout, SoftPromptBank
from mapvla.offline.tuning import PrefixCache, TuneConfig, freeze, stage_losses, tune_prompts
from mapvla.shared.errors import InputError


@pytest.fixture
def policy(trained_tiny):
    return copy.deepcopy(trained_tiny.policy)


def shifted_frames(frames: FrameSet, stage: int, shift: float) -> FrameSet:
    """The same frames with stage ``stage``'s actions changed: something the frozen policy cannot know."""
    acts = frames.actions.copy()
    acts[frames.stages == stage, 0] += shift
    return FrameSet(
        images=frames.images,
        states=frames.states,
        actions=acts,
        episode=frames.episode,
        frame=frames.frame,
        task=frames.task,
        instructions=frames.instructions,
        stages=frames.stages,
    )


def test_layout_indices():
    lay = PromptLayout("stage", (3, 2))
    assert lay.num_prompts == 5
    assert lay.index([0, 0, 1, 1], [0, 2, 0, 1]).tolist() == [0, 2, 3, 4]
    assert PromptLayout("task", (3, 2)).index([1, 0], [2, 0]).tolist() == [1, 0]
    assert PromptLayout("universal", (3, 2)).index([1, 0], [1, 0]).tolist() == [0, 0]
    with pytest.raises(IndexError):
        lay.index(0, 3)
    with pytest.raises(ValueError, match="granularity"):
        PromptLayout("episode", (1,))


def test_only_prompts_receive_gradients(policy, tiny_frames):
    freeze(policy)
    bank = SoftPromptBank(2, policy.prefix_shape)
    b = tiny_frames.batch(np.arange(8), policy.action_horizon)
    inp = policy.prepare_arrays(b["images"], b["states"], b["instructions"])
    prefix = policy.embed_prefix(inp).add(bank(torch.tensor([0, 1] * 4)))
    noise = torch.randn(b["actions"].shape)
    loss = policy.flow_matching_loss(prefix, inp, b["actions"], noise, policy.sample_time(8)).mean()
    loss.backward()
    assert bank.prompts.grad is not None and bank.prompts.grad.abs().sum() > 0
    assert all(p.grad is None and not p.requires_grad for p in policy.parameters())


def test_tuning_leaves_policy_bit_identical_and_lowers_stage_loss(policy, tiny_frames):
    frames = shifted_frames(tiny_frames, stage=1, shift=0.8)
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    lay = PromptLayout("stage", (2, 2))
    index = lay.index(frames.task, frames.stages)
    stage1 = np.flatnonzero(frames.stages == 1)
    loss_base = stage_losses(policy, frames, index, None, stage1)
    res = tune_prompts(
        policy,
        frames,
        index,
        lay.num_prompts,
        TuneConfig(steps=120, batch_size=16, lr=2e-2, warmup_steps=5),
        progress=False,
    )
    after = policy.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    loss_tuned = stage_losses(policy, frames, index, res.prompts, stage1)
    assert loss_tuned < 0.8 * loss_base, (loss_base, loss_tuned)
    assert res.prompts.abs().sum() > 0


def test_prefix_cache_is_exact(policy, tiny_frames):
    freeze(policy)
    cache = PrefixCache(policy, tiny_frames, batch=7, progress=False)
    idx = np.array([0, 5, 17, 40])
    b = tiny_frames.batch(idx, 1)
    direct = policy.embed_prefix(policy.prepare_arrays(b["images"], b["states"], b["instructions"]))
    got = cache.get(idx, "cpu")
    assert torch.equal(got.tokens, direct.tokens) and torch.equal(got.mask, direct.mask)


def test_tuning_with_and_without_cache_agree(policy, tiny_frames):
    index = np.zeros(len(tiny_frames), dtype=np.int64)
    cfg = TuneConfig(steps=5, batch_size=4, warmup_steps=1)
    a = tune_prompts(policy, tiny_frames, index, 1, cfg, progress=False)
    b = tune_prompts(
        policy, tiny_frames, index, 1, TuneConfig(**{**cfg.__dict__, "cache_prefix": False}), progress=False
    )
    torch.testing.assert_close(a.prompts, b.prompts, atol=1e-6, rtol=1e-5)


def test_tuning_resumes(policy, tiny_frames, tmp_path, monkeypatch):
    from mapvla.offline import tuning

    index = np.zeros(len(tiny_frames), dtype=np.int64)
    cfg = TuneConfig(steps=8, batch_size=4, warmup_steps=1, checkpoint_every=4)
    straight = tune_prompts(policy, tiny_frames, index, 1, cfg, progress=False)
    real = tuning._save

    def boom(*a, **k):
        real(*a, **k)
        raise KeyboardInterrupt

    monkeypatch.setattr(tuning, "_save", boom)
    with pytest.raises(KeyboardInterrupt):
        tune_prompts(policy, tiny_frames, index, 1, cfg, out_dir=tmp_path, progress=False)
    monkeypatch.setattr(tuning, "_save", real)
    resumed = tune_prompts(policy, tiny_frames, index, 1, cfg, out_dir=tmp_path, progress=False)
    assert resumed.steps == 8
    torch.testing.assert_close(resumed.prompts, straight.prompts)


def test_bad_prompt_index(policy, tiny_frames):
    with pytest.raises(ValueError, match="prompt_index"):
        tune_prompts(policy, tiny_frames, np.zeros(3, dtype=np.int64), 1, progress=False)
    with pytest.raises(ValueError, match="0..0"):
        tune_prompts(policy, tiny_frames, np.ones(len(tiny_frames), dtype=np.int64), 1, progress=False)


def test_first_logged_step_pairs_base_and_prompted_loss(policy, tiny_frames):
    """At step 1 the prompt is still zero, so the prompted and base loss of the same batch are equal."""
    index = np.zeros(len(tiny_frames), dtype=np.int64)
    cfg = TuneConfig(steps=3, batch_size=4, warmup_steps=1, log_every=1, lr=1e-1)
    res = tune_prompts(policy, tiny_frames, index, 1, cfg, progress=False)
    assert res.log[0]["loss"] == res.log[0]["base_loss"]
    assert res.log[-1]["loss"] != res.log[-1]["base_loss"]  # the prompt has moved since


def test_balanced_batches_draw_groups_uniformly():
    from mapvla.offline.tuning import _Sampler

    groups = np.array([0] * 90 + [1] * 9 + [2])  # very unequal group sizes
    s = _Sampler(len(groups), groups)
    idx = np.concatenate([s(64, torch.Generator().manual_seed(i)) for i in range(100)])
    freq = np.bincount(groups[idx], minlength=3) / len(idx)
    assert np.all(np.abs(freq - 1 / 3) < 0.03), freq
    assert set(idx[groups[idx] == 2]) == {99}
    plain = _Sampler(len(groups), None)
    idx = np.concatenate([plain(64, torch.Generator().manual_seed(i)) for i in range(100)])
    assert abs(np.mean(groups[idx] == 0) - 0.9) < 0.03


def _shifted_with_heldout(policy, tiny_frames):
    """Stage 1 of every task shifted (a thing to learn), on the tuning frames and on four held-out demos (two
    per task: the two folds of the cross-fitted estimate)."""
    from conftest import synthetic_episodes

    lay = PromptLayout("stage", (2, 2))
    frames = shifted_frames(tiny_frames, stage=1, shift=0.8)
    demos = synthetic_episodes(4, seed=9)
    held = FrameSet.from_episodes(demos, policy.config.cameras, resize=policy.frame_transform())
    return lay, frames, shifted_frames(held, stage=1, shift=0.8)


def test_heldout_selection_never_ends_above_base(policy, tiny_frames, tmp_path):
    """With select='heldout' every prompt is taken at its lowest held-out loss (step 0 = the base)."""
    lay, frames, held = _shifted_with_heldout(policy, tiny_frames)
    cfg = TuneConfig(steps=40, batch_size=8, lr=3e-2, warmup_steps=2, eval_every=10, select="heldout")
    res = tune_prompts(
        policy,
        frames,
        lay.index(frames.task, frames.stages),
        lay.num_prompts,
        cfg,
        progress=False,
        heldout=held,
        heldout_index=lay.index(held.task, held.stages),
    )
    assert res.eval_on == "heldout" and [e["step"] for e in res.eval_log] == [0, 10, 20, 30, 40]
    for p, r in enumerate(res.report):
        if r["eval_frames"] == 0:
            continue
        curve = [e["per_prompt"][p] for e in res.eval_log]
        assert r["step"] == [0, 10, 20, 30, 40][int(np.argmin(curve))]
        assert r["prompted_loss"] == pytest.approx(min(curve), rel=1e-5)
        assert r["prompted_loss"] <= r["base_loss"]
    # the shifted stage is learnt: its prompts clearly beat the base on held-out frames
    shifted = [r for r in res.report if r["prompt"] in (1, 3) and r["eval_frames"]]
    assert shifted and all(r["rel_change"] < -0.1 for r in shifted), shifted
    # ... also when each prompt's step is chosen on one held-out demo and measured on the other
    assert all(r["crossfit_frames"] > 0 and r["crossfit_loss"] < 0.9 * r["crossfit_base_loss"] for r in shifted)
    # a run interrupted at its first checkpoint (step 20) and resumed keeps the per-frame history: the same
    # cross-fitted figures as the uninterrupted run
    from mapvla.offline import tuning

    real = tuning._save

    def boom(*a, **k):
        real(*a, **k)
        raise KeyboardInterrupt

    ck = TuneConfig(**{**cfg.__dict__, "checkpoint_every": 20})
    args = (policy, frames, lay.index(frames.task, frames.stages), lay.num_prompts, ck)
    kw = dict(progress=False, heldout=held, heldout_index=lay.index(held.task, held.stages), out_dir=tmp_path)
    straight = tune_prompts(*args, **{**kw, "out_dir": None})
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(tuning, "_save", boom)
        with pytest.raises(KeyboardInterrupt):
            tune_prompts(*args, **kw)
    resumed = tune_prompts(*args, **kw)
    assert any(r.get("crossfit_frames") for r in straight.report)
    for a, b in zip(resumed.report, straight.report, strict=True):
        assert a.get("crossfit_loss") == pytest.approx(b.get("crossfit_loss"), rel=1e-4)
    with pytest.raises(ValueError, match="needs held-out frames"):
        tune_prompts(policy, frames, lay.index(frames.task, frames.stages), lay.num_prompts, cfg, progress=False)


def test_shared_selection_keeps_every_prompt_at_one_step(policy, tiny_frames, tmp_path):
    """select='heldout_shared': every prompt at the evaluated step whose loss over all held-out frames is
    lowest; the prompts are those of that step (measured again on the same draws); a resumed run agrees."""
    from mapvla.offline import tuning

    lay, frames, held = _shifted_with_heldout(policy, tiny_frames)
    cfg = TuneConfig(steps=40, batch_size=8, lr=3e-2, warmup_steps=2, eval_every=10, select="heldout_shared")
    args = (policy, frames, lay.index(frames.task, frames.stages), lay.num_prompts, cfg)
    kw = dict(progress=False, heldout=held, heldout_index=lay.index(held.task, held.stages))
    res = tune_prompts(*args, **kw)
    overall = [e["loss"] for e in res.eval_log]
    want = [0, 10, 20, 30, 40][int(np.argmin(overall))]
    assert {r["step"] for r in res.report} == {want}
    for p, r in enumerate(res.report):
        if r["eval_frames"]:
            at = res.eval_log[int(np.argmin(overall))]["per_prompt"][p]
            assert r["prompted_loss"] == pytest.approx(at, rel=1e-5)
    # the shifted stage is learnt, so the shared step is not the base's; and the prompts' own best steps differ,
    # so a per-prompt choice would not have given this one step
    assert want > 0 and min(overall) < overall[0]
    own = {
        int(np.argmin([e["per_prompt"][p] for e in res.eval_log])) for p, r in enumerate(res.report) if r["eval_frames"]
    }
    assert len(own) > 1, own
    # the cross-fitted estimate is there, one step per fold for all prompts
    assert any(r.get("crossfit_frames") for r in res.report)
    # the same run interrupted at its first checkpoint and resumed: the same prompts and steps
    real = tuning._save

    def boom(*a, **k):
        real(*a, **k)
        raise KeyboardInterrupt

    ck = TuneConfig(**{**cfg.__dict__, "checkpoint_every": 20})
    straight = tune_prompts(*args[:4], ck, **kw)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(tuning, "_save", boom)
        with pytest.raises(KeyboardInterrupt):
            tune_prompts(*args[:4], ck, **kw, out_dir=tmp_path)
    resumed = tune_prompts(*args[:4], ck, **kw, out_dir=tmp_path)
    assert torch.equal(resumed.prompts, straight.prompts)
    assert [r["step"] for r in resumed.report] == [r["step"] for r in straight.report]
    with pytest.raises(ValueError, match="select='heldout_shared' needs held-out frames"):
        tune_prompts(*args, progress=False)


def test_prompt_bound_holds_per_token(policy, tiny_frames):
    from mapvla.offline.tuning import token_norms

    index = np.zeros(len(tiny_frames), dtype=np.int64)
    cfg = TuneConfig(steps=15, batch_size=8, lr=0.2, warmup_steps=1, prompt_bound=0.05)
    res = tune_prompts(policy, tiny_frames, index, 1, cfg, progress=False)
    limit = torch.from_numpy(0.05 * token_norms(None, policy, tiny_frames))
    norms = res.prompts[0].norm(dim=-1)
    assert torch.all(norms <= limit + 1e-6)
    assert torch.any(norms > 0.9 * limit)  # the bound is active, not trivially met
    free = tune_prompts(
        policy, tiny_frames, index, 1, TuneConfig(**{**cfg.__dict__, "prompt_bound": 0.0}), progress=False
    )
    assert torch.any(free.prompts[0].norm(dim=-1) > limit + 1e-3)
    assert set(res.norms) == {"image", "language"} and res.norms["image"]["base_token_norm"] > 0


def test_tune_config_errors():
    with pytest.raises(ValueError, match="TuneConfig.balance is 'tasks'"):
        TuneConfig(balance="tasks")
    with pytest.raises(ValueError, match="TuneConfig.prompt_bound must be >= 0"):
        TuneConfig(prompt_bound=-1.0)
    for bad in (-0.5, float("nan"), float("inf"), True):
        with pytest.raises(ValueError, match="TuneConfig.noise_scale must be a finite number >= 0"):
            TuneConfig(noise_scale=bad)


def test_fixed_evaluation_at_a_noise_scale_matches_the_loss_at_that_scale(policy, tiny_frames):
    """The evaluation draws are the unscaled ones times S; at S = 0 the loss is the flow loss of the segment from
    the prior's mean to the action, computed here directly from the policy's loss with zero noise."""
    from mapvla.offline.tuning import FixedEval

    freeze(policy)
    rows = np.zeros(len(tiny_frames), dtype=np.int64)
    one = FixedEval(policy, tiny_frames, rows, 1, per_prompt=6, draws=3, seed=5)
    half = FixedEval(policy, tiny_frames, rows, 1, per_prompt=6, draws=3, seed=5, noise_scale=0.5)
    zero = FixedEval(policy, tiny_frames, rows, 1, per_prompt=6, draws=3, seed=5, noise_scale=0.0)
    torch.testing.assert_close(half.noise, 0.5 * one.noise)
    assert torch.equal(zero.tau, one.tau) and not torch.any(zero.noise)
    b = tiny_frames.batch(zero.idx, policy.action_horizon)
    inp = policy.prepare_arrays(b["images"], b["states"], b["instructions"])
    with torch.no_grad():
        pre = policy.embed_prefix(inp)
        ref = torch.stack(
            [
                policy.flow_matching_loss(
                    pre, inp, b["actions"], torch.zeros_like(b["actions"]), zero.tau[k], b["action_mask"]
                )
                for k in range(3)
            ]
        ).mean(0)
    np.testing.assert_allclose(zero.base, ref.numpy(), rtol=1e-5, atol=1e-6)
    assert not np.allclose(zero.base, one.base)


def test_a_prompt_tuned_at_noise_scale_zero_learns_at_that_scale(policy, tiny_frames):
    frames = shifted_frames(tiny_frames, stage=1, shift=0.8)
    lay = PromptLayout("stage", (2, 2))
    index = lay.index(frames.task, frames.stages)
    stage1 = np.flatnonzero(frames.stages == 1)
    base0 = stage_losses(policy, frames, index, None, stage1, noise_scale=0.0)
    cfg = TuneConfig(steps=120, batch_size=16, lr=2e-2, warmup_steps=5, noise_scale=0.0)
    res = tune_prompts(policy, frames, index, lay.num_prompts, cfg, progress=False)
    tuned0 = stage_losses(policy, frames, index, res.prompts, stage1, noise_scale=0.0)
    assert tuned0 < 0.8 * base0, (base0, tuned0)
    # the tuning's own evaluation was at the scale too: its base loss is the S = 0 one, not the S = 1 one
    from mapvla.offline.tuning import FixedEval, _eval_record

    def logged_base(scale):
        ev = FixedEval(
            policy,
            frames,
            index,
            lay.num_prompts,
            cfg.eval_frames,
            cfg.eval_flow_samples,
            cfg.eval_seed,
            noise_scale=scale,
        )
        pp = ev.per_prompt(ev.base)
        return _eval_record(0, pp, pp, ev)["base_loss"]

    assert res.eval_log[0]["base_loss"] == pytest.approx(logged_base(0.0), rel=1e-6)
    assert res.eval_log[0]["base_loss"] != pytest.approx(logged_base(1.0), rel=1e-3)


def test_resume_check_of_a_default_config_is_unchanged_by_the_noise_scale_setting():
    from dataclasses import asdict

    from mapvla.offline.tuning import _tune_hash
    from mapvla.policies.base import config_hash

    d = asdict(TuneConfig())
    del d["noise_scale"], d["objective"]
    assert _tune_hash(TuneConfig()) == config_hash(d)
    assert _tune_hash(TuneConfig(noise_scale=0.0)) != _tune_hash(TuneConfig())
    assert _tune_hash(TuneConfig(objective="chunk")) != _tune_hash(TuneConfig())


def test_sampled_chunk_loss_is_the_error_of_the_sampler_output(policy, tiny_frames):
    """Brute force: the policy's own (no-grad) sampler from each draw, normalised, against the demo chunk."""
    freeze(policy)
    idx = np.arange(0, 40, 5)
    b = tiny_frames.batch(idx, policy.action_horizon)
    b["action_mask"][0, -3:] = False  # a padded tail is left out of the mean
    inp = policy.prepare_arrays(b["images"], b["states"], b["instructions"])
    gen = torch.Generator().manual_seed(2)
    noise = torch.randn((2, len(idx), *b["actions"].shape[1:]), generator=gen) * 0.5
    with torch.no_grad():
        pre = policy.embed_prefix(inp)
        got = policy.sampled_chunk_loss_multi(pre, inp, b["actions"], noise, b["action_mask"])
    norm = policy.action_norm.normalize
    for k in range(2):
        chunk = policy.sample_actions(pre, inp, noise[k])
        err = (norm(chunk) - norm(b["actions"])).pow(2).mean(-1)
        m = b["action_mask"].float()
        torch.testing.assert_close(got[k], (err * m).sum(-1) / m.sum(-1), rtol=1e-4, atol=1e-5)
    # the gradient reaches the prompt through every Euler step, and only the prompt
    bank = SoftPromptBank(1, policy.prefix_shape)
    loss = policy.sampled_chunk_loss_multi(
        pre.add(bank(torch.zeros(len(idx), dtype=torch.long))), inp, b["actions"], noise[:1]
    ).mean()
    loss.backward()
    assert bank.prompts.grad is not None and bank.prompts.grad.abs().sum() > 0
    assert all(p.grad is None for p in policy.parameters())


def test_a_prompt_tuned_on_the_sampled_chunk_lowers_that_chunk_error(policy, tiny_frames):
    frames = shifted_frames(tiny_frames, stage=1, shift=0.8)
    lay = PromptLayout("stage", (2, 2))
    index = lay.index(frames.task, frames.stages)
    stage1 = np.flatnonzero(frames.stages == 1)
    kw = dict(noise_scale=0.0, objective="chunk")
    base = stage_losses(policy, frames, index, None, stage1, repeats=1, **kw)
    cfg = TuneConfig(steps=60, batch_size=16, lr=2e-2, warmup_steps=5, flow_samples=1, eval_flow_samples=1, **kw)
    res = tune_prompts(policy, frames, index, lay.num_prompts, cfg, progress=False)
    tuned = stage_losses(policy, frames, index, res.prompts, stage1, repeats=1, **kw)
    assert tuned < 0.8 * base, (base, tuned)
    # the tuning's own evaluation used the same objective and scale (and not the flow loss)
    from mapvla.offline.tuning import FixedEval, _eval_record

    def logged_base(objective):
        ev = FixedEval(policy, frames, index, lay.num_prompts, cfg.eval_frames, 1, cfg.eval_seed, None, 0.0, objective)
        pp = ev.per_prompt(ev.base)
        return _eval_record(0, pp, pp, ev)["base_loss"]

    assert res.eval_log[0]["base_loss"] == pytest.approx(logged_base("chunk"), rel=1e-5)
    assert res.eval_log[0]["base_loss"] != pytest.approx(logged_base("flow"), rel=1e-2)


def test_the_chunk_at_noise_scale_zero_is_measured_once(policy, tiny_frames):
    """At S = 0 the sampler's chunk does not depend on the draw: a fixed evaluation keeps one draw, and its
    losses are the brute-force error of that one sampled chunk (what the mean over any number of draws is)."""
    from mapvla.offline.tuning import FixedEval

    freeze(policy)
    rows = np.zeros(len(tiny_frames), dtype=np.int64)
    ev = FixedEval(policy, tiny_frames, rows, 1, per_prompt=5, draws=3, seed=5, noise_scale=0.0, objective="chunk")
    assert ev.noise.shape[0] == 1 and ev.tau.shape[0] == 1
    b = tiny_frames.batch(ev.idx, policy.action_horizon)
    inp = policy.prepare_arrays(b["images"], b["states"], b["instructions"])
    norm = policy.action_norm.normalize
    with torch.no_grad():
        pre = policy.embed_prefix(inp)
        errs = []
        for _ in range(3):  # three zero-noise draws: the same chunk every time
            chunk = policy.sample_actions(pre, inp, torch.zeros_like(b["actions"]))
            err = (norm(chunk) - norm(b["actions"])).pow(2).mean(-1)
            m = b["action_mask"].float()
            errs.append(((err * m).sum(-1) / m.sum(-1)).numpy())
    np.testing.assert_allclose(ev.base, np.mean(errs, axis=0), rtol=1e-4, atol=1e-6)
    # the flow loss keeps every draw (its flow time differs between them)
    flow = FixedEval(policy, tiny_frames, rows, 1, per_prompt=5, draws=3, seed=5, noise_scale=0.0)
    assert flow.noise.shape[0] == 3


def test_the_chunk_objective_needs_a_policy_that_offers_it(policy, tiny_frames):
    class NoChunk:
        def __getattr__(self, name):
            if name == "sampled_chunk_loss_multi":
                raise AttributeError(name)
            return getattr(policy, name)

    with pytest.raises(ValueError, match="objective='chunk' needs a policy with sampled_chunk_loss_multi"):
        tune_prompts(
            NoChunk(),
            tiny_frames,
            np.zeros(len(tiny_frames), dtype=np.int64),
            1,
            TuneConfig(objective="chunk"),
            progress=False,
        )
    with pytest.raises(ValueError, match="TuneConfig.objective is 'sample'"):
        TuneConfig(objective="sample")


def test_build_writes_tuning_report_with_heldout(policy, tmp_path):
    import json

    from conftest import synthetic_episodes
    from mapvla.offline.build import MemoryConfig, build_memory, granularity_seed

    eps = synthetic_episodes(n_episodes=4)
    held = synthetic_episodes(n_episodes=4, seed=3)
    for i, ep in enumerate(held):
        ep.episode_index = 100 + i
    tune = TuneConfig(steps=6, batch_size=8, warmup_steps=1, eval_every=3, select="heldout")
    cfg = MemoryConfig(epsilon=0.05, window=4, tune=tune)
    build_memory(policy, eps, tmp_path, cfg, progress=False, heldout=held)
    rep = json.loads((tmp_path / "tuning_report.json").read_text())
    assert rep["eval_on"] == "heldout" and rep["heldout_episodes"] == [100, 101, 102, 103]
    assert set(rep["granularities"]) == {"stage", "task", "universal"}
    stage = rep["granularities"]["stage"]
    assert [(p["task"], p["stage"]) for p in stage["prompts"]][:1] == [(stage["prompts"][0]["task"], 0)]
    for p in stage["prompts"]:
        assert {"base_loss", "prompted_loss", "rel_change", "step", "frames", "eval_frames"} <= set(p)
        if p["eval_frames"]:
            assert p["rel_change"] == pytest.approx(p["prompted_loss"] / p["base_loss"] - 1)
    assert sum(p["frames"] for p in stage["prompts"]) == sum(len(e) for e in eps)
    cf = stage["crossfit"]  # frame-weighted over the prompts with frames in both held-out folds
    rows = [p for p in stage["prompts"] if p.get("crossfit_frames")]
    assert cf["prompts"] == len(rows) > 0 and cf["below_base"] <= len(rows)
    w = np.array([p["crossfit_frames"] for p in rows], dtype=float)
    assert cf["prompted_loss"] == pytest.approx(np.dot(w, [p["crossfit_loss"] for p in rows]) / w.sum())
    log = json.loads((tmp_path / "tuning_log.json").read_text())
    seeds = [log[g]["seed"] for g in ("universal", "task", "stage")]
    assert seeds == [granularity_seed(0, g) for g in ("universal", "task", "stage")] and len(set(seeds)) == 3
    # the three granularities do not share batches: their step-1 base losses differ
    assert len({log[g]["log"][0]["base_loss"] for g in log}) == 3
    with pytest.raises(ValueError, match="both memory and held-out"):
        build_memory(policy, eps, tmp_path / "x", cfg, progress=False, heldout=eps[:1])


def test_coarser_init_starts_each_prompt_at_its_parent():
    from mapvla.offline.build import coarser_init

    u = torch.randn(1, 3, 2)
    t = torch.randn(2, 3, 2)
    assert coarser_init("universal", {}, [2, 3]) is None
    assert coarser_init("task", {}, [2, 3]) is None
    assert torch.equal(coarser_init("task", {"universal": u}, [2, 3]), u.expand(2, 3, 2))
    st = coarser_init("stage", {"universal": u, "task": t}, [2, 3])
    assert st.shape == (5, 3, 2)
    assert all(torch.equal(st[r], t[0]) for r in (0, 1)) and all(torch.equal(st[r], t[1]) for r in (2, 3, 4))
    assert torch.equal(coarser_init("stage", {"universal": u}, [2, 3]), u.expand(5, 3, 2))


def test_tuning_from_an_init_starts_there_and_logs_it_at_step_zero(policy, tiny_frames):
    from mapvla.offline.tuning import FixedEval

    index = np.zeros(len(tiny_frames), dtype=np.int64)
    init = 0.05 * torch.randn(1, *policy.prefix_shape, generator=torch.Generator().manual_seed(0))
    cfg = TuneConfig(steps=2, batch_size=4, warmup_steps=1, lr=1e-9)
    res = tune_prompts(policy, tiny_frames, index, 1, cfg, progress=False, init=init)
    torch.testing.assert_close(res.prompts, init, atol=1e-6, rtol=0)  # a vanishing step: still at the init
    ev = FixedEval(policy, tiny_frames, index, 1, cfg.eval_frames, cfg.eval_flow_samples, cfg.eval_seed)
    start = ev.per_prompt(ev.frame_losses(init))[0]
    assert res.eval_log[0]["loss"] == pytest.approx(start, rel=1e-5)
    assert res.eval_log[0]["base_loss"] == pytest.approx(ev.per_prompt(ev.base)[0], rel=1e-5)
    assert res.eval_log[0]["loss"] != pytest.approx(res.eval_log[0]["base_loss"], rel=1e-4)
    with pytest.raises(ValueError, match=r"init prompts have shape \(2, "):
        tune_prompts(policy, tiny_frames, index, 1, cfg, progress=False, init=torch.zeros(2, *policy.prefix_shape))


def test_build_coarse_to_fine_chains_the_granularities(policy, tmp_path):
    import json

    from conftest import synthetic_episodes
    from mapvla.offline.build import MemoryConfig, build_memory
    from mapvla.offline.library import MemoryLibrary

    eps = synthetic_episodes(n_episodes=4)
    tune = TuneConfig(steps=3, batch_size=8, warmup_steps=1)
    lib = build_memory(
        policy, eps, tmp_path, MemoryConfig(epsilon=0.05, window=4, tune=tune, prompt_init="coarser"), progress=False
    )
    lib = MemoryLibrary.load(tmp_path)
    log = json.loads((tmp_path / "tuning_log.json").read_text())
    # task prompts start at the universal one: their step-0 evaluation is the universal prompt's loss, not the base
    assert log["task"]["eval_log"][0]["loss"] != pytest.approx(log["task"]["eval_log"][0]["base_loss"], rel=1e-6)
    assert log["universal"]["eval_log"][0]["loss"] == log["universal"]["eval_log"][0]["base_loss"]
    assert json.loads((tmp_path / "library.json").read_text())["settings"]["prompt_init"] == "coarser"
    assert set(lib.prompts) == {"stage", "task", "universal"}
    with pytest.raises(ValueError, match="MemoryConfig.prompt_init is 'parent'"):
        MemoryConfig(prompt_init="parent")


def test_starting_from_a_library_is_the_chain_that_tuned_its_prompts(policy, tmp_path):
    import json

    from conftest import synthetic_episodes
    from mapvla.offline.build import MemoryConfig, build_memory
    from mapvla.offline.library import MemoryLibrary, library_digest

    eps = synthetic_episodes(n_episodes=4)
    tune = TuneConfig(steps=3, batch_size=8, warmup_steps=1, lr=0.05)
    chain = MemoryConfig(epsilon=0.05, window=4, tune=tune, prompt_init="coarser")
    whole = build_memory(policy, eps, tmp_path / "whole", chain, progress=False)
    uni = build_memory(policy, eps, tmp_path / "uni", replace(chain, granularities=("universal",)), progress=False)
    fine = replace(chain, granularities=("task", "stage"))
    lib = build_memory(policy, eps, tmp_path / "fine", fine, progress=False, start=uni, start_path=tmp_path / "uni")
    # the universal prompt carried over, and the finer ones the same as where the chain tuned all three at once
    assert set(lib.prompts) == {"universal", "task", "stage"}
    for g in ("universal", "task", "stage"):
        assert torch.equal(lib.prompts[g], whole.prompts[g]), g
    assert not torch.equal(lib.prompts["task"], uni.prompts["universal"].expand_as(lib.prompts["task"]))
    settings = json.loads((tmp_path / "fine" / "library.json").read_text())["settings"]
    assert settings["started_from"] == {
        "library": str(tmp_path / "uni"),
        "digest": library_digest(tmp_path / "uni"),
        "granularities": ["universal"],
    }
    assert set(json.loads((tmp_path / "fine" / "tuning_log.json").read_text())) == {"task", "stage"}
    assert set(MemoryLibrary.load(tmp_path / "fine").prompts) == {"universal", "task", "stage"}
    # what cannot start there is refused before any tuning
    other = [ep for ep in eps if ep.task_id == 0]  # one of the two tasks
    cases = [
        (replace(fine, prompt_init="zero"), uni, eps, "needs --memory.prompt_init coarser"),
        (replace(chain, granularities=("universal", "task")), uni, eps, "none coarser than"),
        (replace(chain, granularities=("stage",)), lib, other, "are not this build's tasks"),
    ]
    for k, (cfg, start, demos, message) in enumerate(cases):
        with pytest.raises(ValueError, match=message):
            build_memory(policy, demos, tmp_path / f"bad{k}", cfg, progress=False, start=start, start_path="S")
        assert not (tmp_path / f"bad{k}").exists()


def test_a_bound_on_some_granularities_leaves_the_others_free(policy, tmp_path):
    import json

    from conftest import synthetic_episodes
    from mapvla.offline.build import MemoryConfig, build_memory
    from mapvla.offline.tuning import token_norms

    eps = synthetic_episodes(n_episodes=4)
    tune = TuneConfig(steps=12, batch_size=8, warmup_steps=1, lr=0.2, prompt_bound=0.02)
    cfg = MemoryConfig(epsilon=0.05, window=4, tune=tune, prompt_init="coarser", bound_granularities=("universal",))
    lib = build_memory(policy, eps, tmp_path, cfg, progress=False)
    frames = FrameSet.from_episodes(eps, cameras=policy.config.cameras, resize=policy.frame_transform())
    limit = torch.from_numpy(0.02 * token_norms(None, policy, frames))
    uni = lib.prompts["universal"][0].norm(dim=-1)
    assert torch.all(uni <= limit + 1e-6) and torch.any(uni > 0.9 * limit)  # bounded, and the bound active
    for g in ("task", "stage"):  # started at the bounded prompt, then free to leave the ball
        assert torch.any(lib.prompts[g].norm(dim=-1) > limit + 1e-3), g
    log = json.loads((tmp_path / "tuning_log.json").read_text())
    assert [log[g]["prompt_bound"] for g in ("universal", "task", "stage")] == [0.02, 0.0, 0.0]
    settings = json.loads((tmp_path / "library.json").read_text())["settings"]
    assert settings["bound_granularities"] == ["universal"] and settings["tune"]["prompt_bound"] == 0.02
    with pytest.raises(ValueError, match=r"bound_granularities names \['task'\], not among"):
        MemoryConfig(granularities=("universal",), bound_granularities=("task",), tune=tune)
    with pytest.raises(ValueError, match="bound_granularities needs a bound"):
        MemoryConfig(bound_granularities=("universal",))


def test_task_balanced_batches_draw_tasks_then_their_groups_uniformly():
    """balance='task': tasks uniformly whatever their number of groups, then groups uniformly within a task."""
    from mapvla.offline.tuning import _Sampler

    # task 0: three groups of very unequal size; task 1: one group; a lone frame in group 2 of task 0
    groups = np.array([0] * 60 + [1] * 30 + [2] + [3] * 9)
    tasks = np.array([0] * 91 + [1] * 9)
    perm = np.random.default_rng(0).permutation(len(groups))  # the sampler must not rely on frame order
    groups, tasks = groups[perm], tasks[perm]
    s = _Sampler(len(groups), groups, tasks)
    idx = np.concatenate([s(64, torch.Generator().manual_seed(i)) for i in range(200)])
    task_freq = np.bincount(tasks[idx], minlength=2) / len(idx)
    assert np.all(np.abs(task_freq - 0.5) < 0.02), task_freq
    group_freq = np.bincount(groups[idx], minlength=4) / len(idx)
    assert np.all(np.abs(group_freq - np.array([1 / 6, 1 / 6, 1 / 6, 1 / 2])) < 0.02), group_freq
    assert set(idx[groups[idx] == 2]) == {int(np.flatnonzero(groups == 2)[0])}
    # within a group, frames uniformly
    in3 = idx[groups[idx] == 3]
    assert len(set(in3)) == 9 and np.bincount(in3).max() < 2 * len(in3) / 9


def test_task_balance_needs_tasks_that_contain_their_groups(policy, tiny_frames):
    n = len(tiny_frames)
    index = np.zeros(n, dtype=np.int64)
    cfg = TuneConfig(steps=1, batch_size=2, balance="task")
    with pytest.raises(InputError, match="needs the task of every frame"):
        tune_prompts(policy, tiny_frames, index, 1, cfg, progress=False)
    groups = np.arange(n) % 2
    with pytest.raises(InputError, match="a group spans several tasks"):
        tune_prompts(policy, tiny_frames, index, 1, cfg, progress=False, groups=groups, tasks=np.arange(n) % 3)
    with pytest.raises(InputError, match="tasks has shape"):
        tune_prompts(policy, tiny_frames, index, 1, cfg, progress=False, groups=groups, tasks=np.zeros(n + 1))
    res = tune_prompts(policy, tiny_frames, index, 1, cfg, progress=False, groups=groups, tasks=np.zeros(n))
    assert res.prompts.shape[0] == 1
