"""Drive a LeRobot SO-100 / SO-101 follower arm with a policy served by ``pointact serve``.

Runs inside a LeRobot environment (``lerobot.robots.so_follower``: LeRobot 0.4.4 and later), which
needs only ``pip install ./packages/pointact-client`` beside it (numpy, msgpack, websockets; no second
torch). Each control step it reads the robot (``robot.get_observation()``: ``"<joint>.pos"`` per motor,
an RGB image per camera), adds each RGB-D camera's depth, turns them into the server's raw
observation (RGB, depth in metres, the calibrated ``K_cam`` / ``T_world_cam`` the point cloud needs,
joint state) and sends the joint targets of the current chunk (``robot.send_action``), with the next
chunk requested while this one executes (``AsyncChunkBroker``)::

    pointact serve outputs/so100/checkpoints/last --host 0.0.0.0 --port 8000     # GPU machine
    python examples/lerobot_so100_bridge.py --host gpu-box --port 8000 --port-robot /dev/ttyACM0 \\
        --camera-params cameras.json --instruction "put the cube in the bowl"

Joints are the robot's own, in its order and units (``robot.action_features``: LeRobot's motor names,
``shoulder_pan`` ... ``gripper``; range-normalised -100..100 with gripper 0..100, or degrees with
``--use-degrees``): the policy must have been trained on the same. Depth is LeRobot's RealSense depth,
uint16 millimetres, ``(H, W)`` or ``(H, W, 1)``: ``<camera>_depth`` in the observation (current
LeRobot) or ``robot.cameras[camera].read_depth()`` (LeRobot 0.4), converted to metres here, once.

``cameras.json``: ``{"front": {"K_cam": [[fx,0,cx],[0,fy,cy],[0,0,1]], "T_world_cam": 4x4, "realsense":
"<serial>", "width": 640, "height": 480, "fps": 30}}`` for an RGB-D RealSense, or ``"index_or_path": 0``
for an RGB-only OpenCV camera (a VLM view). ``tests/serve/test_lerobot_bridge.py`` runs this bridge
on LeRobot's own ``SOFollower`` (motor bus replaced) against a real server.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from pointact_client import AsyncChunkBroker, AsyncConfig, WebsocketClientPolicy

log = logging.getLogger("so100_bridge")

#: LeRobot's SO-100 / SO-101 motor names, in its order (``lerobot.robots.so_follower.SOFollower``).
SO100_JOINTS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper")
MM_PER_M = 1000.0


class Robot(Protocol):
    """What the bridge uses of a LeRobot robot (``lerobot.robots.Robot``)."""

    action_features: dict[str, Any]
    cameras: dict[str, Any]

    def get_observation(self) -> dict[str, Any]: ...

    def send_action(self, action: dict[str, Any]) -> dict[str, Any]: ...


@dataclass(frozen=True)
class CameraParams:
    """One calibrated camera: ``K_cam (3, 3)`` OpenCV intrinsics, ``T_world_cam (4, 4)`` camera -> robot base
    (metres), and whether it gives depth (an RGB-D camera, LeRobot's ``use_depth``; else RGB only, a VLM view)."""

    K_cam: np.ndarray
    T_world_cam: np.ndarray
    depth: bool = False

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


def robot_joints(robot: Robot) -> tuple[str, ...]:
    """The robot's joints in its own order: ``robot.action_features`` keys ``"<joint>.pos"``."""
    joints = tuple(k.removesuffix(".pos") for k in robot.action_features if k.endswith(".pos"))
    if not joints:
        raise ValueError(f"the robot's action_features {sorted(robot.action_features)} name no '<joint>.pos'")
    return joints


def depth_key(camera: str) -> str:
    """The observation key of a camera's depth in LeRobot (``<camera>_depth``)."""
    return f"{camera}_depth"


def read_observation(robot: Robot, cfg: BridgeConfig) -> dict[str, Any]:
    """``robot.get_observation()`` with each RGB-D camera's depth under ``<camera>_depth``: as the robot
    gives it (current LeRobot) or read from the camera (``read_depth()``, LeRobot 0.4)."""
    obs = dict(robot.get_observation())
    for cam, p in cfg.cameras.items():
        if p.depth and depth_key(cam) not in obs:
            device = getattr(robot, "cameras", {}).get(cam)
            if device is None or not hasattr(device, "read_depth"):
                raise KeyError(f"camera {cam!r} is configured with depth, but the robot's observation has no "
                               f"{depth_key(cam)!r} and the robot has no depth camera {cam!r} (it has "
                               f"{sorted(getattr(robot, 'cameras', {}))}); enable depth on it (use_depth=True)")
            obs[depth_key(cam)] = device.read_depth()
    return obs


def depth_mm_to_m(depth_mm: np.ndarray, camera: str, hw: tuple[int, int]) -> np.ndarray:
    """LeRobot's RealSense depth, uint16 millimetres ``(H, W)`` or ``(H, W, 1)`` (0 = no reading), -> float32
    metres ``(H, W)``; anything else is an error naming what came."""
    depth = np.asarray(depth_mm)
    if depth.ndim == 3 and depth.shape[-1] == 1:
        depth = depth[..., 0]
    if not np.issubdtype(depth.dtype, np.integer):
        raise ValueError(f"depth {depth_key(camera)!r} is {depth.dtype}; LeRobot's RealSense camera gives uint16 "
                         "millimetres, and the bridge converts them to metres itself")
    if depth.shape != hw:
        raise ValueError(f"depth {depth_key(camera)!r} has shape {np.asarray(depth_mm).shape}, the image "
                         f"{camera!r} {hw}: depth must be aligned to the colour stream")
    return depth.astype(np.float32) / np.float32(MM_PER_M)


def to_server_observation(robot_obs: dict[str, Any], cfg: BridgeConfig) -> dict[str, Any]:
    """LeRobot observation (``"<joint>.pos"`` floats, ``<camera>`` uint8 (H, W, 3), ``<camera>_depth`` uint16 mm)
    -> the server's raw observation (``pointact.serve.schema``; depth in metres)."""
    missing = [f"{j}.pos" for j in cfg.joints if f"{j}.pos" not in robot_obs]
    missing += [c for c in cfg.cameras if c not in robot_obs]
    missing += [depth_key(c) for c, p in cfg.cameras.items() if p.depth and depth_key(c) not in robot_obs]
    if missing:
        raise KeyError(f"robot observation lacks {missing}; it has {sorted(robot_obs)}. Joints must be the robot's "
                       "(robot.action_features) and cameras the keys of its config's cameras")
    obs: dict[str, Any] = {
        "images": {c: np.ascontiguousarray(robot_obs[c], dtype=np.uint8) for c in cfg.cameras},
        "state": np.array([robot_obs[f"{j}.pos"] for j in cfg.joints], dtype=np.float32),
        "instruction": cfg.instruction,
        "depths": {}, "K_cam": {}, "T_world_cam": {},
    }  # fmt: skip
    for cam, p in cfg.cameras.items():
        if p.depth:
            obs["depths"][cam] = depth_mm_to_m(robot_obs[depth_key(cam)], cam, obs["images"][cam].shape[:2])
        obs["K_cam"][cam], obs["T_world_cam"][cam] = p.K_cam, p.T_world_cam
    return obs


def to_robot_action(action: np.ndarray, cfg: BridgeConfig) -> dict[str, float]:
    """One chunk row ``(A,)`` (joint targets in the training data's joint order) -> ``{"<joint>.pos": value}``."""
    action = np.asarray(action, dtype=np.float32)
    if action.shape != (len(cfg.joints),):
        raise ValueError(f"the policy returned {action.shape} actions for {len(cfg.joints)} joints {cfg.joints}")
    return {f"{j}.pos": float(v) for j, v in zip(cfg.joints, action)}


def check_joints(robot: Robot, cfg: BridgeConfig) -> None:
    """The configured joints must be the robot's (names; their order is the training data's)."""
    have = set(robot_joints(robot))
    unknown = [j for j in cfg.joints if j not in have]
    if unknown:
        raise KeyError(f"joints {unknown} are not the robot's; it has {robot_joints(robot)} (robot.action_features)")


def run(robot: Robot, policy: WebsocketClientPolicy, cfg: BridgeConfig, max_steps: int) -> dict[str, Any]:
    """Closed loop for ``max_steps`` control steps; returns the broker's counters and the sent targets."""
    check_joints(robot, cfg)
    period = 1.0 / cfg.control_hz
    sent = []
    with AsyncChunkBroker(policy, cfg.async_config) as broker:
        broker.reset()
        for _ in range(max_steps):
            start = time.perf_counter()
            out = broker.infer(to_server_observation(read_observation(robot, cfg), cfg))
            sent.append(robot.send_action(to_robot_action(out["actions"], cfg)))
            time.sleep(max(period - (time.perf_counter() - start), 0.0))
        stats = dict(broker.stats)
    return {"stats": stats, "sent": sent}


def camera_configs(spec: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """LeRobot camera configs from the camera file: ``RealSenseCameraConfig(use_depth=True)`` for a
    ``"realsense"`` entry, ``OpenCVCameraConfig`` for an ``"index_or_path"`` one."""
    from lerobot.cameras.opencv import OpenCVCameraConfig  # LeRobot's environment only
    from lerobot.cameras.realsense import RealSenseCameraConfig

    out = {}
    for name, c in spec.items():
        size = {k: c[k] for k in ("width", "height", "fps") if k in c}
        if "realsense" in c:
            out[name] = RealSenseCameraConfig(serial_number_or_name=str(c["realsense"]), use_depth=True, **size)
        elif "index_or_path" in c:
            out[name] = OpenCVCameraConfig(index_or_path=c["index_or_path"], **size)
        else:
            raise ValueError(f"camera {name!r} in the camera file needs \"realsense\": serial or \"index_or_path\"")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8000)
    parser.add_argument("--api-key", default=None)
    parser.add_argument("--port-robot", required=True, help="serial port of the follower arm, e.g. /dev/ttyACM0")
    parser.add_argument("--robot-id", default=None, help="LeRobot's robot id (its calibration file's name)")
    parser.add_argument("--use-degrees", action="store_true", help="joints in degrees (as the training data)")
    parser.add_argument("--camera-params", required=True, help="JSON file of calibrated cameras (see the docstring)")
    parser.add_argument("--instruction", required=True)
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--control-hz", type=float, default=30.0)
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    from lerobot.robots.so_follower import SOFollower, SOFollowerRobotConfig  # LeRobot's environment only

    with open(args.camera_params) as f:
        spec = json.load(f)
    cameras = {name: CameraParams(c["K_cam"], c["T_world_cam"], depth="realsense" in c) for name, c in spec.items()}
    robot = SOFollower(SOFollowerRobotConfig(port=args.port_robot, id=args.robot_id, use_degrees=args.use_degrees,
                                             cameras=camera_configs(spec)))
    robot.connect()
    try:
        cfg = BridgeConfig(cameras, args.instruction, joints=robot_joints(robot), control_hz=args.control_hz)
        policy = WebsocketClientPolicy(args.host, args.port, api_key=args.api_key)
        result = run(robot, policy, cfg, args.steps)
        log.info("done: %s", result["stats"])
    finally:
        robot.disconnect()


if __name__ == "__main__":
    main()
