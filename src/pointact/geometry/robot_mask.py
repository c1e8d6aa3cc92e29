"""Removal of the robot's own points: boxes around the gripper placed from the known arm state.

A real camera sees the gripper and the wrist; those points move with the action and can
dominate a small cloud. :class:`RobotMaskConfig` is a mesh proxy made of oriented boxes in the
end-effector frame (centre offset and half extents, metres), placed at the end-effector position
``state[ee_state_slice]`` and, when the state carries it, the end-effector orientation
``state[rotation_state_slice]``. Points inside any box are dropped by the cloud recipe
(``PointCloudConfig.robot_mask``; off by default) before the workspace crop. The state columns
are the same at training and at inference, so the mask is too.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from pointact.config_io import JsonConfig
from pointact.geometry import rotations as rot

__all__ = ["RobotBox", "RobotMaskConfig", "robot_point_mask"]

RotFormat = Literal["axis_angle", "quat", "euler"]
_ROT_WIDTH = {"axis_angle": 3, "quat": 4, "euler": 3}


@dataclass(frozen=True)
class RobotBox(JsonConfig):
    """An oriented box of the proxy: ``centre_m`` offset and ``half_extent_m``, end-effector frame, metres."""

    centre_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    half_extent_m: tuple[float, float, float] = (0.05, 0.05, 0.05)

    def __post_init__(self) -> None:
        c, e = tuple(float(v) for v in self.centre_m), tuple(float(v) for v in self.half_extent_m)
        if len(c) != 3 or len(e) != 3 or not all(v > 0 for v in e):
            raise ValueError(f"a robot box needs 3 centre values and 3 half extents > 0 (metres), got {c} and {e}")
        object.__setattr__(self, "centre_m", c)
        object.__setattr__(self, "half_extent_m", e)


@dataclass(frozen=True)
class RobotMaskConfig(JsonConfig):
    """The gripper proxy (see the module docstring).

    Attributes:
        boxes: boxes in the end-effector frame (world axes when ``rotation_state_slice`` is None).
        rotation_state_slice: ``(start, stop)`` columns of the state holding the end-effector
            orientation ``R_world_ee`` in ``rot_format``; ``None``: boxes are world-aligned (a
            gripper that never turns, e.g. Meta-World's).
        rot_format: ``"axis_angle"`` (rad), ``"quat"`` (xyzw) or ``"euler"`` (extrinsic xyz, rad).
    """

    boxes: tuple[RobotBox, ...] = (RobotBox(),)
    rotation_state_slice: tuple[int, int] | None = None
    rot_format: RotFormat = "axis_angle"

    def __post_init__(self) -> None:
        boxes = tuple(b if isinstance(b, RobotBox) else RobotBox(**b) for b in self.boxes)
        if not boxes:
            raise ValueError("robot_mask.boxes must hold at least one box (or set point_cloud.robot_mask=None)")
        object.__setattr__(self, "boxes", boxes)
        if self.rot_format not in _ROT_WIDTH:
            raise ValueError(f"robot_mask.rot_format must be one of {sorted(_ROT_WIDTH)}, got {self.rot_format!r}")
        if self.rotation_state_slice is not None:
            a, b = (int(v) for v in self.rotation_state_slice)
            if a < 0 or b - a != _ROT_WIDTH[self.rot_format]:
                raise ValueError(
                    f"robot_mask.rotation_state_slice must span {_ROT_WIDTH[self.rot_format]} state columns for "
                    f"{self.rot_format!r}, got {self.rotation_state_slice}"
                )
            object.__setattr__(self, "rotation_state_slice", (a, b))

    @classmethod
    def metaworld(cls) -> RobotMaskConfig:
        """Meta-World's Sawyer gripper (fixed orientation, fingers pointing down), fitted to its
        rendered clouds seen from ``corner4`` and ``topview`` relative to the tool centre
        (``state[:3]``): the fingers around the tool centre and the hand above them."""
        return cls(boxes=(RobotBox((0.01, 0.0, 0.0), (0.035, 0.065, 0.065)),
                          RobotBox((-0.01, 0.0, 0.14), (0.075, 0.07, 0.05))))

    @classmethod
    def metaworld_arm(cls) -> RobotMaskConfig:
        """Meta-World's Sawyer arm above its gripper (the wrist and the last forearm links), the fingers
        kept: one world-aligned box from 5 to 30 cm above the tool centre (``state[:3]``), reaching
        24 cm back toward the robot, fitted to the clouds of pick-place expert episodes seen from
        ``corner``, ``corner4`` and ``topview`` (``benchmarks/cloud_objects.py``): it holds the arm
        links' points (two thirds of the demo's cloud), no puck points and under 2 % of the fingers'."""
        return cls(boxes=(RobotBox((0.04, -0.085, 0.175), (0.12, 0.155, 0.125)),))

    @classmethod
    def libero(cls) -> RobotMaskConfig:
        """LIBERO's Panda hand: the end-effector frame's z axis points along the fingers
        (orientation from ``state[3:6]``, axis-angle). Sized from the Panda hand's nominal
        dimensions, not fitted to rendered LIBERO clouds: check it with ``pointact inspect``."""
        return cls(boxes=(RobotBox((0.0, 0.0, -0.01), (0.03, 0.05, 0.035)),
                          RobotBox((0.0, 0.0, -0.08), (0.04, 0.11, 0.045))),
                   rotation_state_slice=(3, 6), rot_format="axis_angle")

    def rotation(self, state: np.ndarray) -> np.ndarray:
        """``R_world_ee (3, 3)`` from the state (identity without ``rotation_state_slice``)."""
        if self.rotation_state_slice is None:
            return np.eye(3)
        a, b = self.rotation_state_slice
        state = np.asarray(state, dtype=np.float64).reshape(-1)
        if len(state) < b:
            raise ValueError(f"robot_mask reads the end-effector orientation from state[{a}:{b}], but the state has "
                             f"{len(state)} values; set point_cloud.robot_mask.rotation_state_slice")
        conv = {"axis_angle": rot.axis_angle_to_matrix, "quat": rot.quat_to_matrix, "euler": rot.euler_to_matrix}
        return np.asarray(conv[self.rot_format](state[a:b]), dtype=np.float64)


def robot_point_mask(xyz_world: np.ndarray, ee_world: np.ndarray, R_world_ee: np.ndarray,
                     cfg: RobotMaskConfig) -> np.ndarray:
    """``(N,)`` bool: True for the points of ``xyz_world (N, 3)`` inside the proxy placed at the
    end-effector ``ee_world (3,)`` (metres, world) with orientation ``R_world_ee (3, 3)``."""
    xyz = np.asarray(xyz_world, dtype=np.float64)
    p_ee = (xyz - np.asarray(ee_world, np.float64)) @ np.asarray(R_world_ee, np.float64)  # (N, 3) EE frame
    centres = np.array([b.centre_m for b in cfg.boxes])  # (B, 3)
    halves = np.array([b.half_extent_m for b in cfg.boxes])  # (B, 3)
    inside = (np.abs(p_ee[:, None, :] - centres[None]) <= halves[None]).all(axis=-1)  # (N, B)
    return inside.any(axis=1)
