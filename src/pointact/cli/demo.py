"""``pointact demo`` (= ``make demo``): collect -> train -> evaluate on the embedded Meta-World suite.

1. collect scripted-expert demonstrations of the demo tasks (parallel workers),
2. train the ``metaworld_demo`` experiment: a small PointACT with the *tiny offline Qwen2.5-VL*
   backbone (random weights: no model download; the policy learns from points + state),
3. evaluate on unseen seeds and print the success table and where the chart / videos are.

``--head classification`` runs the keyframe path instead: the collected episodes carry their
keyframes (:mod:`pointact.envs.keyframes`), ``metaworld_demo_keyframe`` trains the point-anchored
classification head on next-keyframe poses, and the evaluation drives a keypoint executor with its
predictions (:mod:`pointact.eval.keyframe`), reporting keyframes per episode and executor failures.

Everything goes under ``--out`` (default ``outputs/demo/``). A re-run reuses the collected
store, the finished training run and the evaluation results when their settings match;
``--force`` redoes everything.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import time
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

#: Successful expert episodes collected per task.
DEFAULT_EPISODES = 25
#: Evaluation episodes per task.
DEFAULT_EVAL_EPISODES = 20
#: Evaluation step limit per episode.
DEFAULT_EVAL_MAX_STEPS = 250
#: Expert steps recorded past the first success for the keyframe path: the last keyframe pose is
#: then inside the success region, not on its boundary (the experts stop at the first success).
KEYFRAME_POST_SUCCESS_STEPS = 8
#: ``--head`` choices -> (default experiment, default output directory).
HEADS = {"regression": ("metaworld_demo", "outputs/demo"),
         "classification": ("metaworld_demo_keyframe", "outputs/demo_keyframe")}


def _csv(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--head", choices=HEADS, default="regression",
                        help="regression: action chunks, closed-loop delta control (experiment metaworld_demo); "
                             "classification: the point-anchored keyframe head + a keypoint executor "
                             "(experiment metaworld_demo_keyframe)")
    parser.add_argument("--out", default=None,
                        help="output directory (default outputs/demo, outputs/demo_keyframe with --head classification)")
    parser.add_argument("--tasks", type=_csv, default=None, help="comma-separated Meta-World tasks (default: "
                        "pick-place, door-open, drawer-open, push, drawer-close, button-press-topdown; with "
                        "--head classification: pick-place, push, drawer-open, button-press-topdown)")
    parser.add_argument("--episodes", type=int, default=DEFAULT_EPISODES, help="expert episodes per task")
    parser.add_argument("--eval-episodes", type=int, default=DEFAULT_EVAL_EPISODES, help="eval episodes per task")
    parser.add_argument("--steps", type=int, default=None, help="training steps (default: the experiment's)")
    parser.add_argument("--workers", type=int, default=2, help="collection worker processes")
    parser.add_argument("--experiment", default=None,
                        help="training experiment name (default: metaworld_demo, or metaworld_demo_keyframe)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="training config override, repeatable (e.g. --set optim.lr=1e-3)")
    parser.add_argument("--eval-max-steps", type=int, default=DEFAULT_EVAL_MAX_STEPS,
                        help="evaluation episode step limit (Meta-World's own is 500; the experts need <= ~110 "
                             "steps on the demo tasks)")
    parser.add_argument("--videos", type=int, default=1, help="rollout GIFs per task")
    parser.add_argument("--force", action="store_true", help="redo collection, training and evaluation")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def demo_env_config():
    """Cameras and image size of the demo's recordings (and therefore of its evaluation)."""
    from pointact.envs.metaworld import MetaWorldEnvConfig

    return MetaWorldEnvConfig(image_size=128, cameras=("corner4", "topview"))


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def stage_collect(out: Path, tasks: list[str], episodes: int, workers: int, force: bool,
                  progress: bool, post_success_steps: int = 0) -> dict[str, Any]:
    """Collect unless a complete store with the same tasks / episode count exists."""
    from dataclasses import asdict

    from pointact.envs.collect import collect_metaworld

    store = out / "episodes"
    marker = out / "collect_summary.json"
    env_cfg = demo_env_config()
    # JSON-normalised (tuples -> lists) so it compares equal to the marker read back from disk
    want = json.loads(json.dumps({"tasks": tasks, "episodes_per_task": episodes, "env": asdict(env_cfg)}))
    if post_success_steps:
        want["post_success_steps"] = post_success_steps
    done = _read_json(marker)
    if not force and done and done.get("request") == want and store.is_dir():
        logger.info("reusing %d collected episodes in %s (--force to re-collect)", done["episodes"], store)
        return done
    if store.exists():
        shutil.rmtree(store)
    summary = collect_metaworld(tasks, episodes, store, workers=workers, seed=0, env=env_cfg, progress=progress,
                                post_success_steps=post_success_steps)
    summary["request"] = want
    marker.write_text(json.dumps(summary, indent=2))
    return summary


def _train_config(args: argparse.Namespace, out: Path, store: Path):
    from pointact.train.experiments import get_config

    overrides = {"data.root": str(store), "output_dir": str(out / "train"), "vlm_cache_dir": str(out / "vlm_cache")}
    for item in args.overrides:
        if "=" not in item:
            raise ValueError(f"--set needs KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        overrides[k.strip()] = v.strip()
    if args.steps is not None:  # last, so a smaller --set schedule.warmup_steps is already in place
        overrides["steps"] = str(args.steps)
    return get_config(args.experiment, overrides)


def stage_train(cfg, force: bool, progress: bool = True) -> Path:
    """Train unless the run directory holds a finished run of the same config; returns its checkpoint."""
    from pointact.train.trainer import train

    run_dir = Path(cfg.run_dir)
    last = run_dir / "checkpoints" / "last"
    state = _read_json(last / "training_state" / "state.json") or _read_json(last / "state" / "state.json")
    saved_cfg = _read_json(run_dir / "train_config.json")
    if (not force and last.exists() and saved_cfg == json.loads(cfg.to_json())
            and state is not None and int(state.get("step", -1)) >= cfg.steps):
        logger.info("reusing the finished training run %s (--force to retrain)", run_dir)
        return last
    if force or saved_cfg != json.loads(cfg.to_json()):
        if run_dir.exists():
            shutil.rmtree(run_dir)
        resume = False
    else:
        resume = last.exists()  # an interrupted run of the same config: continue it
    vlm = getattr(cfg.policy, "vlm", None)
    if vlm is not None and getattr(vlm, "model_path", "") == "tiny":
        logger.warning("the demo's VLM is the tiny offline Qwen2.5-VL with RANDOM weights (no download): "
                       "it gives the policy no pretrained vision-language knowledge; points + state carry the task")
    t0 = time.perf_counter()  # train() sets the thread policy (cores - data workers, TrainConfig.num_threads)
    result = train(cfg, resume=resume, progress=progress)
    logger.info("trained %d steps in %.0f s -> %s", result.step, time.perf_counter() - t0, result.last_checkpoint)
    from accelerate import PartialState

    PartialState().destroy_process_group()
    return Path(result.last_checkpoint or last)


def stage_eval(checkpoint: Path, out: Path, tasks: list[str], episodes: int, videos: int, force: bool,
               progress: bool, max_steps: int = DEFAULT_EVAL_MAX_STEPS, head: str = "regression") -> dict[str, Any]:
    """Evaluate unless results of the same checkpoint and settings exist: closed-loop chunks
    (regression head) or keyframe control (classification head, :mod:`pointact.eval.keyframe`)."""
    from pointact.eval.metaworld import evaluate_metaworld

    eval_dir = out / "eval"
    weights = checkpoint / "model.safetensors"
    stamp = {"checkpoint": str(checkpoint.resolve()), "mtime": weights.stat().st_mtime if weights.exists() else 0,
             "tasks": tasks, "episodes": episodes, "max_steps": max_steps}
    if head != "regression":
        stamp["head"] = head
    prev = _read_json(eval_dir / "results.json")
    if not force and prev and prev.get("demo_stamp") == stamp:
        logger.info("reusing evaluation results in %s (--force to re-evaluate)", eval_dir)
        return prev
    from dataclasses import replace

    env = replace(demo_env_config(), max_episode_steps=max_steps)
    if head == "classification":
        from pointact.eval.keyframe import evaluate_keyframe_policy

        results = evaluate_keyframe_policy(checkpoint, tasks, episodes, out_dir=eval_dir, env=env,
                                           videos_per_task=videos, progress=progress, batch_envs=min(episodes, 20))
    else:
        results = evaluate_metaworld(checkpoint, tasks, episodes, out_dir=eval_dir, env=env,
                                     videos_per_task=videos, progress=progress, batch_envs=min(episodes, 20))
    results["demo_stamp"] = stamp
    (eval_dir / "results.json").write_text(json.dumps(results, indent=2))
    return results


def run(args: argparse.Namespace) -> int:
    from pointact.envs.metaworld import DEMO_TASKS, canonical_task_name
    from pointact.eval.keyframe import format_keyframe_table
    from pointact.eval.metaworld import format_results_table
    from pointact.train.experiments import KEYFRAME_DEMO_TASKS

    t0 = time.perf_counter()
    head = getattr(args, "head", "regression")
    default_experiment, default_out = HEADS[head]
    args.experiment = args.experiment or default_experiment
    out = Path(args.out or default_out)
    out.mkdir(parents=True, exist_ok=True)
    default_tasks = KEYFRAME_DEMO_TASKS if head == "classification" else DEMO_TASKS
    tasks = [canonical_task_name(t) for t in (args.tasks or default_tasks)]
    progress = not args.no_progress
    timings: dict[str, float] = {}

    t = time.perf_counter()
    collected = stage_collect(out, tasks, args.episodes, args.workers, args.force, progress,
                              KEYFRAME_POST_SUCCESS_STEPS if head == "classification" else 0)
    timings["collect_s"] = time.perf_counter() - t
    logger.info("[1/3] demonstrations: %d episodes, %d steps", collected["episodes"], collected["steps"])

    t = time.perf_counter()
    cfg = _train_config(args, out, out / "episodes")
    checkpoint = stage_train(cfg, args.force, progress)
    timings["train_s"] = time.perf_counter() - t
    logger.info("[2/3] policy: %s", checkpoint)

    t = time.perf_counter()
    results = stage_eval(checkpoint, out, tasks, args.eval_episodes, args.videos, args.force, progress,
                         args.eval_max_steps, head=head)
    timings["eval_s"] = time.perf_counter() - t
    timings["total_s"] = time.perf_counter() - t0
    (out / "demo_timings.json").write_text(json.dumps(timings, indent=2))

    lines = [
        "",
        f"PointACT demo on Meta-World, {head} head ({len(tasks)} tasks, {args.eval_episodes} unseen-seed "
        "episodes each)",
        format_keyframe_table(results) if head == "classification" else format_results_table(results),
        f"wall time: collect {timings['collect_s']:.0f} s, train {timings['train_s']:.0f} s, "
        f"eval {timings['eval_s']:.0f} s, total {timings['total_s'] / 60:.1f} min (reused stages count ~0)",
        f"chart:   {results.get('chart')}",
        f"results: {out / 'eval' / 'results.json'}",
        f"videos:  {out / 'eval' / 'videos'}",
        f"policy:  {checkpoint}",
    ]
    print("\n".join(lines))  # noqa: T201 - CLI output
    return 0
