"""Meta-World adapter: camera model, seeding, expert success, task names (real simulator)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("metaworld")

from pointact.envs.metaworld import (
    FIXED_CAMERAS,
    TASK_INSTRUCTIONS,
    MetaWorldEnv,
    MetaWorldEnvConfig,
    canonical_task_name,
)

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def pick_place_env():
    env = MetaWorldEnv(MetaWorldEnvConfig(task="pick-place", cameras=FIXED_CAMERAS, image_size=96))
    yield env
    env.close()


def _project(T_world_cam: np.ndarray, K: np.ndarray, p_world: np.ndarray) -> tuple[np.ndarray, float]:
    p_cam = np.linalg.inv(T_world_cam.astype(np.float64)) @ np.r_[p_world, 1.0]
    uv = K.astype(np.float64) @ p_cam[:3]
    return uv[:2] / uv[2], float(p_cam[2])


def _backproject(T_world_cam: np.ndarray, K: np.ndarray, u: float, v: float, depth_m: float) -> np.ndarray:
    x = (u - K[0, 2]) / K[0, 0] * depth_m
    y = (v - K[1, 2]) / K[1, 1] * depth_m
    return (T_world_cam.astype(np.float64) @ np.array([x, y, depth_m, 1.0]))[:3]


@pytest.mark.parametrize("cam", FIXED_CAMERAS)
def test_camera_model_puts_the_goal_marker_where_the_renderer_draws_it(pick_place_env, cam):
    """Project the goal sphere's centre, read the rendered depth there, back-project: we land on it."""
    obs, _ = pick_place_env.reset(seed=5)
    puck = pick_place_env.expert_obs[-3:]  # the goal marker: a 3.5 cm sphere
    K, T, depth = obs["K_cam"][cam], obs["T_world_cam"][cam], obs["depths"][cam]
    uv, z_cam = _project(T, K, puck)
    h, w = depth.shape
    assert 0 <= uv[0] < w and 0 <= uv[1] < h, f"{cam}: puck projects outside the image at {uv}"
    u, v = round(uv[0]), round(uv[1])
    d = float(depth[v, u])
    # the visible puck surface is in front of its centre, by less than its size
    assert 0.0 < z_cam - d < 0.04, f"{cam}: depth {d:.3f} m vs puck centre at z_cam {z_cam:.3f} m"
    hit = _backproject(T, K, u, v, d)
    assert np.linalg.norm(hit - puck) < 0.045, f"{cam}: back-projected {hit} vs puck {puck}"


@pytest.mark.parametrize("cam", ["corner4", "topview"])
def test_depth_round_trip_finds_the_table_plane_and_image_is_upright(pick_place_env, cam):
    obs, _ = pick_place_env.reset(seed=1)
    K, T, depth = obs["K_cam"][cam], obs["T_world_cam"][cam], obs["depths"][cam]
    v, u = np.mgrid[0 : depth.shape[0], 0 : depth.shape[1]]
    z = depth.astype(np.float64)
    ok = z > 0
    pts = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)[ok]
    world = pts @ T[:3, :3].T.astype(np.float64) + T[:3, 3]
    # a large share of the pixels sees the table top, which is the plane z = 0
    assert np.mean(np.abs(world[:, 2]) < 0.01) > 0.2
    # upright image: world "up" (z) points towards the top rows of the picture.
    rows_world_z = [world[v[ok] == r, 2].mean() for r in (depth.shape[0] // 4, 3 * depth.shape[0] // 4)]
    hand = pick_place_env.hand_position()
    uv_hand, _ = _project(T, K, hand)
    uv_below, _ = _project(T, K, hand - np.array([0.0, 0.0, 0.15]))
    assert uv_below[1] > uv_hand[1], f"{cam}: a point below the hand must appear lower in the image"
    assert np.isfinite(rows_world_z).all()


def test_seeds_reproduce_and_vary_object_positions():
    env = MetaWorldEnv(MetaWorldEnvConfig(task="push", cameras=("corner4",), image_size=32))
    try:
        env.reset(seed=11, render=False)
        a = env.expert_obs.copy()
        env.reset(seed=12, render=False)
        b = env.expert_obs.copy()
        env.reset(seed=11, render=False)
        c = env.expert_obs.copy()
    finally:
        env.close()
    np.testing.assert_array_equal(a, c)
    assert np.linalg.norm(a[4:7] - b[4:7]) > 1e-3 or np.linalg.norm(a[-3:] - b[-3:]) > 1e-3


def test_state_is_proprioception_only_and_expert_solves_the_task():
    from metaworld.policies import ENV_POLICY_MAP

    env = MetaWorldEnv(MetaWorldEnvConfig(task="drawer-open", cameras=("corner4",), image_size=32))
    try:
        obs, info = env.reset(seed=0)
        assert obs["state"].shape == (4,) and obs["state"].dtype == np.float32
        np.testing.assert_allclose(obs["state"][:3], env.expert_obs[:3], atol=1e-6)
        assert obs["instruction"] in TASK_INSTRUCTIONS["drawer-open"]
        expert = ENV_POLICY_MAP["drawer-open-v3"]()
        success = False
        for _ in range(500):
            obs, _, terminated, truncated, info = env.step(expert.get_action(env.expert_obs), render=False)
            assert set(obs) == {"state", "instruction"}
            if terminated or truncated:
                success = info["success"]
                break
    finally:
        env.close()
    assert success


def test_task_names_cover_metaworld_and_errors_suggest():
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    assert {k[: -len("-v3")] for k in ALL_V3_ENVIRONMENTS} == set(TASK_INSTRUCTIONS)
    assert all(len(set(v)) >= 3 for v in TASK_INSTRUCTIONS.values())
    assert canonical_task_name("Door-Open-v3") == "door-open"
    with pytest.raises(ValueError, match="door-open"):
        canonical_task_name("door-opn")
    with pytest.raises(ValueError, match="fixed Meta-World cameras"):
        MetaWorldEnvConfig(task="push", cameras=("gripperPOV",))


def test_point_cloud_is_cropped_world_frame_and_sees_the_goal():
    from pointact.envs.metaworld import WORKSPACE_MAX_M, WORKSPACE_MIN_M

    env = MetaWorldEnv(MetaWorldEnvConfig(task="pick-place", image_size=128, points=True))
    try:
        obs, _ = env.reset(seed=5)
        goal = env.expert_obs[-3:]
    finally:
        env.close()
    pts = obs["points"]
    assert pts.shape[1] == 6 and 200 < len(pts) <= 1024
    assert np.all(pts[:, :3] >= np.array(WORKSPACE_MIN_M) - 1e-6)
    assert np.all(pts[:, :3] <= np.array(WORKSPACE_MAX_M) + 1e-6)
    # the blue goal sphere (radius 3.5 cm) is in the cloud, at its world position
    d = np.linalg.norm(pts[:, :3] - goal, axis=1)
    near = pts[d < 0.045]
    assert len(near) >= 3
    assert np.mean(near[:, 5] > near[:, 3] + 0.3) > 0.5, "points on the goal marker should be blue"


@pytest.mark.parametrize("task", ["pick-place", "door-open", "button-press-topdown"])
def test_one_pass_rgbd_render_gives_the_two_pass_images_bit_for_bit(task):
    """`render_mujoco_rgbd` (one colour pass, both buffers read) = a colour pass + a depth-only pass,
    on every fixed camera (the flipped corners and the upright top view) along an expert episode."""
    from metaworld.policies import ENV_POLICY_MAP

    from pointact.envs.base import render_mujoco_camera, render_mujoco_rgbd
    from pointact.envs.metaworld.env import _FLIPPED_CAMERAS

    env = MetaWorldEnv(MetaWorldEnvConfig(task=task, cameras=FIXED_CAMERAS, image_size=64))
    try:
        expert = ENV_POLICY_MAP[f"{task}-v3"]()
        env.reset(seed=5)
        sky = 0
        for step in range(40):
            if step % 8 == 0:
                for cam in FIXED_CAMERAS:
                    args = (env._renderer, env._env.data, env._cam_ids[cam], env._far_m)
                    flip = cam in _FLIPPED_CAMERAS
                    rgb, depth = render_mujoco_rgbd(*args, rotated_180=flip)
                    np.testing.assert_array_equal(rgb, render_mujoco_camera(*args, depth=False, rotated_180=flip))
                    np.testing.assert_array_equal(depth, render_mujoco_camera(*args, depth=True, rotated_180=flip))
                    assert rgb.flags.c_contiguous and depth.flags.c_contiguous and depth.dtype == np.float32
                    sky += int((depth == 0).sum())
            env.step(np.clip(expert.get_action(env.expert_obs), -1, 1).astype(np.float32))
        assert sky > 0  # some camera sees the sky: the skybox pixels were there to be masked
        obs = env.observe()
        assert set(obs["images"]) == set(obs["depths"]) == set(FIXED_CAMERAS)
    finally:
        env.close()


def test_object_labels_name_the_puck_goal_and_gripper_pixels_where_they_are():
    """Segmentation labels line up with the delivered depth (flipped cameras too) and land on the puck;
    the demo's top view does not see the puck under the arm, corner does, and the arm mask keeps it."""
    import dataclasses

    from pointact.envs.metaworld import OBJECT_LABELS
    from pointact.geometry import backproject_depth, make_point_cloud
    from pointact.geometry.pointcloud import point_labels
    from pointact.geometry.robot_mask import RobotMaskConfig
    from pointact.train.experiments import metaworld_demo

    env = MetaWorldEnv(MetaWorldEnvConfig(task="pick-place", cameras=("corner", "corner4", "topview"), image_size=128))
    try:
        obs, _ = env.reset(seed=3)
        labels = {c: env.object_labels(c) for c in env.cfg.cameras}
        puck = env.expert_obs[4:7]
    finally:
        env.close()
    code = {n: i for i, n in enumerate(OBJECT_LABELS)}
    for cam in ("corner", "corner4"):
        lab, depth = labels[cam], obs["depths"][cam]
        assert lab.shape == depth.shape and lab.dtype == np.int8
        np.testing.assert_array_equal(lab == code["none"], depth == 0)  # the same pixels hit something
        for name in ("object", "goal", "gripper", "table"):
            assert (lab == code[name]).sum() > 3, (cam, name)
        xyz, _ = backproject_depth(np.where(lab == code["object"], depth, 0), obs["K_cam"][cam], obs["T_world_cam"][cam])
        assert np.abs(xyz[:, :2] - puck[:2]).max() < 0.03, cam  # the puck: a 2 cm radius cylinder
    assert (labels["topview"] == code["object"]).sum() == 0  # hidden under the arm at the start
    demo = metaworld_demo().policy.point_cloud
    for cams, mask in ((("corner4", "topview"), None), (("corner", "corner4"), RobotMaskConfig.metaworld_arm())):
        cfg = dataclasses.replace(demo, cameras=cams, robot_mask=mask)
        _, _, source = make_point_cloud(obs, cfg, return_source=True)
        lab = point_labels(source, labels, obs, cfg)
        counts = {n: int((lab == code[n]).sum()) for n in ("object", "other")}
        if mask is None:
            old = counts
    assert counts["object"] > 1.4 * old["object"] and counts["other"] < old["other"] / 4, (old, counts)
