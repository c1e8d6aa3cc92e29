"""Keyframes of LIBERO demonstrations, from the shared rule (:mod:`pointact.data.keyframes`).

The rule is fed with LIBERO's signals (the adapter's 8-D state and 7-D OSC_POSE actions, 20 Hz):

- a settled gripper state (:func:`pointact.data.keyframes.settled_gripper_open`): the command is
  the action's last entry (``> 0`` closes), the measured opening the finger width
  ``q_left - q_right`` (metres), settled below ``settle_tol_m`` per step;
- the end effector's Cartesian speed (m/s) for stops, leaving rest not counted as a stop.

The keyframe target of the point-anchored classification head is the pose at a keyframe,
``[eef xyz (m, world), Euler 'xyz' (rad, world) of the eef orientation, open (0/1)]``
(:func:`libero_keyframe_poses`), stored with imported episodes as ``extra/keyframe`` /
``extra/keyframe_pose`` (:func:`pointact.envs.libero.importer.import_libero`), like Meta-World's.
The Euler angles of a gripper pointing down sit near ``rx = ±pi``: the classification head's
rotation bins see both ends of that axis.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pointact.data.keyframes import (
    cartesian_speed,
    discover_keyframes,
    ignore_initial_rest,
    merge_keyframes,
    path_bends,
    settled_gripper_open,
)

__all__ = ["SCRIPTED_BEND_TOL_M", "libero_gripper_open", "libero_keyframe_poses", "libero_keyframes"]

#: LIBERO's control rate (robosuite OSC at 20 Hz).
_FPS = 20.0
#: Path-bend tolerance (metres) of the scripted experts' keyframes (``pointact collect libero``). The
#: experts move in straight lines between keyposes without stopping (approach above the grasp, grasp,
#: lift, carry, lower), so their pauses and gripper changes give little more than the grasp and the last
#: frame, and a replay of those goes straight from the grasp to the basket and misses the goal
#: (docs/results.md, "LIBERO keyframe oracle": 0/6); the bends within 1 cm are the keyposes.
SCRIPTED_BEND_TOL_M = 0.01


def _check(state: np.ndarray, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    state, action = np.asarray(state, np.float64), np.asarray(action, np.float64)
    if state.ndim != 2 or state.shape[1] != 8 or action.ndim != 2 or action.shape != (len(state), 7):
        raise ValueError("need LIBERO state (T, 8) [eef xyz, eef axis-angle, 2 finger qpos] and action (T, 7) "
                         f"of one episode, got {state.shape} and {action.shape}")
    return state, action


def libero_gripper_open(state: np.ndarray, action: np.ndarray, settle_tol_m: float = 0.0005,
                        fps: float = _FPS) -> np.ndarray:
    """Settled gripper state ``(T,)`` bool (True = open) of one LIBERO episode (see the module doc)."""
    state, action = _check(state, action)
    return settled_gripper_open(action[:, 6] <= 0.0, state[:, 6] - state[:, 7], cartesian_speed(state[:, :3], fps),
                                settle_tol_m)


def libero_keyframes(state: np.ndarray, action: np.ndarray, stop_speed_mps: float = 0.01, debounce: int = 10,
                     fps: float = _FPS, bend_tol_m: float | None = None, merge_gap: int = 2,
                     **gripper_kw: Any) -> list[int]:
    """Keyframe indices of one LIBERO episode (gripper changes, stops, the last frame; path bends
    with ``bend_tol_m``).

    ``stop_speed_mps``: end-effector speed (m/s) at or below which the arm counts as stopped
    (0.01 m/s = 0.5 mm per 20 Hz step; LIBERO's teleoperated demonstrations move at 5-30 mm per step).
    ``debounce``: frames after a stop in which no other stop is detected (10 = 0.5 s: the hand is
    also still while the fingers close or open, which takes LIBERO's gripper 10-15 steps).
    ``bend_tol_m``: also the frames where the hand's path bends by more than this (metres,
    :func:`pointact.data.keyframes.path_bends`); ``None`` (the importer's default for teleoperated
    demonstrations) = pauses and gripper changes only. The scripted experts' collector uses
    :data:`SCRIPTED_BEND_TOL_M`. ``merge_gap``: with bends, candidates at most this many frames before
    a gripper change or a stop are dropped (the same pose).
    """
    state, action = _check(state, action)
    speed = ignore_initial_rest(cartesian_speed(state[:, :3], fps), stop_speed_mps)
    grip = libero_gripper_open(state, action, fps=fps, **gripper_kw)
    stops = discover_keyframes(grip, speed[:, None], stop_atol=stop_speed_mps, debounce=debounce)
    if bend_tol_m is None:
        return stops
    changes = np.flatnonzero(grip[1:] != grip[:-1]) + 1
    return merge_keyframes({3: changes, 2: stops, 0: path_bends(state[:, :3], bend_tol_m)}, len(state), merge_gap)


def libero_keyframe_poses(state: np.ndarray, action: np.ndarray, **gripper_kw: Any) -> np.ndarray:
    """Per-frame keyframe targets ``(T, 7)`` float32: ``[eef xyz, eef Euler 'xyz', open]``."""
    from pointact.geometry.rotations import axis_angle_to_matrix, matrix_to_euler

    state, action = _check(state, action)
    out = np.zeros((len(state), 7), np.float32)
    out[:, :3] = state[:, :3]
    out[:, 3:6] = matrix_to_euler(axis_angle_to_matrix(state[:, 3:6]))
    out[:, 6] = libero_gripper_open(state, action, **gripper_kw)
    return out
