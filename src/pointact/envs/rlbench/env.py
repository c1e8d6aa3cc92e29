"""A live RLBench task behind the environment protocol of :mod:`pointact.envs.base` (needs
RLBench / CoppeliaSim at run time, which ``pointact.eval.rlbench.require_rlbench`` checks)."""

from __future__ import annotations

import random
from collections.abc import Sequence
from typing import Any

import numpy as np

from pointact.envs.rlbench.reader import Observation, action_to_pose, observation_to_raw

__all__ = ["RLBenchTaskEnv", "rlbench_observation_to_raw"]


def rlbench_observation_to_raw(obs: Any, cameras: Sequence[str], instruction: str) -> dict[str, Any]:
    """A live ``rlbench`` observation (depth in metres) -> the raw observation dict (OpenCV cameras)."""
    fields = {k: getattr(obs, k) for k in dir(obs) if not k.startswith("_")}
    return observation_to_raw(Observation(**fields), tuple(cameras), instruction)


class RLBenchTaskEnv:
    """One RLBench task behind the :class:`pointact.envs.base.Env` protocol (keyframe actions).

    ``reset(seed)`` seeds numpy and ``random`` then resets the task (variation and layout follow
    from the seed); ``step(action)`` executes the keyframe ``[x, y, z, euler xyz, open]`` through
    the planner. A planning / IK failure ends the episode as a failure (``info["error"]``);
    ``success`` = reward >= 1. RLBench renders every observation, so ``render`` is ignored.
    """

    action_dim = 7

    def __init__(self, task: Any, cameras: Sequence[str]) -> None:
        self._task = task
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
        """A :class:`pointact.envs.executor.RLBenchPlannerExecutor` (one planner step per keypose)."""
        from pointact.envs.executor import RLBenchPlannerExecutor

        return RLBenchPlannerExecutor()

    def observe(self, render: bool = True) -> dict[str, Any]:
        return rlbench_observation_to_raw(self._obs, self.cameras, self.instruction)

    def render_rgb(self, cam: str | None = None) -> np.ndarray:
        return self.observe()["images"][cam or self.cameras[0]]

    def close(self) -> None:
        """The task belongs to the launched RLBench environment (shut down by the harness)."""
