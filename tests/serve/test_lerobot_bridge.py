"""examples/lerobot_so100_bridge.py: a recorded episode replayed through the LeRobot robot interface,
driven by a real ``pointact serve`` process through pointact-client (asynchronous execution)."""

from __future__ import annotations

import importlib.util
import sys

import numpy as np
import pytest

from pointact.serve.process import ServerProcess, python_module_argv
from tests.conftest import REPO_ROOT
from tests.serve.tiny_policy import save_checkpoint
from tests.train._store import write_tiny_store

JOINTS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "gripper")  # the recorded 4-D state, named as joints


def _bridge():
    spec = importlib.util.spec_from_file_location("so100_bridge", f"{REPO_ROOT}/examples/lerobot_so100_bridge.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve annotations through sys.modules
    spec.loader.exec_module(module)
    return module


class ReplayRobot:
    """A recorded episode behind ``get_observation`` / ``send_action`` (LeRobot's key layout)."""

    def __init__(self, store, episode: int = 0):
        self.store, self.ep = store, store.episode(episode)
        self.t, self.sent = 0, []

    def get_observation(self) -> dict:
        frame = self.store.get_frame(self.ep["start"] + min(self.t, self.ep["length"] - 1))
        obs = {f"{j}.pos": float(v) for j, v in zip(JOINTS, frame["state"])}
        obs["front"], obs["front_depth"] = frame["images"]["front"], frame["depths"]["front"]
        self.frame = frame
        return obs

    def send_action(self, action: dict) -> dict:
        self.sent.append(action)
        self.t += 1
        return action


def test_recorded_episode_through_the_bridge_and_a_real_server(tmp_path):
    import torch

    from pointact.data.store import EpisodeStore
    from pointact.geometry import PointCloudConfig
    from pointact.policy import PointACTConfig, make_policy

    bridge = _bridge()
    store = EpisodeStore(write_tiny_store(tmp_path / "rec.zarr", lengths=(8,), cams=("front",)))
    torch.manual_seed(0)
    pc = PointCloudConfig((-0.5, -0.5, -0.05), (0.5, 0.5, 0.3), voxel_size_m=0.05, max_points=64, cameras=("front",))
    ckpt = save_checkpoint(make_policy(PointACTConfig.tiny(state_dim=4, action_dim=4, point_cloud=pc)), tmp_path / "ckpt")
    robot = ReplayRobot(store)
    first = store.get_frame(0)
    cameras = {"front": bridge.CameraParams(first["K_cam"]["front"], first["T_world_cam"]["front"], "front_depth")}
    cfg = bridge.BridgeConfig(cameras, "reach goal 0", joints=JOINTS, control_hz=20.0,
                              async_config=bridge.AsyncConfig(request_at=1))
    argv = python_module_argv("pointact.cli.main", "serve", str(ckpt), "--port", "0", "--threads", "1")
    with ServerProcess(argv, ready_timeout_s=120, cwd=REPO_ROOT) as srv:
        policy = bridge.WebsocketClientPolicy("127.0.0.1", srv.port)
        result = bridge.run(robot, policy, cfg, max_steps=8)
        expected = policy.infer(bridge.to_server_observation(ReplayRobot(store).get_observation(), cfg))["actions"][0]
    assert len(robot.sent) == 8 and all(set(a) == {f"{j}.pos" for j in JOINTS} for a in robot.sent)
    assert all(np.isfinite(list(a.values())).all() for a in robot.sent)
    np.testing.assert_allclose([robot.sent[0][f"{j}.pos"] for j in JOINTS], expected, rtol=0, atol=1e-6)
    assert result["stats"]["requests"] >= 2 and result["stats"]["discarded_mismatched"] == 0

    with pytest.raises(KeyError, match=r"wrist_roll\.pos"):
        bridge.to_server_observation(ReplayRobot(store).get_observation(), bridge.BridgeConfig(cameras, "x"))
    with pytest.raises(ValueError, match="for 4 joints"):
        bridge.to_robot_action(np.zeros(6), cfg)
