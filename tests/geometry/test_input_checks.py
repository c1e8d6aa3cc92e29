"""Bad camera inputs are caught at the point-cloud entry with a message that says how to fix them."""

import numpy as np
import pytest

from pointact.geometry import (
    CameraInputError,
    PointCloudConfig,
    check_depth_units,
    check_intrinsics,
    check_rigid_transform,
    depth_to_metres,
    look_at,
    make_intrinsics,
    make_point_cloud,
    project_points,
    scale_intrinsics,
)

H, W = 48, 64


def _obs(depth=None, K=None, T=None):
    K = make_intrinsics(60.0, 60.0, (W - 1) / 2, (H - 1) / 2) if K is None else K
    T = look_at(np.array([0.8, -0.6, 0.9]), np.zeros(3)) if T is None else T
    if depth is None:
        depth = np.full((H, W), 1.2, np.float32)
    return {"depths": {"front": depth}, "K_cam": {"front": K}, "T_world_cam": {"front": T},
            "images": {"front": np.zeros((H, W, 3), np.uint8)}}


def test_good_inputs_pass():
    coord, _ = make_point_cloud(_obs(), PointCloudConfig())
    assert len(coord) > 0


def test_millimetres_given_as_metres_is_refused():
    mm = np.full((H, W), 1200.0, np.float32)  # 1.2 m written in millimetres
    with pytest.raises(CameraInputError, match=r"millimetres.*depth_to_metres\(depth, 'mm'\)"):
        make_point_cloud(_obs(depth=mm), PointCloudConfig())


def test_metres_divided_twice_is_refused():
    twice = np.full((H, W), 1.2e-3, np.float32)
    with pytest.raises(CameraInputError, match="divided by 1000 again"):
        make_point_cloud(_obs(depth=twice), PointCloudConfig())
    with pytest.raises(CameraInputError, match="already metres; use unit='m'"):
        depth_to_metres(np.full((H, W), 1.2, np.float32), "mm")
    np.testing.assert_allclose(depth_to_metres(np.full((4, 4), 1200, np.uint16), "mm"), 1.2)


def test_depth_unit_check_ignores_invalid_pixels():
    d = np.zeros((H, W), np.float32)
    d[:5] = 0.9
    d[5:8] = np.nan
    check_depth_units(d)  # mostly holes: judged on the valid pixels only


def test_intrinsics_of_another_resolution_are_refused():
    K_640 = make_intrinsics(600.0, 600.0, 319.5, 239.5)
    with pytest.raises(CameraInputError, match=r"outside the 48x64.*480x640.*scale_intrinsics"):
        make_point_cloud(_obs(K=K_640), PointCloudConfig())
    # the suggested fix works: rescaled K fits, and a point projects to the same relative position
    K_fit = scale_intrinsics(K_640, (480, 640), (H, W))
    check_intrinsics(K_fit, (H, W))
    np.testing.assert_allclose(K_fit[:2, 2], [(W - 1) / 2, (H - 1) / 2], atol=1e-5)
    T = look_at(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 0.0]), up_world=(0, 1, 0))
    p = np.array([[0.1, 0.05, 0.0]])
    uv_big, _ = project_points(p, K_640, T)
    uv_small, _ = project_points(p, K_fit, T)
    np.testing.assert_allclose((uv_small + 0.5) / [W, H], (uv_big + 0.5) / [640, 480], atol=1e-5)


def test_transposed_or_negative_intrinsics_are_refused():
    K = make_intrinsics(60.0, 60.0, (W - 1) / 2, (H - 1) / 2)
    with pytest.raises(CameraInputError, match=r"transposed: pass K_cam\.T"):
        check_intrinsics(K.T, (H, W))
    K_neg = K.copy()
    K_neg[1, 1] = -60
    with pytest.raises(CameraInputError, match="flipped image"):
        check_intrinsics(K_neg, (H, W))


def test_non_rigid_poses_are_refused():
    T = look_at(np.array([0.8, -0.6, 0.9]), np.zeros(3)).astype(np.float64)
    check_rigid_transform(T)
    mirror = T.copy()
    mirror[:3, 2] *= -1  # only z flipped: a reflection
    with pytest.raises(CameraInputError, match=r"reflection.*diag\(1, -1, -1\)"):
        make_point_cloud(_obs(T=mirror), PointCloudConfig())
    scaled = T.copy()
    scaled[:3, :3] *= 1.05
    with pytest.raises(CameraInputError, match="not orthonormal"):
        make_point_cloud(_obs(T=scaled), PointCloudConfig())
    with pytest.raises(CameraInputError, match=r"transposed.*pass T\.T"):
        make_point_cloud(_obs(T=T.T.copy()), PointCloudConfig())
    mm = T.copy()
    mm[:3, 3] *= 1000
    with pytest.raises(CameraInputError, match="millimetres: divide the translation by 1000"):
        make_point_cloud(_obs(T=mm), PointCloudConfig())


def test_camera_input_error_is_a_value_error():
    assert issubclass(CameraInputError, ValueError)
