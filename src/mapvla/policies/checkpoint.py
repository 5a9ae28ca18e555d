"""Policy checkpoints: a folder with ``model.safetensors`` and ``config.json``. Never pickles.

``config.json`` holds ``{"format": "mapvla-policy", "format_version": 1, "policy": <name>, "config": {...},
"normalization": {"state": {"mean", "std"}, "action": {...}}, "training": {...}}``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch
from safetensors.torch import load_file

from mapvla.shared.errors import InputError
from mapvla.shared.io import commit, dumps, save_tensors

FORMAT = "mapvla-policy"
FORMAT_VERSION = 1
WEIGHTS = "model.safetensors"
CONFIG = "config.json"


class CheckpointError(InputError):
    """A checkpoint that is missing, truncated, from another format, or does not match its config."""


def save_checkpoint(
    path: str | os.PathLike,
    policy_name: str,
    config: dict,
    state_dict: dict[str, torch.Tensor],
    normalization: dict[str, dict[str, list[float]]],
    training: dict | None = None,
) -> Path:
    """Write atomically (temp files, then rename: weights first, ``config.json`` last) so an interrupted
    save never leaves a half checkpoint."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "policy": policy_name,
        "config": config,
        "normalization": normalization,
        "training": training or {},
    }
    save_tensors(path / WEIGHTS, state_dict, commit_now=False)
    (path / CONFIG).with_name(CONFIG + ".tmp").write_text(dumps(meta, 2), encoding="utf-8")
    commit([path / WEIGHTS, path / CONFIG])
    return path


def read_checkpoint_meta(path: str | os.PathLike) -> dict:
    path = Path(path)
    cfg = path / CONFIG
    if not path.is_dir():
        raise CheckpointError(f"{path}: not a checkpoint folder (expected {CONFIG} and {WEIGHTS} inside)")
    if not cfg.is_file():
        raise CheckpointError(f"{path}: missing {CONFIG}")
    try:
        meta = json.loads(cfg.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{cfg}: not valid JSON ({e})") from e
    if not isinstance(meta, dict):
        raise CheckpointError(f"{cfg}: expected a JSON object")
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{cfg}: field 'format' is {meta.get('format')!r}, expected {FORMAT!r}")
    if meta.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{cfg}: field 'format_version' is {meta.get('format_version')!r}; this mapvla reads {FORMAT_VERSION}"
        )
    for key in ("policy", "config", "normalization"):
        if key not in meta:
            raise CheckpointError(f"{cfg}: missing field {key!r}")
    for which in ("state", "action"):
        norm = meta["normalization"].get(which)
        if not isinstance(norm, dict) or "mean" not in norm or "std" not in norm:
            raise CheckpointError(f"{cfg}: field 'normalization.{which}' needs 'mean' and 'std'")
    return meta


def read_checkpoint_weights(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    w = Path(path) / WEIGHTS
    if not w.is_file():
        raise CheckpointError(f"{path}: missing {WEIGHTS}")
    try:
        return load_file(str(w))
    except Exception as e:  # safetensors raises its own error types for truncated/corrupt files
        raise CheckpointError(f"{w}: cannot read weights ({e})") from e


def check_state_dict(expected: dict[str, torch.Tensor], got: dict[str, torch.Tensor], where: str) -> None:
    missing = sorted(set(expected) - set(got))
    unexpected = sorted(set(got) - set(expected))
    if missing or unexpected:
        raise CheckpointError(
            f"{where}: weights do not match the config: missing {missing[:5]}, unexpected {unexpected[:5]}"
        )
    for k, v in expected.items():
        if tuple(v.shape) != tuple(got[k].shape):
            raise CheckpointError(
                f"{where}: tensor {k!r} has shape {tuple(got[k].shape)}, config expects {tuple(v.shape)}"
            )
