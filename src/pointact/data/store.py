"""The on-disk episode store: a zarr v3 group of per-frame arrays plus per-episode records.

Layout (``S`` state dim, ``A`` action dim, ``T`` total frames, ``E`` episodes)::

    <path>/                       zarr group; attrs: schema_version, metadata, num_episodes, num_frames
      frames/state                (T, S) float32, robot units
      frames/action               (T, A) float32, robot units (the action taken at that frame)
      frames/images/<cam>         (T, H, W, 3) uint8, row 0 = top of the image; one chunk per frame
      frames/depths/<cam>         (T, H, W) float32 metres, or uint16 millimetres (0 = invalid)
      frames/K_cam/<cam>          (T, 3, 3) float32 OpenCV intrinsics
      frames/T_world_cam/<cam>    (T, 4, 4) float32 camera -> world
      frames/extra/<key>          (T, ...) any fixed-shape per-frame array (e.g. gripper pose)
      frames/extra/observed       (T, 1) bool, optional: whether the frame's cameras were rendered
      episodes/start, length      (E,) int64  frame range of each episode
      episodes/success            (E,) bool
      episodes/seed               (E,) int64 (-1 = unknown)
      episodes/instruction, task  (E,) str
      episodes/info               (E,) str   JSON of free-form per-episode information

Durability: an episode is written into the arrays first (beyond the committed range) and is
*committed* only when the root attributes ``num_episodes`` / ``num_frames`` are updated, last.
zarr's local store writes each file atomically (temporary file + rename; zarr >= 3.1.3), so an
interrupted writer leaves every finished episode readable; readers never look past the committed
counts, and a writer reopening the store truncates the unfinished tail before appending. The
arrays of a new store are created at its first frame, one by one; the root attribute
``arrays_initialised`` is set only once all exist, so a writer killed in between leaves an empty
store that the next writer re-initialises (nothing was committed in it).

Readers (:class:`EpisodeStore`) open the zarr group lazily, once per process, so a store object
can be handed to ``DataLoader`` worker processes.

Observation stride: a recorder may render the cameras only at some frames (every k-th, the
keyframes) while states, actions and the other extras stay dense, one row per simulator step.
It then writes the per-frame extra ``extra/observed`` (:data:`OBSERVED_FLAG_KEY`); the frames it
did not render hold :func:`placeholder_observation` (zero images and depths) and are never an
observation: :attr:`EpisodeStore.observed` masks them, and the datasets sample only observed
frames (with the dense action chunk). A store without that extra has every frame observed.
"""

from __future__ import annotations

import json
import logging
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pointact.config_io import JsonConfig
from pointact.registry import require_extra

logger = logging.getLogger(__name__)

SCHEMA_VERSION = 1
DEPTH_UNITS = ("m", "mm")
_LOCK_NAME = ".writer.lock"
_EP_KEYS = ("start", "length", "success", "seed", "instruction", "task", "info")

__all__ = ["OBSERVED_FLAG_KEY", "SCHEMA_VERSION", "EpisodeStore", "EpisodeWriter", "StoreError", "StoreMetadata",
           "observation_steps", "placeholder_observation", "stored_infos", "stored_sources"]

#: Per-frame bool extra ``extra/observed`` ((1,)): True where the frame's cameras were rendered.
OBSERVED_FLAG_KEY = "observed"


def observation_steps(length: int, stride: int, also: Any = ()) -> np.ndarray:
    """bool ``(length,)``: the frames a recorder with observation stride ``stride`` renders.

    Frame ``t`` is rendered when ``t % stride == 0`` or ``t`` is in ``also`` (e.g. the keyframes,
    which the keyframe datasets observe); ``stride = 1`` renders every frame.
    """
    if stride < 1:
        raise ValueError(f"the observation stride must be >= 1 (1 = render every frame), got {stride}")
    if length < 0:
        raise ValueError(f"length must be >= 0, got {length}")
    mask = np.arange(int(length)) % int(stride) == 0
    extra = np.asarray(list(also), dtype=np.int64).reshape(-1)
    if len(extra) and (extra.min() < 0 or extra.max() >= length):
        raise ValueError(f"frames {extra.tolist()} outside [0, {length})")
    mask[extra] = True
    return mask


def placeholder_observation(state: np.ndarray, observed: dict[str, Any]) -> dict[str, Any]:
    """The raw observation stored at a frame whose cameras were not rendered.

    ``state`` (S,): the frame's own state; ``observed``: an observation that was rendered (the
    episode's last one), whose camera keys give the shapes. Images and depths are zeros (depth 0 =
    invalid), ``K_cam`` / ``T_world_cam`` are ``observed``'s: placeholders that no dataset reads
    (:attr:`EpisodeStore.observed`).
    """
    obs: dict[str, Any] = {"state": np.asarray(state, np.float32)}
    for key in ("images", "depths"):
        if key in observed:
            obs[key] = {c: np.zeros_like(v) for c, v in observed[key].items()}
    for key in ("K_cam", "T_world_cam"):
        if key in observed:
            obs[key] = dict(observed[key])
    return obs


class StoreError(ValueError):
    """A store is missing a key, is corrupt, or does not match what the caller wrote."""


#: zarr 3.1.3 made LocalStore writes atomic (temporary file + rename, zarr-python PR #3412); the
#: commit protocol above relies on it.
MIN_ZARR_WRITE_VERSION = (3, 1, 3)


def _zarr():
    return require_extra("zarr", "data", "the episode store (zarr>=3.1.3)")


def _check_atomic_writes(version: str) -> None:
    """Raise ``ImportError`` when zarr ``version`` predates atomic LocalStore writes."""
    parts = []
    for piece in version.split(".")[:3]:
        digits = "".join(c for c in piece if c.isdigit()) if piece[:1].isdigit() else ""
        parts.append(int(digits) if digits else 0)
    if tuple(parts) < MIN_ZARR_WRITE_VERSION:
        raise ImportError(
            f"writing an episode store needs zarr>=3.1.3 (atomic file writes, so a killed writer cannot leave a "
            f"half-written file), found zarr {version}: pip install 'zarr>=3.1.3'"
        )


@dataclass
class StoreMetadata(JsonConfig):
    """Recording metadata of a store (JSON in the root attributes).

    Attributes:
        fps: control frequency of the recording (frames per second).
        env: environment / robot name, e.g. ``"metaworld"``, ``"so100"``.
        task_names: tasks present in the store.
        cameras: camera names, in order.
        image_hw: ``{cam: (H, W)}`` image / depth size per camera.
        has_depth: cameras that carry depth (subset of ``cameras``).
        depth_unit: ``"m"`` (float32 on disk) or ``"mm"`` (uint16 on disk); reads are always metres.
        state_dim / action_dim: ``S`` and ``A``.
        state_space / action_space: human-readable layout, e.g. ``"xyz delta (m) + gripper [-1, 1]"``.
        extra: anything else (JSON-serialisable).
    """

    fps: float = 10.0
    env: str = ""
    task_names: list[str] = field(default_factory=list)
    cameras: list[str] = field(default_factory=list)
    image_hw: dict[str, list[int]] = field(default_factory=dict)
    has_depth: list[str] = field(default_factory=list)
    depth_unit: str = "m"
    state_dim: int = 0
    action_dim: int = 0
    state_space: str = ""
    action_space: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.fps <= 0:
            raise ValueError(f"fps must be > 0, got {self.fps}")
        if self.depth_unit not in DEPTH_UNITS:
            raise ValueError(f"depth_unit must be one of {DEPTH_UNITS}, got {self.depth_unit!r}")
        unknown = [c for c in self.has_depth if c not in self.cameras]
        if unknown:
            raise ValueError(f"has_depth names cameras {unknown} that are not in cameras={self.cameras}")
        self.task_names = list(self.task_names)
        self.cameras = list(self.cameras)
        self.has_depth = list(self.has_depth)
        self.image_hw = {k: [int(v[0]), int(v[1])] for k, v in self.image_hw.items()}


def _encode_depth(depth_m: np.ndarray, unit: str) -> np.ndarray:
    d = np.asarray(depth_m, dtype=np.float32)
    if unit == "m":
        return np.where(np.isfinite(d) & (d > 0), d, np.float32(0.0))
    mm = np.round(d * 1000.0)
    ok = np.isfinite(mm) & (mm > 0) & (mm <= 65535)
    return np.where(ok, mm, 0).astype(np.uint16)


def _decode_depth(raw: np.ndarray) -> np.ndarray:
    if raw.dtype == np.uint16:
        return raw.astype(np.float32) / 1000.0
    return raw.astype(np.float32, copy=False)


def as_stored_depth(depth_m: np.ndarray, unit: str) -> np.ndarray:
    """Depth ``(H, W)`` metres as a store with ``depth_unit=unit`` gives it back: float32 metres,
    rounded to millimetres for ``"mm"``, invalid (non-finite, <= 0, beyond 65.535 m in mm) = 0.

    Idempotent, so the inference chain applies it to live depth and gets what training read.
    """
    if unit not in DEPTH_UNITS:
        raise ValueError(f"depth unit must be one of {DEPTH_UNITS}, got {unit!r}")
    return _decode_depth(_encode_depth(depth_m, unit))


class EpisodeWriter:
    """Appends episodes to a store, committing each one atomically.

    Usage::

        with EpisodeWriter(path, StoreMetadata(fps=10, env="metaworld", ...)) as w:
            w.begin_episode("push the puck to the goal", task="push-v3", seed=3)
            for obs, action in steps:
                w.add_frame(obs, action)           # raw observation dict of docs/architecture.md
            w.end_episode(success=True)            # commit point

    A new store takes its cameras, image sizes and dims from ``metadata`` when given there, else
    from the first frame. Reopening an existing store appends (``metadata`` may then be omitted;
    if given, its cameras and dims must match). Frames are flushed to disk every ``flush_every``
    frames but count only after ``end_episode``; ``discard_episode`` drops the current one.
    Only one writer per store (a lock file guards it).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        metadata: StoreMetadata | None = None,
        flush_every: int = 64,
        lowdim_chunk: int = 1024,
    ):
        self.path = Path(path)
        if flush_every <= 0:
            raise ValueError(f"flush_every must be > 0 frames, got {flush_every}")
        self.flush_every, self.lowdim_chunk = flush_every, lowdim_chunk
        self._extra_cache: list[str] | None = None
        self._zarr = _zarr()
        _check_atomic_writes(self._zarr.__version__)
        self._lock_path = self.path / _LOCK_NAME
        existing = (self.path / "zarr.json").exists()
        self.path.mkdir(parents=True, exist_ok=True)
        self._acquire_lock()
        try:
            self._group = self._zarr.open_group(str(self.path), mode="a")
            if existing and "schema_version" in self._group.attrs:
                self._open_existing(metadata)
            else:
                self.metadata = metadata or StoreMetadata()
                self._num_episodes = self._num_frames = 0
                self._initialised = False
                self._group.attrs.update(self._root_attrs())
        except BaseException:
            self._release_lock()
            raise
        self._episode: dict[str, Any] | None = None
        self._buffer: list[tuple[dict, np.ndarray, dict]] = []
        self._written = 0  # frames of the current episode already flushed

    # ----------------------------------------------------------------- setup
    def _acquire_lock(self) -> None:
        try:
            fd = os.open(self._lock_path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            try:
                pid = int(self._lock_path.read_text().strip() or -1)
            except (OSError, ValueError):
                pid = -1
            if pid > 0 and _pid_alive(pid):
                raise StoreError(
                    f"episode store {self.path} is being written by process {pid}; one writer at a time "
                    f"(remove {self._lock_path} if that process is gone)"
                ) from None
            logger.warning("removing stale writer lock %s (pid %s is gone)", self._lock_path, pid)
            self._lock_path.unlink(missing_ok=True)
            fd = os.open(self._lock_path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        with os.fdopen(fd, "w") as f:
            f.write(str(os.getpid()))

    def _release_lock(self) -> None:
        self._lock_path.unlink(missing_ok=True)

    def _root_attrs(self) -> dict[str, Any]:
        return {
            "schema_version": SCHEMA_VERSION,
            "metadata": self.metadata.to_dict(),
            "num_episodes": self._num_episodes,
            "num_frames": self._num_frames,
            "arrays_initialised": self._initialised,
            "format": "pointact.episode_store",
        }

    def _open_existing(self, metadata: StoreMetadata | None) -> None:
        attrs = dict(self._group.attrs)
        if attrs.get("schema_version") != SCHEMA_VERSION:
            raise StoreError(
                f"episode store {self.path} has schema_version {attrs.get('schema_version')}, this pointact "
                f"writes {SCHEMA_VERSION}; write to a new path"
            )
        stored = StoreMetadata.from_dict(attrs["metadata"])
        self._num_episodes, self._num_frames = int(attrs["num_episodes"]), int(attrs["num_frames"])
        # Stores written before the marker existed are complete once an episode was committed.
        self._initialised = bool(attrs.get("arrays_initialised")) or self._num_episodes > 0
        if not self._initialised:
            self._discard_partial_arrays()
            if metadata is not None:
                stored = metadata
        if metadata is not None and self._initialised:
            for name in ("cameras", "has_depth", "state_dim", "action_dim", "depth_unit", "image_hw"):
                if getattr(metadata, name) != getattr(stored, name) and getattr(metadata, name):
                    raise StoreError(
                        f"cannot append to {self.path}: metadata.{name}={getattr(metadata, name)!r} but the "
                        f"store has {getattr(stored, name)!r}; write to a new path"
                    )
            # Descriptive fields (tasks, env, extra) may grow.
            stored.task_names = list(dict.fromkeys([*stored.task_names, *metadata.task_names]))
        self.metadata = stored
        if self._initialised:
            self._truncate_uncommitted()

    def _discard_partial_arrays(self) -> None:
        """Remove the arrays of an initialisation that did not finish (no episode was committed)."""
        for name in ("frames", "episodes"):
            if name in self._group:
                logger.warning(
                    "episode store %s: removing the half-created %r arrays of a writer that stopped during its "
                    "first frame (the store holds no committed episode)", self.path, name,
                )
                del self._group[name]

    def _truncate_uncommitted(self) -> None:
        """Drop frames / episodes written after the last commit (an interrupted writer)."""
        frames = self._group["frames"]
        for key, arr in _iter_arrays(frames):
            if arr.shape[0] != self._num_frames:
                logger.info("truncating uncommitted frames of %s: %d -> %d", key, arr.shape[0], self._num_frames)
                arr.resize((self._num_frames, *arr.shape[1:]))
        for k in _EP_KEYS:
            arr = self._group["episodes"][k]
            if arr.shape[0] != self._num_episodes:
                arr.resize((self._num_episodes,))

    def _init_arrays(self, obs: dict, action: np.ndarray, extras: dict) -> None:
        md = self.metadata
        images, depths = obs.get("images", {}), obs.get("depths", {})
        if not md.cameras:
            md.cameras = sorted(set(images) | set(depths))
        if not md.has_depth:
            md.has_depth = [c for c in md.cameras if c in depths]
        for cam in md.cameras:
            src = images.get(cam, depths.get(cam))
            if src is None:
                raise ValueError(f"metadata names camera {cam!r} but the first frame has no image or depth for it")
            md.image_hw.setdefault(cam, [int(src.shape[0]), int(src.shape[1])])
        md.state_dim = md.state_dim or int(np.asarray(obs["state"]).shape[0])
        md.action_dim = md.action_dim or int(np.asarray(action).shape[0])
        c = self.lowdim_chunk
        g = self._group

        def create(name: str, **kw: Any):
            # nothing is committed before the first frame: arrays already here are what a writer
            # killed while creating them left behind, so they are replaced, not an error
            return g.create_array(name, overwrite=True, **kw)

        create("frames/state", shape=(0, md.state_dim), chunks=(c, md.state_dim), dtype="float32")
        create("frames/action", shape=(0, md.action_dim), chunks=(c, md.action_dim), dtype="float32")
        for cam in md.cameras:
            h, w = md.image_hw[cam]
            create(f"frames/images/{cam}", shape=(0, h, w, 3), chunks=(1, h, w, 3), dtype="uint8")
            create(f"frames/K_cam/{cam}", shape=(0, 3, 3), chunks=(c, 3, 3), dtype="float32")
            create(f"frames/T_world_cam/{cam}", shape=(0, 4, 4), chunks=(c, 4, 4), dtype="float32")
            if cam in md.has_depth:
                dt = "uint16" if md.depth_unit == "mm" else "float32"
                create(f"frames/depths/{cam}", shape=(0, h, w), chunks=(1, h, w), dtype=dt)
        for key, val in extras.items():
            val = np.asarray(val)
            create(f"frames/extra/{key}", shape=(0, *val.shape), chunks=(c, *val.shape), dtype=val.dtype)
        create("episodes/start", shape=(0,), chunks=(4096,), dtype="int64")
        create("episodes/length", shape=(0,), chunks=(4096,), dtype="int64")
        create("episodes/success", shape=(0,), chunks=(4096,), dtype="bool")
        create("episodes/seed", shape=(0,), chunks=(4096,), dtype="int64")
        for k in ("instruction", "task", "info"):
            create(f"episodes/{k}", shape=(0,), chunks=(4096,), dtype=str)
        self._initialised = True
        self._extra_cache = None
        g.attrs.update(self._root_attrs())

    # --------------------------------------------------------------- writing
    def begin_episode(
        self, instruction: str, task: str = "", seed: int | None = None, info: dict | None = None
    ) -> None:
        """Start a new episode (the previous one must be ended or discarded)."""
        if self._episode is not None:
            raise StoreError("begin_episode called while an episode is open; call end_episode or discard_episode")
        if not isinstance(instruction, str):
            raise ValueError(f"instruction must be a str, got {type(instruction).__name__}")
        self._episode = {"instruction": instruction, "task": task, "seed": -1 if seed is None else int(seed),
                         "info": json.dumps(info or {})}
        self._buffer, self._written = [], 0

    def add_frame(self, obs: dict, action: np.ndarray, extras: dict[str, np.ndarray] | None = None) -> None:
        """Append one time step: the raw observation dict and the action ``(A,)`` taken there."""
        if self._episode is None:
            raise StoreError("add_frame called outside an episode; call begin_episode first")
        extras = extras or {}
        action = np.asarray(action, dtype=np.float32)
        if not self._initialised:
            self._init_arrays(obs, action, extras)
        self._check_frame(obs, action, extras)
        self._buffer.append((obs, action, extras))
        if len(self._buffer) >= self.flush_every:
            self._flush()

    def _check_frame(self, obs: dict, action: np.ndarray, extras: dict) -> None:
        md = self.metadata
        state = np.asarray(obs.get("state"))
        if state.shape != (md.state_dim,):
            raise ValueError(f"obs['state'] must be ({md.state_dim},) like the store, got {state.shape}")
        if action.shape != (md.action_dim,):
            raise ValueError(f"action must be ({md.action_dim},) like the store, got {action.shape}")
        for cam in md.cameras:
            h, w = md.image_hw[cam]
            for key, shape in (("images", (h, w, 3)), ("K_cam", (3, 3)), ("T_world_cam", (4, 4))):
                val = obs.get(key, {}).get(cam)
                if val is None:
                    raise ValueError(f"frame is missing obs[{key!r}][{cam!r}]; the store records camera {cam!r}")
                if np.shape(val) != shape:
                    raise ValueError(f"obs[{key!r}][{cam!r}] must be {shape}, got {np.shape(val)}")
            if np.asarray(obs["images"][cam]).dtype != np.uint8:
                raise ValueError(f"obs['images'][{cam!r}] must be uint8 RGB, got {np.asarray(obs['images'][cam]).dtype}")
            if cam in md.has_depth:
                d = obs.get("depths", {}).get(cam)
                if d is None or np.shape(d) != (h, w):
                    raise ValueError(f"obs['depths'][{cam!r}] must be ({h}, {w}) float metres, got "
                                     f"{None if d is None else np.shape(d)}")
        if set(extras) != set(self._extra_keys()):
            raise ValueError(f"extras must have keys {sorted(self._extra_keys())}, got {sorted(extras)}")

    def _extra_keys(self) -> list[str]:
        if self._extra_cache is None:
            frames = self._group["frames"]
            self._extra_cache = sorted(frames["extra"].array_keys()) if "extra" in frames else []
        return self._extra_cache

    def _flush(self) -> None:
        if not self._buffer:
            return
        md, g = self.metadata, self._group
        n = len(self._buffer)
        a = self._num_frames + self._written
        b = a + n

        def put(key: str, stacked: np.ndarray) -> None:
            arr = g[key]
            if arr.shape[0] != a:
                arr.resize((a, *arr.shape[1:]))
            arr.resize((b, *arr.shape[1:]))
            arr[a:b] = stacked

        put("frames/state", np.stack([np.asarray(o["state"], np.float32) for o, _, _ in self._buffer]))
        put("frames/action", np.stack([act for _, act, _ in self._buffer]))
        for cam in md.cameras:
            put(f"frames/images/{cam}", np.stack([o["images"][cam] for o, _, _ in self._buffer]))
            put(f"frames/K_cam/{cam}", np.stack([np.asarray(o["K_cam"][cam], np.float32) for o, _, _ in self._buffer]))
            put(f"frames/T_world_cam/{cam}",
                np.stack([np.asarray(o["T_world_cam"][cam], np.float32) for o, _, _ in self._buffer]))
            if cam in md.has_depth:
                put(f"frames/depths/{cam}",
                    np.stack([_encode_depth(o["depths"][cam], md.depth_unit) for o, _, _ in self._buffer]))
        for key in self._extra_keys():
            put(f"frames/extra/{key}", np.stack([np.asarray(e[key]) for _, _, e in self._buffer]))
        self._written += n
        self._buffer = []

    def end_episode(self, success: bool = False) -> int:
        """Flush and commit the open episode; returns its index."""
        if self._episode is None:
            raise StoreError("end_episode called without an open episode")
        self._flush()
        if self._written == 0:
            raise StoreError("cannot commit an empty episode; add frames or call discard_episode")
        e, g = self._num_episodes, self._group
        ep = self._episode
        values = {
            "start": np.array([self._num_frames], np.int64),
            "length": np.array([self._written], np.int64),
            "success": np.array([bool(success)]),
            "seed": np.array([ep["seed"]], np.int64),
            "instruction": np.array([ep["instruction"]], dtype=object),
            "task": np.array([ep["task"]], dtype=object),
            "info": np.array([ep["info"]], dtype=object),
        }
        for k, v in values.items():
            arr = g[f"episodes/{k}"]
            arr.resize((e + 1,))
            arr[e : e + 1] = v
        if ep["task"] and ep["task"] not in self.metadata.task_names:
            self.metadata.task_names.append(ep["task"])
        self._num_episodes += 1
        self._num_frames += self._written
        g.attrs.update(self._root_attrs())  # the commit point (atomic file replace)
        self._episode, self._written = None, 0
        return e

    def add_episode(
        self,
        frames: list[dict],
        actions: np.ndarray,
        instruction: str,
        success: bool = False,
        task: str = "",
        seed: int | None = None,
        extras: list[dict] | None = None,
        info: dict | None = None,
    ) -> int:
        """Write a whole episode: ``frames`` (raw obs dicts) and ``actions (T, A)``; returns its index."""
        actions = np.asarray(actions)
        if len(frames) != len(actions):
            raise ValueError(f"got {len(frames)} frames but {len(actions)} actions; they must match one to one")
        self.begin_episode(instruction, task=task, seed=seed, info=info)
        try:
            for t, obs in enumerate(frames):
                self.add_frame(obs, actions[t], None if extras is None else extras[t])
        except BaseException:
            self.discard_episode()
            raise
        return self.end_episode(success)

    def discard_episode(self) -> None:
        """Drop the open episode (its flushed frames are overwritten by the next one)."""
        self._episode, self._buffer, self._written = None, [], 0

    @property
    def num_episodes(self) -> int:
        return self._num_episodes

    @property
    def num_frames(self) -> int:
        return self._num_frames

    def close(self) -> None:
        """Release the writer lock; an open episode is discarded (not committed)."""
        if self._episode is not None:
            logger.warning("closing %s with an open episode: it is discarded, not committed", self.path)
            self.discard_episode()
        self._release_lock()

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class _FrameChunkReader:
    """Reads one frame of a one-frame-per-chunk array straight from its chunk file.

    zarr's synchronous ``array[i]`` goes through its event-loop thread, indexers and codec
    pipeline: ~1.5 ms for a 128 x 128 image whose file read and zstd decode take ~0.25 ms, so an
    uncached training sample spent half of its time in four such reads. This reader handles only
    the layout :class:`EpisodeWriter` creates — a local store, regular chunks of one frame,
    codecs ``bytes`` (native byte order) then ``zstd`` — and decodes with the numcodecs Zstd that
    zarr's own codec uses, so it returns the same array; :meth:`for_array` gives ``None`` for
    anything else, and :meth:`read` gives ``None`` for a chunk without a file (zarr then answers
    with the fill value).
    """

    def __init__(self, chunk_dir: Path, metadata: Any, frame_shape: tuple[int, ...], dtype: np.dtype) -> None:
        from numcodecs import Zstd

        self._chunk_dir, self._metadata = chunk_dir, metadata
        self._tail = (0,) * len(frame_shape)
        self.frame_shape, self.dtype = frame_shape, dtype
        self._zstd = Zstd()

    @classmethod
    def for_array(cls, arr: Any) -> _FrameChunkReader | None:
        try:
            from zarr.codecs import BytesCodec, ZstdCodec
            from zarr.storage import LocalStore
        except ImportError:  # another zarr layout of these names: zarr reads everything
            return None
        md = arr.metadata
        chunks = getattr(getattr(md, "chunk_grid", None), "chunk_shape", None)
        codecs = getattr(md, "codecs", ())
        if (
            not isinstance(arr.store, LocalStore)
            or chunks is None
            or tuple(chunks) != (1, *arr.shape[1:])
            or getattr(md, "storage_transformers", ())
            or len(codecs) != 2
            or not isinstance(codecs[0], BytesCodec)
            or not isinstance(codecs[1], ZstdCodec)
        ):
            return None
        dtype = np.dtype(arr.dtype)
        endian = getattr(codecs[0].endian, "value", codecs[0].endian)
        if dtype.itemsize > 1 and endian != sys.byteorder:
            return None
        return cls(Path(arr.store.root) / arr.path, md, tuple(arr.shape[1:]), dtype)

    def read(self, i: int) -> np.ndarray | None:
        """Frame ``i`` as a new writable array, or ``None`` when its chunk has no file."""
        try:
            data = (self._chunk_dir / self._metadata.encode_chunk_key((i, *self._tail))).read_bytes()
        except FileNotFoundError:
            return None
        out = np.empty(self.frame_shape, self.dtype)
        self._zstd.decode(data, out=out)
        return out


def _iter_arrays(group, prefix: str = ""):
    for name, arr in group.arrays():
        yield f"{prefix}{name}", arr
    for name, sub in group.groups():
        yield from _iter_arrays(sub, f"{prefix}{name}/")


class EpisodeStore:
    """Random-access reader of an episode store (safe to pass to DataLoader workers).

    Attributes (committed data only): ``num_episodes``, ``num_frames``, ``metadata``,
    ``episode_starts`` / ``episode_lengths`` ``(E,)`` int64, ``episode_index`` ``(T,)`` int64
    (episode of every frame), ``frame_index`` ``(T,)`` int64 (position inside its episode),
    ``success`` ``(E,)`` bool, ``seeds`` ``(E,)``, ``instructions`` / ``tasks`` ``list[str]``.

    ``get_frame(i)`` returns the raw observation dict of ``docs/architecture.md`` plus
    ``action (A,)``, ``episode_index`` and ``frame_index``. Low-dimensional per-frame arrays
    (state, action, cameras' K and T, extras) are read once per process and kept in memory.
    """

    def __init__(self, path: str | os.PathLike, cache_lowdim: bool = True):
        self.path = Path(path)
        self.cache_lowdim = cache_lowdim
        if not (self.path / "zarr.json").exists():
            raise StoreError(f"no episode store at {self.path} (missing {self.path / 'zarr.json'})")
        self._pid: int | None = None
        self._group = None
        self._arrays: dict[str, Any] = {}
        self._frame_readers: dict[str, _FrameChunkReader | None] = {}
        self._lowdim: dict[str, np.ndarray] = {}
        self._extra: list[str] | None = None
        self._load_index()

    # ----------------------------------------------------------- process-local handles
    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state.update(_pid=None, _group=None, _arrays={}, _frame_readers={}, _lowdim={})
        return state

    def _root(self):
        if self._group is None or self._pid != os.getpid():
            self._group = _zarr().open_group(str(self.path), mode="r")
            self._pid, self._arrays, self._frame_readers, self._lowdim = os.getpid(), {}, {}, {}
        return self._group

    def _array(self, key: str):
        if self._pid != os.getpid() or key not in self._arrays:
            root = self._root()
            try:
                self._arrays[key] = root[key]
            except (KeyError, FileNotFoundError) as err:
                raise StoreError(
                    f"episode store {self.path}: key {key!r} is missing (expected {self.path / key / 'zarr.json'})"
                ) from err
            except Exception as err:  # zarr raises various types for unreadable metadata
                raise StoreError(
                    f"episode store {self.path}: key {key!r} is unreadable ({type(err).__name__}: {err}); "
                    f"file {self.path / key / 'zarr.json'}"
                ) from err
        return self._arrays[key]

    def read(self, key: str, sel: Any = slice(None)) -> np.ndarray:
        """Read ``key`` (e.g. ``"frames/state"``) at ``sel``; errors name the key and the file.

        One frame (an int ``sel``) of a one-frame-per-chunk array (images, depths) is read from its
        chunk file directly (:class:`_FrameChunkReader`, the same array as zarr's).
        """
        arr = self._array(key)
        try:
            if isinstance(sel, (int, np.integer)) and 0 <= sel < arr.shape[0]:
                if key not in self._frame_readers:
                    self._frame_readers[key] = _FrameChunkReader.for_array(arr)
                reader = self._frame_readers[key]
                if reader is not None and (frame := reader.read(int(sel))) is not None:
                    return frame
            return np.asarray(arr[sel])
        except Exception as err:  # corrupt chunk: codec / decode errors of several types
            raise StoreError(
                f"episode store {self.path}: key {key!r} is corrupt at {sel!r} ({type(err).__name__}: {err}); "
                f"files under {self.path / key}"
            ) from err

    def _lowdim_array(self, key: str) -> np.ndarray:
        if self._pid != os.getpid():
            self._root()
        if key not in self._lowdim:
            data = self.read(key, slice(0, self.num_frames))
            if len(data) < self.num_frames:
                raise StoreError(
                    f"episode store {self.path}: key {key!r} has {len(data)} frames, the index says "
                    f"{self.num_frames}; the store is corrupt"
                )
            self._lowdim[key] = data
        return self._lowdim[key]

    # ----------------------------------------------------------------- index
    def _load_index(self) -> None:
        attrs = dict(self._root().attrs)
        for k in ("schema_version", "metadata", "num_episodes", "num_frames"):
            if k not in attrs:
                raise StoreError(
                    f"episode store {self.path}: root attribute {k!r} is missing (file {self.path / 'zarr.json'})"
                )
        if attrs["schema_version"] != SCHEMA_VERSION:
            raise StoreError(
                f"episode store {self.path} has schema_version {attrs['schema_version']}, this pointact reads "
                f"{SCHEMA_VERSION}"
            )
        self.metadata = StoreMetadata.from_dict(attrs["metadata"])
        self.num_episodes, self.num_frames = int(attrs["num_episodes"]), int(attrs["num_frames"])
        e = self.num_episodes
        if e == 0:
            self.episode_starts = self.episode_lengths = self.seeds = np.zeros(0, np.int64)
            self.success = np.zeros(0, bool)
            self.instructions, self.tasks, self.infos = [], [], []
        else:
            ep = {k: self.read(f"episodes/{k}", slice(0, e)) for k in _EP_KEYS}
            for k, v in ep.items():
                if len(v) < e:
                    raise StoreError(f"episode store {self.path}: key 'episodes/{k}' has {len(v)} rows, expected {e}")
            self.episode_starts, self.episode_lengths = ep["start"].astype(np.int64), ep["length"].astype(np.int64)
            self.success, self.seeds = ep["success"].astype(bool), ep["seed"].astype(np.int64)
            self.instructions = [str(s) for s in ep["instruction"]]
            self.tasks = [str(s) for s in ep["task"]]
            self.infos = [str(s) for s in ep["info"]]
            if self.episode_starts[-1] + self.episode_lengths[-1] != self.num_frames:
                raise StoreError(f"episode store {self.path}: episode ranges do not add up to num_frames")
        self.episode_index = np.repeat(np.arange(e, dtype=np.int64), self.episode_lengths)
        self.frame_index = np.arange(self.num_frames, dtype=np.int64) - np.repeat(
            self.episode_starts, self.episode_lengths
        )

    def __len__(self) -> int:
        return self.num_frames

    @property
    def cameras(self) -> list[str]:
        return list(self.metadata.cameras)

    def extra_keys(self) -> list[str]:
        """Names of the per-frame ``frames/extra/<key>`` arrays."""
        if self._extra is None:
            frames = self._root().get("frames", None)
            self._extra = sorted(frames["extra"].array_keys()) if frames is not None and "extra" in frames else []
        return self._extra

    @property
    def observed(self) -> np.ndarray:
        """bool ``(T,)``: frames whose cameras were rendered (all of them in a store without
        ``extra/observed``, :data:`OBSERVED_FLAG_KEY`); only these are observations."""
        if OBSERVED_FLAG_KEY not in self.extra_keys():
            return np.ones(self.num_frames, dtype=bool)
        return self.lowdim(f"extra/{OBSERVED_FLAG_KEY}").astype(bool).reshape(self.num_frames)

    def _check_frame(self, i: int) -> int:
        if not -self.num_frames <= i < self.num_frames:
            raise IndexError(f"frame {i} out of range for a store with {self.num_frames} frames ({self.path})")
        return int(i) % self.num_frames

    def lowdim(self, key: str) -> np.ndarray:
        """A whole per-frame low-dim array ``(T, ...)``, e.g. ``lowdim("action")`` or ``lowdim("extra/x")``."""
        return self._lowdim_array(f"frames/{key}") if self.cache_lowdim else self.read(f"frames/{key}",
                                                                                      slice(0, self.num_frames))

    def _row(self, key: str, i: int) -> np.ndarray:
        if self.cache_lowdim:
            return self._lowdim_array(f"frames/{key}")[i].copy()  # callers may modify their sample
        return self.read(f"frames/{key}", i)

    def get_frame(self, i: int, images: bool = True, depths: bool = True) -> dict[str, Any]:
        """Frame ``i`` (global index) as a raw observation dict + ``action (A,)`` (robot units)."""
        i = self._check_frame(i)
        md = self.metadata
        ep = int(self.episode_index[i])
        obs: dict[str, Any] = {
            "images": {},
            "depths": {},
            "K_cam": {cam: self._row(f"K_cam/{cam}", i) for cam in md.cameras},
            "T_world_cam": {cam: self._row(f"T_world_cam/{cam}", i) for cam in md.cameras},
            "state": self._row("state", i),
            "action": self._row("action", i),
            "instruction": self.instructions[ep],
            "episode_index": ep,
            "frame_index": int(self.frame_index[i]),
        }
        for cam in md.cameras:
            if images:
                obs["images"][cam] = self.read(f"frames/images/{cam}", i)
            if depths and cam in md.has_depth:
                obs["depths"][cam] = _decode_depth(self.read(f"frames/depths/{cam}", i))
        for key in self.extra_keys():
            obs.setdefault(key, self._row(f"extra/{key}", i))
        return obs

    def episode(self, e: int, images: bool = False) -> dict[str, Any]:
        """Episode ``e``: low-dim arrays ``(T_e, ...)`` and per-episode fields (images on request)."""
        if not -self.num_episodes <= e < self.num_episodes:
            raise IndexError(f"episode {e} out of range for a store with {self.num_episodes} episodes ({self.path})")
        e = int(e) % self.num_episodes
        a = int(self.episode_starts[e])
        b = a + int(self.episode_lengths[e])
        out: dict[str, Any] = {
            "state": self.lowdim("state")[a:b],
            "action": self.lowdim("action")[a:b],
            "instruction": self.instructions[e],
            "task": self.tasks[e],
            "success": bool(self.success[e]),
            "seed": int(self.seeds[e]),
            "info": json.loads(self.infos[e] or "{}"),
            "start": a,
            "length": b - a,
        }
        for key in self.extra_keys():
            out[key] = self.lowdim(f"extra/{key}")[a:b]
        if images:
            out["images"] = {cam: self.read(f"frames/images/{cam}", slice(a, b)) for cam in self.metadata.cameras}
            out["depths"] = {
                cam: _decode_depth(self.read(f"frames/depths/{cam}", slice(a, b))) for cam in self.metadata.has_depth
            }
        return out

    def summary(self) -> dict[str, Any]:
        """Counts, metadata and action / state ranges (JSON-friendly)."""
        out: dict[str, Any] = {
            "path": str(self.path),
            "num_episodes": self.num_episodes,
            "num_frames": self.num_frames,
            "success_rate": float(self.success.mean()) if self.num_episodes else None,
            "metadata": self.metadata.to_dict(),
            "extra_keys": self.extra_keys(),
        }
        if self.num_frames:
            for key in ("state", "action"):
                x = self.lowdim(key)
                out[f"{key}_min"] = x.min(0).tolist()
                out[f"{key}_max"] = x.max(0).tolist()
        return out


def stored_infos(path: str | Path) -> list[dict[str, Any]]:
    """The info dict of every episode in the store at ``path``, ``[]`` where there is no store yet
    (what a resumable collection or import reads to skip the episodes an earlier run wrote)."""
    path = Path(path)
    if not (path / "zarr.json").exists():
        return []
    return [json.loads(i or "{}") for i in EpisodeStore(path).infos]


def stored_sources(path: str | Path) -> set[str]:
    """The ``source`` of every episode in the store at ``path`` (empty where there is no store yet)."""
    return {info.get("source", "") for info in stored_infos(path)}
