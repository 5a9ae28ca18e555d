"""A LIBERO reset is a function of (init state, seed), not of the resets before it in the same environment."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.mark.libero
def test_reset_does_not_depend_on_earlier_resets():
    # task 3: the cabinet and the wine rack are fixtures, placed anew at every reset (not part of an init state)
    from mapvla.envs.libero.env import LiberoConfig, LiberoEnv

    env = LiberoEnv(LiberoConfig(task_id=3, cameras=("agentview",), image_size=32, num_wait_steps=2))
    try:

        def snapshot():
            return env.sim.model.body_pos.copy(), env.get_sim_state().copy()

        env.reset(init_state=0, seed=7, render=False)
        first = snapshot()
        n_samplers = len(env.robosuite_env.object_property_initializers)
        for init, seed in ((1, 8), (2, 9), (1, 8)):
            env.reset(init_state=init, seed=seed, render=False)
        np.random.seed(12345)  # noqa: NPY002 -- LIBERO draws from the legacy global generator: move it on
        env.reset(init_state=0, seed=7, render=False)
        again = snapshot()
        assert len(env.robosuite_env.object_property_initializers) == n_samplers  # no copies pile up
        np.testing.assert_array_equal(first[0], again[0])
        np.testing.assert_array_equal(first[1], again[1])
    finally:
        env.close()
