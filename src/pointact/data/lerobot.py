"""Import LeRobot datasets (format v2.1 and v3.0, as on disk) into a pointact episode store.

Read directly with pyarrow (parquet) and PyAV (mp4) — not the ``lerobot`` package, whose torch pin
conflicts with ours. Supported layouts:

- **v2.1**: ``meta/info.json``, ``meta/episodes.jsonl``, ``meta/tasks.jsonl``, one parquet file
  per episode (``data_path`` template with ``episode_chunk`` / ``episode_index``) and one mp4
  per episode and camera (``video_path`` template with ``video_key``).
- **v3.0**: ``meta/info.json``, ``meta/tasks.parquet``, ``meta/episodes/chunk-*/file-*.parquet``
  (per-episode rows with ``dataset_from_index`` / ``dataset_to_index``, ``data/chunk_index``,
  ``data/file_index``, ``videos/<key>/{chunk_index,file_index,from_timestamp}``); data and
  video files hold many episodes each.

Features of dtype ``video`` (mp4) or ``image`` (PNG/JPEG bytes in parquet, or a path) become
cameras; those whose key contains ``depth`` are depth images (scaled by ``depth_scale`` to
metres) attached to the camera given in ``depth_keys`` (or auto-matched by name). LeRobot has no
standard camera parameters: pass ``intrinsics`` / ``extrinsics`` per camera, otherwise the store
records NaN ``K_cam`` / ``T_world_cam`` and ``make_point_cloud`` refuses those cameras.
"""

from __future__ import annotations

import io
import json
import logging
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pointact.data.store import EpisodeWriter, StoreMetadata

logger = logging.getLogger(__name__)

__all__ = ["import_lerobot", "read_lerobot_info"]

_IMAGE_PREFIXES = ("observation.images.", "observation.image.", "observation.")


def _deps():
    try:
        import pyarrow.parquet as pq
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ImportError("LeRobot import needs pyarrow: pip install 'pointact[data]'") from err
    return pq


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
    """A parquet column of scalars or fixed-length lists -> ``(N, ...)`` numpy."""
    import pyarrow as pa

    if key not in table.column_names:
        raise ValueError(f"{path}: column {key!r} is missing (has {table.column_names})")
    col = table.column(key).combine_chunks()
    n = len(col)
    if pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type) or pa.types.is_large_list(col.type):
        flat = col.flatten().to_numpy(zero_copy_only=False)
        return flat.reshape(n, -1) if n else flat.reshape(0, 0)
    return col.to_numpy(zero_copy_only=False)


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


def _decode_video(path: Path, from_s: float, n_frames: int, fps: float) -> np.ndarray:
    """``n_frames`` RGB frames ``(n, H, W, 3)`` uint8 starting at time ``from_s`` of ``path``."""
    try:
        import av
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ImportError("decoding LeRobot videos needs PyAV: pip install 'pointact[data]'") from err

    if not path.exists():
        raise ValueError(f"video file {path} is missing")
    frames: list[np.ndarray] = []
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        tb = float(stream.time_base) if stream.time_base else 1.0 / fps
        if from_s > 0:
            container.seek(int(from_s / tb), stream=stream, backward=True, any_frame=False)
        half = 0.5 / fps
        for frame in container.decode(stream):
            t = float(frame.pts * tb) if frame.pts is not None else len(frames) / fps
            if t < from_s - half:
                continue
            frames.append(frame.to_ndarray(format="rgb24"))
            if len(frames) == n_frames:
                break
    if len(frames) < n_frames:
        raise ValueError(f"video {path} has only {len(frames)} frames from t={from_s:.3f}s, need {n_frames}")
    return np.stack(frames)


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

    def video(self, ep: dict, key: str, n: int) -> np.ndarray:
        e = int(ep["episode_index"])
        if self.v3:
            rel = self.info["video_path"].format(video_key=key, chunk_index=int(ep[f"videos/{key}/chunk_index"]),
                                                 file_index=int(ep[f"videos/{key}/file_index"]))
            from_s = float(ep.get(f"videos/{key}/from_timestamp", 0.0))
        else:
            rel = self.info["video_path"].format(episode_chunk=e // self.chunks_size, video_key=key,
                                                 episode_index=e)
            from_s = 0.0
        return _decode_video(self.root / rel, from_s, n, self.fps)


def import_lerobot(
    src_dir: str | os.PathLike,
    dst_store: str | os.PathLike,
    *,
    state_key: str = "observation.state",
    action_key: str = "action",
    cameras: Mapping[str, str] | None = None,
    depth_keys: Mapping[str, str] | None = None,
    depth_scale: float | None = None,
    intrinsics: Mapping[str, np.ndarray] | None = None,
    extrinsics: Mapping[str, np.ndarray] | None = None,
    episodes: Sequence[int] | None = None,
    depth_unit: str = "mm",
    env: str | None = None,
) -> dict[str, Any]:
    """Append a LeRobot dataset (v2.1 / v3.0 on disk) to the episode store ``dst_store``.

    Args:
        src_dir: dataset root (contains ``meta/info.json``).
        dst_store: episode store path (created or appended to).
        state_key / action_key: parquet columns of ``state (S,)`` and ``action (A,)``.
        cameras: ``{lerobot feature key: store camera name}``; default every non-depth
            ``video`` / ``image`` feature, named after the key's last part
            (``observation.images.top`` -> ``top``).
        depth_keys: ``{store camera name: lerobot depth feature key}``; default: depth features
            whose name minus ``depth`` matches a camera (``observation.images.top_depth`` -> ``top``).
        depth_scale: metres per stored depth unit; default 0.001 for integer depth, 1 for float.
        intrinsics / extrinsics: per store camera ``K_cam (3, 3)`` / ``T_world_cam (4, 4)``.
        episodes: LeRobot episode indices to import (default all).
        depth_unit: how the store keeps depth (``"mm"`` uint16 or ``"m"`` float32).
        env: store ``metadata.env`` (default the dataset's ``robot_type``).

    Returns:
        ``{"episodes": n, "frames": n, "cameras": [...], "depth_cameras": [...], "version": ...}``.
    """
    root = Path(src_dir)
    info = read_lerobot_info(root)
    src = _Source(root, info)
    feats: dict[str, dict] = info["features"]
    visual = {k: f for k, f in feats.items() if f.get("dtype") in ("video", "image")}
    depth_feats = {k for k in visual if "depth" in k.lower()}
    if cameras is None:
        cameras = {k: _camera_name(k) for k in visual if k not in depth_feats}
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
    lossy = [k for k in depth_keys.values() if visual[k].get("dtype") == "video"]
    if lossy and depth_scale is None:
        raise ValueError(
            f"depth features {lossy} are stored as video (8-bit, lossy): their units are dataset-specific; "
            "pass depth_scale (metres per decoded grey level) explicitly"
        )
    cam_names = list(cameras.values())
    nan_k, nan_t = np.full((3, 3), np.nan, np.float32), np.full((4, 4), np.nan, np.float32)
    K = {c: np.asarray((intrinsics or {}).get(c, nan_k), np.float32) for c in cam_names}
    T = {c: np.asarray((extrinsics or {}).get(c, nan_t), np.float32) for c in cam_names}
    for c in cam_names:
        if K[c].shape != (3, 3) or T[c].shape != (4, 4):
            raise ValueError(f"camera {c!r}: intrinsics must be (3, 3) and extrinsics (4, 4), got "
                             f"{K[c].shape} and {T[c].shape}")
    missing_params = [c for c in depth_keys if not (np.isfinite(K[c]).all() and np.isfinite(T[c]).all())]
    if missing_params:
        logger.warning("depth cameras %s have no intrinsics/extrinsics: their point clouds cannot be made", missing_params)

    metadata = StoreMetadata(
        fps=src.fps,
        env=env if env is not None else str(info.get("robot_type") or "lerobot"),
        cameras=cam_names,
        has_depth=list(depth_keys),
        depth_unit=depth_unit,
        state_space=", ".join(map(str, _names(feats.get(state_key)))),
        action_space=", ".join(map(str, _names(feats.get(action_key)))),
        extra={"source": "lerobot", "lerobot_version": str(info["codebase_version"]), "src_dir": str(root),
               "lerobot_features": {c: k for k, c in cameras.items()}, "depth_features": dict(depth_keys)},
    )
    wanted = None if episodes is None else {int(e) for e in episodes}
    n_eps = n_frames = 0
    with EpisodeWriter(dst_store, metadata) as writer:
        for ep in src.episodes:
            e = int(ep["episode_index"])
            if wanted is not None and e not in wanted:
                continue
            table, path = src.data_table(ep)
            n = table.num_rows
            if n == 0:
                logger.warning("episode %d has no frames in %s; skipped", e, path)
                continue
            action = _column(table, action_key, path).astype(np.float32).reshape(n, -1)
            state = (_column(table, state_key, path).astype(np.float32).reshape(n, -1)
                     if state_key in table.column_names else np.zeros((n, 0), np.float32))
            images = {name: _visual(src, ep, table, key, visual[key], n, path) for key, name in cameras.items()}
            depths = {}
            for cam, key in depth_keys.items():
                raw = _visual(src, ep, table, key, visual[key], n, path)
                raw = raw[..., 0] if raw.ndim == 4 else raw
                scale = depth_scale if depth_scale is not None else (
                    1.0 if np.issubdtype(raw.dtype, np.floating) else 1e-3)
                depths[cam] = raw.astype(np.float32) * np.float32(scale)
            for name, im in images.items():
                if im.ndim == 3:  # grey images -> RGB
                    images[name] = np.repeat(im[..., None], 3, axis=-1)
                images[name] = images[name].astype(np.uint8)
            instruction = _instruction(src, ep, table, path)
            success = True
            if "next.success" in table.column_names:
                success = bool(_column(table, "next.success", path)[-1])
            frames = [
                {"images": {c: images[c][t] for c in cam_names}, "depths": {c: depths[c][t] for c in depths},
                 "K_cam": K, "T_world_cam": T, "state": state[t]}
                for t in range(n)
            ]
            writer.add_episode(frames, action, instruction, success=success, task=instruction,
                               info={"lerobot_episode_index": e})
            n_eps += 1
            n_frames += n
    logger.info("imported %d episodes / %d frames from %s into %s", n_eps, n_frames, root, dst_store)
    return {"episodes": n_eps, "frames": n_frames, "cameras": cam_names, "depth_cameras": list(depth_keys),
            "version": str(info["codebase_version"])}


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
