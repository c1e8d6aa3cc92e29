"""Import LeRobot datasets (format v2.1 and v3.0, as on disk) into a pointact episode store.

Read directly with pyarrow (parquet) and PyAV (mp4) — not the ``lerobot`` package, whose torch pin
conflicts with ours (``tests/data/test_lerobot_package.py`` imports what LeRobot's own code writes). Supported layouts:

- **v2.1**: ``meta/info.json``, ``meta/episodes.jsonl``, ``meta/tasks.jsonl``, one parquet file
  per episode (``data_path`` template with ``episode_chunk`` / ``episode_index``) and one mp4
  per episode and camera (``video_path`` template with ``video_key``).
- **v3.0**: ``meta/info.json``, ``meta/tasks.parquet``, ``meta/episodes/chunk-*/file-*.parquet``
  (per-episode rows with ``dataset_from_index`` / ``dataset_to_index``, ``data/chunk_index``,
  ``data/file_index``, ``videos/<key>/{chunk_index,file_index,from_timestamp}``); data and
  video files hold many episodes each.

Features of dtype ``video`` (mp4) or ``image`` (PNG/TIFF/JPEG bytes in parquet, or a path) become
cameras. Depth features (flagged by LeRobot's metadata, ``info.is_depth_map`` / ``video.is_depth_map``,
or named in ``depth_keys``) are attached to the camera given in ``depth_keys`` (or auto-matched:
``observation.images.top_depth`` -> ``top``)
and read as LeRobot writes them (:mod:`pointact.data.lerobot_depth`): 12-bit ``gray12le`` video
dequantised with the parameters in the feature's metadata, or uint16 (mm) / float32 (m) images.
LeRobot has no standard camera parameters: they come from ``camera.K_cam`` / ``camera.T_world_cam``
in a feature's ``info`` or per-frame ``observation.cameras.<cam>.*`` columns (what ``pointact export
lerobot`` writes), else from ``intrinsics`` / ``extrinsics`` (a camera file on the command line).
"""

from __future__ import annotations

import io
import json
import logging
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pointact.data.lerobot_depth import (
    EIGHT_BIT_FORMATS,
    TWELVE_BIT_FORMATS,
    DepthQuantization,
    is_depth_feature,
    read_video_frames,
)
from pointact.data.store import EpisodeWriter, StoreMetadata
from pointact.registry import require_extra

logger = logging.getLogger(__name__)

__all__ = ["import_lerobot", "read_lerobot_info"]

_IMAGE_PREFIXES = ("observation.images.", "observation.image.", "observation.")


def _deps():
    return require_extra("pyarrow.parquet", "data", "LeRobot import (pyarrow)")


def read_lerobot_info(src_dir: str | os.PathLike) -> dict[str, Any]:
    """``meta/info.json`` of a LeRobot dataset, with ``codebase_version`` checked (v2.x / v3.x)."""
    path = Path(src_dir) / "meta" / "info.json"
    if not path.exists():
        raise ValueError(f"{src_dir} is not a LeRobot dataset: {path} is missing")
    try:
        info = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is not valid JSON: {err}") from err
    version = str(info.get("codebase_version", ""))
    if not version.startswith(("v2", "v3")):
        raise ValueError(f"{path}: codebase_version {version!r} is not supported (v2.1 or v3.0)")
    for key in ("fps", "features"):
        if key not in info:
            raise ValueError(f"{path}: key {key!r} is missing")
    return info


def _camera_name(key: str) -> str:
    for p in _IMAGE_PREFIXES:
        if key.startswith(p) and len(key) > len(p):
            return key[len(p) :]
    return key


def _column(table, key: str, path: Path) -> np.ndarray:
    """A parquet column of scalars or fixed-length (nested) lists -> ``(N,)`` or ``(N, D)`` numpy (an n-D
    feature, which LeRobot writes as nested lists, flattened row-major)."""
    import pyarrow as pa

    if key not in table.column_names:
        raise ValueError(f"{path}: column {key!r} is missing (has {table.column_names})")
    col = table.column(key).combine_chunks()
    n = len(col)

    def is_list(t) -> bool:
        return pa.types.is_list(t) or pa.types.is_fixed_size_list(t) or pa.types.is_large_list(t)

    if not is_list(col.type):
        return col.to_numpy(zero_copy_only=False)
    while is_list(col.type):
        col = col.flatten()
    flat = col.to_numpy(zero_copy_only=False)
    return flat.reshape(n, -1) if n else flat.reshape(0, 0)


def _decode_image_cell(cell: Any, root: Path, key: str) -> np.ndarray:
    from PIL import Image

    if isinstance(cell, Mapping):
        data, rel = cell.get("bytes"), cell.get("path")
    else:
        data, rel = cell, None
    if data is None and rel:
        p = Path(rel) if Path(rel).is_absolute() else root / rel
        data = p.read_bytes()
    if data is None:
        raise ValueError(f"{root}: image feature {key!r} has a row with neither bytes nor path")
    with Image.open(io.BytesIO(data)) as im:
        return np.asarray(im)


class _Source:
    """Episode-level access to a LeRobot dataset of either version."""

    def __init__(self, root: Path, info: dict):
        self.root, self.info = root, info
        self.pq = _deps()
        self.v3 = str(info["codebase_version"]).startswith("v3")
        self.fps = float(info["fps"])
        self.chunks_size = int(info.get("chunks_size", 1000))
        self.tasks = self._read_tasks()
        self.episodes = self._read_episodes()
        self._data_cache: tuple[Path, Any] | None = None

    def _read_tasks(self) -> dict[int, str]:
        if self.v3:
            path = self.root / "meta" / "tasks.parquet"
            if not path.exists():
                raise ValueError(f"{self.root}: meta/tasks.parquet is missing")
            t = self.pq.read_table(path)
            if "task_index" not in t.column_names:
                raise ValueError(f"{path}: column 'task_index' is missing")
            names = [c for c in t.column_names if c != "task_index"]
            text_col = "task" if "task" in names else (names[0] if names else None)
            if text_col is None:
                raise ValueError(f"{path}: no task text column (expected 'task' or the pandas index)")
            return dict(zip(t.column("task_index").to_pylist(), t.column(text_col).to_pylist()))
        path = self.root / "meta" / "tasks.jsonl"
        if not path.exists():
            return {}
        rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        return {int(r["task_index"]): str(r["task"]) for r in rows}

    def _read_episodes(self) -> list[dict]:
        if self.v3:
            files = sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
            if not files:
                raise ValueError(f"{self.root}: no meta/episodes/chunk-*/file-*.parquet files")
            rows: list[dict] = []
            for f in files:
                rows.extend(self.pq.read_table(f).to_pylist())
            return sorted(rows, key=lambda r: int(r["episode_index"]))
        path = self.root / "meta" / "episodes.jsonl"
        if not path.exists():
            raise ValueError(f"{self.root}: meta/episodes.jsonl is missing")
        rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        return sorted(rows, key=lambda r: int(r["episode_index"]))

    def data_table(self, ep: dict) -> tuple[Any, Path]:
        """The parquet rows of episode ``ep`` (pyarrow Table) and the file they came from."""
        e = int(ep["episode_index"])
        if self.v3:
            rel = self.info["data_path"].format(chunk_index=int(ep["data/chunk_index"]),
                                                file_index=int(ep["data/file_index"]))
        else:
            rel = self.info["data_path"].format(episode_chunk=e // self.chunks_size, episode_index=e)
        path = self.root / rel
        if self._data_cache is None or self._data_cache[0] != path:
            if not path.exists():
                raise ValueError(f"{self.root}: data file {rel} of episode {e} is missing")
            self._data_cache = (path, self.pq.read_table(path))
        table = self._data_cache[1]
        if self.v3 or "episode_index" in table.column_names:
            epi = _column(table, "episode_index", path).astype(np.int64)
            table = table.filter(epi == e)
        if "frame_index" in table.column_names:
            order = np.argsort(_column(table, "frame_index", path), kind="stable")
            table = table.take(order)
        return table, path

    def video_location(self, ep: dict, key: str) -> tuple[Path, float]:
        """The mp4 holding feature ``key`` of episode ``ep`` and the episode's start time in it (seconds)."""
        e = int(ep["episode_index"])
        if self.v3:
            rel = self.info["video_path"].format(video_key=key, chunk_index=int(ep[f"videos/{key}/chunk_index"]),
                                                 file_index=int(ep[f"videos/{key}/file_index"]))
            from_s = float(ep.get(f"videos/{key}/from_timestamp", 0.0))
        else:
            rel = self.info["video_path"].format(episode_chunk=e // self.chunks_size, video_key=key,
                                                 episode_index=e)
            from_s = 0.0
        return self.root / rel, from_s

    def video(self, ep: dict, key: str, n: int, kind: str = "rgb") -> np.ndarray:
        """``n`` frames of video feature ``key`` for episode ``ep`` (see :func:`read_video_frames`)."""
        path, from_s = self.video_location(ep, key)
        return read_video_frames(path, from_s, n, self.fps, kind)[0]


#: Per-camera parameters in a feature's ``info`` block (written by ``pointact export lerobot``).
K_INFO_KEY, T_INFO_KEY = "camera.K_cam", "camera.T_world_cam"
#: Per-frame camera parameter columns (moving cameras): ``observation.cameras.<cam>.K_cam`` / ``.T_world_cam``.
CAMERA_COLUMN = "observation.cameras.{cam}.{param}"


def import_lerobot(
    src_dir: str | os.PathLike,
    dst_store: str | os.PathLike,
    *,
    state_key: str = "observation.state",
    action_key: str = "action",
    cameras: Mapping[str, str] | None = None,
    depth_keys: Mapping[str, str] | None = None,
    depth_scale: float | None = None,
    depth_quantization: DepthQuantization | Mapping[str, DepthQuantization] | None = None,
    code0_invalid: bool = True,
    intrinsics: Mapping[str, np.ndarray] | None = None,
    extrinsics: Mapping[str, np.ndarray] | None = None,
    require_camera_params: bool = True,
    episodes: Sequence[int] | None = None,
    depth_unit: str = "mm",
    env: str | None = None,
) -> dict[str, Any]:
    """Append a LeRobot dataset (v2.1 / v3.0 on disk) to the episode store ``dst_store``.

    Depth features are those LeRobot's metadata flags (:func:`~pointact.data.lerobot_depth.is_depth_feature`)
    and those named in ``depth_keys``. They are read as LeRobot writes them: 12-bit video (``gray12le``)
    decoded with the quantisation parameters of its ``features[key]["info"]``
    (:class:`~pointact.data.lerobot_depth.DepthQuantization`); image features (TIFF / PNG in parquet or on
    disk) as uint16 millimetres or float32 metres (the feature's ``info.depth_unit``, else the dtype:
    integer = mm, float = m).

    Camera parameters, first found wins: ``intrinsics`` / ``extrinsics`` given here (a camera file);
    per-frame columns ``observation.cameras.<cam>.K_cam`` / ``.T_world_cam``; ``camera.K_cam`` /
    ``camera.T_world_cam`` in the camera's (RGB or depth) feature ``info``.

    Args:
        src_dir: dataset root (contains ``meta/info.json``).
        dst_store: episode store path (created or appended to).
        state_key / action_key: parquet columns of ``state`` and ``action`` (n-D features are flattened
            row-major to ``(S,)`` / ``(A,)``).
        cameras: ``{lerobot feature key: store camera name}``; default every non-depth
            ``video`` / ``image`` feature, named after the key's last part
            (``observation.images.top`` -> ``top``).
        depth_keys: ``{store camera name: lerobot depth feature key}``; default: each flagged depth
            feature whose name minus ``depth`` matches a camera (``observation.images.top_depth`` -> ``top``).
        depth_scale: metres per stored unit for depth *images* (overrides ``info.depth_unit``) and
            for legacy 8-bit depth *videos* (grey level x scale; required for those).
        depth_quantization: quantisation of 12-bit depth videos whose metadata lacks it (or to
            override it): one for all, or ``{feature key or camera: DepthQuantization}``.
        code0_invalid: decode depth code 0 (what LeRobot makes of depth 0, "no reading") as invalid
            (0) instead of LeRobot's ``depth_min``.
        intrinsics / extrinsics: per store camera ``K_cam (3, 3)`` / ``T_world_cam (4, 4)``.
        require_camera_params: a depth camera without parameters is an error (else it is imported
            with NaN ``K_cam`` / ``T_world_cam`` and ``make_point_cloud`` refuses it).
        episodes: LeRobot episode indices to import (default all).
        depth_unit: how the store keeps depth (``"mm"`` uint16 or ``"m"`` float32).
        env: store ``metadata.env`` (default the dataset's ``robot_type``).

    Returns:
        ``{"episodes": n, "frames": n, "cameras": [...], "depth_cameras": [...], "version": ...,
        "camera_params": {cam: "argument" | "columns" | "metadata" | "none"}}``.
    """
    root = Path(src_dir)
    info = read_lerobot_info(root)
    src = _Source(root, info)
    feats: dict[str, dict] = info["features"]
    visual = {k: f for k, f in feats.items() if f.get("dtype") in ("video", "image")}
    cameras, depth_keys = _select_cameras(root, visual, cameras, depth_keys)
    decoders = {c: _depth_decoder(c, k, visual[k], depth_scale, depth_quantization, code0_invalid)
                for c, k in depth_keys.items()}
    params = _camera_params(root, feats, cameras, depth_keys, intrinsics, extrinsics, require_camera_params)
    metadata = StoreMetadata(
        fps=src.fps,
        env=env if env is not None else str(info.get("robot_type") or "lerobot"),
        cameras=list(cameras.values()),
        has_depth=list(depth_keys),
        depth_unit=depth_unit,
        state_space=_space(feats.get(state_key) or {}),
        action_space=_space(feats.get(action_key) or {}),
        extra={"source": "lerobot", "lerobot_version": str(info["codebase_version"]), "src_dir": str(root),
               "lerobot_features": {c: k for k, c in cameras.items()}, "depth_features": dict(depth_keys),
               "camera_params": params.origin},
    )
    wanted = None if episodes is None else {int(e) for e in episodes}
    n_eps = n_frames = 0
    with EpisodeWriter(dst_store, metadata) as writer:
        for ep in src.episodes:
            if wanted is not None and int(ep["episode_index"]) not in wanted:
                continue
            n = _import_episode(src, ep, writer, state_key, action_key, cameras, visual, decoders, params)
            n_eps, n_frames = n_eps + (n > 0), n_frames + n
    logger.info("imported %d episodes / %d frames from %s into %s", n_eps, n_frames, root, dst_store)
    return {"episodes": n_eps, "frames": n_frames, "cameras": list(cameras.values()),
            "depth_cameras": list(depth_keys), "version": str(info["codebase_version"]), "camera_params": params.origin}


def _select_cameras(root: Path, visual: dict[str, dict], cameras: Mapping[str, str] | None,
                    depth_keys: Mapping[str, str] | None) -> tuple[dict[str, str], dict[str, str]]:
    """``{feature key: camera}`` of the RGB cameras and ``{camera: depth feature key}``, defaults filled in and
    checked against the dataset's image / video features ``visual``."""
    named_depth = set((depth_keys or {}).values())
    depth_feats = {k for k in visual if is_depth_feature(visual[k])} | named_depth
    if cameras is None:
        cameras = {k: _camera_name(k) for k in visual if k not in depth_feats}
        for k in cameras:
            if "depth" in k.lower():
                logger.warning("feature %r is named like depth but its metadata does not flag it (info.is_depth_map); "
                               "imported as an RGB camera. If it is depth, name it: --depth-key CAM=%s", k, k)
    unknown = [k for k in cameras if k not in visual]
    if unknown:
        raise ValueError(f"cameras {unknown} are not image/video features of {root}; it has {sorted(visual)}")
    if depth_keys is None:
        depth_keys = {}
        for k in sorted(depth_feats):
            stem = _camera_name(k).lower().replace("depth", "").strip("._-")
            match = [c for c in cameras.values() if c.lower() == stem]
            if match:
                depth_keys[match[0]] = k
            else:
                logger.warning("depth feature %r matches no camera; pass depth_keys={camera: %r}", k, k)
    bad = {c: k for c, k in depth_keys.items() if c not in cameras.values() or k not in visual}
    if bad:
        raise ValueError(f"depth_keys {bad}: cameras must be among {sorted(cameras.values())} and keys among "
                         f"the dataset's image/video features {sorted(visual)}")
    return dict(cameras), dict(depth_keys)


@dataclass
class _CameraParams:
    """Per store camera: static ``K (3, 3)`` / ``T (4, 4)`` (NaN when unknown) and where they come from
    (``"argument" | "columns" | "metadata" | "none"``; ``"columns"``: per-frame parquet columns)."""

    K: dict[str, np.ndarray]
    T: dict[str, np.ndarray]
    origin: dict[str, str]


def _camera_params(root: Path, feats: dict[str, dict], cameras: dict[str, str], depth_keys: dict[str, str],
                   intrinsics: Mapping[str, np.ndarray] | None, extrinsics: Mapping[str, np.ndarray] | None,
                   require: bool) -> _CameraParams:
    """Camera parameters: argument > per-frame columns > feature metadata; a depth camera without any is an
    error when ``require``."""
    nan_k, nan_t = np.full((3, 3), np.nan, np.float32), np.full((4, 4), np.nan, np.float32)
    rgb_key = {c: k for k, c in cameras.items()}
    params = _CameraParams({}, {}, {})
    for c in cameras.values():
        infos = [feats[rgb_key[c]].get("info") or {}, *([feats[depth_keys[c]].get("info") or {}]
                                                          if c in depth_keys else [])]
        k_meta = next((i[K_INFO_KEY] for i in infos if i.get(K_INFO_KEY) is not None), None)
        t_meta = next((i[T_INFO_KEY] for i in infos if i.get(T_INFO_KEY) is not None), None)
        has_cols = all(CAMERA_COLUMN.format(cam=c, param=p) in feats for p in ("K_cam", "T_world_cam"))
        if c in (intrinsics or {}) or c in (extrinsics or {}):
            params.origin[c] = "argument"
        elif has_cols:
            params.origin[c] = "columns"
        else:
            params.origin[c] = "metadata" if k_meta is not None and t_meta is not None else "none"
        params.K[c] = np.asarray((intrinsics or {}).get(c, k_meta if k_meta is not None else nan_k), np.float32)
        params.T[c] = np.asarray((extrinsics or {}).get(c, t_meta if t_meta is not None else nan_t), np.float32)
        if params.K[c].shape != (3, 3) or params.T[c].shape != (4, 4):
            raise ValueError(f"camera {c!r}: intrinsics must be (3, 3) and extrinsics (4, 4), got "
                             f"{params.K[c].shape} and {params.T[c].shape}")
    missing = [c for c in depth_keys if params.origin[c] == "none" or (
        params.origin[c] != "columns" and not (np.isfinite(params.K[c]).all() and np.isfinite(params.T[c]).all()))]
    if missing and require:
        raise ValueError(
            f"depth cameras {missing} of {root} have no intrinsics/extrinsics: the dataset's metadata has no "
            f"{K_INFO_KEY!r} / {T_INFO_KEY!r} in their features' info (nor per-frame "
            f"{CAMERA_COLUMN.format(cam='<cam>', param='K_cam')} columns), so no point cloud can be made. Pass a "
            "camera file: `pointact import lerobot SRC --out STORE --camera-file cams.json` with "
            '{"<cam>": {"K_cam": [[fx,0,cx],[0,fy,cy],[0,0,1]], "T_world_cam": 4x4 camera->world (OpenCV)}}, '
            "or intrinsics= / extrinsics= in Python; `--no-camera-params` imports them without"
        )
    if missing:
        logger.warning("depth cameras %s have no intrinsics/extrinsics: their point clouds cannot be made", missing)
    return params


def _import_episode(src: _Source, ep: dict, writer: EpisodeWriter, state_key: str, action_key: str,
                    cameras: dict[str, str], visual: dict[str, dict], decoders: dict, params: _CameraParams) -> int:
    """Episode ``ep`` of ``src`` appended to ``writer``; returns its frame count (0: empty, skipped)."""
    e = int(ep["episode_index"])
    table, path = src.data_table(ep)
    n = table.num_rows
    if n == 0:
        logger.warning("episode %d has no frames in %s; skipped", e, path)
        return 0
    action = _column(table, action_key, path).astype(np.float32).reshape(n, -1)
    state = (_column(table, state_key, path).astype(np.float32).reshape(n, -1)
             if state_key in table.column_names else np.zeros((n, 0), np.float32))
    images = {name: _visual(src, ep, table, key, visual[key], n, path) for key, name in cameras.items()}
    depths = {cam: decode(src, ep, table, n, path) for cam, decode in decoders.items()}
    for name, im in images.items():
        if im.ndim == 3:  # grey images -> RGB
            images[name] = np.repeat(im[..., None], 3, axis=-1)
        images[name] = images[name].astype(np.uint8)
    cam_names = list(cameras.values())
    Ks = {c: np.broadcast_to(params.K[c], (n, 3, 3)) for c in cam_names}
    Ts = {c: np.broadcast_to(params.T[c], (n, 4, 4)) for c in cam_names}
    for c in cam_names:
        if params.origin[c] == "columns":
            Ks[c] = _column(table, CAMERA_COLUMN.format(cam=c, param="K_cam"), path).reshape(n, 3, 3)
            Ts[c] = _column(table, CAMERA_COLUMN.format(cam=c, param="T_world_cam"), path).reshape(n, 4, 4)
    instruction = _instruction(src, ep, table, path)
    success = bool(ep.get("pointact/success", True))
    if "next.success" in table.column_names:  # a scalar column (LeRobot) or a one-element list
        success = bool(_column(table, "next.success", path).reshape(n, -1)[-1, 0])
    frames = [
        {"images": {c: images[c][t] for c in cam_names}, "depths": {c: depths[c][t] for c in depths},
         "K_cam": {c: Ks[c][t] for c in cam_names}, "T_world_cam": {c: Ts[c][t] for c in cam_names},
         "state": state[t]}
        for t in range(n)
    ]
    seed = ep.get("pointact/seed")
    writer.add_episode(frames, action, instruction, success=success, task=str(ep.get("pointact/task") or instruction),
                       seed=None if seed is None or int(seed) < 0 else int(seed), info={"lerobot_episode_index": e})
    return n


def _depth_decoder(cam: str, key: str, feat: dict, depth_scale: float | None,
                   quant: DepthQuantization | Mapping[str, DepthQuantization] | None, code0_invalid: bool):
    """A function ``(src, ep, table, n, path) -> float32 (n, H, W) metres`` for depth feature ``key``.

    Checks the metadata up front, so a dataset missing its quantisation fails before anything is written.
    """
    info = feat.get("info") or {}
    if feat.get("dtype") == "video":
        pix_fmt = str(info.get("video.pix_fmt") or "")
        if pix_fmt in EIGHT_BIT_FORMATS or (depth_scale is not None and pix_fmt not in TWELVE_BIT_FORMATS):
            if depth_scale is None:
                raise ValueError(
                    f"depth feature {key!r} is an 8-bit video ({pix_fmt}): not LeRobot's 12-bit depth encoding, its "
                    "grey levels are dataset-specific; pass depth_scale (metres per grey level, `--depth-scale`)")
            scale = float(depth_scale)
            return lambda src, ep, table, n, path: src.video(ep, key, n, "gray8").astype(np.float32) * np.float32(scale)
        if pix_fmt and pix_fmt not in TWELVE_BIT_FORMATS:
            raise ValueError(f"depth feature {key!r} has pixel format {pix_fmt!r} in meta/info.json; LeRobot depth is "
                             f"12-bit ({', '.join(TWELVE_BIT_FORMATS)}); 8-bit grey-level depth needs --depth-scale")
        if isinstance(quant, DepthQuantization):
            q = quant
        elif isinstance(quant, Mapping) and (key in quant or cam in quant):
            q = quant.get(key, quant.get(cam))
        else:
            q = DepthQuantization.from_feature_info(key, feat)
        logger.info("depth %r: 12-bit video, %s quantisation %.3g..%.3g m (shift %.3g m)", key,
                    "log" if q.use_log else "linear", q.depth_min_m, q.depth_max_m, q.shift_m)
        return lambda src, ep, table, n, path: q.dequantize(src.video(ep, key, n, "depth12"), code0_invalid)

    unit = info.get("depth_unit")
    if unit not in (None, "m", "mm"):
        raise ValueError(f"depth feature {key!r}: info.depth_unit {unit!r} is neither 'm' nor 'mm'; pass depth_scale")

    def decode_images(src, ep, table, n, path):
        raw = _visual(src, ep, table, key, feat, n, path)
        raw = raw[..., 0] if raw.ndim == 4 else raw
        if depth_scale is not None:
            scale = depth_scale
        elif unit is not None:
            scale = 1.0 if unit == "m" else 1e-3
        else:
            scale = 1.0 if np.issubdtype(raw.dtype, np.floating) else 1e-3
        return raw.astype(np.float32) * np.float32(scale)

    return decode_images


def _space(feature: dict) -> str:
    """A store ``state_space`` / ``action_space``: the feature's ``info.description`` (pointact's export), else
    its names."""
    info = feature.get("info") or {}
    if isinstance(info.get("description"), str):
        return info["description"]
    return ", ".join(map(str, _names(feature)))


def _names(feature: dict | None) -> list:
    if not feature:
        return []
    names = feature.get("names")
    if isinstance(names, dict):
        names = next(iter(names.values()), [])
    return list(names or [])


def _visual(src: _Source, ep: dict, table, key: str, feat: dict, n: int, path: Path) -> np.ndarray:
    if feat.get("dtype") == "video":
        return src.video(ep, key, n)
    if key not in table.column_names:
        raise ValueError(f"{path}: image column {key!r} is missing")
    cells = table.column(key).to_pylist()
    return np.stack([_decode_image_cell(c, src.root, key) for c in cells])


def _instruction(src: _Source, ep: dict, table, path: Path) -> str:
    if "task_index" in table.column_names:
        ti = int(_column(table, "task_index", path)[0])
        if ti in src.tasks:
            return src.tasks[ti]
    tasks = ep.get("tasks")
    if isinstance(tasks, list | tuple) and tasks:
        return str(tasks[0])
    return ""
