"""The demo records the cameras its training config reads."""

from __future__ import annotations

import dataclasses
from pathlib import Path


def test_recording_cameras_follow_the_recipe():
    from pointact.eval.demo import (
        DEMO_CAMERAS,
        demo_env_config,
        demo_train_config,
        recording_cameras,
    )
    from pointact.geometry.robot_mask import RobotMaskConfig

    demo = demo_train_config(Path("outputs/x"), Path("outputs/x/episodes"))
    assert demo.name == "metaworld_demo"
    assert recording_cameras(demo) == ("corner4", "corner")  # the VLM view first, then the cloud's
    assert demo.policy.point_cloud.robot_mask == RobotMaskConfig.metaworld_arm()
    topview = demo_train_config(Path("outputs/x"), Path("outputs/x/episodes"), "metaworld_demo_topview")
    assert recording_cameras(topview) == DEMO_CAMERAS == ("corner4", "topview")
    assert demo_env_config().cameras == DEMO_CAMERAS and topview.policy.point_cloud.robot_mask is None
    # the rest of the run is the same but for the puck tasks' budget: the cloud's cameras and mask differ
    pc = topview.policy.point_cloud
    assert pc.voxel_size_m == demo.policy.point_cloud.voxel_size_m and pc.max_points == demo.policy.point_cloud.max_points
    assert (topview.steps, demo.steps) == (3600, 7200) and topview.optim == demo.optim
    assert demo.data.task_repeat == {"pick-place": 3, "push": 2} and topview.data.task_repeat is None
    assert dataclasses.replace(demo.data, task_repeat=None) == topview.data
    # the keyframe demo keeps the cloud it was measured with
    keyframe = demo_train_config(Path("outputs/x"), Path("outputs/x/episodes"), "metaworld_demo_keyframe")
    assert recording_cameras(keyframe) == DEMO_CAMERAS
