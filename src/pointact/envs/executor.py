"""Keypoint executors: a predicted end-effector pose + gripper state -> low-level commands.

A keyframe policy (the point-anchored classification head) predicts *where the hand goes next*;
an executor turns that into the commands of one robot. Every target shares one small interface,
:class:`KeypointExecutor`, stepped once per control tick so batched simulator loops and a real
arm's control loop drive it the same way:

- ``start(target, state)`` validates the target for this robot (raises :class:`ExecutorError`,
  e.g. ``outside_workspace``) and plans the motion;
- ``command(state)`` returns the next low-level command, or ``None`` once the pose is reached and
  the gripper has been actuated; it raises :class:`ExecutorError` (``unreachable``: no progress;
  ``timeout``: the step limit) when it cannot get there;
- ``hold(state, gripper_open)`` is the command that keeps the robot where it is (a batched loop
  sends it to environments that wait for a prediction; ``state`` is ``None`` for a slot whose
  episode has ended, whose command is not sent).

Semantics (PerAct keyframes): the arm moves with the gripper held as it is, and the gripper is
actuated at the reached pose. This module holds the interface and the shared Cartesian machinery;
each robot's executor lives with its simulator:

- :class:`pointact.envs.metaworld.executor.MetaWorldExecutor`: Cartesian P-control in Meta-World's
  delta action space (position only: the hand's orientation is fixed);
- :class:`pointact.envs.libero.executor.LiberoExecutor`: the same Cartesian machinery on LIBERO's
  OSC_POSE controller (delta position and delta rotation, world frame);
- :class:`pointact.envs.rlbench.executor.RLBenchPlannerExecutor`: RLBench's planner path, one
  absolute-pose step per keypose (``EndEffectorPoseViaPlanning`` plans and executes the motion
  inside the simulator step);
- :class:`pointact.envs.ur.URExecutor`: a UR arm over ``ur-rtde`` (optional extra ``ur``).

The two simulator executors share :class:`CartesianKeypointExecutor` (waypoints with an approach
from above, a step limit, a reach tolerance, stall / contact detection, gripper settling); a
subclass says how to read its robot's state and how to write one command.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np

__all__ = [
    "CartesianExecutorConfig",
    "CartesianKeypointExecutor",
    "ExecutorError",
    "KeyPose",
    "KeypointExecutor",
    "check_in_workspace",
    "check_keypose_orientation",
    "check_keypose_position",
]

FailureKind = Literal["outside_workspace", "unreachable", "timeout", "invalid"]


class ExecutorError(RuntimeError):
    """A keypoint the executor cannot (or could not) reach; ``kind`` says why.

    Kinds: ``outside_workspace`` (the target lies outside the robot's reachable box),
    ``unreachable`` (the hand stopped making progress, e.g. blocked), ``timeout`` (the step limit
    ran out), ``invalid`` (not a finite pose). Episodes record it as a failure, not a crash.
    """

    def __init__(self, kind: FailureKind, message: str):
        super().__init__(message)
        self.kind: FailureKind = kind


@dataclass(frozen=True)
class KeyPose:
    """A keyframe target: ``position`` (3,) metres, world frame; ``euler_xyz`` (3,) radians
    (Euler 'xyz'); ``gripper_open``. The classification head's action row ``[xyz, euler, open]``."""

    position: np.ndarray
    euler_xyz: np.ndarray = field(default_factory=lambda: np.zeros(3))
    gripper_open: bool = True

    @classmethod
    def from_action(cls, action: np.ndarray) -> KeyPose:
        """From a ``(7,)`` classification-head action ``[x, y, z, rx, ry, rz, open]``."""
        a = np.asarray(action, np.float64).reshape(-1)
        if a.shape != (7,):
            raise ExecutorError("invalid", f"a keypose action is [x, y, z, rx, ry, rz, open] (7,), got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ExecutorError("invalid", f"the predicted keypose is not finite: {a.tolist()}")
        return cls(a[:3].copy(), a[3:6].copy(), bool(a[6] > 0.5))

    def to_action(self) -> np.ndarray:
        """The ``(7,)`` float32 row ``[x, y, z, rx, ry, rz, open]``."""
        return np.array([*np.asarray(self.position, np.float64).reshape(3),
                         *np.asarray(self.euler_xyz, np.float64).reshape(3), float(self.gripper_open)], np.float32)


class KeypointExecutor(Protocol):
    """The interface every keypoint executor implements (see the module docstring)."""

    def start(self, target: KeyPose, state: np.ndarray) -> None: ...

    def command(self, state: np.ndarray) -> np.ndarray | None: ...

    def hold(self, state: np.ndarray | None, gripper_open: bool) -> np.ndarray: ...


def check_keypose_position(target: KeyPose) -> np.ndarray:
    """``target.position`` as float64 ``(3,)``; ``ExecutorError("invalid")`` unless 3 finite metres."""
    pos = np.asarray(target.position, np.float64).reshape(-1)
    if pos.shape != (3,) or not np.all(np.isfinite(pos)):
        raise ExecutorError("invalid", f"keypose position must be 3 finite metres, got {target.position}")
    return pos


def check_keypose_orientation(target: KeyPose) -> np.ndarray:
    """``target.euler_xyz`` as float64 ``(3,)``; ``ExecutorError("invalid")`` unless 3 finite angles."""
    euler = np.asarray(target.euler_xyz, np.float64).reshape(-1)
    if euler.shape != (3,) or not np.all(np.isfinite(euler)):
        raise ExecutorError("invalid", f"keypose orientation must be 3 finite Euler angles, got {target.euler_xyz}")
    return euler


def check_in_workspace(pos: np.ndarray, low: np.ndarray, high: np.ndarray, margin_m: float, what: str) -> None:
    """``ExecutorError("outside_workspace")`` naming ``what`` unless ``pos`` is within ``margin_m`` of the box."""
    if np.any(pos < low - margin_m) or np.any(pos > high + margin_m):
        raise ExecutorError(
            "outside_workspace",
            f"keypose {np.round(pos, 3).tolist()} m is outside {what} "
            f"{np.round(low, 3).tolist()} .. {np.round(high, 3).tolist()} m (margin {margin_m} m)",
        )


@dataclass(frozen=True)
class CartesianExecutorConfig:
    """What every Cartesian keypoint executor shares (:class:`CartesianKeypointExecutor`).

    Attributes:
        reach_tol_m: the pose counts as reached within this distance.
        reach_tol_rad: ... and within this rotation angle (executors that control orientation).
        max_steps: step limit for one keypoint (motion + gripper) -> ``timeout``.
        stall_steps / stall_progress_m / contact_tol_m: the hand is stalled when the distance to the
            current waypoint shrank by less than ``stall_progress_m`` over ``stall_steps`` steps while
            still more than ``2 * reach_tol_m`` away. Stalled within ``contact_tol_m`` of a waypoint
            counts as reached (contact: a pressed button, a pushed object, an approach point against
            a fixture); farther away the keypose is ``unreachable`` ("blocked" without progress,
            "pushed back" when the hand lost ground: an object in contact moves it away). A hand
            that still closes in, however slowly, is pushing as intended and goes on.
        contact_stall_steps: the stall window within ``contact_tol_m`` of the waypoint (0 = ``stall_steps``):
            a keypose on a constrained path (a lever's arc, a handle's slot), which the hand
            meets 1-2 cm off, is reached in contact after this many steps without progress
            instead of waiting out the whole stall window at every keypose.
        workspace_margin_m: targets up to this far outside the hand's box are clamped into it
            (finger / mocap offsets); farther is ``outside_workspace``.
        approach_height_m / approach_min_horizontal_m / holding_opening: targets more than
            ``approach_min_horizontal_m`` away horizontally may be approached from above (a
            pre-grasp pose, so the fingers do not sweep into the object): a higher target via
            ``target z + approach_height_m``, a target more than that lower via
            ``max(hand z, target z + approach_height_m)``; about level targets go straight.
        approach: which targets get that approach. ``"unless_holding"``: every target unless the
            hand holds something (gripper closed with the opening above ``holding_opening``: an
            empty closed gripper reads ~0); ``"free_space_grasps"``: only a grasp (the target closes
            an open gripper) that is not in contact (the hand left its last pose or starts free):
            every other target (a push, a slide, a pose next to a surface) is a straight move;
            ``"never"``: straight moves only.
        straight_line / lookahead_m: follow the straight segment from where the move started to the
            waypoint (aim at the point ``lookahead_m`` ahead of the hand's projection onto it, so
            a hand pushed off the line by a contact comes back to it) instead of aiming at the
            waypoint itself.
        gripper_steps_min / gripper_steps_max / gripper_settle_tol: after a gripper change, hold the
            pose for at least / at most these many steps, done once the opening changes by less than
            the tolerance per step.
    """

    reach_tol_m: float = 0.004
    reach_tol_rad: float = math.radians(3.0)
    max_steps: int = 120
    stall_steps: int = 15
    stall_progress_m: float = 0.002
    contact_tol_m: float = 0.03
    contact_stall_steps: int = 0
    workspace_margin_m: float = 0.03
    approach_height_m: float = 0.1
    approach_min_horizontal_m: float = 0.02
    holding_opening: float = 0.2
    approach: Literal["unless_holding", "free_space_grasps", "never"] = "unless_holding"
    straight_line: bool = False
    lookahead_m: float = 0.04
    gripper_steps_min: int = 3
    gripper_steps_max: int = 15
    gripper_settle_tol: float = 0.01

    def __post_init__(self) -> None:
        self.require_positive("reach_tol_m", "reach_tol_rad", "stall_progress_m")
        if self.max_steps < 1 or self.stall_steps < 1 or self.contact_stall_steps < 0:
            raise ValueError(f"executor.max_steps and stall_steps must be >= 1 and contact_stall_steps >= 0, got "
                             f"{self.max_steps}, {self.stall_steps}, {self.contact_stall_steps}")
        if self.approach not in ("unless_holding", "free_space_grasps", "never"):
            raise ValueError(f"executor.approach must be 'unless_holding', 'free_space_grasps' or 'never', "
                             f"got {self.approach!r}")
        if self.lookahead_m < 0:
            raise ValueError(f"executor.lookahead_m must be >= 0, got {self.lookahead_m}")
        if not 0 <= self.gripper_steps_min <= self.gripper_steps_max:
            raise ValueError("executor needs 0 <= gripper_steps_min <= gripper_steps_max, got "
                             f"{self.gripper_steps_min}, {self.gripper_steps_max}")

    def require_positive(self, *names: str) -> None:
        """A ``ValueError`` naming the first field of ``names`` that is not > 0 (subclasses check theirs)."""
        for name in names:
            if not getattr(self, name) > 0:
                raise ValueError(f"executor.{name} must be > 0, got {getattr(self, name)}")


class CartesianKeypointExecutor:
    """Keypoints -> Cartesian motion toward one or two waypoints (an approach from above unless the
    hand holds something), a step limit, a reach tolerance, stall / contact detection, and the
    gripper actuated at the reached pose (see :class:`CartesianExecutorConfig`).

    Subclasses implement :meth:`read_state` (hand position, orientation or ``None``, gripper
    opening) and :meth:`action` (one command from the position and rotation errors). Executors
    whose :meth:`read_state` returns an orientation also rotate toward the keypose's orientation,
    and reach it only within ``reach_tol_rad``.

    Args:
        workspace: ``(low (3,), high (3,))`` metres, the hand's box (world frame).
        cfg: the subclass's config (a :class:`CartesianExecutorConfig`).
        gripper_open: the gripper state held before the first keypose.
    """

    cfg: CartesianExecutorConfig
    #: ``hold`` servos to the last reached pose (a force-controlled arm, whose zero delta lets it
    #: coast); False: a zero delta (a position-controlled hand such as Meta-World's mocap).
    hold_at_last_pose: bool = False

    def __init__(self, workspace: tuple[np.ndarray, np.ndarray], cfg: CartesianExecutorConfig,
                 gripper_open: bool = True):
        self.cfg = cfg
        self.low, self.high = (np.asarray(w, np.float64).reshape(3) for w in workspace)
        if np.any(self.low >= self.high):
            raise ValueError(f"workspace low {self.low} must be below high {self.high} on every axis")
        self.gripper_open = bool(gripper_open)
        self.target: KeyPose | None = None
        self._target_R: np.ndarray | None = None
        self._last_pose: tuple[np.ndarray, np.ndarray | None] | None = None  # the last reached (xyz, R)
        self._waypoints: list[np.ndarray] = []
        self._segment_start: np.ndarray | None = None
        self._steps = 0
        self._gripper_steps = 0
        self._history: list[float] = []
        self._last_opening: float | None = None
        #: keyposes counted as reached in contact (stalled within ``contact_tol_m``), over this executor's life
        self.contact_reaches = 0

    # ------------------------------------------------------------------ subclass hooks
    def read_state(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, float]:
        """``(hand xyz (3,) m, hand rotation (3, 3) world or None, gripper opening)`` of ``state``."""
        raise NotImplementedError

    def action(self, error_m: np.ndarray, rot_error: np.ndarray | None, gripper_open: bool) -> np.ndarray:
        """One command from the position error ``(3,)`` m and the rotation error (an axis-angle
        ``(3,)`` rad, world frame: target = exp(error) @ current; ``None`` without orientation)."""
        raise NotImplementedError

    # ------------------------------------------------------------------ interface
    def start(self, target: KeyPose, state: np.ndarray) -> None:
        """Validate ``target`` and plan the waypoints from the hand position in ``state``."""
        pos = check_keypose_position(target)
        c = self.cfg
        check_in_workspace(pos, self.low, self.high, c.workspace_margin_m, "the hand's workspace")
        goal = np.clip(pos, self.low, self.high)
        hand, R, opening = self.read_state(np.asarray(state, np.float64).reshape(-1))
        waypoints = []
        horizontal = float(np.linalg.norm(goal[:2] - hand[:2]))
        if horizontal > c.approach_min_horizontal_m and self._approach_from_above(target, float(goal[2]), hand, opening):
            if goal[2] >= hand[2]:  # rising to the target: come down onto it from above
                via_z = goal[2] + c.approach_height_m
            elif goal[2] < hand[2] - c.approach_height_m:  # descending: across first, then down
                via_z = max(hand[2], goal[2] + c.approach_height_m)
            else:  # about level (e.g. pulling a handle): straight
                via_z = None
            if via_z is not None:
                waypoints.append(np.array([goal[0], goal[1], min(via_z, self.high[2])]))
        waypoints.append(goal)
        euler = np.asarray(target.euler_xyz, np.float64).reshape(-1)
        if R is not None:
            euler = check_keypose_orientation(target)
            from pointact.geometry.rotations import euler_to_matrix

            self._target_R = euler_to_matrix(euler)
        self.target = KeyPose(goal, euler, bool(target.gripper_open))
        self._waypoints = waypoints
        self._segment_start = hand.copy()
        self._steps = 0
        self._gripper_steps = 0
        self._history = []
        self._last_opening = None

    @property
    def active(self) -> bool:
        """Whether a keypose is being executed (``start`` called, not yet done)."""
        return self.target is not None

    def hold(self, state: np.ndarray | None, gripper_open: bool) -> np.ndarray:
        """The command that keeps the hand where it is with the gripper ``gripper_open``: a zero delta,
        or (``hold_at_last_pose``) the servo to the last reached pose."""
        if self.hold_at_last_pose and state is not None and self._last_pose is not None:
            hand, R, _ = self.read_state(np.asarray(state, np.float64).reshape(-1))
            goal, goal_R = self._last_pose
            rot = None if R is None or goal_R is None else self._rotation_error(R, goal_R)
            return self.action(goal - hand, rot, gripper_open)
        return self.action(np.zeros(3), None if self._target_R is None else np.zeros(3), gripper_open)

    def command(self, state: np.ndarray) -> np.ndarray | None:
        """The next command, or ``None`` when the keypose is done (reached + gripper)."""
        if self.target is None:
            raise RuntimeError("command() before start(): give the executor a keypose first")
        c = self.cfg
        hand, R, opening = self.read_state(np.asarray(state, np.float64).reshape(-1))
        if self._steps >= c.max_steps:
            target = self.target
            self.target = None
            raise ExecutorError("timeout", f"keypose {np.round(target.position, 3).tolist()} m not reached in "
                                           f"{c.max_steps} steps (hand at {np.round(hand, 3).tolist()})")
        self._steps += 1
        rot_error = self._rotation_error(R)
        turned = rot_error is None or float(np.linalg.norm(rot_error)) <= c.reach_tol_rad
        while self._waypoints:
            dist = float(np.linalg.norm(self._waypoints[0] - hand))
            if dist > c.reach_tol_m or (len(self._waypoints) == 1 and not turned):
                break
            self._segment_start = self._waypoints.pop(0)
            self._history = []
        if self._waypoints:
            if not self._stalled(dist):
                return self.action(self._aim(hand) - hand, rot_error, self.gripper_open)
            if dist > c.contact_tol_m:
                self._unreachable(dist, hand)
            # in contact just short of the waypoint: an approach point is skipped, the final pose
            # counts as reached (a pressed button, a pushed object)
            self._waypoints.pop(0)
            self._segment_start = hand.copy()
            self._history = []
            self.contact_reaches += 1
            if self._waypoints:
                return self.action(self._aim(hand) - hand, rot_error, self.gripper_open)
        # reached: actuate the gripper at the pose (hold the position meanwhile)
        if self.target.gripper_open != self.gripper_open or self._gripper_steps > 0:
            self._gripper_steps += 1
            settled = (self._last_opening is not None and abs(opening - self._last_opening) < c.gripper_settle_tol)
            self._last_opening = opening
            if self._gripper_steps <= c.gripper_steps_max and not (settled and self._gripper_steps > c.gripper_steps_min):
                return self.action(self.target.position - hand, rot_error, self.target.gripper_open)
        self.gripper_open = self.target.gripper_open
        self._last_pose = (np.asarray(self.target.position, np.float64), self._target_R)
        self.target = None
        return None

    # ------------------------------------------------------------------ internals
    def _approach_from_above(self, target: KeyPose, target_z: float, hand: np.ndarray, opening: float) -> bool:
        """Whether ``target`` is approached from above (``cfg.approach``)."""
        c = self.cfg
        if c.approach == "never":
            return False
        holding = not self.gripper_open and opening > c.holding_opening
        if c.approach == "unless_holding":
            return not holding
        # a grasp reached downward (closing at a level or higher pose is no pick from a surface)
        grasp = self.gripper_open and not bool(target.gripper_open) and target_z < hand[2] - c.approach_min_horizontal_m
        # in contact: the hand is where the last keypose put it, e.g. pressed against a surface
        left_last_pose = self._last_pose is None or float(np.linalg.norm(hand - self._last_pose[0])) > c.contact_tol_m
        return grasp and left_last_pose

    def _aim(self, hand: np.ndarray) -> np.ndarray:
        """The point the hand is steered at: the current waypoint, or (``straight_line``) the point
        ``lookahead_m`` ahead of the hand's projection onto the segment toward it."""
        wp = self._waypoints[0]
        start = self._segment_start
        if not self.cfg.straight_line or start is None:
            return wp
        seg = wp - start
        length = float(np.linalg.norm(seg))
        if length < 1e-9:
            return wp
        u = seg / length
        s = float(np.clip((hand - start) @ u + self.cfg.lookahead_m, 0.0, length))
        return wp if s >= length else start + s * u

    def _rotation_error(self, R: np.ndarray | None, goal_R: np.ndarray | None = None) -> np.ndarray | None:
        goal_R = self._target_R if goal_R is None else goal_R
        if R is None or goal_R is None:
            return None
        from pointact.geometry.rotations import matrix_to_axis_angle

        return np.asarray(matrix_to_axis_angle(goal_R @ R.T), np.float64)

    def _stalled(self, dist: float) -> bool:
        """Whether the hand made less than ``stall_progress_m`` progress over ``stall_steps`` steps while
        more than ``2 * reach_tol_m`` from the current waypoint."""
        c = self.cfg
        self._history.append(dist)
        window = c.contact_stall_steps if c.contact_stall_steps > 0 and dist <= c.contact_tol_m else c.stall_steps
        if len(self._history) <= window:
            return False
        before = self._history[-window - 1]
        return dist > 2 * c.reach_tol_m and before - dist < c.stall_progress_m

    def _unreachable(self, dist: float, hand: np.ndarray) -> None:
        c = self.cfg
        target = self.target
        progress = self._history[-c.stall_steps - 1] - dist
        self.target = None
        # no progress: a fixture in the way; lost ground: something in contact pushes the hand back
        how = "pushed back" if progress < -c.stall_progress_m else "blocked"
        raise ExecutorError(
            "unreachable",
            f"the hand stopped {dist * 100:.1f} cm short of keypose {np.round(target.position, 3).tolist()} m "
            f"(at {np.round(hand, 3).tolist()}; {progress * 1000:.1f} mm progress in {c.stall_steps} steps): {how}",
        )
