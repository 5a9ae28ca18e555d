"""Agreement of segmentation stages with expert sub-goal annotations, and the sweep of segmentation settings.

:func:`stage_agreement` scores labels against annotations (mapped accuracy, adjusted Rand index);
:func:`evaluate_segmentation_settings` runs :func:`~mapvla.offline.task_segmentation.segment_task` over a
grid of settings and scores each.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass

import numpy as np

from mapvla.offline.task_segmentation import segment_task
from mapvla.shared.checks import check_demos, check_index_array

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
