"""``PolicyRunner``: what the server serves — raw observation in, action chunk out.

The transport (``pointact.serve.server``) knows only this interface, so anything that maps a
validated raw observation (``pointact.serve.schema``) to an ``(H, A)`` chunk can be served.
:class:`CallableRunner` wraps a plain function; ``pointact.serve.policy_runner`` wraps a
checkpoint directory.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from pointact.serve.schema import ObservationError, ObservationSpec

#: Largest grid coordinate PTv3 serialises (``pointact.ptv3.serialization.MAX_DEPTH`` bits).
_MAX_GRID_COORD = 2**16 - 1


class NonFiniteActionsError(RuntimeError):
    """The policy produced NaN or inf actions; the server answers with an error instead of sending them."""


def check_grid_extent(coord: Any, grid_size_m: float) -> None:
    """Raise :class:`ObservationError` when a cloud ``coord (N, 3)`` metres spans more PTv3 grid cells
    (``extent / grid_size_m``) than the serialisation supports (``2**16 - 1`` per axis)."""
    xyz = np.asarray(coord, dtype=np.float64).reshape(-1, 3)
    if not len(xyz):
        return
    extent = xyz.max(0) - xyz.min(0)
    if float(extent.max()) / grid_size_m >= _MAX_GRID_COORD:
        raise ObservationError(
            f"the point cloud spans {extent.round(2).tolist()} m, more than {_MAX_GRID_COORD} grid cells of "
            f"{grid_size_m} m on an axis; crop it to the robot's workspace (at most "
            f"{_MAX_GRID_COORD * grid_size_m:.0f} m per axis)"
        )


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
        """``actions`` as finite float32 ``(H, A)``; raises ``RuntimeError`` if the policy returned
        another shape, :class:`NonFiniteActionsError` if any value is NaN or inf (or overflows float32)."""
        with np.errstate(over="ignore", invalid="ignore"):
            arr = np.asarray(actions, dtype=np.float32)
        expected = (self.info.chunk_size, self.info.action_dim)
        if arr.shape != expected:
            raise RuntimeError(f"policy returned actions of shape {arr.shape}, its metadata promises {expected}")
        if not np.isfinite(arr).all():
            bad = int((~np.isfinite(arr)).sum())
            raise NonFiniteActionsError(
                f"the policy produced non-finite actions ({bad} of {arr.size} values NaN or inf) for this "
                "observation; nothing was sent to the robot. Check the observation's values (units, frames, "
                "depth scale) and the checkpoint's normalisation statistics"
            )
        return np.ascontiguousarray(arr)


class CallableRunner(PolicyRunner):
    """Serves ``fn(obs) -> (H, A)`` array-like (e.g. a small torch module wrapped in a function)."""

    def __init__(self, fn: Callable[[dict], Any], info: RunnerInfo, spec: ObservationSpec) -> None:
        self._fn, self.info, self.spec = fn, info, spec

    def infer(self, obs: dict) -> dict:
        start = time.perf_counter()
        actions = self.check_actions(self._fn(obs))
        return {"actions": actions, "policy_timing": {"predict_ms": (time.perf_counter() - start) * 1e3}}
