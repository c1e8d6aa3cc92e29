"""What LIBERO collection costs per episode with and without an observation stride (``docs/results.md``).

For each layout seed of one task: the scripted expert's rollout without cameras
(:func:`pointact.envs.libero.collect.record_libero_episode` with ``render=False``), then the same
episode recorded with every ``--strides`` value (the expert is deterministic, so every stride
records the same states). One JSON line per seed and stride: steps, rendered frames, CPU seconds
(this process, user + system: what the work costs on a shared machine) and wall seconds, then one
line of totals per stride.

    python benchmarks/libero_observation_stride.py --suite object --task 0 --seeds 0,1 --strides 1,8
"""

from __future__ import annotations

import argparse
import json
import time

from pointact.envs.libero.collect import record_libero_episode
from pointact.envs.libero.env import LiberoEnv, LiberoEnvConfig


def _timed(fn):
    c0, w0 = time.process_time(), time.perf_counter()
    out = fn()
    return out, time.process_time() - c0, time.perf_counter() - w0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", default="object")
    parser.add_argument("--task", type=int, default=0)
    parser.add_argument("--seeds", default="0,1", help="comma-separated layout seeds")
    parser.add_argument("--strides", default="1,8", help="comma-separated observation strides")
    parser.add_argument("--cameras", default="agentview")
    parser.add_argument("--image-size", type=int, default=128)
    args = parser.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    strides = [int(s) for s in args.strides.split(",")]
    env = LiberoEnv(LiberoEnvConfig(suite=args.suite, task_id=args.task, cameras=tuple(args.cameras.split(",")),
                                    image_size=args.image_size))
    totals = {k: {"steps": 0, "rendered": 0, "cpu_s": 0.0, "wall_s": 0.0} for k in ["no cameras", *strides]}
    try:
        for seed in seeds:
            ep, cpu, wall = _timed(lambda s=seed: record_libero_episode(env, s, render=False))
            runs = [("no cameras", ep, 0, cpu, wall)]
            for k in strides:
                ep, cpu, wall = _timed(lambda s=seed, k=k: record_libero_episode(env, s, observation_stride=k))
                runs.append((k, ep, sum(f is not None for f in ep.frames), cpu, wall))
            for k, ep, rendered, cpu, wall in runs:
                row = {"seed": seed, "stride": k, "success": ep.success, "steps": ep.length, "rendered": rendered,
                       "cpu_s": round(cpu, 2), "wall_s": round(wall, 2)}
                print(json.dumps(row), flush=True)
                tot = totals[k]
                tot["steps"] += ep.length
                tot["rendered"] += rendered
                tot["cpu_s"] += cpu
                tot["wall_s"] += wall
    finally:
        env.close()
    for k, tot in totals.items():
        print(json.dumps({"total": True, "stride": k, **{n: round(v, 2) for n, v in tot.items()}}), flush=True)


if __name__ == "__main__":
    main()
