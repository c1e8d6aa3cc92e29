"""Our LeRobot export and import against LeRobot's own code (``lerobot==0.4.4`` from PyPI, in ``.venv-lerobot``).

Both directions cross the boundary with the other side's released code, run as a subprocess in the
side environment (``tests/side_envs.py`` says what it holds and what is stood in for):

- LeRobot's ``LeRobotDataset(repo_id, root=export)`` opens what ``export_lerobot`` wrote; every item's
  state, action, task, timestamp, indices, success flag, per-frame camera columns and RGB frames match
  the store (bit-exact with ``hevc-lossless``, above a stated PSNR with the default AV1);
- ``import_lerobot`` reads a dataset that LeRobot's ``LeRobotDataset.create / add_frame / save_episode /
  finalize`` wrote (video and image cameras, several episodes and tasks, 1-D and n-D features).
"""

from __future__ import annotations

import json

import av
import numpy as np
import pytest

from pointact.data.lerobot import import_lerobot
from pointact.data.lerobot_depth import DepthQuantization
from pointact.data.lerobot_export import LeRobotExportConfig, export_lerobot
from pointact.data.store import EpisodeStore, EpisodeWriter, StoreMetadata
from pointact.geometry import look_at, make_intrinsics
from tests.conftest import TESTS_DIR
from tests.data.test_lerobot_export import LENGTHS, write_range_store
from tests.side_envs import LEROBOT_ENV, run_in_side_env

SCRIPTS = TESTS_DIR / "lerobot_side"
#: The default AV1 (LeRobot's encoder settings: crf 30, yuv420p) on the 24x32 pictures of ``write_smooth_store``
#: measured 26.0-31.6 dB per frame (their sharp-edged square costs most under 4:2:0 chroma).
AV1_MIN_PSNR_DB = 24.0


def _lerobot_items(root, tmp_path) -> dict:
    """Every item of ``LeRobotDataset(root=root)`` as LeRobot gives it (see ``lerobot_side/load_dataset.py``)."""
    run_in_side_env(LEROBOT_ENV, SCRIPTS / "load_dataset.py", str(root), str(tmp_path / "items.npz"), cwd=tmp_path)
    with np.load(tmp_path / "items.npz", allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def _store_frames(store: EpisodeStore) -> dict:
    """The store's frames in dataset order: state, action, task, images per camera, success on the last frame."""
    out: dict = {"state": [], "action": [], "task": [], "success": [], "images": {c: [] for c in store.metadata.cameras}}
    for e in range(store.num_episodes):
        ep = store.episode(e, images=True)
        n = int(ep["length"])
        out["state"].append(ep["state"])
        out["action"].append(ep["action"])
        out["task"] += [store.instructions[e]] * n
        out["success"].append(np.arange(n) == n - 1 if ep["success"] else np.zeros(n, bool))
        for c in out["images"]:
            out["images"][c].append(ep["images"][c])
    return {k: ({c: np.concatenate(v[c]) for c in v} if k == "images" else
                (v if k == "task" else np.concatenate(v))) for k, v in out.items()}


def _psnr_db(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else float(10 * np.log10(255.0**2 / mse))


def write_smooth_store(path, h=24, w=32):
    """Smooth pictures (gradients, a moving square), as a lossy codec meets them in a real scene; one depth camera."""
    md = StoreMetadata(fps=10.0, env="synthetic", depth_unit="m", state_space="x, y", action_space="dx, dy")
    K = make_intrinsics(25.0, 25.0, (w - 1) / 2, (h - 1) / 2).astype(np.float32)
    T = look_at(np.array([0.5, -0.5, 0.8]), np.zeros(3)).astype(np.float32)
    y, x = np.mgrid[0:h, 0:w]
    with EpisodeWriter(path, md) as writer:
        for e, n in enumerate((4, 3)):
            frames = []
            for t in range(n):
                img = np.stack([(x * 6 + 15 * t) % 256, (y * 8 + 40 * e) % 256, np.full((h, w), 90)], -1).astype(np.uint8)
                img[3 + t : 9 + t, 5 + 3 * e : 11 + 3 * e] = [230, 40, 40]
                frames.append({"images": {"front": img, "side": img[::-1].copy()},
                               "depths": {"front": np.full((h, w), 0.5 + 0.1 * t, np.float32)},
                               "K_cam": {"front": K, "side": K}, "T_world_cam": {"front": T, "side": T},
                               "state": np.array([t, e], np.float32)})
            writer.add_episode(frames, np.full((n, 2), e, np.float32), f"task {e}", success=e == 0)
    return path


def test_lerobot_opens_a_lossless_export_and_gives_the_store_back(tmp_path):
    src = write_range_store(tmp_path / "s.zarr")
    quant = DepthQuantization(0.05, 4.0, 1.0)
    export_lerobot(src, tmp_path / "le", LeRobotExportConfig(rgb_codec="hevc-lossless", depth=quant,
                                                             episodes_per_file=2))
    items = _lerobot_items(tmp_path / "le", tmp_path)
    store = EpisodeStore(src)
    want = _store_frames(store)
    n = sum(LENGTHS)
    assert str(items["lerobot_version"]) == "0.4.4" and int(items["num_episodes"]) == len(LENGTHS)
    np.testing.assert_array_equal(items["observation.state"], want["state"])
    np.testing.assert_array_equal(items["action"], want["action"])
    assert list(items["task"]) == want["task"]
    np.testing.assert_array_equal(items["next.success"], want["success"])
    frame_index = np.concatenate([np.arange(k) for k in LENGTHS])
    np.testing.assert_array_equal(items["frame_index"], frame_index)
    np.testing.assert_array_equal(items["timestamp"], (frame_index / 10.0).astype(np.float32))
    np.testing.assert_array_equal(items["index"], np.arange(n))
    np.testing.assert_array_equal(items["episode_index"], np.repeat(np.arange(len(LENGTHS)), LENGTHS))
    np.testing.assert_array_equal(items["observation.cameras.wrist.T_world_cam"],
                                  store.lowdim("T_world_cam/wrist").reshape(n, 16))
    for cam in ("front", "wrist"):  # lossless: LeRobot's decode is bit-exact
        np.testing.assert_array_equal(items[f"observation.images.{cam}"], want["images"][cam])

    # LeRobot's parsed metadata flags the depth videos in both spellings, with their quantisation
    features = json.loads(str(items["meta_info"]))["features"]
    for cam in ("front", "wrist"):
        info = features[f"observation.images.{cam}_depth"]["info"]
        assert info["is_depth_map"] is True and info["video.is_depth_map"] is True
        assert (info["video.depth_min"], info["video.depth_max"], info["video.shift"], info["video.use_log"]) == (
            0.05, 4.0, 1.0, True)
        assert info["video.pix_fmt"] == "gray12le" and info["video.g"] == 2
        assert features[f"observation.images.{cam}"]["info"]["video.is_depth_map"] is False


def test_lerobot_opens_the_default_av1_export_within_the_stated_psnr(tmp_path):
    src = write_smooth_store(tmp_path / "s.zarr")
    export_lerobot(src, tmp_path / "le")  # the default codec: LeRobot's own (AV1, yuv420p, crf 30, g 2)
    info = json.loads((tmp_path / "le/meta/info.json").read_text())["features"]["observation.images.front"]["info"]
    assert (info["video.codec"], info["video.pix_fmt"], info["video.g"]) == ("av1", "yuv420p", 2)
    with av.open(str(tmp_path / "le/videos/observation.images.front/chunk-000/file-000.mp4")) as c:
        keyframes = [p.is_keyframe for p in c.demux(c.streams.video[0]) if p.size]
    assert keyframes == [True, False] * 3 + [True]  # g = 2
    items = _lerobot_items(tmp_path / "le", tmp_path)
    want = _store_frames(EpisodeStore(src))
    np.testing.assert_array_equal(items["observation.state"], want["state"])
    assert list(items["task"]) == want["task"]
    for cam in ("front", "side"):
        got = items[f"observation.images.{cam}"]
        assert got.shape == want["images"][cam].shape
        for t in range(len(got)):  # each item is its own frame, closer to it than to any other frame
            psnr = [_psnr_db(got[t], frame) for frame in want["images"][cam]]
            assert psnr[t] >= AV1_MIN_PSNR_DB and int(np.argmax(psnr)) == t, (cam, t, psnr)


def test_import_a_dataset_written_by_lerobot(tmp_path):
    run_in_side_env(LEROBOT_ENV, SCRIPTS / "write_dataset.py", str(tmp_path / "ds"), str(tmp_path / "given.npz"),
                    cwd=tmp_path)
    with np.load(tmp_path / "given.npz") as data:
        given = {k: data[k] for k in data.files}
    out = import_lerobot(tmp_path / "ds", tmp_path / "s.zarr")  # no depth cameras: no camera parameters needed
    assert (out["episodes"], out["frames"], out["cameras"], out["version"]) == (3, 12, ["front", "wrist"], "v3.0")
    store = EpisodeStore(tmp_path / "s.zarr")
    np.testing.assert_array_equal(store.episode_lengths, [4, 3, 5])
    np.testing.assert_array_equal(store.lowdim("state"), given["state"])
    np.testing.assert_array_equal(store.lowdim("action"), given["action"].reshape(12, 6))  # (2, 3) row-major
    assert store.metadata.state_space == ", ".join(f"joint_{i}.pos" for i in range(6))
    assert store.instructions == ["pick the red cube", "open the drawer", "pick the red cube"]
    np.testing.assert_array_equal(store.success, [True, False, True])
    assert (store.metadata.env, store.metadata.fps) == ("so101_follower", 10.0)
    front = np.concatenate([store.episode(e, images=True)["images"]["front"] for e in range(3)])
    wrist = np.concatenate([store.episode(e, images=True)["images"]["wrist"] for e in range(3)])
    np.testing.assert_array_equal(wrist, given["wrist"])  # LeRobot's PNG image feature: exact
    with av.open(str(tmp_path / "ds/videos/observation.images.front/chunk-000/file-000.mp4")) as c:
        assert c.streams.video[0].codec_context.name in ("libdav1d", "av1", "libaom-av1")  # LeRobot's AV1
        direct = np.stack([f.to_ndarray(format="rgb24") for f in c.decode(video=0)])
    np.testing.assert_array_equal(front, direct)  # the frames of LeRobot's mp4, each at its own time
    assert min(_psnr_db(front[t], given["front"][t]) for t in range(12)) > 20.0


def test_the_load_check_fails_on_a_list_valued_scalar(tmp_path):
    """The first check above would fail on an export whose ``next.success`` is a one-element list column (as
    ``export_lerobot`` wrote it before): LeRobot's ``datasets`` schema refuses it."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    src = write_smooth_store(tmp_path / "s.zarr")
    export_lerobot(src, tmp_path / "le", LeRobotExportConfig(rgb_codec="hevc-lossless"))
    path = tmp_path / "le/data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    i = table.column_names.index("next.success")
    listed = pa.array([[v] for v in table.column(i).to_pylist()], pa.list_(pa.bool_()))
    pq.write_table(table.set_column(i, "next.success", listed), path)
    with pytest.raises(pytest.fail.Exception, match="Couldn't cast array of type list<element: bool> to bool"):
        _lerobot_items(tmp_path / "le", tmp_path)
