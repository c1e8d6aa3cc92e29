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

Pauses and gripper changes miss the motion of a demonstration that never stops mid-way (a hand
that slides a window, turns a dial or sweeps a puck in one sweep). Two more sources of keyframes
add it, merged with the pauses by priority (:func:`merge_keyframes`):

- :func:`path_bends`: where the hand's path bends, by Ramer-Douglas-Peucker simplification within a
  tolerance (straight segments between the kept frames stay within it of the recorded path);
- :func:`motion_onsets`: where an object starts to move (the hand touched it: a contact onset).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "cartesian_speed",
    "discover_keyframes",
    "ignore_initial_rest",
    "keyframe_flags",
    "last_of_slow_runs",
    "merge_keyframes",
    "motion_onsets",
    "next_keyframe_index",
    "path_bends",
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


def path_bends(xyz: np.ndarray, tol_m: float) -> list[int]:
    """Frames where a path ``xyz (T, 3)`` bends: its Ramer-Douglas-Peucker simplification within
    ``tol_m`` (units of ``xyz``), without the first and the last frame.

    Every frame of the path lies within ``tol_m`` of the polyline through the first frame, the
    returned frames and the last frame; a straight path (at any speed, with pauses) returns none.
    """
    xyz = np.asarray(xyz, np.float64)
    if xyz.ndim != 2 or len(xyz) == 0:
        raise ValueError(f"path_bends needs a path (T, D) with T >= 1, got shape {xyz.shape}")
    if not tol_m > 0:
        raise ValueError(f"path_bends needs tol_m > 0, got {tol_m}")
    n = len(xyz)
    keep = np.zeros(n, dtype=bool)
    stack = [(0, n - 1)]
    while stack:  # one entry per kept segment (a few dozen per episode); the distances are vectorised
        a, b = stack.pop()
        if b - a < 2:
            continue
        seg = xyz[b] - xyz[a]
        rel = xyz[a + 1 : b] - xyz[a]
        length2 = float(seg @ seg)
        if length2 > 0:  # distance to the segment (not the line: a path that doubles back counts)
            t = np.clip(rel @ seg / length2, 0.0, 1.0)
            dist = np.linalg.norm(rel - t[:, None] * seg, axis=1)
        else:
            dist = np.linalg.norm(rel, axis=1)
        k = int(np.argmax(dist))
        if dist[k] > tol_m:
            m = a + 1 + k
            keep[m] = True
            stack += [(a, m), (m, b)]
    return np.flatnonzero(keep).tolist()


def motion_onsets(positions: np.ndarray, fps: float, moving_speed: float, min_rest: int = 4) -> list[int]:
    """Frames where an object starts to move after resting (a contact onset: the hand touched it).

    Args:
        positions: (T, 3 K) positions of K objects (any length unit); an absent object (a constant
            placeholder) never moves.
        fps: frames per second of the recording.
        moving_speed: an object faster than this (units per second) counts as moving.
        min_rest: frames an object must have rested before a start counts (a jittery motion is one start).
    """
    pos = np.asarray(positions, np.float64)
    if pos.ndim != 2 or pos.shape[1] % 3 != 0:
        raise ValueError(f"motion_onsets needs positions (T, 3 K), got shape {pos.shape}")
    if min_rest < 1:
        raise ValueError(f"motion_onsets needs min_rest >= 1, got {min_rest}")
    n, k = len(pos), pos.shape[1] // 3
    if n < 2 or k == 0:
        return []
    speed = np.zeros((n, k))
    speed[1:] = np.linalg.norm(np.diff(pos.reshape(n, k, 3), axis=0), axis=2) * fps
    moving = speed > moving_speed  # (T, K)
    # resting over the min_rest frames before t: a sliding-window count of moving frames
    counts = np.cumsum(np.vstack([np.zeros((1, k)), moving]), axis=0)
    t = np.arange(n)
    start = np.maximum(t - min_rest, 0)
    rested = (counts[t] - counts[start] == 0) & (t >= min_rest)[:, None]
    onset = moving & rested
    return np.flatnonzero(onset.any(axis=1)).tolist()


def last_of_slow_runs(frames: list[int] | np.ndarray, still: np.ndarray) -> list[int]:
    """``frames`` (ascending) with every chain of frames that a run of ``still`` frames joins
    reduced to its last one.

    :func:`discover_keyframes` detects a stop again every ``debounce + 1`` frames while the speed
    stays under its threshold: an arm that truly stops gives one, a hand that creeps (a scripted
    expert's P-control slowing into its waypoint, 1-2 mm per step for 40 frames) gives a keyframe
    every few millimetres. Kept is the frame where the slow run ends (the hand leaves for its next
    waypoint); the path bends (:func:`path_bends`) keep the shape of the creep.

    Args:
        frames: candidate frame indices, ascending.
        still: (T,) bool, the frames counted as stopped.
    """
    kf = np.asarray(frames, np.int64).reshape(-1)
    still = np.asarray(still, bool).reshape(-1)
    if len(kf) < 2:
        return kf.tolist()
    if kf.min() < 0 or kf.max() >= len(still) or np.any(np.diff(kf) <= 0):
        raise ValueError(f"frames must be ascending indices into still (T = {len(still)}), got {kf.tolist()}")
    moving = np.concatenate([[0], np.cumsum(~still)])  # moving[t] = moving frames before t
    # frames a < b are one chain when a .. b are all still
    joined = still[kf[:-1]] & (moving[kf[1:] + 1] - moving[kf[:-1]] == 0)
    return kf[np.append(~joined, True)].tolist()


def merge_keyframes(candidates: dict[int, list[int] | np.ndarray], num_frames: int, merge_gap: int) -> list[int]:
    """One keyframe per cluster of candidates at most ``merge_gap`` frames apart.

    ``candidates`` maps a priority (higher wins) to frame indices, e.g. ``{3: gripper changes,
    2: stops, 1: contact onsets, 0: path bends}``; the last frame (``num_frames - 1``) always stays.
    Within a cluster the highest-priority candidate is kept, the latest one among equals (a stop two
    frames before a gripper change is the same pose: the gripper change stays, as
    :func:`discover_keyframes` does with ``merge_gap``). Returns ascending indices.
    """
    if merge_gap < 0:
        raise ValueError(f"merge_gap must be >= 0, got {merge_gap}")
    frames = [np.asarray(v, np.int64).reshape(-1) for v in candidates.values()]
    prio = [np.full(len(f), p, np.int64) for p, f in zip(candidates, frames)]
    last = int(num_frames) - 1
    idx = np.concatenate([*frames, [last]])
    pr = np.concatenate([*prio, [np.iinfo(np.int64).max]])
    if len(idx) and (idx.min() < 0 or idx.max() > last):
        raise ValueError(f"keyframe candidates outside [0, {num_frames})")
    order = np.lexsort((pr, idx))
    idx, pr = idx[order], pr[order]
    cluster = np.concatenate([[0], np.cumsum(np.diff(idx) > merge_gap)])
    # per cluster: the highest priority, then the latest frame (lexsort's last key is the primary one)
    best = np.lexsort((idx, pr, cluster))
    last_of_cluster = np.append(cluster[best][1:] != cluster[best][:-1], True)
    return np.unique(idx[best][last_of_cluster]).tolist()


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
                         settle_tol: float, min_travel: float = 0.0, stop_speed: float | None = None,
                         height: np.ndarray | None = None, bottom_tol: float = 0.005) -> np.ndarray:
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
        min_travel: the opening must have changed by more than this since the command before the
            fingers count as settled (a gripper commanded at part effort starts closing slower
            than ``settle_tol`` per step; 0 = from the second step after the command on).
        stop_speed: when given, the change takes effect at the *first* frame between the command
            and the settling with the hand at or below this speed (where it paused to grasp: an
            expert that closes slowly and goes on moving has its slowest frame later, holding the
            object already), the slowest frame when it never gets that slow.
        height / bottom_tol: the hand's height (T,) and a tolerance in its unit. A *closing*
            command takes effect only at a frame within ``bottom_tol`` of the hand's lowest in the
            window between the command and the settling (the first of them at or below
            ``stop_speed``, else the slowest of them): an expert that closes while it descends
            onto an object and carries it off without pausing grasps where the descent ends,
            while its slowest frame overall can be the command itself, high above the object
            (hand-insert: 5 cm); and an expert whose hand bounces while the fingers close slowly
            grasps at the bottom, not where the bounce turns (handle-pull-side: 3 cm higher).
    """
    commanded_open = np.asarray(commanded_open, bool).reshape(-1)
    opening, speed = np.asarray(opening, np.float64).reshape(-1), np.asarray(speed, np.float64).reshape(-1)
    n = len(commanded_open)
    if opening.shape != (n,) or speed.shape != (n,):
        raise ValueError(f"commanded_open, opening and speed must all be (T,), got {n}, {opening.shape}, {speed.shape}")
    if height is not None:
        height = np.asarray(height, np.float64).reshape(-1)
        if height.shape != (n,):
            raise ValueError(f"height must be (T,) like commanded_open ({n}), got {height.shape}")
    out = commanded_open.copy()
    changes = np.flatnonzero(commanded_open[1:] != commanded_open[:-1]) + 1
    for i, tc in enumerate(changes):  # a handful per episode
        end = int(changes[i + 1]) if i + 1 < len(changes) else n
        settle = end - 1
        for t in range(tc + 2, end):  # the fingers need a step to start moving
            if abs(opening[t] - opening[t - 1]) < settle_tol and abs(opening[t] - opening[tc]) > min_travel:
                settle = t
                break
        window = speed[tc : settle + 1]
        candidates = np.arange(len(window))
        if height is not None and not commanded_open[tc]:  # closing: only where the descent ends
            h = height[tc : settle + 1]
            candidates = np.flatnonzero(h <= h.min() + bottom_tol)
        slow = candidates[window[candidates] <= stop_speed] if stop_speed is not None else ()
        # the first slow frame (a pause to grasp), else the slowest
        flip = tc + int(slow[0] if len(slow) else candidates[np.argmin(window[candidates])])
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
