"""Stage segmentation of demonstrations (Memory Prompt Construction, first half).

A task's demonstrations are split into ``K`` stages in three steps:

1. pick a reference demonstration (:func:`mapvla.offline.alignment.select_reference`);
2. find its key poses with n-dimensional Ramer-Douglas-Peucker (:func:`rdp_keyposes`), optionally forcing
   the frames where the gripper opens or closes (:func:`gripper_events`) in as key poses;
3. cut the reference into stages at the midpoints between consecutive key poses (:func:`stage_labels`) and
   carry those stages over to every other demonstration by DTW alignment
   (:func:`mapvla.offline.alignment.align_labels`).

:func:`segment_task` runs the whole pipeline; :func:`stage_agreement` measures how well the stages it finds
recover expert sub-goal annotations, and :func:`evaluate_segmentation_settings` sweeps the settings
(epsilon, gripper forcing) against those annotations. The definitions (distances, rounding at midpoints,
defaults) are written out in ``docs/algorithms.md``.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

# --------------------------------------------------------------------------------------------------------
# Input checks shared by the offline and online modules
# --------------------------------------------------------------------------------------------------------


def check_trajectory(x, where: str = "states", *, min_len: int = 1) -> np.ndarray:
    """Return ``x`` as a C-contiguous float64 ``(T, D)`` array; raise ``ValueError`` naming ``where`` when it
    is not 2-D, has fewer than ``min_len`` rows or no columns, or holds NaN/inf."""
    arr = np.asarray(x)
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.bool_)):
        raise ValueError(f"{where}: expected a numeric array, got dtype {arr.dtype}")
    if arr.ndim != 2:
        raise ValueError(f"{where}: expected a 2-D (T, D) array, got shape {arr.shape}")
    if arr.shape[0] < min_len:
        what = "empty (0 steps)" if arr.shape[0] == 0 else f"only {arr.shape[0]} step(s)"
        raise ValueError(f"{where}: {what}; at least {min_len} needed")
    if arr.shape[1] == 0:
        raise ValueError(f"{where}: has 0 columns (shape {arr.shape})")
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        row = int(np.argwhere(~np.isfinite(arr))[0][0])
        raise ValueError(f"{where}: non-finite value (NaN or inf) at step {row}")
    return arr


def check_demos(demos, where: str = "demos", *, min_len: int = 1) -> list[np.ndarray]:
    """Check a task's demonstrations: a non-empty list of finite ``(T_i, D)`` arrays with one ``D``."""
    if isinstance(demos, np.ndarray) and demos.ndim == 2:
        raise ValueError(f"{where}: expected a list of (T, D) arrays, got one array of shape {demos.shape}")
    demos = list(demos)
    if not demos:
        raise ValueError(f"{where}: no demonstrations")
    out = [check_trajectory(d, f"{where}[{i}]", min_len=min_len) for i, d in enumerate(demos)]
    dim = out[0].shape[1]
    for i, d in enumerate(out):
        if d.shape[1] != dim:
            raise ValueError(f"{where}[{i}]: has {d.shape[1]} state columns but {where}[0] has {dim}")
    return out


def check_positive(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a real number, got {value!r}")
    v = float(value)
    if not math.isfinite(v) or v <= 0:
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    return v


def check_index_array(x, where: str) -> np.ndarray:
    """A 1-D integer array (integral floats accepted); raise ``ValueError`` naming ``where`` otherwise."""
    arr = np.asarray(x)
    if arr.ndim != 1:
        raise ValueError(f"{where}: expected a 1-D array of integers, got shape {arr.shape}")
    if arr.size == 0:
        return arr.astype(np.int64)
    if np.issubdtype(arr.dtype, np.integer):
        return arr.astype(np.int64)
    if np.issubdtype(arr.dtype, np.floating):
        if not np.all(np.isfinite(arr)) or not np.all(arr == np.round(arr)):
            raise ValueError(f"{where}: expected integers, got non-integral values")
        return arr.astype(np.int64)
    raise ValueError(f"{where}: expected integers, got dtype {arr.dtype}")


# --------------------------------------------------------------------------------------------------------
# Which state columns feed the algorithms
# --------------------------------------------------------------------------------------------------------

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


# --------------------------------------------------------------------------------------------------------
# Ramer-Douglas-Peucker
# --------------------------------------------------------------------------------------------------------


def segment_distances(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distance of each row of ``points`` (n, D) to the closed segment ``[a, b]``.

    The foot of the perpendicular is clamped to the segment, so points beyond an end are measured to that
    end; a degenerate segment (``a == b``) gives the distance to the point ``a``.
    """
    ab = b - a
    ap = points - a
    len2 = float(ab @ ab)
    if len2 == 0.0:
        return np.sqrt(np.einsum("ij,ij->i", ap, ap))
    t = np.clip(ap @ ab / len2, 0.0, 1.0)
    diff = ap - t[:, None] * ab
    return np.sqrt(np.einsum("ij,ij->i", diff, diff))


def rdp_keyposes(points, epsilon: float, *, force: Iterable[int] | None = None) -> np.ndarray:
    """Key poses of a ``(T, D)`` trajectory by n-dimensional Ramer-Douglas-Peucker.

    Between two key poses ``s < e`` the frame ``m`` farthest from the segment ``[points[s], points[e]]``
    (the first such frame on a tie) becomes a key pose when its distance is ``> epsilon``, and both halves
    are processed again; so afterwards every other frame lies within ``epsilon`` of the segment joining
    the two key poses that enclose it. Forced frames (``force``, e.g. :func:`gripper_events`) are key
    poses from the start, so that guarantee also holds around them. An explicit stack replaces
    recursion (no depth limit).

    Returns the sorted, unique key-pose indices, always including ``0`` and ``T - 1``. ``T == 1`` gives
    ``[0]``; a straight line gives exactly ``[0, T - 1]`` (plus forced frames).
    """
    pts = check_trajectory(points, "rdp_keyposes: points")
    eps = check_positive(epsilon, "rdp_keyposes: epsilon")
    n = len(pts)
    if n == 1:
        if force is not None:
            _check_force(force, n)
        return np.zeros(1, dtype=np.int64)
    keep = np.zeros(n, dtype=bool)
    keep[0] = keep[n - 1] = True
    if force is not None:
        keep[_check_force(force, n)] = True
    anchors = np.flatnonzero(keep)
    stack = [(int(s), int(e)) for s, e in zip(anchors[:-1], anchors[1:], strict=True) if e - s > 1]
    while stack:
        s, e = stack.pop()
        d = segment_distances(pts[s + 1 : e], pts[s], pts[e])
        k = int(np.argmax(d))
        if d[k] > eps:
            m = s + 1 + k
            keep[m] = True
            if m - s > 1:
                stack.append((s, m))
            if e - m > 1:
                stack.append((m, e))
    return np.flatnonzero(keep).astype(np.int64)


def _check_force(force: Iterable[int], n: int) -> np.ndarray:
    arr = force if isinstance(force, np.ndarray) else np.asarray(list(force))
    if arr.dtype == np.bool_:
        raise ValueError("rdp_keyposes: force must hold frame indices, not a boolean mask")
    idx = check_index_array(arr.reshape(-1) if arr.ndim == 0 else arr, "rdp_keyposes: force")
    if idx.size and (idx.min() < 0 or idx.max() >= n):
        bad = int(idx[(idx < 0) | (idx >= n)][0])
        raise ValueError(f"rdp_keyposes: forced index {bad} is outside 0..{n - 1}")
    return idx


# --------------------------------------------------------------------------------------------------------
# Gripper events
# --------------------------------------------------------------------------------------------------------


def gripper_signal(gripper) -> np.ndarray:
    """A 1-D gripper signal from a ``(T,)`` signal, a ``(T, 1)`` column, or ``(T, 2)`` finger qpos (then the
    opening width ``q0 - q1``)."""
    g = np.asarray(gripper, dtype=np.float64)
    if g.ndim == 2 and g.shape[1] == 2:
        g = g[:, 0] - g[:, 1]
    elif g.ndim == 2 and g.shape[1] == 1:
        g = g[:, 0]
    elif g.ndim != 1:
        raise ValueError(f"gripper: expected (T,), (T, 1) or (T, 2) finger qpos, got shape {g.shape}")
    if g.size == 0:
        raise ValueError("gripper: empty (0 steps)")
    if not np.all(np.isfinite(g)):
        raise ValueError(f"gripper: non-finite value at step {int(np.flatnonzero(~np.isfinite(g))[0])}")
    return g


def gripper_events(
    gripper,
    threshold: float | None = None,
    *,
    hysteresis: float | None = None,
    min_range: float = 0.005,
) -> np.ndarray:
    """Frames where the gripper switches between open and closed.

    ``gripper`` is a 1-D signal or the ``(T, 2)`` finger qpos (then the opening width ``q0 - q1`` is used).
    The signal is binarised with a Schmitt trigger: it counts as *high* once it exceeds
    ``threshold + hysteresis`` and as *low* once it drops below ``threshold - hysteresis``, keeping its
    previous state in between (the first frame is high when ``>= threshold``). Defaults: ``threshold``
    the middle of the signal's range, ``hysteresis`` 10 % of the range. A signal whose range is below
    ``min_range`` (default 5 mm of opening width) never switches and gives no events.

    Returns the sorted indices ``t >= 1`` of the first frame in each new state (int64, maybe empty).
    """
    g = gripper_signal(gripper)
    lo, hi = float(g.min()), float(g.max())
    if threshold is None:
        if hi - lo < min_range:
            return np.zeros(0, dtype=np.int64)
        thr = 0.5 * (lo + hi)
    else:
        if isinstance(threshold, bool) or not isinstance(threshold, numbers.Real):
            raise ValueError(f"gripper_events: threshold must be a real number, got {threshold!r}")
        thr = float(threshold)
        if not math.isfinite(thr):
            raise ValueError(f"gripper_events: threshold must be finite, got {threshold!r}")
    if hysteresis is None:
        h = 0.1 * (hi - lo)
    else:
        h = float(hysteresis)
        if not math.isfinite(h) or h < 0:
            raise ValueError(f"gripper_events: hysteresis must be finite and >= 0, got {hysteresis!r}")
    # decided[t] = 1 (high), 0 (low) or -1 (inside the band: keep the previous state)
    decided = np.full(len(g), -1, dtype=np.int64)
    decided[g > thr + h] = 1
    decided[g < thr - h] = 0
    if decided[0] < 0:
        decided[0] = int(g[0] >= thr)
    last = np.maximum.accumulate(np.where(decided >= 0, np.arange(len(g)), 0))
    state = decided[last]
    return (np.flatnonzero(np.diff(state) != 0) + 1).astype(np.int64)


# --------------------------------------------------------------------------------------------------------
# Stages from key poses
# --------------------------------------------------------------------------------------------------------


def check_keyposes(keyposes, n_steps: int, where: str = "keyposes") -> np.ndarray:
    kp = check_index_array(keyposes, where)
    if kp.size == 0:
        raise ValueError(f"{where}: no key poses")
    if kp.min() < 0 or kp.max() >= n_steps:
        raise ValueError(f"{where}: key poses must lie in 0..{n_steps - 1}, got {kp.min()}..{kp.max()}")
    if kp.size > 1 and np.any(np.diff(kp) <= 0):
        raise ValueError(f"{where}: key poses must be strictly increasing")
    return kp


def stage_labels(n_steps: int, keyposes) -> np.ndarray:
    """Stage label ``0..K-1`` of every frame ``0..n_steps-1``, ``K = len(keyposes)``.

    The boundary between stages ``m-1`` and ``m`` is the midpoint ``(k[m-1] + k[m]) / 2`` of the two key
    poses: frame ``t`` is in stage ``m`` when ``t >= (k[m-1] + k[m]) / 2``. So a midpoint that falls
    between two frames (odd gap) splits the gap evenly, and a midpoint that falls on a frame (even gap)
    puts that frame in the *later* stage. Every stage holds exactly one key pose (stage ``m`` holds
    ``k[m]``), the labels are non-decreasing, and frames before the first / after the last key pose belong
    to the first / last stage. ``keyposes`` must be strictly increasing in ``0..n_steps-1``.
    """
    if isinstance(n_steps, bool) or not isinstance(n_steps, numbers.Integral) or n_steps < 1:
        raise ValueError(f"stage_labels: n_steps must be a positive integer, got {n_steps!r}")
    kp = check_keyposes(keyposes, int(n_steps), "stage_labels: keyposes")
    twice_mid = kp[:-1] + kp[1:]  # 2 * midpoint, exact in integers
    return np.searchsorted(twice_mid, 2 * np.arange(int(n_steps)), side="right").astype(np.int64)


# --------------------------------------------------------------------------------------------------------
# The pipeline for one task
# --------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SegmentationSettings:
    """The settings a :class:`TaskSegmentation` was made with (JSON-able through :meth:`to_dict`)."""

    epsilon: float
    rule: str = "medoid"
    reference: int | None = None  # an index given by the caller, else None (then ``rule`` picked it)
    force_gripper: bool = True
    gripper_threshold: float | None = None
    band: int | None = None
    features: StateFeatures = DEFAULT_SEGMENTATION_FEATURES
    align_features: StateFeatures | None = None  # None: same as ``features``

    def to_dict(self) -> dict:
        d = asdict(self)
        d["features"] = self.features.to_dict()
        d["align_features"] = None if self.align_features is None else self.align_features.to_dict()
        return d


@dataclass
class TaskSegmentation:
    """Stages of one task's demonstrations.

    ``reference`` is the index of the reference demonstration, ``keyposes`` its key poses (frame indices),
    ``num_stages`` is ``K = len(keyposes)``, ``labels[i]`` the per-frame stage labels (0..K-1,
    non-decreasing) of demonstration ``i``, ``forced`` the gripper-event frames forced in as key poses.
    """

    reference: int
    keyposes: np.ndarray
    num_stages: int
    labels: list[np.ndarray]
    settings: SegmentationSettings
    forced: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    def to_dict(self) -> dict:
        return {
            "reference": self.reference,
            "keyposes": self.keyposes.tolist(),
            "num_stages": self.num_stages,
            "labels": [lab.tolist() for lab in self.labels],
            "forced": self.forced.tolist(),
            "settings": self.settings.to_dict(),
        }


def segment_task(
    demos_states: Sequence[np.ndarray],
    epsilon: float,
    *,
    reference: int | None = None,
    rule: str = "medoid",
    force_gripper: bool = True,
    gripper: Sequence[np.ndarray] | None = None,
    gripper_threshold: float | None = None,
    band: int | None = None,
    features: StateFeatures = DEFAULT_SEGMENTATION_FEATURES,
    align_features: StateFeatures | None = None,
) -> TaskSegmentation:
    """Segment a task's demonstrations into ``K`` stages that correspond across demonstrations.

    ``demos_states`` is the list of ``(T_i, D)`` state arrays. The reference is ``reference`` when given,
    else chosen by ``rule`` (``"medoid"`` or ``"shortest"``, see
    :func:`~mapvla.offline.alignment.select_reference`) on the alignment features. Its key poses come from
    :func:`rdp_keyposes` on ``features(states)`` with tolerance ``epsilon`` (in feature units: metres for
    the default position features); with ``force_gripper`` the frames of :func:`gripper_events` of the
    reference's gripper (``gripper[reference]`` when given, else state columns 6:8) are forced in. The
    reference's stages (:func:`stage_labels`) go to every other demonstration through
    :func:`~mapvla.offline.alignment.align_labels` on ``align_features`` (default: ``features``), with
    Sakoe-Chiba ``band``. A task with one demonstration is its own reference.
    """
    from mapvla.offline.alignment import align_labels, select_reference

    demos = check_demos(demos_states, "segment_task: demos_states")
    eps = check_positive(epsilon, "segment_task: epsilon")
    if not isinstance(force_gripper, bool | np.bool_):
        raise ValueError(f"segment_task: force_gripper must be a bool, got {force_gripper!r}")
    afeat = features if align_features is None else align_features
    feats = [features.apply(d, f"segment_task: demos_states[{i}]") for i, d in enumerate(demos)]
    afeats = (
        feats
        if align_features is None
        else [afeat.apply(d, f"segment_task: demos_states[{i}]") for i, d in enumerate(demos)]
    )
    if reference is None:
        ref = select_reference(afeats, rule=rule, band=band)
    else:
        if isinstance(reference, bool) or not isinstance(reference, numbers.Integral):
            raise ValueError(f"segment_task: reference must be an integer index, got {reference!r}")
        if not 0 <= int(reference) < len(demos):
            raise ValueError(f"segment_task: reference {reference} is outside 0..{len(demos) - 1}")
        ref = int(reference)
        if rule not in ("medoid", "shortest"):
            raise ValueError(f"segment_task: unknown rule {rule!r} (expected 'medoid' or 'shortest')")

    forced = np.zeros(0, dtype=np.int64)
    if force_gripper:
        if gripper is not None:
            gripper = list(gripper)
            if len(gripper) != len(demos):
                raise ValueError(f"segment_task: gripper has {len(gripper)} entries for {len(demos)} demonstrations")
            g = gripper_signal(gripper[ref])
            if len(g) != len(demos[ref]):
                raise ValueError(
                    f"segment_task: gripper[{ref}] has {len(g)} steps but demos_states[{ref}] has {len(demos[ref])}"
                )
        else:
            if demos[ref].shape[1] < 8:
                raise ValueError(
                    f"segment_task: force_gripper needs the gripper qpos (state columns 6:8) but the states "
                    f"have {demos[ref].shape[1]} columns; pass gripper= or force_gripper=False"
                )
            g = gripper_signal(demos[ref][:, 6:8])
        forced = gripper_events(g, gripper_threshold)

    keyposes = rdp_keyposes(feats[ref], eps, force=forced)
    ref_labels = stage_labels(len(demos[ref]), keyposes)
    labels = [
        ref_labels.copy() if i == ref else align_labels(afeats[i], afeats[ref], ref_labels, band=band)
        for i in range(len(demos))
    ]
    settings = SegmentationSettings(
        epsilon=eps,
        rule=rule,
        reference=None if reference is None else ref,
        force_gripper=bool(force_gripper),
        gripper_threshold=gripper_threshold,
        band=band,
        features=features,
        align_features=align_features,
    )
    return TaskSegmentation(ref, keyposes, len(keyposes), labels, settings, forced)


# --------------------------------------------------------------------------------------------------------
# Agreement with expert sub-goal annotations
# --------------------------------------------------------------------------------------------------------


@dataclass
class StageAgreement:
    """How well segmentation stages recover expert stage annotations (see :func:`stage_agreement`)."""

    accuracy: float  # pooled fraction of frames whose mapped stage equals the expert stage
    per_demo_accuracy: list[float]
    ari: float  # adjusted Rand index between stage labels and expert stages, pooled over all frames
    boundary_error: float  # mean |frames| from each expert transition to the nearest mapped transition
    mapping: dict[int, int]  # segmentation stage -> expert stage
    num_stages: int
    num_expert_stages: int

    def to_dict(self) -> dict:
        d = asdict(self)
        d["mapping"] = {str(k): v for k, v in self.mapping.items()}
        return d


def _as_label_list(x, where: str) -> list[np.ndarray]:
    if isinstance(x, np.ndarray) and x.ndim == 1:
        x = [x]
    out = []
    for i, a in enumerate(x):
        arr = check_index_array(a, f"{where}[{i}]")
        if arr.size == 0:
            raise ValueError(f"{where}[{i}]: empty")
        if arr.min() < 0:
            raise ValueError(f"{where}[{i}]: negative label")
        out.append(arr)
    if not out:
        raise ValueError(f"{where}: no demonstrations")
    return out


def _majority_map(labels: list[np.ndarray], true: list[np.ndarray]) -> dict[int, int]:
    lab = np.concatenate(labels)
    tru = np.concatenate(true)
    table = np.zeros((int(lab.max()) + 1, int(tru.max()) + 1), dtype=np.int64)
    np.add.at(table, (lab, tru), 1)
    return {int(k): int(np.argmax(table[k])) for k in range(table.shape[0]) if table[k].sum() > 0}


def adjusted_rand_index(a: np.ndarray, b: np.ndarray) -> float:
    """Adjusted Rand index of two labelings of the same items (1 = identical partitions, ~0 = chance).
    Two single-cluster labelings give 1."""
    a = np.asarray(a, dtype=np.int64)
    b = np.asarray(b, dtype=np.int64)
    n = len(a)
    _, ai = np.unique(a, return_inverse=True)
    _, bi = np.unique(b, return_inverse=True)
    table = np.zeros((ai.max() + 1, bi.max() + 1), dtype=np.float64)
    np.add.at(table, (ai, bi), 1)

    def c2(x):
        return x * (x - 1) / 2.0

    sum_ij = c2(table).sum()
    sum_a = c2(table.sum(1)).sum()
    sum_b = c2(table.sum(0)).sum()
    total = c2(float(n))
    expected = sum_a * sum_b / total if total > 0 else 0.0
    max_index = 0.5 * (sum_a + sum_b)
    if max_index == expected:
        return 1.0
    return float((sum_ij - expected) / (max_index - expected))


def stage_agreement(true_stages, labels, *, reference: int | None = None) -> StageAgreement:
    """Agreement between segmentation ``labels`` and expert per-frame stage annotations ``true_stages``.

    Both are a list (one per demonstration) of per-frame integer arrays, or a single array. Every
    segmentation stage is mapped to the expert stage it overlaps most (ties: the smaller expert stage),
    counted over the ``reference`` demonstration's frames when given (how stages are carried over from the
    reference), else over all frames; segmentation stages absent from the reference map by the pooled
    count. Figures:

    - ``accuracy``: fraction of all frames (pooled) whose mapped stage equals the expert stage;
    - ``ari``: adjusted Rand index of the two labelings, pooled over all frames of all demonstrations (so
      it rewards stage ``k`` meaning the same sub-goal in every demonstration and penalises
      over-segmentation, which ``accuracy`` does not);
    - ``boundary_error``: mean distance in frames from each expert transition to the nearest transition
      of the mapped labels in the same demonstration (NaN without expert transitions; a demonstration
      whose mapped labels never change counts each of its transitions as the distance to its farthest
      end).
    """
    true = _as_label_list(true_stages, "stage_agreement: true_stages")
    lab = _as_label_list(labels, "stage_agreement: labels")
    if len(true) != len(lab):
        raise ValueError(f"stage_agreement: {len(true)} annotated demonstrations but {len(lab)} labelled")
    for i, (t, s) in enumerate(zip(true, lab, strict=True)):
        if len(t) != len(s):
            raise ValueError(f"stage_agreement: demonstration {i} has {len(t)} annotations but {len(s)} labels")
    mapping = _majority_map(lab, true)
    if reference is not None:
        if not 0 <= int(reference) < len(lab):
            raise ValueError(f"stage_agreement: reference {reference} is outside 0..{len(lab) - 1}")
        mapping.update(_majority_map([lab[reference]], [true[reference]]))
    lut = np.full(max(mapping) + 1, -1, dtype=np.int64)
    for k, v in mapping.items():
        lut[k] = v
    per_demo, errors = [], []
    for t, s in zip(true, lab, strict=True):
        mapped = lut[s]
        per_demo.append(float(np.mean(mapped == t)))
        t_tr = np.flatnonzero(np.diff(t) != 0) + 1
        m_tr = np.flatnonzero(np.diff(mapped) != 0) + 1
        for x in t_tr:
            if m_tr.size:
                errors.append(float(np.min(np.abs(m_tr - x))))
            else:
                errors.append(float(max(x, len(t) - x)))
    pooled_true = np.concatenate(true)
    pooled_lab = np.concatenate(lab)
    acc = float(np.mean(lut[pooled_lab] == pooled_true))
    return StageAgreement(
        accuracy=acc,
        per_demo_accuracy=per_demo,
        ari=adjusted_rand_index(pooled_lab, pooled_true),
        boundary_error=float(np.mean(errors)) if errors else float("nan"),
        mapping=mapping,
        num_stages=int(pooled_lab.max()) + 1,
        num_expert_stages=int(pooled_true.max()) + 1,
    )


def evaluate_segmentation_settings(
    demos_states: Sequence[np.ndarray],
    true_stages: Sequence[np.ndarray],
    epsilons: Iterable[float],
    *,
    force_gripper: Iterable[bool] = (False, True),
    **segment_kwargs,
) -> list[dict]:
    """Run :func:`segment_task` for every ``(epsilon, force_gripper)`` pair and score each against the expert
    annotations with :func:`stage_agreement` (mapping through the reference). This is the measurement that
    picks ``epsilon`` and the gripper-forcing default on real data.

    Returns one JSON-able dict per setting: ``epsilon``, ``force_gripper``, ``num_stages``, ``reference``,
    ``accuracy``, ``ari``, ``boundary_error``, ``per_demo_accuracy``.
    """
    demos = check_demos(demos_states, "evaluate_segmentation_settings: demos_states")
    true = _as_label_list(list(true_stages), "evaluate_segmentation_settings: true_stages")
    if len(true) != len(demos):
        raise ValueError(f"evaluate_segmentation_settings: {len(true)} annotated demonstrations for {len(demos)} demos")
    rows = []
    for eps in epsilons:
        for fg in force_gripper:
            seg = segment_task(demos, eps, force_gripper=bool(fg), **segment_kwargs)
            ag = stage_agreement(true, seg.labels, reference=seg.reference)
            rows.append(
                {
                    "epsilon": float(eps),
                    "force_gripper": bool(fg),
                    "num_stages": seg.num_stages,
                    "reference": seg.reference,
                    "accuracy": ag.accuracy,
                    "ari": ag.ari,
                    "boundary_error": ag.boundary_error,
                    "per_demo_accuracy": ag.per_demo_accuracy,
                }
            )
    return rows
