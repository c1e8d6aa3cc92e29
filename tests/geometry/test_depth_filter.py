"""The depth filters: the median against a per-pixel reference, noise pulled back onto the surface,
depth edges kept (no smear), holes neither filled nor grown; the speckle filter drops flying pixels
and keeps a small object's outline; their place in the cloud recipe."""

import json

import numpy as np
import pytest

from pointact.geometry import DepthFilterConfig, PointCloudConfig, make_intrinsics, make_point_cloud
from pointact.geometry.depth_filter import drop_isolated_readings, filter_depth, median_filter_depth
from pointact.geometry.sensor import SensorNoiseConfig, perturb_depth


def reference_median(depth, kernel):
    """Per-pixel loop: the lower median of the valid readings of each valid pixel's window."""
    h, w = depth.shape
    r = kernel // 2
    valid = np.isfinite(depth) & (depth > 0)
    out = depth.astype(np.float32).copy()
    for v in range(h):
        for u in range(w):
            if not valid[v, u]:
                continue
            win = depth[max(v - r, 0):v + r + 1, max(u - r, 0):u + r + 1]
            vals = np.sort(win[np.isfinite(win) & (win > 0)])
            out[v, u] = vals[(len(vals) - 1) // 2]
    return out


@pytest.mark.parametrize("kernel", [3, 5])
def test_matches_a_per_pixel_reference_with_holes_and_nan(kernel):
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.4, 1.2, (17, 23)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.15] = 0.0
    depth[2, 3] = np.nan
    depth[0, :] = 0.0  # a whole invalid border row
    out = median_filter_depth(depth, kernel)
    ref = reference_median(depth, kernel)
    valid = np.isfinite(depth) & (depth > 0)
    np.testing.assert_array_equal(out[valid], ref[valid])
    np.testing.assert_array_equal(out[~valid], depth[~valid])  # holes stay holes (0 stays 0, NaN stays NaN)
    assert out.dtype == np.float32


def test_noise_is_pulled_back_and_a_depth_edge_is_not_smeared():
    rng = np.random.default_rng(1)
    truth = np.full((64, 64), 1.0, np.float32)
    truth[20:44, 20:44] = 0.8  # a box 20 cm in front of the table
    noisy = truth + rng.normal(0.0, 0.003, truth.shape).astype(np.float32)
    flying = (slice(22, 40, 4), 19)  # readings halfway across the box's left edge, away from its corners
    noisy[flying] = 0.9
    out = median_filter_depth(noisy, 3)
    assert np.abs(out - truth).mean() < 0.5 * np.abs(noisy - truth).mean()
    assert np.abs(out[flying] - truth[flying]).max() < 0.01  # the flying pixels are back on the table
    # every output reading is on one side of the edge or the other: nothing between 0.82 and 0.98
    assert not ((out > 0.82) & (out < 0.98)).any()


def test_sensor_noise_lateral_lift_on_a_tilted_plane_is_reduced():
    """The sensor model's lateral noise on a plane seen at a grazing angle (depth changing by ~1 cm
    per pixel row) puts readings off the plane; the median puts most of them back."""
    rows = np.arange(96, dtype=np.float32)[:, None]
    truth = np.broadcast_to(0.6 + 0.01 * rows, (96, 96)).astype(np.float32)
    cfg = SensorNoiseConfig(lateral_sigma_px=0.5)
    noisy = perturb_depth(truth, cfg, np.random.default_rng(2))
    inner = (slice(2, -2), slice(2, -2))
    err_noisy = np.abs(noisy - truth)[inner]
    err_filtered = np.abs(median_filter_depth(noisy, 3) - truth)[inner]
    assert (err_noisy > 0.005).mean() > 0.3  # a third of the readings are a row off
    assert (err_filtered > 0.005).mean() < 0.5 * (err_noisy > 0.005).mean()


def test_validation():
    with pytest.raises(ValueError, match="odd number"):
        median_filter_depth(np.ones((4, 4)), 4)
    with pytest.raises(ValueError, match="odd number"):
        median_filter_depth(np.ones((4, 4)), 1)
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        median_filter_depth(np.ones((4, 4, 1)), 3)
    with pytest.raises(ValueError, match="median_kernel"):
        PointCloudConfig(depth_filter={"median_kernel": 2})
    with pytest.raises(ValueError, match="neighbour_gap_m"):
        DepthFilterConfig(neighbour_gap_m=0.0)
    with pytest.raises(ValueError, match="does nothing"):
        DepthFilterConfig(median_kernel=None)


def test_config_round_trip_and_recipe():
    base = PointCloudConfig((-1.0, -1.0, -1.0), (1.0, 1.0, 3.0), voxel_size_m=None, max_points=100_000)
    assert "depth_filter" not in base.to_dict()  # older checkpoint configs are unchanged
    cfg = PointCloudConfig((-1.0, -1.0, -1.0), (1.0, 1.0, 3.0), voxel_size_m=None, max_points=100_000,
                           depth_filter=DepthFilterConfig(neighbour_gap_m=0.02))
    back = PointCloudConfig.from_dict(json.loads(cfg.to_json()))
    assert back == cfg and isinstance(back.depth_filter, DepthFilterConfig)
    # a fronto-parallel wall at 1 m with 3 mm noise: the filtered cloud lies closer to the wall,
    # and it has the same pixels (the filter neither adds nor drops a reading)
    rng = np.random.default_rng(3)
    depth = (1.0 + rng.normal(0.0, 0.003, (48, 64))).astype(np.float32)
    depth[10:14, 10:14] = 0.0
    obs = {"depths": {"cam": depth}, "K_cam": {"cam": make_intrinsics(60.0, 60.0, 32.0, 24.0)},
           "T_world_cam": {"cam": np.eye(4)}, "images": {"cam": np.zeros((48, 64, 3), np.uint8)}}
    _, raw, src_raw = make_point_cloud(obs, base, return_source=True)
    _, filt, src_filt = make_point_cloud(obs, cfg, return_source=True)
    np.testing.assert_array_equal(np.sort(src_raw), np.sort(src_filt))
    assert np.abs(filt[:, 2] - 1.0).mean() < 0.6 * np.abs(raw[:, 2] - 1.0).mean()


def test_speckle_filter_drops_flying_pixels_and_keeps_a_small_objects_outline():
    """A table at 1 m whose far part is background at 3 m, flying pixels between them on the
    boundary rows, and a 4 x 4 pixel puck 4 cm in front of the table: the 2 cm neighbour-gap filter
    removes every flying pixel and nothing else, the puck's outline included."""
    depth = np.full((40, 40), 1.0, np.float32)
    depth[:10] = 3.0  # background above row 10
    flying = (np.array([9, 9, 10, 10, 9, 10]), np.array([3, 11, 17, 25, 33, 34]))
    depth[flying] = [1.4, 2.2, 1.8, 2.7, 1.1, 1.2]  # (9, 33) and (10, 34) are neighbours 10 cm apart
    puck = (slice(25, 29), slice(18, 22))
    depth[puck] = 0.96
    depth[35, 35] = 0.0  # a hole stays a hole
    depth[30, 5] = 0.9  # single-pixel speckle
    out = drop_isolated_readings(depth, 0.02)
    dropped = (out == 0) & (depth != 0)
    expected = np.zeros_like(dropped)
    expected[flying] = True
    expected[30, 5] = True
    np.testing.assert_array_equal(dropped, expected)
    assert out[35, 35] == 0
    both = filter_depth(depth, DepthFilterConfig(neighbour_gap_m=0.02, median_kernel=3))
    np.testing.assert_array_equal(both == 0, out == 0)  # the median fills nothing the speckle filter dropped
    inner = np.ones((4, 4), bool)
    inner[[0, 0, 3, 3], [0, 3, 0, 3]] = False  # a 3 x 3 median rounds a 4 x 4 patch's corners off (5 of 9 are table)
    np.testing.assert_array_equal(both[puck][inner], depth[puck][inner])
    np.testing.assert_array_equal(both[puck][~inner], 1.0)
