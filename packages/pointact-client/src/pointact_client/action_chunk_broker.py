"""Turns a chunk-predicting policy into a per-step one: ask the server every ``replan_every`` steps."""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np


class _ChunkPolicy(Protocol):
    def infer(self, obs: dict) -> dict: ...


class ActionChunkBroker:
    """Replays the predicted action chunk one step at a time, replanning every ``replan_every`` steps.

    ``infer(obs)`` returns ``{"actions": (A,) float32, "chunk_step": int, "replanned": bool,
    "server_timing": dict}``: on steps ``0, k, 2k, ...`` (k = ``replan_every``) it sends ``obs`` to
    the policy and takes step 0 of the new chunk ``(H, A)``; in between it returns the next row of
    the last chunk without any network traffic (``obs`` is then unused). ``k`` must not exceed the
    chunk length H (checked on the first reply). The paper's LIBERO protocol replans every 8 steps.
    """

    def __init__(self, policy: _ChunkPolicy, replan_every: int) -> None:
        if not isinstance(replan_every, int) or replan_every < 1:
            raise ValueError(f"replan_every must be an int >= 1, got {replan_every!r}")
        self._policy = policy
        self.replan_every = replan_every
        self._chunk: np.ndarray | None = None
        self._timing: dict[str, Any] = {}
        self._step = 0

    def reset(self) -> None:
        """Drop the current chunk: the next ``infer`` asks the policy again."""
        self._chunk = None
        self._step = 0

    def infer(self, obs: dict) -> dict:
        replanned = False
        if self._chunk is None:
            reply = self._policy.infer(obs)
            if "actions" not in reply:
                raise ValueError(f"policy reply has no 'actions' key (keys: {sorted(reply)})")
            chunk = np.asarray(reply["actions"], dtype=np.float32)
            if chunk.ndim != 2:
                raise ValueError(f"policy reply 'actions' must be an (H, A) chunk, got shape {chunk.shape}")
            if self.replan_every > chunk.shape[0]:
                raise ValueError(
                    f"replan_every={self.replan_every} exceeds the chunk length H={chunk.shape[0]}; "
                    f"use replan_every <= {chunk.shape[0]}"
                )
            self._chunk, self._step, replanned = chunk, 0, True
            self._timing = dict(reply.get("server_timing", {}))
        out = {
            "actions": self._chunk[self._step],
            "chunk_step": self._step,
            "replanned": replanned,
            "server_timing": self._timing,
        }
        self._step += 1
        if self._step >= self.replan_every:
            self._chunk = None
        return out
