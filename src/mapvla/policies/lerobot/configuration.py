"""What the LeRobot adapters need to know beyond the checkpoint: how mapvla's observations map onto its input keys.

A LeRobot pretrained folder (``config.json`` with a policy ``"type"``, ``model.safetensors`` and the
``policy_preprocessor.json`` / ``policy_postprocessor.json`` pipelines) says which image keys and which state
vector its policy reads. mapvla's LIBERO observations carry two cameras (``agentview``, ``wrist``) and the 8-D
state. :class:`LeRobotAdapterConfig` maps one onto the other; the default is LeRobot's own LIBERO convention
(``LiberoEnvConfig``: ``agentview_image -> observation.images.image``, ``robot0_eye_in_hand_image ->
observation.images.image2``, the 8-D eef position + axis-angle + gripper state as ``observation.state``), which is
what LeRobot's LIBERO fine-tunes of pi0, pi0.5 and SmolVLA read. Images are passed as mapvla holds them: already
rotated by 180 degrees, which is the orientation LeRobot's LIBERO processor produces (and its LIBERO datasets
store), so no further flip is applied.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from mapvla.shared.errors import InputError

#: LeRobot policy types these adapters implement, with the LeRobot class that loads each.
SUPPORTED_TYPES: dict[str, str] = {
    "pi0": "lerobot.policies.pi0.modeling_pi0:PI0Policy",
    "pi05": "lerobot.policies.pi05.modeling_pi05:PI05Policy",
    "smolvla": "lerobot.policies.smolvla.modeling_smolvla:SmolVLAPolicy",
}

#: LeRobot's LIBERO camera keys for mapvla's cameras (``lerobot.envs.configs.LiberoEnvConfig``).
LIBERO_CAMERA_MAP: dict[str, str] = {
    "agentview": "observation.images.image",
    "wrist": "observation.images.image2",
}
LIBERO_STATE_KEY = "observation.state"

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
PREPROCESSOR_FILE = "policy_preprocessor.json"
POSTPROCESSOR_FILE = "policy_postprocessor.json"
#: ``lerobot:PATH`` names a LeRobot folder explicitly on the command line.
SCHEME = "lerobot:"


class LeRobotCheckpointError(InputError):
    """A LeRobot folder that is missing, of an unsupported policy type, or does not fit mapvla's observations."""


@dataclass(frozen=True)
class LeRobotAdapterConfig:
    """How observations reach a LeRobot policy.

    ``camera_map``: mapvla camera name -> the checkpoint's image key; every image key the checkpoint reads must
    be mapped (except LeRobot's own ``empty_camera_*`` placeholders), or loading fails naming the key.
    ``state_key``: the checkpoint's state key; its dimension must equal the state dimension (mapvla's 8).
    ``num_steps``: Euler steps for sampling (None: the checkpoint's own setting).
    ``tokenizer``: a local tokenizer folder replacing the one the checkpoint names (for offline use).
    ``fixed_language_length``: pad the language tokens to the tokenizer's ``max_length`` so the prefix has a
    fixed shape (SmolVLA pads to the longest prompt by default; padded tokens are masked, so this does not change
    what the model computes for the real tokens).
    """

    camera_map: dict[str, str] = field(default_factory=lambda: dict(LIBERO_CAMERA_MAP))
    state_key: str = LIBERO_STATE_KEY
    state_dim: int = 8
    num_steps: int | None = None
    tokenizer: str | None = None
    fixed_language_length: bool = True

    def __post_init__(self) -> None:
        if not self.camera_map:
            raise InputError("LeRobotAdapterConfig.camera_map is empty: map at least one camera to an image key")
        keys = list(self.camera_map.values())
        if len(set(keys)) != len(keys):
            raise InputError(f"LeRobotAdapterConfig.camera_map maps two cameras to one image key: {self.camera_map}")
        if self.num_steps is not None and self.num_steps < 1:
            raise InputError(f"LeRobotAdapterConfig.num_steps must be >= 1, got {self.num_steps}")
        if self.state_dim < 1:
            raise InputError(f"LeRobotAdapterConfig.state_dim must be >= 1, got {self.state_dim}")

    @classmethod
    def from_dict(cls, d: dict, where: str = "adapter config") -> LeRobotAdapterConfig:
        known = {f for f in cls.__dataclass_fields__}
        unknown = sorted(set(d) - known)
        if unknown:
            raise InputError(f"{where}: unknown field(s) {unknown}; known: {sorted(known)}")
        return cls(**d)


def strip_scheme(path: str | os.PathLike) -> tuple[Path, bool]:
    """``lerobot:PATH`` -> (PATH, True); any other path -> (path, False)."""
    s = os.fspath(path)
    if s.startswith(SCHEME):
        return Path(s[len(SCHEME) :]), True
    return Path(s), False


def read_lerobot_config(folder: str | os.PathLike) -> dict:
    """``config.json`` of a LeRobot pretrained folder, checked: a supported ``type`` and the weights file present."""
    folder = Path(folder)
    cfg_path = folder / CONFIG_FILE
    if not folder.is_dir():
        raise LeRobotCheckpointError(f"{folder}: not a LeRobot pretrained folder (no such directory)")
    if not cfg_path.is_file():
        raise LeRobotCheckpointError(f"{folder}: missing {CONFIG_FILE}")
    try:
        cfg = json.loads(cfg_path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise LeRobotCheckpointError(f"{cfg_path}: not valid JSON ({e})") from e
    if not isinstance(cfg, dict) or "type" not in cfg:
        raise LeRobotCheckpointError(f"{cfg_path}: no field 'type' (not a LeRobot policy config)")
    if cfg["type"] not in SUPPORTED_TYPES:
        raise LeRobotCheckpointError(
            f"{cfg_path}: field 'type' is {cfg['type']!r}; mapvla's LeRobot adapters support {sorted(SUPPORTED_TYPES)}"
        )
    if not (folder / WEIGHTS_FILE).is_file():
        raise LeRobotCheckpointError(f"{folder}: missing {WEIGHTS_FILE}")
    for name in (PREPROCESSOR_FILE, POSTPROCESSOR_FILE):
        if not (folder / name).is_file():
            raise LeRobotCheckpointError(
                f"{folder}: missing {name} (LeRobot >= 0.4 saves its pre/post-processors beside the policy; "
                "older folders need LeRobot's migrate_policy_normalization script)"
            )
    return cfg


def is_lerobot_folder(path: str | os.PathLike) -> bool:
    """True when ``path`` (or ``lerobot:path``) holds a ``config.json`` whose ``type`` is a LeRobot policy type."""
    folder, explicit = strip_scheme(path)
    if explicit:
        return True
    cfg_path = folder / CONFIG_FILE
    if not cfg_path.is_file() or not (folder / WEIGHTS_FILE).is_file():
        return False
    try:
        cfg = json.loads(cfg_path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, OSError, UnicodeDecodeError):
        return False
    # mapvla's own checkpoints say "format": "mapvla-policy"; LeRobot's carry a "type" field instead
    return isinstance(cfg, dict) and "type" in cfg and "format" not in cfg
