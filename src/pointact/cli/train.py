"""``pointact train CONFIG [--field.sub=value ...]``: train a named experiment.

Examples::

    pointact train --list
    pointact train metaworld_demo --steps=200 --output_dir=outputs/demo
    pointact train libero_spatial_pointact --data.root=data/libero_spatial \\
        --policy.vlm.model_path=/models/Qwen2.5-VL-3B-Instruct
    pointact train libero_spatial_pointact --resume          # continue from <run_dir>/checkpoints/last
    pointact train metaworld_demo --no-progress > train.log  # log lines instead of bar redraws
    pointact train so100_pointact --init_from outputs/libero_long_pointact/checkpoints/last  # fine-tune: see init_from.json
    pointact train ur5_keypose_pointact --data.root=data/ur5 --init_from outputs/rlbench10_pointact/checkpoints/last
    accelerate launch --multi_gpu --num_processes 2 -m pointact.cli.main train libero_spatial_pointact

SIGTERM / SIGUSR1 (preemption) end the run after the current step with a checkpoint and exit
code 143; ``--resume`` continues it exactly.
"""

from __future__ import annotations

import argparse
import logging
import sys

from pointact.cli.errors import report_error

log = logging.getLogger(__name__)

_FLAGS = ("--list", "--resume", "--print-config", "--no-progress")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = "Train a named experiment; any config field can be overridden with --field.sub=value."
    parser.add_argument("config", nargs="?", help="experiment name (see --list)")
    parser.add_argument("--list", action="store_true", help="list the named experiments and exit")
    parser.add_argument("--resume", action="store_true", help="continue from <run_dir>/checkpoints/last")
    parser.add_argument("--resume-from", default=None, metavar="DIR", help="continue from this checkpoint directory")
    parser.add_argument("--print-config", action="store_true", help="print the resolved config as JSON and exit")
    parser.add_argument("--no-progress", action="store_true",
                        help="no progress bar: a log line every log_every steps instead (for redirected logs)")
    parser.add_argument(
        "overrides", nargs=argparse.REMAINDER, help="config overrides: --optim.lr=1e-4 --data.root DIR ..."
    )


def _split_flags(args: argparse.Namespace) -> list[str]:
    """Flags given after CONFIG land in the overrides (argparse REMAINDER): take them back."""
    rest: list[str] = []
    tokens = list(args.overrides or [])
    i = 0
    while i < len(tokens):
        tok = tokens[i]
        if tok in _FLAGS:
            setattr(args, tok[2:].replace("-", "_"), True)
        elif tok == "--resume-from" and i + 1 < len(tokens):
            args.resume_from = tokens[i + 1]
            i += 1
        elif tok.startswith("--resume-from="):
            args.resume_from = tok.split("=", 1)[1]
        else:
            rest.append(tok)
        i += 1
    return rest


def run(args: argparse.Namespace) -> int:
    from pointact.train.experiments import get_config, list_experiments

    overrides = _split_flags(args)
    if args.list:
        width = max(len(e.name) for e in list_experiments())
        for exp in list_experiments():
            print(f"{exp.name:<{width}}  {exp.description}")  # noqa: T201 - CLI output
        return 0
    if not args.config:
        print("pointact train: give an experiment name (pointact train --list shows them)", file=sys.stderr)  # noqa: T201
        return 2
    try:
        cfg = get_config(args.config, overrides)
    except ValueError as exc:
        print(f"pointact train: {exc}", file=sys.stderr)  # noqa: T201
        return 2
    if args.print_config:
        print(cfg.to_json())  # noqa: T201
        return 0

    from accelerate import PartialState

    from pointact.train.trainer import train

    try:
        result = train(cfg, resume=args.resume, resume_from=args.resume_from, progress=not args.no_progress)
    except ValueError as exc:  # bad config / data / checkpoint: the message says how to fix it
        return report_error("train", exc, args, code=2, hint=True)
    state = PartialState()
    if state.is_main_process:
        log.info("%s: %d steps, last checkpoint %s", "stopped by a signal" if result.stopped_early else "done",
                 result.step, result.last_checkpoint)
    state.destroy_process_group()
    return 143 if result.stopped_early else 0  # 128 + SIGTERM: a preempted run, continue it with --resume
