"""Input checks for trajectories and index arrays, shared by the offline and online halves.

Each check returns the validated array and raises :class:`~mapvla.shared.errors.InputError` (a
``ValueError``) with a message that names where the bad value came from (``where``) and what was wrong.
"""

from __future__ import annotations

import math
import numbers

import numpy as np

from mapvla.shared.errors import InputError


def valid_noise_scale(x) -> bool:
    """Whether ``x`` can be a flow noise scale: a real number (not a bool), finite and >= 0. The one test behind
    every check of the setting (prompt tuning, the online config, the evaluation's variants, the command line)."""
    return not isinstance(x, bool) and isinstance(x, numbers.Real) and math.isfinite(x) and x >= 0


def check_trajectory(x, where: str = "states", *, min_len: int = 1) -> np.ndarray:
    """Return ``x`` as a C-contiguous float64 ``(T, D)`` array; raise ``ValueError`` naming ``where`` when it
    is not 2-D, has fewer than ``min_len`` rows or no columns, or holds NaN/inf."""
    arr = np.asarray(x)
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.bool_)):
        raise InputError(f"{where}: expected a numeric array, got dtype {arr.dtype}")
    if arr.ndim != 2:
        raise InputError(f"{where}: expected a 2-D (T, D) array, got shape {arr.shape}")
    if arr.shape[0] < min_len:
        what = "empty (0 steps)" if arr.shape[0] == 0 else f"only {arr.shape[0]} step(s)"
        raise InputError(f"{where}: {what}; at least {min_len} needed")
    if arr.shape[1] == 0:
        raise InputError(f"{where}: has 0 columns (shape {arr.shape})")
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        row = int(np.argwhere(~np.isfinite(arr))[0][0])
        raise InputError(f"{where}: non-finite value (NaN or inf) at step {row}")
    return arr


def check_demos(demos, where: str = "demos", *, min_len: int = 1) -> list[np.ndarray]:
    """Check a task's demonstrations: a non-empty list of finite ``(T_i, D)`` arrays with one ``D``."""
    if isinstance(demos, np.ndarray) and demos.ndim == 2:
        raise InputError(f"{where}: expected a list of (T, D) arrays, got one array of shape {demos.shape}")
    demos = list(demos)
    if not demos:
        raise InputError(f"{where}: no demonstrations")
    out = [check_trajectory(d, f"{where}[{i}]", min_len=min_len) for i, d in enumerate(demos)]
    dim = out[0].shape[1]
    for i, d in enumerate(out):
        if d.shape[1] != dim:
            raise InputError(f"{where}[{i}]: has {d.shape[1]} state columns but {where}[0] has {dim}")
    return out


def check_positive(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise InputError(f"{name} must be a real number, got {value!r}")
    v = float(value)
    if not math.isfinite(v) or v <= 0:
        raise InputError(f"{name} must be finite and > 0, got {value!r}")
    return v


def check_index_array(x, where: str) -> np.ndarray:
    """A 1-D integer array (integral floats accepted); raise ``ValueError`` naming ``where`` otherwise."""
    arr = np.asarray(x)
    if arr.ndim != 1:
        raise InputError(f"{where}: expected a 1-D array of integers, got shape {arr.shape}")
    if arr.size == 0:
        return arr.astype(np.int64)
    if np.issubdtype(arr.dtype, np.integer):
        return arr.astype(np.int64)
    if np.issubdtype(arr.dtype, np.floating):
        if not np.all(np.isfinite(arr)) or not np.all(arr == np.round(arr)):
            raise InputError(f"{where}: expected integers, got non-integral values")
        return arr.astype(np.int64)
    raise InputError(f"{where}: expected integers, got dtype {arr.dtype}")
