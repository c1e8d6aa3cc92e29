"""``pointact bench ablation`` / ``pointact bench robustness CKPT [CKPT ...]`` (see :mod:`pointact.cli.robustness`) /
``pointact bench keyframe-oracle``.

``bench keyframe-oracle --tasks all|a,b,c --seeds N``: the ceiling of keyframe control on each
Meta-World task, the expert's own keyframes replayed through the keypoint executor
(:mod:`pointact.eval.keyframe_oracle`); writes ``oracle.json``, ``oracle.md`` (a markdown table)
and ``oracle.png`` (``--baseline`` with an earlier run's ``oracle.json`` adds its bars and column).

``bench ablation``: the paper's Table III rows — EO1, EO1+Point, GR00T(arch), GR00T(arch)+Point,
PointACT — on the same data and budget.

A small, honest version of the paper's Table III on the embedded Meta-World suite: one set of
expert demonstrations, then each method trains with the ``metaworld_demo`` recipe (same steps,
batch, optimiser, point clouds, tiny random-weight VLM) and is evaluated on the same unseen
seeds. Prints a table (success per task and mean, 95% Wilson CIs) and writes a grouped chart.

The dual-system rows (PointACT, GR00T) keep the VLM frozen and read its features from the
demo's feature cache. EO1 / EO1+Point fine-tune the tiny VLM's language model (its vision tower
stays frozen), so cached LLM outputs would be stale after the first step: their rows run the VLM
on every training step and prediction, without the cache.

``--demo DIR`` reuses a finished ``pointact demo --out DIR`` run: its demonstrations (tasks and
episode count), its VLM feature cache, its PointACT checkpoint and evaluation (the ``pointact``
row), and its evaluation protocol (episodes, step limit) for every other method, so only the
baselines train.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import time
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

#: method name -> how its policy config differs from the demo's PointACT
METHODS = ("eo1", "eo1_point", "gr00t", "gr00t_point", "pointact")
EO1_METHODS = ("eo1", "eo1_point")
DEFAULT_TASKS = ("pick-place", "door-open", "drawer-open", "push")


def _csv(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("benchmark", choices=["ablation", "robustness", "keyframe-oracle"], help="which benchmark to run")
    parser.add_argument("checkpoints", nargs="*", default=[],
                        help="robustness: checkpoint directories (one curve each)")
    parser.add_argument("--out", default=None, help="output directory (default outputs/bench_<benchmark>)")
    parser.add_argument("--tasks", type=_csv, default=list(DEFAULT_TASKS),
                        help="comma-separated Meta-World tasks (keyframe-oracle: 'all' = the 50)")
    parser.add_argument("--methods", type=_csv, default=list(METHODS), help=f"subset of {','.join(METHODS)}")
    parser.add_argument("--episodes", type=int, default=20, help="expert episodes per task")
    parser.add_argument("--eval-episodes", type=int, default=10, help="evaluation episodes per task")
    parser.add_argument("--eval-max-steps", type=int, default=None,
                        help="evaluation episode step limit (default 300; keyframe-oracle: the evaluation protocol's 250)")
    parser.add_argument("--steps", type=int, default=None, help="training steps per method (default: the demo's)")
    parser.add_argument("--workers", type=int, default=2, help="collection worker processes")
    parser.add_argument("--demo", default=None, metavar="DIR",
                        help="reuse a finished `pointact demo --out DIR` run: its episodes, VLM cache, PointACT "
                             "result and evaluation protocol (only the baselines train)")
    parser.add_argument("--force", action="store_true", help="redo collection, training and evaluation")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    oracle = parser.add_argument_group("keyframe-oracle")
    oracle.add_argument("--seeds", type=int, default=10, help="episodes per task (seeds from the evaluation's first)")
    oracle.add_argument("--max-keyframes", type=int, default=None,
                        help="keypose predictions per episode (default: the keyframe evaluation's)")
    oracle.add_argument("--bend-tol-cm", type=float, default=1.0,
                        help="the keyframe rule's path-bend tolerance in cm; 0 = pauses and gripper changes only")
    oracle.add_argument("--no-contact-onsets", action="store_true",
                        help="the keyframe rule without contact onsets (frames where an object starts to move)")
    oracle.add_argument("--executor-set", action="append", default=[], metavar="KEY=VALUE",
                        help="MetaWorldExecutorConfig override, repeatable (e.g. --executor-set straight_line=false)")
    oracle.add_argument("--baseline", default=None, metavar="JSON",
                        help="an earlier oracle.json: its success per task is shown beside this run's")
    from pointact.cli.robustness import add_robustness_arguments

    add_robustness_arguments(parser)


def method_config(base: Any, method: str) -> Any:
    """The demo's TrainConfig with ``method``'s policy (everything else — the budget — unchanged)."""
    from pointact.policy import EO1Config, Gr00tConfig
    from pointact.policy._tiny import tiny_ptv3_config

    if method == "pointact":
        return base
    p = base.policy
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose from {METHODS}")
    points = method in ("eo1_point", "gr00t_point")
    # everything but the expert is the demo's: recipe, chunking, layout, normalisation; the data side
    # reads use_points from the policy (DataConfig.resolve)
    shared = dict(
        ptv3=tiny_ptv3_config(in_channels=p.point_cloud.in_channels, patch_size=128) if points else None,
        feat_norm=p.feat_norm,
        point_cloud=p.point_cloud,
        chunk_size=p.chunk_size,
        n_action_steps=p.n_action_steps,
        state_dim=p.state_dim,
        action_dim=p.action_dim,
    )
    name = f"metaworld_demo_{method}"
    if method in EO1_METHODS:  # the monolithic rows: the same tiny Qwen2.5-VL, its LLM fine-tuned
        policy = EO1Config.tiny(use_points=points, vlm=dataclasses.replace(p.vlm, freeze=False), **shared)
        return dataclasses.replace(base, policy=policy, name=name, vlm_cache_dir="")
    policy = Gr00tConfig.tiny(use_points="last_stage" if points else "none", vlm=p.vlm, **shared)
    return dataclasses.replace(base, policy=policy, name=name)


def _finished_demo(path: Path) -> dict[str, Any]:
    """What ``--demo`` reuses from a finished ``pointact demo --out path`` run (errors say what is missing)."""
    def read(name: str) -> dict[str, Any]:
        f = path / name
        if not f.is_file():
            raise FileNotFoundError(f"--demo {path}: {name} is missing; run `pointact demo --out {path}` to the end first")
        return json.loads(f.read_text())

    collected, results = read("collect_summary.json"), read("eval/results.json")
    stamp = results.get("demo_stamp")
    if not stamp:
        raise ValueError(f"--demo {path}: eval/results.json was not written by `pointact demo` (no demo_stamp)")
    timings = read("demo_timings.json") if (path / "demo_timings.json").is_file() else {}
    return {
        "dir": path,
        "tasks": list(collected["request"]["tasks"]),
        "results": results,
        "eval_episodes": int(stamp["episodes"]),
        "eval_max_steps": int(stamp["max_steps"]),
        "train_eval_s": float(timings.get("train_s", 0.0)) + float(timings.get("eval_s", 0.0)),
    }


def run(args: argparse.Namespace) -> int:
    if args.benchmark == "robustness":
        from pointact.cli.robustness import run_robustness

        return run_robustness(args)
    if args.benchmark == "keyframe-oracle":
        from pointact.cli.errors import report_error

        try:
            return _run_keyframe_oracle(args)
        except ValueError as exc:  # a bad task name / setting: the message says how to fix it
            return report_error("bench", exc, args, code=2)
    return _run_ablation(args)


def _setting(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` -> ``(key, value)`` with the value read as JSON where it parses (numbers, true / false)."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise ValueError(f"--executor-set takes KEY=VALUE (e.g. straight_line=false), got {text!r}")
    try:
        parsed = json.loads(value)
    except json.JSONDecodeError:
        parsed = value
    return key.strip(), parsed


def _run_keyframe_oracle(args: argparse.Namespace) -> int:
    from pointact.envs.metaworld import all_task_names
    from pointact.eval.keyframe_oracle import (
        OracleConfig,
        format_oracle_markdown,
        run_keyframe_oracle,
        write_oracle_results,
    )

    tasks = all_task_names() if args.tasks == ["all"] else list(args.tasks)
    if args.bend_tol_cm < 0:
        raise ValueError(f"--bend-tol-cm must be >= 0 cm (0 = no path bends), got {args.bend_tol_cm}")
    baseline = None
    if args.baseline:
        path = Path(args.baseline)
        if not path.is_file():
            raise ValueError(f"--baseline {path}: no such file; pass the oracle.json of an earlier run")
        baseline = json.loads(path.read_text())
    cfg = OracleConfig(seeds=args.seeds, max_steps=args.eval_max_steps, max_keyframes=args.max_keyframes,
                       bend_tol_cm=args.bend_tol_cm or None, contact_onsets=not args.no_contact_onsets,
                       executor=tuple(_setting(s) for s in args.executor_set))
    results = run_keyframe_oracle(tasks, cfg, workers=args.workers, progress=not args.no_progress)
    paths = write_oracle_results(results, Path(args.out or "outputs/bench_keyframe_oracle"), baseline)
    print(format_oracle_markdown(results, baseline))  # noqa: T201 - CLI output
    print(f"{results['wall_s']:.0f} s; wrote {paths['json']}, {paths['markdown']}, {paths['chart']}")  # noqa: T201
    return 0


def _run_ablation(args: argparse.Namespace) -> int:
    from pointact.envs.metaworld import canonical_task_name
    from pointact.eval.demo import demo_train_config, stage_collect, stage_eval, stage_train
    from pointact.eval.plots import save_success_chart

    t0 = time.perf_counter()
    out = Path(args.out or "outputs/bench_ablation")
    out.mkdir(parents=True, exist_ok=True)
    progress = not args.no_progress
    demo = _finished_demo(Path(args.demo)) if args.demo else None
    if demo is not None:
        tasks, episodes_dir, vlm_cache = demo["tasks"], demo["dir"] / "episodes", demo["dir"] / "vlm_cache"
        eval_episodes, eval_max_steps = demo["eval_episodes"], demo["eval_max_steps"]
        logger.info("reusing the demo run %s: %d tasks, PointACT row from its evaluation", demo["dir"], len(tasks))
    else:
        tasks = [canonical_task_name(t) for t in args.tasks]
        stage_collect(out, tasks, args.episodes, args.workers, args.force, progress)
        episodes_dir, vlm_cache = out / "episodes", out / "vlm_cache"
        eval_episodes, eval_max_steps = args.eval_episodes, args.eval_max_steps or 300
    rows: dict[str, dict[str, Any]] = {}
    timing: dict[str, float] = {}
    for method in args.methods:
        t = time.perf_counter()
        if method == "pointact" and demo is not None:
            res, timing[method] = demo["results"], demo["train_eval_s"]
        else:
            base = demo_train_config(out / method, episodes_dir, steps=args.steps)
            cfg = method_config(base, method)
            # a frozen VLM's features come from the shared cache; a fine-tuned one (EO1) runs every step
            cfg = dataclasses.replace(cfg, vlm_cache_dir=str(vlm_cache) if cfg.policy.vlm.freeze else None)
            ckpt = stage_train(cfg, args.force, progress)
            res = stage_eval(ckpt, out / method, tasks, eval_episodes, 0, args.force, progress, eval_max_steps)
            timing[method] = time.perf_counter() - t
        rows[method] = {**res["tasks"], "mean": {"rate": res["mean_success"], "ci_low": res["overall"]["ci_low"],
                                                 "ci_high": res["overall"]["ci_high"],
                                                 "trials": res["overall"]["trials"]}}
    chart = save_success_chart(rows, out / "ablation.png", title="Meta-World ablation: success (95% Wilson CI)")
    (out / "ablation.json").write_text(json.dumps({"tasks": tasks, "results": rows, "wall_s": timing}, indent=2))
    width = max(10, *(len(t) for t in tasks))
    lines = [f"{'method':<12} " + " ".join(f"{t[:width]:>{width}}" for t in [*tasks, "mean"]) + "   train+eval s"]
    for method, r in rows.items():
        cells = [f"{100 * r[t]['rate']:.0f}% [{100 * r[t]['ci_low']:.0f},{100 * r[t]['ci_high']:.0f}]"
                 for t in [*tasks, "mean"]]
        lines.append(f"{method:<12} " + " ".join(f"{c:>{width}}" for c in cells) + f"   {timing[method]:.0f}")
    lines.append(f"chart: {chart}   total {(time.perf_counter() - t0) / 60:.1f} min")
    print("\n".join(lines))  # noqa: T201 - CLI output
    return 0
