"""All training frames of a dataset in memory, with action chunks: what base training and prompt tuning sample.

Images are kept as uint8 at the policy's input size (transformed once by the policy's own resize, which the
caller passes in: the data layer has no image processing of its own), so 400 demos of ~300 frames with two
64x64 cameras take about 3 GB.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from mapvla.data.episode import Episode
from mapvla.shared.schema import CAMERAS

#: ``(T, H, W, 3)`` uint8 -> ``(T, h, w, 3)`` uint8: the image transform of the policy that will see the frames.
Resize = Callable[[np.ndarray], np.ndarray]


@dataclass
class FrameSet:
    images: dict[str, np.ndarray]  # camera -> (N, h, w, 3) uint8, as the policy's resize made them
    states: np.ndarray  # (N, D) float32 (D = 8 in mapvla's own data)
    actions: np.ndarray  # (N, A) float32 (A = 7)
    episode: np.ndarray  # (N,) int64, position of the frame's episode in ``episode_ids``
    frame: np.ndarray  # (N,) int64, index of the frame within its episode
    task: np.ndarray  # (N,) int64 index into ``instructions``
    instructions: list[str]
    episode_ids: list[int] = field(default_factory=list)  # dataset episode index of each episode
    episode_tasks: list[int] = field(default_factory=list)  # benchmark task id of each episode
    stages: np.ndarray | None = None  # (N,) expert stage annotations, when known

    def __post_init__(self) -> None:
        n = len(self.states)
        for name, arr in [
            ("actions", self.actions),
            ("episode", self.episode),
            ("frame", self.frame),
            ("task", self.task),
        ]:
            if len(arr) != n:
                raise ValueError(f"FrameSet: {name} has {len(arr)} rows, states has {n}")
        for cam, img in self.images.items():
            if len(img) != n:
                raise ValueError(f"FrameSet: images[{cam}] has {len(img)} rows, states has {n}")
        # exclusive end of each frame's episode (frames of an episode are contiguous and in order)
        self.ep_end = np.empty(n, dtype=np.int64)
        if n:
            change = np.flatnonzero(np.diff(self.episode)) + 1
            bounds = np.concatenate([[0], change, [n]])
            for s, e in zip(bounds[:-1], bounds[1:], strict=True):
                self.ep_end[s:e] = e

    def __len__(self) -> int:
        return len(self.states)

    @property
    def image_size(self) -> int:
        return next(iter(self.images.values())).shape[1]

    def chunk(self, idx: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
        """Action chunks ``actions[n : n + H]`` (B, H, A) within each frame's episode, padded by repeating the
        episode's last action, and the mask (B, H) of real actions."""
        idx = np.asarray(idx, dtype=np.int64)
        offs = idx[:, None] + np.arange(horizon)[None, :]
        last = self.ep_end[idx][:, None] - 1
        mask = offs <= last
        return self.actions[np.minimum(offs, last)], mask

    def batch(self, idx: np.ndarray, horizon: int) -> dict:
        acts, mask = self.chunk(idx, horizon)
        return {
            "images": {c: self.images[c][idx] for c in self.images},
            "states": self.states[idx],
            "instructions": [self.instructions[t] for t in self.task[idx]],
            "actions": torch.from_numpy(acts),
            "action_mask": torch.from_numpy(mask),
        }

    @classmethod
    def from_episodes(
        cls,
        episodes: Sequence[Episode],
        cameras: Sequence[str] = CAMERAS,
        *,
        resize: Resize | None = None,
    ) -> FrameSet:
        """The frames of episodes loaded with images; each camera's frames go through ``resize`` (the image
        transform of the policy that will see them, ``policy.frame_transform()``; ``None``: as stored)."""
        if not episodes:
            raise ValueError("FrameSet.from_episodes: no episodes")
        if isinstance(cameras, (str, int)) or not all(isinstance(c, str) for c in cameras):
            # the data layer has no image size of its own: the policy's transform decides what the frames become
            raise ValueError(
                f"FrameSet.from_episodes: cameras must be a sequence of camera names, got {cameras!r} "
                "(to resize, pass resize=policy.frame_transform())"
            )
        instructions: list[str] = []
        cols: dict[str, list] = {k: [] for k in ("s", "a", "e", "f", "t", "k")}
        imgs: dict[str, list] = {c: [] for c in cameras}
        have_stages = all(ep.stages is not None for ep in episodes)
        for pos, ep in enumerate(episodes):
            ep.validate(f"episode {ep.episode_index}")
            if ep.images is None:
                raise ValueError(f"episode {ep.episode_index} was loaded without images")
            if ep.instruction not in instructions:
                instructions.append(ep.instruction)
            t = len(ep)
            cols["s"].append(ep.states.astype(np.float32))
            cols["a"].append(ep.actions.astype(np.float32))
            cols["e"].append(np.full(t, pos, dtype=np.int64))
            cols["f"].append(np.arange(t, dtype=np.int64))
            cols["t"].append(np.full(t, instructions.index(ep.instruction), dtype=np.int64))
            if have_stages:
                cols["k"].append(ep.stages.astype(np.int64))
            for c in cameras:
                if c not in ep.images:
                    raise ValueError(f"episode {ep.episode_index} has no {c!r} images (has {sorted(ep.images)})")
                imgs[c].append(ep.images[c] if resize is None else resize(ep.images[c]))
        return cls(
            images={c: np.concatenate(v) for c, v in imgs.items()},
            states=np.concatenate(cols["s"]),
            actions=np.concatenate(cols["a"]),
            episode=np.concatenate(cols["e"]),
            frame=np.concatenate(cols["f"]),
            task=np.concatenate(cols["t"]),
            instructions=instructions,
            episode_ids=[ep.episode_index for ep in episodes],
            episode_tasks=[-1 if ep.task_id is None else int(ep.task_id) for ep in episodes],
            stages=np.concatenate(cols["k"]) if have_stages else None,
        )


def random_shift(images: torch.Tensor, pad: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """Random-shift augmentation (replicate-pad by ``pad`` pixels, random crop back), per sample."""
    if pad <= 0:
        return images
    b, c, h, w = images.shape
    padded = torch.nn.functional.pad(images, (pad, pad, pad, pad), mode="replicate")
    dx = torch.randint(0, 2 * pad + 1, (b,), generator=generator)
    dy = torch.randint(0, 2 * pad + 1, (b,), generator=generator)
    out = torch.empty_like(images)
    for i in range(b):
        out[i] = padded[i, :, dy[i] : dy[i] + h, dx[i] : dx[i] + w]
    return out
