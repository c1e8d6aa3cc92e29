"""Benchmark the pure-PyTorch PTv3 encoder on a synthetic 4096-point tabletop cloud.

Measures forward (inference: eval + no_grad) and forward+backward (train mode, mean-square loss)
time of a preset (Large by default) in float32 (``fp32``), bf16 autocast with float32 weights
(``bf16``) and bf16 autocast with the GEMM weights stored in bf16 (``bf16c``,
``model.cast_matmul_weights()``: same outputs, no per-call weight casts; inference only), for
batch sizes and thread counts, with the peak resident memory of each run. Every configuration
runs in its own subprocess so the thread count and the peak memory are clean.

    .venv/bin/python benchmarks/ptv3_encoder.py                      # full table, JSON to benchmarks/results/
    .venv/bin/python benchmarks/ptv3_encoder.py --batch 1 --threads 2 --modes fwd --repeats 3
    .venv/bin/python benchmarks/ptv3_encoder.py --compare --repeats 7    # baseline (6a69752) against this checkout

``--compare`` times the baseline implementation (``benchmarks/_baseline.py``) and the current
one interleaved in one process on the same model and cloud (fp32, batch 1, one thread by default)
and prints min / median of each and their ratio: on a shared machine only such ratios are meaningful.
A second process repeats both under the trainer's glibc malloc policy (``pointact.train.malloc``:
freed memory stays in the process; a process-wide setting), a third with mimalloc preloaded as the
``pointact`` command runs (when ``cmeel-mimalloc`` is installed), so the table shows the code's
gain, each allocator's, and "after mimalloc" / "after kept" against "before" = the step as the
``pointact`` command / a trainer started from Python (glibc) now runs it.

Prints a table and writes JSON. Timings on a shared machine are noisy: the JSON records the load
average before and after each run. On an oversubscribed machine OpenMP's spin-waiting makes 2
threads far slower than 1; ``--omp-wait passive`` (``OMP_WAIT_POLICY=PASSIVE``, ``GOMP_SPINCOUNT=0``)
avoids that.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

DTYPES = ("fp32", "bf16", "bf16c")  # bf16: autocast, fp32 weights; bf16c: autocast, bf16 GEMM weights


def tabletop_cloud(n_points: int, seed: int, voxel_m: float = 0.01):
    """Table plane (1.0 x 0.8 m) with boxes and a cylinder, voxelized at ``voxel_m``, ``n_points``
    sampled. Returns coord (n, 3) float32 metres and feat (n, 9) = [xyz, rgb, normal]."""
    import torch

    from pointact.ptv3 import grid_sample

    g = torch.Generator().manual_seed(seed)
    m = 40_000
    parts, normals, colors = [], [], []
    table = torch.rand(m, 3, generator=g) * torch.tensor([1.0, 0.8, 0.0])
    parts.append(table)
    normals.append(torch.tensor([0.0, 0.0, 1.0]).expand(m, 3))
    colors.append(torch.tensor([0.6, 0.5, 0.4]).expand(m, 3))
    for _ in range(4):
        centre = torch.rand(3, generator=g) * torch.tensor([0.8, 0.6, 0.0]) + torch.tensor([0.1, 0.1, 0.0])
        size = torch.rand(3, generator=g) * 0.12 + 0.04
        u = torch.rand(m // 4, 3, generator=g)
        face = torch.randint(0, 3, (m // 4,), generator=g)
        side = (torch.rand(m // 4, generator=g) > 0.5).float()
        u[torch.arange(m // 4), face] = side
        normal = torch.zeros(m // 4, 3)
        normal[torch.arange(m // 4), face] = side * 2 - 1
        parts.append(centre + (u - torch.tensor([0.5, 0.5, 0.0])) * size)
        normals.append(normal)
        colors.append(torch.rand(3, generator=g).expand(m // 4, 3))
    angle = torch.rand(m // 2, generator=g) * 6.2832
    height = torch.rand(m // 2, generator=g) * 0.2
    cyl = torch.stack([0.5 + 0.04 * angle.cos(), 0.4 + 0.04 * angle.sin(), height], 1)
    parts.append(cyl)
    normals.append(torch.stack([angle.cos(), angle.sin(), torch.zeros_like(angle)], 1))
    colors.append(torch.tensor([0.1, 0.3, 0.8]).expand(m // 2, 3))
    coord, normal, color = torch.cat(parts), torch.cat(normals), torch.cat(colors)
    keep, _ = grid_sample(coord, torch.tensor([coord.shape[0]]), voxel_m)
    keep = keep[torch.randperm(keep.shape[0], generator=g)[:n_points]]
    coord = coord[keep]
    return coord.float(), torch.cat([coord, color[keep], normal[keep]], 1).float()


def _worker(spec: dict) -> dict:
    import torch

    from pointact.ptv3 import Point, PointTransformerV3, PTv3Config

    torch.set_num_threads(spec["threads"])
    torch.manual_seed(0)
    cfg = getattr(PTv3Config, spec["config"])()
    model = PointTransformerV3(cfg)
    clouds = [tabletop_cloud(spec["points"], seed) for seed in range(spec["batch"])]
    coord = torch.cat([c for c, _ in clouds])
    feat = torch.cat([f for _, f in clouds])[:, : cfg.in_channels]
    offset = torch.cumsum(torch.tensor([c.shape[0] for c, _ in clouds]), 0)
    dtype = spec["dtype"]
    if dtype == "bf16c":
        model.cast_matmul_weights(torch.bfloat16)
    autocast = torch.autocast("cpu", dtype=torch.bfloat16, enabled=dtype in ("bf16", "bf16c"))
    backward = spec["mode"] == "fwd+bwd"
    model.train(backward)

    def step():
        point = Point.from_batch(coord, feat, offset, spec["grid_size"])
        if backward:
            with autocast:
                out = model(point)
            out.feat.float().square().mean().backward()
            model.zero_grad(set_to_none=True)
            return out
        with torch.no_grad(), autocast:
            return model(point)

    base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    load_before = os.getloadavg()[0]
    out = step()  # warm-up
    stages = []
    p = out
    while p is not None:
        stages.append(p.num_points)
        p = p.pooling_parent
    times = []
    for _ in range(spec["repeats"]):
        t0 = time.perf_counter()
        step()
        times.append(time.perf_counter() - t0)
    peak_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {
        **spec,
        "median_ms": 1000 * statistics.median(times),
        "min_ms": 1000 * min(times),
        "times_ms": [1000 * t for t in times],
        "peak_rss_mb": peak_rss / 1024,
        "peak_extra_mb": (peak_rss - base_rss) / 1024,
        "points_per_stage": stages[::-1],
        "params_m": sum(q.numel() for q in model.parameters()) / 1e6,
        "loadavg_before": load_before,
        "loadavg_after": os.getloadavg()[0],
    }


def _compare_worker(spec: dict) -> dict:
    """Interleaved before/after timings (``_baseline.baseline()`` vs the current code), one process."""
    import contextlib

    import torch

    sys.path.insert(0, str(Path(__file__).parent))
    from _baseline import baseline
    from pointact.ptv3 import Point, PointTransformerV3, PTv3Config
    from pointact.train.malloc import keep_freed_memory, preloaded_allocator

    if spec["malloc"] == "keep" and not keep_freed_memory():
        raise SystemExit("keep_freed_memory() did not apply (not glibc, POINTACT_MALLOC=default or MALLOC_*_ set)")
    if spec["malloc"] == "mimalloc" and preloaded_allocator() != "mimalloc":
        raise SystemExit("mimalloc is not preloaded in the mimalloc worker")
    torch.set_num_threads(spec["threads"])
    torch.manual_seed(0)
    cfg = getattr(PTv3Config, spec["config"])()
    model = PointTransformerV3(cfg)
    coord, feat = tabletop_cloud(spec["points"], 0)
    feat = feat[:, : cfg.in_channels]
    offset = torch.tensor([coord.shape[0]])
    impls = {"before": baseline, "after": contextlib.nullcontext}
    results: dict = {}
    for mode in spec["modes"]:
        backward = mode == "fwd+bwd"
        model.train(backward)

        def step(backward=backward):
            point = Point.from_batch(coord, feat, offset, spec["grid_size"])
            if backward:
                out = model(point)
                out.feat.square().mean().backward()
                model.zero_grad(set_to_none=True)
            else:
                with torch.no_grad():
                    model(point)

        times: dict[str, list[float]] = {name: [] for name in impls}
        cpu: dict[str, list[float]] = {name: [] for name in impls}
        for r in range(spec["repeats"] + 1):  # round 0 is the warm-up
            for name, impl in impls.items():
                with impl():
                    c0, t0 = time.thread_time(), time.perf_counter()
                    step()
                    dt, dc = time.perf_counter() - t0, time.thread_time() - c0
                if r:
                    times[name].append(1000 * dt)
                    cpu[name].append(1000 * dc)
        results[mode] = {
            name: {"min_ms": min(t), "median_ms": statistics.median(t), "times_ms": t,
                   "cpu_min_ms": min(cpu[name]), "cpu_times_ms": cpu[name]}
            for name, t in times.items()
        }
        if spec.get("profile") and spec["malloc"] == "default":
            from torch.profiler import ProfilerActivity, profile

            out_dir = Path(spec["profile"])
            out_dir.mkdir(parents=True, exist_ok=True)
            for name, impl in impls.items():
                with impl(), profile(activities=[ProfilerActivity.CPU]) as prof:
                    step()
                header = (f"# PTv3 {spec['config']} {mode}, {spec['points']} points, grid {spec['grid_size']}, "
                          f"{spec['threads']} thread(s) fp32, {name} (before = the code of 6a69752), torch.profiler (self CPU), "
                          f"shared machine (load {os.getloadavg()[0]:.1f})\n")
                table = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=25)
                tag = mode.replace("+", "_")
                (out_dir / f"ptv3_{spec['config']}_{tag}_{name}.txt").write_text(header + table + "\n")
    return {**spec, "results": results, "loadavg_after": os.getloadavg()[0]}


def _run_compare(args: argparse.Namespace, omp_env: dict) -> dict:
    """Worker processes, each timing "before" and "after" interleaved: one with glibc's malloc
    defaults, one with the trainer's glibc policy (:func:`pointact.train.malloc.keep_freed_memory`,
    a process setting, so it needs its own process), one with mimalloc preloaded (if installed)."""
    from pointact.train.malloc import allocator_env, mimalloc_library

    spec = dict(config=args.config, points=args.points, grid_size=args.grid_size, threads=args.threads[0],
                modes=args.modes, repeats=args.repeats, profile=str(args.profile) if args.profile else None)
    allocators = {"default": "default", "keep": "glibc"}  # worker -> POINTACT_MALLOC of its process
    if mimalloc_library() is not None:
        allocators["mimalloc"] = "mimalloc"
    runs = {}
    for malloc, choice in allocators.items():
        proc = subprocess.run(
            [sys.executable, __file__, "--compare-worker", json.dumps({**spec, "malloc": malloc})],
            capture_output=True, text=True, check=False,
            env={**allocator_env(choice), "OMP_NUM_THREADS": str(spec["threads"]), **omp_env},
        )
        if proc.returncode != 0:
            raise SystemExit(f"compare worker failed: {proc.stderr.strip()[-2000:]}")
        runs[malloc] = json.loads(proc.stdout.strip().splitlines()[-1])
    row = {**runs["default"], "malloc_keep": runs["keep"], "malloc_mimalloc": runs.get("mimalloc")}
    print(f"PTv3 {args.config}, {args.points} points, grid {args.grid_size} m, {spec['threads']} thread(s), fp32, "
          f"batch 1, before = the baseline (benchmarks/_baseline.py), interleaved, {args.repeats} repeats; "
          f"'kept': the trainer's glibc malloc policy, 'mi': mimalloc preloaded (pointact.train.malloc), "
          f"each in its own process")
    print(f"{'mode':8} {'before':>13} {'after':>13} {'after kept':>13} {'before kept':>13} {'after mi':>13}   "
          f"{'after/before':>12} {'kept/before':>11} {'mi/before':>9} {'kept/kept':>9}   (min / median ms; ratios of the min)")
    for mode, res in row["results"].items():
        b, a = res["before"], res["after"]
        kb, ka = runs["keep"]["results"][mode]["before"], runs["keep"]["results"][mode]["after"]
        res["after_kept"], res["before_kept"] = ka, kb
        res["ratio_min"] = b["min_ms"] / a["min_ms"]
        res["ratio_median"] = b["median_ms"] / a["median_ms"]
        res["ratio_cpu_min"] = b["cpu_min_ms"] / a["cpu_min_ms"]
        res["ratio_kept_min"] = b["min_ms"] / ka["min_ms"]  # as a glibc trainer runs it vs the baseline code
        res["ratio_kept_kept_min"] = kb["min_ms"] / ka["min_ms"]  # the code alone, both with the malloc policy
        mi = runs["mimalloc"]["results"][mode]["after"] if "mimalloc" in runs else None
        if mi is not None:
            res["after_mimalloc"] = mi
            res["ratio_mimalloc_min"] = b["min_ms"] / mi["min_ms"]  # as the `pointact` command runs it

        def cell(t: dict | None) -> str:
            return f"{t['min_ms']:>6.0f} / {t['median_ms']:<5.0f}" if t else f"{'-':>13}"

        mi_ratio = f"{res['ratio_mimalloc_min']:>8.2f}x" if mi is not None else f"{'-':>9}"
        print(f"{mode:8} {cell(b)} {cell(a)} {cell(ka)} {cell(kb)} {cell(mi)}   {res['ratio_min']:>11.2f}x "
              f"{res['ratio_kept_min']:>10.2f}x {mi_ratio} {res['ratio_kept_kept_min']:>8.2f}x")
    print(f"load average after: {runs['keep']['loadavg_after']:.1f} (shared machine: compare ratios, not absolute times)")
    return row




def _cpu_model() -> str:
    from pointact.cpu import cpu_model  # imports torch: kept out of the module's import

    return cpu_model()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="large", choices=["small", "base", "large"])
    parser.add_argument("--points", type=int, default=4096, help="points per cloud")
    parser.add_argument("--grid-size", type=float, default=0.01, help="encoder grid size (metres)")
    parser.add_argument("--batch", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--dtypes", nargs="+", default=list(DTYPES), choices=DTYPES)
    parser.add_argument("--modes", nargs="+", default=["fwd", "fwd+bwd"], choices=["fwd", "fwd+bwd"])
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--omp-wait", default="default", choices=["default", "passive"],
                        help="passive: OMP_WAIT_POLICY=PASSIVE, GOMP_SPINCOUNT=0 (shared machines)")
    parser.add_argument("--json", type=Path, default=Path(__file__).parent / "results" / "ptv3_encoder.json")
    parser.add_argument("--compare", action="store_true",
                        help="the baseline (6a69752) against this checkout in one process (fp32, batch 1, first --threads value)")
    parser.add_argument("--profile", type=Path, default=None,
                        help="with --compare: write torch.profiler tables of one step of each to this directory")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--compare-worker", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(_worker(json.loads(args.worker))))
        return 0
    if args.compare_worker:
        print(json.dumps(_compare_worker(json.loads(args.compare_worker))))
        return 0

    import torch

    omp_env = {"OMP_WAIT_POLICY": "PASSIVE", "GOMP_SPINCOUNT": "0"} if args.omp_wait == "passive" else {}
    if args.compare:
        row = _run_compare(args, omp_env)
        out = args.json.with_name("ptv3_encoder_compare.json")
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({"machine": {"cpu": _cpu_model(), "cpu_count": os.cpu_count(),
                                               "torch": torch.__version__}, **row}, indent=1))
        print(f"wrote {out}")
        return 0
    rows = []
    header = f"{'mode':8} {'dtype':6} {'batch':>5} {'thr':>3} {'median ms':>10} {'min ms':>9} {'peak MB':>8} {'load':>5}"
    print(f"PTv3 {args.config}, {args.points} points/cloud, grid {args.grid_size} m, torch {torch.__version__}, "
          f"{_cpu_model()}, {os.cpu_count()} CPUs, OpenMP wait {args.omp_wait}")
    print(header)
    print("-" * len(header))
    for mode in args.modes:
        for dtype in args.dtypes:
            if mode == "fwd+bwd" and dtype == "bf16c":
                continue  # training keeps fp32 master weights
            for batch in args.batch:
                for threads in args.threads:
                    spec = dict(config=args.config, points=args.points, grid_size=args.grid_size, batch=batch,
                                threads=threads, dtype=dtype, mode=mode, repeats=args.repeats,
                                omp_wait=args.omp_wait)
                    proc = subprocess.run(
                        [sys.executable, __file__, "--worker", json.dumps(spec)],
                        capture_output=True, text=True, check=False,
                        env={**os.environ, "OMP_NUM_THREADS": str(threads), **omp_env},
                    )
                    if proc.returncode != 0:
                        print(f"{mode:8} {dtype:6} {batch:>5} {threads:>3} FAILED: {proc.stderr.strip()[-300:]}")
                        continue
                    row = json.loads(proc.stdout.strip().splitlines()[-1])
                    rows.append(row)
                    print(f"{mode:8} {dtype:6} {batch:>5} {threads:>3} {row['median_ms']:>10.1f} "
                          f"{row['min_ms']:>9.1f} {row['peak_rss_mb']:>8.0f} {row['loadavg_after']:>5.1f}",
                          flush=True)
    if rows:
        print(f"points per stage (batch {rows[0]['batch']}): {rows[0]['points_per_stage']}; "
              f"{rows[0]['params_m']:.2f}M parameters")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    meta = {"cpu": _cpu_model(), "cpu_count": os.cpu_count(), "torch": torch.__version__,
            "python": platform.python_version(), "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    args.json.write_text(json.dumps({"machine": meta, "results": rows}, indent=1))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
