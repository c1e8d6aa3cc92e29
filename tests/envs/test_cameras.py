"""Camera sources: the replay source plays a store through the RealSense interface."""

import sys

import numpy as np
import pytest

from pointact.data.store import EpisodeStore
from pointact.envs.cameras import (
    MultiSource,
    RealSenseConfig,
    RealSenseSource,
    ReplaySource,
    SourceExhausted,
    depth_raw_to_metres,
)
from pointact.geometry import CameraInputError, PointCloudConfig, look_at, make_point_cloud
from pointact.geometry.calibration import load_calibration, save_calibration
from tests.data.conftest import write_store


@pytest.fixture
def store(tmp_path):
    path = tmp_path / "s.zarr"
    write_store(path, lengths=(3, 2), depth_unit="mm")
    return path


def test_replay_source_plays_an_episode_like_the_store(store):
    s = EpisodeStore(store)
    with ReplaySource(store, episode=1, cameras=("front",)) as src:
        frames = list(src)
    assert len(frames) == 2 and src.cameras == ("front",)
    for t, obs in enumerate(frames):
        ref = s.get_frame(3 + t)
        np.testing.assert_array_equal(obs["depths"]["front"], ref["depths"]["front"])
        np.testing.assert_array_equal(obs["images"]["front"], ref["images"]["front"])
        np.testing.assert_array_equal(obs["T_world_cam"]["front"], ref["T_world_cam"]["front"])
        assert obs["timestamp_s"] == pytest.approx(t / s.metadata.fps) and set(obs["depths"]) == {"front"}
        coord, _ = make_point_cloud(obs, PointCloudConfig())  # the recipe takes it as it is
        assert len(coord) > 0
    with pytest.raises(SourceExhausted):
        src.read()
    looping = ReplaySource(store, episode=1, loop=True)
    assert [looping.read()["state"][0] for _ in range(3)] == [0, 1, 0]
    with pytest.raises(ValueError, match="not in the store"):
        ReplaySource(store, cameras=("side",))


def test_replay_with_a_calibration_and_multi_source(store, tmp_path):
    T = look_at(np.array([0.5, -0.5, 0.8]), np.zeros(3))
    path = tmp_path / "calib.json"
    save_calibration(path, {"front": T})
    calib = load_calibration(path)
    np.testing.assert_allclose(calib["front"]["T_world_cam"], T, atol=1e-7)
    a = ReplaySource(store, cameras=("front",), T_world_cam={"front": calib["front"]["T_world_cam"]})
    b = ReplaySource(store, cameras=("wrist",))
    obs = MultiSource([a, b]).read()
    assert set(obs["depths"]) == {"front", "wrist"} and obs["skew_s"] == 0.0
    np.testing.assert_allclose(obs["T_world_cam"]["front"], T, atol=1e-7)
    with pytest.raises(ValueError, match="unique"):
        MultiSource([a, ReplaySource(store, cameras=("front",))])
    bad = T.copy()
    bad[:3, :3] *= 2
    with pytest.raises(CameraInputError, match="not orthonormal"):
        save_calibration(tmp_path / "bad.json", {"front": bad})


def test_realsense_needs_calibration_and_the_sdk(tmp_path, monkeypatch):
    with pytest.raises(FileNotFoundError, match="--write-calibration"):
        RealSenseSource(RealSenseConfig(name="front", calibration_file=str(tmp_path / "none.json")))
    save_calibration(tmp_path / "c.json", {"wrist": np.eye(4)})
    with pytest.raises(ValueError, match="has no camera 'front'"):
        RealSenseSource(RealSenseConfig(name="front", calibration_file=str(tmp_path / "c.json")))
    save_calibration(tmp_path / "c.json", {"front": np.eye(4)})
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # not installed (as here)
    with pytest.raises(ImportError, match=r"pip install 'pointact\[realsense\]'"):
        RealSenseSource(RealSenseConfig(name="front", calibration_file=str(tmp_path / "c.json")))
    with pytest.raises(ValueError, match="width, height and fps"):
        RealSenseConfig(name="front", calibration_file="c.json", fps=0)


def test_device_depth_scale():
    raw = np.array([[0, 1000, 65535]], np.uint16)
    np.testing.assert_allclose(depth_raw_to_metres(raw, 0.001), [[0.0, 1.0, 65.535]], rtol=1e-6)
    with pytest.raises(ValueError, match="uint16"):
        depth_raw_to_metres(raw.astype(np.float32), 0.001)
