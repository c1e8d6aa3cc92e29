"""Keyframe discovery: the one rule (PerAct / HybridVLA family) every demonstration source uses.

A frame ``i > 0`` is a keyframe when

- the gripper state changes (``gripper_open[i] != gripper_open[i - 1]``), or
- the arm has stopped: every velocity component is within ``stop_atol`` of 0, the gripper state was
  constant over ``i - 2 .. i + 1``, ``i`` is not the second-to-last frame, and no stop was
  detected in the previous ``debounce`` frames (one keyframe per pause), or
- it is the last frame.

When the last two keyframes are adjacent frames, the earlier one is dropped. With ``merge_gap > 0``
every keyframe followed by another within ``merge_gap`` frames is dropped too (one pause, one
keyframe): a stop two frames before a gripper change is the same pose, and keeping both gives the
frames before it two different targets for one situation (open at the grasp pose in some
demonstrations, closed in the others).

Sources differ only in the signals they feed in: RLBench gives the recorded gripper state and joint
velocities (:mod:`pointact.envs.rlbench.importer`); Meta-World and LIBERO a settled gripper state
(:func:`settled_gripper_open`) and the hand's Cartesian velocity
(:func:`pointact.envs.metaworld.keyframes.metaworld_keyframes`, :func:`pointact.envs.libero.keyframes.libero_keyframes`).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "cartesian_speed",
    "discover_keyframes",
    "ignore_initial_rest",
    "keyframe_flags",
    "next_keyframe_index",
    "settled_gripper_open",
]


def discover_keyframes(gripper_open: np.ndarray, velocities: np.ndarray | None = None,
                       stop_atol: float = 0.1, debounce: int = 4, merge_gap: int = 0) -> list[int]:
    """Keyframe indices (ascending) of one demonstration.

    Args:
        gripper_open: (T,) gripper state per frame (truthy / > 0.5 = open).
        velocities: (T, J) velocities whose all-near-zero marks a stop (RLBench: joint velocities in
            rad/s; Meta-World: hand velocity in m/s); ``None`` = no stop keyframes.
        stop_atol: |velocity| at or below which a component counts as stopped (units of ``velocities``).
        debounce: frames after a detected stop during which no new stop is detected.
        merge_gap: a keyframe with the next one at most this many frames later is dropped (the later
            one, e.g. the gripper change after a stop, stays); 0 = PerAct's rule (the last pair only).
    """
    g = np.asarray(gripper_open, dtype=np.float64).reshape(-1) > 0.5
    n = len(g)
    if n == 0:
        raise ValueError("cannot find keyframes in an empty demonstration")
    if velocities is None:
        v = np.full((n, 1), np.inf)
    else:
        v = np.asarray(velocities, dtype=np.float64)
        if v.ndim == 1:
            v = v[:, None]
        if v.ndim != 2 or len(v) != n:
            raise ValueError(f"velocities must be (T, J) with T = {n} like gripper_open, got {v.shape}")
    if stop_atol < 0 or debounce < 0 or merge_gap < 0:
        raise ValueError(f"stop_atol, debounce and merge_gap must be >= 0, got {stop_atol}, {debounce} and {merge_gap}")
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
    if n == 1:
        keyframes = [0]
    if len(keyframes) > 1 and keyframes[-1] - 1 == keyframes[-2]:
        keyframes.pop(-2)
    if merge_gap > 0 and len(keyframes) > 1:
        kf = np.asarray(keyframes)
        keep = np.append(np.diff(kf) > merge_gap, True)  # the last keyframe (last frame) always stays
        keyframes = kf[keep].tolist()
    return keyframes


def cartesian_speed(xyz: np.ndarray, fps: float) -> np.ndarray:
    """Backward-difference speed ``(T,)`` of a hand trajectory ``xyz (T, 3)`` (units per second; frame 0: 0)."""
    xyz = np.asarray(xyz, np.float64)
    speed = np.zeros(len(xyz))
    speed[1:] = np.linalg.norm(np.diff(xyz, axis=0), axis=1) * fps
    return speed


def ignore_initial_rest(speed: np.ndarray, stop_speed: float) -> np.ndarray:
    """``speed (T,)`` with the frames before the hand first moves faster than ``stop_speed`` set to
    infinity: leaving rest at the start of an episode is no stop keyframe."""
    out = np.array(speed, np.float64, copy=True)
    moving = np.flatnonzero(out > stop_speed)
    out[: int(moving[0]) if len(moving) else len(out)] = np.inf
    return out


def settled_gripper_open(commanded_open: np.ndarray, opening: np.ndarray, speed: np.ndarray,
                         settle_tol: float) -> np.ndarray:
    """The gripper state ``(T,)`` bool (True = open) at the frame a command takes effect.

    Teleoperators and scripted experts command the gripper while the hand still moves and stop it
    while the fingers close, so a change of the *commanded* state is moved to the frame where the
    hand is slowest between the command change and the fingers settling (the opening changing by
    less than ``settle_tol`` per step): the grasp (or release) pose, which a keypoint executor
    reaches first and then actuates the gripper at (the PerAct keyframe semantics).

    Args:
        commanded_open: (T,) bool, the commanded gripper state per frame.
        opening: (T,) the measured gripper opening (any unit; ``settle_tol`` is in it).
        speed: (T,) the hand's speed (any unit: only its minimum matters).
        settle_tol: opening change per step below which the fingers count as settled.
    """
    commanded_open = np.asarray(commanded_open, bool).reshape(-1)
    opening, speed = np.asarray(opening, np.float64).reshape(-1), np.asarray(speed, np.float64).reshape(-1)
    n = len(commanded_open)
    if opening.shape != (n,) or speed.shape != (n,):
        raise ValueError(f"commanded_open, opening and speed must all be (T,), got {n}, {opening.shape}, {speed.shape}")
    out = commanded_open.copy()
    changes = np.flatnonzero(commanded_open[1:] != commanded_open[:-1]) + 1
    for i, tc in enumerate(changes):  # a handful per episode
        end = int(changes[i + 1]) if i + 1 < len(changes) else n
        settle = end - 1
        for t in range(tc + 2, end):  # the fingers need a step to start moving
            if abs(opening[t] - opening[t - 1]) < settle_tol:
                settle = t
                break
        flip = tc + int(np.argmin(speed[tc : settle + 1]))
        out[tc:flip] = commanded_open[tc - 1]
    return out


def keyframe_flags(num_frames: int, keyframes: list[int] | np.ndarray) -> np.ndarray:
    """Per-frame bool ``(T,)``, True at the keyframes (the stored ``extra/keyframe`` column)."""
    flags = np.zeros(int(num_frames), dtype=bool)
    kf = np.asarray(keyframes, dtype=np.int64)
    if len(kf) and (kf.min() < 0 or kf.max() >= num_frames):
        raise ValueError(f"keyframes {kf.tolist()} outside [0, {num_frames})")
    flags[kf] = True
    return flags


def next_keyframe_index(num_frames: int, keyframes: list[int]) -> np.ndarray:
    """For every frame, the first keyframe strictly after it (the last keyframe for frames at or
    after it): int64 (T,). Training pairs ``(frame t, pose at next_keyframe[t])``."""
    if not keyframes:
        raise ValueError("need at least one keyframe (the last frame always is one)")
    kf = np.asarray(sorted(keyframes), dtype=np.int64)
    pos = np.searchsorted(kf, np.arange(num_frames), side="right")
    return kf[np.minimum(pos, len(kf) - 1)]
