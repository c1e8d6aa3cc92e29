"""Keyframe control on LIBERO: :class:`LiberoExecutor` turns a keypose into robosuite OSC_POSE
deltas (position and rotation, world frame) on the shared
:class:`pointact.envs.executor.CartesianKeypointExecutor`. ``LiberoEnv.keypoint_executor()`` builds
one on the scene's workspace box."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pointact.envs.executor import CartesianExecutorConfig, CartesianKeypointExecutor

__all__ = ["LiberoExecutor", "LiberoExecutorConfig"]


@dataclass(frozen=True)
class LiberoExecutorConfig(CartesianExecutorConfig):
    """LIBERO keypoint execution on robosuite's OSC_POSE controller (20 Hz).

    Attributes:
        max_delta_m / max_delta_rad: what one unit of action moves the controller's goal (LIBERO's
            OSC_POSE: 5 cm and 0.5 rad per step).
        gain: fraction of the remaining error commanded per step; the command is scaled down
            uniformly (keeping its direction: straight-line motion) when a component exceeds 1.
        The shared fields in LIBERO's units: finger width in metres for the gripper opening
        (Panda: ~0.08 open, ~0 closed on nothing).
    """

    reach_tol_m: float = 0.005
    max_steps: int = 100
    stall_steps: int = 10
    contact_tol_m: float = 0.02
    workspace_margin_m: float = 0.05
    approach_height_m: float = 0.08
    holding_opening: float = 0.004
    gripper_steps_min: int = 4
    gripper_steps_max: int = 20
    gripper_settle_tol: float = 0.0005
    max_delta_m: float = 0.05
    max_delta_rad: float = 0.5
    gain: float = 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        self.require_positive("max_delta_m", "max_delta_rad", "gain")


def _unit_limited(v: np.ndarray) -> np.ndarray:
    """``v`` scaled down uniformly so that no component exceeds 1 in magnitude (direction kept)."""
    m = float(np.max(np.abs(v)))
    return v / m if m > 1.0 else v


class LiberoExecutor(CartesianKeypointExecutor):
    """Keypoints -> LIBERO's 7-D OSC_POSE actions ``[dx, dy, dz, drx, dry, drz, gripper]``.

    ``state`` is the LIBERO adapter's ``(8,)`` state (end-effector xyz in metres, its axis-angle
    orientation in the world frame, the two finger joint positions in metres); the gripper
    opening is the finger width ``q_left - q_right``. Position and orientation are both
    controlled: the rotation command is the world-frame axis-angle ``R_target @ R_hand^T`` (the
    controller applies deltas on the left, in the world frame).

    Args:
        workspace: ``(low (3,), high (3,))`` metres (``LiberoEnv.workspace_box()``: the scene's crop box).
        cfg: :class:`LiberoExecutorConfig`.
        gripper_open: the gripper state held before the first keypose.
    """

    cfg: LiberoExecutorConfig
    hold_at_last_pose = True  # OSC is a spring-damper around a goal reset every step: zero deltas coast

    def __init__(self, workspace: tuple[np.ndarray, np.ndarray], cfg: LiberoExecutorConfig | None = None,
                 gripper_open: bool = True):
        super().__init__(workspace, cfg or LiberoExecutorConfig(), gripper_open)

    def read_state(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        from pointact.geometry.rotations import axis_angle_to_matrix

        if state.shape[0] < 8:
            raise ValueError(f"LIBERO state is (8,) [eef xyz, eef axis-angle, 2 finger qpos], got {state.shape}")
        return state[:3], np.asarray(axis_angle_to_matrix(state[3:6]), np.float64), float(state[6] - state[7])

    def action(self, error_m: np.ndarray, rot_error: np.ndarray | None, gripper_open: bool) -> np.ndarray:
        c = self.cfg
        xyz = _unit_limited(error_m * (c.gain / c.max_delta_m))
        rot = np.zeros(3) if rot_error is None else _unit_limited(rot_error * (c.gain / c.max_delta_rad))
        return np.array([*xyz, *rot, -1.0 if gripper_open else 1.0], np.float32)
