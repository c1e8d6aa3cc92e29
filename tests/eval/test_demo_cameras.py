"""The demo records the cameras its training config reads."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest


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


def test_the_demo_caches_the_features_of_a_frozen_vlm_only():
    """The Meta-World demo's frozen VLM is encoded once per frame into ``<out>/vlm_cache``; the LIBERO
    demo trains its VLM, so a cache (whose features would go stale) is not set, and the policy would
    refuse one."""
    from pointact.eval.demo import demo_train_config
    from pointact.policy import make_policy

    out = Path("outputs/x")
    metaworld = demo_train_config(out, out / "episodes")
    assert metaworld.policy.vlm.freeze and metaworld.vlm_cache_dir == str(out / "vlm_cache")
    for experiment in ("libero_object_demo", "libero_spatial_demo_keyframe"):
        libero = demo_train_config(out, out / "episodes", experiment)
        assert not libero.policy.vlm.freeze and libero.vlm_cache_dir == "" and libero.vlm_cache_path is None
    policy = make_policy(demo_train_config(out, out / "episodes", "libero_object_demo").policy)
    assert any(p.requires_grad for p in policy.vlm_backbone.parameters())
    with pytest.raises(ValueError, match="frozen VLM"):
        policy.attach_vlm_feature_cache(out / "vlm_cache")


@pytest.mark.sim
def test_env_settings_are_found_from_another_working_directory(tmp_path, monkeypatch):
    """A run trained with a relative store root (``outputs/demo/episodes``, as ``make demo`` writes it)
    evaluated from elsewhere: its cameras come from the store found under the checkpoint's parents,
    not the default cameras (which the checkpoint does not read)."""
    import json

    pytest.importorskip("metaworld")
    from pointact.envs.metaworld import MetaWorldEnvConfig
    from pointact.envs.metaworld.collect import collect_metaworld
    from pointact.eval.metaworld import load_env_config

    repo = tmp_path / "clone"
    collect_metaworld(["reach"], 1, repo / "outputs/demo/episodes", workers=1,
                      env=MetaWorldEnvConfig(image_size=32, cameras=("corner", "corner4")), progress=False)
    ckpt = repo / "outputs/demo/train/checkpoints/last"
    ckpt.mkdir(parents=True)
    (ckpt / "train_config.json").write_text(json.dumps({"data": {"root": "outputs/demo/episodes"}}))
    monkeypatch.chdir(tmp_path)  # not the directory training ran from
    env = load_env_config(ckpt)
    assert env.cameras == ("corner", "corner4") and env.image_size == 32
    assert MetaWorldEnvConfig().cameras != env.cameras
    (ckpt / "train_config.json").write_text(json.dumps({"data": {"root": "gone/episodes"}}))
    assert load_env_config(ckpt, default=MetaWorldEnvConfig(image_size=48)).image_size == 48
