"""LeRobot v3.0 writer/reader and the LIBERO HDF5 reader."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from mapvla.data.episode import Episode
from mapvla.data.lerobot import (
    LIBERO_LEROBOT_KEYS,
    DatasetError,
    DatasetWriter,
    KeyMap,
    VideoConfig,
    dataset_checksum,
    decode_video,
    detect_keys,
    encode_video,
    open_dataset,
    psnr,
    write_dataset,
)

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


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds") / "demo"
    eps = [make_episode(i, 20 + 7 * i, task=i % 2) for i in range(4)]
    extras = {i: {"sim_states": np.random.default_rng(i).normal(size=(len(e), 11))} for i, e in enumerate(eps)}
    with DatasetWriter(root) as w:
        for i, e in enumerate(eps):
            w.add_episode(e, extras=extras[i])
        summary = w.close()
    return root, eps, extras, summary


# ----------------------------------------------------------------------------------------------- round trip
def test_round_trip_arrays_and_metadata(written):
    root, eps, _, summary = written
    assert summary["episodes"] == 4 and summary["frames"] == sum(len(e) for e in eps)
    ds = open_dataset(root)
    assert len(ds) == 4 and ds.num_frames == summary["frames"]
    assert ds.tasks == {0: "put object 0 in the basket", 1: "put object 1 in the basket"}
    assert ds.cameras == ("agentview", "wrist")
    for i, e in enumerate(eps):
        r = ds.episode(i, images=False)
        assert r.images is None
        for name in ("states", "actions", "eef_pos", "eef_quat", "gripper_qpos", "stages"):
            np.testing.assert_array_equal(getattr(r, name), getattr(e, name), err_msg=name)
        assert r.states.dtype == np.float32 and r.stages.dtype == np.int64
        assert r.instruction == e.instruction and r.task_index == i % 2
        assert (r.suite, r.task_id, r.stage_names, r.episode_index) == ("libero_10", i % 2, e.stage_names, i)
        assert r.meta == e.meta


def test_round_trip_images_within_psnr(written):
    root, eps, _, summary = written
    ds = open_dataset(root)
    for i, e in enumerate(eps):
        r = ds.episode(i)
        for cam in ("agentview", "wrist"):
            assert r.images[cam].shape == e.images[cam].shape and r.images[cam].dtype == np.uint8
            assert psnr(r.images[cam], e.images[cam]) > PSNR_BOUND, (i, cam)
    assert summary["psnr_db"]["agentview"]["min"] > PSNR_BOUND
    assert json.loads((root / "mapvla/dataset.json").read_text())["psnr_db"]["wrist"]["episodes"] == 4
    only = ds.episode(2, cameras=["wrist"])
    assert set(only.images) == {"wrist"}
    small = ds.episode(1, cameras=["observation.images.agentview"], image_size=16)
    assert small.images["agentview"].shape == (len(eps[1]), 16, 16, 3)


def test_extras_round_trip(written):
    root, _, extras, _ = written
    ds = open_dataset(root)
    for i in range(4):
        got = ds.extras(i)
        np.testing.assert_array_equal(got["sim_states"], extras[i]["sim_states"])
        assert got["sim_states"].dtype == np.float64


def test_metadata_iterates_without_decoding_video(written, monkeypatch):
    import av

    root, eps, _, _ = written
    ds = open_dataset(root)

    def boom(*a, **k):
        raise AssertionError("video opened")

    monkeypatch.setattr(av, "open", boom)
    metas = list(ds.iter_meta())
    assert [m.length for m in metas] == [len(e) for e in eps]
    assert [m.seed for m in metas] == [1000, 1001, 1002, 1003] and all(m.success for m in metas)
    assert metas[3].stage_names == ("grasp", "move", "place") and metas[3].meta["note"] == "episode 3"
    assert ds.episodes_for_task(0) == [0, 2]
    assert ds.episodes_for_task("put object 1 in the basket") == [1, 3]
    assert ds.episodes_for_task(task_id=1, suite="libero_10") == [1, 3]
    assert ds.episodes_for_task(suite="libero_90") == []
    ds.episode(0, images=False)  # arrays only: still no video


def test_load_frames(written, tmp_path):
    root, eps, _, _ = written
    ds = open_dataset(root)
    fs = ds.load_frames(episodes=[3, 1], image_size=16)
    n = len(eps[3]) + len(eps[1])
    assert len(fs) == n and fs.images["agentview"].shape == (n, 16, 16, 3)
    np.testing.assert_array_equal(fs.states[: len(eps[3])], eps[3].states)
    np.testing.assert_array_equal(fs.actions[len(eps[3]) :], eps[1].actions)
    assert fs.episode_ids == [3, 1] and fs.episode_tasks == [1, 1] and fs.instructions == [eps[3].instruction]
    np.testing.assert_array_equal(fs.frame[: len(eps[3])], np.arange(len(eps[3])))
    np.testing.assert_array_equal(fs.stages[: len(eps[3])], eps[3].stages)
    from mapvla.policies.pi0tiny.processing import resize_uint8

    ref = resize_uint8(ds.episode(3).images["wrist"], 16)
    np.testing.assert_array_equal(fs.images["wrist"][: len(eps[3])], ref)
    mm = ds.load_frames(image_size=SIZE, cameras=["agentview"], out_dir=tmp_path / "mm")
    assert isinstance(mm.images["agentview"], np.memmap) and (tmp_path / "mm" / "agentview.npy").exists()
    assert len(mm) == ds.num_frames
    no_img = ds.load_frames(images=False)
    assert no_img.images == {}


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
    stats = json.loads((root / "meta/stats.json").read_text())
    assert np.array(stats["observation.images.wrist"]["mean"]).shape == (3, 1, 1)
    assert set(stats["action"]) >= {"min", "max", "mean", "std", "count", "q01", "q99"}
    np.testing.assert_allclose(stats["action"]["mean"], np.concatenate([e.actions for e in eps]).mean(0), rtol=1e-5)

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
        assert row["stats/observation.state/count"] == [len(e)]


def test_tasks_table_reads_in_pandas_as_lerobot_does(written):
    pd = pytest.importorskip("pandas")
    root = written[0]
    tasks = pd.read_parquet(root / "meta/tasks.parquet")
    assert tasks.index.name == "task" and list(tasks.columns) == ["task_index"]
    assert int(tasks.loc["put object 1 in the basket"].task_index) == 1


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


# ----------------------------------------------------------------------------------------------- other keys
def test_plain_lerobot_libero_keys(tmp_path):
    eps = [make_episode(i, 15, task=0) for i in range(2)]
    write_dataset(eps, tmp_path / "libero", keys=LIBERO_LEROBOT_KEYS, mapvla_extras=False)
    info = json.loads((tmp_path / "libero/meta/info.json").read_text())
    assert "observation.images.image" in info["features"] and "observation.eef_pos" not in info["features"]
    assert not (tmp_path / "libero/mapvla").exists()
    keys = detect_keys(info["features"])
    assert keys.camera_keys == {
        "agentview": "observation.images.image",
        "wrist": "observation.images.wrist_image",
    }
    ds = open_dataset(tmp_path / "libero")
    r = ds.episode(1)
    np.testing.assert_array_equal(r.states, eps[1].states)
    assert r.stages is None and r.eef_pos is None and r.suite is None and r.task_id is None
    assert psnr(r.images["wrist"], eps[1].images["wrist"]) > PSNR_BOUND
    assert ds.episode(0, cameras=["observation.images.image"]).images.keys() == {"agentview"}


def _png(img: np.ndarray) -> bytes:
    import io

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
        "observation.images.image": [{"bytes": _png(im), "path": None} for im in imgs],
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


def test_reads_foreign_dataset_with_png_images(tmp_path):
    imgs, states = write_foreign_dataset(tmp_path / "f")
    ds = open_dataset(tmp_path / "f")
    assert ds.keys.action == "actions" and ds.cameras == ("agentview",)
    assert ds.image_size("agentview") == (8, 8)
    r = ds.episode(1)
    np.testing.assert_array_equal(r.images["agentview"], imgs[5:])
    np.testing.assert_array_equal(r.states, states[5:])
    assert r.instruction == "pick it" and r.stages is None
    fs = ds.load_frames(image_size=4)
    assert fs.images["agentview"].shape == (9, 4, 4, 3)


# ----------------------------------------------------------------------------------------------- errors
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
    shutil.rmtree(root)
    shutil.copytree(written[0], root)
    (root / "data/chunk-000/file-000.parquet").unlink()
    with pytest.raises(DatasetError, match="data file data/chunk-000/file-000.parquet is missing"):
        open_dataset(root).episode(0)


def _rewrite_episodes(root: Path, edit) -> None:
    path = root / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    rows = table.to_pylist()
    edit(rows)
    pq.write_table(pa.Table.from_pylist(rows, schema=table.schema), path)


def test_episode_whose_lengths_disagree(written, tmp_path):
    root = tmp_path / "d"
    shutil.copytree(written[0], root)

    def lengthen(rows):
        rows[2]["length"] += 1

    _rewrite_episodes(root, lengthen)
    with pytest.raises(DatasetError, match=r"episode 2: length .* disagrees"):
        open_dataset(root)

    def shift(rows):
        rows[2]["length"] += 1
        rows[2]["dataset_to_index"] += 1

    shutil.rmtree(root)
    shutil.copytree(written[0], root)
    _rewrite_episodes(root, shift)
    ds = open_dataset(root)
    with pytest.raises(DatasetError, match=r"episode 2: data/chunk-000/file-000.parquet has \d+ frames for it"):
        ds.episode(2, images=False)
    ds.episode(1, images=False)  # the others still read


def test_video_shorter_than_episode(written, tmp_path):
    root = tmp_path / "d"
    shutil.copytree(written[0], root)

    def cut(rows):
        key = "videos/observation.images.wrist/to_timestamp"
        rows[1][key] -= 0.1

    _rewrite_episodes(root, cut)
    with pytest.raises(DatasetError, match=r"episode 1: camera 'wrist': .* has \d+ frames between"):
        open_dataset(root).episode(1)


def test_unknown_camera_and_episode(written):
    ds = open_dataset(written[0])
    with pytest.raises(DatasetError, match=r"unknown camera 'front'.*\['agentview', 'wrist'\]"):
        ds.episode(0, cameras=["front"])
    with pytest.raises(DatasetError, match="no episode 9"):
        ds.episode(9)
    with pytest.raises(DatasetError, match="no task 'fly'"):
        ds.episodes_for_task("fly")


def test_keys_that_are_not_there(written):
    with pytest.raises(DatasetError, match="state feature 'obs.s'"):
        open_dataset(written[0], keys=KeyMap(state="obs.s"))
    with pytest.raises(DatasetError, match="no state feature"):
        detect_keys({"action": {"dtype": "float32", "shape": [7]}})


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
    with pytest.raises(DatasetError, match="even image sides"):
        encode_video(np.zeros((2, 7, 8, 3), np.uint8), tmp_path / "odd.mp4")


def test_encode_decode_video_helpers(tmp_path):
    frames = smooth_frames(12, 48, 0, 0.5)
    encode_video(frames, tmp_path / "v.mp4", fps=20, config=VideoConfig(crf=0))
    back = decode_video(tmp_path / "v.mp4")
    assert back.shape == frames.shape and psnr(back, frames) > 40
    part = decode_video(tmp_path / "v.mp4", start_s=0.25, end_s=0.45)
    np.testing.assert_array_equal(part, back[5:9])
    assert psnr(frames, frames) == float("inf")


# ----------------------------------------------------------------------------------------------- HDF5
def write_libero_hdf5(path: Path, lengths=(6, 5, 7), convention="opengl") -> dict:
    """A file with LIBERO's layout (as its create_dataset.py writes it), small."""
    h5py = pytest.importorskip("h5py")
    rng = np.random.default_rng(3)
    truth = {}
    with h5py.File(path, "w") as f:
        g = f.create_group("data")
        g.attrs["problem_info"] = json.dumps(
            {
                "problem_name": "libero_kitchen_tabletop_manipulation",
                "domain_name": "robosuite",
                "language_instruction": "turn on the stove",
            }
        )
        g.attrs["env_args"] = json.dumps({"type": 1, "env_name": "Libero_Kitchen"})
        g.attrs["bddl_file_name"] = "libero/bddl_files/libero_10/KITCHEN_SCENE3_turn_on_the_stove.bddl"
        g.attrs["macros_image_convention"] = convention
        g.attrs["num_demos"] = len(lengths)
        for n, t in zip((0, 10, 2), lengths, strict=True):  # demo_10 sorts after demo_2
            d = g.create_group(f"demo_{n}")
            obs = d.create_group("obs")
            axis = rng.normal(size=(t, 3))
            axis /= np.linalg.norm(axis, axis=1, keepdims=True)
            ang = rng.uniform(0.1, 3.0, (t, 1))
            ee_ori = axis * ang
            ee_pos = rng.normal(size=(t, 3))
            grip = rng.normal(size=(t, 2))
            obs["ee_pos"], obs["ee_ori"], obs["gripper_states"] = ee_pos, ee_ori, grip
            obs["ee_states"] = np.concatenate([ee_pos, ee_ori], 1)
            obs["joint_states"] = rng.normal(size=(t, 7))
            img = rng.integers(0, 200, (t, 8, 8, 3), dtype=np.uint8)
            img[:, 0, 0] = 255  # marker in the stored image's first row, first column
            obs["agentview_rgb"] = img
            obs["eye_in_hand_rgb"] = img // 2
            actions = rng.uniform(-1, 1, (t, 7))
            actions[2, :6] = 0.0  # a no-op (gripper unchanged)
            actions[2, 6] = actions[1, 6]
            d["actions"] = actions
            d["states"] = rng.normal(size=(t, 20))
            d["rewards"] = np.zeros(t, np.uint8)
            d["dones"] = np.zeros(t, np.uint8)
            d.attrs["num_samples"] = t
            truth[f"demo_{n}"] = dict(
                ee_pos=ee_pos, ee_ori=ee_ori, grip=grip, img=img, actions=actions, states=d["states"][()]
            )
    return truth


def test_hdf5_reader_conversions(tmp_path):
    from mapvla.data.hdf5 import iter_libero_hdf5, libero_hdf5_info, read_libero_hdf5
    from mapvla.envs.libero.env import quat2axisangle

    path = tmp_path / "KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5"
    truth = write_libero_hdf5(path)
    info = libero_hdf5_info(path)
    assert info["demos"] == ["demo_0", "demo_2", "demo_10"] and info["instruction"] == "turn on the stove"
    eps = read_libero_hdf5(path, suite="libero_10", task_id=2)
    assert [e.meta["demo"] for e in eps] == ["demo_0", "demo_2", "demo_10"]
    e, tr = eps[2], truth["demo_10"]
    t = len(tr["actions"])
    assert len(e) == t - 1  # observation k (after action k) is paired with action k + 1
    np.testing.assert_allclose(e.states[:, :3], tr["ee_pos"][:-1], rtol=1e-6)
    np.testing.assert_allclose(e.states[:, 3:6], tr["ee_ori"][:-1], rtol=1e-6)
    np.testing.assert_allclose(e.states[:, 6:], tr["grip"][:-1], rtol=1e-6)
    np.testing.assert_allclose(e.actions, tr["actions"][1:], rtol=1e-6)
    for k in range(len(e)):  # the recovered quaternion maps back to the stored axis-angle
        np.testing.assert_allclose(quat2axisangle(e.eef_quat[k]), tr["ee_ori"][k], atol=1e-5)
    # opengl images are upside down: the policy view is rotated 180 degrees
    img = e.images["agentview"]
    assert img.shape == (t - 1, 8, 8, 3) and (img[:, -1, -1] == 255).all()
    np.testing.assert_array_equal(img, tr["img"][:-1, ::-1, ::-1])
    np.testing.assert_array_equal(e.images["wrist"], (tr["img"] // 2)[:-1, ::-1, ::-1])
    assert (e.suite, e.task_id, e.instruction) == ("libero_10", 2, "turn on the stove")

    raw = next(iter_libero_hdf5(path, align="none", images=False, demos=[10]))
    assert len(raw) == t and raw.images is None
    np.testing.assert_allclose(raw.actions, tr["actions"], rtol=1e-6)
    ep, extras = next(iter_libero_hdf5(path, demos=["demo_10"], with_extras=True, drop_noops=True))
    assert len(ep) == t - 2  # the no-op at action 2 is gone
    np.testing.assert_allclose(extras["sim_states"], np.delete(tr["states"][1:], 1, axis=0))


def test_hdf5_opencv_convention_and_errors(tmp_path):
    from mapvla.data.hdf5 import read_libero_hdf5

    path = tmp_path / "LIVING_ROOM_SCENE1_put_it_demo.hdf5"
    truth = write_libero_hdf5(path, convention="opencv")
    e = read_libero_hdf5(path, demos=[0])[0]
    np.testing.assert_array_equal(e.images["agentview"], truth["demo_0"]["img"][:-1, :, ::-1])
    with pytest.raises(DatasetError, match="no demo_7"):
        read_libero_hdf5(path, demos=[7])
    with pytest.raises(DatasetError, match="unknown camera"):
        read_libero_hdf5(path, cameras=["front"])
    import h5py

    with h5py.File(path, "a") as f:
        del f["data/demo_2/obs/gripper_states"]
    with pytest.raises(DatasetError, match=r"data/demo_2: obs/gripper_states is missing"):
        read_libero_hdf5(path, demos=[2])
    with pytest.raises(DatasetError, match="no such file"):
        read_libero_hdf5(tmp_path / "nope.hdf5")


def test_hdf5_to_dataset(tmp_path):
    from mapvla.data.hdf5 import convert_libero_hdf5, instruction_from_filename

    assert instruction_from_filename("KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5") == "turn on the stove"
    a, b = (
        tmp_path / "KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5",
        tmp_path / "LIVING_ROOM_SCENE2_b_demo.hdf5",
    )
    write_libero_hdf5(a, lengths=(6, 6, 6))
    write_libero_hdf5(b, lengths=(8, 6, 6))
    summary = convert_libero_hdf5([a, b], tmp_path / "ds", suite="libero_10", task_ids=[2, 5])
    assert summary["episodes"] == 6
    ds = open_dataset(tmp_path / "ds")
    assert ds.episodes_for_task(task_id=5) == [3, 4, 5]
    assert ds.extras(3)["sim_states"].shape == (7, 20)
    assert ds.episode(3).images["agentview"].shape == (7, 8, 8, 3)
