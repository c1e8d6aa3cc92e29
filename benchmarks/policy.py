"""Benchmark PointACT S/B/L and GR00T(arch)+Point: inference latency and train-step time.

For each model, cloud size (1k / 4k / 16k points, a voxelized synthetic tabletop) and dtype
(``fp32``; ``bf16`` = bf16 autocast, float32 weights), measures

- ``infer_ms``: ``predict_action_chunk`` in eval mode (no grad), best of ``--repeats`` after one
  warm-up (the minimum is the least contention-sensitive figure on a shared machine); ``bf16`` runs
  under ``torch.autocast("cpu", dtype=torch.bfloat16)`` with the policy's cached bf16 inference
  weights (``Policy.low_precision_weight_cache``; ``--no-bf16-cache`` measures plain autocast);
- ``train_ms``: ``forward`` + ``backward`` in train mode (no optimiser step);
- ``*_cpu_ms``: the same runs in process CPU time (with one thread: the compute itself, less
  sensitive to other processes than wall time on an oversubscribed machine);

for batches of ``--batch`` clouds (sample ``b`` has ``points - 37·b`` points, so sizes differ)

with precomputed VLM tokens (81 image + 32 text tokens of width 2048, Qwen2.5-VL-3B's), so the
numbers are the action expert's (the frozen VLM is cached per frame). It also counts the
serialized windows (patches) that one forward attends over and fits ``time = a + b·windows``
per model: the expert's cost is linear in the number of windows.

    .venv/bin/python benchmarks/policy.py --quick          # PointACT-S, 1k/4k, fp32 (~1 min)
    .venv/bin/python benchmarks/policy.py                  # full table, JSON to benchmarks/results/
    .venv/bin/python benchmarks/policy.py --omp-wait passive --models pointact_small --batch 8

Timings on a shared machine are noisy: the JSON records the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import torch

MODELS = ("pointact_small", "pointact_base", "pointact_large", "gr00t_point")


def tabletop_cloud(n_points: int, seed: int = 0, voxel_m: float = 0.01) -> tuple[torch.Tensor, torch.Tensor]:
    """``n_points`` distinct 1 cm voxels of a table (1.28 x 1.28 m) with box-shaped objects on it.

    Returns coord ``(n, 3)`` float32 metres (voxel centres) and feat ``(n, 6)`` = [xyz, rgb].
    """
    g = torch.Generator().manual_seed(seed)
    side = 128
    ij = torch.stack(torch.meshgrid(torch.arange(side), torch.arange(side), indexing="ij"), -1).reshape(-1, 2)
    height = torch.zeros(side, side, dtype=torch.long)
    for _ in range(6):
        x0, y0 = torch.randint(0, side - 20, (2,), generator=g)
        w, h = torch.randint(6, 20, (2,), generator=g)
        height[x0 : x0 + w, y0 : y0 + h] = torch.randint(3, 15, (1,), generator=g)
    cells = torch.cat([ij, height[ij[:, 0], ij[:, 1]].unsqueeze(1)], 1)
    # object sides: extra voxels below the top of raised cells
    raised = cells[cells[:, 2] > 0]
    sides = torch.cat([raised[:, :2], (raised[:, 2:] * torch.rand(len(raised), 1, generator=g)).long()], 1)
    cells = torch.unique(torch.cat([cells, sides]), dim=0)
    pick = torch.randperm(len(cells), generator=g)[:n_points]
    coord = (cells[pick].float() + 0.5) * voxel_m
    rgb = torch.rand(len(pick), 3, generator=g)
    return coord, torch.cat([coord, rgb], 1)


def make_config(name: str):
    from pointact.policy import Gr00tConfig, PointACTConfig

    common = dict(vlm=None, vlm_token_dim=2048, chunk_size=16, n_action_steps=8, state_dim=8, action_dim=7)
    if name == "gr00t_point":
        from pointact.ptv3 import PTv3Config

        # GR00T(arch)+Point with the Concerto-large encoder (6 input channels here) and a 16-layer DiT
        return Gr00tConfig(use_points="last_stage", ptv3=PTv3Config.large(in_channels=6), d_model=1024,
                           n_layers=16, n_heads=16, num_inference_steps=4, **common)
    size = name.split("_")[1]
    cfg = getattr(PointACTConfig, size)(**common)
    if cfg.ptv3.in_channels != 6:  # Large expects normals; benchmark clouds carry xyz+rgb only
        from dataclasses import replace

        cfg = getattr(PointACTConfig, size)(
            ptv3=replace(cfg.ptv3, in_channels=6), point_cloud=replace(cfg.point_cloud, features="xyz_rgb"), **common
        )
    return cfg


def count_windows(cfg, coord: torch.Tensor) -> int:
    """Serialized windows attended over by one forward of a batch-of-one cloud (all blocks)."""
    p = cfg.ptv3
    grid = torch.floor(coord / cfg.grid_size_m).long()
    stages = [(p.enc_depths[s], p.enc_patch_size[s]) for s in range(p.num_stages)]
    if getattr(cfg, "use_points", None) is None:  # PointACT: the U-Net decoder blocks too
        stages += [(p.dec_depths[s], p.dec_patch_size[s]) for s in range(p.num_stages - 1)]
    total, scale = 0, 1
    counts = []
    for s in range(p.num_stages):
        if s > 0:
            scale *= p.stride[s - 1]
        counts.append(len(torch.unique(torch.div(grid, scale, rounding_mode="floor"), dim=0)))
    counts += counts[:-1]
    for (depth, k), n in zip(stages, counts):
        total += depth * max(1, -(-n // k))
    return total


def batch_for(cfg, n_points: int, batch_size: int = 1) -> dict:
    """A collated batch of ``batch_size`` tabletop clouds (sample b: ``n_points - 37·b`` points, seed b)."""
    clouds = [tabletop_cloud(n_points - 37 * b, seed=b) for b in range(batch_size)]
    coord, feat = torch.cat([c for c, _ in clouds]), torch.cat([f for _, f in clouds])
    g = torch.Generator().manual_seed(1)
    b = batch_size
    return {
        "coord": coord, "feat": feat, "offset": torch.cumsum(torch.tensor([len(c) for c, _ in clouds]), 0),
        "state": torch.randn(b, cfg.state_dim, generator=g),
        "vlm_tokens": torch.randn(b, 113, 2048, generator=g), "vlm_mask": torch.ones(b, 113, dtype=torch.bool),
        "action": torch.randn(b, cfg.chunk_size, cfg.action_dim, generator=g),
        "action_is_pad": torch.zeros(b, cfg.chunk_size, dtype=torch.bool),
    }


def timed(fn, repeats: int, warmup: int = 1, reduce=min, cpu: bool = False) -> float | tuple[float, float]:
    """Milliseconds of ``fn()`` (``reduce`` over ``repeats`` after ``warmup``); with ``cpu`` also the
    process CPU time: ``(wall_ms, cpu_ms)``."""
    for _ in range(warmup):
        fn()
    times, cpu_times = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
        cpu_times.append(time.process_time() - c0)
    if cpu:
        return 1e3 * reduce(times), 1e3 * reduce(cpu_times)
    return 1e3 * reduce(times)


def bench(name: str, points: list[int], dtypes: list[str], modes: list[str], repeats: int,
          batch_size: int = 1, bf16_cache: bool = True) -> list[dict]:
    from pointact.policy import make_policy

    torch.manual_seed(0)
    cfg = make_config(name)
    policy = make_policy(cfg)
    policy.low_precision_weight_cache = bf16_cache
    n_params = policy.num_parameters()
    rows = []
    for n in points:
        batch = batch_for(cfg, n, batch_size)
        windows = None
        if name != "gr00t_point":  # summed over the samples of the batch
            ends = batch["offset"].tolist()
            windows = sum(count_windows(cfg, batch["coord"][s:e]) for s, e in zip([0, *ends[:-1]], ends))
        for dt in dtypes:
            ctx = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if dt == "bf16" else torch.no_grad
            row = {"model": name, "params_M": round(n_params / 1e6, 2), "points": n, "batch": batch_size,
                   "dtype": dt, "windows": windows, "load_avg": os.getloadavg()[0]}
            if "infer" in modes:
                policy.eval()

                def infer(policy=policy, batch=batch, ctx=ctx):
                    with ctx():
                        policy.predict_action_chunk(batch)

                wall, cpu = timed(infer, repeats, cpu=True)
                row["infer_ms"], row["infer_cpu_ms"] = round(wall, 1), round(cpu, 1)
            if "train" in modes:
                policy.train()

                def step(policy=policy, batch=batch, dt=dt):
                    policy.zero_grad(set_to_none=True)
                    if dt == "bf16":
                        with torch.autocast("cpu", dtype=torch.bfloat16):
                            loss, _ = policy(batch)
                    else:
                        loss, _ = policy(batch)
                    loss.backward()

                wall, cpu = timed(step, repeats, cpu=True)
                row["train_ms"], row["train_cpu_ms"] = round(wall, 1), round(cpu, 1)
            print(json.dumps(row), flush=True)
            rows.append(row)
    return rows


def window_sweep(windows: list[int], channels: int, heads: int, patch: int, repeats: int) -> list[dict]:
    """One ``PointActionBlock`` (inference) on clouds of ``w·patch`` points: time vs windows."""
    from pointact.policy import PointACTConfig
    from pointact.policy.pointact.modeling_pointact import PointActionBlock
    from pointact.ptv3 import Point

    cfg = PointACTConfig.tiny(vlm=None, vlm_token_dim=2048)
    blk = PointActionBlock(channels, heads, patch, ctx_dim=512, action_mlp_ratio=2.0, cross_mlp_ratio=1.0,
                           cross_attn=False, cross_attn_points=False, dropout=0.0).eval()
    z_a = torch.randn(1, 17, channels)
    ctx, ctx_mask = torch.randn(1, 113, 512), torch.ones(1, 113, dtype=torch.bool)
    rows = []
    for w in windows:
        coord, _ = tabletop_cloud(w * patch)
        point = Point.from_batch(coord, torch.randn(len(coord), channels), torch.tensor([len(coord)]), cfg.grid_size_m)
        point = point.serialize(("z", "z-trans", "hilbert", "hilbert-trans"))
        with torch.no_grad():
            n_win = blk.attn.layout(point).num_patches

            def run(point=point):
                with torch.no_grad():
                    blk.forward_pa(point, z_a, ctx, ctx_mask)

            ms = timed(run, repeats, warmup=1, reduce=min)
        row = {"model": f"block_C{channels}_K{patch}", "points": len(coord), "dtype": "fp32", "windows": n_win,
               "infer_ms": round(ms, 2), "params_M": 0.0, "load_avg": os.getloadavg()[0]}
        print(json.dumps(row), flush=True)
        rows.append(row)
    return rows


def linear_fit(rows: list[dict], key: str) -> dict:
    """Least-squares ``ms = a + b·windows`` per (model, dtype) with its R²."""
    out = {}
    groups: dict[tuple, list] = {}
    for r in rows:
        if r.get("windows") and key in r:
            groups.setdefault((r["model"], r["dtype"]), []).append((r["windows"], r[key]))
    for (model, dt), pts in groups.items():
        if len(pts) < 2:
            continue
        x = torch.tensor([p[0] for p in pts], dtype=torch.float64)
        y = torch.tensor([p[1] for p in pts], dtype=torch.float64)
        b = float(((x - x.mean()) * (y - y.mean())).sum() / ((x - x.mean()) ** 2).sum())
        a = float(y.mean() - b * x.mean())
        ss_res = float(((y - (a + b * x)) ** 2).sum())
        ss_tot = float(((y - y.mean()) ** 2).sum()) or 1.0
        out[f"{model}/{dt}/{key}"] = {"ms_per_window": round(b, 3), "intercept_ms": round(a, 1),
                                      "r2": round(1 - ss_res / ss_tot, 4)}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="PointACT-S, 1k/4k points, fp32, 1 repeat")
    ap.add_argument("--models", default="pointact_small,gr00t_point,pointact_base,pointact_large")
    ap.add_argument("--points", default="1024,4096,16384")
    ap.add_argument("--dtypes", default="fp32,bf16")
    ap.add_argument("--modes", default="infer,train")
    ap.add_argument("--repeats", type=int, default=1, help="timed runs after one warm-up (median)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on a loaded 2-core box)")
    ap.add_argument("--sweep-windows", default="1,2,4,8,16",
                    help="window counts of the single-block sweep ('' to skip)")
    ap.add_argument("--batch", type=int, default=1, help="clouds per batch (sizes differ by 37 points)")
    ap.add_argument("--no-bf16-cache", action="store_true",
                    help="bf16 without the policy's cached bf16 weights (plain autocast over float32 weights)")
    ap.add_argument("--omp-wait", default="default", choices=["default", "passive"],
                    help="passive: OMP_WAIT_POLICY=PASSIVE GOMP_SPINCOUNT=0 (no OpenMP busy-waiting under load)")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "policy.json"))
    args = ap.parse_args(argv)
    if args.omp_wait == "passive" and os.environ.get("OMP_WAIT_POLICY") != "PASSIVE":
        # OpenMP reads these at start-up: re-run this script with them set
        env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", "GOMP_SPINCOUNT": "0"}
        os.execve(sys.executable, [sys.executable, __file__, *(sys.argv[1:] if argv is None else argv)], env)
    if args.quick:
        args.models, args.points, args.dtypes, args.repeats = "pointact_small", "1024,4096", "fp32", 1
        args.sweep_windows = "1,2,4"
    torch.set_num_threads(args.threads)
    logging_off = os.environ.get("POINTACT_BENCH_VERBOSE") is None
    if logging_off:
        import logging

        logging.disable(logging.WARNING)
    rows = []
    for m in args.models.split(","):
        rows += bench(m, [int(p) for p in args.points.split(",")], args.dtypes.split(","),
                      args.modes.split(","), args.repeats, args.batch, not args.no_bf16_cache)
    if args.sweep_windows:
        rows += window_sweep([int(w) for w in args.sweep_windows.split(",")], 256, 8, 1024, max(args.repeats, 3))
    fits = {**linear_fit(rows, "infer_ms"), **linear_fit(rows, "train_ms")}
    result = {
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "threads": args.threads,
                    "torch": torch.__version__, "python": sys.version.split()[0],
                    "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "default")},
        "batch_size": args.batch, "bf16_weight_cache": not args.no_bf16_cache,
        "vlm_tokens": f"precomputed ({args.batch}, 113, 2048)", "rows": rows, "linear_fit": fits,
    }
    print(f"\n{'model':16s} {'params':>8s} {'points':>7s} {'dtype':>5s} {'windows':>8s} {'infer ms':>9s} "
          f"{'(cpu)':>8s} {'train ms':>9s} {'(cpu)':>8s}")
    for r in rows:
        print(f"{r['model']:16s} {r['params_M']:7.1f}M {r['points']:7d} {r['dtype']:>5s} {r['windows'] or '-':>8} "
              f"{r.get('infer_ms', '-'):>9} {r.get('infer_cpu_ms', '-'):>8} {r.get('train_ms', '-'):>9} "
              f"{r.get('train_cpu_ms', '-'):>8}")
    for k, v in fits.items():
        print(f"linear fit {k}: {v['ms_per_window']} ms/window + {v['intercept_ms']} ms (R²={v['r2']})")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
