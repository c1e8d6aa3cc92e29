"""Run with the python of ``.venv-lerobot``: ``examples/lerobot_so100_bridge.py`` on LeRobot's own SO follower.

Usage: ``so_follower_bridge.py PORT FRAMES.npz OUT.json``. Builds LeRobot's real
``SOFollowerRobotConfig`` and ``SOFollower`` (``lerobot.robots.so_follower``), replaces only what sits at
its serial port: ``robot.bus``, LeRobot's ``FeetechMotorsBus``, by :class:`ScriptedBus` (LeRobot's motor
table, present positions played from ``FRAMES.npz``, goal positions recorded). Its camera ``front`` is a
:class:`RecordedRealSense` (a subclass of LeRobot's ``Camera``: colour ``(H, W, 3)`` uint8 and
``read_depth()`` uint16 millimetres ``(H, W)``, as LeRobot 0.4's ``RealSenseCamera``), since no camera is
attached here. Then runs the bridge against ``pointact serve`` on ``PORT`` and writes ``OUT.json``: the
robot's joints, the actions the bridge sent, the bus's goal writes, the broker's stats and the errors of
malformed robot observations.
"""

import contextlib
import json
import sys
import tempfile
from pathlib import Path

import lerobot_so100_bridge as bridge
import numpy as np
from lerobot.cameras.camera import Camera
from lerobot.cameras.configs import CameraConfig
from lerobot.robots.so_follower import SOFollower, SOFollowerRobotConfig


class ScriptedBus:
    """In place of LeRobot's ``FeetechMotorsBus``: the calls ``SOFollower`` makes, with positions from a script."""

    def __init__(self, motors: dict, positions: np.ndarray):
        self.motors, self.positions, self.t = motors, positions, 0
        self.is_connected, self.is_calibrated, self.goals, self.writes = False, True, [], []

    def connect(self) -> None:
        self.is_connected = True

    def disconnect(self, disable_torque: bool = True) -> None:
        self.is_connected = False

    @contextlib.contextmanager
    def torque_disabled(self):
        yield

    def configure_motors(self) -> None:
        pass

    def write(self, register: str, motor: str, value) -> None:
        self.writes.append((register, motor))

    def sync_read(self, register: str) -> dict:
        assert register == "Present_Position", register
        row = self.positions[min(self.t, len(self.positions) - 1)]
        return {m: float(v) for m, v in zip(self.motors, row)}

    def sync_write(self, register: str, values: dict) -> None:
        assert register == "Goal_Position", register
        self.goals.append(dict(values))
        self.t += 1


class RecordedRealSense(Camera):
    """LeRobot's camera interface playing recorded RealSense frames (colour uint8, depth uint16 mm)."""

    def __init__(self, config: CameraConfig, bus: ScriptedBus, color: np.ndarray, depth_mm: np.ndarray):
        super().__init__(config)
        self.bus, self.color, self.depth_mm, self.connected = bus, color, depth_mm, False

    @property
    def is_connected(self) -> bool:
        return self.connected

    @staticmethod
    def find_cameras() -> list:
        return []

    def connect(self, warmup: bool = True) -> None:
        self.connected = True

    def _t(self) -> int:
        return min(self.bus.t, len(self.color) - 1)

    def read(self, color_mode=None) -> np.ndarray:
        return self.color[self._t()]

    def async_read(self, timeout_ms: float = 200) -> np.ndarray:
        return self.read()

    def read_latest(self, max_age_ms: int = 500) -> np.ndarray:
        return self.read()

    def read_depth(self, timeout_ms: int = 200) -> np.ndarray:
        return self.depth_mm[self._t()]

    def disconnect(self) -> None:
        self.connected = False


def main():
    port, frames_path, out_path = int(sys.argv[1]), sys.argv[2], sys.argv[3]
    with np.load(frames_path) as f:
        frames = {k: f[k] for k in f.files}
    config = SOFollowerRobotConfig(port="/dev/ttyACM-none", id="bridge-test", use_degrees=True,
                                   calibration_dir=Path(tempfile.mkdtemp()))
    robot = SOFollower(config)
    assert type(robot.bus).__name__ == "FeetechMotorsBus" and robot.bus.port == config.port  # LeRobot's own
    robot.bus = ScriptedBus(robot.bus.motors, frames["joints"])
    cam_config = CameraConfig(fps=30, width=int(frames["color"].shape[2]), height=int(frames["color"].shape[1]))
    # the camera LeRobot would build from config.cameras (a RealSenseCamera) needs the device: recorded frames
    config.cameras["front"] = cam_config
    robot.cameras = {"front": RecordedRealSense(cam_config, robot.bus, frames["color"], frames["depth_mm"])}
    robot.connect(calibrate=False)
    joints = bridge.robot_joints(robot)
    cameras = {"front": bridge.CameraParams(frames["K_cam"], frames["T_world_cam"], depth=True)}
    cfg = bridge.BridgeConfig(cameras, str(frames["instruction"]), joints=joints, control_hz=20.0,
                              async_config=bridge.AsyncConfig(request_at=1))
    first_obs = bridge.read_observation(robot, cfg)
    policy = bridge.WebsocketClientPolicy("127.0.0.1", port, wait_timeout_s=120)
    result = bridge.run(robot, policy, cfg, max_steps=int(frames["steps"]))
    errors = {}
    for name, broken in (("no_camera", {k: v for k, v in first_obs.items() if k != "front"}),
                         ("no_joint", {k: v for k, v in first_obs.items() if k != "wrist_roll.pos"}),
                         ("no_depth", {k: v for k, v in first_obs.items() if k != "front_depth"}),
                         ("metres_depth", {**first_obs, "front_depth": first_obs["front_depth"] / 1000.0})):
        try:
            bridge.to_server_observation(broken, cfg)
        except (KeyError, ValueError) as err:
            errors[name] = str(err)
    try:
        bridge.run(robot, policy, bridge.BridgeConfig(cameras, "x", joints=(*joints[:-1], "claw")), max_steps=1)
    except KeyError as err:
        errors["wrong_joint"] = str(err)
    robot.disconnect()
    Path(out_path).write_text(json.dumps({
        "joints": joints, "observation_features": list(robot.observation_features), "sent": result["sent"],
        "goals": robot.bus.goals, "stats": result["stats"], "errors": errors,
        "configured": sorted({r for r, _ in robot.bus.writes}), "robot": type(robot).__name__,
    }))


if __name__ == "__main__":
    main()
