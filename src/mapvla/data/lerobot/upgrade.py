"""Bringing a dataset written by an earlier mapvla (format version 1) to the current layout, in place.

Version 1 kept mapvla's per-episode columns (``mapvla/suite`` ...) inside ``meta/episodes`` and wrote
per-episode statistics without quantiles. LeRobot reads every episodes file as one table, so once it appended an
episode (a file with only its own columns) it could no longer open such a dataset. :func:`upgrade_dataset`
moves those columns to ``mapvla/episodes.parquet`` and recomputes the per-episode statistics from the frames and
videos exactly as the current writer computes them, and records in ``meta/info.json`` the encoder option
(``bf`` 0: no B-frames) that version 1 used without recording it; frames, videos and ``meta/stats.json``
are not touched.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from mapvla.data.lerobot.errors import DatasetError
from mapvla.data.lerobot.keys import is_visual
from mapvla.data.lerobot.metadata import MAPVLA_COLUMNS, read_info, read_mapvla_info, rows_table
from mapvla.data.lerobot.paths import INFO_PATH, MAPVLA_EPISODES_PATH, MAPVLA_FORMAT_VERSION, MAPVLA_INFO_PATH
from mapvla.data.lerobot.stats import image_sample, image_stats, numeric_stats
from mapvla.data.lerobot.video import iter_timed_frames
from mapvla.shared.io import commit, dumps, tmp_path

__all__ = ["upgrade_dataset"]


def _episode_stats(root: Path, info: dict, row: dict, keys: list[str], where: str) -> dict[str, dict]:
    """The per-episode statistics of ``keys`` (in that order), from the episode's frames and videos."""
    features, fps, t = info["features"], float(info["fps"]), int(row["length"])
    data = root / info["data_path"].format(
        chunk_index=int(row["data/chunk_index"]), file_index=int(row["data/file_index"])
    )
    numeric = [k for k in keys if not is_visual(features[k])]
    table = pq.read_table(str(data), columns=list(dict.fromkeys([*numeric, "episode_index"])))
    rows = np.flatnonzero(table.column("episode_index").to_numpy() == int(row["episode_index"]))
    if len(rows) != t:
        raise DatasetError(f"{where}: {data.relative_to(root)} has {len(rows)} frames for it, meta/episodes says {t}")
    table = table.take(pa.array(rows))
    out = {}
    for key in keys:
        ft = features[key]
        if is_visual(ft):
            path = root / info["video_path"].format(
                video_key=key,
                chunk_index=int(row[f"videos/{key}/chunk_index"]),
                file_index=int(row[f"videos/{key}/file_index"]),
            )
            start, end = float(row[f"videos/{key}/from_timestamp"]), float(row[f"videos/{key}/to_timestamp"])
            frames = (img for _, img in iter_timed_frames(path, start, end, fps))
            out[key] = image_stats(image_sample(frames, max(1, t // 32)), t, quantiles=True)
            continue
        col = table.column(key).combine_chunks()
        values = np.asarray(col.flatten() if pa.types.is_fixed_size_list(col.type) else col)
        if len(values) != t * int(np.prod(ft["shape"])):
            raise DatasetError(f"{where}: column {key!r} of {data.relative_to(root)} does not hold its {t} frames")
        out[key] = numeric_stats(values.reshape(t, -1) if ft["shape"] != [1] else values)
    return out


def upgrade_dataset(path: str | os.PathLike) -> bool:
    """Upgrade the mapvla dataset in ``path`` to the current format in place; ``False`` if it already is.

    Refuses datasets that mapvla did not write (no ``mapvla/dataset.json``). The new files are written beside
    the old ones and moved over them at the end (the episodes table first, ``mapvla/dataset.json`` last), so an
    interrupted upgrade leaves a dataset that reads, and running it again finishes it.
    """
    root = Path(path)
    info = read_info(root)
    mapvla_info = read_mapvla_info(root)
    if not mapvla_info:
        raise DatasetError(f"{root}: {MAPVLA_INFO_PATH} is missing: not a dataset mapvla wrote, nothing to upgrade")
    version = int(mapvla_info.get("format_version", 1))
    if version >= MAPVLA_FORMAT_VERSION:
        return False
    ep_files = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    if not ep_files:
        raise DatasetError(f"{root}: no episode metadata (meta/episodes/chunk-*/file-*.parquet)")
    sidecar: list[dict] = []
    staged: list[Path] = []
    for f in ep_files:
        rows = pq.read_table(str(f)).to_pylist()
        new_rows = []
        for r in rows:
            where = f"{root}: episode {r['episode_index']}"
            stat_keys = list(dict.fromkeys(c.split("/")[1] for c in r if c.startswith("stats/")))
            unknown = [k for k in stat_keys if k not in info["features"]]
            if unknown:
                raise DatasetError(f"{where}: statistics of {unknown[0]!r}, which meta/info.json does not list")
            mine = {c: r[c] for c in MAPVLA_COLUMNS if c in r}
            if mine:
                sidecar.append({"episode_index": r["episode_index"], **mine})
            row = {c: v for c, v in r.items() if not c.startswith("stats/") and c not in MAPVLA_COLUMNS}
            for key, st in _episode_stats(root, info, r, stat_keys, where).items():
                row.update({f"stats/{key}/{s}": np.asarray(v).tolist() for s, v in st.items()})
            new_rows.append(row)
        pq.write_table(rows_table(new_rows), str(tmp_path(f)))
        staged.append(f)
    side = root / MAPVLA_EPISODES_PATH
    if sidecar and not side.exists():
        pq.write_table(rows_table(sorted(sidecar, key=lambda r: int(r["episode_index"]))), str(tmp_path(side)))
        staged.insert(0, side)  # before the episodes tables lose the columns
    # record the option every mapvla encoding has used, under the name LeRobot reads back, so that episodes it
    # appends are encoded alike (version 1 did not record it)
    videos = [k for k, ft in info["features"].items() if ft.get("dtype") == "video"]
    if any("video.extra_options" not in (info["features"][k].get("info") or {}) for k in videos):
        for k in videos:
            info["features"][k]["info"] = {**(info["features"][k].get("info") or {}), "video.extra_options": {"bf": 0}}
        tmp_path(root / INFO_PATH).write_text(dumps(info) + "\n")
        staged.append(root / INFO_PATH)
    dataset_json = root / MAPVLA_INFO_PATH
    tmp_path(dataset_json).write_text(dumps({**mapvla_info, "format_version": MAPVLA_FORMAT_VERSION}) + "\n")
    commit([*staged, dataset_json])
    return True
