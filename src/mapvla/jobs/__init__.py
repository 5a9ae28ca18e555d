"""Resumable parallel runs of many independent units of work, on local processes or a Ray cluster.

See :mod:`mapvla.jobs.runner` for the model (jobs, units, backends, the results log, the crash policy).
Evaluation (:mod:`mapvla.eval.runner`) and demonstration collection (:mod:`mapvla.experts.collect`) both
run on it.
"""

from mapvla.jobs.runner import (
    BACKENDS,
    Job,
    JobsError,
    ListSource,
    Runner,
    RunStats,
    Unit,
    UnitSource,
    Worker,
    limit_threads,
    read_jsonl,
    repair_tail,
)

__all__ = [
    "BACKENDS",
    "Job",
    "JobsError",
    "ListSource",
    "RunStats",
    "Runner",
    "Unit",
    "UnitSource",
    "Worker",
    "limit_threads",
    "read_jsonl",
    "repair_tail",
]
