"""CUDA benchmark for ``benchmarks/gpu_check.sh``: PTv3 encoder, PointACT expert inference (VLM
tokens reused) and a PointACT training step on one GPU; JSON + a markdown table.

Every timing synchronises the device, after ``--warmup`` untimed runs; the figure is the median of
``--repeats`` (min also recorded). float32 runs with TF32 off (the fixture's numerics); ``bf16``
is ``torch.autocast("cuda", dtype=torch.bfloat16)``.

    .venv/bin/python benchmarks/gpu_bench.py --out-dir benchmarks/results/gpu_check
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))


def timed_cuda(fn, repeats: int, warmup: int) -> dict:
    for _ in range(warmup):
        fn()
    torch.cuda.synchronize()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        torch.cuda.synchronize()
        times.append(1000 * (time.perf_counter() - t0))
    return {"median_ms": statistics.median(times), "min_ms": min(times)}


def _autocast(dtype: str):
    return torch.autocast("cuda", dtype=torch.bfloat16, enabled=dtype == "bf16")


def bench_ptv3(args) -> list[dict]:
    from pointact.ptv3 import Point, PointTransformerV3, PTv3Config
    from ptv3_encoder import tabletop_cloud

    torch.manual_seed(0)
    cfg = PTv3Config.large()
    model = PointTransformerV3(cfg).cuda()
    rows = []
    for batch in (1, 8):
        clouds = [tabletop_cloud(4096, seed) for seed in range(batch)]
        coord = torch.cat([c for c, _ in clouds]).cuda()
        feat = torch.cat([f for _, f in clouds])[:, : cfg.in_channels].cuda()
        offset = torch.cumsum(torch.tensor([len(c) for c, _ in clouds]), 0).cuda()
        for dtype in ("fp32", "bf16"):
            def fwd(dtype=dtype, coord=coord, feat=feat, offset=offset, model=model):
                model.eval()
                with torch.no_grad(), _autocast(dtype):
                    model(Point.from_batch(coord, feat, offset, 0.01))

            def fwd_bwd(dtype=dtype, coord=coord, feat=feat, offset=offset, model=model):
                model.train()
                with _autocast(dtype):
                    out = model(Point.from_batch(coord, feat, offset, 0.01))
                out.feat.float().square().mean().backward()
                model.zero_grad(set_to_none=True)

            for mode, fn in (("fwd", fwd), ("fwd+bwd", fwd_bwd)):
                torch.cuda.reset_peak_memory_stats()
                row = {"bench": "ptv3_large", "points": 4096, "batch": batch, "dtype": dtype, "mode": mode,
                       **timed_cuda(fn, args.repeats, args.warmup),
                       "peak_mib": torch.cuda.max_memory_allocated() / 2**20}
                print(json.dumps(row), flush=True)
                rows.append(row)
    return rows


def bench_policy(args) -> list[dict]:
    rows = []
    for name in ("pointact_small", "pointact_large"):
        rows += _bench_one_policy(name, args)
        torch.cuda.empty_cache()
    return rows


def _bench_one_policy(name: str, args) -> list[dict]:
    """Expert inference with reused VLM tokens (fp32, bf16) and one bf16 AdamW training step."""
    from pointact.policy import make_policy
    from pointact.train.config import OptimConfig
    from pointact.train.optim import build_optimizer
    from policy import batch_for, make_config

    torch.manual_seed(0)
    cfg = make_config(name)
    policy = make_policy(cfg).cuda()
    batch = {k: (v.cuda() if isinstance(v, torch.Tensor) else v) for k, v in batch_for(cfg, 4096, 1).items()}
    rows = []
    for dtype in ("fp32", "bf16"):
        def infer(dtype=dtype):
            policy.eval()
            with _autocast(dtype):
                policy.predict_action_chunk(batch)

        r = timed_cuda(infer, args.repeats, args.warmup)
        row = {"bench": name, "points": 4096, "batch": 1, "dtype": dtype, "mode": "infer (VLM tokens reused)",
               **r, "hz": 1000 / r["median_ms"]}
        print(json.dumps(row), flush=True)
        rows.append(row)
    optimizer = build_optimizer(policy, OptimConfig())

    def step():
        policy.train()
        with _autocast("bf16"):
            loss, _ = policy(batch)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)

    r = timed_cuda(step, args.repeats, args.warmup)
    row = {"bench": name, "points": 4096, "batch": 1, "dtype": "bf16", "mode": "train step (AdamW)", **r,
           "hz": 1000 / r["median_ms"]}
    print(json.dumps(row), flush=True)
    rows.append(row)
    return rows


def markdown(rows: list[dict], device: str) -> str:
    lines = [f"GPU check on {device}, torch {torch.__version__} (median / min ms of the timed runs)", "",
             "| bench | points x batch | dtype | mode | median ms | min ms | Hz | peak MiB |",
             "| --- | ---: | --- | --- | ---: | ---: | ---: | ---: |"]
    for r in rows:
        hz = f"{r['hz']:.1f}" if "hz" in r else ""
        peak = f"{r['peak_mib']:.0f}" if "peak_mib" in r else ""
        lines.append(f"| {r['bench']} | {r['points']} x {r['batch']} | {r['dtype']} | {r['mode']} | "
                     f"{r['median_ms']:.1f} | {r['min_ms']:.1f} | {hz} | {peak} |")
    return "\n".join(lines) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out-dir", type=Path, default=Path(__file__).parent / "results" / "gpu_check")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--benches", nargs="+", default=["ptv3", "policy"], choices=["ptv3", "policy"])
    args = parser.parse_args()
    if not torch.cuda.is_available():
        print("no CUDA device: gpu_bench.py needs one", file=sys.stderr)
        return 2
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    device = torch.cuda.get_device_name(0)
    rows = []
    if "ptv3" in args.benches:
        rows += bench_ptv3(args)
    if "policy" in args.benches:
        rows += bench_policy(args)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    (args.out_dir / "gpu_bench.json").write_text(json.dumps({"device": device, "torch": torch.__version__,
                                                             "rows": rows}, indent=1))
    (args.out_dir / "gpu_bench.md").write_text(markdown(rows, device))
    print(markdown(rows, device))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
