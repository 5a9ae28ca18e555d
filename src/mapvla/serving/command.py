"""The ``mapvla serve`` command (also ``python -m mapvla.serving``).

    mapvla serve --policy artifacts/pi0tiny-libero10/checkpoint --library artifacts/memory-libero10 \\
        --mode mapvla --host 127.0.0.1 --port 8000

Every argument is checked before the policy is loaded; a mistake is reported in one line naming the argument.
"""

from __future__ import annotations

import argparse
import importlib.util
import logging
from pathlib import Path

from mapvla.online.augmented import MODES, NORMALIZE
from mapvla.serving.session import UNKNOWN_TASK_CHOICES, SessionConfig
from mapvla.shared.errors import InputError, UserError

__all__ = ["add_arguments", "build_server", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``serve`` arguments to ``parser`` (a subcommand parser of ``mapvla``, or a parser of its own)."""
    d = SessionConfig()
    parser.add_argument("--policy", required=True, help="policy checkpoint folder")
    parser.add_argument("--library", default=None, help="memory library folder (needed by every mode but base)")
    parser.add_argument("--mode", choices=MODES, default="mapvla", help="what the server runs (default: mapvla)")
    parser.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to listen on (default 127.0.0.1; 0.0.0.0 for clients on other machines)",
    )
    parser.add_argument("--port", type=int, default=8000, help="port (default 8000, openpi's; 0: any free port)")
    parser.add_argument(
        "--unknown-task",
        choices=UNKNOWN_TASK_CHOICES,
        default=d.unknown_task,
        help="a prompt that matches no library task: answer an error (default) or run the base policy",
    )
    parser.add_argument(
        "--rest-tolerance",
        type=float,
        default=d.rest_tolerance,
        help="episode-boundary rule for clients without control messages: a query whose state is "
        "this close (max-abs) to a rest pose starts a new episode; <= 0 turns the rule off "
        f"(default {d.rest_tolerance})",
    )
    parser.add_argument(
        "--client-replan",
        type=int,
        default=d.client_replan,
        help="actions a client executes per query when it does not send its executed states; the "
        f"states between queries are interpolated for the retrieval window (default {d.client_replan}, "
        "openpi's LIBERO example; 1: no filling)",
    )
    parser.add_argument(
        "--seed",
        type=int,
        default=d.seed,
        help="noise seed of a connection's first episode when the client sends none (episode n gets seed + n)",
    )
    parser.add_argument("--temperature", type=float, default=d.temperature, help="ensembling temperature (mapvla)")
    parser.add_argument(
        "--normalize",
        choices=NORMALIZE,
        default=d.normalize,
        help="ensemble distance (mapvla): none (the paper) or action_std (per-dimension demo action std)",
    )
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    parser.add_argument(
        "--device", default="cpu", help="torch device for the policy: cpu (default), cuda[:N], mps, auto"
    )
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return parser


def _check(args: argparse.Namespace) -> None:
    missing = [m for m in ("msgpack", "websockets") if importlib.util.find_spec(m) is None]
    if missing:
        raise UserError(f"serving needs {', '.join(missing)}: pip install 'mapvla[serve]'")
    policy = Path(args.policy)
    if not (policy / "config.json").is_file():
        raise InputError(f"--policy {policy}: not a policy checkpoint folder (no config.json)")
    if args.mode != "base" and args.library is None:
        raise InputError(f"--mode {args.mode} needs --library (only --mode base runs without a memory library)")
    if args.library is not None and not Path(args.library).is_dir():
        raise InputError(f"--library {args.library}: no such folder")
    if not 0 <= args.port <= 65535:
        raise InputError(f"--port {args.port}: must be in 0..65535")
    if args.threads is not None and args.threads < 1:
        raise InputError(f"--threads {args.threads}: must be >= 1")
    if not 1 <= args.client_replan <= 1000:
        raise InputError(f"--client-replan {args.client_replan}: must be in 1..1000")
    if not args.temperature > 0:
        raise InputError(f"--temperature {args.temperature}: must be > 0")


def build_server(args: argparse.Namespace):
    """Check the arguments, load the policy and library, and return an unstarted :class:`PolicyServer`."""
    _check(args)
    import torch

    from mapvla.offline.library import MemoryLibrary
    from mapvla.policies import load_policy, resolve_device
    from mapvla.serving.server import PolicyServer, ServerConfig

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    policy = load_policy(args.policy, device=resolve_device(args.device))
    if hasattr(policy, "eval"):
        policy.eval()
    library = MemoryLibrary.load(args.library, fingerprint=policy.fingerprint()) if args.library else None
    session = SessionConfig(
        mode=args.mode,
        unknown_task=args.unknown_task,
        rest_tolerance=args.rest_tolerance,
        client_replan=args.client_replan,
        seed=args.seed,
        temperature=args.temperature,
        normalize=args.normalize,
    )
    return PolicyServer(policy, library, session, ServerConfig(host=args.host, port=args.port))


def run(args: argparse.Namespace) -> None:
    """``mapvla serve``: serve until interrupted."""
    logging.basicConfig(level=getattr(logging, args.log_level), format="%(asctime)s %(levelname)s %(message)s")
    logging.getLogger("websockets").setLevel(logging.WARNING)
    server = build_server(args)
    tasks = ", ".join(t["key"] for t in server.metadata["tasks"]) or "none"

    def ready(s) -> None:
        print(f"serving {args.mode} on {s.url} (library tasks: {tasks}); Ctrl-C stops", flush=True)

    server.serve_forever(ready)
