"""The sensor model as a training augmentation: train-only, seeded, and off = today's samples."""

import dataclasses

import numpy as np

from pointact.data import DataConfig, make_dataset
from pointact.geometry import PointCloudConfig
from pointact.geometry.sensor import SensorNoiseConfig


def _cfg(root, noise):
    pc = PointCloudConfig((-0.5, -0.5, -0.01), (0.5, 0.5, 0.3), voxel_size_m=0.02, max_points=256,
                          sensor_noise=noise)
    return DataConfig(root=str(root), chunk_size=2, point_cloud=pc, vlm_cameras=("front",), image_size=16, seed=0)


def test_sensor_noise_augments_training_only(tiny_store):
    plain = make_dataset(_cfg(tiny_store, None), train=True)
    off = make_dataset(_cfg(tiny_store, SensorNoiseConfig()), train=True)
    noisy_cfg = _cfg(tiny_store, SensorNoiseConfig(axial_sigma_m=0.01, extrinsic_trans_m=0.01))
    noisy = make_dataset(noisy_cfg, train=True)
    for i in (0, 4):
        a, b, c = plain[i], off[i], noisy[i]
        np.testing.assert_array_equal(a["coord"], b["coord"])  # off: bit-identical, same rng draws
        np.testing.assert_array_equal(a["feat"], b["feat"])
        assert not np.array_equal(a["coord"], c["coord"])
        np.testing.assert_array_equal(c["coord"], noisy[i]["coord"])  # seeded: same sample, same noise
    ev_plain = make_dataset(_cfg(tiny_store, None), train=False)[3]
    ev_noisy = make_dataset(noisy_cfg, train=False)[3]
    np.testing.assert_array_equal(ev_plain["coord"], ev_noisy["coord"])  # never at evaluation
    assert dataclasses.asdict(noisy_cfg)["point_cloud"]["sensor_noise"]["axial_sigma_m"] == 0.01
