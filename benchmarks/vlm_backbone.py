"""Per-frame latency and peak memory of the frozen VLM backbone, and of a feature-cache hit.

Runs every (model, dtype) case in a fresh subprocess so that its peak resident memory (VmHWM)
is its own. Default: the offline tiny build (random weights). With ``--model-path`` a local
Qwen2.5-VL directory (e.g. Qwen2.5-VL-3B-Instruct) is measured too.

    .venv/bin/python benchmarks/vlm_backbone.py --repeats 5
    .venv/bin/python benchmarks/vlm_backbone.py --model-path /data/Qwen2.5-VL-3B-Instruct --dtypes bfloat16 float32

Prints one JSON object (also written to ``--out`` if given).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import tempfile
import time


def _peak_rss_mib() -> float | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def _case(args: dict, queue) -> None:
    import numpy as np
    import torch

    t_import = time.perf_counter()
    from transformers import AutoTokenizer, Qwen2_5_VLForConditionalGeneration  # noqa: F401  (import cost)

    from pointact.vlm import VLMConfig, VLMFeatureCache, build_vlm_backbone

    import_s = time.perf_counter() - t_import
    if args["threads"]:
        torch.set_num_threads(args["threads"])
    t0 = time.perf_counter()
    cfg = VLMConfig(model_path=args["model_path"], dtype=args["dtype"], image_size=args["image_size"])
    backbone = build_vlm_backbone(cfg)
    device = args["device"]
    backbone.to(device)
    build_s = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    images = [
        [rng.integers(0, 256, size=(480, 640, 3), dtype=np.uint8) for _ in range(args["views"])]
        for _ in range(args["batch"])
    ]
    texts = ["pick up the red block and put it in the top drawer"] * args["batch"]

    def sync() -> None:
        if device.startswith("cuda"):
            torch.cuda.synchronize()

    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    for _ in range(args["warmup"]):
        backbone.encode(images, texts)
    sync()
    times = []
    for _ in range(args["repeats"]):
        t = time.perf_counter()
        _, mask = backbone.encode(images, texts)
        sync()
        times.append(time.perf_counter() - t)
    with tempfile.TemporaryDirectory() as tmp:
        cache = VLMFeatureCache(tmp, backbone)
        cache.encode(images, texts)
        hit_times = []
        for _ in range(args["repeats"]):
            t = time.perf_counter()
            cache.encode(images, texts)
            hit_times.append(time.perf_counter() - t)
    n = args["batch"]
    result = {
        "model_path": args["model_path"],
        "dtype": args["dtype"],
        "device": device,
        "threads": torch.get_num_threads(),
        "batch": n,
        "views_per_frame": args["views"],
        "tokens_per_frame": int(mask.sum(1).float().mean()),
        "hidden_size": backbone.hidden_size,
        "llm_layers": backbone.num_layers,
        "import_s": round(import_s, 3),
        "build_s": round(build_s, 3),
        "encode_s_per_frame_median": round(sorted(times)[len(times) // 2] / n, 5),
        "encode_s_per_frame_min": round(min(times) / n, 5),
        "cache_hit_s_per_frame_median": round(sorted(hit_times)[len(hit_times) // 2] / n, 6),
        "cache_bytes_per_frame": int(mask.sum(1).float().mean()) * backbone.hidden_size * 4,
        "peak_rss_mib": _peak_rss_mib(),
    }
    if device.startswith("cuda"):
        result["peak_cuda_mib"] = round(torch.cuda.max_memory_allocated() / 2**20, 1)
    queue.put(result)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--model-path", default=None, help="local Qwen2.5-VL directory (measured after 'tiny')"
    )
    parser.add_argument(
        "--dtypes", nargs="+", default=["bfloat16", "float32"], choices=["bfloat16", "float32"]
    )
    parser.add_argument("--skip-tiny", action="store_true", help="measure only --model-path")
    parser.add_argument("--batch", type=int, default=1, help="frames per encode call")
    parser.add_argument("--views", type=int, default=1, help="camera views per frame")
    parser.add_argument("--image-size", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch default)")
    parser.add_argument("--device", default="cpu", help="cpu or cuda[:i]")
    parser.add_argument("--out", default=None, help="also write the JSON here")
    args = parser.parse_args()

    models = ([] if args.skip_tiny else ["tiny"]) + ([args.model_path] if args.model_path else [])
    if not models:
        parser.error("nothing to measure: drop --skip-tiny or give --model-path")
    ctx = mp.get_context("spawn")
    results = []
    for model_path in models:
        for dtype in args.dtypes:
            queue = ctx.Queue()
            case = {
                "model_path": model_path,
                "dtype": dtype,
                "batch": args.batch,
                "views": args.views,
                "image_size": args.image_size,
                "repeats": args.repeats,
                "warmup": args.warmup,
                "threads": args.threads,
                "device": args.device,
            }
            proc = ctx.Process(target=_case, args=(case, queue))
            proc.start()
            proc.join()
            if proc.exitcode != 0:
                results.append({**case, "error": f"subprocess exited with {proc.exitcode}"})
                continue
            results.append(queue.get())
            print(json.dumps(results[-1]), flush=True)
    report = {
        "benchmark": "vlm_backbone",
        "machine": {
            "cpu_count": os.cpu_count(),
            "platform": platform.platform(),
            "load_avg": os.getloadavg(),
        },
        "results": results,
    }
    text = json.dumps(report, indent=2)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
