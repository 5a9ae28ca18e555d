"""Configuration of the built-in pi0-style policy."""

from __future__ import annotations

from dataclasses import dataclass, fields

from mapvla.shared.schema import ACTION_DIM, CAMERAS, STATE_DIM


@dataclass(frozen=True)
class Pi0TinyConfig:
    """pi0's structure at a size that trains on two CPU cores.

    Prefix: ``tokens_per_camera`` image tokens for each camera (a conv stem trained from scratch, patch grid
    ``image_size / 2**len(conv_channels)``) plus ``max_lang_tokens`` language tokens: ``m`` tokens of width
    ``width``. Suffix: one state token and ``action_horizon`` action tokens, in an action expert of its own
    weights (width ``expert_width``) that attends to the prefix layer by layer, as pi0 does.
    """

    image_size: int = 64
    cameras: tuple[str, ...] = CAMERAS
    conv_channels: tuple[int, ...] = (32, 64, 128, 128)
    vocab_size: int = 1024
    max_lang_tokens: int = 16
    width: int = 128
    expert_width: int = 128
    depth: int = 4
    heads: int = 4
    mlp_ratio: float = 4.0
    dropout: float = 0.0
    state_dim: int = STATE_DIM
    action_dim: int = ACTION_DIM
    action_horizon: int = 10
    num_inference_steps: int = 10
    time_beta_alpha: float = 1.5  # pi0: t ~ Beta(1.5, 1), scaled into [0.001, 1]
    time_beta_beta: float = 1.0

    def __post_init__(self) -> None:
        stride = 2 ** len(self.conv_channels)
        if self.image_size % stride:
            raise ValueError(f"image_size {self.image_size} must be divisible by {stride} (the conv stem's stride)")
        if self.width % self.heads:
            raise ValueError(f"width {self.width} must be divisible by heads {self.heads}")
        if self.action_horizon < 1 or self.num_inference_steps < 1:
            raise ValueError("action_horizon and num_inference_steps must be >= 1")

    @property
    def grid(self) -> int:
        return self.image_size // 2 ** len(self.conv_channels)

    @property
    def tokens_per_camera(self) -> int:
        return self.grid * self.grid

    @property
    def prefix_len(self) -> int:
        return len(self.cameras) * self.tokens_per_camera + self.max_lang_tokens

    @classmethod
    def from_dict(cls, data: dict, where: str = "config") -> Pi0TinyConfig:
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ValueError(f"{where}: unknown field(s) {unknown} for {cls.__name__}")
        kwargs = {}
        for k, v in data.items():
            kwargs[k] = tuple(v) if isinstance(v, list) else v
        try:
            return cls(**kwargs)
        except TypeError as e:
            raise ValueError(f"{where}: {e}") from e
