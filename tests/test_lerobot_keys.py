"""Key maps: which dataset feature plays which role, given or detected."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lerobot_demos import PSNR_BOUND, make_episode, write_demo_dataset
from mapvla.data.episode import Episode
from mapvla.data.lerobot import (
    LIBERO_LEROBOT_KEYS,
    DatasetError,
    KeyMap,
    detect_keys,
    open_dataset,
    psnr,
    write_dataset,
)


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


def test_keys_that_are_not_there(tmp_path):
    root = write_demo_dataset(tmp_path / "d")[0]
    with pytest.raises(DatasetError, match="state feature 'obs.s'"):
        open_dataset(root, keys=KeyMap(state="obs.s"))
    with pytest.raises(DatasetError, match="no state feature"):
        detect_keys({"action": {"dtype": "float32", "shape": [7]}})


def test_key_map_json_round_trip():
    for keys in (KeyMap(), LIBERO_LEROBOT_KEYS):
        assert KeyMap.from_json(json.loads(json.dumps(keys.to_json()))) == keys


def _other_robot(i: int, t: int) -> Episode:
    """An episode of another robot: 14-D state, 6-D action, cameras under names mapvla does not know."""
    ep = make_episode(i, t, task=0)
    rng = np.random.default_rng(100 + i)
    return Episode(
        instruction="fold the cloth",
        states=rng.normal(size=(t, 14)).astype(np.float32),
        actions=rng.normal(size=(t, 6)).astype(np.float32),
        images={"front": ep.images["agentview"], "side": ep.images["wrist"]},
    )


OTHER_KEYS = KeyMap(
    cameras=(("front", "observation.images.front"), ("side", "observation.images.side")),
    eef_pos=None,
    eef_quat=None,
    gripper_qpos=None,
    stage=None,
)


def test_cameras_are_mapped_or_left_out_by_name_never_dropped(tmp_path):
    eps = [_other_robot(i, 9) for i in range(2)]
    write_dataset(eps, tmp_path / "other", keys=OTHER_KEYS, mapvla_extras=False)
    with pytest.raises(
        DatasetError,
        match=r"camera feature\(s\) \['observation.images.front', 'observation.images.side'\] are not mapped"
        r".*cameras=\{'observation.images.front': '<name or None>'",
    ):
        open_dataset(tmp_path / "other")
    with pytest.raises(DatasetError, match=r"\['observation.images.side'\] are not mapped"):
        open_dataset(tmp_path / "other", cameras={"observation.images.front": "agentview"})
    ds = open_dataset(
        tmp_path / "other", cameras={"observation.images.front": "agentview", "observation.images.side": None}
    )
    assert ds.cameras == ("agentview",) and ds.keys.ignored == ("observation.images.side",)
    assert ds.unread_features == ("observation.images.side",)
    r = ds.episode(1)
    assert set(r.images) == {"agentview"}
    assert psnr(r.images["agentview"], eps[1].images["front"]) > PSNR_BOUND
    both = open_dataset(tmp_path / "other", keys=OTHER_KEYS)
    assert both.cameras == ("front", "side")
    with pytest.raises(DatasetError, match="left-out camera feature 'observation.images.top' is not among"):
        open_dataset(tmp_path / "other", cameras={"observation.images.front": "a", "observation.images.top": None})
    with pytest.raises(DatasetError, match=r"camera name\(s\) \['a'\] given to more than one feature"):
        open_dataset(tmp_path / "other", cameras={"observation.images.front": "a", "observation.images.side": "a"})
    with pytest.raises(DatasetError, match="camera 'x' feature 'observation.state' is 'float32', not images"):
        open_dataset(
            tmp_path / "other",
            cameras={"observation.state": "x", "observation.images.front": None, "observation.images.side": None},
        )


def test_state_and_action_sizes_come_from_the_dataset(tmp_path):
    eps = [_other_robot(i, 7 + i) for i in range(2)]
    write_dataset(eps, tmp_path / "other", keys=OTHER_KEYS, mapvla_extras=False)
    info = json.loads((tmp_path / "other/meta/info.json").read_text())
    assert info["features"]["observation.state"] == {"dtype": "float32", "shape": [14], "names": None}
    ds = open_dataset(tmp_path / "other", keys=OTHER_KEYS)
    assert (ds.state_dim, ds.action_dim) == (14, 6)
    r = ds.episode(1, images=False)
    np.testing.assert_array_equal(r.states, eps[1].states)
    np.testing.assert_array_equal(r.actions, eps[1].actions)
    fs = ds.load_frames(cameras=["side"])
    assert fs.states.shape == (15, 14) and fs.actions.shape == (15, 6) and fs.images["side"].shape == (15, 32, 32, 3)
