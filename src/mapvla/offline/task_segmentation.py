"""Whole-task segmentation: reference selection, key poses, stages, and their transfer to every demonstration.

:func:`segment_task` is the first half of Memory Prompt Construction for one task (the steps are listed in
:mod:`mapvla.offline.segmentation`); it returns a :class:`TaskSegmentation` with a stage label for every
timestep of every demonstration.
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from mapvla.offline.alignment import align_labels, select_reference
from mapvla.offline.segmentation import gripper_events, gripper_signal, rdp_keyposes, stage_labels
from mapvla.shared.checks import check_demos, check_positive
from mapvla.shared.features import DEFAULT_SEGMENTATION_FEATURES, StateFeatures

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
