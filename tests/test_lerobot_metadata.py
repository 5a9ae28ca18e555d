"""The ``meta/`` folder: what makes a folder a dataset, the task table, the episodes table; the folder's
checksum."""

from __future__ import annotations

import json
import shutil

import pytest

from lerobot_demos import rewrite_episodes, write_demo_dataset
from mapvla.data.lerobot import DatasetError, dataset_checksum, open_dataset


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    return write_demo_dataset(tmp_path_factory.mktemp("ds") / "demo")


def test_tasks_table_reads_in_pandas_as_lerobot_does(written):
    pd = pytest.importorskip("pandas")
    root = written[0]
    tasks = pd.read_parquet(root / "meta/tasks.parquet")
    assert tasks.index.name == "task" and list(tasks.columns) == ["task_index"]
    assert int(tasks.loc["put object 1 in the basket"].task_index) == 1


def test_not_a_dataset_errors(tmp_path):
    with pytest.raises(DatasetError, match="no such directory"):
        open_dataset(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="meta/info.json is missing"):
        open_dataset(tmp_path / "empty")
    (tmp_path / "v2/meta").mkdir(parents=True)
    (tmp_path / "v2/meta/episodes.jsonl").write_text("")
    with pytest.raises(DatasetError, match="v2.x"):
        open_dataset(tmp_path / "v2")
    (tmp_path / "v2/meta/info.json").write_text(
        json.dumps({"codebase_version": "v2.1", "fps": 10, "features": {}, "data_path": "x"})
    )
    with pytest.raises(DatasetError, match="codebase_version 'v2.1'"):
        open_dataset(tmp_path / "v2")


def test_dataset_error_is_an_input_error():
    from mapvla.shared.errors import InputError

    assert issubclass(DatasetError, InputError) and issubclass(DatasetError, ValueError)


def test_missing_meta_files_are_named(written, tmp_path):
    root = tmp_path / "d"
    shutil.copytree(written[0], root)
    (root / "meta/tasks.parquet").unlink()
    with pytest.raises(DatasetError, match="meta/tasks.parquet is missing"):
        open_dataset(root)
    shutil.rmtree(root)
    shutil.copytree(written[0], root)
    shutil.rmtree(root / "meta/episodes")
    with pytest.raises(DatasetError, match="no episode metadata"):
        open_dataset(root)


def test_episode_whose_lengths_disagree(written, tmp_path):
    root = tmp_path / "d"
    shutil.copytree(written[0], root)

    def lengthen(rows):
        rows[2]["length"] += 1

    rewrite_episodes(root, lengthen)
    with pytest.raises(DatasetError, match=r"episode 2: length .* disagrees"):
        open_dataset(root)


def test_checksum_is_stable_and_sensitive(written, tmp_path):
    root = written[0]
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    assert dataset_checksum(copy) == dataset_checksum(root)
    (copy / "mapvla" / "staging").mkdir()
    (copy / "mapvla" / "staging" / "x").write_text("ignored")
    assert dataset_checksum(copy) == dataset_checksum(root)
    (copy / "meta/info.json").write_text((copy / "meta/info.json").read_text() + " ")
    assert dataset_checksum(copy) != dataset_checksum(root)
