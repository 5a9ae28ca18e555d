"""What travels over a connection: the observation keys, their validation, and the control messages.

Observations are the dicts openpi's LIBERO example sends (``openpi_client.websocket_client_policy``):

==========================  ======================================================================================
key                         value
==========================  ======================================================================================
``observation/image``       agent-view camera, ``(S, S, 3)`` (or ``(3, S, S)``) uint8, rotated by 180 degrees from
                            LIBERO's raw render, which is exactly the orientation mapvla's LIBERO env gives its
                            policies; any square size ``S`` in the accepted range (openpi sends 224)
``observation/wrist_image`` wrist camera, the same format
``observation/state``       ``(8,)`` robot state: eef position, eef axis-angle, gripper qpos; finite
``prompt``                  the task instruction (str)
==========================  ======================================================================================

One optional key is mapvla's own (other servers ignore it): ``mapvla/observed_states``, a ``(K, 8)`` array of the
states the client executed without a query since its last one; they keep the retrieval window dense, as in-process
evaluation does. Unknown keys are ignored, so clients that send more still work.

Control messages carry ``"__ctrl__"``: ``episode_start`` (with optional ``__experiment__``, ``__task__``,
``__episode_id__`` and mapvla's ``__seed__``) and ``episode_end`` (with ``__success__``). Each is answered with
``{"__ack__": <name>, ...}``; an unknown one with ``{"__ack__": "ignored"}``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from mapvla.shared.errors import InputError
from mapvla.shared.schema import normalize_text as normalize_instruction  # the one rule, as libraries use it

__all__ = [
    "CAMERA_KEYS",
    "CTRL",
    "OBSERVED_STATES_KEY",
    "PROMPT_KEY",
    "STATE_KEY",
    "ObservationSpec",
    "ProtocolError",
    "Query",
    "TaskMatcher",
    "camera_key",
    "interpolate_states",
    "normalize_instruction",
    "parse_query",
]

#: mapvla camera name -> the key openpi's LIBERO client sends it under.
CAMERA_KEYS = {"agentview": "observation/image", "wrist": "observation/wrist_image"}
STATE_KEY = "observation/state"
PROMPT_KEY = "prompt"
OBSERVED_STATES_KEY = "mapvla/observed_states"
CTRL = "__ctrl__"

#: Largest accepted image side: far above any policy input, small enough to bound the work of one message.
MAX_IMAGE_SIDE = 1024
#: Most executed states accepted with one query (a client replanning every chunk of a long horizon stays far below).
MAX_OBSERVED_STATES = 1000


class ProtocolError(InputError):
    """A message the server cannot act on (missing or mis-shaped key, unknown task, ...): answered, not fatal."""


def camera_key(camera: str) -> str:
    """The observation key of a policy camera (openpi's names for LIBERO's two cameras, else ``observation/<cam>``)."""
    return CAMERA_KEYS.get(camera, f"observation/{camera}")


class TaskMatcher:
    """Find a library task from a prompt (normalised instruction), a task key, or a benchmark task id."""

    def __init__(self, tasks: list):
        self.tasks = tasks
        self._by_text: dict[str, int] = {}
        for pos, t in enumerate(tasks):
            self._by_text.setdefault(normalize_instruction(t.instruction), pos)
        self._by_key = {t.key: pos for pos, t in enumerate(tasks)}
        self._by_id = {t.task_id: pos for pos, t in enumerate(tasks) if t.task_id is not None}

    def match(self, task: Any) -> int | None:
        """The position of the task in the library, or None when nothing matches."""
        if isinstance(task, (int, np.integer)) and not isinstance(task, bool):
            return self._by_id.get(int(task))
        if isinstance(task, str):
            if task in self._by_key:
                return self._by_key[task]
            return self._by_text.get(normalize_instruction(task))
        return None

    def describe(self) -> str:
        return "; ".join(f"{t.key}: {t.instruction!r}" for t in self.tasks) or "(none)"


@dataclass(frozen=True)
class ObservationSpec:
    """What a served policy accepts: its cameras, state size and image-side range."""

    cameras: tuple[str, ...]
    state_dim: int = 8
    min_image_side: int = 16
    max_image_side: int = MAX_IMAGE_SIDE

    def keys(self) -> dict[str, str]:
        keys = {
            camera_key(c): f"camera {c!r}: (S, S, 3) uint8, S in [{self.min_image_side}, {self.max_image_side}]"
            for c in self.cameras
        }
        keys[STATE_KEY] = f"({self.state_dim},) float, finite"
        keys[PROMPT_KEY] = "task instruction (str)"
        keys[OBSERVED_STATES_KEY] = f"optional (K, {self.state_dim}) states executed since the last query"
        return keys


@dataclass
class Query:
    """One validated observation."""

    images: dict[str, np.ndarray]  # camera -> (S, S, 3) uint8
    state: np.ndarray  # (state_dim,) float32
    prompt: str
    observed_states: np.ndarray | None  # (K, state_dim) float32, or None when the client sent none


def _image(msg: dict, key: str, spec: ObservationSpec) -> np.ndarray:
    if key not in msg:
        raise ProtocolError(f"observation lacks key {key!r} (expected keys: {sorted(spec.keys())})")
    img = msg[key]
    if not isinstance(img, np.ndarray):
        raise ProtocolError(f"{key} must be a numpy uint8 array, got {type(img).__name__}")
    if img.ndim == 3 and img.shape[0] == 3 and img.shape[-1] != 3:
        img = np.transpose(img, (1, 2, 0))  # channels-first, as some openpi clients send
    if img.ndim != 3 or img.shape[-1] != 3 or img.shape[0] != img.shape[1]:
        raise ProtocolError(
            f"{key} has shape {img.shape}; expected a square (S, S, 3) RGB image "
            "(pad it square first, as openpi's image_tools.resize_with_pad does)"
        )
    side = img.shape[0]
    if not spec.min_image_side <= side <= spec.max_image_side:
        raise ProtocolError(
            f"{key} is {side}x{side} px; accepted sides are {spec.min_image_side}..{spec.max_image_side}"
        )
    if img.dtype != np.uint8:
        raise ProtocolError(f"{key} has dtype {img.dtype}; expected uint8 (openpi's image_tools.convert_to_uint8)")
    return np.ascontiguousarray(img)


def _states(value: Any, key: str, shape: tuple, dim: int) -> np.ndarray:
    if not isinstance(value, np.ndarray) and not isinstance(value, (list, tuple)):
        raise ProtocolError(f"{key} must be a numeric array, got {type(value).__name__}")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ProtocolError(f"{key} is not numeric ({e})") from e
    want = tuple(dim if n == -2 else n for n in shape)
    if arr.ndim != len(want) or any(w >= 0 and a != w for a, w in zip(arr.shape, want, strict=True)):
        pretty = "(" + ", ".join("K" if n == -1 else str(n) for n in want) + ("," if len(want) == 1 else "") + ")"
        raise ProtocolError(f"{key} has shape {arr.shape}; expected {pretty}")
    if not np.all(np.isfinite(arr)):
        raise ProtocolError(f"{key} has non-finite values (NaN or inf): {arr.tolist() if arr.size <= 16 else '...'}")
    return arr.astype(np.float32)


def parse_query(msg: Any, spec: ObservationSpec) -> Query:
    """Validate an observation message; raise :class:`ProtocolError` naming the key, value and what is accepted."""
    if not isinstance(msg, dict):
        raise ProtocolError(f"a message must be a map of observation keys, got {type(msg).__name__}")
    images = {cam: _image(msg, camera_key(cam), spec) for cam in spec.cameras}
    if STATE_KEY not in msg:
        raise ProtocolError(f"observation lacks key {STATE_KEY!r} (expected keys: {sorted(spec.keys())})")
    state = _states(msg[STATE_KEY], STATE_KEY, (-2,), spec.state_dim)
    if PROMPT_KEY not in msg:
        raise ProtocolError(f"observation lacks key {PROMPT_KEY!r} (the task instruction)")
    prompt = msg[PROMPT_KEY]
    if isinstance(prompt, bytes):
        prompt = prompt.decode("utf-8", errors="replace")
    if not isinstance(prompt, str) or not normalize_instruction(prompt):
        raise ProtocolError(f"{PROMPT_KEY} must be a non-empty instruction string, got {prompt!r}")
    observed = None
    if msg.get(OBSERVED_STATES_KEY) is not None:
        observed = _states(msg[OBSERVED_STATES_KEY], OBSERVED_STATES_KEY, (-1, -2), spec.state_dim)
        if len(observed) > MAX_OBSERVED_STATES:
            raise ProtocolError(
                f"{OBSERVED_STATES_KEY} carries {len(observed)} states; at most {MAX_OBSERVED_STATES} per query"
            )
    return Query(images=images, state=state, prompt=prompt, observed_states=observed)


def interpolate_states(previous: np.ndarray, current: np.ndarray, steps: int) -> np.ndarray:
    """The ``steps - 1`` states strictly between two queries ``steps`` actions apart, linearly interpolated.

    A client that sends only its query states (openpi's) leaves gaps in the retrieval window; these stand in for
    the executed states it did not send. ``steps <= 1`` gives an empty ``(0, D)`` array.
    """
    previous = np.asarray(previous, dtype=np.float32)
    current = np.asarray(current, dtype=np.float32)
    if steps <= 1:
        return np.zeros((0, previous.shape[-1]), dtype=np.float32)
    w = (np.arange(1, steps, dtype=np.float32) / steps)[:, None]
    return ((1.0 - w) * previous + w * current).astype(np.float32)
