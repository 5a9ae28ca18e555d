"""LeRobot's PI0, PI05 and SmolVLA behind VLAPolicy, on reduced random-weight checkpoints built offline.

The checkpoints are genuine LeRobot pretrained folders (LeRobot's save_pretrained, its pre/post-processors with
statistics of the committed dataset) of small models; PI0/PI05 use a WordPiece vocabulary standing in for
PaliGemma's, SmolVLA its real SmolLM2 vocabulary (see mapvla.policies.lerobot.reduced). These tests run in the
Python 3.12 environment scripts/bootstrap_lerobot.sh builds; elsewhere they skip.
"""

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

pytest.importorskip("lerobot", reason="lerobot is not installed (Python >= 3.12: bash scripts/bootstrap_lerobot.sh)")

import torch  # noqa: E402

from mapvla.data.frames import FrameSet  # noqa: E402
from mapvla.data.lerobot import open_dataset  # noqa: E402
from mapvla.offline.tuning import TuneConfig, freeze, stage_losses, tune_prompts  # noqa: E402
from mapvla.policies import VLAPolicy, load_policy  # noqa: E402
from mapvla.policies.base import PrefixEmbedding, tensor_hash  # noqa: E402
from mapvla.policies.lerobot import LeRobotAdapterConfig, LeRobotCheckpointError, LeRobotPolicy  # noqa: E402
from mapvla.policies.lerobot.processing import pad_noise  # noqa: E402
from mapvla.policies.lerobot.reduced import build_reduced_checkpoint, dataset_stats  # noqa: E402

DATA = Path(__file__).parents[1] / "artifacts" / "data" / "libero10-t5t6"
TYPES = ("pi0", "pi05", "smolvla")


@pytest.fixture(scope="module")
def dataset():
    return open_dataset(DATA)


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory, dataset):
    """One reduced checkpoint per type, normalised with the committed dataset's statistics."""
    root = tmp_path_factory.mktemp("lerobot")
    frames = dataset.load_frames(images=False)
    stats = dataset_stats(frames.states, frames.actions)
    return {t: build_reduced_checkpoint(t, root / t, stats, seed=0) for t in TYPES}


@pytest.fixture(scope="module")
def policies(checkpoints):
    return {t: load_policy(checkpoints[t], device="cpu") for t in TYPES}


@pytest.fixture(scope="module")
def frames(dataset):
    """Eight consecutive frames of the first episode at the checkpoints' camera resolution."""
    full = dataset.load_frames(dataset.episode_indices[:1])  # stored at 128 px, the checkpoints' resolution
    assert full.images["agentview"].shape[1:] == (128, 128, 3)
    idx = np.arange(40, 48)
    return FrameSet(
        images={c: v[idx] for c, v in full.images.items()},
        states=full.states[idx],
        actions=full.actions[idx],
        episode=np.zeros(len(idx), np.int64),
        frame=idx.astype(np.int64),
        task=full.task[idx],
        instructions=full.instructions,
        episode_ids=full.episode_ids,
        episode_tasks=full.episode_tasks,
    )


def batch_of(policy, frames, n=2):
    b = frames.batch(np.arange(n), policy.action_horizon)
    return policy.prepare_arrays(b["images"], b["states"], b["instructions"]), b


# ---------------------------------------------------------------------------------------------- loading
@pytest.mark.parametrize("kind", TYPES)
def test_load_policy_takes_a_lerobot_folder(kind, checkpoints, policies):
    p = policies[kind]
    assert isinstance(p, LeRobotPolicy) and isinstance(p, VLAPolicy)
    assert p.name == f"lerobot-{kind}" and p.action_dim == 7 and p.action_horizon == 10
    again = load_policy(f"lerobot:{checkpoints[kind]}", device="cpu")
    assert again.fingerprint() == p.fingerprint()
    assert p.config.image_size == 128 and p.config.cameras == ("agentview", "wrist")


def test_unknown_policy_type_is_named(tmp_path, checkpoints):
    bad = tmp_path / "act"
    shutil.copytree(checkpoints["pi0"], bad)
    cfg = json.loads((bad / "config.json").read_text())
    cfg["type"] = "act"
    (bad / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(LeRobotCheckpointError, match=r"'type' is 'act'.*\['pi0', 'pi05', 'smolvla'\]"):
        load_policy(bad)


def test_missing_processor_is_named(tmp_path, checkpoints):
    bad = tmp_path / "noproc"
    shutil.copytree(checkpoints["pi0"], bad)
    (bad / "policy_preprocessor.json").unlink()
    with pytest.raises(LeRobotCheckpointError, match="missing policy_preprocessor.json"):
        load_policy(bad)


def test_image_key_and_state_mismatches_are_named(checkpoints):
    wrong_key = LeRobotAdapterConfig(
        camera_map={"agentview": "observation.images.front", "wrist": "observation.images.image2"}
    )
    with pytest.raises(LeRobotCheckpointError, match=r"'observation.images.front'.*observation.images.image"):
        LeRobotPolicy.from_pretrained(checkpoints["pi0"], "cpu", wrong_key)
    one_cam = LeRobotAdapterConfig(camera_map={"agentview": "observation.images.image"})
    with pytest.raises(LeRobotCheckpointError, match=r"\['observation.images.image2'\] that no camera maps to"):
        LeRobotPolicy.from_pretrained(checkpoints["pi0"], "cpu", one_cam)
    with pytest.raises(LeRobotCheckpointError, match="has 8 dimensions; the environment gives 9"):
        LeRobotPolicy.from_pretrained(checkpoints["pi0"], "cpu", LeRobotAdapterConfig(state_dim=9))


def test_a_mapvla_checkpoint_is_not_taken_for_a_lerobot_folder():
    from mapvla.policies.lerobot import is_lerobot_folder

    mapvla_ck = Path(__file__).parents[1] / "artifacts" / "pi0tiny-libero10" / "checkpoint"
    assert (mapvla_ck / "config.json").is_file() and not is_lerobot_folder(mapvla_ck)
    assert is_lerobot_folder("lerobot:/anywhere")


def test_adapter_config_errors_are_named():
    with pytest.raises(ValueError, match="camera_map is empty"):
        LeRobotAdapterConfig(camera_map={})
    with pytest.raises(ValueError, match="two cameras to one image key"):
        LeRobotAdapterConfig(camera_map={"agentview": "observation.images.image", "wrist": "observation.images.image"})
    with pytest.raises(ValueError, match=r"unknown field\(s\) \['cams'\]"):
        LeRobotAdapterConfig.from_dict({"cams": {}})


@pytest.mark.parametrize("kind", TYPES)
def test_prefix_shape_is_fixed_whatever_the_instruction(kind, policies, frames):
    p = policies[kind]
    b = frames.batch(np.arange(2), p.action_horizon)
    shapes = {
        tuple(p.embed_prefix(p.prepare_arrays(b["images"], b["states"], texts)).tokens.shape[1:])
        for texts in (["pick"] * 2, ["put the white mug on the left plate and the yellow mug on the right one"] * 2)
    }
    assert shapes == {p.prefix_shape}


def test_smolvla_language_padding_is_what_fixes_its_prefix(checkpoints, frames):
    """Released SmolVLA pads language to the longest prompt; without the adapter's fixed length the prefix varies."""
    p = LeRobotPolicy.from_pretrained(checkpoints["smolvla"], "cpu", LeRobotAdapterConfig(fixed_language_length=False))
    b = frames.batch(np.arange(1), p.action_horizon)
    m = [
        p.embed_prefix(p.prepare_arrays(b["images"], b["states"], [t])).tokens.shape[1]
        for t in ("pick", "pick up the mug")
    ]
    assert m[0] < m[1]


# ---------------------------------------------------------------------------------------------- the prompt
@pytest.mark.parametrize("kind", TYPES)
def test_zero_prompt_reproduces_the_base_chunk_and_loss(kind, policies, frames):
    p = policies[kind]
    inp, b = batch_of(p, frames)
    base = p.embed_prefix(inp)
    assert tuple(base.tokens.shape[1:]) == p.prefix_shape
    noise = torch.randn(2, p.action_horizon, p.action_dim, generator=torch.Generator().manual_seed(1))
    zero = base.add(torch.zeros(p.prefix_shape))
    a_base = p.sample_actions(base, inp, noise)
    assert torch.equal(a_base, p.sample_actions(zero, inp, noise))
    tau = p.sample_time(2, torch.Generator().manual_seed(2))
    with torch.no_grad():
        l_base = p.flow_matching_loss(base, inp, b["actions"], noise, tau, b["action_mask"])
        l_zero = p.flow_matching_loss(zero, inp, b["actions"], noise, tau, b["action_mask"])
    assert torch.equal(l_base, l_zero)
    # and the injection point is live: a non-zero prompt changes both
    v = 0.5 * torch.randn(p.prefix_shape, generator=torch.Generator().manual_seed(3))
    assert not torch.allclose(a_base, p.sample_actions(base.add(v), inp, noise))


@pytest.mark.parametrize("kind", TYPES)
def test_injected_loss_equals_lerobots_own_forward(kind, policies, frames):
    """With the base prefix, the adapter's loss is LeRobot's forward (own embed_prefix) at t = 1 - tau."""
    p = policies[kind]
    inp, b = batch_of(p, frames)
    noise = torch.randn(2, p.action_horizon, p.max_action_dim, generator=torch.Generator().manual_seed(4))
    tau = torch.tensor([0.3, 0.8])
    with torch.no_grad():
        ours = p.flow_matching_loss(p.embed_prefix(inp), inp, b["actions"], noise, tau)
        images, masks = p._image_lists(inp)
        target = torch.cat(
            [p.normalize_actions(b["actions"]), torch.zeros(2, p.action_horizon, p.max_action_dim - 7)], -1
        )
        t = 1.0 - tau
        if kind == "pi05":
            ref = p.inner.forward(images, masks, inp.lang_tokens, inp.lang_mask, target, noise, t)
        else:
            ref = p.inner.forward(images, masks, inp.lang_tokens, inp.lang_mask, inp.state, target, noise, t)
    torch.testing.assert_close(ours, ref[:, :, :7].mean((1, 2)), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("kind", TYPES)
def test_time_convention(kind, policies, frames):
    """mapvla's tau (noise at 0) reaches the model as t = 1 - tau with x_t = tau A + (1 - tau) eps; sampling starts
    from the given noise at model time 1 (tau = 0) and steps down by 1 / num_steps."""
    p = policies[kind]
    inp, b = batch_of(p, frames)
    seen = []
    inner = p.inner
    original = inner.embed_suffix

    def spy(*args):
        noisy, timestep = args[-2], args[-1]
        seen.append((noisy.detach().clone(), timestep.detach().clone()))
        return original(*args)

    inner.embed_suffix = spy
    try:
        noise = torch.randn(2, p.action_horizon, p.max_action_dim, generator=torch.Generator().manual_seed(5))
        tau = torch.tensor([0.25, 0.9])
        with torch.no_grad():
            p.flow_matching_loss(p.embed_prefix(inp), inp, b["actions"], noise, tau)
        x_t, t = seen[0]
        torch.testing.assert_close(t, 1.0 - tau)
        a = torch.cat([p.normalize_actions(b["actions"]), torch.zeros(2, p.action_horizon, p.max_action_dim - 7)], -1)
        torch.testing.assert_close(x_t, tau[:, None, None] * a + (1 - tau[:, None, None]) * noise)
        seen.clear()
        p.sample_actions(p.embed_prefix(inp), inp, noise, num_steps=4)
        times = [float(s[1][0]) for s in seen]
        assert times == pytest.approx([1.0, 0.75, 0.5, 0.25])
        torch.testing.assert_close(seen[0][0], noise)
    finally:
        del inner.embed_suffix
    # the training-time draw is the model's own: t = 1 - tau in [offset, offset + scale]
    tau = p.sample_time(4096, torch.Generator().manual_seed(0))
    t = 1 - tau
    assert float(t.min()) >= 0.001 - 1e-6 and float(t.max()) <= 1.0 + 1e-6
    assert abs(float(t.mean()) - (0.6 * 0.999 + 0.001)) < 0.02  # Beta(1.5, 1) has mean 0.6


@pytest.mark.parametrize("kind", TYPES)
def test_gradients_reach_only_the_prompt(kind, policies, frames):
    p = policies[kind]
    freeze(p)
    inp, b = batch_of(p, frames)
    v = torch.zeros(p.prefix_shape, requires_grad=True)
    noise = torch.randn(2, p.action_horizon, p.action_dim, generator=torch.Generator().manual_seed(6))
    loss = p.flow_matching_loss(p.embed_prefix(inp).add(v), inp, b["actions"], noise, p.sample_time(2)).mean()
    loss.backward()
    assert v.grad is not None and torch.isfinite(v.grad).all() and float(v.grad.abs().sum()) > 0
    assert all(q.grad is None and not q.requires_grad for q in p.parameters())


@pytest.mark.parametrize("kind", TYPES)
def test_dual_pass_in_one_batch_equals_two_passes(kind, policies, frames):
    p = policies[kind]
    inp, _ = batch_of(p, frames, n=1)
    base = p.embed_prefix(inp)
    v = 0.3 * torch.randn(p.prefix_shape, generator=torch.Generator().manual_seed(7))
    noise = torch.randn(1, p.action_horizon, p.action_dim, generator=torch.Generator().manual_seed(8))
    both = PrefixEmbedding(torch.cat([base.tokens, base.tokens + v]), torch.cat([base.mask, base.mask]))
    out = p.sample_actions(both, inp.repeat(2), noise.repeat(2, 1, 1))
    torch.testing.assert_close(out[:1], p.sample_actions(base, inp, noise), rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(out[1:], p.sample_actions(base.add(v), inp, noise), rtol=1e-4, atol=1e-5)


@settings(max_examples=25, deadline=None)
@given(b=st.integers(1, 4), h=st.integers(1, 6), a=st.integers(1, 7), width=st.integers(7, 12), seed=st.integers(0, 99))
def test_noise_extension_matches_a_row_by_row_reference(b, h, a, width, seed):
    x = torch.randn(b, h, a, generator=torch.Generator().manual_seed(seed))
    out = pad_noise(x, width)
    assert out.shape == (b, h, width) and torch.equal(out[..., :a], x)
    for i in range(b):  # each row extended on its own gives the same values
        assert torch.equal(pad_noise(x[i : i + 1], width)[0], out[i])


def test_noise_extension_depends_only_on_the_row():
    g = torch.Generator().manual_seed(0)
    a = torch.randn(3, 10, 7, generator=g)
    x = pad_noise(torch.cat([a, a[:1]]), 32)
    assert x.shape == (4, 10, 32)
    assert torch.equal(x[..., :7], torch.cat([a, a[:1]]))
    assert torch.equal(x[0], x[3]) and not torch.equal(x[0, :, 7:], x[1, :, 7:])
    assert torch.equal(pad_noise(a, 32), x[:3])
    big = pad_noise(torch.randn(64, 10, 7, generator=g), 32)[..., 7:]
    assert abs(float(big.mean())) < 0.05 and abs(float(big.std()) - 1.0) < 0.05


# ---------------------------------------------------------------------------------------------- fingerprint
def test_fingerprint_is_tied_to_the_weights(tmp_path, dataset, checkpoints, policies):
    p = policies["pi0"]
    fp = p.fingerprint()
    assert fp["policy"] == "lerobot-pi0" and fp["prefix_shape"] == list(p.prefix_shape)
    assert fp["weights_hash"] == tensor_hash(p.lerobot.state_dict())
    stats = dataset_stats(*(lambda f: (f.states, f.actions))(dataset.load_frames(images=False)))
    tok = Path(f"{checkpoints['pi0']}-tokenizer")  # the same vocabulary: only the weights differ
    other = load_policy(
        build_reduced_checkpoint("pi0", tmp_path / "s1", stats, tokenizer_dir=tok, seed=1), device="cpu"
    )
    assert other.fingerprint()["config_hash"] == fp["config_hash"]
    assert other.fingerprint()["weights_hash"] != fp["weights_hash"]


# ---------------------------------------------------------------------------------------------- prompt tuning
@pytest.mark.parametrize("kind", TYPES)
def test_prompt_tuning_lowers_the_loss_on_its_frames(kind, policies, frames):
    p = policies[kind]
    before = tensor_hash(p.lerobot.state_dict())
    index = np.zeros(len(frames), np.int64)
    res = tune_prompts(
        p,
        frames,
        index,
        1,
        TuneConfig(steps=30, batch_size=8, lr=0.05, warmup_steps=1, log_every=10, checkpoint_every=10**6),
        progress=False,
    )
    assert res.prompts.shape == (1, *p.prefix_shape)
    idx = np.arange(len(frames))
    base = stage_losses(p, frames, index, None, idx, seed=11, repeats=4)
    tuned = stage_losses(p, frames, index, res.prompts, idx, seed=11, repeats=4)
    assert tuned < base
    assert tensor_hash(p.lerobot.state_dict()) == before  # the policy itself never changed


# ---------------------------------------------------------------------------------------------- LIBERO
@pytest.mark.libero
def test_one_libero_episode_with_the_memory_augmented_reduced_pi0(tmp_path, dataset, policies):
    from mapvla.envs.libero.env import LiberoConfig, LiberoEnv
    from mapvla.eval.rollout import run_episode
    from mapvla.offline.build import MemoryConfig, build_memory
    from mapvla.online.augmented import AugmentConfig, MemoryAugmentedPolicy

    p = policies["pi0"]
    ids = [i for i in dataset.episode_indices if dataset.meta(i).task_id == 5][:2]
    episodes = [dataset.episode(i, images=True, resize=p.frame_transform()) for i in ids]
    cfg = MemoryConfig(tune=TuneConfig(steps=2, batch_size=4, warmup_steps=1, checkpoint_every=10**6))
    lib = build_memory(p, episodes, tmp_path / "memory", cfg, progress=False)
    agent = MemoryAugmentedPolicy(p, lib, AugmentConfig(mode="mapvla"))
    env = LiberoEnv(LiberoConfig(task_id=5, num_wait_steps=0))
    try:
        res = run_episode(env, agent, task=5, init_state=0, seed=0, replan=5, max_steps=10)
    finally:
        env.close()
    assert res.steps == 10 and res.queries == 2
    info = agent.last_info
    assert info["mode"] == "mapvla" and "stage" in info
    # the paper's blend weight (plain distances, temperature 1), recomputed from the distances the agent logs
    assert info["alpha"] == pytest.approx(1.0 / (1.0 + math.exp(info["d_mem"] - info["d_base"])), abs=1e-5)
