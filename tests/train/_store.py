"""A tiny real episode store (synthetic RGB-D scene) and the tiny PointACT experiment trained on it."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

H, W = 24, 32
CAMS = ("front", "side")


def _plane_depth(K: np.ndarray, T: np.ndarray, z_plane: float) -> np.ndarray:
    """Ray-cast depth (metres along camera z) of the world plane z = z_plane."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ T[:3, :3].T
    s = (z_plane - T[2, 3]) / rays[..., 2]
    return np.where(s > 0, s, 0.0).astype(np.float32)


def write_tiny_store(path: Path, lengths: tuple[int, ...] = (6, 5, 7), seed: int = 0, cams: tuple[str, ...] = CAMS,
                     gripper_action: bool = False) -> Path:
    """Episodes of a hand moving towards a goal above a plane; state = hand xyz + gripper, action = xyz
    delta (+ gripper command with ``gripper_action``, the Meta-World layout)."""
    from pointact.data.store import EpisodeWriter, StoreMetadata
    from pointact.geometry import look_at, make_intrinsics

    rng = np.random.default_rng(seed)
    md = StoreMetadata(fps=10, env="synthetic", action_space="hand xyz delta (m)")
    with EpisodeWriter(path, md) as writer:
        for e, n in enumerate(lengths):
            goal = rng.uniform(-0.1, 0.1, 3).astype(np.float32)
            hand = np.zeros(3, np.float32)
            frames, actions = [], []
            for _ in range(n):
                obs = {"images": {}, "depths": {}, "K_cam": {}, "T_world_cam": {}}
                for j, cam in enumerate(cams):
                    K = make_intrinsics(30.0, 30.0, (W - 1) / 2, (H - 1) / 2)
                    T = look_at(np.array([0.6 - 1.2 * j, -0.5, 0.7]), np.zeros(3))
                    obs["images"][cam] = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
                    obs["depths"][cam] = _plane_depth(K, T, z_plane=0.02 * e)
                    obs["K_cam"][cam], obs["T_world_cam"][cam] = K.astype(np.float32), T.astype(np.float32)
                obs["state"] = np.concatenate([hand, [1.0]]).astype(np.float32)
                obs["instruction"] = f"reach goal {e}"
                step = (goal - hand) * 0.5
                frames.append(obs)
                actions.append(np.concatenate([step, [1.0]] if gripper_action else [step]).astype(np.float32))
                hand = hand + step
            writer.add_episode(frames, np.stack(actions), f"reach goal {e}", success=True, task="reach", seed=e)
    return path


def tiny_pointact_config(store: Path, output_dir: Path, *, chunk: int = 4, dropout: float = 0.1,
                         shuffle_orders: bool = True, **kw):
    """The tiny real experiment: PointACT.tiny + tiny Qwen2.5-VL on :func:`write_tiny_store` data."""
    from pointact.data.config import AugmentConfig, DataConfig
    from pointact.data.transforms import Segment, StateActionLayout
    from pointact.geometry import PointCloudConfig
    from pointact.policy import PointACTConfig
    from pointact.policy._tiny import tiny_ptv3_config
    from pointact.train.config import OptimConfig, ScheduleConfig, TrainConfig
    from pointact.vlm.config import VLMConfig

    pc = PointCloudConfig((-0.5, -0.5, -0.05), (0.5, 0.5, 0.3), voxel_size_m=0.05, max_points=64)
    policy = PointACTConfig.tiny(point_cloud=pc, ptv3=replace(tiny_ptv3_config(), shuffle_orders=shuffle_orders), chunk_size=chunk, n_action_steps=min(2, chunk), state_dim=4,
                                 action_dim=3, vlm=VLMConfig(model_path="tiny", image_size=28, dtype="float32"),
                                 dropout=dropout)
    layout = StateActionLayout(state=(Segment("position", 0, 3),), action=(Segment("delta", 0, 3),))
    data = DataConfig(root=str(store), chunk_size=chunk, point_cloud=pc, vlm_cameras=("front",), image_size=28,
                      layout=layout, augment=AugmentConfig(max_yaw_rad=0.3), seed=0)
    defaults = dict(
        name="tiny_pointact", policy=policy, data=data, optim=OptimConfig(lr=1e-3),
        schedule=ScheduleConfig(warmup_steps=1), steps=4, global_batch_size=4, num_workers=0, log_every=1,
        ckpt_every=2, keep_last_n=2, logger="none", mixed_precision="bf16", cpu=True, output_dir=str(output_dir),
    )  # fmt: skip
    defaults.update(kw)
    return TrainConfig(**defaults)
