"""Demonstrations on disk in the LeRobotDataset v3.0 layout: a writer and a reader.

Layout of a dataset folder (what LeRobot 0.4+ reads; see ``docs/datasets.md`` for every field)::

    meta/info.json                                    codebase_version "v3.0", fps, features, path templates
    meta/stats.json                                   per-feature min/max/mean/std/count and q01..q99
    meta/tasks.parquet                                task (the instruction, pandas index) -> task_index
    meta/episodes/chunk-000/file-000.parquet          one row per episode: length, frame range, file indices,
                                                      video time ranges, per-episode stats, mapvla metadata
    data/chunk-XXX/file-XXX.parquet                   one row per frame (one parquet row group per episode)
    videos/<video key>/chunk-XXX/file-XXX.mp4         all episodes of a camera, back to back (h264)
    mapvla/dataset.json                               mapvla's own description (keys, encoder, measured PSNR)
    mapvla/episodes/episode-000000.safetensors        optional per-frame extras: flattened simulator states...

Frames are written as they come (``observation.state`` etc. as fixed-size float32 lists, scalar columns as
scalars), each episode's video is encoded separately (so it starts on a key frame) and its packets are
copied, time-shifted, into the camera's shared mp4, as LeRobot concatenates episode videos. Images are stored
in the policy's orientation (what :meth:`LiberoEnv.render` returns).

The reader, :func:`open_dataset`, reads mapvla datasets and LeRobot v3.0 datasets made elsewhere (for
example LIBERO in LeRobot format: ``observation.images.image`` / ``observation.images.wrist_image``), mapping
their keys onto mapvla's roles with a :class:`KeyMap` (detected from the features, or given).
"""

from __future__ import annotations

import io
import json
import math
import os
import shutil
import tempfile
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field, replace
from fractions import Fraction
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from mapvla.data.episode import Episode, EpisodeError
from mapvla.envs.base import ACTION_DIM, CAMERAS, STATE_DIM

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
EXTRAS_PATH = "mapvla/episodes/episode-{episode_index:06d}.safetensors"
MAPVLA_FORMAT_VERSION = 1

#: Columns every LeRobot frame table has.
DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
STATE_NAMES = [
    "eef_x",
    "eef_y",
    "eef_z",
    "eef_axis_angle_x",
    "eef_axis_angle_y",
    "eef_axis_angle_z",
    "gripper_q0",
    "gripper_q1",
]
ACTION_NAMES = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}

# mapvla's per-episode columns in the episodes table
COL_SUITE, COL_TASK_ID, COL_SEED = "mapvla/suite", "mapvla/task_id", "mapvla/seed"
COL_SUCCESS, COL_STAGE_NAMES, COL_META = "mapvla/success", "mapvla/stage_names", "mapvla/meta"


class DatasetError(ValueError):
    """A dataset that cannot be read or written as asked; the message names the file, field or episode."""


# --------------------------------------------------------------------------------------------------- keys
@dataclass(frozen=True)
class KeyMap:
    """Which dataset feature plays which role in an :class:`Episode` (``None``: the dataset has none)."""

    state: str = "observation.state"
    action: str = "action"
    cameras: tuple[tuple[str, str], ...] = (
        ("agentview", "observation.images.agentview"),
        ("wrist", "observation.images.wrist"),
    )
    eef_pos: str | None = "observation.eef_pos"
    eef_quat: str | None = "observation.eef_quat"
    gripper_qpos: str | None = "observation.gripper_qpos"
    stage: str | None = "annotation.stage"

    @property
    def camera_keys(self) -> dict[str, str]:
        return dict(self.cameras)

    def to_json(self) -> dict:
        d = asdict(self)
        d["cameras"] = dict(self.cameras)
        return d

    @classmethod
    def from_json(cls, d: dict) -> KeyMap:
        d = dict(d)
        d["cameras"] = tuple(dict(d.get("cameras", {})).items())
        return cls(**d)


#: mapvla's own keys (what :class:`DatasetWriter` writes by default).
MAPVLA_KEYS = KeyMap()
#: LIBERO as published in LeRobot format (e.g. the v3.0 LIBERO sets): 256x256 ``image`` and ``wrist_image``.
LIBERO_LEROBOT_KEYS = KeyMap(
    cameras=(("agentview", "observation.images.image"), ("wrist", "observation.images.wrist_image")),
    eef_pos=None,
    eef_quat=None,
    gripper_qpos=None,
    stage=None,
)

#: Candidate dataset keys per role, tried in order when no key map is given.
KEY_CANDIDATES: dict[str, tuple[str, ...]] = {
    "state": ("observation.state", "state", "observation.states.state"),
    "action": ("action", "actions"),
    "agentview": ("observation.images.agentview", "observation.images.image", "observation.image", "image"),
    "wrist": ("observation.images.wrist", "observation.images.wrist_image", "wrist_image"),
    "eef_pos": ("observation.eef_pos",),
    "eef_quat": ("observation.eef_quat",),
    "gripper_qpos": ("observation.gripper_qpos", "observation.states.gripper_state"),
    "stage": ("annotation.stage",),
}


def detect_keys(features: dict[str, dict], where: str = "dataset") -> KeyMap:
    """Match a dataset's features onto mapvla's roles (see :data:`KEY_CANDIDATES`)."""

    def pick(role: str, visual: bool | None = None) -> str | None:
        for k in KEY_CANDIDATES[role]:
            if k in features and (visual is None or _is_visual(features[k]) == visual):
                return k
        return None

    state, action = pick("state", False), pick("action", False)
    if state is None or action is None:
        missing = "state" if state is None else "action"
        raise DatasetError(
            f"{where}: no {missing} feature; tried {list(KEY_CANDIDATES[missing])}, the dataset has "
            f"{sorted(features)}. Pass keys=KeyMap(...) to name it."
        )
    cams = tuple((c, k) for c in CAMERAS if (k := pick(c, True)) is not None)
    return KeyMap(
        state=state,
        action=action,
        cameras=cams,
        eef_pos=pick("eef_pos", False),
        eef_quat=pick("eef_quat", False),
        gripper_qpos=pick("gripper_qpos", False),
        stage=pick("stage", False),
    )


def _is_visual(ft: dict) -> bool:
    return ft.get("dtype") in ("video", "image")


# --------------------------------------------------------------------------------------------------- video
@dataclass(frozen=True)
class VideoConfig:
    """How camera images are encoded. The defaults keep compression loss small (about 39 dB PSNR on 128x128
    LIBERO renders, near the ~40 dB that yuv420p chroma subsampling alone allows) at ~1-3 KB per frame."""

    codec: str = "libx264"
    crf: int = 10
    pix_fmt: str = "yuv420p"
    preset: str = "medium"
    gop: int = 40  # a key frame every 2 s at 20 fps (random access for frame-level loaders)
    threads: int = 1  # encoder threads (one per worker process is fastest overall on few cores)

    def options(self) -> dict[str, str]:
        opts = {"crf": str(self.crf), "g": str(self.gop), "bf": "0", "threads": str(self.threads)}
        if self.preset:
            opts["preset"] = self.preset
        return opts


def encode_video(
    frames: np.ndarray, path: str | os.PathLike, fps: int = DEFAULT_FPS, config: VideoConfig = VideoConfig()
) -> None:
    """Encode ``(T, H, W, 3)`` uint8 RGB frames into an mp4 whose frame ``k`` is shown at ``k / fps`` seconds.

    No B-frames, so presentation and decoding order agree and per-episode files can be concatenated by copying
    packets with shifted timestamps.
    """
    import av

    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or len(frames) == 0:
        raise DatasetError(f"{path}: frames must be non-empty (T, H, W, 3) uint8, got {frames.shape} {frames.dtype}")
    t, h, w, _ = frames.shape
    if config.pix_fmt in ("yuv420p", "yuvj420p") and (h % 2 or w % 2):
        raise DatasetError(f"{path}: {config.pix_fmt} needs even image sides, got {h}x{w}")
    tb = Fraction(1, int(fps))
    with av.open(str(path), "w", format="mp4") as container:
        stream = container.add_stream(config.codec, rate=int(fps), options=config.options())
        stream.width, stream.height, stream.pix_fmt = w, h, config.pix_fmt
        for i in range(t):
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(frames[i]), format="rgb24")
            vf.pts, vf.time_base = i, tb
            for packet in stream.encode(vf):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def decode_video(
    path: str | os.PathLike,
    start_s: float = 0.0,
    end_s: float | None = None,
    fps: float = DEFAULT_FPS,
    size: tuple[int, int] | None = None,
) -> np.ndarray:
    """Frames whose timestamps lie in ``[start_s, end_s)`` (to half a frame) as ``(T, H, W, 3)`` uint8 RGB,
    optionally scaled to ``size = (height, width)``."""
    frames = list(_iter_frames(path, start_s, end_s, fps, size))
    if not frames:
        raise DatasetError(f"{path}: no frames between t={start_s}s and t={end_s}s")
    return np.stack(frames)


def _iter_frames(path, start_s: float, end_s: float | None, fps: float, size=None) -> Iterator[np.ndarray]:
    for _, img in _iter_timed_frames(path, start_s, end_s, fps, size):
        yield img


def _iter_timed_frames(
    path, start_s: float, end_s: float | None, fps: float, size=None
) -> Iterator[tuple[float, np.ndarray]]:
    import av

    half = 0.5 / fps
    kw = {"format": "rgb24"}
    if size is not None:
        kw.update(height=int(size[0]), width=int(size[1]), interpolation="AREA")
    try:
        container = av.open(str(path))
    except (OSError, av.error.FFmpegError) as e:
        raise DatasetError(f"{path}: cannot open video: {e}") from e
    with container:
        if not container.streams.video:
            raise DatasetError(f"{path}: no video stream")
        stream = container.streams.video[0]
        if start_s > half:
            container.seek(
                max(0, int((start_s - half) / stream.time_base)),
                stream=stream,
                backward=True,
                any_frame=False,
            )
        for frame in container.decode(stream):
            if frame.pts is None:
                continue
            t = float(frame.pts * stream.time_base)
            if t < start_s - half:
                continue
            if end_s is not None and t >= end_s - half:
                break
            yield t, frame.to_ndarray(**kw)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """Peak signal-to-noise ratio in dB between two uint8 image arrays (``inf`` when identical)."""
    if a.shape != b.shape:
        raise ValueError(f"psnr: shapes differ {a.shape} vs {b.shape}")
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return math.inf if mse == 0 else 10.0 * math.log10(255.0**2 / mse)


def _video_frame_count(path) -> int:
    import av

    with av.open(str(path)) as c:
        s = c.streams.video[0]
        if s.frames:
            return int(s.frames)
        return sum(1 for p in c.demux(s) if p.dts is not None)


class _VideoSink:
    """The shared mp4 of one camera: episode videos are appended by copying their packets, time-shifted."""

    def __init__(self, root: Path, key: str, fps: int, max_mb: float, chunks_size: int):
        self.root, self.key, self.fps = root, key, fps
        self.max_bytes = max_mb * 2**20
        self.chunks_size = chunks_size
        self.chunk, self.file = 0, -1
        self.container = self.stream = None
        self.frames = 0
        self.bytes = 0
        self._signature = None
        self.info: dict | None = None

    def _open_next(self, template) -> None:
        import av

        self.close()
        self.file += 1
        if self.file >= self.chunks_size:
            self.chunk, self.file = self.chunk + 1, 0
        path = self.root / VIDEO_PATH.format(video_key=self.key, chunk_index=self.chunk, file_index=self.file)
        path.parent.mkdir(parents=True, exist_ok=True)
        self.container = av.open(str(path), "w", format="mp4")
        self.stream = self.container.add_stream_from_template(template)
        self.frames, self.bytes = 0, 0

    def append(self, src: Path, n_frames: int, where: str) -> dict:
        import av

        with av.open(str(src)) as c:
            s = c.streams.video[0]
            cc = s.codec_context
            sig = (cc.name, s.width, s.height, s.pix_fmt, bytes(cc.extradata or b""))
            if self.container is None or sig != self._signature or self.bytes > self.max_bytes:
                self._open_next(s)
                self._signature = sig
            if self.info is None:
                self.info = {
                    "video.height": s.height,
                    "video.width": s.width,
                    "video.codec": cc.name,
                    "video.pix_fmt": s.pix_fmt,
                    "video.is_depth_map": False,
                    "video.fps": int(self.fps),
                    "video.channels": 3,
                    "has_audio": False,
                }
            from_s = self.frames / self.fps
            offset = from_s / s.time_base
            if abs(offset - round(offset)) > 1e-6:
                raise DatasetError(f"{where}: {src} time base {s.time_base} cannot express t={from_s}")
            offset = round(offset)
            n = 0
            for packet in c.demux(s):
                if packet.dts is None:
                    continue
                packet.pts += offset
                packet.dts += offset
                packet.stream = self.stream
                self.container.mux(packet)
                self.bytes += packet.size
                n += 1
        if n != n_frames:
            raise DatasetError(f"{where}: video {src} has {n} frames but the episode has {n_frames}")
        self.frames += n
        return {
            f"videos/{self.key}/chunk_index": self.chunk,
            f"videos/{self.key}/file_index": self.file,
            f"videos/{self.key}/from_timestamp": from_s,
            f"videos/{self.key}/to_timestamp": self.frames / self.fps,
        }

    def close(self) -> None:
        if self.container is not None:
            self.container.close()
            self.container = self.stream = None


# --------------------------------------------------------------------------------------------------- stats
def _numeric_stats(x: np.ndarray) -> dict[str, np.ndarray]:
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


def _image_sample(frames_iter: Iterable[np.ndarray], stride: int) -> np.ndarray:
    """A few frames (every ``stride``-th), 4x subsampled, as (N, 3) uint8 pixels for image statistics."""
    pix = [f[::4, ::4].reshape(-1, 3) for i, f in enumerate(frames_iter) if i % stride == 0]
    return np.concatenate(pix) if pix else np.zeros((0, 3), np.uint8)


def _image_stats(pixels: np.ndarray, count: int, quantiles: bool) -> dict[str, np.ndarray]:
    """LeRobot's image statistics: per channel over pixels scaled to [0, 1], shaped (3, 1, 1)."""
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


def _jsonable(stats: dict) -> dict:
    return {k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in stats.items()}


# --------------------------------------------------------------------------------------------------- writer
def _vector_column(arr: np.ndarray, dtype: pa.DataType | None = None) -> pa.Array:
    arr = np.ascontiguousarray(arr)
    dtype = pa.float32() if dtype is None else dtype
    return pa.FixedSizeListArray.from_arrays(pa.array(arr.reshape(-1), type=dtype), arr.shape[1])


class DatasetWriter:
    """Write episodes into a LeRobot v3.0 dataset folder, one at a time.

    ``cameras``: mapvla camera names to store (default: those of the first episode, in :data:`CAMERAS` order).
    ``mapvla_extras=False`` writes a plain LeRobot dataset (state, action, cameras only; no mapvla columns).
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
        video: VideoConfig = VideoConfig(),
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
        self._features: dict[str, dict] | None = None
        self._image_shape: dict[str, tuple[int, int]] = {}
        self._columns: dict[str, list[np.ndarray]] = {}
        self._pixels: dict[str, list[np.ndarray]] = {}
        self._frames = 0
        self._pq: pq.ParquetWriter | None = None
        self._data_chunk, self._data_file, self._data_bytes = 0, -1, 0
        self._sinks: dict[str, _VideoSink] = {}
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
        feats: dict[str, dict] = {
            k.state: {"dtype": "float32", "shape": [STATE_DIM], "names": list(STATE_NAMES)},
            k.action: {"dtype": "float32", "shape": [ACTION_DIM], "names": list(ACTION_NAMES)},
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
                "info": None,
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
        ep.validate(where)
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
            pixels[cam] = _image_sample(_iter_frames(src, 0.0, None, self.fps), max(1, t // 32))
            if made and ep.images is not None:
                self._measure_psnr(ep.images[cam], src, cam, ep)
            elif isinstance((ep.meta.get("psnr_db") or {}).get(cam), int | float):
                self._psnr.setdefault(cam, []).append(float(ep.meta["psnr_db"][cam]))  # measured when encoded
            sink = self._sinks.get(cam)
            if sink is None:
                sink = self._sinks[cam] = _VideoSink(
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
            st = _numeric_stats(values)
            ep_stats[name] = {s: st[s] for s in ("min", "max", "mean", "std", "count")}
        for cam, px in pixels.items():
            self._pixels.setdefault(cam, []).append(px)
            ep_stats[self.keys.camera_keys[cam]] = _image_stats(px, t, quantiles=False)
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
            row.update(
                {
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
            info.update({"video.g": self.video.gop, "video.crf": self.video.crf, "video.preset": self.video.preset})
            self._features[self.keys.camera_keys[cam]]["info"] = info
        self._write_episodes_table()
        self._write_tasks()
        stats = {}
        for name, parts in self._columns.items():
            stats[name] = _numeric_stats(np.concatenate(parts))
        for cam, parts in self._pixels.items():
            stats[self.keys.camera_keys[cam]] = _image_stats(np.concatenate(parts), self._frames, quantiles=True)
        _write_json(self.root / STATS_PATH, _jsonable(stats))
        psnr_summary = {c: _psnr_summary(v) for c, v in self._psnr.items()}
        mapvla_info = {
            "format": "mapvla LeRobot v3.0 dataset",
            "format_version": MAPVLA_FORMAT_VERSION,
            "keys": self.keys.to_json(),
            "cameras": list(self.cameras),
            "image_orientation": "policy view: MuJoCo's raw render rotated by 180 degrees (LiberoEnv.render)",
            "state": "eef position (3) + eef axis-angle (3) + gripper qpos (2), observed before the action",
            "video": asdict(self.video),
            "psnr_db": psnr_summary,
            "extras_path": EXTRAS_PATH if self.extras_on else None,
            **self.description,
        }
        if self.extras_on:
            _write_json(self.root / MAPVLA_INFO_PATH, mapvla_info)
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
        _write_json(self.root / INFO_PATH, info)
        return {
            "root": str(self.root),
            "episodes": len(self._episodes),
            "frames": self._frames,
            "tasks": len(self._tasks),
            "bytes": dataset_bytes(self.root),
            "psnr_db": psnr_summary,
        }

    def _write_episodes_table(self) -> None:
        rows = self._episodes
        names: list[str] = []
        for r in rows:
            for k in r:
                if k not in names:
                    names.append(k)
        types = {
            "tasks": pa.list_(pa.string()),
            COL_STAGE_NAMES: pa.list_(pa.string()),
            COL_SUITE: pa.string(),
        }
        types[COL_SUCCESS] = pa.bool_()
        types[COL_META] = pa.string()
        cols = {n: pa.array([r.get(n) for r in rows], type=types.get(n)) for n in names}
        path = self.root / EPISODES_PATH.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(cols), str(path))

    def _write_tasks(self) -> None:
        tasks = sorted(self._tasks.items(), key=lambda kv: kv[1])
        table = pa.table(
            {
                "task_index": pa.array([i for _, i in tasks], type=pa.int64()),
                "task": pa.array([t for t, _ in tasks], type=pa.string()),
            }
        )
        pandas_meta = {  # so that pandas.read_parquet (what LeRobot uses) restores ``task`` as the index
            "index_columns": ["task"],
            "column_indexes": [
                {
                    "name": None,
                    "field_name": None,
                    "pandas_type": "unicode",
                    "numpy_type": "object",
                    "metadata": {"encoding": "UTF-8"},
                }
            ],
            "columns": [
                {
                    "name": "task_index",
                    "field_name": "task_index",
                    "pandas_type": "int64",
                    "numpy_type": "int64",
                    "metadata": None,
                },
                {
                    "name": "task",
                    "field_name": "task",
                    "pandas_type": "unicode",
                    "numpy_type": "object",
                    "metadata": None,
                },
            ],
            "attributes": {},
            "creator": {"library": "pyarrow", "version": pa.__version__},
            "pandas_version": "2.2.0",
        }
        table = table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
        path = self.root / TASKS_PATH
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, str(path))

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


def _psnr_summary(values: list[float]) -> dict:
    v = np.asarray([x for x in values if np.isfinite(x)], dtype=np.float64)
    if len(v) == 0:
        return {"episodes": len(values)}
    return {"episodes": len(values), "mean": float(v.mean()), "min": float(v.min())}


def _write_json(path: Path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(data, f, indent=2, ensure_ascii=False)
    os.replace(tmp, path)


def write_dataset(episodes: Iterable[Episode], root: str | os.PathLike, **kwargs) -> dict:
    """Write ``episodes`` (with images) as a dataset in ``root``; keywords go to :class:`DatasetWriter`."""
    with DatasetWriter(root, **kwargs) as w:
        for ep in episodes:
            w.add_episode(ep)
        return w.close()


def dataset_bytes(root: str | os.PathLike, exclude: Sequence[str] = ("mapvla/staging",)) -> int:
    """Total size of a dataset's files (the collection staging folder excluded)."""
    root = Path(root)
    total = 0
    for p in _dataset_files(root, exclude):
        total += p.stat().st_size
    return total


def _dataset_files(root: Path, exclude: Sequence[str]) -> list[Path]:
    out = []
    for dirpath, dirnames, filenames in os.walk(root):
        rel = Path(dirpath).relative_to(root)
        keep = []
        for d in sorted(dirnames):
            if not d.startswith(".") and (rel / d).as_posix() not in exclude:
                keep.append(d)
        dirnames[:] = keep
        for fn in sorted(filenames):
            if fn.startswith(".") or fn.endswith(".tmp") or (rel / fn).as_posix() in exclude:
                continue
            out.append(Path(dirpath) / fn)
    return out


def dataset_checksum(
    root: str | os.PathLike,
    exclude: Sequence[str] = ("mapvla/staging", "mapvla/manifest.json", "mapvla/attempts.json"),
) -> str:
    """sha256 over the relative paths and contents of a dataset's files (the collection's staging folder and
    logs excluded: the checksum identifies the data)."""
    import hashlib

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


# --------------------------------------------------------------------------------------------------- reader
@dataclass(frozen=True)
class EpisodeMeta:
    """What the episodes table says about one episode (no frames, no video decoded)."""

    episode_index: int
    length: int
    instruction: str
    task_index: int
    suite: str | None = None
    task_id: int | None = None
    seed: int | None = None
    success: bool | None = None
    stage_names: tuple[str, ...] | None = None
    meta: dict = field(default_factory=dict)
    from_index: int = 0
    to_index: int = 0


class DemoDataset:
    """A LeRobot v3.0 dataset folder read as mapvla :class:`Episode` objects (see :func:`open_dataset`)."""

    def __init__(self, root: Path, info: dict, keys: KeyMap, rows: list[dict], tasks: dict[int, str]):
        self.root = root
        self.info = info
        self.keys = keys
        self.fps = float(info["fps"])
        self.features: dict[str, dict] = info["features"]
        self._rows = rows
        self._pos = {int(r["episode_index"]): i for i, r in enumerate(rows)}
        self.tasks = tasks
        self._task_index = {t: i for i, t in sorted(tasks.items(), reverse=True)}  # first index of each text
        self._tables: OrderedDict[str, pa.Table] = OrderedDict()
        self._meta_cache: list[EpisodeMeta] | None = None
        mi = root / MAPVLA_INFO_PATH
        self.mapvla_info: dict = json.loads(mi.read_text()) if mi.exists() else {}

    # ------------------------------------------------------------------ metadata
    def __len__(self) -> int:
        return len(self._rows)

    def __repr__(self) -> str:
        return (
            f"DemoDataset({str(self.root)!r}, episodes={len(self)}, frames={self.num_frames}, "
            f"tasks={len(self.tasks)}, cameras={list(self.cameras)})"
        )

    @property
    def num_frames(self) -> int:
        return int(sum(int(r["length"]) for r in self._rows))

    @property
    def cameras(self) -> tuple[str, ...]:
        """mapvla names of the cameras this dataset has (e.g. ``("agentview", "wrist")``)."""
        return tuple(c for c, _ in self.keys.cameras)

    @property
    def episode_indices(self) -> list[int]:
        return [int(r["episode_index"]) for r in self._rows]

    @property
    def stats(self) -> dict:
        p = self.root / STATS_PATH
        return json.loads(p.read_text()) if p.exists() else {}

    def image_size(self, camera: str) -> tuple[int, int]:
        ft = self.features[self._camera_key(camera)]
        shape = list(ft["shape"])
        names = list(ft.get("names") or [])
        info = ft.get("info") or {}
        if "video.height" in info:
            return int(info["video.height"]), int(info["video.width"])
        if names[:1] in (["channels"], ["channel"], ["c"]) or shape[0] == 3:
            return int(shape[1]), int(shape[2])
        return int(shape[0]), int(shape[1])

    def meta(self, episode_index: int) -> EpisodeMeta:
        return self._make_meta(self._row(episode_index))

    def iter_meta(self) -> Iterator[EpisodeMeta]:
        """Every episode's metadata, from the episodes table only (nothing decoded)."""
        if self._meta_cache is None:
            self._meta_cache = [self._make_meta(r) for r in self._rows]
        return iter(self._meta_cache)

    def episodes_for_task(
        self, task: int | str | None = None, *, task_id: int | None = None, suite: str | None = None
    ) -> list[int]:
        """Episode indices of one task: ``task`` is a task index of this dataset's task table or an
        instruction; ``task_id`` (and optionally ``suite``) is the benchmark's own task id (mapvla meta)."""
        if task is None and task_id is None and suite is None:
            raise DatasetError(f"{self.root}: episodes_for_task needs a task, task_id or suite")
        if isinstance(task, str):
            matches = [i for i, t in self.tasks.items() if t == task]
            if not matches:
                raise DatasetError(f"{self.root}: no task {task!r}; tasks are {list(self.tasks.values())}")
            task = matches[0]
        elif task is not None and int(task) not in self.tasks:
            raise DatasetError(f"{self.root}: no task index {task}; task indices are {sorted(self.tasks)}")
        out = []
        for m in self.iter_meta():
            if task is not None and m.task_index != int(task):
                continue
            if task_id is not None and m.task_id != int(task_id):
                continue
            if suite is not None and m.suite != suite:
                continue
            out.append(m.episode_index)
        return out

    def _row(self, episode_index: int) -> dict:
        pos = self._pos.get(int(episode_index))
        if pos is None:
            raise DatasetError(
                f"{self.root}: no episode {episode_index} (the dataset has {len(self)} episodes, "
                f"indices {min(self._pos, default=None)}..{max(self._pos, default=None)})"
            )
        return self._rows[pos]

    def _make_meta(self, r: dict) -> EpisodeMeta:
        idx = int(r["episode_index"])
        tasks = r.get("tasks") or []
        instruction = tasks[0] if tasks else ""
        task_index = self._task_index.get(instruction, -1)
        meta = {}
        if r.get(COL_META):
            try:
                meta = json.loads(r[COL_META])
            except json.JSONDecodeError as e:
                raise DatasetError(f"{self.root}: episode {idx}: column {COL_META} is not JSON: {e}") from e
        tid, seed = r.get(COL_TASK_ID), r.get(COL_SEED)
        names = r.get(COL_STAGE_NAMES)
        return EpisodeMeta(
            episode_index=idx,
            length=int(r["length"]),
            instruction=instruction,
            task_index=task_index,
            suite=r.get(COL_SUITE),
            task_id=None if tid is None or tid < 0 else int(tid),
            seed=None if seed is None or seed < 0 else int(seed),
            success=r.get(COL_SUCCESS),
            stage_names=tuple(names) if names else None,
            meta=meta,
            from_index=int(r["dataset_from_index"]),
            to_index=int(r["dataset_to_index"]),
        )

    # ------------------------------------------------------------------ frames
    def _data_path(self, r: dict) -> Path:
        return self.root / self.info["data_path"].format(
            chunk_index=int(r["data/chunk_index"]), file_index=int(r["data/file_index"])
        )

    def _table(self, path: Path) -> pa.Table:
        key = str(path)
        if key in self._tables:
            self._tables.move_to_end(key)
            return self._tables[key]
        if not path.exists():
            raise DatasetError(f"{self.root}: data file {path.relative_to(self.root)} is missing")
        cols = [c for c in self._frame_columns() if c in pq.read_schema(str(path)).names]
        table = pq.read_table(str(path), columns=cols)
        self._tables[key] = table
        while len(self._tables) > 2:
            self._tables.popitem(last=False)
        return table

    def _frame_columns(self) -> list[str]:
        k = self.keys
        cols = [k.state, k.action, "episode_index", "frame_index", "task_index", "index"]
        cols += [c for c in (k.eef_pos, k.eef_quat, k.gripper_qpos, k.stage) if c is not None]
        cols += [key for _, key in k.cameras if self.features[key]["dtype"] == "image"]
        return cols

    def _episode_rows(self, r: dict) -> pa.Table:
        idx, length = int(r["episode_index"]), int(r["length"])
        path = self._data_path(r)
        table = self._table(path)
        if "episode_index" not in table.column_names:
            raise DatasetError(f"{self.root}: {path.relative_to(self.root)} has no episode_index column")
        eps = table.column("episode_index").to_numpy()
        rows = np.flatnonzero(eps == idx)
        if len(rows) != length:
            raise DatasetError(
                f"{self.root}: episode {idx}: {path.relative_to(self.root)} has {len(rows)} frames for it "
                f"but meta/episodes says length {length}"
            )
        if len(rows) and rows[-1] - rows[0] + 1 == len(rows):
            sub = table.slice(int(rows[0]), len(rows))
        else:
            sub = table.take(pa.array(rows))
        if "frame_index" in sub.column_names:
            fi = sub.column("frame_index").to_numpy()
            if len(fi) and not np.array_equal(fi, np.arange(len(fi))):
                order = np.argsort(fi, kind="stable")
                sub = sub.take(pa.array(order))
        return sub

    def _array(self, table: pa.Table, key: str, dim: int | None, where: str, dtype=np.float32) -> np.ndarray:
        if key not in table.column_names:
            raise DatasetError(f"{where}: column {key!r} is missing from the data file")
        col = table.column(key).combine_chunks()
        if pa.types.is_fixed_size_list(col.type) or pa.types.is_list(col.type) or pa.types.is_large_list(col.type):
            values = col.flatten().to_numpy(zero_copy_only=False)
            n = len(col)
            if n and values.size % n:
                raise DatasetError(f"{where}: column {key!r} rows have unequal lengths")
            arr = values.reshape(n, -1) if n else values.reshape(0, dim or 0)
        else:
            arr = col.to_numpy(zero_copy_only=False)
        arr = np.asarray(arr, dtype=dtype)
        if dim is not None and (arr.ndim != 2 or arr.shape[1] != dim):
            raise DatasetError(f"{where}: column {key!r} has per-frame shape {arr.shape[1:]}, expected ({dim},)")
        return arr

    def _camera_key(self, camera: str) -> str:
        cams = self.keys.camera_keys
        if camera in cams:
            return cams[camera]
        if camera in cams.values():
            return camera
        raise DatasetError(
            f"{self.root}: unknown camera {camera!r}; this dataset has {sorted(cams)} ({sorted(cams.values())})"
        )

    def _camera_name(self, camera: str) -> str:
        key = self._camera_key(camera)
        return next(c for c, k in self.keys.cameras if k == key)

    def episode(
        self,
        episode_index: int,
        images: bool = True,
        cameras: Sequence[str] | None = None,
        image_size: int | tuple[int, int] | None = None,
    ) -> Episode:
        """One episode as an :class:`Episode`. ``images=False`` decodes no video; ``cameras`` picks cameras
        (mapvla names or dataset keys); ``image_size`` scales the decoded images (area filter)."""
        r = self._row(episode_index)
        m = self._make_meta(r)
        where = f"{self.root}: episode {m.episode_index}"
        table = self._episode_rows(r)
        k = self.keys
        states = self._array(table, k.state, STATE_DIM, where)
        actions = self._array(table, k.action, ACTION_DIM, where)
        opt = {}
        for role, dim in (("eef_pos", 3), ("eef_quat", 4), ("gripper_qpos", 2)):
            key = getattr(k, role)
            opt[role] = self._array(table, key, dim, where) if key is not None and key in table.column_names else None
        stages = None
        if k.stage is not None and k.stage in table.column_names:
            stages = self._array(table, k.stage, None, where, dtype=np.int64)
            if len(stages) and np.all(stages < 0):
                stages = None
        ims = None
        if images:
            cams = self.cameras if cameras is None else [self._camera_name(c) for c in cameras]
            ims = {c: self._decode_episode(r, c, table, where, image_size) for c in cams}
        task_index = m.task_index
        if "task_index" in table.column_names and table.num_rows:
            task_index = int(table.column("task_index")[0].as_py())
        meta = dict(m.meta)
        if m.seed is not None:
            meta.setdefault("seed", m.seed)
        if m.success is not None:
            meta.setdefault("success", m.success)
        ep = Episode(
            instruction=self.tasks.get(task_index, m.instruction),
            states=states,
            actions=actions,
            task_index=task_index,
            suite=m.suite,
            task_id=m.task_id,
            eef_pos=opt["eef_pos"],
            eef_quat=opt["eef_quat"],
            gripper_qpos=opt["gripper_qpos"],
            images=ims,
            stages=stages,
            stage_names=list(m.stage_names) if m.stage_names else None,
            meta=meta,
            episode_index=m.episode_index,
        )
        try:
            return ep.validate(where)
        except EpisodeError as e:
            raise DatasetError(str(e)) from e

    def episodes(self, indices: Iterable[int] | None = None, **kwargs) -> Iterator[Episode]:
        for i in self.episode_indices if indices is None else indices:
            yield self.episode(i, **kwargs)

    def _video_file(self, r: dict, key: str, where: str) -> tuple[Path, float, float]:
        cols = [f"videos/{key}/chunk_index", f"videos/{key}/file_index", f"videos/{key}/from_timestamp"]
        missing = [c for c in cols if r.get(c) is None]
        if missing:
            raise DatasetError(f"{where}: meta/episodes has no {missing[0]!r} for camera {key!r}")
        path = self.root / self.info["video_path"].format(
            video_key=key, chunk_index=int(r[cols[0]]), file_index=int(r[cols[1]])
        )
        if not path.exists():
            raise DatasetError(f"{where}: video file {path.relative_to(self.root)} is missing")
        start = float(r[cols[2]])
        end = r.get(f"videos/{key}/to_timestamp")
        end = start + int(r["length"]) / self.fps if end is None else float(end)
        return path, start, end

    def _decode_episode(self, r: dict, cam: str, table: pa.Table, where: str, image_size=None) -> np.ndarray:
        key = self._camera_key(cam)
        length = int(r["length"])
        size = _size_tuple(image_size)
        if self.features[key]["dtype"] == "image":
            frames = np.stack([_decode_png(v, size) for v in table.column(key).to_pylist()]) if length else None
        else:
            path, start, end = self._video_file(r, key, where)
            frames = [img for _, img in _iter_timed_frames(path, start, end, self.fps, size)]
            if len(frames) != length:
                raise DatasetError(
                    f"{where}: camera {cam!r}: {path.relative_to(self.root)} has {len(frames)} frames "
                    f"between t={start:.3f}s and t={end:.3f}s, but the episode has {length} frames"
                )
            frames = np.stack(frames)
        return frames

    def extras(self, episode_index: int) -> dict[str, np.ndarray]:
        """Per-frame extras of an episode (e.g. ``sim_states`` (T, D) float64, ``goal_progress`` (T, G)
        uint8); empty when the dataset has none."""
        from safetensors.numpy import load_file

        r = self._row(episode_index)
        path = self.root / EXTRAS_PATH.format(episode_index=int(r["episode_index"]))
        if not path.exists():
            return {}
        out = load_file(str(path))
        for name, arr in out.items():
            if len(arr) != int(r["length"]):
                raise DatasetError(
                    f"{self.root}: episode {episode_index}: {path.relative_to(self.root)} field {name!r} has "
                    f"{len(arr)} frames, the episode has {r['length']}"
                )
        return out

    # ------------------------------------------------------------------ bulk
    def load_frames(
        self,
        episodes: Iterable[int] | None = None,
        *,
        image_size: int = 128,
        cameras: Sequence[str] | None = None,
        images: bool = True,
        resize: Callable[[np.ndarray, int], np.ndarray] | None = None,
        out_dir: str | os.PathLike | None = None,
        progress: bool = False,
    ):
        """All frames of ``episodes`` (default all) as a :class:`~mapvla.data.frames.FrameSet` for training.

        Images are decoded one episode at a time and resized to ``image_size`` (square) straight into one
        preallocated uint8 array per camera, with ``resize`` (default: the policy's own area resize, so
        training frames match what the policy sees online). ``out_dir`` backs those arrays with ``.npy``
        memory maps there instead of RAM. Memory: ``frames * cameras * image_size**2 * 3`` bytes.
        """
        from mapvla.data.frames import FrameSet

        ids = self.episode_indices if episodes is None else [int(i) for i in episodes]
        rows = [self._row(i) for i in ids]
        metas = [self._make_meta(r) for r in rows]
        cams = (
            [] if not images else (list(self.cameras) if cameras is None else [self._camera_name(c) for c in cameras])
        )
        lengths = np.array([m.length for m in metas], dtype=np.int64)
        n = int(lengths.sum())
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
        if resize is None:
            resize = _default_resize()
        arrays: dict[str, np.ndarray] = {}
        for cam in cams:
            shape = (n, image_size, image_size, 3)
            if out_dir is not None:
                Path(out_dir).mkdir(parents=True, exist_ok=True)
                arrays[cam] = np.lib.format.open_memmap(
                    str(Path(out_dir) / f"{cam}.npy"), mode="w+", dtype=np.uint8, shape=shape
                )
            else:
                arrays[cam] = np.empty(shape, dtype=np.uint8)
        states = np.empty((n, STATE_DIM), np.float32)
        actions = np.empty((n, ACTION_DIM), np.float32)
        stages = np.full(n, -1, np.int64)
        task_pos: dict[int, int] = {}
        task = np.empty(n, np.int64)
        iterator: Iterable = zip(ids, rows, metas, starts, strict=True)
        if progress:
            from tqdm import tqdm

            iterator = tqdm(list(iterator), desc="loading frames", unit="ep")
        for idx, r, m, s in iterator:
            where = f"{self.root}: episode {idx}"
            table = self._episode_rows(r)
            e = s + m.length
            states[s:e] = self._array(table, self.keys.state, STATE_DIM, where)
            actions[s:e] = self._array(table, self.keys.action, ACTION_DIM, where)
            if self.keys.stage is not None and self.keys.stage in table.column_names:
                stages[s:e] = self._array(table, self.keys.stage, None, where, dtype=np.int64)
            ti = int(table.column("task_index")[0].as_py()) if "task_index" in table.column_names else m.task_index
            task[s:e] = task_pos.setdefault(ti, len(task_pos))
            for cam in cams:
                frames = self._decode_episode(r, cam, table, where)
                arrays[cam][s:e] = resize(frames, image_size)
        for a in arrays.values():
            if isinstance(a, np.memmap):
                a.flush()
        return FrameSet(
            images=arrays,
            states=states,
            actions=actions,
            episode=np.repeat(np.arange(len(ids), dtype=np.int64), lengths),
            frame=np.concatenate([np.arange(x, dtype=np.int64) for x in lengths]) if n else np.zeros(0, np.int64),
            task=task,
            instructions=[self.tasks.get(ti, "") for ti, _ in sorted(task_pos.items(), key=lambda kv: kv[1])],
            episode_ids=ids,
            episode_tasks=[-1 if m.task_id is None else m.task_id for m in metas],
            stages=stages if n and np.any(stages >= 0) else None,
        )


def _size_tuple(size) -> tuple[int, int] | None:
    if size is None:
        return None
    if isinstance(size, int):
        return (size, size)
    return (int(size[0]), int(size[1]))


def _decode_png(value, size) -> np.ndarray:
    from PIL import Image

    data = value.get("bytes") if isinstance(value, dict) else value
    img = Image.open(io.BytesIO(data)).convert("RGB")
    if size is not None:
        img = img.resize((size[1], size[0]), Image.Resampling.BOX)
    return np.asarray(img, dtype=np.uint8)


def _area_resize(frames: np.ndarray, size: int) -> np.ndarray:
    import torch
    import torch.nn.functional as F

    if frames.shape[1] == size and frames.shape[2] == size:
        return frames
    t = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float()
    t = F.interpolate(t, size=(size, size), mode="area")
    return t.round().clamp(0, 255).byte().permute(0, 2, 3, 1).numpy()


def _default_resize() -> Callable[[np.ndarray, int], np.ndarray]:
    try:
        from mapvla.policies.pi0tiny.processing import resize_uint8
    except ImportError:  # pragma: no cover - the policy package is part of mapvla
        return _area_resize
    return resize_uint8


def open_dataset(path: str | os.PathLike, keys: KeyMap | None = None) -> DemoDataset:
    """Open a LeRobot v3.0 dataset folder (written by mapvla or by LeRobot).

    ``keys`` maps dataset features onto mapvla's roles; by default mapvla's own key map is used when the
    folder has ``mapvla/dataset.json``, else they are detected from ``meta/info.json`` (:func:`detect_keys`).
    """
    root = Path(path)
    if not root.exists():
        raise DatasetError(f"{root}: no such directory")
    if not root.is_dir():
        raise DatasetError(f"{root}: not a directory")
    info_path = root / INFO_PATH
    if not info_path.exists():
        hint = ""
        if (root / "meta" / "episodes.jsonl").exists():
            hint = " (it looks like a LeRobot v2.x dataset; convert it to v3.0 with LeRobot's converter)"
        elif (root / "mapvla" / "staging").exists():
            hint = " (it holds an unfinished collection: re-run the collection to assemble the dataset)"
        raise DatasetError(f"{root}: not a dataset: {INFO_PATH} is missing{hint}")
    try:
        info = json.loads(info_path.read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(f"{info_path}: not valid JSON: {e}") from e
    for field_name in ("codebase_version", "fps", "features", "data_path"):
        if field_name not in info:
            raise DatasetError(f"{info_path}: field {field_name!r} is missing")
    version = str(info["codebase_version"])
    if not version.startswith("v3."):
        raise DatasetError(f"{info_path}: codebase_version {version!r} is not supported (mapvla reads v3.x)")
    features = info["features"]
    if keys is None:
        mi = root / MAPVLA_INFO_PATH
        if mi.exists():
            keys = KeyMap.from_json(json.loads(mi.read_text())["keys"])
            keys = replace(keys, cameras=tuple((c, k) for c, k in keys.cameras if k in features))
        else:
            keys = detect_keys(features, str(info_path))
    for role in ("state", "action"):
        if getattr(keys, role) not in features:
            raise DatasetError(
                f"{info_path}: the {role} feature {getattr(keys, role)!r} is not among {sorted(features)}"
            )
    for cam, key in keys.cameras:
        if key not in features:
            raise DatasetError(f"{info_path}: camera {cam!r} feature {key!r} is not among {sorted(features)}")
    if any(features[k]["dtype"] == "video" for _, k in keys.cameras) and not info.get("video_path"):
        raise DatasetError(f"{info_path}: field 'video_path' is missing but the dataset has video features")
    tasks_path = root / TASKS_PATH
    if not tasks_path.exists():
        raise DatasetError(f"{root}: {TASKS_PATH} is missing")
    tasks = _read_tasks(tasks_path)
    ep_files = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    if not ep_files:
        raise DatasetError(f"{root}: no episode metadata (meta/episodes/chunk-*/file-*.parquet)")
    rows: list[dict] = []
    required = [
        "episode_index",
        "length",
        "dataset_from_index",
        "dataset_to_index",
        "data/chunk_index",
        "data/file_index",
    ]
    for f in ep_files:
        schema = pq.read_schema(str(f))
        missing = [c for c in required if c not in schema.names]
        if missing:
            raise DatasetError(f"{f}: column {missing[0]!r} is missing")
        cols = [c for c in schema.names if not c.startswith("stats/")]
        rows.extend(pq.read_table(str(f), columns=cols).to_pylist())
    rows.sort(key=lambda r: int(r["episode_index"]))
    for r in rows:
        n = int(r["dataset_to_index"]) - int(r["dataset_from_index"])
        if n != int(r["length"]):
            raise DatasetError(
                f"{root}: episode {r['episode_index']}: length {r['length']} disagrees with its frame range "
                f"{r['dataset_from_index']}..{r['dataset_to_index']} in meta/episodes"
            )
    return DemoDataset(root, info, keys, rows, tasks)


def _read_tasks(path: Path) -> dict[int, str]:
    table = pq.read_table(str(path))
    names = table.column_names
    text_col = next((c for c in ("task", "__index_level_0__") if c in names), None)
    if text_col is None or "task_index" not in names:
        raise DatasetError(f"{path}: expected columns 'task' and 'task_index', found {names}")
    texts = table.column(text_col).to_pylist()
    idx = table.column("task_index").to_pylist()
    return {int(i): str(t) for i, t in zip(idx, texts, strict=True)}
