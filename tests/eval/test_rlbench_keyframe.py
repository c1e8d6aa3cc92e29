"""RLBench's planner path on the keypoint-executor interface, without CoppeliaSim: a stand-in task
that records the poses the planner is asked for (RLBench cannot be installed on these machines)."""

from __future__ import annotations

import numpy as np
import pytest

from pointact.envs.executor import ExecutorError, KeyPose
from pointact.envs.rlbench.env import RLBenchTaskEnv
from pointact.envs.rlbench.executor import RLBenchPlannerExecutor
from pointact.envs.rlbench.reader import Observation, action_to_pose
from pointact.eval.keyframe import expert_keypose_fn
from pointact.eval.rlbench import PlannerKeyframeActor
from pointact.eval.rollout import rollout
from pointact.geometry.rotations import euler_to_quat


class PlannerTask:
    """RLBench's ``TaskEnvironment`` API (``reset``, ``step``) over a planner that always succeeds:
    the gripper lands on the requested pose; the task succeeds once the goal pose was visited."""

    def __init__(self, goal_xyz: np.ndarray):
        self.goal = np.asarray(goal_xyz, np.float64)
        self.requests: list[np.ndarray] = []

    def _obs(self, pose8: np.ndarray) -> Observation:
        return Observation(gripper_pose=pose8[:7].copy(), gripper_open=float(pose8[7]), misc={})

    def reset(self):
        self.requests = []
        return ["stack the block"], self._obs(np.array([0.3, 0.0, 1.2, 1.0, 0.0, 0.0, 0.0, 1.0]))

    def step(self, pose8):
        self.requests.append(np.asarray(pose8, np.float64))
        reached_goal = np.linalg.norm(pose8[:3] - self.goal) < 1e-6
        return self._obs(np.asarray(pose8)), float(reached_goal), False


def _assert_same_rotation(q_a: np.ndarray, q_b: np.ndarray) -> None:
    """Quaternions equal up to sign (q and -q are one rotation)."""
    assert min(np.abs(q_a - q_b).max(), np.abs(q_a + q_b).max()) < 1e-6, (q_a, q_b)


def _keyposes():
    return [KeyPose(np.array([0.2, 0.1, 0.9]), np.array([np.pi, 0.0, 0.3]), True),
            KeyPose(np.array([0.2, 0.1, 0.8]), np.array([np.pi, 0.0, 0.3]), False),
            KeyPose(np.array([0.0, -0.2, 1.0]), np.array([np.pi, 0.1, 0.0]), False)]


def test_each_keypose_is_one_planner_step_in_the_shared_loop():
    poses = _keyposes()
    task = PlannerTask(goal_xyz=poses[-1].position)
    env = RLBenchTaskEnv(task, cameras=())
    actor = PlannerKeyframeActor(expert_keypose_fn({0: [p.to_action() for p in poses]}), [env], max_keyframes=25)
    (rec,) = rollout([env], [7], actor, task="stack", max_steps=25)
    assert rec.success and rec.steps == len(poses)
    assert len(task.requests) == len(poses)
    for request, pose in zip(task.requests, poses):  # [xyz, quaternion xyzw, open] of each keypose
        np.testing.assert_allclose(request, action_to_pose(pose.to_action()), atol=1e-6)
        _assert_same_rotation(request[3:7], euler_to_quat(pose.euler_xyz))
        assert request[7] == float(pose.gripper_open)
    info = actor.episode_info(0)
    assert info["keyframes"] == len(poses) and info["error"] == "" and not info["executor_failures"]


def test_a_pose_outside_the_scene_bounds_never_reaches_the_planner():
    poses = _keyposes()
    outside = KeyPose(np.array([0.2, 0.1, 2.5]), np.array([np.pi, 0.0, 0.0]), True)  # 0.9 m above the bounds
    task = PlannerTask(goal_xyz=poses[-1].position)
    env = RLBenchTaskEnv(task, cameras=())
    actor = PlannerKeyframeActor(expert_keypose_fn({0: [poses[0].to_action(), outside.to_action()]}), [env],
                                 max_keyframes=25)
    (rec,) = rollout([env], [0], actor, task="stack", max_steps=25)
    info = actor.episode_info(0)
    assert not rec.success and info["aborted"] and info["executor_failures"][0]["kind"] == "outside_workspace"
    # the refused pose never reached the planner; the aborted step sent the hold (the current pose)
    assert all(r[2] < 1.6 for r in task.requests)
    np.testing.assert_allclose(task.requests[-1][:3], task.requests[0][:3], atol=1e-6)


def test_planner_executor_contract():
    ex = RLBenchPlannerExecutor()
    state = np.array([0.3, 0.0, 1.2, 1.0, 0.0, 0.0, 0.0, 1.0])
    with pytest.raises(RuntimeError, match="before start"):
        ex.command(state)
    with pytest.raises(ExecutorError, match="3 finite Euler angles") as err:
        ex.start(KeyPose(np.array([0.2, 0.1, 0.9]), np.array([np.inf, 0, 0])), state)
    assert err.value.kind == "invalid"
    pose = _keyposes()[0]
    ex.start(pose, state)
    np.testing.assert_allclose(ex.command(state), pose.to_action())
    assert ex.command(state) is None and not ex.active
    # hold = the current gripper pose as a keypose (the planner's no-op)
    np.testing.assert_allclose(ex.hold(state, True)[:3], state[:3])
    _assert_same_rotation(action_to_pose(ex.hold(state, True))[3:7], state[3:7])
