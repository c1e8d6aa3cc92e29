"""Export an episode store as a LeRobot v3.0 dataset (the layout ``pointact.data.lerobot`` imports).

Written with pyarrow and PyAV (no ``lerobot`` package)::

    OUT/meta/info.json                                   codebase_version v3.0, fps, features, paths
    OUT/meta/tasks.parquet                               task_index + task (pandas index, as LeRobot writes it)
    OUT/meta/episodes/chunk-000/file-000.parquet         one row per episode: tasks, length, frame range,
                                                         data / video file and time range per camera
    OUT/meta/stats.json                                  min / max / mean / std / count / q01..q99 per feature
    OUT/data/chunk-CCC/file-FFF.parquet                  observation.state, action, timestamp, frame_index,
                                                         episode_index, index, task_index, next.success
    OUT/videos/observation.images.<cam>/chunk-CCC/file-FFF.mp4        RGB
    OUT/videos/observation.images.<cam>_depth/chunk-CCC/file-FFF.mp4  depth, LeRobot's 12-bit encoding

RGB: ``hevc-lossless`` (HEVC on planar RGB, x265 lossless: bit-exact) by default, or ``h264`` /
``av1`` (yuv420p, lossy, smaller, playable in browsers). Depth: LeRobot's ``DepthEncoderConfig``
defaults (HEVC ``gray12le`` lossless) with the quantisation of
:class:`~pointact.data.lerobot_depth.DepthQuantization`, persisted as ``video.depth_min`` ... and
``is_depth_map`` in the depth feature's ``info``. Each camera's ``K_cam`` (3x3) and ``T_world_cam``
(4x4, camera -> world, OpenCV) go into its features' ``info`` as ``camera.K_cam`` /
``camera.T_world_cam``; when they change over the store (moving cameras) they are also per-frame
columns ``observation.cameras.<cam>.K_cam`` (9 floats, row-major) / ``.T_world_cam`` (16).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pointact.data.lerobot import CAMERA_COLUMN, K_INFO_KEY, T_INFO_KEY
from pointact.data.lerobot_depth import VIDEO_CODECS, DepthQuantization, VideoWriter
from pointact.data.store import EpisodeStore

logger = logging.getLogger(__name__)

__all__ = ["LeRobotExportConfig", "export_lerobot"]

DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
_QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)


@dataclass
class LeRobotExportConfig:
    """How an episode store becomes a LeRobot v3.0 dataset.

    Attributes:
        rgb_codec: ``"hevc-lossless"`` (bit-exact), ``"h264"`` or ``"av1"`` (lossy yuv420p).
        depth: quantisation of the 12-bit depth streams (metres; LeRobot's defaults).
        episodes: store episode indices to export (``None`` = all), renumbered 0..E-1.
        robot_type: ``info.json`` ``robot_type`` (default the store's ``metadata.env``).
        episodes_per_file: episodes per data / video file (LeRobot v3 files hold many episodes).
        chunks_size: files per ``chunk-CCC`` folder.
        overwrite: replace an existing ``OUT`` (else an existing non-empty ``OUT`` is an error).
        stats_frames: at most this many evenly spaced frames per episode enter the image / depth stats.
    """

    rgb_codec: str = "hevc-lossless"
    depth: DepthQuantization = field(default_factory=DepthQuantization)
    episodes: tuple[int, ...] | None = None
    robot_type: str | None = None
    episodes_per_file: int = 1000
    chunks_size: int = 1000
    overwrite: bool = False
    stats_frames: int = 8

    def __post_init__(self) -> None:
        rgb = [k for k in VIDEO_CODECS if k != "depth"]
        if self.rgb_codec not in rgb:
            raise ValueError(f"rgb_codec must be one of {rgb}, got {self.rgb_codec!r}")
        if self.episodes_per_file < 1 or self.chunks_size < 1:
            raise ValueError(f"episodes_per_file and chunks_size must be >= 1, got {self.episodes_per_file} and "
                             f"{self.chunks_size}")
        if self.stats_frames < 1:
            raise ValueError(f"stats_frames must be >= 1, got {self.stats_frames}")


def _stats(x: np.ndarray) -> dict[str, Any]:
    """LeRobot-style statistics of ``x (N, D)`` over N."""
    x = np.asarray(x, np.float64).reshape(len(x), -1)
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": [len(x)]}
    for q in _QUANTILES:
        out[f"q{round(q * 100):02d}"] = np.quantile(x, q, axis=0)
    return {k: np.asarray(v).tolist() for k, v in out.items()}


def _image_stats(pixels: np.ndarray) -> dict[str, Any]:
    """Per-channel statistics of ``pixels (N, C)`` shaped ``(C, 1, 1)`` like LeRobot's image stats."""
    s = _stats(pixels)
    return {k: (v if k == "count" else [[[c]] for c in v]) for k, v in s.items()}


def _names(space: str, n: int, prefix: str) -> list[str]:
    parts = [p.strip() for p in space.split(",") if p.strip()]
    return parts if len(parts) == n else [f"{prefix}_{i}" for i in range(n)]


def _tasks_table(tasks: list[str]):
    """``meta/tasks.parquet`` as ``pandas.DataFrame({"task_index": ...}, index=Index(tasks, name="task"))``
    writes it (pandas metadata included, so ``pd.read_parquet`` gives the task strings as the index)."""
    import pyarrow as pa

    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())})
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
             "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


def export_lerobot(store_path: str | os.PathLike, out_dir: str | os.PathLike,
                   cfg: LeRobotExportConfig | None = None) -> dict[str, Any]:
    """Write the episode store ``store_path`` as a LeRobot v3.0 dataset in ``out_dir``.

    Returns ``{"out", "episodes", "frames", "cameras", "depth_cameras", "tasks", "per_frame_camera_params",
    "depth_saturated_fraction"}``.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    cfg = cfg or LeRobotExportConfig()
    store = EpisodeStore(store_path)
    md = store.metadata
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()):
        if not cfg.overwrite:
            raise ValueError(f"{out} exists and is not empty; choose a new folder or pass overwrite (--overwrite)")
        shutil.rmtree(out)
    fps = float(md.fps)
    if abs(fps - round(fps)) > 1e-6:
        raise ValueError(f"LeRobot datasets have an integer fps; the store {store.path} has fps {fps}")
    fps_i = round(fps)
    eps = list(range(store.num_episodes)) if cfg.episodes is None else [int(e) for e in cfg.episodes]
    bad = [e for e in eps if not 0 <= e < store.num_episodes]
    if bad or not eps:
        raise ValueError(f"episodes {bad or eps} are not in the store {store.path} ({store.num_episodes} episodes)")
    cams, depth_cams = list(md.cameras), list(md.has_depth)
    S, A = md.state_dim, md.action_dim

    # Static or per-frame camera parameters.
    frames_sel = np.concatenate([np.arange(store.episode_starts[e], store.episode_starts[e] + store.episode_lengths[e])
                                 for e in eps])
    K = {c: store.lowdim(f"K_cam/{c}")[frames_sel] for c in cams}
    T = {c: store.lowdim(f"T_world_cam/{c}")[frames_sel] for c in cams}
    moving = [c for c in cams if not (np.array_equal(K[c], np.broadcast_to(K[c][:1], K[c].shape), equal_nan=True)
                                      and np.array_equal(T[c], np.broadcast_to(T[c][:1], T[c].shape), equal_nan=True))]

    def cam_info(c: str) -> dict[str, Any]:
        k0, t0 = K[c][0], T[c][0]
        if not (np.isfinite(k0).all() and np.isfinite(t0).all()):
            return {}
        return {K_INFO_KEY: k0.astype(float).tolist(), T_INFO_KEY: t0.astype(float).tolist()}

    tasks = list(dict.fromkeys(store.instructions[e] for e in eps))
    task_index = {t: i for i, t in enumerate(tasks)}
    rgb_key = {c: f"observation.images.{c}" for c in cams}
    depth_key = {c: f"observation.images.{c}_depth" for c in depth_cams}
    video_keys = [*rgb_key.values(), *depth_key.values()]

    writers: dict[str, VideoWriter] = {}
    episode_rows: list[dict[str, Any]] = []
    data_tables: list[Any] = []
    pixel_samples: dict[str, list[np.ndarray]] = {k: [] for k in video_keys}
    low: dict[str, list[np.ndarray]] = {"observation.state": [], "action": [], "timestamp": [], "frame_index": [],
                                        "episode_index": [], "index": [], "task_index": []}
    saturated = total_depth = 0
    global_index = 0
    current_file: tuple[int, int] | None = None
    file_frame0 = 0  # frames already in the current data / video files

    def flush_file() -> None:
        if current_file is None:
            return
        ci, fi = current_file
        path = out / DATA_PATH.format(chunk_index=ci, file_index=fi)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.concat_tables(data_tables), path)
        data_tables.clear()
        for w in writers.values():
            w.close()
        writers.clear()

    hw = {c: tuple(md.image_hw[c]) for c in cams}
    for new_e, e in enumerate(eps):
        slot = new_e // cfg.episodes_per_file
        file_id = (slot // cfg.chunks_size, slot % cfg.chunks_size)
        if file_id != current_file:
            flush_file()
            current_file, file_frame0 = file_id, 0
            for c in cams:
                h, w = hw[c]
                writers[rgb_key[c]] = VideoWriter(out / VIDEO_PATH.format(video_key=rgb_key[c], chunk_index=file_id[0],
                                                                          file_index=file_id[1]),
                                                  fps_i, w, h, cfg.rgb_codec)
                if c in depth_key:
                    writers[depth_key[c]] = VideoWriter(
                        out / VIDEO_PATH.format(video_key=depth_key[c], chunk_index=file_id[0], file_index=file_id[1]),
                        fps_i, w, h, "depth")
        ep = store.episode(e, images=True)
        n = int(ep["length"])
        stat_idx = np.unique(np.linspace(0, n - 1, min(n, cfg.stats_frames)).round().astype(int))
        for c in cams:
            writers[rgb_key[c]].write(ep["images"][c])
            pixel_samples[rgb_key[c]].append(ep["images"][c][stat_idx, ::4, ::4].reshape(-1, 3) / 255.0)
            if c in depth_key:
                d = ep["depths"][c]
                codes = cfg.depth.quantize(d)
                valid = d > 0
                saturated += int(((d < cfg.depth.depth_min_m) | (d > cfg.depth.depth_max_m))[valid].sum())
                total_depth += int(valid.sum())
                writers[depth_key[c]].write(codes)
                pixel_samples[depth_key[c]].append(d[stat_idx, ::4, ::4].reshape(-1, 1))
        ti = task_index[store.instructions[e]]
        frame_index = np.arange(n, dtype=np.int64)
        timestamp = (frame_index / fps_i).astype(np.float32)
        index = np.arange(global_index, global_index + n, dtype=np.int64)
        success = np.zeros(n, bool)
        success[-1] = bool(ep["success"])
        cols: dict[str, Any] = {
            "observation.state": pa.array(list(ep["state"].astype(np.float32)), pa.list_(pa.float32())),
            "action": pa.array(list(ep["action"].astype(np.float32)), pa.list_(pa.float32())),
            "timestamp": pa.array(timestamp, pa.float32()),
            "frame_index": pa.array(frame_index, pa.int64()),
            "episode_index": pa.array(np.full(n, new_e, np.int64), pa.int64()),
            "index": pa.array(index, pa.int64()),
            "task_index": pa.array(np.full(n, ti, np.int64), pa.int64()),
            "next.success": pa.array(list(success[:, None]), pa.list_(pa.bool_())),
        }
        a = int(np.searchsorted(frames_sel, ep["start"]))
        for c in moving:
            cols[CAMERA_COLUMN.format(cam=c, param="K_cam")] = pa.array(
                list(K[c][a : a + n].reshape(n, 9)), pa.list_(pa.float32()))
            cols[CAMERA_COLUMN.format(cam=c, param="T_world_cam")] = pa.array(
                list(T[c][a : a + n].reshape(n, 16)), pa.list_(pa.float32()))
        data_tables.append(pa.table(cols))
        for k, v in (("observation.state", ep["state"]), ("action", ep["action"]), ("timestamp", timestamp),
                     ("frame_index", frame_index), ("episode_index", np.full(n, new_e)), ("index", index),
                     ("task_index", np.full(n, ti))):
            low[k].append(np.asarray(v).reshape(n, -1))
        row: dict[str, Any] = {
            "episode_index": new_e, "tasks": [store.instructions[e]], "length": n,
            "data/chunk_index": file_id[0], "data/file_index": file_id[1],
            "dataset_from_index": global_index, "dataset_to_index": global_index + n,
            "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
            "pointact/task": ep["task"], "pointact/seed": int(ep["seed"]), "pointact/success": bool(ep["success"]),
        }
        for k in video_keys:
            row[f"videos/{k}/chunk_index"], row[f"videos/{k}/file_index"] = file_id
            row[f"videos/{k}/from_timestamp"] = file_frame0 / fps_i
            row[f"videos/{k}/to_timestamp"] = (file_frame0 + n) / fps_i
        episode_rows.append(row)
        global_index += n
        file_frame0 += n
    info_by_key = {k: w.feature_info() for k, w in writers.items()}
    flush_file()

    features: dict[str, dict[str, Any]] = {
        "observation.state": {"dtype": "float32", "shape": [S], "names": _names(md.state_space, S, "state"),
                              "info": {"description": md.state_space}},
        "action": {"dtype": "float32", "shape": [A], "names": _names(md.action_space, A, "action"),
                   "info": {"description": md.action_space}},
    }
    for c in cams:
        h, w = hw[c]
        features[rgb_key[c]] = {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                                "info": {**info_by_key[rgb_key[c]], **cam_info(c)}}
        if c in depth_key:
            features[depth_key[c]] = {
                "dtype": "video", "shape": [h, w, 1], "names": ["height", "width", "channels"],
                "info": {**info_by_key[depth_key[c]], **cfg.depth.to_feature_info(), "depth_unit": "m",
                         **cam_info(c)}}
    for c in moving:
        features[CAMERA_COLUMN.format(cam=c, param="K_cam")] = {"dtype": "float32", "shape": [9], "names": None}
        features[CAMERA_COLUMN.format(cam=c, param="T_world_cam")] = {"dtype": "float32", "shape": [16],
                                                                       "names": None}
    features["next.success"] = {"dtype": "bool", "shape": [1], "names": None}
    for k, dt in (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"), ("index", "int64"),
                  ("task_index", "int64")):
        features[k] = {"dtype": dt, "shape": [1], "names": None}

    info = {
        "codebase_version": "v3.0", "robot_type": cfg.robot_type or md.env or None, "total_episodes": len(eps),
        "total_frames": global_index, "total_tasks": len(tasks), "chunks_size": cfg.chunks_size,
        "data_files_size_in_mb": 100, "video_files_size_in_mb": 200, "fps": fps_i,
        "splits": {"train": f"0:{len(eps)}"}, "data_path": DATA_PATH, "video_path": VIDEO_PATH, "features": features,
    }
    (out / "meta" / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
    (out / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    pq.write_table(_tasks_table(tasks), out / "meta" / "tasks.parquet")
    pq.write_table(pa.Table.from_pylist(episode_rows), out / EPISODES_PATH)
    stats = {k: _stats(np.concatenate(v)) for k, v in low.items()}
    stats.update({k: _image_stats(np.concatenate(v)) for k, v in pixel_samples.items()})
    (out / "meta" / "stats.json").write_text(json.dumps(stats, indent=4))
    frac = saturated / total_depth if total_depth else 0.0
    if frac > 0:
        logger.warning("%.2f%% of valid depth pixels lie outside [%g, %g] m and were clipped; widen --depth-min/--depth-max",
                       100 * frac, cfg.depth.depth_min_m, cfg.depth.depth_max_m)
    logger.info("exported %d episodes / %d frames of %s to %s (LeRobot v3.0)", len(eps), global_index, store.path, out)
    return {"out": str(out), "episodes": len(eps), "frames": global_index, "cameras": cams,
            "depth_cameras": depth_cams, "tasks": len(tasks), "per_frame_camera_params": moving,
            "depth_saturated_fraction": frac}
