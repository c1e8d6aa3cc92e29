"""Export an episode store as a LeRobot v3.0 dataset (the layout ``pointact.data.lerobot`` imports).

Written with pyarrow and PyAV (no ``lerobot`` package)::

    OUT/meta/info.json                                   codebase_version v3.0, fps, features, paths
    OUT/meta/tasks.parquet                               task_index + task (pandas index, as LeRobot writes it)
    OUT/meta/episodes/chunk-000/file-000.parquet         one row per episode: tasks, length, frame range,
                                                         data / video file and time range per camera
    OUT/meta/stats.json                                  min / max / mean / std / count / q01..q99 per feature
    OUT/data/chunk-CCC/file-FFF.parquet                  observation.state, action (lists); timestamp, frame_index,
                                                         episode_index, index, task_index, next.success (scalars)
    OUT/videos/observation.images.<cam>/chunk-CCC/file-FFF.mp4        RGB
    OUT/videos/observation.images.<cam>_depth/chunk-CCC/file-FFF.mp4  depth, LeRobot's 12-bit encoding

Columns and metadata as LeRobot writes them: a feature of shape ``[1]`` is a scalar column (LeRobot's
``datasets`` schema casts it to a scalar ``Value``), wider ones are lists. RGB: ``av1`` by default
(LeRobot's own encoder settings: libsvtav1, yuv420p, crf 30; lossy, played by LeRobot and browsers),
``hevc-lossless`` (HEVC on planar RGB, x265 lossless: bit-exact) or ``h264``. Depth: LeRobot's
``DepthEncoderConfig`` defaults (HEVC ``gray12le`` lossless) with the quantisation of
:class:`~pointact.data.lerobot_depth.DepthQuantization`, persisted as ``video.depth_min`` ... and
``is_depth_map`` / ``video.is_depth_map`` in the depth feature's ``info``. Every video has a keyframe
every 2 frames (LeRobot's ``g = 2``). Each camera's ``K_cam`` (3x3) and ``T_world_cam``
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
from pointact.data.lerobot_depth import VIDEO_CODECS, DepthQuantization, VideoWriter, video_feature_info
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
        rgb_codec: ``"av1"`` (LeRobot's default; lossy yuv420p, even image sizes), ``"hevc-lossless"``
            (bit-exact) or ``"h264"`` (lossy yuv420p).
        depth: quantisation of the 12-bit depth streams (metres; LeRobot's defaults).
        episodes: store episode indices to export (``None`` = all), renumbered 0..E-1.
        robot_type: ``info.json`` ``robot_type`` (default the store's ``metadata.env``).
        episodes_per_file: episodes per data / video file (LeRobot v3 files hold many episodes).
        chunks_size: files per ``chunk-CCC`` folder.
        overwrite: replace an existing ``OUT`` (else an existing non-empty ``OUT`` is an error).
        stats_frames: at most this many evenly spaced frames per episode enter the image / depth stats.
    """

    rgb_codec: str = "av1"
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


@dataclass
class _Plan:
    """What is exported: the store, the episodes (store indices, in order), cameras, tasks and feature keys."""

    store: EpisodeStore
    out: Path
    cfg: LeRobotExportConfig
    fps: int
    episodes: list[int]
    cams: list[str]
    depth_cams: list[str]
    K: dict[str, np.ndarray]  # per camera (F, 3, 3) over the exported frames
    T: dict[str, np.ndarray]  # per camera (F, 4, 4)
    moving: list[str]  # cameras whose K / T change: per-frame columns
    frames_sel: np.ndarray  # (F,) store frame indices of the exported frames
    tasks: list[str]

    @property
    def rgb_key(self) -> dict[str, str]:
        return {c: f"observation.images.{c}" for c in self.cams}

    @property
    def depth_key(self) -> dict[str, str]:
        return {c: f"observation.images.{c}_depth" for c in self.depth_cams}

    @property
    def video_keys(self) -> list[str]:
        return [*self.rgb_key.values(), *self.depth_key.values()]

    def hw(self, cam: str) -> tuple[int, int]:
        return tuple(self.store.metadata.image_hw[cam])

    def cam_info(self, cam: str) -> dict[str, Any]:
        """The first frame's ``camera.K_cam`` / ``camera.T_world_cam`` for a feature's ``info`` (none if NaN)."""
        k0, t0 = self.K[cam][0], self.T[cam][0]
        if not (np.isfinite(k0).all() and np.isfinite(t0).all()):
            return {}
        return {K_INFO_KEY: k0.astype(float).tolist(), T_INFO_KEY: t0.astype(float).tolist()}


def _plan(store_path: str | os.PathLike, out_dir: str | os.PathLike, cfg: LeRobotExportConfig) -> _Plan:
    """Check the store and the selection, clear ``out_dir`` (with ``overwrite``) and gather the camera parameters."""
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
    eps = list(range(store.num_episodes)) if cfg.episodes is None else [int(e) for e in cfg.episodes]
    bad = [e for e in eps if not 0 <= e < store.num_episodes]
    if bad or not eps:
        raise ValueError(f"episodes {bad or eps} are not in the store {store.path} ({store.num_episodes} episodes)")
    cams = list(md.cameras)
    frames_sel = np.concatenate([np.arange(store.episode_starts[e], store.episode_starts[e] + store.episode_lengths[e])
                                 for e in eps])
    K = {c: store.lowdim(f"K_cam/{c}")[frames_sel] for c in cams}
    T = {c: store.lowdim(f"T_world_cam/{c}")[frames_sel] for c in cams}
    moving = [c for c in cams if not (np.array_equal(K[c], np.broadcast_to(K[c][:1], K[c].shape), equal_nan=True)
                                      and np.array_equal(T[c], np.broadcast_to(T[c][:1], T[c].shape), equal_nan=True))]
    tasks = list(dict.fromkeys(store.instructions[e] for e in eps))
    return _Plan(store, out, cfg, round(fps), eps, cams, list(md.has_depth), K, T, moving, frames_sel, tasks)


class _Files:
    """The data / video files being written: one parquet file and one mp4 per video key, for up to
    ``episodes_per_file`` episodes; :meth:`start_episode` opens the next files when an episode needs them."""

    def __init__(self, plan: _Plan):
        self.plan = plan
        self.current: tuple[int, int] | None = None  # (chunk_index, file_index)
        self.frame0 = 0  # frames already in the current files
        self.writers: dict[str, VideoWriter] = {}
        self.tables: list[Any] = []

    def start_episode(self, new_e: int) -> tuple[int, int]:
        cfg = self.plan.cfg
        slot = new_e // cfg.episodes_per_file
        file_id = (slot // cfg.chunks_size, slot % cfg.chunks_size)
        if file_id != self.current:
            self.flush()
            self.current, self.frame0 = file_id, 0
            plan = self.plan
            for c in plan.cams:
                h, w = plan.hw(c)
                streams = [(plan.rgb_key[c], cfg.rgb_codec)]
                if c in plan.depth_key:
                    streams.append((plan.depth_key[c], "depth"))
                for key, codec in streams:
                    path = plan.out / VIDEO_PATH.format(video_key=key, chunk_index=file_id[0], file_index=file_id[1])
                    self.writers[key] = VideoWriter(path, plan.fps, w, h, codec)
        return file_id

    def flush(self) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        if self.current is None:
            return
        path = self.plan.out / DATA_PATH.format(chunk_index=self.current[0], file_index=self.current[1])
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.concat_tables(self.tables), path)
        self.tables.clear()
        for w in self.writers.values():
            w.close()
        self.writers.clear()


class _Stats:
    """``meta/stats.json``: low-dimensional features over every frame, pixels over ``stats_frames`` per episode."""

    LOWDIM = ("observation.state", "action", "timestamp", "frame_index", "episode_index", "index", "task_index")

    def __init__(self, video_keys: list[str]):
        self.low: dict[str, list[np.ndarray]] = {k: [] for k in self.LOWDIM}
        self.pixels: dict[str, list[np.ndarray]] = {k: [] for k in video_keys}
        self.saturated = self.valid_depth = 0

    def add_lowdim(self, key: str, values: np.ndarray) -> None:
        values = np.asarray(values)
        self.low[key].append(values.reshape(len(values), -1))

    def add_pixels(self, key: str, samples: np.ndarray) -> None:
        """``samples (..., C)`` values in the feature's unit ([0, 1] RGB, metres depth)."""
        self.pixels[key].append(samples.reshape(-1, samples.shape[-1]))

    def count_depth(self, depth_m: np.ndarray, q: DepthQuantization) -> None:
        valid = depth_m > 0
        self.saturated += int(((depth_m < q.depth_min_m) | (depth_m > q.depth_max_m))[valid].sum())
        self.valid_depth += int(valid.sum())

    @property
    def saturated_fraction(self) -> float:
        return self.saturated / self.valid_depth if self.valid_depth else 0.0

    def result(self) -> dict[str, Any]:
        stats = {k: _stats(np.concatenate(v)) for k, v in self.low.items()}
        stats.update({k: _image_stats(np.concatenate(v)) for k, v in self.pixels.items()})
        return stats


def _write_episode(plan: _Plan, files: _Files, stats: _Stats, new_e: int, e: int, global_index: int) -> dict[str, Any]:
    """Episode ``e`` of the store as dataset episode ``new_e``: its videos, data rows and stats; returns its
    ``meta/episodes`` row."""
    import pyarrow as pa

    cfg = plan.cfg
    file_id = files.start_episode(new_e)
    ep = plan.store.episode(e, images=True)
    n = int(ep["length"])
    stat_idx = np.unique(np.linspace(0, n - 1, min(n, cfg.stats_frames)).round().astype(int))
    for c in plan.cams:
        files.writers[plan.rgb_key[c]].write(ep["images"][c])
        stats.add_pixels(plan.rgb_key[c], ep["images"][c][stat_idx, ::4, ::4] / 255.0)
        if c in plan.depth_key:
            d = ep["depths"][c]
            stats.count_depth(d, cfg.depth)
            files.writers[plan.depth_key[c]].write(cfg.depth.quantize(d))
            stats.add_pixels(plan.depth_key[c], d[stat_idx, ::4, ::4, None])
    task_index = plan.tasks.index(plan.store.instructions[e])
    frame_index = np.arange(n, dtype=np.int64)
    scalars = {"timestamp": (frame_index / plan.fps).astype(np.float32), "frame_index": frame_index,
               "episode_index": np.full(n, new_e, np.int64),
               "index": np.arange(global_index, global_index + n, dtype=np.int64),
               "task_index": np.full(n, task_index, np.int64)}
    success = np.zeros(n, bool)
    success[-1] = bool(ep["success"])
    cols: dict[str, Any] = {
        "observation.state": pa.array(list(ep["state"].astype(np.float32)), pa.list_(pa.float32())),
        "action": pa.array(list(ep["action"].astype(np.float32)), pa.list_(pa.float32())),
        **{k: pa.array(v) for k, v in scalars.items()},
        "next.success": pa.array(success, pa.bool_()),  # shape [1]: a scalar column, as LeRobot writes it
    }
    a = int(np.searchsorted(plan.frames_sel, ep["start"]))
    for c in plan.moving:
        cols[CAMERA_COLUMN.format(cam=c, param="K_cam")] = pa.array(
            list(plan.K[c][a : a + n].reshape(n, 9)), pa.list_(pa.float32()))
        cols[CAMERA_COLUMN.format(cam=c, param="T_world_cam")] = pa.array(
            list(plan.T[c][a : a + n].reshape(n, 16)), pa.list_(pa.float32()))
    files.tables.append(pa.table(cols))
    stats.add_lowdim("observation.state", ep["state"])
    stats.add_lowdim("action", ep["action"])
    for k, v in scalars.items():
        stats.add_lowdim(k, v)
    row: dict[str, Any] = {
        "episode_index": new_e, "tasks": [plan.store.instructions[e]], "length": n,
        "data/chunk_index": file_id[0], "data/file_index": file_id[1],
        "dataset_from_index": global_index, "dataset_to_index": global_index + n,
        "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
        "pointact/task": ep["task"], "pointact/seed": int(ep["seed"]), "pointact/success": bool(ep["success"]),
    }
    for k in plan.video_keys:
        row[f"videos/{k}/chunk_index"], row[f"videos/{k}/file_index"] = file_id
        row[f"videos/{k}/from_timestamp"] = files.frame0 / plan.fps
        row[f"videos/{k}/to_timestamp"] = (files.frame0 + n) / plan.fps
    files.frame0 += n
    return row


def _features(plan: _Plan) -> dict[str, dict[str, Any]]:
    """``info.json`` ``features``: state, action, one video per camera (and depth camera), the per-frame
    camera columns of moving cameras, and the scalars (shape ``[1]``)."""
    md = plan.store.metadata
    S, A = md.state_dim, md.action_dim
    features: dict[str, dict[str, Any]] = {
        "observation.state": {"dtype": "float32", "shape": [S], "names": _names(md.state_space, S, "state"),
                              "info": {"description": md.state_space}},
        "action": {"dtype": "float32", "shape": [A], "names": _names(md.action_space, A, "action"),
                   "info": {"description": md.action_space}},
    }
    for c in plan.cams:
        h, w = plan.hw(c)
        features[plan.rgb_key[c]] = {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                                     "info": {**video_feature_info(plan.cfg.rgb_codec, w, h, plan.fps),
                                              **plan.cam_info(c)}}
        if c in plan.depth_key:
            features[plan.depth_key[c]] = {
                "dtype": "video", "shape": [h, w, 1], "names": ["height", "width", "channels"],
                "info": {**video_feature_info("depth", w, h, plan.fps), **plan.cfg.depth.to_feature_info(),
                         "depth_unit": "m", **plan.cam_info(c)}}
    for c in plan.moving:
        features[CAMERA_COLUMN.format(cam=c, param="K_cam")] = {"dtype": "float32", "shape": [9], "names": None}
        features[CAMERA_COLUMN.format(cam=c, param="T_world_cam")] = {"dtype": "float32", "shape": [16],
                                                                       "names": None}
    features["next.success"] = {"dtype": "bool", "shape": [1], "names": None}
    for k, dt in (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"), ("index", "int64"),
                  ("task_index", "int64")):
        features[k] = {"dtype": dt, "shape": [1], "names": None}
    return features


def _write_metadata(plan: _Plan, episode_rows: list[dict[str, Any]], stats: dict[str, Any]) -> None:
    """``meta/info.json``, ``meta/tasks.parquet``, ``meta/episodes/...`` and ``meta/stats.json``."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    cfg, out = plan.cfg, plan.out
    n_eps, n_frames = len(episode_rows), sum(r["length"] for r in episode_rows)
    info = {
        "codebase_version": "v3.0", "robot_type": cfg.robot_type or plan.store.metadata.env or None,
        "total_episodes": n_eps, "total_frames": n_frames, "total_tasks": len(plan.tasks),
        "chunks_size": cfg.chunks_size, "data_files_size_in_mb": 100, "video_files_size_in_mb": 200, "fps": plan.fps,
        "splits": {"train": f"0:{n_eps}"}, "data_path": DATA_PATH, "video_path": VIDEO_PATH,
        "features": _features(plan),
    }
    (out / "meta" / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
    (out / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    pq.write_table(_tasks_table(plan.tasks), out / "meta" / "tasks.parquet")
    pq.write_table(pa.Table.from_pylist(episode_rows), out / EPISODES_PATH)
    (out / "meta" / "stats.json").write_text(json.dumps(stats, indent=4))


def export_lerobot(store_path: str | os.PathLike, out_dir: str | os.PathLike,
                   cfg: LeRobotExportConfig | None = None) -> dict[str, Any]:
    """Write the episode store ``store_path`` as a LeRobot v3.0 dataset in ``out_dir``.

    Returns ``{"out", "episodes", "frames", "cameras", "depth_cameras", "tasks", "per_frame_camera_params",
    "depth_saturated_fraction"}``.
    """
    plan = _plan(store_path, out_dir, cfg or LeRobotExportConfig())
    files, stats = _Files(plan), _Stats(plan.video_keys)
    episode_rows: list[dict[str, Any]] = []
    global_index = 0
    for new_e, e in enumerate(plan.episodes):
        episode_rows.append(_write_episode(plan, files, stats, new_e, e, global_index))
        global_index += episode_rows[-1]["length"]
    files.flush()
    _write_metadata(plan, episode_rows, stats.result())
    frac, depth = stats.saturated_fraction, plan.cfg.depth
    if frac > 0:
        logger.warning("%.2f%% of valid depth pixels lie outside [%g, %g] m and were clipped; widen --depth-min/--depth-max",
                       100 * frac, depth.depth_min_m, depth.depth_max_m)
    logger.info("exported %d episodes / %d frames of %s to %s (LeRobot v3.0)", len(plan.episodes), global_index,
                plan.store.path, plan.out)
    return {"out": str(plan.out), "episodes": len(plan.episodes), "frames": global_index, "cameras": plan.cams,
            "depth_cameras": plan.depth_cams, "tasks": len(plan.tasks), "per_frame_camera_params": plan.moving,
            "depth_saturated_fraction": frac}
