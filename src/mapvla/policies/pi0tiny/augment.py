"""Training-time image augmentation of the pi0 family's LIBERO fine-tuning, in plain torch.

openpi augments every training image before the vision encoder: the third-person camera gets a random
crop of 95% of its side resized back to full size, a rotation by up to +-5 degrees and a colour jitter
(brightness 0.3, contrast 0.4, saturation 0.5); wrist cameras keep their geometry there. Here the wrist
camera additionally gets the crop/resize (no rotation: the gripper's position in the wrist image is fixed
by the mount, a rotation would teach nothing useful) and the same colour jitter.

Everything is one affine resampling (crop, scale and rotation composed into one ``grid_sample``) and a few
per-image arithmetic operations, on images in the policy's ``[-1, 1]`` range. Every random number comes
from the ``torch.Generator`` handed in (drawn on the CPU), so a seeded training run is reproducible and a
resumed one continues bit-identically. Augmentation is for training only: evaluation, prompt tuning and
held-out losses see the images as rendered.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from mapvla.shared.errors import InputError

# ITU-R 601 luma weights, as torchvision's rgb_to_grayscale uses
_LUMA = (0.299, 0.587, 0.114)


@dataclass(frozen=True)
class AugmentSpec:
    """What one camera gets. ``crop_scale`` is the crop side as a fraction of the image side (1: no crop);
    ``rotate_deg`` the largest rotation; ``brightness``/``contrast``/``saturation`` the jitter ranges
    (factor drawn uniformly from ``[1 - x, 1 + x]``; 0: off)."""

    crop_scale: float = 1.0
    rotate_deg: float = 0.0
    brightness: float = 0.0
    contrast: float = 0.0
    saturation: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 < self.crop_scale <= 1.0:
            raise InputError(f"augmentation crop_scale must lie in (0, 1], got {self.crop_scale}")
        if not 0.0 <= self.rotate_deg <= 45.0:
            raise InputError(f"augmentation rotate_deg must lie in [0, 45], got {self.rotate_deg}")
        for name in ("brightness", "contrast", "saturation"):
            v = getattr(self, name)
            if not 0.0 <= v < 1.0:
                raise InputError(f"augmentation {name} must lie in [0, 1), got {v}")

    @property
    def geometric(self) -> bool:
        return self.crop_scale < 1.0 or self.rotate_deg > 0.0

    @property
    def photometric(self) -> bool:
        return self.brightness > 0 or self.contrast > 0 or self.saturation > 0


THIRD_PERSON = AugmentSpec(crop_scale=0.95, rotate_deg=5.0, brightness=0.3, contrast=0.4, saturation=0.5)
WRIST = AugmentSpec(crop_scale=0.95, rotate_deg=0.0, brightness=0.3, contrast=0.4, saturation=0.5)

#: named recipes for ``TrainConfig.augment``: camera name -> spec (a camera not named is left alone)
RECIPES: dict[str, dict[str, AugmentSpec]] = {
    "none": {},
    "openpi": {"agentview": THIRD_PERSON, "wrist": WRIST},
}


def _uniform(n: int, lo: float, hi: float, gen: torch.Generator | None) -> torch.Tensor:
    return lo + (hi - lo) * torch.rand(n, generator=gen)


def geometric(images: torch.Tensor, spec: AugmentSpec, gen: torch.Generator | None) -> torch.Tensor:
    """Random crop (side ``crop_scale``, uniform position) resized back, then rotated, per image.

    The crop window and rotation are one affine map from output to input coordinates (normalised to
    [-1, 1]): ``x_in = s R(theta) x_out + c`` with ``|c| <= 1 - s`` per axis. Pixels rotated in from outside
    the image take the nearest border value (no black wedges the policy would learn to read).
    """
    b = images.shape[0]
    s = spec.crop_scale
    theta = _uniform(b, -spec.rotate_deg, spec.rotate_deg, gen) * (math.pi / 180.0)
    cx = _uniform(b, -(1.0 - s), 1.0 - s, gen)
    cy = _uniform(b, -(1.0 - s), 1.0 - s, gen)
    cos, sin = torch.cos(theta) * s, torch.sin(theta) * s
    mat = torch.stack([torch.stack([cos, -sin, cx], -1), torch.stack([sin, cos, cy], -1)], 1)
    grid = F.affine_grid(mat.to(images.device, images.dtype), list(images.shape), align_corners=False)
    return F.grid_sample(images, grid, mode="bilinear", padding_mode="border", align_corners=False)


def photometric(images: torch.Tensor, spec: AugmentSpec, gen: torch.Generator | None) -> torch.Tensor:
    """Brightness, contrast and saturation jitter (in that fixed order), on ``[-1, 1]`` images, clamped.

    Brightness scales the image; contrast blends it with its mean grey level; saturation blends every
    pixel with its own grey value (the definitions of torchvision's ``adjust_*`` functions).
    """
    b = images.shape[0]
    dev, dt = images.device, images.dtype

    def factor(x: float) -> torch.Tensor:
        return _uniform(b, 1.0 - x, 1.0 + x, gen).to(dev, dt).view(b, 1, 1, 1)

    fb, fc, fs = factor(spec.brightness), factor(spec.contrast), factor(spec.saturation)
    x = (images + 1.0) * 0.5
    luma = torch.tensor(_LUMA, device=dev, dtype=dt).view(1, 3, 1, 1)
    if spec.brightness > 0:
        x = (x * fb).clamp(0.0, 1.0)
    if spec.contrast > 0:
        mean = (x * luma).sum(1, keepdim=True).mean((2, 3), keepdim=True)
        x = (mean + fc * (x - mean)).clamp(0.0, 1.0)
    if spec.saturation > 0:
        grey = (x * luma).sum(1, keepdim=True)
        x = (grey + fs * (x - grey)).clamp(0.0, 1.0)
    return x * 2.0 - 1.0


def augment(images: torch.Tensor, spec: AugmentSpec, gen: torch.Generator | None = None) -> torch.Tensor:
    """One camera's batch (B, 3, S, S) in ``[-1, 1]``, augmented by ``spec`` (unchanged when it does nothing)."""
    if images.dim() != 4 or images.shape[1] != 3:
        raise ValueError(f"images must be (B, 3, S, S), got {tuple(images.shape)}")
    if spec.geometric:
        images = geometric(images, spec, gen)
    if spec.photometric:
        images = photometric(images, spec, gen)
    return images


def augment_cameras(
    images: dict[str, torch.Tensor], recipe: str, gen: torch.Generator | None = None
) -> dict[str, torch.Tensor]:
    """Every camera of a batch augmented by the named recipe (cameras in sorted order, for reproducibility)."""
    if recipe not in RECIPES:
        raise InputError(f"unknown augmentation recipe {recipe!r}; choose one of {sorted(RECIPES)}")
    specs = RECIPES[recipe]
    return {c: augment(images[c], specs[c], gen) if c in specs else images[c] for c in sorted(images)}
