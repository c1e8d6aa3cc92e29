"""Keyframe discovery on RLBench demonstrations (the PerAct / HybridVLA rule).

A frame ``i > 0`` is a keyframe when

- the gripper state changes (``gripper_open[i] != gripper_open[i - 1]``), or
- the arm has stopped: every joint velocity is within ``stop_atol`` of 0, the gripper state was
  constant over ``i - 2 .. i + 1``, ``i`` is not the second-to-last frame, and no stop was
  detected in the previous ``debounce`` frames (one keyframe per pause), or
- it is the last frame.

When the last two keyframes are adjacent frames, the earlier one is dropped.
"""

from __future__ import annotations

import numpy as np


def discover_keyframes(gripper_open: np.ndarray, joint_velocities: np.ndarray,
                       stop_atol: float = 0.1, debounce: int = 4) -> list[int]:
    """Keyframe indices (ascending) of one demonstration.

    Args:
        gripper_open: (T,) gripper state per frame (1 open, 0 closed).
        joint_velocities: (T, J) joint velocities (rad/s).
        stop_atol: |velocity| below which a joint counts as stopped.
        debounce: frames after a detected stop during which no new stop is detected.
    """
    g = np.asarray(gripper_open, dtype=np.float64).reshape(-1)
    v = np.asarray(joint_velocities, dtype=np.float64)
    n = len(g)
    if v.ndim != 2 or len(v) != n:
        raise ValueError(f"joint_velocities must be (T, J) with T = {n} like gripper_open, got {v.shape}")
    if n == 0:
        raise ValueError("cannot find keyframes in an empty demonstration")
    if stop_atol < 0 or debounce < 0:
        raise ValueError(f"stop_atol and debounce must be >= 0, got {stop_atol} and {debounce}")
    still = np.all(np.abs(v) <= stop_atol, axis=1)
    # gripper constant over i-2 .. i+1 (only defined for 2 <= i <= n - 3)
    steady = np.zeros(n, dtype=bool)
    if n >= 5:
        i = np.arange(2, n - 2)
        steady[i] = (g[i] == g[i + 1]) & (g[i] == g[i - 1]) & (g[i - 2] == g[i - 1])
    changed = np.zeros(n, dtype=bool)
    changed[1:] = g[1:] != g[:-1]
    keyframes: list[int] = []
    cooldown = 0  # frames left in which a stop is not detected again
    for t in range(n):  # sequential by nature (the debounce depends on earlier decisions)
        stopped = cooldown <= 0 and still[t] and steady[t] and t != n - 2
        cooldown = debounce if stopped else cooldown - 1
        if t > 0 and (changed[t] or stopped or t == n - 1):
            keyframes.append(t)
    if len(keyframes) > 1 and keyframes[-1] - 1 == keyframes[-2]:
        keyframes.pop(-2)
    return keyframes


def next_keyframe_index(num_frames: int, keyframes: list[int]) -> np.ndarray:
    """For every frame, the first keyframe strictly after it (the last keyframe for frames at or
    after it): int64 (T,). Training pairs ``(frame t, pose at next_keyframe[t])``."""
    if not keyframes:
        raise ValueError("need at least one keyframe (the last frame always is one)")
    kf = np.asarray(sorted(keyframes), dtype=np.int64)
    pos = np.searchsorted(kf, np.arange(num_frames), side="right")
    return kf[np.minimum(pos, len(kf) - 1)]
