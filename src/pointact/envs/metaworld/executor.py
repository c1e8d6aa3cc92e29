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
        action_scale_m: metres one action unit moves Meta-World's mocap target (its ``action_scale``).
        max_target_offset_m: how far the mocap target may run ahead of the hand (metres; 0 = no limit). Meta-World
            adds every action to its mocap target, which the hand follows on a spring: a P-control
            whose hand is held back (a lever on its arc, a handle at its stop, a keypose 1-2 cm off
            the constrained path) winds the target up by centimetres per step, and the hand jumps
            there once free (measured on lever-pull: the target 21 cm ahead, the hand thrown 10 cm off its
            next keypose). The executor follows the target (it knows every action it sent and the
            box the target is clamped to) and keeps it within this distance of the hand; the
            scripted experts' targets run 3-6 cm ahead (median) and at most 5-16 cm.

    Meta-World's defaults of the shared fields: straight moves along the segment between
    consecutive keyposes (``straight_line``), the approach from above only for a grasp in free
    space (``approach="free_space_grasps"``): the keyframe rule's path bends already follow the
    expert's path, and an approach from above of a pose next to a surface (a handle, a button
    face, a window) blocks on the fixture. A keypose within ``contact_tol_m`` that the hand
    stops short of counts as reached in contact after ``contact_stall_steps`` (5) steps: the
    keyposes of a lever's arc or a handle's slot, which the hand meets 1-2 cm off, each waited out
    the 15-step stall window before. ``contact_tol_m`` is 5 cm here (3 cm shared): the lever-pull
    hand, held on the lever's arc, stalls 3-4 cm short of a keypose that the expert's hand passed
    on the inside of the arc (oracle 7/10 with 3 cm, 9/10 with 5 cm).
    """

    gain: float = 25.0
    max_step: float = 1.0
    close_effort: float = 1.0
    action_scale_m: float = 0.01
    max_target_offset_m: float = 0.06
    contact_stall_steps: int = 5
    contact_tol_m: float = 0.05
    approach: Literal["unless_holding", "free_space_grasps", "never"] = "free_space_grasps"
    straight_line: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        self.require_positive("gain", "max_step", "action_scale_m")
        if self.max_target_offset_m < 0:
            raise ValueError(f"executor.max_target_offset_m must be >= 0 (0 = no limit), got {self.max_target_offset_m}")


class MetaWorldExecutor(CartesianKeypointExecutor):
    """Keypoints -> Meta-World's 4-D actions ``[dx, dy, dz, gripper effort]`` (Cartesian interpolation
    by P-control toward one or two waypoints, a step limit, a reach tolerance).

    ``state`` is Meta-World's ``(4,)`` observation state (hand xyz in metres + gripper opening).
    The orientation of a keypose is ignored: Meta-World's hand orientation is fixed. One executor
    per episode (as :class:`pointact.eval.keyframe.KeyframeActor` makes them): it follows the mocap
    target from the actions it sent since the reset (``max_target_offset_m``).

    Args:
        workspace: ``(low (3,), high (3,))`` metres, the hand's box (``MetaWorldEnv.hand_workspace()``).
        cfg: :class:`MetaWorldExecutorConfig`.
        gripper_open: the gripper state held before the first keypose.
    """

    cfg: MetaWorldExecutorConfig

    def __init__(self, workspace: tuple[np.ndarray, np.ndarray], cfg: MetaWorldExecutorConfig | None = None,
                 gripper_open: bool = True):
        super().__init__(workspace, cfg or MetaWorldExecutorConfig(), gripper_open)
        self._hand: np.ndarray | None = None  # the hand position of the last state read
        self._mocap: np.ndarray | None = None  # Meta-World's mocap target as the sent actions put it

    def read_state(self, state: np.ndarray) -> tuple[np.ndarray, None, float]:
        self._hand = np.asarray(state[:3], np.float64)
        return state[:3], None, float(state[3])

    def hold(self, state: np.ndarray | None, gripper_open: bool) -> np.ndarray:
        """A zero delta (the mocap target stays where it is) with the gripper ``gripper_open``."""
        return np.array([0.0, 0.0, 0.0, -1.0 if gripper_open else self.cfg.close_effort], np.float32)

    def action(self, error_m: np.ndarray, rot_error: np.ndarray | None, gripper_open: bool) -> np.ndarray:
        c = self.cfg
        xyz = error_m * c.gain
        peak = float(np.max(np.abs(xyz)))
        if not c.straight_line:
            xyz = np.clip(xyz, -c.max_step, c.max_step)
        elif peak > c.max_step:  # scaled, not clipped per axis: the move keeps its direction (a straight line)
            xyz = xyz * (c.max_step / peak)
        if c.max_target_offset_m > 0 and self._hand is not None:
            xyz = self._limit_target_offset(xyz)
        return np.array([*xyz, -1.0 if gripper_open else c.close_effort], np.float32)

    def _limit_target_offset(self, xyz: np.ndarray) -> np.ndarray:
        """``xyz`` (action units) changed so the mocap target ends within ``max_target_offset_m`` of the hand."""
        c = self.cfg
        hand = self._hand
        mocap = hand.copy() if self._mocap is None else self._mocap  # at reset the target sits on the hand
        new = np.clip(mocap + np.clip(xyz, -1.0, 1.0) * c.action_scale_m, self.low, self.high)
        offset = new - hand
        norm = float(np.linalg.norm(offset))
        if norm > c.max_target_offset_m:
            new = hand + offset * (c.max_target_offset_m / norm)
            xyz = np.clip((new - mocap) / c.action_scale_m, -1.0, 1.0)  # at most 1 unit per step back toward it
            new = np.clip(mocap + xyz * c.action_scale_m, self.low, self.high)
        self._mocap = new
        return xyz

