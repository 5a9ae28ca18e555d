"""Rotation maths for the scripted experts, in one frame convention.

The convention, used by every expert module:

- A rotation is a 3x3 matrix ``R`` whose columns are a frame's axes written in world coordinates, so
  ``R @ v_local`` is ``v_local`` in the world and ``R_a @ R_b`` applies ``R_b`` first. Rotations are active and
  right-handed; world z points up, the table is the x-y plane.
- A quaternion is ``(x, y, z, w)``, the order robosuite writes in its observations (MuJoCo's own arrays are
  ``(w, x, y, z)``); ``q`` and ``-q`` are the same rotation.
- A rotation vector (axis-angle) is ``axis * angle`` with a unit axis in world coordinates and an angle in
  ``[0, pi]``; OSC_POSE's rotation action is such a vector (1.0 = 0.5 rad).
- A *heading* is the angle, about world +z from world +x, of a frame's x axis projected on the table.
- :func:`down_frame` ``(heading, tilt)`` is a frame pointing down (z axis towards the table) with its x axis
  horizontal at ``heading``, then tilted by ``tilt`` about that x axis. Both gripper frames the experts servo
  are described this way (see :mod:`mapvla.experts.scene` for which robot frame each skill reads).

Nothing here touches the simulator.
"""

from __future__ import annotations

import numpy as np

Vec = np.ndarray


def quat_to_mat(quat: Vec) -> Vec:
    """``(x, y, z, w)`` quaternion (any norm but zero) -> rotation matrix."""
    x, y, z, w = np.asarray(quat, dtype=np.float64) / np.linalg.norm(quat)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def mat_to_quat(mat: Vec) -> Vec:
    """Rotation matrix -> unit ``(x, y, z, w)`` quaternion with ``w >= 0`` (Shepperd's method: divide by the
    largest of the four candidate pivots, so no branch loses precision)."""
    m = np.asarray(mat, dtype=np.float64)
    tr = float(np.trace(m))
    if tr > 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = np.array([(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4])
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        q = np.zeros(4)
        q[i], q[j], q[k], q[3] = s / 4, (m[j, i] + m[i, j]) / s, (m[k, i] + m[i, k]) / s, (m[k, j] - m[j, k]) / s
    q = q / np.linalg.norm(q)
    return -q if q[3] < 0 else q


def rot_z(angle: float) -> Vec:
    """Rotation by ``angle`` about world z."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_axis(axis: Vec, angle: float) -> Vec:
    """Rotation by ``angle`` about ``axis`` (any length but zero; Rodrigues' formula)."""
    k = np.asarray(axis, dtype=np.float64)
    k = k / np.linalg.norm(k)
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


def rotvec_to_mat(rotvec: Vec) -> Vec:
    """Rotation vector -> rotation matrix (the identity for the zero vector)."""
    v = np.asarray(rotvec, dtype=np.float64)
    angle = float(np.linalg.norm(v))
    return np.eye(3) if angle == 0.0 else rot_axis(v, angle)


def rotvec_of(mat: Vec) -> Vec:
    """Rotation matrix -> rotation vector (axis times angle, angle in [0, pi])."""
    m = np.asarray(mat, dtype=np.float64)
    cos = np.clip((np.trace(m) - 1.0) / 2.0, -1.0, 1.0)
    angle = float(np.arccos(cos))
    v = np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])
    if angle < 1e-9:  # the skew part is 2 sin(angle) axis ~ 2 * rotvec
        return 0.5 * v
    if np.pi - angle >= 1e-3:  # sin(angle) >= 1e-3: the division keeps round-off under 1e-12
        return v / (2.0 * np.sin(angle)) * angle
    # Near a half turn the skew part 2 sin(angle) axis vanishes and dividing by sin(angle) amplifies its
    # round-off (1e-4 relative within 1e-5 of a half turn). The symmetric part
    # (m + m^T) / 2 = cos I + (1 - cos) axis axis^T keeps the axis well conditioned there (1 - cos ~ 2):
    # its dominant column gives the axis up to sign, and the skew part only its sign. (Only this band
    # changed: the experts' commands elsewhere, and so the recorded datasets, stay bit for bit.)
    outer = ((m + m.T) / 2.0 - cos * np.eye(3)) / (1.0 - cos)
    k = int(np.argmax(np.diag(outer)))
    axis = outer[:, k] / np.linalg.norm(outer[:, k])  # its diagonal entry is >= 1/3: never zero
    if float(axis @ v) < 0.0:  # at an exact half turn v is zero and either sign is the same rotation
        axis = -axis
    return axis * angle


def rotation_error(target: Vec, current: Vec) -> Vec:
    """World-frame rotation vector that turns ``current`` into ``target`` (``target = R(err) @ current``):
    what a P-controller on orientation commands, scaled by its gain."""
    return rotvec_of(np.asarray(target) @ np.asarray(current).T)


def heading(mat: Vec) -> float:
    """Heading of the frame's x axis in the table plane (see the module docstring)."""
    m = np.asarray(mat)
    return float(np.arctan2(m[1, 0], m[0, 0]))


def down_frame(heading: float, tilt: float = 0.0) -> Vec:
    """A frame pointing down with its x axis horizontal at ``heading``, tilted by ``tilt`` about that axis.

    Untilted, the columns are ``x = (cos h, sin h, 0)``, ``y = (sin h, -cos h, 0)``, ``z = (0, 0, -1)``: half a
    turn about world x (``down_frame(0) = diag(1, -1, -1)``), then ``heading`` about world z. A positive
    ``tilt`` swings the z axis (the fingers' pointing direction) towards the x axis turned by +90 degrees about
    world z (towards +y at heading 0).
    """
    c, s = np.cos(heading), np.sin(heading)
    r = np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])
    if tilt == 0.0:
        return r
    return rot_axis([c, s, 0.0], tilt) @ r


def pointing(heading: float, tilt: float = 0.0) -> Vec:
    """The z axis of :func:`down_frame` ``(heading, tilt)``: for a gripper frame, the direction from the hand to
    the fingertips."""
    return down_frame(heading, tilt)[:, 2]


def wrap(angle: float, period: float = 2 * np.pi) -> float:
    """Wrap an angle to ``[-period/2, period/2)``. ``period = pi`` for a parallel gripper, which closes the
    same way after half a turn."""
    return float((angle + period / 2) % period - period / 2)


#: ``down_frame(0)``: the gripper pointing straight down, its x axis along world x.
TOP_DOWN = np.diag([1.0, -1.0, -1.0])
