"""Websocket policy server on the openpi wire protocol.

Per connection (as ``openpi.serving.websocket_policy_server``):

1. the server sends one binary msgpack frame with the metadata (``PolicyRunner.metadata()`` plus
   the protocol version and frame limit);
2. for each binary request frame — one raw observation, ``pointact.serve.schema`` — it replies
   with one binary frame ``{"actions": float32 (H, A) robot units, "server_timing": {"infer_ms",
   "prev_total_ms"}, "policy_timing": {...}}``;
3. a request that cannot be served gets a text frame with the message (for unexpected errors,
   the traceback), then the server closes that connection (code 1007 for invalid requests, 1011
   for internal errors). Other connections are not affected.

A request ``{"__ctrl__": "reset"}`` calls ``PolicyRunner.reset`` and is acknowledged with
``{"__ack__": "reset"}``; other ``__ctrl__`` values are acknowledged with ``"ignored"``. These control
frames are pointact's extension of openpi's protocol: the metadata lists them under
``pointact_extensions`` (``["reset"]``), and ``pointact_client`` sends them only to a server that does.

Inference runs in one worker thread (the model is never entered concurrently); decoding,
validation and encoding run in a small pool of their own (``ServerConfig.codec_threads``), so the event loop keeps serving
handshakes, pings and ``GET /healthz`` (HTTP 200) while a model step runs. Frames over
``ServeLimits.max_frame_bytes`` are refused by the websocket layer (close code 1009) before they
are buffered; each connection buffers at most ``ServerConfig.max_queued_frames`` frames beyond
the one being served (then TCP backpressure holds the client), and a connection that sends no
frame for ``ServerConfig.idle_timeout_s`` is closed (code 1001). A policy that produces NaN or
inf actions never has them sent: the client gets an error frame (close 1011). With an API key set, handshakes without ``Authorization: Api-Key <key>`` get HTTP
401. The default bind address is 127.0.0.1 (this machine only). Nothing is ever unpickled.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import hmac
import http
import json
import logging
import os
import signal
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pointact.client import msgpack_numpy
from pointact.client.websocket_client_policy import EXTENSIONS_KEY, RESET
from pointact.serve.runner import NonFiniteActionsError, PolicyRunner
from pointact.serve.schema import ObservationError, ServeLimits, validate_observation

logger = logging.getLogger(__name__)

PROTOCOL = "openpi-websocket-msgpack-numpy/1"
#: The extensions of openpi's protocol this server understands, advertised in its metadata.
EXTENSIONS = (RESET,)


@dataclass(frozen=True)
class ServerConfig:
    """How the server listens.

    ``host``: bind address (default 127.0.0.1: only this machine; ``0.0.0.0`` exposes it to the
    network — then set ``api_key``); ``port``: TCP port (0 picks a free one); ``api_key``: when set,
    handshakes must carry ``Authorization: Api-Key <key>``; ``max_connections``: concurrent clients
    (more get HTTP 503); ``send_tracebacks``: include the server traceback in error frames for
    unexpected errors (openpi does; turn off when clients are untrusted); ``idle_timeout_s``:
    close a connection that sends no request for this many seconds (``None`` = never);
    ``max_queued_frames``: request frames a connection may have buffered while one is being
    served (memory per connection <= (1 + max_queued_frames) x ``limits.max_frame_bytes``, plus
    the decoded copy of the frame being served); ``codec_threads``: threads that decode,
    validate and encode frames for all connections together (at most this many frames are
    being decoded at once, whatever the number of clients).
    """

    host: str = "127.0.0.1"
    port: int = 8000
    api_key: str | None = None
    limits: ServeLimits = field(default_factory=ServeLimits)
    max_connections: int = 16
    send_tracebacks: bool = True
    idle_timeout_s: float | None = 600.0
    max_queued_frames: int = 1
    codec_threads: int = 2

    def __post_init__(self) -> None:
        if not isinstance(self.host, str) or not self.host:
            raise ValueError(f"host must be a non-empty string such as '127.0.0.1', got {self.host!r}")
        if not isinstance(self.port, int) or not 0 <= self.port < 65536:
            raise ValueError(f"port must be an int in 0..65535 (0 = any free port), got {self.port!r}")
        if self.api_key is not None and (not isinstance(self.api_key, str) or len(self.api_key) < 8):
            raise ValueError("api_key must be a string of at least 8 characters (or None for no key)")
        if not isinstance(self.max_connections, int) or self.max_connections < 1:
            raise ValueError(f"max_connections must be an int >= 1, got {self.max_connections!r}")
        idle = self.idle_timeout_s
        if idle is not None and (isinstance(idle, bool) or not isinstance(idle, int | float) or not 0 < idle < float("inf")):
            raise ValueError(f"idle_timeout_s must be a positive number of seconds or None (never), got {idle!r}")
        if isinstance(self.codec_threads, bool) or not isinstance(self.codec_threads, int) or self.codec_threads < 1:
            raise ValueError(f"codec_threads must be an int >= 1, got {self.codec_threads!r}")
        if isinstance(self.max_queued_frames, bool) or not isinstance(self.max_queued_frames, int) or self.max_queued_frames < 1:
            raise ValueError(f"max_queued_frames must be an int >= 1, got {self.max_queued_frames!r}")


def _version() -> str:
    from pointact import __version__

    return __version__


class PolicyServer:
    """Serves a :class:`PolicyRunner` to any number of websocket clients.

    ``serve_forever()`` blocks until SIGINT/SIGTERM; ``await serve(stop_event)`` is the async form.
    """

    def __init__(self, runner: PolicyRunner, config: ServerConfig | None = None) -> None:
        self.runner = runner
        self.config = config or ServerConfig()
        self._decode_limits = msgpack_numpy.DecodeLimits(max_array_bytes=self.config.limits.max_frame_bytes)
        self._metadata = {
            **runner.metadata(),
            "protocol": PROTOCOL,
            "server": f"pointact {_version()}",
            "max_frame_bytes": self.config.limits.max_frame_bytes,
            EXTENSIONS_KEY: list(EXTENSIONS),
        }
        self._metadata_frame = msgpack_numpy.packb(self._metadata)
        self._model_lock = threading.Lock()
        self._model_executor: concurrent.futures.ThreadPoolExecutor | None = None
        self._codec_executor: concurrent.futures.ThreadPoolExecutor | None = None
        self._connections: set[Any] = set()
        self.bound_port: int | None = None
        self.requests_served = 0

    @property
    def metadata(self) -> dict[str, Any]:
        """The metadata frame every connection gets first (a copy)."""
        return dict(self._metadata)

    # -- handshake -------------------------------------------------------------------------------
    def _process_request(self, connection, request):
        if request.path.split("?", 1)[0] == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        key = self.config.api_key
        if key is not None:
            given = request.headers.get("Authorization", "")
            if not hmac.compare_digest(given.encode(), f"Api-Key {key}".encode()):
                logger.warning("refused %s: missing or wrong API key", connection.remote_address)
                return connection.respond(
                    http.HTTPStatus.UNAUTHORIZED,
                    "missing or wrong API key; send the header 'Authorization: Api-Key <key>'\n",
                )
        if len(self._connections) >= self.config.max_connections:
            logger.warning("refused %s: %d clients already connected", connection.remote_address, len(self._connections))
            return connection.respond(
                http.HTTPStatus.SERVICE_UNAVAILABLE, f"server full ({self.config.max_connections} clients); retry later\n"
            )
        return None

    # -- per-request work (worker threads) -------------------------------------------------------
    def _decode(self, frame: bytes) -> dict:
        obs = msgpack_numpy.unpackb(frame, self._decode_limits)
        if isinstance(obs, dict) and "__ctrl__" in obs:
            return obs
        request_id = obs.get("request_id") if isinstance(obs, dict) else None
        if request_id is not None and (isinstance(request_id, bool) or not isinstance(request_id, int | str)
                                       or len(str(request_id)) > 64):
            raise ObservationError(f"'request_id' must be an int or a string of <= 64 characters, got {request_id!r}")
        clean = validate_observation(obs, self.runner.spec, self.config.limits)
        if request_id is not None:  # echoed in the reply so async clients can detect stale / reordered replies
            clean["request_id"] = request_id
        return clean

    def _infer(self, obs: dict) -> tuple[dict, float]:
        with self._model_lock:
            start = time.perf_counter()
            reply = self.runner.infer(obs)
            infer_ms = (time.perf_counter() - start) * 1e3
        if not isinstance(reply, dict) or "actions" not in reply:
            raise RuntimeError("PolicyRunner.infer must return a dict with an 'actions' array")
        reply["actions"] = self.runner.check_actions(reply["actions"])
        return reply, infer_ms

    def _reset(self) -> None:
        with self._model_lock:
            self.runner.reset()

    # -- connection ------------------------------------------------------------------------------
    async def _send_error(self, ws, message: str, code: int, reason: str) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            await ws.send(message)
            await ws.close(code=code, reason=reason)
        except ConnectionClosed:
            pass

    async def _handler(self, ws) -> None:
        from websockets.exceptions import ConnectionClosed
        from websockets.frames import CloseCode

        loop = asyncio.get_running_loop()
        peer = ws.remote_address
        self._connections.add(ws)
        logger.info("client %s connected (%d open)", peer, len(self._connections))
        prev_total_ms: float | None = None
        try:
            await ws.send(self._metadata_frame)
            while True:
                try:
                    frame = await asyncio.wait_for(ws.recv(), self.config.idle_timeout_s)
                except TimeoutError:
                    logger.info("closing idle client %s (no request for %g s)", peer, self.config.idle_timeout_s)
                    await ws.close(code=CloseCode.GOING_AWAY, reason=f"idle for {self.config.idle_timeout_s:g} s; reconnect")
                    break
                start = time.monotonic()
                if isinstance(frame, str):
                    raise ObservationError("requests must be binary msgpack frames, got a text frame")
                request = await loop.run_in_executor(self._codec_executor, self._decode, frame)
                del frame  # the raw bytes are not needed once decoded (memory per connection)
                if "__ctrl__" in request:
                    ctrl = request["__ctrl__"]
                    if not isinstance(ctrl, str):
                        raise ObservationError(f"'__ctrl__' must be a string such as 'reset', got {type(ctrl).__name__}")
                    if ctrl == "reset":
                        await loop.run_in_executor(self._model_executor, self._reset)
                    await ws.send(msgpack_numpy.packb({"__ack__": ctrl if ctrl == "reset" else "ignored"}))
                    continue
                request_id = request.pop("request_id", None)
                reply, infer_ms = await loop.run_in_executor(self._model_executor, self._infer, request)
                if request_id is not None:
                    reply["request_id"] = request_id
                reply["server_timing"] = {"infer_ms": infer_ms}
                if prev_total_ms is not None:
                    reply["server_timing"]["prev_total_ms"] = prev_total_ms
                data = await loop.run_in_executor(self._codec_executor, msgpack_numpy.packb, reply)
                await ws.send(data)
                self.requests_served += 1
                prev_total_ms = (time.monotonic() - start) * 1e3
        except ConnectionClosed as err:
            rcvd = err.rcvd
            logger.info("client %s disconnected (%s)", peer, f"code {rcvd.code}" if rcvd else "no close frame")
        except (ObservationError, msgpack_numpy.DecodeError) as err:
            logger.warning("client %s sent an invalid request: %s", peer, err)
            await self._send_error(ws, f"invalid request: {err}", CloseCode.INVALID_DATA, "invalid request")
        except NonFiniteActionsError as err:
            logger.warning("refused to send non-finite actions to client %s: %s", peer, err)
            await self._send_error(ws, f"policy error: {err}", CloseCode.INTERNAL_ERROR, "non-finite actions")
        except Exception as err:
            logger.exception("inference failed for client %s", peer)
            message = traceback.format_exc() if self.config.send_tracebacks else f"{type(err).__name__}: {err}"
            await self._send_error(
                ws, message, CloseCode.INTERNAL_ERROR, "Internal server error. Traceback in previous frame."
            )
        finally:
            self._connections.discard(ws)

    # -- lifecycle -------------------------------------------------------------------------------
    async def serve(
        self, stop: asyncio.Event | None = None, on_ready: Callable[[str, int], None] | None = None
    ) -> None:
        """Listen until ``stop`` is set (forever when ``None``); ``on_ready(host, port)`` once bound."""
        from pointact.registry import require_extra

        serve = require_extra("websockets.asyncio.server", "serve", "the policy server (websockets)").serve

        stop = stop or asyncio.Event()
        self._model_executor = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="pointact-infer")
        self._codec_executor = concurrent.futures.ThreadPoolExecutor(
            max_workers=self.config.codec_threads, thread_name_prefix="pointact-codec"
        )
        try:
            async with serve(
                self._handler,
                self.config.host,
                self.config.port,
                compression=None,
                max_size=self.config.limits.max_frame_bytes,
                # websockets pauses reading once more than `high` frames wait, resumes when none do
                max_queue=(self.config.max_queued_frames - 1, 0),
                process_request=self._process_request,
            ) as server:
                self.bound_port = next(iter(server.sockets)).getsockname()[1]
                logger.info(
                    "serving %s on ws://%s:%d (api key %s, health at /healthz)",
                    self._metadata["policy_type"], self.config.host, self.bound_port,
                    "required" if self.config.api_key else "off",
                )
                if on_ready is not None:
                    on_ready(self.config.host, self.bound_port)
                await stop.wait()
                logger.info("shutting down: closing %d connections", len(self._connections))
                server.close(close_connections=True)
                await server.wait_closed()
        finally:
            self._model_executor.shutdown(wait=True, cancel_futures=True)
            self._codec_executor.shutdown(wait=True, cancel_futures=True)
            self._model_executor = self._codec_executor = None
        logger.info("server stopped after %d requests", self.requests_served)

    def serve_forever(self, ready_file: str | os.PathLike | None = None) -> None:
        """Block serving until SIGINT or SIGTERM, then close all connections and return.

        ``ready_file``: once listening, write ``{"host", "port", "pid"}`` JSON there (atomically), so
        a parent process started with ``port=0`` learns the port.
        """

        def on_ready(host: str, port: int) -> None:
            if ready_file is not None:
                path = Path(ready_file)
                tmp = path.with_name(path.name + ".tmp")
                tmp.write_text(json.dumps({"host": host, "port": port, "pid": os.getpid()}))
                tmp.replace(path)

        async def main() -> None:
            stop = asyncio.Event()
            loop = asyncio.get_running_loop()
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, stop.set)
            try:
                await self.serve(stop, on_ready)
            finally:
                for sig in (signal.SIGINT, signal.SIGTERM):
                    loop.remove_signal_handler(sig)

        asyncio.run(main())
