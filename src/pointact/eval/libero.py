"""LIBERO evaluation with the standard protocol, resumable and parallel.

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

Smoke mode (``smoke=True``) runs ``smoke_tasks`` tasks x ``smoke_episodes`` init states, for CPU.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pointact.envs.libero.env import (
    NUM_WAIT_STEPS,
    SUITE_MAX_STEPS,
    LiberoEnv,
    LiberoEnvConfig,
    canonical_suite,
)

logger = logging.getLogger(__name__)

__all__ = ["EPISODES_FILE", "LiberoEvalConfig", "evaluate_libero", "run_libero_episodes"]

EPISODES_FILE = "episodes.jsonl"
#: ``fn(obs) -> float32 (H, A)`` action chunk in robot units for one raw observation.
ObsChunkFn = Callable[[dict[str, Any]], np.ndarray]


@dataclass
class LiberoEvalConfig:
    """What :func:`evaluate_libero` runs.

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


# ------------------------------------------------------------------------------ rollouts
def run_episode(env: LiberoEnv, fn: ObsChunkFn, init_state_id: int, replan_steps: int,
                record_video: bool = False) -> tuple[dict[str, Any], list[np.ndarray]]:
    """One closed-loop episode; returns the result record and the video frames (if recorded).

    Cameras are rendered only when the policy is queried (and for video frames).
    """
    start = time.perf_counter()
    obs, _ = env.reset(init_state_id=init_state_id)
    frames = [obs["images"][env.cfg.cameras[0]]] if record_video else []
    queue: list[np.ndarray] = []
    success, steps, infer_s, n_infer = False, 0, 0.0, 0
    for t in range(env.cfg.episode_steps):
        if not queue:
            if t > 0:
                obs = env.observe(render=True)
            tic = time.perf_counter()
            chunk = np.asarray(fn(obs), dtype=np.float32)
            infer_s += time.perf_counter() - tic
            n_infer += 1
            if chunk.ndim != 2 or chunk.shape[1] != env.action_dim:
                raise ValueError(f"the policy returned actions of shape {chunk.shape}; LIBERO needs (H, 7)")
            queue = list(chunk[:replan_steps])
        _, _, terminated, truncated, info = env.step(queue.pop(0), render=False)
        steps = t + 1
        if record_video:
            frames.append(env.render(env.cfg.cameras[0]))
        if info["success"]:
            success = True
        if terminated or truncated:
            break
    wall = time.perf_counter() - start
    record = {"suite": env.cfg.suite, "task_id": env.cfg.task_id, "task": env.task_name,
              "init_state_id": int(init_state_id), "success": bool(success), "steps": steps,
              "wall_s": round(wall, 3), "infer_s": round(infer_s, 3), "num_inferences": n_infer}
    return record, frames


def run_libero_episodes(fn: ObsChunkFn, cfg: LiberoEvalConfig, plan: Sequence[tuple[int, int]],
                        on_result: Callable[[dict[str, Any]], None] | None = None,
                        progress: bool = True, env_cache: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    """Run ``plan`` ``(task_id, init_state_id)`` in this process with ``fn``; one env per task.

    ``env_cache``: a dict that keeps the last env open between calls (worker processes).
    """
    from tqdm import tqdm

    from pointact.eval.plots import save_video

    out: list[dict[str, Any]] = []
    env: LiberoEnv | None = env_cache.get("env") if env_cache is not None else None
    try:
        for task_id, ep in tqdm(plan, desc=f"libero {cfg.suite}", unit="ep", disable=not progress):
            if env is None or env.cfg.task_id != task_id:
                if env is not None:
                    env.close()
                env = LiberoEnv(cfg.env_config(task_id))
            video = ep < cfg.videos_per_task
            record, frames = run_episode(env, fn, ep, cfg.replan_steps, record_video=video)
            if video:
                name = f"task{task_id:02d}_init{ep:02d}_{'success' if record['success'] else 'fail'}.mp4"
                record["video"] = str(save_video(frames, Path(cfg.out_dir) / "videos" / name, fps=20.0))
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
def checkpoint_chunk_fn(checkpoint: str | Path, device: str = "cpu", cameras: Sequence[str] = ("agentview",),
                        image_size: int | None = None) -> ObsChunkFn:
    """Load a checkpoint (policy + processor): raw obs -> the processor's batch of one -> ``predict_action_chunk``.

    ``cameras`` / ``image_size``: what the simulator renders; they must cover the processor's
    cameras at the recorded size (checked here). ``cameras`` also names the VLM views of a
    checkpoint written before processors existed, when its run does not.
    """
    from pointact.data.processor import load_checkpoint_policy

    model = load_checkpoint_policy(checkpoint, device=device, legacy_cameras=tuple(cameras))
    model.processor.check_render(tuple(cameras), image_size, "the evaluation env")

    def fn(obs: dict[str, Any]) -> np.ndarray:
        return model.predict([obs])[0]

    return fn


_WORKER: dict[str, Any] = {}


def _worker_init(checkpoint: str, device: str, cfg_dict: dict[str, Any]) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    cfg = LiberoEvalConfig(**cfg_dict)
    _WORKER.update(cfg=cfg, fn=checkpoint_chunk_fn(checkpoint, device, cfg.cameras, cfg.image_size))


def _worker_run(job: tuple[int, int]) -> dict[str, Any]:
    return run_libero_episodes(_WORKER["fn"], _WORKER["cfg"], [job], progress=False, env_cache=_WORKER)[0]


# ------------------------------------------------------------------------------ results
def _load_done(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    done = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            done.append(json.loads(line))
        except json.JSONDecodeError:  # a line cut by an interruption: that episode reruns
            logger.warning("ignoring a truncated line in %s", path)
    return done


def summarize(records: Sequence[dict[str, Any]], suite: str) -> dict[str, Any]:
    """Per-task and overall success (rates with 95% Wilson intervals), the Meta-World results layout."""
    from pointact.eval.stats import SuccessStats

    by_task: dict[str, list[bool]] = {}
    for r in sorted(records, key=lambda r: (r["task_id"], r["init_state_id"])):
        by_task.setdefault(f"{r['task_id']:02d} {r['task']}", []).append(bool(r["success"]))
    tasks = {k: SuccessStats.from_outcomes(v).to_dict() for k, v in by_task.items()}
    overall = SuccessStats.from_outcomes([bool(r["success"]) for r in records]).to_dict()
    mean = float(np.mean([t["rate"] for t in tasks.values()])) if tasks else 0.0
    return {"suite": suite, "tasks": tasks, "overall": overall, "mean_success": mean,
            "episodes": len(records), "mean_wall_s_per_episode": float(np.mean([r["wall_s"] for r in records]))
            if records else 0.0}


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


def evaluate_libero(checkpoint: str | Path | None, suite: str | None = None, tasks: Sequence[int | str] | None = None,
                    episodes_per_task: int = 50, workers: int = 1, out_dir: str | Path = "runs/eval_libero",
                    smoke: bool = False, device: str = "cpu", policy_fn: ObsChunkFn | None = None,
                    progress: bool = True, episodes: int | None = None, n_action_steps: int | None = None,
                    seed: int | None = None, **overrides: Any) -> dict[str, Any]:
    """Evaluate a checkpoint (or an in-process ``policy_fn``) on a LIBERO suite; see the module doc.

    ``tasks``: see :func:`resolve_tasks` (e.g. ``["spatial"]``, ``["goal:3"]``, ``[0, 1]``).
    ``episodes`` / ``n_action_steps`` are aliases of ``episodes_per_task`` / ``replan_steps``
    (the names of ``pointact eval``); ``seed`` is ignored: LIBERO's init states are fixed.
    ``overrides``: other :class:`LiberoEvalConfig` fields (``replan_steps``, ``max_steps``,
    ``smoke_tasks``, ``smoke_episodes``, ``videos_per_task``, ``cameras``, ``image_size``).
    Returns the summary also written to ``<out_dir>/results.json``.
    """
    from pointact.envs.libero.env import list_tasks

    if episodes is not None:
        episodes_per_task = episodes
    if n_action_steps is not None:
        overrides["replan_steps"] = n_action_steps
    if seed is not None:
        logger.info("libero: seed %s ignored (episodes start from the fixed init states)", seed)
    suite_name, task_ids = resolve_tasks(suite, tasks)
    cfg = LiberoEvalConfig(suite=suite_name, tasks=task_ids, episodes_per_task=episodes_per_task, workers=workers,
                           smoke=smoke, out_dir=str(out_dir), **overrides)
    if (checkpoint is None) == (policy_fn is None):
        raise ValueError("pass exactly one of checkpoint (a save_pretrained directory) or policy_fn")
    if policy_fn is not None and cfg.workers > 1:
        raise ValueError("an in-process policy_fn runs with workers=1; pass a checkpoint path to use workers")
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    jsonl = out / EPISODES_FILE
    records = [r for r in _load_done(jsonl) if r.get("suite") == cfg.suite]
    done = {(r["task_id"], r["init_state_id"]) for r in records}
    full_plan = cfg.episode_plan(len(list_tasks(cfg.suite)))
    plan = [job for job in full_plan if job not in done]
    logger.info("libero %s: %d episodes to run, %d already in %s", cfg.suite, len(plan), len(done), jsonl)

    def append(record: dict[str, Any]) -> None:
        if checkpoint is not None:
            record["checkpoint"] = str(checkpoint)
        with jsonl.open("a") as f:
            f.write(json.dumps(record) + "\n")
            f.flush()
        records.append(record)

    if plan and cfg.workers == 1:
        fn = policy_fn or checkpoint_chunk_fn(checkpoint, device, cfg.cameras, cfg.image_size)
        run_libero_episodes(fn, cfg, plan, on_result=append, progress=progress)
    elif plan:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        from tqdm import tqdm

        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(cfg.workers, mp_context=ctx, initializer=_worker_init,
                                 initargs=(str(checkpoint), device, asdict(cfg))) as pool:
            futures = [pool.submit(_worker_run, job) for job in plan]
            for fut in tqdm(as_completed(futures), total=len(futures), desc=f"libero {cfg.suite}",
                            unit="ep", disable=not progress):
                append(fut.result())
    wanted = set(full_plan)
    results = summarize([r for r in records if (r["task_id"], r["init_state_id"]) in wanted], cfg.suite)
    results.update(checkpoint=str(checkpoint) if checkpoint is not None else None, protocol={
        "episodes_per_task": cfg.episodes_per_task if not cfg.smoke else min(cfg.smoke_episodes, cfg.episodes_per_task),
        "replan_steps": cfg.replan_steps, "max_steps": cfg.max_steps or SUITE_MAX_STEPS[cfg.suite],
        "num_wait_steps": cfg.num_wait_steps, "smoke": cfg.smoke})
    if results["tasks"]:
        from pointact.eval.metaworld import format_results_table

        results["table"] = format_results_table(results)
    (out / "results.json").write_text(json.dumps(results, indent=2))
    if results["tasks"]:
        from pointact.eval.plots import save_success_chart

        save_success_chart({"policy": results["tasks"]}, out / "success.png",
                           title=f"LIBERO {cfg.suite} success rate (95% Wilson CI)")
    return results
