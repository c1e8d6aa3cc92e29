"""The UR keypoint executor against replays of recorded TCP trajectories (no arm here).

A replay plays the role of ``ur-rtde``'s control / receive interfaces: ``moveL`` starts playing a
recorded sequence of TCP poses, one per control tick, and the async progress turns negative when it
ends, as the real controller reports a finished move.
"""

from __future__ import annotations

import numpy as np
import pytest

from pointact.envs.executor import ExecutorError, KeyPose
from pointact.envs.ur import URExecutor, URExecutorConfig, keypose_to_tcp


class ReplayRTDE:
    def __init__(self, trajectory: np.ndarray, start: np.ndarray):
        self.trajectory, self.pose, self.i = np.asarray(trajectory), np.asarray(start, np.float64), -1
        self.moves, self.stops = [], []

    def moveL(self, pose, speed, acceleration, asynchronous):
        self.moves.append((list(pose), speed, acceleration, asynchronous))
        self.i = 0
        return True

    def stopL(self, acceleration):
        self.stops.append(acceleration)
        self.i = len(self.trajectory)

    def getAsyncOperationProgress(self):
        return self.i if 0 <= self.i < len(self.trajectory) else -1

    def getActualTCPPose(self):
        if 0 <= self.i < len(self.trajectory):
            self.pose = self.trajectory[self.i]
            self.i += 1
        return self.pose.tolist()


def _recorded_line(a: np.ndarray, b: np.ndarray, ticks: int, stop_fraction: float = 1.0) -> np.ndarray:
    """A trapezoid-free linear TCP trajectory from a to b (6-D poses), cut at ``stop_fraction``."""
    s = np.linspace(0.0, stop_fraction, ticks)[:, None]
    return a + s * (b - a)


def _run(ex: URExecutor, max_ticks: int = 500):
    for _ in range(max_ticks):
        if ex.command() is None:
            return
    raise AssertionError("no result within the tick limit")


START = np.array([0.3, 0.0, 0.3, np.pi, 0.0, 0.0])
TARGET = KeyPose(np.array([0.4, 0.1, 0.2]), np.array([np.pi, 0.0, 0.3]), gripper_open=False)


def test_reaches_the_keypose_then_actuates_the_gripper():
    goal = keypose_to_tcp(TARGET)
    rtde = ReplayRTDE(_recorded_line(START, goal, 50), START)
    calls = []
    ex = URExecutor(rtde, rtde, calls.append, URExecutorConfig(speed_mps=0.2, acceleration_mps2=0.5))
    ex.start(TARGET)
    _run(ex)
    (pose, speed, acc, asynchronous), = rtde.moves
    np.testing.assert_allclose(pose, goal)
    assert (speed, acc, asynchronous) == (0.2, 0.5, True)
    assert calls == [False] and not ex.gripper_open and not rtde.stops
    # hold: the actual TCP pose, and nothing is sent to the arm
    np.testing.assert_allclose(ex.hold(None, ex.gripper_open), rtde.getActualTCPPose())
    assert len(rtde.moves) == 1 and not rtde.stops


def test_outside_workspace_is_refused_before_moving():
    rtde = ReplayRTDE(np.zeros((1, 6)), START)
    ex = URExecutor(rtde, rtde, lambda open_: None)
    with pytest.raises(ExecutorError, match="outside the UR workspace") as err:
        ex.start(KeyPose(np.array([1.5, 0.0, 0.2])))
    assert err.value.kind == "outside_workspace" and not rtde.moves


def test_a_move_that_ends_short_is_unreachable_and_stops_the_arm():
    goal = keypose_to_tcp(TARGET)
    rtde = ReplayRTDE(_recorded_line(START, goal, 40, stop_fraction=0.7), START)  # blocked at 70%
    ex = URExecutor(rtde, rtde, lambda open_: None)
    ex.start(TARGET)
    with pytest.raises(ExecutorError, match="short of the keypose") as err:
        _run(ex)
    assert err.value.kind == "unreachable" and rtde.stops == [URExecutorConfig().stop_deceleration_mps2]


def test_timeout_stops_the_arm():
    goal = keypose_to_tcp(TARGET)
    rtde = ReplayRTDE(_recorded_line(START, goal, 400), START)  # slower than the timeout allows
    t = [0.0]

    def clock():
        t[0] += 0.1  # 10 Hz control ticks
        return t[0]

    ex = URExecutor(rtde, rtde, lambda open_: None, URExecutorConfig(timeout_s=5.0), clock=clock)
    ex.start(TARGET)
    with pytest.raises(ExecutorError, match=r"not reached in 5\.0 s") as err:
        _run(ex)
    assert err.value.kind == "timeout" and len(rtde.stops) == 1


def test_unsafe_limits_are_rejected():
    with pytest.raises(ValueError, match="safe limits"):
        URExecutorConfig(speed_mps=3.0)
