"""Episode store, datasets, per-sample transforms, normalisation statistics, collate, importers.

Public API: ``EpisodeWriter``, ``EpisodeStore``, ``StoreMetadata``, ``StoreError`` (zarr store);
``DataConfig``, ``AugmentConfig`` (torch-free configs); transforms (``Compose``, ``PointCloud`` = ``VoxelizeCloud`` + ``SampleCloud``,
``RandomYawRotation``, ``RandomTranslation``, ``PointJitter``, ``ColorJitter``, ``SelectImages``,
``DropKeys``, ``StateActionLayout``, ``Segment``); ``ChunkDataset``, ``KeyframeDataset``,
``make_dataset``, ``collate_samples``, ``compute_dataset_stats``, ``compute_feature_stats``,
``discover_keyframes``, ``keyframe_flags``, ``next_keyframe_index`` (the one keyframe rule);
the checkpoint's processor (``build_processor``, ``processor_transforms``, ``Preprocessor``,
``load_processor``, ``write_processor``) and the loaded checkpoint that acts
(``InferencePolicy``, loaded by ``InferencePolicy.from_checkpoint``); ``import_lerobot``, ``export_lerobot``,
``LeRobotExportConfig``, ``DepthQuantization`` (LeRobot datasets, depth included).

Names load lazily, so ``from pointact.data.config import DataConfig`` imports neither torch nor zarr.
"""

from __future__ import annotations

from pointact.registry import lazy_exports

_NAMES = {
    "store": ("EpisodeWriter", "EpisodeStore", "StoreMetadata", "StoreError", "SCHEMA_VERSION"),
    "config": ("DataConfig", "AugmentConfig"),
    "transforms": (
        "Compose", "PointCloud", "VoxelizeCloud", "SampleCloud", "RandomYawRotation", "RandomTranslation", "PointJitter", "ColorJitter",
        "SelectImages", "StoredDepth", "SensorNoise", "DropKeys", "ImageJitter", "StateActionLayout", "Segment", "Transform", "apply_rigid_to_sample",
    ),
    "datasets": (
        "ChunkDataset", "KeyframeDataset", "make_dataset", "collate_samples",
        "compute_dataset_stats", "compute_feature_stats",
    ),
    "keyframes": ("discover_keyframes", "keyframe_flags", "next_keyframe_index"),
    "processor": ("Preprocessor", "build_processor", "load_processor", "processor_transforms", "write_processor"),
    "inference": ("InferencePolicy",),
    "lerobot": ("import_lerobot",),
    "lerobot_depth": ("DepthQuantization",),
    "lerobot_export": ("export_lerobot", "LeRobotExportConfig"),
}
_WHERE = {name: mod for mod, names in _NAMES.items() for name in names}

__all__ = sorted(_WHERE)

__getattr__, __dir__ = lazy_exports(__name__, _WHERE)
