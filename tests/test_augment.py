"""Training augmentation: checked pixel by pixel against brute-force restatements of its definition."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from mapvla.policies.pi0tiny.augment import (
    RECIPES,
    AugmentSpec,
    augment,
    augment_cameras,
    geometric,
    photometric,
)
from mapvla.shared.errors import InputError


def draws(seed: int, b: int, n: int):
    """The first ``n`` uniform vectors of size ``b`` that a generator seeded with ``seed`` hands out."""
    g = torch.Generator().manual_seed(seed)
    return [torch.rand(b, generator=g).double().numpy() for _ in range(n)]


def ref_geometric(img: np.ndarray, s: float, theta: float, cx: float, cy: float) -> np.ndarray:
    """Output pixel (i, j) samples the input at ``s R(theta) x_out + c`` (normalised, pixel centres),
    bilinear, coordinates clamped to the border."""
    c, h, w = img.shape
    out = np.empty_like(img)
    for i in range(h):
        for j in range(w):
            xo, yo = (2 * j + 1) / w - 1, (2 * i + 1) / h - 1
            xi = s * (math.cos(theta) * xo - math.sin(theta) * yo) + cx
            yi = s * (math.sin(theta) * xo + math.cos(theta) * yo) + cy
            px = min(max(((xi + 1) * w - 1) / 2, 0.0), w - 1.0)
            py = min(max(((yi + 1) * h - 1) / 2, 0.0), h - 1.0)
            x0, y0 = int(math.floor(px)), int(math.floor(py))
            x1, y1 = min(x0 + 1, w - 1), min(y0 + 1, h - 1)
            fx, fy = px - x0, py - y0
            out[:, i, j] = (
                img[:, y0, x0] * (1 - fx) * (1 - fy)
                + img[:, y0, x1] * fx * (1 - fy)
                + img[:, y1, x0] * (1 - fx) * fy
                + img[:, y1, x1] * fx * fy
            )
    return out


def ref_photometric(img: np.ndarray, fb: float, fc: float, fs: float) -> np.ndarray:
    x = (img + 1) / 2
    luma = np.array([0.299, 0.587, 0.114])[:, None, None]
    x = np.clip(x * fb, 0, 1)
    m = (x * luma).sum(0).mean()
    x = np.clip(m + fc * (x - m), 0, 1)
    g = (x * luma).sum(0, keepdims=True)
    x = np.clip(g + fs * (x - g), 0, 1)
    return x * 2 - 1


@given(st.integers(0, 10_000), st.integers(4, 9), st.floats(0.7, 1.0), st.floats(0.0, 10.0))
@settings(max_examples=25, deadline=None)
def test_geometric_matches_reference(seed, size, scale, deg):
    imgs = torch.rand(2, 3, size, size, generator=torch.Generator().manual_seed(seed + 1)) * 2 - 1
    spec = AugmentSpec(crop_scale=scale, rotate_deg=deg)
    got = geometric(imgs, spec, torch.Generator().manual_seed(seed)).numpy()
    u_theta, u_cx, u_cy = draws(seed, 2, 3)
    for b in range(2):
        theta = (-deg + 2 * deg * u_theta[b]) * math.pi / 180
        cx, cy = -(1 - scale) + 2 * (1 - scale) * u_cx[b], -(1 - scale) + 2 * (1 - scale) * u_cy[b]
        want = ref_geometric(imgs[b].double().numpy(), scale, theta, cx, cy)
        np.testing.assert_allclose(got[b], want, atol=2e-4)


@given(st.integers(0, 10_000))
@settings(max_examples=25, deadline=None)
def test_photometric_matches_reference(seed):
    imgs = torch.rand(3, 3, 5, 5, generator=torch.Generator().manual_seed(seed + 1)) * 2 - 1
    spec = AugmentSpec(brightness=0.3, contrast=0.4, saturation=0.5)
    got = photometric(imgs, spec, torch.Generator().manual_seed(seed)).numpy()
    ub, uc, us = draws(seed, 3, 3)
    for b in range(3):
        want = ref_photometric(imgs[b].double().numpy(), 0.7 + 0.6 * ub[b], 0.6 + 0.8 * uc[b], 0.5 + 1.0 * us[b])
        np.testing.assert_allclose(got[b], want, atol=1e-5)
    assert got.min() >= -1 and got.max() <= 1


def test_seeded_and_changes_images():
    imgs = torch.rand(4, 3, 16, 16) * 2 - 1
    spec = RECIPES["openpi"]["agentview"]
    a = augment(imgs, spec, torch.Generator().manual_seed(3))
    b = augment(imgs, spec, torch.Generator().manual_seed(3))
    c = augment(imgs, spec, torch.Generator().manual_seed(4))
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert (a - imgs).abs().mean() > 1e-2
    assert torch.equal(augment(imgs, AugmentSpec()), imgs)  # a spec that does nothing leaves images alone


def test_identity_geometry_is_exact_enough():
    imgs = torch.rand(2, 3, 8, 8) * 2 - 1
    out = geometric(imgs, AugmentSpec(crop_scale=1.0, rotate_deg=0.0), torch.Generator().manual_seed(0))
    torch.testing.assert_close(out, imgs, atol=1e-5, rtol=0)


def test_openpi_recipe_rotates_only_the_third_person_camera():
    rec = RECIPES["openpi"]
    assert rec["agentview"].rotate_deg == 5.0 and rec["agentview"].crop_scale == 0.95
    assert rec["wrist"].rotate_deg == 0.0 and rec["wrist"].crop_scale == 0.95
    imgs = {"agentview": torch.zeros(1, 3, 8, 8), "wrist": torch.zeros(1, 3, 8, 8), "other": torch.ones(1, 3, 8, 8)}
    out = augment_cameras(imgs, "openpi", torch.Generator().manual_seed(0))
    assert torch.equal(out["other"], imgs["other"])  # a camera the recipe does not name is left alone
    assert augment_cameras(imgs, "none")["agentview"] is imgs["agentview"]


def test_bad_settings_are_clear_errors():
    with pytest.raises(InputError, match="unknown augmentation recipe 'fancy'"):
        augment_cameras({}, "fancy")
    with pytest.raises(InputError, match="crop_scale must lie in"):
        AugmentSpec(crop_scale=1.5)
    with pytest.raises(InputError, match="saturation must lie in"):
        AugmentSpec(saturation=1.0)
    from mapvla.policies.pi0tiny.training import TrainConfig

    with pytest.raises(InputError, match="TrainConfig.augment is 'x'"):
        TrainConfig(augment="x")
    with pytest.raises(InputError, match="select='heldout' needs eval_every > 0"):
        TrainConfig(select="heldout")


def test_augmentation_changes_training(tiny_config, tiny_frames, tmp_path):
    from mapvla.policies.pi0tiny.training import TrainConfig, train_policy

    cfg = dict(steps=2, batch_size=4, warmup_steps=1, checkpoint_every=2)
    a = train_policy(tiny_frames, tmp_path / "a", tiny_config, TrainConfig(**cfg, augment="none"), progress=False)
    b = train_policy(tiny_frames, tmp_path / "b", tiny_config, TrainConfig(**cfg, augment="openpi"), progress=False)
    assert any(not torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True))
