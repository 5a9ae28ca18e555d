"""Prompt tuning on a real (tiny, trained) policy: only prompts learn, the policy stays bit-identical."""

import copy

import numpy as np
import pytest
import torch

from mapvla.data.frames import FrameSet
from mapvla.offline.prompts import PromptLayout, SoftPromptBank
from mapvla.offline.tuning import PrefixCache, TuneConfig, freeze, stage_losses, tune_prompts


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
