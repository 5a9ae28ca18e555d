"""The local backends of :class:`~mapvla.jobs.runner.Runner`: one worker in this process, or worker processes.

A pool owns numbered worker slots. ``start(slot)`` brings a worker up, ``submit(slot, unit)`` hands it one
unit, ``wait(slots)`` blocks until at least one of those slots has an outcome and returns them as
``(slot, kind, payload)`` with ``kind`` ``"ok"`` (payload: the record), ``"raised"`` (payload: the
traceback) or ``"died"`` (payload: what is known of the death), ``restart(slot)`` replaces a worker that
died (a worker whose unit raised resets its own state), and ``close()`` stops everything. The Ray pool
(:mod:`mapvla.jobs.ray_pool`) has the same shape.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import pickle
import signal
import sys
import traceback
from multiprocessing.connection import wait as wait_connections

from mapvla.jobs.runner import limit_threads

__all__ = ["InlinePool", "ProcessPool", "worker_environment"]


def worker_environment() -> None:
    """Settings of a worker process made before it loads anything heavy: one thread per numeric library
    and per software renderer (a worker is one CPU's worth of work; more threads only contend)."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "LP_NUM_THREADS"):
        os.environ[var] = "1"
    os.environ.setdefault("MUJOCO_GL", "egl")


def _close_quietly(worker) -> None:
    if worker is not None:
        with contextlib.suppress(Exception):  # a simulator's teardown after a failure may itself fail
            worker.close()


class InlinePool:
    """One worker in the lead process (debugging, tests, machines where spawning is not wanted).

    A unit's exception is reported as ``"raised"``; KeyboardInterrupt and other BaseExceptions propagate."""

    def __init__(self, job, n_workers: int = 1):
        self.job = job
        self.worker = None
        self.started = 0
        self._pending: dict[int, object] = {}
        self._threads: int | None = None

    def start(self, slot: int) -> None:
        torch = sys.modules.get("torch")
        if torch is not None and self._threads is None:
            self._threads = torch.get_num_threads()

    def submit(self, slot: int, unit) -> None:
        self._pending[slot] = unit

    def wait(self, slots):
        out = []
        for slot in slots:
            unit = self._pending.pop(slot)
            try:
                if self.worker is None:
                    self.worker = self.job.open()
                    self.started += 1
                limit_threads()
                out.append((slot, "ok", self.worker.run(unit)))
            except Exception:
                out.append((slot, "raised", traceback.format_exc()))
                self.restart(slot)  # a worker whose unit raised starts again from nothing, as in the other pools
        return out

    def restart(self, slot: int) -> None:
        _close_quietly(self.worker)
        self.worker = None

    def close(self) -> None:
        _close_quietly(self.worker)
        self.worker = None
        torch = sys.modules.get("torch")
        if torch is not None and self._threads is not None:
            torch.set_num_threads(self._threads)  # give the lead process its threads back


def _process_main(conn, job_bytes: bytes) -> None:
    """A worker process: open the job, then answer each unit sent over ``conn`` with its outcome."""
    # Ctrl-C reaches the whole process group: the lead decides what stops, the workers keep quiet
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    worker_environment()
    job = pickle.loads(job_bytes)
    worker = None
    while True:
        try:
            unit = conn.recv()
        except (EOFError, OSError):  # the lead is gone
            break
        if unit is None:
            break
        try:
            if worker is None:
                worker = job.open()
            limit_threads()
            outcome = ("ok", worker.run(unit))
        except Exception:
            # drop the state (a simulator in an unknown condition); the next unit builds it again
            _close_quietly(worker)
            worker = None
            outcome = ("raised", traceback.format_exc())
        conn.send(outcome)
    _close_quietly(worker)


class ProcessPool:
    """Long-lived worker processes (``spawn``: no state inherited from the lead), one pipe each.

    The lead watches each worker's pipe and its process sentinel, so a worker that dies mid-unit (killed,
    segfault, out of memory) is noticed at once and the unit it held is known."""

    def __init__(self, job, n_workers: int):
        self.ctx = mp.get_context("spawn")
        self.job_bytes = pickle.dumps(job)
        self.procs: dict[int, mp.Process] = {}
        self.conns: dict[int, object] = {}
        self.busy: set[int] = set()  # slots holding a unit
        self.started = 0

    def start(self, slot: int) -> None:
        lead, child = self.ctx.Pipe(duplex=True)
        p = self.ctx.Process(target=_process_main, args=(child, self.job_bytes), daemon=True, name=f"jobs-{slot}")
        p.start()
        child.close()
        self.procs[slot], self.conns[slot] = p, lead
        self.started += 1

    def submit(self, slot: int, unit) -> None:
        self.busy.add(slot)
        # a worker already dead cannot take it: wait() reports the death through its sentinel
        with contextlib.suppress(BrokenPipeError, OSError):
            self.conns[slot].send(unit)

    def wait(self, slots):
        conns = {self.conns[s]: s for s in slots}
        sentinels = {self.procs[s].sentinel: s for s in slots}
        while True:
            ready = wait_connections(list(conns) + list(sentinels), timeout=1.0)
            if ready:
                break
        out, seen = [], set()
        for r in ready:
            s = conns.get(r, sentinels.get(r))
            if s in seen:
                continue
            seen.add(s)
            self.busy.discard(s)
            conn = self.conns[s]
            try:
                if conn.poll():
                    kind, payload = conn.recv()
                    out.append((s, kind, payload))
                    continue
            except (EOFError, OSError):
                pass
            proc = self.procs[s]
            proc.join(timeout=5)
            if proc.is_alive():  # a sentinel never fires for a live process; the pipe broke: end it
                proc.kill()
                proc.join(timeout=5)
            out.append((s, "died", f"worker process {proc.pid} exited with code {proc.exitcode}"))
        return out

    def restart(self, slot: int) -> None:
        p = self.procs[slot]
        if p.is_alive():
            p.kill()
        p.join(timeout=5)
        self.procs.pop(slot)
        self.conns.pop(slot).close()
        self.start(slot)

    def close(self) -> None:
        slots = list(self.procs)
        for s in slots:
            if s in self.busy:  # the run was interrupted mid-unit: that unit is not logged, nothing to wait for
                self.procs[s].kill()
            else:  # ask the idle ones to stop first, so they close their simulators in parallel
                with contextlib.suppress(OSError):
                    self.conns[s].send(None)
        for s in slots:
            p = self.procs.pop(s)
            p.join(timeout=10)
            if p.is_alive():
                p.kill()
                p.join(timeout=5)
            self.conns.pop(s).close()
        self.busy.clear()
