"""Inference cost of EO1 (flow matching inside the LLM) vs PointACT at the same VLM width, on CPU.

Both policies sit on one Qwen2.5-VL built from a config with random weights (the offline tiny
build at the chosen width / depth; no download). Per prediction of an H-step chunk:

- ``prefix_ms``: EO1's ViT + LLM pass over ``[prompt; state]`` (run once, its keys/values kept);
- ``step_ms``: one EO1 Euler step = the H action tokens through the LLM against the prefix cache;
- ``step_nocache_ms``: the same step recomputing the prefix (what the cache saves);
- ``eo1_total_ms``: ``predict_action_chunk`` with ``--steps`` Euler steps;
- ``vlm_ms``: PointACT's frozen-VLM encode of the same prompt (ViT + LLM, no action tokens);
- ``expert_ms``: PointACT's action expert on a ``--points`` tabletop cloud (one pass: regression,
  no denoising loop), and ``pointact_total_ms`` = ``predict_action_chunk``.

The printed ratio ``eo1_total / pointact_total`` is the quantity behind the paper's 6.7 Hz vs
3.8 Hz (PointACT vs EO1, RLBench, H100). Best of ``--repeats`` after one warm-up, wall time, one
thread by default; the JSON records the load average (a shared machine makes every figure noisy).

    .venv/bin/python benchmarks/eo1_inference.py                     # width 1024, 4 LLM layers (~2 min)
    .venv/bin/python benchmarks/eo1_inference.py --width 2048 --layers 36 --heads 16   # Qwen2.5-VL-3B's LLM
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

logger = logging.getLogger("eo1_inference")


def best_ms(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1e3)
    return min(times)


def measure_eo1(cfg, batch: dict, args: argparse.Namespace) -> dict[str, float]:
    """EO1's prefix pass, one cached / uncached Euler step and the whole prediction (ms)."""
    from pointact.policy import make_policy

    eo1 = make_policy(cfg).eval()

    def prefix():
        p = eo1.build_prefix(eo1.build_context(batch))
        return p, eo1.prefix_cache(p)

    p, cache = prefix()
    h = cfg.chunk_size
    x, tau = torch.randn(1, h, cfg.action_dim), torch.zeros(1)
    rows, pos = eo1._action_rows(p.valid, h), eo1._action_positions(p, h)
    return {
        "prefix_tokens": int(p.valid.sum()),
        "eo1_trainable_M": eo1.num_parameters() / 1e6,
        "prefix_ms": best_ms(prefix, args.repeats),
        "step_ms": best_ms(lambda: eo1.velocity_cached(cache, rows, pos, x, tau), args.repeats),
        "step_nocache_ms": best_ms(lambda: eo1.velocity_full(p, x, tau), args.repeats),
        "eo1_total_ms": best_ms(lambda: eo1.predict_action_chunk(batch), args.repeats),
    }


def measure_pointact(cfg, batch: dict, args: argparse.Namespace) -> dict[str, float]:
    """PointACT's frozen-VLM encode, its expert pass and the whole prediction (ms)."""
    from pointact.policy import make_policy

    pointact = make_policy(cfg).eval()
    ctx = pointact.build_context(batch)
    return {
        "pointact_trainable_M": pointact.num_parameters() / 1e6,
        "vlm_ms": best_ms(lambda: pointact.encode_vlm(batch), args.repeats),
        "expert_ms": best_ms(lambda: pointact.predict_normalized(ctx), args.repeats),
        "pointact_total_ms": best_ms(lambda: pointact.predict_action_chunk(batch), args.repeats),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=1024, help="LLM hidden size (Qwen2.5-VL-3B: 2048)")
    ap.add_argument("--layers", type=int, default=4, help="LLM decoder layers (Qwen2.5-VL-3B: 36)")
    ap.add_argument("--heads", type=int, default=8, help="attention heads (head dim = width / heads; 3B: 16)")
    ap.add_argument("--kv-heads", type=int, default=2, help="key/value heads (3B: 2)")
    ap.add_argument("--chunk", type=int, default=16, help="H, actions per chunk (LIBERO: 16)")
    ap.add_argument("--steps", type=int, default=10, help="EO1 Euler steps")
    ap.add_argument("--points", type=int, default=1024, help="PointACT cloud size")
    ap.add_argument("--pointact-size", default="small", choices=["small", "base", "large"])
    ap.add_argument("--image-size", type=int, default=252, help="view side in pixels (252 -> 81 image tokens)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default="benchmarks/results/eo1_inference.json")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    from pointact.policy import EO1Config, PointACTConfig
    from pointact.vlm import VLMConfig, ensure_tiny_qwen25vl
    from pointact.vlm.config import TinyQwenConfig
    from pointact.vlm.tiny import default_tiny_dir
    from policy import tabletop_cloud

    tiny = TinyQwenConfig(hidden_size=args.width, intermediate_size=int(args.width * 5.375),  # 3B: 2048 -> 11008
                          num_hidden_layers=args.layers, num_attention_heads=args.heads,
                          num_key_value_heads=args.kv_heads)
    vlm_dir = default_tiny_dir().parent / f"bench-qwen2.5-vl-w{args.width}-l{args.layers}-h{args.heads}-kv{args.kv_heads}"
    ensure_tiny_qwen25vl(vlm_dir, tiny)
    common = {"chunk_size": args.chunk, "n_action_steps": min(8, args.chunk), "state_dim": 8, "action_dim": 7}

    def vlm(freeze: bool) -> VLMConfig:
        return VLMConfig(model_path="tiny", tiny_dir=str(vlm_dir), tiny=tiny, dtype="float32",
                         image_size=args.image_size, freeze=freeze)

    rng = np.random.default_rng(0)
    coord, feat = tabletop_cloud(args.points)
    batch = {
        "state": torch.randn(1, 8),
        "images": [[rng.integers(0, 255, (args.image_size, args.image_size, 3), dtype=np.uint8)]],
        "instruction": ["put the red block on the blue plate"],
        "coord": coord, "feat": feat, "offset": torch.tensor([len(coord)]),
    }
    res: dict[str, float] = {}
    with torch.no_grad():
        res.update(measure_eo1(EO1Config(vlm=vlm(False), num_inference_steps=args.steps, **common), batch, args))
        pa_cfg = getattr(PointACTConfig, args.pointact_size)(vlm=vlm(True), **common)
        if pa_cfg.ptv3.in_channels != 6:  # the benchmark cloud has xyz + rgb
            from dataclasses import replace

            from pointact.geometry import PointCloudConfig

            pa_cfg = replace(pa_cfg, ptv3=replace(pa_cfg.ptv3, in_channels=6), point_cloud=PointCloudConfig())
        res.update(measure_pointact(pa_cfg, batch, args))
    res["eo1_over_pointact"] = res["eo1_total_ms"] / res["pointact_total_ms"]
    res["eo1_action_part_ms"] = res["eo1_total_ms"] - res["prefix_ms"]
    record = {"args": vars(args), "results": res, "torch": torch.__version__, "cpu": platform.processor() or platform.machine(),
              "load_avg": os.getloadavg(), "time": time.strftime("%Y-%m-%d %H:%M:%S")}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(record, indent=2))
    logger.info("width %d, %d LLM layers, H=%d, %d Euler steps, %d prefix tokens, PointACT-%s on %d points",
                args.width, args.layers, args.chunk, args.steps, res["prefix_tokens"], args.pointact_size, args.points)
    for k, v in res.items():
        logger.info("  %-22s %10.1f", k, v)
    logger.info("-> %s", out)


if __name__ == "__main__":
    main()
