"""Asynchronous chunk execution: the next chunk is computed while the current one executes.

Synchronous execution (:class:`~pointact_client.ActionChunkBroker`) stops the robot for every
round trip: execute k rows, send the observation, *wait*, execute k rows, ... Here the request for
the next chunk goes out at row ``request_at`` of the current one (from a background thread that
owns the connection), the robot keeps executing the current chunk, and the reply is taken up as
soon as it arrives:

- **latency compensation**: a chunk predicted from the observation of step ``t0`` is executed
  from row ``t - t0`` at step ``t`` (its rows are meant for steps ``t0, t0 + 1, ...``);
- **overlap**: ``"switch"`` takes the new chunk at once; ``"blend"`` mixes the rows both chunks
  have for the next ``len(blend_weights)`` steps, ``a = w_i * new + (1 - w_i) * old``;
- **staleness bound**: a row more than ``max_staleness`` steps after its observation is never
  executed: the broker waits for the pending reply instead (the robot holds, as in synchronous
  mode); a reply that arrives with no usable row left is discarded and a fresh request is sent;
- **request ids**: each request carries ``request_id``. The background thread makes one round trip
  at a time on the connection (the protocol answers frames in order), so each reply is paired with
  the request it answers; a server that echoes the id (``pointact serve`` does) is also held to it,
  while openpi's own server, which echoes nothing, is paired by the round trip alone. A reply that is
  not the one awaited (a request abandoned on ``reset``, or an echoed id that differs) is counted in
  ``stats["discarded_mismatched"]`` and never executed.

This is the scheme of openpi's and LeRobot's asynchronous inference (chunk requested before the
queue runs dry, overlapping chunks aggregated), written for this protocol.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass
from typing import Any, Literal, Protocol

import numpy as np

logger = logging.getLogger(__name__)

__all__ = ["AsyncChunkBroker", "AsyncConfig"]


class _ChunkPolicy(Protocol):
    def infer(self, obs: dict) -> dict: ...


@dataclass(frozen=True)
class AsyncConfig:
    """How :class:`AsyncChunkBroker` overlaps inference with execution.

    Attributes:
        request_at: row of the executing chunk (0-based, counted from the chunk's observation step)
            at which the next chunk is requested; ``H - request_at`` rows are left to hide the round trip.
        overlap: ``"switch"`` (new chunk replaces the old one on arrival) or ``"blend"``.
        blend_weights: weights of the new chunk over the first overlapping steps (``"blend"``),
            each in [0, 1]; afterwards the new chunk alone.
        max_staleness: the largest row index (steps since the chunk's observation) ever executed;
            ``None`` = the chunk length - 1 (any row of the chunk).
        reply_timeout_s: how long to wait for a reply when the robot must hold; ``TimeoutError`` after.
    """

    request_at: int = 4
    overlap: Literal["switch", "blend"] = "switch"
    blend_weights: tuple[float, ...] = (0.25, 0.5, 0.75)
    max_staleness: int | None = None
    reply_timeout_s: float = 30.0

    def __post_init__(self) -> None:
        if isinstance(self.request_at, bool) or not isinstance(self.request_at, int) or self.request_at < 0:
            raise ValueError(f"request_at must be an int >= 0 (a chunk row), got {self.request_at!r}")
        if self.overlap not in ("switch", "blend"):
            raise ValueError(f"overlap must be 'switch' or 'blend', got {self.overlap!r}")
        weights = tuple(float(w) for w in self.blend_weights)
        if not all(0.0 <= w <= 1.0 for w in weights):
            raise ValueError(f"blend_weights must lie in [0, 1], got {self.blend_weights!r}")
        object.__setattr__(self, "blend_weights", weights)
        if self.max_staleness is not None and (not isinstance(self.max_staleness, int) or self.max_staleness < 0):
            raise ValueError(f"max_staleness must be None or an int >= 0 (steps), got {self.max_staleness!r}")
        if not self.reply_timeout_s > 0:
            raise ValueError(f"reply_timeout_s must be > 0, got {self.reply_timeout_s}")


@dataclass
class _Chunk:
    rows: np.ndarray  # (H, A) float32
    origin: int  # step of the observation it was predicted from
    request_id: int


class AsyncChunkBroker:
    """Per-step actions from a chunk policy, with the next chunk requested ahead (see the module docstring).

    ``infer(obs)`` at every control step returns ``{"actions": (A,) float32, "chunk_step": int (row
    executed = steps since that chunk's observation), "replanned": bool (a new chunk was taken up
    this step), "waited_s": float (time the call blocked on the server), "request_id": int}``.
    ``stats`` counts requests, switches, holds, waiting time and discarded replies. Call
    :meth:`reset` between episodes and :meth:`close` at the end (or use it as a context manager).

    The wrapped ``policy`` (e.g. :class:`~pointact_client.WebsocketClientPolicy`) is used from one
    background thread only; ``policy.reset()`` (if any) goes through the same thread.
    """

    def __init__(self, policy: _ChunkPolicy, config: AsyncConfig | None = None) -> None:
        self._policy = policy
        self.config = config or AsyncConfig()
        self._requests: queue.Queue = queue.Queue()
        self._replies: queue.Queue = queue.Queue()
        self._next_id = 0
        self._worker = threading.Thread(target=self._work, name="pointact-async-broker", daemon=True)
        self._closed = False
        self._worker.start()
        self.stats: dict[str, float] = {}
        self._clear_episode()

    # -- background thread: owns the connection ---------------------------------------------------
    def _work(self) -> None:
        while True:
            job = self._requests.get()
            if job is None:
                return
            kind, request_id, payload = job
            try:
                if kind == "reset":
                    if hasattr(self._policy, "reset"):
                        self._policy.reset()
                    reply: Any = {"__ack__": "reset"}
                else:
                    reply = self._policy.infer(payload)
            except BaseException as err:  # handed to the control thread, raised there
                reply = err
            self._replies.put((kind, request_id, reply))

    def _clear_episode(self) -> None:
        self._step = 0
        self._chunk: _Chunk | None = None
        self._old: _Chunk | None = None  # the chunk being blended out
        self._blend_start = 0
        self._pending: tuple[int, int] | None = None  # (request_id, origin step)
        self.stats = {"requests": 0, "switches": 0, "holds": 0, "wait_s": 0.0, "discarded_stale": 0,
                      "discarded_mismatched": 0}  # fmt: skip

    # -- control thread ---------------------------------------------------------------------------
    def _send(self, obs: dict) -> None:
        self._next_id += 1
        self._pending = (self._next_id, self._step)
        self._requests.put(("infer", self._next_id, {**obs, "request_id": self._next_id}))
        self.stats["requests"] += 1

    def _take_reply(self, block: bool) -> _Chunk | None:
        """The awaited chunk if it has arrived (waiting for it when ``block``); other replies are discarded."""
        deadline = time.monotonic() + self.config.reply_timeout_s
        while self._pending is not None:
            timeout = max(deadline - time.monotonic(), 0.0) if block else 0.0
            try:
                kind, sent_id, reply = self._replies.get(timeout=timeout) if block else self._replies.get_nowait()
            except queue.Empty:
                if block:
                    raise TimeoutError(
                        f"no reply to request {self._pending[0]} within {self.config.reply_timeout_s} s; "
                        "is the server up? raise AsyncConfig.reply_timeout_s for slow policies"
                    ) from None
                return None
            if isinstance(reply, BaseException):
                raise reply
            if kind == "reset":
                continue
            # the id the server echoed, else (openpi's server) the id of the round trip that brought it
            echoed = reply.get("request_id", sent_id) if isinstance(reply, dict) else sent_id
            want_id, origin = self._pending
            if echoed != want_id or sent_id != want_id:
                self.stats["discarded_mismatched"] += 1
                logger.warning("discarded a reply to request %s while waiting for %s (stale or reordered)",
                               echoed, want_id)
                continue
            self._pending = None
            rows = np.asarray(reply["actions"], dtype=np.float32)
            if rows.ndim != 2:
                raise ValueError(f"policy reply 'actions' must be an (H, A) chunk, got shape {rows.shape}")
            if self.config.request_at >= rows.shape[0]:
                raise ValueError(
                    f"AsyncConfig.request_at={self.config.request_at} must be < the chunk length H={rows.shape[0]}"
                )
            return _Chunk(rows, origin, want_id)
        return None

    def _limit(self, chunk: _Chunk) -> int:
        """The last row of ``chunk`` that may be executed."""
        last = chunk.rows.shape[0] - 1
        return last if self.config.max_staleness is None else min(last, self.config.max_staleness)

    def _adopt(self, new: _Chunk) -> bool:
        """Take up ``new`` at the current step; False (discarded) when none of its rows is usable any more."""
        if self._step - new.origin > self._limit(new):
            self.stats["discarded_stale"] += 1
            logger.warning("discarded chunk %d: it arrived %d steps after its observation (limit %d)",
                           new.request_id, self._step - new.origin, self._limit(new))
            return False
        if self.config.overlap == "blend" and self._chunk is not None:
            self._old, self._blend_start = self._chunk, self._step
        self._chunk = new
        self.stats["switches"] += 1
        return True

    def infer(self, obs: dict) -> dict:
        """The action for this control step (``obs`` = the current raw observation)."""
        if self._closed:
            raise RuntimeError("the broker is closed; make a new one")
        waited, replanned = 0.0, False
        arrived = self._take_reply(block=False)
        if arrived is not None:
            replanned = self._adopt(arrived)
        # hold (block) while the current chunk has no executable row for this step
        while self._chunk is None or self._step - self._chunk.origin > self._limit(self._chunk):
            if self._pending is None:
                self._send(obs)
            if self._chunk is not None:
                self.stats["holds"] += 1
            start = time.perf_counter()
            arrived = self._take_reply(block=True)
            waited += time.perf_counter() - start
            replanned = self._adopt(arrived) or replanned
        chunk = self._chunk
        row = self._step - chunk.origin
        action = chunk.rows[row]
        if self._old is not None:
            i = self._step - self._blend_start
            old_row = self._step - self._old.origin
            if i < len(self.config.blend_weights) and old_row < self._old.rows.shape[0]:
                w = self.config.blend_weights[i]
                action = w * action + (1.0 - w) * self._old.rows[old_row]
            else:
                self._old = None
        if self._pending is None and row >= self.config.request_at:
            self._send(obs)
        self.stats["wait_s"] += waited
        self._step += 1
        return {"actions": np.asarray(action, dtype=np.float32), "chunk_step": row, "replanned": replanned,
                "waited_s": waited, "request_id": chunk.request_id}  # fmt: skip

    def reset(self) -> None:
        """New episode: forget the chunks; a reply still in flight is discarded by its id when it comes."""
        self._clear_episode()
        self._requests.put(("reset", 0, None))

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._requests.put(None)
            self._worker.join(timeout=self.config.reply_timeout_s)

    def __enter__(self) -> AsyncChunkBroker:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
