"""The demo pipeline (``pointact demo`` / ``make demo``) as a library: collect -> train -> evaluate,
on Meta-World or on a LIBERO suite.

1. :func:`stage_collect`: scripted-expert demonstrations of the demo tasks (parallel workers),
2. :func:`stage_train`: the ``metaworld_demo`` experiment (:func:`demo_train_config`), a small
   PointACT with the *tiny offline Qwen2.5-VL* backbone (random weights: no model download; the
   policy learns from points + state),
3. :func:`stage_eval`: unseen seeds, the success table, chart and videos.

``DemoConfig(head="classification")`` (``pointact demo --head classification``) runs the keyframe
path instead: the collected episodes carry their keyframes (:mod:`pointact.envs.metaworld.keyframes`),
``metaworld_demo_keyframe`` trains the point-anchored classification head on next-keyframe poses,
and the evaluation drives a keypoint executor with its predictions (:mod:`pointact.eval.keyframe`),
reporting keyframes per episode and executor failures. Before anything is collected it replays the
expert's own keyframes of every task on a few seeds (:mod:`pointact.eval.keyframe_oracle`) and
stops with :class:`OracleCheckError`, naming the tasks whose oracle fails: no keyframe policy
learns what the rule and the executor cannot do (``skip_oracle_check`` trains anyway).

``DemoConfig(env="libero", suite="spatial" | "object")`` (``pointact demo --env libero``) runs the
same three stages on LIBERO: the scripted pick-and-place experts of :mod:`pointact.envs.libero.collect`
(worker processes, resumable), the ``libero_<suite>_demo`` experiment, and the standard protocol on
the first ``eval_episodes`` fixed init states of every task, with the suite's episode limit and wait
steps (:func:`pointact.eval.libero.run_libero`, resumable too). With ``head="classification"`` it
trains ``libero_<suite>_demo_keyframe`` on the keyframes the collector records (the experts'
keyposes) and runs keyframe control through the LIBERO OSC executor; the Meta-World oracle check
does not apply (the LIBERO oracle: ``benchmarks/libero_keyframe_oracle.py``).

:func:`run_demo` runs the three for a :class:`DemoConfig` and returns a :class:`DemoResult`;
:func:`format_demo_report` is what ``pointact demo`` prints. Everything goes under
``DemoConfig.out``. A re-run reuses the collected store, the finished training run and the
evaluation results when their settings match; ``force`` redoes everything. ``pointact bench
ablation`` reuses the stages for its other methods.

Here, not in ``pointact.train``: the pipeline evaluates, and evaluation sits above training.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pointact.config_io import JsonConfig
from pointact.envs.libero.env import LIBERO_PROTOCOL, SUITE_MAX_STEPS, canonical_suite, suite_title
from pointact.envs.metaworld import METAWORLD_PROTOCOL
from pointact.envs.metaworld.keyframes import KEYFRAME_RULES

if TYPE_CHECKING:
    from pointact.train.config import TrainConfig

logger = logging.getLogger(__name__)

__all__ = [
    "DEMO_CAMERAS",
    "DEMO_ENVS",
    "HEADS",
    "KEYFRAME_RULE_CHOICES",
    "ORACLE_CHECK_MIN_RATE",
    "DemoConfig",
    "DemoResult",
    "OracleCheckError",
    "check_keyframe_oracle",
    "choose_keyframe_rules",
    "demo_env_config",
    "demo_train_config",
    "format_demo_report",
    "recording_cameras",
    "run_demo",
    "stage_collect",
    "stage_eval",
    "stage_train",
]

#: The cameras recorded for a recipe whose cloud reads every depth camera of the store
#: (``point_cloud.cameras = None``: ``metaworld_demo_topview`` and the keyframe demo): ``corner4``
#: (front right; the VLM view) and ``topview``. A recipe that names its cloud's cameras
#: (``metaworld_demo``: ``corner`` + ``corner4``) records those (:func:`recording_cameras`).
DEMO_CAMERAS: tuple[str, ...] = ("corner4", "topview")
#: Successful expert episodes collected per task.
DEFAULT_EPISODES = 25
#: Evaluation episodes per task and step limit: the Meta-World protocol ``pointact eval`` uses too.
DEFAULT_EVAL_EPISODES = METAWORLD_PROTOCOL.episodes_per_task
DEFAULT_EVAL_MAX_STEPS = METAWORLD_PROTOCOL.max_steps
#: Expert steps recorded past the first success for the keyframe path: the last keyframe pose is
#: then inside the success region, not on its boundary (the experts stop at the first success).
KEYFRAME_POST_SUCCESS_STEPS = 8
#: The keyframe demo trains a task only if the oracle solves at least this share of its check episodes.
ORACLE_CHECK_MIN_RATE = 0.8
#: ``DemoConfig.head`` choices -> (default experiment, default output directory).
HEADS = {"regression": ("metaworld_demo", "outputs/demo"),
         "classification": ("metaworld_demo_keyframe", "outputs/demo_keyframe")}
#: ``DemoConfig.env`` choices.
DEMO_ENVS = ("metaworld", "libero")
#: ``DemoConfig.keyframe_rule`` choices: ``"sparsest"`` (:func:`choose_keyframe_rules`) or one named rule for every task.
KEYFRAME_RULE_CHOICES = ("sparsest", *KEYFRAME_RULES)
#: The LIBERO demo's defaults: successful expert episodes per task and standard init states evaluated per task
#: (the budget of the ``libero_<suite>_demo`` experiments; the protocol's own is all 50).
LIBERO_DEFAULT_EPISODES = 20
LIBERO_DEFAULT_EVAL_EPISODES = 10
#: Suites the LIBERO demo runs (those whose every task the scripted pick-and-place expert is meant for).
LIBERO_DEMO_SUITES = ("spatial", "object")


@dataclass(frozen=True)
class DemoConfig(JsonConfig):
    """One demo run.

    Attributes:
        env: ``"metaworld"`` (default) or ``"libero"`` (:data:`DEMO_ENVS`).
        suite: the LIBERO suite, ``"spatial"`` or ``"object"`` (``env="libero"`` only).
        head: ``"regression"`` (action chunks, closed-loop delta control) or ``"classification"``
            (the point-anchored keyframe head + a keypoint executor); picks the defaults of
            ``out`` / ``experiment`` / ``tasks`` (:data:`HEADS`).
        out: output directory (store, training run, evaluation); ``None`` = the head's
            (``outputs/demo``, ``outputs/demo_keyframe``; LIBERO ``outputs/demo_libero_<suite>[_keyframe]``).
        tasks: Meta-World tasks; ``()`` = :data:`pointact.envs.metaworld.DEMO_TASKS`
            (classification: :data:`pointact.train.experiments.KEYFRAME_DEMO_TASKS`). LIBERO: task
            indices of the suite (``("0", "3")``); ``()`` = :data:`pointact.train.experiments.LIBERO_DEMO_TASKS`.
        episodes: successful expert episodes collected per task; ``None`` = the env's default
            (Meta-World :data:`DEFAULT_EPISODES`, LIBERO :data:`LIBERO_DEFAULT_EPISODES`).
        eval_episodes: evaluation episodes per task (Meta-World: unseen seeds; LIBERO: the first
            standard init states); ``None`` = the env's default.
        eval_max_steps: evaluation step limit per episode; ``None`` = the protocol's (Meta-World
            :data:`DEFAULT_EVAL_MAX_STEPS`, LIBERO the suite's :data:`~pointact.envs.libero.SUITE_MAX_STEPS`).
        steps: training steps; ``None`` = the experiment's.
        workers: worker processes of the collection and of the evaluation.
        experiment: training experiment name (``pointact train --list``); ``None`` = the head's
            (``metaworld_demo``, ``metaworld_demo_keyframe``; LIBERO ``libero_<suite>_demo[_keyframe]``).
        overrides: training config overrides, ``"key=value"`` items.
        videos: rollout GIFs per task.
        force: redo collection, training and evaluation.
        progress: progress bars.
        oracle_seeds: classification head: episodes per task of the keyframe oracle checked before
            collecting (:func:`check_keyframe_oracle`).
        skip_oracle_check: train even on tasks whose oracle fails.
        keyframe_rule: classification head on Meta-World: the keyframes stored for training,
            ``"sparsest"`` (per task the pause rule where the executor completes its replay, else
            the motion rule: :func:`choose_keyframe_rules`), ``"motion"`` or ``"pause"``.
        observation_stride: LIBERO: render the recorded cameras at every ``k``-th state and the
            keyframes only (:class:`pointact.envs.libero.collect.LiberoCollectConfig`); ``None`` =
            the experiment's ``policy.n_action_steps`` (the policy reads one observation per
            executed chunk).
    """

    env: str = "metaworld"
    suite: str = "spatial"
    head: str = "regression"
    out: str | None = None
    tasks: tuple[str, ...] = ()
    episodes: int | None = None
    eval_episodes: int | None = None
    eval_max_steps: int | None = None
    steps: int | None = None
    workers: int = 2
    experiment: str | None = None
    overrides: tuple[str, ...] = ()
    videos: int = 1
    force: bool = False
    progress: bool = True
    oracle_seeds: int = 5
    skip_oracle_check: bool = False
    keyframe_rule: str = "sparsest"
    observation_stride: int | None = None

    def __post_init__(self) -> None:
        if self.env not in DEMO_ENVS:
            raise ValueError(f"DemoConfig.env must be one of {list(DEMO_ENVS)}, got {self.env!r}")
        if self.head not in HEADS:
            raise ValueError(f"DemoConfig.head must be one of {sorted(HEADS)}, got {self.head!r}")
        if self.oracle_seeds < 1:
            raise ValueError(f"DemoConfig.oracle_seeds must be >= 1, got {self.oracle_seeds}")
        if self.keyframe_rule not in KEYFRAME_RULE_CHOICES:
            *first, last = KEYFRAME_RULE_CHOICES
            raise ValueError(f"DemoConfig.keyframe_rule must be {', '.join(map(repr, first))} or {last!r}, "
                             f"got {self.keyframe_rule!r}")
        if self.observation_stride is not None and self.observation_stride < 1:
            raise ValueError(f"DemoConfig.observation_stride must be >= 1 (1 = render every state), "
                             f"got {self.observation_stride}")
        if self.env == "libero":
            short = canonical_suite(self.suite).removeprefix("libero_")
            if short not in LIBERO_DEMO_SUITES:
                raise ValueError(f"the LIBERO demo runs the suites {list(LIBERO_DEMO_SUITES)} (their scripted "
                                 f"experts), got {self.suite!r}; evaluate other suites with pointact eval --env libero")
            object.__setattr__(self, "suite", short)
            bad = [t for t in self.tasks if not str(t).isdigit()]
            if bad:
                raise ValueError(f"LIBERO demo tasks are task indices of the suite such as 0,3; got {bad}")
        for name in ("episodes", "eval_episodes", "eval_max_steps"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"DemoConfig.{name} must be >= 1 (or None for the default), got {value}")
        if self.env == "libero" and self.eval_episodes is not None and self.eval_episodes > 50:
            raise ValueError(f"eval_episodes must be <= 50 on LIBERO (each task has 50 init states), got "
                             f"{self.eval_episodes}")

    @property
    def out_dir(self) -> Path:
        """``out``, or the head's (LIBERO: ``outputs/demo_libero_<suite>``) default directory."""
        if self.out:
            return Path(self.out)
        if self.env == "libero":
            return Path(f"outputs/demo_libero_{self.suite}" + ("_keyframe" if self.head == "classification" else ""))
        return Path(HEADS[self.head][1])

    @property
    def experiment_name(self) -> str:
        """``experiment``, or the head's (LIBERO: ``libero_<suite>_demo``) default experiment."""
        if self.experiment:
            return self.experiment
        if self.env == "libero":
            return f"libero_{self.suite}_demo" + ("_keyframe" if self.head == "classification" else "")
        return HEADS[self.head][0]

    @property
    def episodes_per_task(self) -> int:
        """``episodes``, or the env's default."""
        return self.episodes or (LIBERO_DEFAULT_EPISODES if self.env == "libero" else DEFAULT_EPISODES)

    @property
    def eval_episodes_per_task(self) -> int:
        """``eval_episodes``, or the env's default."""
        return self.eval_episodes or (LIBERO_DEFAULT_EVAL_EPISODES if self.env == "libero" else DEFAULT_EVAL_EPISODES)

    @property
    def eval_step_limit(self) -> int:
        """``eval_max_steps``, or the protocol's (LIBERO: the suite's)."""
        if self.eval_max_steps:
            return self.eval_max_steps
        return SUITE_MAX_STEPS[canonical_suite(self.suite)] if self.env == "libero" else DEFAULT_EVAL_MAX_STEPS


@dataclass
class DemoResult:
    """What :func:`run_demo` produced: the evaluation results dict, the checkpoint, stage wall times (s)."""

    tasks: list[str]
    results: dict[str, Any]
    checkpoint: Path
    out: Path
    timings: dict[str, float] = field(default_factory=dict)
    head: str = "regression"
    env: str = "metaworld"
    suite: str = ""


def demo_env_config(cameras: Sequence[str] | None = None):
    """Cameras and image size of the demo's recordings (and therefore of its evaluation).

    ``cameras``: the cameras rendered; ``None`` = :data:`DEMO_CAMERAS`. A training config names
    its own through :func:`recording_cameras`.
    """
    from pointact.envs.metaworld import MetaWorldEnvConfig

    return MetaWorldEnvConfig(image_size=128, cameras=tuple(cameras) if cameras else DEMO_CAMERAS)


def recording_cameras(cfg: TrainConfig) -> tuple[str, ...]:
    """The cameras a demo store must hold for the training config ``cfg``: its VLM views, then its
    point-cloud cameras; :data:`DEMO_CAMERAS` when the cloud reads every depth camera of the store
    (``point_cloud.cameras = None``, the ``metaworld_demo_topview`` recipe)."""
    pc = getattr(cfg.policy, "point_cloud", None)
    if pc is None or pc.cameras is None:
        return DEMO_CAMERAS
    return tuple(dict.fromkeys([*cfg.data.vlm_cameras, *pc.cameras]))


def libero_demo_env() -> dict[str, Any]:
    """Cameras and image side of the LIBERO demo's recordings and evaluation renders (those the
    ``libero_<suite>_demo`` experiments read): ``{"cameras": (...), "image_size": int}``."""
    from pointact.train.experiments import LIBERO_DEMO_CAMERAS, LIBERO_DEMO_IMAGE_SIZE

    return {"cameras": LIBERO_DEMO_CAMERAS, "image_size": LIBERO_DEMO_IMAGE_SIZE}


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def stage_collect(out: Path, tasks: list[str], episodes: int, workers: int, force: bool,
                  progress: bool, post_success_steps: int = 0, cameras: Sequence[str] | None = None,
                  env: str = "metaworld", suite: str = "spatial", observation_stride: int = 1,
                  keyframe_rules: Mapping[str, str] | None = None) -> dict[str, Any]:
    """Collect unless a complete store with the same request (env, tasks, episode count, cameras) exists.

    ``post_success_steps``: expert steps recorded past the first success (the keyframe path).
    ``cameras``: the Meta-World cameras recorded (:func:`demo_env_config`; ``None`` = :data:`DEMO_CAMERAS`).
    ``env="libero"``: the scripted experts of ``suite`` on the task indices ``tasks``
    (:func:`pointact.envs.libero.collect.collect_libero`); an interrupted collection of the same
    request resumes (the episodes in the store count, their seeds are skipped).
    ``observation_stride``: LIBERO: the collector's (states rendered every ``k`` steps and at the keyframes).
    ``keyframe_rules``: Meta-World: ``{task: "motion" | "pause"}`` for the stored keyframe flags
    (:func:`choose_keyframe_rules`; ``None`` = the motion rule).
    """
    from pointact.config_io import to_dict

    store = out / "episodes"
    marker = out / "collect_summary.json"
    started = out / "collect_request.json"  # written before collecting: an interrupted run of it resumes
    env_cfg = libero_demo_env() if env == "libero" else to_dict(demo_env_config(cameras))
    request: dict[str, Any] = {"tasks": tasks, "episodes_per_task": episodes, "env": env_cfg}
    if env == "libero":
        request = {"benchmark": "libero", "suite": canonical_suite(suite), **request}
    if post_success_steps:
        request["post_success_steps"] = post_success_steps
    if observation_stride > 1:
        request["observation_stride"] = int(observation_stride)
    if keyframe_rules and any(r != "motion" for r in keyframe_rules.values()):
        request["keyframe_rules"] = {t: keyframe_rules.get(t, "motion") for t in tasks}
    # JSON-normalised (tuples -> lists) so it compares equal to the marker read back from disk
    want = json.loads(json.dumps(request))
    done = _read_json(marker)
    if not force and done and done.get("request") == want and store.is_dir():
        logger.info("reusing %d collected episodes in %s (--force to re-collect)", done["episodes"], store)
        return done
    resume = env == "libero" and not force and _read_json(started) == want and store.is_dir()
    if store.exists() and not resume:
        shutil.rmtree(store)
    marker.unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    started.write_text(json.dumps(want, indent=2))
    if env == "libero":
        from pointact.envs.libero.collect import LiberoCollectConfig, collect_libero

        if resume:
            logger.info("resuming the interrupted collection in %s", store)
        cfg = LiberoCollectConfig(suite=suite, task_ids=tuple(int(t) for t in tasks), episodes_per_task=episodes,
                                  seed=0, workers=workers, cameras=tuple(env_cfg["cameras"]),
                                  image_size=int(env_cfg["image_size"]), observation_stride=observation_stride)
        summary = collect_libero(cfg, store, progress=progress)
        summary["episodes_per_task"] = {str(k): v for k, v in summary["episodes_per_task"].items()}
    else:
        from pointact.envs.metaworld.collect import collect_metaworld

        summary = collect_metaworld(tasks, episodes, store, workers=workers, seed=0, env=demo_env_config(cameras),
                                    progress=progress, post_success_steps=post_success_steps,
                                    keyframe_rules=keyframe_rules)
    summary["request"] = want
    marker.write_text(json.dumps(summary, indent=2))
    return summary


def demo_train_config(out: Path, store: Path, experiment: str = "metaworld_demo",
                      overrides: Sequence[str] = (), steps: int | None = None) -> TrainConfig:
    """The training config of a demo run under ``out`` on the episode store ``store``.

    ``overrides``: ``"key=value"`` items (``optim.lr=1e-3``) applied after the run's paths;
    ``steps`` last, so a smaller ``schedule.warmup_steps`` among them is already in place.
    """
    from pointact.train.experiments import get_config

    changes = {"data.root": str(store), "output_dir": str(out / "train")}
    if get_config(experiment).vlm_cache_dir:  # an experiment that trains its VLM caches nothing
        changes["vlm_cache_dir"] = str(out / "vlm_cache")
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"a demo override needs KEY=VALUE (e.g. optim.lr=1e-3), got {item!r}")
        k, v = item.split("=", 1)
        changes[k.strip()] = v.strip()
    if steps is not None:
        changes["steps"] = str(steps)
    return get_config(experiment, changes)


def _set_aside(run_dir: Path) -> Path:
    """Rename ``run_dir`` to ``<name>.previous-<n>`` beside it (the first free ``n``); returns the new path."""
    for n in range(1, 10_000):
        kept = run_dir.with_name(f"{run_dir.name}.previous-{n}")
        if not kept.exists():
            run_dir.rename(kept)
            return kept
    raise RuntimeError(f"{run_dir}: 9999 earlier runs are kept beside it; remove some or pass --force")


def stage_train(cfg, force: bool, progress: bool = True) -> Path:
    """Train unless the run directory holds a finished run of the same config; returns its checkpoint.

    A run of another config there is renamed to ``<run>.previous-<n>`` beside it, never deleted;
    ``force`` deletes it (and a run of the same config) and trains anew.
    """
    from pointact.train.config import result_fields
    from pointact.train.trainer import train

    run_dir = Path(cfg.run_dir)
    last = run_dir / "checkpoints" / "last"
    state = _read_json(last / "training_state" / "state.json") or _read_json(last / "state" / "state.json")
    saved_cfg = _read_json(run_dir / "train_config.json")
    # any version's form, without fields that change no result (a cache setting)
    same = saved_cfg is not None and result_fields(saved_cfg) == result_fields(cfg.to_dict())
    if (not force and last.exists() and same
            and state is not None and int(state.get("step", -1)) >= cfg.steps):
        logger.info("reusing the finished training run %s (--force to retrain)", run_dir)
        return last
    if force or not same:
        if run_dir.exists() and force:
            shutil.rmtree(run_dir)
        elif run_dir.exists():  # another config's run (an upgrade changed a default): kept, renamed, not deleted
            kept = _set_aside(run_dir)
            logger.warning("the training run in %s has another config; kept it as %s and training anew "
                           "(--force replaces a run instead of keeping it)", run_dir, kept)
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


def checkpoint_stamp(checkpoint: Path) -> dict[str, Any]:
    """Which weights an evaluation read: the checkpoint resolved (``last`` and its step directory are one)
    and its weights' mtime (a retrained run of the same step count is another); part of the stamps that
    decide whether a finished evaluation is reused."""
    weights = checkpoint / "model.safetensors"
    return {"checkpoint": str(checkpoint.resolve()), "mtime": weights.stat().st_mtime if weights.exists() else 0}


def stage_eval(checkpoint: Path, out: Path, tasks: list[str], episodes: int, videos: int, force: bool,
               progress: bool, max_steps: int = DEFAULT_EVAL_MAX_STEPS, head: str = "regression",
               workers: int = 1, env: str = "metaworld", suite: str = "spatial") -> dict[str, Any]:
    """Evaluate under the env's protocol (``episodes`` / ``max_steps`` / ``videos`` replaced)
    unless ``out/eval`` holds the results of the same request: closed-loop chunks (regression
    head) or keyframe control (classification head, :mod:`pointact.eval.keyframe`), as
    :func:`pointact.eval.control.checkpoint_control` chooses from the checkpoint.

    ``env="libero"``: the task indices ``tasks`` of ``suite``, each from its first ``episodes``
    standard init states after the protocol's wait steps; an interrupted evaluation of the same
    request resumes from its episode log, another request's log is removed first.
    """
    from pointact.eval import evaluate

    base = LIBERO_PROTOCOL if env == "libero" else METAWORLD_PROTOCOL
    protocol = dataclasses.replace(base, episodes_per_task=episodes, videos_per_task=videos, max_steps=max_steps)
    if env != "libero":
        from pointact.eval.metaworld import load_env_config

        env_config = load_env_config(checkpoint, default=demo_env_config())  # as its store was recorded
    eval_dir = out / "eval"
    stamp = {**checkpoint_stamp(checkpoint), "tasks": tasks, "episodes": episodes, "max_steps": max_steps}
    if head != "regression":
        stamp["head"] = head
    if env == "libero":
        stamp = {"benchmark": "libero", "suite": canonical_suite(suite), **stamp}
    stamp = json.loads(json.dumps(stamp))
    prev = _read_json(eval_dir / "results.json")
    if not force and prev and prev.get("demo_stamp") == stamp:
        logger.info("reusing evaluation results in %s (--force to re-evaluate)", eval_dir)
        return prev
    if env == "libero":
        started = eval_dir / "demo_stamp.json"  # the request whose episode log eval_dir holds
        if eval_dir.exists() and (force or _read_json(started) != stamp):
            shutil.rmtree(eval_dir)
        eval_dir.mkdir(parents=True, exist_ok=True)
        started.write_text(json.dumps(stamp, indent=2))
        results = evaluate(checkpoint, "libero", tasks, protocol, out_dir=eval_dir, progress=progress,
                           workers=workers, suite=suite, **libero_demo_env())
    else:
        results = evaluate(checkpoint, "metaworld", tasks, protocol, env_config=env_config, out_dir=eval_dir,
                           progress=progress, workers=workers)
    results["demo_stamp"] = stamp
    (eval_dir / "results.json").write_text(json.dumps(results, indent=2))
    return results


class OracleCheckError(ValueError):
    """The keyframe oracle fails on some of the requested tasks (``failing``: task -> its oracle block)."""

    def __init__(self, message: str, failing: dict[str, dict[str, Any]]):
        super().__init__(message)
        self.failing = failing


def check_keyframe_oracle(tasks: Sequence[str], seeds: int, workers: int = 1, out: Path | None = None,
                          min_rate: float = ORACLE_CHECK_MIN_RATE) -> dict[str, Any]:
    """Replay the expert's keyframes of every task on ``seeds`` evaluation seeds; raise
    :class:`OracleCheckError` naming each task the oracle solves less than ``min_rate`` of (with its
    successes and how its episodes failed). Writes ``oracle_check.json`` into ``out`` when given;
    returns the oracle's results."""
    from pointact.eval.keyframe_oracle import OracleConfig, run_keyframe_oracle

    results = run_keyframe_oracle(list(tasks), OracleConfig(seeds=seeds, post_success_steps=KEYFRAME_POST_SUCCESS_STEPS),
                                  workers=workers)
    if out is not None:
        (out / "oracle_check.json").write_text(json.dumps(results, indent=2))
    failing = {t: b for t, b in results["tasks"].items() if b["trials"] == 0 or b["rate"] < min_rate}
    if failing:
        def why(b: dict[str, Any]) -> str:
            fails = {o: n for o, n in b.get("outcomes", {}).items() if o != "success"}
            if b.get("expert_failures"):
                fails["expert failed"] = b["expert_failures"]
            return ", ".join(f"{o.replace('_', ' ')} {n}" for o, n in fails.items())

        listed = "; ".join(f"{t} ({b['successes']}/{b['trials']}: {why(b)})" for t, b in failing.items())
        raise OracleCheckError(
            f"the keyframe oracle (the expert's own keyframes replayed through the keypoint executor) solves less "
            f"than {100 * min_rate:.0f}% of {seeds} episodes of {len(failing)} task(s): {listed}. A keyframe policy "
            f"cannot learn these; drop them from --tasks, use --head regression, or pass --skip-oracle-check to "
            f"train anyway (`pointact bench keyframe-oracle --tasks {','.join(failing)}` shows more)", failing)
    logger.info("keyframe oracle check: every task at >= %.0f%% (%s)", 100 * min_rate,
                ", ".join(f"{t} {b['successes']}/{b['trials']}" for t, b in results["tasks"].items()))
    return results


def choose_keyframe_rules(tasks: Sequence[str], seeds: int, workers: int = 1, out: Path | None = None,
                          min_rate: float = ORACLE_CHECK_MIN_RATE) -> dict[str, str]:
    """``{task: "pause" | "motion"}``: the sparsest keyframe rule whose replay the executor completes.

    A learned keyframe policy predicts one pose per keyframe: every keyframe more is one more
    prediction to get right and one more place to loop back from (the keyframe demo's drawer-open
    policy made 15.8 predictions per episode for the motion rule's 7 keyframes). The pause rule's
    keyframes (pauses and gripper changes) are replayed through the executor on ``seeds``
    training-range layouts per task (seeds 0 .. seeds-1: never an evaluation layout); a task solved
    on at least ``min_rate`` of them keeps them, the others get the motion rule, which adds the path
    bends and contact onsets a slide or a press needs. Writes ``keyframe_rules.json`` into ``out``."""
    from pointact.eval.keyframe_oracle import OracleConfig, run_keyframe_oracle

    bend_tol_m, onsets = KEYFRAME_RULES["pause"]  # the rule's settings, so the replay is of what is stored
    pause = OracleConfig(seeds=seeds, first_seed=0, post_success_steps=KEYFRAME_POST_SUCCESS_STEPS,
                         bend_tol_cm=None if bend_tol_m is None else 100 * bend_tol_m, contact_onsets=onsets)
    results = run_keyframe_oracle(list(tasks), pause, workers=workers)
    rules = {t: "pause" if b["trials"] and b["rate"] >= min_rate else "motion" for t, b in results["tasks"].items()}
    if out is not None:
        (out / "keyframe_rules.json").write_text(json.dumps(
            {"rules": rules, "pause_rule_oracle": {t: f"{b['successes']}/{b['trials']}" for t, b in results["tasks"].items()}},
            indent=2))
    logger.info("keyframe rule per task (the pause rule where its replay solves >= %.0f%% of %d training layouts): %s",
                100 * min_rate, seeds, ", ".join(f"{t} {r} ({results['tasks'][t]['successes']}/"
                                                 f"{results['tasks'][t]['trials']})" for t, r in rules.items()))
    return rules


def _observation_stride(cfg: DemoConfig, train_cfg: TrainConfig) -> int:
    """The LIBERO collection's observation stride: ``cfg``'s, else the policy's ``n_action_steps``.

    The keyframe head (``n_action_steps`` 1) takes the suite's regression recipe's stride instead, so
    that both heads read one store: its observations are the states at the keyframes, which the
    collector renders at any stride.
    """
    if cfg.env != "libero":
        return 1
    if cfg.observation_stride is not None:
        return cfg.observation_stride
    if cfg.head == "classification":
        from pointact.train.experiments import get_config

        train_cfg = get_config(dataclasses.replace(cfg, head="regression", experiment=None).experiment_name)
    return max(1, int(getattr(train_cfg.policy, "n_action_steps", 1) or 1))


def run_demo(cfg: DemoConfig) -> DemoResult:
    """Collect, train and evaluate (reusing finished stages); writes ``demo_timings.json`` under ``cfg.out``."""
    from pointact.envs.metaworld import DEMO_TASKS, canonical_task_name
    from pointact.train.experiments import KEYFRAME_DEMO_TASKS

    t0 = time.perf_counter()
    out = cfg.out_dir
    out.mkdir(parents=True, exist_ok=True)
    keyframe = cfg.head == "classification"
    if cfg.env == "libero":
        from pointact.train.experiments import LIBERO_DEMO_TASKS

        tasks = [str(int(t)) for t in (cfg.tasks or LIBERO_DEMO_TASKS[cfg.suite])]
    else:
        tasks = [canonical_task_name(t) for t in (cfg.tasks or (KEYFRAME_DEMO_TASKS if keyframe else DEMO_TASKS))]
    timings: dict[str, float] = {}
    # the keyframe oracle and the keyframe-rule choice replay Meta-World's experts; LIBERO's experts are keyposes
    # run by the same OSC executor the policy's poses go through (its oracle: docs/results.md, "LIBERO demo")
    if keyframe and cfg.env == "metaworld" and not cfg.skip_oracle_check:
        t = time.perf_counter()
        check_keyframe_oracle(tasks, cfg.oracle_seeds, cfg.workers, out)
        timings["oracle_check_s"] = time.perf_counter() - t

    rules = None
    if keyframe and cfg.env == "metaworld" and cfg.keyframe_rule == "sparsest":
        t = time.perf_counter()
        rules = choose_keyframe_rules(tasks, cfg.oracle_seeds, cfg.workers, out)
        timings["keyframe_rules_s"] = time.perf_counter() - t
    elif keyframe and cfg.env == "metaworld":
        rules = dict.fromkeys(tasks, cfg.keyframe_rule)

    train_cfg = demo_train_config(out, out / "episodes", cfg.experiment_name, cfg.overrides, cfg.steps)
    t = time.perf_counter()
    collected = stage_collect(out, tasks, cfg.episodes_per_task, cfg.workers, cfg.force, cfg.progress,
                              KEYFRAME_POST_SUCCESS_STEPS if keyframe and cfg.env == "metaworld" else 0,
                              None if cfg.env == "libero" else recording_cameras(train_cfg), env=cfg.env,
                              suite=cfg.suite, observation_stride=_observation_stride(cfg, train_cfg),
                              keyframe_rules=rules)
    timings["collect_s"] = time.perf_counter() - t
    logger.info("[1/3] demonstrations: %d episodes, %d steps", collected["episodes"], collected["steps"])

    t = time.perf_counter()
    checkpoint = stage_train(train_cfg, cfg.force, cfg.progress)
    timings["train_s"] = time.perf_counter() - t
    logger.info("[2/3] policy: %s", checkpoint)

    t = time.perf_counter()
    results = stage_eval(checkpoint, out, tasks, cfg.eval_episodes_per_task, cfg.videos, cfg.force, cfg.progress,
                         cfg.eval_step_limit, head=cfg.head, workers=cfg.workers, env=cfg.env, suite=cfg.suite)
    timings["eval_s"] = time.perf_counter() - t
    timings["total_s"] = time.perf_counter() - t0
    (out / "demo_timings.json").write_text(json.dumps(timings, indent=2))
    if cfg.env == "libero":
        tasks = list(results.get("tasks", {})) or tasks  # "00 <task name>": the evaluation's labels
    return DemoResult(tasks=tasks, results=results, checkpoint=checkpoint, out=out, timings=timings,
                      head=cfg.head, env=cfg.env, suite=canonical_suite(cfg.suite) if cfg.env == "libero" else "")


def format_demo_report(result: DemoResult, eval_episodes: int) -> str:
    """The per-task success table, wall times and where the chart / results / videos / policy are."""
    from pointact.eval.results import format_results_table

    t, out = result.timings, result.out
    if result.head == "classification":
        from pointact.eval.keyframe import format_keyframe_table

        head, table = ", classification head", format_keyframe_table(result.results)
    else:  # the regression demo's report as before
        head, table = "", format_results_table(result.results)
    if result.env == "libero":
        title = (f"PointACT demo on {suite_title(result.suite)}{head} ({len(result.tasks)} tasks, the first {eval_episodes} standard "
                 f"init states each, {result.results['protocol']['max_steps']}-step limit)")
    else:
        title = f"PointACT demo on Meta-World{head} ({len(result.tasks)} tasks, {eval_episodes} unseen-seed episodes each)"
    return "\n".join([
        "",
        title,
        table,
        f"wall time: collect {t['collect_s']:.0f} s, train {t['train_s']:.0f} s, "
        f"eval {t['eval_s']:.0f} s, total {t['total_s'] / 60:.1f} min (reused stages count ~0)",
        f"chart:   {result.results.get('chart')}",
        f"results: {out / 'eval' / 'results.json'}",
        f"videos:  {out / 'eval' / 'videos'}",
        f"policy:  {result.checkpoint}",
    ])
