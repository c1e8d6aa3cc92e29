"""``pointact bench so101-finetune``: the paper's SO-100 claim in simulation — fine-tuning from a Meta-World
checkpoint (``--init_from``) against training from scratch, on the SO-101 arm, over demonstration budgets.

1. ``pointact collect so101``: ``max(--budgets)`` scripted pick-and-place demonstrations (joint targets),
   resumable; the expert's success rate over every layout it tried (``expert.json``);
2. the Meta-World source: ``--init-from CKPT``, or the ``metaworld_demo_xyz_rgb`` run trained here on
   the demo suite (``--source-episodes`` per task, ``--source-steps``);
3. per budget ``B``: ``so101_pick_place`` on the first ``B`` demonstrations, once from scratch and once
   ``--init_from`` the source (same data, steps, batch, seed, shared VLM feature cache); with
   ``--seeds K`` each of them with training seeds 0 .. K-1 (``seed`` and ``data.seed``; the source is one run);
4. each checkpoint evaluated on the same unseen seeds (``pointact eval --env so101``'s protocol:
   seeds from 1 000 000, ``--eval-episodes``, ``--eval-max-steps``);
5. a table (success with 95 % Wilson intervals, per budget and arm, the training seeds' episodes pooled,
   each seed's count beside it; the expert's rate), a chart (``so101_finetune.png``) and
   ``so101_finetune.json`` under ``--out``.

Finished stages are reused (same config); ``--force`` redoes them. The full run
(``--budgets 10,25,50``, the experiments' steps, 20 evaluation episodes) is hours of CPU; ``--steps 4
--budgets 2,3 --eval-episodes 2 --source-steps 4`` checks the whole path in minutes.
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

ARMS = ("scratch", "finetuned")
SO101_EXPERIMENT = "so101_pick_place"
SOURCE_EXPERIMENT = "metaworld_demo_xyz_rgb"


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _with_steps(cfg: Any, steps: int | None) -> Any:
    """``cfg`` with ``steps`` (and a warm-up of at most a tenth of them)."""
    if steps is None:
        return cfg
    warmup = min(cfg.schedule.warmup_steps, max(steps // 10, 0))
    return dataclasses.replace(cfg, steps=steps, schedule=dataclasses.replace(cfg.schedule, warmup_steps=warmup))


def collect_demonstrations(out: Path, episodes: int, workers: int, progress: bool) -> dict[str, Any]:
    """The SO-101 demonstrations under ``out/episodes`` (resumed) and the expert's cumulative success rate."""
    from pointact.envs.so101.collect import SO101CollectConfig, collect_so101

    summary = collect_so101(SO101CollectConfig(episodes=episodes, workers=workers), out / "episodes", progress)
    path = out / "expert.json"
    before = _read_json(path) or {"tried": 0, "failed": 0}
    tried = before["tried"] + summary["expert_attempts"]["tried"]
    failed = before["failed"] + summary["expert_attempts"]["failed"]
    expert = {"tried": tried, "failed": failed, "rate": (tried - failed) / tried if tried else None}
    if tried:
        from pointact.eval.stats import wilson_interval

        expert["ci_low"], expert["ci_high"] = wilson_interval(tried - failed, tried)
    path.write_text(json.dumps(expert, indent=2))
    return expert


def source_checkpoint(args: argparse.Namespace, out: Path, progress: bool) -> Path:
    """``--init-from``, or the Meta-World ``metaworld_demo_xyz_rgb`` run trained under ``out/source``.

    The path is resolved (``checkpoints/last`` -> its ``step_*`` directory): it is the fine-tuned runs'
    ``init_from``, so a second call, which finds the source trained and gets ``last`` back, must name
    the same checkpoint for their finished runs to be reused."""
    if args.init_from:
        return Path(args.init_from).resolve()
    from pointact.envs.metaworld import DEMO_TASKS
    from pointact.eval.demo import demo_train_config, recording_cameras, stage_collect, stage_train

    src = out / "source"
    src.mkdir(parents=True, exist_ok=True)
    cfg = _with_steps(demo_train_config(src, src / "episodes", experiment=SOURCE_EXPERIMENT), args.source_steps)
    stage_collect(src, list(DEMO_TASKS), args.source_episodes, args.workers, args.force, progress,
                  cameras=recording_cameras(cfg))  # the cameras the source recipe's cloud reads
    return stage_train(cfg, args.force, progress).resolve()


def run_name(arm: str, budget: int, seed: int = 0) -> str:
    """The run directory of one cell and training seed under ``--out`` (seed 0 has no suffix)."""
    return f"{arm}_{budget}" if seed == 0 else f"{arm}_{budget}_seed{seed}"


def arm_config(out: Path, arm: str, budget: int, source: Path, steps: int | None, seed: int = 0) -> Any:
    """``so101_pick_place`` on the first ``budget`` demonstrations of ``out/episodes``, training seed
    ``seed`` (``seed`` and ``data.seed``); ``finetuned`` starts ``--init_from`` the source checkpoint."""
    from pointact.train.experiments import get_config

    cfg = get_config(SO101_EXPERIMENT, {"data.root": str(out / "episodes"),
                                        "output_dir": str(out / run_name(arm, budget, seed) / "train"),
                                        "vlm_cache_dir": str(out / "vlm_cache")})
    cfg = dataclasses.replace(cfg, seed=seed,
                              data=dataclasses.replace(cfg.data, episodes=tuple(range(budget)), seed=seed),
                              init_from=str(source) if arm == "finetuned" else "")
    return _with_steps(cfg, steps)


def eval_protocol(episodes: int, max_steps: int) -> Any:
    """The so101 evaluation protocol with ``episodes`` episodes of at most ``max_steps`` control steps
    (seeds from :data:`pointact.envs.so101.EVAL_SEED_BASE`, never a training layout)."""
    from pointact.envs.base import EvalProtocol
    from pointact.envs.so101 import EVAL_SEED_BASE

    return EvalProtocol(episodes_per_task=episodes, max_steps=max_steps, parallel_envs=min(10, episodes),
                        first_seed=EVAL_SEED_BASE, videos_per_task=1)


def eval_stamp(checkpoint: Path, episodes: int, max_steps: int) -> dict[str, Any]:
    """What an evaluation's results depend on: the weights (:func:`pointact.eval.demo.checkpoint_stamp`)
    and the protocol."""
    from pointact.eval.demo import checkpoint_stamp

    return {**checkpoint_stamp(checkpoint), "episodes": episodes, "max_steps": max_steps}


def evaluate_arm(checkpoint: Path, out: Path, episodes: int, max_steps: int, force: bool,
                 progress: bool) -> dict[str, Any]:
    """The checkpoint on the so101 protocol's unseen seeds (``results.json`` under ``<out>/eval``, reused unless
    ``force`` or its :func:`eval_stamp` differs)."""
    from pointact.eval import evaluate

    path = out / "eval" / "results.json"
    done = _read_json(path)
    stamp = json.loads(json.dumps(eval_stamp(checkpoint, episodes, max_steps)))
    if not force and done and done.get("so101_stamp") == stamp:
        logger.info("reusing the evaluation in %s (--force to re-evaluate)", path.parent)
        return done
    results = evaluate(str(checkpoint), "so101", protocol=eval_protocol(episodes, max_steps), out_dir=out / "eval",
                       progress=progress)
    results["so101_stamp"] = stamp
    path.write_text(json.dumps(results, indent=2))
    return results


def check_arguments(args: argparse.Namespace) -> list[int]:
    """The sorted budgets, after refusing what would fail only after hours of training: counts below 1,
    a budget whose collection would reach the evaluation seeds, and an ``--init-from`` checkpoint that cannot start ``so101_pick_place`` (missing, not a
    checkpoint, another policy type or another expert; :func:`pointact.train.init_from.check_init_from`).

    Raises:
        ValueError: the message names the flag and what to pass instead.
    """
    budgets = sorted(set(args.budgets))
    if not budgets or budgets[0] < 1:
        raise ValueError(f"--budgets must be positive episode counts, e.g. 10,25,50; got {args.budgets}")
    counts = {"--eval-episodes": args.eval_episodes, "--eval-max-steps": args.eval_max_steps, "--seeds": args.seeds,
              "--steps": args.steps, "--source-steps": args.source_steps, "--source-episodes": args.source_episodes,
              "--workers": args.workers}
    for flag, value in counts.items():
        if value is not None and value < 1:
            raise ValueError(f"{flag} must be >= 1, got {value}")
    from pointact.envs.so101.collect import SO101CollectConfig

    try:  # the collection of max(budgets): its training seeds must stay below the evaluation seeds
        SO101CollectConfig(episodes=budgets[-1], workers=args.workers)
    except ValueError as exc:
        raise ValueError(f"--budgets {budgets[-1]} is too large: {exc}") from exc
    if args.init_from:
        from pointact.train.init_from import check_init_from

        target = arm_config(Path(args.out or "."), "finetuned", budgets[0], Path(args.init_from), args.steps)
        check_init_from(args.init_from, target.policy.to_dict())
    return budgets


def format_table(rows: dict[str, dict[str, dict[str, Any]]], budgets: list[int], expert: dict[str, Any]) -> str:
    """Markdown: one row per arm, one column per budget, ``rate [ci_low, ci_high]`` in percent of the
    pooled episodes, and each training seed's successes where there are several."""
    head = "| start | " + " | ".join(f"{b} demos" for b in budgets) + " |"
    lines = [head, "|---|" + "---|" * len(budgets)]
    for arm in ARMS:
        cells = []
        for r in (rows[arm][str(b)] for b in budgets):
            cell = f"{100 * r['rate']:.0f}% [{100 * r['ci_low']:.0f}, {100 * r['ci_high']:.0f}] ({r['successes']}/{r['trials']})"
            if len(r.get("seed_successes", [])) > 1:
                cell += "; seeds " + " / ".join(str(k) for k in r["seed_successes"])
            cells.append(cell)
        lines.append(f"| {arm} | " + " | ".join(cells) + " |")
    if expert.get("rate") is not None:
        lines.append(f"\nscripted expert: {100 * expert['rate']:.1f}% [{100 * expert['ci_low']:.1f}, "
                     f"{100 * expert['ci_high']:.1f}] ({expert['tried'] - expert['failed']}/{expert['tried']} layouts)")
    return "\n".join(lines)


def run_so101_finetune(args: argparse.Namespace) -> int:
    from pointact.eval.demo import stage_train
    from pointact.eval.plots import save_success_chart
    from pointact.eval.seeds import summarize_seeds

    t0 = time.perf_counter()
    try:
        budgets = check_arguments(args)
    except ValueError as exc:  # InitFromError is one
        logger.error("pointact bench so101-finetune: %s", exc)
        return 2
    out = Path(args.out or "outputs/bench_so101_finetune")
    out.mkdir(parents=True, exist_ok=True)
    progress = not args.no_progress
    expert = collect_demonstrations(out, budgets[-1], args.workers, progress)
    source = source_checkpoint(args, out, progress)
    rows: dict[str, dict[str, dict[str, Any]]] = {arm: {} for arm in ARMS}
    timing: dict[str, float] = {}
    seeds = list(range(args.seeds or 1))
    for budget in budgets:
        for arm in ARMS:
            results = []
            for seed in seeds:
                t = time.perf_counter()
                cfg = arm_config(out, arm, budget, source, args.steps, seed)
                ckpt = stage_train(cfg, args.force, progress)
                results.append(evaluate_arm(ckpt, out / run_name(arm, budget, seed), args.eval_episodes,
                                            args.eval_max_steps, args.force, progress))
                timing[run_name(arm, budget, seed)] = time.perf_counter() - t
            (task,) = summarize_seeds(results, seeds)["tasks"].values()
            per_seed = [int(next(iter(r["tasks"].values()))["successes"]) for r in results]
            rows[arm][str(budget)] = {**task["pooled"], "seed_successes": per_seed, "seed_mean": task["mean"],
                                      "seed_sd": task["sd"]}
            logger.info("%s, %d demonstrations: %d/%d (training seeds: %s)", arm, budget, task["pooled"]["successes"],
                        task["pooled"]["trials"], per_seed)
    chart = save_success_chart(rows, out / "so101_finetune.png",
                               title="SO-101 pick-place: success vs demonstrations (95% Wilson CI)")
    table = format_table(rows, budgets, expert)
    total = time.perf_counter() - t0
    (out / "so101_finetune.json").write_text(json.dumps(
        {"budgets": budgets, "results": rows, "expert": expert, "source_checkpoint": str(source),
         "steps": args.steps, "training_seeds": seeds, "eval_episodes": args.eval_episodes, "eval_max_steps": args.eval_max_steps,
         "wall_s": {**timing, "total": total}}, indent=2))
    print(f"{table}\nchart: {chart}   total {total / 60:.1f} min")  # noqa: T201 - CLI output
    return 0
