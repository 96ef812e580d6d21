"""Remote policy serving (openpi-style): a websocket server and a client with the same ``Policy`` interface.

Protocol, one websocket per client, every frame msgpack (``rac_core.wire``, no pickle):

1. on connect the server sends the policy's metadata first:
   ``{"type": "metadata", "name", "chunk_size", "action_dim", "control_hz", "request_at", "extra"}``
   (``request_at``: the policy's own request point, null for half the chunk);
2. the client sends an observation ``{"type": "infer", "state", "privileged", "images": {...}}``;
3. the server answers ``{"type": "actions", "actions": float32 (H, action_dim), "infer_ms"}``
   or ``{"type": "error", "message"}`` for a bad request (the connection stays usable);
4. ``{"type": "reset"}`` forwards ``Policy.reset`` (answered ``{"type": "ok"}``).

``GET /healthz`` on the same port answers ``200 ok`` (plain HTTP, for load balancers).
Inference requests are served one at a time per server (a GPU runs one batch at a time).
"""

from __future__ import annotations

import http
import threading
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect
from websockets.sync.server import Server, ServerConnection, serve

from rac_core.errors import RacError
from rac_core.runtime import Policy, PolicyMetadata
from rac_core.wire import BadMessage, pack, unpack

MAX_MESSAGE_BYTES = 64 * 1024 * 1024  # largest frame accepted (bytes): three 480x640 images fit


class RemotePolicyError(RacError):
    """The policy server answered an error frame, or the connection failed."""


def _request_at(value: Any) -> int | None:
    """A server's ``request_at`` as sent (absent or null: none); anything but a positive integer is refused."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise RemotePolicyError(f"the policy server sent request_at {value!r}, not a positive integer")
    return value


class PolicyServer:
    """Serves one in-process :class:`Policy` over websockets on ``host:port``."""

    def __init__(self, policy: Policy, host: str = "127.0.0.1", port: int = 8765) -> None:
        self.policy = policy
        self.host = host
        self.port = port
        self._infer_lock = threading.Lock()
        self._server: Server | None = None
        self.requests = 0

    @staticmethod
    def _health(connection: ServerConnection, request) -> Any:
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "ok\n")
        return None

    def _metadata(self) -> dict[str, Any]:
        m = self.policy.metadata
        return {"type": "metadata", "name": m.name, "chunk_size": m.chunk_size, "action_dim": m.action_dim,
                "control_hz": m.control_hz, "request_at": m.request_at, "extra": {k: v for k, v in dict(m.extra).items()
                                                       if isinstance(v, str | int | float | bool | None)}}

    def _handle(self, connection: ServerConnection) -> None:
        connection.send(pack(self._metadata()))
        while True:
            try:
                data = connection.recv()
            except ConnectionClosed:
                return
            try:
                message = unpack(data if isinstance(data, bytes) else data.encode())
                if not isinstance(message, dict) or "type" not in message:
                    raise BadMessage("a request is a map with a 'type'")
                if message["type"] == "reset":
                    with self._infer_lock:
                        self.policy.reset()
                    reply: dict[str, Any] = {"type": "ok"}
                elif message["type"] == "infer":
                    obs = {k: v for k, v in message.items() if k != "type"}
                    started = time.perf_counter()
                    with self._infer_lock:
                        actions = np.asarray(self.policy.infer(obs), dtype=np.float32)
                    self.requests += 1
                    reply = {"type": "actions", "actions": actions, "infer_ms": (time.perf_counter() - started) * 1e3}
                else:
                    raise BadMessage(f"unknown request type {message['type']!r}; expected 'infer' or 'reset'")
            except Exception as exc:  # every bad request gets an error frame, the server keeps serving
                reply = {"type": "error", "message": f"{type(exc).__name__}: {exc}"}
            try:
                connection.send(pack(reply))
            except ConnectionClosed:
                return

    def start(self) -> PolicyServer:
        """Serve on a background thread (port 0 picks a free port, see ``self.port``)."""
        self._server = serve(self._handle, self.host, self.port, process_request=self._health,
                             max_size=MAX_MESSAGE_BYTES, compression=None)
        self.port = self._server.socket.getsockname()[1]
        threading.Thread(target=self._server.serve_forever, name="policy-server", daemon=True).start()
        return self

    def serve_forever(self) -> None:
        """Serve on the calling thread until interrupted."""
        with serve(self._handle, self.host, self.port, process_request=self._health,
                   max_size=MAX_MESSAGE_BYTES, compression=None) as server:
            self._server = server
            server.serve_forever()

    def stop(self) -> None:
        """Stop serving."""
        if self._server is not None:
            self._server.shutdown()
            self._server = None


class RemotePolicy(Policy):
    """A :class:`Policy` whose chunks come from a :class:`PolicyServer` (e.g. on a GPU machine)."""

    def __init__(self, uri: str, *, timeout_s: float = 10.0) -> None:
        self.uri = uri
        self.timeout_s = timeout_s  # longest wait for one answer (s)
        self._lock = threading.Lock()
        try:
            self._ws = connect(uri, max_size=MAX_MESSAGE_BYTES, compression=None, open_timeout=timeout_s,
                               proxy=None)
            first = unpack(self._ws.recv(timeout=timeout_s))
        except (OSError, TimeoutError, ConnectionClosed) as exc:
            raise RemotePolicyError(f"cannot reach the policy server at {uri}: {exc}") from None
        if not isinstance(first, dict) or first.get("type") != "metadata":
            raise RemotePolicyError(f"the server at {uri} did not send its metadata first")
        self._metadata = PolicyMetadata(name=f"remote:{first['name']}", chunk_size=int(first["chunk_size"]),
                                        action_dim=int(first["action_dim"]), control_hz=float(first["control_hz"]),
                                        extra={"uri": uri, **first.get("extra", {})},
                                        request_at=_request_at(first.get("request_at")))

    @property
    def metadata(self) -> PolicyMetadata:
        """The served policy's metadata (name prefixed ``remote:``)."""
        return self._metadata

    def _call(self, message: dict[str, Any]) -> dict[str, Any]:
        with self._lock:
            try:
                self._ws.send(pack(message))
                reply = unpack(self._ws.recv(timeout=self.timeout_s))
            except (OSError, TimeoutError, ConnectionClosed) as exc:
                raise RemotePolicyError(f"policy server at {self.uri} failed: {exc}") from None
        if reply.get("type") == "error":
            raise RemotePolicyError(reply.get("message", "error"))
        return reply

    def infer(self, observation: Mapping[str, Any]) -> np.ndarray:
        """Send the observation, return the served chunk (H, action_dim)."""
        message: dict[str, Any] = {"type": "infer"}
        for key in ("state", "privileged"):
            if key in observation:
                message[key] = np.asarray(observation[key])
        images = observation.get("images") or {}
        if images:
            message["images"] = {k: np.asarray(v) for k, v in images.items()}
        return np.asarray(self._call(message)["actions"], dtype=np.float64)

    def reset(self) -> None:
        """Forward the episode reset to the served policy."""
        self._call({"type": "reset"})

    def close(self) -> None:
        """Close the connection."""
        self._ws.close()
