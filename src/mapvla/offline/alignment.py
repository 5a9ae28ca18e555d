"""Dynamic time warping, stage alignment and the choice of the reference demonstration.

:func:`dtw` is exact DTW: the cost of a warping path is the sum of the Euclidean distances of the pairs it
matches, steps ``(1,0), (0,1), (1,1)``, optional Sakoe-Chiba band. The dynamic programme runs over
anti-diagonals: every cell of anti-diagonal ``i + j = s`` depends only on anti-diagonals ``s-1`` and
``s-2``, so the table is stored anti-diagonal by anti-diagonal (a "skewed" table) in which the three
predecessors of a whole anti-diagonal are contiguous slices, and the programme is ``n + m - 1`` vector
steps instead of ``n * m`` Python steps. The local distances of an anti-diagonal are computed in the same
step from the coordinate differences, so only cells inside the band are ever computed and equal states
give a distance of exactly 0. The figures equal those of the textbook double loop (same operations on the
same numbers; ``min`` is exact).

:func:`align_labels` carries a reference's stage labels over to another demonstration along the DTW path;
:func:`select_reference` picks the reference of a task.
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence

import numpy as np

from mapvla.shared.checks import check_demos, check_index_array, check_trajectory

_BATCH_ELEMS = 1 << 21  # (pair, cell-of-anti-diagonal, column) elements per stacked step of medoid_costs


def pairwise_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``C[i, j] = ||a[i] - b[j]||`` (Euclidean) for all pairs, from the coordinate differences (equal rows
    give exactly 0). :func:`dtw` does not need it (it computes the cells it visits); it is here for
    inspection and tests."""
    diff = np.asarray(a, dtype=np.float64)[:, None, :] - np.asarray(b, dtype=np.float64)[None, :, :]
    return np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))


def effective_band(band: int | None, n: int, m: int) -> int | None:
    """The Sakoe-Chiba radius actually used for lengths ``n`` and ``m``: ``max(band, |n - m|)``, so that a
    path from ``(0, 0)`` to ``(n-1, m-1)`` always exists (``None``: no band)."""
    if band is None:
        return None
    if isinstance(band, bool) or not isinstance(band, numbers.Integral) or band < 0:
        raise ValueError(f"dtw: band must be a non-negative integer or None, got {band!r}")
    return max(int(band), abs(n - m))


def _diag_range(s: int, n: int, m: int, r: int | None) -> tuple[int, int]:
    """Rows ``lo..hi`` of the cells ``(i, s - i)`` of anti-diagonal ``s`` that lie inside the ``n x m``
    matrix and the band ``|i - j| <= r``."""
    lo = max(0, s - (m - 1))
    hi = min(n - 1, s)
    if r is not None:
        lo = max(lo, (s - r + 1) // 2)  # ceil((s - r) / 2), from |2i - s| <= r
        hi = min(hi, (s + r) // 2)
    return lo, hi


def _skewed_dp(x: np.ndarray, y: np.ndarray, r: int | None) -> np.ndarray:
    """Accumulated DTW costs stored by anti-diagonal: ``z[i + j + 2, i + 1] = D(i, j)``.

    ``D(i, j) = ||x[i] - y[j]|| + min(D(i-1, j-1), D(i-1, j), D(i, j-1))`` is the cheapest cost of a path
    from (0, 0) to (i, j), with ``D(-1, -1) = 0`` (stored in ``z[0, 0]``) and inf for every other cell
    outside the matrix; cells outside the band are never computed and stay inf.
    """
    n, m = len(x), len(y)
    yrev = np.ascontiguousarray(y[::-1])
    z = np.full((n + m + 1, n + 1), np.inf)
    z[0, 0] = 0.0
    for s in range(n + m - 1):
        lo, hi = _diag_range(s, n, m, r)
        if lo > hi:
            continue
        diff = x[lo : hi + 1] - yrev[m - 1 - s + lo : m - s + hi]  # rows x[i] - y[s - i]
        c = np.einsum("ij,ij->i", diff, diff)
        np.sqrt(c, out=c)
        best = np.minimum(z[s, lo : hi + 1], z[s + 1, lo : hi + 1])  # D(i-1, j-1), D(i-1, j)
        np.minimum(best, z[s + 1, lo + 1 : hi + 2], out=best)  # D(i, j-1)
        np.add(c, best, out=z[s + 2, lo + 1 : hi + 2])
    return z


def _backtrack(z: np.ndarray, n: int, m: int, swap: bool) -> list[tuple[int, int]]:
    """Optimal path from the skewed table of :func:`_skewed_dp` (which was built on ``(b, a)`` when
    ``swap``).

    Walking back from ``(n-1, m-1)``, the predecessor with the smallest accumulated cost is taken; ties
    prefer the diagonal ``(i-1, j-1)``, then ``(i-1, j)``, then ``(i, j-1)``. On row 0 or column 0 the only
    predecessor is taken.
    """
    item = z.item
    col = 1 if swap else 0  # which of (i, j) indexes the table's columns
    i, j = n - 1, m - 1
    path = [(i, j)]
    while i > 0 or j > 0:
        if i == 0:
            j -= 1
        elif j == 0:
            i -= 1
        else:
            s = i + j  # the three predecessors lie on anti-diagonals s - 2 and s - 1
            d = item(s, (i, j)[col])  # (i-1, j-1)
            u = item(s + 1, (i, j + 1)[col])  # (i-1, j)
            le = item(s + 1, (i + 1, j)[col])  # (i, j-1)
            if d <= u and d <= le:
                i, j = i - 1, j - 1
            elif u <= le:
                i -= 1
            else:
                j -= 1
        path.append((i, j))
    path.reverse()
    return path


def _check_pair(a, b) -> tuple[np.ndarray, np.ndarray]:
    a = check_trajectory(a, "dtw: a")
    b = check_trajectory(b, "dtw: b")
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"dtw: a has {a.shape[1]} columns but b has {b.shape[1]}")
    return a, b


def dtw(a, b, band: int | None = None) -> tuple[float, list[tuple[int, int]]]:
    """Exact dynamic time warping between ``(n, D)`` and ``(m, D)`` sequences.

    The cost of a warping path is the sum of ``||a[i] - b[j]||`` (Euclidean) over its cells; a path runs
    from ``(0, 0)`` to ``(n-1, m-1)`` with steps ``(1, 0)``, ``(0, 1)``, ``(1, 1)``. With ``band = r`` only
    cells with ``|i - j| <= max(r, |n - m|)`` are allowed (Sakoe-Chiba band in index units, widened to
    ``|n - m|`` so that a path exists). Returns ``(cost, path)``, ``path`` a list of ``(i, j)``; of several
    optimal paths, the one found by backtracking with the preference ``(i-1, j-1)`` > ``(i-1, j)`` >
    ``(i, j-1)``. Time ``O(n m)`` (``O(r (n + m))`` with a band), memory ``(n + m) min(n, m)`` floats.
    """
    a, b = _check_pair(a, b)
    n, m = len(a), len(b)
    r = effective_band(band, n, m)
    swap = n > m  # the shorter sequence indexes the table's columns
    z = _skewed_dp(b, a, r) if swap else _skewed_dp(a, b, r)
    return float(z[n + m, m if swap else n]), _backtrack(z, n, m, swap)


def dtw_cost(a, b, band: int | None = None) -> float:
    """The cost of :func:`dtw`, without the path."""
    a, b = _check_pair(a, b)
    n, m = len(a), len(b)
    r = effective_band(band, n, m)
    if n > m:
        return float(_skewed_dp(b, a, r)[n + m, m])
    return float(_skewed_dp(a, b, r)[n + m, n])


def align_labels(demo_states, ref_states, ref_labels, band: int | None = None) -> np.ndarray:
    """Stage labels of ``demo_states`` carried over from the reference along the DTW path.

    On the path, frame ``i`` of the demonstration is matched to a run of consecutive reference frames
    ``j_first..j_last``; it gets the label of the middle one, ``ref_labels[(j_first + j_last) // 2]``
    (the lower middle for a run of even length). Since the path is monotone and ``ref_labels`` must be
    non-decreasing, the result is non-decreasing; a demonstration aligned to itself is matched frame to
    frame and keeps its labels exactly.
    """
    demo = check_trajectory(demo_states, "align_labels: demo_states")
    ref = check_trajectory(ref_states, "align_labels: ref_states")
    if demo.shape[1] != ref.shape[1]:
        raise ValueError(f"align_labels: demo_states has {demo.shape[1]} columns but ref_states has {ref.shape[1]}")
    lab = check_index_array(ref_labels, "align_labels: ref_labels")
    if len(lab) != len(ref):
        raise ValueError(f"align_labels: ref_labels has {len(lab)} entries but ref_states has {len(ref)} steps")
    if len(lab) > 1 and np.any(np.diff(lab) < 0):
        raise ValueError("align_labels: ref_labels must be non-decreasing")
    _, path = dtw(demo, ref, band=band)
    p = np.asarray(path, dtype=np.int64)
    n = len(demo)
    j_first = np.full(n, np.iinfo(np.int64).max)
    j_last = np.full(n, -1)
    np.minimum.at(j_first, p[:, 0], p[:, 1])
    np.maximum.at(j_last, p[:, 0], p[:, 1])
    return lab[(j_first + j_last) // 2].copy()


def select_reference(demos_states: Sequence[np.ndarray], rule: str = "medoid", band: int | None = None) -> int:
    """Index of the reference demonstration of a task.

    - ``"medoid"`` (default): the demonstration with the smallest sum of DTW costs (as :func:`dtw_cost`,
      with ``band``) to all the others, i.e. the most typical execution; ``N (N - 1) / 2`` DTWs.
    - ``"shortest"``: the demonstration with the fewest steps (no DTW; the most efficient execution).

    Ties go to the smallest index; a single demonstration is its own reference. To use another
    demonstration, pass its index as ``reference=`` to :func:`~mapvla.offline.segmentation.segment_task`.
    """
    demos = check_demos(demos_states, "select_reference: demos_states")
    if rule not in ("medoid", "shortest"):
        raise ValueError(f"select_reference: unknown rule {rule!r} (expected 'medoid' or 'shortest')")
    if rule == "shortest":
        return int(np.argmin([len(d) for d in demos]))
    if len(demos) == 1:
        return 0
    return int(np.argmin(medoid_costs(demos, band=band).sum(axis=1)))


def medoid_costs(demos_states: Sequence[np.ndarray], band: int | None = None) -> np.ndarray:
    """Symmetric ``(N, N)`` matrix of the DTW costs (:func:`dtw_cost`) between all pairs of demonstrations.

    The programmes of one demonstration against all later ones run stacked (padded with inf states), one
    anti-diagonal of all of them per vector step, keeping only the last two anti-diagonals.
    """
    demos = check_demos(demos_states, "medoid_costs: demos_states")
    n_demo = len(demos)
    out = np.zeros((n_demo, n_demo))
    for i in range(n_demo - 1):
        others = list(range(i + 1, n_demo))
        n = len(demos[i])
        group = max(1, _BATCH_ELEMS // (min(n, max(len(demos[j]) for j in others)) * demos[i].shape[1] + 1))
        for g0 in range(0, len(others), group):
            idx = others[g0 : g0 + group]
            costs = _stacked_costs(demos[i], [demos[j] for j in idx], band)
            out[i, idx] = costs
            out[idx, i] = costs
    return out


def _stacked_costs(x: np.ndarray, ys: list[np.ndarray], band: int | None) -> np.ndarray:
    """DTW costs of ``x`` against each of ``ys``, the programmes run side by side (same recurrence and
    operations as :func:`_skewed_dp`, so the same figures)."""
    n = len(x)
    lengths = np.array([len(y) for y in ys])
    m = int(lengths.max())
    bsz = len(ys)
    yrev = np.full((bsz, m, x.shape[1]), np.inf)
    for k, y in enumerate(ys):
        yrev[k, m - len(y) :] = y[::-1]  # y[j] at m - 1 - j; rows j >= len(y) are inf (cost inf)
    radii = None
    r_max = None
    if band is not None:
        radii = np.array([effective_band(band, n, int(mk)) for mk in lengths])
        r_max = int(radii.max())
    prev2 = np.full((bsz, n + 1), np.inf)  # anti-diagonal s - 2 (row s of the skewed table)
    prev1 = np.full((bsz, n + 1), np.inf)  # anti-diagonal s - 1
    cur = np.full((bsz, n + 1), np.inf)
    prev2[:, 0] = 0.0
    out = np.full(bsz, np.inf)
    finish = {}
    for k, mk in enumerate(lengths):
        finish.setdefault(n + int(mk) - 2, []).append(k)
    for s in range(n + m - 1):
        lo, hi = _diag_range(s, n, m, r_max)
        cur.fill(np.inf)
        if lo <= hi:
            diff = x[None, lo : hi + 1] - yrev[:, m - 1 - s + lo : m - s + hi]
            c = np.einsum("bij,bij->bi", diff, diff)
            np.sqrt(c, out=c)
            if radii is not None:
                rows = np.arange(lo, hi + 1)
                c[np.abs(2 * rows - s)[None, :] > radii[:, None]] = np.inf
            best = np.minimum(prev2[:, lo : hi + 1], prev1[:, lo : hi + 1])
            np.minimum(best, prev1[:, lo + 1 : hi + 2], out=best)
            np.add(c, best, out=cur[:, lo + 1 : hi + 2])
        for k in finish.get(s, ()):
            out[k] = cur[k, n]
        prev2, prev1, cur = prev1, cur, prev2
    return out
