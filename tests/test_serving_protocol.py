"""Observation validation, prompt matching and window filling of the serving protocol."""

from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mapvla.serving.protocol import (
    OBSERVED_STATES_KEY,
    ObservationSpec,
    ProtocolError,
    TaskMatcher,
    interpolate_states,
    normalize_instruction,
    parse_query,
)
from mapvla.shared.errors import InputError

SPEC = ObservationSpec(cameras=("agentview", "wrist"), state_dim=8, min_image_side=64)


def good(side=224):
    rng = np.random.default_rng(0)
    return {
        "observation/image": rng.integers(0, 255, (side, side, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 255, (side, side, 3), dtype=np.uint8),
        "observation/state": np.arange(8, dtype=np.float64) / 10,
        "prompt": "Put the bowl in the drawer.",
        "extra/ignored": "clients may send more",
    }


def test_valid_observation_maps_to_policy_cameras():
    msg = good()
    q = parse_query(msg, SPEC)
    assert set(q.images) == {"agentview", "wrist"}
    assert np.array_equal(q.images["agentview"], msg["observation/image"])
    assert np.array_equal(q.images["wrist"], msg["observation/wrist_image"])
    assert q.state.dtype == np.float32 and np.allclose(q.state, msg["observation/state"])
    assert q.prompt == msg["prompt"] and q.observed_states is None


def test_channels_first_images_are_accepted_and_transposed():
    msg = good(128)
    hwc = msg["observation/image"]
    msg["observation/image"] = np.transpose(hwc, (2, 0, 1)).copy()
    assert np.array_equal(parse_query(msg, SPEC).images["agentview"], hwc)


@pytest.mark.parametrize(
    "key, value, words",
    [
        ("observation/image", None, "lacks key 'observation/image'"),
        ("observation/wrist_image", None, "lacks key 'observation/wrist_image'"),
        ("observation/state", None, "lacks key 'observation/state'"),
        ("prompt", None, "lacks key 'prompt'"),
        ("observation/image", np.zeros((224, 200, 3), np.uint8), "square"),
        ("observation/image", np.zeros((224, 224), np.uint8), "square"),
        ("observation/image", np.zeros((224, 224, 4), np.uint8), "square"),
        ("observation/wrist_image", np.zeros((32, 32, 3), np.uint8), "32x32 px; accepted sides are 64..1024"),
        ("observation/wrist_image", np.zeros((2048, 2048, 3), np.uint8), "accepted sides"),
        ("observation/image", np.zeros((224, 224, 3), np.float32), "dtype float32; expected uint8"),
        ("observation/image", [[0, 1]], "numpy uint8 array"),
        ("observation/state", np.zeros(7), r"shape \(7,\); expected \(8,\)"),
        ("observation/state", np.zeros((1, 8)), r"shape \(1, 8\); expected \(8,\)"),
        ("observation/state", np.array([0, 0, np.nan, 0, 0, 0, 0, 0]), "non-finite"),
        ("observation/state", np.array([0, 0, 0, np.inf, 0, 0, 0, 0]), "non-finite"),
        ("observation/state", "eight numbers", "numeric"),
        ("prompt", "", "non-empty"),
        ("prompt", "?!", "non-empty"),
        ("prompt", 3, "non-empty"),
        (OBSERVED_STATES_KEY, np.zeros((3, 7)), r"shape \(3, 7\); expected \(K, 8\)"),
        (OBSERVED_STATES_KEY, np.full((2, 8), np.nan), "non-finite"),
    ],
)
def test_bad_observations_name_key_and_what_is_accepted(key, value, words):
    msg = good()
    if value is None:
        del msg[key]
    else:
        msg[key] = value
    with pytest.raises(ProtocolError, match=words) as info:
        parse_query(msg, SPEC)
    assert key in str(info.value)
    assert isinstance(info.value, InputError)


def test_a_message_must_be_a_map():
    with pytest.raises(ProtocolError, match="map"):
        parse_query([1, 2, 3], SPEC)


def test_observed_states_are_parsed():
    msg = good()
    msg[OBSERVED_STATES_KEY] = np.ones((4, 8))
    assert parse_query(msg, SPEC).observed_states.shape == (4, 8)
    msg[OBSERVED_STATES_KEY] = np.zeros((0, 8))
    assert parse_query(msg, SPEC).observed_states.shape == (0, 8)


def test_normalize_instruction():
    assert normalize_instruction("  Put the  BOWL, in the drawer. ") == "put the bowl in the drawer"
    assert normalize_instruction("put-the bowl\nin the drawer") == "put the bowl in the drawer"
    assert normalize_instruction("...") == ""


def test_task_matcher_by_instruction_key_and_id():
    tasks = [
        SimpleNamespace(key="libero_10/5", instruction="pick up the book and place it", task_id=5),
        SimpleNamespace(key="libero_10/6", instruction="put the white mug on the plate", task_id=6),
    ]
    m = TaskMatcher(tasks)
    assert m.match("Put the white mug on the plate.") == 1
    assert m.match("PICK UP THE BOOK AND PLACE IT") == 0
    assert m.match("libero_10/6") == 1
    assert m.match(5) == 0 and m.match(np.int64(6)) == 1
    assert m.match("put the white mug on the table") is None
    assert m.match(7) is None and m.match(None) is None and m.match(True) is None
    assert "libero_10/5" in m.describe()


@settings(max_examples=50, deadline=None)
@given(
    st.lists(st.floats(-10, 10), min_size=3, max_size=3),
    st.lists(st.floats(-10, 10), min_size=3, max_size=3),
    st.integers(1, 12),
)
def test_interpolation_matches_the_brute_force_formula(a, b, steps):
    a, b = np.array(a, np.float32), np.array(b, np.float32)
    out = interpolate_states(a, b, steps)
    assert out.shape == (steps - 1, 3)
    for k in range(1, steps):
        ref = a + (b - a) * (k / steps)
        assert np.allclose(out[k - 1], ref, atol=1e-4)
