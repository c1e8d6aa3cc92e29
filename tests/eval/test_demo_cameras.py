"""The demo records the cameras its training config reads; the default recipe keeps the demo's."""

from __future__ import annotations

from pathlib import Path


def test_recording_cameras_follow_the_recipe_and_the_default_is_unchanged():
    from pointact.eval.demo import (
        DEMO_CAMERAS,
        demo_env_config,
        demo_train_config,
        recording_cameras,
    )
    from pointact.geometry.robot_mask import RobotMaskConfig

    demo = demo_train_config(Path("outputs/x"), Path("outputs/x/episodes"))
    assert recording_cameras(demo) == DEMO_CAMERAS == ("corner4", "topview")
    assert demo_env_config().cameras == DEMO_CAMERAS and demo.policy.point_cloud.robot_mask is None
    objects = demo_train_config(Path("outputs/x"), Path("outputs/x/episodes"), "metaworld_demo_objects")
    assert recording_cameras(objects) == ("corner4", "corner")  # the VLM view first, then the cloud's
    assert objects.policy.point_cloud.robot_mask == RobotMaskConfig.metaworld_arm()
    # the rest of the run is the demo's: only the cloud's cameras and mask differ
    pc = objects.policy.point_cloud
    assert pc.voxel_size_m == demo.policy.point_cloud.voxel_size_m and pc.max_points == demo.policy.point_cloud.max_points
    assert (objects.steps, objects.optim, objects.data) == (demo.steps, demo.optim, demo.data)
