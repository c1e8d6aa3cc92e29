"""``export lerobot`` -> ``import lerobot``: the same frames, depth within the quantisation step, cameras, tasks.

Real files throughout: zarr stores, parquet, HEVC videos (PyAV / x265); the Meta-World test records
a tiny store with the real simulator and goes through the command line both ways.
"""

import json

import av
import numpy as np
import pyarrow.parquet as pq
import pytest

from pointact.data.lerobot import import_lerobot
from pointact.data.lerobot_depth import DepthQuantization, VideoWriter
from pointact.data.lerobot_export import LeRobotExportConfig, export_lerobot
from pointact.data.store import EpisodeStore, EpisodeWriter, StoreMetadata
from pointact.geometry import look_at, make_intrinsics

H, W = 20, 28
LENGTHS = (4, 3, 5)


def write_range_store(path, fps=10.0):
    """Two cameras, one moving (per-frame T_world_cam); depth covering 0.01..10 m plus invalid zeros."""
    rng = np.random.default_rng(0)
    md = StoreMetadata(fps=fps, env="synthetic", depth_unit="m", state_space="x, y, grip", action_space="dx, dy")
    K = make_intrinsics(25.0, 25.0, (W - 1) / 2, (H - 1) / 2).astype(np.float32)
    with EpisodeWriter(path, md) as w:
        for e, n in enumerate(LENGTHS):
            frames = []
            for t in range(n):
                ramp = np.geomspace(0.011, 10.0, H * W).reshape(H, W).astype(np.float32)
                depth = np.roll(ramp, 7 * t + e, axis=1)
                depth[rng.random((H, W)) < 0.05] = 0.0
                frames.append({
                    "images": {c: rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for c in ("front", "wrist")},
                    "depths": {"front": depth, "wrist": depth[::-1].copy()},
                    "K_cam": {"front": K, "wrist": K},
                    "T_world_cam": {"front": look_at(np.array([0.5, -0.5, 0.8]), np.zeros(3)).astype(np.float32),
                                    "wrist": look_at(np.array([0.1 * t, 0.2, 0.5 + 0.01 * e]),
                                                     np.zeros(3)).astype(np.float32)},
                    "state": np.array([t, e, 0.5], np.float32)})
            w.add_episode(frames, rng.normal(size=(n, 2)).astype(np.float32), f"task {e % 2}", success=e != 1,
                          task=f"t{e % 2}", seed=100 + e)
    return path


@pytest.mark.parametrize("quant", [DepthQuantization(), DepthQuantization(0.01, 10.0, 3.5, use_log=False)],
                         ids=["log", "linear"])
def test_export_import_round_trip(tmp_path, quant):
    src = write_range_store(tmp_path / "s.zarr")
    out = export_lerobot(src, tmp_path / "le", LeRobotExportConfig(rgb_codec="hevc-lossless", depth=quant,
                                                                   episodes_per_file=2))
    assert out["episodes"] == 3 and out["frames"] == sum(LENGTHS) and out["per_frame_camera_params"] == ["wrist"]

    # The layout LeRobot v3.0 reads.
    root = tmp_path / "le"
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 10 and info["total_episodes"] == 3
    assert info["total_tasks"] == 2 and info["splits"] == {"train": "0:3"}
    dinfo = info["features"]["observation.images.front_depth"]["info"]
    assert dinfo["is_depth_map"] is True and dinfo["video.pix_fmt"] == "gray12le"
    assert (dinfo["video.depth_min"], dinfo["video.depth_max"], dinfo["video.shift"], dinfo["video.use_log"]) == (
        quant.depth_min_m, quant.depth_max_m, quant.shift_m, quant.use_log)
    assert np.allclose(info["features"]["observation.images.front"]["info"]["camera.K_cam"],
                       EpisodeStore(src).get_frame(0)["K_cam"]["front"])
    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert tasks.column("task").to_pylist() == ["task 0", "task 1"]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [r["data/file_index"] for r in eps] == [0, 0, 1] and [r["dataset_from_index"] for r in eps] == [0, 4, 7]
    assert eps[1]["videos/observation.images.front_depth/from_timestamp"] == pytest.approx(0.4)
    assert eps[2]["videos/observation.images.front_depth/from_timestamp"] == 0.0
    with av.open(str(root / "videos/observation.images.front_depth/chunk-000/file-000.mp4")) as c:
        s = c.streams.video[0]
        assert (s.codec_context.name, s.format.name, s.frames or 7) == ("hevc", "gray12le", 7)
    stats = json.loads((root / "meta/stats.json").read_text())
    a = EpisodeStore(src).lowdim("action")
    np.testing.assert_allclose(stats["action"]["mean"], a.mean(0), rtol=1e-5)
    assert np.array(stats["observation.images.front"]["mean"]).shape == (3, 1, 1)

    back = import_lerobot(root, tmp_path / "back.zarr", depth_unit="m")
    assert back["camera_params"] == {"front": "metadata", "wrist": "columns"}
    s0, s1 = EpisodeStore(src), EpisodeStore(tmp_path / "back.zarr")
    assert s1.instructions == s0.instructions and s1.tasks == s0.tasks
    np.testing.assert_array_equal(s1.seeds, s0.seeds)
    np.testing.assert_array_equal(s1.success, s0.success)
    np.testing.assert_array_equal(s1.episode_lengths, s0.episode_lengths)
    np.testing.assert_array_equal(s1.lowdim("state"), s0.lowdim("state"))
    np.testing.assert_array_equal(s1.lowdim("action"), s0.lowdim("action"))
    assert (s1.metadata.state_space, s1.metadata.action_space, s1.metadata.fps) == ("x, y, grip", "dx, dy", 10.0)
    for c in ("front", "wrist"):
        np.testing.assert_array_equal(s1.lowdim(f"K_cam/{c}"), s0.lowdim(f"K_cam/{c}"))
        np.testing.assert_allclose(s1.lowdim(f"T_world_cam/{c}"), s0.lowdim(f"T_world_cam/{c}"), atol=1e-7)
    for e in range(3):
        ea, eb = s0.episode(e, images=True), s1.episode(e, images=True)
        for c in ("front", "wrist"):
            np.testing.assert_array_equal(eb["images"][c], ea["images"][c])  # lossless RGB: bit-exact
            d0, d1 = ea["depths"][c], eb["depths"][c]
            valid = d0 > 0
            np.testing.assert_array_equal(d1[~valid], 0)  # invalid stays invalid
            err = np.abs(d1 - d0)[valid]
            # every range 0.011..10 m: within half of the quantisation step there (one step next to
            # depth_min, whose code 0 is kept for invalid pixels)
            step = quant.step_m(d0[valid])
            near_min = d0[valid] < quant.depth_min_m + 0.5 * step
            assert np.all(err[~near_min] <= 0.5 * step[~near_min] + 2e-6 * d0[valid][~near_min]), float(err.max())
            assert np.all(err[near_min] <= step[near_min])


def test_lossy_rgb_codec_and_export_errors(tmp_path):
    src = write_range_store(tmp_path / "s.zarr")
    export_lerobot(src, tmp_path / "le", LeRobotExportConfig(rgb_codec="h264", episodes=(2,)))
    import_lerobot(tmp_path / "le", tmp_path / "b.zarr")
    a, b = EpisodeStore(src).episode(2, images=True), EpisodeStore(tmp_path / "b.zarr").episode(0, images=True)
    assert b["images"]["front"].shape == a["images"]["front"].shape  # lossy: same frames, not the same bits
    np.testing.assert_array_equal(EpisodeStore(tmp_path / "b.zarr").lowdim("action"), a["action"])
    with pytest.raises(ValueError, match=r"exists and is not empty.*--overwrite"):
        export_lerobot(src, tmp_path / "le")
    with pytest.raises(ValueError, match="integer fps"):
        export_lerobot(write_range_store(tmp_path / "f.zarr", fps=12.5), tmp_path / "le2")
    with pytest.raises(ValueError, match="rgb_codec must be one of"):
        LeRobotExportConfig(rgb_codec="mjpeg")
    with pytest.raises(ValueError, match=r"av1 video \(yuv420p\) needs an even width and height, got 27x20.*hevc-lossless"):
        VideoWriter(tmp_path / "odd.mp4", 10, 27, 20, "av1")


@pytest.mark.sim
def test_metaworld_store_round_trip_through_the_cli(tmp_path):
    """A recorded Meta-World store -> `pointact export lerobot` -> `pointact import lerobot`: same frames, and
    the policy's cloud (crop + 1 cm voxels) rebuilt from the imported store matches within one voxel."""
    pytest.importorskip("metaworld")
    from pointact.cli.main import main
    from pointact.envs.collect import collect_metaworld
    from pointact.envs.metaworld import MetaWorldEnvConfig, metaworld_point_cloud_config
    from pointact.geometry import make_point_cloud

    env = MetaWorldEnvConfig(image_size=64, cameras=("corner4", "topview"), max_episode_steps=60)
    collect_metaworld(["reach"], 1, tmp_path / "mw", workers=1, seed=3, env=env, progress=False)
    assert main(["export", "lerobot", str(tmp_path / "mw"), str(tmp_path / "le"), "--rgb-codec", "hevc-lossless"]) == 0
    assert main(["import", "lerobot", str(tmp_path / "le"), "--out", str(tmp_path / "back")]) == 0
    s0, s1 = EpisodeStore(tmp_path / "mw"), EpisodeStore(tmp_path / "back")
    assert (s1.num_episodes, s1.num_frames) == (s0.num_episodes, s0.num_frames) and s1.instructions == s0.instructions
    assert s1.tasks == s0.tasks and s1.metadata.cameras == s0.metadata.cameras
    np.testing.assert_array_equal(s1.lowdim("state"), s0.lowdim("state"))
    np.testing.assert_array_equal(s1.lowdim("action"), s0.lowdim("action"))
    q = DepthQuantization()
    for c in s0.metadata.cameras:
        np.testing.assert_array_equal(s1.lowdim(f"K_cam/{c}"), s0.lowdim(f"K_cam/{c}"))
        np.testing.assert_array_equal(s1.lowdim(f"T_world_cam/{c}"), s0.lowdim(f"T_world_cam/{c}"))
        a, b = s0.episode(0, images=True), s1.episode(0, images=True)
        np.testing.assert_array_equal(b["images"][c], a["images"][c])
        d0, d1 = a["depths"][c], b["depths"][c]
        valid = d0 > 0
        assert valid.mean() > 0.5 and np.all(d1[~valid] == 0)
        # both stores keep millimetres: half a step + half a millimetre, i.e. within one step
        err = np.abs(d1 - d0)[valid]
        assert np.all(err <= 0.5 * q.step_m(d0[valid]) + 0.5e-3 + 1e-6) and np.all(err <= q.step_m(d0[valid]))
    cfg = metaworld_point_cloud_config(max_points=100_000)  # the policy's crop + 1 cm voxels, no sampling
    raw = metaworld_point_cloud_config(max_points=10**6, voxel_size_m=None, workspace_min=None, workspace_max=None)
    for i in (0, s0.num_frames // 2, s0.num_frames - 1):
        f0, f1 = s0.get_frame(i), s1.get_frame(i)
        r0, _ = make_point_cloud(f0, raw)
        r1, _ = make_point_cloud(f1, raw)
        assert r0.shape == r1.shape and np.abs(r1 - r0).max() < 5e-3  # same pixels, each moved by millimetres
        p0, _ = make_point_cloud(f0, cfg)
        p1, _ = make_point_cloud(f1, cfg)
        assert len(p0) > 30 and abs(len(p1) - len(p0)) <= 0.1 * len(p0) + 2
        # Every point of either policy cloud lies within one voxel of the other store's back-projected points
        # (a point 1 mm across the crop boundary can enter or leave the cropped cloud, not move further).
        for a, b in ((p1, r0), (p0, r1)):
            nearest = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)).min(1)
            assert nearest.max() <= cfg.voxel_size_m, float(nearest.max())
