"""LeRobot's depth encoding: 12-bit quantisation codes, their metadata, and the video streams that carry them.

LeRobot (``lerobot.datasets.depth_utils`` and ``lerobot.configs.video.DepthEncoderConfig`` in
huggingface/lerobot) stores a depth map as 12-bit codes ``q in [0, 4095]`` in a single-channel
``gray12le`` HEVC stream (lossless by default, ``x265-params lossless=1``). With
``depth_min`` / ``depth_max`` / ``shift`` in metres:

- log (default): ``q = rint(4095 * (ln(d + shift) - ln(d_min + shift)) / (ln(d_max + shift) - ln(d_min + shift)))``,
  decoded as ``d = exp(q * s + ln(d_min + shift)) - shift`` with ``s = (ln(d_max + shift) - ln(d_min + shift)) / 4095``;
- linear: ``q = rint(4095 * (d - d_min) / (d_max - d_min))``, decoded as ``d = d_min + q * (d_max - d_min) / 4095``;

codes are clipped to ``[0, 4095]`` when encoding and depths to ``[d_min, d_max]`` when decoding.
Defaults: ``d_min = 0.01``, ``d_max = 10``, ``shift = 3.5``, log. The parameters live in
``meta/info.json`` under ``features[key]["info"]`` as ``video.depth_min``, ``video.depth_max``,
``video.shift``, ``video.use_log``, next to ``"is_depth_map": true``.

One deliberate difference on decoding: a sensor's "no reading" (depth 0) quantises to code 0,
which LeRobot decodes as ``d_min``; :meth:`DepthQuantization.dequantize` returns 0 (invalid) for
code 0 by default (``code0_invalid=False`` gives LeRobot's value), so invalid pixels stay invalid
in the episode store and never become points 1 cm in front of the camera. Symmetrically, pointact's
encoder gives valid depths at least code 1 (``reserve_code0``), so an exported dataset keeps its
invalid pixels apart from depths near ``depth_min``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from pointact.registry import require_extra

logger = logging.getLogger(__name__)

__all__ = [
    "DEPTH_INFO_KEYS",
    "TWELVE_BIT_FORMATS",
    "VIDEO_CODECS",
    "DepthQuantization",
    "VideoWriter",
    "is_depth_feature",
    "read_video_frames",
    "video_feature_info",
]

#: The ``features[key]["info"]`` keys that hold the quantisation parameters.
DEPTH_INFO_KEYS = ("video.depth_min", "video.depth_max", "video.shift", "video.use_log")
#: Pixel formats whose first plane carries 12-bit codes (LeRobot writes ``gray12le``).
TWELVE_BIT_FORMATS = ("gray12le", "gray12be", "yuv420p12le", "yuv422p12le", "yuv444p12le")
#: 8-bit pixel formats: depth in them is not LeRobot's encoding (legacy grey levels x a scale).
EIGHT_BIT_FORMATS = ("gray", "yuv420p", "yuvj420p", "yuv422p", "yuvj422p", "yuv444p", "yuvj444p", "rgb24", "gbrp")


def is_depth_feature(feature: Mapping[str, Any]) -> bool:
    """Whether a LeRobot feature is a depth map, by LeRobot's own metadata: ``info.is_depth_map`` (current
    LeRobot), ``info.video.is_depth_map`` (LeRobot 0.4's spelling) or ``video_info.video.is_depth_map``
    (v2.x datasets). A key name is no evidence: ``pointact import lerobot --depth-key CAM=KEY`` names a
    depth feature whose metadata does not say so."""
    info = feature.get("info") or {}
    video_info = feature.get("video_info")
    return bool(_as_bool(info.get("is_depth_map", False)) or _as_bool(info.get("video.is_depth_map", False))
                or (isinstance(video_info, Mapping) and _as_bool(video_info.get("video.is_depth_map", False))))


@dataclass(frozen=True)
class DepthQuantization:
    """LeRobot's depth quantiser (see the module docstring for the formulas).

    Attributes:
        depth_min_m: depth at code 0, metres.
        depth_max_m: depth at code ``2**bits - 1``, metres.
        shift_m: pre-log offset, metres (log mode only; ``depth_min_m + shift_m > 0``).
        use_log: log (True, LeRobot's default) or linear quantisation.
        bits: code width (LeRobot: 12).
    """

    depth_min_m: float = 0.01
    depth_max_m: float = 10.0
    shift_m: float = 3.5
    use_log: bool = True
    bits: int = 12

    def __post_init__(self) -> None:
        if not self.depth_max_m > self.depth_min_m:
            raise ValueError(f"depth_max_m must be > depth_min_m, got {self.depth_max_m} <= {self.depth_min_m}")
        if self.use_log and self.depth_min_m + self.shift_m <= 0:
            raise ValueError(f"log quantisation needs depth_min_m + shift_m > 0, got {self.depth_min_m} + "
                             f"{self.shift_m}")
        if not 1 <= self.bits <= 16:
            raise ValueError(f"bits must be in [1, 16], got {self.bits}")

    @property
    def qmax(self) -> int:
        return (1 << self.bits) - 1

    def _scale_offset(self) -> tuple[float, float]:
        if self.use_log:
            lo, hi = math.log(self.depth_min_m + self.shift_m), math.log(self.depth_max_m + self.shift_m)
            return (hi - lo) / self.qmax, lo
        return (self.depth_max_m - self.depth_min_m) / self.qmax, self.depth_min_m

    def quantize(self, depth_m: np.ndarray, reserve_code0: bool = True) -> np.ndarray:
        """``depth_m`` float (..., H, W) metres (0 / non-finite = invalid) -> uint16 codes, invalid -> 0.

        ``reserve_code0``: valid depths within half a step of ``depth_min_m`` get code 1, not 0, so
        they are not read back as invalid (LeRobot's quantiser gives them 0: ``False``)."""
        d = np.asarray(depth_m, dtype=np.float64)
        scale, offset = self._scale_offset()
        valid = np.isfinite(d) & (d > 0)
        safe = np.where(valid, d, self.depth_min_m)
        x = np.log(safe + self.shift_m) if self.use_log else safe
        q = np.clip(np.rint((x - offset) / scale), 1 if reserve_code0 else 0, self.qmax)
        return np.where(valid, q, 0).astype(np.uint16)

    def dequantize(self, codes: np.ndarray, code0_invalid: bool = True) -> np.ndarray:
        """uint16 codes (..., H, W) -> float32 metres in ``[depth_min_m, depth_max_m]`` (LeRobot's inverse);
        code 0 -> 0 (invalid) when ``code0_invalid``."""
        q = np.asarray(codes)
        if q.size and int(q.max()) > self.qmax:
            raise ValueError(f"depth codes up to {int(q.max())} exceed the {self.bits}-bit maximum {self.qmax}; "
                             "the stream is not LeRobot's 12-bit depth encoding")
        scale, offset = self._scale_offset()
        x = q.astype(np.float64) * scale + offset
        d = np.exp(x) - self.shift_m if self.use_log else x
        d = np.clip(d, self.depth_min_m, self.depth_max_m)
        if code0_invalid:
            d = np.where(q == 0, 0.0, d)
        return d.astype(np.float32)

    def step_m(self, depth_m: np.ndarray) -> np.ndarray:
        """Quantisation step (metres) at ``depth_m``: the decoded error is at most half of it inside the range."""
        scale, _ = self._scale_offset()
        d = np.asarray(depth_m, dtype=np.float64)
        return (d + self.shift_m) * scale if self.use_log else np.full_like(d, scale)

    def to_feature_info(self) -> dict[str, Any]:
        """The ``features[key]["info"]`` entries LeRobot reads back (``video.depth_min`` ...)."""
        return {"video.depth_min": float(self.depth_min_m), "video.depth_max": float(self.depth_max_m),
                "video.shift": float(self.shift_m), "video.use_log": bool(self.use_log)}

    @classmethod
    def from_feature_info(cls, key: str, feature: Mapping[str, Any]) -> DepthQuantization:
        """The parameters a LeRobot depth feature declares; an error naming the missing ones otherwise."""
        info = feature.get("info") or {}
        missing = [k for k in DEPTH_INFO_KEYS if info.get(k) is None]
        if missing:
            d = cls()
            raise ValueError(
                f"depth feature {key!r} is a 12-bit depth video but meta/info.json has no {', '.join(missing)} in "
                f"features[{key!r}]['info'], so its codes cannot be turned into metres. LeRobot's reader would "
                f"assume its defaults (depth_min {d.depth_min_m} m, depth_max {d.depth_max_m} m, shift {d.shift_m} m, "
                "log). If those (or others) are right, pass them: `pointact import lerobot ... --depth-quant "
                "0.01,10,3.5,log` (MIN,MAX,SHIFT,log|linear; metres), or depth_quantization={key: "
                "DepthQuantization(...)} in Python"
            )
        return cls(float(info["video.depth_min"]), float(info["video.depth_max"]), float(info["video.shift"]),
                   _as_bool(info["video.use_log"]))

    @classmethod
    def parse(cls, text: str) -> DepthQuantization:
        """``"MIN,MAX,SHIFT,log|linear"`` (metres), e.g. ``"0.01,10,3.5,log"``; ``"lerobot-defaults"``."""
        if text.strip() == "lerobot-defaults":
            return cls()
        parts = [p.strip() for p in text.split(",")]
        if len(parts) != 4 or parts[3] not in ("log", "linear"):
            raise ValueError(f"depth quantisation {text!r} must be MIN,MAX,SHIFT,log|linear in metres, e.g. "
                             "0.01,10,3.5,log, or lerobot-defaults")
        try:
            lo, hi, shift = (float(p) for p in parts[:3])
        except ValueError as err:
            raise ValueError(f"depth quantisation {text!r}: MIN, MAX and SHIFT must be numbers (metres)") from err
        return cls(lo, hi, shift, parts[3] == "log")


def _as_bool(v: Any) -> bool:
    if isinstance(v, str):
        return v.strip().lower() in ("1", "true", "yes")
    return bool(v)


def _av():
    return require_extra("av", "data", "LeRobot videos (PyAV)")


def read_video_frames(path: Path, from_s: float, n_frames: int, fps: float, kind: str = "rgb") -> tuple[np.ndarray, str]:
    """``n_frames`` frames starting at time ``from_s`` of the video ``path`` and the stream's pixel format.

    ``kind``: ``"rgb"`` -> uint8 ``(n, H, W, 3)``; ``"depth12"`` -> uint16 codes ``(n, H, W)`` (12-bit
    streams only); ``"gray8"`` -> uint8 ``(n, H, W)`` (8-bit streams only). A depth stream in another
    pixel format raises an error naming it.
    """
    av = _av()
    if not path.exists():
        raise ValueError(f"video file {path} is missing")
    fmt = {"rgb": "rgb24", "depth12": "gray12le", "gray8": "gray"}[kind]
    frames: list[np.ndarray] = []
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        pix_fmt = str(stream.codec_context.pix_fmt or stream.format.name)
        if kind == "depth12" and pix_fmt not in TWELVE_BIT_FORMATS:
            raise ValueError(
                f"depth video {path} has pixel format {pix_fmt!r}; LeRobot depth is 12-bit ({', '.join(TWELVE_BIT_FORMATS)}). "
                + ("An 8-bit depth video holds dataset-specific grey levels: pass depth_scale (metres per grey level, "
                   "`--depth-scale`) to read it as levels x scale." if pix_fmt in EIGHT_BIT_FORMATS else
                   "This pixel format is not supported for depth.")
            )
        if kind == "gray8" and pix_fmt not in EIGHT_BIT_FORMATS:
            raise ValueError(f"video {path} has pixel format {pix_fmt!r}, not an 8-bit format; depth_scale applies "
                             "only to 8-bit depth videos (12-bit LeRobot depth carries its own quantisation)")
        tb = float(stream.time_base) if stream.time_base else 1.0 / fps
        if from_s > 0:
            container.seek(int(from_s / tb), stream=stream, backward=True, any_frame=False)
        half = 0.5 / fps
        for frame in container.decode(stream):
            t = float(frame.pts * tb) if frame.pts is not None else len(frames) / fps
            if t < from_s - half:
                continue
            frames.append(frame.to_ndarray(format=fmt))
            if len(frames) == n_frames:
                break
    if len(frames) < n_frames:
        raise ValueError(f"video {path} has only {len(frames)} frames from t={from_s:.3f}s, need {n_frames}")
    return np.stack(frames), pix_fmt


#: Codec settings of :class:`VideoWriter`: ``name -> (encoder, pix_fmt, options)``. Every stream has a
#: keyframe every 2 frames (``g = 2``, LeRobot's encoder default), so a random frame decodes from at most
#: one frame before it, and no B-frames: with reordered frames a keyframe's decode time precedes an
#: earlier frame's, and the keyframe seek of LeRobot's pyav decoder lands after the frame it asked for.
VIDEO_CODECS: dict[str, tuple[str, str, dict[str, str]]] = {
    # RGB, LeRobot's default (``encode_video_frames``: libsvtav1, yuv420p, crf 30, preset 12): lossy, small,
    # played by LeRobot's decoders and by browsers.
    "av1": ("libsvtav1", "yuv420p", {"crf": "30", "g": "2", "preset": "12"}),
    # RGB, bit-exact: HEVC on planar RGB (no YUV conversion), x265 lossless.
    "hevc-lossless": ("libx265", "gbrp", {"x265-params": "lossless=1:bframes=0", "g": "2"}),
    # RGB, lossy, the most widely played codec.
    "h264": ("libx264", "yuv420p", {"crf": "18", "g": "2", "bf": "0"}),
    # Depth: LeRobot's DepthEncoderConfig defaults (HEVC, gray12le, lossless).
    "depth": ("libx265", "gray12le", {"x265-params": "lossless=1:bframes=0", "g": "2"}),
}
#: What LeRobot records as ``video.codec`` (PyAV's canonical codec name) per encoder.
_CODEC_NAMES = {"libsvtav1": "av1", "libx265": "hevc", "libx264": "h264"}
#: Options that only quiet an encoder's own logging (not recorded in the feature's metadata).
_QUIET_OPTIONS = {"libx265": ("x265-params", ":log-level=error")}


def video_feature_info(codec: str, width: int, height: int, fps: int) -> dict[str, Any]:
    """The ``features[key]["info"]`` entries of a video written with ``codec`` (a :data:`VIDEO_CODECS` key), as
    LeRobot records them (``video.height`` ... ``has_audio``; the depth flag in both spellings, ``is_depth_map``
    and LeRobot 0.4's ``video.is_depth_map``), plus the encoder settings (``video.g``, ``video.crf``, ...)."""
    encoder, pix_fmt, opts = VIDEO_CODECS[codec]
    depth = codec == "depth"
    return {"video.height": height, "video.width": width, "video.codec": _CODEC_NAMES[encoder],
            "video.pix_fmt": pix_fmt, "video.is_depth_map": depth, "video.fps": int(fps),
            "video.channels": 1 if pix_fmt.startswith("gray") else 3, "has_audio": False,
            "video.g": int(opts["g"]), "video.crf": int(opts["crf"]) if "crf" in opts else None,
            "video.extra_options": {k: v for k, v in opts.items() if k not in ("g", "crf")},
            "is_depth_map": depth}


class VideoWriter:
    """One mp4 stream written frame by frame (RGB uint8 ``(H, W, 3)`` or 12-bit codes uint16 ``(H, W)``).

    ``codec`` is a key of :data:`VIDEO_CODECS`. Frame ``i`` gets ``pts = i`` in a ``1/fps`` time base,
    so an episode starting at frame ``k`` of the file starts at ``k / fps`` seconds.
    """

    def __init__(self, path: Path, fps: int, width: int, height: int, codec: str):
        av = _av()
        if codec not in VIDEO_CODECS:
            raise ValueError(f"unknown video codec {codec!r}; choose from {sorted(VIDEO_CODECS)}")
        self.encoder, self.pix_fmt, opts = VIDEO_CODECS[codec]
        if self.pix_fmt == "yuv420p" and (width % 2 or height % 2):
            raise ValueError(f"{codec} video ({self.pix_fmt}) needs an even width and height, got {width}x{height}; "
                             "choose rgb_codec='hevc-lossless' (--rgb-codec hevc-lossless) for odd image sizes")
        self.codec, self.path, self.fps, self.width, self.height = codec, Path(path), int(fps), width, height
        self.path.parent.mkdir(parents=True, exist_ok=True)
        options = dict(opts)
        if self.encoder in _QUIET_OPTIONS:
            key, quiet = _QUIET_OPTIONS[self.encoder]
            options[key] = options[key] + quiet if key in options else quiet
        self._container = av.open(str(self.path), "w")
        self._stream = self._container.add_stream(self.encoder, rate=self.fps, options=options)
        self._stream.pix_fmt, self._stream.width, self._stream.height = self.pix_fmt, width, height
        self._stream.time_base = Fraction(1, self.fps)
        self.count = 0

    def write(self, frames: Iterable[np.ndarray]) -> None:
        av = _av()
        for f in frames:
            if self.pix_fmt == "gray12le":
                vf = av.VideoFrame(self.width, self.height, "gray12le")
                plane = vf.planes[0]
                dst = np.frombuffer(plane, dtype=np.uint16).reshape(self.height, plane.line_size // 2)
                dst[:, : self.width] = f  # rows are padded to line_size: write with the stride
            else:
                vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")
            vf.pts, vf.time_base = self.count, Fraction(1, self.fps)
            for pkt in self._stream.encode(vf):
                self._container.mux(pkt)
            self.count += 1

    def close(self) -> None:
        for pkt in self._stream.encode():
            self._container.mux(pkt)
        self._container.close()
