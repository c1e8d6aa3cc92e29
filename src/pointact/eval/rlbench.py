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
``max_keyframes`` (25) steps; a planning failure ends the episode as a failure. Results per
episode go to ``<out_dir>/episodes.jsonl`` (resumable, like LIBERO), the summary to
``results.json``.
"""

from __future__ import annotations

import json
import logging
import random
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pointact.envs.rlbench.importer import HYBRIDVLA_TASKS
from pointact.envs.rlbench.reader import Observation, action_to_pose, observation_to_raw

logger = logging.getLogger(__name__)

__all__ = ["RLBenchEvalConfig", "evaluate_rlbench", "require_rlbench", "rlbench_observation_to_raw"]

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


def rlbench_observation_to_raw(obs: Any, cameras: Sequence[str], instruction: str) -> dict[str, Any]:
    """A live ``rlbench`` observation (depth in metres) -> the raw observation dict (OpenCV cameras)."""
    fields = {k: getattr(obs, k) for k in dir(obs) if not k.startswith("_")}
    return observation_to_raw(Observation(**fields), tuple(cameras), instruction)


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


def _run_episode(task: Any, fn: Callable[[dict[str, Any]], np.ndarray], cfg: RLBenchEvalConfig,
                 seed: int) -> dict[str, Any]:
    np.random.seed(seed)
    random.seed(seed)
    start = time.perf_counter()
    descriptions, obs = task.reset()
    instruction = descriptions[0] if descriptions else ""
    success, steps, error = False, 0, ""
    for k in range(cfg.max_keyframes):
        chunk = np.asarray(fn(rlbench_observation_to_raw(obs, cfg.cameras, instruction)), np.float32)
        if chunk.ndim != 2 or chunk.shape[1] != 7:
            raise ValueError(f"the policy returned actions of shape {chunk.shape}; RLBench keyframes need (1, 7)")
        try:
            obs, reward, terminate = task.step(action_to_pose(chunk[0]))
        except Exception as err:  # planner / IK failures (several RLBench types) end the episode
            error = f"{type(err).__name__}: {err}"
            break
        steps = k + 1
        if reward >= 1.0:
            success = True
            break
        if terminate:
            break
    return {"success": success, "steps": steps, "seed": seed, "instruction": instruction, "error": error,
            "wall_s": round(time.perf_counter() - start, 3)}


def evaluate_rlbench(checkpoint: str | Path, tasks: Sequence[str] | None = None, episodes_per_task: int = 100, *,
                     out_dir: str | Path = "runs/eval_rlbench", device: str = "cpu", seed: int = 0,
                     episodes: int | None = None, progress: bool = True, **overrides: Any) -> dict[str, Any]:
    """Evaluate a keyframe checkpoint on RLBench (see the module docstring); returns the summary.

    ``episodes`` is an alias of ``episodes_per_task`` (the name ``pointact eval`` uses);
    ``overrides``: other :class:`RLBenchEvalConfig` fields.
    """
    api = require_rlbench()
    from tqdm import tqdm

    from pointact.eval.libero import _load_done, checkpoint_chunk_fn
    from pointact.eval.stats import SuccessStats

    overrides.pop("n_action_steps", None)
    overrides.pop("max_steps", None)
    cfg = RLBenchEvalConfig(tasks=tuple(tasks) if tasks else HYBRIDVLA_TASKS,
                            episodes_per_task=episodes if episodes is not None else episodes_per_task,
                            seed=seed, out_dir=str(out_dir), **overrides)
    fn = checkpoint_chunk_fn(checkpoint, device, cfg.cameras, cfg.image_size)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    jsonl = out / EPISODES_FILE
    records = _load_done(jsonl)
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
            task = env.get_task(api["task_file_to_task_class"](name))
            for k in tqdm(todo, desc=f"rlbench {name}", unit="ep", disable=not progress):
                rec = {"task": name, "episode": k, "checkpoint": str(checkpoint),
                       **_run_episode(task, fn, cfg, cfg.seed + k)}
                with jsonl.open("a") as f:
                    f.write(json.dumps(rec) + "\n")
                records.append(rec)
    finally:
        env.shutdown()
    wanted = {(t, k) for t in cfg.tasks for k in range(cfg.episodes_per_task)}
    kept = [r for r in records if (r["task"], r["episode"]) in wanted]
    per_task = {t: SuccessStats.from_outcomes([r["success"] for r in kept if r["task"] == t]).to_dict()
                for t in cfg.tasks}
    results = {"tasks": per_task, "overall": SuccessStats.from_outcomes([r["success"] for r in kept]).to_dict(),
               "mean_success": float(np.mean([v["rate"] for v in per_task.values()])),
               "checkpoint": str(checkpoint),
               "protocol": {"episodes_per_task": cfg.episodes_per_task, "seed": cfg.seed,
                            "max_keyframes": cfg.max_keyframes, "cameras": list(cfg.cameras)}}
    (out / "results.json").write_text(json.dumps(results, indent=2))
    return results
