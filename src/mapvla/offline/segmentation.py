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
from collections.abc import Iterable

import numpy as np

from mapvla.shared.checks import check_index_array, check_positive, check_trajectory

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
    window: int = 6,
) -> np.ndarray:
    """Frames where the gripper switches between open and closed.

    ``gripper`` is a 1-D signal or the ``(T, 2)`` finger qpos (then the opening width ``q0 - q1`` is used).
    Returns the sorted indices ``t >= 1`` of the first frame in each new state (int64, maybe empty).

    Default (``threshold=None``): each grasp and release is found on its own. The closed width depends on
    what is held (task 6 closes to 6 mm on the mug and to 47 mm on the pudding box), so one threshold for
    the whole trajectory misses the grasps that close to a wide width. Instead an event is a *fast move*
    (:func:`gripper_moves`): the fingers open or close by at least ``swing = max(min_range, 2 *
    hysteresis)`` within ``window`` frames (they travel their whole stroke in about 6-10 frames at 20 Hz),
    and the event is the first frame past the middle between the move's start and end widths. Slow drifts
    are not events: a book slipping in closed fingers widens them by 14 mm over 20 frames. ``hysteresis``
    defaults to 12.5 % of the signal's range (so ``swing`` to a quarter of it); a signal whose range is
    below ``min_range`` (default 5 mm of opening width) gives no events.

    With an explicit ``threshold`` the signal is binarised with one Schmitt trigger instead: *high* once
    it exceeds ``threshold + hysteresis`` (default 10 % of the range), *low* once it drops below
    ``threshold - hysteresis``, keeping its previous state in between (the first frame is high when
    ``>= threshold``).
    """
    g = gripper_signal(gripper)
    lo, hi = float(g.min()), float(g.max())
    if hysteresis is None:
        h = (0.125 if threshold is None else 0.1) * (hi - lo)
    else:
        h = float(hysteresis)
        if not math.isfinite(h) or h < 0:
            raise ValueError(f"gripper_events: hysteresis must be finite and >= 0, got {hysteresis!r}")
    if threshold is None:
        if isinstance(window, bool) or not isinstance(window, numbers.Integral) or window < 1:
            raise ValueError(f"gripper_events: window must be an integer >= 1, got {window!r}")
        if hi - lo < min_range:
            return np.zeros(0, dtype=np.int64)
        return _move_events(g, max(float(min_range), 2.0 * h), int(window))
    if isinstance(threshold, bool) or not isinstance(threshold, numbers.Real):
        raise ValueError(f"gripper_events: threshold must be a real number, got {threshold!r}")
    thr = float(threshold)
    if not math.isfinite(thr):
        raise ValueError(f"gripper_events: threshold must be finite, got {threshold!r}")
    # decided[t] = 1 (high), 0 (low) or -1 (inside the band: keep the previous state)
    decided = np.full(len(g), -1, dtype=np.int64)
    decided[g > thr + h] = 1
    decided[g < thr - h] = 0
    if decided[0] < 0:
        decided[0] = int(g[0] >= thr)
    last = np.maximum.accumulate(np.where(decided >= 0, np.arange(len(g)), 0))
    state = decided[last]
    return (np.flatnonzero(np.diff(state) != 0) + 1).astype(np.int64)


def gripper_moves(g: np.ndarray, swing: float, window: int) -> list[tuple[int, int]]:
    """The fast moves of a gripper signal: maximal runs of frames ``t`` whose change over the next ``window``
    frames, ``g[t + window] - g[t]``, is at least ``swing`` in one direction. Adjacent runs of the same
    direction are one move. Returns ``(first, last)`` frames of each move, where ``last`` is the end of the
    final window (clipped to the signal)."""
    n = len(g)
    if n < 2:
        return []
    ahead = g[np.minimum(np.arange(n - 1) + window, n - 1)] - g[: n - 1]
    sign = np.where(ahead >= swing, 1, np.where(ahead <= -swing, -1, 0))
    moves: list[tuple[int, int, int]] = []  # (direction, first, last)
    for i in np.flatnonzero(sign):
        s, last = int(sign[i]), min(int(i) + window, n - 1)
        if moves and moves[-1][0] == s and i <= moves[-1][2]:
            moves[-1] = (s, moves[-1][1], last)
        elif moves and moves[-1][0] == s and not np.any(sign[moves[-1][1] : i] == -s):
            moves[-1] = (s, moves[-1][1], last)  # the same move after a pause: still one move
        else:
            moves.append((s, int(i), last))
    return [(a, b) for _, a, b in moves]


def _move_events(g: np.ndarray, swing: float, window: int) -> np.ndarray:
    events = []
    for a, b in gripper_moves(g, swing, window):
        mid = 0.5 * (g[a] + g[b])
        seg = g[a + 1 : b + 1]
        past = seg < mid if g[b] < g[a] else seg > mid
        events.append(a + 1 + int(np.argmax(past)))
    return np.asarray(events, dtype=np.int64)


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
