"""LeRobot's PI0, PI05 and SmolVLA as mapvla policies (LeRobot's one-folder-per-policy layout).

Needs ``lerobot==0.7.1`` (Python >= 3.12: ``pip install 'mapvla[lerobot]'`` or ``scripts/bootstrap_lerobot.sh``).
This package imports without it; loading a checkpoint imports LeRobot.
"""

from mapvla.policies.lerobot.configuration import (
    LIBERO_CAMERA_MAP,
    SUPPORTED_TYPES,
    LeRobotAdapterConfig,
    LeRobotCheckpointError,
    is_lerobot_folder,
    read_lerobot_config,
)


def __getattr__(name):
    # the modeling module imports torch-heavy LeRobot pieces lazily; keep `import mapvla.policies.lerobot` cheap
    if name in ("LeRobotPolicy", "load_lerobot_policy"):
        from mapvla.policies.lerobot import modeling

        return getattr(modeling, name)
    raise AttributeError(name)


__all__ = [
    "LIBERO_CAMERA_MAP",
    "SUPPORTED_TYPES",
    "LeRobotAdapterConfig",
    "LeRobotCheckpointError",
    "LeRobotPolicy",
    "is_lerobot_folder",
    "load_lerobot_policy",
    "read_lerobot_config",
]
