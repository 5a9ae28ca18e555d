"""Registry of scripted experts by (suite, task id)."""

from __future__ import annotations

from mapvla.envs.libero.experts.base import ScriptedExpert

_EXPERTS: dict[tuple[str, int], type[ScriptedExpert]] = {}


def register(cls: type[ScriptedExpert]) -> type[ScriptedExpert]:
    key = (cls.suite, cls.task_id)
    if key in _EXPERTS:
        raise ValueError(f"two experts registered for {key}: {_EXPERTS[key].__name__} and {cls.__name__}")
    _EXPERTS[key] = cls
    return cls


def _load_all() -> None:
    from mapvla.envs.libero.experts import articulated, pick_place  # noqa: F401


def get_expert(suite: str, task_id: int) -> ScriptedExpert:
    _load_all()
    try:
        return _EXPERTS[(suite, task_id)]()
    except KeyError:
        have = sorted(_EXPERTS)
        raise KeyError(f"no scripted expert for {suite} task {task_id}; experts exist for {have}") from None


def available_experts() -> list[tuple[str, int]]:
    _load_all()
    return sorted(_EXPERTS)
