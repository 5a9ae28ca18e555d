"""Atomic file writes and the JSON encoding of numpy values, in one place.

A file is written to ``<name>.tmp`` beside its final path and moved over it with :func:`os.replace`,
which is atomic on POSIX: a reader (or a run resumed after a crash) sees the old file or the new
one, never half of one. Groups of files (safetensors + JSON) are committed in a fixed order by
:func:`commit`, so the JSON that describes the tensors is replaced last.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["json_default", "dumps", "write_text", "write_json", "save_tensors", "commit", "tmp_path", "append_jsonl"]


def json_default(o: Any) -> Any:
    """``json.dumps(default=...)`` for what mapvla writes: numpy arrays and scalars, tuples, paths, sets."""
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.integer, np.floating, np.bool_)):
        return o.item()
    if isinstance(o, (tuple, set, frozenset)):
        return list(o)
    if isinstance(o, os.PathLike):
        return os.fspath(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def dumps(obj: Any, indent: int | None = 2) -> str:
    return json.dumps(obj, indent=indent, default=json_default)


def tmp_path(path: str | os.PathLike) -> Path:
    path = Path(path)
    return path.with_name(path.name + ".tmp")


def commit(paths: Iterable[str | os.PathLike]) -> None:
    """Move each ``<path>.tmp`` over ``<path>``, in the order given."""
    for p in paths:
        os.replace(tmp_path(p), p)


def write_text(path: str | os.PathLike, text: str) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_path(path)
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)
    return path


def write_json(path: str | os.PathLike, obj: Any, indent: int | None = 2) -> Path:
    return write_text(path, dumps(obj, indent) + "\n")


def save_tensors(
    path: str | os.PathLike,
    tensors: Mapping[str, Any],
    metadata: Mapping[str, str] | None = None,
    *,
    commit_now: bool = True,
) -> Path:
    """Write a safetensors file (torch tensors or numpy arrays). With ``commit_now=False`` only the
    ``.tmp`` file is written, for a group committed later with :func:`commit`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_path(path)
    values = list(tensors.values())
    if values and isinstance(values[0], np.ndarray):
        from safetensors.numpy import save_file

        save_file({k: np.ascontiguousarray(v) for k, v in tensors.items()}, str(tmp), metadata=metadata)
    else:
        from safetensors.torch import save_file

        save_file({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, str(tmp), metadata=metadata)
    if commit_now:
        os.replace(tmp, path)
    return path


def append_jsonl(f, record: Mapping[str, Any]) -> None:
    """Append one record to an open text file and flush it to disk: what is written survives a crash."""
    f.write(json.dumps(record, default=json_default) + "\n")
    f.flush()
    os.fsync(f.fileno())
