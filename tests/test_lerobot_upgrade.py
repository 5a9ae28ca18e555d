"""Upgrading a dataset of mapvla's format version 1 (mapvla columns inside ``meta/episodes``, per-episode
statistics without quantiles) to the current layout."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from lerobot_demos import write_demo_dataset
from mapvla.data.lerobot import DatasetError, open_dataset, upgrade_dataset, write_dataset
from mapvla.data.lerobot.metadata import MAPVLA_COLUMNS
from mapvla.data.lerobot.stats import QUANTILES

EPISODES = "meta/episodes/chunk-000/file-000.parquet"


def downgrade_to_version_1(root: Path) -> None:
    """Rewrite a current dataset as format version 1 wrote it: quantiles dropped from the per-episode
    statistics, mapvla's columns appended to the episodes table, no ``mapvla/episodes.parquet``."""
    rows = pq.read_table(root / EPISODES).to_pylist()
    side = {r.pop("episode_index"): r for r in pq.read_table(root / "mapvla/episodes.parquet").to_pylist()}
    old = []
    for r in rows:
        r = {c: v for c, v in r.items() if c.rsplit("/", 1)[-1] not in QUANTILES}
        old.append({**r, **side[r["episode_index"]]})
    types = {"tasks": pa.list_(pa.string()), "mapvla/stage_names": pa.list_(pa.string())}
    cols = {c: pa.array([r[c] for r in old], type=types.get(c)) for c in old[0]}
    pq.write_table(pa.table(cols), root / EPISODES)
    (root / "mapvla/episodes.parquet").unlink()
    info = json.loads((root / "mapvla/dataset.json").read_text())
    (root / "mapvla/dataset.json").write_text(json.dumps({**info, "format_version": 1}))
    lerobot_info = json.loads((root / "meta/info.json").read_text())
    for ft in lerobot_info["features"].values():
        if ft["dtype"] == "video":
            del ft["info"]["video.extra_options"]
    (root / "meta/info.json").write_text(json.dumps(lerobot_info))


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    return write_demo_dataset(tmp_path_factory.mktemp("ds") / "demo")


def test_upgrade_gives_what_the_writer_writes(written, tmp_path):
    root = written[0]
    v1 = tmp_path / "v1"
    shutil.copytree(root, v1)
    downgrade_to_version_1(v1)
    assert set(MAPVLA_COLUMNS) <= set(pq.read_schema(v1 / EPISODES).names)
    before = [m.__dict__ for m in open_dataset(v1).iter_meta()]  # version 1 still reads
    assert before == [m.__dict__ for m in open_dataset(root).iter_meta()]

    assert upgrade_dataset(v1) is True
    assert pq.read_table(v1 / EPISODES).equals(pq.read_table(root / EPISODES))
    assert pq.read_table(v1 / "mapvla/episodes.parquet").equals(pq.read_table(root / "mapvla/episodes.parquet"))
    assert json.loads((v1 / "mapvla/dataset.json").read_text()) == json.loads(
        (root / "mapvla/dataset.json").read_text()
    )
    assert (v1 / "meta/info.json").read_bytes() == (root / "meta/info.json").read_bytes()
    assert [m.__dict__ for m in open_dataset(v1).iter_meta()] == before
    assert upgrade_dataset(v1) is False  # already current: nothing to do
    assert not list(v1.rglob("*.tmp"))


def test_upgrade_refuses_what_mapvla_did_not_write(tmp_path):
    from lerobot_demos import make_episode

    write_dataset([make_episode(0, 6, 0)], tmp_path / "plain", mapvla_extras=False)
    with pytest.raises(DatasetError, match="mapvla/dataset.json is missing: not a dataset mapvla wrote"):
        upgrade_dataset(tmp_path / "plain")
    with pytest.raises(DatasetError, match="not a dataset"):
        upgrade_dataset(tmp_path)
