"""Trainer throughput on a real episode store: the data path included, cache off vs on, one run.

``benchmarks/train_step.py`` times the model's step on a synthetic batch; this times what a user
waits for: ``pointact train`` of an experiment (default ``metaworld_demo``) on a collected store,
with its DataLoader worker, VLM feature cache and thread policy, once with
``data.frame_cache_mb=0`` and once with the default per-frame cache. Steps/s are measured over
the steps after the first pass through the frames (``--episodes`` keeps that pass short: the
cache's steady state), from the trainer's own log lines, with the CPU time per step of the main
process (the model step) and of the data worker. Main and worker run in parallel, so on a quiet
machine with a core each the slower of the two bounds the steps/s ("CPU-bound"); on a shared
machine the measured steps/s follow the CPU share the trainer gets, not its own cost.

    .venv/bin/python benchmarks/train_throughput.py --root outputs/demo/episodes \\
        --vlm-cache outputs/demo/vlm_cache --episodes 24 --steps 600
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import re
import tempfile
import time
from pathlib import Path


def _worker_cpu_s() -> float:
    """CPU seconds used so far by this process's children (the DataLoader workers)."""
    import psutil  # a dependency of the installed stack (not of pointact itself)

    total = 0.0
    for child in psutil.Process().children(recursive=True):
        try:
            t = child.cpu_times()
            total += t.user + t.system
        except psutil.NoSuchProcess:
            pass
    return total


class _StepTimes(logging.Handler):
    """At every trainer log line: (step, wall, main-process CPU s, worker CPU s)."""

    pattern = re.compile(r"step (\d+)/(\d+)")

    def __init__(self) -> None:
        super().__init__()
        self.points: list[tuple[int, float, float, float]] = []

    def emit(self, record: logging.LogRecord) -> None:
        m = self.pattern.match(record.getMessage())
        if m:
            self.points.append((int(m.group(1)), time.perf_counter(), time.process_time(), _worker_cpu_s()))


def run(experiment: str, root: str, vlm_cache: str, episodes: int, steps: int, cache_mb: float,
        num_threads: int | None) -> dict:
    from pointact.data.store import EpisodeStore
    from pointact.train.experiments import get_config
    from pointact.train.trainer import train

    cfg = get_config(experiment)
    store = EpisodeStore(root)
    chosen = tuple(range(min(episodes, store.num_episodes)))
    frames = int(sum(store.episode_lengths[list(chosen)]))
    data = dataclasses.replace(cfg.data, root=root, episodes=chosen, frame_cache_mb=cache_mb)
    times = _StepTimes()
    logging.getLogger("pointact.train.trainer").addHandler(times)
    with tempfile.TemporaryDirectory() as out:
        run_cfg = dataclasses.replace(cfg, data=data, steps=steps, log_every=10, ckpt_every=10 * steps,
                                      output_dir=out, vlm_cache_dir=vlm_cache, logger="none",
                                      num_threads=num_threads)
        t0 = time.perf_counter()
        train(run_cfg, progress=False)
        wall = time.perf_counter() - t0
    logging.getLogger("pointact.train.trainer").removeHandler(times)
    warm = -(-frames // run_cfg.global_batch_size)  # steps of the first pass through the frames
    late = [p for p in times.points if p[0] > warm + 20]
    (s0, t0_, c0, w0), (s1, t1_, c1, w1) = late[0], late[-1]
    n = s1 - s0
    main_ms, worker_ms = 1000 * (c1 - c0) / n, 1000 * (w1 - w0) / n
    return {"frame_cache_mb": cache_mb, "frames": frames, "first_pass_steps": warm, "wall_s": round(wall, 1),
            "steady_steps_per_s": round(n / (t1_ - t0_), 3), "measured_steps": [s0, s1],
            "main_cpu_ms_per_step": round(main_ms, 1), "worker_cpu_ms_per_step": round(worker_ms, 1),
            # main and worker run in parallel on their own cores: the slower one bounds a quiet machine
            "cpu_bound_steps_per_s": round(1000 / max(main_ms, worker_ms), 2)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--experiment", default="metaworld_demo")
    p.add_argument("--root", required=True, help="episode store (e.g. outputs/demo/episodes)")
    p.add_argument("--vlm-cache", default="", help="the store's warm VLM feature cache (e.g. outputs/demo/vlm_cache)")
    p.add_argument("--episodes", type=int, default=24, help="train on the first N episodes (a short first pass)")
    p.add_argument("--steps", type=int, default=600)
    p.add_argument("--num-threads", type=int, default=None, help="compute threads (default: the trainer's policy)")
    p.add_argument("--json", type=Path, default=Path(__file__).parent / "results" / "train_throughput.json")
    args = p.parse_args()
    logging.basicConfig(level=logging.WARNING)
    logging.getLogger("pointact.train.trainer").setLevel(logging.INFO)
    rows = [run(args.experiment, args.root, args.vlm_cache, args.episodes, args.steps, mb, args.num_threads)
            for mb in (0.0, 1024.0)]
    ratio = rows[1]["steady_steps_per_s"] / rows[0]["steady_steps_per_s"]
    bound = rows[1]["cpu_bound_steps_per_s"] / rows[0]["cpu_bound_steps_per_s"]
    print(f"{rows[0]['frames']} frames, first pass {rows[0]['first_pass_steps']} steps; steady state after it:")
    print(f"{'frame cache':<12} {'steps/s':>8} {'main CPU ms/step':>17} {'worker CPU ms/step':>19} "
          f"{'CPU-bound steps/s':>18} {'wall s':>7}")
    for r in rows:
        print(f"{'on' if r['frame_cache_mb'] else 'off':<12} {r['steady_steps_per_s']:>8.2f} "
              f"{r['main_cpu_ms_per_step']:>17.1f} {r['worker_cpu_ms_per_step']:>19.1f} "
              f"{r['cpu_bound_steps_per_s']:>18.2f} {r['wall_s']:>7.0f}")
    print(f"ratio on / off: {ratio:.2f}x measured, {bound:.2f}x CPU-bound (a quiet machine)")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"experiment": args.experiment, "runs": rows, "ratio": round(ratio, 3),
                                     "cpu_bound_ratio": round(bound, 3)}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
