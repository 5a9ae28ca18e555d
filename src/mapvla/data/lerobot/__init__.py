"""Demonstrations on disk in the LeRobotDataset v3.0 layout: a writer and a reader.

Layout of a dataset folder (what LeRobot 0.4+ reads; see ``docs/datasets.md`` for every field)::

    meta/info.json                                    codebase_version "v3.0", fps, features, path templates
    meta/stats.json                                   per-feature min/max/mean/std/count and q01..q99
    meta/tasks.parquet                                task (the instruction, pandas index) -> task_index
    meta/episodes/chunk-000/file-000.parquet          one row per episode: length, frame range, file indices,
                                                      video time ranges, per-episode stats (LeRobot's columns)
    data/chunk-XXX/file-XXX.parquet                   one row per frame (one parquet row group per episode)
    videos/<video key>/chunk-XXX/file-XXX.mp4         all episodes of a camera, back to back (h264)
    mapvla/dataset.json                               mapvla's own description (keys, encoder, measured PSNR)
    mapvla/episodes.parquet                           mapvla's per-episode metadata (suite, task id, seed...)
    mapvla/episodes/episode-000000.safetensors        optional per-frame extras: flattened simulator states...

The package is a facade over its parts, each with one topic:

============== ============================================================================
``paths``      path templates, file sizes, mapvla's own files; a folder's size and checksum
``keys``       :class:`KeyMap`: which dataset feature plays which role; detection from the features
``metadata``   ``meta/``: ``info.json``, the task table, the episodes table; :class:`EpisodeMeta`
``video``      :class:`VideoConfig`, encoding and decoding, PSNR, the shared mp4 of a camera
``stats``      per-feature statistics as LeRobot keeps them
``writer``     :class:`DatasetWriter`, :func:`write_dataset`
``reader``     :func:`open_dataset` -> :class:`DemoDataset`
``upgrade``    :func:`upgrade_dataset`: a dataset of an earlier mapvla format brought to the current one
``errors``     :class:`DatasetError`
============== ============================================================================

Images are stored in the policy's orientation (what :meth:`LiberoEnv.render` returns). The reader also reads
LeRobot v3.0 datasets made elsewhere (for example LIBERO in LeRobot format: ``observation.images.image`` /
``observation.images.wrist_image``), mapping their keys onto mapvla's roles with a :class:`KeyMap` (detected
from the features, or given).
"""

from mapvla.data.lerobot.errors import DatasetError
from mapvla.data.lerobot.keys import KEY_CANDIDATES, LIBERO_LEROBOT_KEYS, MAPVLA_KEYS, KeyMap, detect_keys
from mapvla.data.lerobot.metadata import (
    ACTION_NAMES,
    COL_META,
    COL_SEED,
    COL_STAGE_NAMES,
    COL_SUCCESS,
    COL_SUITE,
    COL_TASK_ID,
    DEFAULT_FEATURES,
    STATE_NAMES,
    EpisodeMeta,
)
from mapvla.data.lerobot.paths import (
    CHUNKS_SIZE,
    CODEBASE_VERSION,
    DATA_FILE_MB,
    DATA_PATH,
    DEFAULT_FPS,
    EPISODES_PATH,
    EXTRAS_PATH,
    INFO_PATH,
    MAPVLA_EPISODES_PATH,
    MAPVLA_FORMAT_VERSION,
    MAPVLA_INFO_PATH,
    STATS_PATH,
    TASKS_PATH,
    VIDEO_FILE_MB,
    VIDEO_PATH,
    dataset_bytes,
    dataset_checksum,
)
from mapvla.data.lerobot.reader import DemoDataset, open_dataset
from mapvla.data.lerobot.stats import QUANTILES
from mapvla.data.lerobot.upgrade import upgrade_dataset
from mapvla.data.lerobot.video import VideoConfig, decode_video, encode_video, psnr
from mapvla.data.lerobot.writer import DatasetWriter, write_dataset

__all__ = [
    "ACTION_NAMES",
    "CHUNKS_SIZE",
    "CODEBASE_VERSION",
    "COL_META",
    "COL_SEED",
    "COL_STAGE_NAMES",
    "COL_SUCCESS",
    "COL_SUITE",
    "COL_TASK_ID",
    "DATA_FILE_MB",
    "DATA_PATH",
    "DEFAULT_FEATURES",
    "DEFAULT_FPS",
    "EPISODES_PATH",
    "EXTRAS_PATH",
    "INFO_PATH",
    "KEY_CANDIDATES",
    "LIBERO_LEROBOT_KEYS",
    "MAPVLA_EPISODES_PATH",
    "MAPVLA_FORMAT_VERSION",
    "MAPVLA_INFO_PATH",
    "MAPVLA_KEYS",
    "QUANTILES",
    "STATE_NAMES",
    "STATS_PATH",
    "TASKS_PATH",
    "VIDEO_FILE_MB",
    "VIDEO_PATH",
    "DatasetError",
    "DatasetWriter",
    "DemoDataset",
    "EpisodeMeta",
    "KeyMap",
    "VideoConfig",
    "dataset_bytes",
    "dataset_checksum",
    "decode_video",
    "detect_keys",
    "encode_video",
    "open_dataset",
    "psnr",
    "upgrade_dataset",
    "write_dataset",
]
