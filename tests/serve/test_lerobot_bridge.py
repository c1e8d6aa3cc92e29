"""examples/lerobot_so100_bridge.py against a real ``pointact serve`` process: on LeRobot's own ``SOFollower``
(``lerobot==0.4.4`` in ``.venv-lerobot``, motor bus replaced at its serial port) and, here, on a recorded
episode behind the same robot interface (the depth conversion and the errors for missing keys)."""

from __future__ import annotations

import importlib.util
import json
import sys

import numpy as np
import pytest

from pointact.serve.process import ServerProcess, python_module_argv
from tests.conftest import REPO_ROOT, TESTS_DIR
from tests.side_envs import LEROBOT_ENV, run_in_side_env
from tests.train._store import write_tiny_store

#: LeRobot's SO follower motors, in its order (``lerobot.robots.so_follower``)
SO_JOINTS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper")
STEPS = 6


def _bridge():
    spec = importlib.util.spec_from_file_location("so100_bridge", f"{REPO_ROOT}/examples/lerobot_so100_bridge.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve annotations through sys.modules
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A recorded episode as LeRobot's SO follower and RealSense give it: joint positions in degrees, colour
    uint8 (H, W, 3), depth uint16 millimetres (H, W, 1); and a served tiny policy for 6 joints."""
    import torch

    from pointact.data.store import EpisodeStore
    from pointact.geometry import PointCloudConfig
    from pointact.policy import PointACTConfig, make_policy

    tmp = tmp_path_factory.mktemp("bridge")
    store = EpisodeStore(write_tiny_store(tmp / "rec.zarr", lengths=(STEPS + 2,), cams=("front",)))
    ep = store.episode(0, images=True)
    rng = np.random.default_rng(0)
    first = store.get_frame(0)
    frames = {"color": ep["images"]["front"], "instruction": np.array("reach goal 0"), "steps": np.array(STEPS),
              "depth_mm": np.rint(ep["depths"]["front"] * 1000).astype(np.uint16)[..., None],
              "joints": rng.uniform(-90, 90, (len(ep["images"]["front"]), 6)).astype(np.float32),
              "K_cam": first["K_cam"]["front"], "T_world_cam": first["T_world_cam"]["front"]}
    np.savez(tmp / "frames.npz", **frames)
    torch.manual_seed(0)
    pc = PointCloudConfig((-0.5, -0.5, -0.05), (0.5, 0.5, 0.3), voxel_size_m=0.05, max_points=64, cameras=("front",))
    ckpt = make_policy(PointACTConfig.tiny(state_dim=6, action_dim=6, point_cloud=pc)).save_pretrained(tmp / "ckpt")
    argv = python_module_argv("pointact.cli.main", "serve", str(ckpt), "--port", "0", "--threads", "1")
    with ServerProcess(argv, ready_timeout_s=120, cwd=REPO_ROOT) as srv:
        yield tmp, frames, srv


class RecordedRobot:
    """The recording behind LeRobot's robot interface (``action_features``, ``get_observation`` with
    ``<camera>_depth`` as current LeRobot gives it, ``send_action``)."""

    def __init__(self, frames: dict):
        self.frames, self.t, self.sent = frames, 0, []
        self.action_features = {f"{j}.pos": float for j in SO_JOINTS}
        self.cameras: dict = {}

    def get_observation(self) -> dict:
        t = min(self.t, len(self.frames["color"]) - 1)
        obs = {f"{j}.pos": float(v) for j, v in zip(SO_JOINTS, self.frames["joints"][t])}
        obs["front"], obs["front_depth"] = self.frames["color"][t], self.frames["depth_mm"][t]
        return obs

    def send_action(self, action: dict) -> dict:
        self.sent.append(action)
        self.t += 1
        return action


def _first_chunk_row(bridge, srv, frames, cfg) -> np.ndarray:
    policy = bridge.WebsocketClientPolicy("127.0.0.1", srv.port)
    return policy.infer(bridge.to_server_observation(RecordedRobot(frames).get_observation(), cfg))["actions"][0]


def test_the_bridge_on_lerobots_so_follower(recording):
    tmp, frames, srv = recording
    bridge = _bridge()
    run_in_side_env(LEROBOT_ENV, TESTS_DIR / "lerobot_side" / "so_follower_bridge.py", str(srv.port),
                    str(tmp / "frames.npz"), str(tmp / "out.json"), cwd=tmp,
                    extra_path=(REPO_ROOT / "packages/pointact-client/src", REPO_ROOT / "examples"))
    out = json.loads((tmp / "out.json").read_text())
    assert out["robot"] == "SOFollower" and tuple(out["joints"]) == SO_JOINTS  # LeRobot's names and order
    assert out["observation_features"] == [f"{j}.pos" for j in SO_JOINTS] + ["front"]
    assert "Goal_Position" not in out["configured"] and "Operating_Mode" in out["configured"]  # LeRobot's configure()
    assert len(out["sent"]) == STEPS and out["goals"] == [{k.removesuffix(".pos"): v for k, v in a.items()}
                                                          for a in out["sent"]]
    cameras = {"front": bridge.CameraParams(frames["K_cam"], frames["T_world_cam"], depth=True)}
    cfg = bridge.BridgeConfig(cameras, "reach goal 0", joints=SO_JOINTS)
    np.testing.assert_allclose([out["sent"][0][f"{j}.pos"] for j in SO_JOINTS], _first_chunk_row(bridge, srv, frames, cfg),
                               rtol=0, atol=1e-5)
    assert out["stats"]["requests"] >= 2 and out["stats"]["discarded_mismatched"] == 0
    errors = out["errors"]
    assert "lacks ['front']" in errors["no_camera"] and "lacks ['wrist_roll.pos']" in errors["no_joint"]
    assert "lacks ['front_depth']" in errors["no_depth"]
    assert "float64" in errors["metres_depth"] and "uint16 millimetres" in errors["metres_depth"]
    assert "joints ['claw'] are not the robot's" in errors["wrong_joint"]


def test_recorded_episode_through_the_bridge_converts_depth_once(recording):
    _, frames, srv = recording
    bridge = _bridge()
    robot = RecordedRobot(frames)
    cameras = {"front": bridge.CameraParams(frames["K_cam"], frames["T_world_cam"], depth=True)}
    cfg = bridge.BridgeConfig(cameras, "reach goal 0", joints=bridge.robot_joints(robot), control_hz=20.0,
                              async_config=bridge.AsyncConfig(request_at=1))
    obs = bridge.to_server_observation(robot.get_observation(), cfg)
    assert obs["depths"]["front"].shape == frames["color"].shape[1:3] and obs["depths"]["front"].dtype == np.float32
    np.testing.assert_allclose(obs["depths"]["front"], frames["depth_mm"][0, ..., 0] / 1000.0, rtol=1e-6)
    np.testing.assert_array_equal(obs["state"], frames["joints"][0])
    result = bridge.run(robot, bridge.WebsocketClientPolicy("127.0.0.1", srv.port), cfg, max_steps=STEPS)
    assert len(robot.sent) == STEPS and all(set(a) == {f"{j}.pos" for j in SO_JOINTS} for a in robot.sent)
    np.testing.assert_allclose([robot.sent[0][f"{j}.pos"] for j in SO_JOINTS], _first_chunk_row(bridge, srv, frames, cfg),
                               rtol=0, atol=1e-6)
    assert result["stats"]["requests"] >= 2 and result["stats"]["discarded_mismatched"] == 0
    with pytest.raises(ValueError, match="for 6 joints"):
        bridge.to_robot_action(np.zeros(4), cfg)
    bad = dict(robot.get_observation(), front_depth=frames["depth_mm"][0, :-1])
    with pytest.raises(ValueError, match="aligned to the colour stream"):
        bridge.to_server_observation(bad, cfg)
