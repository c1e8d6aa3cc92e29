"""``pointact import rlbench``: raw RLBench demonstrations -> the episode store (keyframe samples).

For every demonstration of every task, the keyframes are discovered
(:func:`pointact.envs.rlbench.keyframes.discover_keyframes`) and one store frame is written per
*decision point* (PerAct's samples): the first frame and every keyframe but the last. Its
``action`` is the gripper pose at the *next* keyframe, ``[x, y, z, euler_x, euler_y, euler_z,
open]`` (world frame, metres, extrinsic 'xyz' radians; the point-classification head's layout),
so a chunk dataset with ``H = 1`` reads next-keyframe targets directly (the
``rlbench10_pointact`` experiment). ``all_frames=True`` writes every frame but the last instead,
each with its next keyframe's pose. Extras per frame: ``ignore_collisions`` (1,) float32 of the
target keyframe, ``source_frame`` / ``target_frame`` (1,) int64 (indices in the raw demo).

Depth pixels whose world point lies outside the workspace box are set to 0 (the crop), so the
stored clouds are the task-space ones; :func:`rlbench_point_cloud_config` carries the same box.
Already imported demonstrations (same ``task/variation/episode``) are skipped: re-running resumes.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from pointact.envs.rlbench.keyframes import discover_keyframes, next_keyframe_index
from pointact.envs.rlbench.reader import find_episodes, load_episode, pose_to_action

logger = logging.getLogger(__name__)

#: The 10 RLBench tasks of HybridVLA (and of the paper's RLBench table).
HYBRIDVLA_TASKS: tuple[str, ...] = (
    "close_box",
    "close_laptop_lid",
    "toilet_seat_down",
    "sweep_to_dustpan",
    "close_fridge",
    "phone_on_base",
    "take_umbrella_out_of_umbrella_stand",
    "take_frame_off_hanger",
    "place_wine_at_rack_location",
    "water_plants",
)
#: RLBench workspace (world frame, metres): PerAct's scene bounds, with the lower z bound 1 cm
#: above the table top (z = 0.75 m) so the table surface is dropped.
WORKSPACE_MIN_M = (-0.3, -0.5, 0.76)
WORKSPACE_MAX_M = (0.7, 0.5, 1.6)
STATE_SPACE = "gripper pose [x, y, z (m, world), qx, qy, qz, qw] + gripper_open (1 open, 0 closed)"
ACTION_SPACE = "next keyframe gripper pose [x, y, z (m, world), euler xyz (rad, extrinsic)] + open (1/0)"


def rlbench_point_cloud_config(**overrides: Any):
    """The :class:`pointact.geometry.PointCloudConfig` for RLBench: the workspace box, 1 cm voxels,
    at most 4096 points, ``feat = [xyz, rgb]``. Keyword arguments override any field."""
    from pointact.geometry import PointCloudConfig

    kwargs: dict[str, Any] = {"workspace_min": WORKSPACE_MIN_M, "workspace_max": WORKSPACE_MAX_M,
                              "voxel_size_m": 0.01, "max_points": 4096, "features": "xyz_rgb"}
    kwargs.update(overrides)
    return PointCloudConfig(**kwargs)


def mask_depth_to_box(depth_m: np.ndarray, K_cam: np.ndarray, T_world_cam: np.ndarray,
                      lo: tuple[float, float, float], hi: tuple[float, float, float]) -> np.ndarray:
    """``depth_m`` (H, W) with 0 wherever the back-projected world point is outside ``[lo, hi]``."""
    from pointact.geometry.camera import organized_points

    xyz, valid = organized_points(depth_m, K_cam, T_world_cam)
    with np.errstate(invalid="ignore"):
        inside = valid & np.all((xyz >= np.asarray(lo)) & (xyz <= np.asarray(hi)), axis=-1)
    return np.where(inside, depth_m, np.float32(0.0)).astype(np.float32)


def _source_id(task: str, variation: int, episode_dir: Path) -> str:
    return f"{task}/variation{variation}/{episode_dir.name}"


def import_rlbench(
    root: str | Path,
    dst: str | Path,
    tasks: tuple[str, ...] = HYBRIDVLA_TASKS,
    cameras: tuple[str, ...] = ("front",),
    episodes_per_task: int | None = 100,
    all_frames: bool = False,
    crop: bool = True,
    stop_atol: float = 0.1,
    progress: bool = True,
) -> dict[str, int]:
    """Import raw RLBench demos under ``root`` (``<root>/<task>/variation*/episodes/episode*``) into
    the episode store ``dst``. Returns ``{"imported", "skipped", "frames"}``."""
    from pointact.data.store import EpisodeWriter, stored_sources

    if episodes_per_task is not None and episodes_per_task <= 0:
        raise ValueError(f"episodes_per_task must be > 0 (or None for all), got {episodes_per_task}")
    if not tasks:
        raise ValueError("tasks is empty; name at least one RLBench task, e.g. close_box")
    dst = Path(dst)
    done = stored_sources(dst)
    paths = {t: find_episodes(root, t)[: episodes_per_task] for t in tasks}
    total = sum(len(p) for p in paths.values())
    counts = {"imported": 0, "skipped": 0, "frames": 0}
    writer = None
    try:
        from tqdm import tqdm

        bar = tqdm(total=total, desc="import rlbench", unit="demo", disable=not progress)
        for task, eps in paths.items():
            for ep_dir in eps:
                ep = load_episode(ep_dir, task)
                source = _source_id(task, ep.variation, ep_dir)
                bar.update(1)
                if source in done:
                    counts["skipped"] += 1
                    continue
                keyframes, nxt = _episode_keyframes(ep.demo, stop_atol)
                frames = list(range(keyframes[-1])) if all_frames else [0, *keyframes[:-1]]
                if writer is None:
                    writer = EpisodeWriter(dst, _store_metadata(ep.frame(0, cameras), cameras, all_frames, crop))
                _write_episode(writer, ep, task, source, keyframes, nxt, frames, cameras, crop)
                counts["imported"] += 1
                counts["frames"] += len(frames)
        bar.close()
    finally:
        if writer is not None:
            writer.close()
    logger.info("rlbench import into %s: %s", dst, counts)
    return counts


def _episode_keyframes(demo: Any, stop_atol: float) -> tuple[list[int], np.ndarray]:
    """``(keyframes, next keyframe of every frame)`` of a demo (gripper changes and stops of the arm)."""
    grip = np.array([float(o.gripper_open) for o in demo])
    vel = np.stack([np.asarray(o.joint_velocities, np.float64).reshape(-1) for o in demo])
    keyframes = discover_keyframes(grip, vel, stop_atol=stop_atol)
    return keyframes, next_keyframe_index(len(demo), keyframes)


def _store_metadata(first: dict, cameras: tuple[str, ...], all_frames: bool, crop: bool) -> Any:
    """The store's metadata, its image sizes taken from the first imported frame ``first``."""
    from pointact.data.store import StoreMetadata

    return StoreMetadata(
        fps=20.0, env="rlbench", cameras=list(cameras),
        image_hw={c: list(first["images"][c].shape[:2]) for c in cameras},
        has_depth=list(cameras), depth_unit="mm", state_dim=8, action_dim=7,
        state_space=STATE_SPACE, action_space=ACTION_SPACE,
        extra={"keyframes": not all_frames, "workspace_min": list(WORKSPACE_MIN_M),
               "workspace_max": list(WORKSPACE_MAX_M), "cropped_depth": crop},
    )


def _write_episode(writer: Any, ep: Any, task: str, source: str, keyframes: list[int], nxt: np.ndarray,
                   frames: list[int], cameras: tuple[str, ...], crop: bool) -> None:
    """Write ``frames`` of ``ep`` as one episode, each with the pose of its next keyframe as the action."""
    demo = ep.demo
    writer.begin_episode(ep.instruction, task=task, info={
        "source": source, "variation": ep.variation, "descriptions": ep.descriptions,
        "keyframes": [int(k) for k in keyframes], "random_seed": repr(demo.random_seed)})
    for t in frames:
        obs = ep.frame(t, cameras)
        if crop:
            for c in cameras:
                obs["depths"][c] = mask_depth_to_box(obs["depths"][c], obs["K_cam"][c],
                                                     obs["T_world_cam"][c], WORKSPACE_MIN_M, WORKSPACE_MAX_M)
        target = demo[int(nxt[t])]
        ignore = float(target.ignore_collisions) if target.ignore_collisions is not None else 0.0
        writer.add_frame(obs, pose_to_action(target), extras={
            "ignore_collisions": np.array([ignore], np.float32),
            "source_frame": np.array([t], np.int64),
            "target_frame": np.array([int(nxt[t])], np.int64),
        })
    writer.end_episode(success=True)
