"""Memory-aware prompt ensembling: blend the memory-prompt and base-prompt action chunks.

With ``d_mem = ||A_mem - A_ref||^2`` and ``d_base = ||A_base - A_ref||^2`` (squared L2 over the whole
``(H, A)`` chunk, ``A_ref`` the retrieved demonstration's actions),

    alpha = exp(-d_mem / T) / (exp(-d_mem / T) + exp(-d_base / T)) = sigmoid((d_base - d_mem) / T),
    A     = alpha * A_mem + (1 - alpha) * A_base.

The logistic form is what is computed: it never divides 0 by 0 when both distances are large, gives
exactly 0.5 for equal distances, and saturates to exactly 0 or 1.

Option (not the paper's; off by default): ``scale``, one positive value per action dimension, measures both
distances in units of it (``||(A - A_ref) / scale||^2``), e.g. the demonstrations' per-dimension action std,
so that a dimension with a large range (the gripper, +-1) does not decide alpha on its own.
"""

from __future__ import annotations

import math
import numbers

import numpy as np


def _as_chunks(x, name: str) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim not in (2, 3):
        raise ValueError(f"ensemble: {name} must be an (H, A) chunk or a (B, H, A) batch, got shape {arr.shape}")
    if 0 in arr.shape:
        raise ValueError(f"ensemble: {name} is empty (shape {arr.shape})")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"ensemble: {name} has a non-finite value (NaN or inf)")
    return arr


def stable_sigmoid(x) -> np.ndarray:
    """``1 / (1 + exp(-x))`` without overflow; exactly 0.5 at 0, exactly 0 / 1 far out."""
    x = np.asarray(x, dtype=np.float64)
    e = np.exp(-np.abs(x))
    return np.where(x >= 0, 1.0 / (1.0 + e), e / (1.0 + e))


def chunk_sq_distance(a, b) -> np.ndarray:
    """Squared L2 distance over the last two axes (``(H, A)`` chunks, optional leading batch axis)."""
    d = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    return np.einsum("...ij,...ij->...", d, d)


def _logit(a_mem: np.ndarray, a_base: np.ndarray, a_ref: np.ndarray, temperature: float) -> np.ndarray:
    """``(d_base - d_mem) / T`` per chunk, robust to squared distances that overflow float64."""
    with np.errstate(over="ignore", invalid="ignore"):
        d_mem = chunk_sq_distance(a_mem, a_ref)
        d_base = chunk_sq_distance(a_base, a_ref)
        diff = np.asarray(d_base - d_mem, dtype=np.float64)
    bad = ~np.isfinite(diff)
    if np.any(bad):  # squares overflowed: redo those chunks with everything divided by their largest value
        ref = np.broadcast_to(a_ref, a_mem.shape)
        m, b, r = (np.reshape(v, (-1,) + v.shape[-2:]) for v in (a_mem, a_base, ref))
        flat = np.reshape(bad, -1)
        fixed = np.reshape(diff, -1).copy()
        for k in np.flatnonzero(flat):
            s = float(max(np.abs(m[k]).max(), np.abs(b[k]).max(), np.abs(r[k]).max()))
            dd = float(chunk_sq_distance(b[k] / s, r[k] / s) - chunk_sq_distance(m[k] / s, r[k] / s))
            # dd * s^2, which may be +-inf: the logistic then saturates to exactly 0 or 1
            fixed[k] = 0.0 if dd == 0.0 else math.copysign(math.inf, dd) if s * s == math.inf else dd * s * s
        diff = np.reshape(fixed, diff.shape)
    with np.errstate(over="ignore"):
        return diff / temperature


def _as_scale(scale, action_dim: int) -> np.ndarray:
    arr = np.asarray(scale, dtype=np.float64)
    if arr.shape != (action_dim,):
        raise ValueError(f"ensemble: scale must have one value per action dimension ({action_dim},), got {arr.shape}")
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ValueError(f"ensemble: scale must be finite and > 0 in every dimension, got {arr.tolist()}")
    return arr


def ensemble(a_mem, a_base, a_ref, temperature: float = 1.0, scale=None) -> tuple[np.ndarray, float | np.ndarray]:
    """Blend two action chunks by their agreement with the retrieved demonstration's actions.

    ``a_mem``, ``a_base``: ``(H, A)`` chunks (memory-prompt and base-prompt predictions) or ``(B, H, A)``
    batches; ``a_ref``: the reference chunk, the same shape (or one ``(H, A)`` chunk for a whole batch).
    ``temperature`` ``T > 0`` divides the distances (the paper uses 1); ``scale`` (``(A,)``, > 0; None: the
    paper's plain distance) divides every action dimension before the distances. Returns ``(action, alpha)``:
    ``alpha`` is a float for one chunk and a ``(B,)`` array for a batch; ``action`` has ``a_mem``'s shape.
    """
    m = _as_chunks(a_mem, "a_mem")
    b = _as_chunks(a_base, "a_base")
    r = _as_chunks(a_ref, "a_ref")
    if m.shape != b.shape:
        raise ValueError(f"ensemble: a_mem has shape {m.shape} but a_base has shape {b.shape}")
    if r.shape != m.shape and not (m.ndim == 3 and r.shape == m.shape[1:]):
        raise ValueError(
            f"ensemble: a_ref has shape {r.shape}, expected {m.shape}" + (f" or {m.shape[1:]}" if m.ndim == 3 else "")
        )
    if isinstance(temperature, bool) or not isinstance(temperature, numbers.Real):
        raise ValueError(f"ensemble: temperature must be a real number, got {temperature!r}")
    t = float(temperature)
    if not math.isfinite(t) or t <= 0:
        raise ValueError(f"ensemble: temperature must be finite and > 0, got {temperature!r}")
    if scale is None:
        alpha = stable_sigmoid(_logit(m, b, r, t))
    else:
        sc = _as_scale(scale, m.shape[-1])
        alpha = stable_sigmoid(_logit(m / sc, b / sc, r / sc, t))
    w = alpha[..., None, None]
    action = w * m + (1.0 - w) * b
    if m.ndim == 2:
        return action, float(alpha)
    return action, alpha
