"""Keyframe discovery on real Meta-World expert episodes and the keypoint executor in the real simulator."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("metaworld")

from pointact.envs.executor import ExecutorError, KeyPose
from pointact.envs.metaworld import MetaWorldEnv, MetaWorldEnvConfig
from pointact.envs.metaworld.executor import MetaWorldExecutor, MetaWorldExecutorConfig

pytestmark = pytest.mark.sim


def _env(task: str) -> MetaWorldEnv:
    return MetaWorldEnv(MetaWorldEnvConfig(task=task, render_depth=False, image_size=32, cameras=("corner4",)))


def _execute(env, executor, obs, target: KeyPose, limit: int = 400):
    executor.start(target, obs["state"])
    for _ in range(limit):
        a = executor.command(obs["state"])
        if a is None:
            return obs
        obs = env.step(a, render=False)[0]
    raise AssertionError("the executor neither finished nor raised within the step limit")


def test_executor_reaches_commanded_poses_within_1cm():
    env = _env("reach")
    try:
        obs, _ = env.reset(seed=3, render=False)
        ex = MetaWorldExecutor(env.hand_workspace())
        targets = [(0.1, 0.6, 0.15), (-0.15, 0.7, 0.25), (0.0, 0.55, 0.1), (0.2, 0.8, 0.3)]
        for xyz in targets:
            obs = _execute(env, ex, obs, KeyPose(np.array(xyz)))
            # the executor works in the observation's hand position (Meta-World's hand body; its
            # tcp_center between the fingers is ~4.5 cm lower)
            err = np.linalg.norm(obs["state"][:3] - np.array(xyz))
            assert err < 0.01, f"hand {obs['state'][:3]} is {err * 100:.1f} cm from {xyz}"
        # the gripper is actuated at the reached pose and held afterwards
        opening_before = env.gripper_opening()
        obs = _execute(env, ex, obs, KeyPose(np.array(targets[-1]), gripper_open=False))
        assert env.gripper_opening() < opening_before - 0.3 and not ex.gripper_open
    finally:
        env.close()


def test_executor_errors_are_clear():
    env = _env("reach")
    try:
        obs, _ = env.reset(seed=0, render=False)
        ex = MetaWorldExecutor(env.hand_workspace())
        with pytest.raises(ExecutorError, match="outside the hand's workspace") as err:
            ex.start(KeyPose(np.array([0.0, 1.6, 0.2])), obs["state"])
        assert err.value.kind == "outside_workspace"
        with pytest.raises(ExecutorError, match="not finite") as err:
            KeyPose.from_action(np.array([np.nan, 0, 0, 0, 0, 0, 1]))
        assert err.value.kind == "invalid"
        quick = MetaWorldExecutor(env.hand_workspace(), MetaWorldExecutorConfig(max_steps=3))
        with pytest.raises(ExecutorError, match="not reached in 3 steps") as err:
            _execute(env, quick, obs, KeyPose(np.array([0.3, 0.8, 0.3])))
        assert err.value.kind == "timeout"
    finally:
        env.close()


def test_executor_reports_a_blocked_target_as_unreachable():
    env = _env("button-press-topdown")
    try:
        obs, _ = env.reset(seed=1, render=False)
        button = env.expert_obs[4:7]
        ex = MetaWorldExecutor(env.hand_workspace())
        with pytest.raises(ExecutorError, match="blocked") as err:  # 12 cm down into the button's box
            _execute(env, ex, obs, KeyPose(button - np.array([0.0, 0.0, 0.12])))
        assert err.value.kind == "unreachable"
    finally:
        env.close()


@pytest.mark.parametrize("task,seeds", [("pick-place", (10, 12)), ("push", (11, 12))])
def test_discovery_finds_the_grasp_on_real_expert_episodes(task, seeds):
    from pointact.envs.metaworld.collect import record_expert_episode
    from pointact.envs.metaworld.keyframes import (
        metaworld_gripper_open,
        metaworld_keyframe_poses,
        metaworld_keyframes,
    )

    env = _env(task)
    try:
        for seed in seeds:
            env.reset(seed=seed, render=False)
            puck = env.expert_obs[4:7].copy()
            ep = record_expert_episode(env, seed)
            assert ep.success
            kf = metaworld_keyframes(ep.state, ep.action)
            grip = metaworld_gripper_open(ep.state, ep.action)
            closed = [k for k in kf if not grip[k]]
            grasp = closed[0]
            assert grip[:grasp].all() and not grip[grasp:].any(), f"one grasp expected, got keyframes {kf}"
            # the grasp keyframe is at the puck (the observed hand is ~4.5 cm above the fingertips'
            # centre), after the close command, before the fingers settled
            assert np.linalg.norm(ep.state[grasp, :2] - puck[:2]) < 0.02
            assert 0.0 < ep.state[grasp, 2] - puck[2] < 0.07
            first_close_cmd = int(np.flatnonzero(ep.action[:, 3] > 0.3)[0])
            assert first_close_cmd <= grasp <= first_close_cmd + 15
            if task == "pick-place":
                # no second keyframe at the puck: the expert's stop 2 frames from its grasp (seed 10)
                # is merged into it, so every frame before the grasp has the one target "close here"
                pauses = metaworld_keyframes(ep.state, ep.action, bend_tol_m=None)
                # the pause rule (merge_gap drops the earlier of two keyframes): the grasp or the
                # stop the fingers close in, closed, at most 2 frames later
                assert len(pauses) == 2 and pauses[-1] == ep.length - 1 and 0 <= pauses[0] - grasp <= 2
                assert not grip[pauses[0]]
                assert not [k for k in kf if grasp - 2 <= k < grasp]
                # the path bends add the motion (the descent onto the puck, the lift toward the goal)
                # between them, and every pause-rule keyframe stays
                assert ep.length - 1 in kf and len(kf) > len(pauses)
                if seed == 10:
                    unmerged = metaworld_keyframes(ep.state, ep.action, merge_gap=0, bend_tol_m=None)
                    # two keyframes at the puck without the merge: the grasp and the stop the fingers close in
                    assert len(unmerged) == 3 and unmerged[0] == grasp and 0 < unmerged[1] - grasp <= 2
                    assert not [k for k in kf if grasp < k <= grasp + 2]
            assert kf[-1] == ep.length - 1
            poses = metaworld_keyframe_poses(ep.state, ep.action)
            assert poses[grasp, 6] == 0 and poses[0, 6] == 1
            np.testing.assert_allclose(poses[kf, :3], ep.state[kf, :3])
    finally:
        env.close()


def test_discovery_finds_a_release():
    """A grasp -> release episode from the real simulator (the executor drives it: no Meta-World expert of
    the demo tasks opens its gripper again), recorded like an expert episode."""
    from pointact.envs.metaworld.keyframes import metaworld_keyframes

    env = _env("pick-place")
    try:
        obs, _ = env.reset(seed=5, render=False)
        puck = env.expert_obs[4:7].copy()
        ex = MetaWorldExecutor(env.hand_workspace())
        states, actions = [], []
        for pose in (KeyPose(puck + np.array([0, 0, 0.04]), gripper_open=False),
                     KeyPose(puck + np.array([0.0, 0.1, 0.15]), gripper_open=False),
                     KeyPose(puck + np.array([0.0, 0.1, 0.15]), gripper_open=True)):
            ex.start(pose, obs["state"])
            while (a := ex.command(obs["state"])) is not None:
                states.append(obs["state"])
                actions.append(a)
                obs = env.step(a, render=False)[0]
        states, actions = np.array(states), np.array(actions)
        kf = metaworld_keyframes(states, actions)
        closing = int(np.flatnonzero(actions[:, 3] > 0)[0])
        opening = int(np.flatnonzero((actions[:, 3] < 0) & (np.arange(len(actions)) > closing))[0])
        assert any(closing <= k <= closing + 15 for k in kf), (kf, closing)
        assert any(opening <= k <= opening + 15 for k in kf), (kf, opening)
    finally:
        env.close()


def _hand_path(env, executor, obs, target: KeyPose):
    executor.start(target, obs["state"])
    path = [obs["state"][:3].copy()]
    while (a := executor.command(obs["state"])) is not None:
        obs = env.step(a, render=False)[0]
        path.append(obs["state"][:3].copy())
    return obs, np.array(path)


def _off_line_m(path: np.ndarray) -> float:
    a, b = path[0], path[-1]
    seg = b - a
    t = np.clip((path - a) @ seg / (seg @ seg), 0, 1)
    return float(np.linalg.norm(path - a - t[:, None] * seg, axis=1).max())


def test_executor_moves_in_a_straight_line_between_keyposes():
    """Meta-World's executor follows the segment between consecutive keyposes (a push or a slide
    needs the expert's line, not a per-axis staircase), and approaches from above only a grasp."""
    env = _env("reach")
    try:
        obs, _ = env.reset(seed=3, render=False)
        offset = np.array([0.15, 0.05, -0.08])  # x dominates: a per-axis clip finishes y and z first
        line = MetaWorldExecutor(env.hand_workspace())
        assert line.cfg.straight_line and line.cfg.approach == "free_space_grasps"
        start = obs["state"][:3].copy()
        obs, path = _hand_path(env, line, obs, KeyPose(start + offset))
        assert np.linalg.norm(path[-1] - (start + offset)) < 0.005 and _off_line_m(path) < 0.006
        # the executor before straight moves: per-axis clipped, and up and over a lower target
        staircase = MetaWorldExecutor(env.hand_workspace(), MetaWorldExecutorConfig(
            straight_line=False, approach="unless_holding"))
        obs, _ = env.reset(seed=3, render=False)  # a reset moves the mocap target: one executor per episode
        obs, old = _hand_path(env, staircase, obs, KeyPose(start + offset))
        assert _off_line_m(old) > 3 * max(_off_line_m(path), 0.005)
        # free-space grasp: the open hand comes down onto a far, lower target from above ...
        obs, _ = env.reset(seed=3, render=False)
        line = MetaWorldExecutor(env.hand_workspace())
        grasp = KeyPose(start + np.array([0.15, 0.05, -0.12]), gripper_open=False)
        line.start(grasp, obs["state"])
        (above, goal) = line._waypoints  # across at the hand's height, then down onto it
        np.testing.assert_allclose(above[:2], goal[:2])
        assert above[2] > goal[2] + 0.05
        obs, down = _hand_path(env, line, obs, grasp)
        near = np.linalg.norm(down[:, :2] - goal[:2], axis=1) < 0.01
        assert down[near, 2].max() > goal[2] + 0.05 and not line.gripper_open  # above it before it went down
        # ... and a pose reached with the gripper as it is, from where the last one left the hand, goes straight
        line.start(KeyPose(start + np.array([-0.1, 0.0, 0.12]), gripper_open=False), obs["state"])
        assert len(line._waypoints) == 1
        staircase.start(KeyPose(start + np.array([-0.1, 0.0, 0.12]), gripper_open=True), obs["state"])
        assert len(staircase._waypoints) == 2
        with pytest.raises(ValueError, match="approach must be"):
            MetaWorldExecutorConfig(approach="sideways")
    finally:
        env.close()


def test_the_executor_follows_the_mocap_target_and_bounds_its_offset():
    """Meta-World adds every action to its mocap target: pressed against a blocked pose, a velocity
    P-control winds the target up far beyond the hand; the executor follows the target from its own
    actions (as the simulator's own target shows) and keeps it within ``max_target_offset_m`` of the hand."""
    env = _env("button-press-topdown")
    try:
        def max_offset(cfg: MetaWorldExecutorConfig) -> tuple[float, float]:
            obs, _ = env.reset(seed=1, render=False)
            blocked = env.expert_obs[4:7] - np.array([0.0, 0.0, 0.12])  # 12 cm down into the button's box
            ex = MetaWorldExecutor(env.hand_workspace(), cfg)
            ex.start(KeyPose(blocked), obs["state"])
            offset, track = 0.0, 0.0
            for _ in range(60):
                try:
                    a = ex.command(obs["state"])
                except ExecutorError:
                    break
                obs = env.step(a, render=False)[0]
                mocap = np.asarray(env._env.data.mocap_pos[0], np.float64)
                offset = max(offset, float(np.linalg.norm(mocap - obs["state"][:3])))
                if ex._mocap is not None:  # off by the hand's rest offset from its target at reset (mm)
                    track = max(track, float(np.linalg.norm(ex._mocap - mocap)))
            return offset, track

        wound, _ = max_offset(MetaWorldExecutorConfig(max_target_offset_m=0.0))
        bounded, track = max_offset(MetaWorldExecutorConfig(max_target_offset_m=0.04))
        assert wound > 0.08, f"the velocity P-control's target ran ahead of the blocked hand by only {wound * 100:.1f} cm"
        assert bounded < 0.04 + 0.01 and track < 0.01, (bounded, track)
        with pytest.raises(ValueError, match="max_target_offset_m must be >= 0"):
            MetaWorldExecutorConfig(max_target_offset_m=-0.01)
    finally:
        env.close()
