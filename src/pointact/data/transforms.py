"""Per-sample transforms (openpi style): frozen dataclasses on ONE unbatched sample dict.

A transform is called as ``t(sample, rng)`` and returns a new dict (inputs are not mutated);
``rng`` is a ``numpy.random.Generator`` (``None`` = deterministic, e.g. at inference, where
augmentations are skipped by ``pointact.data.processor.processor_transforms`` anyway). :class:`Compose` chains them.

Sample keys (see ``docs/architecture.md``): the raw observation (``images``, ``depths``,
``K_cam``, ``T_world_cam``, ``state (S,)``, ``instruction``), and for training ``action (H, A)``
and ``action_is_pad (H,)``. :class:`PointCloud` adds ``coord (N, 3)`` / ``feat (N, C)``;
:class:`SelectImages` turns ``images`` into the VLM's list of views. Augmentations act on
``coord`` / ``feat`` / ``state`` / ``action`` *after* the cloud is made (crop -> voxelize ->
sample -> augment), so the same cloud recipe runs at training and at inference.

Geometry-changing augmentations declare how ``state`` and ``action`` change through a
:class:`StateActionLayout`: absolute positions rotate about the centre and translate, delta
vectors rotate only, absolute rotations are left-multiplied by the yaw, delta rotations
(world-frame increments) are conjugated, grippers and everything else are left alone.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from pointact.config_io import JsonConfig
from pointact.geometry import rotations as rot
from pointact.geometry.pointcloud import PointCloudConfig, make_point_cloud, sample_cloud, voxelized_points
from pointact.geometry.sensor import SensorNoiseConfig, apply_sensor_noise

__all__ = [
    "VOXELIZED_KEY",
    "ColorJitter",
    "Compose",
    "DropKeys",
    "ImageJitter",
    "PointCloud",
    "PointJitter",
    "RandomTranslation",
    "RandomYawRotation",
    "SampleCloud",
    "Segment",
    "SelectImages",
    "SensorNoise",
    "StateActionLayout",
    "StoredDepth",
    "Transform",
    "VoxelizeCloud",
    "apply_rigid_to_sample",
]

SegmentKind = Literal["position", "delta", "rotation", "delta_rotation", "gripper", "other"]
RotFormat = Literal["euler", "quat", "rot6d", "axis_angle"]
_ROT_WIDTH = {"euler": 3, "quat": 4, "rot6d": 6, "axis_angle": 3}


@dataclass(frozen=True)
class Segment(JsonConfig):
    """One slice ``[start, stop)`` of a state or action vector and what it means geometrically.

    ``kind``: ``"position"`` absolute xyz in the world/base frame (metres); ``"delta"`` a world-
    frame displacement vector; ``"rotation"`` an absolute orientation ``R_world_x``;
    ``"delta_rotation"`` a world-frame rotation increment (``R_next = dR @ R``); ``"gripper"`` /
    ``"other"``: unchanged by rigid augmentation. ``rot_format`` (rotations only): ``euler``
    (extrinsic xyz, rad), ``quat`` (xyzw), ``rot6d``, ``axis_angle`` — see
    :mod:`pointact.geometry.rotations`. Deltas/positions may be in scaled units (e.g. 1 = 1 cm):
    ``scale_m`` converts a translation in metres into the segment's units (position only).
    """

    kind: SegmentKind
    start: int
    stop: int
    rot_format: RotFormat = "euler"
    scale_m: float = 1.0

    def __post_init__(self) -> None:
        kinds = ("position", "delta", "rotation", "delta_rotation", "gripper", "other")
        if self.kind not in kinds:
            raise ValueError(f"segment kind must be one of {kinds}, got {self.kind!r}")
        if not 0 <= self.start < self.stop:
            raise ValueError(f"segment needs 0 <= start < stop, got [{self.start}, {self.stop})")
        width = self.stop - self.start
        if self.kind in ("position", "delta") and width != 3:
            raise ValueError(f"a {self.kind} segment must span 3 values (xyz), got [{self.start}, {self.stop})")
        if self.kind in ("rotation", "delta_rotation"):
            if self.rot_format not in _ROT_WIDTH:
                raise ValueError(f"rot_format must be one of {sorted(_ROT_WIDTH)}, got {self.rot_format!r}")
            if width != _ROT_WIDTH[self.rot_format]:
                raise ValueError(
                    f"a {self.rot_format} rotation spans {_ROT_WIDTH[self.rot_format]} values, "
                    f"got [{self.start}, {self.stop})"
                )


def _segments(segs: Sequence[Segment | dict | tuple]) -> tuple[Segment, ...]:
    out = []
    for s in segs:
        if isinstance(s, Segment):
            out.append(s)
        elif isinstance(s, dict):
            out.append(Segment(**s))
        else:
            out.append(Segment(*s))
    spans = sorted((s.start, s.stop) for s in out)
    for (a0, b0), (a1, _) in itertools.pairwise(spans):
        if a1 < b0:
            raise ValueError(f"layout segments overlap: [{a0}, {b0}) and [{a1}, ...); give disjoint slices")
    return tuple(out)


@dataclass(frozen=True)
class StateActionLayout(JsonConfig):
    """Geometric meaning of the ``state (S,)`` and ``action (H, A)`` columns (see :class:`Segment`).

    Columns not covered by any segment are left unchanged by augmentations.
    Example (Meta-World: hand xyz + gripper; action xyz delta in cm + gripper)::

        StateActionLayout(state=(Segment("position", 0, 3),), action=(Segment("delta", 0, 3),))
    """

    state: tuple[Segment, ...] = ()
    action: tuple[Segment, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "state", _segments(self.state))
        object.__setattr__(self, "action", _segments(self.action))


def _to_matrix(x: np.ndarray, fmt: str) -> np.ndarray:
    return {
        "euler": rot.euler_to_matrix,
        "quat": rot.quat_to_matrix,
        "rot6d": rot.rot6d_to_matrix,
        "axis_angle": rot.axis_angle_to_matrix,
    }[fmt](x)


def _from_matrix(R: np.ndarray, fmt: str) -> np.ndarray:
    return {
        "euler": rot.matrix_to_euler,
        "quat": rot.matrix_to_quat,
        "rot6d": rot.matrix_to_rot6d,
        "axis_angle": rot.matrix_to_axis_angle,
    }[fmt](R)


def _apply_segments(x: np.ndarray, segs: tuple[Segment, ...], R: np.ndarray, centre: np.ndarray,
                    t_m: np.ndarray) -> np.ndarray:
    """Rigid map ``p -> R (p - c) + c + t`` applied to the columns of ``x (..., D)`` per ``segs``."""
    x = np.array(x, dtype=np.float64, copy=True)
    if x.shape[-1] < max((s.stop for s in segs), default=0):
        raise ValueError(f"layout needs {max(s.stop for s in segs)} columns but the array has shape {x.shape}")
    pure_translation = bool(np.array_equal(R, np.eye(3)))
    for s in segs:
        v = x[..., s.start : s.stop]
        if pure_translation and s.kind in ("rotation", "delta_rotation"):
            continue  # keep the exact values (no matrix round trip, no Euler re-wrapping)
        if s.kind == "position":
            c = centre * s.scale_m
            x[..., s.start : s.stop] = (v - c) @ R.T + c + t_m * s.scale_m
        elif s.kind == "delta":
            x[..., s.start : s.stop] = v @ R.T
        elif s.kind == "rotation":
            x[..., s.start : s.stop] = _from_matrix(R @ _to_matrix(v, s.rot_format), s.rot_format)
        elif s.kind == "delta_rotation":
            x[..., s.start : s.stop] = _from_matrix(R @ _to_matrix(v, s.rot_format) @ R.T, s.rot_format)
    return x


def apply_rigid_to_sample(
    sample: dict, R: np.ndarray, centre, t_m, layout: StateActionLayout, feature_slices: dict[str, slice]
) -> dict:
    """Apply ``p -> R (p - centre) + centre + t_m`` consistently to points, state and actions.

    ``R (3, 3)`` must be a rotation; ``coord`` and the ``xyz`` feature columns move like points,
    ``normal`` and ``ee`` (offset from the end-effector) feature columns rotate, ``state``/``action``
    follow ``layout``.
    """
    out = dict(sample)
    centre = np.asarray(centre, dtype=np.float64)
    t_m = np.asarray(t_m, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64)
    if "coord" in out:
        coord = np.asarray(out["coord"], dtype=np.float64)
        out["coord"] = ((coord - centre) @ R.T + centre + t_m).astype(np.float32)
    if "feat" in out:
        feat = np.array(out["feat"], dtype=np.float32, copy=True)
        if "xyz" in feature_slices:
            sl = feature_slices["xyz"]
            feat[:, sl] = (feat[:, sl].astype(np.float64) - centre) @ R.T + centre + t_m
        for group in ("normal", "ee"):  # directions / offsets: rotate, never translate
            if group in feature_slices:
                sl = feature_slices[group]
                feat[:, sl] = feat[:, sl].astype(np.float64) @ R.T
        out["feat"] = feat
    if "state" in out and layout.state:
        out["state"] = _apply_segments(out["state"], layout.state, R, centre, t_m).astype(np.float32)
    if "action" in out and layout.action:
        out["action"] = _apply_segments(out["action"], layout.action, R, centre, t_m).astype(np.float32)
    return out


class Transform:
    """Base class: ``__call__(sample, rng) -> sample`` on one unbatched sample.

    ``uses_rng``: whether the transform may draw from ``rng``. A training dataset caches, per
    frame, what the leading transforms of its chain that draw nothing make
    (:meth:`Compose.split_deterministic`); a transform that is not sure says True.
    """

    uses_rng: bool = True

    def __call__(self, sample: dict, rng: np.random.Generator | None = None) -> dict:  # pragma: no cover
        raise NotImplementedError


@dataclass(frozen=True)
class Compose(Transform):
    """Apply ``transforms`` in order, passing the same ``rng``."""

    transforms: tuple[Transform, ...] = ()

    def __call__(self, sample: dict, rng: np.random.Generator | None = None) -> dict:
        for t in self.transforms:
            sample = t(sample, rng)
        return sample

    @property
    def uses_rng(self) -> bool:  # type: ignore[override]
        return any(t.uses_rng for t in self.transforms)

    def split_deterministic(self) -> tuple[Compose, Compose]:
        """``(prefix, rest)``: the leading transforms that draw nothing from ``rng`` and the others;
        ``rest(prefix(sample), rng)`` is ``self(sample, rng)``, and ``prefix`` is a function of the
        frame alone (cacheable)."""
        k = 0
        while k < len(self.transforms) and not self.transforms[k].uses_rng:
            k += 1
        return Compose(self.transforms[:k]), Compose(self.transforms[k:])


@dataclass(frozen=True)
class PointCloud(Transform):
    """Raw observation -> ``coord (N, 3)`` / ``feat (N, C)`` via :func:`make_point_cloud`.

    ``drop_depths``: remove ``depths`` / ``points`` afterwards (they are not batched).
    """

    config: PointCloudConfig = field(default_factory=PointCloudConfig)
    drop_depths: bool = True

    def __call__(self, sample: dict, rng: np.random.Generator | None = None) -> dict:
        coord, feat = make_point_cloud(sample, self.config, rng=rng)
        out = dict(sample, coord=coord, feat=feat)
        if self.drop_depths:
            for k in ("depths", "points"):
                out.pop(k, None)
        return out


#: The sample key that carries a :func:`pointact.geometry.pointcloud.voxelized_points` cloud from
#: :class:`VoxelizeCloud` to :class:`SampleCloud`.
VOXELIZED_KEY = "_voxelized_points"


@dataclass(frozen=True)
class VoxelizeCloud(Transform):
    """The deterministic half of :class:`PointCloud`: views -> world -> crop -> voxelize
    (:func:`voxelized_points`), kept in ``sample[VOXELIZED_KEY]`` for :class:`SampleCloud`;
    ``depths`` / ``points`` are dropped."""

    config: PointCloudConfig = field(default_factory=PointCloudConfig)

    @property
    def uses_rng(self) -> bool:  # type: ignore[override]
        return bool(self.config.random_voxel_point)

    def __call__(self, sample: dict, rng: np.random.Generator | None = None) -> dict:
        out = dict(sample)
        out[VOXELIZED_KEY] = voxelized_points(sample, self.config, rng=rng)
        for k in ("depths", "points"):
            out.pop(k, None)
        return out


@dataclass(frozen=True)
class SampleCloud(Transform):
    """The random half of :class:`PointCloud`: at most ``max_points`` of ``sample[VOXELIZED_KEY]``
    -> ``coord (N, 3)`` / ``feat (N, C)`` (:func:`sample_cloud`)."""

    config: PointCloudConfig = field(default_factory=PointCloudConfig)

    def __call__(self, sample: dict, rng: np.random.Generator | None = None) -> dict:
        out = dict(sample)
        coord, feat = sample_cloud(out.pop(VOXELIZED_KEY), sample, self.config, rng)
        out["coord"], out["feat"] = coord, feat
        return out


@dataclass(frozen=True)
class StoredDepth(Transform):
    """``depths`` as the training store returned them (``pointact.data.store.as_stored_depth``):
    rounded to millimetres for ``unit="mm"``, invalid readings 0. Idempotent on store frames."""

    uses_rng = False
    unit: str = "mm"

    def __call__(self, sample: dict, rng: np.random.Generator | None = None) -> dict:
        from pointact.data.store import as_stored_depth

        depths = sample.get("depths")
        if not depths:
            return sample
        return dict(sample, depths={c: as_stored_depth(d, self.unit) for c, d in depths.items()})


@dataclass(frozen=True)
class SensorNoise(Transform):
    """Depth-sensor augmentation on the raw observation, before :class:`PointCloud` (training only).

    Noisy ``depths`` and ``T_world_cam`` per :func:`pointact.geometry.sensor.apply_sensor_noise`
    (a new pose error per sample). Without ``rng`` or with the config off it is a no-op that
    draws nothing from ``rng``.
    """

    config: SensorNoiseConfig = field(default_factory=SensorNoiseConfig)

    def __call__(self, sample: dict, rng: np.random.Generator | None = None) -> dict:
        return apply_sensor_noise(sample, self.config, rng)


@dataclass(frozen=True)
class RandomYawRotation(Transform):
    """Random rotation about the world z (gravity) axis through ``centre`` (metres, world).

    Yaw uniform in ``[-max_yaw_rad, max_yaw_rad]``; applied to points, state and actions via
    ``layout`` (see :func:`apply_rigid_to_sample`). ``feature_slices`` locates xyz / normal
    columns of ``feat`` (``PointCloudConfig.feature_slices()``). Without ``rng`` it is a no-op.
    """

    layout: StateActionLayout
    centre: tuple[float, float, float] = (0.0, 0.0, 0.0)
    max_yaw_rad: float = np.pi
    feature_slices: dict[str, slice] = field(default_factory=lambda: {"xyz": slice(0, 3)})

    def __post_init__(self) -> None:
        if not 0 <= self.max_yaw_rad <= np.pi:
            raise ValueError(f"max_yaw_rad must be in [0, pi], got {self.max_yaw_rad}")

    def __call__(self, sample: dict, rng: np.random.Generator | None = None) -> dict:
        if rng is None or self.max_yaw_rad == 0:
            return sample
        yaw = rng.uniform(-self.max_yaw_rad, self.max_yaw_rad)
        out = apply_rigid_to_sample(sample, rot.yaw_matrix(np.float64(yaw)), self.centre, np.zeros(3),
                                    self.layout, self.feature_slices)
        out["aug_yaw_rad"] = np.float32(yaw)
        return out


@dataclass(frozen=True)
class RandomTranslation(Transform):
    """Shift the scene by a uniform random vector in ``[-max_m, max_m]`` per axis (metres)."""

    layout: StateActionLayout
    max_m: tuple[float, float, float] = (0.02, 0.02, 0.0)
    feature_slices: dict[str, slice] = field(default_factory=lambda: {"xyz": slice(0, 3)})

    def __call__(self, sample: dict, rng: np.random.Generator | None = None) -> dict:
        if rng is None or not any(self.max_m):
            return sample
        hi = np.asarray(self.max_m, dtype=np.float64)
        t = rng.uniform(-hi, hi)
        return apply_rigid_to_sample(sample, np.eye(3), np.zeros(3), t, self.layout, self.feature_slices)


@dataclass(frozen=True)
class PointJitter(Transform):
    """Independent Gaussian noise (``sigma_m``, clipped at ``clip_m``) on every point's xyz."""

    sigma_m: float = 0.002
    clip_m: float = 0.005
    feature_slices: dict[str, slice] = field(default_factory=lambda: {"xyz": slice(0, 3)})

    def __call__(self, sample: dict, rng: np.random.Generator | None = None) -> dict:
        if rng is None or self.sigma_m == 0 or "coord" not in sample:
            return sample
        coord = np.asarray(sample["coord"], dtype=np.float32)
        noise = np.clip(rng.normal(0, self.sigma_m, coord.shape), -self.clip_m, self.clip_m).astype(np.float32)
        out = dict(sample, coord=coord + noise)
        if "feat" in sample and "xyz" in self.feature_slices:
            feat = np.array(sample["feat"], dtype=np.float32, copy=True)
            feat[:, self.feature_slices["xyz"]] += noise
            out["feat"] = feat
        return out


@dataclass(frozen=True)
class ColorJitter(Transform):
    """Point colours: random brightness (multiplicative), contrast and per-channel shift; clipped to [0, 1]."""

    brightness: float = 0.2
    contrast: float = 0.2
    shift: float = 0.05
    feature_slices: dict[str, slice] = field(default_factory=lambda: {"rgb": slice(3, 6)})

    def __call__(self, sample: dict, rng: np.random.Generator | None = None) -> dict:
        if rng is None or "rgb" not in self.feature_slices or "feat" not in sample:
            return sample
        feat = np.array(sample["feat"], dtype=np.float32, copy=True)
        rgb = feat[:, self.feature_slices["rgb"]]
        b = rng.uniform(1 - self.brightness, 1 + self.brightness)
        c = rng.uniform(1 - self.contrast, 1 + self.contrast)
        s = rng.uniform(-self.shift, self.shift, size=3)
        mean = rgb.mean(axis=0, keepdims=True) if len(rgb) else 0.0
        rgb = ((rgb - mean) * c + mean) * b + s
        feat[:, self.feature_slices["rgb"]] = np.clip(rgb, 0.0, 1.0)
        return dict(sample, feat=feat)


@dataclass(frozen=True)
class ImageJitter(Transform):
    """VLM views only (after :class:`SelectImages`): the image augmentation of the VLM input.

    Per sample, ONE draw from ``rng`` is applied to every view of the sample (so a multi-view
    sample stays consistent, and the sample's draw is a function of its rng alone): a random crop
    keeping ``crop_scale`` of each side at a random offset, resized back to the view's size
    (bilinear), then brightness (multiplicative, ``1 ± brightness``), contrast about the view's
    mean (``1 ± contrast``) and saturation about the per-pixel grey level (``1 ± saturation``),
    clipped to ``[0, 255]``. Without ``rng`` (inference) or with every amplitude 0 it returns the
    sample unchanged and draws nothing.

    Point colours are jittered separately (:class:`ColorJitter`). Cached VLM features
    (``VLMFeatureCache``) are keyed by the views' bytes, so augmented views never hit the cache:
    training refuses the combination (``TrainConfig``).
    """

    brightness: float = 0.1
    contrast: float = 0.1
    saturation: float = 0.0
    crop_scale: float = 1.0

    def __post_init__(self) -> None:
        for name in ("brightness", "contrast", "saturation"):
            if not 0 <= getattr(self, name) < 1:
                raise ValueError(f"image {name} amplitude must be in [0, 1), got {getattr(self, name)}")
        if not 0 < self.crop_scale <= 1:
            raise ValueError(f"image crop_scale (kept fraction of each side) must be in (0, 1], got {self.crop_scale}")

    @property
    def is_off(self) -> bool:
        return not (self.brightness or self.contrast or self.saturation) and self.crop_scale == 1.0

    def draw(self, rng: np.random.Generator) -> dict[str, float]:
        """The sample's augmentation parameters (crop offsets as fractions of the free margin)."""
        return {
            "crop_x": float(rng.uniform(0, 1)), "crop_y": float(rng.uniform(0, 1)),
            "brightness": float(rng.uniform(1 - self.brightness, 1 + self.brightness)),
            "contrast": float(rng.uniform(1 - self.contrast, 1 + self.contrast)),
            "saturation": float(rng.uniform(1 - self.saturation, 1 + self.saturation)),
        }

    def apply(self, view: np.ndarray, p: dict[str, float]) -> np.ndarray:
        """One ``(H, W, 3)`` uint8 view augmented with the draw ``p`` (:meth:`draw`)."""
        h, w = view.shape[:2]
        if self.crop_scale < 1.0:
            from PIL import Image

            ch, cw = max(1, round(h * self.crop_scale)), max(1, round(w * self.crop_scale))
            y0, x0 = round(p["crop_y"] * (h - ch)), round(p["crop_x"] * (w - cw))
            crop = np.ascontiguousarray(view[y0 : y0 + ch, x0 : x0 + cw])
            view = np.asarray(Image.fromarray(crop).resize((w, h), Image.BILINEAR))
        f = view.astype(np.float32)
        f = (f - f.mean()) * p["contrast"] + f.mean()
        f = f * p["brightness"]
        grey = f @ np.array([0.299, 0.587, 0.114], np.float32)
        f = (f - grey[..., None]) * p["saturation"] + grey[..., None]
        return np.clip(f, 0, 255).round().astype(np.uint8)

    def __call__(self, sample: dict, rng: np.random.Generator | None = None) -> dict:
        images = sample.get("images")
        if rng is None or not isinstance(images, list) or self.is_off:
            return sample
        p = self.draw(rng)
        return dict(sample, images=[self.apply(np.asarray(v), p) for v in images])


@dataclass(frozen=True)
class SelectImages(Transform):
    """``images {cam: (H, W, 3)}`` -> ``images [view per camera]`` in ``cameras`` order.

    ``size``: resize each view to ``(size, size)`` (bilinear, PIL) for the VLM; ``None`` keeps it.
    """

    uses_rng = False
    cameras: tuple[str, ...] = ()
    size: int | None = None

    def __call__(self, sample: dict, rng: np.random.Generator | None = None) -> dict:
        images = sample.get("images", {})
        if not isinstance(images, dict):
            return sample
        missing = [c for c in self.cameras if c not in images]
        if missing:
            raise ValueError(f"VLM cameras {missing} are not in the sample's images {sorted(images)}; "
                             "fix data.vlm_cameras")
        views = [np.asarray(images[c]) for c in self.cameras]
        if self.size is not None:
            from PIL import Image

            views = [
                v if v.shape[:2] == (self.size, self.size)
                else np.asarray(Image.fromarray(v).resize((self.size, self.size), Image.BILINEAR))
                for v in views
            ]
        return dict(sample, images=views)


@dataclass(frozen=True)
class DropKeys(Transform):
    """Remove keys not needed downstream (e.g. ``K_cam``, ``T_world_cam`` after the cloud is made)."""

    uses_rng = False
    keys: tuple[str, ...] = ("K_cam", "T_world_cam")

    def __call__(self, sample: dict, rng: np.random.Generator | None = None) -> dict:
        return {k: v for k, v in sample.items() if k not in self.keys}
