"""Privileged-state scripted experts: what produces the actions recorded as demonstrations.

This package sits above :mod:`mapvla.envs` (the simulators) and :mod:`mapvla.data` (the formats); neither
imports it. Its modules, bottom up:

- :mod:`~mapvla.experts.geometry`: rotation maths in one frame convention;
- :mod:`~mapvla.experts.scene`: reading robot, object and fixture poses and joints from the simulator;
- :mod:`~mapvla.experts.primitives`: motion primitives (P-controlled moves, the gripper, knob twists);
- :mod:`~mapvla.experts.grasps`: the open-gripper model, clearance from neighbours, grasp planners;
- :mod:`~mapvla.experts.stages`: reusable stage builders (grasp, place, carry, turn a knob);
- :mod:`~mapvla.experts.expert`: :class:`Stage` and :class:`ScriptedExpert`, which runs stages in order;
- :mod:`~mapvla.experts.registry`: (suite, task id) -> expert;
- :mod:`~mapvla.experts.libero10`: the ten libero_10 experts, one module per scene;
- :mod:`~mapvla.experts.record`: one expert episode with the recording collection needs (:func:`run_expert`);
- :mod:`~mapvla.experts.measure`: the experts' success over a suite's evaluation init states;
- :mod:`~mapvla.experts.collect`: demonstration datasets recorded from the experts.
"""

from mapvla.experts.expert import ScriptedExpert, Stage
from mapvla.experts.record import ActionNoise, ExpertEpisode, run_expert
from mapvla.experts.registry import available_experts, get_expert

__all__ = ["ActionNoise", "ExpertEpisode", "ScriptedExpert", "Stage", "available_experts", "get_expert", "run_expert"]
