"""The RLBench runner of :func:`pointact.eval.evaluate`: keyframe policies through the motion planner, fixed seeds.

Needs RLBench, PyRep and CoppeliaSim, which the user installs (``pip install`` of RLBench /
PyRep from their repositories, ``COPPELIASIM_ROOT`` set, a display or ``xvfb-run``); importing
this module without them works, running :func:`run_rlbench` raises an ``ImportError`` that
says what to install (:func:`pointact.envs.rlbench.env.require_rlbench`). The protocol's fields map
onto :class:`RLBenchEvalConfig`: ``episodes_per_task``, ``first_seed`` = ``seed``, ``max_steps`` =
``max_keyframes``.

Protocol (HybridVLA / PerAct style): for each task, ``episodes_per_task`` (100) episodes, episode
``k`` seeded with ``seed + k`` (numpy and ``random``) before ``task.reset()``, so the variation and
object layout are reproducible; at each step the policy predicts the next keyframe
``[x, y, z, euler xyz, open]`` (world frame) from the front camera, executed as an end-effector
pose through the planner (``EndEffectorPoseViaPlanning``) and a discrete gripper, for at most
``max_keyframes`` (25) steps; a planning failure ends the episode as a failure. Each task runs
behind the :class:`pointact.envs.base.Env` protocol (:class:`RLBenchTaskEnv`) in the shared
rollout loop (:mod:`pointact.eval.rollout`), driven by the keyframe actor of every simulator
(:class:`PlannerKeyframeActor` on the keypoint-executor interface: a pose outside the scene
bounds is refused before the planner sees it). Results per episode go to
``<out_dir>/episodes.jsonl`` (resumable, like LIBERO), the summary to ``results.json``
(:mod:`pointact.eval.results`).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pointact.envs.base import EnvSpec, EvalProtocol
from pointact.envs.rlbench.env import (
    RLBenchTaskEnv,
    launch_rlbench,
    require_rlbench,
    rlbench_observation_to_raw,
)
from pointact.envs.rlbench.importer import HYBRIDVLA_TASKS
from pointact.eval.keyframe import KeyframeActor, KeyposeFn, policy_keypose_fn
from pointact.eval.results import EpisodeLog, build_results, write_results
from pointact.eval.rollout import rollout

logger = logging.getLogger(__name__)

__all__ = ["PlannerKeyframeActor", "RLBenchEvalConfig", "RLBenchTaskEnv", "rlbench_observation_to_raw", "run_rlbench"]

EPISODES_FILE = "episodes.jsonl"


@dataclass
class RLBenchEvalConfig:
    """What :func:`run_rlbench` runs.

    Attributes:
        tasks: RLBench task names (default: the 10 HybridVLA tasks).
        episodes_per_task: episodes per task (the protocol: 100).
        seed: episode ``k`` of every task is seeded with ``seed + k``.
        max_keyframes: policy steps (keyframes) per episode.
        cameras / image_size: rendered views (the training data: front, 256 x 256).
        headless: run CoppeliaSim without a window.
        out_dir: results and the per-episode JSONL.
    """

    tasks: tuple[str, ...] = HYBRIDVLA_TASKS
    episodes_per_task: int = 100
    seed: int = 0
    max_keyframes: int = 25
    cameras: tuple[str, ...] = ("front",)
    image_size: int = 256
    headless: bool = True
    out_dir: str = "runs/eval_rlbench"

    def __post_init__(self) -> None:
        if isinstance(self.tasks, str):
            self.tasks = (self.tasks,)
        self.tasks = tuple(self.tasks)
        if not self.tasks:
            raise ValueError("tasks must name at least one RLBench task, e.g. close_box")
        if self.episodes_per_task < 1 or self.max_keyframes < 1:
            raise ValueError(f"episodes_per_task and max_keyframes must be >= 1, got "
                             f"{self.episodes_per_task} and {self.max_keyframes}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")


class PlannerKeyframeActor(KeyframeActor):
    """Keyframe control through RLBench's planner (:class:`pointact.envs.rlbench.executor.RLBenchPlannerExecutor`,
    the env's own executor: one planner step per keypose); episode records also carry the env's
    planner error."""

    def __init__(self, predict: KeyposeFn, envs: list[RLBenchTaskEnv], max_keyframes: int) -> None:
        super().__init__(predict, max_keyframes=max_keyframes)
        self.envs = envs

    def episode_info(self, env_index: int) -> dict[str, Any]:
        return {**super().episode_info(env_index), "error": self.envs[env_index].error}


def run_rlbench(policy: str | Path, spec: EnvSpec, tasks: Sequence[str] | None, protocol: EvalProtocol, *,
                out_dir: str | Path | None = None, device: str = "cpu", progress: bool = True, workers: int = 1,
                **overrides: Any) -> dict[str, Any]:
    """Evaluate a keyframe checkpoint directory on RLBench (see the module docstring); returns the summary.

    ``overrides``: other :class:`RLBenchEvalConfig` fields (``cameras``, ``image_size``, ``headless``);
    results go to ``out_dir`` (default ``runs/eval_rlbench``).
    """
    if not isinstance(policy, (str, Path)):
        raise ValueError("RLBench evaluates a checkpoint directory (its keyposes go to the planner), got "
                         f"{type(policy).__name__}")
    if workers != 1:
        raise ValueError("RLBench runs in one process (one CoppeliaSim launch); workers are implemented for "
                         "metaworld and libero")
    checkpoint = policy
    api = require_rlbench()
    from tqdm import tqdm

    from pointact.data.inference import InferencePolicy

    cfg = RLBenchEvalConfig(tasks=tuple(tasks or spec.tasks), episodes_per_task=protocol.episodes_per_task,
                            seed=protocol.first_seed, max_keyframes=protocol.max_steps or RLBenchEvalConfig.max_keyframes,
                            out_dir=str(out_dir or RLBenchEvalConfig.out_dir), **overrides)
    model = InferencePolicy.from_checkpoint(checkpoint, device=device)
    model.processor.check_render(cfg.cameras, cfg.image_size, "the evaluation env")
    out = Path(cfg.out_dir)
    log = EpisodeLog(out / EPISODES_FILE)
    records = [r for r in log.load() if "seed" in r]
    done = {(r["task"], r["episode"]) for r in records}
    env = launch_rlbench(api, cfg.cameras, cfg.image_size, cfg.headless)
    try:
        for name in cfg.tasks:
            todo = [k for k in range(cfg.episodes_per_task) if (name, k) not in done]
            if not todo:
                continue
            task_env = RLBenchTaskEnv(env.get_task(api["task_file_to_task_class"](name)), cfg.cameras)
            actor = PlannerKeyframeActor(policy_keypose_fn(model), [task_env], cfg.max_keyframes)
            for k in tqdm(todo, desc=f"rlbench {name}", unit="ep", disable=not progress):
                start = time.perf_counter()
                (rec,) = rollout([task_env], [cfg.seed + k], actor, task=name, max_steps=cfg.max_keyframes)
                record = {**rec.to_dict(), "episode": k, "checkpoint": str(checkpoint),
                          "wall_s": round(time.perf_counter() - start, 3)}
                log.append(record)
                records.append(record)
    finally:
        env.shutdown()
    wanted = {(t, k) for t in cfg.tasks for k in range(cfg.episodes_per_task)}
    kept = sorted((r for r in records if (r["task"], r["episode"]) in wanted),
                  key=lambda r: (cfg.tasks.index(r["task"]), r["episode"]))
    protocol = EvalProtocol(episodes_per_task=cfg.episodes_per_task, max_steps=cfg.max_keyframes, parallel_envs=1,
                            first_seed=cfg.seed, n_action_steps=1, videos_per_task=0)
    results = build_results(kept, label="policy", protocol={**protocol.to_dict(), "max_keyframes": cfg.max_keyframes},
                            env={"benchmark": "rlbench", "cameras": list(cfg.cameras), "image_size": cfg.image_size},
                            checkpoint=str(checkpoint))
    return write_results(results, out, chart=False)
