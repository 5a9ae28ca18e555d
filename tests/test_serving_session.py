"""Per-connection episodes: the boundary rule over consecutive episodes, control messages, fallback, freeing.

Runs the committed tiny policy and memory library (libero_10 tasks 5 and 6) without a socket: the socket layer
is tested in test_serving_server.py.
"""

from pathlib import Path

import numpy as np
import pytest
import torch

from mapvla.envs.base import Observation
from mapvla.offline.library import MemoryLibrary
from mapvla.online.augmented import AugmentConfig, MemoryAugmentedPolicy
from mapvla.policies import load_policy
from mapvla.serving.protocol import interpolate_states
from mapvla.serving.session import Session, SessionConfig, SharedModel
from mapvla.shared.errors import InputError

ART = Path(__file__).resolve().parents[1] / "artifacts"


@pytest.fixture(scope="module")
def model():
    torch.set_num_threads(1)
    policy = load_policy(ART / "pi0tiny-libero10" / "checkpoint", device="cpu")
    library = MemoryLibrary.load(ART / "memory-libero10", fingerprint=policy.fingerprint())
    return policy, library


def images(seed, side=128):
    rng = np.random.default_rng(seed)
    return {c: rng.integers(0, 256, (side, side, 3), dtype=np.uint8) for c in ("agentview", "wrist")}


def message(state, prompt, seed):
    im = images(seed)
    return {
        "observation/image": im["agentview"],
        "observation/wrist_image": im["wrist"],
        "observation/state": np.asarray(state, dtype=np.float64),
        "prompt": prompt,
    }


def demo_states(library, pos=0, demo=0):
    return library.tasks[pos].states[demo]


def test_consecutive_episodes_without_control_messages(model):
    """openpi-client 0.1.2 style: one connection, observations only. Rest pose and prompt change start episodes."""
    policy, library = model
    session = Session(SharedModel(policy, library, SessionConfig(mode="mapvla")))
    t5, t6 = library.tasks
    s5 = demo_states(library, 0)
    started = []
    for t in (0, 5, 10, 15):  # episode 0 of task 5: replan every 5 steps
        started.append(session.handle(message(s5[t], t5.instruction, t))["episode"])
    assert [e["index"] for e in started] == [0, 0, 0, 0]
    assert started[0]["started_by"] == "first query" and started[0]["task"] == "libero_10/5"
    assert len(session.episode.agent.history) == 16  # 4 queries + 3 x 4 interpolated states
    # the env is reset: back at the rest pose -> episode 1, history fresh
    r = session.handle(message(s5[0], t5.instruction, 99))["episode"]
    assert (r["index"], r["started_by"], r["query"]) == (1, "rest pose", 0)
    assert len(session.episode.agent.history) == 1 and session.episode.agent.stage == 0
    # still at rest on the next query (the robot has not moved yet): the same episode
    assert session.handle(message(s5[0], t5.instruction, 98))["episode"]["index"] == 1
    session.handle(message(s5[5], t5.instruction, 97))
    # a state close to the rest pose but not within the tolerance does not start an episode
    near = s5[0].copy()
    near[0] += 5e-3
    assert session.handle(message(near, t5.instruction, 96))["episode"]["index"] == 1
    # another task's prompt starts an episode at once, whatever the state
    s6 = demo_states(library, 1)
    r = session.handle(
        message(s6[30], "Put the white mug on the plate and put the chocolate pudding to the right of the plate!", 95)
    )["episode"]
    assert (r["index"], r["started_by"], r["task"]) == (2, "prompt changed", "libero_10/6")
    # each episode gets its own seed (seed + n)
    assert session.episode.seed == 2
    assert session.stats.boundaries == {"first query": 1, "rest pose": 1, "prompt changed": 1}
    session.close()
    assert session.episode is None and session.closed


def test_served_chunks_equal_in_process_with_interpolated_window(model):
    """Without observed states, the server's window is the query states plus interpolated ones: check exactly."""
    policy, library = model
    session = Session(SharedModel(policy, library, SessionConfig(mode="mapvla", client_replan=5, seed=40)))
    ref = MemoryAugmentedPolicy(policy, library, AugmentConfig(mode="mapvla"))
    s = demo_states(library, 0, demo=3)
    ins = library.tasks[0].instruction
    ref.reset("libero_10/5", seed=40)
    prev = None
    for t in (0, 5, 10, 15, 20):
        got = session.handle(message(s[t], ins, t))
        if prev is not None:
            for x in interpolate_states(prev, s[t], 5):
                ref.observe(x)
        want = ref.act(Observation(state=s[t].astype(np.float32), instruction=ins, images=images(t)))
        prev = s[t]
        assert np.array_equal(got["actions"], want)
        assert got["memory"]["stage"] == ref.last_info["stage"] and got["memory"]["alpha"] == ref.last_info["alpha"]


def test_control_messages_start_end_and_switch_off_the_rest_rule(model):
    policy, library = model
    session = Session(SharedModel(policy, library, SessionConfig(mode="stage")))
    s = demo_states(library, 0)
    ins = library.tasks[0].instruction
    ack = session.handle(
        {
            "__ctrl__": "episode_start",
            "__experiment__": "libero_10",
            "__task__": ins,
            "__episode_id__": 0,
            "__seed__": 1234,
        }
    )
    assert ack == {"__ack__": "episode_start", "episode": 0, "task": "libero_10/5"}
    for t in (0, 5, 10):
        r = session.handle(message(s[t], ins, t))
    assert r["episode"]["seed"] == 1234 and r["episode"]["started_by"] is None
    # returning to the rest pose does not split an announced episode
    assert session.handle(message(s[0], ins, 1))["episode"]["index"] == 0
    ack = session.handle({"__ctrl__": "episode_end", "__success__": True})
    assert ack == {"__ack__": "episode_end", "episode": 0, "queries": 4, "success": True}
    assert session.episode is None
    r = session.handle(message(s[0], ins, 2))["episode"]
    assert (r["index"], r["started_by"], r["seed"]) == (1, "after episode_end", 1)
    assert session.handle({"__ctrl__": "something_else"}) == {"__ack__": "ignored"}
    with pytest.raises(InputError, match="__seed__"):
        session.handle({"__ctrl__": "episode_start", "__seed__": "seven"})


def test_seeded_episode_equals_in_process_reset(model):
    policy, library = model
    session = Session(SharedModel(policy, library, SessionConfig(mode="mapvla")))
    s = demo_states(library, 1)
    ins = library.tasks[1].instruction
    session.handle({"__ctrl__": "episode_start", "__task__": 6, "__seed__": 77})
    ref = MemoryAugmentedPolicy(policy, library, AugmentConfig(mode="mapvla"))
    ref.reset(6, seed=77)
    for t in (0, 1, 2):
        extra = s[max(0, t * 3 - 2) : t * 3].astype(np.float32)
        msg = message(s[t * 3], ins, t)
        msg["mapvla/observed_states"] = extra
        got = session.handle(msg)["actions"]
        for x in extra:
            ref.observe(x)
        want = ref.act(Observation(state=s[t * 3].astype(np.float32), instruction=ins, images=images(t)))
        assert np.array_equal(got, want)


def test_unknown_prompt_is_an_error_or_the_base_policy(model):
    policy, library = model
    s = demo_states(library, 0)
    session = Session(SharedModel(policy, library, SessionConfig(mode="mapvla")))
    with pytest.raises(InputError, match="matches no task.*--unknown-task base"):
        session.handle(message(s[0], "stack the red blocks", 0))
    assert session.episode is None and session.stats.errors == 1
    fb = Session(SharedModel(policy, library, SessionConfig(mode="mapvla", unknown_task="base", seed=5)))
    r = fb.handle(message(s[0], "stack the red blocks", 0))
    assert r["episode"]["fallback"] is True and r["memory"]["mode"] == "base" and r["episode"]["task"] is None
    base = MemoryAugmentedPolicy(policy, None, AugmentConfig(mode="base"))
    base.reset(None, seed=5)
    want = base.act(Observation(state=s[0].astype(np.float32), instruction="stack the red blocks", images=images(0)))
    assert np.array_equal(r["actions"], want)


def test_bad_input_leaves_the_episode_as_it_was(model):
    policy, library = model
    session = Session(SharedModel(policy, library, SessionConfig(mode="mapvla")))
    s = demo_states(library, 0)
    ins = library.tasks[0].instruction
    session.handle(message(s[0], ins, 0))
    history = len(session.episode.agent.history)
    bad = message(s[5], ins, 1)
    bad["observation/state"] = np.full(8, np.nan)
    with pytest.raises(InputError, match="non-finite"):
        session.handle(bad)
    with pytest.raises(InputError, match="matches no task"):
        session.handle(message(s[5], "juggle", 1))
    assert len(session.episode.agent.history) == history and session.episode.queries == 1
    assert session.handle(message(s[5], ins, 1))["episode"] == {
        "index": 0,
        "query": 1,
        "task": "libero_10/5",
        "seed": 0,
        "fallback": False,
        "started_by": None,
    }


def test_base_mode_needs_no_library(model):
    policy, _ = model
    shared = SharedModel(policy, None, SessionConfig(mode="base"))
    assert shared.metadata()["tasks"] == [] and len(shared.rest_poses) == 0
    session = Session(shared)
    state = np.linspace(-0.5, 0.5, 8)
    r = session.handle(message(state, "anything at all", 0))
    assert r["actions"].shape == (policy.action_horizon, policy.action_dim) and r["episode"]["task"] is None
    # the first state of an episode becomes a rest pose of the connection: a return to it starts episode 1
    session.handle(message(state + 0.1, "anything at all", 1))
    assert session.handle(message(state, "anything at all", 2))["episode"]["started_by"] == "rest pose"


def test_config_is_checked():
    with pytest.raises(InputError, match="unknown_task"):
        SessionConfig(unknown_task="ignore")
    with pytest.raises(InputError, match="client_replan"):
        SessionConfig(client_replan=0)
    with pytest.raises(ValueError, match="mode"):
        SessionConfig(mode="memory")
