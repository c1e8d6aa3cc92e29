"""Keyframes of Meta-World expert demonstrations, from the shared rule
(:mod:`pointact.data.keyframes`; LIBERO's rule is :mod:`pointact.envs.libero.keyframes`).

:func:`pointact.data.keyframes.discover_keyframes` is fed with

- a *settled* gripper state: the expert's command (effort ``> closed_effort`` = closed) takes
  effect at the frame where the hand is slowest between the command change and the fingers
  settling (measured opening, ``state[3]``, changing by less than ``settle_tol`` per step). The
  Meta-World experts start closing while still descending and stop the hand while the fingers
  close, so this frame is the grasp (or release) pose, which a keypoint executor reaches first and
  then actuates the gripper at (the PerAct keyframe semantics);
- the hand's Cartesian velocity (m/s) for stops, with the initial acceleration from rest (frames
  before the hand first moves faster than ``stop_speed_mps``) not counted as a stop.

The keyframe target of the point-anchored classification head is the pose at a keyframe,
``[hand xyz (m, world), 0, 0, 0 (Euler 'xyz': Meta-World's hand orientation is fixed), open (0/1)]``
(:func:`metaworld_keyframe_poses`), stored with the episodes as ``extra/keyframe`` (bool) and
``extra/keyframe_pose`` (7,) by :mod:`pointact.envs.metaworld.collect`, or computed for an existing
store (:func:`pointact.envs.keyframes.store_keyframes`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pointact.data.keyframes import (
    cartesian_speed,
    discover_keyframes,
    ignore_initial_rest,
    settled_gripper_open,
)
from pointact.envs.metaworld.env import METAWORLD_FPS

__all__ = ["metaworld_gripper_open", "metaworld_keyframe_poses", "metaworld_keyframes"]


def metaworld_gripper_open(state: np.ndarray, action: np.ndarray, closed_effort: float = 0.3,
                           settle_tol: float = 0.01, fps: float = METAWORLD_FPS) -> np.ndarray:
    """Settled gripper state ``(T,)`` bool (True = open) of one expert episode (see module doc).

    Args:
        state: (T, 4) hand xyz (m) + measured gripper opening in [0, 1].
        action: (T, 4) expert actions; ``action[:, 3]`` is the gripper effort (-1 open, +1 close).
        closed_effort: efforts above this command a closed gripper (the experts use 0.6-1.0).
        settle_tol: opening change per step below which the fingers count as settled.
    """
    state, action = np.asarray(state, np.float64), np.asarray(action, np.float64)
    if state.ndim != 2 or state.shape[1] < 4 or action.shape[:1] != state.shape[:1] or action.shape[-1] < 4:
        raise ValueError(f"need state (T, 4) and action (T, 4) of one episode, got {state.shape} and {action.shape}")
    return settled_gripper_open(action[:, 3] <= closed_effort, state[:, 3], cartesian_speed(state[:, :3], fps),
                                settle_tol)


def metaworld_keyframes(state: np.ndarray, action: np.ndarray, stop_speed_mps: float = 0.2, debounce: int = 4,
                        merge_gap: int = 2, fps: float = METAWORLD_FPS, **gripper_kw: Any) -> list[int]:
    """Keyframe indices of one Meta-World expert episode (the shared rule on Meta-World's signals).

    ``stop_speed_mps``: hand speed (m/s) at or below which the hand counts as stopped (0.2 m/s =
    2.5 mm per step; the experts slow to ~1.5-3 mm per step at their waypoints and move at 5-15).
    ``merge_gap``: keyframes at most this many frames before the next are dropped. The pick-place
    expert stops ~2 frames (3 mm) before its settled grasp in about half of its episodes; without
    the merge those episodes teach "go to the puck, gripper open" where the others teach "go to the
    puck and close", and a learned policy at the puck kept asking for the open pose.
    """
    speed = ignore_initial_rest(cartesian_speed(np.asarray(state)[:, :3], fps), stop_speed_mps)
    grip = metaworld_gripper_open(state, action, fps=fps, **gripper_kw)
    return discover_keyframes(grip, speed[:, None], stop_atol=stop_speed_mps, debounce=debounce, merge_gap=merge_gap)


def metaworld_keyframe_poses(state: np.ndarray, action: np.ndarray, **gripper_kw: Any) -> np.ndarray:
    """Per-frame keyframe targets ``(T, 7)`` float32: ``[hand xyz, 0, 0, 0, open]`` (open = settled state)."""
    state = np.asarray(state, np.float32)
    grip = metaworld_gripper_open(state, action, **gripper_kw)
    out = np.zeros((len(state), 7), np.float32)
    out[:, :3] = state[:, :3]
    out[:, 6] = grip
    return out
