"""Keyframe control on Meta-World: :class:`MetaWorldExecutor` turns a keypose into Meta-World's
4-D delta actions (Cartesian P-control on the shared :class:`pointact.envs.executor.CartesianKeypointExecutor`;
position only, the hand's orientation is fixed). ``MetaWorldEnv.keypoint_executor()`` builds one
on the hand's workspace."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from pointact.envs.executor import CartesianExecutorConfig, CartesianKeypointExecutor

__all__ = ["MetaWorldExecutor", "MetaWorldExecutorConfig"]


@dataclass(frozen=True)
class MetaWorldExecutorConfig(CartesianExecutorConfig):
    """Meta-World keypoint execution (the shared fields: :class:`CartesianExecutorConfig`).

    Attributes:
        gain: P gain, action units per metre of error (1 unit moves the hand target 1 cm); 25 =
            full speed (1 cm per step) from 4 cm away, proportional closer in.
        max_step: clip of the xyz action (1 = Meta-World's limit, 1 cm per step).
        close_effort: gripper effort commanded for "closed" (Meta-World: -1 open, +1 close).

    Meta-World's defaults of the shared fields: straight moves along the segment between
    consecutive keyposes (``straight_line``), the approach from above only for a grasp in free
    space (``approach="free_space_grasps"``): the keyframe rule's path bends already follow the
    expert's path, and an approach from above of a pose next to a surface (a handle, a button
    face, a window) blocks on the fixture.
    """

    gain: float = 25.0
    max_step: float = 1.0
    close_effort: float = 1.0
    approach: Literal["unless_holding", "free_space_grasps", "never"] = "free_space_grasps"
    straight_line: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        self.require_positive("gain", "max_step")


class MetaWorldExecutor(CartesianKeypointExecutor):
    """Keypoints -> Meta-World's 4-D actions ``[dx, dy, dz, gripper effort]`` (Cartesian interpolation
    by P-control toward one or two waypoints, a step limit, a reach tolerance).

    ``state`` is Meta-World's ``(4,)`` observation state (hand xyz in metres + gripper opening).
    The orientation of a keypose is ignored: Meta-World's hand orientation is fixed.

    Args:
        workspace: ``(low (3,), high (3,))`` metres, the hand's box (``MetaWorldEnv.hand_workspace()``).
        cfg: :class:`MetaWorldExecutorConfig`.
        gripper_open: the gripper state held before the first keypose.
    """

    cfg: MetaWorldExecutorConfig

    def __init__(self, workspace: tuple[np.ndarray, np.ndarray], cfg: MetaWorldExecutorConfig | None = None,
                 gripper_open: bool = True):
        super().__init__(workspace, cfg or MetaWorldExecutorConfig(), gripper_open)

    def read_state(self, state: np.ndarray) -> tuple[np.ndarray, None, float]:
        return state[:3], None, float(state[3])

    def action(self, error_m: np.ndarray, rot_error: np.ndarray | None, gripper_open: bool) -> np.ndarray:
        c = self.cfg
        xyz = error_m * c.gain
        peak = float(np.max(np.abs(xyz)))
        if not c.straight_line:
            xyz = np.clip(xyz, -c.max_step, c.max_step)
        elif peak > c.max_step:  # scaled, not clipped per axis: the move keeps its direction (a straight line)
            xyz = xyz * (c.max_step / peak)
        return np.array([*xyz, -1.0 if gripper_open else c.close_effort], np.float32)

