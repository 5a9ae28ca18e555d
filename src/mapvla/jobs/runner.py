"""One resumable runner of many independent units of work (evaluation episodes, collection attempts).

The pieces:

* a **job** (:class:`Job`): a picklable description of the work, sent to every worker once. In a worker
  ``job.open()`` returns a :class:`Worker`, which runs units one after another and keeps whatever is
  expensive to build (a simulator per task, a loaded policy) from one unit to the next;
* **units**: picklable objects with a ``key`` (a string naming the unit in the results log) and a
  ``group`` (units of one group share a worker's expensive state: a task's simulator). Units come from a
  list (:class:`ListSource`, skipping those already in the log) or from a source that decides as results
  arrive (collection stops a task once it has its demonstrations);
* a **backend** running the workers: ``inline`` (in this process), ``process`` (spawned worker
  processes) or ``ray`` (Ray actors on a local or remote cluster), all behind the same loop;
* the **results log**: a JSONL file in the lead process; each record is appended and flushed to disk as
  soon as it arrives (:func:`mapvla.shared.io.append_jsonl`), so an interrupted run loses only the units
  that were in flight, and a re-run skips what is recorded.

Crash policy (one for every backend): when a worker dies during a unit (the process is killed, the
simulator segfaults) or ``Worker.run`` raises, the worker is replaced and the unit is run again, at most
``retries`` more times; after that, ``job.error_record(unit, message)`` is recorded in its place and the run
goes on with the other units.

Scheduling: a free worker takes the next unit of the group it worked on last (its simulator is warm);
otherwise one of a group no other worker holds; so a few units still spread over every worker, and each
worker builds few simulators.
"""

from __future__ import annotations

import importlib.util
import json
import os
import sys
import time
from collections import deque
from collections.abc import Callable, Collection, Hashable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

from mapvla.shared.errors import InputError
from mapvla.shared.io import append_jsonl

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

#: The backends :class:`Runner` knows.
BACKENDS = ("inline", "process", "ray")


class JobsError(InputError):
    """A runner asked for something it cannot do (an unknown backend, a negative retry count)."""


@runtime_checkable
class Unit(Protocol):
    """One unit of work: ``key`` names it in the results log, ``group`` says which worker state it needs."""

    @property
    def key(self) -> str: ...

    @property
    def group(self) -> Hashable: ...


class Worker(Protocol):
    """The long-lived state of one worker (built by :meth:`Job.open` inside the worker)."""

    def run(self, unit: Any) -> dict:
        """Run one unit and return its record (a JSON-serialisable dict)."""
        ...

    def close(self) -> None: ...


class Job(Protocol):
    """What the workers run. Must be picklable; it is sent to each worker once.

    Optional methods, looked up with ``getattr``:

    * ``assets() -> Mapping[str, str]``: files or folders the workers read (a policy checkpoint, a memory
      library). The Ray backend ships each once through Ray's object store and calls
      ``with_assets({name: local path})`` in each worker, so workers on other machines need no shared disk;
    * ``describe(record) -> str``: a short text for the progress bar.
    """

    def open(self) -> Worker: ...

    def error_record(self, unit: Any, message: str) -> dict:
        """The record written for a unit that failed on every try (``message`` says why)."""
        ...

    def record_key(self, record: Mapping) -> str | None:
        """The unit key of a record read back from the log (None: not a unit record)."""
        ...


class UnitSource(Protocol):
    """Hands out units on demand.

    ``next(prefer, held)`` returns the next unit for a free worker, or None when there is nothing to hand
    out *now* (the runner asks again after the next result arrives, and stops once nothing is in flight and
    the source still has nothing). ``prefer`` is the group the worker ran last, ``held`` the groups other
    workers are on.
    """

    def next(self, prefer: Hashable | None, held: Collection[Hashable]) -> Any | None: ...


class ListSource:
    """A fixed list of units, handed out group by group (see the module docstring's scheduling rule)."""

    def __init__(self, units: Iterable[Any]):
        self._pending: dict[Hashable, deque] = {}
        for u in units:
            self._pending.setdefault(u.group, deque()).append(u)
        self.total = sum(len(q) for q in self._pending.values())

    def __len__(self) -> int:
        return sum(len(q) for q in self._pending.values())

    def next(self, prefer: Hashable | None, held: Collection[Hashable]) -> Any | None:
        if not self._pending:
            return None
        if prefer in self._pending:
            group = prefer
        else:
            free = [g for g in self._pending if g not in held]
            # nobody works on it yet: take the first in order; otherwise help with the largest remaining group
            group = free[0] if free else max(self._pending, key=lambda g: len(self._pending[g]))
        q = self._pending[group]
        unit = q.popleft()
        if not q:
            del self._pending[group]
        return unit


@dataclass
class RunStats:
    """What one :meth:`Runner.run` did."""

    records: list[dict]  # the records written by this run, in the order they were written
    skipped: int = 0  # units found in the log and not run again
    retried: int = 0  # unit runs that failed (worker died or raised) and were handed out again
    errors: int = 0  # units recorded as errors after failing on every try
    workers: int = 0  # workers started
    wall_s: float = 0.0


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    """The records of a JSONL file; a line cut short by a kill (not valid JSON) is skipped."""
    p = Path(path)
    if not p.exists():
        return []
    out = []
    with open(p, encoding="utf-8") as f:
        for line in f:
            line = line.strip()
            if not line:
                continue
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return out


def repair_tail(path: str | os.PathLike) -> None:
    """Cut a torn last line (a record whose write was interrupted) so that the next append starts on a line
    of its own instead of gluing itself to the fragment (which would lose the new record too)."""
    p = Path(path)
    if not p.exists() or p.stat().st_size == 0:
        return
    with open(p, "rb+") as f:
        f.seek(-1, os.SEEK_END)
        if f.read(1) == b"\n":
            return
        data = f.seek(0) or f.read()
        f.truncate(data.rfind(b"\n") + 1)


def limit_threads() -> None:
    """One CPU's worth of threads per worker: torch's intra-op pool (if torch is loaded) and llvmpipe.

    Called in each worker before every unit, as torch may be imported lazily by the first unit."""
    os.environ.setdefault("LP_NUM_THREADS", "1")
    torch = sys.modules.get("torch")
    if torch is not None and torch.get_num_threads() != 1:
        torch.set_num_threads(1)


class Runner:
    """Runs units of a :class:`Job` on ``workers`` parallel workers of one backend, logging every result.

    ``backend``: ``inline`` (this process, one worker; ``workers`` is ignored), ``process`` (spawned worker
    processes) or ``ray`` (Ray actors; ``ray_address`` None starts a local Ray for the run, else an address
    such as ``"auto"`` or ``"ray://head:10001"`` joins a running cluster). ``retries``: how many more times a
    unit whose worker died (or raised) is run before its error record is written.
    """

    def __init__(
        self,
        job: Job,
        *,
        backend: str = "process",
        workers: int = 2,
        retries: int = 2,
        ray_address: str | None = None,
        progress: bool = True,
        desc: str = "jobs",
        unit_name: str = "unit",
    ):
        if backend not in BACKENDS:
            raise JobsError(f"backend {backend!r} is unknown; allowed: {', '.join(BACKENDS)}")
        if backend != "inline" and workers < 1:
            raise JobsError(f"workers must be >= 1 for backend {backend!r}, got {workers}")
        if retries < 0:
            raise JobsError(f"retries must be >= 0, got {retries}")
        if ray_address is not None and backend != "ray":
            raise JobsError(f"ray_address {ray_address!r} is given but backend is {backend!r}, not 'ray'")
        if backend == "ray" and importlib.util.find_spec("ray") is None:
            raise JobsError("backend 'ray' needs Ray, which is not installed: pip install 'mapvla[ray]'")
        self.job = job
        self.backend = backend
        self.workers = 1 if backend == "inline" else workers
        self.retries = retries
        self.ray_address = ray_address
        self.progress = progress
        self.desc = desc
        self.unit_name = unit_name

    # ------------------------------------------------------------------ public
    def run(
        self,
        units: Sequence[Any] | UnitSource,
        log: str | os.PathLike,
        *,
        on_record: Callable[[dict], None] | None = None,
        sort_keys: bool = False,
    ) -> RunStats:
        """Run ``units`` (a list: those whose key is already in ``log`` are skipped; or a :class:`UnitSource`)
        and append each record to ``log``; ``on_record`` is called in this process after each append.
        ``sort_keys`` writes each record with the keys of its dicts sorted."""
        t0 = time.time()
        log = Path(log)
        log.parent.mkdir(parents=True, exist_ok=True)
        repair_tail(log)
        skipped = 0
        if not isinstance(units, Sequence):
            source, total = units, None
        else:
            done = {self.job.record_key(r) for r in read_jsonl(log)}
            todo = [u for u in units if u.key not in done]
            skipped = len(units) - len(todo)
            source, total = ListSource(todo), len(todo)
        stats = RunStats(records=[], skipped=skipped)
        if total == 0:
            return stats
        n_workers = self.workers if total is None else min(self.workers, total)
        bar = _progress_bar(self.progress, total, self.desc, self.unit_name)
        describe = getattr(self.job, "describe", None)
        pool = _make_pool(self.backend, self.job, self.ray_address, n_workers)
        try:
            with open(log, "a", encoding="utf-8") as f:

                def write(rec: dict) -> None:
                    append_jsonl(f, _sorted(rec) if sort_keys else rec)
                    stats.records.append(rec)
                    if bar is not None:
                        bar.update(1)
                        if describe is not None:
                            bar.set_postfix_str(describe(rec), refresh=False)
                    if on_record is not None:
                        on_record(rec)

                self._loop(pool, source, n_workers, write, stats, bar)
        finally:
            pool.close()
            if bar is not None:
                bar.close()
        stats.workers = pool.started
        stats.wall_s = time.time() - t0
        return stats

    # ------------------------------------------------------------------ the loop
    def _loop(self, pool, source: UnitSource, n_workers: int, write, stats: RunStats, bar) -> None:
        last_group: dict[int, Hashable] = {}
        inflight: dict[int, Any] = {}
        retry_queue: deque = deque()
        failures: dict[str, int] = {}
        slots = list(range(n_workers))
        for s in slots:
            pool.start(s)
        while True:
            for s in slots:
                if s in inflight:
                    continue
                if retry_queue:
                    unit = retry_queue.popleft()
                else:
                    held = {last_group[o] for o in inflight if o in last_group}
                    unit = source.next(last_group.get(s), held)
                if unit is None:
                    break
                inflight[s] = unit
                last_group[s] = unit.group
                pool.submit(s, unit)
            if not inflight:
                return
            for s, kind, payload in pool.wait(list(inflight)):
                unit = inflight.pop(s)
                if kind == "ok":
                    write(payload)
                    continue
                # the worker died ("died") or its run raised ("raised", and the worker dropped its state):
                # a fresh worker, then the unit again or, past the retries, its error record
                last_group.pop(s, None)
                if kind == "died":
                    pool.restart(s)
                n = failures[unit.key] = failures.get(unit.key, 0) + 1
                what = "its worker died" if kind == "died" else "it raised an error"
                if n <= self.retries:
                    stats.retried += 1
                    retry_queue.append(unit)
                    if bar is not None:
                        bar.write(f"{unit.key}: {what} ({payload.strip().splitlines()[-1][:200]}); retry {n}")
                else:
                    stats.errors += 1
                    msg = f"failed {n} times, {what} on the last try: {payload.strip()[-2000:]}"
                    if bar is not None:
                        bar.write(f"{unit.key}: {what} on every try ({n}); recorded as an error")
                    write(self.job.error_record(unit, msg))


def _sorted(obj):
    """``obj`` with the keys of every dict in it sorted (as ``json.dumps(sort_keys=True)`` writes them)."""
    if isinstance(obj, dict):
        return {k: _sorted(obj[k]) for k in sorted(obj)}
    if isinstance(obj, list):
        return [_sorted(v) for v in obj]
    return obj


def _progress_bar(enabled: bool, total: int | None, desc: str, unit: str):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, dynamic_ncols=True)


def _make_pool(backend: str, job, ray_address: str | None, n_workers: int):
    if backend == "inline":
        from mapvla.jobs.pools import InlinePool

        return InlinePool(job)
    if backend == "process":
        from mapvla.jobs.pools import ProcessPool

        return ProcessPool(job, n_workers)
    from mapvla.jobs.ray_pool import RayPool

    return RayPool(job, ray_address, n_workers)
