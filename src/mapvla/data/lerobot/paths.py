"""Where everything lives in a dataset folder: LeRobot v3.0's path templates and sizes, mapvla's own files,
and the size and checksum of a folder's files."""

from __future__ import annotations

import hashlib
import os
from collections.abc import Sequence
from pathlib import Path

__all__ = [
    "CODEBASE_VERSION",
    "DEFAULT_FPS",
    "CHUNKS_SIZE",
    "DATA_FILE_MB",
    "VIDEO_FILE_MB",
    "DATA_PATH",
    "VIDEO_PATH",
    "EPISODES_PATH",
    "INFO_PATH",
    "STATS_PATH",
    "TASKS_PATH",
    "MAPVLA_INFO_PATH",
    "MAPVLA_EPISODES_PATH",
    "EXTRAS_PATH",
    "MAPVLA_FORMAT_VERSION",
    "dataset_bytes",
    "dataset_checksum",
]

CODEBASE_VERSION = "v3.0"
DEFAULT_FPS = 20
CHUNKS_SIZE = 1000  # files per chunk folder
DATA_FILE_MB = 100  # a data parquet file is closed once it holds about this much
VIDEO_FILE_MB = 500  # a video file is closed once it holds about this much
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
MAPVLA_INFO_PATH = "mapvla/dataset.json"
#: mapvla's per-episode metadata (suite, task id, seed, success, stage names, meta), one row per episode.
#: Kept out of ``meta/episodes``: LeRobot reads all episode files as one table and refuses files whose
#: columns differ, and the files it appends have only its own columns.
MAPVLA_EPISODES_PATH = "mapvla/episodes.parquet"
EXTRAS_PATH = "mapvla/episodes/episode-{episode_index:06d}.safetensors"
#: 1: mapvla's per-episode columns inside ``meta/episodes``, per-episode statistics without quantiles;
#: 2: those columns in :data:`MAPVLA_EPISODES_PATH` and ``meta/episodes`` exactly as LeRobot writes it.
#: The reader reads both.
MAPVLA_FORMAT_VERSION = 2

#: What :func:`dataset_checksum` leaves out: the collection's working folder and its logs.
_CHECKSUM_EXCLUDE = ("mapvla/staging", "mapvla/manifest.json", "mapvla/attempts.json")


def _dataset_files(root: Path, exclude: Sequence[str]) -> list[Path]:
    """Every file under ``root`` in a fixed order, without hidden files, ``*.tmp`` and ``exclude``."""
    out = []
    for dirpath, dirnames, filenames in os.walk(root):
        rel = Path(dirpath).relative_to(root)
        keep = []
        for d in sorted(dirnames):
            if not d.startswith(".") and (rel / d).as_posix() not in exclude:
                keep.append(d)
        dirnames[:] = keep  # os.walk descends only into what is left here
        for fn in sorted(filenames):
            if fn.startswith(".") or fn.endswith(".tmp") or (rel / fn).as_posix() in exclude:
                continue
            out.append(Path(dirpath) / fn)
    return out


def dataset_bytes(root: str | os.PathLike, exclude: Sequence[str] = ("mapvla/staging",)) -> int:
    """Total size of a dataset's files (the collection staging folder excluded)."""
    root = Path(root)
    return sum(p.stat().st_size for p in _dataset_files(root, exclude))


def dataset_checksum(root: str | os.PathLike, exclude: Sequence[str] = _CHECKSUM_EXCLUDE) -> str:
    """sha256 over the relative paths and contents of a dataset's files (the collection's staging folder and
    logs excluded: the checksum identifies the data)."""
    root = Path(root)
    h = hashlib.sha256()
    for p in _dataset_files(root, exclude):
        rel = p.relative_to(root).as_posix()
        h.update(rel.encode() + b"\0")
        with open(p, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        h.update(b"\0")
    return h.hexdigest()
