"""Building a run's processor: policy configuration + data configuration + episode store metadata.

:func:`build_processor` makes the :class:`~pointact.policy.processor.ProcessorConfig` of a run at
the start of training (``pointact.data.datasets.make_dataset``). It is where a run's facts are
checked against its data: the policy's state / action sizes against the store's, every named
camera against the store's cameras (cloud cameras need depth); a mismatch is an error naming
both values. Unnamed cameras resolve to the store's.
"""

from __future__ import annotations

import os
from typing import Any

from pointact.data.config import DataConfig
from pointact.data.store import EpisodeStore, StoreMetadata
from pointact.policy.processor import ProcessorConfig

__all__ = ["build_processor"]


def _store_meta(store: EpisodeStore | StoreMetadata | str | os.PathLike | None) -> StoreMetadata | None:
    if store is None or isinstance(store, StoreMetadata):
        return store
    return (store if isinstance(store, EpisodeStore) else EpisodeStore(store)).metadata


def _data_only_facts(data: DataConfig, meta: StoreMetadata | None) -> dict[str, Any]:
    """The policy facts of a processor built without a policy: from explicit data fields and the store
    (``use_points`` unset = whether a ``point_cloud`` is given)."""
    use_points = data.use_points if data.use_points is not None else data.point_cloud is not None
    missing = ["chunk_size"] if data.chunk_size is None else []
    if use_points and data.point_cloud is None:
        missing.append("point_cloud")
    if missing:
        raise ValueError(f"without a policy configuration data.{', data.'.join(missing)} must be set explicitly "
                         "(or pass the policy config, which is their one source)")
    if meta is None or not meta.state_dim or not meta.action_dim:
        raise ValueError("without a policy configuration the state / action sizes come from the episode store's "
                         "metadata, which does not record them; pass the policy config")
    return {"policy_type": "", "use_points": bool(use_points),
            "point_cloud": data.point_cloud if use_points else None, "state_dim": meta.state_dim,
            "action_dim": meta.action_dim, "chunk_size": data.chunk_size, "n_action_steps": data.chunk_size}


def _column_width(store: Any, key: str) -> int | None:
    """Width of a per-frame column (``"extra/<k>"``) of a store given as a store or path; None if unknown."""
    if isinstance(store, StoreMetadata) or store is None:
        return None
    s = store if isinstance(store, EpisodeStore) else EpisodeStore(store)
    if key.startswith("extra/") and key[len("extra/"):] not in s.extra_keys():
        raise ValueError(f"data.keyframe_target is {key!r}, but the episode store {s.path} has extras "
                         f"{s.extra_keys()}; collect the store with keyframes (pointact collect) or pick another target")
    x = s.lowdim(key)
    return int(x.shape[-1]) if x.ndim > 1 else 1


def build_processor(policy_config: Any, data_config: DataConfig,
                    store: EpisodeStore | StoreMetadata | str | os.PathLike | None = None,
                    source: str = "train") -> ProcessorConfig:
    """The processor of a run: ``policy_config`` + ``data_config`` (resolved against it) + store metadata.

    With ``store`` (an :class:`EpisodeStore`, its path or its metadata) the policy's
    ``state_dim`` / ``action_dim`` must equal the store's, and every named camera must exist
    (cloud cameras with depth); unnamed cameras resolve to the store's (VLM views: all cameras in
    store order; cloud: every camera with depth, sorted, which is what ``make_point_cloud`` does
    with ``point_cloud.cameras = None``). Raises ``ValueError`` naming both values on a mismatch.
    ``policy_config=None`` (data-only pipelines, benchmarks) takes H, the recipe and ``use_points``
    from explicit data fields and S, A from the store.
    """
    meta = _store_meta(store)
    where = f"the episode store {getattr(store, 'path', store)}" if meta is not None else ""
    if policy_config is None:
        data = data_config
        expected = _data_only_facts(data, meta)
    else:
        data = data_config.resolve(policy_config)
        expected = ProcessorConfig.expected_from_policy(policy_config)
    if meta is not None:
        target = data.keyframe_target if data.keyframes_from is not None else "action"
        for key in ("state_dim", "action_dim"):
            have, want = getattr(meta, key), expected[key]
            what = key
            if key == "action_dim" and target != "action":  # the policy predicts the keyframe target column
                have, what = _column_width(store, target), f"{target} width"
            if have and have != want:
                raise ValueError(
                    f"policy.{key} is {want} but {where} records {what}={have}; set --policy.{key}={have} "
                    "(or train on a store recorded for this robot)"
                )
    image_cams = tuple(data.vlm_cameras)
    if not image_cams and meta is not None:
        image_cams = tuple(meta.cameras)
    use_points = bool(expected["use_points"])
    depth_cams: tuple[str, ...] = ()
    if use_points:
        pc_cams = expected["point_cloud"].cameras
        if pc_cams is not None:
            depth_cams = tuple(pc_cams)
        elif meta is not None:
            depth_cams = tuple(sorted(meta.has_depth))
    if meta is not None:
        missing = [c for c in image_cams if c not in meta.cameras]
        if missing:
            raise ValueError(f"data.vlm_cameras names {missing}, but {where} has cameras {list(meta.cameras)}; "
                             "fix data.vlm_cameras")
        no_depth = [c for c in depth_cams if c not in meta.has_depth]
        if no_depth:
            raise ValueError(f"point_cloud.cameras names {no_depth}, but {where} has depth for {list(meta.has_depth)}; "
                             "fix policy.point_cloud.cameras")
    if use_points and not depth_cams:
        raise ValueError(
            "the cloud's cameras are unknown: point_cloud.cameras is None and no episode store tells which cameras "
            "have depth; set policy.point_cloud.cameras"
        )
    layout = data.layout.to_dict() if (data.layout.state or data.layout.action) else None
    hw = {c: tuple(meta.image_hw[c]) for c in (*image_cams, *depth_cams) if meta is not None and c in meta.image_hw}
    return ProcessorConfig(
        image_cameras=image_cams,
        image_size=data.image_size,
        depth_cameras=depth_cams,
        depth_unit=meta.depth_unit if (meta is not None and use_points) else None,
        camera_hw=hw,
        layout=layout,
        source=source,
        **expected,
    )
