"""Memory retrieval: find the demonstration moment most like the robot's recent trajectory.

The query is the window of the last ``W`` robot states (front-padded by repeating the first state while
fewer than ``W`` exist, :func:`pad_window`). Every frame ``j`` of every demonstration ``i`` is a candidate
whose window is ``pad_window(demo_i[: j + 1], W)``, i.e. states ``j-W+1 .. j`` front-padded the same way.
The cost is the L2 (Frobenius) distance between the two windows in feature space (:class:`StateFeatures`);
only candidates whose stage label is within 1 of the current stage compete; the smallest cost wins, ties
going to the smallest demonstration index and then the smallest ``j``. When no candidate is within 1 of the
current stage (a stage that no demonstration has), every candidate competes instead.

:func:`retrieve` is the direct definition; :class:`Retriever` precomputes a task's demonstrations and answers
the same queries (same winner, same distance, same tie-breaking) in a fraction of a millisecond. The layout
and the exactness argument are in ``docs/algorithms.md``.
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import NamedTuple

import numpy as np

from mapvla.shared.checks import check_demos, check_index_array, check_trajectory
from mapvla.shared.features import DEFAULT_RETRIEVAL_FEATURES, StateFeatures

_EPS = np.finfo(np.float64).eps


class RetrievalResult(NamedTuple):
    """The winning candidate: demonstration ``demo``, frame ``index``, its ``stage`` label and the window
    ``distance`` (L2 in feature space). Unpacks as ``(i, j, stage, distance)``."""

    demo: int
    index: int
    stage: int
    distance: float


def _check_window_size(window: int, where: str) -> int:
    if isinstance(window, bool) or not isinstance(window, numbers.Integral) or window < 1:
        raise ValueError(f"{where}: window size must be a positive integer, got {window!r}")
    return int(window)


def pad_window(history, window: int) -> np.ndarray:
    """The last ``window`` rows of a ``(t, D)`` state history, front-padded by repeating its first row when
    ``t < window``. Row ``r`` of the result is ``history[max(0, t - window + r)]``."""
    h = check_trajectory(history, "pad_window: history")
    w = _check_window_size(window, "pad_window")
    t = len(h)
    return h[np.maximum(0, np.arange(t - w, t))]


def _window_rows(t: int, window: int) -> np.ndarray:
    """``(t, window)`` row indices of the padded window of every frame ``j`` of a length-``t`` sequence."""
    return np.maximum(0, np.arange(t)[:, None] + np.arange(1 - window, 1)[None, :])


def _check_stage(current_stage, where: str) -> int:
    if isinstance(current_stage, bool) or not isinstance(current_stage, numbers.Integral):
        raise ValueError(f"{where}: current_stage must be an integer, got {current_stage!r}")
    return int(current_stage)


def _check_task(demo_states, demo_labels, where: str, dim: int | None = None):
    if isinstance(demo_states, np.ndarray) and demo_states.ndim == 2:
        raise ValueError(f"{where}: demo_states must be a list of (T, D) arrays, got one array")
    demo_states = list(demo_states)
    if dim is not None:
        for i, d in enumerate(demo_states):
            shape = np.shape(d)
            if len(shape) == 2 and shape[1] != dim:
                raise ValueError(f"{where}: demo_states[{i}] has {shape[1]} state columns but the window has {dim}")
    demos = check_demos(demo_states, f"{where}: demo_states")
    if isinstance(demo_labels, np.ndarray) and demo_labels.ndim == 1 and len(demos) == 1:
        demo_labels = [demo_labels]
    labels = list(demo_labels)
    if len(labels) != len(demos):
        raise ValueError(f"{where}: {len(labels)} label arrays for {len(demos)} demonstrations")
    out = []
    for i, (lab, d) in enumerate(zip(labels, demos, strict=True)):
        arr = check_index_array(lab, f"{where}: demo_labels[{i}]")
        if len(arr) != len(d):
            raise ValueError(f"{where}: demo_labels[{i}] has {len(arr)} labels but demo_states[{i}] has {len(d)} steps")
        out.append(arr)
    return demos, out


def _exact_distances(windows: np.ndarray, query: np.ndarray) -> np.ndarray:
    """L2 distances of the rows of ``windows`` (n, W*d) to the flattened query, from the differences. The
    same expression serves :func:`retrieve` and :meth:`Retriever.query`, so both give identical figures."""
    return np.sqrt(np.sum((windows - query) ** 2, axis=1))


def retrieve(
    window,
    demo_states: Sequence[np.ndarray],
    demo_labels: Sequence[np.ndarray],
    current_stage: int,
    *,
    features: StateFeatures = DEFAULT_RETRIEVAL_FEATURES,
) -> RetrievalResult:
    """The demonstration frame whose window is closest to ``window`` among frames of neighbouring stages.

    ``window`` is the ``(W, D)`` array of the last ``W`` robot states (use :func:`pad_window`); each
    demonstration's candidate windows are padded the same way, so ``W`` may exceed every demonstration's
    length. Candidates are restricted to ``|label - current_stage| <= 1``, or all candidates when none
    satisfies that. Returns ``(demo, index, stage, distance)``; ties go to the smallest demonstration
    index, then the smallest frame index.
    """
    win = check_trajectory(window, "retrieve: window")
    demos, labels = _check_task(demo_states, demo_labels, "retrieve", dim=win.shape[1])
    stage = _check_stage(current_stage, "retrieve")
    w = len(win)
    q = features.apply(win, "retrieve: window")
    feats = [features.apply(d, f"retrieve: demo_states[{i}]") for i, d in enumerate(demos)]
    # padded feature rows of all demonstrations, one after another: demo i's frame j ends its window at
    # row start_i + W - 1 + j, so the window starts at row start_i + j
    padded = np.concatenate([np.concatenate([np.repeat(f[:1], w - 1, axis=0), f]) for f in feats])
    lengths = np.array([len(f) for f in feats])
    starts = np.concatenate([[0], np.cumsum(lengths + w - 1)[:-1]])
    cand_demo = np.repeat(np.arange(len(feats)), lengths)
    cand_frame = np.concatenate([np.arange(n) for n in lengths])
    cand_row = starts[cand_demo] + cand_frame
    cand_label = np.concatenate(labels)
    ok = np.flatnonzero(np.abs(cand_label - stage) <= 1)
    if ok.size == 0:
        ok = np.arange(len(cand_label))
    rows = cand_row[ok]
    # every window distance at once, as Retriever.query does it: |x - q|^2 = |x|^2 + |q|^2 - 2 x.q on
    # centred rows, the dot products of all windows summed along the diagonals of one (W, rows) product;
    # then the exact distance from the differences decides among the candidates within a rounding bound
    mean = padded.mean(axis=0)
    centred = padded - mean
    qc = q - mean
    row_norm = np.einsum("ij,ij->i", centred, centred)
    win_norm = np.zeros(len(rows))
    for r in range(w):
        win_norm += row_norm[rows + r]
    prod = qc @ centred.T
    n_pos = len(padded) - w + 1
    diag = np.ndarray((w, n_pos), dtype=np.float64, buffer=prod, strides=(prod.strides[0] + 8, 8))
    score = np.add.reduce(diag, axis=0)[rows] - 0.5 * win_norm
    qflat = qc.reshape(-1)
    margin = 4.0 * (w * qc.shape[1] + 4) * _EPS * (float(win_norm.max()) + float(qflat @ qflat))
    close = np.flatnonzero(score >= float(score.max()) - margin)  # ascending: (demo, frame) order
    windows = padded[rows[close][:, None] + np.arange(w)[None, :]].reshape(len(close), -1)
    dist = _exact_distances(windows, q.reshape(-1))
    best = int(np.argmin(dist))  # argmin keeps the first of equal distances: the smallest (demo, frame)
    k = int(ok[close[best]])
    return RetrievalResult(int(cand_demo[k]), int(cand_frame[k]), int(cand_label[k]), float(dist[best]))


def reference_chunk(actions, start: int, horizon: int) -> np.ndarray:
    """``actions[start : start + horizon]`` of one demonstration, padded by repeating its last action."""
    a = check_trajectory(actions, "reference_chunk: actions")
    if isinstance(horizon, bool) or not isinstance(horizon, numbers.Integral) or horizon < 1:
        raise ValueError(f"reference_chunk: horizon must be a positive integer, got {horizon!r}")
    if isinstance(start, bool) or not isinstance(start, numbers.Integral) or not 0 <= start < len(a):
        raise ValueError(f"reference_chunk: start {start!r} is outside 0..{len(a) - 1}")
    return a[np.minimum(np.arange(int(start), int(start) + int(horizon)), len(a) - 1)]


@dataclass
class _Block:
    """The candidates of one stage neighbourhood, laid out for :meth:`Retriever.query`.

    ``states_t`` is ``(d, L)``: the centred feature rows of every run of consecutive candidates of one
    demonstration (with the ``W - 1`` rows before the run's first candidate), runs one after another. The
    candidate whose window starts at strip row ``p`` ends at strip row ``p + W - 1``; ``half_norms[p]`` is
    half its window's squared norm, inf where ``p`` starts no candidate; ``cand[p]`` its global candidate
    number (-1 where none).
    """

    states_t: np.ndarray
    half_norms: np.ndarray
    cand: np.ndarray
    max_norm: float


class Retriever:
    """A task's demonstrations prepared for fast retrieval (same answers as :func:`retrieve`).

    For every stage neighbourhood ``k`` (the candidates with labels ``k-1..k+1``) it keeps one contiguous
    strip of the centred feature states that those candidates' windows cover, and the windows' squared
    norms. A query computes all window distances of the neighbourhood at once from the ``W x L`` products
    of the query rows with the strip (``|x - q|^2 = |x|^2 + |q|^2 - 2 x.q``, the dot products summed along
    the diagonals), keeps the candidates within a rounding bound of the smallest, and decides among those
    with the exact distance from the differences (the expression :func:`retrieve` uses), so that winner,
    distance and tie-breaking are those of :func:`retrieve`.

    ``demo_actions`` (optional, one ``(T_i, A)`` array per demonstration) enables
    :meth:`reference_actions`.
    """

    def __init__(
        self,
        demo_states: Sequence[np.ndarray],
        demo_labels: Sequence[np.ndarray],
        window: int,
        *,
        features: StateFeatures = DEFAULT_RETRIEVAL_FEATURES,
        demo_actions: Sequence[np.ndarray] | None = None,
    ):
        demos, labels = _check_task(demo_states, demo_labels, "Retriever")
        self.window = w = _check_window_size(window, "Retriever")
        self.features = features
        self._cols = None if features.columns is None else list(features.columns)
        self._scales = None if features.scales is None else np.asarray(features.scales)
        self.state_dim = demos[0].shape[1]
        self.lengths = [len(d) for d in demos]
        feats = [features.apply(d, f"Retriever: demo_states[{i}]") for i, d in enumerate(demos)]
        self.feature_dim = feats[0].shape[1]
        self.demo_actions = None
        if demo_actions is not None:
            acts = check_demos(demo_actions, "Retriever: demo_actions")
            if len(acts) != len(demos):
                raise ValueError(f"Retriever: {len(acts)} action arrays for {len(demos)} demonstrations")
            for i, (a, d) in enumerate(zip(acts, demos, strict=True)):
                if len(a) != len(d):
                    raise ValueError(
                        f"Retriever: demo_actions[{i}] has {len(a)} steps but demo_states[{i}] has {len(d)}"
                    )
            self.demo_actions = acts

        # padded feature rows of all demonstrations: demo i's frame j is row pad_start[i] + W - 1 + j
        pads = [np.concatenate([np.repeat(f[:1], w - 1, axis=0), f]) for f in feats]
        self._padded = np.concatenate(pads)
        self._pad_start = np.concatenate([[0], np.cumsum([len(p) for p in pads])[:-1]]).astype(np.int64)
        self._mean = self._padded.mean(axis=0)
        centred = self._padded - self._mean
        row_norm = np.einsum("ij,ij->i", centred, centred)

        # global candidate numbering in (demo, frame) order
        self._cand_demo = np.concatenate([np.full(n, i, dtype=np.int64) for i, n in enumerate(self.lengths)])
        self._cand_frame = np.concatenate([np.arange(n, dtype=np.int64) for n in self.lengths])
        self._cand_label = np.concatenate(labels)
        self._cand_row = self._pad_start[self._cand_demo] + self._cand_frame  # first row of its window
        win_norm = np.zeros(len(self._cand_row))
        for r in range(w):
            win_norm += row_norm[self._cand_row + r]

        self._win_norm = win_norm
        self._centred = centred
        uniq = np.unique(self._cand_label)
        keys = np.unique(np.concatenate([uniq - 1, uniq, uniq + 1]))
        self._blocks: dict[int, _Block] = {}
        for k in keys.tolist():
            sel = np.flatnonzero(np.abs(self._cand_label - k) <= 1)
            self._blocks[int(k)] = self._make_block(sel)
        self._all = self._make_block(np.arange(len(self._cand_row)))
        self.stages = uniq

    def _make_block(self, sel: np.ndarray) -> _Block:
        w = self.window
        # runs of consecutive frames of one demonstration
        brk = np.flatnonzero((np.diff(sel) != 1) | (np.diff(self._cand_demo[sel]) != 0)) + 1
        starts = np.concatenate([[0], brk])
        ends = np.concatenate([brk, [len(sel)]])
        rows, norms, cand = [], [], []
        for a, b in zip(starts.tolist(), ends.tolist(), strict=True):
            first = int(self._cand_row[sel[a]])
            n_run = b - a
            rows.append(np.arange(first, first + n_run + w - 1))
            nr = np.full(n_run + w - 1, np.inf)
            nr[:n_run] = self._win_norm[sel[a:b]]
            norms.append(nr)
            cr = np.full(n_run + w - 1, -1, dtype=np.int64)
            cr[:n_run] = sel[a:b]
            cand.append(cr)
        rows_all = np.concatenate(rows)
        norms_all = np.concatenate(norms)
        n_pos = len(rows_all) - w + 1
        return _Block(
            states_t=np.ascontiguousarray(self._centred[rows_all].T),
            half_norms=np.ascontiguousarray(0.5 * norms_all[:n_pos]),
            cand=np.concatenate(cand)[:n_pos],
            max_norm=float(self._win_norm[sel].max()),
        )

    @property
    def num_candidates(self) -> int:
        return len(self._cand_row)

    def candidate_window(self, demo: int, index: int) -> np.ndarray:
        """The ``(W, d)`` feature window of candidate ``(demo, index)``."""
        row = self._pad_start[demo] + index
        return self._padded[row : row + self.window].copy()

    def query(self, window, current_stage: int) -> RetrievalResult:
        """As :func:`retrieve` on this task's demonstrations (same result, ties included)."""
        win = np.asarray(window, dtype=np.float64)
        w = self.window
        if win.shape != (w, self.state_dim):
            raise ValueError(f"Retriever.query: window must be ({w}, {self.state_dim}) (W, state dim), got {win.shape}")
        if not np.isfinite(win).all():
            raise ValueError("Retriever.query: window: non-finite value (NaN or inf)")
        stage = _check_stage(current_stage, "Retriever.query")
        block = self._blocks.get(stage, self._all)
        q = win if self._cols is None else win[:, self._cols]  # as StateFeatures.apply, inlined
        if self._scales is not None:
            q = q * self._scales
        qc = q - self._mean
        prod = qc @ block.states_t  # (W, L): row r holds q_r . s for every strip row
        n_pos = len(block.half_norms)
        # x.q of the window starting at p is sum_r prod[r, p + r]: a view whose rows step by L + 1
        diag = np.ndarray((w, n_pos), dtype=np.float64, buffer=prod, strides=(prod.strides[0] + 8, 8))
        score = np.add.reduce(diag, axis=0)
        # score = x.q - |x|^2 / 2 = (|q|^2 - |x - q|^2) / 2, -inf where no candidate starts: largest wins
        score -= block.half_norms
        best = float(score.max())
        qflat = qc.reshape(-1)
        qn = float(qflat @ qflat)
        margin = 4.0 * (w * qc.shape[1] + 4) * _EPS * (block.max_norm + qn)
        close = block.cand[np.flatnonzero(score >= best - margin)]
        close.sort()
        rows = self._cand_row[close][:, None] + np.arange(w)[None, :]
        dist = _exact_distances(self._padded[rows].reshape(len(close), -1), q.reshape(-1))
        k = int(np.argmin(dist))
        c = int(close[k])
        return RetrievalResult(
            int(self._cand_demo[c]), int(self._cand_frame[c]), int(self._cand_label[c]), float(dist[k])
        )

    def reference_actions(self, demo: int, index: int, horizon: int, demo_actions=None) -> np.ndarray:
        """Actions ``[index, index + horizon - 1]`` of demonstration ``demo`` (padded by repeating its last
        action), from ``demo_actions`` or those given at construction."""
        acts = self.demo_actions if demo_actions is None else list(demo_actions)
        if acts is None:
            raise ValueError("Retriever.reference_actions: no demo_actions given (here or at construction)")
        if not 0 <= int(demo) < len(acts):
            raise ValueError(f"Retriever.reference_actions: demo {demo} is outside 0..{len(acts) - 1}")
        return reference_chunk(acts[int(demo)], index, horizon)

    def replay(self, states, start_stage: int = 0) -> list[RetrievalResult]:
        """Retrieve at every step of a ``(T, D)`` state sequence as the online loop does: the window is the
        padded last ``W`` states, the stage starts at ``start_stage`` and becomes each result's stage."""
        s = check_trajectory(states, "Retriever.replay: states")
        stage = _check_stage(start_stage, "Retriever.replay")
        rows = _window_rows(len(s), self.window)
        out = []
        for t in range(len(s)):
            res = self.query(s[rows[t]], stage)
            stage = res.stage
            out.append(res)
        return out


# --------------------------------------------------------------------------------------------------------
# Measuring retrieval: leave one demonstration out
# --------------------------------------------------------------------------------------------------------


@dataclass
class StageRetrievalAccuracy:
    """Leave-one-demonstration-out stage retrieval figures (see :func:`stage_retrieval_accuracy`)."""

    aligned: float  # pooled fraction of steps whose retrieved stage equals the held-out aligned label
    aligned_within_one: float  # ... is within 1 of it
    per_demo_aligned: list[float]
    expert: float | None  # expert stage at the retrieved frame == expert stage at the held-out frame
    expert_mapped: float | None  # retrieved stage mapped to an expert stage == expert stage of the frame
    steps: int

    def to_dict(self) -> dict:
        return asdict(self)


def stage_retrieval_accuracy(
    demos_states: Sequence[np.ndarray],
    demo_labels: Sequence[np.ndarray],
    window: int,
    *,
    features: StateFeatures = DEFAULT_RETRIEVAL_FEATURES,
    true_stages: Sequence[np.ndarray] | None = None,
    reference: int | None = None,
    start_stage: int = 0,
) -> StageRetrievalAccuracy:
    """How often retrieval finds the right stage, leaving one demonstration out at a time.

    For each demonstration ``h``, a :class:`Retriever` is built from the other demonstrations and ``h``'s
    states are replayed through it step by step as in the online loop (:meth:`Retriever.replay`: stage
    ``start_stage`` at first, then each retrieved stage). Figures, pooled over all steps of all held-out
    demonstrations:

    - ``aligned`` / ``aligned_within_one``: the retrieved stage equals (is within 1 of) ``h``'s own label;
    - ``expert`` (with ``true_stages``, per-frame expert annotations): the expert stage of the retrieved
      frame equals the expert stage of ``h``'s frame;
    - ``expert_mapped`` (with ``true_stages``): the retrieved stage, mapped to the expert stage it overlaps
      most on the ``reference`` demonstration (on all demonstrations when ``reference`` is None), equals
      the expert stage of ``h``'s frame.

    Needs at least two demonstrations.
    """
    demos, labels = _check_task(demos_states, demo_labels, "stage_retrieval_accuracy")
    if len(demos) < 2:
        raise ValueError("stage_retrieval_accuracy: leave-one-out needs at least 2 demonstrations")
    truth = None
    lut = None
    if true_stages is not None:
        truth = [check_index_array(t, f"stage_retrieval_accuracy: true_stages[{i}]") for i, t in enumerate(true_stages)]
        if len(truth) != len(demos):
            raise ValueError(
                f"stage_retrieval_accuracy: {len(truth)} annotation arrays for {len(demos)} demonstrations"
            )
        for i, (t, d) in enumerate(zip(truth, demos, strict=True)):
            if len(t) != len(d):
                raise ValueError(
                    f"stage_retrieval_accuracy: true_stages[{i}] has {len(t)} entries but demo {i} has {len(d)}"
                )
        src = range(len(demos)) if reference is None else [int(reference)]
        lab_src = np.concatenate([labels[i] for i in src])
        tru_src = np.concatenate([truth[i] for i in src])
        lo = int(min(lab.min() for lab in labels))
        hi = int(max(lab.max() for lab in labels))
        lut = {}
        for k in range(lo, hi + 1):
            sel = tru_src[lab_src == k]
            if sel.size == 0:  # fall back on all demonstrations
                sel = np.concatenate(truth)[np.concatenate(labels) == k]
            if sel.size:
                lut[k] = int(np.argmax(np.bincount(sel - sel.min())) + sel.min())
    hits, near, exp_hits, map_hits, per_demo = 0, 0, 0, 0, []
    total = 0
    for h in range(len(demos)):
        others = [i for i in range(len(demos)) if i != h]
        ret = Retriever([demos[i] for i in others], [labels[i] for i in others], window, features=features)
        results = ret.replay(demos[h], start_stage)
        got = np.array([r.stage for r in results])
        own = labels[h]
        per_demo.append(float(np.mean(got == own)))
        hits += int(np.sum(got == own))
        near += int(np.sum(np.abs(got - own) <= 1))
        total += len(own)
        if truth is not None:
            at = np.array([truth[others[r.demo]][r.index] for r in results])
            exp_hits += int(np.sum(at == truth[h]))
            mapped = np.array([lut.get(int(s), -1) for s in got])
            map_hits += int(np.sum(mapped == truth[h]))
    return StageRetrievalAccuracy(
        aligned=hits / total,
        aligned_within_one=near / total,
        per_demo_aligned=per_demo,
        expert=None if truth is None else exp_hits / total,
        expert_mapped=None if truth is None else map_hits / total,
        steps=total,
    )
