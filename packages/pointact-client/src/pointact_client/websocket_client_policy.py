"""Blocking websocket client for a policy server speaking the openpi protocol.

Protocol (same as ``openpi_client.WebsocketClientPolicy``): after the handshake the server sends
one binary metadata frame; then each binary observation frame the client sends is answered by
one binary frame with the action chunk (``{"actions": (H, A) float32, "server_timing": {...}}``),
or by a text frame with an error message, after which the server closes the connection.

Extensions beyond openpi's protocol (today one: ``"reset"``, a ``{"__ctrl__": "reset"}`` frame answered
with ``{"__ack__": "reset"}``) are sent only to a server whose metadata lists them under
:data:`EXTENSIONS_KEY` (``pointact serve`` does). openpi's own server knows none: it would hand such a
frame to its policy as an observation, so to it ``reset()`` sends nothing, as openpi's client does.
"""

from __future__ import annotations

import inspect
import logging
import time
from typing import Any

import numpy as np
import websockets.exceptions
import websockets.sync.client

from pointact_client import msgpack_numpy

logger = logging.getLogger(__name__)

# Keyword arguments only some websockets versions take: no proxy (>= 15 honours $HTTP_PROXY by
# default; a policy server is reached directly) and, for >= 17, opting into a plain connection
# object instead of a context manager.
_CONNECT_PARAMS = inspect.signature(websockets.sync.client.connect).parameters
_CONNECT_KW = {k: v for k, v in (("proxy", None), ("legacy", True)) if k in _CONNECT_PARAMS}


#: The server metadata key listing the protocol extensions a server understands (e.g. ``["reset"]``).
EXTENSIONS_KEY = "pointact_extensions"
#: The extension a ``{"__ctrl__": "reset"}`` frame needs.
RESET = "reset"


def _close_detail(err: websockets.exceptions.ConnectionClosed) -> str:
    rcvd = err.rcvd
    return f"code {rcvd.code}: {rcvd.reason}" if rcvd is not None else "no close frame"


class ServerError(RuntimeError):
    """The server answered with an error frame, or closed the connection instead of answering."""


class AuthenticationError(ServerError):
    """The server refused the handshake (HTTP 401/403): pass the right ``api_key``."""


class WebsocketClientPolicy:
    """Talks to a policy server: ``infer(obs) -> {"actions": (H, A), ...}``.

    Args:
        host: host name or address, or a full ``ws://host:port`` URI.
        port: TCP port (omit when ``host`` is a URI that contains it).
        api_key: sent as ``Authorization: Api-Key <key>`` when the server requires one.
        wait_timeout_s: how long to keep retrying while the server is not up yet (``None``: forever,
            as openpi does). Raises ``TimeoutError`` when it runs out.
        max_frame_bytes: the largest reply frame accepted (``None``: unbounded, as openpi does).
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int | None = None,
        api_key: str | None = None,
        *,
        wait_timeout_s: float | None = 30.0,
        max_frame_bytes: int | None = None,
    ) -> None:
        if port is not None and not (0 < int(port) < 65536):
            raise ValueError(f"port must be in 1..65535, got {port}")
        self._uri = host if host.startswith(("ws://", "wss://")) else f"ws://{host}"
        if port is not None:
            self._uri += f":{int(port)}"
        self._api_key = api_key
        self._max_frame_bytes = max_frame_bytes
        self._packer = msgpack_numpy.Packer()
        self._ws, self._server_metadata = self._wait_for_server(wait_timeout_s)

    @property
    def uri(self) -> str:
        return self._uri

    def get_server_metadata(self) -> dict:
        """The metadata frame the server sent on connect (policy type, action dim, schema, ...)."""
        return self._server_metadata

    def supports(self, extension: str) -> bool:
        """Whether the server's metadata lists ``extension`` (e.g. ``"reset"``) under :data:`EXTENSIONS_KEY`."""
        meta = self._server_metadata
        listed = meta.get(EXTENSIONS_KEY) if isinstance(meta, dict) else None
        return isinstance(listed, list | tuple) and extension in listed

    def _wait_for_server(self, wait_timeout_s: float | None):
        headers = {"Authorization": f"Api-Key {self._api_key}"} if self._api_key else None
        deadline = None if wait_timeout_s is None else time.monotonic() + wait_timeout_s
        logger.info("connecting to policy server at %s", self._uri)
        while True:
            try:
                conn = websockets.sync.client.connect(
                    self._uri,
                    compression=None,
                    max_size=self._max_frame_bytes,
                    additional_headers=headers,
                    **_CONNECT_KW,
                )
            except websockets.exceptions.InvalidStatus as err:
                status = err.response.status_code
                if status in (401, 403):
                    raise AuthenticationError(
                        f"server at {self._uri} refused the connection (HTTP {status}); "
                        "pass the server's key as api_key=..."
                    ) from err
                raise ServerError(f"server at {self._uri} refused the handshake with HTTP {status}") from err
            except (ConnectionRefusedError, TimeoutError, OSError) as err:
                if deadline is not None and time.monotonic() > deadline:
                    raise TimeoutError(
                        f"no policy server answered at {self._uri} within {wait_timeout_s} s ({err}); "
                        "start it with `pointact serve CHECKPOINT --port PORT`"
                    ) from err
                logger.debug("still waiting for the server at %s ...", self._uri)
                time.sleep(0.25)
                continue
            try:
                metadata = self._recv(conn, timeout_s=30.0)
                if not isinstance(metadata, dict):
                    raise ServerError(f"the server at {self._uri} sent a malformed metadata frame: expected a dict, "
                                      f"got {type(metadata).__name__}; is it a pointact / openpi policy server?")
            except BaseException:
                conn.close()
                raise
            return conn, metadata

    def _recv(self, conn, timeout_s: float | None) -> Any:
        try:
            frame = conn.recv(timeout=timeout_s)
        except websockets.exceptions.ConnectionClosed as err:
            raise ServerError(f"server closed the connection ({_close_detail(err)})") from err
        if isinstance(frame, str):
            raise ServerError(f"error in policy server:\n{frame}")
        try:
            return msgpack_numpy.unpackb(frame)
        except msgpack_numpy.DecodeError as err:
            raise ServerError(f"the server at {self._uri} sent a frame that is not msgpack-numpy ({err}); "
                              "is it a pointact / openpi policy server?") from err

    def _check_reply(self, reply: Any, control: bool) -> dict:
        """A reply is a dict: ``{"__ack__": str}`` for a control request, else with ``"actions"`` a
        finite (H, A) float array; anything else is a :class:`ServerError` naming what is wrong."""
        where = f"the server at {self._uri} sent a malformed reply"
        if not isinstance(reply, dict):
            raise ServerError(f"{where}: expected a dict, got {type(reply).__name__}")
        if control:
            if not isinstance(reply.get("__ack__"), str):
                raise ServerError(f"{where} to a control request: expected {{'__ack__': str}}, got keys {sorted(map(str, reply))}")
            return reply
        actions = reply.get("actions")
        if not isinstance(actions, np.ndarray):
            raise ServerError(f"{where}: 'actions' must be an array, got "
                              f"{'no actions' if actions is None else type(actions).__name__} (keys {sorted(map(str, reply))})")
        if actions.ndim != 2 or actions.shape[0] < 1 or actions.shape[1] < 1 or actions.dtype.kind != "f":
            raise ServerError(f"{where}: 'actions' must be a (H, A) float array, got dtype {actions.dtype} shape {actions.shape}")
        if not np.isfinite(actions).all():
            raise ServerError(f"{where}: 'actions' holds NaN or inf")
        return reply

    def infer(self, obs: dict, timeout_s: float | None = None) -> dict:
        """Send one raw observation (see ``pointact.serve.schema``), return the server's reply.

        Raises :class:`ServerError` with the server's message when the request was refused (the
        server then closes this connection, so make a new client to continue), or when the reply is
        not a valid answer (not msgpack-numpy, no finite (H, A) ``actions``).
        """
        data = self._packer.pack(obs)
        try:
            self._ws.send(data)
        except websockets.exceptions.ConnectionClosed as err:
            raise ServerError(
                f"server closed the connection ({_close_detail(err)}); make a new client to continue"
            ) from err
        return self._check_reply(self._recv(self._ws, timeout_s), control="__ctrl__" in obs)

    def reset(self) -> None:
        """Tell the server a new episode starts (policies with an internal queue clear it), if it understands
        that (:meth:`supports` ``("reset")``); to any other server (openpi's) nothing is sent."""
        if not self.supports(RESET):
            logger.debug("server at %s does not advertise %r in %r: reset is local only", self._uri, RESET,
                         EXTENSIONS_KEY)
            return
        try:
            self._ws.send(self._packer.pack({"__ctrl__": RESET}))
        except websockets.exceptions.ConnectionClosed as err:
            raise ServerError(
                f"server closed the connection ({_close_detail(err)}); make a new client to continue"
            ) from err
        reply = self._recv(self._ws, timeout_s=30.0)
        if not (isinstance(reply, dict) and reply.get("__ack__") == RESET):
            raise ServerError(f"server at {self._uri} answered the reset control with {reply!r}, not its ack")

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> WebsocketClientPolicy:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
