"""The built-in pi0-style policy: shapes, attention pattern, loss, sampling, training, checkpoints."""

import json

import numpy as np
import pytest
import torch

from mapvla.policies.base import VLAPolicy
from mapvla.policies.checkpoint import CheckpointError
from mapvla.policies.pi0tiny import Pi0TinyConfig, Pi0TinyPolicy
from mapvla.policies.pi0tiny.modeling import suffix_attention_mask
from mapvla.policies.pi0tiny.processing import HashTokenizer, frame_resize


def make_input(policy, b=3, seed=0, texts=None):
    rng = np.random.default_rng(seed)
    s = 24
    imgs = {c: rng.integers(0, 255, (b, s, s, 3), dtype=np.uint8) for c in policy.config.cameras}
    texts = texts or ["pick up the red block"] * b
    return policy.prepare_arrays(imgs, rng.normal(size=(b, 8)).astype(np.float32), texts)


@pytest.fixture
def policy(tiny_config):
    torch.manual_seed(0)
    return Pi0TinyPolicy(tiny_config).eval()


def test_implements_interface(policy):
    assert isinstance(policy, VLAPolicy)


def test_frame_transform_gives_the_frames_the_policy_sees_online(policy, tiny_config):
    """Stored frames through ``frame_transform`` give the policy the input a full-size render gives it, up to
    the uint8 rounding of the stored frame (half a grey level, 1/255 in [-1, 1] units)."""
    rng = np.random.default_rng(0)
    full = {
        c: rng.integers(0, 256, (3, 4 * tiny_config.image_size, 4 * tiny_config.image_size, 3), dtype=np.uint8)
        for c in tiny_config.cameras
    }
    small = {c: policy.frame_transform()(v) for c, v in full.items()}
    assert all(v.shape[1:] == (tiny_config.image_size, tiny_config.image_size, 3) for v in small.values())
    states, text = np.zeros((3, tiny_config.state_dim), np.float32), ["pick it"] * 3
    online = policy.prepare_arrays(full, states, text).images
    stored = policy.prepare_arrays(small, states, text).images
    for c in tiny_config.cameras:
        err = (online[c] - stored[c]).abs().max().item()
        assert 0 < err <= 1 / 255 + 1e-6  # not bit-equal (rounded to uint8), never further than the rounding
    again = policy.frame_transform()(small[tiny_config.cameras[0]])  # idempotent on transformed frames
    np.testing.assert_array_equal(again, small[tiny_config.cameras[0]])


def test_prefix_shape_and_mask(policy, tiny_config):
    inp = make_input(policy, texts=["pick", "pick up the red block", "a b c d e f g h"])
    pre = policy.embed_prefix(inp)
    m, d = policy.prefix_shape
    assert m == 2 * tiny_config.tokens_per_camera + tiny_config.max_lang_tokens
    assert pre.tokens.shape == (3, m, d) and pre.mask.shape == (3, m)
    n_img = 2 * tiny_config.tokens_per_camera
    assert pre.mask[:, :n_img].all()
    assert pre.mask[:, n_img:].sum(1).tolist() == [1, 5, 6]  # truncated at max_lang_tokens


def test_suffix_mask_is_block_causal():
    m = suffix_attention_mask(3)
    assert m[0].tolist() == [True, False, False, False]  # state token sees only itself
    assert m[1:].all()  # action tokens see the state and every action


def test_suffix_cannot_leak_into_prefix(policy):
    inp = make_input(policy)
    pre = policy.embed_prefix(inp)
    cache = policy.prefix_cache(pre)
    # the prefix keys/values do not depend on the suffix at all: they are computed from the prefix alone
    inp2 = make_input(policy)
    inp2.state = inp2.state + 5.0
    cache2 = policy.prefix_cache(policy.embed_prefix(inp2))
    for (k1, v1), (k2, v2) in zip(cache, cache2, strict=True):
        assert torch.equal(k1, k2) and torch.equal(v1, v2)
    # and changing the noisy actions changes nothing of the state token's path (it attends to itself only)
    x = torch.randn(3, policy.action_horizon, 7)
    tau = torch.full((3,), 0.3)
    h1 = policy.suffix_hidden(cache, pre.mask, inp.state, x, tau)
    h2 = policy.suffix_hidden(cache, pre.mask, inp.state, x + 3.0, tau)
    assert torch.allclose(h1[:, 0], h2[:, 0], atol=1e-6)
    assert not torch.allclose(h1[:, 1:], h2[:, 1:])


def test_padded_language_tokens_do_not_matter(policy):
    inp = make_input(policy, b=1, texts=["pick up"])
    pre = policy.embed_prefix(inp)
    noise = torch.randn(1, policy.action_horizon, 7)
    a1 = policy.sample_actions(pre, inp, noise)
    tokens = pre.tokens.clone()
    tokens[~pre.mask] = 1000.0  # garbage in padded slots
    from mapvla.policies.base import PrefixEmbedding

    a2 = policy.sample_actions(PrefixEmbedding(tokens, pre.mask), inp, noise)
    assert torch.allclose(a1, a2, atol=1e-5)


def test_loss_is_flow_matching_loss(policy):
    inp = make_input(policy)
    pre = policy.embed_prefix(inp)
    actions = torch.randn(3, policy.action_horizon, 7)
    noise = torch.randn_like(actions)
    tau = torch.tensor([0.1, 0.5, 0.9])
    loss = policy.flow_matching_loss(pre, inp, actions, noise, tau)
    a = policy.action_norm.normalize(actions)
    x_tau = tau[:, None, None] * a + (1 - tau[:, None, None]) * noise
    u = noise - a
    pred = policy.denoise(policy.prefix_cache(pre), pre.mask, inp.state, x_tau, tau)
    direct = ((pred - u) ** 2).mean(dim=(1, 2))
    assert loss.shape == (3,)
    torch.testing.assert_close(loss, direct)
    # masked: only the first two actions count
    mask = torch.zeros(3, policy.action_horizon, dtype=torch.bool)
    mask[:, :2] = True
    masked = policy.flow_matching_loss(pre, inp, actions, noise, tau, mask)
    torch.testing.assert_close(masked, ((pred - u) ** 2)[:, :2].mean(dim=(1, 2)))


def test_sampling_is_deterministic_given_noise(policy):
    inp = make_input(policy)
    pre = policy.embed_prefix(inp)
    noise = torch.randn(3, policy.action_horizon, 7)
    a1, a2 = policy.sample_actions(pre, inp, noise), policy.sample_actions(pre, inp, noise)
    assert torch.equal(a1, a2)
    assert not torch.equal(a1, policy.sample_actions(pre, inp, torch.randn_like(noise)))


def test_batched_dual_pass_equals_two_single_passes(policy):
    inp = make_input(policy, b=1)
    pre = policy.embed_prefix(inp)
    v = torch.randn(policy.prefix_shape) * 0.1
    noise = torch.randn(1, policy.action_horizon, 7)
    single = torch.cat([policy.sample_actions(pre, inp, noise), policy.sample_actions(pre.add(v), inp, noise)])
    from mapvla.policies.base import PrefixEmbedding

    both = PrefixEmbedding(torch.cat([pre.tokens, pre.tokens + v]), torch.cat([pre.mask, pre.mask]))
    dual = policy.sample_actions(both, inp.repeat(2), noise.repeat(2, 1, 1))
    torch.testing.assert_close(dual, single, atol=1e-5, rtol=1e-5)


def test_tokenizer_handles_unseen_words():
    tok = HashTokenizer(64, 8)
    ids, mask = tok(["put the zyxwvut in the qqq", ""])
    assert ids.shape == (2, 8) and ids.min() >= 0 and ids.max() < 64
    assert mask[0].sum() == 6 and mask[1].sum() == 0
    assert tok(["put"])[0][0, 0] == tok(["PUT!"])[0][0, 0]


def test_training_loss_goes_down(trained_tiny):
    from mapvla.policies.pi0tiny.training import read_log

    log = read_log(trained_tiny.run_dir / "log.jsonl")
    first, last = np.mean([r["loss"] for r in log[:2]]), np.mean([r["loss"] for r in log[-2:]])
    assert last < 0.6 * first, (first, last)
    assert (trained_tiny.run_dir / "loss.png").is_file()


def test_checkpoint_round_trip_is_bit_exact(trained_tiny, tmp_path):
    p = trained_tiny.policy
    p.save_pretrained(tmp_path / "ck")
    q = Pi0TinyPolicy.from_pretrained(tmp_path / "ck")
    for (k, a), (k2, b) in zip(p.state_dict().items(), q.state_dict().items(), strict=True):
        assert k == k2 and torch.equal(a, b)
    assert np.array_equal(p.action_norm.mean, q.action_norm.mean)
    assert p.fingerprint() == q.fingerprint()


def test_resume_mid_run(tiny_config, tiny_frames, tmp_path, monkeypatch):
    """Kill a run after its first checkpoint; the resumed run ends where an uninterrupted one does."""
    from mapvla.policies.pi0tiny import training

    cfg = training.TrainConfig(steps=10, batch_size=4, warmup_steps=2, checkpoint_every=5, log_every=5, shift_pad=1)
    straight = training.train_policy(tiny_frames, tmp_path / "a", tiny_config, cfg, progress=False)
    calls = {"n": 0}
    real = training._save_train_state

    def boom(*a, **k):
        real(*a, **k)
        calls["n"] += 1
        if calls["n"] == 1:
            raise KeyboardInterrupt

    monkeypatch.setattr(training, "_save_train_state", boom)
    with pytest.raises(KeyboardInterrupt):
        training.train_policy(tiny_frames, tmp_path / "b", tiny_config, cfg, progress=False)
    monkeypatch.setattr(training, "_save_train_state", real)
    resumed = training.train_policy(tiny_frames, tmp_path / "b", tiny_config, cfg, progress=False)
    for a, b in zip(straight.state_dict().values(), resumed.state_dict().values(), strict=True):
        assert torch.equal(a, b)


def test_resume_refuses_other_config(tiny_config, tiny_frames, tmp_path):
    from mapvla.policies.pi0tiny.training import RunStateError, TrainConfig, train_policy

    cfg = TrainConfig(steps=2, batch_size=4, warmup_steps=1, checkpoint_every=2, shift_pad=0)
    train_policy(tiny_frames, tmp_path, tiny_config, cfg, progress=False)
    with pytest.raises(RunStateError, match="different train config"):
        train_policy(
            tiny_frames,
            tmp_path,
            tiny_config,
            TrainConfig(steps=4, batch_size=4, shift_pad=0),
            progress=False,
        )


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda m: m.pop("config"), "missing field 'config'"),
        (lambda m: m["config"].update(width=-3, bogus=1), "unknown field"),
        (lambda m: m.update(format_version=99), "format_version"),
        (lambda m: m.update(policy="other"), "policy 'other'"),
        (lambda m: m["normalization"]["state"].update(mean=[0.0]), "normalization.state"),
        (lambda m: m["config"].update(width=64), "shape"),
    ],
)
def test_bad_checkpoint_gives_clear_error(policy, tmp_path, edit, match):
    policy.save_pretrained(tmp_path)
    meta = json.loads((tmp_path / "config.json").read_text())
    edit(meta)
    (tmp_path / "config.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match=match):
        Pi0TinyPolicy.from_pretrained(tmp_path)


def test_truncated_weights_give_clear_error(policy, tmp_path):
    policy.save_pretrained(tmp_path)
    w = tmp_path / "model.safetensors"
    w.write_bytes(w.read_bytes()[:100])
    with pytest.raises(CheckpointError, match="cannot read weights"):
        Pi0TinyPolicy.from_pretrained(tmp_path)
    with pytest.raises(CheckpointError, match="not a checkpoint folder"):
        Pi0TinyPolicy.from_pretrained(tmp_path / "nope")


def test_config_validation():
    with pytest.raises(ValueError, match="divisible"):
        Pi0TinyConfig(image_size=30)


def test_multi_draw_loss_equals_single_draws(policy):
    inp = make_input(policy)
    pre = policy.embed_prefix(inp)
    actions = torch.randn(3, policy.action_horizon, 7)
    noise = torch.randn(2, 3, policy.action_horizon, 7)
    tau = torch.rand(2, 3)
    mask = torch.ones(3, policy.action_horizon, dtype=torch.bool)
    mask[0, -1] = False
    multi = policy.flow_matching_loss_multi(pre, inp, actions, noise, tau, mask)
    single = torch.stack([policy.flow_matching_loss(pre, inp, actions, noise[k], tau[k], mask) for k in range(2)])
    torch.testing.assert_close(multi, single, atol=1e-5, rtol=1e-5)


def test_heldout_evaluation_and_best_checkpoint(tiny_config, tiny_frames, tmp_path):
    """eval_log.jsonl holds the held-out loss at every eval step; checkpoint_best is the argmin's weights."""
    from conftest import synthetic_episodes
    from mapvla.data.frames import FrameSet
    from mapvla.policies.pi0tiny.training import TrainConfig, fixed_draws, heldout_loss, read_log, train_policy

    held = FrameSet.from_episodes(
        synthetic_episodes(2, seed=5), tiny_config.cameras, resize=frame_resize(tiny_config.image_size)
    )
    cfg = TrainConfig(
        steps=12, batch_size=8, lr=2e-3, warmup_steps=1, checkpoint_every=12, eval_every=3, select="heldout"
    )
    train_policy(tiny_frames, tmp_path, tiny_config, cfg, progress=False, heldout=held)
    log = read_log(tmp_path / "eval_log.jsonl")
    assert [r["step"] for r in log] == [3, 6, 9, 12]
    best = min(log, key=lambda r: r["heldout_loss"])
    best_ck = Pi0TinyPolicy.from_pretrained(tmp_path / "checkpoint_best")
    assert best_ck.training_info["step"] == best["step"]
    # the logged value is the loss of that checkpoint under the documented fixed draws
    idx = np.arange(len(held))
    noise, tau = fixed_draws(best_ck, len(idx), cfg.eval_flow_samples, cfg.eval_seed)
    assert abs(heldout_loss(best_ck, held, idx, noise, tau) - best["heldout_loss"]) < 1e-5
    last = Pi0TinyPolicy.from_pretrained(tmp_path / "checkpoint")
    assert last.training_info["step"] == 12
    with pytest.raises(ValueError, match="needs held-out frames"):
        train_policy(tiny_frames, tmp_path / "x", tiny_config, cfg, progress=False)


def test_committed_checkpoint_still_loads():
    from pathlib import Path

    ck = Path(__file__).resolve().parents[1] / "artifacts" / "pi0tiny-libero10" / "checkpoint"
    if not ck.is_dir():
        pytest.skip("committed checkpoint not present")
    p = Pi0TinyPolicy.from_pretrained(ck)
    assert p.prefix_shape == (48, 128)
