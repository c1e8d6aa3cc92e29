"""Camera calibration checked and refined from recorded episodes.

A recording holds, per frame, the depth of every camera, its ``K_cam`` and ``T_world_cam``, and
the robot's end-effector position (``state[ee_state_slice]``, metres, world frame). Two facts
are checked per camera:

- **end-effector residual** (:func:`ee_residuals`): the recorded end-effector positions are
  projected into the camera; the residual is the distance from the end-effector to the nearest
  point of the camera's cloud around that pixel (the gripper's own points). On a calibrated
  camera it is the gripper's size around its tool centre (a few cm, constant along the
  trajectory, camera-specific); it jumps when the camera pose is off, and the end-effector must
  project inside the image and in front of the camera.
- **cross-view residual** (:func:`cross_view_residual`): the distance of the camera's points to
  the surfaces seen by the other cameras over the same frames (millimetres when calibrated).

:func:`refine_extrinsics` aligns a camera with the other cameras over frames spread along the
trajectory (robust point-to-plane ICP on the whole scene, the moving arm and gripper included)
and returns the corrected ``T_world_cam``. :func:`calibration_report` puts it together: cameras
that agree with each other are trusted (or those agreeing with a named reference camera), the
others are flagged and refined against them.

What the end-effector can and cannot tell: a pose error moves the camera's gripper points
relative to the recorded end-effector positions (``ee_nearest_m`` grows, the end-effector may
leave the image), and a rotation error makes that offset change along the trajectory
(:func:`ee_track_error`). A constant offset, however, is indistinguishable from the gripper's own
shape around its tool centre unless the gripper's geometry is known to the millimetre (the
:class:`~pointact.geometry.robot_mask.RobotMaskConfig` proxy is centimetre-accurate, enough to mask
the gripper, not to calibrate), so millimetre refinement comes from the other cameras.
Nearest neighbours use ``scipy.spatial.cKDTree`` (``pip install 'pointact[calib]'``).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pointact.geometry import rotations as rot
from pointact.geometry.camera import (
    check_rigid_transform,
    organized_normals,
    organized_points,
    project_points,
)
from pointact.geometry.pointcloud import voxel_downsample
from pointact.registry import require_extra

logger = logging.getLogger(__name__)

__all__ = [
    "CalibrationConfig",
    "CalibrationFrames",
    "calibration_report",
    "cross_view_residual",
    "ee_residuals",
    "ee_track_error",
    "load_calibration",
    "pose_difference",
    "refine_extrinsics",
    "save_calibration",
]


def _kdtree():
    return require_extra("scipy.spatial", "calib", "calibration (scipy)").cKDTree


@dataclass(frozen=True)
class CalibrationConfig:
    """Settings of the calibration check and refinement.

    Attributes:
        voxel_size_m: voxel of the clouds used by the alignment.
        max_pair_m: correspondence distance schedule of the ICP (metres, coarse to fine).
        iterations_per_stage: ICP iterations at each distance of ``max_pair_m``.
        ee_window_px: half size of the pixel window around the projected end-effector.
        flag_translation_m / flag_rotation_deg: a refinement larger than this flags the camera.
        flag_cross_view_m: a cross-view residual above this makes a camera pair inconsistent.
    """

    voxel_size_m: float = 0.005
    max_pair_m: tuple[float, ...] = (0.15, 0.08, 0.04, 0.02, 0.01)
    iterations_per_stage: int = 8
    ee_window_px: int = 6
    flag_translation_m: float = 0.005
    flag_rotation_deg: float = 0.5
    flag_cross_view_m: float = 0.004

    def __post_init__(self) -> None:
        object.__setattr__(self, "max_pair_m", tuple(float(v) for v in self.max_pair_m))
        if not self.voxel_size_m > 0 or not self.max_pair_m or min(self.max_pair_m) <= 0:
            raise ValueError(f"calibration voxel_size_m and max_pair_m must be > 0 metres, got {self.voxel_size_m} "
                             f"and {self.max_pair_m}")
        if self.iterations_per_stage < 1 or self.ee_window_px < 0:
            raise ValueError(f"iterations_per_stage must be >= 1 and ee_window_px >= 0, got "
                             f"{self.iterations_per_stage} and {self.ee_window_px}")


@dataclass
class CalibrationFrames:
    """Frames of a recording for calibration: per camera ``depths (F, H, W)`` metres, ``K_cam (3, 3)``,
    ``T_world_cam (4, 4)`` (one pose per camera: fixed cameras) and ``ee_world (F, 3)`` metres."""

    depths: dict[str, np.ndarray]
    K_cam: dict[str, np.ndarray]
    T_world_cam: dict[str, np.ndarray]
    ee_world: np.ndarray
    frame_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    def __post_init__(self) -> None:
        self.ee_world = np.asarray(self.ee_world, dtype=np.float64).reshape(-1, 3)
        for cam, d in self.depths.items():
            if np.asarray(d).ndim != 3 or len(d) != len(self.ee_world):
                raise ValueError(f"camera {cam!r}: depths must be (F={len(self.ee_world)}, H, W), got "
                                 f"{np.shape(d)}")
            check_rigid_transform(self.T_world_cam[cam], f"camera {cam!r}: T_world_cam")

    @property
    def cameras(self) -> list[str]:
        return sorted(self.depths)

    @classmethod
    def from_store(cls, store: Any, frames: int = 12, episodes: Sequence[int] | None = None,
                   ee_state_slice: tuple[int, int] = (0, 3)) -> CalibrationFrames:
        """``frames`` frames spread evenly over ``episodes`` (all) of an ``EpisodeStore``."""
        md = store.metadata
        cams = [c for c in md.cameras if c in md.has_depth]
        if not cams:
            raise ValueError(f"episode store {store.path} has no depth cameras; calibration needs depth")
        eps = range(store.num_episodes) if episodes is None else episodes
        pool = np.concatenate([np.arange(store.episode_starts[e], store.episode_starts[e] + store.episode_lengths[e])
                               for e in eps])
        ids = pool[np.unique(np.linspace(0, len(pool) - 1, min(frames, len(pool))).round().astype(int))]
        a, b = ee_state_slice
        state = store.lowdim("state")
        obs = [store.get_frame(int(i), images=False) for i in ids]
        T0 = {c: obs[0]["T_world_cam"][c] for c in cams}
        for o in obs[1:]:
            for c in cams:
                if not np.allclose(o["T_world_cam"][c], T0[c], atol=1e-5):
                    raise ValueError(f"camera {c!r} moves during the recording; calibration handles fixed cameras")
        return cls(depths={c: np.stack([o["depths"][c] for o in obs]) for c in cams},
                   K_cam={c: obs[0]["K_cam"][c] for c in cams}, T_world_cam=T0,
                   ee_world=state[ids, a:b], frame_ids=ids.astype(np.int64))

    def with_pose(self, cam: str, T_world_cam: np.ndarray) -> CalibrationFrames:
        poses = dict(self.T_world_cam)
        poses[cam] = np.asarray(T_world_cam, dtype=np.float64)
        return CalibrationFrames(self.depths, self.K_cam, poses, self.ee_world, self.frame_ids)


def pose_difference(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """``(translation_m, rotation_deg)`` between two poses ``(4, 4)`` (camera centres, relative angle)."""
    T_a, T_b = np.asarray(T_a, np.float64), np.asarray(T_b, np.float64)
    dt = float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]))
    dR = T_a[:3, :3].T @ T_b[:3, :3]
    # atan2(sin, cos), not arccos(cos): arccos loses small angles (a float32 pose's trace can exceed 3,
    # which reads as 0 below ~0.03 degrees)
    sin = 0.5 * np.linalg.norm([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]])
    ang = float(np.degrees(np.arctan2(sin, (np.trace(dR) - 1) / 2)))
    return dt, ang


def _cloud(frames: CalibrationFrames, cam: str, f: int, T: np.ndarray | None = None,
           normals: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    T = frames.T_world_cam[cam] if T is None else T
    xyz, valid = organized_points(frames.depths[cam][f], frames.K_cam[cam], T, name=f"camera {cam!r}")
    n = organized_normals(xyz, valid, np.asarray(T)[:3, 3])[valid] if normals else None
    return xyz[valid].astype(np.float64), n


def _voxel(xyz: np.ndarray, n: np.ndarray | None, size: float):
    idx = voxel_downsample(xyz, size)
    return xyz[idx], (n[idx] if n is not None else None)


def ee_residuals(frames: CalibrationFrames, cam: str, cfg: CalibrationConfig | None = None,
                 T_world_cam: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """End-effector residuals of ``cam`` per frame (see the module docstring).

    Returns ``uv (F, 2)`` projected pixels, ``in_view (F,)`` bool (inside the image, in front of
    the camera), ``depth_residual_m (F,)`` measured depth at the pixel minus the end-effector's
    depth along the camera z (NaN where not in view or no reading) and ``nearest_m (F,)``: the
    distance from the end-effector to the nearest back-projected point of the pixel window.
    """
    cfg = cfg or CalibrationConfig()
    T = frames.T_world_cam[cam] if T_world_cam is None else T_world_cam
    K, depth = frames.K_cam[cam], np.asarray(frames.depths[cam], np.float32)
    f, h, w = depth.shape
    uv, z = project_points(frames.ee_world, K, T)
    u, v = np.rint(uv[:, 0]).astype(np.int64), np.rint(uv[:, 1]).astype(np.int64)
    in_view = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    r = cfg.ee_window_px
    off = np.arange(-r, r + 1)
    vv = np.clip(v[:, None, None] + off[None, :, None], 0, h - 1)  # (F, 2r+1, 1)
    uu = np.clip(u[:, None, None] + off[None, None, :], 0, w - 1)  # (F, 1, 2r+1)
    fi = np.arange(f)[:, None, None]
    zs = depth[fi, vv, uu]  # (F, 2r+1, 2r+1)
    Kd = np.asarray(K, np.float64)
    x_n = (uu - Kd[0, 2]) / Kd[0, 0]
    y_n = (vv - Kd[1, 2]) / Kd[1, 1]
    p_cam = np.stack(np.broadcast_arrays(x_n * zs, y_n * zs, zs), -1)  # (F, 2r+1, 2r+1, 3)
    Td = np.asarray(T, np.float64)
    p_world = p_cam @ Td[:3, :3].T + Td[:3, 3]
    ok = np.isfinite(zs) & (zs > 0)
    dist = np.where(ok, np.linalg.norm(p_world - frames.ee_world[:, None, None, :], axis=-1), np.inf)
    nearest = dist.reshape(f, -1).min(axis=1)
    centre = depth[np.arange(f), np.clip(v, 0, h - 1), np.clip(u, 0, w - 1)]
    depth_res = np.where(in_view & (centre > 0), centre - z, np.nan)
    nearest = np.where(in_view & np.isfinite(nearest), nearest, np.nan)
    return {"uv": uv, "in_view": in_view, "depth_residual_m": depth_res, "nearest_m": nearest}


def ee_track_error(frames: CalibrationFrames, cam: str, T_world_cam: np.ndarray | None = None,
                   radius_m: float = 0.12, cfg: CalibrationConfig | None = None) -> float:
    """How badly ``cam``'s gripper points follow the recorded end-effector trajectory (metres).

    Per frame, the points of the camera's cloud within ``radius_m`` of the end-effector
    (the gripper and what it holds) are expressed relative to the end-effector; pooled over
    frames they form the gripper's shape seen by this camera. A correct pose makes that shape
    the same in every frame; a wrong pose adds ``(R_err - I) ee_t``, different per frame. The
    error is the median distance of each frame's EE-relative points to the other frames' shape.
    """
    cfg = cfg or CalibrationConfig()
    T = frames.T_world_cam[cam] if T_world_cam is None else T_world_cam
    tree_cls = _kdtree()
    rel = []
    for f in range(len(frames.ee_world)):
        xyz, _ = _cloud(frames, cam, f, T)
        d = xyz - frames.ee_world[f]
        rel.append(d[np.linalg.norm(d, axis=1) < radius_m])
    errs = []
    for f, pts in enumerate(rel):
        others = [r for g, r in enumerate(rel) if g != f and len(r)]
        if len(pts) < 10 or not others:
            continue
        tree = tree_cls(np.concatenate(others))
        errs.append(np.median(tree.query(pts)[0]))
    return float(np.median(errs)) if errs else float("nan")


def cross_view_residual(frames: CalibrationFrames, cam: str, others: Sequence[str],
                        T_world_cam: np.ndarray | None = None, cfg: CalibrationConfig | None = None) -> float:
    """Median point-to-plane distance (metres) of ``cam``'s points to the other cameras' surfaces,
    over the points within 2 cm of them (the shared view), pooled over frames."""
    cfg = cfg or CalibrationConfig()
    T = frames.T_world_cam[cam] if T_world_cam is None else T_world_cam
    tree_cls = _kdtree()
    res = []
    for f in range(len(frames.ee_world)):
        ref = [_cloud(frames, o, f, normals=True) for o in others]
        q, n = _voxel(np.concatenate([r[0] for r in ref]), np.concatenate([r[1] for r in ref]), cfg.voxel_size_m)
        p, _ = _voxel(_cloud(frames, cam, f, T)[0], None, cfg.voxel_size_m)
        d, j = tree_cls(q).query(p, distance_upper_bound=0.02)
        ok = np.isfinite(d)
        res.append(np.abs(((p[ok] - q[j[ok]]) * n[j[ok]]).sum(1)))
    res = np.concatenate(res) if res else np.zeros(0)
    return float(np.median(res)) if len(res) else float("nan")


def refine_extrinsics(frames: CalibrationFrames, cam: str, others: Sequence[str] | None = None,
                      cfg: CalibrationConfig | None = None) -> dict[str, Any]:
    """Refine ``T_world_cam`` of ``cam`` by aligning its clouds with the other cameras' clouds.

    Robust point-to-plane ICP over all frames at once (the scene and the moving arm, one rigid
    correction ``E`` in the world frame, ``T_refined = E @ T_world_cam``), with the
    correspondence distance shrinking per ``cfg.max_pair_m``. Returns ``T_world_cam (4, 4)``
    float64, ``correction_m`` / ``correction_deg`` (refined vs recorded pose), ``residual_m``
    (median point-to-plane distance at the end) and ``pairs`` (correspondences used).
    """
    cfg = cfg or CalibrationConfig()
    others = [c for c in (others or frames.cameras) if c != cam]
    if not others:
        raise ValueError(f"refining camera {cam!r} needs at least one other depth camera with an overlapping view; "
                         f"the recording has {frames.cameras}")
    tree_cls = _kdtree()
    refs, srcs = [], []
    for f in range(len(frames.ee_world)):
        ref = [_cloud(frames, o, f, normals=True) for o in others]
        q, n = _voxel(np.concatenate([r[0] for r in ref]), np.concatenate([r[1] for r in ref]), cfg.voxel_size_m)
        good = np.linalg.norm(n, axis=1) > 0.5
        refs.append((tree_cls(q[good]), q[good], n[good]))
        srcs.append(_voxel(_cloud(frames, cam, f)[0], None, 2 * cfg.voxel_size_m)[0])
    E = np.eye(4)
    residual, pairs = float("nan"), 0
    for max_pair in cfg.max_pair_m:
        for _ in range(cfg.iterations_per_stage):
            A_rows, b_rows, w_rows, res_all = [], [], [], []
            for (tree, q, n), p0 in zip(refs, srcs):
                p = p0 @ E[:3, :3].T + E[:3, 3]
                d, j = tree.query(p, distance_upper_bound=max_pair)
                ok = np.isfinite(d)
                if not ok.any():
                    continue
                pp, qq, nn = p[ok], q[j[ok]], n[j[ok]]
                r = ((pp - qq) * nn).sum(1)  # (M,) signed point-to-plane residual
                A_rows.append(np.concatenate([np.cross(pp, nn), nn], axis=1))  # (M, 6): d r / d [omega, t]
                b_rows.append(-r)
                scale = max(max_pair / 3, 1e-3)
                w_rows.append(1.0 / np.maximum(1.0, np.abs(r) / scale))  # Huber weights
                res_all.append(np.abs(r))
            if not A_rows:
                raise ValueError(f"camera {cam!r} shares no surface with {others} within {max_pair} m; the views do "
                                 "not overlap or the pose is off by more than the coarsest max_pair_m")
            A, b, wts = np.concatenate(A_rows), np.concatenate(b_rows), np.concatenate(w_rows)
            x = np.linalg.lstsq(A * wts[:, None], b * wts, rcond=None)[0]
            dE = np.eye(4)
            dE[:3, :3] = rot.axis_angle_to_matrix(x[:3])
            dE[:3, 3] = x[3:]
            E = dE @ E
            residual, pairs = float(np.median(np.concatenate(res_all))), len(b)
            if np.linalg.norm(x[:3]) < 1e-6 and np.linalg.norm(x[3:]) < 1e-6:
                break
    T0 = np.asarray(frames.T_world_cam[cam], np.float64)
    T1 = E @ T0
    dt, dang = pose_difference(T0, T1)
    return {"T_world_cam": T1, "correction_m": dt, "correction_deg": dang, "residual_m": residual, "pairs": pairs}


def calibration_report(frames: CalibrationFrames, cfg: CalibrationConfig | None = None,
                       reference: str | None = None, refine: bool = True) -> dict[str, dict[str, Any]]:
    """Per camera: end-effector residuals, cross-view residuals, the verdict and the refinement.

    Cameras ``a`` and ``b`` agree when both cross-view residuals (``a`` to ``b`` and ``b`` to
    ``a``) are at most ``flag_cross_view_m``. The trusted cameras are ``reference`` and the
    cameras agreeing with it, or (without ``reference``) the cameras agreeing with the most
    others; every other camera is ``flagged`` and, with ``refine``, aligned with the trusted ones
    (``refined_T_world_cam``, ``correction_m`` / ``correction_deg``). Two cameras that disagree
    without a ``reference`` cannot be told apart by the clouds alone: both are reported as
    ``inconsistent_with`` each other and ``verdict`` says to name the trusted camera. One camera:
    end-effector residuals only.
    """
    cfg = cfg or CalibrationConfig()
    cams = frames.cameras
    if reference is not None and reference not in cams:
        raise ValueError(f"reference camera {reference!r} is not a depth camera of the recording; choose from {cams}")
    out: dict[str, dict[str, Any]] = {}
    for cam in cams:
        ee = ee_residuals(frames, cam, cfg)
        seen = ee["in_view"].any()
        out[cam] = {
            "ee_in_view": float(np.mean(ee["in_view"])),
            "ee_depth_residual_m": float(np.nanmedian(ee["depth_residual_m"])) if seen else float("nan"),
            "ee_nearest_m": float(np.nanmedian(ee["nearest_m"])) if seen else float("nan"),
            "cross_view_m": {},
            "inconsistent_with": [],
            "flagged": False,
            "verdict": "ok",
        }
        if not seen:
            out[cam]["verdict"] = "the end-effector never projects into this camera: check T_world_cam (frame, units)"
    if len(cams) < 2:
        return out
    for a in cams:
        for b in cams:
            if a != b:
                out[a]["cross_view_m"][b] = cross_view_residual(frames, a, [b], cfg=cfg)
    agree = {a: {b for b in cams if b != a and max(out[a]["cross_view_m"][b], out[b]["cross_view_m"][a])
                 <= cfg.flag_cross_view_m} for a in cams}
    for a in cams:
        out[a]["inconsistent_with"] = sorted(set(cams) - agree[a] - {a})
    if reference is not None:
        trusted = {reference} | agree[reference]
    else:
        best = max(len(v) for v in agree.values())
        trusted = {a for a in cams if len(agree[a]) == best} if best > 0 else set()
        if trusted and len(trusted) <= len(cams) - len(trusted):
            trusted = set()  # no majority: two groups of equal size
    if not trusted:
        for a in cams:
            if out[a]["inconsistent_with"]:
                out[a]["verdict"] = (f"disagrees with {out[a]['inconsistent_with']}; with two groups of cameras the "
                                     "clouds cannot tell which is wrong: name a trusted camera (--reference)")
        return out
    for cam in cams:
        if cam in trusted:
            continue
        o = out[cam]
        o["flagged"] = True
        o["verdict"] = f"pose disagrees with the trusted cameras {sorted(trusted)}"
        if refine:
            r = refine_extrinsics(frames, cam, sorted(trusted), cfg=cfg)
            o.update(refined_T_world_cam=r["T_world_cam"].tolist(), correction_m=r["correction_m"],
                     correction_deg=r["correction_deg"], refined_residual_m=r["residual_m"])
            o["verdict"] += f": refined by {100 * r['correction_m']:.1f} cm / {r['correction_deg']:.2f} deg"
    return out


def save_calibration(path: Any, T_world_cam: dict[str, np.ndarray], K_cam: dict[str, np.ndarray] | None = None,
                     info: dict[str, Any] | None = None) -> None:
    """Write camera poses (and optionally intrinsics) as JSON: ``{"cameras": {cam: {"T_world_cam": 4x4,
    "K_cam": 3x3}}, "info": {...}}`` (metres, OpenCV cameras, camera -> world)."""
    import json
    from pathlib import Path

    cams: dict[str, Any] = {}
    for cam, T in T_world_cam.items():
        check_rigid_transform(T, f"camera {cam!r}: T_world_cam")
        cams[cam] = {"T_world_cam": np.asarray(T, np.float64).tolist()}
        if K_cam is not None and cam in K_cam:
            cams[cam]["K_cam"] = np.asarray(K_cam[cam], np.float64).tolist()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps({"format": "pointact.calibration", "cameras": cams, "info": info or {}},
                                     indent=2))


def load_calibration(path: Any) -> dict[str, dict[str, np.ndarray]]:
    """Read :func:`save_calibration`'s JSON: ``{cam: {"T_world_cam": (4, 4) float64[, "K_cam": (3, 3)]}}``,
    every pose checked to be rigid (metres)."""
    import json
    from pathlib import Path

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"calibration file {p} does not exist; write one with "
                                "`pointact inspect STORE --calib --write-calibration FILE` or save_calibration()")
    d = json.loads(p.read_text())
    if "cameras" not in d or not isinstance(d["cameras"], dict):
        raise ValueError(f"calibration file {p} must hold {{'cameras': {{name: {{'T_world_cam': 4x4}}}}}}")
    out: dict[str, dict[str, np.ndarray]] = {}
    for cam, entry in d["cameras"].items():
        if "T_world_cam" not in entry:
            raise ValueError(f"calibration file {p}: camera {cam!r} has no 'T_world_cam' (4x4, camera -> world, metres)")
        T = np.asarray(entry["T_world_cam"], dtype=np.float64)
        check_rigid_transform(T, f"calibration file {p}: camera {cam!r}: T_world_cam")
        out[cam] = {"T_world_cam": T}
        if "K_cam" in entry:
            out[cam]["K_cam"] = np.asarray(entry["K_cam"], dtype=np.float64)
    return out
