"""Reading the scene from the simulator: robot, object and fixture poses, joints, collision geoms.

The experts are privileged: they read the simulator's state instead of images. Everything here is a read of
``env.raw_obs`` (robosuite's observables after the last step) or of ``env.sim`` (MuJoCo's data), returned as
fresh float64 arrays that the caller may modify.

Two robot frames are servoed, both described with :func:`~mapvla.experts.geometry.down_frame` headings:

- the *end-effector frame* (``robot0_eef_quat``, :func:`eef_mat`): the fingers close along its **y** axis, so
  an eef heading ``h`` closes the fingers along ``h - 90`` degrees. The pick-and-place skills use it.
- the *grip site frame* (``gripper0_grip_site``, :func:`grip_mat`), the frame the OSC controller itself
  servos: the fingers close along its **x** axis (the *finger axis*, at heading :func:`finger_angle`). The
  articulated skills use it, since a tilt about the finger axis is a rotation about a frame axis there.

The eef frame is the grip site frame turned by +90 degrees about its own z axis
(``eef_mat = grip_mat @ rot_z(pi/2)``, :data:`EEF_IN_GRIP`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from mapvla.experts.geometry import Vec, heading, quat_to_mat, rot_z

if TYPE_CHECKING:
    from mapvla.envs.libero.env import LiberoEnv

GRIP_SITE = "gripper0_grip_site"
#: The eef frame in grip site coordinates.
EEF_IN_GRIP = rot_z(np.pi / 2)
#: Body-name prefixes of the robot itself (never an obstacle for a grasp).
ROBOT_PREFIXES = ("robot0_", "gripper0_", "mount0_")


# --------------------------------------------------------------------------- robot


def eef_pos(env: LiberoEnv) -> Vec:
    """End-effector position (the grip site's, as robosuite reports it)."""
    return np.asarray(env.raw_obs["robot0_eef_pos"], dtype=np.float64).copy()


def eef_mat(env: LiberoEnv) -> Vec:
    """Orientation of the end-effector frame (fingers closing along its y axis)."""
    return quat_to_mat(env.raw_obs["robot0_eef_quat"])


def eef_yaw(env: LiberoEnv) -> float:
    """Heading of the eef frame's x axis (about 0 at the robot's start orientation)."""
    return heading(eef_mat(env))


def grip_mat(env: LiberoEnv) -> Vec:
    """Orientation of the grip site (the frame the OSC controller servos). Its x axis is the finger axis."""
    sim = env.sim
    return np.asarray(sim.data.site_xmat[sim.model.site_name2id(GRIP_SITE)], dtype=np.float64).reshape(3, 3).copy()


def finger_angle(env: LiberoEnv) -> float:
    """Heading of the finger axis (pi/2 at the robot's start: fingers closing along world y)."""
    return heading(grip_mat(env))


# --------------------------------------------------------------------------- objects and fixtures


def body_pos(env: LiberoEnv, name: str) -> Vec:
    """World position of an object (robosuite observable ``<name>_pos``) or of any MuJoCo body."""
    key = f"{name}_pos"
    if key in env.raw_obs:
        return np.asarray(env.raw_obs[key], dtype=np.float64).copy()
    sim = env.sim
    return np.asarray(sim.data.body_xpos[sim.model.body_name2id(name)], dtype=np.float64).copy()


def body_mat(env: LiberoEnv, name: str) -> Vec:
    """World orientation of an object (its ``<name>_quat`` observable) or of any MuJoCo body.

    The observable is what the pick-and-place experts were tuned on; :func:`frame_of` reads MuJoCo's body
    frame directly (the same rotation up to the observable's float rounding).
    """
    key = f"{name}_quat"
    if key in env.raw_obs:
        return quat_to_mat(env.raw_obs[key])
    sim = env.sim
    return np.asarray(sim.data.body_xmat[sim.model.body_name2id(name)], dtype=np.float64).reshape(3, 3).copy()


def frame_of(env: LiberoEnv, name: str) -> Vec:
    """Orientation of a MuJoCo body, or of an object (its ``<name>_main`` body), read from the simulator."""
    sim = env.sim
    names = sim.model.body_names
    body = name if name in names else f"{name}_main"
    return np.asarray(sim.data.body_xmat[sim.model.body_name2id(body)], dtype=np.float64).reshape(3, 3).copy()


def local_point(env: LiberoEnv, body: str, offset: Vec) -> Vec:
    """World position of a point given in a body's frame."""
    return body_pos(env, body) + frame_of(env, body) @ np.asarray(offset, dtype=np.float64)


def site_pos(env: LiberoEnv, name: str) -> Vec:
    """World position of a MuJoCo site (LIBERO's goal regions are sites)."""
    sim = env.sim
    return np.asarray(sim.data.site_xpos[sim.model.site_name2id(name)], dtype=np.float64).copy()


def joint_qpos(env: LiberoEnv, name: str) -> float:
    """Position of a one-degree-of-freedom joint (a drawer's slide, a door's hinge, a knob)."""
    sim = env.sim
    return float(sim.data.qpos[sim.model.get_joint_qpos_addr(name)])


def geom_pos(env: LiberoEnv, name: str) -> Vec:
    """World position of a named geom's centre."""
    sim = env.sim
    return np.asarray(sim.data.geom_xpos[sim.model.geom_name2id(name)], dtype=np.float64).copy()


def geom_box(env: LiberoEnv, name: str) -> tuple[Vec, Vec]:
    """World-axis-aligned bounds ``(lo, hi)`` of a box geom."""
    sim = env.sim
    g = sim.model.geom_name2id(name)
    r = np.asarray(sim.data.geom_xmat[g], dtype=np.float64).reshape(3, 3)
    half = np.abs(r) @ np.asarray(sim.model.geom_size[g], dtype=np.float64)
    c = np.asarray(sim.data.geom_xpos[g], dtype=np.float64)
    return c - half, c + half


def collision_geoms(env: LiberoEnv, obj: str) -> list[int]:
    """MuJoCo ids of the collision geoms on an object's root body."""
    bid = env.robosuite_env.obj_body_id[obj]
    m = env.sim.model
    return [g for g in range(m.ngeom) if m.geom_bodyid[g] == bid and (m.geom_contype[g] or m.geom_conaffinity[g])]


def box_geom(env: LiberoEnv, obj: str) -> tuple[Vec, Vec, Vec]:
    """``(centre, axes, half_sizes)`` of a single-box object (axes are the columns of a world rotation)."""
    geoms = collision_geoms(env, obj)
    if not geoms:
        raise ValueError(f"{obj}: no collision geom on its body")
    g = geoms[0]
    d, m = env.sim.data, env.sim.model
    centre = np.asarray(d.geom_xpos[g], dtype=np.float64).copy()
    axes = np.asarray(d.geom_xmat[g], dtype=np.float64).reshape(3, 3).copy()
    return centre, axes, np.asarray(m.geom_size[g][:3], dtype=np.float64).copy()


def box_half_height(env: LiberoEnv, obj: str) -> float:
    """Half the vertical extent of a single-box object as it lies now."""
    _, axes, half = box_geom(env, obj)
    return float(np.abs(axes[2]) @ half)


def box_centre(env: LiberoEnv, obj: str) -> Vec:
    """Centre of a single-box object (its body origin may sit elsewhere, e.g. a book's on its bottom face)."""
    return box_geom(env, obj)[0]


def obstacle_boxes(env: LiberoEnv, exclude: str | None, z_lo: float, z_hi: float = np.inf) -> np.ndarray:
    """World AABBs ``(n, 2, 3)`` of collision geoms (not the robot's, not in ``exclude``'s body tree, nothing
    larger than a metre) that reach into the height band ``[z_lo, z_hi]``."""
    import mujoco

    m, d = env.sim.model._model, env.sim.data._data
    skip_root = -1
    if exclude is not None:
        skip_root = int(m.body_rootid[env.robosuite_env.obj_body_id[exclude]])
    boxes = []
    for g in range(m.ngeom):
        if not (m.geom_contype[g] or m.geom_conaffinity[g]):
            continue  # visual-only geom
        b = int(m.geom_bodyid[g])
        if int(m.body_rootid[b]) == skip_root:
            continue
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or ""
        if name.startswith(ROBOT_PREFIXES):
            continue
        rot = d.geom_xmat[g].reshape(3, 3)
        centre = d.geom_xpos[g] + rot @ m.geom_aabb[g][:3]
        half = np.abs(rot) @ m.geom_aabb[g][3:]
        lo, hi = centre - half, centre + half
        if hi[2] < z_lo or lo[2] > z_hi or np.any(half > 0.5):  # floor, walls, table tops
            continue
        boxes.append([lo, hi])
    return np.asarray(boxes, dtype=np.float64).reshape(-1, 2, 3)
