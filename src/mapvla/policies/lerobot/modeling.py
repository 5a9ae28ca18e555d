"""LeRobot's PI0, PI05 and SmolVLA behind mapvla's :class:`~mapvla.policies.base.VLAPolicy`.

One adapter serves the three: they share LeRobot's pi-family structure (a prefix of image and language token
embeddings, an action expert, flow matching with noise at ``t = 1``) and differ in a few call signatures, which
:class:`LeRobotPolicy` dispatches on the checkpoint's ``type``.

- **Inputs**: mapvla's images, 8-D states and instructions become a raw LeRobot batch (keys from
  :class:`~mapvla.policies.lerobot.configuration.LeRobotAdapterConfig`), which goes through the checkpoint's own
  saved preprocessor (renaming, normalisation, tokenisation, device) and the policy's own image preparation
  (resize with padding, [-1, 1] scaling). :class:`PolicyInput` then holds the prepared images (by LeRobot key),
  the language tokens and mask, and the normalised, padded state.
- **Prefix**: ``embed_prefix`` is the inner model's ``embed_prefix`` (PI0/PI05: image + language tokens; SmolVLA:
  image + language tokens + the state token). For the loss and for sampling, the inner model's ``embed_prefix`` is
  replaced *on the instance*, for the duration of one call, by a function returning the given prefix (with its
  soft prompt added) and the prefix's own block-attention pattern; everything after it is LeRobot's code.
- **Time**: mapvla's flow time ``tau`` has noise at ``tau = 0`` (``A_tau = tau A + (1 - tau) eps``); LeRobot's
  pi family has noise at ``t = 1`` (``x_t = t eps + (1 - t) A``, ``FlowConvention.NOISE_AT_ONE``). The two are
  the same path with ``t = 1 - tau`` and the same target ``u = eps - A``, so the adapter passes ``time = 1 - tau``.
- **Noise**: mapvla's noise is (B, H, action_dim); the model works in ``max_action_dim``. The extra dimensions
  get standard-normal values fixed by each row's content (:func:`~mapvla.policies.lerobot.processing.pad_noise`),
  so equal rows (the dual pass) see equal noise. Noise of the full width is used as given.
- **Fingerprint**: the policy type, prefix shape, a hash of the checkpoint's config (device-independent) and of
  every weight, so a memory library tuned for one checkpoint refuses another.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import json
import os
from collections.abc import Iterator

import numpy as np
import torch
from torch import nn

from mapvla.envs.base import Observation
from mapvla.policies.base import PolicyInput, PrefixEmbedding, make_fingerprint, stack_observations, tensor_hash
from mapvla.policies.lerobot.configuration import (
    SUPPORTED_TYPES,
    LeRobotAdapterConfig,
    LeRobotCheckpointError,
    read_lerobot_config,
    strip_scheme,
)
from mapvla.policies.lerobot.processing import beta_time, pad_last, pad_noise, raw_batch

LANG_TOKENS = "observation.language.tokens"
LANG_MASK = "observation.language.attention_mask"
# config fields that say where or how a checkpoint runs, not what it computes: left out of the fingerprint
_VOLATILE_FIELDS = ("device", "pretrained_path", "push_to_hub", "repo_id", "private", "tags", "license", "use_amp")


class AdapterConfigView:
    """Read-through view of a LeRobot config with mapvla's ``image_size`` and ``cameras`` added.

    ``image_size`` is the resolution of the checkpoint's first camera feature: demonstration frames are stored at
    that size (LeRobot's processors resize to the model's own resolution either way).
    """

    def __init__(self, config, image_size: int, cameras: tuple[str, ...]):
        self._config = config
        self.image_size = image_size
        self.cameras = cameras

    def __getattr__(self, name: str):
        return getattr(self._config, name)


class LeRobotPolicy(nn.Module):
    """A LeRobot PI0 / PI05 / SmolVLA policy as a mapvla :class:`~mapvla.policies.base.VLAPolicy`.

    Build it with :meth:`from_pretrained` (or :func:`mapvla.policies.load_policy`). The wrapped LeRobot policy is
    ``self.lerobot``; its pipelines ``self.preprocessor`` and ``self.postprocessor``. Weights are never changed.
    """

    def __init__(
        self,
        lerobot_policy: nn.Module,
        preprocessor,
        postprocessor,
        policy_type: str,
        adapter: LeRobotAdapterConfig | None = None,
        source: str | None = None,
    ):
        super().__init__()
        if policy_type not in SUPPORTED_TYPES:
            raise LeRobotCheckpointError(f"policy type {policy_type!r} is not one of {sorted(SUPPORTED_TYPES)}")
        self.lerobot = lerobot_policy
        self.preprocessor = preprocessor
        self.postprocessor = postprocessor
        self.policy_type = policy_type
        self.name = f"lerobot-{policy_type}"
        adapter = adapter or LeRobotAdapterConfig()
        self.adapter = adapter
        self.source = source
        cfg = lerobot_policy.config
        self._check_config(cfg, adapter, source or "checkpoint")
        # camera_map names the keys the policy reads (its config's input features, after any renaming its
        # preprocessor does), so the raw batch carries them already and the renaming step leaves them alone
        mapped = set(adapter.camera_map.values())
        self._present = [k for k in cfg.image_features if k in mapped]  # in the policy's camera order
        self._empty = [k for k in cfg.image_features if k not in mapped]
        self._state_key = adapter.state_key
        from lerobot.processor import NormalizerProcessorStep

        norms = [s for s in getattr(preprocessor, "steps", []) if isinstance(s, NormalizerProcessorStep)]
        if len(norms) != 1:
            raise LeRobotCheckpointError(f"{source}: the preprocessor has {len(norms)} normaliser steps, expected 1")
        self._normalizer = norms[0]
        self._att_rows: dict[int, torch.Tensor] = {}
        self._prefix_shape: tuple[int, int] | None = None
        self._fingerprint: dict | None = None
        self.lerobot.eval()

    # ------------------------------------------------------------------ loading
    @classmethod
    def from_pretrained(
        cls,
        path: str | os.PathLike,
        device: str | torch.device | None = None,
        adapter: LeRobotAdapterConfig | None = None,
    ) -> LeRobotPolicy:
        """Load a LeRobot pretrained folder (``PATH`` or ``lerobot:PATH``) with its own pre/post-processors."""
        from lerobot.configs import PreTrainedConfig
        from lerobot.policies.factory import make_pre_post_processors

        from mapvla.policies.lerobot.reduced import read_reduced, reduced_models

        folder, _ = strip_scheme(path)
        meta = read_lerobot_config(folder)
        adapter = adapter or LeRobotAdapterConfig()
        device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        policy_type = meta["type"]
        cfg = PreTrainedConfig.from_pretrained(str(folder))
        cls._check_config(cfg, adapter, str(folder / "config.json"))
        cfg.device = str(device)
        # the prefix is injected by replacing a bound method for one call: compiled graphs would not see it
        if hasattr(cfg, "compile_model"):
            cfg.compile_model = False
        # real-time chunking guides sampling with the previous chunk, which MAP-VLA's two passes do not share
        if getattr(cfg, "rtc_config", None) is not None:
            cfg.rtc_config = None
        module, name = SUPPORTED_TYPES[policy_type].split(":")
        policy_cls = getattr(importlib.import_module(module), name)
        size = read_reduced(folder)
        with reduced_models(size) if size is not None else contextlib.nullcontext():
            policy = policy_cls.from_pretrained(str(folder), config=cfg)
        tok: dict = {}
        if adapter.tokenizer is not None:
            tok["tokenizer_name"] = str(adapter.tokenizer)
        if adapter.fixed_language_length:
            tok["padding"] = "max_length"
        overrides = {"device_processor": {"device": str(device)}}
        if tok:
            overrides["tokenizer_processor"] = tok
        pre, post = make_pre_post_processors(cfg, pretrained_path=str(folder), preprocessor_overrides=overrides)
        return cls(policy.to(device), pre, post, policy_type, adapter, source=str(folder)).eval()

    @staticmethod
    def _check_config(cfg, adapter: LeRobotAdapterConfig, where: str) -> None:
        """Reject, naming the mismatch, a checkpoint whose inputs or outputs do not fit the adapter's mapping."""
        images = list(cfg.image_features)
        for cam, key in adapter.camera_map.items():
            if key not in images:
                raise LeRobotCheckpointError(
                    f"{where}: camera {cam!r} is mapped to image key {key!r}, but the checkpoint reads {images} "
                    "(set LeRobotAdapterConfig.camera_map)"
                )
        unmapped = [k for k in images if k not in adapter.camera_map.values() and "empty_camera" not in k]
        if unmapped:
            raise LeRobotCheckpointError(
                f"{where}: the checkpoint reads image key(s) {unmapped} that no camera maps to "
                f"(camera_map: {adapter.camera_map})"
            )
        feats = cfg.input_features or {}
        if adapter.state_key not in feats:
            raise LeRobotCheckpointError(
                f"{where}: no state input {adapter.state_key!r}; inputs are {sorted(feats)} (set state_key)"
            )
        sdim = int(feats[adapter.state_key].shape[0])
        if sdim != adapter.state_dim:
            raise LeRobotCheckpointError(
                f"{where}: state {adapter.state_key!r} has {sdim} dimensions; the environment gives {adapter.state_dim}"
            )
        if getattr(cfg, "use_relative_actions", False):
            raise LeRobotCheckpointError(f"{where}: use_relative_actions=true is not supported (LIBERO uses deltas)")
        for flag in ("use_visual_memory", "use_proprioceptive_memory", "adapt_to_pi_aloha"):
            if getattr(cfg, flag, False):
                raise LeRobotCheckpointError(f"{where}: {flag}=true is not supported by the mapvla adapter")

    # ------------------------------------------------------------------ interface properties
    @property
    def config(self) -> AdapterConfigView:
        """The LeRobot policy config, plus the two fields mapvla's pipeline reads from a policy's config
        (``image_size`` of stored frames, the ``cameras`` it sees)."""
        cams = self.adapter.camera_map
        size = int(self.lerobot.config.input_features[next(iter(cams.values()))].shape[-1])
        return AdapterConfigView(self.lerobot.config, size, tuple(cams))

    @property
    def inner(self) -> nn.Module:
        """LeRobot's core model (``PI0Pytorch``, ``PI05Pytorch`` or ``VLAFlowMatching``)."""
        return self.lerobot.model

    @property
    def action_horizon(self) -> int:
        return int(self.config.chunk_size)

    @property
    def action_dim(self) -> int:
        return int(self.config.output_features["action"].shape[0])

    @property
    def max_action_dim(self) -> int:
        return int(self.config.max_action_dim)

    @property
    def device(self) -> torch.device:
        return next(self.lerobot.parameters()).device

    @property
    def prefix_shape(self) -> tuple[int, int]:
        """(m, d) of the prefix, measured once on a blank observation (fixed: language is padded to max length)."""
        if self._prefix_shape is None:
            feats = self.config.input_features
            images = {}
            for cam, key in self.adapter.camera_map.items():
                _, h, w = feats[key].shape
                images[cam] = np.zeros((1, h, w, 3), np.uint8)
            with torch.no_grad():
                inp = self.prepare_arrays(images, np.zeros((1, self.adapter.state_dim), np.float32), [""])
                tokens = self.embed_prefix(inp).tokens
            self._prefix_shape = (int(tokens.shape[1]), int(tokens.shape[2]))
        return self._prefix_shape

    def fingerprint(self) -> dict:
        """Policy type, prefix shape, config hash and weights hash (computed once: the weights are frozen)."""
        if self._fingerprint is None:
            cfg = dataclasses.asdict(self.lerobot.config)
            cfg = {k: v for k, v in json.loads(json.dumps(cfg, default=str)).items() if k not in _VOLATILE_FIELDS}
            cfg["mapvla_adapter"] = {"camera_map": self.adapter.camera_map, "state_key": self.adapter.state_key}
            self._fingerprint = make_fingerprint(
                self.name, self.prefix_shape, cfg, tensor_hash(self.lerobot.state_dict())
            )
        return self._fingerprint

    def frame_transform(self):
        """``None``: stored frames go to LeRobot's preprocessor as they are, as rendered frames do online (it
        resizes, with padding, to the model's resolution)."""
        return None

    # ------------------------------------------------------------------ inputs
    def prepare(self, observations: list[Observation]) -> PolicyInput:
        """Batch observations (each with the mapped cameras' images) into the policy's input."""
        return self.prepare_arrays(*stack_observations(observations, self.adapter.camera_map))

    @torch.no_grad()
    def prepare_arrays(self, images: dict, states, instructions: list[str]) -> PolicyInput:
        """Camera -> (B, H, W, 3) uint8 images, raw (B, state_dim) states and texts -> :class:`PolicyInput`,
        through the checkpoint's preprocessor and the policy's own image preparation."""
        a = self.adapter
        batch = self.preprocessor(raw_batch(images, states, instructions, a.camera_map, a.state_key, a.state_dim))
        if self.policy_type == "smolvla":
            imgs, _ = self.lerobot.prepare_images(batch)
        else:
            imgs, _ = self.lerobot._preprocess_images(batch)
        dev = self.device
        state = pad_last(batch[self._state_key].to(dev, torch.float32), int(self.config.max_state_dim))
        return PolicyInput(
            images={k: imgs[i].to(dev) for i, k in enumerate(self._present)},
            lang_tokens=batch[LANG_TOKENS].to(dev),
            lang_mask=batch[LANG_MASK].to(dev).bool(),
            state=state,
        )

    def _image_lists(self, inp: PolicyInput) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """The policy's image and image-mask lists: mapped cameras, then LeRobot's empty-camera placeholders."""
        images = [inp.images[k] for k in self._present]
        b = images[0].shape[0]
        masks = [torch.ones(b, dtype=torch.bool, device=images[0].device) for _ in images]
        n_empty = len(self._empty)
        if self.policy_type == "smolvla":
            n_empty = min(n_empty, int(getattr(self.config, "empty_cameras", 0)))
        for _ in range(n_empty):  # as LeRobot pads a missing camera: -1 pixels, masked out
            images.append(torch.full_like(images[0], -1.0))
            masks.append(torch.zeros_like(masks[0]))
        return images, masks

    # ------------------------------------------------------------------ the prefix
    def _inner_embed_prefix(self, inp: PolicyInput):
        images, masks = self._image_lists(inp)
        if self.policy_type == "smolvla":
            return self.inner.embed_prefix(images, masks, inp.lang_tokens, inp.lang_mask, state=inp.state)
        return self.inner.embed_prefix(images, masks, inp.lang_tokens, inp.lang_mask)

    def embed_prefix(self, inp: PolicyInput) -> PrefixEmbedding:
        embs, pad, att = self._inner_embed_prefix(inp)
        # the block-attention pattern of the prefix (SmolVLA: the state token opens a block) is the same for every
        # sample; it is kept to rebuild the prefix around injected embeddings
        self._att_rows[int(embs.shape[1])] = att[0].detach().clone()
        return PrefixEmbedding(embs, pad.bool())

    def _att_row(self, m: int, inp: PolicyInput) -> torch.Tensor:
        if m not in self._att_rows:
            with torch.no_grad():
                self.embed_prefix(inp)
        if m not in self._att_rows:
            raise ValueError(f"prefix of length {m} does not match this policy's prefix shape {self.prefix_shape}")
        return self._att_rows[m]

    @contextlib.contextmanager
    def _injected(self, prefix: PrefixEmbedding, inp: PolicyInput) -> Iterator[None]:
        """Within the block, the inner model's ``embed_prefix`` returns ``prefix`` (whatever images it is given)."""
        if prefix.tokens.shape[0] != inp.batch_size:
            raise ValueError(f"prefix batch {prefix.tokens.shape[0]} != input batch {inp.batch_size}")
        row = self._att_row(int(prefix.tokens.shape[1]), inp).to(prefix.tokens.device)
        b = prefix.tokens.shape[0]
        inner = self.inner

        def embed_prefix(*args, **kwargs):
            return prefix.tokens, prefix.mask, row[None, :].expand(b, -1)

        inner.embed_prefix = embed_prefix  # an instance attribute shadows the method for this call only
        try:
            yield
        finally:
            del inner.embed_prefix

    # ------------------------------------------------------------------ loss and sampling
    def normalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        """Raw (B, H, action_dim) actions -> the checkpoint's normalised units (its own normaliser step)."""
        from lerobot.processor import TransitionKey, create_transition

        out = self._normalizer(create_transition(action=actions.to(torch.float32)))
        return out[TransitionKey.ACTION]

    def _noise(self, noise: torch.Tensor, batch: int) -> torch.Tensor:
        h, a, full = self.action_horizon, self.action_dim, self.max_action_dim
        if noise.dim() != 3 or noise.shape[0] != batch or noise.shape[1] != h or noise.shape[2] not in (a, full):
            raise ValueError(f"noise must be ({batch}, {h}, {a}) or ({batch}, {h}, {full}), got {tuple(noise.shape)}")
        return pad_noise(noise.to(self.device, torch.float32), full)

    def flow_matching_loss(
        self,
        prefix: PrefixEmbedding,
        inp: PolicyInput,
        actions: torch.Tensor,
        noise: torch.Tensor,
        time: torch.Tensor,
        action_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Per-sample loss (B,): LeRobot's flow-matching MSE over the real action dimensions and valid steps.

        ``actions`` (B, H, action_dim) raw; ``noise`` (B, H, action_dim or max_action_dim) normalised; ``time`` is
        mapvla's ``tau`` (B,) (noise at 0), passed to the model as ``t = 1 - tau``.
        """
        b, h, a = inp.batch_size, self.action_horizon, self.action_dim
        if tuple(actions.shape) != (b, h, a):
            raise ValueError(f"actions must be ({b}, {h}, {a}), got {tuple(actions.shape)}")
        if tuple(time.shape) != (b,):
            raise ValueError(f"time must be ({b},), got {tuple(time.shape)}")
        dev = self.device
        target = pad_last(self.normalize_actions(actions.to(dev)).to(dev), self.max_action_dim)
        eps = self._noise(noise, b)
        t = 1.0 - time.to(dev, torch.float32)
        images, masks = self._image_lists(inp)
        with self._injected(prefix, inp):
            if self.policy_type == "pi05":
                losses = self.inner.forward(images, masks, inp.lang_tokens, inp.lang_mask, target, eps, t)
            else:
                losses = self.inner.forward(images, masks, inp.lang_tokens, inp.lang_mask, inp.state, target, eps, t)
        err = losses[:, :, :a].float().mean(-1)  # padded action dimensions are not the policy's output
        if action_mask is None:
            return err.mean(-1)
        m = action_mask.to(err.device, err.dtype)
        return (err * m).sum(-1) / m.sum(-1).clamp_min(1.0)

    @torch.no_grad()
    def sample_actions(
        self, prefix: PrefixEmbedding, inp: PolicyInput, noise: torch.Tensor, num_steps: int | None = None
    ) -> torch.Tensor:
        """Integrate from ``noise`` with the model's own Euler loop (t: 1 -> 0); raw-unit (B, H, action_dim)."""
        n = int(num_steps or self.adapter.num_steps or self._default_steps())
        eps = self._noise(noise, inp.batch_size)
        images, masks = self._image_lists(inp)
        with self._injected(prefix, inp):
            if self.policy_type == "pi0":
                out = self.inner.sample_actions(
                    images, masks, inp.lang_tokens, inp.lang_mask, inp.state, noise=eps, num_steps=n
                )
            elif self.policy_type == "pi05":
                out = self.inner.sample_actions(images, masks, inp.lang_tokens, inp.lang_mask, noise=eps, num_steps=n)
            else:  # SmolVLA reads its step count from its config
                old = self.inner.config.num_steps
                self.inner.config.num_steps = n
                try:
                    out = self.inner.sample_actions(images, masks, inp.lang_tokens, inp.lang_mask, inp.state, noise=eps)
                finally:
                    self.inner.config.num_steps = old
        acts = self.postprocessor(out[:, :, : self.action_dim].float())
        return acts.to(self.device)

    def _default_steps(self) -> int:
        return int(getattr(self.config, "num_inference_steps", None) or self.config.num_steps)

    def sample_time(self, batch: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """tau = 1 - t with the model's own training time distribution ``t ~ Beta(a, b) * scale + offset``."""
        c = self.config
        t = beta_time(
            batch,
            getattr(c, "time_sampling_beta_alpha", 1.5),
            getattr(c, "time_sampling_beta_beta", 1.0),
            getattr(c, "time_sampling_scale", 0.999),
            getattr(c, "time_sampling_offset", 0.001),
            generator,
        )
        return (1.0 - t).to(self.device)

    def sample_noise(self, batch: int, generator: torch.Generator | None = None) -> torch.Tensor:
        return torch.randn((batch, self.action_horizon, self.action_dim), generator=generator).to(self.device)

    @torch.no_grad()
    def act(self, observations: list[Observation], generator: torch.Generator | None = None) -> np.ndarray:
        """Observations -> (B, H, action_dim) numpy chunks with the base prefix."""
        inp = self.prepare(observations)
        noise = self.sample_noise(inp.batch_size, generator)
        return self.sample_actions(self.embed_prefix(inp), inp, noise).cpu().numpy()


def load_lerobot_policy(
    path: str | os.PathLike, device: str | torch.device | None = None, adapter: LeRobotAdapterConfig | None = None
) -> LeRobotPolicy:
    """Load a LeRobot PI0 / PI05 / SmolVLA pretrained folder (``PATH`` or ``lerobot:PATH``) as a mapvla policy."""
    return LeRobotPolicy.from_pretrained(path, device, adapter)
