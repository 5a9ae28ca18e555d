"""Demonstrations: the in-memory :class:`Episode` and its file formats (LeRobot v3.0 datasets, LIBERO HDF5)."""

from mapvla.data.episode import Episode, EpisodeError
from mapvla.data.lerobot import (
    LIBERO_LEROBOT_KEYS,
    MAPVLA_KEYS,
    DatasetError,
    DatasetWriter,
    DemoDataset,
    EpisodeMeta,
    KeyMap,
    VideoConfig,
    open_dataset,
    write_dataset,
)

__all__ = [
    "LIBERO_LEROBOT_KEYS",
    "MAPVLA_KEYS",
    "DatasetError",
    "DatasetWriter",
    "DemoDataset",
    "Episode",
    "EpisodeError",
    "EpisodeMeta",
    "KeyMap",
    "VideoConfig",
    "open_dataset",
    "write_dataset",
]
