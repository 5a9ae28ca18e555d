"""Reading LeRobot v3.0 datasets: arrays, metadata, images, extras, bulk frames, datasets made elsewhere."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from lerobot_demos import PSNR_BOUND, SIZE, rewrite_episodes, write_demo_dataset, write_foreign_dataset
from mapvla.data.lerobot import DatasetError, open_dataset, psnr


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    return write_demo_dataset(tmp_path_factory.mktemp("ds") / "demo")


def test_round_trip_arrays_and_metadata(written):
    root, eps, _, summary = written
    assert summary["episodes"] == 4 and summary["frames"] == sum(len(e) for e in eps)
    ds = open_dataset(root)
    assert len(ds) == 4 and ds.num_frames == summary["frames"]
    assert ds.tasks == {0: "put object 0 in the basket", 1: "put object 1 in the basket"}
    assert ds.cameras == ("agentview", "wrist") and ds.unread_features == ()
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


def test_episode_takes_the_policy_resize(written):
    root, eps, _, _ = written
    ds = open_dataset(root)
    native = ds.episode(1, cameras=["wrist"])
    seen = []

    def every_other_pixel(frames):
        seen.append(frames.shape)
        return np.ascontiguousarray(frames[:, ::2, ::2])

    r = ds.episode(1, cameras=["wrist"], resize=every_other_pixel)
    assert seen == [(len(eps[1]), SIZE, SIZE, 3)]  # called once per camera, on the stored frames
    np.testing.assert_array_equal(r.images["wrist"], native.images["wrist"][:, ::2, ::2])
    with pytest.raises(DatasetError, match="pass resize= or image_size=, not both"):
        ds.episode(1, image_size=16, resize=every_other_pixel)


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
    from mapvla.policies.pi0tiny.processing import frame_resize, resize_uint8

    fs = ds.load_frames(episodes=[3, 1], resize=frame_resize(16))
    n = len(eps[3]) + len(eps[1])
    assert len(fs) == n and fs.images["agentview"].shape == (n, 16, 16, 3)
    np.testing.assert_array_equal(fs.states[: len(eps[3])], eps[3].states)
    np.testing.assert_array_equal(fs.actions[len(eps[3]) :], eps[1].actions)
    assert fs.episode_ids == [3, 1] and fs.episode_tasks == [1, 1] and fs.instructions == [eps[3].instruction]
    np.testing.assert_array_equal(fs.frame[: len(eps[3])], np.arange(len(eps[3])))
    np.testing.assert_array_equal(fs.stages[: len(eps[3])], eps[3].stages)
    ref = resize_uint8(ds.episode(3).images["wrist"], 16)
    np.testing.assert_array_equal(fs.images["wrist"][: len(eps[3])], ref)
    mm = ds.load_frames(cameras=["agentview"], out_dir=tmp_path / "mm")
    assert isinstance(mm.images["agentview"], np.memmap) and (tmp_path / "mm" / "agentview.npy").exists()
    assert len(mm) == ds.num_frames
    no_img = ds.load_frames(images=False)
    assert no_img.images == {}


def test_load_frames_takes_the_policy_resize(written):
    import functools

    from mapvla.policies.pi0tiny.processing import resize_uint8

    root, eps, _, _ = written
    ds = open_dataset(root)
    native = ds.load_frames(episodes=[0], cameras=["wrist"])  # no resize: the stored size
    assert native.images["wrist"].shape == (len(eps[0]), SIZE, SIZE, 3)
    np.testing.assert_array_equal(native.images["wrist"], ds.episode(0).images["wrist"])
    given = ds.load_frames(episodes=[0, 2], resize=functools.partial(resize_uint8, size=8))
    for cam in ("agentview", "wrist"):
        ref = np.concatenate([resize_uint8(ds.episode(i).images[cam], 8) for i in (0, 2)])
        np.testing.assert_array_equal(given.images[cam], ref)
    with pytest.raises(TypeError):  # the data layer has no image size of its own any more
        ds.load_frames(image_size=8)
    with pytest.raises(DatasetError, match=r"the resize must map .* it gave \(32, 32, 3\)"):
        ds.load_frames(resize=lambda f: f[0])


def test_reads_foreign_dataset_with_png_images(tmp_path):
    imgs, states = write_foreign_dataset(tmp_path / "f")
    ds = open_dataset(tmp_path / "f")
    assert ds.keys.action == "actions" and ds.cameras == ("agentview",)
    assert ds.image_size("agentview") == (8, 8)
    r = ds.episode(1)
    np.testing.assert_array_equal(r.images["agentview"], imgs[5:])
    np.testing.assert_array_equal(r.states, states[5:])
    assert r.instruction == "pick it" and r.stages is None
    from mapvla.policies.pi0tiny.processing import frame_resize

    fs = ds.load_frames(resize=frame_resize(4))
    assert fs.images["agentview"].shape == (9, 4, 4, 3)


def test_episode_whose_frames_disagree_with_its_row(written, tmp_path):
    root = tmp_path / "d"
    shutil.copytree(written[0], root)

    def shift(rows):
        rows[2]["length"] += 1
        rows[2]["dataset_to_index"] += 1

    rewrite_episodes(root, shift)
    ds = open_dataset(root)
    with pytest.raises(DatasetError, match=r"episode 2: data/chunk-000/file-000.parquet has \d+ frames for it"):
        ds.episode(2, images=False)
    ds.episode(1, images=False)  # the others still read


def test_data_file_missing(written, tmp_path):
    root = tmp_path / "d"
    shutil.copytree(written[0], root)
    (root / "data/chunk-000/file-000.parquet").unlink()
    with pytest.raises(DatasetError, match="data file data/chunk-000/file-000.parquet is missing"):
        open_dataset(root).episode(0)


def test_video_shorter_than_episode(written, tmp_path):
    root = tmp_path / "d"
    shutil.copytree(written[0], root)

    def cut(rows):
        key = "videos/observation.images.wrist/to_timestamp"
        rows[1][key] -= 0.1

    rewrite_episodes(root, cut)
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


def test_frame_set_from_episodes_takes_the_policy_resize(written):
    import functools

    from mapvla.data.frames import FrameSet
    from mapvla.policies.pi0tiny.processing import resize_uint8

    root, eps, _, _ = written
    loaded = list(open_dataset(root).episodes([0, 1]))
    given = FrameSet.from_episodes(loaded, cameras=("wrist",), resize=functools.partial(resize_uint8, size=8))
    ref = np.concatenate([resize_uint8(e.images["wrist"], 8) for e in loaded])
    np.testing.assert_array_equal(given.images["wrist"], ref)
    assert given.images["wrist"].shape == (len(eps[0]) + len(eps[1]), 8, 8, 3)
    native = FrameSet.from_episodes(loaded, cameras=("wrist",))
    np.testing.assert_array_equal(native.images["wrist"][: len(eps[0])], loaded[0].images["wrist"])
    with pytest.raises(
        ValueError, match=r"cameras must be a sequence of camera names, got 8 \(to resize, pass resize="
    ):
        FrameSet.from_episodes(loaded, 8)  # the removed positional image size
