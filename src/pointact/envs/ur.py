"""Keypoint executor for Universal Robots arms over RTDE (``ur-rtde``; optional: ``pip install 'pointact[ur]'``).

:class:`URExecutor` implements :class:`pointact.envs.executor.KeypointExecutor` for a UR arm: a
keypose ``[xyz (m, base frame), Euler 'xyz' (rad), open]`` becomes one asynchronous linear move
(``moveL`` to the TCP pose ``[x, y, z, rx, ry, rz]`` with a rotation vector, at the configured speed
and acceleration limits), polled every control tick through the receive interface; at the pose the
gripper callable is actuated. Errors are :class:`~pointact.envs.executor.ExecutorError`:
``outside_workspace`` (target outside the configured box, checked before anything moves),
``timeout`` (not there within ``timeout_s``: the arm is stopped with ``stopL``), ``unreachable``
(the controller finished or refused the move away from the target: the arm is stopped too).

The RTDE interfaces are injected (``control``, ``receive``), so the same code runs against
``rtde_control.RTDEControlInterface`` / ``rtde_receive.RTDEReceiveInterface`` of a real robot
(:meth:`URExecutor.connect`) or a replay of a recorded trajectory (the tests). It cannot run on
these machines: there is no arm.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from pointact.envs.executor import (
    ExecutorError,
    KeyPose,
    check_in_workspace,
    check_keypose_orientation,
    check_keypose_position,
)

__all__ = ["URExecutor", "URExecutorConfig"]


class _Control(Protocol):  # the subset of rtde_control.RTDEControlInterface used here
    def moveL(self, pose: list[float], speed: float, acceleration: float, asynchronous: bool) -> bool: ...

    def stopL(self, acceleration: float) -> None: ...

    def getAsyncOperationProgress(self) -> int: ...


class _Receive(Protocol):  # the subset of rtde_receive.RTDEReceiveInterface used here
    def getActualTCPPose(self) -> list[float]: ...


@dataclass(frozen=True)
class URExecutorConfig:
    """UR keypoint execution.

    Attributes:
        workspace_min_m / workspace_max_m: the box (base frame, metres) targets must lie in.
        speed_mps / acceleration_mps2: ``moveL`` tool speed and acceleration limits.
        stop_deceleration_mps2: ``stopL`` deceleration on a timeout or failure.
        reach_tol_m / reach_tol_rad: position / rotation tolerance of a reached pose.
        timeout_s: per keypose (motion; the gripper has its own blocking call).
    """

    workspace_min_m: tuple[float, float, float] = (-0.6, -0.6, 0.0)
    workspace_max_m: tuple[float, float, float] = (0.6, 0.6, 0.6)
    speed_mps: float = 0.1
    acceleration_mps2: float = 0.3
    stop_deceleration_mps2: float = 0.5
    reach_tol_m: float = 0.005
    reach_tol_rad: float = 0.05
    timeout_s: float = 20.0

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.workspace_min_m), np.asarray(self.workspace_max_m)
        if lo.shape != (3,) or hi.shape != (3,) or np.any(lo >= hi):
            raise ValueError(f"workspace_min_m {self.workspace_min_m} must be below workspace_max_m "
                             f"{self.workspace_max_m} on every axis (3 floats each, metres)")
        for name in ("speed_mps", "acceleration_mps2", "stop_deceleration_mps2", "reach_tol_m", "reach_tol_rad",
                     "timeout_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ur.{name} must be > 0, got {getattr(self, name)}")
        if self.speed_mps > 1.0 or self.acceleration_mps2 > 2.0:
            raise ValueError(f"ur speed {self.speed_mps} m/s / acceleration {self.acceleration_mps2} m/s^2 exceed the "
                             "safe limits of this adapter (1 m/s, 2 m/s^2)")


def keypose_to_tcp(target: KeyPose) -> np.ndarray:
    """``[x, y, z, rx, ry, rz]`` (metres, rotation vector in radians) of a keypose (Euler 'xyz')."""
    from pointact.geometry.rotations import euler_to_matrix, matrix_to_axis_angle

    R = euler_to_matrix(np.asarray(target.euler_xyz, np.float64))
    return np.concatenate([np.asarray(target.position, np.float64), matrix_to_axis_angle(R)])


def _rotation_error_rad(rotvec_a: np.ndarray, rotvec_b: np.ndarray) -> float:
    from pointact.geometry.rotations import axis_angle_to_matrix, rotation_angle

    Ra, Rb = axis_angle_to_matrix(np.asarray(rotvec_a, np.float64)), axis_angle_to_matrix(np.asarray(rotvec_b, np.float64))
    return float(rotation_angle(Ra.T @ Rb))


class URExecutor:
    """Keyposes -> RTDE linear moves on a UR arm (see the module docstring).

    Args:
        control / receive: RTDE control and receive interfaces (or replays of them).
        gripper: ``gripper(open: bool) -> None``, blocking until the fingers moved (e.g. a Robotiq
            driver, or ``RTDEIOInterface.setStandardDigitalOut`` plus a wait).
        cfg: :class:`URExecutorConfig`.
        clock: seconds, monotonic (injectable for replays).
    """

    def __init__(self, control: _Control, receive: _Receive, gripper: Callable[[bool], None],
                 cfg: URExecutorConfig | None = None, clock: Callable[[], float] = time.monotonic,
                 gripper_open: bool = True):
        self.control, self.receive, self.gripper = control, receive, gripper
        self.cfg = cfg or URExecutorConfig()
        self.clock = clock
        self.gripper_open = bool(gripper_open)
        self.target: KeyPose | None = None
        self._tcp_target: np.ndarray | None = None
        self._started_at = 0.0
        self._sent = False

    @classmethod
    def connect(cls, robot_ip: str, gripper: Callable[[bool], None], cfg: URExecutorConfig | None = None) -> URExecutor:
        """Open RTDE control + receive interfaces to the robot at ``robot_ip``."""
        from pointact.registry import require_extra

        rtde_control = require_extra("rtde_control", "ur", "the UR executor (ur-rtde)")
        rtde_receive = require_extra("rtde_receive", "ur", "the UR executor (ur-rtde)")
        return cls(rtde_control.RTDEControlInterface(robot_ip), rtde_receive.RTDEReceiveInterface(robot_ip), gripper, cfg)

    @property
    def active(self) -> bool:
        return self.target is not None

    def start(self, target: KeyPose, state: np.ndarray | None = None) -> None:
        """Validate ``target`` against the workspace box; the move is sent on the next :meth:`command`."""
        pos = check_keypose_position(target)
        check_keypose_orientation(target)
        check_in_workspace(pos, np.asarray(self.cfg.workspace_min_m), np.asarray(self.cfg.workspace_max_m), 0.0,
                      "the UR workspace box (URExecutorConfig)")
        self.target = target
        self._tcp_target = keypose_to_tcp(target)
        self._sent = False

    def command(self, state: np.ndarray | None = None) -> np.ndarray | None:
        """One control tick: sends the move (first tick) and checks it; returns the commanded TCP pose
        ``(6,)``, or ``None`` once reached and the gripper actuated."""
        if self.target is None:
            raise RuntimeError("command() before start(): give the executor a keypose first")
        c = self.cfg
        if not self._sent:
            self._started_at = self.clock()
            ok = self.control.moveL(self._tcp_target.tolist(), c.speed_mps, c.acceleration_mps2, True)
            if ok is False:
                self._fail("unreachable", "the UR controller refused the linear move (outside reach or a protective stop)")
            self._sent = True
            return self._tcp_target.copy()
        tcp = np.asarray(self.receive.getActualTCPPose(), np.float64)
        dist = float(np.linalg.norm(tcp[:3] - self._tcp_target[:3]))
        rot = _rotation_error_rad(tcp[3:6], self._tcp_target[3:6])
        if dist <= c.reach_tol_m and rot <= c.reach_tol_rad:
            if self.target.gripper_open != self.gripper_open:
                self.gripper(self.target.gripper_open)
                self.gripper_open = self.target.gripper_open
            self.target = None
            return None
        if self.clock() - self._started_at > c.timeout_s:
            self._fail("timeout", f"keypose not reached in {c.timeout_s:.1f} s ({dist * 100:.1f} cm, "
                                  f"{np.degrees(rot):.1f} deg away)")
        if self.control.getAsyncOperationProgress() < 0:  # the move ended, but not at the target
            self._fail("unreachable", f"the linear move ended {dist * 100:.1f} cm / {np.degrees(rot):.1f} deg short "
                                      "of the keypose (blocked, or a protective stop)")
        return self._tcp_target.copy()

    def hold(self, state: np.ndarray | None = None, gripper_open: bool = True) -> np.ndarray:
        """The arm's actual TCP pose ``(6,)``: nothing is sent, so the arm stays where it is."""
        return np.asarray(self.receive.getActualTCPPose(), np.float64)

    def _fail(self, kind: str, message: str) -> None:
        self.control.stopL(self.cfg.stop_deceleration_mps2)
        self.target = None
        raise ExecutorError(kind, message)  # type: ignore[arg-type]
