"""Rotation conversions: round trips, agreement with scipy's conventions, numpy == torch."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from pointact.geometry import rotations as rot

RNG = np.random.default_rng(0)
QUATS = Rotation.random(64, random_state=1).as_quat()  # xyzw


def test_quat_matrix_matches_scipy_and_round_trips():
    R = rot.quat_to_matrix(QUATS)
    np.testing.assert_allclose(R, Rotation.from_quat(QUATS).as_matrix(), atol=1e-12)
    q = rot.matrix_to_quat(R)
    canon = np.where(QUATS[:, 3:] < 0, -QUATS, QUATS)
    np.testing.assert_allclose(q, canon, atol=1e-10)
    assert (q[:, 3] >= 0).all()


def test_matrix_to_quat_stable_near_180_degrees():
    rv = np.array([[np.pi, 0, 0], [0, np.pi - 1e-9, 0], [0, 0, -np.pi], [1, 1, 1] / np.sqrt(3) * np.pi])
    R = Rotation.from_rotvec(rv).as_matrix()
    np.testing.assert_allclose(rot.quat_to_matrix(rot.matrix_to_quat(R)), R, atol=1e-9)


def test_euler_is_scipy_extrinsic_xyz():
    e = RNG.uniform(-np.pi, np.pi, size=(64, 3))
    e[:, 1] = RNG.uniform(-np.pi / 2 + 0.01, np.pi / 2 - 0.01, size=64)
    np.testing.assert_allclose(rot.euler_to_matrix(e), Rotation.from_euler("xyz", e).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(rot.matrix_to_euler(rot.euler_to_matrix(e)), e, atol=1e-9)
    np.testing.assert_allclose(rot.quat_to_euler(QUATS), Rotation.from_quat(QUATS).as_euler("xyz"), atol=1e-9)
    # Extrinsic order: x first about the fixed frame, so R = Rz Ry Rx.
    a = np.array([0.3, 0.0, 0.0])
    c = np.array([0.0, 0.0, 0.5])
    np.testing.assert_allclose(
        rot.euler_to_matrix(a + c), rot.euler_to_matrix(c) @ rot.euler_to_matrix(a), atol=1e-12
    )


def test_euler_gimbal_lock_still_round_trips_the_matrix():
    e = np.array([[0.4, np.pi / 2, -0.2], [0.1, -np.pi / 2, 0.7]])
    R = rot.euler_to_matrix(e)
    np.testing.assert_allclose(rot.euler_to_matrix(rot.matrix_to_euler(R)), R, atol=1e-7)


def test_rot6d_and_axis_angle_round_trip():
    R = Rotation.from_quat(QUATS).as_matrix()
    np.testing.assert_allclose(rot.rot6d_to_matrix(rot.matrix_to_rot6d(R)), R, atol=1e-12)
    # Gram-Schmidt makes a perturbed 6-vector a proper rotation.
    R2 = rot.rot6d_to_matrix(rot.matrix_to_rot6d(R) + 0.05 * RNG.normal(size=(64, 6)))
    np.testing.assert_allclose(R2 @ np.swapaxes(R2, -1, -2), np.broadcast_to(np.eye(3), R2.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R2), 1.0, atol=1e-12)
    rv = rot.matrix_to_axis_angle(R)
    np.testing.assert_allclose(rv, Rotation.from_matrix(R).as_rotvec(), atol=1e-9)
    np.testing.assert_allclose(rot.axis_angle_to_matrix(rv), R, atol=1e-12)
    np.testing.assert_allclose(rot.axis_angle_to_matrix(np.zeros(3)), np.eye(3), atol=0)
    np.testing.assert_allclose(rot.matrix_to_axis_angle(np.eye(3)), np.zeros(3), atol=0)


def test_yaw_quat_multiply_and_angle():
    yaw = np.array([0.0, 0.5, -2.0])
    R = rot.yaw_matrix(yaw)
    np.testing.assert_allclose(R, Rotation.from_euler("z", yaw[:, None]).as_matrix(), atol=1e-12)
    q1, q2 = QUATS[:8], QUATS[8:16]
    np.testing.assert_allclose(
        rot.quat_to_matrix(rot.quat_multiply(q1, q2)), rot.quat_to_matrix(q1) @ rot.quat_to_matrix(q2), atol=1e-12
    )
    np.testing.assert_allclose(rot.quat_multiply(q1, rot.quat_conjugate(q1))[:, 3], 1.0, atol=1e-12)
    np.testing.assert_allclose(rot.rotation_angle(R), np.abs(yaw), atol=1e-12)
    np.testing.assert_allclose(rot.wrap_angle(np.array([np.pi, -np.pi, 3 * np.pi / 2])), [np.pi, np.pi, -np.pi / 2])


def test_torch_matches_numpy_batched_and_differentiable():
    q = torch.tensor(QUATS.reshape(4, 16, 4), requires_grad=True)
    R = rot.quat_to_matrix(q)
    assert isinstance(R, torch.Tensor) and R.shape == (4, 16, 3, 3)
    np.testing.assert_allclose(R.detach().numpy(), rot.quat_to_matrix(QUATS).reshape(4, 16, 3, 3), atol=1e-12)
    for f in (rot.matrix_to_quat, rot.matrix_to_euler, rot.matrix_to_rot6d, rot.matrix_to_axis_angle):
        np.testing.assert_allclose(f(R).detach().numpy(), f(R.detach().numpy()), atol=1e-9)
    r6 = rot.matrix_to_rot6d(R)
    np.testing.assert_allclose(rot.rot6d_to_matrix(r6).detach().numpy(), R.detach().numpy(), atol=1e-12)
    rot.matrix_to_euler(rot.rot6d_to_matrix(r6)).sum().backward()
    assert torch.isfinite(q.grad).all()
    f32 = rot.euler_to_matrix(torch.zeros(2, 3, dtype=torch.float32))
    assert f32.dtype == torch.float32


def test_bad_shapes_raise_with_expected_shape():
    with pytest.raises(ValueError, match=r"\(\.\.\., 4\)"):
        rot.quat_to_matrix(np.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, 3\)"):
        rot.matrix_to_quat(np.zeros((3, 4)))
