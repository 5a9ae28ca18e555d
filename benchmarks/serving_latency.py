"""Per-query latency of a mapvla policy server against in-process inference, for base and MAP-VLA.

For each mode the same query sequence (a demonstration's states, replanning every 5 steps, 224 px images as
openpi's LIBERO client sends them) is answered three ways:

- in process: ``MemoryAugmentedPolicy.act`` called directly (no encoding, no socket);
- through the socket: one client against a server running in a separate process (``python -m mapvla.serving``),
  timing the whole round trip (encode, send, infer, answer, decode);
- concurrently: ``--clients`` clients at once, each running its own episode over its own connection.

The server and the in-process agent both use ``--threads`` torch threads. The client is openpi's
``WebsocketClientPolicy`` when ``openpi-client`` is installed, else mapvla's ``RemoteAgent``.

    python benchmarks/serving_latency.py --queries 40 --clients 4 --out results/serving_latency.json
"""

from __future__ import annotations

import argparse
import datetime as _dt
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def stats(ms: list[float]) -> dict:
    a = np.asarray(ms, dtype=np.float64)
    return {
        "n": int(a.size),
        "p50_ms": float(np.percentile(a, 50)),
        "p99_ms": float(np.percentile(a, 99)),
        "mean_ms": float(a.mean()),
        "max_ms": float(a.max()),
    }


def make_queries(library, n: int, replan: int, seed: int, side: int = 224) -> list[dict]:
    """openpi-style observation dicts along a library demonstration (cycled when it is shorter than needed)."""
    task = library.tasks[0]
    states = task.states[seed % task.num_demos]
    rng = np.random.default_rng(seed)
    out = []
    for q in range(n):
        s = states[(q * replan) % len(states)]
        out.append(
            {
                "observation/image": rng.integers(0, 256, (side, side, 3), dtype=np.uint8),
                "observation/wrist_image": rng.integers(0, 256, (side, side, 3), dtype=np.uint8),
                "observation/state": s.astype(np.float64),
                "prompt": task.instruction,
            }
        )
    return out


def in_process(policy, library, mode: str, queries: list[dict]) -> list[float]:
    from mapvla.envs.base import Observation
    from mapvla.online.augmented import AugmentConfig, MemoryAugmentedPolicy

    agent = MemoryAugmentedPolicy(policy, library if mode != "base" else None, AugmentConfig(mode=mode))
    agent.reset(library.tasks[0].key if mode != "base" else None, seed=0)
    times = []
    for q in queries:
        obs = Observation(
            state=q["observation/state"].astype(np.float32),
            instruction=q["prompt"],
            images={"agentview": q["observation/image"], "wrist": q["observation/wrist_image"]},
        )
        t0 = time.perf_counter()
        agent.act(obs)
        times.append((time.perf_counter() - t0) * 1e3)
    return times


class Client:
    """openpi's client when installed (the one robots use), else mapvla's wire format over a bare connection."""

    def __init__(self, url: str):
        try:
            from openpi_client.websocket_client_policy import WebsocketClientPolicy

            self.kind = "openpi_client.WebsocketClientPolicy"
            self._c = WebsocketClientPolicy(url)
            self.infer = self._c.infer
            self._close = self._c._ws.close
        except ImportError:
            from websockets.sync.client import connect

            from mapvla.serving.wire import packb, unpackb

            self.kind = "websockets + mapvla.serving.wire"
            ws = connect(url, compression=None, max_size=None).__enter__()
            unpackb(ws.recv())

            def infer(obs):
                ws.send(packb(obs))
                return unpackb(ws.recv())

            self.infer = infer
            self._close = ws.close

    def close(self) -> None:
        self._close()


def through_socket(url: str, queries: list[dict]) -> tuple[list[float], str]:
    client = Client(url)
    times = []
    try:
        for q in queries:
            t0 = time.perf_counter()
            client.infer(q)
            times.append((time.perf_counter() - t0) * 1e3)
    finally:
        client.close()
    return times, client.kind


def concurrent(url: str, plans: list[list[dict]]) -> tuple[list[float], float]:
    results: list[list[float]] = [[] for _ in plans]
    errors: list[BaseException] = []

    def run(i: int) -> None:
        try:
            results[i] = through_socket(url, plans[i])[0]
        except BaseException as e:  # reported after the join
            errors.append(e)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(len(plans))]
    t0 = time.perf_counter()
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    wall = time.perf_counter() - t0
    if errors:
        raise errors[0]
    return [t for r in results for t in r], wall


def start_server(policy: str, library: str, mode: str, threads: int) -> tuple[subprocess.Popen, str]:
    cmd = [
        sys.executable,
        "-m",
        "mapvla.serving",
        "--policy",
        policy,
        "--mode",
        mode,
        "--port",
        "0",
        "--threads",
        str(threads),
        "--log-level",
        "WARNING",
    ]
    if mode != "base":
        cmd += ["--library", library]
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    deadline = time.monotonic() + 120
    for line in proc.stdout:
        m = re.search(r"on (ws://\S+)", line)
        if m:
            # keep reading what the server prints, so that a full pipe never blocks it
            threading.Thread(target=lambda: [None for _ in proc.stdout], daemon=True).start()
            return proc, m.group(1)
        if time.monotonic() > deadline:
            break
    proc.kill()
    raise RuntimeError(f"server did not start: {' '.join(cmd)}")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", default=str(ROOT / "artifacts" / "pi0tiny-libero10" / "checkpoint"))
    p.add_argument("--library", default=str(ROOT / "artifacts" / "memory-libero10"))
    p.add_argument("--modes", nargs="+", default=["base", "mapvla"])
    p.add_argument("--queries", type=int, default=40, help="queries per client and measurement")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--clients", type=int, default=4)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--note", default="", help="what else ran on the machine meanwhile")
    p.add_argument("--out", default=str(ROOT / "results" / "serving_latency.json"))
    a = p.parse_args(argv)

    import torch

    from mapvla.offline.library import MemoryLibrary
    from mapvla.policies import load_policy
    from mapvla.shared.io import write_json
    from mapvla.shared.provenance import code_version, machine_description

    torch.set_num_threads(a.threads)
    policy = load_policy(a.policy, device="cpu")
    library = MemoryLibrary.load(a.library, fingerprint=policy.fingerprint())
    load_before = os.getloadavg()
    started = time.time()
    out: dict = {}
    for mode in a.modes:
        queries = make_queries(library, a.queries + a.warmup, replan=5, seed=0)
        local = in_process(policy, library, mode, queries)[a.warmup :]
        proc, url = start_server(a.policy, a.library, mode, a.threads)
        try:
            through_socket(url, queries[: a.warmup])
            remote, kind = through_socket(url, queries[a.warmup :])
            plans = [make_queries(library, a.queries, replan=5, seed=1 + c) for c in range(a.clients)]
            many, wall = concurrent(url, plans)
        finally:
            proc.terminate()
            proc.wait(timeout=30)
        out[mode] = {
            "in_process": stats(local),
            "socket": stats(remote),
            "socket_overhead_p50_ms": stats(remote)["p50_ms"] - stats(local)["p50_ms"],
            "concurrent": {
                "clients": a.clients,
                "per_query": stats(many),
                "throughput_queries_per_s": len(many) / wall,
            },
            "client": kind,
        }
        r = out[mode]
        print(
            f"{mode:7s} in-process p50 {r['in_process']['p50_ms']:6.1f} p99 {r['in_process']['p99_ms']:6.1f}"
            f" | socket p50 {r['socket']['p50_ms']:6.1f} p99 {r['socket']['p99_ms']:6.1f}"
            f" | {a.clients} clients p50 {r['concurrent']['per_query']['p50_ms']:6.1f}"
            f" p99 {r['concurrent']['per_query']['p99_ms']:6.1f}"
            f" ({r['concurrent']['throughput_queries_per_s']:.1f} q/s) ms",
            flush=True,
        )
    record = {
        "benchmark": "serving_latency",
        "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "machine": machine_description(),
        "load_average_before": list(load_before),
        "load_average_after": list(os.getloadavg()),
        "note": a.note,
        "code_version": code_version(),
        "command": " ".join([Path(sys.executable).name] + sys.argv),
        "wall_s": time.time() - started,
        "setup": {
            "policy": a.policy,
            "library": a.library,
            "queries": a.queries,
            "warmup": a.warmup,
            "threads": a.threads,
            "images": "2 x 224x224x3 uint8 (openpi's LIBERO client format), state 8-D, replan 5",
            "server": "separate process (python -m mapvla.serving), loopback; policy calls serialised",
        },
        "modes": out,
    }
    write_json(a.out, record)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
