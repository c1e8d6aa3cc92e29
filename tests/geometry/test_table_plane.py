"""Table removal by a plane fitted per camera: it follows each camera's shifted, tilted table where
a fixed crop floor does not; deterministic; falls back to the nominal plane without a table."""

import json

import numpy as np
import pytest

from pointact.geometry import PointCloudConfig, make_point_cloud
from pointact.geometry import rotations as rot
from pointact.geometry.pointcloud import _camera_index
from pointact.geometry.table_plane import TablePlaneConfig, fit_table_planes, table_plane_mask

#: per camera: tilt axis (world, horizontal), tilt angle (deg), height offset (m) of its table
CAMERA_ERRORS = (((1.0, 0.0, 0.0), 2.0, 0.012), ((0.6, 0.8, 0.0), -1.5, -0.015))
TABLE, OBJECT, AIR = 0, 1, 2


def camera_view(axis, tilt_deg, offset_m, rng):
    """One camera's points of a table-top scene as its pose error places them in the world frame.

    The true scene: the table z = 0 on x in [-0.4, 0.4], y in [0.3, 0.9] (5 mm grid), a 6 cm
    box 3 cm tall at (0.1, 0.6) (top and sides, 3 mm grid) and 200 points in the air. The camera's
    error tilts everything it sees by ``tilt_deg`` about ``axis`` through (0, 0.6, 0) and lifts it
    by ``offset_m``; depth noise is 3 mm Gaussian. Returns ``xyz (M, 3)``, ``true_z (M,)`` (height
    above the true table) and ``kind (M,)`` (TABLE / OBJECT / AIR).
    """
    gx, gy = np.meshgrid(np.arange(-0.4, 0.4, 0.005), np.arange(0.3, 0.9, 0.005))
    table = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], 1)
    table = table[(np.abs(table[:, 0] - 0.1) > 0.03) | (np.abs(table[:, 1] - 0.6) > 0.03)]  # under the box
    s = np.arange(-0.03, 0.03 + 1e-9, 0.003)
    top = np.stack(np.meshgrid(s, s), -1).reshape(-1, 2)
    top = np.c_[top, np.full(len(top), 0.03)]
    h = np.arange(0.0015, 0.03, 0.003)
    side = np.stack(np.meshgrid(s, h), -1).reshape(-1, 2)
    sides = np.concatenate([np.c_[side[:, 0], np.full(len(side), sgn * 0.03), side[:, 1]] for sgn in (-1, 1)]
                           + [np.c_[np.full(len(side), sgn * 0.03), side[:, 0], side[:, 1]] for sgn in (-1, 1)])
    box = np.concatenate([top, sides]) + np.array([0.1, 0.6, 0.0])
    air = np.c_[rng.uniform(-0.4, 0.4, 200), rng.uniform(0.3, 0.9, 200), rng.uniform(0.1, 0.3, 200)]
    xyz = np.concatenate([table, box, air])
    kind = np.repeat([TABLE, OBJECT, AIR], [len(table), len(box), len(air)])
    R = rot.axis_angle_to_matrix(np.deg2rad(tilt_deg) * np.asarray(axis) / np.linalg.norm(axis))
    pivot = np.array([0.0, 0.6, 0.0])
    seen = (xyz - pivot) @ R.T + pivot + [0.0, 0.0, offset_m] + rng.normal(0.0, 0.003, xyz.shape)
    return seen, xyz[:, 2], kind


def two_camera_scene(seed=0):
    rng = np.random.default_rng(seed)
    views = [camera_view(*err, rng) for err in CAMERA_ERRORS]
    xyz, true_z, kind = (np.concatenate([v[i] for v in views]) for i in range(3))
    cam = np.repeat(np.arange(len(views)), [len(v[0]) for v in views])
    return xyz, cam, true_z, kind


def test_the_plane_of_each_camera_removes_its_table_and_keeps_the_object():
    xyz, cam, true_z, kind = two_camera_scene()
    cfg = TablePlaneConfig()
    planes, fitted = fit_table_planes(xyz, cam, cfg)
    assert fitted.all() and planes.shape == (2, 4)
    for c, (axis, tilt_deg, offset_m) in enumerate(CAMERA_ERRORS):
        R = rot.axis_angle_to_matrix(np.deg2rad(tilt_deg) * np.asarray(axis) / np.linalg.norm(axis))
        assert np.degrees(np.arccos(planes[c, :3] @ R[:, 2])) < 0.2  # the camera's own tilt
        assert abs(planes[c, :3] @ [0.0, 0.6, offset_m] + planes[c, 3]) < 0.002  # and its own offset
    keep = table_plane_mask(xyz, cam, cfg)
    tall = (kind == OBJECT) & (true_z > 0.012)
    for c in (0, 1):
        table_c = (kind == TABLE) & (cam == c)
        assert keep[table_c].mean() <= 0.01, (c, keep[table_c].mean())
        assert keep[tall & (cam == c)].mean() >= 0.9, (c, keep[tall & (cam == c)].mean())
        assert keep[(kind == AIR) & (cam == c)].all()
    # the fixed crop floor 1 cm above z = 0 instead keeps 59% of the high camera's table (11322
    # points, 6x the box's 1896) and cuts the lower third of the low camera's box
    floor = xyz[:, 2] > 0.01
    assert floor[(kind == TABLE) & (cam == 0)].mean() > 0.5
    assert (floor & (kind == TABLE)).sum() > 5 * (floor & (kind == OBJECT)).sum()
    assert floor[tall & (cam == 1)].mean() < 0.75
    assert (keep & (kind == TABLE)).sum() < 0.01 * (keep & (kind == OBJECT)).sum() + 50  # ~40 table vs ~2000 box points


def test_removal_is_deterministic_and_per_camera():
    xyz, cam, true_z, kind = two_camera_scene()
    cfg = TablePlaneConfig()
    np.testing.assert_array_equal(fit_table_planes(xyz, cam, cfg)[0], fit_table_planes(xyz, cam, cfg)[0])
    np.testing.assert_array_equal(table_plane_mask(xyz, cam, cfg), table_plane_mask(xyz, cam, cfg))
    # one plane for both cameras (no camera index) follows the high camera's table and cuts the
    # low camera's box (~6% of its points above 1.2 cm kept, against ~98% with a plane per camera)
    one = table_plane_mask(xyz, None, cfg)
    tall_low = (kind == OBJECT) & (true_z > 0.012) & (cam == 1)
    assert one[tall_low].mean() < 0.3 and table_plane_mask(xyz, cam, cfg)[tall_low].mean() > 0.9


def test_a_camera_without_table_falls_back_to_the_nominal_plane():
    rng = np.random.default_rng(1)
    xyz, cam, _, _ = two_camera_scene()
    air = np.c_[rng.uniform(-0.3, 0.3, (500, 2)), rng.uniform(0.05, 0.3, 500)]
    few = np.c_[rng.uniform(-0.3, 0.3, (40, 2)), np.full(40, 0.02)]  # 40 points near the table: too few
    xyz = np.concatenate([xyz, air, few])
    cam = np.concatenate([cam, np.full(540, 2)])
    cfg = TablePlaneConfig(height_m=0.005, min_inliers=100)
    planes, fitted = fit_table_planes(xyz, cam, cfg)
    np.testing.assert_array_equal(fitted, [True, True, False])
    np.testing.assert_allclose(planes[2], [0.0, 0.0, 1.0, -0.005])
    keep = table_plane_mask(xyz, cam, cfg)
    np.testing.assert_array_equal(keep[cam == 2], xyz[cam == 2, 2] > 0.005 + cfg.margin_m)
    # an empty camera (index 3 with no points) has the nominal plane too
    planes, fitted = fit_table_planes(xyz, cam, cfg, n_cameras=4)
    assert not fitted[3] and np.allclose(planes[3], cfg.nominal_plane)
    assert table_plane_mask(np.zeros((0, 3)), None, cfg).shape == (0,)


def test_config_validation():
    assert TablePlaneConfig(normal_hint=(0, 0, 2)).normal_hint == (0.0, 0.0, 1.0)
    for kwargs, match in [
        ({"normal_hint": (0, 0, 0)}, "normal_hint"),
        ({"normal_hint": (0, 1)}, "normal_hint"),
        ({"height_m": float("nan")}, "height_m"),
        ({"search_band_m": 0.0}, "search_band_m"),
        ({"margin_m": -0.01}, "margin_m"),
        ({"inlier_m": 0.05}, "must not exceed search_band_m"),
        ({"max_tilt_rad": 2.0}, "max_tilt_rad"),
        ({"iterations": 0}, "iterations"),
        ({"fit_points": 2}, "fit_points"),
        ({"min_inliers": 2000}, "must not exceed fit_points"),
        ({"iterations": 2.5}, "iterations"),
    ]:
        with pytest.raises(ValueError, match=match):
            TablePlaneConfig(**kwargs)
    with pytest.raises(ValueError, match="camera_index"):
        table_plane_mask(np.zeros((4, 3)), np.zeros(3, np.int64), TablePlaneConfig())


def test_point_cloud_config_json_round_trip():
    base = PointCloudConfig((-0.5, 0.3, -0.03), (0.5, 0.9, 0.35))
    assert "table_plane" not in base.to_dict()  # older checkpoint configs are unchanged
    assert json.loads(base.to_json()) == json.loads(PointCloudConfig((-0.5, 0.3, -0.03), (0.5, 0.9, 0.35)).to_json())
    cfg = PointCloudConfig((-0.5, 0.3, -0.03), (0.5, 0.9, 0.35), table_plane=TablePlaneConfig.metaworld())
    back = PointCloudConfig.from_dict(json.loads(cfg.to_json()))
    assert back == cfg and isinstance(back.table_plane, TablePlaneConfig)
    assert PointCloudConfig(table_plane={"margin_m": 0.02}).table_plane.margin_m == 0.02


def test_recipe_removes_the_table_of_a_ready_cloud_and_finds_each_points_camera():
    xyz, _, kind = camera_view(*CAMERA_ERRORS[0], np.random.default_rng(2))  # one camera: obs["points"]
    obs = {"points": np.c_[xyz, np.full((len(xyz), 3), 0.5)].astype(np.float32)}
    fixed = PointCloudConfig((-0.5, 0.3, 0.01), (0.5, 0.9, 0.35), voxel_size_m=None, max_points=100_000)
    plane = PointCloudConfig((-0.5, 0.3, -0.03), (0.5, 0.9, 0.35), voxel_size_m=None, max_points=100_000,
                             table_plane=TablePlaneConfig())
    _, _, src_fixed = make_point_cloud(obs, fixed, return_source=True)
    _, _, src_plane = make_point_cloud(obs, plane, return_source=True)
    assert (kind[src_fixed] == TABLE).sum() > 2000 and (kind[src_plane] == TABLE).sum() < 50
    assert (kind[src_plane] == OBJECT).sum() > 0.7 * (kind == OBJECT).sum()
    depth_obs = {"depths": {"b": np.ones((3, 3)), "a": np.ones((4, 5))}}
    source = np.array([0, 19, 20, 28])
    np.testing.assert_array_equal(_camera_index(depth_obs, fixed, source), [0, 0, 1, 1])  # "a" (20 px) first
    assert _camera_index(obs, fixed, source) is None


@pytest.mark.sim
def test_metaworld_table_with_camera_pose_error_is_removed():
    pytest.importorskip("metaworld")
    from pointact.envs.metaworld import (
        OBJECT_LABELS,
        WORKSPACE_MIN_TABLE_FIT_M,
        MetaWorldEnv,
        MetaWorldEnvConfig,
        metaworld_point_cloud_config,
    )
    from pointact.geometry.pointcloud import point_labels
    from pointact.geometry.sensor import SensorNoiseConfig, apply_sensor_noise, random_pose_error

    cams = ("corner4", "topview")
    env = MetaWorldEnv(MetaWorldEnvConfig(task="pick-place", cameras=cams))
    try:
        obs, _ = env.reset(seed=1)
        labels = {c: env.object_labels(c) for c in cams}
    finally:
        env.close()
    noise = SensorNoiseConfig(extrinsic_trans_m=0.01, extrinsic_rot_rad=float(np.deg2rad(1.0)), extrinsic_mode="fixed")
    rng = np.random.default_rng(3)  # a draw whose errors lift corner4's table above the fixed floor
    noisy = apply_sensor_noise(obs, noise, rng, pose_errors={c: random_pose_error(noise, rng) for c in sorted(cams)})
    fixed = metaworld_point_cloud_config(voxel_size_m=None, max_points=100_000)
    plane = metaworld_point_cloud_config(voxel_size_m=None, max_points=100_000,
                                         workspace_min=WORKSPACE_MIN_TABLE_FIT_M, table_plane=TablePlaneConfig.metaworld())
    table, puck = OBJECT_LABELS.index("table"), OBJECT_LABELS.index("object")

    def counts(o, cfg):
        _, _, source = make_point_cloud(o, cfg, return_source=True)
        lab = point_labels(source, labels, o, cfg)
        return int((lab == table).sum()), int((lab == puck).sum())

    clean_table, clean_puck = counts(obs, fixed)
    assert clean_table == 0 and clean_puck > 10
    assert counts(obs, plane) == (0, clean_puck)  # without pose error both remove the table alike
    fixed_table, _ = counts(noisy, fixed)
    plane_table, plane_puck = counts(noisy, plane)
    assert fixed_table > 200  # the fixed floor keeps a swath of table (~1000 points, 4x the rest of the cloud)
    assert plane_table <= 5 and plane_puck >= 0.9 * clean_puck
