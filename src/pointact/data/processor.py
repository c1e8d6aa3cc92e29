"""The one inference chain of a checkpoint: build, write, load and run its processor.

:class:`~pointact.policy.processor.ProcessorConfig` describes raw observation -> policy batch
-> action. This module is the only code that turns raw observations into policy batches:

- :func:`build_processor` makes it at the start of training from the policy configuration, the
  data configuration and the episode store's metadata (state / action sizes and camera names
  are checked there: a mismatch is an error naming both values);
- :func:`processor_transforms` is the per-sample chain (cloud -> [augmentation] -> VLM views ->
  drop camera parameters) that the training dataset runs (augmentation on) and inference runs
  (augmentation off, no rng: deterministic);
- :class:`Preprocessor` applies it to raw observations and collates them: ``pointact eval``
  (Meta-World, LIBERO, RLBench) and ``pointact serve`` call it through :class:`CheckpointPolicy`;
- :func:`load_processor` reads ``processor.json`` and checks it against ``config.json``;
  checkpoints written before processors existed get theirs rebuilt from ``train_config.json``
  (and the episode store it names) with a warning, or are refused with a message saying how to
  write one (:func:`write_processor`).
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pointact.data.config import AugmentConfig, DataConfig
from pointact.data.store import EpisodeStore, StoreMetadata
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
from pointact.policy.processor import PROCESSOR_NAME, ProcessorConfig

logger = logging.getLogger(__name__)

__all__ = [
    "CheckpointPolicy",
    "Preprocessor",
    "build_processor",
    "load_checkpoint_policy",
    "load_processor",
    "processor_transforms",
    "write_processor",
]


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


class CheckpointPolicy:
    """A loaded checkpoint: its policy and its :class:`Preprocessor` (one inference chain).

    ``predict(observations) -> float32 (B, H, A)`` robot units (``no_grad``, eval mode);
    ``reset(num_envs)`` / ``select_action(observations)``: closed-loop control of ``num_envs``
    environments, a new chunk per env when its queue of ``n_action_steps`` actions runs out.
    """

    def __init__(self, policy: Any, processor: ProcessorConfig) -> None:
        processor.check_policy(policy.config)
        self.policy = policy.eval()
        self.processor = processor
        self.preprocessor = Preprocessor(processor)

    def batch(self, observations: Sequence[dict]) -> dict[str, Any]:
        return self.preprocessor.batch(observations)

    def predict_batch(self, batch: dict[str, Any]) -> np.ndarray:
        import torch

        with torch.no_grad():
            chunk = self.policy.predict_action_chunk(batch)
        return chunk.float().cpu().numpy()

    def predict(self, observations: Sequence[dict]) -> np.ndarray:
        return self.predict_batch(self.batch(observations))

    @property
    def action_queue(self):
        """The policy's per-env queue (:class:`pointact.policy.action_queue.ActionQueue`)."""
        return self.policy.action_queue

    def reset(self, num_envs: int = 1, n_action_steps: int | None = None) -> None:
        """New episodes in ``num_envs`` environments: empty action queues (``Policy.reset``);
        ``n_action_steps`` actions are executed from each chunk (None: the policy's)."""
        self.policy.reset(num_envs, n_action_steps)

    def select_action(self, observations: Sequence[dict | None], env_indices: Sequence[int] | None = None
                      ) -> np.ndarray:
        """Next action float32 ``(len(observations), A)`` of every env of ``env_indices``, from its own queue.

        ``observations[i]``: env ``i``'s raw observation; only those of envs whose queue is empty
        are read (and batched together into one ``predict_action_chunk``), so a lazily rendered
        sequence renders only where a new chunk is needed. ``env_indices``: the envs to act for
        (default: every ``i`` with ``observations[i] is not None``); other rows are 0.
        """
        if env_indices is None:
            env_indices = [i for i, o in enumerate(observations) if o is not None]
        indices = list(env_indices)
        out = np.zeros((len(observations), self.processor.action_dim), np.float32)
        if not indices:
            return out
        queue = self.policy.action_queue
        pending = queue.pending(indices)
        if pending:  # one batched inference for the envs that need a new chunk
            out[pending] = self.policy.select_action(self.batch([observations[i] for i in pending]), pending
                                                     ).float().cpu().numpy()
        rest = [i for i in indices if i not in set(pending)]
        if rest:
            out[rest] = self.policy.select_action(None, rest).float().cpu().numpy()
        return out


def write_processor(checkpoint: str | os.PathLike, processor: ProcessorConfig) -> Path:
    """Write ``processor.json`` into a checkpoint directory, checked against its ``config.json``."""
    from pointact.policy.config import policy_config_from_dict

    path = Path(checkpoint)
    if not (path / "config.json").is_file():
        raise ValueError(f"{path} is not a checkpoint directory (no config.json)")
    processor.check_policy(policy_config_from_dict(json.loads((path / "config.json").read_text())), str(path))
    return processor.save(path)


def _legacy_processor(path: Path, policy_config: Any, cameras: Sequence[str] | None,
                      store: str | os.PathLike | None) -> ProcessorConfig:
    """Rebuild the processor of a checkpoint written before ``processor.json`` existed."""
    data, root = None, store
    train_cfg = path / "train_config.json"
    if train_cfg.is_file():
        try:
            section = json.loads(train_cfg.read_text()).get("data")
        except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError) as err:
            raise ValueError(
                f"{train_cfg} cannot be read ({type(err).__name__}: {err}); repair or delete it (the checkpoint "
                "then loads from config.json, its cameras from --cameras or point_cloud.cameras)"
            ) from err
        if isinstance(section, dict):
            data = DataConfig.from_dict(section)
            root = root or data.root or None
    if data is None:
        data = DataConfig()
    if cameras:
        data = DataConfig.from_dict({**data.to_dict(), "vlm_cameras": tuple(cameras)})
    meta = None
    if root is not None:  # a relative data.root is relative to where the run started: try the run's ancestors
        found = [c for c in (Path(root), *(p / root for p in path.resolve().parents)) if c.is_dir()]
        if found:
            meta = _store_meta(found[0])
    pc = policy_config.point_cloud
    if meta is None and not data.vlm_cameras and pc is not None and pc.cameras:
        data = DataConfig.from_dict({**data.to_dict(), "vlm_cameras": tuple(pc.cameras)})
    how = (f"write one with pointact.data.processor.write_processor({str(path)!r}, "
           "build_processor(policy_config, data_config, store))")
    if meta is None and (not data.vlm_cameras or (policy_config.uses_points and not (pc and pc.cameras))):
        raise ValueError(
            f"checkpoint {path} has no {PROCESSOR_NAME} and does not say which cameras it was trained on "
            f"(no readable episode store{f' at {root}' if root else ''}, point_cloud.cameras is None): "
            f"pass the training store (store=...) or run from the directory it was trained in, or {how}"
        )
    processor = build_processor(policy_config, data, meta, source=f"rebuilt from {train_cfg.name if train_cfg.is_file() else 'config.json'}")
    logger.warning(
        "checkpoint %s has no %s (written before processors existed): rebuilt it from %s%s; %s to silence this",
        path, PROCESSOR_NAME, "train_config.json" if train_cfg.is_file() else "config.json",
        f" and the store {root}" if meta is not None else "", how,
    )
    return processor


def load_processor(checkpoint: str | os.PathLike, policy_config: Any, *, cameras: Sequence[str] | None = None,
                   legacy_cameras: Sequence[str] | None = None,
                   store: str | os.PathLike | None = None) -> ProcessorConfig:
    """The checkpoint's processor, checked against ``policy_config`` (its ``config.json``).

    ``processor.json`` when present (a disagreement with ``policy_config`` raises
    :class:`~pointact.policy.processor.ProcessorMismatchError` naming both values; ``cameras``, if
    given, must equal its VLM views); otherwise rebuilt from ``train_config.json`` and the episode
    store it names (or ``store``) with a warning, ``cameras`` (else ``legacy_cameras``) naming the
    VLM views if the run did not.
    """
    path = Path(checkpoint)
    if (path / PROCESSOR_NAME).is_file():
        processor = ProcessorConfig.read(path)
        if cameras and tuple(cameras) != processor.image_cameras:
            raise ValueError(
                f"cameras {tuple(cameras)} differ from the VLM views {processor.image_cameras} that {path} was "
                "trained on; drop the camera override (the processor knows them)"
            )
    else:
        processor = _legacy_processor(path, policy_config, cameras or legacy_cameras, store)
    processor.check_policy(policy_config, str(path))
    return processor


def load_checkpoint_policy(checkpoint: str | os.PathLike, device: str = "cpu", *,
                           cameras: Sequence[str] | None = None, legacy_cameras: Sequence[str] | None = None,
                           store: str | os.PathLike | None = None) -> CheckpointPolicy:
    """``load_policy`` + :func:`load_processor` (same arguments): what ``pointact eval`` and ``pointact serve`` run."""
    from pointact.policy import load_policy

    path = Path(checkpoint)
    if not (path / "config.json").is_file():
        raise ValueError(f"{path} is not a checkpoint directory (no config.json); pass a save_pretrained directory")
    policy = load_policy(path).to(device)
    processor = load_processor(path, policy.config, cameras=cameras, legacy_cameras=legacy_cameras, store=store)
    return CheckpointPolicy(policy, processor)
