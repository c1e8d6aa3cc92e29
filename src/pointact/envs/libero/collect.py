"""Scripted-expert demonstrations for LIBERO, recorded in parallel processes, resumable.

Every job is one ``(task, seed)``: the worker draws the layout with the task's own placement
samplers (:meth:`LiberoEnv.reset_sampled`), refuses it when it lies within
:data:`pointact.envs.libero.expert.MIN_LAYOUT_DISTANCE_M` of one of the task's 50 standard
evaluation init states, runs the scripted expert of :mod:`pointact.envs.libero.expert` without
cameras (several times faster) and, only when it succeeds, sets the recorded MuJoCo states
again and renders them (the importer's replay). Rendering is the cost (one 128 px RGB-D camera
takes several simulator steps' time), so ``observation_stride = k`` renders only every k-th
state and the keyframes (:func:`pointact.data.store.observation_steps`): the policy reads an
observation once per executed chunk, and the datasets sample only the rendered frames, with the
dense actions in their chunks. States, actions, keyframes and the instruction stay per step. The main process writes the successful
episodes with the importer's :func:`pointact.envs.libero.importer.write_libero_episode`, so a
collected store and an imported one hold the same keys (cameras' RGB-D, the 8-D state, the 7-D
OSC actions, the keyframe extras, the instruction).

Seeds: task ``task_id`` of a suite draws ``seed + task_id * SEED_STRIDE_PER_TASK + k``,
``k = 0, 1, ...``. Each episode's info holds its ``source`` (``sampled/<suite>/<task_id>/<seed>``),
so a second run on the same store skips what is there and goes on from the next seed.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pointact.envs.libero.env import LiberoEnv, LiberoEnvConfig, canonical_suite, list_tasks
from pointact.envs.libero.executor import LiberoExecutorConfig
from pointact.envs.libero.expert import (
    MIN_LAYOUT_DISTANCE_M,
    ExpertConfig,
    layout_distance_m,
    pick_place_goals,
    run_expert,
)
from pointact.envs.libero.keyframes import SCRIPTED_BEND_TOL_M, libero_keyframes
from pointact.envs.pool import SEED_STRIDE_PER_TASK, WorkerPool, check_collection_counts, first_successes

logger = logging.getLogger(__name__)

#: Suites whose every task the pick-and-place expert is meant for.
COLLECT_SUITES = ("libero_spatial", "libero_object")
#: Expert steps recorded past the first successful one (:attr:`ExpertConfig.post_success_steps`): the
#: lowering ends and the fingers open (10-15 steps) inside the goal, so the last keyframe lies inside it.
COLLECT_POST_SUCCESS_STEPS = 25
#: The collector's executor gain (:attr:`LiberoExecutorConfig.gain`): each step commands half the
#: remaining error, so the commands stay below the OSC's clip (1 = 5 cm) for the last 10 cm of every
#: move instead of 5 cm. Slower episodes (~175 steps on Object instead of ~140).
COLLECT_EXPERT_GAIN = 0.5


@dataclass
class LiberoEpisode:
    """One expert rollout; ``frames`` (the rendered raw observations) only when it succeeded.

    ``observed``: bool (T,) the states rendered (``None``: all of them, no observation stride);
    ``frames`` is ``None`` at the others. ``keyframes``: the keyframe indices (the scripted rule,
    :func:`pointact.envs.libero.keyframes.libero_keyframes` with ``SCRIPTED_BEND_TOL_M``), which the
    stride also renders and the writer stores.
    """

    suite: str
    task_id: int
    task: str
    seed: int
    instruction: str
    success: bool
    actions: np.ndarray
    proprio: np.ndarray
    frames: list[dict[str, Any] | None] = field(default_factory=list)
    observed: np.ndarray | None = None
    keyframes: list[int] | None = None
    layout_distance_m: float = float("inf")
    failure: str = ""

    @property
    def length(self) -> int:
        return int(self.actions.shape[0])

    @property
    def source(self) -> str:
        return episode_source(self.suite, self.task_id, self.seed)


def episode_source(suite: str, task_id: int, seed: int) -> str:
    """The ``source`` recorded in an episode's info: ``sampled/<suite>/<task_id>/<seed>``."""
    return f"sampled/{suite}/{task_id}/{seed}"


@dataclass
class LiberoCollectConfig:
    """What :func:`collect_libero` records.

    Attributes:
        suite: ``spatial | object`` (the other suites: their pick-and-place tasks only).
        task_ids: task indices within the suite (default: all of them).
        episodes_per_task: successful episodes kept per task.
        seed: first layout seed.
        workers: worker processes (each owns its simulators and renderer).
        cameras / image_size: the recorded cameras (RGB-D) and their square image side in pixels.
        observation_stride: render the cameras at every ``k``-th state and at the keyframes only
            (1 = every state; the demo uses its policy's ``n_action_steps``). The other frames hold
            placeholders flagged ``extra/observed`` False, which no dataset samples.
        max_attempts_factor: give up on a task after ``factor * episodes_per_task + 5`` seeds.
        expert: the scripted expert's keypose geometry; recorded
            :data:`COLLECT_POST_SUCCESS_STEPS` past the first success (the release inside the goal).
    """

    suite: str = "spatial"
    task_ids: tuple[int, ...] | None = None
    episodes_per_task: int = 10
    seed: int = 0
    workers: int = 2
    cameras: tuple[str, ...] = ("agentview", "robot0_eye_in_hand")
    image_size: int = 128
    observation_stride: int = 1
    max_attempts_factor: float = 3.0
    expert: ExpertConfig = field(default_factory=lambda: ExpertConfig(
        post_success_steps=COLLECT_POST_SUCCESS_STEPS, executor=LiberoExecutorConfig(gain=COLLECT_EXPERT_GAIN)))

    def __post_init__(self) -> None:
        self.suite = canonical_suite(self.suite)
        self.cameras = tuple(self.cameras)
        check_collection_counts("episodes_per_task", self.episodes_per_task, self.workers, self.max_attempts_factor)
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        if self.observation_stride < 1:
            raise ValueError(f"observation_stride must be >= 1 (1 = render every state), got {self.observation_stride}")
        if self.max_attempts(self.episodes_per_task) > SEED_STRIDE_PER_TASK:
            raise ValueError(f"episodes_per_task {self.episodes_per_task} is too large (max ~3000)")
        LiberoEnvConfig(suite=self.suite, cameras=self.cameras, image_size=self.image_size)  # validates them
        if self.task_ids is not None:
            self.task_ids = tuple(int(t) for t in self.task_ids)
            if not self.task_ids or len(set(self.task_ids)) != len(self.task_ids):
                raise ValueError(f"task_ids must be distinct task indices, got {self.task_ids}")

    def max_attempts(self, n: int) -> int:
        return int(self.max_attempts_factor * n) + 5

    def task_seeds(self, task_id: int) -> range:
        base = self.seed + task_id * SEED_STRIDE_PER_TASK
        return range(base, base + self.max_attempts(self.episodes_per_task))


def record_libero_episode(env: LiberoEnv, seed: int, expert: ExpertConfig | None = None,
                          render: bool = True, observation_stride: int = 1) -> LiberoEpisode:
    """Draw layout ``seed``, run the expert without cameras, and render the states if it succeeded.

    ``observation_stride > 1``: only every ``k``-th state and the keyframes are rendered
    (``LiberoEpisode.observed``); 1 renders every state.

    A layout within :data:`MIN_LAYOUT_DISTANCE_M` of a standard init state is not rolled out
    (``success=False``, ``failure="standard layout"``).
    """
    goals = pick_place_goals(env.bddl_path)
    _, info = env.reset_sampled(seed, render=False)
    distance = float(layout_distance_m(env, info["sampled_state"], env.init_states).min())
    base = {"suite": env.cfg.suite, "task_id": env.cfg.task_id, "task": env.task_name, "seed": int(seed),
            "instruction": env.instruction, "layout_distance_m": distance}
    if distance < MIN_LAYOUT_DISTANCE_M:
        return LiberoEpisode(**base, success=False, actions=np.zeros((0, 7), np.float32),
                             proprio=np.zeros((0, 8), np.float32), failure="standard layout")
    rollout = run_expert(env, goals, expert)
    # the experts' keyposes: their path bends as well as the grasp and the release (SCRIPTED_BEND_TOL_M)
    keyframes = libero_keyframes(rollout.proprio, rollout.actions, bend_tol_m=SCRIPTED_BEND_TOL_M)
    observed = None
    if observation_stride > 1:
        from pointact.data.store import observation_steps

        observed = observation_steps(len(rollout.actions), observation_stride, keyframes)
    frames: list[dict[str, Any] | None] = []
    if rollout.success and render:
        frames = [env.set_state(s) if observed is None or observed[t] else None for t, s in enumerate(rollout.states)]
    return LiberoEpisode(**base, success=rollout.success, actions=rollout.actions, proprio=rollout.proprio,
                         frames=frames, observed=observed, keyframes=keyframes, failure=rollout.failure)


# --------------------------------------------------------------------------- the pool's worker
class LiberoExpertWorker:
    """Records expert episodes of ``(task_id, seed)`` jobs (a :class:`pointact.envs.pool.WorkerPool`
    worker): one simulator at a time, rebuilt when the task changes (memory), one torch thread."""

    def __init__(self, cfg: LiberoCollectConfig) -> None:
        self.cfg = cfg
        self.envs: dict[int, LiberoEnv] = {}

    def setup(self) -> None:
        import torch

        torch.set_num_threads(1)

    def __call__(self, job: tuple[int, int]) -> LiberoEpisode:
        task_id, seed = job
        env = self.envs.get(task_id)
        if env is None:
            self.close()
            env = LiberoEnv(LiberoEnvConfig(suite=self.cfg.suite, task_id=task_id, cameras=self.cfg.cameras,
                                            image_size=self.cfg.image_size))
            self.envs[task_id] = env
        return record_libero_episode(env, seed, self.cfg.expert, observation_stride=self.cfg.observation_stride)

    def close(self) -> None:
        for env in self.envs.values():
            env.close()
        self.envs = {}


def _done_sources(out: Path, stride: int) -> set[str]:
    """The ``source`` of every episode already in the store ``out`` (empty without a store).

    Refuses to append to a store whose episodes were recorded with another observation stride
    (an episode's info holds its ``observation_stride``; a store from before it has stride 1).
    """
    from pointact.data.store import stored_infos

    infos = stored_infos(out)
    strides = {int(info.get("observation_stride", 1)) for info in infos}
    if strides and strides != {stride}:
        raise ValueError(f"the store {out} holds episodes recorded with observation stride {sorted(strides)} and "
                         f"this collection has observation_stride={stride}; collect into a new --out or pass "
                         f"the stride it was recorded with")
    return {info.get("source", "") for info in infos}


def iter_libero_episodes(cfg: LiberoCollectConfig, task_ids: Sequence[int], remaining: dict[int, int],
                         done: set[str], progress: bool = True,
                         attempts: dict[str, dict[str, int]] | None = None,
                         incomplete: list[int] | None = None) -> Iterator[LiberoEpisode]:
    """Yield ``remaining[task_id]`` successful episodes of every task, in seed order, skipping the
    seeds whose episode is already in the store (``done`` sources). Tasks whose expert fails on
    too many seeds (``LiberoCollectConfig.max_attempts``) are appended to ``incomplete``."""
    incomplete = [] if incomplete is None else incomplete
    from tqdm.auto import tqdm

    bar = tqdm(total=sum(remaining.values()), desc=f"collect {cfg.suite}", unit="ep", disable=not progress)

    def seeds(task_id: int) -> Iterator[int]:  # first_successes makes the (task_id, seed) jobs
        return (s for s in cfg.task_seeds(task_id) if episode_source(cfg.suite, task_id, s) not in done)

    try:
        with WorkerPool(LiberoExpertWorker(cfg), cfg.workers) as pool:
            for t in task_ids:
                if remaining[t]:
                    yield from _one_task(t, seeds(t), remaining[t], pool, bar, attempts, incomplete)
    finally:
        bar.close()


def _one_task(task_id: int, seeds: Iterator[int], n: int, pool: WorkerPool, bar: Any,
              attempts: dict[str, dict[str, int]] | None, incomplete: list[int]) -> Iterator[LiberoEpisode]:
    """The episodes of one task; a task whose expert keeps failing is logged and listed in
    ``incomplete``, and the collection goes on with the next task."""
    try:
        yield from first_successes(task_id, seeds, n, pool, bar, attempts)
    except RuntimeError as err:
        logger.warning("task %d: %s; going on with the next task", task_id, err)
        incomplete.append(task_id)


def collect_libero(cfg: LiberoCollectConfig, out: str | Path, progress: bool = True) -> dict[str, Any]:
    """Record ``cfg.episodes_per_task`` successful expert episodes of every task into the store ``out``.

    Resumes: episodes already in ``out`` (by their ``source``) count toward the target and their
    seeds are skipped. Returns ``{"out", "episodes", "new_episodes", "steps", "rendered_frames",
    "observation_stride", "episodes_per_task", "expert_attempts", "incomplete_tasks", "wall_s"}``
    (``steps`` and ``rendered_frames`` of the new episodes); ``expert_attempts`` is ``{task_id: {"tried",
    "failed"}}`` of this run; ``incomplete_tasks`` the tasks that got fewer than ``episodes_per_task``.
    """
    from pointact.data.store import EpisodeWriter
    from pointact.envs.libero.importer import libero_store_metadata, write_libero_episode

    out = Path(out)
    tasks = list_tasks(cfg.suite)
    task_ids = list(cfg.task_ids) if cfg.task_ids is not None else [t.task_id for t in tasks]
    bad = [t for t in task_ids if not 0 <= t < len(tasks)]
    if bad:
        raise ValueError(f"task ids {bad} are not in {cfg.suite} (0..{len(tasks) - 1})")
    for t in task_ids:
        pick_place_goals(tasks[t].bddl_path)  # refuses a task the expert cannot do, before any worker starts
    done = _done_sources(out, cfg.observation_stride)
    have = {t: sum(1 for s in cfg.task_seeds(t) if episode_source(cfg.suite, t, s) in done) for t in task_ids}
    remaining = {t: max(0, cfg.episodes_per_task - have[t]) for t in task_ids}
    t0 = time.perf_counter()
    attempts: dict[str, dict[str, int]] = {}
    incomplete: list[int] = []
    metadata = libero_store_metadata(cfg.cameras, cfg.image_size, source="libero-scripted-experts")
    per_task: dict[int, int] = dict(have)
    steps = rendered = 0
    with EpisodeWriter(out, metadata) as writer:
        for ep in iter_libero_episodes(cfg, task_ids, remaining, done, progress, attempts, incomplete):
            write_libero_episode(writer, ep.frames, ep.proprio, ep.actions, ep.instruction, task=ep.task,
                                 seed=ep.seed, observed=ep.observed, keyframes=ep.keyframes,
                                 info={"source": ep.source, "suite": ep.suite, "task_id": ep.task_id,
                                       "layout_distance_m": ep.layout_distance_m,
                                       "observation_stride": cfg.observation_stride})
            per_task[ep.task_id] += 1
            steps += ep.length
            rendered += ep.length if ep.observed is None else int(ep.observed.sum())
    wall_s = time.perf_counter() - t0
    new = sum(per_task.values()) - sum(have.values())
    logger.info("collected %d new episodes (%d steps, %d rendered) of %s into %s in %.0f s", new, steps, rendered,
                cfg.suite, out, wall_s)
    return {"out": str(out), "episodes": sum(per_task.values()), "new_episodes": new,
            "steps": steps, "rendered_frames": rendered, "observation_stride": cfg.observation_stride,
            "episodes_per_task": per_task, "expert_attempts": attempts,
            "incomplete_tasks": incomplete, "wall_s": wall_s}
