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
  before the hand first moves faster than ``stop_speed_mps``) not counted as a stop, and a hand
  that creeps under that speed (the experts' P-control slowing into a waypoint) counted once, where
  its slow run ends (:func:`pointact.data.keyframes.last_of_slow_runs`).

Most Meta-World experts never stop mid-motion: they slide a window, turn a dial or push a puck
along a bent path in one sweep, so pauses and gripper changes alone give 1-2 keyframes, too few
for a keypoint executor to follow the motion. The rule adds (:func:`pointact.data.keyframes.path_bends`,
:func:`pointact.data.keyframes.motion_onsets`):

- path bends: the frames kept by a Ramer-Douglas-Peucker simplification of the hand path within
  ``bend_tol_m`` (1 cm): straight moves between consecutive keyframes stay within 1 cm of the
  expert's path;
- contact onsets: the frames where an object (``objects``: the positions of Meta-World's privileged
  observation, when recorded) starts to move, i.e. the hand has touched it.

All candidates merge by priority (gripper change > stop > contact onset > bend, the last frame
always kept) with ``merge_gap`` (:func:`pointact.data.keyframes.merge_keyframes`). An expert that
closes its gripper from the first frame on (to push with a fist) gets frame 0 as its first
keyframe: close the gripper where the hand starts, then move.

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
    last_of_slow_runs,
    merge_keyframes,
    motion_onsets,
    path_bends,
    settled_gripper_open,
)
from pointact.envs.metaworld.env import METAWORLD_FPS

__all__ = ["KEYFRAME_RULES", "OBJECT_POSITION_SLICES", "metaworld_gripper_open", "metaworld_keyframe_poses",
           "metaworld_keyframes", "metaworld_object_positions", "metaworld_rule_keyframes"]

#: Where Meta-World's 39-D observation holds the two object positions (xyz, metres; then a quaternion each).
OBJECT_POSITION_SLICES = (slice(4, 7), slice(11, 14))


def metaworld_object_positions(expert_obs: np.ndarray) -> np.ndarray:
    """``(T, 6)`` float32 object positions (two objects, metres) from stacked 39-D Meta-World observations."""
    obs = np.asarray(expert_obs, np.float32)
    if obs.ndim != 2 or obs.shape[1] < 18:
        raise ValueError(f"need stacked Meta-World observations (T, 39), got shape {obs.shape}")
    return np.concatenate([obs[:, s] for s in OBJECT_POSITION_SLICES], axis=1)


def metaworld_gripper_open(state: np.ndarray, action: np.ndarray, closed_effort: float = 0.05,
                           settle_tol: float = 0.01, min_travel: float = 0.05, stop_speed_mps: float | None = 0.2,
                           min_command_frames: int = 3, fps: float = METAWORLD_FPS) -> np.ndarray:
    """Settled gripper state ``(T,)`` bool (True = open) of one expert episode (see module doc).

    Args:
        state: (T, 4) hand xyz (m) + measured gripper opening in [0, 1].
        action: (T, 4) expert actions; ``action[:, 3]`` is the gripper effort (-1 open, +1 close).
        closed_effort: efforts above this command a closed gripper (the experts close at 0.1-1.0,
            and hold it open at -1 or 0).
        settle_tol: opening change per step below which the fingers count as settled.
        min_travel: ... once the opening changed by more than this since the command (an expert
            closing at effort 0.5 while it descends starts slower than ``settle_tol`` per step).
        stop_speed_mps: the change takes effect at the first frame the hand is this slow after the
            command (the expert's pause at the grasp), else at its slowest frame before the
            fingers settle (:func:`pointact.data.keyframes.settled_gripper_open`); a close takes
            effect only within 5 mm of the hand's lowest there (the hand-insert expert closes
            while it descends and carries the object off without pausing; the handle-pull-side
            hand bounces while its fingers close).
        min_command_frames: a commanded state held for fewer frames is ignored (the handle-pull
            experts flick the gripper open for one frame while they pull).
    """
    state, action = np.asarray(state, np.float64), np.asarray(action, np.float64)
    if state.ndim != 2 or state.shape[1] < 4 or action.shape[:1] != state.shape[:1] or action.shape[-1] < 4:
        raise ValueError(f"need state (T, 4) and action (T, 4) of one episode, got {state.shape} and {action.shape}")
    commanded = _drop_short_runs(action[:, 3] <= closed_effort, min_command_frames)
    return settled_gripper_open(commanded, state[:, 3], cartesian_speed(state[:, :3], fps), settle_tol, min_travel,
                                stop_speed_mps, height=state[:, 2])


def _drop_short_runs(flags: np.ndarray, min_frames: int) -> np.ndarray:
    """``flags (T,)`` bool with every run shorter than ``min_frames`` (not the first run) set to the
    state before it."""
    flags = np.asarray(flags, bool).copy()
    if min_frames <= 1 or len(flags) < 2:
        return flags
    starts = np.flatnonzero(np.r_[True, flags[1:] != flags[:-1]])
    lengths = np.diff(np.r_[starts, len(flags)])
    for s, n in zip(starts[1:], lengths[1:]):  # a handful of runs per episode
        if n < min_frames:
            flags[s : s + n] = flags[s - 1]
    return flags


def metaworld_keyframes(state: np.ndarray, action: np.ndarray, objects: np.ndarray | None = None,
                        stop_speed_mps: float = 0.2, debounce: int = 4, merge_gap: int = 2,
                        bend_tol_m: float | None = 0.01, onset_speed_mps: float = 0.05,
                        fps: float = METAWORLD_FPS, **gripper_kw: Any) -> list[int]:
    """Keyframe indices of one Meta-World expert episode (the shared rule on Meta-World's signals).

    ``objects``: ``(T, 3 K)`` object positions (m; :func:`metaworld_object_positions`), for contact
    onsets; ``None`` (a store without them) = no onsets. ``bend_tol_m``: the path-bend tolerance
    (metres; ``None`` = pauses and gripper changes only, the rule before path bends).
    ``onset_speed_mps``: an object faster than this counts as moving (0.05 m/s = 0.6 mm per step).

    ``stop_speed_mps``: hand speed (m/s) at or below which the hand counts as stopped (0.2 m/s =
    2.5 mm per step; the experts slow to ~1.5-3 mm per step at their waypoints and move at 5-15).
    ``merge_gap``: keyframes at most this many frames before the next are dropped. The pick-place
    expert stops ~2 frames (3 mm) before its settled grasp in about half of its episodes; without
    the merge those episodes teach "go to the puck, gripper open" where the others teach "go to the
    puck and close", and a learned policy at the puck kept asking for the open pose.
    """
    state = np.asarray(state, np.float64)
    speed = ignore_initial_rest(cartesian_speed(state[:, :3], fps), stop_speed_mps)
    grip = metaworld_gripper_open(state, action, fps=fps, **gripper_kw)
    n = len(state)
    if bend_tol_m is None and objects is None:
        return discover_keyframes(grip, speed[:, None], stop_atol=stop_speed_mps, debounce=debounce,
                                  merge_gap=merge_gap)
    stops = discover_keyframes(grip, speed[:, None], stop_atol=stop_speed_mps, debounce=debounce)
    stops = last_of_slow_runs(stops, speed <= stop_speed_mps)  # a creeping hand is one stop, not one per debounce
    changes = np.flatnonzero(grip[1:] != grip[:-1]) + 1
    if not grip[0]:  # closed from the start (a fist that pushes): close it where the hand is, then move
        changes = np.r_[0, changes]
    candidates: dict[int, Any] = {3: changes, 2: stops}
    if objects is not None:
        objects = np.asarray(objects, np.float64)
        if objects.shape[:1] != (n,):
            raise ValueError(f"objects must be (T, 3 K) with T = {n} like state, got {objects.shape}")
        candidates[1] = motion_onsets(objects, fps, onset_speed_mps)
    if bend_tol_m is not None:
        candidates[0] = path_bends(state[:, :3], bend_tol_m)
    return merge_keyframes(candidates, n, merge_gap)


#: The named keyframe rules of a Meta-World store, as :func:`metaworld_keyframes` settings
#: ``(bend_tol_m, contact onsets)``: ``"motion"`` (pauses, gripper changes, contact onsets and path
#: bends within 1 cm: what a keypoint executor needs to follow a slide, a push or a turn) and
#: ``"pause"`` (pauses and gripper changes only: the fewest keyframes, enough where the executor's
#: straight moves between them do the task). The keyframe oracle replays a rule with the same settings.
KEYFRAME_RULES: dict[str, tuple[float | None, bool]] = {"motion": (0.01, True), "pause": (None, False)}


def metaworld_rule_keyframes(state: np.ndarray, action: np.ndarray, objects: np.ndarray | None,
                             rule: str = "motion") -> list[int]:
    """Keyframe indices of one expert episode by the named rule (:data:`KEYFRAME_RULES`)."""
    if rule not in KEYFRAME_RULES:
        raise ValueError(f"unknown keyframe rule {rule!r}; choose one of {tuple(KEYFRAME_RULES)}")
    bend_tol_m, onsets = KEYFRAME_RULES[rule]
    return metaworld_keyframes(state, action, objects if onsets else None, bend_tol_m=bend_tol_m)


def metaworld_keyframe_poses(state: np.ndarray, action: np.ndarray, **gripper_kw: Any) -> np.ndarray:
    """Per-frame keyframe targets ``(T, 7)`` float32: ``[hand xyz, 0, 0, 0, open]`` (open = settled state)."""
    state = np.asarray(state, np.float32)
    grip = metaworld_gripper_open(state, action, **gripper_kw)
    out = np.zeros((len(state), 7), np.float32)
    out[:, :3] = state[:, :3]
    out[:, 6] = grip
    return out
