"""A cheap job for the runner's tests, importable by spawned worker processes and Ray actors alike.

Each unit's behaviour is scripted by its key in ``FakeJob.plan``: ``ok`` (the default), ``kill_once`` /
``raise_once`` (the first run kills its own worker process with SIGKILL / raises; a marker file in
``FakeJob.marks`` remembers the first run across processes), ``kill`` / ``raise`` (every run).
"""

from __future__ import annotations

import hashlib
import os
import signal
import time
from dataclasses import dataclass, field, replace
from pathlib import Path


@dataclass(frozen=True)
class FakeUnit:
    name: str
    group: int = 0

    @property
    def key(self) -> str:
        return self.name


def value_of(name: str) -> int:
    """The deterministic result of a unit (what a real job's outcome for a given seed is)."""
    return int(hashlib.sha256(name.encode()).hexdigest()[:8], 16)


@dataclass(frozen=True)
class FakeJob:
    marks: str  # folder of the marker files
    plan: dict[str, str] = field(default_factory=dict)
    blob: str | None = None  # an asset: a file whose digest every record reports
    sleep: float = 0.0

    def open(self):
        return FakeWorker(self)

    def assets(self) -> dict[str, str]:
        return {"blob": self.blob} if self.blob else {}

    def with_assets(self, paths: dict[str, str]) -> FakeJob:
        return replace(self, blob=paths["blob"])

    def error_record(self, unit: FakeUnit, message: str) -> dict:
        return {"key": unit.key, "group": unit.group, "error": message}

    def record_key(self, record) -> str | None:
        return record.get("key")

    def describe(self, record) -> str:
        return record["key"]


class FakeWorker:
    def __init__(self, job: FakeJob):
        self.job = job
        self.built: list[int] = []  # groups whose (pretend) simulator this worker built
        self.group: int | None = None
        self.done = 0

    def run(self, unit: FakeUnit) -> dict:
        what = self.job.plan.get(unit.key, "ok")
        first = self._first_time(unit.key) if what.endswith("_once") else True
        if what.startswith("kill") and first:
            os.kill(os.getpid(), signal.SIGKILL)
        if what.startswith("raise") and first:
            raise RuntimeError(f"scripted failure of {unit.key}")
        if self.group != unit.group:
            self.built.append(unit.group)
            self.group = unit.group
        if self.job.sleep:
            time.sleep(self.job.sleep)
        self.done += 1
        rec = {
            "key": unit.key,
            "group": unit.group,
            "value": value_of(unit.key),
            "pid": os.getpid(),
            "built": list(self.built),
            "done_by_worker": self.done,
            "time": time.time(),
        }
        if self.job.blob:
            rec["blob_sha"] = hashlib.sha256(Path(self.job.blob).read_bytes()).hexdigest()
        return rec

    def _first_time(self, key: str) -> bool:
        mark = Path(self.job.marks) / f"{key}.mark"
        try:
            mark.touch(exist_ok=False)
            return True
        except FileExistsError:
            return False

    def close(self) -> None:
        pass
