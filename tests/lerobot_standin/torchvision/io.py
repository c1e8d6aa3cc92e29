"""``torchvision.io.VideoReader`` as LeRobot's ``decode_video_frames_torchvision`` uses it, on PyAV.

Iterating gives ``{"data": uint8 tensor (3, H, W) RGB, "pts": seconds}``; :meth:`VideoReader.seek`
goes to the keyframe at or before a time (PyAV's seek is keyframe-accurate only, as torchvision's
pyav backend); ``container`` is the open PyAV container (LeRobot closes it).
"""

from __future__ import annotations

import av
import torch


class VideoReader:
    def __init__(self, src: str, stream: str = "video"):
        if stream != "video":
            raise ValueError(f"the torchvision stand-in reads video streams only, not {stream!r}")
        self.container = av.open(str(src))
        self._stream = self.container.streams.video[0]
        self._frames = self.container.decode(self._stream)

    def seek(self, time_s: float, keyframes_only: bool = False) -> VideoReader:
        offset = round(max(time_s, 0.0) / self._stream.time_base)
        self.container.seek(offset, stream=self._stream, backward=True, any_frame=False)
        self._frames = self.container.decode(self._stream)
        return self

    def __iter__(self) -> VideoReader:
        return self

    def __next__(self) -> dict:
        frame = next(self._frames)
        rgb = frame.to_ndarray(format="rgb24")
        return {"data": torch.from_numpy(rgb).permute(2, 0, 1), "pts": float(frame.pts * frame.time_base)}
