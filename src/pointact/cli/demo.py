"""``pointact demo`` (= ``make demo``): collect -> train -> evaluate on the embedded Meta-World suite,
or with ``--env libero --suite spatial|object`` on LIBERO.

The stages live in :mod:`pointact.eval.demo` (``run_demo(DemoConfig(...))`` from Python); this
module is their command line. ``--head classification`` runs the keyframe path (the point-anchored
classification head + a keypoint executor, experiment ``metaworld_demo_keyframe``). Everything goes
under ``--out`` (default ``outputs/demo/``, ``outputs/demo_keyframe/`` for the keyframe path). A re-run
reuses the collected store, the finished training run and the evaluation results when their
settings match; ``--force`` redoes everything.

``--env libero``: the scripted LIBERO experts (``pointact collect libero``'s collector, worker
processes, resumable), experiment ``libero_<suite>_demo``, and the standard protocol on the first
``--eval-episodes`` init states of every task with the suite's episode limit and wait steps; output
under ``outputs/demo_libero_<suite>/``. ``--tasks``, ``--episodes``, ``--steps``, ``--eval-episodes``
and ``--eval-max-steps`` shrink it.
"""

from __future__ import annotations

import argparse

from pointact.cli.errors import report_error
from pointact.eval.demo import (
    DEFAULT_EPISODES,
    DEFAULT_EVAL_EPISODES,
    DEFAULT_EVAL_MAX_STEPS,
    DEMO_ENVS,
    HEADS,
    KEYFRAME_RULE_CHOICES,
    LIBERO_DEFAULT_EPISODES,
    LIBERO_DEFAULT_EVAL_EPISODES,
    LIBERO_DEMO_SUITES,
)


def _csv(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--env", choices=DEMO_ENVS, default="metaworld",
                        help="metaworld (default): the embedded Meta-World suite; libero: a LIBERO suite (--suite)")
    parser.add_argument("--suite", choices=LIBERO_DEMO_SUITES, default="spatial",
                        help="--env libero: the suite (default spatial; experiment libero_<suite>_demo)")
    parser.add_argument("--head", choices=HEADS, default="regression",
                        help="regression: action chunks, closed-loop delta control (experiment metaworld_demo); "
                             "classification: the point-anchored keyframe head + a keypoint executor "
                             "(experiment metaworld_demo_keyframe; --env libero: libero_<suite>_demo_keyframe with the "
                             "LIBERO OSC executor)")
    parser.add_argument("--out", default=None,
                        help="output directory (default outputs/demo, outputs/demo_keyframe with --head classification, "
                             "outputs/demo_libero_<suite>[_keyframe] with --env libero)")
    parser.add_argument("--tasks", type=_csv, default=None, help="comma-separated Meta-World tasks (default: "
                        "pick-place, door-open, drawer-open, push, drawer-close, button-press-topdown; with "
                        "--head classification: pick-place, push, drawer-open, button-press-topdown); --env libero: "
                        "task indices of the suite (default: spatial 0-3,5-8, the tasks its expert solves; object 0-9)")
    parser.add_argument("--episodes", type=int, default=None,
                        help=f"expert episodes per task (default {DEFAULT_EPISODES}; libero {LIBERO_DEFAULT_EPISODES})")
    parser.add_argument("--eval-episodes", type=int, default=None,
                        help=f"eval episodes per task (default {DEFAULT_EVAL_EPISODES}, as pointact eval; libero: the "
                             f"first {LIBERO_DEFAULT_EVAL_EPISODES} of the 50 standard init states)")
    parser.add_argument("--steps", type=int, default=None, help="training steps (default: the experiment's)")
    parser.add_argument("--workers", type=int, default=2, help="worker processes of the collection and the evaluation")
    parser.add_argument("--experiment", default=None,
                        help="training experiment name (default: metaworld_demo, or metaworld_demo_keyframe; "
                             "--env libero: libero_<suite>_demo)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="training config override, repeatable (e.g. --set optim.lr=1e-3)")
    parser.add_argument("--eval-max-steps", type=int, default=None,
                        help=f"evaluation episode step limit (default {DEFAULT_EVAL_MAX_STEPS}, as pointact eval; "
                             "Meta-World's own is 500; the experts need <= ~110 steps on the demo tasks; libero: the "
                             "suite's protocol limit, spatial 220, object 280, after 10 wait steps)")
    parser.add_argument("--videos", type=int, default=1, help="rollout GIFs per task")
    parser.add_argument("--force", action="store_true", help="redo collection, training and evaluation")
    parser.add_argument("--oracle-seeds", type=int, default=5,
                        help="classification head: episodes per task of the keyframe oracle checked before training")
    parser.add_argument("--skip-oracle-check", action="store_true",
                        help="classification head: train even on tasks whose keyframe oracle fails")
    parser.add_argument("--keyframe-rule", choices=KEYFRAME_RULE_CHOICES, default="sparsest",
                        help="classification head: the keyframes it trains on; sparsest (default): per task the pause "
                             "rule (pauses and gripper changes) where the executor completes its replay on --oracle-seeds "
                             "training layouts, else the motion rule (plus path bends and contact onsets)")
    parser.add_argument("--observation-stride", type=int, default=None,
                        help="--env libero: render the recorded cameras at every k-th state and the keyframes only "
                             "(default: the regression experiment's policy.n_action_steps, 8, for either head: both read one "
                             "store; 1 = every state)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    from pointact.eval.demo import DemoConfig, format_demo_report, run_demo

    try:
        cfg = DemoConfig(env=args.env, suite=args.suite, head=args.head, out=args.out, tasks=tuple(args.tasks or ()),
                         episodes=args.episodes, eval_episodes=args.eval_episodes, eval_max_steps=args.eval_max_steps,
                         steps=args.steps, workers=args.workers, experiment=args.experiment,
                         overrides=tuple(args.overrides), videos=args.videos, force=args.force,
                         progress=not args.no_progress, oracle_seeds=args.oracle_seeds,
                         skip_oracle_check=args.skip_oracle_check, keyframe_rule=args.keyframe_rule,
                         observation_stride=args.observation_stride)
        result = run_demo(cfg)
    except ValueError as exc:  # a bad option / --set / experiment: the message says how to fix it
        return report_error("demo", exc, args, code=2, hint=True)
    print(format_demo_report(result, cfg.eval_episodes_per_task))  # noqa: T201 - CLI output
    return 0
