"""Parallel, resumable evaluation of policy variants on a benchmark suite.

Every episode is one unit ``(variant, task, seed, trial)``; trial ``i`` starts from the suite's evaluation
init state ``i`` (the protocol chooses which: ``trials`` of them from ``first_trial`` on, or an explicit list
``init_states``), or, with ``placements="sampled"``, from fresh object placement ``i`` of the task: LIBERO's
own reset seeded by :func:`placement_seed` (task, i), so as many paired trials as wanted beyond the suite's 50
fixed init states, never the collection's placements. The units run on :mod:`mapvla.jobs` (backends
``inline``, ``process``, ``ray``): each worker keeps a simulator per task and the loaded policies and
libraries from one episode to the next, each finished episode is appended to ``episodes.jsonl`` at once, and a
re-run skips the episodes already there, so a killed evaluation resumes where it stopped, on any backend. A
worker that dies during an episode gets that episode run again (``retries`` times), then an error record
(``success: false``, ``error`` set) stands in for it and the other episodes go on.

Everything a user can get wrong is checked before any worker starts (:func:`check_evaluation`), and an
evaluation folder remembers its protocol (``protocol.json``): a folder holding episodes of another suite,
replan interval, step limit, image size, wait steps, placements, or another definition of a variant of the same name is
refused, never silently reused.
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import json
import os
import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from functools import lru_cache
from pathlib import Path

import numpy as np

from mapvla.jobs.runner import read_jsonl
from mapvla.shared.errors import InputError
from mapvla.shared.io import write_json
from mapvla.shared.provenance import machine_description, software_versions

__all__ = [
    "Cell",
    "EvaluationError",
    "EvalJob",
    "Protocol",
    "Unit",
    "Variant",
    "check_evaluation",
    "evaluate",
    "placement_seed",
    "placements_noun",
    "plan_units",
    "protocol_identity",
    "read_episodes",
    "suite_init_states",
    "summarize",
    "variant_mean",
]

EPISODES = "episodes.jsonl"
PROTOCOL = "protocol.json"
#: Protocol fields that change the outcome of an episode: a folder's episodes are only extended with equal ones.
IDENTITY_FIELDS = ("suite", "replan", "max_steps", "image_size", "num_wait_steps", "placements")
#: Where a trial starts: the suite's fixed evaluation init states, or fresh seeded object placements.
PLACEMENTS = ("suite", "sampled")
# The first entropy word of every sampled placement's seed. Collection seeds are SeedSequence([seed, task,
# attempt]) (three words, mapvla.experts.collect.attempt_seed): a four-word key is another stream whatever the
# collection seed, so an evaluation placement is not a demonstration's placement.
_PLACEMENT_KEY = (0x6D617076, 0x6C612D65)


def placement_seed(task: int, trial: int) -> int:
    """The environment seed of sampled placement ``trial`` of ``task`` (deterministic, < 2**31).

    It does not depend on the evaluation seed: every seed, and every variant, of one trial starts from the
    same placement (the seed then changes the policy's noise only)."""
    return int(np.random.SeedSequence([*_PLACEMENT_KEY, int(task), int(trial)]).generate_state(1)[0] & 0x7FFFFFFF)


def placements_noun(placements: str) -> str:
    """What the trial ids of a protocol with ``placements`` name, for messages."""
    return "sampled placements" if placements == "sampled" else "init states"


class EvaluationError(InputError):
    """An evaluation asked for something impossible (its message names the field, the value, what is allowed)."""


@dataclass(frozen=True)
class Variant:
    """One evaluated configuration: a policy, optionally a memory library, a mode and a perturbation.

    ``server``: a ``ws://`` (or ``wss://``) URL of a policy server (``mapvla.serving``); the workers then send
    observations to it (:class:`mapvla.serving.client.RemoteAgent`) instead of loading ``policy`` and
    ``library``, which the server holds (its mode is the server's; ``mode`` names it in the records)."""

    name: str
    policy: str
    mode: str = "base"
    library: str | None = None
    perturbation: str = "none"
    temperature: float = 1.0
    server: str | None = None
    normalize: str = "none"  # the ensemble's distance (mapvla mode): "none" (the paper) or "action_std"
    prompts: str = "library"  # "library" (the tuned prompts) or "random" (the same-norm random control)
    noise: str = "shared"  # mapvla mode's two passes: one noise draw ("shared") or one each ("independent")
    noise_scale: float = 1.0  # the policy's initial flow noise multiplied by this (1: its own sampler)
    first_pass: str = "base"  # mapvla mode's first pass: the base prefix (the paper) or "prompted" (a control)


@dataclass(frozen=True)
class Protocol:
    suite: str = "libero_10"
    tasks: tuple[int, ...] = tuple(range(10))
    trials: int = 10  # trials per task and seed: init states first_trial..first_trial+trials-1
    seeds: tuple[int, ...] = (7, 8, 9)
    replan: int = 5
    max_steps: int | None = None  # None: the suite's limit (520 for libero_10)
    image_size: int = 128
    num_wait_steps: int = 10
    first_trial: int = 0  # the first init state of the range (run any slice: 10..19 is first_trial=10, trials=10)
    init_states: tuple[int, ...] = ()  # an explicit list of init states; when given, trials and first_trial are unused
    # "suite": trial i is the suite's init state i (50 per libero_10 task); "sampled": trial i is fresh placement
    # i, drawn by LIBERO's reset with placement_seed(task, i) (any number of them; no other run's init states)
    placements: str = "suite"

    def trial_ids(self) -> list[int]:
        """The init states each task and seed runs, in order."""
        if self.init_states:
            return [int(i) for i in self.init_states]
        return list(range(self.first_trial, self.first_trial + self.trials))

    def start_seed(self, task: int, trial: int) -> int | None:
        """The environment seed that draws trial ``trial`` of ``task`` (sampled placements), or None (the trial
        is the suite's init state ``trial``)."""
        return placement_seed(task, trial) if self.placements == "sampled" else None

    def describe(self) -> str:
        ids = self.trial_ids()
        noun = placements_noun(self.placements)
        which = f"{noun} {ids}" if self.init_states else (f"{noun} {ids[0]}..{ids[-1]}" if ids else f"no {noun}")
        return (
            f"{self.suite}, tasks {list(self.tasks)}, {len(ids)} trials per task and seed ({which}), "
            f"seeds {list(self.seeds)}, replan every {self.replan} steps, "
            f"max steps {self.max_steps or 'suite default'}, {self.num_wait_steps} wait steps, "
            f"{self.image_size}px renders"
        )


@dataclass(frozen=True)
class Unit:
    variant: str
    task: int
    seed: int
    trial: int

    @property
    def key(self) -> str:
        return f"{self.variant}|{self.task}|{self.seed}|{self.trial}"

    @property
    def group(self) -> int:
        """Episodes of one task share a worker's simulator."""
        return self.task


def read_episodes(path: str | os.PathLike) -> list[dict]:
    """The episodes recorded so far (a torn last line from a kill is ignored)."""
    return read_jsonl(path)


def plan_units(variants: Sequence[Variant], protocol: Protocol) -> list[Unit]:
    """Every episode of the request, pair by pair: all variants of one (task, seed, init state) before the
    next one, so that an evaluation stopped part-way leaves whole pairs (workers take a task's units in this
    order, see :mod:`mapvla.jobs.runner`) rather than one arm's episodes without the other's."""
    return [
        Unit(v.name, t, s, i)
        for t in protocol.tasks
        for s in protocol.seeds
        for i in protocol.trial_ids()
        for v in variants
    ]


# ------------------------------------------------------------------------------------------- checks
@lru_cache(maxsize=8)
def suite_init_states(suite: str) -> tuple[int, ...]:
    """The number of evaluation init states of each task of a LIBERO suite (index = task id)."""
    from mapvla.envs.libero.env import ensure_libero

    benchmark, _, _ = ensure_libero()
    suites = benchmark.get_benchmark_dict()
    if suite not in suites:
        raise EvaluationError(f"protocol.suite: {suite!r} is not a LIBERO suite; allowed: {', '.join(sorted(suites))}")
    with contextlib.redirect_stdout(io.StringIO()):  # LIBERO prints the task order
        bench = suites[suite]()
    return tuple(len(bench.get_task_init_states(i)) for i in range(bench.n_tasks))


def protocol_identity(protocol: Protocol | dict) -> dict:
    """The fields of a protocol that change an episode's outcome (``max_steps`` resolved to the suite's)."""
    from mapvla.envs.libero.env import SUITE_MAX_STEPS

    p = asdict(protocol) if isinstance(protocol, Protocol) else dict(protocol)
    ident = {k: p.get(k, getattr(Protocol, k)) for k in IDENTITY_FIELDS}
    if ident["max_steps"] is None:
        ident["max_steps"] = SUITE_MAX_STEPS.get(ident["suite"], 520)
    return ident


def _variant_identity(v: dict) -> dict:
    d = {
        k: v.get(k, getattr(Variant, k, None))
        for k in (
            "policy",
            "mode",
            "library",
            "perturbation",
            "temperature",
            "normalize",
            "prompts",
            "noise",
            "noise_scale",
            "first_pass",
        )
    }
    d["server"] = v.get("server")
    for k in ("policy", "library"):
        if d[k]:
            d[k] = os.path.abspath(d[k])
    return d


def check_evaluation(
    variants: Sequence[Variant],
    protocol: Protocol,
    out_dir: str | os.PathLike | None = None,
    init_states: Sequence[int] | None = None,
) -> None:
    """Raise :class:`EvaluationError` (one line: field, value, allowed range) for the first mistake found.

    ``init_states``: the number of init states of each task of the suite (default: read from LIBERO)."""
    from mapvla.envs.perturbations import get_perturbation
    from mapvla.online.augmented import FIRST_PASS, MODES, NOISE, NORMALIZE, PROMPTS
    from mapvla.shared.checks import valid_noise_scale

    if not variants:
        raise EvaluationError("variants: none given; evaluate needs at least one")
    names = [v.name for v in variants]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise EvaluationError(f"variant names must be unique; repeated: {dup}")
    p = protocol
    if not p.tasks:
        raise EvaluationError("protocol.tasks: empty; give at least one task id")
    if len(set(p.tasks)) != len(p.tasks):
        raise EvaluationError(f"protocol.tasks: {list(p.tasks)} repeats a task")
    if not p.seeds:
        raise EvaluationError("protocol.seeds: empty; give at least one seed")
    if len(set(p.seeds)) != len(p.seeds):
        raise EvaluationError(f"protocol.seeds: {list(p.seeds)} repeats a seed")
    if p.init_states:
        if len(set(p.init_states)) != len(p.init_states):
            raise EvaluationError(f"protocol.init_states: {list(p.init_states)} repeats an init state")
        if min(p.init_states) < 0:
            raise EvaluationError(f"protocol.init_states: {list(p.init_states)}; init states are >= 0")
    else:
        if p.trials < 1:
            raise EvaluationError(f"protocol.trials: {p.trials}; must be >= 1")
        if p.first_trial < 0:
            raise EvaluationError(f"protocol.first_trial: {p.first_trial}; must be >= 0")
    if p.placements not in PLACEMENTS:
        raise EvaluationError(f"protocol.placements: {p.placements!r} is unknown; allowed: {', '.join(PLACEMENTS)}")
    if p.replan < 1:
        raise EvaluationError(f"protocol.replan: {p.replan}; must be >= 1")
    if p.max_steps is not None and p.max_steps < 1:
        raise EvaluationError(f"protocol.max_steps: {p.max_steps}; must be >= 1 (or None: the suite's limit)")
    if p.image_size < 8:
        raise EvaluationError(f"protocol.image_size: {p.image_size}; must be >= 8")
    if p.num_wait_steps < 0:
        raise EvaluationError(f"protocol.num_wait_steps: {p.num_wait_steps}; must be >= 0")

    for v in variants:
        where = f"variant {v.name!r}"
        if v.mode not in MODES:
            raise EvaluationError(f"{where}: mode {v.mode!r} is unknown; allowed: {', '.join(MODES)}")
        if not v.temperature > 0:
            raise EvaluationError(f"{where}: temperature {v.temperature}; must be > 0")
        if v.normalize not in NORMALIZE:
            raise EvaluationError(f"{where}: normalize {v.normalize!r} is unknown; allowed: {', '.join(NORMALIZE)}")
        if v.prompts not in PROMPTS:
            raise EvaluationError(f"{where}: prompts {v.prompts!r} is unknown; allowed: {', '.join(PROMPTS)}")
        if v.noise not in NOISE:
            raise EvaluationError(f"{where}: noise {v.noise!r} is unknown; allowed: {', '.join(NOISE)}")
        if v.noise != "shared" and v.mode != "mapvla":
            raise EvaluationError(f"{where}: noise {v.noise!r} concerns mapvla mode's two passes, not {v.mode!r}")
        if not valid_noise_scale(v.noise_scale):
            raise EvaluationError(f"{where}: noise_scale {v.noise_scale!r}; must be a finite number >= 0")
        if v.server is not None and v.noise_scale != 1.0:
            raise EvaluationError(f"{where}: noise_scale {v.noise_scale} is evaluated in process, not through a server")
        if v.first_pass not in FIRST_PASS:
            raise EvaluationError(f"{where}: first_pass {v.first_pass!r} is unknown; allowed: {', '.join(FIRST_PASS)}")
        if v.first_pass != "base" and (v.mode != "mapvla" or v.server is not None):
            raise EvaluationError(
                f"{where}: first_pass {v.first_pass!r} concerns mapvla mode's two passes in process, not {v.mode!r}"
                + (" through a server" if v.server is not None else "")
            )
        if v.prompts != "library" and v.mode == "base":
            raise EvaluationError(f"{where}: prompts {v.prompts!r} needs a mode with prompts, not 'base'")
        try:
            get_perturbation(v.perturbation)
        except ValueError as e:
            raise EvaluationError(f"{where}: {e}") from None
        if v.server is not None:
            if not str(v.server).startswith(("ws://", "wss://")):
                raise EvaluationError(f"{where}: server {v.server!r}; must be a ws:// or wss:// URL")
            if importlib.util.find_spec("mapvla.serving.client") is None:
                raise EvaluationError(f"{where}: server {v.server!r} needs mapvla.serving.client, not installed here")
            continue  # the server holds the policy and the library
        if not Path(str(v.policy).removeprefix("lerobot:")).exists():  # lerobot:PATH names a LeRobot folder
            raise EvaluationError(f"{where}: policy checkpoint {v.policy} does not exist")
        if v.mode != "base" and v.library is None:
            raise EvaluationError(f"{where}: mode {v.mode!r} needs a memory library (library is None)")
        if v.library is not None and not Path(v.library).exists():
            raise EvaluationError(f"{where}: memory library {v.library} does not exist")

    counts = tuple(init_states) if init_states is not None else suite_init_states(p.suite)
    for t in p.tasks:
        if not 0 <= t < len(counts):
            raise EvaluationError(f"protocol.tasks: task {t} is out of range for {p.suite} (0..{len(counts) - 1})")
    ids = p.trial_ids()
    for t in p.tasks if p.placements == "suite" else ():  # sampled placements have no upper end
        if max(ids) >= counts[t]:
            field_name = "init_states" if p.init_states else "trials"
            value = list(p.init_states) if p.init_states else f"{p.trials} from first_trial {p.first_trial}"
            raise EvaluationError(
                f"protocol.{field_name}: {value} reaches init state {max(ids)}, but {p.suite} task {t} has "
                f"{counts[t]} init states (0..{counts[t] - 1})"
            )

    _check_libraries(variants, p)
    if out_dir is not None:
        _check_folder(Path(out_dir), variants, p)


def _check_libraries(variants: Sequence[Variant], protocol: Protocol) -> None:
    """Every requested task must be in the library of every variant that retrieves from one."""
    from mapvla.offline.library import MemoryLibrary

    seen: dict[str, MemoryLibrary] = {}
    identities = None
    for v in variants:
        if v.server is not None or v.library is None or v.mode == "base":
            continue
        if v.library not in seen:
            try:
                seen[v.library] = MemoryLibrary.load(v.library)
            except ValueError as e:
                raise EvaluationError(f"variant {v.name!r}: {e}") from None
        lib = seen[v.library]
        if identities is None:
            from mapvla.envs.libero.env import suite_identities

            identities = suite_identities(protocol.suite)
        for t in protocol.tasks:
            # by what the task is (its BDDL instruction and scene), as the workers will look it up: a suite
            # that reorders or changes tasks never gets another task's memory
            try:
                lib.task_position(identities[t])
            except ValueError as e:
                raise EvaluationError(
                    f"protocol.tasks: task {t} of {protocol.suite}, variant {v.name!r}: {e}"
                ) from None


def _check_folder(out: Path, variants: Sequence[Variant], protocol: Protocol) -> None:
    """Refuse a folder whose episodes were produced under another protocol or variant definition."""
    if not read_episodes(out / EPISODES):
        return
    ppath = out / PROTOCOL
    if not ppath.exists():
        raise EvaluationError(
            f"{out}: holds {EPISODES} but no {PROTOCOL}, so its protocol is unknown; evaluate into another folder"
        )
    try:
        stored = json.loads(ppath.read_text(encoding="utf-8"))
        stored_ident = stored.get("identity") or protocol_identity(stored["protocol"])
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise EvaluationError(f"{ppath}: unreadable ({e}); evaluate into another folder") from None
    now = protocol_identity(protocol)
    for k in IDENTITY_FIELDS:
        # a field added after a folder was written has the value every episode then ran with: its default
        was = stored_ident.get(k, getattr(Protocol, k))
        if was != now[k]:
            raise EvaluationError(
                f"{out}: holds episodes of another protocol (protocol.{k}: stored {was!r}, "
                f"now {now[k]!r}); use the stored value to resume, or evaluate into another folder"
            )
    stored_variants = {v["name"]: v for v in stored.get("variants", [])}
    old = {name: _variant_identity(v) for name, v in stored_variants.items()}
    for v in variants:
        if v.name in old:
            mine = _variant_identity(asdict(v))
            for k, a in old[v.name].items():
                if mine[k] != a:
                    raise EvaluationError(
                        f"{out}: variant {v.name!r} was evaluated there with another {k} (stored {a!r}, now "
                        f"{mine[k]!r}); give this variant another name, or evaluate into another folder"
                    )
            # the same path with other content (a library rebuilt or edited in place) would mix two libraries'
            # episodes under one name; folders written before the digest was recorded have none to compare
            was, now = stored_variants[v.name].get("library_sha256"), _library_digest(v)
            if was is not None and now is not None and was != now:
                raise EvaluationError(
                    f"{out}: variant {v.name!r} was evaluated there with other content at library {v.library} "
                    f"(stored sha256 {was[:12]}..., now {now[:12]}...); give this variant another name, or "
                    "evaluate into another folder"
                )


def _library_digest(v: Variant) -> str | None:
    """The content digest of a variant's library (None without one, through a server, or if unreadable: the
    library checks name that problem)."""
    from mapvla.offline.library import ARRAYS, MANIFEST, library_digest

    if v.library is None or v.server is not None or v.mode == "base":
        return None
    try:
        # several variants of one library, and the folder check then the protocol write of one request, all
        # ask for it: hash a library once while its files are unchanged (inode, size, modification time)
        files = [(n, os.stat(Path(v.library) / n)) for n in (ARRAYS, MANIFEST)]
        stamp = tuple((n, st.st_ino, st.st_size, st.st_mtime_ns) for n, st in files)
        key = (str(Path(v.library).resolve()), stamp)
        if key not in _DIGESTS:
            _DIGESTS[key] = library_digest(v.library)
        return _DIGESTS[key]
    except OSError:
        return None


_DIGESTS: dict[tuple, str] = {}


def _write_protocol(out: Path, variants: Sequence[Variant], protocol: Protocol) -> None:
    """``protocol.json``: the latest request, the folder's identity, and every variant ever evaluated there."""
    ppath = out / PROTOCOL
    merged: dict[str, dict] = {}
    if ppath.exists() and read_episodes(out / EPISODES):
        with contextlib.suppress(json.JSONDecodeError, KeyError, TypeError):
            merged = {v["name"]: v for v in json.loads(ppath.read_text(encoding="utf-8")).get("variants", [])}
    for v in variants:
        merged[v.name] = asdict(v)
        digest = _library_digest(v)
        if digest is not None:
            merged[v.name]["library_sha256"] = digest
    write_json(
        ppath,
        {"protocol": asdict(protocol), "identity": protocol_identity(protocol), "variants": list(merged.values())},
    )


# ------------------------------------------------------------------------------------------- the job
@dataclass(frozen=True)
class EvalJob:
    """The evaluation as a :class:`mapvla.jobs.Job`: its workers run episodes of these variants."""

    variants: tuple[Variant, ...]
    protocol: Protocol
    envs_per_worker: int = 1  # simulators kept alive per worker (about 2.4 GB each on LIBERO)
    device: str = "cpu"  # where each worker's policy runs; not part of an episode's identity

    def open(self) -> EvalWorker:
        return EvalWorker(self)

    def assets(self) -> dict[str, str]:
        out = {}
        for v in self.variants:
            if v.server is None:
                out[f"policy:{v.policy}"] = v.policy
                if v.library is not None:
                    out[f"library:{v.library}"] = v.library
        return out

    def with_assets(self, paths: dict[str, str]) -> EvalJob:
        vs = []
        for v in self.variants:
            if v.server is None:
                lib = paths[f"library:{v.library}"] if v.library is not None else None
                v = replace(v, policy=paths[f"policy:{v.policy}"], library=lib)
            vs.append(v)
        return replace(self, variants=tuple(vs))

    def error_record(self, unit: Unit, message: str) -> dict:
        from mapvla.eval.rollout import EpisodeResult

        rec = {"variant": unit.variant, "task": unit.task, "seed": unit.seed, "trial": unit.trial, "time": time.time()}
        rec.update(EpisodeResult(success=False, steps=0, partial=False, goals_reached=[], queries=0).to_dict())
        rec["error"] = message
        return rec

    def record_key(self, record) -> str | None:
        if "variant" not in record:
            return None
        return Unit(record["variant"], record["task"], record["seed"], record["trial"]).key

    def describe(self, record) -> str:
        what = "error" if record.get("steps") == 0 and record.get("error") else ("ok" if record["success"] else "fail")
        return f"{record['variant']} t{record['task']} {what}"


class EvalWorker:
    """A worker's state: simulators by task (least recently used closed first), policies, libraries."""

    def __init__(self, job: EvalJob):
        self.job = job
        self.variants = {v.name: v for v in job.variants}
        self.envs: OrderedDict[int, object] = OrderedDict()
        self.policies: dict[str, object] = {}
        self.libraries: dict[str, object] = {}
        self.remote: dict[str, object] = {}
        # where the episodes ran: per-query timings compare only between records of one machine and load. Read
        # at the first episode, once the policy is loaded: the line names the GPU only if torch is imported, and
        # it must not depend on whether this process had imported it before (inline vs worker processes)
        self.machine: str | None = None
        # and with what: the same episode on another CPU or another mujoco / torch build can drift apart
        self.software = software_versions()

    def _env(self, task: int):
        from mapvla.envs.libero.env import LiberoConfig, LiberoEnv

        if task in self.envs:
            self.envs.move_to_end(task)
            return self.envs[task]
        while self.envs and len(self.envs) >= max(1, self.job.envs_per_worker):
            _, old = self.envs.popitem(last=False)
            with contextlib.suppress(Exception):
                old.close()
        p = self.job.protocol
        cfg = LiberoConfig(
            suite=p.suite, task_id=task, image_size=p.image_size, max_steps=p.max_steps, num_wait_steps=p.num_wait_steps
        )
        self.envs[task] = env = LiberoEnv(cfg)
        return env

    def _agent(self, v: Variant):
        if v.server is not None:
            if v.name not in self.remote:
                try:
                    from mapvla.serving.client import RemoteAgent
                except ImportError as e:
                    raise EvaluationError(f"variant {v.name!r}: a server needs mapvla.serving.client ({e})") from e
                agent = RemoteAgent(v.server)
                if agent.mode is not None and agent.mode != v.mode:
                    raise EvaluationError(
                        f"variant {v.name!r}: server {v.server} runs mode {agent.mode!r}, not {v.mode!r}"
                    )
                self.remote[v.name] = agent
            return self.remote[v.name], True
        from mapvla.offline.library import MemoryLibrary
        from mapvla.online.augmented import AugmentConfig, MemoryAugmentedPolicy
        from mapvla.policies import load_policy

        if v.policy not in self.policies:
            self.policies[v.policy] = load_policy(v.policy, device=self.job.device)
        policy = self.policies[v.policy]
        library = None
        if v.library is not None:
            if v.library not in self.libraries:
                self.libraries[v.library] = MemoryLibrary.load(v.library, fingerprint=policy.fingerprint())
            library = self.libraries[v.library]
        agent = MemoryAugmentedPolicy(
            policy,
            library,
            AugmentConfig(
                mode=v.mode,
                temperature=v.temperature,
                normalize=v.normalize,
                prompts=v.prompts,
                noise=v.noise,
                noise_scale=float(v.noise_scale),
                first_pass=v.first_pass,
            ),
        )
        return agent, library is not None

    def run(self, unit: Unit) -> dict:
        from mapvla.envs.perturbations import get_perturbation
        from mapvla.eval.rollout import run_episode

        v = self.variants[unit.variant]
        env = self._env(unit.task)
        # a fresh perturbation per episode: its outcome depends on (task, init state, seed) only, not on the
        # episodes this worker ran before
        env.perturbation = get_perturbation(v.perturbation)
        agent, needs_task = self._agent(v)
        if self.machine is None:
            self.machine = machine_description()
        p = self.job.protocol
        res = run_episode(
            env,
            agent,
            # a local agent finds its memory by what the task is; a server matches the prompt itself
            task=(unit.task if v.server is not None else env.identity) if needs_task else None,
            init_state=unit.trial,
            seed=unit.seed,
            placement_seed=p.start_seed(unit.task, unit.trial),
            replan=p.replan,
            max_steps=p.max_steps,
        )
        if v.server is not None:
            agent.end_episode(res.success)  # the server frees the episode's state now
        rec = {"variant": unit.variant, "task": unit.task, "seed": unit.seed, "trial": unit.trial, "time": time.time()}
        rec.update(res.to_dict())
        rec["machine"] = self.machine
        rec["software"] = self.software
        rec["load1"] = os.getloadavg()[0]
        return rec

    def close(self) -> None:
        for env in self.envs.values():
            with contextlib.suppress(Exception):
                env.close()
        self.envs.clear()
        for agent in self.remote.values():
            with contextlib.suppress(Exception):
                agent.close()
        self.remote.clear()


# ------------------------------------------------------------------------------------------- evaluate
def evaluate(
    variants: Sequence[Variant],
    protocol: Protocol,
    out_dir: str | os.PathLike,
    workers: int = 2,
    progress: bool = True,
    *,
    backend: str = "process",
    ray_address: str | None = None,
    retries: int = 2,
    envs_per_worker: int = 1,
    device: str = "cpu",
) -> list[dict]:
    """Run every unit not yet in ``out_dir/episodes.jsonl``; return all recorded episodes.

    ``workers``: parallel workers (``0`` runs in this process, as ``backend="inline"``); ``backend``:
    ``process`` (default), ``inline`` or ``ray`` (``ray_address`` None: a local Ray for the run).
    ``retries``: extra runs of an episode whose worker died before its error record is written. Everything
    is checked first (:func:`check_evaluation`); no worker starts on a request that cannot be met. ``device``:
    where every worker's policy runs (a torch device name; the workers of one machine share it)."""
    from mapvla.jobs import Runner

    out = Path(out_dir)
    check_evaluation(variants, protocol, out)
    if workers <= 0 and backend == "process":
        backend = "inline"
    if envs_per_worker < 1:
        raise EvaluationError(f"envs_per_worker: {envs_per_worker}; must be >= 1")
    runner = Runner(
        EvalJob(tuple(variants), protocol, envs_per_worker, device),
        backend=backend,
        workers=max(1, workers),
        retries=retries,
        ray_address=ray_address,
        progress=progress,
        desc="evaluate",
        unit_name="episode",
    )
    out.mkdir(parents=True, exist_ok=True)
    _write_protocol(out, variants, protocol)
    path = out / EPISODES
    runner.run(plan_units(variants, protocol), path)
    return read_episodes(path)


# ------------------------------------------------------------------------------------------- summaries
@dataclass
class Cell:
    """Success of one variant on one task: mean over all trials, per-seed rates and their spread."""

    trials: int
    successes: int
    per_seed: dict[int, float] = field(default_factory=dict)
    partial: float = 0.0

    @property
    def mean(self) -> float:
        return self.successes / self.trials if self.trials else float("nan")

    @property
    def std(self) -> float:
        """Standard deviation across seeds of the per-seed success rates (population std, as numpy's default)."""
        vals = list(self.per_seed.values())
        return float(np.std(vals)) if len(vals) > 1 else 0.0


def summarize(episodes: list[dict]) -> dict[str, dict[int, Cell]]:
    acc: dict[str, dict[int, dict]] = {}
    for e in episodes:
        if "variant" not in e:
            continue
        d = acc.setdefault(e["variant"], {}).setdefault(e["task"], {"n": 0, "s": 0, "p": 0, "seeds": {}})
        d["n"] += 1
        d["s"] += int(bool(e["success"]))
        d["p"] += int(bool(e.get("partial")))
        sd = d["seeds"].setdefault(e["seed"], [0, 0])
        sd[0] += 1
        sd[1] += int(bool(e["success"]))
    out: dict[str, dict[int, Cell]] = {}
    for v, tasks in acc.items():
        out[v] = {}
        for t, d in sorted(tasks.items()):
            out[v][t] = Cell(
                trials=d["n"],
                successes=d["s"],
                per_seed={s: c[1] / c[0] for s, c in sorted(d["seeds"].items())},
                partial=d["p"] / d["n"],
            )
    return out


def variant_mean(cells: dict[int, Cell]) -> tuple[float, float, dict[int, float]]:
    """Mean success over tasks, std across seeds of the per-seed task-averaged success, per-seed means."""
    seeds = sorted({s for c in cells.values() for s in c.per_seed})
    per_seed = {s: float(np.mean([c.per_seed[s] for c in cells.values() if s in c.per_seed])) for s in seeds}
    mean = float(np.mean([c.mean for c in cells.values()])) if cells else float("nan")
    std = float(np.std(list(per_seed.values()))) if len(per_seed) > 1 else 0.0
    return mean, std, per_seed
