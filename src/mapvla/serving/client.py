"""A mapvla server as an evaluation agent: the interface of ``MemoryAugmentedPolicy`` over a websocket.

``RemoteAgent`` has the four members :func:`mapvla.eval.rollout.run_episode` uses (``reset(task, seed)``,
``observe(state)``, ``act(observation) -> chunk``, ``last_info``), so the LIBERO protocol runs unchanged through
a server::

    with RemoteAgent("ws://127.0.0.1:8000") as agent:
        result = run_episode(env, agent, task=task_id, init_state=i, seed=seed)

It sends what keeps a served episode identical to an in-process one: ``reset`` becomes an ``episode_start``
control message carrying the task and the seed (the server seeds the episode's noise with it), the states given
to ``observe`` travel with the next query as ``mapvla/observed_states`` (the dense retrieval window), and images
are sent at their own size, byte for byte. With the same policy, library, mode, seeds and observations, the
chunks equal the in-process ones exactly.
"""

from __future__ import annotations

import contextlib
from typing import Any

import numpy as np

from mapvla.serving.protocol import CTRL, OBSERVED_STATES_KEY, PROMPT_KEY, STATE_KEY, camera_key
from mapvla.serving.wire import packb, unpackb

__all__ = ["RemoteAgent", "RemoteError"]


class RemoteError(RuntimeError):
    """The server answered with an error frame, or the connection broke."""


class RemoteAgent:
    """Connect to a mapvla (or any openpi-protocol) policy server at ``url`` (``ws://host:port``).

    ``open_timeout`` bounds the connection handshake, ``timeout`` each answer (seconds; None waits forever).
    ``metadata`` is what the server sent on connect; ``mode`` its serving mode when it is a mapvla server.
    """

    def __init__(self, url: str, *, open_timeout: float = 10.0, timeout: float | None = 120.0):
        from websockets.sync.client import connect

        if not url.startswith(("ws://", "wss://")):
            raise ValueError(f"server url must start with ws:// or wss://, got {url!r}")
        self.url = url
        self.timeout = timeout
        # entered as a context manager, the one way every websockets release from 13 on accepts without warning
        self._stack = contextlib.ExitStack()
        try:
            self._ws = self._stack.enter_context(
                connect(url, compression=None, max_size=None, open_timeout=open_timeout)
            )
        except (OSError, TimeoutError) as e:
            raise RemoteError(f"cannot connect to policy server {url}: {e}") from e
        self.metadata: dict = self._receive()
        self.mode: str | None = self.metadata.get("mode") if isinstance(self.metadata, dict) else None
        self.last_info: dict = {}
        self.last_response: dict = {}
        self._observed: list[np.ndarray] = []
        self._episodes = 0

    # ------------------------------------------------------------------ agent interface
    def reset(self, task: str | int | None = None, seed: int = 0) -> None:
        """Start an episode of ``task`` (key, instruction or benchmark id; None: the server matches the prompt)."""
        self._observed = []
        self.last_info = {}
        msg = {
            CTRL: "episode_start",
            "__experiment__": "mapvla",
            "__episode_id__": self._episodes,
            "__seed__": int(seed),
        }
        if task is not None:
            msg["__task__"] = int(task) if isinstance(task, (int, np.integer)) else str(task)
        self._episodes += 1
        self._request(msg)

    def observe(self, state: np.ndarray) -> None:
        """Record a state executed without a query; it is sent with the next query."""
        self._observed.append(np.asarray(state, dtype=np.float32))

    def act(self, observation) -> np.ndarray:
        """Send one observation (a :class:`~mapvla.envs.base.Observation` with images) and return the chunk."""
        if observation.images is None:
            raise ValueError("observation has no images (was the step rendered?)")
        msg: dict[str, Any] = {camera_key(c): np.ascontiguousarray(img) for c, img in observation.images.items()}
        state = np.asarray(observation.state, dtype=np.float32)
        msg[STATE_KEY] = state
        msg[PROMPT_KEY] = str(observation.instruction)
        # sent even when empty: it tells the server not to fill the window in between queries
        msg[OBSERVED_STATES_KEY] = (
            np.stack(self._observed) if self._observed else np.zeros((0, state.shape[-1]), np.float32)
        )
        reply = self._request(msg)
        self._observed = []
        if not isinstance(reply, dict) or "actions" not in reply:
            raise RemoteError(f"server reply has no 'actions': {reply!r:.200}")
        self.last_response = reply
        self.last_info = dict(reply.get("memory") or {})
        return np.array(reply["actions"], dtype=np.float32)

    def end_episode(self, success: bool) -> dict:
        """Tell the server the episode is over (it frees the episode's memory at once)."""
        self._observed = []
        return self._request({CTRL: "episode_end", "__success__": bool(success)})

    # ------------------------------------------------------------------ connection
    def _receive(self) -> Any:
        from websockets.exceptions import ConnectionClosed

        try:
            frame = self._ws.recv(timeout=self.timeout)
        except ConnectionClosed as e:
            raise RemoteError(f"policy server {self.url} closed the connection ({e})") from e
        except TimeoutError as e:
            raise RemoteError(f"policy server {self.url} did not answer within {self.timeout} s") from e
        if isinstance(frame, str):
            raise RemoteError(f"policy server {self.url}: {frame}")
        return unpackb(frame)

    def _request(self, msg: dict) -> Any:
        from websockets.exceptions import ConnectionClosed

        try:
            self._ws.send(packb(msg))
        except ConnectionClosed as e:
            raise RemoteError(f"policy server {self.url} closed the connection ({e})") from e
        return self._receive()

    def close(self) -> None:
        self._stack.close()

    def __enter__(self) -> RemoteAgent:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
