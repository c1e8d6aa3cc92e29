"""Removal of the table: one plane fitted per camera, the points on and below it dropped.

A fixed crop floor (``workspace_min[2]`` a centimetre above the table) only removes the table
where every camera puts it at its true height. A real camera's pose is known to a centimetre and
a degree at best (and the sensor model adds such errors as a training augmentation, see
:mod:`pointact.geometry.sensor`), so each camera's table lands on its own shifted, tilted plane
in the world frame: a fixed floor keeps swaths of table (which drown a small object) on one side
of the scene and cuts into the objects on the other. :class:`TablePlaneConfig` instead fits, for
every camera separately (their pose errors differ), the plane its own points of the table lie on
and drops the points within ``margin_m`` above that plane and everything below it. The cloud
recipe applies it after the robot mask and before the workspace crop
(``PointCloudConfig.table_plane``; off by default), so the crop floor can sit below the table.

The fit is a RANSAC over all hypotheses at once: plane triplets drawn by a fixed-seed generator
(the same observation always gives the same planes, so inference is deterministic and per-frame
caches stay valid), scored together by one matrix product over a fixed subsample of the
candidate points (those within ``search_band_m`` of the nominal table height), the best refined
by least squares on its inliers among them. A camera that sees too little table falls back to
the nominal plane.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pointact.config_io import JsonConfig

__all__ = ["TablePlaneConfig", "fit_table_planes", "table_plane_mask"]


@dataclass(frozen=True)
class TablePlaneConfig(JsonConfig):
    """Per-camera table-plane removal (see the module docstring). Planes are ``n . p + d = 0``
    with ``n`` a unit normal pointing up (``n . normal_hint > 0``), world frame, metres.

    Attributes:
        normal_hint: the expected up direction of the table (world frame; normalised here).
        height_m: nominal table height along ``normal_hint`` (metres): the nominal plane is
            ``normal_hint . p = height_m``.
        search_band_m: only points whose height along ``normal_hint`` is within this distance of
            ``height_m`` are candidates for the fit (it must cover the largest shift of a
            camera's table: translation error plus the rotation error times the range).
        max_tilt_rad: hypotheses whose normal is further than this from ``normal_hint`` are
            rejected (walls, object sides).
        margin_m: points closer than this above their camera's plane, and all points below it,
            are dropped.
        iterations: number of RANSAC hypotheses (plane triplets), all scored at once.
        fit_points: at most this many candidate points per camera (a fixed subsample) score the
            hypotheses.
        inlier_m: a point within this distance of a plane is one of its inliers (about twice the
            depth noise).
        min_inliers: if the best hypothesis has fewer inliers among the scored subsample (or the
            camera has fewer candidates than this), that camera falls back to the nominal plane
            (``normal_hint``, ``height_m``): a camera that sees no table is cut at the nominal
            height plus ``margin_m``, like a fixed crop floor.
        seed: seed of the generator that draws the subsample and the triplets.
    """

    normal_hint: tuple[float, float, float] = (0.0, 0.0, 1.0)
    height_m: float = 0.0
    search_band_m: float = 0.04
    max_tilt_rad: float = 0.2
    margin_m: float = 0.01
    iterations: int = 64
    fit_points: int = 1024
    inlier_m: float = 0.005
    min_inliers: int = 100
    seed: int = 0

    def __post_init__(self) -> None:
        hint = tuple(float(v) for v in self.normal_hint)
        if len(hint) != 3 or not np.all(np.isfinite(hint)) or np.linalg.norm(hint) < 1e-9:
            raise ValueError(f"table_plane.normal_hint must be a finite non-zero 3-vector (world up), got {self.normal_hint}")
        object.__setattr__(self, "normal_hint", tuple(float(v) for v in np.asarray(hint) / np.linalg.norm(hint)))
        if not np.isfinite(self.height_m):
            raise ValueError(f"table_plane.height_m must be a finite height in metres, got {self.height_m}")
        object.__setattr__(self, "height_m", float(self.height_m))
        for name in ("search_band_m", "margin_m", "inlier_m"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and np.isfinite(v) and v > 0):
                raise ValueError(f"table_plane.{name} must be a finite distance > 0 metres, got {v!r}")
            object.__setattr__(self, name, float(v))
        if self.inlier_m > self.search_band_m:
            raise ValueError(f"table_plane.inlier_m ({self.inlier_m}) must not exceed search_band_m "
                             f"({self.search_band_m}): the inliers are found among the candidates of the band")
        if not (isinstance(self.max_tilt_rad, int | float) and 0 < self.max_tilt_rad < np.pi / 2):
            raise ValueError(f"table_plane.max_tilt_rad must be in (0, pi/2) radians, got {self.max_tilt_rad!r}; "
                             "convert degrees with np.deg2rad")
        object.__setattr__(self, "max_tilt_rad", float(self.max_tilt_rad))
        for name, lo in (("iterations", 1), ("fit_points", 3), ("min_inliers", 3), ("seed", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < lo:
                raise ValueError(f"table_plane.{name} must be an integer >= {lo}, got {v!r}")
            object.__setattr__(self, name, int(v))
        if self.min_inliers > self.fit_points:
            raise ValueError(f"table_plane.min_inliers ({self.min_inliers}) counts inliers among the fit_points "
                             f"({self.fit_points}) scored points: it must not exceed fit_points")

    @classmethod
    def metaworld(cls) -> TablePlaneConfig:
        """Meta-World's table (the world plane z = 0) seen by cameras about a metre away with up to
        1 cm / 1 degree pose error: a table shifted by up to ~3 cm, hence a 4 cm search band.
        Use it with the crop floor :data:`pointact.envs.metaworld.env.WORKSPACE_MIN_TABLE_FIT_M`
        below the table."""
        return cls(normal_hint=(0.0, 0.0, 1.0), height_m=0.0, search_band_m=0.04, max_tilt_rad=0.2,
                   margin_m=0.01, iterations=64, fit_points=1024, inlier_m=0.005, min_inliers=100)

    @property
    def nominal_plane(self) -> np.ndarray:
        """The fallback plane ``(4,)`` float64 ``[n, d]``: ``normal_hint . p - height_m = 0``."""
        return np.array([*self.normal_hint, -self.height_m])


def _check_inputs(xyz: np.ndarray, camera_index: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"table-plane removal needs xyz of shape (M, 3), got {xyz.shape}")
    if camera_index is None:
        return xyz, np.zeros(len(xyz), dtype=np.int64)
    cam = np.asarray(camera_index)
    if cam.shape != (len(xyz),) or not np.issubdtype(cam.dtype, np.integer) or (len(cam) and cam.min() < 0):
        raise ValueError(f"camera_index must be ({len(xyz)},) integers >= 0 (one per point), got {cam.shape} "
                         f"{cam.dtype}")
    return xyz, cam.astype(np.int64)


def _fit_one(xyz: np.ndarray, cfg: TablePlaneConfig, rng: np.random.Generator) -> tuple[np.ndarray, bool]:
    """RANSAC plane ``(4,)`` of one camera's points ``xyz (M, 3)`` (world, metres) and whether it
    was fitted (``False``: too little table, the nominal plane)."""
    hint = np.asarray(cfg.normal_hint)
    cand = xyz[np.abs(xyz @ hint - cfg.height_m) <= cfg.search_band_m]  # (Mc, 3) candidates
    if len(cand) < cfg.min_inliers:
        return cfg.nominal_plane, False
    fit = cand[rng.choice(len(cand), cfg.fit_points, replace=False)] if len(cand) > cfg.fit_points else cand
    # all hypotheses at once: triplets (I, 3) of rows of fit -> normals (I, 3), offsets (I,)
    tri = fit[rng.integers(0, len(fit), size=(cfg.iterations, 3))]  # (I, 3, 3)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # (I, 3)
    length = np.linalg.norm(normal, axis=1)
    ok = length > 1e-12  # collinear / repeated triplets have no plane
    normal = normal / np.where(ok, length, 1.0)[:, None]
    normal *= np.where(normal @ hint < 0, -1.0, 1.0)[:, None]  # point up
    ok &= normal @ hint >= np.cos(cfg.max_tilt_rad)
    if not ok.any():
        return cfg.nominal_plane, False
    offset = -np.einsum("ij,ij->i", normal, tri[:, 0])  # (I,)
    dist = np.abs(fit @ normal.T + offset)  # (F, I) point-to-plane distances
    score = np.where(ok, (dist <= cfg.inlier_m).sum(axis=0), -1)
    best = int(np.argmax(score))
    if score[best] < cfg.min_inliers:
        return cfg.nominal_plane, False
    # least-squares refinement on the best hypothesis's inliers among the scored points (up to
    # fit_points of them: enough to pin the plane far below the depth noise)
    inl = fit[dist[:, best] <= cfg.inlier_m]  # (K, 3)
    centre = inl.mean(axis=0)
    d = inl - centre
    n = np.linalg.eigh(d.T @ d)[1][:, 0]  # (3,) direction of least spread (smallest eigenvalue)
    n = n if n @ hint >= 0 else -n
    if n @ hint < np.cos(cfg.max_tilt_rad):  # the refinement tilted away: keep the hypothesis
        n, centre = normal[best], tri[best, 0]
    return np.array([*n, -n @ centre]), True


def fit_table_planes(xyz: np.ndarray, camera_index: np.ndarray | None, cfg: TablePlaneConfig,
                     n_cameras: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The table plane of each camera: ``planes (C, 4)`` float64 rows ``[n, d]`` (``n . p + d = 0``,
    unit ``n`` pointing up, world frame, metres) and ``fitted (C,)`` bool (``False``: the
    camera saw too little table and has the nominal plane, see :class:`TablePlaneConfig`).

    ``xyz (M, 3)``: the cloud in the world frame; ``camera_index (M,)`` int: the camera of each
    point (``None``: one camera). ``C`` is ``n_cameras`` (default ``max(camera_index) + 1``).
    Deterministic: the generator is seeded with ``cfg.seed`` for every camera.
    """
    xyz, cam = _check_inputs(xyz, camera_index)
    n_cam = int(cam.max()) + 1 if n_cameras is None and len(cam) else int(n_cameras or 1)
    if len(cam) and cam.max() >= n_cam:
        raise ValueError(f"camera_index holds camera {int(cam.max())} but n_cameras is {n_cam}")
    planes, fitted = np.empty((n_cam, 4)), np.zeros(n_cam, dtype=bool)
    if np.any(cam[1:] < cam[:-1]):  # group the points by camera (the cloud recipe's already are)
        order = np.argsort(cam, kind="stable")
        xyz, cam = xyz[order], cam[order]
    bounds = np.searchsorted(cam, np.arange(n_cam + 1))
    for c in range(n_cam):  # a few cameras; everything inside is vectorised
        planes[c], fitted[c] = _fit_one(xyz[bounds[c]:bounds[c + 1]], cfg, np.random.default_rng(cfg.seed))
    return planes, fitted


def table_plane_mask(xyz: np.ndarray, camera_index: np.ndarray | None, cfg: TablePlaneConfig) -> np.ndarray:
    """``keep (M,)`` bool: True for the points of ``xyz (M, 3)`` (world, metres) more than
    ``cfg.margin_m`` above the table plane of their camera (``camera_index (M,)`` int, ``None``:
    one camera), fitted by :func:`fit_table_planes`."""
    xyz, cam = _check_inputs(xyz, camera_index)
    if len(xyz) == 0:
        return np.zeros(0, dtype=bool)
    planes, _ = fit_table_planes(xyz, cam, cfg)
    p = planes[cam]  # (M, 4) each point's plane
    height = np.einsum("ij,ij->i", xyz, p[:, :3]) + p[:, 3]  # signed distance above the plane
    return height > cfg.margin_m
