"""The pose error the calibration reports and the tests assert on is exact down to small angles."""

import numpy as np
import pytest

from pointact.geometry import rotations as rot
from pointact.geometry.calibration import pose_difference


@pytest.mark.parametrize("deg", [1e-3, 0.01, 0.2, 3.0, 120.0, 179.0])
def test_pose_difference_of_float32_poses(deg):
    rng = np.random.default_rng(0)
    axis = rng.normal(size=3)
    a = np.eye(4)
    a[:3, :3] = rot.axis_angle_to_matrix(rng.normal(size=3))
    a[:3, 3] = rng.normal(size=3)
    error = np.eye(4)
    error[:3, :3] = rot.axis_angle_to_matrix(np.deg2rad(deg) * axis / np.linalg.norm(axis))
    error[:3, 3] = (0.003, -0.004, 0.0)
    b = a @ error
    dt, da = pose_difference(a.astype(np.float32), b.astype(np.float32))  # poses as a store holds them
    assert dt == pytest.approx(0.005, abs=1e-6)
    assert da == pytest.approx(deg, abs=1e-4)  # arccos of the trace read 0 below ~0.03 degrees here
