"""Registry of scripted experts by (suite, task id)."""

from __future__ import annotations

from mapvla.experts.expert import ScriptedExpert

_EXPERTS: dict[tuple[str, int], type[ScriptedExpert]] = {}


def register(cls: type[ScriptedExpert]) -> type[ScriptedExpert]:
    """Class decorator: make ``cls`` the expert of ``(cls.suite, cls.task_id)``."""
    key = (cls.suite, cls.task_id)
    if key in _EXPERTS:
        raise ValueError(f"two experts registered for {key}: {_EXPERTS[key].__name__} and {cls.__name__}")
    _EXPERTS[key] = cls
    return cls


def _load_all() -> None:
    import mapvla.experts.libero10  # noqa: F401  (registers its experts on import)


def get_expert(suite: str, task_id: int) -> ScriptedExpert:
    """A new expert for ``suite`` task ``task_id``; ``KeyError`` naming the experts that exist otherwise."""
    _load_all()
    try:
        return _EXPERTS[(suite, task_id)]()
    except KeyError:
        have = sorted(_EXPERTS)
        raise KeyError(f"no scripted expert for {suite} task {task_id}; experts exist for {have}") from None


def available_experts() -> list[tuple[str, int]]:
    """``(suite, task id)`` of every registered expert, sorted."""
    _load_all()
    return sorted(_EXPERTS)
