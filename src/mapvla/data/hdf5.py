"""LIBERO's original HDF5 demonstration files, read as mapvla :class:`Episode` objects.

A LIBERO demo file (one task, e.g. ``libero_10/KITCHEN_SCENE3_turn_on_the_stove_..._demo.hdf5``) holds::

    data.attrs: problem_info (JSON: problem_name, domain_name, language_instruction), env_args (JSON),
                bddl_file_name, macros_image_convention ("opengl" or "opencv"), num_demos, total
    data/demo_N/actions          (T, 7)   OSC_POSE delta + gripper, as in mapvla
    data/demo_N/states           (T, D)   flattened MuJoCo states
    data/demo_N/obs/agentview_rgb, eye_in_hand_rgb   (T, H, W, 3) uint8
    data/demo_N/obs/ee_pos (T, 3), ee_ori (T, 3) axis-angle, ee_states (T, 6), gripper_states (T, 2),
                    joint_states (T, 7)

Conversions to mapvla's conventions:

* **state** (8-D) = ``ee_pos`` + ``ee_ori`` + ``gripper_states``: LIBERO computed ``ee_ori`` with robosuite's
  ``quat2axisangle`` of ``robot0_eef_quat`` and ``gripper_states`` is ``robot0_gripper_qpos``, the same
  quantities :func:`mapvla.envs.libero.env.make_state` uses. ``eef_quat`` (x, y, z, w) is recovered from the
  axis-angle (exactly the inverse of ``quat2axisangle``).
* **images**: stored as robosuite returned them. With the ``"opengl"`` convention (LIBERO's default) they are
  upside down; mapvla's policy view (:meth:`LiberoEnv.render`) is that image rotated by 180 degrees, i.e.
  ``img[::-1, ::-1]``. With ``"opencv"`` (already flipped upright) it is ``img[:, ::-1]``.
* **alignment**: LIBERO's ``create_dataset.py`` replays the human actions and stores the observation
  returned by ``env.step(actions[j])`` at index ``j``, beside ``states[j]``, the state *before* that action.
  mapvla's episodes pair each observation with the action taken *after* it, so by default
  (``align="shift"``) frame ``k`` is observation ``k`` with ``actions[k + 1]`` and ``states[k + 1]``
  (T - 1 frames). ``align="none"`` keeps the file's indexing.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

import numpy as np

from mapvla.data.episode import Episode, EpisodeError, is_noop
from mapvla.data.lerobot import DatasetError, DatasetWriter

#: mapvla camera -> dataset name in ``obs/``
HDF5_CAMERAS = {"agentview": "agentview_rgb", "wrist": "eye_in_hand_rgb"}


def axisangle2quat(vec: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle -> (..., 4) quaternion (x, y, z, w): the inverse of robosuite's quat2axisangle."""
    v = np.asarray(vec, dtype=np.float64)
    angle = np.linalg.norm(v, axis=-1, keepdims=True)
    safe = np.where(angle > 1e-12, angle, 1.0)
    xyz = np.where(angle > 1e-12, v / safe * np.sin(angle / 2.0), 0.0)
    w = np.cos(angle / 2.0)
    return np.concatenate([xyz, w], axis=-1)


def _decode(v) -> str:
    return v.decode("utf-8") if isinstance(v, bytes | np.bytes_) else str(v)


def _demo_keys(data, path) -> list[str]:
    keys = [k for k in data if re.fullmatch(r"demo_\d+", k)]
    if not keys:
        raise DatasetError(f"{path}: no data/demo_N groups (found {sorted(data)[:10]})")
    return sorted(keys, key=lambda k: int(k.split("_")[1]))


def instruction_from_filename(path: str | os.PathLike) -> str:
    """``KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5`` -> ``"turn on the stove"`` (scene prefix dropped)."""
    stem = Path(path).stem
    stem = re.sub(r"_demo$", "", stem)
    words = stem.split("_")
    while words and (words[0].isupper() or re.fullmatch(r"[A-Z]+\d*", words[0] or "")):
        words.pop(0)
    return " ".join(words)


def libero_hdf5_info(path: str | os.PathLike) -> dict:
    """The file-level attributes of a LIBERO demo file (instruction, problem, image convention, demo keys)."""
    import h5py

    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: no such file")
    with h5py.File(path, "r") as f:
        if "data" not in f:
            raise DatasetError(f"{path}: not a LIBERO demo file (no 'data' group)")
        data = f["data"]
        attrs = {k: data.attrs[k] for k in data.attrs}
        problem = {}
        if "problem_info" in attrs:
            try:
                problem = json.loads(_decode(attrs["problem_info"]))
            except json.JSONDecodeError as e:
                raise DatasetError(f"{path}: data.attrs['problem_info'] is not JSON: {e}") from e
        lang = problem.get("language_instruction")
        if isinstance(lang, list):
            lang = " ".join(str(w) for w in lang)
        instruction = (lang or "").strip() or instruction_from_filename(path)
        env_args = {}
        if "env_args" in attrs:
            try:
                env_args = json.loads(_decode(attrs["env_args"]))
            except json.JSONDecodeError:
                env_args = {}
        return {
            "path": str(path),
            "instruction": instruction,
            "problem_name": problem.get("problem_name"),
            "domain_name": problem.get("domain_name"),
            "bddl_file": _decode(attrs["bddl_file_name"]) if "bddl_file_name" in attrs else None,
            "image_convention": _decode(attrs.get("macros_image_convention", "opengl")),
            "env_args": env_args,
            "demos": _demo_keys(data, path),
        }


def _policy_view(images: np.ndarray, convention: str, where: str) -> np.ndarray:
    if convention == "opengl":
        return np.ascontiguousarray(images[:, ::-1, ::-1])
    if convention == "opencv":
        return np.ascontiguousarray(images[:, :, ::-1])
    raise DatasetError(f"{where}: unknown macros_image_convention {convention!r} (expected opengl or opencv)")


def _noop_keep(actions: np.ndarray) -> np.ndarray:
    """Frames to keep when dropping no-op actions (tiny motion with an unchanged gripper command), as
    OpenVLA's LIBERO regeneration does: :func:`~mapvla.data.episode.is_noop` without the finger condition."""
    keep = np.ones(len(actions), dtype=bool)
    prev = None
    for i, a in enumerate(actions):
        keep[i] = not is_noop(a, prev)
        prev = a[6]
    return keep


def _frame_index(n: int, align: str, where: str) -> tuple[np.ndarray, np.ndarray]:
    """(observation rows, action/state rows) for ``n`` stored steps."""
    if align == "shift":
        return np.arange(0, n - 1), np.arange(1, n)
    if align == "none":
        return np.arange(n), np.arange(n)
    raise DatasetError(f"{where}: align must be 'shift' or 'none', got {align!r}")


def iter_libero_hdf5(
    path: str | os.PathLike,
    *,
    images: bool = True,
    cameras: Sequence[str] = ("agentview", "wrist"),
    demos: Sequence[str | int] | None = None,
    align: str = "shift",
    drop_noops: bool = False,
    suite: str | None = None,
    task_id: int | None = None,
    with_extras: bool = False,
) -> Iterator[Episode] | Iterator[tuple[Episode, dict[str, np.ndarray]]]:
    """Episodes of a LIBERO demo file, in demo order (``demo_2`` before ``demo_10``).

    ``demos`` selects demos by key or number; ``drop_noops`` removes no-op actions; ``with_extras`` yields
    ``(episode, {"sim_states": (T, D) float64})`` pairs instead. See the module docstring for the conversions.
    """
    import h5py

    info = libero_hdf5_info(path)
    path = Path(path)
    unknown = [c for c in cameras if c not in HDF5_CAMERAS]
    if unknown:
        raise DatasetError(f"{path}: unknown camera(s) {unknown}; LIBERO files have {list(HDF5_CAMERAS)}")
    keys = info["demos"]
    if demos is not None:
        wanted = [d if isinstance(d, str) else f"demo_{int(d)}" for d in demos]
        missing = [d for d in wanted if d not in keys]
        if missing:
            raise DatasetError(f"{path}: no {missing[0]} (the file has {len(keys)} demos)")
        keys = wanted
    with h5py.File(path, "r") as f:
        for key in keys:
            where = f"{path}: data/{key}"
            g = f["data"][key]
            ep, extras = _read_demo(g, info, where, images, cameras, align, drop_noops, suite, task_id)
            yield (ep, extras) if with_extras else ep


def _read_demo(g, info, where, images, cameras, align, drop_noops, suite, task_id):
    if "actions" not in g or "obs" not in g:
        raise DatasetError(f"{where}: needs 'actions' and 'obs'")
    obs = g["obs"]
    actions = np.asarray(g["actions"], dtype=np.float32)
    n = len(actions)

    def field(name: str, dim: int) -> np.ndarray:
        if name not in obs:
            raise DatasetError(f"{where}: obs/{name} is missing (needed for the 8-D state)")
        a = np.asarray(obs[name], dtype=np.float64)
        if a.shape != (n, dim):
            raise DatasetError(f"{where}: obs/{name} has shape {a.shape}, expected ({n}, {dim}) like actions")
        return a

    if "ee_pos" in obs and "ee_ori" in obs:
        pos, ori = field("ee_pos", 3), field("ee_ori", 3)
    else:
        ee = field("ee_states", 6)
        pos, ori = ee[:, :3], ee[:, 3:]
    grip = field("gripper_states", 2)
    o_rows, a_rows = _frame_index(n, align, where)
    if drop_noops:
        keep = _noop_keep(actions[a_rows])
        o_rows, a_rows = o_rows[keep], a_rows[keep]
    if len(o_rows) == 0:
        raise DatasetError(f"{where}: no frames left ({n} stored steps, align={align!r})")
    states = np.concatenate([pos, ori, grip], axis=1)[o_rows].astype(np.float32)
    ims = None
    if images:
        ims = {}
        for cam in cameras:
            name = HDF5_CAMERAS[cam]
            if name not in obs:
                raise DatasetError(f"{where}: obs/{name} is missing (camera {cam!r})")
            ds = obs[name]
            if ds.shape[0] != n:
                raise DatasetError(f"{where}: obs/{name} has {ds.shape[0]} frames, actions has {n}")
            ims[cam] = _policy_view(
                np.asarray(ds[o_rows.min() : o_rows.max() + 1])[o_rows - o_rows.min()],
                info["image_convention"],
                where,
            )
    extras = {}
    if "states" in g:
        sim = np.asarray(g["states"], dtype=np.float64)
        if len(sim) != n:
            raise DatasetError(f"{where}: states has {len(sim)} rows, actions has {n}")
        extras["sim_states"] = sim[a_rows]
    meta = {"source": Path(info["path"]).name, "demo": g.name.rsplit("/", 1)[-1], "align": align}
    if "num_samples" in g.attrs:
        meta["num_samples"] = int(g.attrs["num_samples"])
    ep = Episode(
        instruction=info["instruction"],
        states=states,
        actions=actions[a_rows],
        suite=suite,
        task_id=task_id,
        eef_pos=pos[o_rows].astype(np.float32),
        eef_quat=axisangle2quat(ori[o_rows]).astype(np.float32),
        gripper_qpos=grip[o_rows].astype(np.float32),
        images=ims,
        meta=meta,
    )
    try:
        ep.validate(where)
    except EpisodeError as e:
        raise DatasetError(str(e)) from e
    return ep, extras


def read_libero_hdf5(path: str | os.PathLike, **kwargs) -> list[Episode]:
    """All episodes of a LIBERO demo file (see :func:`iter_libero_hdf5` for the options)."""
    kwargs.pop("with_extras", None)
    return list(iter_libero_hdf5(path, **kwargs))


def convert_libero_hdf5(
    paths: Iterable[str | os.PathLike],
    out: str | os.PathLike,
    *,
    suite: str | None = None,
    task_ids: Sequence[int] | None = None,
    images: bool = True,
    sim_states: bool = True,
    align: str = "shift",
    drop_noops: bool = False,
    **writer_kwargs,
) -> dict:
    """Convert LIBERO demo files into one mapvla dataset (``task_ids[i]``: benchmark id of file ``i``)."""
    paths = [Path(p) for p in paths]
    if task_ids is not None and len(task_ids) != len(paths):
        raise DatasetError(f"{out}: {len(task_ids)} task ids for {len(paths)} files")
    with DatasetWriter(out, **writer_kwargs) as w:
        for i, p in enumerate(paths):
            tid = None if task_ids is None else int(task_ids[i])
            for ep, extras in iter_libero_hdf5(
                p,
                images=images,
                align=align,
                drop_noops=drop_noops,
                suite=suite,
                task_id=tid,
                with_extras=True,
            ):
                w.add_episode(ep, extras=extras if sim_states else None)
        return w.close()


if __name__ == "__main__":  # python -m mapvla.data.hdf5 ... is mapvla convert-hdf5 ...
    import sys

    from mapvla.cli import main

    main(["convert-hdf5", *sys.argv[1:]])
