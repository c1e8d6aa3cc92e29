"""Tiny synthetic RGB-D episodes shared by the data tests."""

import shutil

import numpy as np
import pytest

from pointact.data.store import EpisodeWriter, StoreMetadata
from pointact.geometry import look_at, make_intrinsics

H, W = 24, 32


def plane_depth(K, T, z_plane=0.0, hw=(H, W)):
    """Ray-cast depth (metres along camera z) of the world plane z = z_plane."""
    v, u = np.mgrid[0 : hw[0], 0 : hw[1]].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ T[:3, :3].T
    s = (z_plane - T[2, 3]) / rays[..., 2]
    return np.where(s > 0, s, 0.0).astype(np.float32)


def make_frame(t: int, episode: int = 0, cams=("front", "wrist"), rng=None) -> dict:
    rng = rng or np.random.default_rng(1000 * episode + t)
    obs = {"images": {}, "depths": {}, "K_cam": {}, "T_world_cam": {}}
    for j, cam in enumerate(cams):
        K = make_intrinsics(30.0, 30.0, (W - 1) / 2, (H - 1) / 2)
        T = look_at(np.array([0.6 - 1.2 * j, -0.5, 0.7 + 0.01 * t]), np.zeros(3))
        obs["images"][cam] = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        obs["depths"][cam] = plane_depth(K, T)
        obs["K_cam"][cam], obs["T_world_cam"][cam] = K, T
    obs["state"] = np.array([t, episode, 0.5, -1.0], np.float32)
    obs["instruction"] = f"task {episode}"
    return obs


def make_actions(n: int, episode: int = 0) -> np.ndarray:
    """Action a_t = (t, episode, 100 + t): easy to check chunk targets."""
    t = np.arange(n, dtype=np.float32)
    return np.stack([t, np.full(n, episode, np.float32), 100 + t], 1)


def write_store(path, lengths=(5, 3, 7), depth_unit="m", cams=("front", "wrist")) -> None:
    md = StoreMetadata(fps=10, env="synthetic", depth_unit=depth_unit, action_space="t, episode, 100+t")
    with EpisodeWriter(path, md, flush_every=4) as w:
        for e, n in enumerate(lengths):
            w.add_episode([make_frame(t, e, cams) for t in range(n)], make_actions(n, e), f"task {e}",
                          success=e % 2 == 0, task=f"t{e}", seed=10 + e)


@pytest.fixture(scope="session")
def _tiny_store_master(tmp_path_factory):
    path = tmp_path_factory.mktemp("master") / "tiny.zarr"
    write_store(path)
    return path


@pytest.fixture
def tiny_store(tmp_path, _tiny_store_master):
    """A fresh copy (tests may append to or corrupt it) of 3 episodes of length 5, 3, 7."""
    path = tmp_path / "tiny.zarr"
    shutil.copytree(_tiny_store_master, path)
    return path
