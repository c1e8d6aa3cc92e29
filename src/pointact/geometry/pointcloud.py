"""The point-cloud recipe: back-project -> world -> merge views -> robot mask -> table plane -> crop ->
voxelize -> sample -> features.

:func:`make_point_cloud` is THE function used at training time, in every simulator and in the
policy server, so that a policy always sees clouds made the same way. Its settings live in
:class:`PointCloudConfig`, which is saved inside every checkpoint. Everything is vectorised numpy.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import ClassVar, Literal

import numpy as np

from pointact.config_io import JsonConfig, as_config
from pointact.geometry.camera import (
    _check_camera,
    _valid_points,
    merge_views,
    organized_normals,
    organized_points,
    rgb_to_unit,
)
from pointact.geometry.depth_filter import DepthFilterConfig, filter_depth
from pointact.geometry.robot_mask import RobotMaskConfig, robot_point_mask
from pointact.geometry.sensor import SensorNoiseConfig
from pointact.geometry.table_plane import TablePlaneConfig, table_plane_mask

logger = logging.getLogger(__name__)

__all__ = [
    "FEATURE_LAYOUTS",
    "PointCloudConfig",
    "VoxelizedPoints",
    "cloud_cameras",
    "crop_to_box",
    "farthest_point_sampling",
    "make_point_cloud",
    "point_labels",
    "sample_cloud",
    "sample_points",
    "voxel_downsample",
    "voxelized_points",
]

SamplingMethod = Literal["random", "fps"]
FeatureLayout = Literal["xyz_rgb", "xyz_rgb_normal", "xyz", "xyz_rgb_ee"]

#: Feature layouts: name -> ordered (group, width) of the per-point ``feat`` columns.
FEATURE_LAYOUTS: dict[str, tuple[tuple[str, int], ...]] = {
    "xyz_rgb": (("xyz", 3), ("rgb", 3)),
    "xyz_rgb_normal": (("xyz", 3), ("rgb", 3), ("normal", 3)),
    "xyz": (("xyz", 3),),
    # "ee": the point's offset from the end-effector, xyz - state[ee_state_slice] (metres, world axes)
    "xyz_rgb_ee": (("xyz", 3), ("rgb", 3), ("ee", 3)),
}


def crop_to_box(xyz: np.ndarray, box_min, box_max) -> np.ndarray:
    """Boolean mask ``(M,)`` of the points of ``xyz (M, 3)`` inside the closed box ``[min, max]``."""
    xyz = np.asarray(xyz)
    lo, hi = np.asarray(box_min, dtype=np.float64), np.asarray(box_max, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"crop_to_box needs xyz of shape (M, 3), got {xyz.shape}")
    if lo.shape != (3,) or hi.shape != (3,) or np.any(lo > hi):
        raise ValueError(f"crop box must be two 3-vectors with min <= max, got min={lo}, max={hi}")
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    return (x >= lo[0]) & (x <= hi[0]) & (y >= lo[1]) & (y <= hi[1]) & (z >= lo[2]) & (z <= hi[2])


def voxel_downsample(
    xyz: np.ndarray, voxel_size_m: float, rng: np.random.Generator | None = None
) -> np.ndarray:
    """Indices (ascending, int64) keeping exactly one point per occupied voxel of ``xyz (M, 3)``.

    Voxels are cells ``floor(xyz / voxel_size_m)`` on a grid anchored at the world origin (so a
    point keeps its voxel when other points are added). The kept point is the lowest-index point
    of its voxel (deterministic); with ``rng`` a uniformly random point of each voxel is kept.
    """
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"voxel_downsample needs xyz of shape (M, 3), got {xyz.shape}")
    if not voxel_size_m > 0:
        raise ValueError(f"voxel_size_m must be > 0, got {voxel_size_m}; set point_cloud.voxel_size_m")
    if len(xyz) == 0:
        return np.zeros(0, dtype=np.int64)
    if not np.isfinite(xyz).all():
        raise ValueError("voxel_downsample got NaN/inf coordinates; drop invalid points first")
    keys = np.floor(xyz / voxel_size_m).astype(np.int64)
    keys -= keys.min(axis=0)
    dims = keys.max(axis=0) + 1
    packed = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    if rng is None:
        _, first = np.unique(packed, return_index=True)
        return np.sort(first).astype(np.int64)
    perm = rng.permutation(len(xyz))
    _, first = np.unique(packed[perm], return_index=True)
    return np.sort(perm[first]).astype(np.int64)


def farthest_point_sampling(xyz: np.ndarray, n_samples: int, start_index: int = 0) -> np.ndarray:
    """Indices ``(n_samples,)`` int64 of a greedy farthest-point sample of ``xyz (M, 3)``.

    Iterates ``n_samples`` times over vectorised distance updates (O(M * n_samples)).
    """
    xyz = np.asarray(xyz, dtype=np.float32)
    m = len(xyz)
    if n_samples >= m:
        return np.arange(m, dtype=np.int64)
    chosen = np.empty(n_samples, dtype=np.int64)
    dist = np.full(m, np.inf, dtype=np.float32)
    idx = int(start_index)
    for i in range(n_samples):
        chosen[i] = idx
        d = xyz - xyz[idx]
        np.minimum(dist, np.einsum("ij,ij->i", d, d), out=dist)
        idx = int(np.argmax(dist))
    return chosen


def sample_points(
    xyz: np.ndarray | int,
    max_points: int,
    method: SamplingMethod = "random",
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Indices (ascending, int64) of at most ``max_points`` distinct points.

    ``xyz`` is the cloud ``(M, 3)``, or just its size ``M`` (an int) for ``"random"``.
    Clouds with ``M <= max_points`` are returned whole (never up-sampled). ``"random"`` draws
    uniformly without replacement; ``"fps"`` is farthest-point sampling starting at a random point
    (needs the coordinates). ``rng=None`` uses a fixed seed (0): the same cloud always gives the
    same sample (inference).
    """
    if isinstance(xyz, int | np.integer):
        m = int(xyz)
        if m < 0:
            raise ValueError(f"sample_points: the number of points must be >= 0, got {m}")
        if method == "fps":
            raise ValueError("fps sampling needs the coordinates: pass xyz (M, 3) instead of a point count")
    else:
        xyz = np.asarray(xyz)
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise ValueError(f"sample_points needs xyz of shape (M, 3) or a point count, got shape {xyz.shape}")
        m = len(xyz)
    if max_points <= 0:
        raise ValueError(f"max_points must be > 0, got {max_points}; set point_cloud.max_points")
    if m <= max_points:
        return np.arange(m, dtype=np.int64)
    rng = np.random.default_rng(0) if rng is None else rng
    if method == "random":
        return np.sort(rng.choice(m, size=max_points, replace=False)).astype(np.int64)
    if method == "fps":
        return np.sort(farthest_point_sampling(xyz, max_points, start_index=int(rng.integers(m))))
    raise ValueError(f"sampling method must be 'random' or 'fps', got {method!r}")


@dataclass(frozen=True)
class PointCloudConfig(JsonConfig):
    """How a raw observation becomes a point cloud (saved in checkpoints; torch-free).

    Attributes:
        workspace_min / workspace_max: crop box corners in the world frame, metres; ``None``
            (both) disables the crop.
        voxel_size_m: voxel edge for one-point-per-voxel downsampling; ``None`` disables it.
        max_points: at most this many points per cloud after sampling.
        sampling: ``"random"`` or ``"fps"`` (farthest point).
        features: per-point ``feat`` layout, see :data:`FEATURE_LAYOUTS`; ``"xyz_rgb"`` gives
            ``C = 6`` columns ``[x, y, z, r, g, b]`` (xyz in metres, world; rgb in [0, 1]);
            ``"xyz_rgb_ee"`` appends each point's offset from the end-effector, ``xyz - ee``
            (``C = 9``): a gripper-centric view of the scene, so "where is the object relative to
            the hand" is an input, not something the network must compute.
        ee_state_slice: ``(start, stop)`` columns of ``obs["state"]`` holding the end-effector
            position (metres, world frame), used by the ``"ee"`` feature group.
        cameras: cameras whose depth is back-projected, ``None`` = every camera in ``obs["depths"]``.
        min_depth_m / max_depth_m: valid depth range; readings outside are dropped.
        random_voxel_point: in training (when an ``rng`` is given) keep a random point per voxel
            instead of the first one.
        sensor_noise: depth-sensor model applied to the depth images and camera poses *before*
            back-projection, as a training augmentation only (``pointact.data.transforms.SensorNoise``
            in the training chain; :func:`make_point_cloud` itself never adds noise, so inference is
            unchanged); ``None`` = off. See :mod:`pointact.geometry.sensor`.
        robot_mask: drop the points inside a gripper proxy placed from the state (training and
            inference alike, before the crop); ``None`` = keep them. See
            :mod:`pointact.geometry.robot_mask`.
        table_plane: drop the table by a plane fitted per camera (training and inference alike,
            after the robot mask and before the crop, so the crop floor can sit below the table
            and still let the fit see it); ``None`` = off (the crop floor alone removes the
            table). See :mod:`pointact.geometry.table_plane`.
        depth_filter: flying-pixel and median filters on each depth image before back-projection
            (training and inference alike, after the training's ``sensor_noise``), as a depth
            camera's driver runs them; ``None`` = off. See :mod:`pointact.geometry.depth_filter`.
    """

    # absent from the JSON while off, so the configs of older checkpoints are unchanged
    __config_omit_none__: ClassVar[tuple[str, ...]] = ("sensor_noise", "robot_mask", "table_plane", "depth_filter")

    workspace_min: tuple[float, float, float] | None = None
    workspace_max: tuple[float, float, float] | None = None
    voxel_size_m: float | None = 0.01
    max_points: int = 4096
    sampling: SamplingMethod = "random"
    features: FeatureLayout = "xyz_rgb"
    cameras: tuple[str, ...] | None = None
    min_depth_m: float = 0.0
    max_depth_m: float = 10.0
    random_voxel_point: bool = False
    ee_state_slice: tuple[int, int] = (0, 3)
    sensor_noise: SensorNoiseConfig | None = None
    robot_mask: RobotMaskConfig | None = None
    table_plane: TablePlaneConfig | None = None
    depth_filter: DepthFilterConfig | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "sensor_noise", as_config(SensorNoiseConfig, self.sensor_noise, "point_cloud.sensor_noise"))
        object.__setattr__(self, "robot_mask", as_config(RobotMaskConfig, self.robot_mask, "point_cloud.robot_mask"))
        object.__setattr__(self, "table_plane", as_config(TablePlaneConfig, self.table_plane, "point_cloud.table_plane"))
        object.__setattr__(self, "depth_filter", as_config(DepthFilterConfig, self.depth_filter, "point_cloud.depth_filter"))
        if (self.workspace_min is None) != (self.workspace_max is None):
            raise ValueError("set both point_cloud.workspace_min and workspace_max, or neither (no crop)")
        if self.workspace_min is not None:
            lo, hi = tuple(float(v) for v in self.workspace_min), tuple(float(v) for v in self.workspace_max)
            if len(lo) != 3 or len(hi) != 3:
                raise ValueError(f"workspace_min/max must be 3 floats each (metres), got {lo} and {hi}")
            if any(a >= b for a, b in zip(lo, hi)):
                raise ValueError(f"workspace_min must be < workspace_max on every axis, got {lo} and {hi}")
            object.__setattr__(self, "workspace_min", lo)
            object.__setattr__(self, "workspace_max", hi)
        if self.voxel_size_m is not None and not self.voxel_size_m > 0:
            raise ValueError(
                f"voxel_size_m must be > 0 metres (or None to disable), got {self.voxel_size_m}; "
                "set point_cloud.voxel_size_m"
            )
        if int(self.max_points) != self.max_points or self.max_points <= 0:
            raise ValueError(f"max_points must be a positive integer, got {self.max_points}")
        if self.sampling not in ("random", "fps"):
            raise ValueError(f"sampling must be 'random' or 'fps', got {self.sampling!r}")
        if self.features not in FEATURE_LAYOUTS:
            raise ValueError(f"features must be one of {sorted(FEATURE_LAYOUTS)}, got {self.features!r}")
        a, b = (int(v) for v in self.ee_state_slice)
        if a < 0 or b - a != 3:
            raise ValueError(f"ee_state_slice must be (start, start + 3) state columns, got {self.ee_state_slice}")
        object.__setattr__(self, "ee_state_slice", (a, b))
        if self.cameras is not None:
            if isinstance(self.cameras, str):
                raise ValueError(f"cameras must be a tuple of names, got the string {self.cameras!r}; use ({self.cameras!r},)")
            object.__setattr__(self, "cameras", tuple(self.cameras))
            if not self.cameras:
                raise ValueError("cameras must name at least one camera, or be None for all cameras")
        if not 0 <= self.min_depth_m < self.max_depth_m:
            raise ValueError(
                f"need 0 <= min_depth_m < max_depth_m, got {self.min_depth_m} and {self.max_depth_m}"
            )

    @property
    def in_channels(self) -> int:
        """Number of ``feat`` columns ``C``."""
        return sum(w for _, w in FEATURE_LAYOUTS[self.features])

    def feature_slices(self) -> dict[str, slice]:
        """Column slice of each feature group in ``feat``, e.g. ``{"xyz": slice(0, 3), ...}``."""
        out, start = {}, 0
        for name, width in FEATURE_LAYOUTS[self.features]:
            out[name] = slice(start, start + width)
            start += width
        return out

    @property
    def workspace_center(self) -> tuple[float, float, float] | None:
        """Centre of the crop box (metres), or ``None`` without a crop."""
        if self.workspace_min is None:
            return None
        return tuple((a + b) / 2 for a, b in zip(self.workspace_min, self.workspace_max))



def cloud_cameras(obs: dict, cfg: PointCloudConfig) -> list[str]:
    """The cameras whose depth makes the cloud of ``obs``, in the order their pixels enter it
    (``cfg.cameras``, or every camera of ``obs["depths"]`` sorted by name)."""
    return list(cfg.cameras) if cfg.cameras is not None else sorted(obs["depths"])


def _views_from_depths(obs: dict, cfg: PointCloudConfig, need_rgb: bool, need_normals: bool):
    depths = obs["depths"]
    cams = cloud_cameras(obs, cfg)
    parts, normals, sources = [], [], []
    pixel_offset = 0
    for cam in cams:
        if cam not in depths:
            raise ValueError(f"camera {cam!r} of point_cloud.cameras has no depth image; obs has {sorted(depths)}")
        for key in ("K_cam", "T_world_cam"):
            if cam not in obs.get(key, {}):
                raise ValueError(
                    f"camera {cam!r} has a depth image but no obs[{key!r}][{cam!r}]; "
                    "every camera with depth needs K_cam (3, 3) and T_world_cam (4, 4)"
                )
        depth = np.asarray(depths[cam])
        K, T = np.asarray(obs["K_cam"][cam]), np.asarray(obs["T_world_cam"][cam])
        if not (np.isfinite(K).all() and np.isfinite(T).all()):
            raise ValueError(
                f"camera {cam!r} has non-finite K_cam / T_world_cam (unknown camera parameters, e.g. a dataset "
                "imported without intrinsics/extrinsics); provide them, or leave the camera out of "
                "point_cloud.cameras"
            )
        if cfg.depth_filter is not None or not need_normals:  # organized_points checks its own input
            _check_camera(depth, K, T, f"camera {cam!r}")  # on the raw reading: its units, before any filter
        if cfg.depth_filter is not None:
            depth = filter_depth(depth, cfg.depth_filter, cfg.min_depth_m, cfg.max_depth_m)
        if need_normals:
            xyz_hw, valid = organized_points(depth, K, T, cfg.min_depth_m, cfg.max_depth_m, name=f"camera {cam!r}")
            xyz_cam = xyz_hw[valid]
        else:
            xyz_cam, valid = _valid_points(depth, K, T, cfg.min_depth_m, cfg.max_depth_m)
        rgb = None
        if need_rgb:
            image = obs.get("images", {}).get(cam)
            if image is None:
                raise ValueError(
                    f"camera {cam!r}: features {cfg.features!r} need colours but obs['images'] has no {cam!r}; "
                    "add the RGB image or use features='xyz'"
                )
            image = np.asarray(image)
            if image.shape != (*depth.shape, 3):
                raise ValueError(
                    f"camera {cam!r}: rgb must be ({depth.shape[0]}, {depth.shape[1]}, 3) to match the depth "
                    f"image, got {image.shape}"
                )
            rgb = rgb_to_unit(image[valid])  # mask first: converts only the kept pixels
        parts.append((xyz_cam, rgb))
        sources.append(pixel_offset + np.flatnonzero(valid))  # row-major, as the points are
        pixel_offset += valid.size
        if need_normals:
            normals.append(organized_normals(xyz_hw, valid, np.asarray(T, np.float64)[:3, 3])[valid])
    xyz, rgb = merge_views(parts)
    return xyz, rgb, (np.concatenate(normals, axis=0) if need_normals else None), np.concatenate(sources)


def _camera_index(obs: dict, cfg: PointCloudConfig, source: np.ndarray) -> np.ndarray | None:
    """The cloud camera (position in :func:`cloud_cameras`) of each point ``(M,)`` int64, from its
    pixel ``source (M,)``; ``None`` for a ready ``obs["points"]`` cloud (one camera)."""
    if not obs.get("depths"):
        return None
    ends = np.cumsum([np.size(obs["depths"][cam]) for cam in cloud_cameras(obs, cfg)])  # pixel offsets
    return np.searchsorted(ends, source, side="right").astype(np.int64)


def _views_from_points(obs: dict, cfg: PointCloudConfig, need_rgb: bool, need_normals: bool):
    pts = np.asarray(obs["points"], dtype=np.float32)
    need_cols = 9 if need_normals else (6 if need_rgb else 3)
    if pts.ndim != 2 or pts.shape[1] < need_cols:
        raise ValueError(
            f"obs['points'] must be (N, >= {need_cols}) [xyz_world, rgb in [0, 1]"
            f"{', normal' if need_normals else ''}] for features {cfg.features!r}, got {pts.shape}"
        )
    keep = np.isfinite(pts[:, :need_cols]).all(axis=1)
    source = np.flatnonzero(keep)
    pts = pts[keep]
    return pts[:, :3], (pts[:, 3:6] if need_rgb else None), (pts[:, 6:9] if need_normals else None), source


def _ee_position(obs: dict, cfg: PointCloudConfig) -> np.ndarray:
    """End-effector position ``(3,)`` from ``obs["state"]`` for the ``"ee"`` feature group."""
    state = obs.get("state")
    a, b = cfg.ee_state_slice
    if state is None:
        raise ValueError(
            f"features={cfg.features!r} / robot_mask need the end-effector position in obs['state'][{a}:{b}], but the "
            "observation has no 'state'; send the robot state with every observation, or use features='xyz_rgb' "
            "and robot_mask=None"
        )
    state = np.asarray(state, dtype=np.float64).reshape(-1)
    if len(state) < b:
        raise ValueError(
            f"features={cfg.features!r} read the end-effector position from state[{a}:{b}], but the state has "
            f"{len(state)} values; set point_cloud.ee_state_slice to the columns of the end-effector xyz"
        )
    if not np.all(np.isfinite(state[a:b])):
        raise ValueError(f"end-effector position state[{a}:{b}] = {state[a:b]} is not finite")
    return state[a:b]


def make_point_cloud(
    obs: dict, cfg: PointCloudConfig, rng: np.random.Generator | None = None, *, return_source: bool = False
) -> tuple[np.ndarray, np.ndarray] | tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Raw observation -> ``coord (N, 3)`` float32 (world, metres) and ``feat (N, C)`` float32.

    ``obs`` is the raw observation of ``docs/architecture.md``: either ``depths`` + ``K_cam`` +
    ``T_world_cam`` (+ ``images`` for colours) per camera, or a ready ``points (N, 6)`` array
    (used when there are no depths). Steps: back-project each view -> world -> merge -> robot
    mask -> table plane -> crop to the workspace box -> voxelize (:func:`voxelized_points`) -> sample at most ``max_points`` ->
    features per ``cfg.features`` (:func:`sample_cloud`). Points are returned in ascending source
    order (views in camera order, pixels row-major).

    ``rng``: randomness for sampling (and the per-voxel choice with ``random_voxel_point``);
    ``None`` is deterministic (inference). ``return_source`` also returns ``source (N,)`` int64,
    the pixel each point comes from (see :func:`voxelized_points`), so per-pixel labels (a
    segmentation image) can follow the points through the crop, voxels and sampling.
    """
    points, source = voxelized_points(obs, cfg, rng, return_source=True)
    coord, feat, index = sample_cloud(points, obs, cfg, rng, return_index=True)
    return (coord, feat, source[index]) if return_source else (coord, feat)


def point_labels(source: np.ndarray, labels: dict[str, np.ndarray], obs: dict, cfg: PointCloudConfig) -> np.ndarray:
    """The label of each cloud point: ``labels[cam] (H, W)`` (any dtype, one per cloud camera, the
    shape of its depth image) read at the pixels ``source (N,)`` of :func:`make_point_cloud`
    (``return_source=True``) came from. Returns ``(N,)`` of the labels' dtype."""
    cams = cloud_cameras(obs, cfg)
    missing = [c for c in cams if c not in labels]
    if missing:
        raise ValueError(f"point_labels needs a label image for every cloud camera {cams}; missing {missing}")
    flat = []
    for cam in cams:
        lab = np.asarray(labels[cam])
        if lab.shape != np.shape(obs["depths"][cam]):
            raise ValueError(f"camera {cam!r}: labels must be {np.shape(obs['depths'][cam])} like its depth image, "
                             f"got {lab.shape}")
        flat.append(lab.reshape(-1))
    return np.concatenate(flat)[np.asarray(source, dtype=np.int64)]


#: ``(xyz (M, 3), rgb (M, 3) or None, normals (M, 3) or None)``: a cropped, voxelized cloud before sampling.
VoxelizedPoints = tuple[np.ndarray, "np.ndarray | None", "np.ndarray | None"]


def voxelized_points(obs: dict, cfg: PointCloudConfig, rng: np.random.Generator | None = None, *,
                     return_source: bool = False) -> VoxelizedPoints | tuple[VoxelizedPoints, np.ndarray]:
    """The first half of :func:`make_point_cloud`: views -> world -> merge -> robot mask -> table
    plane (one plane per camera, :mod:`pointact.geometry.table_plane`) -> crop -> voxelize.
    Deterministic unless ``cfg.random_voxel_point`` (then ``rng`` picks each voxel's point; the
    table fit has its own fixed seed), so a training dataset can cache it per frame.

    ``return_source`` also returns ``source (M,)`` int64: each kept point's pixel, indexed in the
    cloud cameras' pixels concatenated in :func:`cloud_cameras` order (camera ``c``'s pixel
    ``(v, u)`` is ``offset_c + v * W_c + u``, ``offset_c`` the pixel count of the cameras before it),
    or its row of ``obs["points"]`` for a ready cloud.
    """
    if not isinstance(obs, dict):
        raise ValueError(f"make_point_cloud needs the raw observation dict, got {type(obs).__name__}")
    groups = [g for g, _ in FEATURE_LAYOUTS[cfg.features]]
    need_rgb, need_normals = "rgb" in groups, "normal" in groups
    if obs.get("depths"):
        xyz, rgb, normals, source = _views_from_depths(obs, cfg, need_rgb, need_normals)
    elif obs.get("points") is not None:
        xyz, rgb, normals, source = _views_from_points(obs, cfg, need_rgb, need_normals)
    else:
        raise ValueError(
            "observation has neither 'depths' (with K_cam, T_world_cam per camera) nor 'points'; "
            f"it has keys {sorted(obs)}"
        )

    def keep(mask: np.ndarray) -> None:
        nonlocal xyz, rgb, normals, source
        xyz, source = xyz[mask], source[mask]
        rgb = rgb[mask] if rgb is not None else None
        normals = normals[mask] if normals is not None else None

    if cfg.robot_mask is not None:
        state = obs.get("state")
        keep(~robot_point_mask(xyz, _ee_position(obs, cfg), cfg.robot_mask.rotation(state), cfg.robot_mask))
    if cfg.table_plane is not None:
        keep(table_plane_mask(xyz, _camera_index(obs, cfg, source), cfg.table_plane))
    n_before = len(xyz)
    if cfg.workspace_min is not None:
        keep(crop_to_box(xyz, cfg.workspace_min, cfg.workspace_max))
        if len(xyz) == 0:
            raise ValueError(
                f"point cloud is empty after cropping to the workspace box min={cfg.workspace_min} "
                f"max={cfg.workspace_max} (metres, world frame): {n_before} points before the crop. "
                "Check T_world_cam / depth units, or widen point_cloud.workspace_min/max"
            )
    elif n_before == 0:
        raise ValueError("point cloud is empty: no valid depth readings / points in the observation")
    if cfg.voxel_size_m is not None:
        keep(voxel_downsample(xyz, cfg.voxel_size_m, rng if cfg.random_voxel_point else None))
    return ((xyz, rgb, normals), source) if return_source else (xyz, rgb, normals)


def sample_cloud(points: VoxelizedPoints, obs: dict, cfg: PointCloudConfig,
                 rng: np.random.Generator | None = None, *, return_index: bool = False
                 ) -> tuple[np.ndarray, np.ndarray] | tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The second half of :func:`make_point_cloud`: sample at most ``cfg.max_points`` of the
    :func:`voxelized_points` ``points`` (``rng``; ``None`` = deterministic) and build the features
    (``ee`` offsets read the end-effector position from ``obs["state"]``). ``return_index`` also
    returns the sampled rows of ``points`` (``(N,)`` int64, ascending)."""
    xyz, rgb, normals = points
    groups = [g for g, _ in FEATURE_LAYOUTS[cfg.features]]
    sub = sample_points(xyz, cfg.max_points, cfg.sampling, rng)
    cols = {"xyz": xyz[sub]}
    if "rgb" in groups:
        cols["rgb"] = rgb[sub]
    if "normal" in groups:
        cols["normal"] = normals[sub]
    if "ee" in groups:
        cols["ee"] = cols["xyz"] - _ee_position(obs, cfg)
    coord = np.ascontiguousarray(cols["xyz"], dtype=np.float32)
    feat = np.concatenate([cols[g] for g in groups], axis=1).astype(np.float32)
    return (coord, feat, sub) if return_index else (coord, feat)
