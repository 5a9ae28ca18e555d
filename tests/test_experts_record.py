"""Recording an expert episode (``mapvla.experts.record``): an episode is a function of its arguments, not of
the episodes that ran before it."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from mapvla.experts.record import placement_seed

HAVE_LIBERO = importlib.util.find_spec("libero") is not None


def test_placement_seed_leaves_the_generator_stream_alone():
    a, b = np.random.default_rng([3, 1]), np.random.default_rng([3, 1])
    first = placement_seed(a)
    assert a.random() == b.random()  # the expert's draws are those it had before
    assert placement_seed(np.random.default_rng([3, 1])) == first  # reproducible from the seed
    assert placement_seed(a) != first  # a second episode from the same generator gets its own placement
    assert placement_seed(np.random.default_rng([3, 2])) != first


@pytest.mark.libero
@pytest.mark.skipif(not HAVE_LIBERO, reason="LIBERO is not installed")
def test_an_episode_does_not_depend_on_the_episodes_before_it():
    """Task 3 (its cabinet and wine rack are placed anew at every reset): init state 0 in a new environment,
    and again after an episode from init state 1 in the same environment, with numpy's global generator moved
    on in between."""
    from mapvla.envs.libero.env import LiberoConfig, LiberoEnv
    from mapvla.experts import get_expert, run_expert

    def episode(env, init):
        ep = run_expert(
            env,
            get_expert("libero_10", 3),
            np.random.default_rng([0, init]),
            init_state=init,
            record=True,
            max_steps=20,
        )
        return [ep.actions, ep.states, np.asarray(ep.sim_states), env.sim.model.body_pos.copy()]

    env = LiberoEnv(LiberoConfig(task_id=3, cameras=()))
    try:
        first = episode(env, 0)
        episode(env, 1)
        np.random.random(17)  # noqa: NPY002  (LIBERO places fixtures from the global generator)
        again = episode(env, 0)
    finally:
        env.close()
    assert len(first[0]) > 0
    for a, b, what in zip(first, again, ["actions", "states", "simulator states", "fixture placement"], strict=True):
        assert np.array_equal(a, b), what
