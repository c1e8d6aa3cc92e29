"""A processor as transforms: the per-sample chain that turns one raw observation into one sample.

:func:`processor_transforms` is the chain (cloud -> [augmentation] -> VLM views -> drop camera
parameters) that the training dataset runs (augmentation on) and inference runs (augmentation
off, no rng: deterministic). :class:`Preprocessor` applies it to raw observations and collates
them into the policy batch (``docs/architecture.md``); it is the only code that does, so the
training dataset (augmentation off), ``pointact eval`` and ``pointact serve`` feed a policy the
very same tensors.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from pointact.data.config import AugmentConfig
from pointact.data.transforms import (
    ColorJitter,
    Compose,
    DropKeys,
    PointJitter,
    RandomTranslation,
    RandomYawRotation,
    SampleCloud,
    SelectImages,
    SensorNoise,
    StateActionLayout,
    StoredDepth,
    Transform,
    VoxelizeCloud,
)
from pointact.policy.processor import ProcessorConfig

__all__ = ["Preprocessor", "processor_transforms"]


def processor_transforms(processor: ProcessorConfig, augment: AugmentConfig | None = None,
                         layout: StateActionLayout | None = None,
                         yaw_centre: tuple[float, float, float] | None = None) -> Compose:
    """The per-sample chain of ``processor``: (training) sensor noise -> voxelized cloud -> VLM views
    -> drop camera keys -> cloud sampling -> (``augment``).

    ``augment`` (training only; ``None`` or disabled = inference) acts after the cloud is made, on
    points, state and actions through ``layout`` (default: the processor's), about ``yaw_centre``
    (default: the workspace centre). Everything before the cloud sampling draws nothing from the
    rng (unless sensor noise or a random voxel point is on), so a training dataset caches it per
    frame (:meth:`Compose.split_deterministic`); the VLM views and the dropped keys touch none of
    what the sampling and the augmentations read, so their place in the chain changes no sample.
    """
    chain: list[Transform] = []
    pc = processor.cloud_config() if processor.use_points else None
    slices = pc.feature_slices() if pc is not None else {}
    if pc is not None:
        if processor.depth_unit is not None:
            chain.append(StoredDepth(processor.depth_unit))
        if augment is not None and pc.sensor_noise is not None and not pc.sensor_noise.is_off:
            chain.append(SensorNoise(pc.sensor_noise))  # training only, whether or not augment.enabled
        chain.append(VoxelizeCloud(pc))
    chain.append(SelectImages(processor.image_cameras, processor.image_size))
    chain.append(DropKeys(("K_cam", "T_world_cam", "depths", "points")))
    if pc is not None:
        chain.append(SampleCloud(pc))
    if augment is not None and augment.enabled:
        if layout is None:
            layout = StateActionLayout.from_dict(processor.layout) if processor.layout else StateActionLayout()
        centre = augment.yaw_centre or yaw_centre or ((pc.workspace_center if pc is not None else None)
                                                       or (0.0, 0.0, 0.0))
        if pc is not None or layout.state or layout.action:
            chain.append(RandomYawRotation(layout, centre, augment.max_yaw_rad, slices))
            chain.append(RandomTranslation(layout, augment.translation_m, slices))
        if pc is not None:
            chain.append(PointJitter(augment.point_jitter_m, 2.5 * augment.point_jitter_m, slices))
            if "rgb" in slices:
                chain.append(ColorJitter(augment.color_brightness, augment.color_contrast, augment.color_shift, slices))
    if augment is not None and augment.augments_images:  # training only: inference has no augment
        chain.append(augment.image_transform())
    return Compose(tuple(chain))


class Preprocessor:
    """Raw observations -> the collated policy batch of ``docs/architecture.md``, per ``processor``.

    ``batch(observations)`` = :func:`processor_transforms` without augmentation and without rng
    (deterministic) on every observation, then ``collate_samples``: exactly what the training
    dataset yields with augmentation off.
    """

    def __init__(self, processor: ProcessorConfig) -> None:
        self.processor = processor
        self.transforms = processor_transforms(processor)

    def check_observation(self, obs: dict) -> None:
        """Raise ``ValueError`` naming the camera and the checkpoint's cameras when ``obs`` lacks one."""
        p = self.processor
        need = [("images", c) for c in p.rgb_cameras]
        if p.use_points and obs.get("points") is None:
            need += [(key, c) for key in ("depths", "K_cam", "T_world_cam") for c in p.depth_cameras]
        for key, cam in need:
            if cam not in (obs.get(key) or {}):
                raise ValueError(
                    f"the observation has no obs[{key!r}][{cam!r}]; this checkpoint reads the cameras "
                    f"{list(p.cameras)} (VLM views {list(p.image_cameras)}, point cloud {list(p.depth_cameras)}): "
                    f"render them (it has {sorted(obs.get(key) or {})})"
                )

    def sample(self, obs: dict) -> dict:
        """One raw observation -> one processed sample (``coord``, ``feat``, views list, state, ...)."""
        self.check_observation(obs)
        return self.transforms(dict(obs), None)

    def batch(self, observations: Sequence[dict]) -> dict[str, Any]:
        from pointact.data.datasets import collate_samples

        return collate_samples([self.sample(o) for o in observations])
