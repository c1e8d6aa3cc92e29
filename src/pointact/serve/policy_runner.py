"""Serve a saved policy checkpoint: raw observation -> inference chain -> ``predict_action_chunk``.

``load_runner(checkpoint_dir)`` loads the policy with ``pointact.policy.load_policy`` (the
directory is self-contained: config, weights, normalisation statistics and point-cloud recipe)
and builds the training data chain in inference mode, ``pointact.data.make_transforms(data_cfg,
train=False)`` + ``collate_samples`` (point cloud with the checkpoint's recipe, deterministic;
VLM views in training order and size; no augmentation). ``data_cfg`` is the ``data`` section of
the run's ``train_config.json`` when the checkpoint has one (``pointact train`` writes it), else a
``DataConfig`` made from the policy config. Each request is a batch of one; the reply is the
``(H, A)`` chunk in robot units.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from pathlib import Path
from typing import Any

from pointact.serve.runner import PolicyRunner, RunnerInfo
from pointact.serve.schema import ObservationSpec

logger = logging.getLogger(__name__)


def inference_data_config(policy_config: Any, cameras: tuple[str, ...], train_config: dict | None = None):
    """The ``DataConfig`` of the inference chain: the run's data section (if any), with the
    policy's point-cloud recipe and ``use_points`` (what the weights were trained with) and
    ``vlm_cameras = cameras``."""
    from pointact.data.config import DataConfig
    from pointact.geometry import PointCloudConfig
    from pointact.train.config import strip_type_tags

    data_cfg = None
    section = (train_config or {}).get("data")
    if isinstance(section, dict):
        try:
            data_cfg = DataConfig.from_dict(strip_type_tags(section))
        except (TypeError, ValueError) as err:
            logger.warning("ignoring the data section of train_config.json (%s); using the policy config", err)
    base = data_cfg or DataConfig()
    return dataclasses.replace(
        base,
        point_cloud=policy_config.point_cloud or PointCloudConfig(),
        use_points=bool(policy_config.uses_points),
        vlm_cameras=tuple(cameras),
    )


def _point_columns(policy_config: Any) -> int:
    """Columns a ready ``obs["points"]`` needs for the checkpoint's feature layout (3, 6 or 9)."""
    from pointact.geometry import FEATURE_LAYOUTS, PointCloudConfig

    layout = (policy_config.point_cloud or PointCloudConfig()).features
    return sum(width for _, width in FEATURE_LAYOUTS[layout])


class PolicyCheckpointRunner(PolicyRunner):
    """A loaded ``pointact.policy`` policy behind the server (``infer`` = one ``predict_action_chunk``).

    ``image_cameras``: the VLM views in training order; ``data_config``: the inference chain's
    ``DataConfig`` (default: :func:`inference_data_config` of the policy config).
    """

    vlm_reuse: Any = None  # a pointact.serve.vlm_reuse.VLMTokenReuse (`pointact serve --vlm-reuse-s S`), or None

    def __init__(self, policy: Any, image_cameras: tuple[str, ...], device: str = "cpu", data_config: Any = None) -> None:
        from pointact.data import make_transforms

        cfg = policy.config
        self.policy = policy.to(device).eval()
        self.device = device
        self.image_cameras = tuple(image_cameras)
        self.data_config = data_config or inference_data_config(cfg, self.image_cameras)
        self.transforms = make_transforms(self.data_config, train=False, cameras=self.image_cameras)
        cloud_cams = self.data_config.point_cloud.cameras
        self.info = RunnerInfo(
            policy_type=cfg.policy_type,
            action_dim=cfg.action_dim,
            chunk_size=cfg.chunk_size,
            n_action_steps=cfg.n_action_steps,
        )
        self.spec = ObservationSpec(
            image_cameras=self.image_cameras,
            state_dim=cfg.state_dim,
            depth_cameras=tuple(cloud_cams) if cloud_cams else self.image_cameras,
            point_source="either" if cfg.uses_points else "none",
            point_channels=_point_columns(cfg),
            notes={"point_cloud": repr(self.data_config.point_cloud)} if cfg.uses_points else {},
        )

    def make_batch(self, obs: dict) -> dict:
        """One validated raw observation -> the collated policy batch (B = 1) of docs/architecture.md."""
        from pointact.data import collate_samples

        return collate_samples([self.transforms(obs, None)])

    def infer(self, obs: dict) -> dict:
        start = time.perf_counter()
        batch = self.make_batch(obs)
        prep_ms = (time.perf_counter() - start) * 1e3
        start = time.perf_counter()
        if self.vlm_reuse is not None:  # pointact.serve.vlm_reuse: frozen-VLM tokens kept between calls
            batch = self.vlm_reuse.fill(self.policy, batch)
        chunk = self.policy.predict_action_chunk(batch)
        if chunk.is_cuda:
            import torch

            torch.cuda.synchronize(chunk.device)
        actions = chunk[0].float().cpu().numpy()
        predict_ms = (time.perf_counter() - start) * 1e3
        return {"actions": actions, "policy_timing": {"preprocess_ms": prep_ms, "predict_ms": predict_ms}}

    def reset(self) -> None:
        self.policy.reset()
        if self.vlm_reuse is not None:
            self.vlm_reuse.reset()


def load_runner(checkpoint: str | Path, cameras: tuple[str, ...] | None = None, device: str = "cpu") -> PolicyCheckpointRunner:
    """Load a ``save_pretrained`` directory for serving.

    ``cameras``: the VLM views (``obs["images"]`` keys) in training order; default: the run's
    ``data.vlm_cameras`` (``train_config.json``), else the checkpoint's ``point_cloud.cameras``.
    Raises ``ValueError`` when none of them names any.
    """
    from pointact.policy import load_policy

    path = Path(checkpoint)
    if not (path / "config.json").is_file():
        raise ValueError(f"{path} is not a checkpoint directory (no config.json); pass a save_pretrained directory")
    train_config = None
    if (path / "train_config.json").is_file():
        train_config = json.loads((path / "train_config.json").read_text())
    policy = load_policy(path)
    cfg = policy.config
    if not cameras:
        data_section = (train_config or {}).get("data") or {}
        cameras = tuple(data_section.get("vlm_cameras") or ())
    if not cameras:
        cameras = tuple(getattr(cfg.point_cloud, "cameras", None) or ())
    if not cameras:
        raise ValueError(
            f"checkpoint {path} does not name its cameras (no data.vlm_cameras, point_cloud.cameras is None); "
            "pass them in training order, e.g. `pointact serve CKPT --cameras corner4,topview`"
        )
    data_cfg = inference_data_config(cfg, tuple(cameras), train_config)
    runner = PolicyCheckpointRunner(policy, tuple(cameras), device=device, data_config=data_cfg)
    logger.info(
        "loaded %s from %s: H=%d A=%d S=%d cameras=%s image_size=%s",
        cfg.policy_type, path, cfg.chunk_size, cfg.action_dim, cfg.state_dim, list(runner.image_cameras),
        data_cfg.image_size,
    )
    return runner
