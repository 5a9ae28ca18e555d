"""Tiny synthetic demonstrations shared by the dataset tests: smooth images (compressible like a render),
episodes with every optional field, a dataset written by mapvla, and one written as other tools write it."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from mapvla.data.episode import Episode
from mapvla.data.lerobot import DatasetWriter

SIZE = 32
PSNR_BOUND = 36.0  # dB, decoded vs raw on these smooth synthetic images (measured ~41-43)


def smooth_frames(t: int, size: int, seed: int, phase: float) -> np.ndarray:
    """A moving soft blob on a gradient: compressible like a render, different in every frame."""
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float64)
    out = np.empty((t, size, size, 3), np.uint8)
    for k in range(t):
        cx = size / 2 + size / 4 * np.cos(k / 6 + phase + seed)
        cy = size / 2 + size / 4 * np.sin(k / 5 + phase)
        blob = np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (size * 0.6))
        out[k, ..., 0] = np.clip(70 + 110 * blob + 2 * xx, 0, 255)
        out[k, ..., 1] = np.clip(50 + 90 * blob * phase + 2 * yy, 0, 255)
        out[k, ..., 2] = np.clip(160 - 90 * blob, 0, 255)
    return out


def make_episode(i: int, t: int, task: int, images: bool = True, size: int = SIZE) -> Episode:
    rng = np.random.default_rng(i)
    return Episode(
        instruction=f"put object {task} in the basket",
        states=rng.normal(size=(t, 8)).astype(np.float32),
        actions=rng.uniform(-1, 1, (t, 7)).astype(np.float32),
        suite="libero_10",
        task_id=task,
        eef_pos=rng.normal(size=(t, 3)).astype(np.float32),
        eef_quat=rng.normal(size=(t, 4)).astype(np.float32),
        gripper_qpos=rng.normal(size=(t, 2)).astype(np.float32),
        images={"agentview": smooth_frames(t, size, i, 0.0), "wrist": smooth_frames(t, size, i, 1.0)}
        if images
        else None,
        stages=(np.arange(t) * 3 // t).astype(np.int64),
        stage_names=["grasp", "move", "place"],
        meta={"seed": 1000 + i, "success": True, "attempt": i, "note": f"episode {i}"},
    )


def write_demo_dataset(root: Path):
    """Four episodes of two tasks (lengths 20, 27, 34, 41) with ``sim_states`` extras, written by mapvla.
    Returns ``(root, episodes, extras, summary)``."""
    eps = [make_episode(i, 20 + 7 * i, task=i % 2) for i in range(4)]
    extras = {i: {"sim_states": np.random.default_rng(i).normal(size=(len(e), 11))} for i, e in enumerate(eps)}
    with DatasetWriter(root) as w:
        for i, e in enumerate(eps):
            w.add_episode(e, extras=extras[i])
        summary = w.close()
    return root, eps, extras, summary


def png(img: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


def write_foreign_dataset(root: Path, lengths=(5, 4)) -> list[np.ndarray]:
    """A LeRobot v3.0 dataset as other tools write it: images as PNG in parquet, variable-length lists,
    channel-first shapes, no mapvla files."""
    rng = np.random.default_rng(0)
    (root / "meta/episodes/chunk-000").mkdir(parents=True)
    (root / "data/chunk-000").mkdir(parents=True)
    feats = {
        "observation.images.image": {
            "dtype": "image",
            "shape": [3, 8, 8],
            "names": ["channel", "height", "width"],
        },
        "observation.state": {"dtype": "float32", "shape": [8], "names": {"motors": list("abcdefgh")}},
        "actions": {"dtype": "float32", "shape": [7], "names": None},
        **{k: {"dtype": "int64", "shape": [1], "names": None} for k in ("frame_index", "episode_index", "index")},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    }
    info = {
        "codebase_version": "v3.0",
        "fps": 10,
        "features": feats,
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": None,
    }
    (root / "meta/info.json").write_text(json.dumps(info))
    pq.write_table(pa.table({"task": ["pick it"], "task_index": [0]}), root / "meta/tasks.parquet")
    n = sum(lengths)
    imgs = rng.integers(0, 255, (n, 8, 8, 3), dtype=np.uint8)
    ep_idx = np.repeat(np.arange(len(lengths)), lengths)
    frame = np.concatenate([np.arange(k) for k in lengths])
    states = rng.normal(size=(n, 8)).astype(np.float32)
    data = {
        "observation.images.image": [{"bytes": png(im), "path": None} for im in imgs],
        "observation.state": pa.array(states.tolist(), type=pa.list_(pa.float32())),
        "actions": pa.array(rng.normal(size=(n, 7)).astype(np.float32).tolist(), type=pa.list_(pa.float32())),
        "frame_index": frame,
        "episode_index": ep_idx,
        "index": np.arange(n),
        "task_index": np.zeros(n, np.int64),
        "timestamp": (frame / 10).astype(np.float32),
    }
    pq.write_table(pa.table(data), root / "data/chunk-000/file-000.parquet")
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    eps = {
        "episode_index": list(range(len(lengths))),
        "tasks": [["pick it"]] * len(lengths),
        "length": list(lengths),
        "dataset_from_index": starts.tolist(),
        "dataset_to_index": (starts + np.array(lengths)).tolist(),
        "data/chunk_index": [0] * len(lengths),
        "data/file_index": [0] * len(lengths),
    }
    pq.write_table(pa.table(eps), root / "meta/episodes/chunk-000/file-000.parquet")
    return [imgs, states]


def rewrite_episodes(root: Path, edit) -> None:
    """Apply ``edit(rows)`` to the rows of ``meta/episodes/chunk-000/file-000.parquet`` in place."""
    path = root / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    rows = table.to_pylist()
    edit(rows)
    pq.write_table(pa.Table.from_pylist(rows, schema=table.schema), path)
