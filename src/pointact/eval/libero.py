"""The LIBERO runner of :func:`pointact.eval.evaluate`: the standard protocol, resumable and parallel.

Protocol (as the openpi / OpenVLA LIBERO clients): every task of a suite is started from each of
its 50 fixed init states; the first :data:`~pointact.envs.libero.NUM_WAIT_STEPS` steps are no-ops
while objects settle; the policy predicts a chunk of H actions (16 for the paper's configs) and
the first ``replan_steps`` (8) are executed before it is queried again; an episode succeeds when
the task's goal holds before the suite's maximum step count
(:data:`~pointact.envs.libero.SUITE_MAX_STEPS`: spatial 220, object 280, goal 300, libero_10 520).

Every finished episode is appended as one JSON line to ``<out_dir>/episodes.jsonl`` (flushed), so
an interrupted run resumes: episodes already in the file are not run again. ``workers > 1``
spreads episodes over processes (each loads the checkpoint once); the parent appends results as
they arrive. ``<out_dir>/results.json`` (per-task and overall success with 95% Wilson
intervals), ``success.png`` and MP4 videos in ``videos/`` are written at the end.

Episodes run through the shared rollout loop (:func:`pointact.eval.rollout.rollout`, with the
control :func:`pointact.eval.control.checkpoint_control` chooses: :func:`libero_actor`; the init
state id is the episode's seed), workers through :class:`pointact.envs.pool.WorkerPool`, and are
written by :mod:`pointact.eval.results`. The protocol's fields map onto :class:`LiberoEvalConfig`
(``episodes_per_task``, ``max_steps``, ``n_action_steps`` = ``replan_steps``, ``videos_per_task``).

Smoke mode (``smoke=True``) runs ``smoke_tasks`` tasks x ``smoke_episodes`` init states, for CPU.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pointact.envs.base import EnvSpec, EvalProtocol
from pointact.envs.libero.env import (
    LIBERO_PROTOCOL,
    NUM_WAIT_STEPS,
    SUITE_MAX_STEPS,
    LiberoEnv,
    LiberoEnvConfig,
    canonical_suite,
    suite_title,
)
from pointact.eval.results import EpisodeLog, build_results, format_results_table, write_results
from pointact.eval.rollout import rollout
from pointact.eval.shard import Shard, shard_block

logger = logging.getLogger(__name__)

__all__ = ["EPISODES_FILE", "LiberoEvalConfig", "libero_actor", "run_libero", "run_libero_episodes"]

EPISODES_FILE = "episodes.jsonl"


@dataclass
class LiberoEvalConfig:
    """What :func:`run_libero` runs.

    Attributes:
        suite: ``spatial | object | goal | 10`` (or ``libero_*``).
        tasks: task indices; ``None`` = all tasks of the suite.
        episodes_per_task: init states per task (the protocol: 50, all of them).
        replan_steps: actions executed from each chunk before replanning (the protocol: 8).
        max_steps: policy steps per episode; ``None`` = the suite's protocol value.
        num_wait_steps: initial no-op steps (the protocol: 10).
        cameras / image_size: rendered views (must match the training data: agentview, 256).
        workers: parallel processes.
        videos_per_task: episodes per task saved as MP4 (the first init states).
        smoke: run only ``smoke_tasks`` tasks x ``smoke_episodes`` episodes (CPU check).
        out_dir: results, the per-episode JSONL, chart and videos.
    """

    suite: str = "spatial"
    tasks: tuple[int, ...] | None = None
    episodes_per_task: int = 50
    replan_steps: int = 8
    max_steps: int | None = None
    num_wait_steps: int = NUM_WAIT_STEPS
    cameras: tuple[str, ...] = ("agentview",)
    image_size: int = 256
    workers: int = 1
    videos_per_task: int = 1
    smoke: bool = False
    smoke_tasks: int = 1
    smoke_episodes: int = 2
    out_dir: str = "runs/eval_libero"

    def __post_init__(self) -> None:
        self.suite = canonical_suite(self.suite)
        if self.tasks is not None:
            self.tasks = tuple(int(t) for t in self.tasks)
            if not self.tasks or min(self.tasks) < 0:
                raise ValueError(f"tasks must be non-negative task indices (or None for all), got {self.tasks}")
        for name in ("episodes_per_task", "replan_steps", "workers", "smoke_tasks", "smoke_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 1 <= self.episodes_per_task <= 50:
            raise ValueError(f"episodes_per_task must be in [1, 50] (LIBERO has 50 init states), got {self.episodes_per_task}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1 or None (suite default), got {self.max_steps}")
        if self.videos_per_task < 0:
            raise ValueError(f"videos_per_task must be >= 0, got {self.videos_per_task}")

    def episode_plan(self, num_tasks: int) -> list[tuple[int, int]]:
        """``(task_id, init_state_id)`` pairs to run, task-major."""
        tasks = list(self.tasks) if self.tasks is not None else list(range(num_tasks))
        bad = [t for t in tasks if t >= num_tasks]
        if bad:
            raise ValueError(f"tasks {bad} do not exist in {self.suite} (it has {num_tasks} tasks)")
        episodes = self.episodes_per_task
        if self.smoke:
            tasks, episodes = tasks[: self.smoke_tasks], min(self.smoke_episodes, episodes)
        return [(t, e) for t in tasks for e in range(episodes)]

    def env_config(self, task_id: int) -> LiberoEnvConfig:
        return LiberoEnvConfig(suite=self.suite, task_id=task_id, cameras=self.cameras, image_size=self.image_size,
                               max_episode_steps=self.max_steps, num_wait_steps=self.num_wait_steps)

    def protocol(self) -> EvalProtocol:
        """This run as an :class:`~pointact.eval.rollout.EvalProtocol` (init state ids are the seeds)."""
        episodes = min(self.smoke_episodes, self.episodes_per_task) if self.smoke else self.episodes_per_task
        return EvalProtocol(episodes_per_task=episodes, max_steps=self.max_steps or SUITE_MAX_STEPS[self.suite],
                            parallel_envs=1, first_seed=0, n_action_steps=self.replan_steps,
                            videos_per_task=self.videos_per_task)


# ------------------------------------------------------------------------------ rollouts
#: Keypose predictions per LIBERO episode under keyframe control (LIBERO's long tasks have ~10 keyframes).
LIBERO_MAX_KEYFRAMES = 25


def libero_actor(model: Any, replan_steps: int) -> Any:
    """A loaded checkpoint (``InferencePolicy``) as an actor, with the control
    :func:`pointact.eval.control.checkpoint_control` chooses: its chunk queue executing
    ``replan_steps`` actions per chunk, or, for the classification head, keyframe control (each
    predicted keypose executed by the env's :class:`pointact.envs.libero.executor.LiberoExecutor` on
    the OSC controller, at most :data:`LIBERO_MAX_KEYFRAMES` per episode).
    """
    from pointact.eval.control import checkpoint_control

    return checkpoint_control(model, n_action_steps=replan_steps, max_keyframes=LIBERO_MAX_KEYFRAMES).make_actor(model)


def _task_label(task_id: int, name: str) -> str:
    """A LIBERO episode record's ``task``: ``"03 pick_up_the_black_bowl_..."``."""
    return f"{task_id:02d} {name}"


def run_libero_episodes(actor: Any, cfg: LiberoEvalConfig, plan: Sequence[tuple[int, int]],
                        on_result: Callable[[dict[str, Any]], None] | None = None,
                        progress: bool = True, env_cache: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    """Run ``plan`` ``(task_id, init_state_id)`` in this process through the rollout loop; one env per task.

    ``actor``: a rollout actor (:func:`libero_actor` of a checkpoint). ``env_cache``: a dict that
    keeps the last env open between calls (worker processes). Cameras render only when the policy replans.
    """
    from tqdm import tqdm

    from pointact.eval.results import save_episode_videos

    out: list[dict[str, Any]] = []
    env: LiberoEnv | None = env_cache.get("env") if env_cache is not None else None
    try:
        for task_id, ep in tqdm(plan, desc=f"libero {cfg.suite}", unit="ep", disable=not progress):
            if env is None or env.cfg.task_id != task_id:
                if env is not None:
                    env.close()
                env = LiberoEnv(cfg.env_config(task_id))
            start = time.perf_counter()
            (rec,) = rollout([env], [ep], actor, task=_task_label(task_id, env.task_name), max_steps=env.cfg.episode_steps,
                             record_video=int(ep < cfg.videos_per_task))
            record = {**rec.to_dict(), "suite": env.cfg.suite, "task_id": task_id, "init_state_id": int(ep),
                      "wall_s": round(time.perf_counter() - start, 3)}
            videos = save_episode_videos([rec], cfg.out_dir, every=1, suffix=".mp4")
            if videos:
                record["video"] = videos[rec.task][0]
            out.append(record)
            if on_result is not None:
                on_result(record)
    finally:
        if env_cache is not None:
            env_cache["env"] = env
        elif env is not None:
            env.close()
    return out


# ------------------------------------------------------------------------------ policies
def _load_checked_policy(checkpoint: str | Path, device: str = "cpu", cameras: Sequence[str] = ("agentview",),
                         image_size: int | None = None):
    """``InferencePolicy.from_checkpoint``, checked to read what the simulator renders.

    ``cameras`` / ``image_size``: what the simulator renders; they must cover the processor's
    cameras at the recorded size.
    """
    from pointact.data.inference import InferencePolicy

    model = InferencePolicy.from_checkpoint(checkpoint, device=device)
    model.processor.check_render(tuple(cameras), image_size, "the evaluation env")
    return model


@dataclass
class _EpisodeWorker:
    """Runs single episodes ``(task_id, init_state_id)`` of a checkpoint (a
    :class:`pointact.envs.pool.WorkerPool` worker: one torch thread, the checkpoint loaded once,
    the last env kept open between jobs)."""

    checkpoint: str
    device: str
    cfg: LiberoEvalConfig
    actor: Any = field(default=None, repr=False)
    env_cache: dict[str, Any] = field(default_factory=dict, repr=False)

    def setup(self) -> None:
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        import torch

        torch.set_num_threads(1)
        model = _load_checked_policy(self.checkpoint, self.device, self.cfg.cameras, self.cfg.image_size)
        self.actor = libero_actor(model, self.cfg.replan_steps)

    def __call__(self, job: tuple[int, int]) -> dict[str, Any]:
        return run_libero_episodes(self.actor, self.cfg, [job], progress=False, env_cache=self.env_cache)[0]

    def close(self) -> None:
        env = self.env_cache.pop("env", None)
        if env is not None:
            env.close()


def resolve_tasks(suite: str | None, tasks: Sequence[int | str] | None) -> tuple[str, tuple[int, ...] | None]:
    """``(suite, task indices or None = all)`` from a suite and task tokens.

    A token is a task index (of ``suite``), a suite name (``spatial``: all its tasks),
    ``suite:index`` / ``suite/index``, or a task name (``pick_up_the_black_bowl_...``). All tokens
    must belong to one suite (run suites separately).
    """
    from pointact.envs.libero.env import SUITES, list_tasks

    suites: set[str] = {canonical_suite(suite)} if suite is not None else set()
    ids: list[int] = []
    all_tasks = False
    for tok in [str(t) for t in (tasks or [])]:
        head, sep, tail = tok.replace("/", ":").partition(":")
        key = head.lower().replace("-", "_").removeprefix("libero_")
        if tok.isdigit():
            ids.append(int(tok))
        elif key in SUITES and not sep:
            suites.add(canonical_suite(head))
            all_tasks = True
        elif key in SUITES and tail.isdigit():
            suites.add(canonical_suite(head))
            ids.append(int(tail))
        else:
            hits = [(s, t.task_id) for s in SUITES.values() if s in (suites or set(SUITES.values()))
                    for t in list_tasks(s) if t.name == tok]
            if not hits:
                raise ValueError(f"LIBERO task {tok!r} is neither an index, a suite, 'suite:index' nor a task name")
            suites.add(hits[0][0])
            ids.append(hits[0][1])
    if len(suites) > 1:
        raise ValueError(f"tasks span several suites {sorted(suites)}; evaluate one suite per run")
    name = suites.pop() if suites else "libero_spatial"
    return name, (None if all_tasks or not ids else tuple(ids))


def checkpoint_render_settings(checkpoint: str | Path) -> dict[str, Any]:
    """``{"cameras": ..., "image_size": ...}`` a checkpoint reads, from its ``processor.json`` (the VLM views,
    then the cloud's cameras, at the recorded square side); ``{}`` where it records none or not one square size,
    and :class:`LiberoEvalConfig`'s defaults apply."""
    import json

    from pointact.policy.processor import PROCESSOR_NAME

    path = Path(checkpoint) / PROCESSOR_NAME
    try:
        proc = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    out: dict[str, Any] = {}
    cameras = tuple(dict.fromkeys([*(proc.get("image_cameras") or []), *(proc.get("depth_cameras") or [])]))
    if cameras:
        out["cameras"] = cameras
    sizes = {tuple(hw) for hw in (proc.get("camera_hw") or {}).values()}
    if len(sizes) == 1 and len(hw := sizes.pop()) == 2 and hw[0] == hw[1]:
        out["image_size"] = int(hw[0])
    return out


def run_libero(policy: str | Path | Any, spec: EnvSpec, tasks: Sequence[int | str] | None, protocol: EvalProtocol,
               *, out_dir: str | Path | None = None, device: str = "cpu", progress: bool = True, workers: int = 1,
               suite: str | None = None, smoke: bool = False, shard: Shard | None = None,
               **overrides: Any) -> dict[str, Any]:
    """Evaluate a checkpoint directory (or an actor, in this process) on a LIBERO suite; see the module doc.

    ``tasks``: see :func:`resolve_tasks` (e.g. ``["spatial"]``, ``["goal:3"]``, ``[0, 1]``).
    ``protocol.first_seed`` and ``parallel_envs`` are not used: LIBERO's init states are fixed and
    each process runs one simulator. ``overrides``: other :class:`LiberoEvalConfig` fields
    (``smoke_tasks``, ``smoke_episodes``, ``cameras``, ``image_size``, ``num_wait_steps``); a checkpoint's
    cameras and image size default to those it was trained on (:func:`checkpoint_render_settings`).
    ``shard``: only its part of the episode plan (every ``N``-th ``(task, init state)`` pair,
    :mod:`pointact.eval.shard`), resumable like the whole plan. Returns the summary also written to
    ``<out_dir>/results.json`` (default ``runs/eval_libero``).
    """
    from pointact.envs.libero.env import list_tasks

    if protocol.first_seed or protocol.parallel_envs != 1:
        logger.info("libero: first_seed %s / parallel_envs %s not used (episodes start from the fixed init states, "
                    "one simulator per process)", protocol.first_seed, protocol.parallel_envs)
    checkpoint = policy if isinstance(policy, (str, Path)) else None
    if checkpoint is None and workers > 1:
        raise ValueError("an actor runs in this process (workers=1); pass a checkpoint directory to use workers")
    suite_name, task_ids = resolve_tasks(suite, tasks)
    if checkpoint is not None:
        overrides = {**checkpoint_render_settings(checkpoint), **overrides}
    cfg = LiberoEvalConfig(suite=suite_name, tasks=task_ids, episodes_per_task=protocol.episodes_per_task,
                           replan_steps=protocol.n_action_steps or LIBERO_PROTOCOL.n_action_steps,
                           max_steps=protocol.max_steps, videos_per_task=protocol.videos_per_task, workers=workers,
                           smoke=smoke, out_dir=str(out_dir or LiberoEvalConfig.out_dir), **overrides)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    log = EpisodeLog(out / EPISODES_FILE)
    records = [r for r in log.load() if r.get("suite") == cfg.suite and "seed" in r]
    done = {(r["task_id"], r["init_state_id"]) for r in records}
    suite_tasks = list_tasks(cfg.suite)
    full_plan = cfg.episode_plan(len(suite_tasks))
    extra: dict[str, Any] = {}
    title = f"{suite_title(cfg.suite)} success rate (95% Wilson CI)"
    if shard is not None:
        extra["shard"] = shard_block(shard, [[(_task_label(t, suite_tasks[t].name), e)] for t, e in full_plan],
                                     checkpoint, chart_title=title)
        full_plan = shard.select(full_plan)
    plan = [job for job in full_plan if job not in done]
    logger.info("libero %s: %d episodes to run, %d already in %s", cfg.suite, len(plan), len(done), log.path)

    def append(record: dict[str, Any]) -> None:
        if checkpoint is not None:
            record["checkpoint"] = str(checkpoint)
        log.append(record)
        records.append(record)

    t0 = time.perf_counter()
    if plan and cfg.workers == 1:
        import torch

        # one torch thread, as in every worker process (and `pointact serve --threads 1`): GEMMs on
        # another thread count round differently in the last bits, which a grasp in contact turns into
        # another episode, so the records would depend on --workers
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            actor = policy if checkpoint is None else libero_actor(
                _load_checked_policy(checkpoint, device, cfg.cameras, cfg.image_size), cfg.replan_steps)
            run_libero_episodes(actor, cfg, plan, on_result=append, progress=progress)
        finally:
            torch.set_num_threads(threads)
    elif plan:
        from tqdm import tqdm

        from pointact.envs.pool import WorkerPool

        with WorkerPool(_EpisodeWorker(str(checkpoint), device, cfg), cfg.workers) as pool:
            for _, record in tqdm(pool.as_completed(plan), total=len(plan), desc=f"libero {cfg.suite}", unit="ep",
                                  disable=not progress):
                append(record)
    wanted = set(full_plan)
    kept = sorted((r for r in records if (r["task_id"], r["init_state_id"]) in wanted),
                  key=lambda r: (full_plan.index((r["task_id"], r["init_state_id"]))))
    videos: dict[str, list[str]] = {}
    for r in kept:
        if r.get("video"):
            videos.setdefault(r["task"], []).append(r["video"])
    # keyframe control (a classification-head checkpoint) leaves its per-episode keyframe info in the records
    keyframe = bool(kept) and all("keyframes" in r for r in kept)
    results = build_results(
        kept, label="pointact-keyframe" if keyframe else "policy", videos=videos,
        protocol={**cfg.protocol().to_dict(), "num_wait_steps": cfg.num_wait_steps, "smoke": cfg.smoke},
        env={"benchmark": "libero", "suite": cfg.suite, "cameras": list(cfg.cameras), "image_size": cfg.image_size},
        suite=cfg.suite, checkpoint=str(checkpoint) if checkpoint is not None else None,
        mean_wall_s_per_episode=float(np.mean([r["wall_s"] for r in kept])) if kept else 0.0,
        wall_s=time.perf_counter() - t0, **extra)
    if keyframe:
        from pointact.eval.keyframe import add_keyframe_stats, format_keyframe_table

        add_keyframe_stats(results)
        results["table"] = format_keyframe_table(results)
    elif results["tasks"]:
        results["table"] = format_results_table(results)
    return write_results(results, out, chart=bool(results["tasks"]), chart_title=title)
