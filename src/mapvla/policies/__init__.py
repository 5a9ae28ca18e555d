"""Policies behind the :class:`~mapvla.policies.base.VLAPolicy` interface."""

from __future__ import annotations

from mapvla.policies.base import PolicyInput, PrefixEmbedding, VLAPolicy


def load_policy(path, device=None) -> VLAPolicy:
    """Load a policy checkpoint of any registered kind (dispatch on ``config.json``'s ``policy`` field)."""
    import torch

    from mapvla.policies.checkpoint import CheckpointError, read_checkpoint_meta

    meta = read_checkpoint_meta(path)
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    name = meta["policy"]
    if name == "pi0tiny":
        from mapvla.policies.pi0tiny import Pi0TinyPolicy

        return Pi0TinyPolicy.from_pretrained(path, device=device)
    raise CheckpointError(f"{path}: unknown policy {name!r} (known: pi0tiny)")


__all__ = ["PolicyInput", "PrefixEmbedding", "VLAPolicy", "load_policy"]
