"""The memory library: tuned prompts plus, per task, every demonstration's states, actions and stage labels.

On disk a library is a folder with ``library.safetensors`` (all arrays) and ``library.json`` (the manifest:
format version, the fingerprint of the policy the prompts were tuned for, the settings that produced the
library, and per task its stage count, reference demo, key poses and prompt rows). Loading checks all of it
and says exactly what does not match.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file

from mapvla.offline.prompts import GRANULARITIES, PromptLayout
from mapvla.shared.errors import InputError
from mapvla.shared.io import commit, dumps, save_tensors, tmp_path, write_text
from mapvla.shared.schema import TaskIdentity

FORMAT = "mapvla-memory-library"
FORMAT_VERSION = 1
ARRAYS = "library.safetensors"
MANIFEST = "library.json"


class LibraryError(InputError):
    """A memory library that is missing, corrupt, of another format version, or tuned for another policy."""


def library_digest(path: str | os.PathLike) -> str:
    """sha256 of a library folder's content (its arrays, then its manifest): the same for any byte-identical
    copy, different after any change to prompts, demonstrations or settings. Recorded by an evaluation beside
    the library's path, so a folder's episodes stay tied to the library content that produced them."""
    h = hashlib.sha256()
    for name in (ARRAYS, MANIFEST):
        with open(Path(path) / name, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


@dataclass
class TaskMemory:
    """One task's memory: its demonstrations (raw 8-D states, 7-D actions, stage labels) and segmentation."""

    key: str
    instruction: str
    states: list[np.ndarray]
    actions: list[np.ndarray]
    labels: list[np.ndarray]
    num_stages: int
    reference: int
    keyposes: np.ndarray
    suite: str | None = None
    task_id: int | None = None
    episode_ids: list[int] = field(default_factory=list)
    true_stages: list[np.ndarray] | None = None  # expert annotations, kept for diagnostics when known
    scene: str | None = None  # the scene the task plays in (e.g. LIVING_ROOM_SCENE2), when known

    def __post_init__(self) -> None:
        n = len(self.states)
        if n == 0:
            raise LibraryError(f"task {self.key!r}: no demonstrations")
        if not (len(self.actions) == len(self.labels) == n):
            raise LibraryError(
                f"task {self.key!r}: {n} state arrays but {len(self.actions)} action and "
                f"{len(self.labels)} label arrays"
            )
        dim = self.states[0].shape[1] if self.states[0].ndim == 2 else None
        for i, (s, a, lab) in enumerate(zip(self.states, self.actions, self.labels, strict=True)):
            if s.ndim != 2 or s.shape[1] != dim:
                raise LibraryError(f"task {self.key!r} demo {i}: states shape {s.shape}, expected (T, {dim})")
            if len(a) != len(s) or len(lab) != len(s):
                raise LibraryError(f"task {self.key!r} demo {i}: {len(s)} states, {len(a)} actions, {len(lab)} labels")
            if len(lab) and (lab.min() < 0 or lab.max() >= self.num_stages):
                raise LibraryError(f"task {self.key!r} demo {i}: labels outside 0..{self.num_stages - 1}")

    @property
    def num_demos(self) -> int:
        return len(self.states)


@dataclass
class MemoryLibrary:
    fingerprint: dict
    settings: dict
    tasks: list[TaskMemory]
    prompts: dict[str, torch.Tensor]  # granularity -> (P, m, d)

    def __post_init__(self) -> None:
        keys = [t.key for t in self.tasks]
        if len(set(keys)) != len(keys):
            raise LibraryError(f"duplicate task keys in library: {keys}")
        m, d = self.fingerprint["prefix_shape"]
        for g, p in self.prompts.items():
            if g not in GRANULARITIES:
                raise LibraryError(f"unknown prompt granularity {g!r}")
            if p.dim() != 3 or tuple(p.shape[1:]) != (m, d):
                raise LibraryError(f"prompts[{g!r}] has shape {tuple(p.shape)}, expected (P, {m}, {d})")
            want = self.layout(g).num_prompts
            if p.shape[0] != want:
                raise LibraryError(f"prompts[{g!r}] has {p.shape[0]} prompts, the task table needs {want}")

    # ----------------------------------------------------------------- lookups
    def layout(self, granularity: str) -> PromptLayout:
        return PromptLayout(granularity, tuple(t.num_stages for t in self.tasks))

    def task_position(self, task: str | int | TaskIdentity) -> int:
        """Find a task by what it is (a :class:`~mapvla.shared.schema.TaskIdentity`: its instruction, and its
        scene where both sides know it), or by key, instruction, or benchmark task id.

        An identity that matches no library task raises :class:`LibraryError` listing the library's tasks:
        a suite that reorders or changes tasks never silently gets another task's memory."""
        if isinstance(task, TaskIdentity):
            for i, t in enumerate(self.tasks):
                if task.same_task(t.instruction, t.scene):
                    return i
            where = f" ({task.suite} task {task.task_id})" if task.suite is not None else ""
            raise LibraryError(
                f"no task of the memory library is {task.instruction!r}"
                + (f" in scene {task.scene}" if task.scene else "")
                + f"{where}; the library has: "
                + "; ".join(f"{t.instruction!r}" + (f" ({t.scene})" if t.scene else "") for t in self.tasks)
            )
        for i, t in enumerate(self.tasks):
            if task in (t.key, t.instruction) or (isinstance(task, int) and t.task_id == task):
                return i
        raise KeyError(f"task {task!r} is not in the memory library (tasks: {[t.key for t in self.tasks]})")

    def task(self, task: str | int) -> TaskMemory:
        return self.tasks[self.task_position(task)]

    def prompt(self, granularity: str, task: str | int, stage: int = 0) -> torch.Tensor:
        if granularity not in self.prompts:
            raise LibraryError(f"library has no {granularity!r} prompts (has {sorted(self.prompts)})")
        row = int(self.layout(granularity).index(self.task_position(task), stage))
        return self.prompts[granularity][row]

    # ----------------------------------------------------------------- checks
    def check_policy(self, fingerprint: dict, where: str = "memory library") -> None:
        """Raise :class:`LibraryError` naming every fingerprint field that differs from the given policy's."""
        diffs = []
        for key in sorted(set(self.fingerprint) | set(fingerprint)):
            a, b = self.fingerprint.get(key), fingerprint.get(key)
            if a != b:
                diffs.append(f"{key}: library {a!r} vs policy {b!r}")
        if diffs:
            raise LibraryError(f"{where} was built for another policy: " + "; ".join(diffs))

    # ----------------------------------------------------------------- disk
    def save(self, path: str | os.PathLike) -> Path:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        tensors: dict[str, torch.Tensor] = {
            f"prompts.{g}": p.detach().cpu().contiguous() for g, p in self.prompts.items()
        }
        tasks_meta = []
        for i, t in enumerate(self.tasks):
            lengths = np.array([len(s) for s in t.states], dtype=np.int64)
            tensors[f"task{i}.lengths"] = torch.from_numpy(lengths)
            tensors[f"task{i}.states"] = torch.from_numpy(np.concatenate(t.states).astype(np.float32))
            tensors[f"task{i}.actions"] = torch.from_numpy(np.concatenate(t.actions).astype(np.float32))
            tensors[f"task{i}.labels"] = torch.from_numpy(np.concatenate(t.labels).astype(np.int64))
            tensors[f"task{i}.keyposes"] = torch.from_numpy(np.asarray(t.keyposes, dtype=np.int64))
            if t.true_stages is not None:
                tensors[f"task{i}.true_stages"] = torch.from_numpy(np.concatenate(t.true_stages).astype(np.int64))
            tasks_meta.append(
                {
                    "key": t.key,
                    "instruction": t.instruction,
                    "suite": t.suite,
                    "task_id": t.task_id,
                    "scene": t.scene,
                    "num_demos": t.num_demos,
                    "num_stages": t.num_stages,
                    "reference": t.reference,
                    "episode_ids": list(map(int, t.episode_ids)),
                    "state_dim": int(t.states[0].shape[1]),
                }
            )
        manifest = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "policy": self.fingerprint,
            "settings": self.settings,
            "prompt_granularities": sorted(self.prompts),
            "tasks": tasks_meta,
        }
        # tensors first, the manifest that describes them last: a reader never sees a manifest without its arrays
        save_tensors(path / ARRAYS, tensors, commit_now=False)
        write_text(tmp_path(path / MANIFEST), dumps(manifest))
        commit([path / ARRAYS, path / MANIFEST])
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, fingerprint: dict | None = None) -> MemoryLibrary:
        """Load a library; with ``fingerprint`` (a policy's), refuse one tuned for another policy."""
        path = Path(path)
        man_path, arr_path = path / MANIFEST, path / ARRAYS
        if not path.is_dir():
            raise LibraryError(f"{path}: not a memory library folder (expected {MANIFEST} and {ARRAYS})")
        if not man_path.is_file():
            raise LibraryError(f"{path}: missing {MANIFEST}")
        if not arr_path.is_file():
            raise LibraryError(f"{path}: missing {ARRAYS}")
        try:
            man = json.loads(man_path.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise LibraryError(f"{man_path}: corrupt manifest ({e})") from e
        if not isinstance(man, dict) or man.get("format") != FORMAT:
            raise LibraryError(
                f"{man_path}: not a mapvla memory library (field 'format' is {man.get('format')!r})"
                if isinstance(man, dict)
                else f"{man_path}: not a JSON object"
            )
        if man.get("format_version") != FORMAT_VERSION:
            raise LibraryError(
                f"{man_path}: format_version {man.get('format_version')!r}; this mapvla reads version {FORMAT_VERSION}"
            )
        for key in ("policy", "settings", "tasks", "prompt_granularities"):
            if key not in man:
                raise LibraryError(f"{man_path}: missing field {key!r}")
        try:
            arrays = load_file(str(arr_path))
        except Exception as e:
            raise LibraryError(f"{arr_path}: truncated or corrupt ({e})") from e

        def need(name: str) -> torch.Tensor:
            if name not in arrays:
                raise LibraryError(f"{arr_path}: missing tensor {name!r} (the file does not match {MANIFEST})")
            return arrays[name]

        tasks = []
        for i, tm in enumerate(man["tasks"]):
            try:
                lengths = need(f"task{i}.lengths").numpy()
                cuts = np.cumsum(lengths)[:-1]
                states, actions, labels = (need(f"task{i}.{n}").numpy() for n in ("states", "actions", "labels"))
                if len(states) != lengths.sum() or len(actions) != lengths.sum() or len(labels) != lengths.sum():
                    raise LibraryError(f"{arr_path}: task {tm['key']!r} arrays disagree with its demo lengths")
                true = arrays.get(f"task{i}.true_stages")
                tasks.append(
                    TaskMemory(
                        key=tm["key"],
                        instruction=tm["instruction"],
                        states=np.split(states, cuts),
                        actions=np.split(actions, cuts),
                        labels=np.split(labels, cuts),
                        num_stages=int(tm["num_stages"]),
                        reference=int(tm["reference"]),
                        keyposes=need(f"task{i}.keyposes").numpy(),
                        suite=tm.get("suite"),
                        task_id=tm.get("task_id"),
                        scene=tm.get("scene"),
                        episode_ids=list(tm.get("episode_ids", [])),
                        true_stages=np.split(true.numpy(), cuts) if true is not None else None,
                    )
                )
            except KeyError as e:
                raise LibraryError(f"{man_path}: task entry {i} lacks field {e}") from e
        prompts = {g: need(f"prompts.{g}") for g in man["prompt_granularities"]}
        lib = cls(fingerprint=man["policy"], settings=man["settings"], tasks=tasks, prompts=prompts)
        if fingerprint is not None:
            lib.check_policy(fingerprint, where=str(path))
        return lib
