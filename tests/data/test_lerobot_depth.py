"""LeRobot depth as LeRobot writes it: 12-bit gray12le HEVC with its quantisation in info.json, TIFF frames.

The datasets here are written by hand in the on-disk layout (pyarrow + PyAV), with the depth codes
computed by LeRobot's quantisation formula (``lerobot.datasets.depth_utils.quantize_depth``: float32
arithmetic, ``rint``, clip to [0, 4095]) — not by pointact's encoder — so the importer is checked
against the format, not against itself.
"""

import io
import json
import math
from fractions import Fraction

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image

from pointact.data.lerobot import import_lerobot
from pointact.data.lerobot_depth import DepthQuantization
from pointact.data.store import EpisodeStore
from pointact.geometry import look_at, make_intrinsics

H, W, FPS, N = 16, 24, 10, 5
K = make_intrinsics(20.0, 20.0, (W - 1) / 2, (H - 1) / 2)
T = look_at(np.array([0.3, -0.4, 0.8]), np.zeros(3))


def lerobot_codes(depth_m: np.ndarray, d_min: float, d_max: float, shift: float, use_log: bool) -> np.ndarray:
    """LeRobot's quantize_depth for float metres (its arithmetic: float32 array, Python-float logs)."""
    d = depth_m.astype(np.float32)
    if use_log:
        lo, hi = math.log(float(np.float32(d_min) + np.float32(shift))), math.log(float(np.float32(d_max) + np.float32(shift)))
        norm = (np.log(d + np.float32(shift)) - lo) / (hi - lo)
    else:
        norm = (d - np.float32(d_min)) / (np.float32(d_max) - np.float32(d_min))
    return np.rint(norm * 4095).clip(0, 4095).astype(np.uint16)


def ramp_depth(d_min: float, d_max: float, g: int) -> np.ndarray:
    """(H, W) depths covering [d_min, d_max] (log-spaced, shifted by frame g), a few invalid zeros."""
    d = np.geomspace(d_min, d_max, H * W).reshape(H, W).astype(np.float32)
    d = np.roll(d, g, axis=1)
    d[0, :3] = 0.0
    return d


def _write_depth_mp4(path, codes: np.ndarray, pix_fmt: str = "gray12le"):
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx265", rate=FPS, options={"x265-params": "lossless=1:log-level=error"})
        s.pix_fmt, s.width, s.height, s.time_base = pix_fmt, W, H, Fraction(1, FPS)
        for i, q in enumerate(codes):
            if pix_fmt == "gray12le":
                f = av.VideoFrame(W, H, "gray12le")
                p = f.planes[0]
                np.frombuffer(p, np.uint16).reshape(H, p.line_size // 2)[:, :W] = q
            else:
                f = av.VideoFrame.from_ndarray(np.repeat((q >> 4).astype(np.uint8)[..., None], 3, -1), format="rgb24")
            f.pts, f.time_base = i, Fraction(1, FPS)
            for pkt in s.encode(f):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)


def _tiff(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, format="TIFF", compression="raw")
    return buf.getvalue()


def write_v30_depth(root, quant: dict | None, *, pix_fmt="gray12le", cam_params=True, tiff=None):
    """A one-episode v3.0 dataset: RGB image feature ``front``, depth video ``front_depth`` (LeRobot codes),
    optionally a TIFF depth image feature ``wrist_depth`` (uint16 mm or float32 m)."""
    d_min, d_max, shift, use_log = quant["min"], quant["max"], quant["shift"], quant["log"]
    depths = np.stack([ramp_depth(d_min, d_max, g) for g in range(N)])
    codes = lerobot_codes(depths, d_min, d_max, shift, use_log)
    codes[depths == 0] = 0  # LeRobot: log(0 + shift) < log(d_min + shift) -> clipped to code 0
    info_depth = {"video.height": H, "video.width": W, "video.codec": "hevc", "video.pix_fmt": pix_fmt,
                  "video.fps": FPS, "video.channels": 1, "is_depth_map": True, "depth_unit": "m"}
    if quant.get("persist", True):
        info_depth.update({"video.depth_min": d_min, "video.depth_max": d_max, "video.shift": shift,
                           "video.use_log": use_log})
    front_info = {"camera.K_cam": K.tolist(), "camera.T_world_cam": T.tolist()} if cam_params else {}
    feats = {
        "observation.state": {"dtype": "float32", "shape": [2], "names": ["a", "b"]},
        "action": {"dtype": "float32", "shape": [2], "names": ["a", "b"]},
        "observation.images.front": {"dtype": "image", "shape": [H, W, 3], "names": ["height", "width", "channels"],
                                     "info": front_info},
        "observation.images.front_depth": {"dtype": "video", "shape": [H, W, 1],
                                           "names": ["height", "width", "channels"], "info": info_depth},
        "timestamp": {"dtype": "float32", "shape": [1]}, "frame_index": {"dtype": "int64", "shape": [1]},
        "episode_index": {"dtype": "int64", "shape": [1]}, "index": {"dtype": "int64", "shape": [1]},
        "task_index": {"dtype": "int64", "shape": [1]},
    }
    img = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    rgb = [np.full((H, W, 3), 10 * g, np.uint8) for g in range(N)]
    cols = {
        "observation.state": pa.array([[g, 0.0] for g in range(N)], pa.list_(pa.float32())),
        "action": pa.array([[g, 1.0] for g in range(N)], pa.list_(pa.float32())),
        "observation.images.front": pa.array([{"bytes": _png(x), "path": None} for x in rgb], img),
        "timestamp": pa.array(np.arange(N) / FPS, pa.float32()), "frame_index": pa.array(np.arange(N), pa.int64()),
        "episode_index": pa.array(np.zeros(N, np.int64)), "index": pa.array(np.arange(N), pa.int64()),
        "task_index": pa.array(np.zeros(N, np.int64)),
    }
    wrist = None
    if tiff is not None:
        wrist = (np.stack([ramp_depth(0.2, 3.0, g) for g in range(N)]) * (1000 if tiff == "mm" else 1))
        wrist = np.rint(wrist).astype(np.uint16) if tiff == "mm" else wrist.astype(np.float32)
        feats["observation.images.wrist"] = {"dtype": "image", "shape": [H, W, 3],
                                             "names": ["height", "width", "channels"], "info": front_info}
        feats["observation.images.wrist_depth"] = {"dtype": "image", "shape": [H, W, 1],
                                                   "names": ["height", "width", "channels"],
                                                   "info": {"is_depth_map": True}}
        cols["observation.images.wrist"] = cols["observation.images.front"]
        cols["observation.images.wrist_depth"] = pa.array([{"bytes": _tiff(x), "path": None} for x in wrist], img)
    info = {"codebase_version": "v3.0", "robot_type": "realsense_arm", "fps": FPS, "chunks_size": 1000,
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4", "features": feats}
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (root / "data" / "chunk-000").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(info))
    pq.write_table(pa.table({"task_index": [0], "task": ["stack the cups"]}), root / "meta" / "tasks.parquet")
    pq.write_table(pa.table(cols), root / "data/chunk-000/file-000.parquet")
    key = "observation.images.front_depth"
    pq.write_table(pa.Table.from_pylist([{
        "episode_index": 0, "tasks": ["stack the cups"], "length": N, "dataset_from_index": 0, "dataset_to_index": N,
        "data/chunk_index": 0, "data/file_index": 0, f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": 0,
        f"videos/{key}/from_timestamp": 0.0, f"videos/{key}/to_timestamp": N / FPS}]),
        root / "meta/episodes/chunk-000/file-000.parquet")
    _write_depth_mp4(root / f"videos/{key}/chunk-000/file-000.mp4", codes, pix_fmt)
    return depths, codes, wrist


def _png(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, format="PNG")
    return buf.getvalue()


@pytest.mark.parametrize("quant", [
    {"min": 0.01, "max": 10.0, "shift": 3.5, "log": True},    # LeRobot's defaults
    {"min": 0.1, "max": 4.0, "shift": 0.5, "log": True},
    {"min": 0.2, "max": 2.5, "shift": 3.5, "log": False},     # linear
], ids=["log-defaults", "log-custom", "linear"])
def test_gray12le_depth_video_decodes_to_metres_within_the_quantisation_step(tmp_path, quant):
    depths, codes, _ = write_v30_depth(tmp_path / "ds", quant)
    out = import_lerobot(tmp_path / "ds", tmp_path / "s.zarr", depth_unit="m")
    assert out["depth_cameras"] == ["front"] and out["camera_params"] == {"front": "metadata"}
    s = EpisodeStore(tmp_path / "s.zarr")
    q = DepthQuantization(quant["min"], quant["max"], quant["shift"], quant["log"])
    got = s.episode(0, images=True)["depths"]["front"]
    # Code 0 is both "no reading" and depth_min: it decodes as invalid (code0_invalid, the default).
    valid = codes > 0
    step = q.step_m(depths)
    err = np.abs(got - depths)
    # Every other pixel within half a quantisation step (+ float32 rounding); invalid stays invalid.
    assert np.all(err[valid] <= 0.5 * step[valid] + 2e-6 * depths[valid] + 1e-7), float((err - 0.5 * step)[valid].max())
    assert np.all(got[~valid] == 0) and (~valid).sum() < 0.02 * valid.size
    # The exact decoded values are LeRobot's: d = exp(q * s + ln(d_min + shift)) - shift (or the linear map).
    if quant["log"]:
        lo, hi = math.log(quant["min"] + quant["shift"]), math.log(quant["max"] + quant["shift"])
        ref = np.exp(codes * (hi - lo) / 4095 + lo) - quant["shift"]
    else:
        ref = quant["min"] + codes * (quant["max"] - quant["min"]) / 4095
    np.testing.assert_allclose(got[valid], np.clip(ref, quant["min"], quant["max"])[valid], rtol=2e-6, atol=1e-7)
    # The whole range was exercised, both ends included.
    assert codes[depths > 0].min() <= 3 and codes.max() == 4095
    f = s.get_frame(2)
    np.testing.assert_allclose(f["K_cam"]["front"], K, atol=1e-6)
    np.testing.assert_allclose(f["T_world_cam"]["front"], T, atol=1e-6)
    assert s.instructions == ["stack the cups"] and s.metadata.env == "realsense_arm"
    # LeRobot's own reading of code 0 (depth_min) on request.
    import_lerobot(tmp_path / "ds", tmp_path / "lr.zarr", depth_unit="m", code0_invalid=False)
    lr = EpisodeStore(tmp_path / "lr.zarr").episode(0, images=True)["depths"]["front"]
    np.testing.assert_allclose(lr[~valid], quant["min"], rtol=1e-6)
    np.testing.assert_array_equal(lr[valid], got[valid])


@pytest.mark.parametrize("unit", ["mm", "m"])
def test_tiff_depth_frames_uint16_mm_and_float32_m(tmp_path, unit):
    _, _, wrist = write_v30_depth(tmp_path / "ds", {"min": 0.01, "max": 10.0, "shift": 3.5, "log": True}, tiff=unit)
    import_lerobot(tmp_path / "ds", tmp_path / "s.zarr", depth_unit="m")
    got = EpisodeStore(tmp_path / "s.zarr").episode(0, images=True)["depths"]["wrist"]
    want = wrist.astype(np.float32) / (1000.0 if unit == "mm" else 1.0)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)  # TIFF is lossless


def test_missing_quantisation_metadata_is_an_error_that_says_how_to_pass_it(tmp_path):
    depths, _, _ = write_v30_depth(tmp_path / "ds", {"min": 0.1, "max": 4.0, "shift": 0.5, "log": True,
                                                     "persist": False})
    with pytest.raises(ValueError, match=r"no video\.depth_min, video\.depth_max, video\.shift, video\.use_log.*"
                                         r"--depth-quant"):
        import_lerobot(tmp_path / "ds", tmp_path / "a.zarr")
    assert not (tmp_path / "a.zarr" / "frames").exists()  # refused before writing anything
    import_lerobot(tmp_path / "ds", tmp_path / "b.zarr", depth_unit="m",
                   depth_quantization=DepthQuantization.parse("0.1,4,0.5,log"))
    got = EpisodeStore(tmp_path / "b.zarr").episode(0, images=True)["depths"]["front"]
    valid = got > 0
    assert valid.mean() > 0.98
    assert np.all(np.abs(got - depths)[valid] <= DepthQuantization(0.1, 4.0, 0.5).step_m(depths)[valid])


def test_unknown_pixel_format_and_missing_camera_are_errors(tmp_path):
    q = {"min": 0.01, "max": 10.0, "shift": 3.5, "log": True}
    write_v30_depth(tmp_path / "a", q, pix_fmt="yuv420p")
    with pytest.raises(ValueError, match=r"8-bit video \(yuv420p\).*--depth-scale"):
        import_lerobot(tmp_path / "a", tmp_path / "a.zarr")
    write_v30_depth(tmp_path / "b", q, pix_fmt="gray10le")
    with pytest.raises(ValueError, match=r"pixel format 'gray10le'.*12-bit"):
        import_lerobot(tmp_path / "b", tmp_path / "b.zarr")
    write_v30_depth(tmp_path / "c", q, cam_params=False)
    with pytest.raises(ValueError, match=r"depth cameras \['front'\].*no intrinsics/extrinsics.*--camera-file"):
        import_lerobot(tmp_path / "c", tmp_path / "c.zarr")
    out = import_lerobot(tmp_path / "c", tmp_path / "c2.zarr", intrinsics={"front": K}, extrinsics={"front": T})
    assert out["camera_params"] == {"front": "argument"}
    with pytest.raises(ValueError, match="MIN,MAX,SHIFT"):
        DepthQuantization.parse("0.1,4,log")


def test_quantisation_matches_lerobot_codes_and_round_trips():
    """pointact's encoder gives LeRobot's codes (up to float32 ties) and decodes within half a step."""
    d = np.concatenate([np.geomspace(0.01, 10.0, 5000), [0.0, 12.0]]).astype(np.float32)
    for q in (DepthQuantization(), DepthQuantization(0.2, 2.5, 3.5, use_log=False)):
        ours = q.quantize(d, reserve_code0=False).astype(int)
        theirs = lerobot_codes(d, q.depth_min_m, q.depth_max_m, q.shift_m, q.use_log).astype(int)
        theirs[d == 0] = 0
        assert np.abs(ours - theirs).max() <= 1 and (ours != theirs).mean() < 1e-3
        back = q.dequantize(ours)
        inside = (d >= q.depth_min_m) & (d <= q.depth_max_m) & (ours > 0)
        assert np.all(np.abs(back - d)[inside] <= 0.5 * q.step_m(d)[inside] + 2e-6 * d[inside])
        assert back[-1] == np.float32(q.depth_max_m) and back[-2] == 0  # saturated / invalid


def test_v21_layout_with_12bit_depth(tmp_path):
    """The same depth stream in the v2.1 layout (per-episode parquet and mp4, jsonl metadata)."""
    q = {"min": 0.1, "max": 4.0, "shift": 0.5, "log": True}
    v3 = tmp_path / "v3"
    depths, codes, _ = write_v30_depth(v3, q)
    root = tmp_path / "v21"
    info = json.loads((v3 / "meta/info.json").read_text())
    info.update(codebase_version="v2.1", data_path="data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
                video_path="videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4")
    (root / "meta").mkdir(parents=True)
    (root / "meta/info.json").write_text(json.dumps(info))
    (root / "meta/tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": "stack the cups"}))
    (root / "meta/episodes.jsonl").write_text(json.dumps({"episode_index": 0, "tasks": ["stack the cups"], "length": N}))
    (root / "data/chunk-000").mkdir(parents=True)
    pq.write_table(pq.read_table(v3 / "data/chunk-000/file-000.parquet"), root / "data/chunk-000/episode_000000.parquet")
    _write_depth_mp4(root / "videos/chunk-000/observation.images.front_depth/episode_000000.mp4", codes)
    import_lerobot(root, tmp_path / "s.zarr", depth_unit="m")
    got = EpisodeStore(tmp_path / "s.zarr").episode(0, images=True)["depths"]["front"]
    valid = codes > 0
    step = DepthQuantization(0.1, 4.0, 0.5).step_m(depths)
    assert np.all(np.abs(got - depths)[valid] <= 0.5 * step[valid] + 2e-6 * depths[valid] + 1e-7)
