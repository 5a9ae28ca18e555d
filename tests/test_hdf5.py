"""LIBERO's HDF5 demonstration files read as episodes, and converted into a dataset."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mapvla.data.lerobot import DatasetError, open_dataset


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
