"""Robot-state features: which columns of the 8-D LIBERO state a distance uses, and with what weights.

The 8-D state is eef position (3), eef orientation as axis-angle (3) and gripper finger qpos (2).
Segmentation (RDP, DTW) and retrieval each measure distances on a :class:`StateFeatures` selection;
their defaults live here so both halves read the same vocabulary.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np

#: Column groups of the 8-D robot state used throughout mapvla.
POSITION_COLUMNS = (0, 1, 2)
ORIENTATION_COLUMNS = (3, 4, 5)  # axis-angle
GRIPPER_COLUMNS = (6, 7)  # gripper finger qpos


@dataclass(frozen=True)
class StateFeatures:
    """Which state columns an algorithm sees, and a scale for each.

    ``columns=None`` means every column of whatever is passed, unscaled (any ``D``). Otherwise the feature
    matrix is ``states[:, columns] * scales``. Distances (RDP, DTW, retrieval) are Euclidean in that
    space, so the scales are the relative weights of the columns (e.g. metres of position against
    radians of axis-angle). Build 8-D-state settings with :meth:`from_groups`.
    """

    columns: tuple[int, ...] | None = None
    scales: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.columns is None:
            if self.scales is not None:
                raise ValueError("StateFeatures: scales given without columns")
            return
        cols = tuple(self.columns)
        if not cols:
            raise ValueError("StateFeatures: columns is empty")
        for c in cols:
            if isinstance(c, bool) or not isinstance(c, numbers.Integral) or c < 0:
                raise ValueError(f"StateFeatures: columns must be non-negative integers, got {cols}")
        if len(set(cols)) != len(cols):
            raise ValueError(f"StateFeatures: repeated column in {cols}")
        object.__setattr__(self, "columns", tuple(int(c) for c in cols))
        if self.scales is not None:
            scales = tuple(float(s) for s in self.scales)
            if len(scales) != len(cols):
                raise ValueError(f"StateFeatures: {len(scales)} scales for {len(cols)} columns")
            if not all(math.isfinite(s) and s > 0 for s in scales):
                raise ValueError(f"StateFeatures: scales must be finite and > 0, got {scales}")
            object.__setattr__(self, "scales", scales)

    @classmethod
    def from_groups(cls, position: float = 1.0, orientation: float = 0.0, gripper: float = 0.0) -> StateFeatures:
        """Features of the 8-D state (pos 0:3, axis-angle 3:6, gripper qpos 6:8): each group's scale, 0 to
        leave the group out."""
        cols: list[int] = []
        scales: list[float] = []
        for group, scale in (
            (POSITION_COLUMNS, position),
            (ORIENTATION_COLUMNS, orientation),
            (GRIPPER_COLUMNS, gripper),
        ):
            s = float(scale)
            if not math.isfinite(s) or s < 0:
                raise ValueError(f"StateFeatures.from_groups: scales must be finite and >= 0, got {scale!r}")
            if s > 0:
                cols += group
                scales += [s] * len(group)
        if not cols:
            raise ValueError("StateFeatures.from_groups: every group has scale 0")
        return cls(tuple(cols), tuple(scales))

    @property
    def dim(self) -> int | None:
        """Number of feature columns (``None``: as many as the input has)."""
        return None if self.columns is None else len(self.columns)

    def apply(self, states: np.ndarray, where: str = "states") -> np.ndarray:
        """The ``(T, d)`` float64 feature matrix of a ``(T, D)`` state array."""
        arr = np.asarray(states, dtype=np.float64)
        if arr.ndim != 2:
            raise ValueError(f"{where}: expected a 2-D (T, D) array, got shape {arr.shape}")
        if self.columns is None:
            return np.ascontiguousarray(arr)
        if max(self.columns) >= arr.shape[1]:
            raise ValueError(
                f"{where}: features use column {max(self.columns)} but the states have only {arr.shape[1]} columns"
            )
        out = arr[:, list(self.columns)]
        if self.scales is not None:
            out = out * np.asarray(self.scales)
        return np.ascontiguousarray(out)

    def to_dict(self) -> dict:
        return {
            "columns": None if self.columns is None else list(self.columns),
            "scales": None if self.scales is None else list(self.scales),
        }

    @classmethod
    def from_dict(cls, d: dict) -> StateFeatures:
        cols = d.get("columns")
        scales = d.get("scales")
        return cls(None if cols is None else tuple(cols), None if scales is None else tuple(scales))


#: Every column, unscaled.
ALL_COLUMNS = StateFeatures()
#: Default for RDP key poses and DTW alignment: end-effector position only (metres).
DEFAULT_SEGMENTATION_FEATURES = StateFeatures.from_groups(position=1.0)
#: Default features for retrieval: end-effector position and gripper finger qpos, unscaled (both in
#: metres). Orientation (axis-angle) is left out by default: it is in radians, and axis-angle jumps by
#: about 2*pi when the rotation angle passes pi (the gripper-down pose is close to it).
DEFAULT_RETRIEVAL_FEATURES = StateFeatures.from_groups(position=1.0, gripper=1.0)
