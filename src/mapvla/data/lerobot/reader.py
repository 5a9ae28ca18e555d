"""Reading a LeRobot v3.0 dataset folder (written by mapvla or elsewhere) as mapvla :class:`Episode` objects:
:func:`open_dataset` -> :class:`DemoDataset`.

Datasets made elsewhere (for example LIBERO in LeRobot format: ``observation.images.image`` /
``observation.images.wrist_image``) are read through a :class:`KeyMap` that maps their features onto mapvla's
roles (detected from the features, or given).
"""

from __future__ import annotations

import json
import os
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from mapvla.data.episode import Episode, EpisodeError
from mapvla.data.lerobot.errors import DatasetError
from mapvla.data.lerobot.keys import KeyMap, detect_keys, is_visual
from mapvla.data.lerobot.metadata import (
    EpisodeMeta,
    episode_meta,
    read_episode_rows,
    read_info,
    read_mapvla_info,
    read_tasks,
)
from mapvla.data.lerobot.paths import EXTRAS_PATH, INFO_PATH, STATS_PATH, TASKS_PATH
from mapvla.data.lerobot.video import decode_png, iter_timed_frames, size_tuple

__all__ = ["DemoDataset", "open_dataset"]

#: ``(T, H, W, 3)`` uint8 -> ``(T, h, w, 3)`` uint8: the image transform of the policy that will see the frames.
Resize = Callable[[np.ndarray], np.ndarray]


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
        self.mapvla_info: dict = read_mapvla_info(root)
        self.state_dim = _vector_size(self.features[keys.state], keys.state, root)
        self.action_dim = _vector_size(self.features[keys.action], keys.action, root)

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
    def unread_features(self) -> tuple[str, ...]:
        """Features of ``info.json`` that no role of the key map reads (LeRobot's bookkeeping columns aside),
        e.g. an ``observation.environment_state`` or a camera left out by name: what mapvla does not load."""
        k = self.keys
        used = {k.state, k.action, k.eef_pos, k.eef_quat, k.gripper_qpos, k.stage, *k.camera_keys.values()}
        used |= {"timestamp", "frame_index", "episode_index", "index", "task_index"}
        return tuple(f for f in self.features if f not in used)

    @property
    def episode_indices(self) -> list[int]:
        return [int(r["episode_index"]) for r in self._rows]

    @property
    def stats(self) -> dict:
        p = self.root / STATS_PATH
        return json.loads(p.read_text()) if p.exists() else {}

    def image_size(self, camera: str) -> tuple[int, int]:
        """``(height, width)`` of a camera's stored images."""
        ft = self.features[self._camera_key(camera)]
        shape = list(ft["shape"])
        names = list(ft.get("names") or [])
        info = ft.get("info") or {}
        if "video.height" in info:
            return int(info["video.height"]), int(info["video.width"])
        if names[:1] in (["channels"], ["channel"], ["c"]) or shape[0] == 3:  # channel-first shapes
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
        return episode_meta(r, self._task_index, str(self.root))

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
        while len(self._tables) > 2:  # episodes are read in file order: two files cover a boundary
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
        if dim == 1 and arr.ndim == 1:  # a [1]-shaped feature stored as a plain scalar column
            arr = arr[:, None]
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
        *,
        resize: Resize | None = None,
    ) -> Episode:
        """One episode as an :class:`Episode`. ``images=False`` decodes no video; ``cameras`` picks cameras
        (mapvla names or dataset keys); ``resize`` transforms each camera's ``(T, H, W, 3)`` frames (the
        policy's image transform; default: stored size). ``image_size`` instead scales while decoding
        (the video decoder's area filter, a box filter for PNG frames)."""
        if resize is not None and image_size is not None:
            raise DatasetError(f"{self.root}: episode {episode_index}: pass resize= or image_size=, not both")
        r = self._row(episode_index)
        m = self._make_meta(r)
        where = f"{self.root}: episode {m.episode_index}"
        table = self._episode_rows(r)
        k = self.keys
        states = self._array(table, k.state, self.state_dim, where)
        actions = self._array(table, k.action, self.action_dim, where)
        opt = {}
        for role, dim in (("eef_pos", 3), ("eef_quat", 4), ("gripper_qpos", 2)):
            key = getattr(k, role)
            opt[role] = self._array(table, key, dim, where) if key is not None and key in table.column_names else None
        stages = None
        if k.stage is not None and k.stage in table.column_names:
            stages = self._array(table, k.stage, None, where, dtype=np.int64)
            if len(stages) and np.all(stages < 0):  # -1 everywhere: written without annotations
                stages = None
        ims = None
        if images:
            cams = self.cameras if cameras is None else [self._camera_name(c) for c in cameras]
            ims = {c: self._decode_episode(r, c, table, where, image_size) for c in cams}
            if resize is not None:
                ims = {c: resize(v) for c, v in ims.items()}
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
            return ep.validate(where, state_dim=self.state_dim, action_dim=self.action_dim)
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
        size = size_tuple(image_size)
        if self.features[key]["dtype"] == "image":
            frames = np.stack([decode_png(v, size) for v in table.column(key).to_pylist()]) if length else None
        else:
            path, start, end = self._video_file(r, key, where)
            frames = [img for _, img in iter_timed_frames(path, start, end, self.fps, size)]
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
        resize: Resize | None = None,
        cameras: Sequence[str] | None = None,
        images: bool = True,
        out_dir: str | os.PathLike | None = None,
        progress: bool = False,
    ):
        """All frames of ``episodes`` (default all) as a :class:`~mapvla.data.frames.FrameSet` for training.

        Images are decoded one episode at a time, passed through ``resize`` (the policy's image transform,
        ``(T, H, W, 3)`` uint8 -> ``(T, h, w, 3)`` uint8, so that training frames match what the policy sees
        online: ``policy.frame_transform()``; ``None``: stored size) and written straight into one preallocated
        uint8 array per camera.
        ``out_dir`` backs those arrays with ``.npy`` memory maps there instead of RAM.
        Memory: ``frames * cameras * h * w * 3`` bytes.
        """
        from mapvla.data.frames import FrameSet

        ids = self.episode_indices if episodes is None else [int(i) for i in episodes]
        rows = [self._row(i) for i in ids]
        metas = [self._make_meta(r) for r in rows]
        cams = (
            [] if not images else (list(self.cameras) if cameras is None else [self._camera_name(c) for c in cameras])
        )
        transform = resize
        lengths = np.array([m.length for m in metas], dtype=np.int64)
        n = int(lengths.sum())
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
        arrays: dict[str, np.ndarray] = {}
        for cam in cams:
            shape = (n, *self._output_shape(cam, transform))
            if out_dir is not None:
                Path(out_dir).mkdir(parents=True, exist_ok=True)
                arrays[cam] = np.lib.format.open_memmap(
                    str(Path(out_dir) / f"{cam}.npy"), mode="w+", dtype=np.uint8, shape=shape
                )
            else:
                arrays[cam] = np.empty(shape, dtype=np.uint8)
        states = np.empty((n, self.state_dim), np.float32)
        actions = np.empty((n, self.action_dim), np.float32)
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
            states[s:e] = self._array(table, self.keys.state, self.state_dim, where)
            actions[s:e] = self._array(table, self.keys.action, self.action_dim, where)
            if self.keys.stage is not None and self.keys.stage in table.column_names:
                stages[s:e] = self._array(table, self.keys.stage, None, where, dtype=np.int64)
            ti = int(table.column("task_index")[0].as_py()) if "task_index" in table.column_names else m.task_index
            task[s:e] = task_pos.setdefault(ti, len(task_pos))
            for cam in cams:
                frames = self._decode_episode(r, cam, table, where)
                out = frames if transform is None else transform(frames)
                if out.shape[1:] != arrays[cam].shape[1:]:
                    raise DatasetError(
                        f"{where}: camera {cam!r}: frames are {out.shape[1:]} after the resize, "
                        f"the other episodes' are {arrays[cam].shape[1:]}"
                    )
                arrays[cam][s:e] = out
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

    def _output_shape(self, cam: str, transform: Resize | None) -> tuple[int, ...]:
        """Per-frame shape of ``cam``'s images after ``transform`` (found by transforming one black frame)."""
        h, w = self.image_size(cam)
        if transform is None:
            return (h, w, 3)
        probe = np.asarray(transform(np.zeros((1, h, w, 3), np.uint8)))
        if probe.ndim != 4 or probe.shape[0] != 1 or probe.dtype != np.uint8:
            raise DatasetError(
                f"{self.root}: the resize must map (T, H, W, 3) uint8 to (T, h, w, C) uint8; it gave "
                f"{probe.shape} {probe.dtype} for one {h}x{w} frame"
            )
        return tuple(int(v) for v in probe.shape[1:])


def _vector_size(ft: dict, key: str, root: Path) -> int:
    """Per-frame size of a state or action feature, from its ``shape`` in ``info.json``."""
    shape = ft.get("shape")
    if not isinstance(shape, list) or not shape or not all(isinstance(v, int) and v > 0 for v in shape):
        raise DatasetError(f"{root / INFO_PATH}: feature {key!r} has shape {shape!r}, expected a list like [8]")
    return int(np.prod(shape))


def open_dataset(
    path: str | os.PathLike,
    keys: KeyMap | None = None,
    *,
    cameras: dict[str, str | None] | None = None,
) -> DemoDataset:
    """Open a LeRobot v3.0 dataset folder (written by mapvla or by LeRobot).

    ``keys`` maps dataset features onto mapvla's roles; by default mapvla's own key map is used when the
    folder has ``mapvla/dataset.json``, else they are detected from ``meta/info.json`` (:func:`detect_keys`).
    ``cameras`` maps each camera feature of the dataset to the mapvla camera name it is read as, or to
    ``None`` to leave it out (e.g. ``{"observation.images.front": "agentview", "observation.images.wrist":
    "wrist", "observation.images.side": None}``); it replaces the key map's cameras. Every camera feature
    must be read or left out by name: one that is neither is an error, never dropped unseen. State and
    action sizes are the dataset's own (``shape`` of their features).
    """
    root = Path(path)
    info = read_info(root)
    info_path = root / INFO_PATH
    features = info["features"]
    if keys is None:
        mapvla_info = read_mapvla_info(root)
        if mapvla_info:
            keys = KeyMap.from_json(mapvla_info["keys"])
            keys = replace(keys, cameras=tuple((c, k) for c, k in keys.cameras if k in features))
        else:
            keys = detect_keys(features, str(info_path))
    if cameras is not None:
        keys = keys.with_cameras(cameras, str(info_path))
    for role in ("state", "action"):
        if getattr(keys, role) not in features:
            raise DatasetError(
                f"{info_path}: the {role} feature {getattr(keys, role)!r} is not among {sorted(features)}"
            )
    for cam, key in keys.cameras:
        if key not in features:
            raise DatasetError(f"{info_path}: camera {cam!r} feature {key!r} is not among {sorted(features)}")
        if not is_visual(features[key]):
            raise DatasetError(
                f"{info_path}: camera {cam!r} feature {key!r} is {features[key].get('dtype')!r}, not images"
            )
    for key in keys.ignored:
        if key not in features:
            raise DatasetError(f"{info_path}: left-out camera feature {key!r} is not among {sorted(features)}")
    read = {k for _, k in keys.cameras} | set(keys.ignored)
    unmapped = [k for k, ft in features.items() if is_visual(ft) and k not in read]
    if unmapped:
        mapping = {k: c for c, k in keys.cameras} | dict.fromkeys(unmapped, "<name or None>")
        raise DatasetError(
            f"{info_path}: camera feature(s) {unmapped} are not mapped to a mapvla camera (mapped: "
            f"{keys.camera_keys}); open it with cameras={mapping}, a mapvla name to read a camera, None to "
            "leave it out"
        )
    if any(features[k]["dtype"] == "video" for _, k in keys.cameras) and not info.get("video_path"):
        raise DatasetError(f"{info_path}: field 'video_path' is missing but the dataset has video features")
    tasks = read_tasks(root / TASKS_PATH)
    rows = read_episode_rows(root)
    return DemoDataset(root, info, keys, rows, tasks)
