"""The Ray backend of :class:`~mapvla.jobs.runner.Runner`: one Ray actor per worker slot.

Each actor is a long-lived process (one CPU: ``num_cpus=1``) that opens the job once and keeps its state
(simulators, loaded policies) across units, like a worker process of the process backend. Records come back
to the lead, which writes the same results log as every other backend.

Files the job reads (``job.assets()``: a policy checkpoint, a memory library) are read once in the lead
and put into Ray's object store once (``ray.put``); each actor gets them from the store and writes them to
a folder named by their content hash under the node's temporary directory (once per node: actors on one
machine share it), then works on ``job.with_assets(local paths)``. Workers on other machines therefore need
mapvla installed, but no shared disk.

``address=None`` starts a local Ray for the run (and stops it after); an address (``"auto"``,
``"ray://head:10001"``, ``"10.0.0.1:6379"``) joins a running cluster. If Ray is already initialised in
this process (a notebook, a test session), that session is used as it is.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import tempfile
import traceback
from pathlib import Path

from mapvla.jobs.runner import JobsError, limit_threads

__all__ = ["RayPool", "pack_assets", "unpack_assets", "LOCAL_OBJECT_STORE_BYTES"]

#: Smallest object store of a local Ray started for a run (larger when the assets need it).
LOCAL_OBJECT_STORE_BYTES = 512 * 2**20


def _ray():
    try:
        import ray
    except ImportError as e:
        raise JobsError("backend 'ray' needs Ray: pip install 'mapvla[ray]'") from e
    return ray


def pack_assets(assets: dict[str, str]) -> dict[str, dict]:
    """``name -> path`` (a file or a folder) to ``name -> {"kind", "digest", "files": {relative path: bytes}}``."""
    out = {}
    for name, path in assets.items():
        p = Path(path)
        if p.is_dir():
            files = {str(f.relative_to(p)): f.read_bytes() for f in sorted(p.rglob("*")) if f.is_file()}
            kind = "dir"
        elif p.is_file():
            files, kind = {p.name: p.read_bytes()}, "file"
        else:
            raise FileNotFoundError(f"asset {name!r}: {path} does not exist")
        h = hashlib.sha256()
        for rel, data in sorted(files.items()):
            h.update(rel.encode())
            h.update(len(data).to_bytes(8, "little"))
            h.update(data)
        out[name] = {"kind": kind, "digest": h.hexdigest()[:24], "files": files}
    return out


def unpack_assets(packed: dict[str, dict], root: str | os.PathLike) -> dict[str, str]:
    """Write packed assets under ``root/<digest>/`` (skipped when already there) and return their local paths.

    Written to a private temporary folder and renamed into place, so actors unpacking the same asset on one
    machine at the same time never see half a folder."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name, a in packed.items():
        final = root / a["digest"]
        if not final.exists():
            tmp = Path(tempfile.mkdtemp(prefix=f".{a['digest']}-", dir=root))
            for rel, data in a["files"].items():
                f = tmp / rel
                f.parent.mkdir(parents=True, exist_ok=True)
                f.write_bytes(data)
            try:
                os.rename(tmp, final)
            except OSError:  # another actor won the race: its copy is identical
                shutil.rmtree(tmp, ignore_errors=True)
        paths[name] = str(final if a["kind"] == "dir" else final / next(iter(a["files"])))
    return paths


class RayWorker:
    """The actor: opens the job (with its assets unpacked locally) on the first unit and keeps it."""

    def __init__(self, job, asset_refs: dict):
        from mapvla.jobs.pools import worker_environment

        worker_environment()
        self.job = job
        self.asset_refs = asset_refs
        self.worker = None

    def _open(self):
        job = self.job
        if self.asset_refs:
            ray = _ray()
            names = list(self.asset_refs)
            packed = dict(zip(names, ray.get([self.asset_refs[n] for n in names]), strict=True))
            root = Path(tempfile.gettempdir()) / "mapvla-assets"
            job = job.with_assets(unpack_assets(packed, root))
        return job.open()

    def run(self, unit):
        try:
            if self.worker is None:
                self.worker = self._open()
            limit_threads()
            return "ok", self.worker.run(unit)
        except Exception:
            if self.worker is not None:
                with contextlib.suppress(Exception):
                    self.worker.close()
            self.worker = None
            return "raised", traceback.format_exc()

    def close(self) -> None:
        if self.worker is not None:
            with contextlib.suppress(Exception):
                self.worker.close()
            self.worker = None


class RayPool:
    """Worker slots backed by Ray actors (see the module docstring)."""

    def __init__(self, job, address: str | None, n_workers: int):
        ray = _ray()
        self.n_workers = n_workers
        self.ray = ray
        self.job = job
        self.owns_ray = False
        self.started = 0
        self.actors: dict[int, object] = {}
        self.refs: dict[int, object] = {}
        self.asset_refs: dict | None = None
        self.address = address

    def _connect(self) -> None:
        ray = self.ray
        assets = getattr(self.job, "assets", None)
        packed = pack_assets(dict(assets())) if assets is not None else {}
        if not ray.is_initialized():
            if self.address is None:
                # a private local Ray sized for this run: one CPU per worker, an object store that holds the
                # assets twice over (a large policy) but no more than that (Ray's default takes 30% of RAM)
                size = sum(len(b) for a in packed.values() for b in a["files"].values())
                store = max(LOCAL_OBJECT_STORE_BYTES, 2 * size + 64 * 2**20)
                ray.init(
                    num_cpus=self.n_workers,
                    object_store_memory=store,
                    include_dashboard=False,
                    configure_logging=False,
                )
            else:  # a running cluster brings its own resources and settings
                ray.init(address=self.address)
            self.owns_ray = True
        # one put per asset for the whole run: every actor reads the same objects from the store
        self.asset_refs = {name: ray.put(p) for name, p in packed.items()}
        self.actor_cls = ray.remote(num_cpus=1, max_restarts=0, max_task_retries=0)(RayWorker)

    def start(self, slot: int) -> None:
        if self.asset_refs is None:
            self._connect()
        self.actors[slot] = self.actor_cls.remote(self.job, self.asset_refs)
        self.started += 1

    def submit(self, slot: int, unit) -> None:
        self.refs[slot] = self.actors[slot].run.remote(unit)

    def wait(self, slots):
        ray = self.ray
        by_ref = {self.refs[s]: s for s in slots}
        while True:
            done, _ = ray.wait(list(by_ref), num_returns=1, timeout=1.0)
            if done:
                break
        out = []
        for ref in done:
            s = by_ref[ref]
            del self.refs[s]
            try:
                kind, payload = ray.get(ref)
            except ray.exceptions.RayActorError as e:  # the actor's process died during the unit
                kind, payload = "died", f"Ray actor died: {str(e).strip().splitlines()[0][:500]}"
            except ray.exceptions.RayError as e:  # lost object, node failure: the unit did not finish
                kind, payload = "died", f"{type(e).__name__}: {str(e).strip()[:500]}"
            out.append((s, kind, payload))
        return out

    def restart(self, slot: int) -> None:
        """Replace the actor of a slot whose actor died (an actor whose unit raised resets itself)."""
        actor = self.actors.pop(slot)
        with contextlib.suppress(Exception):
            self.ray.kill(actor)
        self.actors[slot] = self.actor_cls.remote(self.job, self.asset_refs)
        self.started += 1

    def close(self) -> None:
        ray = self.ray
        busy = set(self.refs)
        closes = []
        for s, actor in self.actors.items():
            if s not in busy:
                with contextlib.suppress(Exception):
                    closes.append(actor.close.remote())
        if closes:
            with contextlib.suppress(Exception):
                ray.wait(closes, num_returns=len(closes), timeout=30)
        for actor in self.actors.values():
            with contextlib.suppress(Exception):
                ray.kill(actor)
        self.actors.clear()
        self.refs.clear()
        if self.owns_ray:
            ray.shutdown()
