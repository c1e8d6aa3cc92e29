"""An environment added from outside pointact (docs/extending.md): a point hand reaching a goal,
seen by one depth camera. Importing this module registers it as ``toy-reach`` (``pointact eval
--env toy_reach.env:toy-reach`` with ``examples/`` on ``PYTHONPATH``).

:func:`scripted_action` is the task's scripted solution; ``toy_reach.convert`` records it in this
robot's own format and converts the recordings into an episode store.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pointact.envs.base import register_env

CAMERA = "front"
IMAGE_SIZE = 32
#: metres the hand moves per unit action and step
STEP_M = 0.02
SUCCESS_RADIUS_M = 0.03
INSTRUCTIONS = {"near": "touch the dot next to the hand", "far": "reach the dot across the table"}


class ToyReachEnv:
    """State: hand xyz (m). Action: xyz in [-1, 1] -> ``STEP_M`` metres. Success: within 3 cm of the goal."""

    action_dim = 3

    def __init__(self, task: str = "near", limit: int = 50) -> None:
        if task not in INSTRUCTIONS:
            raise ValueError(f"toy-reach tasks are {sorted(INSTRUCTIONS)}, got {task!r}")
        self.task, self.limit, self.instruction = task, limit, INSTRUCTIONS[task]
        self.hand = self.goal = np.zeros(3)
        self.steps = 0
        self.renders = 0
        f = 0.5 * IMAGE_SIZE / np.tan(np.deg2rad(30.0))
        self.K = np.array([[f, 0, (IMAGE_SIZE - 1) / 2], [0, f, (IMAGE_SIZE - 1) / 2], [0, 0, 1]], np.float32)
        # 1 m above the table, looking down (OpenCV: z forward = world -z)
        self.T = np.array([[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 1], [0, 0, 0, 1]], np.float32)

    def reset(self, seed: int | None = None, *, render: bool = True):
        rng = np.random.default_rng(seed)
        self.hand = rng.uniform(-0.1, 0.1, 3) * [1, 1, 0] + [0, 0, 0.05]
        offset = 0.02 if self.task == "near" else 0.2
        self.goal = self.hand + offset * np.array([1.0, 0.0, 0.0])
        self.steps = 0
        return self.observe(render), {"seed": seed, "task": self.task, "instruction": self.instruction}

    def step(self, action, *, render: bool = True):
        a = np.clip(np.asarray(action, np.float64).reshape(3), -1, 1)
        self.hand = self.hand + STEP_M * a
        self.steps += 1
        success = bool(np.linalg.norm(self.hand - self.goal) < SUCCESS_RADIUS_M)
        return self.observe(render), 0.0, success, self.steps >= self.limit, {"success": success}

    def observe(self, render: bool = True) -> dict[str, Any]:
        obs: dict[str, Any] = {"state": self.hand.astype(np.float32), "instruction": self.instruction}
        if render:
            self.renders += 1
            depth = np.full((IMAGE_SIZE, IMAGE_SIZE), 1.0, np.float32)  # the table plane
            u, v = (self.K @ (self.goal * [1, -1, -1] + [0, 0, 1]))[:2] / (1 - self.goal[2])
            rows, cols = np.ogrid[:IMAGE_SIZE, :IMAGE_SIZE]
            dot = (rows - v) ** 2 + (cols - u) ** 2 < 4
            depth[dot] = 1.0 - self.goal[2]
            rgb = np.zeros((IMAGE_SIZE, IMAGE_SIZE, 3), np.uint8)
            rgb[dot] = (255, 0, 0)
            obs.update(images={CAMERA: rgb}, depths={CAMERA: depth}, K_cam={CAMERA: self.K.copy()},
                       T_world_cam={CAMERA: self.T.copy()})
        return obs

    def render_rgb(self, cam: str | None = None) -> np.ndarray:
        return self.observe(True)["images"][CAMERA]

    def close(self) -> None:
        pass


def scripted_action(env: ToyReachEnv) -> np.ndarray:
    """The expert: full speed towards the goal, ``(3,)`` in [-1, 1] (it solves both tasks)."""
    return np.clip((env.goal - env.hand) / STEP_M, -1.0, 1.0).astype(np.float32)


register_env("toy-reach", ToyReachEnv, tasks=("near", "far"))

