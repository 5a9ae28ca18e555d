"""Dataset interop with LeRobot itself (lerobot 0.7.1, Python >= 3.12; skipped where it is not installed).

Both ways, on real code paths, offline:

* LeRobot opens a dataset mapvla wrote, with the same pixels as mapvla's reader; ``LeRobotDataset.resume``
  appends an episode (encoded as ``info.json`` records it), and both LeRobot and mapvla reopen the result.
* mapvla reads a dataset LeRobot wrote with its own sizes and camera keys (14-D state, 6-D action, an AV1
  video camera and a PNG camera), pixel-identical to LeRobot's decoding, once its cameras are mapped.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # nothing here may reach a hub (read when the hub client loads)
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
pytest.importorskip("lerobot")

from lerobot.configs.video import RGBEncoderConfig  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

from lerobot_demos import make_episode, write_demo_dataset  # noqa: E402
from mapvla.data.lerobot import DatasetError, open_dataset, psnr  # noqa: E402

COMMITTED = Path(__file__).resolve().parents[1] / "artifacts" / "data" / "libero10-t5t6"
CAMERA_KEYS = ("observation.images.agentview", "observation.images.wrist")


def lerobot_uint8(chw: object) -> np.ndarray:
    """A LeRobot image item (float CHW in [0, 1]) as the HWC uint8 frame it was decoded from."""
    return np.round(np.asarray(chw).transpose(1, 2, 0) * 255.0).astype(np.uint8)


def episode_frames(ds: LeRobotDataset, episode_index: int) -> list[dict]:
    start = int(ds.meta.episodes[episode_index]["dataset_from_index"])
    stop = int(ds.meta.episodes[episode_index]["dataset_to_index"])
    return [ds[i] for i in range(start, stop)]


def codecs_of(root: Path, key: str) -> list[tuple[str, bool]]:
    """(codec, has B-frames) of every mp4 of one camera."""
    import av

    out = []
    for path in sorted((root / "videos" / key).rglob("*.mp4")):
        with av.open(str(path)) as c:
            s = c.streams.video[0]
            pts = [p.pts for p in c.demux(s) if p.dts is not None]
            out.append((s.codec_context.name, pts != sorted(pts)))  # B-frames show as out-of-order pts
    return out


@pytest.fixture(scope="module")
def mapvla_written(tmp_path_factory):
    return write_demo_dataset(tmp_path_factory.mktemp("mapvla") / "demo")


# ------------------------------------------------------------------------------------ LeRobot reads mapvla
def test_lerobot_opens_a_mapvla_dataset_with_the_same_pixels(mapvla_written):
    root, eps, _, _ = mapvla_written
    ds = LeRobotDataset("mapvla/demo", root=root)
    assert ds.meta.total_episodes == 4 and len(ds) == sum(len(e) for e in eps)
    assert ds.meta.video_keys == list(CAMERA_KEYS)
    ours = open_dataset(root).episode(2)
    frames = episode_frames(ds, 2)
    assert [f["task"] for f in frames] == [eps[2].instruction] * len(eps[2])
    np.testing.assert_array_equal(np.stack([np.asarray(f["observation.state"]) for f in frames]), ours.states)
    np.testing.assert_array_equal(np.stack([np.asarray(f["action"]) for f in frames]), ours.actions)
    for cam, key in zip(("agentview", "wrist"), CAMERA_KEYS, strict=True):
        theirs = np.stack([lerobot_uint8(f[key]) for f in frames])
        np.testing.assert_array_equal(theirs, ours.images[cam])


def test_mapvla_episodes_table_has_exactly_lerobots_columns(mapvla_written, tmp_path):
    """What LeRobot itself writes for the same features is the reference (its quantiles, no extra columns)."""
    import pyarrow.parquet as pq

    root = mapvla_written[0]
    info = json.loads((root / "meta/info.json").read_text())
    ref = tmp_path / "ref"
    features = {k: v for k, v in info["features"].items() if k not in ("timestamp", "frame_index", "episode_index")}
    features = {k: v for k, v in features.items() if k not in ("index", "task_index")}
    ds = LeRobotDataset.create("mapvla/ref", fps=20, features=features, root=ref, rgb_encoder=_encoder(info))
    _append(ds, make_episode(7, 6, task=0))
    ds.finalize()
    theirs = pq.read_schema(ref / "meta/episodes/chunk-000/file-000.parquet").names
    ours = pq.read_schema(root / "meta/episodes/chunk-000/file-000.parquet").names
    assert sorted(ours) == sorted(theirs)
    assert {f"stats/action/{q}" for q in ("q01", "q10", "q50", "q90", "q99")} <= set(ours)


def _encoder(info: dict) -> RGBEncoderConfig:
    """The encoder ``info.json`` records for the cameras, rebuilt by LeRobot's own parser."""
    (first,) = {json.dumps(info["features"][k]["info"], sort_keys=True) for k in CAMERA_KEYS}
    return RGBEncoderConfig.from_video_info(json.loads(first))


def _append(ds: LeRobotDataset, ep) -> None:
    for k in range(len(ep)):
        ds.add_frame(
            {
                "observation.state": ep.states[k],
                "action": ep.actions[k],
                "observation.eef_pos": ep.eef_pos[k],
                "observation.eef_quat": ep.eef_quat[k],
                "observation.gripper_qpos": ep.gripper_qpos[k],
                "annotation.stage": np.array([ep.stages[k]], np.int64),
                "observation.images.agentview": ep.images["agentview"][k],
                "observation.images.wrist": ep.images["wrist"][k],
                "task": ep.instruction,
            }
        )
    ds.save_episode()


def test_lerobot_resumes_appends_and_both_reopen(mapvla_written, tmp_path):
    root = tmp_path / "resumed"
    shutil.copytree(mapvla_written[0], root)
    info = json.loads((root / "meta/info.json").read_text())
    enc = _encoder(info)
    assert (enc.vcodec, enc.pix_fmt, enc.g, enc.crf) == ("h264", "yuv420p", 40, 10)
    new = make_episode(9, 15, task=1)
    ds = LeRobotDataset.resume("mapvla/demo", root=root, rgb_encoder=enc)
    _append(ds, new)
    ds.finalize()

    again = LeRobotDataset("mapvla/demo", root=root)
    assert again.meta.total_episodes == 5 and again.meta.total_tasks == 2
    last = episode_frames(again, 4)
    np.testing.assert_array_equal(np.stack([np.asarray(f["action"]) for f in last]), new.actions)
    # the codec info.json records is the codec of every file, the appended one included
    recorded = json.loads((root / "meta/info.json").read_text())["features"]
    for key in CAMERA_KEYS:
        assert codecs_of(root, key) == [(recorded[key]["info"]["video.codec"], False)] * 2

    ours = open_dataset(root)
    assert len(ours) == 5
    r = ours.episode(4)
    np.testing.assert_array_equal(r.actions, new.actions)
    np.testing.assert_array_equal(r.stages, new.stages)
    assert r.instruction == new.instruction and r.suite is None and r.meta == {}  # no mapvla metadata for it
    for cam, key in zip(("agentview", "wrist"), CAMERA_KEYS, strict=True):
        np.testing.assert_array_equal(r.images[cam], np.stack([lerobot_uint8(f[key]) for f in last]))
    assert ours.episode(1, images=False).suite == "libero_10"  # the earlier episodes keep theirs
    assert ours.extras(4) == {} and ours.extras(1)["sim_states"].shape[0] == len(mapvla_written[1][1])


def test_lerobot_opens_the_committed_dataset_with_the_same_pixels():
    if not (COMMITTED / "meta/info.json").exists():
        pytest.skip(f"{COMMITTED} is not here")
    ds = LeRobotDataset("mapvla/libero10-t5t6", root=COMMITTED)
    ours = open_dataset(COMMITTED)
    assert ds.meta.total_episodes == len(ours) and len(ds) == ours.num_frames
    start = int(ds.meta.episodes[len(ours) - 1]["dataset_from_index"])
    mine = ours.episode(len(ours) - 1)
    for k in (0, len(mine) // 2, len(mine) - 1):  # a few frames of the last episode, inside the shared mp4s
        item = ds[start + k]
        np.testing.assert_array_equal(np.asarray(item["observation.state"]), mine.states[k])
        np.testing.assert_array_equal(lerobot_uint8(item["observation.images.wrist"]), mine.images["wrist"][k])


# ------------------------------------------------------------------------------------ mapvla reads LeRobot
@pytest.fixture(scope="module")
def lerobot_written(tmp_path_factory):
    """A dataset written by LeRobot: 14-D state, 6-D action, an AV1 video camera and a PNG camera under
    keys mapvla does not know."""
    root = tmp_path_factory.mktemp("lerobot") / "bimanual"
    features = {
        "observation.state": {"dtype": "float32", "shape": [14], "names": None},
        "action": {"dtype": "float32", "shape": [6], "names": None},
        "observation.images.front": {"dtype": "video", "shape": [32, 32, 3], "names": ["height", "width", "channels"]},
        "observation.images.side": {"dtype": "image", "shape": [16, 16, 3], "names": ["height", "width", "channels"]},
    }
    ds = LeRobotDataset.create("someone/bimanual", fps=10, features=features, root=root)
    rng = np.random.default_rng(0)
    truth = []
    for e, t in enumerate((8, 5)):
        ep = make_episode(e, t, task=e)
        states = rng.normal(size=(t, 14)).astype(np.float32)
        actions = rng.normal(size=(t, 6)).astype(np.float32)
        side = rng.integers(0, 255, (t, 16, 16, 3), dtype=np.uint8)
        for k in range(t):
            ds.add_frame(
                {
                    "observation.state": states[k],
                    "action": actions[k],
                    "observation.images.front": ep.images["agentview"][k],
                    "observation.images.side": side[k],
                    "task": f"fold cloth {e}",
                }
            )
        ds.save_episode()
        truth.append({"states": states, "actions": actions, "side": side})
    ds.finalize()
    return root, truth


def test_mapvla_refuses_to_drop_a_camera_it_does_not_know(lerobot_written):
    root, _ = lerobot_written
    with pytest.raises(
        DatasetError,
        match=r"\['observation.images.front', 'observation.images.side'\] are not mapped to a mapvla camera"
        r".*cameras=\{'observation.images.front': '<name or None>'",
    ):
        open_dataset(root)  # neither key is one mapvla knows: both are named, none is dropped
    with pytest.raises(DatasetError, match="left-out camera feature 'observation.images.top' is not among"):
        open_dataset(root, cameras={"observation.images.front": "agentview", "observation.images.top": None})
    with pytest.raises(DatasetError, match=r"\['observation.images.side'\] are not mapped"):
        open_dataset(root, cameras={"observation.images.front": "agentview"})


def test_mapvla_reads_a_lerobot_dataset_pixel_identically(lerobot_written):
    root, truth = lerobot_written
    ds = open_dataset(root, cameras={"observation.images.front": "agentview", "observation.images.side": "wrist"})
    assert (ds.state_dim, ds.action_dim, ds.cameras) == (14, 6, ("agentview", "wrist"))
    theirs = LeRobotDataset("someone/bimanual", root=root)
    for e, tr in enumerate(truth):
        r = ds.episode(e)
        np.testing.assert_array_equal(r.states, tr["states"])
        np.testing.assert_array_equal(r.actions, tr["actions"])
        np.testing.assert_array_equal(r.images["wrist"], tr["side"])  # PNG: lossless
        frames = episode_frames(theirs, e)
        np.testing.assert_array_equal(
            r.images["agentview"], np.stack([lerobot_uint8(f["observation.images.front"]) for f in frames])
        )
        assert r.instruction == f"fold cloth {e}"
    fs = ds.load_frames()
    assert fs.states.shape == (13, 14) and fs.actions.shape == (13, 6) and fs.images["wrist"].shape == (13, 16, 16, 3)
    only_front = open_dataset(root, cameras={"observation.images.front": "agentview", "observation.images.side": None})
    assert only_front.cameras == ("agentview",) and set(only_front.episode(1).images) == {"agentview"}


@pytest.mark.slow
def test_the_committed_dataset_once_upgraded_takes_a_lerobot_episode(tmp_path):
    """The committed dataset (format version 1): upgraded in a copy, LeRobot appends an episode to it and
    both readers reopen it (about 30 s: the upgrade decodes every video once)."""
    from mapvla.data.lerobot import upgrade_dataset

    if not (COMMITTED / "meta/info.json").exists():
        pytest.skip(f"{COMMITTED} is not here")
    root = tmp_path / "committed"
    shutil.copytree(COMMITTED, root)
    assert upgrade_dataset(root) is True
    n = len(open_dataset(root))
    src = open_dataset(root).episode(0)
    new = replace(src, **{f: getattr(src, f)[:12] for f in ("states", "actions", "eef_pos", "eef_quat")})
    new = replace(new, gripper_qpos=src.gripper_qpos[:12], stages=src.stages[:12])
    new.images = {c: v[:12] for c, v in src.images.items()}
    info = json.loads((root / "meta/info.json").read_text())
    ds = LeRobotDataset.resume("mapvla/libero10-t5t6", root=root, rgb_encoder=_encoder(info))
    _append(ds, new)
    ds.finalize()
    again = LeRobotDataset("mapvla/libero10-t5t6", root=root)
    assert again.meta.total_episodes == n + 1
    for key in CAMERA_KEYS:
        assert {c for c, _ in codecs_of(root, key)} == {info["features"][key]["info"]["video.codec"]}
        assert not any(b for _, b in codecs_of(root, key))
    r = open_dataset(root).episode(n)
    np.testing.assert_array_equal(r.actions, new.actions)
    assert np.mean([psnr(r.images[c], new.images[c]) for c in new.images]) > 35  # re-encoded by LeRobot
