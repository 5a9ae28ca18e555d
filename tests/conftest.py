"""Test set-up: CPU only, few threads, and a shared tiny policy + frames fixture."""

import importlib.util
import os
from pathlib import Path

os.environ.setdefault("CUDA_VISIBLE_DEVICES", "")
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)


def libero_available() -> bool:
    import importlib.util

    return importlib.util.find_spec("libero") is not None


def pytest_collection_modifyitems(config, items):
    if libero_available():
        return
    skip = pytest.mark.skip(reason="LIBERO is not installed (pip install 'mapvla[libero]')")
    for item in items:
        if "libero" in item.keywords:
            item.add_marker(skip)


def synthetic_episodes(n_episodes=4, length=24, size=16, seed=0, n_tasks=2):
    """Episodes whose actions depend on the image (a bright square's position) and the stage, so a policy can learn."""
    from mapvla.data.episode import Episode

    rng = np.random.default_rng(seed)
    eps = []
    for e in range(n_episodes):
        task = e % n_tasks
        t = np.arange(length)
        stages = (t >= length // 2).astype(np.int64)
        pos = rng.uniform(-1, 1, 2)
        states = np.zeros((length, 8), np.float32)
        states[:, 0] = np.linspace(0, 1, length)
        states[:, 1] = pos[0]
        states[:, 6] = np.where(stages == 0, 0.04, 0.0)
        states[:, 7] = -states[:, 6]
        actions = np.zeros((length, 7), np.float32)
        actions[:, 0] = pos[0] * (1 - 2 * stages)
        actions[:, 1] = pos[1]
        actions[:, 6] = np.where(stages == 0, -1.0, 1.0)
        imgs = np.zeros((length, size, size, 3), np.uint8)
        cx, cy = int((pos[0] + 1) / 2 * (size - 4)), int((pos[1] + 1) / 2 * (size - 4))
        imgs[:, cy : cy + 4, cx : cx + 4] = 255
        imgs[stages == 1, :2, :, 1] = 200
        eps.append(
            Episode(
                instruction=["put the block on the left", "put the block on the right"][task],
                states=states,
                actions=actions,
                task_index=task,
                task_id=task,
                images={"agentview": imgs, "wrist": imgs[:, ::-1].copy()},
                stages=stages,
                stage_names=["reach", "carry"],
                episode_index=e,
            )
        )
    return eps


@pytest.fixture(scope="session")
def tiny_config():
    from mapvla.policies.pi0tiny import Pi0TinyConfig

    return Pi0TinyConfig(
        image_size=16,
        conv_channels=(8, 16),
        width=32,
        expert_width=32,
        depth=2,
        heads=2,
        action_horizon=4,
        max_lang_tokens=6,
        vocab_size=64,
        num_inference_steps=4,
    )


@pytest.fixture(scope="session")
def tiny_frames(tiny_config):
    from mapvla.data.frames import FrameSet
    from mapvla.policies.pi0tiny.processing import frame_resize

    return FrameSet.from_episodes(
        synthetic_episodes(), tiny_config.cameras, resize=frame_resize(tiny_config.image_size)
    )


@pytest.fixture(scope="session")
def trained_tiny(tiny_config, tiny_frames, tmp_path_factory):
    """A tiny policy trained for 150 steps on the synthetic frames (session-cached): ``.policy``, ``.run_dir``."""
    from types import SimpleNamespace

    from mapvla.policies.pi0tiny.training import TrainConfig, train_policy

    out = tmp_path_factory.mktemp("tiny_policy")
    cfg = TrainConfig(
        steps=150, batch_size=16, lr=2e-3, warmup_steps=10, checkpoint_every=150, log_every=10, shift_pad=0
    )
    return SimpleNamespace(policy=train_policy(tiny_frames, out, tiny_config, cfg, progress=False), run_dir=out)


def load_script(name: str):
    """A module of ``scripts/`` (not a package), imported from its file: ``load_script("compare_evals")``."""
    path = Path(__file__).resolve().parents[1] / "scripts" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
