"""``pointact eval CHECKPOINT --env metaworld --tasks push,door-open --episodes 20 --out DIR``.

Closed-loop evaluation of a ``save_pretrained`` checkpoint: success per task with 95% Wilson
intervals, ``results.json`` (per-episode records, the protocol, the evaluated tasks), a bar chart
and a few rollout GIFs, through :func:`pointact.eval.evaluate`. ``--env`` names an environment of
the registry (``pointact.envs.base.register_env``): the built-in ``metaworld``, ``libero`` and
``rlbench``, or a plugin's (``--env package.module:name`` imports the module first); the options
override its registered protocol. Output goes to ``outputs/eval/<run>_<env>`` unless ``--out`` says
otherwise.

``--shard I/N`` runs shard ``I`` of ``N`` of the work list into ``<out>/shard-I-of-N/``
(``--shard auto``: ``I/N`` of the SLURM array task or the ``torchrun`` rank); ``pointact eval --merge OUT`` merges the shards into
``<out>/results.json`` and the chart (:mod:`pointact.eval.shard`).
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from pointact.cli.errors import report_error

logger = logging.getLogger(__name__)

def _csv(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def default_out_dir(checkpoint: str | Path, env: str) -> Path:
    """``outputs/eval/<run>_<checkpoint>_<env>`` (e.g. ``outputs/eval/train_step_00003600_metaworld``)."""
    path = Path(checkpoint).resolve()
    run = f"{path.parent.parent.name}_{path.name}" if path.parent.name == "checkpoints" else path.name
    return Path("outputs") / "eval" / f"{run}_{env.rpartition(':')[2]}"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", nargs="?", default=None,
                        help="checkpoint directory (config.json + model.safetensors); not with --merge")
    parser.add_argument("--env", default="metaworld",
                        help="metaworld (default), libero, rlbench, or a registered environment (NAME or MODULE:NAME)")
    parser.add_argument("--tasks", type=_csv, default=None,
                        help="comma-separated task names (metaworld: default the demo suite; 'all' = 50 tasks)")
    parser.add_argument("--episodes", type=int, default=None,
                        help="evaluation episodes per task (default: the benchmark protocol's, metaworld 20)")
    parser.add_argument("--out", default=None,
                        help="output directory (default: outputs/eval/<run>_<checkpoint>_<env> in the working directory)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--seed", type=int, default=None, help="first evaluation seed (metaworld: >= 1000000)")
    parser.add_argument("--n-action-steps", type=int, default=None,
                        help="actions executed per chunk before replanning (default: the policy's)")
    parser.add_argument("--batch-envs", type=int, default=None,
                        help="simulators run in lockstep (default: the protocol's, metaworld 20)")
    parser.add_argument("--videos", type=int, default=None, help="rollout videos saved per task (default 1)")
    parser.add_argument("--max-steps", type=int, default=None,
                        help="episode step limit (default: the protocol's, metaworld 250; Meta-World allows <= 500)")
    parser.add_argument("--workers", type=int, default=1,
                        help="worker processes (metaworld: tasks spread over them, one torch thread each; "
                             "libero: episodes spread over them)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--sensor-noise", type=float, default=None, metavar="LEVEL",
                        help="metaworld: depth-sensor noise level on every observation (SensorNoiseConfig.level; "
                             "1 = RealSense-class, 0 = off)")
    parser.add_argument("--extrinsic-error", type=float, nargs=2, default=None, metavar=("CM", "DEG"),
                        help="metaworld: every camera's pose off by CM centimetres and DEG degrees (random "
                             "direction per episode)")
    parser.add_argument("--shard", default=None, metavar="I/N",
                        help="run shard I of N (0-based) of the tasks x episodes into OUT/shard-I-of-N; 'auto': I/N of "
                             "the SLURM array task (SLURM_ARRAY_TASK_ID / _COUNT) or torchrun (RANK / WORLD_SIZE); "
                             "without --shard the whole work list runs")
    parser.add_argument("--merge", default=None, metavar="OUT",
                        help="merge the finished shards in OUT/shard-*-of-N into OUT (its results.json and chart) "
                             "(no CHECKPOINT)")


def _noisy_env(args: argparse.Namespace):
    """The checkpoint's Meta-World env settings with the sensor model of ``--sensor-noise`` / ``--extrinsic-error``."""
    from dataclasses import replace

    from pointact.eval.metaworld import load_env_config
    from pointact.geometry.sensor import SensorNoiseConfig

    cm, deg = args.extrinsic_error or (0.0, 0.0)
    noise = SensorNoiseConfig.level(args.sensor_noise or 0.0, extrinsic_cm=cm, extrinsic_deg=deg)
    return replace(load_env_config(args.checkpoint), sensor_noise=None if noise.is_off else noise)


def _protocol(args: argparse.Namespace, base):
    """``base`` (an ``EvalProtocol``) with the command line's explicit values."""
    from dataclasses import replace

    given = {"episodes_per_task": args.episodes, "parallel_envs": args.batch_envs, "max_steps": args.max_steps,
             "first_seed": args.seed, "n_action_steps": args.n_action_steps, "videos_per_task": args.videos}
    return replace(base, **{k: v for k, v in given.items() if v is not None})


def run(args: argparse.Namespace) -> int:
    """Exit 1 with one line on stderr when the evaluation cannot go on (a checkpoint that does not
    load, a policy that returns NaN actions); ``pointact -v eval ...`` shows the traceback."""
    if args.merge is not None:
        if args.checkpoint is not None:
            logger.error("pointact eval --merge OUT takes no CHECKPOINT (the shards name theirs); got %s",
                         args.checkpoint)
            return 2
        try:
            return _merge(args)
        except ValueError as err:
            return report_error("eval --merge", err, args, code=2)
    if args.checkpoint is None:
        logger.error("pointact eval: give the checkpoint directory to evaluate (pointact eval CHECKPOINT ...), or "
                     "--merge OUT to merge the shards of a sharded evaluation")
        return 2
    try:
        return _evaluate(args)
    except (OSError, ValueError) as err:
        return report_error("eval", err, args)


def _print_results(results: dict) -> None:
    from pointact.eval.results import format_results_table

    if results.get("tasks") and results.get("control") == "keyframe":
        from pointact.eval.keyframe import format_keyframe_table

        print(format_keyframe_table(results))  # noqa: T201 - CLI output
    elif results.get("tasks"):
        print(format_results_table(results))  # noqa: T201 - CLI output


def _merge(args: argparse.Namespace) -> int:
    from pointact.eval.shard import merge_shards

    results = merge_shards(args.merge)
    _print_results(results)
    out = Path(args.merge)
    print(f"merged {results['shards']['count']} shards\nresults: {out / 'results.json'}\n"  # noqa: T201 - CLI output
          f"chart:   {results.get('chart')}")
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from pointact.envs.base import get_env_spec
    from pointact.eval import evaluate
    from pointact.eval.rollout import NonFiniteActionError
    from pointact.eval.shard import resolve_shard

    out = Path(args.out) if args.out else default_out_dir(args.checkpoint, args.env)
    try:
        shard = resolve_shard(args.shard)
    except ValueError as err:
        logger.error("%s", err)
        return 2
    if shard is not None and shard.count == 1:
        shard = None
    try:
        spec = get_env_spec(args.env)
    except ValueError as err:  # names the registered environments and how to add one
        logger.error("%s", err)
        return 2
    options = {}
    if args.sensor_noise is not None or args.extrinsic_error is not None:
        if spec.name != "metaworld":
            logger.error("--sensor-noise / --extrinsic-error are implemented for --env metaworld only; for %s apply "
                         "pointact.geometry.sensor.apply_sensor_noise to the observations yourself", args.env)
            return 2
        options["env_config"] = _noisy_env(args)
    try:
        results = evaluate(args.checkpoint, spec, args.tasks, _protocol(args, spec.protocol), out_dir=out,
                           device=args.device, progress=not args.no_progress, workers=args.workers, shard=shard,
                           **options)
    except NonFiniteActionError:
        raise  # a failure of the run, not of the arguments: run() reports it with exit 1
    except ValueError as err:
        logger.error("%s", err)
        return 2
    _print_results(results)
    if shard is not None:
        print(f"shard {shard}: {len(results['episodes'])} of {results['shard']['episodes']} episodes\n"  # noqa: T201
              f"results: {out / shard.dirname / 'results.json'}\n"
              f"merge:   pointact eval --merge {out}   (once all {shard.count} shards finished)")
        return 0
    print(f"results: {out / 'results.json'}\nchart:   {results.get('chart')}")  # noqa: T201 - CLI output
    return 0
