"""LeRobot v2.1 / v3.0 import from datasets written here in the real on-disk layout (parquet + mp4)."""

import io
import json

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image

from pointact.data.lerobot import import_lerobot
from pointact.data.store import EpisodeStore
from pointact.geometry import PointCloudConfig, look_at, make_intrinsics, make_point_cloud

H, W, FPS = 32, 48, 10
LENGTHS = (4, 3)


def _colour(g: int) -> np.ndarray:
    """A flat video frame whose colour encodes the global frame index g (robust to lossy coding)."""
    return np.full((H, W, 3), [20 + 30 * g, 200 - 25 * g, 60 + 15 * g], np.uint8)


def _wrist(g: int) -> np.ndarray:
    return np.random.default_rng(g).integers(0, 256, (H, W, 3), dtype=np.uint8)


def _depth_mm(g: int) -> np.ndarray:
    return (np.full((H, W), 500 + 10 * g) + np.arange(W)[None, :]).astype(np.uint16)


def _png(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, format="PNG")
    return buf.getvalue()


def _write_mp4(path, frames):
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=FPS)
        s.width, s.height, s.pix_fmt = W, H, "yuv420p"
        s.options = {"crf": "10"}
        for f in frames:
            for pkt in s.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)


FEATURES = {
    "observation.state": {"dtype": "float32", "shape": [3], "names": ["x", "y", "z"]},
    "action": {"dtype": "float32", "shape": [2], "names": ["a0", "a1"]},
    "observation.images.front": {"dtype": "video", "shape": [H, W, 3], "names": ["height", "width", "channels"]},
    "observation.images.wrist": {"dtype": "image", "shape": [H, W, 3], "names": ["height", "width", "channels"]},
    "observation.images.wrist_depth": {"dtype": "image", "shape": [H, W, 1], "names": ["height", "width", "channels"],
                                       "info": {"is_depth_map": True}},
    "timestamp": {"dtype": "float32", "shape": [1]},
    "frame_index": {"dtype": "int64", "shape": [1]},
    "episode_index": {"dtype": "int64", "shape": [1]},
    "index": {"dtype": "int64", "shape": [1]},
    "task_index": {"dtype": "int64", "shape": [1]},
}
TASKS = ["pick the cube", "open the drawer"]


def _frame_table(e: int, g0: int, n: int) -> pa.Table:
    g = np.arange(g0, g0 + n)
    img = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    return pa.table({
        "observation.state": pa.array([[float(x), e, 1.0] for x in g], pa.list_(pa.float32())),
        "action": pa.array([[float(x), -float(x)] for x in g], pa.list_(pa.float32())),
        # frames in shuffled order: the importer must sort by frame_index
        "observation.images.wrist": pa.array([{"bytes": _png(_wrist(x)), "path": None} for x in g], img),
        "observation.images.wrist_depth": pa.array([{"bytes": _png(_depth_mm(x)), "path": None} for x in g], img),
        "timestamp": pa.array(np.arange(n) / FPS, pa.float32()),
        "frame_index": pa.array(np.arange(n), pa.int64()),
        "episode_index": pa.array(np.full(n, e), pa.int64()),
        "index": pa.array(g, pa.int64()),
        "task_index": pa.array(np.full(n, e), pa.int64()),
    })


def write_v21(root):
    info = {"codebase_version": "v2.1", "robot_type": "so100", "fps": FPS, "chunks_size": 1000,
            "total_episodes": 2, "total_frames": sum(LENGTHS),
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
            "features": FEATURES}
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(info))
    (root / "meta" / "tasks.jsonl").write_text("\n".join(json.dumps({"task_index": i, "task": t})
                                                        for i, t in enumerate(TASKS)))
    (root / "meta" / "episodes.jsonl").write_text("\n".join(
        json.dumps({"episode_index": e, "tasks": [TASKS[e]], "length": n}) for e, n in enumerate(LENGTHS)))
    g0 = 0
    for e, n in enumerate(LENGTHS):
        t = _frame_table(e, g0, n)
        t = t.take(np.arange(n)[::-1].copy())  # stored out of order on purpose
        p = root / f"data/chunk-000/episode_{e:06d}.parquet"
        p.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(t, p)
        _write_mp4(root / f"videos/chunk-000/observation.images.front/episode_{e:06d}.mp4",
                   [_colour(x) for x in range(g0, g0 + n)])
        g0 += n


def write_v30(root):
    info = {"codebase_version": "v3.0", "robot_type": "so100", "fps": FPS, "chunks_size": 1000,
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
            "features": FEATURES}
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(info))
    # pandas-style tasks table: the task text is the (stored) index
    pq.write_table(pa.table({"task_index": pa.array([0, 1], pa.int64()), "__index_level_0__": TASKS}),
                   root / "meta" / "tasks.parquet")
    tables, rows, g0 = [], [], 0
    for e, n in enumerate(LENGTHS):
        tables.append(_frame_table(e, g0, n))
        rows.append({"episode_index": e, "tasks": [TASKS[e]], "length": n, "dataset_from_index": g0,
                     "dataset_to_index": g0 + n, "data/chunk_index": 0, "data/file_index": 0,
                     "videos/observation.images.front/chunk_index": 0,
                     "videos/observation.images.front/file_index": 0,
                     "videos/observation.images.front/from_timestamp": g0 / FPS,
                     "videos/observation.images.front/to_timestamp": (g0 + n) / FPS})
        g0 += n
    (root / "data" / "chunk-000").mkdir(parents=True)
    pq.write_table(pa.concat_tables(tables), root / "data/chunk-000/file-000.parquet")
    pq.write_table(pa.Table.from_pylist(rows), root / "meta/episodes/chunk-000/file-000.parquet")
    _write_mp4(root / "videos/observation.images.front/chunk-000/file-000.mp4", [_colour(x) for x in range(g0)])


@pytest.mark.parametrize("writer", [write_v21, write_v30], ids=["v2.1", "v3.0"])
def test_import_lerobot(tmp_path, writer):
    src = tmp_path / "lerobot"
    writer(src)
    K = make_intrinsics(40.0, 40.0, (W - 1) / 2, (H - 1) / 2)
    T = look_at(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.01, 0.0]))
    out = import_lerobot(src, tmp_path / "store.zarr", intrinsics={"wrist": K}, extrinsics={"wrist": T})
    assert out["episodes"] == 2 and out["frames"] == 7 and out["cameras"] == ["front", "wrist"]
    assert out["depth_cameras"] == ["wrist"]
    s = EpisodeStore(tmp_path / "store.zarr")
    assert (s.num_episodes, s.num_frames) == (2, 7) and s.metadata.fps == FPS and s.metadata.env == "so100"
    assert s.instructions == TASKS and s.metadata.action_space == "a0, a1"
    np.testing.assert_array_equal(s.episode_lengths, LENGTHS)
    for g in range(7):
        f = s.get_frame(g)
        e = int(g >= 4)
        np.testing.assert_array_equal(f["state"], [g, e, 1])
        np.testing.assert_array_equal(f["action"], [g, -g])
        np.testing.assert_array_equal(f["images"]["wrist"], _wrist(g))  # PNG: lossless
        np.testing.assert_allclose(f["depths"]["wrist"], _depth_mm(g) / 1000.0, atol=1e-6)
        # Lossy video: the right frame (colour encodes g; neighbours differ by >= 15 levels).
        mean = f["images"]["front"].reshape(-1, 3).mean(0)
        np.testing.assert_allclose(mean, _colour(g)[0, 0], atol=5)
    # Imported cameras with parameters give clouds; cameras without them are refused clearly.
    coord, _ = make_point_cloud(s.get_frame(0), PointCloudConfig(cameras=("wrist",), voxel_size_m=None))
    assert len(coord) == H * W and np.all(coord[:, 2] < 0.6)
    s2 = tmp_path / "noparams.zarr"
    with pytest.raises(ValueError, match=r"depth cameras \['wrist'\].*--camera-file"):
        import_lerobot(src, s2, episodes=[1])
    import_lerobot(src, s2, episodes=[1], require_camera_params=False)
    f = EpisodeStore(s2).get_frame(0)
    np.testing.assert_array_equal(f["state"], [4, 1, 1])
    with pytest.raises(ValueError, match="non-finite K_cam"):
        make_point_cloud(f, PointCloudConfig())


def test_import_errors_name_the_file(tmp_path):
    src = tmp_path / "lerobot"
    write_v21(src)
    with pytest.raises(ValueError, match=r"column 'observation.joints' is missing"):
        import_lerobot(src, tmp_path / "a.zarr", state_key="observation.state", action_key="observation.joints",
                       require_camera_params=False)
    (src / "data/chunk-000/episode_000001.parquet").unlink()
    with pytest.raises(ValueError, match=r"episode_000001.parquet of episode 1 is missing"):
        import_lerobot(src, tmp_path / "b.zarr", require_camera_params=False)
    assert EpisodeStore(tmp_path / "b.zarr").num_episodes == 1  # episode 0 was committed
    with pytest.raises(ValueError, match=r"meta/info.json is missing"):
        import_lerobot(tmp_path / "nothing", tmp_path / "c.zarr")


def test_depth_is_what_the_metadata_says_not_what_the_key_says(tmp_path, caplog):
    """A feature named ``*_depth`` that LeRobot's metadata does not flag is an RGB camera (with a hint);
    ``depth_keys`` names it depth; a flagged feature with any name is depth."""
    src = tmp_path / "lerobot"
    write_v30(src)
    info = json.loads((src / "meta/info.json").read_text())
    info["features"]["observation.images.wrist_depth"]["info"] = {}
    (src / "meta/info.json").write_text(json.dumps(info))
    out = import_lerobot(src, tmp_path / "a.zarr", require_camera_params=False)
    assert out["cameras"] == ["front", "wrist", "wrist_depth"] and out["depth_cameras"] == []
    assert "--depth-key CAM=observation.images.wrist_depth" in caplog.text
    out = import_lerobot(src, tmp_path / "b.zarr", require_camera_params=False,
                         depth_keys={"wrist": "observation.images.wrist_depth"})
    assert out["cameras"] == ["front", "wrist"] and out["depth_cameras"] == ["wrist"]
    np.testing.assert_allclose(EpisodeStore(tmp_path / "b.zarr").get_frame(0)["depths"]["wrist"], _depth_mm(0) / 1e3,
                               atol=1e-6)
    info["features"]["observation.images.wrist_depth"]["info"] = {"video.is_depth_map": True}  # LeRobot 0.4's key
    (src / "meta/info.json").write_text(json.dumps(info))
    out = import_lerobot(src, tmp_path / "c.zarr", require_camera_params=False)
    assert out["depth_cameras"] == ["wrist"]
