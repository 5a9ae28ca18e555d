"""Memory-augmented action generation: retrieval of demonstration moments and prompt ensembling."""

from mapvla.online.ensemble import chunk_sq_distance, ensemble
from mapvla.online.retrieval import (
    DEFAULT_RETRIEVAL_FEATURES,
    RetrievalResult,
    Retriever,
    StageRetrievalAccuracy,
    pad_window,
    reference_chunk,
    retrieve,
    stage_retrieval_accuracy,
)

__all__ = [
    "DEFAULT_RETRIEVAL_FEATURES",
    "RetrievalResult",
    "Retriever",
    "StageRetrievalAccuracy",
    "chunk_sq_distance",
    "ensemble",
    "pad_window",
    "reference_chunk",
    "retrieve",
    "stage_retrieval_accuracy",
]
