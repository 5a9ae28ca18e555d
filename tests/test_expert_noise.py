"""The executed-action perturbation used when collecting demonstrations."""

import numpy as np
import pytest

from mapvla.experts import ActionNoise


def test_no_noise_when_holding_still_and_never_on_rotation_or_gripper():
    noise = ActionNoise(std=0.3)
    rng = np.random.default_rng(0)
    state = np.zeros(3)
    hold = np.array([0, 0, 0, 0.1, -0.2, 0.05, 1.0])
    for _ in range(50):
        executed, state = noise.perturb(hold, state, rng)
        np.testing.assert_array_equal(executed, hold)
    move = np.array([0.8, 0.0, 0.0, 0.1, -0.2, 0.05, -1.0])
    diffs = []
    for _ in range(200):
        executed, state = noise.perturb(move, state, rng)
        np.testing.assert_array_equal(executed[3:], move[3:])
        assert np.all(np.abs(executed[:3]) <= 1.0)
        diffs.append(executed[:3] - move[:3])
    d = np.asarray(diffs)
    assert 0.15 < d[:, 1].std() < 0.45  # stationary std ~0.3 at full speed (x is clipped at 1)
    assert np.corrcoef(d[:-1, 1], d[1:, 1])[0, 1] > 0.5  # temporally correlated (rho = 0.8)


def test_noise_scales_with_commanded_speed():
    noise = ActionNoise(std=0.3, full_speed=0.5)
    slow = np.array([0.05, 0, 0, 0, 0, 0, -1.0])
    rng = np.random.default_rng(1)
    state = np.zeros(3)
    d = []
    for _ in range(300):
        executed, state = noise.perturb(slow, state, rng)
        d.append(executed[:3] - slow[:3])
    assert np.std(d) < 0.06  # 10% of full speed: a tenth of the noise


def test_bad_settings():
    with pytest.raises(ValueError):
        ActionNoise(std=-1)
    with pytest.raises(ValueError):
        ActionNoise(rho=1.0)
