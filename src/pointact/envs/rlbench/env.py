"""A live RLBench task behind the environment protocol of :mod:`pointact.envs.base` (needs
RLBench / CoppeliaSim at run time, which :func:`require_rlbench` checks), and the launch of
RLBench's environment with the keyframe action mode."""

from __future__ import annotations

import random
from collections.abc import Sequence
from typing import Any

import numpy as np

from pointact.envs.base import EvalProtocol
from pointact.envs.rlbench.reader import Observation, action_to_pose, observation_to_raw

__all__ = ["RLBENCH_EVAL_SEED_BASE", "RLBENCH_PROTOCOL", "RLBenchTaskEnv", "launch_rlbench", "make_rlbench_env", "require_rlbench",
           "rlbench_observation_to_raw"]

#: First seed of the held-out evaluation split; training demonstrations recorded with integer seeds
#: stay below it (RLBench's own demos carry a random state, checked by
#: :func:`pointact.eval.rlbench.check_eval_split`).
RLBENCH_EVAL_SEED_BASE = 1_000_000
#: The HybridVLA / PerAct protocol: 100 episodes per task, episode ``k`` seeded with ``first_seed + k``
#: (from the held-out range), at most 25 keyframes (``max_steps``: one planner step per keyframe), one
#: simulator, no videos.
RLBENCH_PROTOCOL = EvalProtocol(episodes_per_task=100, max_steps=25, parallel_envs=1,
                                first_seed=RLBENCH_EVAL_SEED_BASE, n_action_steps=1, videos_per_task=0)



def rlbench_observation_to_raw(obs: Any, cameras: Sequence[str], instruction: str) -> dict[str, Any]:
    """A live ``rlbench`` observation (depth in metres) -> the raw observation dict (OpenCV cameras)."""
    fields = {k: getattr(obs, k) for k in dir(obs) if not k.startswith("_")}
    return observation_to_raw(Observation(**fields), tuple(cameras), instruction)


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


class RLBenchTaskEnv:
    """One RLBench task behind the :class:`pointact.envs.base.Env` protocol (keyframe actions).

    ``reset(seed)`` seeds numpy and ``random`` then resets the task (variation and layout follow
    from the seed); ``step(action)`` executes the keyframe ``[x, y, z, euler xyz, open]`` through
    the planner. A planning / IK failure ends the episode as a failure (``info["error"]``);
    ``success`` = reward >= 1. RLBench renders every observation, so ``render`` is ignored.
    """

    action_dim = 7

    def __init__(self, task: Any, cameras: Sequence[str], environment: Any = None) -> None:
        self._task = task
        self._environment = environment  # a launched RLBench this env owns (shut down by close), or None
        self.cameras = tuple(cameras)
        self.instruction = ""
        self._obs: Any = None
        self.error = ""

    def reset(self, seed: int | None = None, *, render: bool = True) -> tuple[dict[str, Any], dict[str, Any]]:
        seed = int(seed or 0)
        np.random.seed(seed)
        random.seed(seed)
        descriptions, self._obs = self._task.reset()
        self.instruction = descriptions[0] if descriptions else ""
        self.error = ""
        return self.observe(), {"seed": seed, "instruction": self.instruction}

    def step(self, action: np.ndarray, *, render: bool = True
             ) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        try:
            self._obs, reward, terminate = self._task.step(action_to_pose(np.asarray(action, np.float32)))
        except Exception as err:  # planner / IK failures (several RLBench types) end the episode
            self.error = f"{type(err).__name__}: {err}"
            return self.observe(), 0.0, True, False, {"success": False, "error": self.error}
        success = reward >= 1.0
        return self.observe(), float(reward), bool(success or terminate), False, {"success": bool(success)}

    def keypoint_executor(self):
        """A :class:`pointact.envs.rlbench.executor.RLBenchPlannerExecutor` (one planner step per keypose)."""
        from pointact.envs.rlbench.executor import RLBenchPlannerExecutor

        return RLBenchPlannerExecutor()

    def observe(self, render: bool = True) -> dict[str, Any]:
        return rlbench_observation_to_raw(self._obs, self.cameras, self.instruction)

    def render_rgb(self, cam: str | None = None) -> np.ndarray:
        return self.observe()["images"][cam or self.cameras[0]]

    def close(self) -> None:
        """Shut down the RLBench this env launched; a task of a shared launch is left to its owner."""
        if self._environment is not None:
            self._environment.shutdown()
            self._environment = None


def launch_rlbench(api: dict[str, Any], cameras: Sequence[str], image_size: int, headless: bool = True) -> Any:
    """A launched RLBench ``Environment`` (``api``: :func:`require_rlbench`) with the keyframe action mode
    (``EndEffectorPoseViaPlanning`` + a discrete gripper) rendering RGB-D of ``cameras`` at ``image_size``."""
    oc = api["ObservationConfig"]()
    oc.set_all(False)
    oc.gripper_pose = oc.gripper_open = oc.joint_velocities = True
    for cam in cameras:
        cam_cfg = getattr(oc, f"{cam}_camera")
        cam_cfg.rgb = cam_cfg.depth = True
        cam_cfg.depth_in_meters = True
        cam_cfg.image_size = (image_size, image_size)
    action_mode = api["MoveArmThenGripper"](arm_action_mode=api["EndEffectorPoseViaPlanning"](),
                                            gripper_action_mode=api["Discrete"]())
    env = api["Environment"](action_mode, obs_config=oc, headless=headless)
    env.launch()
    return env


def make_rlbench_env(task: str) -> RLBenchTaskEnv:
    """The registered factory: a task in its own launched RLBench (front camera, 256 px, headless),
    shut down when the env is closed."""
    api = require_rlbench()
    env = launch_rlbench(api, ("front",), 256)
    return RLBenchTaskEnv(env.get_task(api["task_file_to_task_class"](task)), ("front",), environment=env)
