"""Closed-loop control from action chunks: per-environment queues and the one ``select_action``.

:class:`ActionQueue` holds, per environment, the actions left from that environment's last chunk.
:class:`ChunkQueuePolicy` is the only ``select_action`` over it: environment ``i`` gets a new
chunk (of which the first ``n_action_steps`` actions are queued) only when its own queue is empty,
so a batch of environments whose episodes started at different times, or ended early, is served
correctly, and every environment that replans in a step shares one batched prediction. A loaded
checkpoint (:class:`pointact.data.inference.InferencePolicy`) and a plain chunk function
(:class:`pointact.eval.rollout.ChunkFunctionPolicy`) are its two subclasses; they differ only in
``predict``. Torch-free: chunks are float32 arrays.
"""

from __future__ import annotations

import collections
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["ActionQueue", "ChunkQueuePolicy"]


class ActionQueue:
    """``num_envs`` FIFO queues of actions plus a count of the chunks each env received."""

    def __init__(self, num_envs: int = 1, n_action_steps: int = 1) -> None:
        self.reset(num_envs, n_action_steps)

    def reset(self, num_envs: int = 1, n_action_steps: int | None = None) -> None:
        """Empty every queue; ``n_action_steps`` (kept when None) actions are queued from each chunk."""
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if n_action_steps is not None:
            if n_action_steps < 1:
                raise ValueError(f"n_action_steps must be >= 1, got {n_action_steps}")
            self.n_action_steps = int(n_action_steps)
        self._queues: list[collections.deque[Any]] = [collections.deque() for _ in range(num_envs)]
        self.chunks = [0] * num_envs

    @property
    def num_envs(self) -> int:
        return len(self._queues)

    def _check(self, env_indices: Sequence[int]) -> list[int]:
        indices = [int(i) for i in env_indices]
        bad = [i for i in indices if not 0 <= i < self.num_envs]
        if bad:
            raise ValueError(f"env indices {bad} out of range for {self.num_envs} envs; call reset(num_envs) "
                             "with the number of environments first")
        return indices

    def pending(self, env_indices: Sequence[int]) -> list[int]:
        """The envs of ``env_indices`` whose queue is empty (they need a new chunk), in the given order."""
        return [i for i in self._check(env_indices) if not self._queues[i]]

    def refill(self, env_indices: Sequence[int], chunks: Any) -> None:
        """Queue the first ``n_action_steps`` actions of ``chunks[k]`` (H, A) for env ``env_indices[k]``."""
        indices = self._check(env_indices)
        if len(chunks) != len(indices):
            raise ValueError(f"got {len(chunks)} chunks for {len(indices)} environments")
        for i, chunk in zip(indices, chunks):
            self._queues[i].clear()
            self._queues[i].extend(chunk[: self.n_action_steps])
            self.chunks[i] += 1

    def pop(self, env_indices: Sequence[int]) -> list[Any]:
        """The next action of every env of ``env_indices`` (each must have one queued)."""
        indices = self._check(env_indices)
        empty = [i for i in indices if not self._queues[i]]
        if empty:
            raise ValueError(f"envs {empty} have no queued action; refill them with a new chunk first")
        return [self._queues[i].popleft() for i in indices]


class ChunkQueuePolicy:
    """Acts for ``num_envs`` environments from per-env queues of predicted chunks.

    Subclasses implement ``predict(observations) -> float32 (B, H, A)`` (robot units, one chunk
    per observation). ``n_action_steps``: actions executed from each chunk by default;
    ``action_dim``: A when known (the width of the output before the first chunk).
    """

    def __init__(self, n_action_steps: int, action_dim: int | None = None) -> None:
        self.n_action_steps = int(n_action_steps)
        self.action_dim = action_dim
        self.action_queue = ActionQueue(1, self.n_action_steps)

    def predict(self, observations: Sequence[dict[str, Any]]) -> np.ndarray:
        """One chunk per observation, float32 ``(len(observations), H, A)`` robot units."""
        raise NotImplementedError

    def reset(self, num_envs: int = 1, n_action_steps: int | None = None) -> None:
        """New episodes in ``num_envs`` environments: empty queues; ``n_action_steps`` actions are
        executed from each chunk (None: :attr:`n_action_steps`)."""
        self.action_queue.reset(num_envs, n_action_steps or self.n_action_steps)

    def select_action(self, observations: Sequence[dict[str, Any] | None],
                      env_indices: Sequence[int] | None = None) -> np.ndarray:
        """Next action float32 ``(len(observations), A)`` of every env of ``env_indices``, from its own queue.

        ``observations[i]``: env ``i``'s raw observation; only those of envs whose queue is empty
        are read, all of them in one :meth:`predict` call, so a lazily rendered sequence renders
        only where a new chunk is needed. ``env_indices``: the envs to act for (default: the
        sequence's ``active`` envs if it has them, else every ``i`` with ``observations[i] is not
        None``); the other rows are 0.
        """
        if env_indices is None:
            active = getattr(observations, "active", None)
            env_indices = active if active is not None else [i for i, o in enumerate(observations) if o is not None]
        indices = list(env_indices)
        queue = self.action_queue
        pending = queue.pending(indices)
        if pending:  # one batched prediction for every env that needs a new chunk
            chunks = np.asarray(self.predict([observations[i] for i in pending]), np.float32)
            if chunks.ndim != 3 or chunks.shape[0] != len(pending):
                raise ValueError(f"predict must return one (H, A) chunk per observation, (B={len(pending)}, H, A); "
                                 f"got {chunks.shape}")
            queue.refill(pending, chunks)
        actions = queue.pop(indices)
        width = actions[0].shape[-1] if actions else (self.action_dim or 0)
        out = np.zeros((len(observations), width), np.float32)
        if actions:
            out[indices] = np.stack(actions)
        return out
