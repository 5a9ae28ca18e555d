"""The ``meta/`` folder: ``info.json`` (format and features), ``tasks.parquet`` (instruction -> task index) and
the episodes table (one row per episode), read and written; :class:`EpisodeMeta`, what a row says."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from mapvla.data.lerobot.errors import DatasetError
from mapvla.data.lerobot.paths import EPISODES_PATH, INFO_PATH, MAPVLA_EPISODES_PATH, MAPVLA_INFO_PATH, TASKS_PATH

__all__ = [
    "DEFAULT_FEATURES",
    "STATE_NAMES",
    "ACTION_NAMES",
    "COL_SUITE",
    "COL_TASK_ID",
    "COL_SEED",
    "COL_SUCCESS",
    "COL_STAGE_NAMES",
    "COL_META",
    "MAPVLA_COLUMNS",
    "EpisodeMeta",
    "episode_meta",
    "read_info",
    "read_mapvla_info",
    "read_tasks",
    "write_tasks",
    "read_episode_rows",
    "write_episodes_table",
    "rows_table",
    "read_mapvla_episodes",
    "write_mapvla_episodes",
]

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

# mapvla's per-episode columns
COL_SUITE, COL_TASK_ID, COL_SEED = "mapvla/suite", "mapvla/task_id", "mapvla/seed"
COL_SUCCESS, COL_STAGE_NAMES, COL_META = "mapvla/success", "mapvla/stage_names", "mapvla/meta"
MAPVLA_COLUMNS = (COL_SUITE, COL_TASK_ID, COL_SEED, COL_SUCCESS, COL_STAGE_NAMES, COL_META)

#: Columns the episodes table must have for the reader to find an episode's frames.
_REQUIRED_EPISODE_COLUMNS = (
    "episode_index",
    "length",
    "dataset_from_index",
    "dataset_to_index",
    "data/chunk_index",
    "data/file_index",
)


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


def episode_meta(row: dict, task_index: dict[str, int], where: str) -> EpisodeMeta:
    """The :class:`EpisodeMeta` of one episodes-table row; ``task_index`` maps an instruction to its (first)
    task index (-1 when the task table lacks it)."""
    idx = int(row["episode_index"])
    tasks = row.get("tasks") or []
    instruction = tasks[0] if tasks else ""
    meta = {}
    if row.get(COL_META):
        try:
            meta = json.loads(row[COL_META])
        except json.JSONDecodeError as e:
            raise DatasetError(f"{where}: episode {idx}: column {COL_META} is not JSON: {e}") from e
    tid, seed = row.get(COL_TASK_ID), row.get(COL_SEED)
    names = row.get(COL_STAGE_NAMES)
    return EpisodeMeta(
        episode_index=idx,
        length=int(row["length"]),
        instruction=instruction,
        task_index=task_index.get(instruction, -1),
        suite=row.get(COL_SUITE),
        task_id=None if tid is None or tid < 0 else int(tid),  # -1 is written for "unknown"
        seed=None if seed is None or seed < 0 else int(seed),
        success=row.get(COL_SUCCESS),
        stage_names=tuple(names) if names else None,
        meta=meta,
        from_index=int(row["dataset_from_index"]),
        to_index=int(row["dataset_to_index"]),
    )


# --------------------------------------------------------------------------------------------- info.json
def read_info(root: Path) -> dict:
    """``meta/info.json`` of the dataset folder ``root``, checked for what the reader needs."""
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
    return info


def read_mapvla_info(root: Path) -> dict:
    """``mapvla/dataset.json`` (mapvla's own description), or ``{}`` for datasets written elsewhere."""
    path = root / MAPVLA_INFO_PATH
    if not path.exists():
        return {}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: not valid JSON: {e}") from e


# --------------------------------------------------------------------------------------------- tasks
def read_tasks(path: Path) -> dict[int, str]:
    """``meta/tasks.parquet`` as ``{task_index: instruction}`` (the instruction is the pandas index
    ``task``, stored as a column, or ``__index_level_0__`` where a writer did not name the index)."""
    if not path.exists():
        raise DatasetError(f"{path.parent.parent}: {TASKS_PATH} is missing")
    table = pq.read_table(str(path))
    names = table.column_names
    text_col = next((c for c in ("task", "__index_level_0__") if c in names), None)
    if text_col is None or "task_index" not in names:
        raise DatasetError(f"{path}: expected columns 'task' and 'task_index', found {names}")
    texts = table.column(text_col).to_pylist()
    idx = table.column("task_index").to_pylist()
    return {int(i): str(t) for i, t in zip(idx, texts, strict=True)}


def write_tasks(root: Path, tasks: dict[str, int]) -> None:
    """Write ``{instruction: task_index}`` as ``meta/tasks.parquet``, readable by ``pandas.read_parquet``
    (what LeRobot uses) with ``task`` restored as the index."""
    ordered = sorted(tasks.items(), key=lambda kv: kv[1])
    table = pa.table(
        {
            "task_index": pa.array([i for _, i in ordered], type=pa.int64()),
            "task": pa.array([t for t, _ in ordered], type=pa.string()),
        }
    )
    pandas_meta = {  # the schema metadata pandas writes for a frame indexed by ``task``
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
    path = root / TASKS_PATH
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, str(path))


# --------------------------------------------------------------------------------------------- episodes
def read_episode_rows(root: Path) -> list[dict]:
    """Every row of the episodes table (all ``meta/episodes/chunk-*/file-*.parquet``), statistics columns
    left out, with mapvla's per-episode columns (:func:`read_mapvla_episodes`) merged in, sorted by episode
    index and checked for consistent frame ranges."""
    ep_files = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    if not ep_files:
        raise DatasetError(f"{root}: no episode metadata (meta/episodes/chunk-*/file-*.parquet)")
    rows: list[dict] = []
    for f in ep_files:
        schema = pq.read_schema(str(f))
        missing = [c for c in _REQUIRED_EPISODE_COLUMNS if c not in schema.names]
        if missing:
            raise DatasetError(f"{f}: column {missing[0]!r} is missing")
        cols = [c for c in schema.names if not c.startswith("stats/")]  # statistics are read on demand only
        rows.extend(pq.read_table(str(f), columns=cols).to_pylist())
    rows.sort(key=lambda r: int(r["episode_index"]))
    extra = read_mapvla_episodes(root)
    for r in rows:
        r.update(extra.get(int(r["episode_index"]), {}))
    for r in rows:
        n = int(r["dataset_to_index"]) - int(r["dataset_from_index"])
        if n != int(r["length"]):
            raise DatasetError(
                f"{root}: episode {r['episode_index']}: length {r['length']} disagrees with its frame range "
                f"{r['dataset_from_index']}..{r['dataset_to_index']} in meta/episodes"
            )
    return rows


def rows_table(rows: list[dict]) -> pa.Table:
    """Rows as a table; columns in first-seen order, missing values as nulls."""
    names: list[str] = []
    for r in rows:
        for k in r:
            if k not in names:
                names.append(k)
    # types pyarrow cannot infer from a column of nulls or empty lists
    types = {
        "tasks": pa.list_(pa.string()),
        COL_STAGE_NAMES: pa.list_(pa.string()),
        COL_SUITE: pa.string(),
        COL_SUCCESS: pa.bool_(),
        COL_META: pa.string(),
    }
    return pa.table({n: pa.array([r.get(n) for r in rows], type=types.get(n)) for n in names})


def write_episodes_table(root: Path, rows: list[dict]) -> None:
    """Write the episodes table (one file, ``meta/episodes/chunk-000/file-000.parquet``)."""
    path = root / EPISODES_PATH.format(chunk_index=0, file_index=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(rows_table(rows), str(path))


def write_mapvla_episodes(root: Path, rows: list[dict]) -> None:
    """Write mapvla's per-episode metadata (``episode_index`` and the ``mapvla/*`` columns) to
    :data:`MAPVLA_EPISODES_PATH`."""
    path = root / MAPVLA_EPISODES_PATH
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(rows_table(rows), str(path))


def read_mapvla_episodes(root: Path) -> dict[int, dict]:
    """``{episode_index: {mapvla/* column: value}}`` from :data:`MAPVLA_EPISODES_PATH` (``{}`` when the file
    is absent: a dataset written elsewhere, or by format version 1, which kept these columns in
    ``meta/episodes``). Episodes appended by other tools have no row: their mapvla metadata is unknown."""
    path = root / MAPVLA_EPISODES_PATH
    if not path.exists():
        return {}
    table = pq.read_table(str(path))
    if "episode_index" not in table.column_names:
        raise DatasetError(f"{path}: column 'episode_index' is missing")
    unknown = [c for c in table.column_names if c != "episode_index" and c not in MAPVLA_COLUMNS]
    if unknown:
        raise DatasetError(f"{path}: unknown column {unknown[0]!r} (known: {list(MAPVLA_COLUMNS)})")
    return {int(r.pop("episode_index")): r for r in table.to_pylist()}
