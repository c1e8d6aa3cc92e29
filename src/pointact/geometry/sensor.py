"""A depth-sensor model: what a real RGB-D camera does to a perfect simulator depth image.

:class:`SensorNoiseConfig` (off by default: every amplitude 0) describes, per camera:

- axial noise along the optical axis growing with depth squared (stereo / structured-light
  cameras): ``sigma_z(z) = axial_sigma_m + axial_sigma_quad_per_m * z**2`` metres, Gaussian;
- lateral noise: every pixel reads the depth of a neighbour ``round(N(0, lateral_sigma_px))``
  pixels away per axis (object edges wander and blur);
- flying pixels: a pixel on a depth edge (a 4-neighbour differs by more than
  ``edge_threshold_m``) takes, with probability ``flying_pixel_prob``, a depth uniformly between
  the nearest and the farthest depth of its 3x3 neighbourhood (the smear between foreground and
  background);
- holes and dropout: ``Poisson(holes_per_image)`` discs of radius ``~hole_radius_px`` become
  invalid (dark, shiny or transparent surfaces), and every pixel drops out with ``dropout_prob``;
- extrinsic error: the camera pose ``T_world_cam`` is right-multiplied by a rigid error in the
  camera frame (rotation about the optical centre, translation in metres): Gaussian per axis with
  ``extrinsic_trans_m`` / ``extrinsic_rot_rad`` as standard deviations (``extrinsic_mode =
  "gaussian"``), or of exactly that norm / angle in a uniformly random direction (``"fixed"``:
  "my calibration is 2 cm and 2 degrees off").

The model acts on the raw observation (depth images and camera poses) *before* back-projection,
so the cloud recipe (:func:`pointact.geometry.make_point_cloud`) sees what a real camera would
give. It is used as a training augmentation (``pointact.data.transforms.SensorNoise``, training
only, from ``PointCloudConfig.sensor_noise``) and as an evaluation perturbation (the simulator
adapters' ``sensor_noise`` setting, ``pointact eval --sensor-noise LEVEL``). All randomness comes
from the ``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Literal

import numpy as np

from pointact.config_io import JsonConfig
from pointact.geometry import rotations as rot

__all__ = [
    "SensorNoiseConfig",
    "apply_sensor_noise",
    "perturb_depth",
    "random_pose_error",
]

ExtrinsicMode = Literal["gaussian", "fixed"]


@dataclass(frozen=True)
class SensorNoiseConfig(JsonConfig):
    """Depth-camera imperfections (see the module docstring); every amplitude 0 = off.

    Attributes:
        axial_sigma_m / axial_sigma_quad_per_m: ``sigma_z = a + b z^2`` (metres, z in metres).
        lateral_sigma_px: std of the per-axis pixel displacement of each depth reading.
        flying_pixel_prob: probability that an edge pixel is a flying pixel.
        edge_threshold_m: depth jump to a 4-neighbour that makes a pixel an edge pixel.
        dropout_prob: per-pixel probability of an invalid reading (0).
        holes_per_image: mean number of invalid discs per image (Poisson).
        hole_radius_px: mean disc radius (uniform in [0.5, 1.5] times it).
        extrinsic_trans_m / extrinsic_rot_rad: camera pose error (std per axis, or exact norm).
        extrinsic_mode: ``"gaussian"`` or ``"fixed"`` (exact magnitudes, random direction).
    """

    axial_sigma_m: float = 0.0
    axial_sigma_quad_per_m: float = 0.0
    lateral_sigma_px: float = 0.0
    flying_pixel_prob: float = 0.0
    edge_threshold_m: float = 0.03
    dropout_prob: float = 0.0
    holes_per_image: float = 0.0
    hole_radius_px: float = 3.0
    extrinsic_trans_m: float = 0.0
    extrinsic_rot_rad: float = 0.0
    extrinsic_mode: ExtrinsicMode = "gaussian"

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name == "extrinsic_mode":
                continue
            v = getattr(self, f.name)
            if not (isinstance(v, int | float) and np.isfinite(v) and v >= 0):
                raise ValueError(f"sensor_noise.{f.name} must be a finite number >= 0, got {v!r}")
            object.__setattr__(self, f.name, float(v))
        for name in ("flying_pixel_prob", "dropout_prob"):
            if getattr(self, name) > 1:
                raise ValueError(f"sensor_noise.{name} is a probability in [0, 1], got {getattr(self, name)}")
        if self.edge_threshold_m <= 0 or self.hole_radius_px <= 0:
            raise ValueError(
                f"sensor_noise.edge_threshold_m and hole_radius_px must be > 0, got {self.edge_threshold_m} "
                f"and {self.hole_radius_px}"
            )
        if self.extrinsic_rot_rad > np.pi:
            raise ValueError(f"sensor_noise.extrinsic_rot_rad must be <= pi radians, got {self.extrinsic_rot_rad}; "
                             "convert degrees with np.deg2rad")
        if self.extrinsic_mode not in ("gaussian", "fixed"):
            raise ValueError(f"sensor_noise.extrinsic_mode must be 'gaussian' or 'fixed', got {self.extrinsic_mode!r}")

    @classmethod
    def level(cls, level: float, extrinsic_cm: float = 0.0, extrinsic_deg: float = 0.0,
              extrinsic_mode: ExtrinsicMode = "fixed") -> SensorNoiseConfig:
        """A named noise level: ``1`` is a typical active-stereo camera (RealSense D4xx class) at
        table-top range, ``0`` is off, ``k`` scales every depth amplitude by ``k``.

        Level 1: ``sigma_z = 1 mm + 2 mm/m^2 z^2`` (2.8 mm at 0.95 m), 0.5 px lateral, 50% flying
        edge pixels, 1% dropout, 2 holes of ~3 px per image. ``extrinsic_cm`` / ``extrinsic_deg``
        add a fixed-magnitude calibration error (random direction); with ``extrinsic_mode="gaussian"``
        they are the standard deviations per axis of a new error per draw (a training augmentation).
        """
        if not (np.isfinite(level) and level >= 0):
            raise ValueError(f"sensor-noise level must be a number >= 0, got {level}")
        k = float(level)
        return cls(
            axial_sigma_m=0.001 * k,
            axial_sigma_quad_per_m=0.002 * k,
            lateral_sigma_px=0.5 * k,
            flying_pixel_prob=min(1.0, 0.5 * k),
            dropout_prob=min(1.0, 0.01 * k),
            holes_per_image=2.0 * k,
            extrinsic_trans_m=extrinsic_cm / 100.0,
            extrinsic_rot_rad=float(np.deg2rad(extrinsic_deg)),
            extrinsic_mode=extrinsic_mode,
        )

    @property
    def depth_is_off(self) -> bool:
        return not (self.axial_sigma_m or self.axial_sigma_quad_per_m or self.lateral_sigma_px
                    or self.flying_pixel_prob or self.dropout_prob or self.holes_per_image)

    @property
    def extrinsics_are_off(self) -> bool:
        return not (self.extrinsic_trans_m or self.extrinsic_rot_rad)

    @property
    def is_off(self) -> bool:
        return self.depth_is_off and self.extrinsics_are_off

    def axial_sigma(self, z_m: np.ndarray) -> np.ndarray:
        """``sigma_z`` (metres) at depth ``z_m`` (metres)."""
        return self.axial_sigma_m + self.axial_sigma_quad_per_m * np.square(z_m)


def _edge_mask(z: np.ndarray, valid: np.ndarray, threshold_m: float) -> np.ndarray:
    """Pixels whose depth differs from a valid 4-neighbour by more than ``threshold_m`` ``(H, W)`` bool."""
    edge = np.zeros(z.shape, bool)
    for axis in (0, 1):
        a = np.swapaxes(z, 0, axis)
        va = np.swapaxes(valid, 0, axis)
        jump = (np.abs(a[1:] - a[:-1]) > threshold_m) & va[1:] & va[:-1]
        e = np.swapaxes(edge, 0, axis)
        e[1:] |= jump
        e[:-1] |= jump
    return edge & valid


def _neighbourhood_minmax(z: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Min and max valid depth of every pixel's 3x3 neighbourhood ``(H, W)`` each."""
    big = np.where(valid, z, np.inf)
    small = np.where(valid, z, -np.inf)
    pad_lo = np.pad(big, 1, constant_values=np.inf)
    pad_hi = np.pad(small, 1, constant_values=-np.inf)
    h, w = z.shape
    shifts = [(dy, dx) for dy in range(3) for dx in range(3)]
    lo = np.min([pad_lo[dy : dy + h, dx : dx + w] for dy, dx in shifts], axis=0)
    hi = np.max([pad_hi[dy : dy + h, dx : dx + w] for dy, dx in shifts], axis=0)
    return lo, hi


def perturb_depth(depth_m: np.ndarray, cfg: SensorNoiseConfig, rng: np.random.Generator) -> np.ndarray:
    """One noisy reading of ``depth_m (H, W)`` float metres (0 / NaN / inf = invalid) -> float32 ``(H, W)``.

    Steps in sensor order: lateral resampling -> flying edge pixels -> axial noise -> holes and
    dropout (invalid pixels become 0). With ``cfg.depth_is_off`` the input is returned unchanged.
    """
    depth = np.asarray(depth_m)
    if cfg.depth_is_off:
        return depth
    z = depth.astype(np.float32, copy=True)
    h, w = z.shape
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(z) & (z > 0)
    z = np.where(valid, z, np.float32(0.0))
    if cfg.lateral_sigma_px > 0:
        dv = np.rint(rng.normal(0.0, cfg.lateral_sigma_px, (h, w))).astype(np.int64)
        du = np.rint(rng.normal(0.0, cfg.lateral_sigma_px, (h, w))).astype(np.int64)
        rows = np.clip(np.arange(h)[:, None] + dv, 0, h - 1)
        cols = np.clip(np.arange(w)[None, :] + du, 0, w - 1)
        z, valid = z[rows, cols], valid[rows, cols]
    if cfg.flying_pixel_prob > 0:
        edge = _edge_mask(z, valid, cfg.edge_threshold_m)
        fly = edge & (rng.random((h, w)) < cfg.flying_pixel_prob)
        lo, hi = _neighbourhood_minmax(z, valid)
        lo, hi = np.where(fly, lo, 0.0), np.where(fly, hi, 0.0)  # finite on edge pixels (valid neighbours)
        mix = rng.random((h, w)).astype(np.float32)
        z = np.where(fly, lo + mix * (hi - lo), z).astype(np.float32)
    if cfg.axial_sigma_m > 0 or cfg.axial_sigma_quad_per_m > 0:
        z = (z + rng.standard_normal((h, w)).astype(np.float32) * cfg.axial_sigma(z).astype(np.float32))
    drop = np.zeros((h, w), bool)
    if cfg.dropout_prob > 0:
        drop |= rng.random((h, w)) < cfg.dropout_prob
    if cfg.holes_per_image > 0:
        n = int(rng.poisson(cfg.holes_per_image))
        if n:
            cy, cx = rng.uniform(0, h, n), rng.uniform(0, w, n)
            r = cfg.hole_radius_px * rng.uniform(0.5, 1.5, n)
            vv, uu = np.mgrid[0:h, 0:w]
            d2 = (vv[None] - cy[:, None, None]) ** 2 + (uu[None] - cx[:, None, None]) ** 2  # (n, H, W)
            drop |= (d2 <= (r**2)[:, None, None]).any(axis=0)
    valid &= ~drop & (z > 0)
    return np.where(valid, z, np.float32(0.0)).astype(np.float32)


def random_pose_error(cfg: SensorNoiseConfig, rng: np.random.Generator) -> np.ndarray:
    """A rigid error ``T_cam_camnoisy (4, 4)`` float64 drawn per ``cfg.extrinsic_*`` (identity when off).

    The noisy pose is ``T_world_cam @ error``: rotation about the camera's optical centre,
    translation in the camera frame (its norm is the same in any frame).
    """
    T = np.eye(4)
    if cfg.extrinsics_are_off:
        return T
    if cfg.extrinsic_mode == "gaussian":
        t = rng.normal(0.0, cfg.extrinsic_trans_m, 3)
        aa = rng.normal(0.0, cfg.extrinsic_rot_rad, 3)
    else:
        t_dir, r_dir = rng.normal(size=3), rng.normal(size=3)
        t = cfg.extrinsic_trans_m * t_dir / np.linalg.norm(t_dir)
        aa = cfg.extrinsic_rot_rad * r_dir / np.linalg.norm(r_dir)
    T[:3, :3] = rot.axis_angle_to_matrix(aa)
    T[:3, 3] = t
    return T


def apply_sensor_noise(obs: dict, cfg: SensorNoiseConfig | None, rng: np.random.Generator | None,
                       pose_errors: dict[str, np.ndarray] | None = None) -> dict:
    """The raw observation as the sensor model sees it: noisy ``depths`` and ``T_world_cam``.

    Returns a new dict (the input is not modified); cameras without depth keep their pose.
    ``pose_errors``: ``{cam: (4, 4)}`` fixed errors (e.g. drawn once per episode with
    :func:`random_pose_error`); without it each call draws new ones from ``rng``. With
    ``cfg`` ``None`` / off, or ``rng`` ``None``, ``obs`` itself is returned.
    """
    if cfg is None or rng is None or cfg.is_off or not obs.get("depths"):
        return obs
    out = dict(obs)
    depths = dict(obs["depths"])
    poses = dict(obs.get("T_world_cam", {}))
    for cam in sorted(depths):
        depths[cam] = perturb_depth(depths[cam], cfg, rng)
        if cam in poses and not cfg.extrinsics_are_off:
            err = pose_errors[cam] if pose_errors is not None and cam in pose_errors else random_pose_error(cfg, rng)
            poses[cam] = (np.asarray(poses[cam], np.float64) @ err).astype(np.float32)
    out["depths"] = depths
    out["T_world_cam"] = poses
    return out
