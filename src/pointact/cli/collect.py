"""``pointact collect metaworld --tasks pick-place,door-open --episodes 20 --out DIR`` and
``pointact collect libero --suite spatial [--tasks 0,3] --episodes 10 --out DIR`` and
``pointact collect so101 --episodes 50 --out DIR`` (the SO-101 arm's scripted pick-and-place, joint targets).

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
    parser.add_argument("env", choices=["metaworld", "libero", "so101"], help="simulator whose scripted experts record the demos")
    parser.add_argument("--tasks", type=_csv, default=None,
                        help="metaworld (required): comma-separated task names (any of the 50, e.g. "
                             "pick-place,door-open), 'demo' = the make-demo suite, 'all' = all 50; "
                             "libero: comma-separated task indices of the suite (default: all)")
    parser.add_argument("--suite", default="spatial", help="libero: spatial | object (default spatial)")
    parser.add_argument("--episodes", type=int, required=True, help="successful episodes to keep per task")
    parser.add_argument("--out", required=True, help="episode store directory (created, or appended to)")
    parser.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    parser.add_argument("--seed", type=int, default=0, help="first episode seed (training range)")
    parser.add_argument("--image-size", type=int, default=128, help="rendered image side in pixels")
    parser.add_argument("--cameras", type=_csv, default=None,
                        help="comma-separated cameras (default: metaworld corner4,topview; "
                             "libero agentview,robot0_eye_in_hand; so101 front)")
    parser.add_argument("--observation-stride", type=int, default=1,
                        help="libero: render the cameras at every k-th state and the keyframes only (default 1 = "
                             "every state; a policy executing k actions per chunk reads no other frame)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _expand_tasks(tasks: list[str]) -> list[str]:
    from pointact.envs.metaworld import DEMO_TASKS, all_task_names

    if tasks == ["demo"]:
        return list(DEMO_TASKS)
    if tasks == ["all"]:
        return all_task_names()
    return tasks


def _run_libero(args: argparse.Namespace) -> int:
    from pointact.envs.libero.collect import LiberoCollectConfig, collect_libero

    task_ids = None
    if args.tasks:
        try:
            task_ids = tuple(int(t) for t in args.tasks)
        except ValueError:
            logger.error("pointact collect libero: --tasks takes task indices of the suite such as 0,3,7; got %s",
                         ",".join(args.tasks))
            return 2
    kw = {"cameras": tuple(args.cameras)} if args.cameras else {}
    cfg = LiberoCollectConfig(suite=args.suite, task_ids=task_ids, episodes_per_task=args.episodes, seed=args.seed,
                              workers=args.workers, image_size=args.image_size,
                              observation_stride=args.observation_stride, **kw)
    summary = collect_libero(cfg, args.out, progress=not args.no_progress)
    print(json.dumps(summary, indent=2))  # noqa: T201 - CLI output
    return 0


def _run_so101(args: argparse.Namespace) -> int:
    from pointact.envs.so101 import SO101EnvConfig
    from pointact.envs.so101.collect import SO101CollectConfig, collect_so101

    if args.tasks:
        logger.error("pointact collect so101: the scene has one task (pick-place); drop --tasks")
        return 2
    env_kw = {"image_size": args.image_size}
    if args.cameras:
        env_kw["cameras"] = tuple(args.cameras)
    cfg = SO101CollectConfig(episodes=args.episodes, seed=args.seed, workers=args.workers,
                             env=SO101EnvConfig(**env_kw))
    summary = collect_so101(cfg, args.out, progress=not args.no_progress)
    print(json.dumps({k: v for k, v in summary.items() if k != "seeds"}, indent=2))  # noqa: T201 - CLI output
    return 0


def run(args: argparse.Namespace) -> int:
    if args.env == "libero":
        return _run_libero(args)
    if args.env == "so101":
        return _run_so101(args)
    if not args.tasks:
        logger.error("pointact collect metaworld: the argument --tasks is required (e.g. pick-place,door-open, "
                     "'demo' or 'all')")
        return 2
    from pointact.envs.metaworld import MetaWorldEnvConfig
    from pointact.envs.metaworld.collect import collect_metaworld

    env_kw = {"image_size": args.image_size}
    if args.cameras:
        env_kw["cameras"] = tuple(args.cameras)
    summary = collect_metaworld(_expand_tasks(args.tasks), args.episodes, args.out, workers=args.workers,
                                seed=args.seed, env=MetaWorldEnvConfig(**env_kw), progress=not args.no_progress)
    print(json.dumps({k: v for k, v in summary.items() if k != "seeds"}, indent=2))  # noqa: T201 - CLI output
    return 0
