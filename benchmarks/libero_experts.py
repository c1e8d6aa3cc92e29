"""Success of the LIBERO scripted experts per task, without cameras (``docs/results.md``).

For every task of a suite (or the given task indices): draw ``--episodes`` layouts with
:meth:`pointact.envs.libero.env.LiberoEnv.reset_sampled` (seeds ``task_id * 100000 + k``, apart
from the collector's seeds), run :func:`pointact.envs.libero.expert.run_expert` and print one JSON
line per task: successes, episode lengths, the rollout time and the distance of the closest
standard init-state layout. ``--expert collector`` (default) runs the expert as ``pointact collect
libero`` records it (``LiberoCollectConfig().expert``: half gain, 25 steps past the first success,
which must still hold at the end); ``--expert protocol`` stops at the first success at full gain.

    python benchmarks/libero_experts.py --suite spatial --episodes 5 [--tasks 0,3] [--expert protocol]
"""

from __future__ import annotations

import argparse
import json
import time

from pointact.envs.libero.collect import LiberoCollectConfig
from pointact.envs.libero.env import LiberoEnv, LiberoEnvConfig, list_tasks
from pointact.envs.libero.expert import (
    ExpertConfig,
    UnsupportedTaskError,
    layout_distance_m,
    pick_place_goals,
    run_expert,
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", default="spatial")
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--tasks", default=None, help="comma-separated task indices (default: all)")
    parser.add_argument("--expert", choices=["collector", "protocol"], default="collector",
                        help="the collector's expert (default) or the full-gain one that stops at the first success")
    args = parser.parse_args()
    expert = LiberoCollectConfig().expert if args.expert == "collector" else ExpertConfig()
    only = None if args.tasks is None else {int(t) for t in args.tasks.split(",")}
    for task in list_tasks(args.suite):
        if only is not None and task.task_id not in only:
            continue
        try:
            goals = pick_place_goals(task.bddl_path)
        except UnsupportedTaskError:
            print(json.dumps({"suite": args.suite, "task_id": task.task_id, "covered": False}), flush=True)
            continue
        t0 = time.perf_counter()
        env = LiberoEnv(LiberoEnvConfig(suite=args.suite, task_id=task.task_id, image_size=64))
        t1 = time.perf_counter()
        ok, steps, distances, failures = 0, [], [], []
        for k in range(args.episodes):
            _, info = env.reset_sampled(task.task_id * 100_000 + k, render=False)
            distances.append(float(layout_distance_m(env, info["sampled_state"], env.init_states).min()))
            rollout = run_expert(env, goals, expert)
            ok += rollout.success
            steps.append(rollout.length)
            if not rollout.success:
                failures.append(rollout.failure[:80])
        print(json.dumps({"suite": args.suite, "task_id": task.task_id, "name": task.name, "ok": ok,
                          "n": args.episodes, "expert": args.expert, "steps": steps, "build_s": round(t1 - t0, 1),
                          "rollout_s": round(time.perf_counter() - t1, 1),
                          "min_layout_dist_m": round(min(distances), 4), "fails": failures}), flush=True)
        env.close()


if __name__ == "__main__":
    main()
