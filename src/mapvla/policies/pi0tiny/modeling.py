"""A pi0-style flow-matching VLA, small enough to train on two CPU cores.

Structure (pi0's, scaled down):

- **Prefix**: image tokens from a conv stem (one shared stem, a learned embedding per camera and per patch
  position) and language tokens (hashed word tokenizer). ``embed_prefix`` returns these ``m x d``
  embeddings: the base prompt MAP-VLA adds its soft prompts to.
- **Joint transformer with two weight sets**: every layer has prefix weights and action-expert weights;
  prefix tokens attend bidirectionally among themselves only; suffix tokens (one state token, then ``H``
  noisy action tokens carrying the flow time) attend to all prefix tokens and, block-causally, to the
  suffix: the state token sees itself, the action tokens see the state and each other. Because the prefix
  never attends to the suffix, its keys/values are computed once per observation and reused by every
  denoising step (pi0's KV cache).
- **Flow matching**: ``A_tau = tau A + (1 - tau) eps``, target ``u = eps - A``, ``1 - tau ~ Beta(1.5, 1)``;
  sampling integrates ``dA/dtau = -u`` with Euler steps from noise (``tau = 0``) to ``tau = 1``.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from mapvla.policies.base import PolicyInput, PrefixEmbedding, make_fingerprint, stack_observations, tensor_hash
from mapvla.policies.pi0tiny.configuration import Pi0TinyConfig
from mapvla.policies.pi0tiny.processing import HashTokenizer, Normalizer, frame_resize, images_to_tensor
from mapvla.shared.schema import Observation


class ConvStem(nn.Module):
    """Stride-2 conv layers, GroupNorm and GELU: (B, 3, S, S) -> (B, (S / 2^n)^2, width)."""

    def __init__(self, channels: tuple[int, ...], width: int):
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for i, c in enumerate(channels):
            k = 5 if i == 0 else 3
            layers += [nn.Conv2d(c_in, c, k, stride=2, padding=k // 2), nn.GroupNorm(min(8, c), c), nn.GELU()]
            c_in = c
        self.net = nn.Sequential(*layers)
        self.proj = nn.Linear(c_in, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(self.net(x).flatten(2).transpose(1, 2))


class Mlp(nn.Module):
    def __init__(self, width: int, ratio: float, dropout: float):
        super().__init__()
        hidden = int(width * ratio)
        self.fc1, self.fc2 = nn.Linear(width, hidden), nn.Linear(hidden, width)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop(self.fc2(F.gelu(self.fc1(x))))


class Stream(nn.Module):
    """One stream's weights in a layer: pre-norm, qkv, output projection, MLP."""

    def __init__(self, width: int, attn_dim: int, mlp_ratio: float, dropout: float):
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(width), nn.LayerNorm(width)
        self.qkv = nn.Linear(width, 3 * attn_dim)
        self.out = nn.Linear(attn_dim, width)
        self.mlp = Mlp(width, mlp_ratio, dropout)


class JointLayer(nn.Module):
    """A transformer layer with prefix weights and action-expert weights over one joint attention."""

    def __init__(self, cfg: Pi0TinyConfig):
        super().__init__()
        self.heads = cfg.heads
        self.prefix = Stream(cfg.width, cfg.width, cfg.mlp_ratio, cfg.dropout)
        self.suffix = Stream(cfg.expert_width, cfg.width, cfg.mlp_ratio, cfg.dropout)

    def _split(self, x: torch.Tensor) -> torch.Tensor:  # (B, N, A) -> (B, heads, N, A / heads)
        b, n, a = x.shape
        return x.view(b, n, self.heads, a // self.heads).transpose(1, 2)

    def _merge(self, x: torch.Tensor) -> torch.Tensor:
        b, h, n, d = x.shape
        return x.transpose(1, 2).reshape(b, n, h * d)

    def forward_prefix(self, x: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, tuple]:
        """Prefix tokens attend to valid prefix tokens only. Returns new x and this layer's (k, v)."""
        s = self.prefix
        q, k, v = (self._split(t) for t in s.qkv(s.norm1(x)).chunk(3, dim=-1))
        attn_mask = mask[:, None, None, :]  # (B, 1, 1, m): attend to valid keys
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)
        x = x + s.out(self._merge(y))
        x = x + s.mlp(s.norm2(x))
        return x, (k, v)

    def forward_suffix(self, x: torch.Tensor, kv: tuple, attn_mask: torch.Tensor) -> torch.Tensor:
        """Suffix tokens attend to the cached prefix keys/values and to the suffix (``attn_mask`` (B,1,S,m+S))."""
        s = self.suffix
        q, k, v = (self._split(t) for t in s.qkv(s.norm1(x)).chunk(3, dim=-1))
        k_all = torch.cat([kv[0], k], dim=2)
        v_all = torch.cat([kv[1], v], dim=2)
        y = F.scaled_dot_product_attention(q, k_all, v_all, attn_mask=attn_mask)
        x = x + s.out(self._merge(y))
        x = x + s.mlp(s.norm2(x))
        return x


def sinusoidal_embedding(t: torch.Tensor, dim: int, min_period: float = 4e-3, max_period: float = 4.0) -> torch.Tensor:
    """pi0's sine-cosine embedding of a scalar time per sample: (B,) -> (B, dim)."""
    half = dim // 2
    frac = torch.linspace(0.0, 1.0, half, device=t.device, dtype=torch.float32)
    period = min_period * (max_period / min_period) ** frac
    ang = t.float()[:, None] * (2 * math.pi / period)[None, :]
    return torch.cat([torch.sin(ang), torch.cos(ang)], dim=-1)


def suffix_attention_mask(horizon: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """(S, S) boolean mask of the suffix over itself: the state token (0) sees itself; actions see state + actions."""
    s = horizon + 1
    m = torch.zeros(s, s, dtype=torch.bool, device=device)
    m[0, 0] = True
    m[1:, :] = True
    return m


def _masked_mean(err: torch.Tensor, action_mask: torch.Tensor | None, k: int, b: int) -> torch.Tensor:
    """Per-sample (K, B) mean of ``err`` (K * B, H) over the real (not padded) actions of ``action_mask`` (B, H)."""
    if action_mask is None:
        return err.mean(-1).view(k, b)
    m = action_mask.to(err.dtype).repeat(k, 1)
    return ((err * m).sum(-1) / m.sum(-1).clamp_min(1.0)).view(k, b)


class Pi0TinyPolicy(nn.Module):
    """The built-in policy. Implements :class:`mapvla.policies.base.VLAPolicy`."""

    name = "pi0tiny"

    def __init__(
        self,
        config: Pi0TinyConfig = Pi0TinyConfig(),
        state_norm: Normalizer | None = None,
        action_norm: Normalizer | None = None,
    ):
        super().__init__()
        cfg = self.config = config
        self.tokenizer = HashTokenizer(cfg.vocab_size, cfg.max_lang_tokens)
        self.state_norm = state_norm or Normalizer(
            np.zeros(cfg.state_dim, np.float32), np.ones(cfg.state_dim, np.float32)
        )
        self.action_norm = action_norm or Normalizer(
            np.zeros(cfg.action_dim, np.float32), np.ones(cfg.action_dim, np.float32)
        )
        d, e = cfg.width, cfg.expert_width
        self.stem = ConvStem(cfg.conv_channels, d)
        self.image_pos = nn.Parameter(torch.randn(cfg.tokens_per_camera, d) * 0.02)
        self.camera_emb = nn.Parameter(torch.randn(len(cfg.cameras), d) * 0.02)
        self.lang_emb = nn.Embedding(cfg.vocab_size, d)
        nn.init.normal_(self.lang_emb.weight, std=0.02)
        self.lang_pos = nn.Parameter(torch.randn(cfg.max_lang_tokens, d) * 0.02)
        self.layers = nn.ModuleList(JointLayer(cfg) for _ in range(cfg.depth))
        self.state_proj = nn.Linear(cfg.state_dim, e)
        self.action_in = nn.Linear(cfg.action_dim, e)
        self.action_time_mlp = nn.Sequential(nn.Linear(2 * e, e), nn.SiLU(), nn.Linear(e, e))
        self.action_pos = nn.Parameter(torch.randn(cfg.action_horizon, e) * 0.02)
        self.suffix_norm = nn.LayerNorm(e)
        self.action_out = nn.Linear(e, cfg.action_dim)
        self.register_buffer("_suffix_mask", suffix_attention_mask(cfg.action_horizon), persistent=False)

    # ------------------------------------------------------------------ interface properties
    @property
    def prefix_shape(self) -> tuple[int, int]:
        return (self.config.prefix_len, self.config.width)

    @property
    def action_horizon(self) -> int:
        return self.config.action_horizon

    @property
    def action_dim(self) -> int:
        return self.config.action_dim

    @property
    def device(self) -> torch.device:
        return self.image_pos.device

    def fingerprint(self) -> dict:
        return make_fingerprint(self.name, self.prefix_shape, self.config, tensor_hash(self.state_dict()))

    def frame_transform(self):
        """Stored frames are area-resized to the input size once, as :meth:`prepare_arrays` would online."""
        return frame_resize(self.config.image_size)

    # ------------------------------------------------------------------ inputs
    def prepare(self, observations: list[Observation]) -> PolicyInput:
        """Batch a list of observations (each with images) into the policy's input."""
        return self.prepare_arrays(*stack_observations(observations, self.config.cameras))

    def prepare_arrays(
        self,
        images: dict[str, np.ndarray | torch.Tensor],
        states: np.ndarray | torch.Tensor,
        instructions: list[str],
    ) -> PolicyInput:
        dev = self.device
        tokens, mask = self.tokenizer(instructions)
        st = torch.as_tensor(states, dtype=torch.float32, device=dev)
        if st.dim() != 2 or st.shape[1] != self.config.state_dim:
            raise ValueError(f"states must be (B, {self.config.state_dim}), got {tuple(st.shape)}")
        return PolicyInput(
            images={c: images_to_tensor(images[c], self.config.image_size, dev) for c in self.config.cameras},
            lang_tokens=tokens.to(dev),
            lang_mask=mask.to(dev),
            state=self.state_norm.normalize(st),
        )

    # ------------------------------------------------------------------ the three calls
    def embed_prefix(self, inp: PolicyInput) -> PrefixEmbedding:
        parts = []
        for c, cam in enumerate(self.config.cameras):
            parts.append(self.stem(inp.images[cam]) + self.image_pos + self.camera_emb[c])
        parts.append(self.lang_emb(inp.lang_tokens) + self.lang_pos)
        tokens = torch.cat(parts, dim=1)
        b = tokens.shape[0]
        n_img = len(self.config.cameras) * self.config.tokens_per_camera
        mask = torch.cat([torch.ones(b, n_img, dtype=torch.bool, device=tokens.device), inp.lang_mask], dim=1)
        return PrefixEmbedding(tokens, mask)

    def prefix_cache(self, prefix: PrefixEmbedding) -> list[tuple]:
        """Run the prefix stream through every layer; return the per-layer (k, v) the suffix attends to."""
        x, cache = prefix.tokens, []
        for layer in self.layers:
            x, kv = layer.forward_prefix(x, prefix.mask)
            cache.append(kv)
        return cache

    def denoise(
        self,
        cache: list[tuple],
        prefix_mask: torch.Tensor,
        state: torch.Tensor,
        x_tau: torch.Tensor,
        tau: torch.Tensor,
    ) -> torch.Tensor:
        """Predict the flow field ``u`` for noisy normalised actions ``x_tau`` (B, H, A) at time ``tau`` (B,)."""
        x = self.suffix_hidden(cache, prefix_mask, state, x_tau, tau)
        return self.action_out(self.suffix_norm(x[:, 1:]))

    def suffix_hidden(
        self,
        cache: list[tuple],
        prefix_mask: torch.Tensor,
        state: torch.Tensor,
        x_tau: torch.Tensor,
        tau: torch.Tensor,
    ) -> torch.Tensor:
        """The action expert's last hidden states (B, 1 + H, expert_width): the state token, then the actions."""
        b, h, _ = x_tau.shape
        e = self.config.expert_width
        state_tok = self.state_proj(state)[:, None, :]
        act = self.action_in(x_tau)
        temb = sinusoidal_embedding(tau, e)[:, None, :].expand(b, h, e)
        act = self.action_time_mlp(torch.cat([act, temb], dim=-1)) + self.action_pos
        x = torch.cat([state_tok, act], dim=1)
        s = h + 1
        attn = torch.cat([prefix_mask[:, None, :].expand(b, s, -1), self._suffix_mask[None].expand(b, s, s)], dim=-1)[
            :, None
        ]
        for layer, kv in zip(self.layers, cache, strict=True):
            x = layer.forward_suffix(x, kv, attn)
        return x

    def flow_matching_loss(
        self,
        prefix: PrefixEmbedding,
        inp: PolicyInput,
        actions: torch.Tensor,
        noise: torch.Tensor,
        time: torch.Tensor,
        action_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Per-sample loss (B,): mean over valid (H, A) of ``||f(A_tau, o) - (eps - A)||^2``.

        ``actions`` (B, H, A) in raw units; ``noise`` (B, H, A) in normalised units; ``time`` is tau (B,);
        ``action_mask`` (B, H) marks real (not padded) actions.
        """
        if noise.shape != actions.shape:
            raise ValueError(f"noise shape {tuple(noise.shape)} != actions shape {tuple(actions.shape)}")
        return self.flow_matching_loss_multi(prefix, inp, actions, noise[None], time[None], action_mask)[0]

    def flow_matching_loss_multi(
        self,
        prefix: PrefixEmbedding,
        inp: PolicyInput,
        actions: torch.Tensor,
        noise: torch.Tensor,
        time: torch.Tensor,
        action_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The loss for ``K`` (noise, time) draws per observation at the cost of one prefix pass.

        ``noise`` (K, B, H, A), ``time`` (K, B); returns (K, B). Equal to K calls of :meth:`flow_matching_loss`
        (the prefix keys/values do not depend on the suffix), used by training to get more flow-matching
        signal per vision-encoder and prefix-transformer pass.
        """
        k, b = time.shape
        cache = self._repeated_cache(prefix, k)
        a = self.action_norm.normalize(actions).repeat(k, 1, 1)
        eps = noise.reshape(k * b, *noise.shape[2:])
        tau = time.reshape(k * b)
        t = tau.view(-1, 1, 1).to(a.dtype)
        x_tau = t * a + (1.0 - t) * eps
        pred = self.denoise(cache, prefix.mask.repeat(k, 1), inp.state.repeat(k, 1), x_tau, tau)
        return _masked_mean((pred - (eps - a)).pow(2).mean(-1), action_mask, k, b)

    @torch.no_grad()
    def sample_actions(
        self, prefix: PrefixEmbedding, inp: PolicyInput, noise: torch.Tensor, num_steps: int | None = None
    ) -> torch.Tensor:
        """Euler-integrate from ``noise`` (B, H, A) at tau = 0 to tau = 1; returns raw-unit actions."""
        cache = self.prefix_cache(prefix)
        return self.action_norm.unnormalize(self._euler(cache, prefix.mask, inp.state, noise, num_steps))

    def _euler(self, cache, prefix_mask, state, noise, num_steps: int | None) -> torch.Tensor:
        """The sampler's integration in normalised units (differentiable; ``sample_actions`` runs it without
        gradients)."""
        n = num_steps or self.config.num_inference_steps
        x = noise.clone()
        dt = 1.0 / n
        for i in range(n):
            tau = torch.full((x.shape[0],), i * dt, device=x.device)
            x = x - dt * self.denoise(cache, prefix_mask, state, x, tau)
        return x

    def sampled_chunk_loss_multi(
        self,
        prefix: PrefixEmbedding,
        inp: PolicyInput,
        actions: torch.Tensor,
        noise: torch.Tensor,
        action_mask: torch.Tensor | None = None,
        num_steps: int | None = None,
    ) -> torch.Tensor:
        """(K, B): mean over valid (H, A) of the squared error, in normalised units, between the chunk the
        sampler returns from each of ``K`` draws ``noise`` (K, B, H, A) and ``actions`` (B, H, A, raw units).

        The sampler's own Euler steps, kept differentiable, so a prompt can be tuned for the chunk it makes
        (prompt tuning's ``objective="chunk"``); at zero noise this is the deterministic sampler's error."""
        k, b = noise.shape[:2]
        cache = self._repeated_cache(prefix, k)
        x = self._euler(
            cache, prefix.mask.repeat(k, 1), inp.state.repeat(k, 1), noise.reshape(k * b, *noise.shape[2:]), num_steps
        )
        a = self.action_norm.normalize(actions).repeat(k, 1, 1)
        return _masked_mean((x - a).pow(2).mean(-1), action_mask, k, b)

    def _repeated_cache(self, prefix: PrefixEmbedding, k: int) -> list[tuple]:
        """The prefix's keys/values once, repeated for ``k`` draws (draw-major, as the losses reshape them)."""
        return [(kk.repeat(k, 1, 1, 1), vv.repeat(k, 1, 1, 1)) for kk, vv in self.prefix_cache(prefix)]

    # ------------------------------------------------------------------ helpers
    def sample_time(self, batch: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """tau with 1 - tau ~ Beta(1.5, 1) * 0.999 + 0.001 (pi0's time distribution)."""
        a, b = self.config.time_beta_alpha, self.config.time_beta_beta
        # Beta via two Gammas so that a torch.Generator makes it reproducible
        ga = torch._standard_gamma(torch.full((batch,), a), generator=generator)
        gb = torch._standard_gamma(torch.full((batch,), b), generator=generator)
        t = ga / (ga + gb) * 0.999 + 0.001
        return (1.0 - t).to(self.device)

    def sample_noise(self, batch: int, generator: torch.Generator | None = None) -> torch.Tensor:
        shape = (batch, self.config.action_horizon, self.config.action_dim)
        return torch.randn(shape, generator=generator).to(self.device)

    @torch.no_grad()
    def act(self, observations: list[Observation], generator: torch.Generator | None = None) -> np.ndarray:
        """Convenience: observations -> (B, H, A) numpy action chunks with the base prefix."""
        inp = self.prepare(observations)
        noise = self.sample_noise(inp.batch_size, generator)
        return self.sample_actions(self.embed_prefix(inp), inp, noise).cpu().numpy()

    # ------------------------------------------------------------------ checkpoints
    def save_pretrained(self, path, training: dict | None = None):
        from dataclasses import asdict

        from mapvla.policies.checkpoint import save_checkpoint

        norm = {
            "state": {"mean": self.state_norm.mean.tolist(), "std": self.state_norm.std.tolist()},
            "action": {"mean": self.action_norm.mean.tolist(), "std": self.action_norm.std.tolist()},
        }
        return save_checkpoint(path, self.name, asdict(self.config), self.state_dict(), norm, training)

    @classmethod
    def from_pretrained(cls, path, device: str | torch.device = "cpu") -> Pi0TinyPolicy:
        from mapvla.policies.checkpoint import (
            CheckpointError,
            check_state_dict,
            read_checkpoint_meta,
            read_checkpoint_weights,
        )

        meta = read_checkpoint_meta(path)
        if meta["policy"] != cls.name:
            raise CheckpointError(f"{path}: checkpoint is for policy {meta['policy']!r}, not {cls.name!r}")
        try:
            config = Pi0TinyConfig.from_dict(meta["config"], where=f"{path}/config.json field 'config'")
        except ValueError as e:
            raise CheckpointError(str(e)) from e
        norms = {}
        for which, dim in (("state", config.state_dim), ("action", config.action_dim)):
            n = meta["normalization"][which]
            mean, std = np.asarray(n["mean"], np.float32), np.asarray(n["std"], np.float32)
            if mean.shape != (dim,) or std.shape != (dim,):
                raise CheckpointError(
                    f"{path}/config.json: 'normalization.{which}' must have {dim} values, got {mean.shape}/{std.shape}"
                )
            norms[which] = Normalizer(mean, std)
        policy = cls(config, norms["state"], norms["action"])
        weights = read_checkpoint_weights(path)
        check_state_dict(policy.state_dict(), weights, str(path))
        policy.load_state_dict(weights)
        policy.training_info = meta.get("training", {})
        return policy.to(device).eval()
