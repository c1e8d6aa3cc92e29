"""Keyframe control on RLBench: :class:`RLBenchPlannerExecutor` hands each keypose to RLBench's
motion planner (``EndEffectorPoseViaPlanning``: one absolute-pose step per keypose), refusing a
pose outside the scene bounds before the planner sees it. Needs no simulator to import."""

from __future__ import annotations

import numpy as np

from pointact.envs.executor import (
    KeyPose,
    check_in_workspace,
    check_keypose_orientation,
    check_keypose_position,
)

__all__ = ["RLBENCH_SCENE_BOUNDS_M", "RLBenchPlannerExecutor"]


#: PerAct / HybridVLA RLBench scene bounds (metres, world frame): ``(low, high)``.
RLBENCH_SCENE_BOUNDS_M = (np.array([-0.3, -0.5, 0.6]), np.array([0.7, 0.5, 1.6]))


class RLBenchPlannerExecutor:
    """Keypoints -> RLBench's planner path: one ``[x, y, z, euler xyz, open]`` step per keypose.

    RLBench's ``EndEffectorPoseViaPlanning`` plans and executes the whole motion inside one
    simulator step (a planning failure is the env's error, recorded per episode), so
    :meth:`command` returns the keypose once and ``None`` at the next tick. ``start`` refuses a
    non-finite pose and one outside the scene bounds (``workspace``, default
    :data:`RLBENCH_SCENE_BOUNDS_M`, plus ``margin_m``), before the planner sees it.

    ``state`` is the RLBench adapter's ``(8,)`` state ``[x, y, z, qx, qy, qz, qw, open]``.
    """

    def __init__(self, workspace: tuple[np.ndarray, np.ndarray] = RLBENCH_SCENE_BOUNDS_M, margin_m: float = 0.0):
        self.low, self.high = (np.asarray(w, np.float64).reshape(3) for w in workspace)
        if np.any(self.low >= self.high):
            raise ValueError(f"workspace low {self.low} must be below high {self.high} on every axis")
        self.margin_m = float(margin_m)
        self.target: KeyPose | None = None
        self._sent = False

    @property
    def active(self) -> bool:
        return self.target is not None

    def start(self, target: KeyPose, state: np.ndarray | None = None) -> None:
        pos, euler = check_keypose_position(target), check_keypose_orientation(target)
        check_in_workspace(pos, self.low, self.high, self.margin_m, "RLBench's scene bounds")
        self.target = KeyPose(pos, euler, bool(target.gripper_open))
        self._sent = False

    def command(self, state: np.ndarray | None = None) -> np.ndarray | None:
        if self.target is None:
            raise RuntimeError("command() before start(): give the executor a keypose first")
        if self._sent:  # the planner step has run: the pose is reached (or the env recorded why not)
            self.target = None
            return None
        self._sent = True
        return self.target.to_action()

    def hold(self, state: np.ndarray | None, gripper_open: bool) -> np.ndarray:
        """The current gripper pose as a keypose action (the planner's no-op); zeros for an ended slot."""
        from pointact.geometry.rotations import quat_to_euler

        if state is None:
            return KeyPose(np.zeros(3), np.zeros(3), bool(gripper_open)).to_action()
        s = np.asarray(state, np.float64).reshape(-1)
        if s.shape[0] < 7:
            raise ValueError(f"RLBench state is (8,) [x, y, z, qx, qy, qz, qw, open], got {s.shape}")
        return KeyPose(s[:3], np.asarray(quat_to_euler(s[3:7]), np.float64), bool(gripper_open)).to_action()
