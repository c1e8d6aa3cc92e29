"""A small real torch policy behind the server, and a script that serves it (used by the tests).

``python -m tests.serve.tiny_policy --port 0 --ready-file F`` serves :func:`make_tiny_runner` —
a seeded two-layer MLP on [state, point-cloud mean, image mean]. It is transport-test
scaffolding: the PointACT checkpoint tests use ``pointact serve`` itself.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import numpy as np
import torch

from pointact.serve import (
    CallableRunner,
    ObservationSpec,
    PolicyServer,
    RunnerInfo,
    ServeLimits,
    ServerConfig,
)

H, A, S = 4, 4, 5
CAMERA = "front"


def _cloud_summary(obs: dict) -> np.ndarray:
    """(6,) mean xyz+rgb of the ready cloud, or mean depth + camera position + mean RGB."""
    if "points" in obs:
        return obs["points"].mean(0)
    depth = obs["depths"][CAMERA]
    valid = np.isfinite(depth) & (depth > 0)
    mean_depth = depth[valid].mean() if valid.any() else 0.0
    cam_xyz = obs["T_world_cam"][CAMERA][:3, 3]
    rgb = obs["images"][CAMERA].reshape(-1, 3).mean(0) / 255.0
    return np.concatenate([[mean_depth], cam_xyz[:2], rgb]).astype(np.float32)


def make_tiny_runner(seed: int = 0) -> CallableRunner:
    gen = torch.Generator().manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(S + 6 + 3, 32), torch.nn.GELU(), torch.nn.Linear(32, H * A))
    with torch.no_grad():
        for p in net.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * 0.3)
    net.eval()

    def fn(obs: dict) -> np.ndarray:
        if obs["instruction"].startswith("slow"):
            time.sleep(0.3)
        if obs["instruction"].startswith("fail"):
            raise RuntimeError("tiny policy failed on purpose")
        if obs["instruction"].startswith("gate:"):  # hold the model until the named file exists (<= 30 s)
            gate, deadline = Path(obs["instruction"][5:]), time.monotonic() + 30
            while not gate.exists() and time.monotonic() < deadline:
                time.sleep(0.02)
        if obs["instruction"].startswith("nan"):  # a model that diverges on some input
            return np.full((H, A), np.nan, np.float32)
        img_mean = obs["images"][CAMERA].reshape(-1, 3).mean(0) / 255.0
        x = np.concatenate([obs["state"], _cloud_summary(obs), img_mean]).astype(np.float32)
        with torch.no_grad():
            return net(torch.from_numpy(x)[None]).reshape(H, A).numpy()

    spec = ObservationSpec(image_cameras=(CAMERA,), state_dim=S)
    return CallableRunner(fn, RunnerInfo("tiny_mlp", action_dim=A, chunk_size=H, n_action_steps=2), spec)


def make_observation(
    rng: np.random.Generator,
    use_points: bool = False,
    instruction: str = "push the cube",
    cameras: tuple[str, ...] = (CAMERA,),
    state_dim: int = S,
) -> dict:
    """A valid raw observation (32 x 40 views of ``cameras``), depth-based or with ready ``points``."""
    obs = {
        "images": {cam: rng.integers(0, 256, (32, 40, 3), dtype=np.uint8) for cam in cameras},
        "state": rng.normal(size=state_dim).astype(np.float32),
        "instruction": instruction,
    }
    if use_points:
        obs["points"] = rng.random((300, 6), dtype=np.float32)
        return obs
    obs.update(depths={}, K_cam={}, T_world_cam={})
    for cam in cameras:
        depth = rng.uniform(0.5, 2.0, (32, 40)).astype(np.float32)
        depth[0, :5] = 0.0
        T = np.eye(4, dtype=np.float32)
        T[:3, 3] = rng.normal(size=3)
        obs["depths"][cam] = depth
        obs["K_cam"][cam] = np.array([[40, 0, 20], [0, 40, 16], [0, 0, 1]], dtype=np.float32)
        obs["T_world_cam"][cam] = T
    return obs


def save_checkpoint(policy, directory: str | Path, cameras: tuple[str, ...] | None = None) -> Path:
    """``policy`` saved as training saves it: with its ``processor.json`` (VLM views ``cameras``,
    default the cloud's cameras); returns the directory."""
    from pointact.data.config import DataConfig
    from pointact.data.inference import InferencePolicy
    from pointact.data.processor import build_processor

    views = tuple(cameras or policy.config.point_cloud.cameras)
    InferencePolicy(policy, build_processor(policy.config, DataConfig(vlm_cameras=views))).save_pretrained(directory)
    return Path(directory)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--port", type=int, default=0)
    parser.add_argument("--ready-file", required=True)
    parser.add_argument("--api-key", default=None)
    parser.add_argument("--max-frame-bytes", type=int, default=ServeLimits().max_frame_bytes)
    parser.add_argument("--max-connections", type=int, default=16)
    parser.add_argument("--max-pixels", type=int, default=ServeLimits().max_pixels)
    parser.add_argument("--idle-timeout", type=float, default=None)
    parser.add_argument("--max-queued-frames", type=int, default=ServerConfig().max_queued_frames)
    parser.add_argument("--tracebacks", choices=("on", "off"), default="on")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(1)
    config = ServerConfig(
        host="127.0.0.1", port=args.port, api_key=args.api_key,
        limits=ServeLimits(max_frame_bytes=args.max_frame_bytes, max_pixels=args.max_pixels),
        max_connections=args.max_connections, idle_timeout_s=args.idle_timeout,
        max_queued_frames=args.max_queued_frames, send_tracebacks=args.tracebacks == "on",
    )
    PolicyServer(make_tiny_runner(), config).serve_forever(ready_file=args.ready_file)


if __name__ == "__main__":
    main()
