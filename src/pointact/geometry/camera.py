"""Pinhole cameras in the OpenCV convention, depth back-projection, projection, multi-view merge.

Conventions (project-wide):

- Camera frame (OpenCV): x right, y down, z forward (optical axis), metres.
- ``K_cam`` ``(3, 3)``: ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels; pixel ``(u, v)`` =
  (column, row) with pixel *centres* at integer coordinates (row 0 = top of the image).
- ``T_world_cam`` ``(4, 4)``: maps camera-frame points to the world frame,
  ``p_world = T_world_cam @ p_cam`` (homogeneous).
- Depth ``depth_m`` ``(H, W)`` float: metres along the camera z axis (not along the ray);
  ``0``, negative, NaN or inf mean "no measurement". Depth stored as uint16 millimetres must be
  converted with :func:`depth_to_metres` first (integer depth is refused, to avoid silent unit bugs).

Input checks (run at every back-projection, so at the entry of ``make_point_cloud``): depth whose
values look like millimetres given as metres (or metres divided by 1000) is refused by
:func:`check_depth_units`, an intrinsic matrix whose principal point does not fit the image by
:func:`check_intrinsics`, and a camera pose that is not a rigid transform (a reflection, a scale,
a transposed matrix, millimetre translation) by :func:`check_rigid_transform`. Every error says
how to fix the input.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "CameraInputError",
    "backproject_depth",
    "check_depth_units",
    "check_intrinsics",
    "check_rigid_transform",
    "depth_to_metres",
    "intrinsics_from_fov",
    "invert_transform",
    "look_at",
    "make_intrinsics",
    "make_transform",
    "merge_views",
    "organized_normals",
    "organized_points",
    "project_points",
    "rgb_to_unit",
    "scale_intrinsics",
    "valid_depth",
]

#: Median valid depth above this (metres) means the values are millimetres given as metres.
MAX_PLAUSIBLE_MEDIAN_DEPTH_M = 20.0
#: Median valid depth below this (metres) means metres were divided by 1000 once too often.
MIN_PLAUSIBLE_MEDIAN_DEPTH_M = 0.01
#: Tolerance of ``R^T R = I`` and ``det R = 1`` for a camera rotation (float32 poses pass easily).
RIGID_TOLERANCE = 1e-3
#: Translation norm above this (metres) means the pose's translation is in millimetres.
MAX_PLAUSIBLE_TRANSLATION_M = 50.0


class CameraInputError(ValueError):
    """A depth image, intrinsic matrix or camera pose is wrong in a detectable way (the message says how to fix it)."""


def make_intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """``K_cam`` ``(3, 3)`` float32 from focal lengths and principal point (pixels)."""
    if fx <= 0 or fy <= 0:
        raise ValueError(f"focal lengths must be > 0 pixels, got fx={fx}, fy={fy}")
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float32)


def intrinsics_from_fov(fovy_rad: float, height: int, width: int) -> np.ndarray:
    """``K_cam`` of a square-pixel camera with vertical field of view ``fovy_rad`` (MuJoCo-style).

    ``f = 0.5 * height / tan(fovy / 2)``; principal point at the image centre, which with
    integer pixel centres is ``((width - 1) / 2, (height - 1) / 2)``.
    """
    if not 0 < fovy_rad < np.pi:
        raise ValueError(f"fovy_rad must be in (0, pi) radians, got {fovy_rad}; convert degrees with np.deg2rad")
    if height <= 0 or width <= 0:
        raise ValueError(f"image size must be positive, got height={height}, width={width}")
    f = 0.5 * height / np.tan(fovy_rad / 2)
    return make_intrinsics(f, f, (width - 1) / 2, (height - 1) / 2)


def scale_intrinsics(K_cam: np.ndarray, from_hw: tuple[int, int], to_hw: tuple[int, int]) -> np.ndarray:
    """``K_cam (3, 3)`` of an image of size ``from_hw = (H, W)`` rescaled to an image of ``to_hw``.

    Pixel centres sit at integer coordinates, so ``u' = (u + 0.5) * s - 0.5`` per axis.
    """
    K = np.asarray(K_cam, dtype=np.float64)
    sy, sx = to_hw[0] / from_hw[0], to_hw[1] / from_hw[1]
    out = K.copy()
    out[0, 0], out[0, 1], out[0, 2] = K[0, 0] * sx, K[0, 1] * sx, (K[0, 2] + 0.5) * sx - 0.5
    out[1, 1], out[1, 2] = K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5
    return out.astype(np.float32)


def check_depth_units(depth_m: np.ndarray, name: str = "camera") -> None:
    """Refuse float depth whose values are not metres, judged from their median (valid pixels only).

    A table-top scene is seen at 0.1-10 m: a median above ``MAX_PLAUSIBLE_MEDIAN_DEPTH_M`` is
    millimetres given as metres, one below ``MIN_PLAUSIBLE_MEDIAN_DEPTH_M`` is metres converted
    as if they were millimetres. ``depth_m (H, W)``; every 4th pixel per axis is looked at.
    """
    d = np.asarray(depth_m)
    sub = d[::4, ::4] if d.ndim == 2 and min(d.shape) >= 16 else d
    with np.errstate(invalid="ignore"):
        vals = sub[np.isfinite(sub) & (sub > 0)]
    if vals.size == 0:
        return
    med = float(np.median(vals))
    if med > MAX_PLAUSIBLE_MEDIAN_DEPTH_M:
        raise CameraInputError(
            f"{name}: depth median is {med:.4g} but depth must be metres; these values look like millimetres. "
            "Convert with depth_to_metres(depth, 'mm') (or divide by 1000); for a RealSense multiply the raw "
            "uint16 by the device's depth scale"
        )
    if med < MIN_PLAUSIBLE_MEDIAN_DEPTH_M:
        raise CameraInputError(
            f"{name}: depth median is {med:.4g} m, closer than any camera can see; the depth was probably "
            "already in metres and was divided by 1000 again (depth_to_metres(depth, 'mm') on metres). "
            "Pass the metres unchanged"
        )


def check_intrinsics(K_cam: np.ndarray, hw: tuple[int, int], name: str = "camera") -> None:
    """Refuse a ``K_cam (3, 3)`` that cannot belong to an image of ``hw = (H, W)`` pixels.

    Checks: finite, bottom row ``[0, 0, 1]`` (a transposed K fails here), positive focal lengths,
    and the principal point inside the image (a K of another resolution usually puts it outside).
    """
    K = np.asarray(K_cam, dtype=np.float64)
    h, w = int(hw[0]), int(hw[1])
    if K.shape != (3, 3):
        raise CameraInputError(f"{name}: K_cam must be (3, 3), got {K.shape}")
    if not np.isfinite(K).all():
        raise CameraInputError(f"{name}: K_cam has non-finite entries {K.tolist()}; pass the camera's intrinsics")
    if not np.allclose(K[2], (0.0, 0.0, 1.0), atol=1e-6) or abs(K[1, 0]) > 1e-6:
        hint = " (it looks transposed: pass K_cam.T)" if np.allclose(K[:, 2], (0.0, 0.0, 1.0), atol=1e-6) else ""
        raise CameraInputError(
            f"{name}: K_cam must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] (OpenCV), got {np.round(K, 3).tolist()}{hint}"
        )
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise CameraInputError(
            f"{name}: K_cam focal lengths must be > 0 pixels, got fx={K[0, 0]:.4g}, fy={K[1, 1]:.4g}; a negative fy "
            "means a flipped image: flip the image rows instead (row 0 = top)"
        )
    cx, cy = K[0, 2], K[1, 2]
    if not (-0.5 <= cx <= w - 0.5 and -0.5 <= cy <= h - 0.5):
        guess_w, guess_h = round(2 * cx + 1), round(2 * cy + 1)
        raise CameraInputError(
            f"{name}: K_cam principal point (cx, cy) = ({cx:.1f}, {cy:.1f}) px lies outside the {h}x{w} (HxW) image; "
            f"K_cam was probably made for another resolution (about {guess_h}x{guess_w}) or for the colour stream "
            "of another size. Use the intrinsics of the image you pass, or rescale with "
            f"scale_intrinsics(K_cam, from_hw=({guess_h}, {guess_w}), to_hw=({h}, {w}))"
        )


def check_rigid_transform(T: np.ndarray, name: str = "T_world_cam") -> None:
    """Refuse a ``(4, 4)`` that is not a rigid (rotation + translation, metres) transform.

    Checks: finite, bottom row ``[0, 0, 0, 1]`` (a transposed pose fails here), ``R^T R = I``
    (no scale / shear), ``det R = +1`` (no reflection, e.g. an OpenGL camera axis left
    unconverted) and a translation under ``MAX_PLAUSIBLE_TRANSLATION_M`` (millimetres).
    """
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise CameraInputError(f"{name} must be (4, 4), got {T.shape}")
    if not np.isfinite(T).all():
        raise CameraInputError(f"{name} has non-finite entries; pass the calibrated camera pose")
    if not np.allclose(T[3], (0.0, 0.0, 0.0, 1.0), atol=1e-6):
        hint = (" It looks transposed (translation in the bottom row): pass T.T"
                if np.allclose(T[:3, 3], 0.0, atol=1e-9) and abs(T[3, 3] - 1) < 1e-6 else "")
        raise CameraInputError(f"{name}: the bottom row must be [0, 0, 0, 1], got {np.round(T[3], 4).tolist()}.{hint}")
    R = T[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > RIGID_TOLERANCE:
        scales = np.linalg.norm(R, axis=0)
        raise CameraInputError(
            f"{name}: the rotation block is not orthonormal (max |R^T R - I| = {err:.3g}, column norms "
            f"{np.round(scales, 4).tolist()}); a camera pose must be a rigid transform. Re-orthonormalise it "
            "(e.g. scipy Rotation.from_matrix) or fix the calibration export (no scale, no projection matrix)"
        )
    det = float(np.linalg.det(R))
    if det < 0:
        raise CameraInputError(
            f"{name}: det(R) = {det:.3f} < 0: a reflection, not a rotation. Camera axes must be OpenCV "
            "(x right, y down, z forward); an OpenGL / MuJoCo camera (y up, looking along -z) needs "
            "R_world_cv = R_world_gl @ diag(1, -1, -1)"
        )
    t_norm = float(np.linalg.norm(T[:3, 3]))
    if t_norm > MAX_PLAUSIBLE_TRANSLATION_M:
        raise CameraInputError(
            f"{name}: translation norm {t_norm:.4g} m is implausible for a camera; translations must be metres "
            "(this looks like millimetres: divide the translation by 1000)"
        )


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Homogeneous ``(4, 4)`` float32 from rotation ``R (3, 3)`` and translation ``t (3,)``."""
    R, t = np.asarray(R), np.asarray(t)
    if R.shape != (3, 3) or t.shape != (3,):
        raise ValueError(f"make_transform needs R (3, 3) and t (3,), got {R.shape} and {t.shape}")
    T = np.eye(4, dtype=np.float32)
    T[:3, :3], T[:3, 3] = R, t
    return T


def invert_transform(T_a_b: np.ndarray) -> np.ndarray:
    """``T_b_a`` from a rigid ``T_a_b`` ``(..., 4, 4)`` (uses ``R^T``, no general inverse)."""
    T = np.asarray(T_a_b)
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"invert_transform needs (..., 4, 4), got {T.shape}")
    R, t = T[..., :3, :3], T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ t[..., None])[..., 0]
    out[..., 3, 3] = 1
    return out


def look_at(eye_world: np.ndarray, target_world: np.ndarray, up_world=(0.0, 0.0, 1.0)) -> np.ndarray:
    """``T_world_cam`` ``(4, 4)`` of an OpenCV camera at ``eye`` looking at ``target``.

    The image "up" (``-y`` of the camera) is as close as possible to ``up_world``.
    """
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye_world, target_world, up_world))
    z = target - eye
    if np.linalg.norm(z) < 1e-9:
        raise ValueError("look_at: eye and target coincide; give two distinct points")
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to up_world; choose another up_world")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_transform(np.stack([x, y, z], axis=1), eye)


def depth_to_metres(depth: np.ndarray, unit: str = "m") -> np.ndarray:
    """Depth image in ``unit`` (``"m"`` or ``"mm"``) -> float32 metres; ``0`` stays invalid.

    ``unit="mm"`` on float values that already look like metres (median < 20) is refused.
    """
    if unit == "mm":
        d = np.asarray(depth)
        if np.issubdtype(d.dtype, np.floating):
            with np.errstate(invalid="ignore"):
                vals = d[np.isfinite(d) & (d > 0)]
            if vals.size and float(np.median(vals)) < MAX_PLAUSIBLE_MEDIAN_DEPTH_M:
                raise CameraInputError(
                    f"depth_to_metres(unit='mm') got float values with median {float(np.median(vals)):.4g}: these "
                    "are already metres; use unit='m'"
                )
        return d.astype(np.float32) / 1000.0
    if unit == "m":
        return np.asarray(depth, dtype=np.float32)
    raise ValueError(f"depth unit must be 'm' or 'mm', got {unit!r}")


def _check_camera(depth_m: np.ndarray, K_cam: np.ndarray, T_world_cam: np.ndarray, name: str) -> None:
    """Shapes, dtype, depth units, intrinsics against the image size and a rigid pose (see the module doc)."""
    if depth_m.ndim != 2:
        raise CameraInputError(f"{name}: depth must be (H, W), got shape {depth_m.shape}")
    if not np.issubdtype(depth_m.dtype, np.floating):
        raise CameraInputError(
            f"{name}: depth has integer dtype {depth_m.dtype}; convert to float metres first, "
            "e.g. depth_to_metres(depth, 'mm') for uint16 millimetres"
        )
    if np.shape(K_cam) != (3, 3):
        raise CameraInputError(f"{name}: K_cam must be (3, 3), got {np.shape(K_cam)}")
    if np.shape(T_world_cam) != (4, 4):
        raise CameraInputError(f"{name}: T_world_cam must be (4, 4), got {np.shape(T_world_cam)}")
    check_intrinsics(K_cam, depth_m.shape, name)
    check_rigid_transform(T_world_cam, f"{name}: T_world_cam")
    check_depth_units(depth_m, name)


def valid_depth(depth_m: np.ndarray, min_depth_m: float = 0.0, max_depth_m: float = np.inf) -> np.ndarray:
    """``(H, W)`` bool: the readings that make points, finite and ``max(min_depth_m, 0) < depth <= max_depth_m``."""
    with np.errstate(invalid="ignore"):
        return np.isfinite(depth_m) & (depth_m > max(min_depth_m, 0.0)) & (depth_m <= max_depth_m)


def organized_points(
    depth_m: np.ndarray,
    K_cam: np.ndarray,
    T_world_cam: np.ndarray,
    min_depth_m: float = 0.0,
    max_depth_m: float = np.inf,
    name: str = "camera",
) -> tuple[np.ndarray, np.ndarray]:
    """Back-project every pixel: ``xyz_world (H, W, 3)`` float32 and ``valid (H, W)`` bool.

    A pixel is valid when its depth is finite and ``min_depth_m < depth <= max_depth_m``
    (and > 0). Invalid pixels get NaN coordinates.
    """
    depth_m = np.asarray(depth_m)
    _check_camera(depth_m, K_cam, T_world_cam, name)
    K = np.asarray(K_cam, dtype=np.float64)
    T = np.asarray(T_world_cam, dtype=np.float64)
    h, w = depth_m.shape
    z = depth_m.astype(np.float32)
    valid = valid_depth(z, min_depth_m, max_depth_m)
    z = np.where(valid, z, np.float32(0.0))
    u = np.arange(w, dtype=np.float32)
    v = np.arange(h, dtype=np.float32)
    x_cam = ((u[None, :] - K[0, 2]) / K[0, 0] - K[0, 1] / K[0, 0] * (v[:, None] - K[1, 2]) / K[1, 1]) * z
    y_cam = (v[:, None] - K[1, 2]) / K[1, 1] * z
    p_cam = np.stack([x_cam, np.broadcast_to(y_cam, (h, w)), z], axis=-1).astype(np.float32)  # (H, W, 3)
    R = T[:3, :3].astype(np.float32)
    t = T[:3, 3].astype(np.float32)
    xyz = p_cam @ R.T + t
    xyz[~valid] = np.nan
    return xyz, valid


def organized_normals(xyz_world: np.ndarray, valid: np.ndarray, cam_pos_world: np.ndarray) -> np.ndarray:
    """Unit surface normals ``(H, W, 3)`` float32 of an organised cloud, pointing to the camera.

    Central differences over the pixel grid (cross product of the row and column tangents);
    pixels without valid neighbours on both axes get a zero normal.
    """
    p = np.where(valid[..., None], xyz_world, np.nan)
    pad = np.pad(p, ((1, 1), (1, 1), (0, 0)), constant_values=np.nan)
    du = pad[1:-1, 2:] - pad[1:-1, :-2]
    dv = pad[2:, 1:-1] - pad[:-2, 1:-1]
    # Fall back to one-sided differences at holes and borders.
    du = np.where(np.isnan(du), np.where(np.isnan(pad[1:-1, 2:] - p), p - pad[1:-1, :-2], pad[1:-1, 2:] - p), du)
    dv = np.where(np.isnan(dv), np.where(np.isnan(pad[2:, 1:-1] - p), p - pad[:-2, 1:-1], pad[2:, 1:-1] - p), dv)
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    ok = np.isfinite(norm) & (norm > 1e-12)
    n = np.where(ok, n / np.where(ok, norm, 1.0), 0.0)
    to_cam = np.asarray(cam_pos_world, dtype=np.float32) - np.nan_to_num(p)
    flip = (n * to_cam).sum(-1, keepdims=True) < 0
    return np.where(flip, -n, n).astype(np.float32)


def backproject_depth(
    depth_m: np.ndarray,
    K_cam: np.ndarray,
    T_world_cam: np.ndarray,
    rgb: np.ndarray | None = None,
    min_depth_m: float = 0.0,
    max_depth_m: float = np.inf,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Depth image -> world points of the valid pixels, in row-major pixel order.

    Args:
        depth_m: ``(H, W)`` float, metres along camera z; 0 / NaN / inf / out of range dropped.
        K_cam: ``(3, 3)`` OpenCV intrinsics.
        T_world_cam: ``(4, 4)`` camera -> world.
        rgb: optional ``(H, W, 3)`` uint8 (0..255) or float in [0, 1], aligned with the depth.

    Returns:
        ``xyz_world (M, 3)`` float32 and ``rgb (M, 3)`` float32 in [0, 1] (``None`` without rgb).
    """
    depth_m = np.asarray(depth_m)
    _check_camera(depth_m, K_cam, T_world_cam, "camera")
    xyz, valid = _valid_points(depth_m, K_cam, T_world_cam, min_depth_m, max_depth_m)
    colors = None
    if rgb is not None:
        colors = rgb_to_unit(rgb, depth_m.shape)[valid]
    return xyz, colors


def _valid_points(depth_m, K_cam, T_world_cam, min_depth_m, max_depth_m) -> tuple[np.ndarray, np.ndarray]:
    """World points ``(M, 3)`` float32 of the valid pixels only (row-major) and the mask ``(H, W)``."""
    K = np.asarray(K_cam, dtype=np.float64)
    T = np.asarray(T_world_cam, dtype=np.float64)
    z_all = depth_m.astype(np.float32, copy=False)
    valid = valid_depth(z_all, min_depth_m, max_depth_m)
    v, u = np.nonzero(valid)
    z = z_all[v, u]
    y_n = (v.astype(np.float32) - np.float32(K[1, 2])) / np.float32(K[1, 1])
    x_n = (u.astype(np.float32) - np.float32(K[0, 2]) - np.float32(K[0, 1]) * y_n) / np.float32(K[0, 0])
    # p_world = R @ (z * [x_n, y_n, 1]) + t, written per output axis to avoid an (M, 3) temporary.
    R = T[:3, :3].astype(np.float32)
    t = T[:3, 3].astype(np.float32)
    xyz = np.empty((len(z), 3), dtype=np.float32)
    for k in range(3):  # 3 output axes, each vectorised over all points
        xyz[:, k] = (R[k, 0] * x_n + R[k, 1] * y_n + R[k, 2]) * z + t[k]
    return xyz, valid


def rgb_to_unit(rgb: np.ndarray, hw: tuple[int, int] | None = None) -> np.ndarray:
    """Colours ``(..., 3)`` uint8 0..255 or float 0..1 -> float32 in [0, 1]."""
    rgb = np.asarray(rgb)
    if rgb.shape[-1:] != (3,) or (hw is not None and rgb.shape[:2] != tuple(hw)):
        want = f"({hw[0]}, {hw[1]}, 3)" if hw is not None else "(..., 3)"
        raise ValueError(f"rgb must be {want} to match the depth image, got {rgb.shape}")
    if rgb.dtype == np.uint8:
        return rgb.astype(np.float32) / 255.0
    return rgb.astype(np.float32)


def project_points(
    xyz_world: np.ndarray, K_cam: np.ndarray, T_world_cam: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World points ``(M, 3)`` -> pixel coordinates ``uv (M, 2)`` (u = column, v = row) and
    ``depth_m (M,)`` along camera z, both float32. Points behind the camera get depth <= 0 and
    their uv should be ignored.
    """
    xyz = np.asarray(xyz_world, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"xyz_world must be (M, 3), got {xyz.shape}")
    T_cam_world = invert_transform(np.asarray(T_world_cam, dtype=np.float64))
    p_cam = xyz @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    z = p_cam[:, 2]
    safe = np.where(np.abs(z) < 1e-12, 1e-12, z)
    uvw = p_cam @ np.asarray(K_cam, dtype=np.float64).T
    uv = uvw[:, :2] / safe[:, None]
    return uv.astype(np.float32), z.astype(np.float32)


def merge_views(
    parts: list[tuple[np.ndarray, np.ndarray | None]],
) -> tuple[np.ndarray, np.ndarray | None]:
    """Concatenate per-view ``(xyz_world (M_i, 3), rgb (M_i, 3) | None)`` into one cloud.

    All views must be in the world frame already. Colours are kept only if every view has them.
    """
    if not parts:
        raise ValueError("merge_views got no views; pass at least one (xyz, rgb) pair")
    xyz = np.concatenate([np.asarray(p[0], dtype=np.float32).reshape(-1, 3) for p in parts], axis=0)
    if any(p[1] is None for p in parts):
        return xyz, None
    rgb = np.concatenate([np.asarray(p[1], dtype=np.float32).reshape(-1, 3) for p in parts], axis=0)
    return xyz, rgb
