"""Training-step throughput, the baseline (``_baseline.py``) against the current code, interleaved in one process.

Cases (``--cases``):

- ``demo``: the ``metaworld_demo`` experiment's training step (its policy config, optimiser
  settings, fp32, batch 16, clouds of <= 256 points at 1 cm of the demo's size, the tiny VLM's
  cached tokens (35 x 64); with ``--store``, real batches of the demo's trainer instead), with the
  compute threads the trainer's thread policy picks for the experiment (cores - its one data worker);
- ``keyframe``: the ``metaworld_demo_keyframe`` step (the same small PointACT and clouds with the
  point-anchored classification head, 100 position bins, H = 1, keyframe targets next to a cloud
  point), threads as ``demo``; the row also times the current code with only the head's old loss
  (``dense head``), so the head's share of the ratio is visible;
- ``demo_warm``: the ``demo`` step as the trainer runs it after the first pass over the data, when
  its one data worker serves every sample from the frame cache and the trainer computes on the
  worker's core too (:func:`pointact.train.threads.warm_cache_threads`: 2 threads on 2 cores);
  "before" keeps the baseline's single compute thread;
- ``small4k``: PointACT-S on one 4096-point tabletop cloud with precomputed VLM tokens of the 3B
  width (113 x 2048), fp32, ``--threads`` threads (default 2).

A step is what the trainer does per optimiser step: forward, backward, gradient clipping and the
AdamW step. "before" runs the baseline implementations (``benchmarks/_baseline.py``), "after"
the current code (fused AdamW where the trainer fuses it; "before": torch's per-tensor AdamW loop),
each on the same batch of a round (``--store``: real batches of the demo's trainer, taken in turn),
alternating on the same policy and batch, ``--repeats`` rounds after a warm-up;
the table gives the min (and median) step time, steps/s and the ratio. On a shared machine only
ratios from one run mean something. ``--profile DIR`` also writes ``torch.profiler`` tables
(``<case>_<before|after>.txt``).

``--allocators``: the same cases under each memory allocator (:mod:`pointact.train.malloc`), one
child process per case and allocator (an allocator is process-wide), alternating over
``--rounds``: glibc's defaults (how the baseline trainer ran), glibc with the trainer's mallopt
settings, and mimalloc preloaded as the ``pointact`` command runs (``MIMALLOC_PURGE_DELAY=-1``). The
table gives each one's before / after step (min over rounds of the min, median of the medians) and
the ratio of every cell to "before under glibc's defaults".

    .venv/bin/python benchmarks/train_step.py                          # both cases, JSON to benchmarks/results/
    .venv/bin/python benchmarks/train_step.py --cases demo --repeats 15 --profile benchmarks/profiles
    .venv/bin/python benchmarks/train_step.py --allocators --cases demo demo_warm --rounds 4
    .venv/bin/python benchmarks/train_step.py --allocators --cases demo demo_warm --rounds 2 \
        --store outputs/demo/episodes --vlm-cache outputs/demo/vlm_cache     # real batches (see demo_store_case)
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import itertools
import json
import logging
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))

log = logging.getLogger("train_step")

INITIAL_THREADS = torch.get_num_threads()  # torch's count at start (each case sets its own after)


def demo_like_cloud(max_points: int, seed: int) -> torch.Tensor:
    """Surface voxels (1 cm) of a few objects in a 0.5 x 0.4 x 0.3 m box, at most ``max_points``:
    the size of the demo's cropped Meta-World clouds, but denser (whole box surfaces: pooling keeps
    42% and 10% of the points where the real clouds keep 78% and 42%; ``--store`` replays real
    batches). ``(n, 3)`` metres."""
    g = torch.Generator().manual_seed(seed)
    cells = []
    for _ in range(4):
        lo = torch.randint(0, 40, (3,), generator=g) * torch.tensor([1, 1, 0]) + torch.tensor([0, 0, 0])
        size = torch.randint(3, 9, (3,), generator=g)
        r = [torch.arange(int(s)) for s in size]
        box = torch.stack(torch.meshgrid(*r, indexing="ij"), -1).reshape(-1, 3)
        surface = ((box == 0) | (box == size - 1)).any(1)
        cells.append(lo + box[surface])
    cells = torch.unique(torch.cat(cells), dim=0)
    cells = cells[torch.randperm(len(cells), generator=g)[:max_points]]
    return (cells.float() + 0.5) * 0.01


def demo_case(batch_size: int = 16, max_points: int = 256, experiment: str = "metaworld_demo"):
    from pointact.policy import make_policy
    from pointact.train.experiments import get_config
    from pointact.train.threads import compute_threads

    cfg = get_config(experiment)
    torch.manual_seed(0)
    policy = make_policy(cfg.policy)
    g = torch.Generator().manual_seed(0)
    clouds = [demo_like_cloud(max_points - 3 * b, seed=b) for b in range(batch_size)]
    counts = torch.tensor([len(c) for c in clouds])
    coord = torch.cat(clouds)
    hand = torch.rand(batch_size, 3, generator=g) * 0.3
    sample = torch.repeat_interleave(torch.arange(batch_size), counts)
    feat = torch.cat([coord, torch.rand(len(coord), 3, generator=g), coord - hand[sample]], 1)  # xyz_rgb_ee
    if feat.shape[1] != cfg.policy.ptv3.in_channels:
        raise ValueError(f"demo features have {feat.shape[1]} channels, the experiment {cfg.policy.ptv3.in_channels}")
    chunk, state_dim, action_dim = cfg.policy.chunk_size, cfg.policy.state_dim, cfg.policy.action_dim
    batch = {
        "coord": coord, "feat": feat, "offset": torch.cumsum(counts, 0),
        "state": torch.randn(batch_size, state_dim, generator=g),
        "vlm_tokens": torch.randn(batch_size, 35, policy.vlm_token_dim, generator=g),
        "vlm_mask": torch.ones(batch_size, 35, dtype=torch.bool),
        "action": torch.randn(batch_size, chunk, action_dim, generator=g),
        "action_is_pad": torch.zeros(batch_size, chunk, dtype=torch.bool),
    }
    if cfg.policy.head == "classification":  # next keyframe pose [xyz, euler, open]: 2 cm off a cloud point
        first = torch.cumsum(counts, 0) - counts
        xyz = coord[first + 5] + 0.02 * torch.randn(batch_size, 3, generator=g)
        open_ = (torch.rand(batch_size, 1, generator=g) > 0.5).float()
        batch["action"] = torch.cat([xyz, torch.zeros(batch_size, 3), open_], 1).unsqueeze(1)
    threads = compute_threads(cfg.num_workers, cfg.num_threads)
    info = {"points": int(counts.sum()), "batch": batch_size, "threads": threads, "dtype": "fp32"}
    return policy, batch, cfg.optim, threads, info


def demo_store_case(store: Path, vlm_cache: Path | None, batches: int = 8, experiment: str = "metaworld_demo"):
    """The demo step on real batches: the trainer of ``experiment`` on the collected ``store`` (its
    data chain, feature statistics and VLM feature cache), ``batches`` of its first steps.

    Real Meta-World clouds are sparse samples of the scene's surfaces, so pooling keeps most of their
    points (16 clouds: ~3900 / 3050 / 1640 points over the three stages, against 3736 / 1579 / 388 of
    :func:`demo_like_cloud`'s box surfaces): a step costs ~1.6x the synthetic one.
    """
    import atexit
    import shutil

    from pointact.train.experiments import get_config
    from pointact.train.threads import compute_threads
    from pointact.train.trainer import Trainer

    cfg = get_config(experiment)
    threads = compute_threads(cfg.num_workers, None)  # as the experiment's trainer runs (its worker beside it)
    out = Path(tempfile.mkdtemp(prefix="pointact-train-step-"))
    atexit.register(shutil.rmtree, out, True)
    cfg = dataclasses.replace(  # the batches built here (no worker), nothing logged
        cfg, data=dataclasses.replace(cfg.data, root=str(store)), output_dir=str(out), logger="none", num_workers=0,
        vlm_cache_dir=None if vlm_cache is None else str(vlm_cache), steps=10**6)
    trainer = Trainer(cfg, progress=False)
    real = [next(trainer.batches) for _ in range(batches)]
    points = [int(b["offset"][-1]) for b in real]
    info = {"points": round(statistics.mean(points)), "batch": cfg.global_batch_size, "threads": threads,
            "dtype": "fp32", "store": str(store)}
    return trainer.policy, real, cfg.optim, threads, info


def small4k_case(threads: int):
    from pointact.policy import make_policy
    from pointact.train.config import OptimConfig
    from policy import batch_for, make_config

    torch.manual_seed(0)
    cfg = make_config("pointact_small")
    policy = make_policy(cfg)
    batch = batch_for(cfg, 4096, 1)
    info = {"points": int(batch["offset"][-1]), "batch": 1, "threads": threads, "dtype": "fp32"}
    return policy, batch, OptimConfig(), threads, info


def make_step(policy, batches, optim_cfg):
    """One training step of ``policy`` on a batch of ``batches`` (a batch or a list, taken in turn)
    with its own AdamW (built as the trainer builds it)."""
    from pointact.train.optim import build_optimizer

    optimizer = build_optimizer(policy, optim_cfg)
    policy.train()
    batches = batches if isinstance(batches, list) else [batches]
    position = itertools.count()

    def step():
        loss, _ = policy(batches[next(position) % len(batches)])
        loss.backward()
        if optim_cfg.grad_clip_norm > 0:
            torch.nn.utils.clip_grad_norm_(policy.parameters(), optim_cfg.grad_clip_norm)
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)

    return step


def run_case(name: str, args: argparse.Namespace) -> dict:
    from _baseline import baseline, dense_head
    from pointact.train.threads import warm_cache_threads

    if name == "small4k":
        policy, batch, optim_cfg, threads, info = small4k_case(args.threads)
    elif args.store is not None and name in ("demo", "demo_warm"):
        policy, batch, optim_cfg, threads, info = demo_store_case(args.store, args.vlm_cache)
    else:
        policy, batch, optim_cfg, threads, info = demo_case(
            experiment="metaworld_demo_keyframe" if name == "keyframe" else "metaworld_demo")
    after_threads = warm_cache_threads(INITIAL_THREADS) if name == "demo_warm" else threads
    info = {**info, "threads": threads, "threads_after": after_threads}
    before_step = make_step(policy, batch, dataclasses.replace(optim_cfg, fused=False))
    after_step = make_step(policy, batch, optim_cfg)
    # name -> (patches, step, compute threads)
    impls = {"before": (baseline, before_step, threads), "after": (contextlib.nullcontext, after_step, after_threads)}
    if name == "keyframe":
        impls["dense head"] = (dense_head, after_step, threads)
    times: dict[str, list[float]] = {k: [] for k in impls}
    cpu: dict[str, list[float]] = {k: [] for k in impls}
    for r in range(args.repeats + args.warmup):
        for impl_name, (impl, step, n_threads) in impls.items():
            torch.set_num_threads(n_threads)
            with impl():
                c0, t0 = time.process_time(), time.perf_counter()
                step()
                dt, dc = time.perf_counter() - t0, time.process_time() - c0
            if r >= args.warmup:
                times[impl_name].append(1000 * dt)
                cpu[impl_name].append(1000 * dc)
    row = {"case": name, **info, "repeats": args.repeats, "loadavg_after": os.getloadavg()[0]}
    for k in impls:
        row[k] = {"min_ms": min(times[k]), "median_ms": statistics.median(times[k]), "steps_per_s": 1000 / min(times[k]),
                  "cpu_min_ms": min(cpu[k]), "times_ms": times[k]}
    row["ratio_min"] = row["before"]["min_ms"] / row["after"]["min_ms"]
    row["ratio_median"] = row["before"]["median_ms"] / row["after"]["median_ms"]
    row["ratio_cpu_min"] = row["before"]["cpu_min_ms"] / row["after"]["cpu_min_ms"]
    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        args.profile.mkdir(parents=True, exist_ok=True)
        for impl_name, (impl, step, n_threads) in impls.items():
            torch.set_num_threads(n_threads)
            with impl(), profile(activities=[ProfilerActivity.CPU]) as prof:
                for _ in range(3):
                    step()
            table = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=30)
            header = (f"# {name} training step ({info}), {impl_name} (before = the code of 6a69752), 3 steps, torch.profiler "
                      f"(self CPU), shared machine (load {os.getloadavg()[0]:.1f})\n")
            (args.profile / f"train_step_{name}_{impl_name}.txt").write_text(header + table + "\n")
    return row


#: the allocators compared: table name -> POINTACT_MALLOC of the child (pointact.train.malloc.allocator_env)
ALLOCATORS: dict[str, str] = {"glibc default": "default", "glibc kept": "glibc", "mimalloc": "mimalloc"}


def compare_allocators(args: argparse.Namespace) -> int:
    """Each case under each allocator in child processes, alternating over ``args.rounds``; prints the table."""
    from pointact.train.malloc import allocator_env

    runs: dict[tuple[str, str], list[dict]] = {}
    names = list(ALLOCATORS)
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            for name in names if r % 2 == 0 else names[::-1]:  # alternate the order: drift hits all alike
                out = Path(tmp) / "child.json"
                cmd = [sys.executable, __file__, "--cases", *args.cases, "--repeats", str(args.repeats),
                       "--warmup", str(args.warmup), "--threads", str(args.threads), "--allocator", name,
                       "--json", str(out)]
                if args.store is not None:
                    cmd += ["--store", str(args.store)] + (["--vlm-cache", str(args.vlm_cache)] if args.vlm_cache else [])
                proc = subprocess.run(cmd, env=allocator_env(ALLOCATORS[name]), capture_output=True, text=True)
                if proc.returncode != 0:
                    raise SystemExit(f"child ({name}) failed:\n{proc.stderr[-3000:]}")
                for row in json.loads(out.read_text())["rows"]:
                    runs.setdefault((row["case"], name), []).append(row)
                print(f"round {r + 1}/{args.rounds} {name}: done", flush=True)
    print(f"\n{'case':9} {'allocator':14} {'before ms (min/med)':>20} {'after ms (min/med)':>19} "
          f"{'before/before@glibc':>20} {'after':>6}   (min / median ratios)")
    table = []
    for case in args.cases:
        ref = runs[(case, names[0])]
        ref_min = min(r["before"]["min_ms"] for r in ref)
        ref_med = statistics.median(r["before"]["median_ms"] for r in ref)
        for name in names:
            rows = runs[(case, name)]
            cell = {k: (min(r[k]["min_ms"] for r in rows), statistics.median(r[k]["median_ms"] for r in rows))
                    for k in ("before", "after")}
            b, a = cell["before"], cell["after"]
            table.append({"case": case, "allocator": name, "before": b, "after": a,
                          "before_ratio": (ref_min / b[0], ref_med / b[1]), "after_ratio": (ref_min / a[0], ref_med / a[1])})
            print(f"{case:9} {name:14} {b[0]:>10.1f} / {b[1]:<7.1f} {a[0]:>9.1f} / {a[1]:<7.1f} "
                  f"{ref_min / b[0]:>10.2f}x / {ref_med / b[1]:.2f}x {ref_min / a[0]:>5.2f}x / {ref_med / a[1]:.2f}x",
                  flush=True)
    print(f"load average: {os.getloadavg()[0]:.1f} ({args.rounds} rounds x {args.repeats} repeats per child)")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    out = args.json.with_name(args.json.stem + "_allocators.json")
    out.write_text(json.dumps({"torch": torch.__version__, "rounds": args.rounds, "table": table,
                               "runs": {f"{c}|{n}": v for (c, n), v in runs.items()}}, indent=1))
    print(f"wrote {out}")
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", nargs="+", default=["demo", "demo_warm", "keyframe", "small4k"],
                        choices=["demo", "demo_warm", "keyframe", "small4k"])
    parser.add_argument("--repeats", type=int, default=9)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2, help="threads of the small4k case")
    parser.add_argument("--profile", type=Path, default=None, help="write torch.profiler tables here")
    parser.add_argument("--json", type=Path, default=Path(__file__).parent / "results" / "train_step.json")
    parser.add_argument("--allocators", action="store_true", help="compare glibc / glibc kept / mimalloc (child processes)")
    parser.add_argument("--rounds", type=int, default=3, help="--allocators: child runs per case and allocator")
    parser.add_argument("--store", type=Path, default=None,
                        help="demo cases on real batches of this collected store (e.g. outputs/demo/episodes)")
    parser.add_argument("--vlm-cache", type=Path, default=None, help="--store's VLM feature cache (e.g. outputs/demo/vlm_cache)")
    parser.add_argument("--allocator", choices=list(ALLOCATORS), default=None, help=argparse.SUPPRESS)  # a child's
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    if args.allocators:
        return compare_allocators(args)
    if args.allocator == "glibc kept":
        from pointact.train.malloc import keep_freed_memory

        if not keep_freed_memory():
            raise SystemExit("keep_freed_memory() did not apply in the child (not glibc?)")
    rows = []
    print(f"{'case':9} {'points':>6} {'batch':>5} {'thr':>5} {'before ms (min/med)':>20} {'after ms (min/med)':>19} "
          f"{'steps/s before':>14} {'after':>6} {'ratio min':>9} {'median':>7} {'CPU':>5}")
    for name in args.cases:
        row = run_case(name, args)
        rows.append(row)
        b, a = row["before"], row["after"]
        thr = f"{row['threads']}/{row['threads_after']}" if row["threads_after"] != row["threads"] else str(row["threads"])
        print(f"{name:9} {row['points']:>6} {row['batch']:>5} {thr:>5} "
              f"{b['min_ms']:>10.1f} / {b['median_ms']:<7.1f} {a['min_ms']:>9.1f} / {a['median_ms']:<7.1f} "
              f"{b['steps_per_s']:>14.2f} {a['steps_per_s']:>6.2f} {row['ratio_min']:>8.2f}x {row['ratio_median']:>6.2f}x "
              f"{row['ratio_cpu_min']:>4.2f}x", flush=True)
        if "dense head" in row:
            d = row["dense head"]
            print(f"{'':8} current code with the head's old loss: {d['min_ms']:.1f} / {d['median_ms']:.1f} ms "
                  f"-> {d['min_ms'] / a['min_ms']:.2f}x (min) {d['median_ms'] / a['median_ms']:.2f}x (median) from the "
                  "sparse labels + fused KL alone", flush=True)
    print(f"load average: {os.getloadavg()[0]:.1f} (shared machine: compare the ratios of one run, not absolute times)")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"torch": torch.__version__, "cpu_count": os.cpu_count(), "rows": rows}, indent=1))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
