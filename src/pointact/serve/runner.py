"""``PolicyRunner``: what the server serves — raw observation in, action chunk out.

The transport (``pointact.serve.server``) knows only this interface, so anything that maps a
validated raw observation (``pointact.serve.schema``) to an ``(H, A)`` chunk can be served.
:class:`CallableRunner` wraps a plain function; ``pointact.serve.pointact_runner`` wraps a
checkpoint directory.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from pointact.serve.schema import ObservationSpec


@dataclass(frozen=True)
class RunnerInfo:
    """Facts about the served policy, sent to each client in the metadata frame.

    ``chunk_size`` H and ``action_dim`` A give the reply's ``actions`` shape ``(H, A)``;
    ``n_action_steps`` is how many steps of a chunk the policy was trained to execute before
    replanning (a sensible ``ActionChunkBroker(replan_every=...)``).
    """

    policy_type: str
    action_dim: int
    chunk_size: int
    n_action_steps: int

    def __post_init__(self) -> None:
        for name in ("action_dim", "chunk_size", "n_action_steps"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"RunnerInfo.{name} must be a positive int, got {value!r}")
        if self.n_action_steps > self.chunk_size:
            raise ValueError(f"n_action_steps ({self.n_action_steps}) must be <= chunk_size ({self.chunk_size})")


class PolicyRunner(ABC):
    """A served policy. ``infer`` is called from one worker thread at a time (the server serialises it)."""

    info: RunnerInfo
    spec: ObservationSpec

    @abstractmethod
    def infer(self, obs: dict) -> dict:
        """Validated raw observation -> ``{"actions": float32 (H, A) robot units, "policy_timing": {...}}``."""

    def reset(self) -> None:  # noqa: B027 - optional hook, stateless runners need nothing
        """A client starts a new episode (drop per-episode state, if any)."""

    def metadata(self) -> dict[str, Any]:
        """The metadata frame (msgpack-able)."""
        return {
            "policy_type": self.info.policy_type,
            "action_dim": self.info.action_dim,
            "chunk_size": self.info.chunk_size,
            "n_action_steps": self.info.n_action_steps,
            "action_units": "robot (unnormalised)",
            "observation_schema": self.spec.describe(),
        }

    def check_actions(self, actions: Any) -> np.ndarray:
        """``actions`` as float32 ``(H, A)``; raises if the policy returned something else."""
        arr = np.asarray(actions, dtype=np.float32)
        expected = (self.info.chunk_size, self.info.action_dim)
        if arr.shape != expected:
            raise RuntimeError(f"policy returned actions of shape {arr.shape}, its metadata promises {expected}")
        return np.ascontiguousarray(arr)


class CallableRunner(PolicyRunner):
    """Serves ``fn(obs) -> (H, A)`` array-like (e.g. a small torch module wrapped in a function)."""

    def __init__(self, fn: Callable[[dict], Any], info: RunnerInfo, spec: ObservationSpec) -> None:
        self._fn, self.info, self.spec = fn, info, spec

    def infer(self, obs: dict) -> dict:
        start = time.perf_counter()
        actions = self.check_actions(self._fn(obs))
        return {"actions": actions, "policy_timing": {"predict_ms": (time.perf_counter() - start) * 1e3}}
