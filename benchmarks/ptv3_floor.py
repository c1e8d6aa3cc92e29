"""How far PTv3's CPU step is from this machine's arithmetic floor (how much a faster implementation could still gain).

For PTv3 Large on the 4096-point tabletop cloud of ``ptv3_encoder.py`` (grid 0.01, fp32, one
thread, the trainer's malloc policy) this measures, in one process:

- the GEMM peak of this CPU: the best of a few ``2048 x 2048 x 2048`` float32 ``mm``, operands in
  cache (an upper bound for every GEMM of the model);
- a forward (and forward+backward) under ``torch.profiler`` with FLOP counts: the FLOPs and the
  self time of the GEMMs (``mm`` / ``addmm``), of the attention kernels (``scaled_dot_product``
  flash, the fastest CPU kernel for these windows: the math backend and hand-written bmm +
  softmax are 1.7-9x slower on the same windows), and of everything else;

and prints ``floor = GEMM FLOPs / peak + attention kernel time``: the step's time if its GEMMs ran
at the peak and nothing else (normalisations, GELU, gathers, scatters, serialization, allocation)
cost anything. ``best speed-up`` = measured step / floor bounds what any rewrite that keeps the
same arithmetic (fp32, the same FLOPs) can gain here.

    .venv/bin/python benchmarks/ptv3_floor.py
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

GEMMS = ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm")


def gemm_peak_gflops(size: int = 2048, repeats: int = 5) -> float:
    a, b = torch.randn(size, size), torch.randn(size, size)
    torch.mm(a, b)
    best = min(_timed(lambda: torch.mm(a, b)) for _ in range(repeats))
    return 2 * size**3 / best / 1e9


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def profile_step(step, repeats: int) -> dict:
    from torch.profiler import ProfilerActivity, profile

    step()  # warm-up
    times = [_timed(step) for _ in range(repeats)]
    with profile(activities=[ProfilerActivity.CPU], with_flops=True) as prof:
        step()
    gemm_ms = gemm_gflop = attn_ms = total_ms = 0.0
    for e in prof.key_averages():
        total_ms += e.self_cpu_time_total / 1e3
        if e.key in GEMMS:
            gemm_ms += e.self_cpu_time_total / 1e3
            gemm_gflop += (e.flops or 0) / 1e9
        elif "scaled_dot_product" in e.key:
            attn_ms += e.self_cpu_time_total / 1e3
    return {"min_ms": 1000 * min(times), "median_ms": 1000 * statistics.median(times), "profiled_ms": total_ms,
            "gemm_ms": gemm_ms, "gemm_gflop": gemm_gflop, "attention_ms": attn_ms,
            "other_ms": total_ms - gemm_ms - attn_ms}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="large")
    ap.add_argument("--points", type=int, default=4096)
    ap.add_argument("--grid-size", type=float, default=0.01)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", type=Path, default=Path(__file__).parent / "results" / "ptv3_floor.json")
    args = ap.parse_args()

    from pointact.ptv3 import Point, PointTransformerV3, PTv3Config
    from pointact.train.malloc import keep_freed_memory
    from ptv3_encoder import tabletop_cloud

    keep_freed_memory()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    peak = gemm_peak_gflops()
    cfg = getattr(PTv3Config, args.config)()
    model = PointTransformerV3(cfg)
    coord, feat = tabletop_cloud(args.points, 0)
    feat, offset = feat[:, : cfg.in_channels], torch.tensor([coord.shape[0]])

    def forward():
        with torch.no_grad():
            model(Point.from_batch(coord, feat, offset, args.grid_size))

    def forward_backward():
        model(Point.from_batch(coord, feat, offset, args.grid_size)).feat.square().mean().backward()
        model.zero_grad(set_to_none=True)

    rows = {}
    model.eval()
    rows["fwd"] = profile_step(forward, args.repeats)
    model.train()
    rows["fwd+bwd"] = profile_step(forward_backward, args.repeats)
    print(f"PTv3 {args.config}, {args.points} points, grid {args.grid_size} m, 1 thread fp32, the trainer's malloc "
          f"policy; GEMM peak of this CPU {peak:.0f} GFLOP/s (2048^3 mm, in cache)")
    print(f"{'mode':8} {'step ms':>8} {'GEMM GFLOP':>11} {'GEMM ms':>8} {'GFLOP/s':>8} {'attention ms':>13} "
          f"{'other ms':>9} {'floor ms':>9} {'best speed-up':>14}")
    for mode, r in rows.items():
        r["gemm_floor_ms"] = 1000 * r["gemm_gflop"] / peak
        r["floor_ms"] = r["gemm_floor_ms"] + r["attention_ms"]
        r["best_speedup"] = r["min_ms"] / r["floor_ms"]
        print(f"{mode:8} {r['min_ms']:>8.0f} {r['gemm_gflop']:>11.1f} {r['gemm_ms']:>8.0f} "
              f"{1000 * r['gemm_gflop'] / r['gemm_ms']:>8.0f} {r['attention_ms']:>13.0f} {r['other_ms']:>9.0f} "
              f"{r['floor_ms']:>9.0f} {r['best_speedup']:>13.2f}x")
    print("floor = GEMM FLOPs at the peak + the attention kernels as measured, everything else free; "
          "profiled times include the profiler's overhead")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"config": args.config, "points": args.points, "grid_size": args.grid_size,
                                     "gemm_peak_gflops": peak, "rows": rows}, indent=2))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
