"""Writing episodes into a LeRobot v3.0 dataset folder: :class:`DatasetWriter` and :func:`write_dataset`.

Frames are written as they come (``observation.state`` etc. as fixed-size float32 lists, scalar columns as
scalars, one parquet row group per episode), each episode's video is encoded separately (so it starts on a key
frame) and its packets are copied, time-shifted, into the camera's shared mp4, as LeRobot concatenates
episode videos. ``info.json`` is written last: a folder whose writing was interrupted is not a dataset.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from mapvla.data.episode import Episode
from mapvla.data.lerobot.errors import DatasetError
from mapvla.data.lerobot.keys import MAPVLA_KEYS, KeyMap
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
    write_episodes_table,
    write_mapvla_episodes,
    write_tasks,
)
from mapvla.data.lerobot.paths import (
    CHUNKS_SIZE,
    CODEBASE_VERSION,
    DATA_FILE_MB,
    DATA_PATH,
    DEFAULT_FPS,
    EXTRAS_PATH,
    INFO_PATH,
    MAPVLA_EPISODES_PATH,
    MAPVLA_FORMAT_VERSION,
    MAPVLA_INFO_PATH,
    STATS_PATH,
    VIDEO_FILE_MB,
    VIDEO_PATH,
    dataset_bytes,
)
from mapvla.data.lerobot.stats import image_sample, image_stats, jsonable, numeric_stats, psnr_summary
from mapvla.data.lerobot.video import (
    DEFAULT_VIDEO,
    VideoConfig,
    VideoSink,
    decode_video,
    encode_video,
    iter_frames,
    psnr,
)
from mapvla.shared.io import write_json
from mapvla.shared.schema import ACTION_DIM, CAMERAS, STATE_DIM

__all__ = ["DatasetWriter", "write_dataset"]


def _vector_column(arr: np.ndarray, dtype: pa.DataType | None = None) -> pa.Array:
    arr = np.ascontiguousarray(arr)
    dtype = pa.float32() if dtype is None else dtype
    return pa.FixedSizeListArray.from_arrays(pa.array(arr.reshape(-1), type=dtype), arr.shape[1])


class DatasetWriter:
    """Write episodes into a LeRobot v3.0 dataset folder, one at a time.

    ``cameras``: mapvla camera names to store (default: those of the first episode, in :data:`CAMERAS` order).
    ``mapvla_extras=False`` writes a plain LeRobot dataset (state, action, cameras only; no ``mapvla/`` files).
    Otherwise mapvla's per-episode metadata goes to ``mapvla/episodes.parquet`` and per-frame extras to
    ``mapvla/episodes/``; ``meta/`` holds exactly what LeRobot writes, so that LeRobot can append to the dataset.
    State and action sizes are those of the first episode.
    ``overwrite=True`` replaces an existing dataset in ``root`` (its ``meta``, ``data``, ``videos`` and
    ``mapvla/episodes``); other content of ``root`` (e.g. a collection's ``mapvla/staging``) is left alone.
    ``info.json`` is written last, by :meth:`close`: a folder whose writing was interrupted is not a dataset.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        fps: int = DEFAULT_FPS,
        cameras: Sequence[str] | None = None,
        keys: KeyMap = MAPVLA_KEYS,
        video: VideoConfig = DEFAULT_VIDEO,
        robot_type: str | None = "panda",
        mapvla_extras: bool = True,
        overwrite: bool = False,
        description: dict | None = None,
        data_file_mb: float = DATA_FILE_MB,
        video_file_mb: float = VIDEO_FILE_MB,
    ):
        self.root = Path(root)
        self.fps = int(fps)
        self.keys = keys
        self.video = video
        self.robot_type = robot_type
        self.extras_on = mapvla_extras
        self.description = dict(description or {})
        self.data_file_mb, self.video_file_mb = data_file_mb, video_file_mb
        self._cameras = None if cameras is None else tuple(cameras)
        if self._cameras is not None:
            unknown = [c for c in self._cameras if c not in keys.camera_keys]
            if unknown:
                raise DatasetError(f"{self.root}: camera(s) {unknown} have no key in the key map {keys.camera_keys}")
        self._prepare_root(overwrite)
        self._tmp = Path(tempfile.mkdtemp(prefix=".writing-", dir=self.root))
        self._tasks: dict[str, int] = {}
        self._episodes: list[dict] = []
        self._mapvla_rows: list[dict] = []  # mapvla's per-episode columns (MAPVLA_EPISODES_PATH)
        self._dims: tuple[int, int] | None = None  # (state, action) sizes, from the first episode
        self._features: dict[str, dict] | None = None
        self._image_shape: dict[str, tuple[int, int]] = {}
        self._columns: dict[str, list[np.ndarray]] = {}
        self._pixels: dict[str, list[np.ndarray]] = {}
        self._frames = 0
        self._pq: pq.ParquetWriter | None = None
        self._data_chunk, self._data_file, self._data_bytes = 0, -1, 0
        self._sinks: dict[str, VideoSink] = {}
        self._psnr: dict[str, list[float]] = {}
        self._closed = False

    # ------------------------------------------------------------------ setup
    def _prepare_root(self, overwrite: bool) -> None:
        root = self.root
        if root.exists() and not root.is_dir():
            raise DatasetError(f"{root}: exists and is not a directory")
        owned = [
            root / "meta",
            root / "data",
            root / "videos",
            root / "mapvla" / "episodes",
            root / MAPVLA_EPISODES_PATH,
            root / MAPVLA_INFO_PATH,
        ]
        if any(p.exists() for p in owned):
            if not overwrite:
                raise DatasetError(f"{root}: already holds a dataset (pass overwrite=True to replace it)")
            for p in owned:
                if p.is_dir():
                    shutil.rmtree(p)
                elif p.exists():
                    p.unlink()
        root.mkdir(parents=True, exist_ok=True)

    @property
    def cameras(self) -> tuple[str, ...]:
        return self._cameras or ()

    @property
    def num_episodes(self) -> int:
        return len(self._episodes)

    def _define_features(self, ep: Episode, videos: dict | None) -> None:
        k = self.keys
        if self._cameras is None:
            have = set(ep.images or {}) | set(videos or {})
            self._cameras = tuple(c for c in CAMERAS if c in have and c in k.camera_keys) + tuple(
                sorted(c for c in have if c not in CAMERAS and c in k.camera_keys)
            )
        ds, da = self._dims
        feats: dict[str, dict] = {  # LIBERO's names where the sizes are LIBERO's
            k.state: {"dtype": "float32", "shape": [ds], "names": list(STATE_NAMES) if ds == STATE_DIM else None},
            k.action: {"dtype": "float32", "shape": [da], "names": list(ACTION_NAMES) if da == ACTION_DIM else None},
        }
        if self.extras_on:
            for role, names in [
                ("eef_pos", ["x", "y", "z"]),
                ("eef_quat", ["qx", "qy", "qz", "qw"]),
                ("gripper_qpos", ["q0", "q1"]),
            ]:
                key = getattr(k, role)
                if key is not None and getattr(ep, role) is not None:
                    feats[key] = {"dtype": "float32", "shape": [len(names)], "names": names}
            if k.stage is not None:
                feats[k.stage] = {"dtype": "int64", "shape": [1], "names": None}
        for cam in self._cameras:
            h, w = self._camera_shape(ep, videos, cam)
            self._image_shape[cam] = (h, w)
            feats[k.camera_keys[cam]] = {
                "dtype": "video",
                "shape": [h, w, 3],
                "names": ["height", "width", "channels"],
                "info": None,  # filled in by close() from what was encoded
            }
        feats.update({n: dict(v) for n, v in DEFAULT_FEATURES.items()})
        self._features = feats

    def _camera_shape(self, ep: Episode, videos: dict | None, cam: str) -> tuple[int, int]:
        if videos and cam in videos:
            import av

            with av.open(str(videos[cam])) as c:
                s = c.streams.video[0]
                return int(s.height), int(s.width)
        if ep.images and cam in ep.images:
            return tuple(int(v) for v in ep.images[cam].shape[1:3])
        raise DatasetError(f"{self.root}: episode {len(self._episodes)} has no {cam!r} images")

    # ------------------------------------------------------------------ episodes
    def add_episode(
        self,
        ep: Episode,
        *,
        videos: dict[str, str | os.PathLike] | None = None,
        extras: dict[str, np.ndarray] | None = None,
    ) -> int:
        """Append one episode; returns its episode index.

        ``videos`` maps camera -> an already encoded mp4 of this episode (one frame per step, as
        :func:`encode_video` writes; copied without re-encoding), else ``ep.images`` are encoded.
        ``extras`` are per-frame arrays (first axis ``T``, e.g. ``sim_states``) saved to
        ``mapvla/episodes/episode-XXXXXX.safetensors``. ``ep.meta`` keys ``seed`` and ``success`` go to their
        own columns; the whole ``ep.meta`` is stored as JSON.
        """
        if self._closed:
            raise DatasetError(f"{self.root}: writer is closed")
        index = len(self._episodes)
        where = f"{self.root}: episode {index}"
        if self._dims is None:
            ep.validate(where, state_dim=None, action_dim=None)
            self._dims = (int(ep.states.shape[1]), int(ep.actions.shape[1]))
        ep.validate(where, state_dim=self._dims[0], action_dim=self._dims[1])
        if self._features is None:
            self._define_features(ep, videos)
        t = len(ep)
        for name, arr in (extras or {}).items():
            if len(arr) != t:
                raise DatasetError(f"{where}: extra {name!r} has {len(arr)} frames, the episode has {t}")
        task_index = self._tasks.setdefault(ep.instruction, len(self._tasks))
        row: dict = {"episode_index": index, "tasks": [ep.instruction], "length": t}

        # videos first (they can fail on bad input; nothing of the episode is written until they pass)
        video_rows, pixels = {}, {}
        for cam in self.cameras:
            src, made = self._episode_video(ep, videos, cam, index, where)
            pixels[cam] = image_sample(iter_frames(src, 0.0, None, self.fps), max(1, t // 32))
            if made and ep.images is not None:
                self._measure_psnr(ep.images[cam], src, cam, ep)
            elif isinstance((ep.meta.get("psnr_db") or {}).get(cam), int | float):
                self._psnr.setdefault(cam, []).append(float(ep.meta["psnr_db"][cam]))  # measured when encoded
            sink = self._sinks.get(cam)
            if sink is None:
                sink = self._sinks[cam] = VideoSink(
                    self.root, self.keys.camera_keys[cam], self.fps, self.video_file_mb, CHUNKS_SIZE
                )
            video_rows.update(sink.append(src, t, f"{where} camera {cam!r}"))
            if made:
                os.unlink(src)

        cols = self._frame_columns(ep, index, task_index, where)
        table = pa.table(cols)
        self._write_frames(table)
        row.update({"data/chunk_index": self._data_chunk, "data/file_index": self._data_file})
        row.update({"dataset_from_index": self._frames, "dataset_to_index": self._frames + t})
        row.update(video_rows)
        row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
        self._frames += t

        ep_stats = {}
        for name, arr in cols.items():
            ft = self._features[name]
            values = np.asarray(arr.flatten() if pa.types.is_fixed_size_list(arr.type) else arr)
            values = values.reshape(t, -1) if ft["shape"] != [1] else values
            self._columns.setdefault(name, []).append(values)
            ep_stats[name] = numeric_stats(values)
        for cam, px in pixels.items():
            self._pixels.setdefault(cam, []).append(px)
            ep_stats[self.keys.camera_keys[cam]] = image_stats(px, t, quantiles=True)
        for key, st in ep_stats.items():
            for s, v in st.items():
                row[f"stats/{key}/{s}"] = np.asarray(v).tolist()

        if self.extras_on:
            meta = dict(ep.meta)
            try:
                meta_json = json.dumps(meta, sort_keys=True)
            except TypeError as e:
                raise DatasetError(f"{where}: meta is not JSON-serialisable: {e}") from e
            seed, success = meta.get("seed"), meta.get("success")
            self._mapvla_rows.append(
                {
                    "episode_index": index,
                    COL_SUITE: ep.suite,
                    COL_TASK_ID: -1 if ep.task_id is None else int(ep.task_id),
                    COL_SEED: -1 if seed is None else int(seed),
                    COL_SUCCESS: None if success is None else bool(success),
                    COL_STAGE_NAMES: list(ep.stage_names or []),
                    COL_META: meta_json,
                }
            )
            if extras:
                self._write_extras(index, extras)
        self._episodes.append(row)
        return index

    def _episode_video(self, ep: Episode, videos, cam: str, index: int, where: str) -> tuple[Path, bool]:
        """The episode's mp4 for ``cam`` and whether it was encoded here (a temporary file to delete)."""
        shape = self._image_shape[cam]
        if videos and cam in videos:
            src = Path(videos[cam])
            if not src.exists():
                raise DatasetError(f"{where}: video file {src} for camera {cam!r} does not exist")
            if self._camera_shape(ep, videos, cam) != shape:
                raise DatasetError(
                    f"{where}: {src} is {self._camera_shape(ep, videos, cam)}, the dataset's {cam!r} is {shape}"
                )
            return src, False
        if ep.images is None or cam not in ep.images:
            have = sorted(ep.images) if ep.images else "no images"
            raise DatasetError(f"{where}: no {cam!r} images and no video file for it (episode has {have})")
        frames = ep.images[cam]
        if tuple(frames.shape[1:3]) != shape:
            raise DatasetError(f"{where}: {cam!r} images are {frames.shape[1:3]}, the dataset's are {shape}")
        src = self._tmp / f"episode-{index:06d}-{cam}.mp4"
        encode_video(frames, src, self.fps, self.video)
        return src, True

    def _measure_psnr(self, raw: np.ndarray, src: Path, cam: str, ep: Episode) -> None:
        dec = decode_video(src, 0.0, None, self.fps)
        value = psnr(dec, raw) if dec.shape == raw.shape else float("nan")
        self._psnr.setdefault(cam, []).append(value)

    def _frame_columns(self, ep: Episode, index: int, task_index: int, where: str) -> dict[str, pa.Array]:
        k, t = self.keys, len(ep)
        cols: dict[str, pa.Array] = {
            k.state: _vector_column(ep.states.astype(np.float32)),
            k.action: _vector_column(ep.actions.astype(np.float32)),
        }
        for name in self._features:
            role = next((r for r in ("eef_pos", "eef_quat", "gripper_qpos") if getattr(k, r) == name), None)
            if role is not None:
                arr = getattr(ep, role)
                if arr is None:
                    raise DatasetError(f"{where}: has no {role} but the dataset's first episode had one")
                cols[name] = _vector_column(np.asarray(arr, dtype=np.float32))
        if self.extras_on and k.stage is not None:
            stages = np.full(t, -1, np.int64) if ep.stages is None else np.asarray(ep.stages, np.int64)
            cols[k.stage] = pa.array(stages, type=pa.int64())
        cols["timestamp"] = pa.array((np.arange(t) / self.fps).astype(np.float32))
        cols["frame_index"] = pa.array(np.arange(t, dtype=np.int64))
        cols["episode_index"] = pa.array(np.full(t, index, np.int64))
        cols["index"] = pa.array(np.arange(self._frames, self._frames + t, dtype=np.int64))
        cols["task_index"] = pa.array(np.full(t, task_index, np.int64))
        return cols

    def _write_frames(self, table: pa.Table) -> None:
        if self._pq is None or self._data_bytes > self.data_file_mb * 2**20:
            if self._pq is not None:
                self._pq.close()
            self._data_file += 1
            if self._data_file >= CHUNKS_SIZE:
                self._data_chunk, self._data_file = self._data_chunk + 1, 0
            path = self.root / DATA_PATH.format(chunk_index=self._data_chunk, file_index=self._data_file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self._pq = pq.ParquetWriter(str(path), table.schema, compression="snappy")
            self._data_bytes = 0
        self._pq.write_table(table)  # one row group per episode
        self._data_bytes += table.nbytes

    def _write_extras(self, index: int, extras: dict[str, np.ndarray]) -> None:
        from safetensors.numpy import save_file

        path = self.root / EXTRAS_PATH.format(episode_index=index)
        path.parent.mkdir(parents=True, exist_ok=True)
        save_file({k: np.ascontiguousarray(v) for k, v in extras.items()}, str(path))

    # ------------------------------------------------------------------ finish
    def close(self) -> dict:
        """Write the metadata; returns a summary (episodes, frames, bytes, PSNR per camera when measured)."""
        if self._closed:
            raise DatasetError(f"{self.root}: writer already closed")
        self._closed = True
        if self._pq is not None:
            self._pq.close()
        for sink in self._sinks.values():
            sink.close()
        shutil.rmtree(self._tmp, ignore_errors=True)
        if self._features is None:
            raise DatasetError(f"{self.root}: no episodes were added")
        for cam, sink in self._sinks.items():
            info = dict(sink.info or {})
            # the encoder settings, under the names LeRobot reads back (RGBEncoderConfig.from_video_info), so
            # that episodes it appends are encoded alike; "bf": 0 (no B-frames) is what lets packets be copied
            info.update(
                {
                    "video.g": self.video.gop,
                    "video.crf": self.video.crf,
                    "video.preset": self.video.preset,
                    "video.extra_options": {"bf": 0},
                }
            )
            self._features[self.keys.camera_keys[cam]]["info"] = info
        write_episodes_table(self.root, self._episodes)
        if self.extras_on:
            write_mapvla_episodes(self.root, self._mapvla_rows)
        write_tasks(self.root, self._tasks)
        stats = {}
        for name, parts in self._columns.items():
            stats[name] = numeric_stats(np.concatenate(parts))
        for cam, parts in self._pixels.items():
            stats[self.keys.camera_keys[cam]] = image_stats(np.concatenate(parts), self._frames, quantiles=True)
        write_json(self.root / STATS_PATH, jsonable(stats))
        summary_psnr = {c: psnr_summary(v) for c, v in self._psnr.items()}
        mapvla_info = {
            "format": "mapvla LeRobot v3.0 dataset",
            "format_version": MAPVLA_FORMAT_VERSION,
            "keys": self.keys.to_json(),
            "cameras": list(self.cameras),
            "image_orientation": "policy view: MuJoCo's raw render rotated by 180 degrees (LiberoEnv.render)",
            "state": "eef position (3) + eef axis-angle (3) + gripper qpos (2), observed before the action"
            if self._dims == (STATE_DIM, ACTION_DIM)
            else f"{self._dims[0]} values as given, observed before the action",
            "video": asdict(self.video),
            "psnr_db": summary_psnr,
            "extras_path": EXTRAS_PATH if self.extras_on else None,
            **self.description,
        }
        if self.extras_on:
            write_json(self.root / MAPVLA_INFO_PATH, mapvla_info)
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "total_episodes": len(self._episodes),
            "total_frames": self._frames,
            "total_tasks": len(self._tasks),
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": int(self.data_file_mb),
            "video_files_size_in_mb": int(self.video_file_mb),
            "fps": self.fps,
            "splits": {"train": f"0:{len(self._episodes)}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if self.cameras else None,
            "features": self._features,
        }
        write_json(self.root / INFO_PATH, info)  # last: its presence marks a finished dataset
        return {
            "root": str(self.root),
            "episodes": len(self._episodes),
            "frames": self._frames,
            "tasks": len(self._tasks),
            "bytes": dataset_bytes(self.root),
            "psnr_db": summary_psnr,
        }

    def abort(self) -> None:
        """Stop without writing metadata (the folder is then not a dataset)."""
        self._closed = True
        if self._pq is not None:
            self._pq.close()
        for sink in self._sinks.values():
            sink.close()
        shutil.rmtree(self._tmp, ignore_errors=True)

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self._closed:
            return
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_dataset(episodes: Iterable[Episode], root: str | os.PathLike, **kwargs) -> dict:
    """Write ``episodes`` (with images) as a dataset in ``root``; keywords go to :class:`DatasetWriter`."""
    with DatasetWriter(root, **kwargs) as w:
        for ep in episodes:
            w.add_episode(ep)
        return w.close()
