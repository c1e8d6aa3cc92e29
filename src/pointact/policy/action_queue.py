"""Per-environment queues of the actions left from each environment's last action chunk.

``Policy.select_action`` and :class:`pointact.data.processor.CheckpointPolicy` keep one
:class:`ActionQueue`: environment ``i`` gets a new chunk (of which the first ``n_action_steps``
actions are queued) only when its own queue is empty, so a batch of environments whose episodes
started at different times, or ended early, is served correctly. Torch-free: rows are whatever
the caller queues (tensors or arrays).
"""

from __future__ import annotations

import collections
from collections.abc import Sequence
from typing import Any

__all__ = ["ActionQueue"]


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
