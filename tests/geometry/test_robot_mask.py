"""Removal of the robot's own points with a box proxy placed from the arm state."""

import numpy as np
import pytest

from pointact.geometry import PointCloudConfig, make_point_cloud
from pointact.geometry import rotations as rot
from pointact.geometry.robot_mask import RobotBox, RobotMaskConfig, robot_point_mask


def test_boxes_follow_the_end_effector_pose():
    cfg = RobotMaskConfig(boxes=(RobotBox((0.0, 0.0, 0.1), (0.02, 0.03, 0.05)),), rotation_state_slice=(3, 6))
    ee = np.array([0.3, -0.2, 0.5])
    R = rot.axis_angle_to_matrix(np.array([0.0, np.pi / 2, 0.0]))  # EE z axis -> world x
    state = np.concatenate([ee, [0.0, np.pi / 2, 0.0], [0.04]])
    np.testing.assert_allclose(cfg.rotation(state), R, atol=1e-12)
    pts = ee + np.array([
        [0.1, 0, 0],       # box centre (EE z offset 0.1 along world x): inside
        [0.14, 0.0, 0.0],  # 4 cm further along EE z, half extent 5 cm: inside
        [0.1, 0.0, 0.03],  # world z = -EE x: 3 cm, half extent 2 cm: outside
        [0.1, 0.025, 0],   # EE y: 2.5 cm, half extent 3 cm: inside
        [0.0, 0.0, 0.1],   # where the box would be without the rotation: outside
    ])
    np.testing.assert_array_equal(robot_point_mask(pts, ee, R, cfg), [True, True, False, True, False])
    with pytest.raises(ValueError, match="rotation_state_slice"):
        cfg.rotation(np.zeros(4))
    with pytest.raises(ValueError, match="half extents > 0"):
        RobotBox((0, 0, 0), (0.1, 0.0, 0.1))


@pytest.mark.sim
def test_metaworld_gripper_points_are_removed():
    pytest.importorskip("metaworld")
    from pointact.envs.metaworld import MetaWorldEnv, MetaWorldEnvConfig, metaworld_point_cloud_config

    env = MetaWorldEnv(MetaWorldEnvConfig(task="pick-place", cameras=("corner4", "topview")))
    try:
        obs, _ = env.reset(seed=1)
        obs, *_ = env.step(np.array([0.0, 0.0, -1.0, 0.0], np.float32))
    finally:
        env.close()
    base = metaworld_point_cloud_config(voxel_size_m=None, max_points=100_000)
    masked = metaworld_point_cloud_config(voxel_size_m=None, max_points=100_000, robot_mask=RobotMaskConfig.metaworld())
    c0, _ = make_point_cloud(obs, base)
    c1, _ = make_point_cloud(obs, masked)
    ee = obs["state"][:3]
    near0 = np.linalg.norm(c0 - ee, axis=1) < 0.08
    near1 = np.linalg.norm(c1 - ee, axis=1) < 0.08
    assert near0.sum() > 40 and near1.sum() <= 0.15 * near0.sum()  # the gripper is gone
    far = np.linalg.norm(c0 - ee, axis=1) > 0.25
    assert far.sum() == (np.linalg.norm(c1 - ee, axis=1) > 0.25).sum()  # the rest of the scene is untouched
    assert PointCloudConfig.from_dict(masked.to_dict()) == masked
