"""Per-connection episode state, and the rule that finds episode boundaries when a client announces none.

Each connection owns one :class:`Session`: its own :class:`~mapvla.online.augmented.MemoryAugmentedPolicy`
(state history, current stage, noise generator), never shared with another connection. The policy weights and
the memory library are shared read-only.

Episode boundaries. A new episode (fresh history, stage 0, a new noise seed) starts at a query when

1. it is the connection's first query, or the first after ``{"__ctrl__": "episode_end"}`` or
   ``{"__ctrl__": "episode_start"}``;
2. its prompt differs from the episode's (compared as normalised instructions);
3. *only on connections that never sent a control message* (openpi-client 0.1.2 sends none): its state is at a
   **rest pose** while the previous query's state was not. A state is at a rest pose when it is within
   ``rest_tolerance`` (largest absolute difference over all state dimensions) of the first state of a
   demonstration in the memory library, or of the first state of an episode already seen on this connection.
   LIBERO restores the same robot configuration for every init state of a task, so an environment reset brings
   the state back to within float rounding of it, while a moving robot never comes that close again: in the
   committed libero_10 demonstrations every state after the first is more than 3e-3 away (max-abs) from the
   start, against the default tolerance of 1e-3.

A reset the rule cannot see (the previous episode ended without the robot ever leaving its rest pose) continues
the old memory; clients that can should send the control messages. Connections that sent one rely on them alone
(rule 3 is off), apart from rule 2: a prompt of another task never continues an episode.

Seeds: ``episode_start`` may carry ``__seed__`` (mapvla's :class:`~mapvla.serving.client.RemoteAgent` sends the
in-process evaluation's seed, so chunks agree exactly); otherwise episode ``n`` of a connection (0-based) gets seed
``seed + n``.

Retrieval window: a client that sends ``mapvla/observed_states`` gives the states it executed between queries, as
in-process evaluation records them. For one that sends only query states, the ``client_replan - 1`` states between
two queries are filled in by linear interpolation (``client_replan = 1`` turns this off).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mapvla.envs.base import Observation
from mapvla.online.augmented import AugmentConfig, MemoryAugmentedPolicy
from mapvla.serving.protocol import (
    CTRL,
    ObservationSpec,
    ProtocolError,
    Query,
    TaskMatcher,
    interpolate_states,
    normalize_instruction,
    parse_query,
)
from mapvla.shared.errors import InputError

__all__ = ["UNKNOWN_TASK_CHOICES", "Session", "SessionConfig", "SharedModel"]

log = logging.getLogger(__name__)

UNKNOWN_TASK_CHOICES = ("error", "base")
#: Rest poses remembered per connection (the first state of each episode seen): bounded, oldest dropped.
MAX_SEEN_REST_POSES = 64


@dataclass(frozen=True)
class SessionConfig:
    """How a connection's episodes are run (see the module docstring)."""

    mode: str = "mapvla"
    unknown_task: str = "error"  # a prompt that matches no library task: "error" (text frame) or "base" (base policy)
    rest_tolerance: float = 1e-3  # rule 3; <= 0 turns it off
    client_replan: int = 5  # actions a client executes per query when it sends no observed states
    seed: int = 0  # episode n of a connection without __seed__ gets seed + n
    temperature: float = 1.0
    normalize: str = "none"  # the ensemble's distance: "none" (the paper) or "action_std"

    def __post_init__(self) -> None:
        if self.unknown_task not in UNKNOWN_TASK_CHOICES:
            raise InputError(f"unknown_task must be one of {UNKNOWN_TASK_CHOICES}, got {self.unknown_task!r}")
        if not np.isfinite(self.rest_tolerance):
            raise InputError(f"rest_tolerance must be finite, got {self.rest_tolerance!r}")
        if not 1 <= int(self.client_replan) <= 1000:
            raise InputError(f"client_replan must be in 1..1000, got {self.client_replan!r}")
        try:  # validates mode, temperature and normalize
            AugmentConfig(mode=self.mode, temperature=self.temperature, normalize=self.normalize)
        except ValueError as e:
            raise InputError(str(e)) from None


def _plain(v) -> bool:
    """A value of an agent's query info that goes on the wire: a scalar, or a flat list of numbers (the
    per-dimension ensemble distances)."""
    if isinstance(v, (int, float, str, bool)):
        return True
    return isinstance(v, list) and all(isinstance(x, (int, float)) for x in v)


class SharedModel:
    """What all sessions of a server share: the policy, the library, derived lookups and one inference lock.

    The lock serialises policy calls: concurrent episodes take turns on the CPU cores instead of slowing each
    other's forward passes down unpredictably, and each episode's noise stream stays its own.
    """

    def __init__(self, policy, library, config: SessionConfig):
        self.policy = policy
        self.library = library
        self.config = config
        self.augment = AugmentConfig(mode=config.mode, temperature=config.temperature, normalize=config.normalize)
        # builds one agent up front: a library that does not fit the mode fails here, before any client connects
        MemoryAugmentedPolicy(policy, library, self.augment)
        self.matcher = TaskMatcher(library.tasks if library is not None else [])
        cfg = getattr(policy, "config", None)
        cameras = tuple(getattr(cfg, "cameras", ("agentview", "wrist")))
        self.spec = ObservationSpec(
            cameras=cameras,
            state_dim=int(getattr(cfg, "state_dim", 8)),
            min_image_side=int(getattr(cfg, "image_size", 16)),
        )
        poses = []
        if library is not None:
            for t in library.tasks:
                for s in t.states:
                    if len(s) and not any(np.array_equal(s[0], p) for p in poses):
                        poses.append(np.asarray(s[0], dtype=np.float32))
        self.rest_poses = np.stack(poses) if poses else np.zeros((0, self.spec.state_dim), np.float32)
        self.lock = threading.Lock()

    def metadata(self) -> dict:
        """Sent to every client on connect (openpi clients keep it as ``get_server_metadata()``)."""
        lib = self.library
        cfg = self.config
        return {
            "server": "mapvla",
            "protocol": "openpi-websocket-msgpack",
            "mode": cfg.mode,
            "policy": self.policy.fingerprint(),
            "action_horizon": int(self.policy.action_horizon),
            "action_dim": int(self.policy.action_dim),
            "observation_keys": self.spec.keys(),
            "tasks": [{"key": t.key, "instruction": t.instruction, "task_id": t.task_id} for t in lib.tasks]
            if lib is not None
            else [],
            "unknown_task": cfg.unknown_task,
            "episode_rule": {
                "control_messages": True,
                "prompt_change": True,
                "rest_tolerance": cfg.rest_tolerance,
                "client_replan": cfg.client_replan,
            },
        }


@dataclass
class _Episode:
    index: int  # 0-based count on this connection
    task_pos: int | None
    prompt: str  # normalised
    seed: int
    agent: MemoryAugmentedPolicy
    fallback: bool  # served by the base policy because the prompt matched no task
    client_id: Any = None
    queries: int = 0
    last_state: np.ndarray | None = None
    started_by: str = ""


@dataclass
class _Pending:
    """An announced episode (``episode_start``) that begins at its first query."""

    task: Any = None
    seed: int | None = None
    client_id: Any = None
    experiment: Any = None


@dataclass
class SessionStats:
    episodes: int = 0
    queries: int = 0
    errors: int = 0
    boundaries: dict = field(default_factory=dict)  # started_by -> count


class Session:
    """One connection's episodes. :meth:`handle` turns one decoded message into its answer."""

    def __init__(self, shared: SharedModel):
        self.shared = shared
        self.config = shared.config
        self._agent: MemoryAugmentedPolicy | None = MemoryAugmentedPolicy(shared.policy, shared.library, shared.augment)
        self._base_agent: MemoryAugmentedPolicy | None = None
        self.episode: _Episode | None = None
        self._pending: _Pending | None = None
        self.explicit = False  # the client has sent a control message: boundaries come from those
        self.seen_rest: list[np.ndarray] = []
        self.stats = SessionStats()
        self.closed = False

    # ------------------------------------------------------------------ messages
    def handle(self, msg: Any) -> dict:
        """Answer a control message or an observation. Bad input raises :class:`ProtocolError` and leaves the
        session as it was; any other exception is a server fault."""
        if self.closed:
            raise RuntimeError("session is closed")
        if isinstance(msg, dict) and CTRL in msg:
            return self._control(msg)
        try:
            query = parse_query(msg, self.shared.spec)
            reason = self._boundary(query)
            if reason:
                self._start(query, reason)
        except ProtocolError:
            self.stats.errors += 1
            raise
        return self._act(query, reason)

    def close(self) -> None:
        """Free the episode state (history, generator, agents)."""
        self.episode = None
        self._pending = None
        self._agent = None
        self._base_agent = None
        self.seen_rest = []
        self.closed = True

    # ------------------------------------------------------------------ control
    def _control(self, msg: dict) -> dict:
        ctrl = msg[CTRL]
        if ctrl == "episode_start":
            self.explicit = True
            seed = msg.get("__seed__")
            if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer))):
                self.stats.errors += 1
                raise ProtocolError(f"__seed__ must be an integer, got {seed!r}")
            task = msg.get("__task__")
            if task == "":
                task = None  # openpi's client sends "" when it has no task name
            self._end_episode()
            self._pending = _Pending(
                task=task,
                seed=None if seed is None else int(seed),
                client_id=msg.get("__episode_id__"),
                experiment=msg.get("__experiment__"),
            )
            pos = self.shared.matcher.match(task) if task is not None else None
            return {
                "__ack__": "episode_start",
                "episode": self.stats.episodes,
                "task": self.shared.library.tasks[pos].key if pos is not None else None,
            }
        if ctrl == "episode_end":
            self.explicit = True
            ep = self.episode
            self._end_episode()
            self._pending = None
            return {
                "__ack__": "episode_end",
                "episode": ep.index if ep is not None else None,
                "queries": ep.queries if ep is not None else 0,
                "success": bool(msg.get("__success__", False)),
            }
        return {"__ack__": "ignored"}

    def _end_episode(self) -> None:
        if self.episode is not None:
            # drop the finished episode's history now rather than at the next reset
            self.episode.agent.history = []
            self.episode.agent.last_info = {}
        self.episode = None

    # ------------------------------------------------------------------ boundaries
    def _at_rest(self, state: np.ndarray) -> bool:
        tol = self.config.rest_tolerance
        poses = self.shared.rest_poses
        if len(poses) and float(np.min(np.max(np.abs(poses - state), axis=1))) <= tol:
            return True
        return any(float(np.max(np.abs(p - state))) <= tol for p in self.seen_rest)

    def _boundary(self, q: Query) -> str:
        """Why ``q`` starts a new episode, or "" when it continues the current one."""
        ep = self.episode
        if ep is None:
            if self._pending is not None:
                return "episode_start"
            return "first query" if self.stats.episodes == 0 else "after episode_end"
        if normalize_instruction(q.prompt) != ep.prompt:
            return "prompt changed"
        if (
            not self.explicit
            and self.config.rest_tolerance > 0
            and ep.last_state is not None
            and self._at_rest(q.state)
            and not self._at_rest(ep.last_state)
        ):
            return "rest pose"
        return ""

    def _task_key(self, ep: _Episode) -> str:
        return self.shared.library.tasks[ep.task_pos].key

    def _start(self, q: Query, reason: str) -> None:
        pending = self._pending or _Pending()
        matcher = self.shared.matcher
        pos = matcher.match(pending.task) if pending.task is not None else None
        if pos is None:
            pos = matcher.match(q.prompt)
        fallback = False
        agent = self._agent
        if pos is None and self.config.mode != "base":
            if self.config.unknown_task != "base":
                raise ProtocolError(
                    f"prompt {q.prompt!r} matches no task of the memory library ({matcher.describe()}); "
                    "serve such prompts with the base policy: --unknown-task base"
                )
            if self._base_agent is None:
                self._base_agent = MemoryAugmentedPolicy(self.shared.policy, None, AugmentConfig(mode="base"))
            agent, fallback = self._base_agent, True
        seed = pending.seed if pending.seed is not None else self.config.seed + self.stats.episodes
        needs_task = pos is not None and not fallback and self.config.mode != "base"
        task = self.shared.library.tasks[pos].key if needs_task else None
        agent.reset(task, seed=seed)
        self.episode = _Episode(
            index=self.stats.episodes,
            task_pos=pos,
            prompt=normalize_instruction(q.prompt),
            seed=seed,
            agent=agent,
            fallback=fallback,
            client_id=pending.client_id,
            started_by=reason,
        )
        self._pending = None
        self.stats.episodes += 1
        self.stats.boundaries[reason] = self.stats.boundaries.get(reason, 0) + 1
        if self.config.rest_tolerance > 0 and not self._at_rest(q.state):
            self.seen_rest.append(q.state.copy())
            del self.seen_rest[:-MAX_SEEN_REST_POSES]
        log.debug("episode %d starts (%s), task %s, seed %d", self.episode.index, reason, task, seed)

    # ------------------------------------------------------------------ one query
    def _act(self, q: Query, reason: str) -> dict:
        ep = self.episode
        agent = ep.agent
        if q.observed_states is not None:
            fill = q.observed_states
        elif ep.last_state is not None:
            fill = interpolate_states(ep.last_state, q.state, self.config.client_replan)
        else:
            fill = ()
        for s in fill:
            agent.observe(s)
        obs = Observation(state=q.state, instruction=q.prompt, images=q.images)
        with self.shared.lock:
            t0 = time.perf_counter()
            chunk = agent.act(obs)
            infer_ms = (time.perf_counter() - t0) * 1e3
        ep.last_state = q.state
        ep.queries += 1
        self.stats.queries += 1
        return {
            "actions": np.ascontiguousarray(chunk, dtype=np.float32),
            "memory": {k: v for k, v in agent.last_info.items() if _plain(v)},
            "episode": {
                "index": ep.index,
                "query": ep.queries - 1,
                "task": self._task_key(ep) if ep.task_pos is not None else None,
                "seed": ep.seed,
                "fallback": ep.fallback,
                "started_by": reason or None,
            },
            "server_timing": {"infer_ms": infer_ms},
        }
