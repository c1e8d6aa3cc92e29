"""The depth-sensor model: each effect's statistics match its configured level; off is bit-identical."""

import dataclasses
import math

import numpy as np
import pytest

from pointact.geometry import PointCloudConfig, look_at, make_intrinsics, make_point_cloud
from pointact.geometry import rotations as rot
from pointact.geometry.sensor import SensorNoiseConfig, apply_sensor_noise, perturb_depth, random_pose_error


def test_axial_noise_grows_with_depth_squared():
    cfg = SensorNoiseConfig(axial_sigma_m=0.001, axial_sigma_quad_per_m=0.004)
    rng = np.random.default_rng(0)
    for z in (0.5, 1.0, 2.0):
        d = perturb_depth(np.full((200, 200), z, np.float32), cfg, rng)
        want = 0.001 + 0.004 * z**2
        assert abs(d.std() / want - 1) < 0.03, (z, d.std(), want)
        assert abs(d.mean() - z) < 3 * want / 200


def test_lateral_noise_displaces_pixels_by_rounded_gaussians():
    h = w = 120
    sigma = 0.7
    idx = np.arange(h * w, dtype=np.float64).reshape(h, w)
    depth = (1.0 + 1e-4 * idx).astype(np.float32)  # every pixel's depth names its pixel
    out = perturb_depth(depth, SensorNoiseConfig(lateral_sigma_px=sigma), np.random.default_rng(1))
    src = np.rint((out.astype(np.float64) - 1.0) / 1e-4).astype(np.int64)
    dv = src // w - np.arange(h)[:, None]
    du = src % w - np.arange(w)[None, :]
    inner = (slice(4, -4), slice(4, -4))  # away from the clipped border
    for d in (du[inner], dv[inner]):
        for k in (0, 1, 2):
            p = 0.5 * (math.erf((k + 0.5) / (sigma * math.sqrt(2))) - math.erf((k - 0.5) / (sigma * math.sqrt(2))))
            got = np.mean(np.abs(d) == k) / (1 if k == 0 else 2)
            assert abs(got - p) < 0.015, (k, got, p)


def test_flying_pixels_only_on_edges_and_between_the_surfaces():
    h, w = 100, 100
    depth = np.full((h, w), 0.5, np.float32)
    depth[:, 50:] = 1.5
    p = 0.4
    rng = np.random.default_rng(2)
    outs = np.stack([perturb_depth(depth, SensorNoiseConfig(flying_pixel_prob=p), rng) for _ in range(20)])
    changed = outs != depth[None]
    assert not changed[:, :, :49].any() and not changed[:, :, 51:].any()  # only the two edge columns
    frac = changed[:, :, 49:51].mean()
    assert abs(frac - p) < 0.03
    vals = outs[changed]
    assert vals.min() >= 0.5 and vals.max() <= 1.5 and 0.8 < vals.mean() < 1.2


def test_dropout_and_holes_match_their_rates():
    rng = np.random.default_rng(3)
    depth = np.ones((100, 100), np.float32)
    drop = np.stack([perturb_depth(depth, SensorNoiseConfig(dropout_prob=0.05), rng) for _ in range(20)])
    assert abs((drop == 0).mean() - 0.05) < 0.003
    holes = np.stack([perturb_depth(depth, SensorNoiseConfig(holes_per_image=2, hole_radius_px=3), rng)
                      for _ in range(300)])
    want = 2 * math.pi * 9 * (1.5**3 - 0.5**3) / 3  # n * pi * E[r^2], r = 3 * U(0.5, 1.5)
    got = (holes == 0).sum(axis=(1, 2)).mean()
    assert abs(got / want - 1) < 0.12, (got, want)


def test_extrinsic_errors_gaussian_and_fixed():
    rng = np.random.default_rng(4)
    g = SensorNoiseConfig(extrinsic_trans_m=0.01, extrinsic_rot_rad=np.deg2rad(1.0))
    errs = np.stack([random_pose_error(g, rng) for _ in range(4000)])
    assert np.allclose(errs[:, :3, 3].std(0), 0.01, rtol=0.06)
    aa = rot.matrix_to_axis_angle(errs[:, :3, :3])
    assert np.allclose(aa.std(0), np.deg2rad(1.0), rtol=0.06)
    f = SensorNoiseConfig(extrinsic_trans_m=0.03, extrinsic_rot_rad=np.deg2rad(3.0), extrinsic_mode="fixed")
    errs = np.stack([random_pose_error(f, rng) for _ in range(200)])
    np.testing.assert_allclose(np.linalg.norm(errs[:, :3, 3], axis=1), 0.03, rtol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(rot.matrix_to_axis_angle(errs[:, :3, :3]), axis=1), np.deg2rad(3.0),
                               rtol=1e-6)
    assert np.abs(errs[:, :3, 3].mean(0)).max() < 0.006  # random directions


def _obs():
    K = make_intrinsics(40.0, 40.0, 23.5, 17.5)
    T = look_at(np.array([0.6, -0.5, 0.7]), np.zeros(3))
    _, u = np.mgrid[0:36, 0:48]
    depth = (0.9 + 0.002 * u + 0.3 * (u > 30)).astype(np.float32)
    return {"depths": {"a": depth}, "K_cam": {"a": K}, "T_world_cam": {"a": T},
            "images": {"a": np.full((36, 48, 3), 128, np.uint8)}, "state": np.zeros(4, np.float32)}


def test_off_is_bit_identical_and_seeded():
    obs = _obs()
    assert apply_sensor_noise(obs, SensorNoiseConfig(), np.random.default_rng(0)) is obs
    assert apply_sensor_noise(obs, None, np.random.default_rng(0)) is obs
    lvl = SensorNoiseConfig.level(1.0, extrinsic_cm=2.0, extrinsic_deg=2.0)
    a = apply_sensor_noise(obs, lvl, np.random.default_rng(7))
    b = apply_sensor_noise(obs, lvl, np.random.default_rng(7))
    np.testing.assert_array_equal(a["depths"]["a"], b["depths"]["a"])
    np.testing.assert_array_equal(a["T_world_cam"]["a"], b["T_world_cam"]["a"])
    assert not np.array_equal(a["depths"]["a"], obs["depths"]["a"])
    move = np.linalg.norm(a["T_world_cam"]["a"][:3, 3] - obs["T_world_cam"]["a"][:3, 3])
    assert abs(move - 0.02) < 1e-5
    assert SensorNoiseConfig.level(0.0).is_off


def test_point_cloud_config_field_defaults_and_round_trip():
    base = PointCloudConfig()
    assert base.sensor_noise is None and base.robot_mask is None
    assert "sensor_noise" not in base.to_dict()  # old checkpoint configs are unchanged
    cfg = dataclasses.replace(base, sensor_noise=SensorNoiseConfig.level(2.0))
    back = PointCloudConfig.from_dict(cfg.to_dict())
    assert back == cfg and isinstance(back.sensor_noise, SensorNoiseConfig)
    # make_point_cloud never adds noise itself: the same cloud with and without the field
    obs = _obs()
    c0, f0 = make_point_cloud(obs, base)
    c1, f1 = make_point_cloud(obs, cfg)
    np.testing.assert_array_equal(c0, c1)
    np.testing.assert_array_equal(f0, f1)


def test_config_validation():
    with pytest.raises(ValueError, match="dropout_prob is a probability"):
        SensorNoiseConfig(dropout_prob=2.0)
    with pytest.raises(ValueError, match="must be a finite number >= 0"):
        SensorNoiseConfig(axial_sigma_m=-1.0)
    with pytest.raises(ValueError, match=r"np\.deg2rad"):
        SensorNoiseConfig(extrinsic_rot_rad=5.0)
