"""Cameras, back-projection, crop / voxel / sample invariants and the make_point_cloud recipe."""

import dataclasses

import numpy as np
import pytest

from pointact.geometry import (
    PointCloudConfig,
    backproject_depth,
    crop_to_box,
    depth_to_metres,
    intrinsics_from_fov,
    invert_transform,
    look_at,
    make_intrinsics,
    make_point_cloud,
    organized_normals,
    organized_points,
    project_points,
    sample_points,
    voxel_downsample,
)

H, W = 48, 64


def _scene_camera(eye=(0.8, -0.6, 0.9), target=(0.0, 0.0, 0.1)):
    K = make_intrinsics(70.0, 72.0, 31.2, 24.7)
    T = look_at(np.array(eye), np.array(target))
    return K, T


def _plane_depth(K, T, z_plane=0.0):
    """Ray-cast depth of the world plane z = z_plane seen by camera (K, T)."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    rays_w = rays_cam @ T[:3, :3].T.astype(np.float64)
    s = (z_plane - T[2, 3]) / rays_w[..., 2]  # along-ray scale where z_cam = 1
    depth = np.where(s > 0, s, 0.0)
    return depth.astype(np.float32)


def test_look_at_is_opencv():
    K, T = _scene_camera()
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
    assert np.isclose(np.linalg.det(T[:3, :3]), 1.0, atol=1e-6)
    # The target projects to the principal point, in front of the camera.
    uv, d = project_points(np.array([[0.0, 0.0, 0.1]]), K, T)
    np.testing.assert_allclose(uv[0], K[:2, 2], atol=1e-4)
    assert d[0] > 0
    # A point above the target (world +z) appears higher in the image: smaller row v.
    uv_up, _ = project_points(np.array([[0.0, 0.0, 0.3]]), K, T)
    assert uv_up[0, 1] < uv[0, 1]
    np.testing.assert_allclose(invert_transform(T) @ T, np.eye(4), atol=1e-6)


def test_backproject_then_project_lands_on_original_pixels_and_depths():
    K, T = _scene_camera()
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.3, 2.0, size=(H, W)).astype(np.float32)
    depth[5, 7] = 0.0
    depth[10, 3] = np.nan
    depth[20, 30] = np.inf
    xyz, rgb = backproject_depth(depth, K, T)
    assert rgb is None and xyz.dtype == np.float32 and len(xyz) == H * W - 3
    uv, d = project_points(xyz, K, T)
    valid = np.isfinite(depth) & (depth > 0)
    v, u = np.nonzero(valid)  # row-major order, as backproject_depth returns
    np.testing.assert_allclose(uv[:, 0], u, atol=2e-3)
    np.testing.assert_allclose(uv[:, 1], v, atol=2e-3)
    np.testing.assert_allclose(d, depth[valid], rtol=1e-5)


def test_backproject_plane_lands_on_plane_with_colours():
    K, T = _scene_camera()
    depth = _plane_depth(K, T, z_plane=0.05)
    img = np.random.default_rng(1).integers(0, 256, size=(H, W, 3), dtype=np.uint8)
    xyz, rgb = backproject_depth(depth, K, T, rgb=img)
    np.testing.assert_allclose(xyz[:, 2], 0.05, atol=1e-5)
    np.testing.assert_allclose(rgb, img.reshape(-1, 3)[(depth > 0).reshape(-1)] / 255.0, atol=1e-7)
    assert rgb.min() >= 0 and rgb.max() <= 1
    # Normals of a plane point up toward the camera.
    pts, valid = organized_points(depth, K, T)
    n = organized_normals(pts, valid, T[:3, 3])[valid]
    np.testing.assert_allclose(n, np.broadcast_to([0, 0, 1], n.shape), atol=1e-4)


def test_intrinsics_from_fov_and_depth_units():
    K = intrinsics_from_fov(np.deg2rad(45.0), 256, 256)
    assert np.isclose(K[0, 0], 128 / np.tan(np.deg2rad(22.5)))
    assert np.isclose(K[0, 2], 127.5)
    with pytest.raises(ValueError, match="depth_to_metres"):
        backproject_depth(np.ones((4, 4), np.uint16), K, np.eye(4))
    np.testing.assert_allclose(depth_to_metres(np.array([1500], np.uint16), "mm"), [1.5])
    with pytest.raises(ValueError, match="degrees"):
        intrinsics_from_fov(45.0, 10, 10)


def test_crop_voxel_sample_invariants():
    rng = np.random.default_rng(2)
    xyz = rng.uniform(-1, 1, size=(20000, 3)).astype(np.float32)
    lo, hi = np.array([-0.5, -0.3, -0.2]), np.array([0.4, 0.5, 0.6])
    m = crop_to_box(xyz, lo, hi)
    inside = xyz[m]
    assert (inside >= lo).all() and (inside <= hi).all()
    outside = xyz[~m]
    assert ((outside < lo) | (outside > hi)).any(axis=1).all()

    vs = 0.1
    keep = voxel_downsample(xyz, vs)
    keys = np.floor(xyz / vs).astype(np.int64)
    assert len(np.unique(keys[keep], axis=0)) == len(keep)  # at most one per voxel
    assert len(keep) == len(np.unique(keys, axis=0))  # every occupied voxel kept
    assert np.all(np.diff(keep) > 0)
    np.testing.assert_array_equal(keep, voxel_downsample(xyz, vs))  # deterministic
    keep_r = voxel_downsample(xyz, vs, rng=np.random.default_rng(3))
    assert len(keep_r) == len(keep) and not np.array_equal(keep_r, keep)
    assert len(np.unique(keys[keep_r], axis=0)) == len(keep_r)

    for method in ("random", "fps"):
        idx = sample_points(xyz[:3000], 500, method, np.random.default_rng(4))
        assert len(idx) == 500 and len(np.unique(idx)) == 500 and idx.max() < 3000
    np.testing.assert_array_equal(sample_points(xyz[:100], 500), np.arange(100))
    np.testing.assert_array_equal(sample_points(xyz, 64), sample_points(xyz, 64))
    np.testing.assert_array_equal(sample_points(len(xyz), 64), sample_points(xyz, 64))  # count form
    with pytest.raises(ValueError, match="fps sampling needs the coordinates"):
        sample_points(100, 10, "fps")


def test_fps_spreads_points_better_than_random():
    rng = np.random.default_rng(5)
    # A dense blob plus a few far points: FPS must pick the far ones.
    xyz = np.concatenate([rng.normal(0, 0.01, size=(2000, 3)), np.eye(3) * 5.0]).astype(np.float32)
    idx = sample_points(xyz, 10, "fps", rng)
    assert {2000, 2001, 2002} <= set(idx.tolist())


def _obs(two_views=True):
    K1, T1 = _scene_camera()
    K2, T2 = _scene_camera(eye=(-0.7, 0.7, 0.8))
    rng = np.random.default_rng(6)
    obs = {"images": {}, "depths": {}, "K_cam": {}, "T_world_cam": {}}
    for cam, K, T in [("front", K1, T1), ("side", K2, T2)][: 2 if two_views else 1]:
        obs["depths"][cam] = _plane_depth(K, T, 0.0)
        obs["images"][cam] = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        obs["K_cam"][cam], obs["T_world_cam"][cam] = K, T
    obs["state"] = np.zeros(4, np.float32)
    obs["instruction"] = "push"
    return obs


def test_make_point_cloud_pipeline():
    obs = _obs()
    cfg = PointCloudConfig((-0.3, -0.3, -0.01), (0.3, 0.3, 0.2), voxel_size_m=0.02, max_points=300)
    coord, feat = make_point_cloud(obs, cfg)
    assert coord.dtype == np.float32 and feat.dtype == np.float32
    assert coord.shape == (300, 3) and feat.shape == (300, 6) and cfg.in_channels == 6
    np.testing.assert_array_equal(feat[:, :3], coord)
    assert (coord >= np.array(cfg.workspace_min)).all() and (coord <= np.array(cfg.workspace_max)).all()
    keys = np.floor(coord / 0.02).astype(np.int64)
    assert len(np.unique(keys, axis=0)) == len(coord)
    assert (feat[:, 3:] >= 0).all() and (feat[:, 3:] <= 1).all()
    # Deterministic without rng, different with rng.
    c2, _ = make_point_cloud(obs, cfg)
    np.testing.assert_array_equal(coord, c2)
    c3, _ = make_point_cloud(obs, cfg, rng=np.random.default_rng(1))
    assert not np.array_equal(coord, c3)
    # Both views contribute: more voxels than one view alone.
    cfg_all = PointCloudConfig(cfg.workspace_min, cfg.workspace_max, voxel_size_m=0.02, max_points=10**6)
    n_two = len(make_point_cloud(obs, cfg_all)[0])
    n_one = len(make_point_cloud(_obs(two_views=False), cfg_all)[0])
    assert n_two > n_one
    # Ready points give the same cloud as the depths they came from.
    xyz, rgb = backproject_depth(obs["depths"]["front"], obs["K_cam"]["front"], obs["T_world_cam"]["front"],
                                 obs["images"]["front"])
    c_pts, f_pts = make_point_cloud({"points": np.concatenate([xyz, rgb], 1)}, cfg_all)
    c_dep, f_dep = make_point_cloud(_obs(two_views=False), cfg_all)
    np.testing.assert_array_equal(c_pts, c_dep)
    np.testing.assert_array_equal(f_pts, f_dep)
    # Normals layout.
    cfg_n = PointCloudConfig(cfg.workspace_min, cfg.workspace_max, features="xyz_rgb_normal", max_points=200)
    _, fn = make_point_cloud(obs, cfg_n)
    assert fn.shape == (200, 9)
    np.testing.assert_allclose(fn[:, 6:], np.broadcast_to([0, 0, 1], (200, 3)), atol=1e-3)


def test_make_point_cloud_errors_say_what_is_wrong():
    obs = _obs()
    del obs["T_world_cam"]["side"]
    with pytest.raises(ValueError, match=r"'side'.*T_world_cam"):
        make_point_cloud(obs, PointCloudConfig())
    obs = _obs()
    obs["images"]["front"] = obs["images"]["front"][:10]
    with pytest.raises(ValueError, match=r"rgb must be \(48, 64, 3\)"):
        make_point_cloud(obs, PointCloudConfig())
    cfg = PointCloudConfig((5.0, 5.0, 5.0), (6.0, 6.0, 6.0))
    with pytest.raises(ValueError, match=r"empty after cropping.*\(5.0, 5.0, 5.0\).*6144 points before"):
        make_point_cloud(_obs(), cfg)
    with pytest.raises(ValueError, match="neither 'depths'"):
        make_point_cloud({"state": np.zeros(3)}, PointCloudConfig())


def test_config_validation_and_round_trip():
    with pytest.raises(ValueError, match="voxel_size_m must be > 0"):
        PointCloudConfig(voxel_size_m=0.0)
    with pytest.raises(ValueError, match="workspace_min must be < workspace_max"):
        PointCloudConfig((0, 0, 0), (1, -1, 1))
    with pytest.raises(ValueError, match="features"):
        PointCloudConfig(features="rgbd")
    cfg = PointCloudConfig([0, 0, 0], [1, 1, 1], cameras=["a"], sampling="fps")
    assert PointCloudConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.workspace_center == (0.5, 0.5, 0.5)
    assert cfg.feature_slices() == {"xyz": slice(0, 3), "rgb": slice(3, 6)}


def test_unknown_camera_parameters_are_refused():
    obs = _obs(two_views=False)
    obs["K_cam"]["front"] = np.full((3, 3), np.nan, np.float32)
    with pytest.raises(ValueError, match=r"'front' has non-finite K_cam"):
        make_point_cloud(obs, PointCloudConfig())


def test_end_effector_offsets_are_points_minus_the_state_position():
    obs = _obs()
    obs["state"] = np.array([9.0, 0.1, -0.2, 0.15, 0.5], np.float32)  # ee xyz in columns 1:4
    cfg = PointCloudConfig((-0.3, -0.3, -0.01), (0.3, 0.3, 0.2), features="xyz_rgb_ee", max_points=200,
                           ee_state_slice=(1, 4))
    coord, feat = make_point_cloud(obs, cfg)
    assert cfg.in_channels == 9 and feat.shape == (200, 9)
    assert cfg.feature_slices()["ee"] == slice(6, 9)
    np.testing.assert_allclose(feat[:, 6:9], coord - obs["state"][1:4], atol=1e-6)
    np.testing.assert_array_equal(feat[:, :6], make_point_cloud(obs, dataclasses.replace(cfg, features="xyz_rgb"))[1])
    with pytest.raises(ValueError, match=r"has no 'state'.*features='xyz_rgb'"):
        make_point_cloud({k: v for k, v in obs.items() if k != "state"}, cfg)
    with pytest.raises(ValueError, match=r"state has 2 values; set point_cloud.ee_state_slice"):
        make_point_cloud({**obs, "state": np.zeros(2)}, cfg)
    with pytest.raises(ValueError, match="ee_state_slice must be"):
        PointCloudConfig(features="xyz_rgb_ee", ee_state_slice=(0, 2))


@pytest.mark.parametrize("features", ["xyz_rgb", "xyz_rgb_normal"])
def test_point_sources_carry_pixel_labels_through_crop_voxels_sampling_and_robot_mask(features):
    """``return_source``: each point's pixel; labels read there are the labels of the points themselves."""
    from pointact.geometry import RobotBox, RobotMaskConfig
    from pointact.geometry.pointcloud import point_labels

    obs = _obs()
    obs["state"] = np.array([0.05, 0.0, 0.0, 0.0], np.float32)
    cfg = PointCloudConfig((-0.3, -0.3, -0.01), (0.3, 0.3, 0.2), voxel_size_m=0.02, max_points=150,
                           features=features, robot_mask=RobotMaskConfig(boxes=(RobotBox((0, 0, 0), (0.05, 0.3, 0.1)),)))
    coord, feat, source = make_point_cloud(obs, cfg, rng=np.random.default_rng(3), return_source=True)
    c2, f2 = make_point_cloud(obs, cfg, rng=np.random.default_rng(3))
    np.testing.assert_array_equal(coord, c2)  # tracking changes no point
    np.testing.assert_array_equal(feat, f2)
    assert source.dtype == np.int64 and source.shape == (150,)
    # a label image that is the pixels' own world x (mm): read at the sources it gives each point's x
    labels = {}
    for cam in obs["depths"]:
        xyz_hw, _ = organized_points(obs["depths"][cam], obs["K_cam"][cam], obs["T_world_cam"][cam])
        labels[cam] = np.round(1000 * xyz_hw[..., 0]).astype(np.int64)
    np.testing.assert_allclose(point_labels(source, labels, obs, cfg), 1000 * coord[:, 0], atol=1.0)
    assert not (np.abs(coord[:, 0] - 0.05) < 0.05).any()  # the robot box took its points out
    # both cameras' pixels are in the cloud (the side camera's sources start after the front's H * W)
    assert (source < H * W).any() and (source >= H * W).any()
    with pytest.raises(ValueError, match="label image for every cloud camera"):
        point_labels(source, {"front": labels["front"]}, obs, cfg)
    with pytest.raises(ValueError, match="like its depth image"):
        point_labels(source, {c: lab[:-1] for c, lab in labels.items()}, obs, cfg)
