"""Which dataset feature plays which role in an :class:`~mapvla.data.episode.Episode`."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, replace

from mapvla.data.lerobot.errors import DatasetError
from mapvla.shared.schema import CAMERAS

__all__ = ["KeyMap", "MAPVLA_KEYS", "LIBERO_LEROBOT_KEYS", "KEY_CANDIDATES", "detect_keys", "is_visual"]


@dataclass(frozen=True)
class KeyMap:
    """Which dataset feature plays which role in an :class:`Episode` (``None``: the dataset has none).

    ``cameras`` pairs each mapvla camera name with the dataset feature read as it; ``ignored`` names camera
    features of the dataset that are deliberately not read (the reader refuses a camera feature that is in
    neither, rather than dropping it unseen).
    """

    state: str = "observation.state"
    action: str = "action"
    cameras: tuple[tuple[str, str], ...] = (
        ("agentview", "observation.images.agentview"),
        ("wrist", "observation.images.wrist"),
    )
    eef_pos: str | None = "observation.eef_pos"
    eef_quat: str | None = "observation.eef_quat"
    gripper_qpos: str | None = "observation.gripper_qpos"
    stage: str | None = "annotation.stage"
    ignored: tuple[str, ...] = ()

    @property
    def camera_keys(self) -> dict[str, str]:
        return dict(self.cameras)

    def to_json(self) -> dict:
        d = asdict(self)
        d["cameras"] = dict(self.cameras)
        return d

    @classmethod
    def from_json(cls, d: dict) -> KeyMap:
        d = dict(d)
        d["cameras"] = tuple(dict(d.get("cameras", {})).items())
        d["ignored"] = tuple(d.get("ignored", ()))
        return cls(**d)

    def with_cameras(self, cameras: Mapping[str, str | None], where: str = "dataset") -> KeyMap:
        """This key map with its cameras replaced: ``cameras`` maps each dataset camera feature to the mapvla
        camera name it is read as, or to ``None`` to leave it out."""
        if not isinstance(cameras, Mapping):
            raise DatasetError(f"{where}: cameras must map dataset feature -> mapvla name or None, got {cameras!r}")
        pairs = tuple((name, key) for key, name in cameras.items() if name is not None)
        names = [n for n, _ in pairs]
        bad = [n for n in names if not isinstance(n, str) or not n]
        if bad:
            raise DatasetError(f"{where}: camera names must be non-empty strings, got {bad[0]!r}")
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise DatasetError(f"{where}: camera name(s) {twice} given to more than one feature in {dict(cameras)}")
        return replace(self, cameras=pairs, ignored=tuple(k for k, n in cameras.items() if n is None))


#: mapvla's own keys (what :class:`DatasetWriter` writes by default).
MAPVLA_KEYS = KeyMap()
#: LIBERO as published in LeRobot format (e.g. the v3.0 LIBERO sets): 256x256 ``image`` and ``wrist_image``.
LIBERO_LEROBOT_KEYS = KeyMap(
    cameras=(("agentview", "observation.images.image"), ("wrist", "observation.images.wrist_image")),
    eef_pos=None,
    eef_quat=None,
    gripper_qpos=None,
    stage=None,
)

#: Candidate dataset keys per role, tried in order when no key map is given.
KEY_CANDIDATES: dict[str, tuple[str, ...]] = {
    "state": ("observation.state", "state", "observation.states.state"),
    "action": ("action", "actions"),
    "agentview": ("observation.images.agentview", "observation.images.image", "observation.image", "image"),
    "wrist": ("observation.images.wrist", "observation.images.wrist_image", "wrist_image"),
    "eef_pos": ("observation.eef_pos",),
    "eef_quat": ("observation.eef_quat",),
    "gripper_qpos": ("observation.gripper_qpos", "observation.states.gripper_state"),
    "stage": ("annotation.stage",),
}


def is_visual(ft: dict) -> bool:
    """Whether a feature of ``info.json`` holds images (a video or PNG column)."""
    return ft.get("dtype") in ("video", "image")


def detect_keys(features: dict[str, dict], where: str = "dataset") -> KeyMap:
    """Match a dataset's features onto mapvla's roles (see :data:`KEY_CANDIDATES`)."""

    def pick(role: str, visual: bool | None = None) -> str | None:
        for k in KEY_CANDIDATES[role]:
            if k in features and (visual is None or is_visual(features[k]) == visual):
                return k
        return None

    state, action = pick("state", False), pick("action", False)
    if state is None or action is None:
        missing = "state" if state is None else "action"
        raise DatasetError(
            f"{where}: no {missing} feature; tried {list(KEY_CANDIDATES[missing])}, the dataset has "
            f"{sorted(features)}. Pass keys=KeyMap(...) to name it."
        )
    cams = tuple((c, k) for c in CAMERAS if (k := pick(c, True)) is not None)
    return KeyMap(
        state=state,
        action=action,
        cameras=cams,
        eef_pos=pick("eef_pos", False),
        eef_quat=pick("eef_quat", False),
        gripper_qpos=pick("gripper_qpos", False),
        stage=pick("stage", False),
    )
