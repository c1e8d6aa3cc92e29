"""``pointact collect metaworld --tasks pick-place,door-open --episodes 20 --out DIR``.

Records scripted-expert demonstrations into an episode store (parallel worker processes,
progress bar, successful episodes only, seeds recorded). Other benchmarks' demonstrations are
brought in with ``pointact import``.
"""

from __future__ import annotations

import argparse
import json
import logging

logger = logging.getLogger(__name__)


def _csv(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("env", choices=["metaworld"], help="simulator whose scripted experts record the demos")
    parser.add_argument("--tasks", type=_csv, required=True,
                        help="comma-separated Meta-World task names (any of the 50, e.g. pick-place,door-open); "
                             "'demo' = the make-demo suite, 'all' = all 50")
    parser.add_argument("--episodes", type=int, required=True, help="successful episodes to keep per task")
    parser.add_argument("--out", required=True, help="episode store directory (created, or appended to)")
    parser.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    parser.add_argument("--seed", type=int, default=0, help="first episode seed (training range)")
    parser.add_argument("--image-size", type=int, default=128, help="rendered image side in pixels")
    parser.add_argument("--cameras", type=_csv, default=None,
                        help="comma-separated fixed cameras (default: corner4,topview)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _expand_tasks(tasks: list[str]) -> list[str]:
    from pointact.envs.metaworld import DEMO_TASKS, all_task_names

    if tasks == ["demo"]:
        return list(DEMO_TASKS)
    if tasks == ["all"]:
        return all_task_names()
    return tasks


def run(args: argparse.Namespace) -> int:
    from pointact.envs.metaworld import MetaWorldEnvConfig
    from pointact.envs.metaworld.collect import collect_metaworld

    env_kw = {"image_size": args.image_size}
    if args.cameras:
        env_kw["cameras"] = tuple(args.cameras)
    summary = collect_metaworld(_expand_tasks(args.tasks), args.episodes, args.out, workers=args.workers,
                                seed=args.seed, env=MetaWorldEnvConfig(**env_kw), progress=not args.no_progress)
    print(json.dumps({k: v for k, v in summary.items() if k != "seeds"}, indent=2))  # noqa: T201 - CLI output
    return 0
