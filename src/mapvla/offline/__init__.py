"""Memory prompt construction: stage segmentation and alignment of demonstrations."""

from mapvla.offline.agreement import (
    StageAgreement,
    adjusted_rand_index,
    evaluate_segmentation_settings,
    stage_agreement,
)
from mapvla.offline.alignment import (
    align_labels,
    dtw,
    dtw_cost,
    medoid_costs,
    select_reference,
)
from mapvla.offline.segmentation import gripper_events, rdp_keyposes, stage_labels
from mapvla.offline.task_segmentation import SegmentationSettings, TaskSegmentation, segment_task
from mapvla.shared.features import ALL_COLUMNS, DEFAULT_SEGMENTATION_FEATURES, StateFeatures

__all__ = [
    "ALL_COLUMNS",
    "DEFAULT_SEGMENTATION_FEATURES",
    "SegmentationSettings",
    "StageAgreement",
    "StateFeatures",
    "TaskSegmentation",
    "adjusted_rand_index",
    "align_labels",
    "dtw",
    "dtw_cost",
    "evaluate_segmentation_settings",
    "gripper_events",
    "medoid_costs",
    "rdp_keyposes",
    "segment_task",
    "select_reference",
    "stage_agreement",
    "stage_labels",
]
