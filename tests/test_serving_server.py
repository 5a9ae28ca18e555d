"""The websocket server on the loopback address: openpi's client unchanged, bad input, faults, disconnects,
concurrent clients, and RemoteAgent agreeing exactly with in-process evaluation."""

import math
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import torch
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from mapvla.envs.base import Observation
from mapvla.offline.library import MemoryLibrary
from mapvla.online.augmented import AugmentConfig, MemoryAugmentedPolicy
from mapvla.policies import load_policy
from mapvla.serving import PolicyServer, RemoteAgent, RemoteError, ServerConfig, SessionConfig
from mapvla.serving.server import ERROR_PREFIX
from mapvla.serving.wire import packb, unpackb

ART = Path(__file__).resolve().parents[1] / "artifacts"
TIMEOUT = 30  # seconds any single answer may take on a loaded 2-core machine


@pytest.fixture(scope="module")
def model():
    torch.set_num_threads(1)
    policy = load_policy(ART / "pi0tiny-libero10" / "checkpoint", device="cpu")
    library = MemoryLibrary.load(ART / "memory-libero10", fingerprint=policy.fingerprint())
    return policy, library


@pytest.fixture(scope="module")
def server(model):
    policy, library = model
    srv = PolicyServer(policy, library, SessionConfig(mode="mapvla"), ServerConfig(host="127.0.0.1", port=0)).start()
    yield srv
    srv.shutdown()


def images(seed, side=224):
    rng = np.random.default_rng(seed)
    return {c: rng.integers(0, 256, (side, side, 3), dtype=np.uint8) for c in ("agentview", "wrist")}


def openpi_obs(state, prompt, seed, side=224):
    im = images(seed, side)
    return {
        "observation/image": im["agentview"],
        "observation/wrist_image": im["wrist"],
        "observation/state": np.asarray(state, dtype=np.float64),
        "prompt": prompt,
    }


def wait_for(cond, timeout=10.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.02)
    return cond()


class Raw:
    """A bare websocket client, to send what openpi's client never would."""

    def __init__(self, url):
        self.ws = connect(url, compression=None, max_size=None, open_timeout=TIMEOUT).__enter__()
        self.metadata = unpackb(self.ws.recv(timeout=TIMEOUT))

    def ask(self, frame):
        self.ws.send(frame if isinstance(frame, (bytes, str)) else packb(frame))
        out = self.ws.recv(timeout=TIMEOUT)
        return out if isinstance(out, str) else unpackb(out)

    def close(self):
        self.ws.close()


@pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")
def test_openpi_client_talks_to_the_server_unchanged(server, model):
    wcp = pytest.importorskip("openpi_client.websocket_client_policy")
    _, library = model
    client = wcp.WebsocketClientPolicy("127.0.0.1", server.port)
    meta = client.get_server_metadata()
    assert meta["server"] == "mapvla" and meta["mode"] == "mapvla" and meta["action_horizon"] == 10
    assert {t["key"] for t in meta["tasks"]} == {"libero_10/5", "libero_10/6"}
    assert "observation/image" in meta["observation_keys"] and "observation/state" in meta["observation_keys"]
    s = library.tasks[1].states[0]
    for k, t in enumerate((0, 5, 10)):
        out = client.infer(openpi_obs(s[t], library.tasks[1].instruction, t))
        assert out["actions"].shape == (10, 7) and out["actions"].dtype == np.float32
        assert np.all(np.isfinite(out["actions"]))
        mem = out["memory"]
        assert mem["mode"] == "mapvla" and 0 <= mem["stage"] < library.tasks[1].num_stages
        # the paper's blend weight (plain distances, temperature 1), recomputed from the distances it reports
        assert mem["alpha"] == pytest.approx(1.0 / (1.0 + math.exp(mem["d_mem"] - mem["d_base"])), abs=1e-5)
        assert mem["distance"] >= 0 and mem["retrieval_ms"] >= 0
        assert mem["policy_ms"] > 0 and out["server_timing"]["infer_ms"] > 0
        assert out["episode"]["index"] == 0 and out["episode"]["query"] == k
    with pytest.raises(RuntimeError, match="observation/state has shape"):
        client.infer({**openpi_obs(s[0], library.tasks[1].instruction, 0), "observation/state": np.zeros(3)})
    assert client.infer(openpi_obs(s[15], library.tasks[1].instruction, 3))["episode"]["query"] == 3
    client._ws.close()  # openpi's client has no close(); its connection would outlive the test


def test_control_messages_as_openpis_current_client_sends_them(server, model):
    _, library = model
    c = Raw(server.url)
    ins = library.tasks[0].instruction
    ack = c.ask({"__ctrl__": "episode_start", "__experiment__": "libero_10", "__task__": ins, "__episode_id__": 3})
    assert ack["__ack__"] == "episode_start" and ack["task"] == "libero_10/5"
    r = c.ask(openpi_obs(library.tasks[0].states[0][0], ins, 0))
    assert r["episode"]["started_by"] == "episode_start"
    assert c.ask({"__ctrl__": "episode_end", "__success__": False})["__ack__"] == "episode_end"
    c.close()


@pytest.mark.parametrize(
    "frame, words",
    [
        (b"\xc1\xc1", "malformed msgpack"),
        ("a text frame", "expected a binary msgpack frame"),
        ({"observation/state": np.zeros(8)}, "lacks key 'observation/image'"),
        ("wrong-size", "accepted sides"),
        ("nan-state", "non-finite"),
        ("unknown-prompt", "matches no task"),
        ([1, 2, 3], "must be a map"),
    ],
)
def test_bad_input_gets_an_error_frame_and_the_connection_keeps_working(server, model, frame, words):
    _, library = model
    s, ins = library.tasks[0].states[0], library.tasks[0].instruction
    if frame == "wrong-size":
        frame = openpi_obs(s[0], ins, 0, side=32)
    elif frame == "nan-state":
        frame = openpi_obs(np.full(8, np.nan), ins, 0)
    elif frame == "unknown-prompt":
        frame = openpi_obs(s[0], "fold the laundry", 0)
    c = Raw(server.url)
    reply = c.ask(frame)
    assert isinstance(reply, str) and reply.startswith(ERROR_PREFIX) and words in reply
    assert "\n" not in reply  # one line: it is a message to a user, not a traceback
    good = c.ask(openpi_obs(s[0], ins, 0))
    assert good["actions"].shape == (10, 7)
    c.close()


def test_disconnect_mid_episode_frees_state_and_others_keep_being_served(server, model):
    _, library = model
    s, ins = library.tasks[0].states[0], library.tasks[0].instruction
    assert wait_for(lambda: server.active_sessions == 0)
    before = server.closed_sessions
    keeper = Raw(server.url)
    quitters = [Raw(server.url) for _ in range(3)]
    assert wait_for(lambda: server.active_sessions == 4)
    for q in quitters:
        q.ws.send(packb(openpi_obs(s[0], ins, 0)))  # ask, and leave without reading the answer
        q.ws.close()
    assert wait_for(lambda: server.active_sessions == 1 and server.closed_sessions == before + 3)
    assert keeper.ask(openpi_obs(s[5], ins, 1))["actions"].shape == (10, 7)
    keeper.ws.socket.close()  # an abrupt drop, no closing handshake
    assert wait_for(lambda: server.active_sessions == 0 and server.closed_sessions == before + 4)


class FailingPolicy:
    """The real policy, except that sampling fails when the state's first entry is above 100."""

    def __init__(self, policy):
        self._p = policy

    def __getattr__(self, name):
        return getattr(self._p, name)

    def sample_actions(self, prefix, inp, noise, num_steps=None):
        if float(self._p.state_norm.unnormalize(inp.state)[0, 0]) > 100:
            raise FloatingPointError("simulated numerical blow-up")
        return self._p.sample_actions(prefix, inp, noise, num_steps)


def test_inference_fault_sends_the_traceback_closes_that_connection_only(model):
    policy, _ = model
    with PolicyServer(FailingPolicy(policy), None, SessionConfig(mode="base"), ServerConfig(port=0)).start() as srv:
        other = Raw(srv.url)
        c = Raw(srv.url)
        assert c.ask(openpi_obs(np.zeros(8), "any task", 0))["actions"].shape == (10, 7)
        reply = c.ask(openpi_obs(np.full(8, 500.0), "any task", 1))
        assert reply.startswith(ERROR_PREFIX + "inference failed") and "FloatingPointError" in reply
        with pytest.raises(ConnectionClosed):
            c.ws.recv(timeout=TIMEOUT)
        assert c.ws.close_code == 1011
        assert other.ask(openpi_obs(np.zeros(8), "any task", 2))["actions"].shape == (10, 7)
        other.close()
        assert wait_for(lambda: srv.active_sessions == 0)


def in_process(policy, library, mode, episodes):
    """Chunks and infos of the in-process agent over ``episodes``: [(task, seed, [(observed, obs), ...]), ...]."""
    agent = MemoryAugmentedPolicy(policy, library, AugmentConfig(mode=mode))
    out = []
    for task, seed, steps in episodes:
        agent.reset(task, seed=seed)
        for observed, obs in steps:
            for x in observed:
                agent.observe(x)
            out.append((agent.act(obs), dict(agent.last_info)))
    return out


def through(url, episodes):
    out = []
    with RemoteAgent(url, timeout=TIMEOUT) as agent:
        for task, seed, steps in episodes:
            agent.reset(task, seed=seed)
            for observed, obs in steps:
                for x in observed:
                    agent.observe(x)
                out.append((agent.act(obs), dict(agent.last_info)))
            agent.end_episode(success=False)
    return out


def make_episodes(library, seeds, queries=4, replan=3):
    eps = []
    for k, seed in enumerate(seeds):
        pos = k % 2
        t = library.tasks[pos]
        s = t.states[k % t.num_demos]
        steps = []
        for q in range(queries):
            i = q * replan
            observed = [s[j] for j in range(max(0, i - replan + 1), i)]
            steps.append(
                (observed, Observation(state=s[i], instruction=t.instruction, images=images(seed * 10 + q, 128)))
            )
        eps.append((t.task_id, seed, steps))
    return eps


def test_remote_agent_chunks_equal_in_process_exactly(server, model):
    policy, library = model
    eps = make_episodes(library, seeds=[700007, 700008, 3])
    want = in_process(policy, library, "mapvla", eps)
    got = through(server.url, eps)
    assert len(got) == len(want) == 12
    for (ca, ia), (cb, ib) in zip(got, want, strict=True):
        assert np.array_equal(ca, cb)
        for key in ("mode", "stage", "prev_stage", "demo", "index", "distance", "alpha", "d_mem", "d_base"):
            assert ia[key] == ib[key], key
    assert len({a.tobytes() for a, _ in got}) == len(got)  # the chunks differ: the comparison is not vacuous


def test_concurrent_clients_never_share_memory(server, model):
    policy, library = model
    plans = [make_episodes(library, seeds=[100 + c], queries=5) for c in range(4)]
    want = [in_process(policy, library, "mapvla", p) for p in plans]
    got: list = [None] * 4
    errors = []

    def run(c):
        try:
            got[c] = through(server.url, plans[c])
        except Exception as e:  # surfaced below
            errors.append(e)

    threads = [threading.Thread(target=run, args=(c,)) for c in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=120)
    assert not errors and all(g is not None for g in got)
    for g, w in zip(got, want, strict=True):
        assert all(np.array_equal(a, b) for (a, _), (b, _) in zip(g, w, strict=True))


def test_remote_agent_errors_and_health_check(server):
    with RemoteAgent(server.url, timeout=TIMEOUT) as agent:
        assert agent.mode == "mapvla"
        agent.reset(None, seed=0)
        obs = Observation(state=np.zeros(8, np.float32), instruction="fold the laundry", images=images(0, 128))
        with pytest.raises(RemoteError, match="matches no task"):
            agent.act(obs)
        with pytest.raises(ValueError, match="no images"):
            agent.act(Observation(state=np.zeros(8, np.float32), instruction="x"))
    with pytest.raises(ValueError, match="ws://"):
        RemoteAgent(f"http://127.0.0.1:{server.port}")
    with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=TIMEOUT) as r:
        assert r.status == 200 and r.read().strip() == b"OK"


def test_connection_refused_is_a_clear_error():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # a port nobody listens on once closed
    with pytest.raises(RemoteError, match="cannot connect"):
        RemoteAgent(f"ws://127.0.0.1:{port}", open_timeout=5)


class ToyEnv:
    """A deterministic stand-in for a LIBERO task: the state integrates the actions, the images show the state."""

    suite = "toy"
    max_steps = 14
    num_init_states = 1

    def __init__(self, task):
        self.task_id = task.task_id
        self.instruction = task.instruction
        self.start = task.states[0][0].astype(np.float32)
        self.state = self.start.copy()
        self.trace: list[np.ndarray] = []

    def _obs(self, render):
        return Observation(
            state=self.state.copy(), instruction=self.instruction, images=self.render() if render else None
        )

    def reset(self, init_state=None, seed=None, render=True):
        self.state = self.start.copy()
        self.trace = []
        return self._obs(render)

    def step(self, action, render=False):
        from mapvla.envs.base import StepResult

        self.trace.append(np.asarray(action, dtype=np.float32).copy())
        self.state[:3] += 0.01 * np.asarray(action[:3], dtype=np.float32)
        self.state[6:] = np.float32(0.02) * np.float32(action[6] < 0)
        return StepResult(observation=self._obs(render), success=False)

    def render(self):
        v = (np.abs(self.state[:3]) * 997).astype(np.int64) % 256
        return {c: np.broadcast_to(v.astype(np.uint8), (64, 64, 3)).copy() for c in ("agentview", "wrist")}

    def goal_progress(self):
        return [False]

    def success(self):
        return False

    def close(self):
        pass


def test_run_episode_through_the_server_equals_in_process(server, model):
    """What ``mapvla evaluate --server`` does: the rollout loop with a RemoteAgent, step by step identical."""
    from mapvla.eval.rollout import run_episode

    policy, library = model
    task = library.tasks[1]
    env = ToyEnv(task)
    local = MemoryAugmentedPolicy(policy, library, AugmentConfig(mode="mapvla"))
    want = run_episode(env, local, task=task.task_id, init_state=0, seed=7, replan=3)
    want_trace = list(env.trace)
    with RemoteAgent(server.url, timeout=TIMEOUT) as remote:
        got = run_episode(env, remote, task=task.task_id, init_state=0, seed=7, replan=3)
    assert got.steps == want.steps == 14 and got.queries == want.queries == 5
    assert got.stages == want.stages and got.alphas == want.alphas
    assert all(np.array_equal(a, b) for a, b in zip(env.trace, want_trace, strict=True))
