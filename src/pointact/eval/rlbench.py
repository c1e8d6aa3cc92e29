"""RLBench evaluation client: keyframe policies through the motion planner, fixed seeds.

Needs RLBench, PyRep and CoppeliaSim, which the user installs (``pip install`` of RLBench /
PyRep from their repositories, ``COPPELIASIM_ROOT`` set, a display or ``xvfb-run``); importing
this module without them works, calling :func:`evaluate_rlbench` raises an ``ImportError`` that
says what to install.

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

from pointact.envs.rlbench.env import RLBenchTaskEnv, rlbench_observation_to_raw
from pointact.envs.rlbench.importer import HYBRIDVLA_TASKS
from pointact.eval.keyframe import KeyframeActor, KeyposeFn, policy_keypose_fn
from pointact.eval.results import EpisodeLog, build_results, write_results
from pointact.eval.rollout import EvalProtocol, rollout

logger = logging.getLogger(__name__)

__all__ = ["PlannerKeyframeActor", "RLBenchEvalConfig", "RLBenchTaskEnv", "evaluate_rlbench", "require_rlbench", "rlbench_observation_to_raw"]

EPISODES_FILE = "episodes.jsonl"


def require_rlbench():
    """Import RLBench's environment API or fail with what to install."""
    try:
        from rlbench.action_modes.action_mode import MoveArmThenGripper
        from rlbench.action_modes.arm_action_modes import EndEffectorPoseViaPlanning
        from rlbench.action_modes.gripper_action_modes import Discrete
        from rlbench.backend.utils import task_file_to_task_class
        from rlbench.environment import Environment
        from rlbench.observation_config import ObservationConfig
    except ImportError as err:
        raise ImportError(
            "RLBench evaluation needs CoppeliaSim 4.1, PyRep and RLBench, which pip cannot install here: "
            "download CoppeliaSim, export COPPELIASIM_ROOT (and LD_LIBRARY_PATH / QT_QPA_PLATFORM_PLUGIN_PATH), "
            "then `pip install git+https://github.com/stepjam/PyRep.git git+https://github.com/stepjam/RLBench.git`. "
            f"(import failed: {err})"
        ) from err
    return {"Environment": Environment, "MoveArmThenGripper": MoveArmThenGripper,
            "EndEffectorPoseViaPlanning": EndEffectorPoseViaPlanning, "Discrete": Discrete,
            "ObservationConfig": ObservationConfig, "task_file_to_task_class": task_file_to_task_class}


@dataclass
class RLBenchEvalConfig:
    """What :func:`evaluate_rlbench` runs.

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


def _observation_config(api: dict[str, Any], cfg: RLBenchEvalConfig):
    oc = api["ObservationConfig"]()
    oc.set_all(False)
    oc.gripper_pose = oc.gripper_open = oc.joint_velocities = True
    for cam in cfg.cameras:
        cam_cfg = getattr(oc, f"{cam}_camera")
        cam_cfg.rgb = cam_cfg.depth = True
        cam_cfg.depth_in_meters = True
        cam_cfg.image_size = (cfg.image_size, cfg.image_size)
    return oc


class PlannerKeyframeActor(KeyframeActor):
    """Keyframe control through RLBench's planner (:class:`pointact.envs.executor.RLBenchPlannerExecutor`,
    the env's own executor: one planner step per keypose); episode records also carry the env's
    planner error."""

    def __init__(self, predict: KeyposeFn, envs: list[RLBenchTaskEnv], max_keyframes: int) -> None:
        super().__init__(predict, max_keyframes=max_keyframes)
        self.envs = envs

    def episode_info(self, env_index: int) -> dict[str, Any]:
        return {**super().episode_info(env_index), "error": self.envs[env_index].error}


def evaluate_rlbench(checkpoint: str | Path, tasks: Sequence[str] | None = None, episodes_per_task: int = 100, *,
                     out_dir: str | Path = "runs/eval_rlbench", device: str = "cpu", seed: int = 0,
                     episodes: int | None = None, progress: bool = True, **overrides: Any) -> dict[str, Any]:
    """Evaluate a keyframe checkpoint on RLBench (see the module docstring); returns the summary.

    ``episodes`` is an alias of ``episodes_per_task`` (the name ``pointact eval`` uses);
    ``max_steps`` of ``max_keyframes``; ``overrides``: other :class:`RLBenchEvalConfig` fields.
    """
    api = require_rlbench()
    from tqdm import tqdm

    from pointact.data.inference import InferencePolicy

    overrides.pop("n_action_steps", None)
    overrides.pop("videos_per_task", None)
    if overrides.get("max_steps") is not None:
        overrides["max_keyframes"] = overrides.pop("max_steps")
    overrides.pop("max_steps", None)
    cfg = RLBenchEvalConfig(tasks=tuple(tasks) if tasks else HYBRIDVLA_TASKS,
                            episodes_per_task=episodes if episodes is not None else episodes_per_task,
                            seed=seed, out_dir=str(out_dir), **overrides)
    model = InferencePolicy.from_checkpoint(checkpoint, device=device)
    model.processor.check_render(cfg.cameras, cfg.image_size, "the evaluation env")
    out = Path(cfg.out_dir)
    log = EpisodeLog(out / EPISODES_FILE)
    records = [r for r in log.load() if "seed" in r]
    done = {(r["task"], r["episode"]) for r in records}
    action_mode = api["MoveArmThenGripper"](arm_action_mode=api["EndEffectorPoseViaPlanning"](),
                                            gripper_action_mode=api["Discrete"]())
    env = api["Environment"](action_mode, obs_config=_observation_config(api, cfg), headless=cfg.headless)
    env.launch()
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
