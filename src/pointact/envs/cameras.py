"""RGB-D camera sources: real cameras and recorded episodes behind one interface.

A source delivers the camera part of the raw observation of ``docs/architecture.md`` — per
camera ``images`` uint8 (H, W, 3), ``depths`` float32 (H, W) metres along the OpenCV z axis,
``K_cam`` (3, 3) and ``T_world_cam`` (4, 4) camera -> world, metres — plus ``timestamp_s``.
The robot adds ``state`` and ``instruction``; the result goes to
:func:`pointact.geometry.make_point_cloud` or to the policy server unchanged.

- :class:`RealSenseSource`: an Intel RealSense (``pyrealsense2``, ``pip install
  'pointact[realsense]'``): depth aligned to the colour stream, intrinsics of the colour stream
  read from the device, depth scale from the device, extrinsics from a calibration file
  (:func:`pointact.geometry.calibration.load_calibration`, e.g. written by
  ``pointact inspect STORE --calib --write-calibration FILE``).
- :class:`ReplaySource`: plays an episode of an episode store through the same interface (tests,
  offline debugging of a deployment pipeline).
- :class:`MultiSource`: several sources read together as one multi-camera observation.

Why ``envs``: a camera source is an adapter to the outside world that produces raw
observations, like the simulator adapters; it reads episode stores (``data``) and calibration
files (``geometry``), both to its left, and nothing to its right uses more than its output.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from pointact.geometry.camera import (
    check_depth_units,
    check_intrinsics,
    check_rigid_transform,
    make_intrinsics,
)

logger = logging.getLogger(__name__)

__all__ = [
    "MultiSource",
    "RGBDSource",
    "RealSenseConfig",
    "RealSenseSource",
    "ReplaySource",
    "SourceExhausted",
    "depth_raw_to_metres",
]


class SourceExhausted(RuntimeError):
    """A replay source has delivered its last frame."""


class RGBDSource:
    """Base class: ``cameras``, ``read() -> observation dict``, ``close()``; a context manager and an iterator."""

    cameras: tuple[str, ...] = ()

    def read(self) -> dict[str, Any]:  # pragma: no cover - interface
        raise NotImplementedError

    def close(self) -> None:
        """Release the device (idempotent)."""

    def __enter__(self) -> RGBDSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __iter__(self):
        while True:
            try:
                yield self.read()
            except SourceExhausted:
                return


def depth_raw_to_metres(raw: np.ndarray, depth_scale_m: float) -> np.ndarray:
    """A device's raw uint16 depth ``(H, W)`` times its depth scale (metres per unit) -> float32 metres, 0 = invalid."""
    if not depth_scale_m > 0:
        raise ValueError(f"depth scale must be > 0 metres per unit, got {depth_scale_m}")
    raw = np.asarray(raw)
    if raw.dtype != np.uint16:
        raise ValueError(f"raw device depth must be uint16, got {raw.dtype}")
    return raw.astype(np.float32) * np.float32(depth_scale_m)


class ReplaySource(RGBDSource):
    """Frames of one episode of an episode store, in order, as a camera source.

    ``read()`` returns the cameras' images, depths (metres), ``K_cam``, ``T_world_cam`` and
    ``timestamp_s = frame / fps``; also the recorded ``state`` and ``instruction`` so a replay can
    stand in for the whole robot. After the last frame it raises :class:`SourceExhausted`
    (``loop=True`` starts over). ``T_world_cam`` overrides the recorded poses (e.g. a calibration).
    """

    def __init__(self, store: Any, episode: int = 0, cameras: Sequence[str] | None = None, loop: bool = False,
                 T_world_cam: dict[str, np.ndarray] | None = None):
        from pointact.data.store import EpisodeStore

        self.store = store if isinstance(store, EpisodeStore) else EpisodeStore(store)
        if not -self.store.num_episodes <= episode < self.store.num_episodes:
            raise ValueError(f"episode {episode} out of range: the store {self.store.path} has "
                             f"{self.store.num_episodes} episodes")
        self.episode = int(episode) % self.store.num_episodes
        have = self.store.cameras
        self.cameras = tuple(cameras) if cameras is not None else tuple(have)
        missing = [c for c in self.cameras if c not in have]
        if missing:
            raise ValueError(f"cameras {missing} are not in the store {self.store.path}; it has {have}")
        self.loop = loop
        self.T_override = {c: np.asarray(T, np.float32) for c, T in (T_world_cam or {}).items()}
        for cam, T in self.T_override.items():
            check_rigid_transform(T, f"camera {cam!r}: T_world_cam")
        self._start = int(self.store.episode_starts[self.episode])
        self._length = int(self.store.episode_lengths[self.episode])
        self._t = 0

    def read(self) -> dict[str, Any]:
        if self._t >= self._length:
            if not self.loop:
                raise SourceExhausted(f"episode {self.episode} of {self.store.path} has no frame {self._t}")
            self._t = 0
        frame = self.store.get_frame(self._start + self._t)
        obs = {
            "images": {c: frame["images"][c] for c in self.cameras},
            "depths": {c: frame["depths"][c] for c in self.cameras if c in frame["depths"]},
            "K_cam": {c: frame["K_cam"][c] for c in self.cameras},
            "T_world_cam": {c: self.T_override.get(c, frame["T_world_cam"][c]) for c in self.cameras},
            "timestamp_s": self._t / self.store.metadata.fps,
            "state": frame["state"],
            "instruction": frame["instruction"],
        }
        self._t += 1
        return obs


@dataclass(frozen=True)
class RealSenseConfig:
    """One RealSense camera.

    Attributes:
        name: camera name in observations and in the calibration file.
        calibration_file: JSON of :func:`pointact.geometry.calibration.save_calibration` holding
            ``T_world_cam`` of ``name`` (camera = the colour sensor's optical frame, OpenCV).
        serial: device serial number (``None``: the only connected device).
        width / height / fps: colour and depth stream settings (depth is aligned to colour).
        warmup_frames: frames dropped after start (auto-exposure settles).
        timeout_ms: wait for a frame at most this long.
    """

    name: str
    calibration_file: str
    serial: str | None = None
    width: int = 640
    height: int = 480
    fps: int = 30
    warmup_frames: int = 15
    timeout_ms: int = 2000

    def __post_init__(self) -> None:
        if not self.name:
            raise ValueError("RealSenseConfig.name must name the camera (the key in the calibration file)")
        if self.width <= 0 or self.height <= 0 or self.fps <= 0:
            raise ValueError(f"width, height and fps must be > 0, got {self.width}, {self.height}, {self.fps}")
        if self.warmup_frames < 0 or self.timeout_ms <= 0:
            raise ValueError(f"warmup_frames must be >= 0 and timeout_ms > 0, got {self.warmup_frames}, "
                             f"{self.timeout_ms}")


def _pyrealsense2():
    from pointact.registry import require_extra

    return require_extra("pyrealsense2", "realsense", "RealSenseSource (the RealSense SDK)",
                         note="pyrealsense2; on a Jetson use your platform's librealsense build")


class RealSenseSource(RGBDSource):
    """An Intel RealSense RGB-D camera (see the module docstring); one device per source.

    The calibration file is read (and the camera's pose checked) before the device starts, so a
    missing calibration fails fast with the command that writes one.
    """

    def __init__(self, cfg: RealSenseConfig):
        from pointact.geometry.calibration import load_calibration

        self.cfg = cfg
        calib = load_calibration(cfg.calibration_file)
        if cfg.name not in calib:
            raise ValueError(f"calibration file {cfg.calibration_file} has no camera {cfg.name!r} (it has "
                             f"{sorted(calib)}); add its T_world_cam or set RealSenseConfig.name")
        self.T_world_cam = calib[cfg.name]["T_world_cam"].astype(np.float32)
        self.cameras = (cfg.name,)
        rs = _pyrealsense2()
        self._rs = rs
        self._pipeline = rs.pipeline()
        config = rs.config()
        if cfg.serial:
            config.enable_device(cfg.serial)
        config.enable_stream(rs.stream.depth, cfg.width, cfg.height, rs.format.z16, cfg.fps)
        config.enable_stream(rs.stream.color, cfg.width, cfg.height, rs.format.rgb8, cfg.fps)
        profile = self._pipeline.start(config)
        self._closed = False
        try:
            self.depth_scale_m = float(profile.get_device().first_depth_sensor().get_depth_scale())
            self._align = rs.align(rs.stream.color)
            intr = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
            self.K_cam = make_intrinsics(intr.fx, intr.fy, intr.ppx, intr.ppy)
            check_intrinsics(self.K_cam, (intr.height, intr.width), f"RealSense {cfg.name!r}")
            if any(abs(c) > 1e-6 for c in intr.coeffs):
                logger.warning("RealSense %s: colour stream has distortion %s; images are used undistorted-as-is",
                               cfg.name, list(intr.coeffs))
            for _ in range(cfg.warmup_frames):
                self._pipeline.wait_for_frames(cfg.timeout_ms)
        except BaseException:
            self.close()
            raise

    def read(self) -> dict[str, Any]:
        frames = self._align.process(self._pipeline.wait_for_frames(self.cfg.timeout_ms))
        depth, color = frames.get_depth_frame(), frames.get_color_frame()
        if not depth or not color:
            raise RuntimeError(f"RealSense {self.cfg.name!r} delivered no depth/colour pair within "
                               f"{self.cfg.timeout_ms} ms; check the USB 3 connection")
        depth_m = depth_raw_to_metres(np.asanyarray(depth.get_data()), self.depth_scale_m)
        check_depth_units(depth_m, f"RealSense {self.cfg.name!r}")
        name = self.cfg.name
        return {
            "images": {name: np.ascontiguousarray(np.asanyarray(color.get_data()), dtype=np.uint8)},
            "depths": {name: depth_m},
            "K_cam": {name: self.K_cam.copy()},
            "T_world_cam": {name: self.T_world_cam.copy()},
            "timestamp_s": float(frames.get_timestamp()) / 1000.0,
        }

    def close(self) -> None:
        if not getattr(self, "_closed", True):
            self._closed = True
            self._pipeline.stop()


class MultiSource(RGBDSource):
    """Several sources read one after the other and merged into one multi-camera observation.

    ``timestamp_s`` is the earliest of the sources' timestamps, ``skew_s`` the spread between
    them (a large skew means the views show different moments of a moving scene).
    """

    def __init__(self, sources: Sequence[RGBDSource]):
        if not sources:
            raise ValueError("MultiSource needs at least one source")
        names = [c for s in sources for c in s.cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"camera names must be unique across sources, got {names}")
        self.sources = list(sources)
        self.cameras = tuple(names)

    def read(self) -> dict[str, Any]:
        parts = [s.read() for s in self.sources]
        out: dict[str, Any] = {k: {} for k in ("images", "depths", "K_cam", "T_world_cam")}
        for p in parts:
            for k in out:
                out[k].update(p.get(k, {}))
        stamps = [float(p.get("timestamp_s", time.time())) for p in parts]
        out["timestamp_s"], out["skew_s"] = min(stamps), max(stamps) - min(stamps)
        for k in ("state", "instruction"):
            if k in parts[0]:
                out[k] = parts[0][k]
        return out

    def close(self) -> None:
        for s in self.sources:
            s.close()

