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


def _libusb_missing() -> bool:
    import ctypes.util

    return ctypes.util.find_library("usb-1.0") is None


@pytest.mark.skipif(_libusb_missing(), reason="pyrealsense2 loads libusb-1.0 (Debian: apt-get install libusb-1.0-0)")
def test_realsense_read_on_frames_made_by_pyrealsense2(tmp_path):
    """``RealSenseSource.read`` on a depth + colour frameset from pyrealsense2's own software device, syncer and
    align (the SDK from PyPI in ``.venv-lerobot``; ``tests/lerobot_side/realsense_frames.py``): uint16 depth
    times the device's depth units (a D405's 0.1 mm, a D435's 1 mm) in metres, 0 kept invalid, the colour
    frame unchanged, the frameset's timestamp in seconds."""
    from tests.conftest import REPO_ROOT, TESTS_DIR
    from tests.side_envs import LEROBOT_ENV, run_in_side_env

    run_in_side_env(LEROBOT_ENV, TESTS_DIR / "lerobot_side" / "realsense_frames.py", str(tmp_path / "out.npz"),
                    cwd=tmp_path, extra_path=(REPO_ROOT / "src",))
    with np.load(tmp_path / "out.npz") as out:
        raw, color = out["depth_raw"], out["color"]
        for units in (0.0001, 0.001):
            assert float(out[f"scale_{units}"]) == pytest.approx(units, rel=1e-6)  # float32 in the SDK
            depth_m = out[f"depth_m_{units}"]
            assert depth_m.dtype == np.float32 and depth_m.shape == raw.shape
            np.testing.assert_allclose(depth_m, raw * units, rtol=1e-6)
            assert np.all(depth_m[raw == 0] == 0) and np.all(depth_m[raw > 0] > 0)
            np.testing.assert_array_equal(out[f"image_{units}"], color)
            assert float(out[f"timestamp_s_{units}"]) == pytest.approx(1.0333, abs=1e-3)
