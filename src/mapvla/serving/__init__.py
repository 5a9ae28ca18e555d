"""Serving: MAP-VLA behind openpi's websocket policy protocol, and a client that evaluates through it.

- :mod:`~mapvla.serving.wire`: msgpack with numpy arrays, as ``openpi_client.msgpack_numpy`` encodes them;
- :mod:`~mapvla.serving.protocol`: observation keys, their validation, control messages;
- :mod:`~mapvla.serving.session`: one connection's episodes and the episode-boundary rule;
- :mod:`~mapvla.serving.server`: the websocket server (``mapvla serve``);
- :mod:`~mapvla.serving.client`: :class:`RemoteAgent`, the evaluation agent interface over a socket.

Needs the ``serve`` extra (msgpack, websockets): ``pip install 'mapvla[serve]'``.
"""

from mapvla.serving.client import RemoteAgent, RemoteError
from mapvla.serving.server import PolicyServer, ServerConfig
from mapvla.serving.session import SessionConfig

__all__ = ["PolicyServer", "RemoteAgent", "RemoteError", "ServerConfig", "SessionConfig"]
