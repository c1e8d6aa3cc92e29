"""Data configuration (torch-free dataclasses, JSON round trip, validated in ``__post_init__``)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pointact.config_io import JsonConfig, as_config
from pointact.data.transforms import ImageJitter, StateActionLayout
from pointact.geometry.pointcloud import PointCloudConfig

__all__ = ["AugmentConfig", "DataConfig"]


@dataclass(frozen=True)
class AugmentConfig(JsonConfig):
    """Training-only augmentation of points, state and actions (none of it runs at inference).

    Attributes:
        enabled: master switch.
        max_yaw_rad: random rotation about world z in ``[-max, max]`` (0 disables).
        yaw_centre: rotation centre (metres, world); ``None`` = the workspace-box centre of the
            point-cloud config (origin without a box).
        translation_m: per-axis max of a uniform random scene shift (metres).
        point_jitter_m: std of per-point xyz noise (metres; clipped at 2.5 sigma).
        color_brightness / color_contrast / color_shift: point-colour jitter amplitudes.
        image_brightness / image_contrast / image_saturation / image_crop_scale: the VLM
            views' augmentation (:class:`~pointact.data.transforms.ImageJitter`: one draw per
            sample shared by all its views; amplitudes 0 and crop scale 1 = off). Training with a
            VLM feature cache refuses it (augmented views never hit the cache).
    """

    enabled: bool = True
    max_yaw_rad: float = float(np.deg2rad(15.0))
    yaw_centre: tuple[float, float, float] | None = None
    translation_m: tuple[float, float, float] = (0.02, 0.02, 0.0)
    point_jitter_m: float = 0.002
    color_brightness: float = 0.2
    color_contrast: float = 0.2
    color_shift: float = 0.05
    image_brightness: float = 0.0
    image_contrast: float = 0.0
    image_saturation: float = 0.0
    image_crop_scale: float = 1.0

    def __post_init__(self) -> None:
        if not 0 <= self.max_yaw_rad <= np.pi:
            raise ValueError(f"augment.max_yaw_rad must be in [0, pi] radians, got {self.max_yaw_rad}")
        if self.yaw_centre is not None:
            if len(self.yaw_centre) != 3:
                raise ValueError(f"augment.yaw_centre must be 3 floats (metres) or None, got {self.yaw_centre}")
            object.__setattr__(self, "yaw_centre", tuple(float(v) for v in self.yaw_centre))
        if len(self.translation_m) != 3 or any(v < 0 for v in self.translation_m):
            raise ValueError(f"augment.translation_m must be 3 non-negative floats, got {self.translation_m}")
        object.__setattr__(self, "translation_m", tuple(float(v) for v in self.translation_m))
        for name in ("point_jitter_m", "color_brightness", "color_contrast", "color_shift", "image_brightness",
                     "image_contrast"):
            if getattr(self, name) < 0:
                raise ValueError(f"augment.{name} must be >= 0, got {getattr(self, name)}")
        try:
            self.image_transform()
        except ValueError as err:
            raise ValueError(f"augment.image_*: {err}") from err

    @property
    def augments_images(self) -> bool:
        """Whether training changes the VLM views (a VLM feature cache cannot serve such a run)."""
        return self.enabled and not self.image_transform().is_off

    def image_transform(self) -> ImageJitter:
        """The VLM-view augmentation these settings describe (a no-op when off)."""
        return ImageJitter(self.image_brightness, self.image_contrast, self.image_saturation, self.image_crop_scale)


@dataclass(frozen=True)
class DataConfig(JsonConfig):
    """Where the data is and how samples are made.

    Attributes:
        root: path of the episode store (``pointact.data.store``).
        chunk_size: H, actions per sample (``a_t .. a_{t+H-1}``); keyframe datasets use 1.
            ``None`` (default) = the policy's ``chunk_size``.
        point_cloud: the cloud recipe; ``None`` (default) = the policy's ``point_cloud``.
        use_points: build ``coord`` / ``feat``; ``None`` (default) = whether the policy reads points.
        vlm_cameras: cameras whose RGB goes to the VLM, in order; ``()`` = all store cameras.
        image_size: data-side resize of the VLM views (pixels, bilinear); ``None`` (default) = the
            policy VLM's ``image_size`` (the recorded size without a VLM).

        The three policy facts (``chunk_size``, ``point_cloud``, ``use_points``) have one source,
        the policy configuration: :meth:`resolve` fills them in and refuses an explicit value that
        disagrees with the policy (the error names both). ``image_size`` and ``vlm_cameras`` are
        written into the checkpoint's processor (``pointact.policy.processor``).
        layout: geometric meaning of state / action columns, for rotation augmentation.
        augment: training augmentation.
        keyframes_from: name of a per-frame bool extra (``frames/extra/<name>``) marking
            keyframes; set it to get a :class:`~pointact.data.datasets.KeyframeDataset`.
        keyframe_target: what a keyframe sample's target is, read at the next keyframe:
            ``"action"``, ``"state"`` or ``"extra/<key>"`` (Meta-World stores:
            ``"extra/keyframe_pose"``, the ``[xyz, euler, open]`` pose of the classification head).
        keyframe_samples: which frames are observations: ``"keyframes"`` (frame 0 and every keyframe
            but the last, PerAct) or ``"all"`` (every frame before the last keyframe).
        episodes: restrict to these episode indices (``None`` = all).
        task_repeat: oversampling, ``{task: k}``: every episode of ``task`` appears ``k`` times per
            epoch (``k >= 1``; unnamed tasks once). Tasks that need finer behaviour than the rest of
            a multi-task mix (e.g. locating a small object) get more of the same training budget.
        seed: base seed of the per-sample augmentation randomness (``None`` = OS entropy).
        frame_cache_mb: per DataLoader worker, cache up to this many MB of what the sample chain's
            deterministic part makes of each frame (the store read, the voxelized cloud, the VLM
            views; not with sensor noise or random voxel points); 0 = off. Samples are unchanged.
    """

    root: str = ""
    chunk_size: int | None = None
    point_cloud: PointCloudConfig | None = None
    use_points: bool | None = None
    vlm_cameras: tuple[str, ...] = ()
    image_size: int | None = None
    layout: StateActionLayout = field(default_factory=StateActionLayout)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    keyframes_from: str | None = None
    keyframe_target: str = "action"
    keyframe_samples: str = "keyframes"
    episodes: tuple[int, ...] | None = None
    task_repeat: dict[str, int] | None = None
    seed: int | None = None
    frame_cache_mb: float = 1024.0

    def __post_init__(self) -> None:
        if not self.frame_cache_mb >= 0:
            raise ValueError(f"data.frame_cache_mb must be >= 0 (0 = no cache), got {self.frame_cache_mb}")
        if self.chunk_size is not None and (int(self.chunk_size) != self.chunk_size or self.chunk_size < 1):
            raise ValueError(f"data.chunk_size must be a positive integer or None (the policy's), got {self.chunk_size}")
        if self.keyframes_from is not None and self.chunk_size not in (None, 1):
            raise ValueError(
                f"keyframe datasets predict one target (H = 1); set data.chunk_size=1, got {self.chunk_size}"
            )
        if self.keyframe_samples not in ("keyframes", "all"):
            raise ValueError(f"data.keyframe_samples must be 'keyframes' or 'all', got {self.keyframe_samples!r}")
        if self.image_size is not None and self.image_size <= 0:
            raise ValueError(f"data.image_size must be > 0 pixels or None, got {self.image_size}")
        if isinstance(self.vlm_cameras, str):
            raise ValueError(f"data.vlm_cameras must be a tuple of names, got the string {self.vlm_cameras!r}")
        object.__setattr__(self, "vlm_cameras", tuple(self.vlm_cameras))
        if self.episodes is not None:
            object.__setattr__(self, "episodes", tuple(int(e) for e in self.episodes))
        if self.task_repeat is not None:
            if not isinstance(self.task_repeat, dict):
                raise ValueError(f"data.task_repeat must be a {{task: times}} mapping, got {self.task_repeat!r}")
            bad = {t: k for t, k in self.task_repeat.items() if int(k) != k or k < 1}
            if bad:
                raise ValueError(f"data.task_repeat counts must be integers >= 1, got {bad}")
            object.__setattr__(self, "task_repeat", {str(t): int(k) for t, k in self.task_repeat.items()})
        for name, typ in (("point_cloud", PointCloudConfig), ("layout", StateActionLayout),
                          ("augment", AugmentConfig)):
            val = getattr(self, name)
            if val is None and name == "point_cloud":
                continue
            if isinstance(val, dict):
                val = as_config(typ, val, f"data.{name}")
                object.__setattr__(self, name, val)
            if not isinstance(val, typ):
                raise ValueError(f"data.{name} must be a {typ.__name__}, got {type(val).__name__}")

    def resolve(self, policy_config: Any) -> DataConfig:
        """This config with ``chunk_size``, ``point_cloud``, ``use_points`` and ``image_size`` taken
        from ``policy_config`` (a ``pointact.policy`` ``PolicyConfig``).

        An explicit value that disagrees with the policy raises ``ValueError`` naming both values.
        """
        vlm = getattr(policy_config, "vlm", None)
        want = {
            "chunk_size": policy_config.chunk_size,
            "point_cloud": policy_config.point_cloud,
            "use_points": bool(policy_config.uses_points),
        }
        updates: dict[str, Any] = {}
        for key, value in want.items():
            have = getattr(self, key)
            if have is None:
                updates[key] = value
            elif key == "point_cloud" and not want["use_points"]:
                continue
            elif have != value:
                raise ValueError(
                    f"data.{key} ({have!r}) differs from policy.{key} ({value!r}); the policy configuration is the "
                    f"one source of it: drop data.{key} (or set --data.{key}=null) and set --policy.{key}=..."
                )
        if self.image_size is None and vlm is not None:
            updates["image_size"] = int(vlm.image_size)
        chunk = updates.get("chunk_size", self.chunk_size)
        if self.keyframes_from is not None and chunk != 1:
            raise ValueError(f"keyframe datasets predict one target (H = 1); set policy.chunk_size=1, got {chunk}")
        return dataclasses.replace(self, **updates) if updates else self

    def yaw_centre(self) -> tuple[float, float, float]:
        """The augmentation rotation centre: explicit, else the workspace centre, else the origin."""
        if self.augment.yaw_centre is not None:
            return self.augment.yaw_centre
        pc = self.point_cloud
        return (pc.workspace_center if pc is not None else None) or (0.0, 0.0, 0.0)
