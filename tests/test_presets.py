"""The presets point at what the repository ships: the demo's policy and memory exist, fit each other, and
hold the tasks the demo evaluates."""

from __future__ import annotations

from mapvla.experiments.pipeline import PRESETS
from mapvla.offline.library import MemoryLibrary
from mapvla.policies import load_policy


def test_demo_preset_uses_the_committed_ten_task_policy_and_its_memory():
    demo = PRESETS["demo"]
    policy = load_policy(demo.policy_checkpoint, device="cpu")
    # loading with the policy's fingerprint refuses a library tuned for another policy
    library = MemoryLibrary.load(demo.library, fingerprint=policy.fingerprint())
    ids = {t.task_id for t in library.tasks}
    assert ids == set(range(10)), "the demo's memory covers all ten libero_10 tasks"
    assert set(demo.main.tasks) <= ids and set(demo.tasks) == set(demo.main.tasks)
    assert demo.experiments == ("main",) and demo.main_modes == ("base", "mapvla")
