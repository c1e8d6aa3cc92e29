"""Frames, cameras, back-projection, crops, voxel keys, sampling and rotation conventions.

Public API (numpy, torch-free at import; ``pointact.geometry.rotations`` handles numpy and torch):

- cameras (OpenCV convention, see :mod:`pointact.geometry.camera`): ``make_intrinsics``,
  ``intrinsics_from_fov``, ``make_transform``, ``invert_transform``, ``look_at``,
  ``backproject_depth``, ``project_points``, ``merge_views``, ``organized_points``,
  ``organized_normals``, ``depth_to_metres``, ``scale_intrinsics``; input checks
  ``check_depth_units``, ``check_intrinsics``, ``check_rigid_transform`` (``CameraInputError``);
- cloud operations: ``crop_to_box``, ``voxel_downsample``, ``sample_points``,
  ``farthest_point_sampling``;
- the recipe: ``PointCloudConfig``, ``make_point_cloud``;
- real depth: ``SensorNoiseConfig`` / ``apply_sensor_noise`` (:mod:`pointact.geometry.sensor`),
  ``RobotMaskConfig`` / ``RobotBox`` / ``robot_point_mask`` (:mod:`pointact.geometry.robot_mask`),
  ``TablePlaneConfig`` / ``fit_table_planes`` / ``table_plane_mask`` (:mod:`pointact.geometry.table_plane`),
  calibration check and refinement in :mod:`pointact.geometry.calibration` (needs scipy);
- ``rotations``: quaternion (xyzw), Euler (extrinsic 'xyz'), rot6d, matrices, axis-angle, yaw.
"""

from pointact.geometry import rotations
from pointact.geometry.camera import (
    CameraInputError,
    backproject_depth,
    check_depth_units,
    check_intrinsics,
    check_rigid_transform,
    depth_to_metres,
    intrinsics_from_fov,
    invert_transform,
    look_at,
    make_intrinsics,
    make_transform,
    merge_views,
    organized_normals,
    organized_points,
    project_points,
    rgb_to_unit,
    scale_intrinsics,
)
from pointact.geometry.depth_filter import DepthFilterConfig, filter_depth
from pointact.geometry.pointcloud import (
    FEATURE_LAYOUTS,
    PointCloudConfig,
    crop_to_box,
    farthest_point_sampling,
    make_point_cloud,
    sample_points,
    voxel_downsample,
)
from pointact.geometry.robot_mask import RobotBox, RobotMaskConfig, robot_point_mask
from pointact.geometry.sensor import SensorNoiseConfig, apply_sensor_noise
from pointact.geometry.table_plane import TablePlaneConfig, fit_table_planes, table_plane_mask

__all__ = [
    "FEATURE_LAYOUTS",
    "CameraInputError",
    "DepthFilterConfig",
    "PointCloudConfig",
    "RobotBox",
    "RobotMaskConfig",
    "SensorNoiseConfig",
    "TablePlaneConfig",
    "apply_sensor_noise",
    "backproject_depth",
    "check_depth_units",
    "check_intrinsics",
    "check_rigid_transform",
    "crop_to_box",
    "depth_to_metres",
    "farthest_point_sampling",
    "filter_depth",
    "fit_table_planes",
    "intrinsics_from_fov",
    "invert_transform",
    "look_at",
    "make_intrinsics",
    "make_point_cloud",
    "make_transform",
    "merge_views",
    "organized_normals",
    "organized_points",
    "project_points",
    "rgb_to_unit",
    "robot_point_mask",
    "rotations",
    "sample_points",
    "scale_intrinsics",
    "table_plane_mask",
    "voxel_downsample",
]
