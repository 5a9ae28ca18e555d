"""mapvla: episodic memory for frozen vision-language-action policies.

MAP-VLA in two halves:

- :mod:`mapvla.offline` — memory prompt construction: key poses (RDP), stages, DTW alignment, soft
  prompts and their tuning, the memory library;
- :mod:`mapvla.online` — memory-augmented action generation: retrieval, ensembling, and the wrapper that
  gives any :class:`~mapvla.policies.base.VLAPolicy` the memory.

The five core algorithms are exported here, numpy in and out.
"""

from mapvla.offline.alignment import dtw
from mapvla.offline.segmentation import rdp_keyposes, stage_labels
from mapvla.online.ensemble import ensemble
from mapvla.online.retrieval import retrieve

__version__ = "0.1.0"

__all__ = ["__version__", "dtw", "ensemble", "rdp_keyposes", "retrieve", "stage_labels"]
