"""Feature statistics as LeRobot keeps them: per feature ``min``, ``max``, ``mean``, ``std``, ``count`` and the
quantiles ``q01`` .. ``q99``; images per channel over pixels scaled to [0, 1], shaped ``(3, 1, 1)``."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

__all__ = ["QUANTILES", "numeric_stats", "image_sample", "image_stats", "jsonable", "psnr_summary"]

QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}


def numeric_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """Statistics of ``(T,)`` or ``(T, D)`` values along the frame axis; a ``(T,)`` input gives ``(1,)``
    shaped statistics (LeRobot's shape for its scalar features)."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    out = {
        "min": x.min(0),
        "max": x.max(0),
        "mean": x.mean(0),
        "std": x.std(0),
        "count": np.array([len(x)]),
    }
    for name, q in QUANTILES.items():
        out[name] = np.quantile(x, q, axis=0)
    return out


def image_sample(frames_iter: Iterable[np.ndarray], stride: int) -> np.ndarray:
    """A few frames (every ``stride``-th), 4x subsampled, as (N, 3) uint8 pixels for image statistics."""
    pix = [f[::4, ::4].reshape(-1, 3) for i, f in enumerate(frames_iter) if i % stride == 0]
    return np.concatenate(pix) if pix else np.zeros((0, 3), np.uint8)


def image_stats(pixels: np.ndarray, count: int, quantiles: bool) -> dict[str, np.ndarray]:
    """LeRobot's image statistics: per channel over pixels scaled to [0, 1], shaped (3, 1, 1); ``count`` is
    the number of frames the pixels were sampled from."""
    x = pixels.astype(np.float64) / 255.0
    out = {
        "min": x.min(0),
        "max": x.max(0),
        "mean": x.mean(0),
        "std": x.std(0),
    }
    if quantiles:
        for name, q in QUANTILES.items():
            out[name] = np.quantile(x, q, axis=0)
    out = {k: v.reshape(3, 1, 1) for k, v in out.items()}
    out["count"] = np.array([count])
    return out


def jsonable(stats: dict) -> dict:
    """``{feature: {stat: array}}`` as nested lists (``meta/stats.json``)."""
    return {k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in stats.items()}


def psnr_summary(values: list[float]) -> dict:
    """Number of episodes, and the mean and minimum of the finite PSNR values among them."""
    v = np.asarray([x for x in values if np.isfinite(x)], dtype=np.float64)
    if len(v) == 0:
        return {"episodes": len(values)}
    return {"episodes": len(values), "mean": float(v.mean()), "min": float(v.min())}
