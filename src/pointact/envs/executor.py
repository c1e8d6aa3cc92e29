"""Keypoint executors: a predicted end-effector pose + gripper state -> low-level commands.

A keyframe policy (the point-anchored classification head) predicts *where the hand goes next*;
an executor turns that into the commands of one robot. Every target shares one small interface,
:class:`KeypointExecutor`, stepped once per control tick so batched simulator loops and a real
arm's control loop drive it the same way:

- ``start(target, state)`` validates the target for this robot (raises :class:`ExecutorError`,
  e.g. ``outside_workspace``) and plans the motion;
- ``command(state)`` returns the next low-level command, or ``None`` once the pose is reached and
  the gripper has been actuated; it raises :class:`ExecutorError` (``unreachable``: no progress;
  ``timeout``: the step limit) when it cannot get there.

Semantics (PerAct keyframes): the arm moves with the gripper held as it is, and the gripper is
actuated at the reached pose. Implementations: :class:`MetaWorldExecutor` (Cartesian P-control
in Meta-World's delta action space); :class:`pointact.envs.ur.URExecutor` (a UR arm over
``ur-rtde``, optional). LIBERO's operational-space controller takes the same delta-pose commands
as Meta-World's (plus rotation), and RLBench's planner path takes the absolute pose directly: both
fit ``start`` / ``command`` but are not wired here (no LIBERO keyframe store, no CoppeliaSim).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np

__all__ = [
    "ExecutorError",
    "KeyPose",
    "KeypointExecutor",
    "MetaWorldExecutor",
    "MetaWorldExecutorConfig",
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


class KeypointExecutor(Protocol):
    """The interface every keypoint executor implements (see the module docstring)."""

    def start(self, target: KeyPose, state: np.ndarray) -> None: ...

    def command(self, state: np.ndarray) -> np.ndarray | None: ...


@dataclass(frozen=True)
class MetaWorldExecutorConfig:
    """Meta-World keypoint execution.

    Attributes:
        gain: P gain, action units per metre of error (1 unit moves the hand target 1 cm); 25 =
            full speed (1 cm per step) from 4 cm away, proportional closer in.
        max_step: clip of the xyz action (1 = Meta-World's limit, 1 cm per step).
        reach_tol_m: the pose counts as reached within this distance.
        max_steps: step limit for one keypoint (motion + gripper) -> ``timeout``.
        stall_steps / stall_progress_m / contact_tol_m: the hand is stalled when the distance to the
            current waypoint shrank by less than ``stall_progress_m`` over ``stall_steps`` steps while
            still more than ``2 * reach_tol_m`` away. Stalled within ``contact_tol_m`` of a waypoint
            counts as reached (contact: a pressed button, a pushed object, an approach point against
            a fixture); farther away the keypose is ``unreachable``.
        workspace_margin_m: targets up to this far outside the hand's box are clamped into it
            (finger / mocap offsets); farther is ``outside_workspace``.
        approach_height_m / approach_min_horizontal_m / holding_opening: unless the hand holds
            something (gripper closed with the opening above ``holding_opening``: an empty closed
            gripper reads ~0), targets more than ``approach_min_horizontal_m`` away horizontally are
            approached from above (a pre-grasp pose, so the fingers do not sweep into the object):
            a higher target via ``target z + approach_height_m``, a target more than that lower
            via ``max(hand z, target z + approach_height_m)``; about level targets go straight.
        gripper_steps_min / gripper_steps_max / gripper_settle_tol: after a gripper change, hold the
            pose for at least / at most these many steps, done once the opening changes by less than
            the tolerance per step.
        close_effort: gripper effort commanded for "closed" (Meta-World: -1 open, +1 close).
    """

    gain: float = 25.0
    max_step: float = 1.0
    reach_tol_m: float = 0.004
    max_steps: int = 120
    stall_steps: int = 15
    stall_progress_m: float = 0.002
    contact_tol_m: float = 0.03
    workspace_margin_m: float = 0.03
    approach_height_m: float = 0.1
    approach_min_horizontal_m: float = 0.02
    holding_opening: float = 0.2
    gripper_steps_min: int = 3
    gripper_steps_max: int = 15
    gripper_settle_tol: float = 0.01
    close_effort: float = 1.0

    def __post_init__(self) -> None:
        for name in ("gain", "max_step", "reach_tol_m", "stall_progress_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"executor.{name} must be > 0, got {getattr(self, name)}")
        if self.max_steps < 1 or self.stall_steps < 1:
            raise ValueError(f"executor.max_steps and stall_steps must be >= 1, got {self.max_steps}, {self.stall_steps}")
        if not 0 <= self.gripper_steps_min <= self.gripper_steps_max:
            raise ValueError("executor needs 0 <= gripper_steps_min <= gripper_steps_max, got "
                             f"{self.gripper_steps_min}, {self.gripper_steps_max}")


class MetaWorldExecutor:
    """Keypoints -> Meta-World's 4-D actions ``[dx, dy, dz, gripper effort]`` (Cartesian interpolation
    by P-control toward one or two waypoints, a step limit, a reach tolerance).

    ``state`` is Meta-World's ``(4,)`` observation state (hand xyz in metres + gripper opening).
    The orientation of a keypose is ignored: Meta-World's hand orientation is fixed.

    Args:
        workspace: ``(low (3,), high (3,))`` metres, the hand's box (``MetaWorldEnv.hand_workspace()``).
        cfg: :class:`MetaWorldExecutorConfig`.
        gripper_open: the gripper state held before the first keypose.
    """

    def __init__(self, workspace: tuple[np.ndarray, np.ndarray], cfg: MetaWorldExecutorConfig | None = None,
                 gripper_open: bool = True):
        self.cfg = cfg or MetaWorldExecutorConfig()
        self.low, self.high = (np.asarray(w, np.float64).reshape(3) for w in workspace)
        if np.any(self.low >= self.high):
            raise ValueError(f"workspace low {self.low} must be below high {self.high} on every axis")
        self.gripper_open = bool(gripper_open)
        self.target: KeyPose | None = None
        self._waypoints: list[np.ndarray] = []
        self._steps = 0
        self._gripper_steps = 0
        self._history: list[float] = []
        self._last_opening: float | None = None

    # ------------------------------------------------------------------ interface
    def start(self, target: KeyPose, state: np.ndarray) -> None:
        """Validate ``target`` and plan the waypoints from the hand position ``state[:3]``."""
        pos = np.asarray(target.position, np.float64).reshape(-1)
        if pos.shape != (3,) or not np.all(np.isfinite(pos)):
            raise ExecutorError("invalid", f"keypose position must be 3 finite metres, got {target.position}")
        m = self.cfg.workspace_margin_m
        if np.any(pos < self.low - m) or np.any(pos > self.high + m):
            raise ExecutorError(
                "outside_workspace",
                f"keypose {np.round(pos, 3).tolist()} m is outside the hand's workspace "
                f"{np.round(self.low, 3).tolist()} .. {np.round(self.high, 3).tolist()} m (margin {m} m)",
            )
        goal = np.clip(pos, self.low, self.high)
        hand = np.asarray(state, np.float64)[:3]
        c = self.cfg
        waypoints = []
        horizontal = float(np.linalg.norm(goal[:2] - hand[:2]))
        holding = not self.gripper_open and float(np.asarray(state, np.float64)[3]) > c.holding_opening
        if not holding and horizontal > c.approach_min_horizontal_m:
            if goal[2] >= hand[2]:  # rising to the target: come down onto it from above
                via_z = goal[2] + c.approach_height_m
            elif goal[2] < hand[2] - c.approach_height_m:  # descending: across first, then down
                via_z = max(hand[2], goal[2] + c.approach_height_m)
            else:  # about level (e.g. pulling a handle): straight
                via_z = None
            if via_z is not None:
                waypoints.append(np.array([goal[0], goal[1], min(via_z, self.high[2])]))
        waypoints.append(goal)
        self.target = KeyPose(goal, np.asarray(target.euler_xyz, np.float64), bool(target.gripper_open))
        self._waypoints = waypoints
        self._steps = 0
        self._gripper_steps = 0
        self._history = []
        self._last_opening = None

    @property
    def active(self) -> bool:
        """Whether a keypose is being executed (``start`` called, not yet done)."""
        return self.target is not None

    def command(self, state: np.ndarray) -> np.ndarray | None:
        """The next action ``(4,)`` float32, or ``None`` when the keypose is done (reached + gripper)."""
        if self.target is None:
            raise RuntimeError("command() before start(): give the executor a keypose first")
        c = self.cfg
        state = np.asarray(state, np.float64).reshape(-1)
        hand, opening = state[:3], float(state[3])
        if self._steps >= c.max_steps:
            target = self.target
            self.target = None
            raise ExecutorError("timeout", f"keypose {np.round(target.position, 3).tolist()} m not reached in "
                                           f"{c.max_steps} steps (hand at {np.round(hand, 3).tolist()})")
        self._steps += 1
        while self._waypoints:
            dist = float(np.linalg.norm(self._waypoints[0] - hand))
            if dist > c.reach_tol_m:
                break
            self._waypoints.pop(0)
            self._history = []
        if self._waypoints:
            wp = self._waypoints[0]
            if not self._stalled(dist):
                return self._action(wp - hand, self.gripper_open)
            if dist > c.contact_tol_m:
                self._unreachable(dist, hand)
            # in contact just short of the waypoint: an approach point is skipped, the final pose
            # counts as reached (a pressed button, a pushed object)
            self._waypoints.pop(0)
            self._history = []
            if self._waypoints:
                return self._action(self._waypoints[0] - hand, self.gripper_open)
        # reached: actuate the gripper at the pose (hold the position meanwhile)
        if self.target.gripper_open != self.gripper_open or self._gripper_steps > 0:
            self._gripper_steps += 1
            settled = (self._last_opening is not None and abs(opening - self._last_opening) < c.gripper_settle_tol)
            self._last_opening = opening
            if self._gripper_steps <= c.gripper_steps_max and not (settled and self._gripper_steps > c.gripper_steps_min):
                return self._action(self.target.position - hand, self.target.gripper_open)
        self.gripper_open = self.target.gripper_open
        self.target = None
        return None

    # ------------------------------------------------------------------ internals
    def _action(self, error_m: np.ndarray, gripper_open: bool) -> np.ndarray:
        c = self.cfg
        xyz = np.clip(error_m * c.gain, -c.max_step, c.max_step)
        return np.array([*xyz, -1.0 if gripper_open else c.close_effort], np.float32)

    def _stalled(self, dist: float) -> bool:
        """Whether the hand made less than ``stall_progress_m`` progress over ``stall_steps`` steps while
        more than ``2 * reach_tol_m`` from the current waypoint."""
        c = self.cfg
        self._history.append(dist)
        if len(self._history) <= c.stall_steps:
            return False
        before = self._history[-c.stall_steps - 1]
        return dist > 2 * c.reach_tol_m and before - dist < c.stall_progress_m

    def _unreachable(self, dist: float, hand: np.ndarray) -> None:
        c = self.cfg
        target = self.target
        progress = self._history[-c.stall_steps - 1] - dist
        self.target = None
        raise ExecutorError(
            "unreachable",
            f"the hand stopped {dist * 100:.1f} cm short of keypose {np.round(target.position, 3).tolist()} m "
            f"(at {np.round(hand, 3).tolist()}; {progress * 1000:.1f} mm progress in {c.stall_steps} steps): blocked",
        )
