"""Pre- and post-processing of the built-in policy: tokenizer, normaliser, images.

The tokenizer needs no download: words (lower-cased, split on non-letters) are hashed into a fixed vocabulary
with a stable hash, so any instruction, with words never seen in training, maps to valid tokens.
"""

from __future__ import annotations

import functools
import re
import zlib
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

PAD_ID = 0
_WORD = re.compile(r"[a-z0-9]+")


class HashTokenizer:
    """Word-level tokenizer with a hashed vocabulary (ids 1..vocab_size-1; 0 is padding)."""

    def __init__(self, vocab_size: int, max_len: int):
        if vocab_size < 2:
            raise ValueError("vocab_size must be >= 2")
        self.vocab_size = vocab_size
        self.max_len = max_len

    def words(self, text: str) -> list[str]:
        return _WORD.findall(text.lower())

    def token_id(self, word: str) -> int:
        return 1 + zlib.crc32(word.encode()) % (self.vocab_size - 1)

    def __call__(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        ids = torch.full((len(texts), self.max_len), PAD_ID, dtype=torch.long)
        for b, text in enumerate(texts):
            toks = [self.token_id(w) for w in self.words(text)][: self.max_len]
            if toks:
                ids[b, : len(toks)] = torch.tensor(toks)
        return ids, ids != PAD_ID


@dataclass
class Normalizer:
    """Per-dimension mean/std normalisation (std floored so constant dimensions stay finite)."""

    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def fit(cls, x: np.ndarray, min_std: float = 1e-2) -> Normalizer:
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or len(x) == 0:
            raise ValueError(f"need a non-empty (N, D) array to fit a normaliser, got shape {x.shape}")
        return cls(x.mean(0).astype(np.float32), np.maximum(x.std(0), min_std).astype(np.float32))

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - torch.as_tensor(self.mean, device=x.device)) / torch.as_tensor(self.std, device=x.device)

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        return x * torch.as_tensor(self.std, device=x.device) + torch.as_tensor(self.mean, device=x.device)


def images_to_tensor(images: np.ndarray | torch.Tensor, size: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """(B, H, W, 3) uint8 -> (B, 3, size, size) float in [-1, 1], area-resized when H != size."""
    t = torch.as_tensor(np.ascontiguousarray(images) if isinstance(images, np.ndarray) else images)
    if t.dim() != 4 or t.shape[-1] != 3:
        raise ValueError(f"images must be (B, H, W, 3), got {tuple(t.shape)}")
    t = t.to(device).permute(0, 3, 1, 2).float().div_(127.5).sub_(1.0)
    if t.shape[-1] != size or t.shape[-2] != size:
        t = F.interpolate(t, size=(size, size), mode="area")
    return t


def resize_uint8(images: np.ndarray, size: int) -> np.ndarray:
    """(N, H, W, 3) uint8 -> (N, size, size, 3) uint8 with the same area resize the policy applies online."""
    if images.shape[1] == size and images.shape[2] == size:
        return images
    out = np.empty((len(images), size, size, 3), dtype=np.uint8)
    for s in range(0, len(images), 4096):
        t = images_to_tensor(images[s : s + 4096], size)
        out[s : s + 4096] = ((t + 1.0) * 127.5).round().clamp(0, 255).byte().permute(0, 2, 3, 1).numpy()
    return out


def frame_resize(size: int) -> Callable[[np.ndarray], np.ndarray]:
    """The stored-frame transform of a pi0tiny policy of input ``size``: :func:`resize_uint8`, the area resize
    :func:`images_to_tensor` applies online (up to uint8 rounding)."""
    return functools.partial(resize_uint8, size=int(size))
