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


def test_default_preset_keeps_prompts_at_their_last_step_and_logs_their_heldout_loss():
    # per-prompt step choice on a few held-out frames measured as noise (docs/policy.md): the default keeps
    # the last step, at the learning rate chosen by held-out loss, and still logs the held-out curve
    tune = PRESETS["default"].memory.tune
    assert (tune.select, tune.lr) == ("last", 3e-4) and tune.eval_every > 0
    assert PRESETS["default"].train.select == "heldout"
