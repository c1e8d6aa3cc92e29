"""Keyframe control on LIBERO: the OSC keypoint executor and keyframe discovery in the real simulator."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("libero.libero", reason="LIBERO not installed: pip install -e '.[libero]'")

from pointact.envs.executor import ExecutorError, KeyPose
from pointact.envs.libero.executor import LiberoExecutor, LiberoExecutorConfig
from pointact.geometry.rotations import (
    axis_angle_to_matrix,
    euler_to_matrix,
    matrix_to_axis_angle,
    matrix_to_euler,
)


@pytest.fixture(scope="module")
def libero_env():
    from pointact.envs.libero import LiberoEnv, LiberoEnvConfig

    env = LiberoEnv(LiberoEnvConfig(suite="spatial", task_id=0, image_size=64))
    yield env
    env.close()


def _pose_of(state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s = np.asarray(state, np.float64)
    return s[:3], axis_angle_to_matrix(s[3:6])


def _angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(matrix_to_axis_angle(Ra @ Rb.T))))


def _targets(state: np.ndarray) -> list[KeyPose]:
    """Four keyposes around the start pose: a turn of 20 deg about z, a grasp, a tilt, a release."""
    hand, R0 = _pose_of(state)
    rz, rx = euler_to_matrix(np.array([0, 0, np.radians(20)])), euler_to_matrix(np.array([np.radians(10), 0, 0]))
    offsets = np.array([[0.05, -0.08, 0.06], [-0.05, 0.05, 0.0], [0.0, 0.0, 0.1], [0.03, 0.03, 0.05]])
    poses = [(hand + offsets[0], rz @ R0, True), (hand + offsets[1], R0, False),
             (hand + offsets[2], rx @ R0, False), (hand + offsets[3], R0, True)]
    return [KeyPose(p, matrix_to_euler(R), o) for p, R, o in poses]


def _drive(env, executor, obs, target: KeyPose, log: list, pause: int = 0, limit: int = 300):
    """Execute ``target``, then hold still for ``pause`` steps (a teleoperator's pause); log (state, action)."""
    executor.start(target, obs["state"])
    for _ in range(limit):
        a = executor.command(obs["state"])
        if a is None:
            break
        log.append((obs["state"], a))
        obs = env.step(a, render=False)[0]
    else:
        raise AssertionError("the executor neither finished nor raised within the step limit")
    for _ in range(pause):
        a = executor.hold(obs["state"], target.gripper_open)
        log.append((obs["state"], a))
        obs = env.step(a, render=False)[0]
    return obs


@pytest.mark.sim
def test_executor_reaches_position_orientation_and_gripper(libero_env):
    obs, _ = libero_env.reset(seed=0, render=False)
    ex = libero_env.keypoint_executor()
    assert isinstance(ex, LiberoExecutor)
    log: list = []
    for target in _targets(obs["state"]):
        obs = _drive(libero_env, ex, obs, target, log)
        hand, R = _pose_of(obs["state"])
        assert np.linalg.norm(hand - target.position) < 0.006, f"hand {hand} vs {target.position}"
        assert _angle_deg(euler_to_matrix(target.euler_xyz), R) < 3.0
        width = float(obs["state"][6] - obs["state"][7])
        assert (width > 0.07) if target.gripper_open else (width < 0.01), f"finger width {width:.4f} m"
    assert ex.gripper_open and len(log) < 4 * ex.cfg.max_steps
    # the 7-D OSC commands stay inside the controller's [-1, 1] box
    actions = np.stack([a for _, a in log])
    assert actions.shape[1] == 7 and np.abs(actions).max() <= 1.0 + 1e-6


@pytest.mark.sim
def test_executor_errors_are_clear(libero_env):
    obs, _ = libero_env.reset(seed=0, render=False)
    ex = libero_env.keypoint_executor()
    with pytest.raises(ExecutorError, match="outside the hand's workspace") as err:
        ex.start(KeyPose(np.array([0.0, 2.0, 1.2])), obs["state"])
    assert err.value.kind == "outside_workspace"
    with pytest.raises(ExecutorError, match="3 finite Euler angles") as err:
        ex.start(KeyPose(obs["state"][:3].astype(np.float64), np.array([np.nan, 0, 0])), obs["state"])
    assert err.value.kind == "invalid"
    quick = LiberoExecutor(libero_env.workspace_box(), LiberoExecutorConfig(max_steps=2))
    with pytest.raises(ExecutorError, match="not reached in 2 steps") as err:
        _drive(libero_env, quick, obs, KeyPose(obs["state"][:3] + np.array([0.0, 0.0, 0.15])), [])
    assert err.value.kind == "timeout"


@pytest.mark.sim
def test_discovery_recovers_executed_keyposes(libero_env):
    """An episode driven through four keyposes with a teleoperator-like pause after each: the LIBERO
    rule finds a keyframe at every keypose, with its position, orientation and gripper state."""
    from pointact.envs.libero.keyframes import libero_gripper_open, libero_keyframe_poses, libero_keyframes

    obs, _ = libero_env.reset(seed=1, render=False)
    ex = libero_env.keypoint_executor()
    log: list = []
    reached = []
    targets = _targets(obs["state"])
    for target in targets:
        obs = _drive(libero_env, ex, obs, target, log, pause=10)
        reached.append(len(log) - 1)
    state = np.stack([s for s, _ in log]).astype(np.float32)
    action = np.stack([a for _, a in log]).astype(np.float32)
    kf = libero_keyframes(state, action)
    poses = libero_keyframe_poses(state, action)
    grip = libero_gripper_open(state, action)
    assert kf[-1] == len(state) - 1
    assert grip[0] and not grip[reached[1]] and grip[-1]
    changes = np.flatnonzero(grip[1:] != grip[:-1]) + 1
    assert len(changes) == 2 and set(changes.tolist()) <= set(kf)
    for target in targets:  # a keyframe at every keypose (position within 1 cm, orientation within 3 deg)
        d = np.linalg.norm(poses[kf, :3] - target.position, axis=1)
        k = kf[int(np.argmin(d))]
        assert d.min() < 0.01, f"no keyframe within 1 cm of {target.position} (closest {d.min() * 100:.1f} cm)"
        assert _angle_deg(euler_to_matrix(poses[k, 3:6]), euler_to_matrix(target.euler_xyz)) < 3.0
    assert len(kf) <= 2 * len(targets) + 1  # one per keypose and gripper change, not one per frame


@pytest.mark.sim
def test_keyframe_actor_drives_libero_in_the_shared_loop(libero_env):
    """The rollout actor of keyframe control on LIBERO: 7-D commands from the env's own executor."""
    from pointact.eval.keyframe import KeyframeActor, expert_keypose_fn
    from pointact.eval.rollout import rollout

    obs, _ = libero_env.reset(seed=2, render=False)
    targets = _targets(obs["state"])[:2]
    actor = KeyframeActor(expert_keypose_fn({0: [t.to_action() for t in targets]}), max_keyframes=8)
    (rec,) = rollout([libero_env], [2], actor, task="keyframes", max_steps=200)
    info = actor.episode_info(0)
    # the replay repeats its last pose until the actor ends the episode (idle, or the keyframe limit)
    assert info["aborted"] and info["abort_reason"].split(":")[0] in ("idle", "max_keyframes")
    assert not info["executor_failures"] and info["keyframes"] >= len(targets)
    hand, R = _pose_of(libero_env.state())
    assert np.linalg.norm(hand - targets[-1].position) < 0.006
    assert _angle_deg(euler_to_matrix(targets[-1].euler_xyz), R) < 3.0
    assert float(libero_env.state()[6] - libero_env.state()[7]) < 0.01  # the grasp pose closed the gripper
    assert rec.steps < 200


@pytest.mark.sim
def test_classification_checkpoint_gets_keyframe_control_in_the_libero_harness(tmp_path):
    """A (tiny, untrained) classification-head PointACT through the LIBERO harness: its keyposes go
    to the OSC executor, and each episode records its keyframes and any executor failure."""
    from pointact.data.config import DataConfig
    from pointact.data.inference import InferencePolicy
    from pointact.data.processor import build_processor
    from pointact.envs.libero import libero_point_cloud_config
    from pointact.eval.keyframe import KeyframeActor
    from pointact.eval.libero import LiberoEvalConfig, libero_actor, run_libero_episodes
    from pointact.policy import PointACTConfig, make_policy

    cfg = PointACTConfig.tiny(state_dim=8, action_dim=7, chunk_size=1, n_action_steps=1, head="classification",
                              action_norm="identity",
                              point_cloud=libero_point_cloud_config(max_points=256, cameras=("agentview",)))
    model = InferencePolicy(make_policy(cfg).eval(), build_processor(cfg, DataConfig(vlm_cameras=("agentview",))))
    assert isinstance(libero_actor(model, 8), KeyframeActor)
    eval_cfg = LiberoEvalConfig(suite="spatial", tasks=(0,), episodes_per_task=1, max_steps=40, image_size=64,
                                out_dir=str(tmp_path), videos_per_task=0)
    (record,) = run_libero_episodes(libero_actor(model, 8), eval_cfg, [(0, 0)], progress=False)
    assert record["keyframes"] >= 1 and len(record["targets"]) == record["keyframes"]
    assert record["steps"] <= 40 and all(len(t) == 4 for t in record["targets"])
    assert all(f["kind"] in ("outside_workspace", "unreachable", "timeout") for f in record["executor_failures"])


@pytest.mark.sim
def test_scripted_rule_finds_keyposes_driven_without_pauses(libero_env):
    """The scripted experts go from keypose to keypose without stopping: pauses and gripper changes
    miss the keyposes where only the path turns, the collector's rule (path bends within
    ``SCRIPTED_BEND_TOL_M``) has a keyframe within 1 cm of every one."""
    from pointact.envs.libero.keyframes import SCRIPTED_BEND_TOL_M, libero_keyframe_poses, libero_keyframes

    obs, _ = libero_env.reset(seed=1, render=False)
    ex = libero_env.keypoint_executor()
    log: list = []
    targets = _targets(obs["state"])
    for target in targets:
        obs = _drive(libero_env, ex, obs, target, log)
    state = np.stack([s for s, _ in log]).astype(np.float32)
    action = np.stack([a for _, a in log]).astype(np.float32)
    poses = libero_keyframe_poses(state, action)

    def farthest_keypose_cm(kf: list[int]) -> float:
        return max(float(np.linalg.norm(poses[kf, :3] - t.position, axis=1).min()) for t in targets) * 100

    paused = libero_keyframes(state, action)
    bent = libero_keyframes(state, action, bend_tol_m=SCRIPTED_BEND_TOL_M)
    assert farthest_keypose_cm(paused) > 2.0  # the first keypose (no pause, no gripper change) is missed
    assert farthest_keypose_cm(bent) < 1.0, bent
    assert set(paused) <= set(bent) | {k - d for k in bent for d in (1, 2)}  # the bends add, merged within 2 frames
    # the grasp's approach from above and the OSC's curved turns add a few, not one per frame
    assert len(bent) <= 3 * len(targets) < len(state) // 5
