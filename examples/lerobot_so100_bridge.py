"""Drive a LeRobot SO-100 / SO-101 follower arm with a policy served by ``pointact serve``.

Runs inside a LeRobot environment, which needs only ``pip install ./packages/pointact-client``
beside it (numpy, msgpack, websockets; no second torch). Each control step it reads the robot's
cameras and joints (``robot.get_observation()``), turns them into the server's raw observation
(RGB, depth in metres, the calibrated ``K_cam`` / ``T_world_cam`` the point cloud needs, joint
state), and sends the joint targets of the current chunk (``robot.send_action``), with the next
chunk requested while this one executes (``AsyncChunkBroker``)::

    pointact serve outputs/so100/checkpoints/last --host 0.0.0.0 --port 8000     # GPU machine
    python examples/lerobot_so100_bridge.py --host gpu-box --port 8000 --port-robot /dev/ttyACM0 \\
        --camera-params cameras.json --instruction "put the cube in the bowl"

``cameras.json``: ``{"front": {"K_cam": [[fx,0,cx],[0,fy,cy],[0,0,1]], "T_world_cam": 4x4,
"index_or_path": 0, "depth_key": "front_depth"}}`` (an RGB-D camera whose depth LeRobot exposes
as ``<depth_key>`` in metres). Not run here (no arm): ``tests/serve/test_lerobot_bridge.py``
replays a recorded episode through the same :class:`Robot` interface against a real server.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from pointact_client import AsyncChunkBroker, AsyncConfig, WebsocketClientPolicy

log = logging.getLogger("so100_bridge")

SO100_JOINTS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper")


class Robot(Protocol):
    """What the bridge uses of a LeRobot robot (``lerobot.robots.Robot``)."""

    def get_observation(self) -> dict[str, Any]: ...

    def send_action(self, action: dict[str, Any]) -> dict[str, Any]: ...


@dataclass(frozen=True)
class CameraParams:
    """One calibrated camera: ``K_cam (3, 3)`` OpenCV intrinsics, ``T_world_cam (4, 4)`` camera -> robot base
    (metres), and the observation key of its depth image in metres (``None``: RGB only, VLM view)."""

    K_cam: np.ndarray
    T_world_cam: np.ndarray
    depth_key: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "K_cam", np.asarray(self.K_cam, dtype=np.float32).reshape(3, 3))
        object.__setattr__(self, "T_world_cam", np.asarray(self.T_world_cam, dtype=np.float32).reshape(4, 4))


@dataclass(frozen=True)
class BridgeConfig:
    """The robot side of a deployment: joint order of state and action (the training data's), cameras,
    instruction and control rate."""

    cameras: dict[str, CameraParams]
    instruction: str
    joints: tuple[str, ...] = SO100_JOINTS
    control_hz: float = 30.0
    async_config: AsyncConfig = field(default_factory=lambda: AsyncConfig(request_at=4, overlap="blend"))

    def __post_init__(self) -> None:
        if not self.cameras:
            raise ValueError("BridgeConfig.cameras is empty; give the calibrated cameras the policy was trained with")
        if not self.control_hz > 0:
            raise ValueError(f"control_hz must be > 0, got {self.control_hz}")


def to_server_observation(robot_obs: dict[str, Any], cfg: BridgeConfig) -> dict[str, Any]:
    """LeRobot observation (``"<joint>.pos"`` floats, ``<camera>`` uint8 (H, W, 3), depth (H, W) metres)
    -> the server's raw observation (``pointact.serve.schema``)."""
    missing = [f"{j}.pos" for j in cfg.joints if f"{j}.pos" not in robot_obs]
    missing += [c for c in cfg.cameras if c not in robot_obs]
    if missing:
        raise KeyError(f"robot observation lacks {missing}; it has {sorted(robot_obs)}")
    obs: dict[str, Any] = {
        "images": {c: np.ascontiguousarray(robot_obs[c], dtype=np.uint8) for c in cfg.cameras},
        "state": np.array([robot_obs[f"{j}.pos"] for j in cfg.joints], dtype=np.float32),
        "instruction": cfg.instruction,
        "depths": {}, "K_cam": {}, "T_world_cam": {},
    }  # fmt: skip
    for cam, p in cfg.cameras.items():
        if p.depth_key is not None:
            obs["depths"][cam] = np.asarray(robot_obs[p.depth_key], dtype=np.float32)
        obs["K_cam"][cam], obs["T_world_cam"][cam] = p.K_cam, p.T_world_cam
    return obs


def to_robot_action(action: np.ndarray, cfg: BridgeConfig) -> dict[str, float]:
    """One chunk row ``(A,)`` (joint targets in the training data's joint order) -> ``{"<joint>.pos": value}``."""
    action = np.asarray(action, dtype=np.float32)
    if action.shape != (len(cfg.joints),):
        raise ValueError(f"the policy returned {action.shape} actions for {len(cfg.joints)} joints {cfg.joints}")
    return {f"{j}.pos": float(v) for j, v in zip(cfg.joints, action)}


def run(robot: Robot, policy: WebsocketClientPolicy, cfg: BridgeConfig, max_steps: int) -> dict[str, Any]:
    """Closed loop for ``max_steps`` control steps; returns the broker's counters and the sent targets."""
    period = 1.0 / cfg.control_hz
    sent = []
    with AsyncChunkBroker(policy, cfg.async_config) as broker:
        broker.reset()
        for _ in range(max_steps):
            start = time.perf_counter()
            out = broker.infer(to_server_observation(robot.get_observation(), cfg))
            sent.append(robot.send_action(to_robot_action(out["actions"], cfg)))
            time.sleep(max(period - (time.perf_counter() - start), 0.0))
        stats = dict(broker.stats)
    return {"stats": stats, "sent": sent}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8000)
    parser.add_argument("--api-key", default=None)
    parser.add_argument("--port-robot", required=True, help="serial port of the follower arm, e.g. /dev/ttyACM0")
    parser.add_argument("--camera-params", required=True, help="JSON file of calibrated cameras (see the docstring)")
    parser.add_argument("--instruction", required=True)
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--control-hz", type=float, default=30.0)
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    from lerobot.cameras.opencv import OpenCVCameraConfig  # LeRobot's environment only
    from lerobot.robots.so100_follower import SO100Follower, SO100FollowerConfig

    with open(args.camera_params) as f:
        spec = json.load(f)
    cameras = {name: CameraParams(c["K_cam"], c["T_world_cam"], c.get("depth_key")) for name, c in spec.items()}
    robot = SO100Follower(SO100FollowerConfig(port=args.port_robot, cameras={
        name: OpenCVCameraConfig(index_or_path=c.get("index_or_path", 0)) for name, c in spec.items()}))
    robot.connect()
    try:
        policy = WebsocketClientPolicy(args.host, args.port, api_key=args.api_key)
        result = run(robot, policy, BridgeConfig(cameras, args.instruction, control_hz=args.control_hz), args.steps)
        log.info("done: %s", result["stats"])
    finally:
        robot.disconnect()


if __name__ == "__main__":
    main()
