"""Policies behind the :class:`~mapvla.policies.base.VLAPolicy` interface."""

from __future__ import annotations

from mapvla.policies.base import PolicyInput, PrefixEmbedding, VLAPolicy


def resolve_device(name: str | None = "auto") -> str:
    """A torch device name for a user's ``--device``: ``auto`` (or ``None``) is cuda when torch sees one, else
    cpu; a cuda device torch does not see, or a name torch does not know, is refused in one line."""
    import torch

    from mapvla.shared.errors import InputError

    if name in (None, "auto"):
        return "cuda" if torch.cuda.is_available() else "cpu"
    try:
        dev = torch.device(name)
    except (RuntimeError, TypeError) as e:
        raise InputError(f"--device {name!r}: not a torch device (cpu, cuda, cuda:N, mps, auto)") from e
    if dev.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0 or (dev.index is not None and dev.index >= count):
            raise InputError(f"--device {name}: torch sees {count} CUDA device(s) on this machine")
    if dev.type == "mps" and not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
        raise InputError(f"--device {name}: MPS is not available on this machine")
    return str(dev)


def load_policy(path, device=None) -> VLAPolicy:
    """Load a policy checkpoint of any registered kind.

    - a mapvla checkpoint folder (``config.json`` with ``"format": "mapvla-policy"``): dispatch on its ``policy``
      field (``pi0tiny``);
    - a LeRobot pretrained folder of PI0, PI05 or SmolVLA, detected by its ``config.json`` (a LeRobot policy
      ``"type"``) beside ``model.safetensors``, or named explicitly as ``lerobot:PATH``: loaded with its own
      pre/post-processors by :mod:`mapvla.policies.lerobot` (needs ``lerobot==0.7.1``, Python >= 3.12).
    """
    import torch

    from mapvla.policies.checkpoint import CheckpointError, read_checkpoint_meta
    from mapvla.policies.lerobot.configuration import is_lerobot_folder, read_lerobot_config, strip_scheme

    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    if is_lerobot_folder(path):
        read_lerobot_config(strip_scheme(path)[0])  # a bad folder or an unsupported type fails before any import
        try:
            from mapvla.policies.lerobot.modeling import LeRobotPolicy
        except ModuleNotFoundError as e:
            raise CheckpointError(
                f"{path}: a LeRobot checkpoint needs lerobot==0.7.1 (Python >= 3.12; bash scripts/bootstrap_lerobot.sh "
                f"builds .venv-lerobot): {e}"
            ) from e
        return LeRobotPolicy.from_pretrained(path, device=device)
    meta = read_checkpoint_meta(path)
    name = meta["policy"]
    if name == "pi0tiny":
        from mapvla.policies.pi0tiny import Pi0TinyPolicy

        return Pi0TinyPolicy.from_pretrained(path, device=device)
    raise CheckpointError(f"{path}: unknown policy {name!r} (known: pi0tiny, and LeRobot pi0/pi05/smolvla folders)")


__all__ = ["PolicyInput", "PrefixEmbedding", "VLAPolicy", "load_policy", "resolve_device"]
