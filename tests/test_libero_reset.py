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


@pytest.mark.libero
def test_a_sampled_placement_is_its_own_start_and_repeats():
    # trial i of protocol.placements="sampled": LIBERO's reset seeded by placement_seed(task, i)
    from mapvla.envs.libero.env import LiberoConfig, LiberoEnv
    from mapvla.eval.runner import placement_seed

    env = LiberoEnv(LiberoConfig(task_id=5, cameras=("agentview",), image_size=32, num_wait_steps=0))
    try:
        n = env.robosuite_env.sim.model.nq

        def start(trial):
            env.reset(init_state=None, seed=placement_seed(5, trial), render=False)
            return env.get_sim_state()[1 : 1 + n].copy()  # qpos: robot and object poses

        first = start(0)
        start(1)
        np.testing.assert_array_equal(start(0), first)  # a function of (task, trial) alone
        assert not np.allclose(start(1), first)
        suite = np.stack([env.init_state(i)[1 : 1 + n] for i in range(env.num_init_states)])
        # not one of the suite's fixed init states (objects more than 1 mm away from each)
        assert np.abs(suite - first).max(axis=1).min() > 1e-3
    finally:
        env.close()
