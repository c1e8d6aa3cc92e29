"""``pointact bench ablation`` / ``pointact bench seeds`` / ``pointact bench robustness CKPT [CKPT ...]``
(see :mod:`pointact.cli.robustness`) / ``pointact bench so101-finetune`` (see :mod:`pointact.cli.so101_finetune`).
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
baselines train. A LIBERO demo run (``pointact demo --env libero --suite spatial --out DIR``) gives
the LIBERO rows: every method on its store with its recipe (``libero_<suite>_demo``: the tiny VLM
trained with the expert, so no row reads a feature cache) and evaluated on the same standard init
states of its suite.

``bench seeds``: one config (``--experiment``, default ``metaworld_demo`` or the ``--demo`` run's, with ``--set``
overrides) trained with ``--seeds K`` training seeds (``seed`` and ``data.seed`` = 0 .. K-1: the
initialisation, the sample order and the augmentation draws), each evaluated on the same unseen
episodes; prints every seed's success per task, the mean ± sd over seeds and the pooled rate with
its 95% Wilson interval (:mod:`pointact.eval.seeds`), and writes ``seeds.json`` and a chart.
``--demo DIR`` trains on that demo run's store with its VLM feature cache and evaluates under its
protocol (a LIBERO run: its suite's standard init states); the experiment defaults to the demo's,
and the seed-0 run of the demo's own config is the demo's (reused, not retrained).
``--tasks`` keeps only those tasks' episodes for training and evaluation, ``--steps`` shortens
every training: both make it a smaller problem than the demo's, to be reported as such.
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


def budgets(text: str) -> list[int]:
    """``"10,25,50"`` -> ``[10, 25, 50]`` (argparse names the function in its error: "invalid budgets value")."""
    return [int(t) for t in _csv(text)]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("benchmark", choices=["ablation", "seeds", "robustness", "so101-finetune", "keyframe-oracle"],
                        help="which benchmark to run")
    parser.add_argument("checkpoints", nargs="*", default=[],
                        help="robustness: checkpoint directories (one curve each)")
    parser.add_argument("--out", default=None, help="output directory (default outputs/bench_<benchmark>)")
    parser.add_argument("--tasks", type=_csv, default=None,
                        help="comma-separated Meta-World tasks (default: ablation, robustness "
                             f"{','.join(DEFAULT_TASKS)}; seeds: the demo's six, or the --demo run's; keyframe-oracle: "
                             "'all' = the 50)")
    parser.add_argument("--methods", type=_csv, default=list(METHODS), help=f"subset of {','.join(METHODS)}")
    parser.add_argument("--episodes", type=int, default=None,
                        help="expert episodes per task (default: ablation 20; seeds 25, the demo's)")
    parser.add_argument("--eval-episodes", type=int, default=None,
                        help="evaluation episodes per task (default: ablation, robustness 10; seeds 20, the demo's; so101-finetune 20)")
    parser.add_argument("--eval-max-steps", type=int, default=None,
                        help="evaluation episode step limit (default: ablation, robustness 300; seeds 250, the demo's; so101-finetune 100; keyframe-oracle: the evaluation protocol's 250)")
    parser.add_argument("--steps", type=int, default=None, help="training steps per method (default: the demo's)")
    parser.add_argument("--workers", type=int, default=2, help="collection worker processes")
    parser.add_argument("--demo", default=None, metavar="DIR",
                        help="reuse a finished `pointact demo --out DIR` run: its episodes, VLM cache and evaluation "
                             "protocol, and its PointACT result where --set / --steps leave the demo's config as it "
                             "was (then only the baselines train)")
    parser.add_argument("--seeds", type=int, default=None,
                        help="seeds: training seeds 0 .. K-1 (default 3); so101-finetune: training seeds 0 .. K-1 per "
                             "cell (default 1); keyframe-oracle: episodes per task, seeds from the evaluation's first "
                             "(default 10)")
    parser.add_argument("--experiment", default=None,
                        help="seeds: the training experiment (default: the --demo run's, else metaworld_demo; "
                             "`pointact train --list`)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="seeds, ablation: training config override of every run, repeatable (e.g. --set "
                             "optim.lr=1e-3)")
    parser.add_argument("--budgets", type=budgets, default=[10, 25, 50],
                        help="so101-finetune: demonstration budgets, comma-separated (default 10,25,50)")
    parser.add_argument("--init-from", default=None, metavar="CKPT",
                        help="so101-finetune: the Meta-World checkpoint to fine-tune (a metaworld_demo_xyz_rgb run); "
                             "default: trained here first")
    parser.add_argument("--source-episodes", type=int, default=20,
                        help="so101-finetune: Meta-World demo-suite episodes per task for the source run")
    parser.add_argument("--source-steps", type=int, default=None,
                        help="so101-finetune: training steps of the source run (default: the experiment's)")
    parser.add_argument("--force", action="store_true", help="redo collection, training and evaluation")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    oracle = parser.add_argument_group("keyframe-oracle")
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
    name = f"{base.name}_{method}"  # metaworld_demo_gr00t, libero_spatial_demo_eo1, ...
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
    request = collected["request"]
    libero = request.get("benchmark") == "libero"
    saved = path / "train" / "train_config.json"
    trained = json.loads(saved.read_text()) if saved.is_file() else None
    return {
        "dir": path,
        "env": "libero" if libero else "metaworld",
        "suite": request.get("suite", "") if libero else "",
        # the recipe the demo trained (None: the run left no config; Meta-World's default applies)
        "experiment": trained.get("name") if trained else None,
        "train_config": trained,  # the demo's saved TrainConfig (None: the run left none)
        "tasks": list(request["tasks"]),
        "results": results,
        "eval_episodes": int(stamp["episodes"]),
        "eval_max_steps": int(stamp["max_steps"]),
        "train_eval_s": float(timings.get("train_s", 0.0)) + float(timings.get("eval_s", 0.0)),
    }


def _demo_experiment(demo: dict[str, Any] | None, experiment: str | None) -> str:
    """``--experiment`` when given, else the ``--demo`` run's registered recipe, else ``metaworld_demo``;
    a LIBERO recipe needs a LIBERO demo run's store (ValueError saying how to make one)."""
    from pointact.train.experiments import EXPERIMENTS

    if experiment is None:
        experiment = demo["experiment"] if demo is not None and demo["experiment"] in EXPERIMENTS else None
    if experiment is None:
        experiment = "libero_spatial_demo" if demo is not None and demo["env"] == "libero" else "metaworld_demo"
    if experiment.startswith("libero_") and (demo is None or demo["env"] != "libero"):
        raise ValueError(f"the experiment {experiment!r} trains on LIBERO demonstrations: run `pointact demo --env "
                         "libero --suite spatial|object --out DIR` first and pass --demo DIR")
    return experiment


def _evaluate_run(ckpt: Path, run: Path, tasks: list[str], episodes: int, max_steps: int, demo: dict[str, Any] | None,
                  workers: int, force: bool, progress: bool) -> dict[str, Any]:
    """:func:`pointact.eval.demo.stage_eval` under the demo's benchmark (LIBERO: its suite's standard init states)."""
    from pointact.eval.demo import stage_eval

    libero = {"env": "libero", "suite": demo["suite"]} if demo is not None and demo["env"] == "libero" else {}
    return stage_eval(ckpt, run, tasks, episodes, 0, force, progress, max_steps, workers=workers, **libero)


#: ``--episodes``, ``--eval-episodes``, ``--eval-max-steps`` when not given: the ablation's and the
#: robustness sweep's own, the demo's for the seeds (its protocol, so seed 0 can be the demo's run), and
#: the SO-101 protocol for so101-finetune (``--episodes`` is unused there); the oracle's step limit
#: is the evaluation protocol's (None: :class:`pointact.eval.keyframe_oracle.OracleConfig`'s).
_DEFAULTS = {"ablation": (20, 10, 300), "robustness": (20, 10, 300), "seeds": None, "so101-finetune": (20, 20, 100),
             "keyframe-oracle": (20, 10, None)}


def _fill_defaults(args: argparse.Namespace) -> None:
    if _DEFAULTS[args.benchmark] is None:
        from pointact.eval.demo import DEFAULT_EPISODES, DEFAULT_EVAL_EPISODES, DEFAULT_EVAL_MAX_STEPS

        defaults = (DEFAULT_EPISODES, DEFAULT_EVAL_EPISODES, DEFAULT_EVAL_MAX_STEPS)
    else:
        defaults = _DEFAULTS[args.benchmark]
    for name, value in zip(("episodes", "eval_episodes", "eval_max_steps"), defaults):
        if getattr(args, name) is None:
            setattr(args, name, value)


def run(args: argparse.Namespace) -> int:
    from pointact.cli.errors import report_error

    _fill_defaults(args)
    if args.benchmark == "so101-finetune":
        from pointact.cli.so101_finetune import run_so101_finetune

        return run_so101_finetune(args)
    if args.benchmark == "robustness":
        from pointact.cli.robustness import run_robustness

        if args.tasks is None:
            args.tasks = list(DEFAULT_TASKS)
        return run_robustness(args)
    if args.benchmark == "seeds":
        try:
            return _run_seeds(args)
        except ValueError as exc:  # a bad --set / --tasks / experiment: the message says how to fix it
            return report_error("bench seeds", exc, args, code=2, hint=True)
    if args.benchmark == "keyframe-oracle":
        try:
            return _run_keyframe_oracle(args)
        except ValueError as exc:  # a bad task name / setting: the message says how to fix it
            return report_error("bench", exc, args, code=2)
    try:
        return _run_ablation(args)
    except ValueError as exc:  # a bad --set / experiment: the message says how to fix it
        return report_error("bench ablation", exc, args, code=2, hint=True)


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

    tasks = all_task_names() if args.tasks == ["all"] else list(args.tasks or DEFAULT_TASKS)
    if args.bend_tol_cm < 0:
        raise ValueError(f"--bend-tol-cm must be >= 0 cm (0 = no path bends), got {args.bend_tol_cm}")
    baseline = None
    if args.baseline:
        path = Path(args.baseline)
        if not path.is_file():
            raise ValueError(f"--baseline {path}: no such file; pass the oracle.json of an earlier run")
        baseline = json.loads(path.read_text())
    cfg = OracleConfig(seeds=10 if args.seeds is None else args.seeds, max_steps=args.eval_max_steps, max_keyframes=args.max_keyframes,
                       bend_tol_cm=args.bend_tol_cm or None, contact_onsets=not args.no_contact_onsets,
                       executor=tuple(_setting(s) for s in args.executor_set))
    results = run_keyframe_oracle(tasks, cfg, workers=args.workers, progress=not args.no_progress)
    paths = write_oracle_results(results, Path(args.out or "outputs/bench_keyframe_oracle"), baseline)
    print(format_oracle_markdown(results, baseline))  # noqa: T201 - CLI output
    print(f"{results['wall_s']:.0f} s; wrote {paths['json']}, {paths['markdown']}, {paths['chart']}")  # noqa: T201
    return 0


def _run_ablation(args: argparse.Namespace) -> int:
    from pointact.envs.libero.env import suite_title
    from pointact.envs.metaworld import canonical_task_name
    from pointact.eval.demo import (
        demo_train_config,
        recording_cameras,
        stage_collect,
        stage_train,
    )
    from pointact.eval.plots import save_success_chart

    t0 = time.perf_counter()
    out = Path(args.out or "outputs/bench_ablation")
    out.mkdir(parents=True, exist_ok=True)
    progress = not args.no_progress
    demo = _finished_demo(Path(args.demo)) if args.demo else None
    experiment = _demo_experiment(demo, None)
    if demo is not None:
        tasks, episodes_dir, vlm_cache = demo["tasks"], demo["dir"] / "episodes", demo["dir"] / "vlm_cache"
        eval_episodes, eval_max_steps = demo["eval_episodes"], demo["eval_max_steps"]
        logger.info("reusing the demo run %s: its %d tasks, store and protocol", demo["dir"], len(tasks))
    else:
        tasks = [canonical_task_name(t) for t in (args.tasks or DEFAULT_TASKS)]
        # every method reads the demo recipe's cloud: the store holds its cameras
        cameras = recording_cameras(demo_train_config(out, out / "episodes", steps=args.steps))
        stage_collect(out, tasks, args.episodes, args.workers, args.force, progress, cameras=cameras)
        episodes_dir, vlm_cache = out / "episodes", out / "vlm_cache"
        eval_episodes, eval_max_steps = args.eval_episodes, args.eval_max_steps or 300
    rows: dict[str, dict[str, Any]] = {}
    timing: dict[str, float] = {}
    for method in args.methods:
        t = time.perf_counter()
        base = demo_train_config(out / method, episodes_dir, experiment, args.overrides, args.steps)
        cfg = method_config(base, method)
        # a frozen VLM's features come from the shared cache; a fine-tuned one (EO1, LIBERO's recipe) runs every step
        cfg = dataclasses.replace(cfg, vlm_cache_dir=str(vlm_cache) if cfg.policy.vlm.freeze else None)
        # the PointACT row is the demo's own run only where --set / --steps leave its config as it was
        reused = _reusable_demo_run(demo, cfg, tasks, eval_episodes, eval_max_steps) \
            if method == "pointact" and demo is not None else None
        if reused is not None:
            logger.info("pointact: the demo run %s is this config's run; reusing its evaluation", demo["dir"])
            res, timing[method] = reused, demo["train_eval_s"]
        else:
            ckpt = stage_train(cfg, args.force, progress)
            res = _evaluate_run(ckpt, out / method, tasks, eval_episodes, eval_max_steps, demo, args.workers,
                                args.force, progress)
            timing[method] = time.perf_counter() - t
        rows[method] = {**res["tasks"], "mean": {"rate": res["mean_success"], "ci_low": res["overall"]["ci_low"],
                                                 "ci_high": res["overall"]["ci_high"],
                                                 "trials": res["overall"]["trials"]}}
    libero = demo is not None and demo["env"] == "libero"
    labels = [t for t in next(iter(rows.values())) if t != "mean"] if rows else tasks  # LIBERO: "00 <task name>"
    benchmark = suite_title(demo["suite"]) if libero else "Meta-World"
    chart = save_success_chart(rows, out / "ablation.png", title=f"{benchmark} ablation: success (95% Wilson CI)")
    (out / "ablation.json").write_text(json.dumps({"benchmark": benchmark, "experiment": experiment, "tasks": tasks,
                                                   "results": rows, "wall_s": timing}, indent=2))
    heads = [t.split(" ", 1)[0] if libero else t for t in labels]  # LIBERO columns: the task index
    width = max(10, *(len(h) for h in heads))
    lines = [f"{'method':<12} " + " ".join(f"{h[:width]:>{width}}" for h in [*heads, "mean"]) + "   train+eval s"]
    for method, r in rows.items():
        cells = [f"{100 * r[t]['rate']:.0f}% [{100 * r[t]['ci_low']:.0f},{100 * r[t]['ci_high']:.0f}]"
                 for t in [*labels, "mean"]]
        lines.append(f"{method:<12} " + " ".join(f"{c:>{width}}" for c in cells) + f"   {timing[method]:.0f}")
    lines.append(f"chart: {chart}   total {(time.perf_counter() - t0) / 60:.1f} min")
    print("\n".join(lines))  # noqa: T201 - CLI output
    return 0


def _seed_config(base: Any, seed: int, out: Path, episodes: tuple[int, ...] | None, vlm_cache: Path) -> Any:
    """``base`` trained with ``seed`` (initialisation, sample order, augmentation) under ``out``; a recipe that
    caches its frozen VLM's features reads them from ``vlm_cache`` (one that trains its VLM caches nothing)."""
    data = dataclasses.replace(base.data, seed=seed, episodes=episodes if episodes is not None else base.data.episodes)
    return dataclasses.replace(base, seed=seed, data=data, output_dir=str(out / "train"),
                               vlm_cache_dir=str(vlm_cache) if base.vlm_cache_dir else base.vlm_cache_dir)


def _reusable_demo_run(demo: dict[str, Any], cfg: Any, tasks: list[str], eval_episodes: int,
                       eval_max_steps: int) -> dict[str, Any] | None:
    """The demo's own evaluation when ``cfg`` is the demo's finished training run (same result fields but
    for the paths) evaluated on the same tasks and protocol; else None."""
    from pointact.train.config import result_fields

    theirs, stamp = demo["train_config"], demo["results"].get("demo_stamp") or {}
    if theirs is None or list(stamp.get("tasks", [])) != tasks:
        return None
    mine = dataclasses.replace(cfg, output_dir=str(demo["dir"] / "train"))
    def strip(d: dict[str, Any]) -> dict[str, Any]:  # paths aside: the store is the demo's by construction
        out = {k: v for k, v in result_fields(d).items() if k not in ("output_dir", "vlm_cache_dir")}
        return {**out, "data": {k: v for k, v in (out.get("data") or {}).items() if k != "root"}}

    if strip(theirs) != strip(mine.to_dict()) or int(stamp["episodes"]) != eval_episodes \
            or int(stamp["max_steps"]) != eval_max_steps:
        return None
    return demo["results"]


def _task_episodes(store_dir: Path, tasks: list[str]) -> tuple[int, ...]:
    """Indices of the store's episodes of ``tasks`` (ValueError naming the store's tasks when one is missing)."""
    from pointact.data.store import EpisodeStore
    from pointact.envs.metaworld import canonical_task_name

    store = EpisodeStore(store_dir)
    names = [canonical_task_name(t) for t in store.tasks]
    missing = [t for t in tasks if t not in names]
    if missing:
        raise ValueError(f"--tasks names {missing}, but the store {store_dir} holds {sorted(set(names))}; "
                         "pick tasks of the store, or leave --demo out to collect them")
    return tuple(i for i, t in enumerate(names) if t in tasks)


def _run_seeds(args: argparse.Namespace) -> int:
    from pointact.envs.metaworld import DEMO_TASKS, canonical_task_name
    from pointact.eval.demo import (
        demo_train_config,
        recording_cameras,
        stage_collect,
        stage_train,
    )
    from pointact.eval.plots import save_success_chart
    from pointact.eval.seeds import format_seeds_table, summarize_seeds

    if args.seeds is None:
        args.seeds = 3
    if args.seeds < 1:
        raise ValueError(f"--seeds must be >= 1 (training seeds 0 .. K-1), got {args.seeds}")
    t0 = time.perf_counter()
    out = Path(args.out or "outputs/bench_seeds")
    out.mkdir(parents=True, exist_ok=True)
    progress = not args.no_progress
    demo = _finished_demo(Path(args.demo)) if args.demo else None
    args.experiment = _demo_experiment(demo, args.experiment)
    store_tasks = demo["tasks"] if demo is not None else None
    if demo is not None and demo["env"] == "libero":
        if args.tasks and [str(t) for t in args.tasks] != store_tasks:
            raise ValueError(f"--tasks {','.join(args.tasks)}: on a LIBERO demo run every seed trains and is "
                             f"evaluated on the run's tasks ({','.join(store_tasks)}); leave --tasks out")
        tasks = list(store_tasks)
    else:
        tasks = [canonical_task_name(t) for t in (args.tasks or store_tasks or DEMO_TASKS)]
    base = demo_train_config(out, out / "episodes", args.experiment, args.overrides, args.steps)
    if demo is not None:
        episodes_dir, vlm_cache = demo["dir"] / "episodes", demo["dir"] / "vlm_cache"
        eval_episodes, eval_max_steps = demo["eval_episodes"], demo["eval_max_steps"]
        subset = None if tasks == store_tasks else _task_episodes(episodes_dir, tasks)
    else:
        stage_collect(out, tasks, args.episodes, args.workers, args.force, progress,
                      cameras=recording_cameras(base))
        episodes_dir, vlm_cache = out / "episodes", out / "vlm_cache"
        eval_episodes, eval_max_steps, subset = args.eval_episodes, args.eval_max_steps, None
    base = dataclasses.replace(base, data=dataclasses.replace(base.data, root=str(episodes_dir)))
    seeds = list(range(args.seeds))
    results, wall = [], {}
    for seed in seeds:
        t = time.perf_counter()
        run = out / f"seed_{seed}"
        cfg = _seed_config(base, seed, run, subset, vlm_cache)
        res = _reusable_demo_run(demo, cfg, tasks, eval_episodes, eval_max_steps) if demo is not None else None
        if res is not None:
            logger.info("seed %d: the demo run %s is this config's seed-0 run; reusing its evaluation", seed, demo["dir"])
            wall[seed] = demo["train_eval_s"]
        else:
            ckpt = stage_train(cfg, args.force, progress)
            res = _evaluate_run(ckpt, run, tasks, eval_episodes, eval_max_steps, demo, args.workers, args.force,
                                progress)
            wall[seed] = time.perf_counter() - t
        results.append(res)
    summary = summarize_seeds(results, seeds)
    labels = list(summary["tasks"])  # the evaluation's task names (LIBERO: "00 <task name>")
    rows: dict[str, dict[str, Any]] = {}
    for seed, res in zip(seeds, results):
        rows[f"seed {seed}"] = {t: res["tasks"][t] for t in labels}
    rows[f"{len(seeds)} seeds pooled"] = {t: summary["tasks"][t]["pooled"] for t in labels}
    rows[f"{len(seeds)} seeds pooled"]["mean"] = summary["mean"]["pooled"]
    for seed, res in zip(seeds, results):
        o = res["overall"]
        rows[f"seed {seed}"]["mean"] = {"rate": summary["mean"]["rates"][seeds.index(seed)],
                                        "ci_low": o["ci_low"], "ci_high": o["ci_high"], "trials": o["trials"]}
    chart = save_success_chart(rows, out / "seeds.png",
                               title=f"{args.experiment}: {len(seeds)} training seeds (95% Wilson CI)")
    report = {"experiment": args.experiment, "overrides": list(args.overrides), "steps": base.steps, "tasks": tasks,
              "demo": str(demo["dir"]) if demo is not None else None, "eval_episodes": eval_episodes,
              "eval_max_steps": eval_max_steps, "train_episodes": list(subset) if subset is not None else "all",
              "summary": summary, "wall_s": {str(k): v for k, v in wall.items()},
              "total_s": time.perf_counter() - t0}
    (out / "seeds.json").write_text(json.dumps(report, indent=2))
    print("\n".join([  # noqa: T201 - CLI output
        f"{args.experiment} ({base.steps} steps), {len(seeds)} training seeds, {eval_episodes} unseen episodes "
        f"per task and seed",
        format_seeds_table(summary),
        "seed wall s: " + ", ".join(f"{s}: {w:.0f}" for s, w in wall.items()),
        f"chart: {chart}   results: {out / 'seeds.json'}   total {(time.perf_counter() - t0) / 60:.1f} min",
    ]))
    return 0
