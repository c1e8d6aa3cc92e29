"""``pointact eval CHECKPOINT --env metaworld --tasks push,door-open --episodes 20 --out DIR``.

Closed-loop evaluation of a ``save_pretrained`` checkpoint: success per task with 95% Wilson
intervals, ``results.json``, a bar chart and a few rollout GIFs. ``--env libero|rlbench``
dispatch to ``pointact.eval.libero.evaluate_libero`` / ``pointact.eval.rlbench.evaluate_rlbench``.
"""

from __future__ import annotations

import argparse
import logging

logger = logging.getLogger(__name__)


def _csv(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", help="checkpoint directory (config.json + model.safetensors)")
    parser.add_argument("--env", choices=["metaworld", "libero", "rlbench"], default="metaworld")
    parser.add_argument("--tasks", type=_csv, default=None,
                        help="comma-separated task names (metaworld: default the demo suite; 'all' = 50 tasks)")
    parser.add_argument("--episodes", type=int, default=20, help="evaluation episodes per task")
    parser.add_argument("--out", default=None, help="output directory (default: <checkpoint>/eval_<env>)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--seed", type=int, default=None, help="first evaluation seed (metaworld: >= 1000000)")
    parser.add_argument("--n-action-steps", type=int, default=None,
                        help="actions executed per chunk before replanning (default: the policy's)")
    parser.add_argument("--batch-envs", type=int, default=10, help="metaworld: simulators run in lockstep")
    parser.add_argument("--videos", type=int, default=1, help="rollout GIFs saved per task")
    parser.add_argument("--max-steps", type=int, default=None, help="episode step limit (metaworld: <= 500)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--sensor-noise", type=float, default=None, metavar="LEVEL",
                        help="metaworld: depth-sensor noise level on every observation (SensorNoiseConfig.level; "
                             "1 = RealSense-class, 0 = off)")
    parser.add_argument("--extrinsic-error", type=float, nargs=2, default=None, metavar=("CM", "DEG"),
                        help="metaworld: every camera's pose off by CM centimetres and DEG degrees (random "
                             "direction per episode)")


def _noisy_env(args: argparse.Namespace):
    """The checkpoint's Meta-World env settings with the sensor model of ``--sensor-noise`` / ``--extrinsic-error``."""
    from dataclasses import replace

    from pointact.eval.metaworld import load_env_config
    from pointact.geometry.sensor import SensorNoiseConfig

    cm, deg = args.extrinsic_error or (0.0, 0.0)
    noise = SensorNoiseConfig.level(args.sensor_noise or 0.0, extrinsic_cm=cm, extrinsic_deg=deg)
    return replace(load_env_config(args.checkpoint), sensor_noise=None if noise.is_off else noise)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from pointact.eval import evaluate

    out = args.out or str(Path(args.checkpoint) / f"eval_{args.env}")
    opts: dict = {"out_dir": out, "device": args.device, "progress": not args.no_progress}
    if args.env == "metaworld":
        from pointact.envs.metaworld import DEMO_TASKS, all_task_names
        from pointact.eval.metaworld import format_results_table

        tasks = args.tasks or list(DEMO_TASKS)
        if tasks == ["all"]:
            tasks = all_task_names()
        opts.update(tasks=tasks, episodes_per_task=args.episodes, batch_envs=args.batch_envs,
                    videos_per_task=args.videos)
        for key, val in (("seed", args.seed), ("n_action_steps", args.n_action_steps),
                         ("max_episode_steps", args.max_steps)):
            if val is not None:
                opts[key] = val
        if args.sensor_noise is not None or args.extrinsic_error is not None:
            opts["env"] = _noisy_env(args)
        results = evaluate(args.checkpoint, env="metaworld", **opts)
        print(format_results_table(results))  # noqa: T201 - CLI output
        print(f"results: {Path(out) / 'results.json'}\nchart:   {results.get('chart')}")  # noqa: T201 - CLI output
        return 0
    if args.sensor_noise is not None or args.extrinsic_error is not None:
        logger.error("--sensor-noise / --extrinsic-error are implemented for --env metaworld only; for %s apply "
                     "pointact.geometry.sensor.apply_sensor_noise to the observations yourself", args.env)
        return 2
    # LIBERO / RLBench harnesses (another room) take the generic options
    for key, val in (("tasks", args.tasks), ("episodes", args.episodes), ("seed", args.seed),
                      ("n_action_steps", args.n_action_steps), ("max_steps", args.max_steps)):
        if val is not None:
            opts[key] = val
    results = evaluate(args.checkpoint, env=args.env, **opts)
    print(results.get("table", results) if isinstance(results, dict) else results)  # noqa: T201 - CLI output
    return 0
