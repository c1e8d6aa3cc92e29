"""End-to-end serving latency vs in-process inference for PointACT tiny / S / L on this machine.

For each config: build the policy (random weights, the offline tiny Qwen2.5-VL unless
``--vlm-path`` names a local Qwen2.5-VL directory), save a checkpoint, then time

- ``in_process``: ``PolicyCheckpointRunner.infer`` on a validated observation (point cloud from
  depth + ``predict_action_chunk``), in this process, in one worker thread as the server runs it;
- ``served``: the same observation through ``pointact serve`` in a child process on 127.0.0.1 and
  ``pointact.client.WebsocketClientPolicy`` (encode, send, validate, infer, encode, receive, decode).

``overhead_ms = served - server-side infer_ms`` per request is the protocol cost. In-process
and served requests alternate (same machine load for both); warm-up requests are excluded; timings are wall-clock (``time.perf_counter``, CUDA synchronised by the
runner on GPU). Prints a markdown table and writes JSON (``--out``).

    .venv/bin/python benchmarks/serve.py                       # short default run
    .venv/bin/python benchmarks/serve.py --configs tiny --requests 100
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import gc
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

CAMERA = "front"
STATE_DIM, ACTION_DIM = 8, 7


def make_observation(rng: np.random.Generator, height: int, width: int) -> dict:
    """A table-top-like RGB-D frame: a plane 0.8 m away with a few boxes, OpenCV camera."""
    depth = np.full((height, width), 0.8, np.float32)
    for _ in range(4):
        r, c = rng.integers(0, height - height // 4), rng.integers(0, width - width // 4)
        depth[r : r + height // 5, c : c + width // 5] = rng.uniform(0.55, 0.75)
    depth += rng.normal(0, 0.002, depth.shape).astype(np.float32)
    f = 0.5 * height / np.tan(np.deg2rad(45) / 2)
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], np.float32)
    return {
        "images": {CAMERA: rng.integers(0, 256, (height, width, 3), dtype=np.uint8)},
        "depths": {CAMERA: depth},
        "K_cam": {CAMERA: K},
        "T_world_cam": {CAMERA: np.eye(4, dtype=np.float32)},
        "state": rng.normal(size=STATE_DIM).astype(np.float32),
        "instruction": "put the red block in the drawer",
    }


def build_config(name: str, max_points: int, vlm_path: str | None):
    from pointact.geometry import PointCloudConfig
    from pointact.policy import PointACTConfig

    preset = {"tiny": PointACTConfig.tiny, "S": PointACTConfig.small, "L": PointACTConfig.large}[name]
    default_pc = preset(state_dim=STATE_DIM, action_dim=ACTION_DIM).point_cloud or PointCloudConfig()
    pc = dataclasses.replace(default_pc, cameras=(CAMERA,), max_points=max_points, workspace_min=None, workspace_max=None)
    kw = {"state_dim": STATE_DIM, "action_dim": ACTION_DIM, "point_cloud": pc}
    if vlm_path:
        from pointact.vlm import VLMConfig

        kw["vlm"] = VLMConfig(model_path=vlm_path)
    return preset(**kw)


def stats_ms(values: list[float]) -> dict:
    arr = np.asarray(values, dtype=np.float64)
    return {"p50_ms": float(np.percentile(arr, 50)), "p95_ms": float(np.percentile(arr, 95)),
            "mean_ms": float(arr.mean()), "hz": float(1e3 / arr.mean()), "n": len(values)}


def bench_config(name: str, args, workdir: Path) -> dict:
    import torch

    from pointact.client import WebsocketClientPolicy, packb
    from pointact.data.config import DataConfig
    from pointact.data.inference import InferencePolicy
    from pointact.data.processor import build_processor
    from pointact.policy import make_policy
    from pointact.serve import validate_observation
    from pointact.serve.policy_runner import PolicyCheckpointRunner
    from pointact.serve.process import ServerProcess, python_module_argv

    n_req = args.requests if name == "tiny" else args.requests_big
    torch.manual_seed(0)
    cfg = build_config(name, args.points, args.vlm_path)
    policy = make_policy(cfg)
    n_params = policy.num_parameters(trainable_only=True)
    ckpt = workdir / f"ckpt-{name}"
    InferencePolicy(policy, build_processor(cfg, DataConfig(vlm_cameras=(CAMERA,)))).save_pretrained(ckpt)
    del policy
    gc.collect()

    rng = np.random.default_rng(0)
    obs = make_observation(rng, args.height, args.width)

    runner = PolicyCheckpointRunner(InferencePolicy.from_checkpoint(ckpt, device=args.device))
    clean = validate_observation(obs, runner.spec)
    n_points = _n_points(clean, runner)

    def in_process(r=runner) -> tuple[float, float]:
        start = time.perf_counter()
        out = r.infer(clean)
        return (time.perf_counter() - start) * 1e3, out["policy_timing"]["predict_ms"]

    argv = python_module_argv("pointact.cli.main", "serve", str(ckpt), "--port", "0", "--device", args.device,
                              "--threads", str(args.threads))
    in_proc, predict, e2e, server_infer = [], [], [], []
    # In-process and served requests alternate, so both see the same machine load; the in-process
    # runner works in one worker thread, as the server does.
    with (
        concurrent.futures.ThreadPoolExecutor(max_workers=1) as worker,
        ServerProcess(argv, ready_timeout_s=600) as srv,
        WebsocketClientPolicy("127.0.0.1", srv.port, wait_timeout_s=30) as client,
    ):
        for i in range(args.warmup + n_req):
            wall_ms, predict_ms = worker.submit(in_process).result()
            start = time.perf_counter()
            reply = client.infer(obs, timeout_s=600)
            served_ms = (time.perf_counter() - start) * 1e3
            if i >= args.warmup:
                in_proc.append(wall_ms)
                predict.append(predict_ms)
                e2e.append(served_ms)
                server_infer.append(reply["server_timing"]["infer_ms"])
    del runner, in_process
    gc.collect()
    overhead = [a - b for a, b in zip(e2e, server_infer)]
    return {
        "config": name, "trainable_params_M": n_params / 1e6, "points": n_points,
        "image_hw": [args.height, args.width], "frame_bytes": len(packb(obs)),
        "in_process": stats_ms(in_proc), "in_process_predict_only": stats_ms(predict),
        "served": stats_ms(e2e), "server_infer": stats_ms(server_infer), "protocol_overhead": stats_ms(overhead),
    }


def _n_points(clean: dict, runner) -> int:
    return int(runner.make_batch(clean)["coord"].shape[0])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--configs", default="tiny,S,L", help="comma-separated: tiny, S, L")
    parser.add_argument("--requests", type=int, default=20, help="timed requests for tiny")
    parser.add_argument("--requests-big", type=int, default=3, help="timed requests for S and L")
    parser.add_argument("--warmup", type=int, default=1, help="untimed requests first (>= 1)")
    parser.add_argument("--points", type=int, default=4096, help="max points per cloud (the paper: 4096)")
    parser.add_argument("--height", type=int, default=120)
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads, both in-process and served")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--vlm-path", default=None, help="local Qwen2.5-VL directory (default: the tiny random build)")
    parser.add_argument("--out", default=None, help="write the JSON results here")
    args = parser.parse_args()
    if args.warmup < 1 or args.requests < 1 or args.requests_big < 1:
        parser.error("--warmup, --requests and --requests-big must be >= 1")
    names = [c.strip() for c in args.configs.split(",") if c.strip()]
    unknown = sorted(set(names) - {"tiny", "S", "L"})
    if unknown:
        parser.error(f"unknown configs {unknown}; choose from tiny, S, L")

    import torch

    torch.set_num_threads(args.threads)
    machine = {
        "cpu": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(), "threads": args.threads,
        "load_avg_1m": os.getloadavg()[0], "device": args.device, "torch": torch.__version__,
        "vlm": args.vlm_path or "tiny random Qwen2.5-VL (offline build)", "python": sys.version.split()[0],
    }
    results = []
    with tempfile.TemporaryDirectory(prefix="pointact-bench-serve-") as tmp:
        for name in names:
            row = bench_config(name, args, Path(tmp))
            results.append(row)
            print(f"{name}: done", file=sys.stderr, flush=True)
    machine["load_avg_1m_end"] = os.getloadavg()[0]
    report = {"benchmark": "serve", "machine": machine, "results": results}

    print(f"\nmachine: {json.dumps(machine)}")
    print("| config | params (M) | points | in-process p50 / p95 (ms) | served p50 / p95 (ms) | served Hz | protocol overhead p50 (ms) | frame (KiB) |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in results:
        ip, sv, ov = r["in_process"], r["served"], r["protocol_overhead"]
        print(f"| {r['config']} | {r['trainable_params_M']:.1f} | {r['points']} | {ip['p50_ms']:.1f} / {ip['p95_ms']:.1f} | "
              f"{sv['p50_ms']:.1f} / {sv['p95_ms']:.1f} | {sv['hz']:.2f} | {ov['p50_ms']:.2f} | {r['frame_bytes'] / 1024:.0f} |")
    if args.out:
        Path(args.out).write_text(json.dumps(report, indent=2))
    else:
        print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
