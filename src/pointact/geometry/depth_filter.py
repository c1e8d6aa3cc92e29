"""Depth-image filters run before back-projection, as a depth camera's driver runs them.

A real RGB-D camera's depth (and the sensor model of :mod:`pointact.geometry.sensor`) has two
kinds of error that survive the table plane and the crop and then fill the point budget:

- **flying pixels**: at a large depth jump (the table's far edge against the floor, the gripper
  in front of the table) readings fall anywhere between the two depths, i.e. points floating in
  the air over the whole workspace. Such a reading agrees with none of its neighbours, where a
  reading on a surface, even on a small object's outline, has a neighbour on the same surface:
  :func:`drop_isolated_readings` invalidates every reading whose 8 neighbours all differ from it by
  more than ``neighbour_gap_m`` (a speckle filter). The usual edge filter, which drops both sides
  of every large jump, would take the outline of a small object with it: at 128 px a puck is 4-5
  pixels wide, and its top edge against the table behind it is a jump of ~10 cm from a corner camera;
- **jitter along the ray** (axial noise, a reading of the neighbouring pixel's depth at a grazing
  angle, which lifts table points off the table): :func:`median_filter_depth` replaces each reading
  by the median of its window, which keeps depth edges where a mean would smear them.

:class:`DepthFilterConfig` (``PointCloudConfig.depth_filter``; off by default) applies both, the
speckle filter first, to every camera's depth in training and inference alike, after the training augmentation
of the sensor model, so a policy trained on noisy depth sees filtered noisy depth, as on the robot.
Invalid readings (0, NaN, inf, outside the recipe's depth range) are never filled.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pointact.config_io import JsonConfig
from pointact.geometry.camera import valid_depth

__all__ = ["DepthFilterConfig", "drop_isolated_readings", "filter_depth", "median_filter_depth"]


@dataclass(frozen=True)
class DepthFilterConfig(JsonConfig):
    """Per-camera depth filtering before back-projection (see the module docstring).

    Attributes:
        neighbour_gap_m: invalidate a reading whose 8 neighbours (valid ones) all differ from it by
            more than this depth (metres), or which has no valid neighbour; ``None`` = keep them.
        median_kernel: odd window side (pixels) of the median over valid readings; ``None`` = no median.
    """

    neighbour_gap_m: float | None = None
    median_kernel: int | None = 3

    def __post_init__(self) -> None:
        gap = self.neighbour_gap_m
        if gap is not None and not (np.isfinite(gap) and gap > 0):
            raise ValueError(f"depth_filter.neighbour_gap_m must be > 0 metres (or None), got {gap}")
        if self.median_kernel is not None:
            object.__setattr__(self, "median_kernel",
                               _check_kernel(self.median_kernel, "depth_filter.median_kernel (or None)"))
        if self.neighbour_gap_m is None and self.median_kernel is None:
            raise ValueError("depth_filter does nothing with neighbour_gap_m and median_kernel both None; "
                             "set point_cloud.depth_filter to None instead")


def _check_kernel(kernel: int, what: str) -> int:
    if int(kernel) != kernel or kernel < 3 or kernel % 2 == 0:
        raise ValueError(f"{what} must be an odd number of pixels >= 3, got {kernel}")
    return int(kernel)


def _as_depth(depth_m: np.ndarray) -> np.ndarray:
    z = np.asarray(depth_m, dtype=np.float32)
    if z.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {z.shape}")
    return z


def drop_isolated_readings(depth_m: np.ndarray, neighbour_gap_m: float, min_depth_m: float = 0.0,
                           max_depth_m: float = np.inf) -> np.ndarray:
    """``depth_m (H, W)`` metres with every valid reading that no valid 8-neighbour lies within
    ``neighbour_gap_m`` of set to 0 (invalid): flying pixels and single-pixel speckle. A reading on
    a surface at least two pixels across keeps a neighbour on it. Returns float32 ``(H, W)``."""
    z = _as_depth(depth_m)
    valid = valid_depth(z, min_depth_m, max_depth_m)
    h, w = z.shape
    padded = np.pad(np.where(valid, z, np.float32(np.inf)), 1, constant_values=np.inf)
    nearest = np.full((h, w), np.inf, np.float32)  # depth gap to the closest valid neighbour
    for dv in range(3):
        for du in range(3):
            if (dv, du) != (1, 1):
                np.minimum(nearest, np.abs(padded[dv:dv + h, du:du + w] - z), out=nearest)
    return np.where(valid & ~(nearest <= neighbour_gap_m), np.float32(0.0), z)


def median_filter_depth(depth_m: np.ndarray, kernel: int, min_depth_m: float = 0.0,
                        max_depth_m: float = np.inf) -> np.ndarray:
    """Median of each valid reading's ``kernel x kernel`` window of valid readings.

    Invalid readings (non-finite, ``<= max(min_depth_m, 0)`` or ``> max_depth_m``) stay as they
    are and are left out of every median, so holes are neither filled nor grown.

    Args:
        depth_m: ``(H, W)`` depth in metres.
        kernel: odd window side in pixels (3 or 5 for 128-480 px images).
    Returns:
        ``(H, W)`` float32; the lower median where a window holds an even number of valid readings.
    """
    k = _check_kernel(kernel, "the depth median kernel")
    r = k // 2
    z = _as_depth(depth_m)
    valid = valid_depth(z, min_depth_m, max_depth_m)
    h, w = z.shape
    # invalid readings sort last as +inf, so the j-th smallest of a window is its j-th valid reading
    padded = np.pad(np.where(valid, z, np.float32(np.inf)), r, constant_values=np.inf)
    ordered = np.sort(np.lib.stride_tricks.sliding_window_view(padded, (k, k)).reshape(h * w, k * k), axis=-1)
    valid_padded = np.pad(valid, r)
    n_valid = np.zeros((h, w), np.intp)
    for dv in range(k):  # k * k shifted adds of (H, W): cheaper than counting in the sorted windows
        for du in range(k):
            n_valid += valid_padded[dv:dv + h, du:du + w]
    median = ordered[np.arange(h * w), (np.maximum(n_valid, 1).ravel() - 1) // 2].reshape(h, w)
    return np.where(valid, median, z)


def filter_depth(depth_m: np.ndarray, cfg: DepthFilterConfig, min_depth_m: float = 0.0,
                 max_depth_m: float = np.inf) -> np.ndarray:
    """``cfg``'s filters on one depth image ``(H, W)`` metres -> float32 ``(H, W)``: the speckle filter,
    then the median over what it kept."""
    z = _as_depth(depth_m)
    if cfg.neighbour_gap_m is not None:
        z = drop_isolated_readings(z, cfg.neighbour_gap_m, min_depth_m, max_depth_m)
    if cfg.median_kernel is not None:
        z = median_filter_depth(z, cfg.median_kernel, min_depth_m, max_depth_m)
    return z
