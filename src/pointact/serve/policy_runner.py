"""Serve a saved policy checkpoint: raw observation -> inference chain -> ``predict_action_chunk``.

``load_runner(checkpoint_dir)`` loads the policy with ``pointact.policy.load_policy`` (the
directory is self-contained: config, weights, normalisation statistics and point-cloud recipe)
and turns each validated raw observation into a batch of one with the same point-cloud recipe as
training (``PointCloudConfig`` stored in the checkpoint, deterministic at inference), then
returns the ``(H, A)`` chunk in robot units.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from pointact.serve.runner import PolicyRunner, RunnerInfo
from pointact.serve.schema import ObservationSpec

logger = logging.getLogger(__name__)


def observation_to_batch(obs: dict, policy_config: Any, image_cameras: tuple[str, ...]) -> dict:
    """One validated raw observation -> the collated policy batch with B = 1 (docs/architecture.md).

    ``coord (N, 3)`` / ``feat (N, C)`` float32 world frame from ``make_point_cloud`` with the
    checkpoint's recipe (no rng: deterministic), ``offset (1,)`` int64, ``state (1, S)`` robot units,
    ``images [[view per camera]]`` in ``image_cameras`` order, ``instruction [str]``.
    """
    import torch

    batch: dict[str, Any] = {
        "state": torch.from_numpy(obs["state"][None]),
        "images": [[obs["images"][cam] for cam in image_cameras]],
        "instruction": [obs["instruction"]],
    }
    if policy_config.uses_points:
        from pointact.geometry import PointCloudConfig, make_point_cloud

        cloud_cfg = policy_config.point_cloud or PointCloudConfig()
        coord, feat = make_point_cloud(obs, cloud_cfg, rng=None)
        batch["coord"] = torch.from_numpy(np.ascontiguousarray(coord, dtype=np.float32))
        batch["feat"] = torch.from_numpy(np.ascontiguousarray(feat, dtype=np.float32))
        batch["offset"] = torch.tensor([coord.shape[0]], dtype=torch.int64)
    return batch


def _point_columns(policy_config: Any) -> int:
    """Columns a ready ``obs["points"]`` needs for the checkpoint's feature layout (3, 6 or 9)."""
    from pointact.geometry import FEATURE_LAYOUTS, PointCloudConfig

    layout = (policy_config.point_cloud or PointCloudConfig()).features
    return sum(width for _, width in FEATURE_LAYOUTS[layout])


class PolicyCheckpointRunner(PolicyRunner):
    """A loaded ``pointact.policy`` policy behind the server (``infer`` = one ``predict_action_chunk``)."""

    def __init__(self, policy: Any, image_cameras: tuple[str, ...], device: str = "cpu") -> None:
        cfg = policy.config
        self.policy = policy.to(device).eval()
        self.device = device
        self.image_cameras = tuple(image_cameras)
        cloud_cams = getattr(cfg.point_cloud, "cameras", None) if cfg.point_cloud is not None else None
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
            notes={"point_cloud": repr(cfg.point_cloud)} if cfg.uses_points else {},
        )

    def infer(self, obs: dict) -> dict:
        start = time.perf_counter()
        batch = observation_to_batch(obs, self.policy.config, self.image_cameras)
        prep_ms = (time.perf_counter() - start) * 1e3
        start = time.perf_counter()
        chunk = self.policy.predict_action_chunk(batch)
        if chunk.is_cuda:
            import torch

            torch.cuda.synchronize(chunk.device)
        actions = chunk[0].float().cpu().numpy()
        predict_ms = (time.perf_counter() - start) * 1e3
        return {"actions": actions, "policy_timing": {"preprocess_ms": prep_ms, "predict_ms": predict_ms}}

    def reset(self) -> None:
        self.policy.reset()


def load_runner(checkpoint: str | Path, cameras: tuple[str, ...] | None = None, device: str = "cpu") -> PolicyCheckpointRunner:
    """Load a ``save_pretrained`` directory for serving.

    ``cameras``: the views (``obs["images"]`` keys, in the order the policy saw them in training);
    default: the checkpoint's ``point_cloud.cameras``. Raises ``ValueError`` when neither names any.
    """
    from pointact.policy import load_policy

    path = Path(checkpoint)
    if not (path / "config.json").is_file():
        raise ValueError(f"{path} is not a checkpoint directory (no config.json); pass a save_pretrained directory")
    policy = load_policy(path)
    cfg = policy.config
    if not cameras:
        cloud_cams = getattr(cfg.point_cloud, "cameras", None) if cfg.point_cloud is not None else None
        if not cloud_cams:
            raise ValueError(
                f"checkpoint {path} does not name its cameras (point_cloud.cameras is None); "
                "pass them, e.g. `pointact serve CKPT --cameras corner,gripper`"
            )
        cameras = tuple(cloud_cams)
    runner = PolicyCheckpointRunner(policy, tuple(cameras), device=device)
    logger.info(
        "loaded %s from %s: H=%d A=%d S=%d cameras=%s",
        cfg.policy_type, path, cfg.chunk_size, cfg.action_dim, cfg.state_dim, list(runner.image_cameras),
    )
    return runner
