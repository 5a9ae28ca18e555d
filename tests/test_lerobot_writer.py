"""Writing LeRobot v3.0 datasets: the layout LeRobot reads, file roll-over, refused input."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from lerobot_demos import PSNR_BOUND, SIZE, make_episode, write_demo_dataset
from mapvla.data.lerobot import DatasetError, DatasetWriter, open_dataset, psnr, write_dataset


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    return write_demo_dataset(tmp_path_factory.mktemp("ds") / "demo")


def test_lerobot_v3_layout(written):
    root, eps, _, _ = written
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 20
    assert info["total_episodes"] == 4 and info["total_tasks"] == 2 and info["splits"] == {"train": "0:4"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    feats = info["features"]
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert feats[k]["shape"] == [1]
    assert feats["observation.state"] == {
        "dtype": "float32",
        "shape": [8],
        "names": feats["observation.state"]["names"],
    }
    vid = feats["observation.images.agentview"]
    assert vid["dtype"] == "video" and vid["shape"] == [SIZE, SIZE, 3]
    assert vid["info"]["video.codec"] == "h264" and vid["info"]["video.pix_fmt"] == "yuv420p"

    data = pq.read_table(root / "data/chunk-000/file-000.parquet")
    assert pa.types.is_fixed_size_list(data.schema.field("observation.state").type)
    assert data.schema.field("timestamp").type == pa.float32()
    assert data.schema.field("index").type == pa.int64()
    assert data.column("index").to_pylist() == list(range(sum(len(e) for e in eps)))
    episodes = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert tasks.column("task").to_pylist() == ["put object 0 in the basket", "put object 1 in the basket"]
    assert tasks.column("task_index").to_pylist() == [0, 1]

    # what LeRobot's reader does: frame ts = from_timestamp + timestamp, within 1e-4 s of a decoded frame
    import av

    key = "observation.images.wrist"
    with av.open(str(root / f"videos/{key}/chunk-000/file-000.mp4")) as c:
        s = c.streams.video[0]
        pts = [(float(p.pts * s.time_base), p.is_keyframe) for p in c.demux(s) if p.dts is not None]
    times = np.array([t for t, _ in pts])
    key_times = {round(t, 6) for t, k in pts if k}
    for e, row in zip(eps, episodes, strict=True):
        assert row["tasks"] == [e.instruction] and row["length"] == len(e)
        assert row["dataset_to_index"] - row["dataset_from_index"] == len(e)
        start = row[f"videos/{key}/from_timestamp"]
        assert row[f"videos/{key}/to_timestamp"] == pytest.approx(start + len(e) / 20)
        assert round(start, 6) in key_times  # each episode starts on a key frame
        query = start + np.arange(len(e)) / 20
        assert np.abs(times[None, :] - query[:, None]).min(1).max() < 1e-4


def test_video_files_roll_over_and_still_read(tmp_path):
    eps = [make_episode(i, 25, task=0) for i in range(3)]
    write_dataset(eps, tmp_path / "d", video_file_mb=1e-6, data_file_mb=1e-6)
    files = sorted((tmp_path / "d/videos/observation.images.agentview").rglob("*.mp4"))
    assert len(files) == 3 and len(list((tmp_path / "d/data").rglob("*.parquet"))) == 3
    ds = open_dataset(tmp_path / "d")
    for i, e in enumerate(eps):
        r = ds.episode(i)
        np.testing.assert_array_equal(r.actions, e.actions)
        assert psnr(r.images["agentview"], e.images["agentview"]) > PSNR_BOUND


def test_writer_rejects_bad_input(tmp_path, written):
    with pytest.raises(DatasetError, match="already holds a dataset"):
        DatasetWriter(written[0])
    w = DatasetWriter(tmp_path / "w")
    w.add_episode(make_episode(0, 10, 0))
    with pytest.raises(DatasetError, match=r"episode 1: 'agentview' images are \(16, 16\)"):
        w.add_episode(make_episode(1, 10, 0, size=16))
    with pytest.raises(DatasetError, match="episode 1: no 'wrist' images"):
        ep = make_episode(1, 10, 0)
        ep.images.pop("wrist")
        w.add_episode(ep)
    bad = make_episode(1, 10, 0)
    bad.actions = bad.actions[:5]
    with pytest.raises(ValueError, match="episode 1: actions has 5 frames"):
        w.add_episode(bad)
    with pytest.raises(DatasetError, match="extra 'sim_states' has 3 frames"):
        w.add_episode(make_episode(1, 10, 0), extras={"sim_states": np.zeros((3, 4))})
    w.abort()
    assert not (tmp_path / "w/meta/info.json").exists()
    with pytest.raises(DatasetError, match="not a dataset"):
        open_dataset(tmp_path / "w")


def test_overwrite_replaces_the_dataset_and_keeps_staging(tmp_path):
    root = tmp_path / "d"
    write_dataset([make_episode(0, 10, 0)], root)
    (root / "mapvla/staging").mkdir()
    (root / "mapvla/staging/keep").write_text("x")
    write_dataset([make_episode(1, 12, 1), make_episode(2, 9, 1)], root, overwrite=True)
    ds = open_dataset(root)
    assert len(ds) == 2 and ds.num_frames == 21 and ds.tasks == {0: "put object 1 in the basket"}
    assert (root / "mapvla/staging/keep").read_text() == "x"


def test_sizes_are_fixed_by_the_first_episode(tmp_path):
    w = DatasetWriter(tmp_path / "w")
    w.add_episode(make_episode(0, 10, 0))
    other = make_episode(1, 10, 0)
    other.states = np.zeros((10, 6), np.float32)
    with pytest.raises(ValueError, match=r"episode 1: states must be \(T, 8\), got \(10, 6\)"):
        w.add_episode(other)
    w.abort()
