"""A websocket policy server that speaks openpi's protocol, with MAP-VLA's memory behind it.

The exchange, as ``openpi_client.websocket_client_policy.WebsocketClientPolicy`` expects it:

1. on connect the server sends its metadata (one msgpack map: mode, policy fingerprint, action horizon, the
   observation keys it reads, the library's tasks, the episode rule);
2. each observation map (see :mod:`mapvla.serving.protocol`) is answered with a map holding ``actions``
   (``H x action_dim`` float32) and, under keys older clients ignore, ``memory`` (mode, stage, alpha, retrieval
   distance, retrieval and policy milliseconds), ``episode`` (index, query number, task, seed, what started it) and
   ``server_timing`` (``infer_ms``, as openpi's server reports it);
3. control messages (``__ctrl__``) are answered with ``{"__ack__": ...}``.

Errors. A message the server cannot act on (not msgpack, a text frame, a missing or mis-shaped key, an image of
the wrong size, a non-finite state, a prompt that matches no task) is answered with a one-line text frame
``mapvla server: <what is wrong>``; openpi's client raises it as ``RuntimeError`` and the connection stays usable,
with the episode as it was. A fault inside inference is answered, as openpi's server does, with a text frame
carrying the traceback, and the connection is closed with code 1011. Either way the other connections are not
affected, and a connection's episode state is freed as soon as it closes, however it closes.

Each connection is served by its own thread; policy calls are serialised by one lock (see
:class:`~mapvla.serving.session.SharedModel`). ``GET /healthz`` answers ``OK``.
"""

from __future__ import annotations

import http
import logging
import threading
import traceback
from dataclasses import dataclass

from mapvla.serving.session import Session, SessionConfig, SharedModel
from mapvla.serving.wire import WireError, packb, unpackb
from mapvla.shared.errors import InputError

__all__ = ["ERROR_PREFIX", "PolicyServer", "ServerConfig"]

log = logging.getLogger(__name__)

#: Every error text frame starts with this.
ERROR_PREFIX = "mapvla server: "


@dataclass(frozen=True)
class ServerConfig:
    host: str = "127.0.0.1"  # loopback unless asked: a policy server is not meant for the open network
    port: int = 8000  # 0: any free port (see PolicyServer.port)
    max_message_bytes: int = 32 * 2**20  # two 1024 px RGB images are 6 MiB; this bounds one hostile message
    ping_interval: float | None = 20.0  # keepalive pings; a peer that stops answering is dropped

    def __post_init__(self) -> None:
        if not 0 <= int(self.port) <= 65535:
            raise InputError(f"port must be in 0..65535, got {self.port!r}")
        if self.max_message_bytes < 1024:
            raise InputError(f"max_message_bytes must be >= 1024, got {self.max_message_bytes!r}")


def _health_check(connection, request):
    if request.path == "/healthz":
        return connection.respond(http.HTTPStatus.OK, "OK\n")
    return None


class PolicyServer:
    """Serve ``policy`` (with ``library`` for the memory modes) until :meth:`shutdown`.

    ``start()`` serves from a background thread and returns at once (tests, notebooks, benchmarks);
    ``serve_forever()`` serves from the calling thread. Usable as a context manager (``with server.start():``).
    """

    def __init__(self, policy, library=None, session: SessionConfig | None = None, config: ServerConfig | None = None):
        self.shared = SharedModel(policy, library, session or SessionConfig())
        self.config = config or ServerConfig()
        self.metadata = self.shared.metadata()
        self._metadata_bytes = packb(self.metadata)
        self._lock = threading.Lock()
        self._connections: dict = {}  # connection -> Session
        self._server = None
        self._thread: threading.Thread | None = None
        self.closed_sessions = 0

    # ------------------------------------------------------------------ lifecycle
    def _bind(self):
        if self._server is not None:
            raise RuntimeError("server already started")
        from websockets.sync.server import serve

        self._server = serve(
            self._handler,
            self.config.host,
            self.config.port,
            compression=None,
            max_size=self.config.max_message_bytes,
            ping_interval=self.config.ping_interval,
            process_request=_health_check,
        )
        log.info("mapvla policy server (mode %s) on ws://%s:%d", self.shared.config.mode, self.config.host, self.port)
        return self._server

    @property
    def port(self) -> int:
        """The bound port (the one the OS chose when the config said 0)."""
        if self._server is None:
            raise RuntimeError("server not started")
        return int(self._server.socket.getsockname()[1])

    @property
    def url(self) -> str:
        return f"ws://{self.config.host}:{self.port}"

    @property
    def active_sessions(self) -> int:
        """Connections whose episode state is held now."""
        with self._lock:
            return len(self._connections)

    def start(self) -> PolicyServer:
        server = self._bind()
        self._thread = threading.Thread(target=server.serve_forever, name="mapvla-serve", daemon=True)
        self._thread.start()
        return self

    def serve_forever(self, ready=None) -> None:
        """Serve from this thread until :meth:`shutdown` or Ctrl-C; ``ready(self)`` is called once bound."""
        server = self._bind()
        if ready is not None:
            ready(self)
        try:
            server.serve_forever()
        except KeyboardInterrupt:
            log.info("interrupted; closing connections")
        finally:
            self.shutdown()

    def shutdown(self) -> None:
        """Stop accepting, close every connection (code 1001), wait for their handlers. Idempotent."""
        server = self._server
        if server is None:
            return
        with self._lock:
            conns = list(self._connections)
        for conn in conns:
            conn.close(1001, "server shutting down")
        server.shutdown()
        if self._thread is not None:
            self._thread.join(timeout=10)

    def __enter__(self) -> PolicyServer:
        return self

    def __exit__(self, *exc) -> None:
        self.shutdown()

    # ------------------------------------------------------------------ one connection
    def _handler(self, conn) -> None:
        from websockets.exceptions import ConnectionClosed

        session = Session(self.shared)
        with self._lock:
            self._connections[conn] = session
        peer = conn.remote_address
        log.info("connection from %s opened", peer)
        try:
            conn.send(self._metadata_bytes)
            while True:
                try:
                    message = conn.recv()
                except ConnectionClosed:
                    break
                reply, fatal = self._answer(session, message)
                conn.send(reply)
                if fatal:
                    conn.close(1011, "internal server error; traceback in the previous frame")
                    break
        except ConnectionClosed:
            pass  # the client went away while we answered: nothing left to tell it
        finally:
            session.close()
            with self._lock:
                self._connections.pop(conn, None)
                self.closed_sessions += 1
            log.info(
                "connection from %s closed (%d episodes, %d queries, %d bad messages)",
                peer,
                session.stats.episodes,
                session.stats.queries,
                session.stats.errors,
            )

    def _answer(self, session: Session, message) -> tuple[bytes | str, bool]:
        """The reply frame to one received frame, and whether the connection must close after it."""
        if isinstance(message, str):
            return ERROR_PREFIX + "expected a binary msgpack frame, got a text frame", False
        try:
            msg = unpackb(message)
            return packb(session.handle(msg)), False
        except (WireError, InputError) as e:
            log.warning("bad message: %s", e)
            return ERROR_PREFIX + " ".join(str(e).split()), False
        except Exception:
            log.exception("inference failed")
            return ERROR_PREFIX + "inference failed\n" + traceback.format_exc(), True
