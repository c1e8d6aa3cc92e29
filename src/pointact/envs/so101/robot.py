"""The simulated SO-101 behind LeRobot's robot interface, as a real SO-100 / SO-101 follower presents itself.

:class:`SimulatedSOFollower` is what ``examples/lerobot_so100_bridge.py`` drives on the real arm
(``lerobot.robots.so_follower.SOFollower`` with a RealSense camera), with the simulator underneath:

- ``action_features``: ``{"<joint>.pos": float}`` for LeRobot's six motors, in its order;
- ``get_observation()``: ``"<joint>.pos"`` floats (degrees; gripper 0..100), the camera's RGB
  ``uint8 (H, W, 3)`` under its name and its depth under ``<camera>_depth`` as LeRobot's RealSense
  camera gives it, ``uint16`` millimetres ``(H, W, 1)``;
- ``send_action({"<joint>.pos": target})``: one control step of the simulator with those targets;
  returns the action sent, as LeRobot does.

So the bridge's conversions (LeRobot keys -> the server's observation, depth mm -> m, chunk rows ->
``"<joint>.pos"``) run unchanged against the simulator, and an episode's outcome through
``pointact serve`` can be compared with ``pointact eval --env so101`` on the same seed.
:meth:`SimulatedSOFollower.camera_params` gives the calibration the bridge is configured with
(``K_cam``, ``T_world_cam``: the MuJoCo model's).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pointact.envs.so101.env import MM_PER_M, SO_FOLLOWER_JOINTS, SO101Env


class SimulatedSOFollower:
    """An :class:`SO101Env` as a LeRobot SO follower (see the module docstring). ``reset(seed)`` starts an
    episode; ``success`` / ``done`` report the last step's outcome."""

    name = "so101_follower_sim"

    def __init__(self, env: SO101Env) -> None:
        self.env = env
        self.action_features = {f"{j}.pos": float for j in SO_FOLLOWER_JOINTS}
        self.cameras: dict[str, Any] = {}  # depth comes in the observation (``<camera>_depth``), as current LeRobot
        self._obs: dict[str, Any] | None = None
        self.success = False
        self.done = False
        self.steps = 0

    @property
    def observation_features(self) -> dict[str, Any]:
        size = self.env.cfg.image_size
        feats: dict[str, Any] = {f"{j}.pos": float for j in SO_FOLLOWER_JOINTS}
        for cam in self.env.cfg.cameras:
            feats[cam] = (size, size, 3)
        return feats

    def camera_params(self) -> dict[str, dict[str, Any]]:
        """``{camera: {"K_cam": (3, 3), "T_world_cam": (4, 4), "depth": True}}``: the bridge's camera file."""
        return {c: {"K_cam": self.env.camera_intrinsics(c), "T_world_cam": self.env.camera_extrinsics(c),
                    "depth": self.env.cfg.render_depth} for c in self.env.cfg.cameras}

    def reset(self, seed: int) -> None:
        self._obs, _ = self.env.reset(seed=seed)
        self.success = self.done = False
        self.steps = 0

    def get_observation(self) -> dict[str, Any]:
        if self._obs is None:
            raise RuntimeError("SimulatedSOFollower: call reset(seed) before get_observation()")
        obs: dict[str, Any] = {f"{j}.pos": float(v) for j, v in zip(SO_FOLLOWER_JOINTS, self._obs["state"])}
        for cam in self.env.cfg.cameras:
            obs[cam] = self._obs["images"][cam]
            if cam in self._obs.get("depths", {}):
                mm = np.rint(self._obs["depths"][cam] * np.float32(MM_PER_M)).astype(np.uint16)
                obs[f"{cam}_depth"] = mm[..., None]
        return obs

    def send_action(self, action: dict[str, Any]) -> dict[str, Any]:
        missing = [k for k in self.action_features if k not in action]
        if missing:
            raise KeyError(f"action lacks {missing}; an SO follower takes {list(self.action_features)}")
        if self.done:
            return action  # the episode has ended (success or the block left the workspace): the arm holds
        target = np.array([action[f"{j}.pos"] for j in SO_FOLLOWER_JOINTS], dtype=np.float32)
        self._obs, _, terminated, truncated, info = self.env.step(target)
        self.steps += 1
        self.success = self.success or bool(info["success"])
        self.done = bool(terminated or truncated)
        return action
