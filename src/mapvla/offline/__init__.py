"""Memory prompt construction: stage segmentation and alignment of demonstrations."""

from mapvla.offline.alignment import (
    align_labels,
    dtw,
    dtw_cost,
    medoid_costs,
    select_reference,
)
from mapvla.offline.segmentation import (
    ALL_COLUMNS,
    DEFAULT_SEGMENTATION_FEATURES,
    SegmentationSettings,
    StageAgreement,
    StateFeatures,
    TaskSegmentation,
    adjusted_rand_index,
    evaluate_segmentation_settings,
    gripper_events,
    rdp_keyposes,
    segment_task,
    stage_agreement,
    stage_labels,
)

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
