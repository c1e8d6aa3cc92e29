"""Preprocessing throughput: one 256x256 RGB-D view -> at most 4096 points, with augmentation.

Measures frames/s of
  1. ``make_point_cloud`` alone on an in-memory observation,
  2. a full training sample (store read + cloud + yaw/translation/jitter/colour augmentation +
     VLM image resize) in one process,
  3. the same through a ``DataLoader`` with 2 worker processes (batch 8, ``collate_samples``);
and, on a Meta-World-sized input (two 128x128 RGB-D views, at most 1024 points), the milliseconds
per frame of ``make_point_cloud`` with the fixed crop floor, with per-camera table-plane
removal (``PointCloudConfig.table_plane``), and with the plane plus the depth filters
(``PointCloudConfig.depth_filter``: speckle filter and 3x3 median); ``--cloud-only`` measures just this.
The store is a synthetic ray-cast scene (table + box) written to a temporary directory.
Prints one JSON object (and writes it to ``--out`` if given).

    python benchmarks/preprocess.py [--frames 64] [--repeats 2] [--cloud-only] [--out results.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from pointact.data import DataConfig, EpisodeWriter, StoreMetadata, collate_samples, make_dataset
from pointact.data.transforms import Segment, StateActionLayout
from pointact.geometry import (
    DepthFilterConfig,
    PointCloudConfig,
    TablePlaneConfig,
    intrinsics_from_fov,
    look_at,
    make_point_cloud,
)

SIZE = 256


def render_view(eye, size=SIZE):
    """Ray-cast RGB-D of a checkered table (z = 0) with a red box, OpenCV camera at ``eye``."""
    K = intrinsics_from_fov(np.deg2rad(60.0), size, size)
    T = look_at(np.asarray(eye, float), np.array([0.0, 0.0, 0.05]))
    v, u = np.mgrid[0:size, 0:size].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ T[:3, :3].T
    o = T[:3, 3]
    s = np.where(-o[2] / rays[..., 2] > 0, -o[2] / rays[..., 2], np.inf)
    p = o + rays * s[..., None]
    check = (np.floor(p[..., 0] * 10) + np.floor(p[..., 1] * 10)) % 2 == 0
    img = np.where(check[..., None], [200, 200, 200], [110, 110, 110]).astype(np.uint8)
    st = (0.1 - o[2]) / rays[..., 2]
    pt = o + rays * st[..., None]
    top = (np.abs(pt[..., 0]) < 0.05) & (np.abs(pt[..., 1]) < 0.05) & (st > 0) & (st < s)
    s = np.where(top, st, s)
    img[top] = [220, 30, 30]
    depth = np.where(np.isfinite(s), s, 0.0).astype(np.float32)
    return img, depth, K, T


def write_store(path: Path, n_frames: int) -> None:
    img, depth, K, T = render_view([0.7, -0.5, 0.6])
    md = StoreMetadata(fps=10, env="bench", depth_unit="mm", action_space="xyz delta + gripper")
    rng = np.random.default_rng(0)
    with EpisodeWriter(path, md) as w:
        w.begin_episode("pick up the red box", task="bench")
        for _ in range(n_frames):
            obs = {"images": {"front": img}, "depths": {"front": depth}, "K_cam": {"front": K},
                   "T_world_cam": {"front": T}, "state": rng.normal(size=4).astype(np.float32)}
            w.add_frame(obs, rng.normal(size=4).astype(np.float32))
        w.end_episode(True)


def timed(fn, n: int, repeats: int) -> float:
    """Best-of-``repeats`` items per second of ``fn(n)`` after one warm-up call."""
    fn(min(n, 4))
    best = 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(n)
        best = max(best, n / (time.perf_counter() - t0))
    return best


def table_plane_timing(frames: int, repeats: int) -> dict:
    """ms per frame of ``make_point_cloud`` on two 128x128 views: fixed crop floor, table plane, plane + depth filter."""
    views = {name: render_view(eye, size=128) for name, eye in (("a", [0.7, -0.5, 0.6]), ("b", [-0.4, -0.6, 0.8]))}
    obs = {"images": {c: v[0] for c, v in views.items()}, "depths": {c: v[1] for c, v in views.items()},
           "K_cam": {c: v[2] for c, v in views.items()}, "T_world_cam": {c: v[3] for c, v in views.items()}}
    fixed = PointCloudConfig((-0.5, -0.5, 0.01), (0.5, 0.5, 0.4), voxel_size_m=0.01, max_points=1024)
    plane = PointCloudConfig((-0.5, -0.5, -0.03), (0.5, 0.5, 0.4), voxel_size_m=0.01, max_points=1024,
                             table_plane=TablePlaneConfig())
    filtered = dataclasses.replace(plane, depth_filter=DepthFilterConfig(neighbour_gap_m=0.02, median_kernel=3))
    out = {"view": "2 x 128x128 RGB-D", "table_plane": plane.table_plane.to_dict(),
           "depth_filter": filtered.depth_filter.to_dict()}
    for name, cfg in (("fixed_floor", fixed), ("table_plane", plane), ("table_plane_depth_filter", filtered)):
        rng = np.random.default_rng(0)

        def cloud(n, cfg=cfg, rng=rng):
            for _ in range(n):
                make_point_cloud(obs, cfg, rng)

        out[f"{name}_points"] = len(make_point_cloud(obs, cfg)[0])
        out[f"{name}_ms_per_frame"] = round(1000.0 / timed(cloud, frames, repeats), 2)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--out", default=None)
    ap.add_argument("--cloud-only", action="store_true",
                    help="only the two-view cloud timings (fixed floor, table plane, depth filter), no store or loader")
    args = ap.parse_args()
    torch.set_num_threads(1)
    machine = {"cpu_count": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
               "torch": torch.__version__, "loadavg_1m": round(os.getloadavg()[0], 2)}
    if args.cloud_only:
        results = {"benchmark": "preprocess", **table_plane_timing(args.frames, args.repeats),
                   "frames": args.frames, "repeats": args.repeats, "machine": machine}
        text = json.dumps(results, indent=2)
        print(text)
        if args.out:
            Path(args.out).write_text(text)
        return
    pc = PointCloudConfig((-0.5, -0.5, -0.01), (0.5, 0.5, 0.4), voxel_size_m=0.01, max_points=4096)
    layout = StateActionLayout(state=(Segment("position", 0, 3),), action=(Segment("delta", 0, 3),))
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "bench.zarr"
        write_store(root, args.frames)
        cfg = DataConfig(root=str(root), chunk_size=16, point_cloud=pc, vlm_cameras=("front",), image_size=256,
                         layout=layout, seed=0)
        ds = make_dataset(cfg, train=True)
        obs = ds.store.get_frame(0)
        n_points = len(make_point_cloud(obs, pc)[0])
        rng = np.random.default_rng(0)

        def cloud_only(n):
            for _ in range(n):
                make_point_cloud(obs, pc, rng)

        def single(n):
            for i in range(n):
                ds[i % len(ds)]

        loader_2w = torch.utils.data.DataLoader(ds, batch_size=8, num_workers=2, collate_fn=collate_samples,
                                                persistent_workers=True, shuffle=True)

        def loader(n):
            """Whole epochs through the persistent 2-worker loader (worker start-up is in the warm-up)."""
            seen = 0
            while seen < n:
                for b in loader_2w:
                    seen += len(b["offset"])

        t0 = time.perf_counter()
        results = {
            "benchmark": "preprocess",
            "view": f"1 x {SIZE}x{SIZE} RGB-D",
            "points_per_cloud": n_points,
            "point_cloud": pc.to_dict(),
            "augment": cfg.augment.__dict__,
            "make_point_cloud_fps": round(timed(cloud_only, args.frames, args.repeats), 1),
            "sample_single_process_fps": round(timed(single, args.frames, args.repeats), 1),
            "dataloader_2_workers_fps": round(timed(loader, 3 * args.frames, args.repeats), 1),
            "two_views": table_plane_timing(args.frames, args.repeats),
            "frames": args.frames,
            "repeats": args.repeats,
            "machine": machine,
        }
        results["wall_s"] = round(time.perf_counter() - t0, 1)
    text = json.dumps(results, indent=2)
    print(text)
    if args.out:
        Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
