"""Privileged-state scripted experts for LIBERO tasks."""

from mapvla.envs.libero.experts.base import ScriptedExpert, Stage
from mapvla.envs.libero.experts.registry import available_experts, get_expert

__all__ = ["ScriptedExpert", "Stage", "available_experts", "get_expert"]
