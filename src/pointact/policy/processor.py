"""A checkpoint's processor: the full, versioned description of raw observation -> policy batch -> action.

Every checkpoint written by ``pointact train`` carries ``processor.json`` beside ``config.json``
(the role of LeRobot's policy processors and openpi's input/output transforms). It names, in the
order they run on one raw observation (``docs/architecture.md``):

1. ``depth_unit``: depth as the training store kept it (``"mm"``: rounded to millimetres, so a
   live depth image gives the very values training read; ``None``: untouched); then
   ``depth_cameras``: the cameras whose depth is back-projected into the cloud, in merge order,
   and ``point_cloud`` (crop -> voxelize -> sample -> ``feat`` columns of ``point_cloud.features``);
   nothing when ``use_points`` is False;
2. ``image_cameras``: the VLM views, in order, resized to ``image_size`` x ``image_size``
   (bilinear, PIL; ``None`` keeps the recorded size); the frozen VLM then resizes each view
   once more to ``vlm_image_size`` snapped to its patch grid (bicubic, inside the model);
3. ``state`` as is (``state_dim`` values, robot units) and the instruction;
4. inside the policy: ``normalization`` of state / features / actions with the statistics stored
   in ``model.safetensors``; the reply is a chunk ``(chunk_size, action_dim)`` in robot units of
   which ``n_action_steps`` are executed before the next observation.

``camera_hw`` records the image size every camera was recorded at, ``layout`` the geometric
meaning of state / action columns (training augmentation only) and ``source`` where the
description came from. This module is torch-free; :mod:`pointact.data.processor` builds the
transform chain from it, writes it at training and loads it (rebuilding it for checkpoints
written before processors existed).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pointact.config_io import JsonConfig, as_config
from pointact.geometry.pointcloud import FEATURE_LAYOUTS, PointCloudConfig

__all__ = ["PROCESSOR_NAME", "PROCESSOR_VERSION", "ProcessorConfig", "ProcessorMismatchError"]

#: File name of the processor inside a checkpoint directory.
PROCESSOR_NAME = "processor.json"
#: Bumped whenever a field changes meaning; readers refuse newer versions.
PROCESSOR_VERSION = 1


class ProcessorMismatchError(ValueError):
    """A processor disagrees with the policy configuration it is loaded with (names both values)."""


def _names(value: Any, what: str) -> tuple[str, ...]:
    if isinstance(value, str) or not all(isinstance(c, str) and c for c in value):
        raise ValueError(f"processor.{what} must be a tuple of camera names, got {value!r}")
    out = tuple(value)
    if len(set(out)) != len(out):
        raise ValueError(f"processor.{what} names a camera twice: {out}")
    return out


@dataclass(frozen=True)
class ProcessorConfig(JsonConfig):
    """Raw observation -> policy batch -> robot action, for one checkpoint (see the module doc).

    Attributes:
        policy_type: the ``policy_type`` of the checkpoint's ``config.json``.
        image_cameras: VLM views in the order the policy reads them (may be empty).
        image_size: side of the square data-side resize of every VLM view (pixels, bilinear);
            ``None`` keeps the recorded size.
        vlm_image_size: the VLM's own resize (pixels before snapping to its patch grid, bicubic,
            inside the model); ``None`` without a VLM backbone.
        use_points: whether a point cloud is built at all.
        depth_cameras: cameras back-projected into the cloud, in merge order (empty iff not ``use_points``).
        point_cloud: the cloud recipe, equal to the policy config's ``point_cloud``.
        depth_unit: ``"mm"`` / ``"m"``: the training store's depth storage, reproduced on live depth
            before the cloud is made; ``None``: depth is used as received.
        camera_hw: ``{camera: (H, W)}`` recorded image / depth size (pixels); empty when unknown.
        state_dim / action_dim: S and A, robot units.
        chunk_size / n_action_steps: H predicted, executed before replanning.
        normalization: ``{"state" | "action" | "feat": mode}`` (statistics in ``model.safetensors``).
        layout: ``StateActionLayout.to_dict()`` of the training data (augmentation only), or ``None``.
        source: ``"train"`` (written by training) or how it was rebuilt.
        version: :data:`PROCESSOR_VERSION` of the writer.
    """

    policy_type: str
    image_cameras: tuple[str, ...]
    image_size: int | None
    use_points: bool
    depth_cameras: tuple[str, ...]
    point_cloud: PointCloudConfig | None
    state_dim: int
    action_dim: int
    chunk_size: int
    n_action_steps: int
    vlm_image_size: int | None = None
    depth_unit: str | None = None
    camera_hw: dict[str, tuple[int, int]] = field(default_factory=dict)
    normalization: dict[str, str] = field(default_factory=dict)
    layout: dict[str, Any] | None = None
    source: str = "train"
    version: int = PROCESSOR_VERSION

    def __post_init__(self) -> None:
        if not isinstance(self.version, int) or self.version < 1:
            raise ValueError(f"processor.version must be an int >= 1, got {self.version!r}")
        if self.version > PROCESSOR_VERSION:
            raise ValueError(
                f"processor.json has version {self.version}, newer than this pointact reads ({PROCESSOR_VERSION}); "
                "upgrade pointact to load this checkpoint"
            )
        object.__setattr__(self, "image_cameras", _names(self.image_cameras, "image_cameras"))
        object.__setattr__(self, "depth_cameras", _names(self.depth_cameras, "depth_cameras"))
        object.__setattr__(self, "point_cloud", as_config(PointCloudConfig, self.point_cloud, "processor.point_cloud"))
        if self.use_points:
            if not isinstance(self.point_cloud, PointCloudConfig):
                raise ValueError("processor.use_points is True but point_cloud is missing; give the cloud recipe")
            if not self.depth_cameras:
                raise ValueError("processor.use_points is True but depth_cameras is empty; name the cloud's cameras")
            pc_cams = self.point_cloud.cameras
            if pc_cams is not None and tuple(pc_cams) != self.depth_cameras:
                raise ValueError(
                    f"processor.depth_cameras {self.depth_cameras} differ from point_cloud.cameras {tuple(pc_cams)}"
                )
        elif self.depth_cameras:
            raise ValueError(f"processor.use_points is False but depth_cameras is {self.depth_cameras}; leave it empty")
        for name in ("state_dim", "action_dim", "chunk_size", "n_action_steps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"processor.{name} must be a positive int, got {v!r}")
        if self.n_action_steps > self.chunk_size:
            raise ValueError(f"processor.n_action_steps ({self.n_action_steps}) exceeds chunk_size ({self.chunk_size})")
        for name in ("image_size", "vlm_image_size"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
                raise ValueError(f"processor.{name} must be a positive int (pixels) or None, got {v!r}")
        if self.depth_unit not in (None, "m", "mm"):
            raise ValueError(f"processor.depth_unit must be 'm', 'mm' or None, got {self.depth_unit!r}")
        hw = {}
        for cam, size in dict(self.camera_hw).items():
            if len(size) != 2 or min(int(s) for s in size) < 1:
                raise ValueError(f"processor.camera_hw[{cam!r}] must be (H, W) pixels, got {size!r}")
            hw[str(cam)] = (int(size[0]), int(size[1]))
        object.__setattr__(self, "camera_hw", hw)
        object.__setattr__(self, "normalization", {str(k): str(v) for k, v in dict(self.normalization).items()})

    # -- derived facts ---------------------------------------------------------------------------
    @property
    def rgb_cameras(self) -> tuple[str, ...]:
        """Cameras whose RGB image the chain reads: the VLM views, then the cloud's coloured views."""
        coloured = ()
        if self.use_points and "rgb" in dict(FEATURE_LAYOUTS[self.point_cloud.features]):
            coloured = self.depth_cameras
        return tuple(dict.fromkeys((*self.image_cameras, *coloured)))

    @property
    def cameras(self) -> tuple[str, ...]:
        """Every camera an observation must carry (RGB or depth), VLM views first."""
        return tuple(dict.fromkeys((*self.image_cameras, *self.depth_cameras)))

    @property
    def point_columns(self) -> int:
        """Columns a ready ``obs["points"]`` array needs for ``point_cloud.features`` (3, 6 or 9)."""
        if not self.use_points:
            return 3
        groups = dict(FEATURE_LAYOUTS[self.point_cloud.features])
        return 3 + 3 * ("rgb" in groups) + 3 * ("normal" in groups)

    def check_render(self, cameras: tuple[str, ...] | list[str], image_size: int | None, where: str = "the simulator") -> None:
        """Raise ``ValueError`` unless ``cameras`` rendered at ``image_size`` x ``image_size`` px give what this reads."""
        missing = [c for c in self.cameras if c not in cameras]
        if missing:
            raise ValueError(
                f"the checkpoint reads the cameras {list(self.cameras)} (VLM views {list(self.image_cameras)}, point "
                f"cloud {list(self.depth_cameras)}) but {where} renders {list(cameras)}: add {missing}"
            )
        wrong = {c: hw for c, hw in self.camera_hw.items() if image_size is not None and hw != (image_size, image_size)}
        if wrong:
            raise ValueError(
                f"the checkpoint was trained on images of {wrong} pixels but {where} renders "
                f"{image_size}x{image_size}; render at the recorded size"
            )

    def cloud_config(self) -> PointCloudConfig:
        """The cloud recipe with its cameras resolved to :attr:`depth_cameras` (what :func:`~pointact.geometry.make_point_cloud` runs)."""
        if not self.use_points:
            raise ValueError("this processor builds no point cloud (use_points is False)")
        return dataclasses.replace(self.point_cloud, cameras=self.depth_cameras)

    # -- consistency with the policy --------------------------------------------------------------
    @staticmethod
    def expected_from_policy(policy_config: Any) -> dict[str, Any]:
        """The processor fields a policy configuration fixes (one source for each of them)."""
        vlm = getattr(policy_config, "vlm", None)
        uses_points = bool(policy_config.uses_points)
        return {
            "policy_type": policy_config.policy_type,
            "use_points": uses_points,
            "point_cloud": policy_config.point_cloud if uses_points else None,
            "state_dim": policy_config.state_dim,
            "action_dim": policy_config.action_dim,
            "chunk_size": policy_config.chunk_size,
            "n_action_steps": policy_config.n_action_steps,
            "vlm_image_size": getattr(vlm, "image_size", None) if vlm is not None else None,
            "normalization": {"state": policy_config.state_norm, "action": policy_config.action_norm,
                              "feat": policy_config.feat_norm},
        }

    def check_policy(self, policy_config: Any, where: str = "the checkpoint") -> None:
        """Raise :class:`ProcessorMismatchError` naming both values where ``self`` and the policy disagree."""
        diffs = []
        for key, want in self.expected_from_policy(policy_config).items():
            have = getattr(self, key)
            if have != want:
                diffs.append(f"{key}: processor.json has {have!r}, config.json has {want!r}")
        if diffs:
            raise ProcessorMismatchError(
                f"{where}: processor.json disagrees with the policy configuration:\n  " + "\n  ".join(diffs)
                + "\nthe two files come from different runs; copy both from the same checkpoint (or retrain)"
            )

    # -- JSON (pointact.config_io: to_dict / from_dict from JsonConfig) ------------------------------
    def save(self, directory: str | Path) -> Path:
        """Write ``<directory>/processor.json``; returns its path."""
        path = Path(directory) / PROCESSOR_NAME
        path.write_text(json.dumps(self.to_dict(), indent=2, sort_keys=True))
        return path

    @classmethod
    def read(cls, directory: str | Path) -> ProcessorConfig:
        """Parse ``<directory>/processor.json`` (no consistency check: see ``pointact.data.processor.load_processor``)."""
        path = Path(directory) / PROCESSOR_NAME
        try:
            return cls.from_dict(json.loads(path.read_text()))
        except (json.JSONDecodeError, TypeError, ValueError) as err:
            raise ValueError(f"{path} is not a valid processor description: {err}") from err
