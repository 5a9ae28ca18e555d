"""From mapvla's arrays to a LeRobot batch, and the padding LeRobot's pi-family models expect.

The normalisation, tokenisation and image resizing themselves are LeRobot's (the checkpoint's saved pre- and
post-processor pipelines and the policy's own image preparation): this module only builds the raw batch those
pipelines take, and pads noise and actions to the model's ``max_action_dim``.
"""

from __future__ import annotations

import hashlib

import numpy as np
import torch


def images_to_lerobot(images: np.ndarray | torch.Tensor, where: str) -> torch.Tensor:
    """(B, H, W, 3) uint8 -> (B, 3, H, W) float32 in [0, 1], LeRobot's image convention before its processors."""
    t = torch.as_tensor(np.ascontiguousarray(images) if isinstance(images, np.ndarray) else images)
    if t.dim() != 4 or t.shape[-1] != 3:
        raise ValueError(f"{where}: images must be (B, H, W, 3), got {tuple(t.shape)}")
    if t.dtype != torch.uint8:
        raise ValueError(f"{where}: images must be uint8, got {t.dtype}")
    return t.permute(0, 3, 1, 2).float().div_(255.0)


def raw_batch(
    images: dict, states, instructions: list[str], camera_map: dict[str, str], state_key: str, state_dim: int
) -> dict:
    """The batch a LeRobot preprocessor takes: image keys, the state key and ``task`` (the instructions)."""
    st = torch.as_tensor(np.asarray(states, dtype=np.float32) if not isinstance(states, torch.Tensor) else states)
    st = st.to(torch.float32)
    if st.dim() != 2 or st.shape[1] != state_dim:
        raise ValueError(f"states must be (B, {state_dim}), got {tuple(st.shape)}")
    b = st.shape[0]
    if len(instructions) != b:
        raise ValueError(f"{len(instructions)} instructions for a batch of {b} states")
    batch: dict = {state_key: st, "task": [str(t) for t in instructions]}
    for cam, key in camera_map.items():
        if cam not in images:
            raise ValueError(f"no images for camera {cam!r} (have {sorted(images)}; the adapter maps {camera_map})")
        img = images_to_lerobot(images[cam], f"camera {cam!r}")
        if img.shape[0] != b:
            raise ValueError(f"camera {cam!r} has {img.shape[0]} images for a batch of {b} states")
        batch[key] = img
    return batch


def pad_last(x: torch.Tensor, width: int) -> torch.Tensor:
    """Zero-pad the last dimension to ``width`` (LeRobot's ``pad_vector`` for states and actions)."""
    if x.shape[-1] > width:
        raise ValueError(f"vector of size {x.shape[-1]} exceeds the model's {width}")
    if x.shape[-1] == width:
        return x
    return torch.cat([x, x.new_zeros(*x.shape[:-1], width - x.shape[-1])], dim=-1)


def pad_noise(noise: torch.Tensor, width: int) -> torch.Tensor:
    """Extend (B, H, A) noise to (B, H, width) with standard-normal values that depend only on each row.

    The model was trained with noise in its padded action dimensions too, so they are not filled with zeros.
    Each row's extra values are drawn from a generator seeded by a hash of the row's bytes: the same given noise
    always gets the same extension (so both passes of the dual pass see identical noise) and the result is
    reproducible across runs and devices.
    """
    b, h, a = noise.shape
    if a == width:
        return noise
    if a > width:
        raise ValueError(f"noise has {a} action dimensions; the model has {width}")
    rows = noise.detach().to("cpu", torch.float32).contiguous().numpy()
    extra = torch.empty(b, h, width - a)
    for i in range(b):
        seed = int.from_bytes(hashlib.sha256(rows[i].tobytes()).digest()[:8], "little")
        extra[i] = torch.randn(h, width - a, generator=torch.Generator().manual_seed(seed))
    return torch.cat([noise, extra.to(device=noise.device, dtype=noise.dtype)], dim=-1)


def beta_time(
    batch: int, alpha: float, beta: float, scale: float, offset: float, generator: torch.Generator | None
) -> torch.Tensor:
    """``Beta(alpha, beta) * scale + offset`` drawn through two Gammas, so a ``torch.Generator`` reproduces it."""
    ga = torch._standard_gamma(torch.full((batch,), float(alpha)), generator=generator)
    gb = torch._standard_gamma(torch.full((batch,), float(beta)), generator=generator)
    return ga / (ga + gb) * scale + offset
