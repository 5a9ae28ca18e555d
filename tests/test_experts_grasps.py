"""Grasp selection (``mapvla.experts.grasps``): the gripper's clearance from neighbours against brute force,
and the closing yaw."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from mapvla.experts.geometry import down_frame
from mapvla.experts.grasps import GRIPPER_PARTS, YAW_RANGE, box_distance_xy, closing_yaw, gripper_clearance

unit = st.floats(-1.0, 1.0, allow_nan=False)
angle = st.floats(-np.pi + 1e-3, np.pi - 1e-3, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(unit, unit), min_size=1, max_size=5), st.tuples(unit, unit, unit, unit))
def test_box_distance_xy_matches_brute_force(points, box):
    x0, x1 = sorted(box[:2])
    y0, y1 = sorted(box[2:])
    boxes = np.array([[[x0, y0, 0.0], [x1, y1, 1.0]]])
    pts = np.array([[px, py, 0.5] for px, py in points])
    got = box_distance_xy(pts, boxes)[:, 0]
    gx, gy = np.meshgrid(np.linspace(x0, x1, 201), np.linspace(y0, y1, 201))
    for p, g in zip(pts, got, strict=True):
        brute = np.sqrt((gx - p[0]) ** 2 + (gy - p[1]) ** 2).min()
        assert g <= brute + 1e-9 and brute - g < 0.011  # the grid is 0.01 fine at most


def brute_clearance(point, axis, boxes, n=41):
    """Reference: every gripper part sampled on a fine grid, each box tested against the part's height span."""
    b = np.asarray(axis, dtype=np.float64) * [1, 1, 0]
    b = b / np.linalg.norm(b)
    a = np.array([-b[1], b[0], 0.0])
    best = np.inf
    for lo, hi in GRIPPER_PARTS:
        for box_lo, box_hi in boxes:
            if box_hi[2] < point[2] + lo[2] or box_lo[2] > point[2] + hi[2]:
                continue
            for ua in np.linspace(lo[0], hi[0], n):
                for ub in np.linspace(lo[1], hi[1], n):
                    p = point + ua * a + ub * b
                    gap = np.maximum(np.maximum(box_lo[:2] - p[:2], p[:2] - box_hi[:2]), 0.0)
                    best = min(best, float(np.hypot(*gap)))
    return best


@settings(max_examples=25, deadline=None)
@given(angle, st.floats(-0.15, 0.15), st.floats(-0.15, 0.15), st.floats(0.35, 0.6))
def test_gripper_clearance_matches_a_finer_brute_force(phi, bx, by, top):
    point = np.array([0.0, 0.0, 0.45])
    axis = np.array([np.cos(phi), np.sin(phi), 0.0])
    boxes = np.array([[[bx, by, 0.40], [bx + 0.03, by + 0.04, top]]])
    got = gripper_clearance(point, axis, boxes)
    want = brute_clearance(point, axis, boxes)
    if np.isinf(want):
        assert np.isinf(got)
    else:
        # the 5x5 sample of a part misses its nearest point by at most half a cell's diagonal (2.7 cm for the
        # hand, 20 cm long along the closing axis)
        assert want - 1e-9 <= got <= want + 0.03


def test_gripper_clearance_sees_a_neighbour_on_the_closing_axis_only():
    point = np.array([0.0, 0.0, 0.45])
    # a tall box 8 cm away along +y, 4 cm wide in x
    boxes = np.array([[[-0.02, 0.08, 0.40], [0.02, 0.12, 0.60]]])
    along_y = gripper_clearance(point, np.array([0.0, 1.0, 0.0]), boxes)
    along_x = gripper_clearance(point, np.array([1.0, 0.0, 0.0]), boxes)
    assert along_y < 0.0 + 1e-9 or along_y < along_x  # the hand (10 cm along the closing axis) reaches it
    assert along_x > 0.03
    low = np.array([[[-0.02, 0.08, 0.0], [0.02, 0.12, 0.40]]])  # below the fingertips: no obstacle
    assert gripper_clearance(point, np.array([0.0, 1.0, 0.0]), low) == float("inf")


@settings(max_examples=100, deadline=None)
@given(angle, st.one_of(st.none(), st.floats(-3.0, 3.0, allow_nan=False)))
def test_closing_yaw_makes_fingers_close_along_direction(phi, near):
    d = np.array([np.cos(phi), np.sin(phi), 0.0])
    yaw = closing_yaw(d, near=near)
    closing_axis = down_frame(yaw)[:, 1]  # the eef frame's y axis
    assert np.isclose(abs(closing_axis @ d), 1.0, atol=1e-9)
    if near is None:
        assert -np.pi / 2 - 1e-9 <= yaw < np.pi / 2 + 1e-9
    else:
        assert YAW_RANGE[0] - 1e-9 <= yaw <= YAW_RANGE[1] + 1e-9
        options = [y for y in (yaw - np.pi, yaw, yaw + np.pi) if YAW_RANGE[0] <= y <= YAW_RANGE[1]]
        assert abs(yaw - near) <= min(abs(o - near) for o in options) + 1e-9


def test_top_down_yaw_zero_closes_along_world_y():
    assert np.allclose(np.abs(down_frame(0.0)[:, 1]), [0, 1, 0])
    assert np.allclose(down_frame(0.0)[:, 2], [0, 0, -1])  # pointing down
