"""The policy interface: what MAP-VLA needs from a flow-matching VLA.

MAP-VLA never changes a policy's weights. It needs five things, which every policy in mapvla provides
(the built-in :mod:`mapvla.policies.pi0tiny`, and adapters to pi0-family models):

1. ``prepare(observations)`` / ``prepare_arrays(images, states, instructions)``: turn a batch of
   :class:`~mapvla.envs.base.Observation` (or dataset frames) into the policy's own input tensors
   (:class:`PolicyInput`: images, language tokens, normalised state); ``sample_time`` draws flow times from the
   policy's own training distribution.
2. ``embed_prefix(inp)``: the prefix token embeddings (image + language tokens), shape ``(B, m, d)``, and their
   validity mask. This is the *base prompt* that soft prompts are added to: ``P_k = P_base + V_k``.
3. ``flow_matching_loss(prefix, inp, actions, noise, time)``: the per-sample flow-matching loss for given
   actions (raw units), noise and flow time, with the prefix passed in (so a soft prompt can be added to it).
4. ``sample_actions(prefix, inp, noise)``: an action chunk ``(B, H, action_dim)`` in raw units, integrated
   from the given noise (so two prefixes can be compared under the same noise).
5. ``prefix_shape``, ``action_horizon``, ``action_dim`` and ``fingerprint()`` (what a memory library is tied to).
6. ``frame_transform()``: what stored demonstration frames go through before ``prepare_arrays`` sees them
   (``(T, H, W, 3)`` uint8 -> ``(T, h, w, 3)`` uint8), so that training and prompt-tuning frames are the frames
   the policy sees online; ``None`` keeps the stored size (the policy's own processor resizes).

Flow-matching convention (the paper's): ``A_tau = tau * A + (1 - tau) * eps``, target ``u = eps - A``;
``tau = 0`` is pure noise, sampling integrates from ``tau = 0`` to ``1``. (openpi writes ``t = 1 - tau``.)
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import asdict, dataclass, is_dataclass
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np
import torch


class PrefixEmbedding(NamedTuple):
    """Prefix token embeddings ``tokens`` (B, m, d) and ``mask`` (B, m), True where a token is real."""

    tokens: torch.Tensor
    mask: torch.Tensor

    def add(self, prompt: torch.Tensor) -> PrefixEmbedding:
        """``P_base + V`` for a soft prompt ``V`` of shape (m, d) or (B, m, d). Padded tokens stay masked."""
        if prompt.shape[-2:] != self.tokens.shape[-2:]:
            raise ValueError(
                f"soft prompt of shape {tuple(prompt.shape)} does not match the prefix {tuple(self.tokens.shape)}"
            )
        return PrefixEmbedding(self.tokens + prompt.to(self.tokens.dtype), self.mask)

    def repeat(self, n: int) -> PrefixEmbedding:
        """Stack ``n`` copies along the batch dimension (batch b of copy c at index c * B + b)."""
        return PrefixEmbedding(self.tokens.repeat(n, 1, 1), self.mask.repeat(n, 1))


@dataclass
class PolicyInput:
    """A batch in the policy's own representation. ``extras`` is free for a policy's own fields."""

    images: dict[str, torch.Tensor]  # camera -> (B, 3, S, S) float
    lang_tokens: torch.Tensor  # (B, L) long
    lang_mask: torch.Tensor  # (B, L) bool
    state: torch.Tensor  # (B, state_dim) normalised
    extras: dict[str, Any] | None = None

    @property
    def batch_size(self) -> int:
        return int(self.state.shape[0])

    def repeat(self, n: int) -> PolicyInput:
        def rep(t: torch.Tensor) -> torch.Tensor:
            return t.repeat(n, *([1] * (t.dim() - 1)))

        return PolicyInput(
            images={k: rep(v) for k, v in self.images.items()},
            lang_tokens=rep(self.lang_tokens),
            lang_mask=rep(self.lang_mask),
            state=rep(self.state),
            extras=self.extras,
        )


@runtime_checkable
class VLAPolicy(Protocol):
    """The contract between MAP-VLA and a flow-matching VLA."""

    name: str

    @property
    def prefix_shape(self) -> tuple[int, int]: ...

    @property
    def action_horizon(self) -> int: ...

    @property
    def action_dim(self) -> int: ...

    @property
    def device(self) -> torch.device: ...

    def fingerprint(self) -> dict: ...

    def frame_transform(self) -> Callable[[np.ndarray], np.ndarray] | None:
        """The transform of stored ``(T, H, W, 3)`` uint8 frames into what this policy is given (item 6)."""
        ...

    def prepare(self, observations: list) -> PolicyInput: ...

    def prepare_arrays(self, images: dict, states, instructions: list[str]) -> PolicyInput:
        """Like ``prepare`` from arrays: camera -> (B, H, W, 3) uint8, raw (B, state_dim) states, texts."""
        ...

    def sample_time(self, batch: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """Flow times tau (B,) drawn from the policy's own training distribution."""
        ...

    def embed_prefix(self, inp: PolicyInput) -> PrefixEmbedding: ...

    def flow_matching_loss(
        self,
        prefix: PrefixEmbedding,
        inp: PolicyInput,
        actions: torch.Tensor,
        noise: torch.Tensor,
        time: torch.Tensor,
        action_mask: torch.Tensor | None = None,
    ) -> torch.Tensor: ...

    def sample_actions(
        self, prefix: PrefixEmbedding, inp: PolicyInput, noise: torch.Tensor, num_steps: int | None = None
    ) -> torch.Tensor: ...

    def parameters(self): ...


def config_hash(config: Any) -> str:
    """A short, stable hash of a (dataclass) config: what a memory library records about its policy."""
    data = asdict(config) if is_dataclass(config) else config
    blob = json.dumps(data, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def make_fingerprint(name: str, prefix_shape: tuple[int, int], config: Any, weights_hash: str | None = None) -> dict:
    fp = {
        "policy": name,
        "prefix_shape": [int(prefix_shape[0]), int(prefix_shape[1])],
        "config_hash": config_hash(config),
    }
    if weights_hash is not None:
        fp["weights_hash"] = weights_hash
    return fp


def tensor_hash(tensors: dict[str, torch.Tensor]) -> str:
    """A stable hash of a state dict's values (names and bytes), for fingerprinting trained weights."""
    h = hashlib.sha256()
    for k in sorted(tensors):
        t = tensors[k].detach().cpu().contiguous()
        h.update(k.encode())
        h.update(str(t.dtype).encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()[:16]


def stack_observations(observations, cameras) -> tuple[dict[str, np.ndarray], np.ndarray, list[str]]:
    """Batch observations into ``(images per camera (B, H, W, 3), states (B, D) float32, instructions)``,
    the arrays every policy's ``prepare_arrays`` takes; a step that was not rendered is named."""
    if not observations:
        raise ValueError("prepare() needs at least one observation")
    images = {}
    for cam in cameras:
        try:
            images[cam] = np.stack([o.images[cam] for o in observations])
        except (TypeError, KeyError) as e:
            raise ValueError(f"observation has no image for camera {cam!r} (was the step rendered?)") from e
    states = np.stack([np.asarray(o.state, np.float32) for o in observations])
    return images, states, [o.instruction for o in observations]
