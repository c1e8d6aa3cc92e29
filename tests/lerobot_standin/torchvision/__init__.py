"""Stand-in for the two torchvision entry points LeRobot 0.4.4's dataset code calls (test side env only).

PyPI's torchvision does not import beside the CPU torch 2.13.0 this project runs on, and LeRobot's
``lerobot.datasets.utils`` / ``lerobot.datasets.video_utils`` import it at module level. This package
provides exactly what those modules use on the dataset path: :func:`set_video_backend` (``"pyav"``),
:class:`io.VideoReader` (frames decoded by PyAV) and :class:`transforms.ToTensor`. Anything else raises
``AttributeError`` / ``ImportError``, so a LeRobot code path that needs more of torchvision fails loudly.
"""

from . import io, transforms

__version__ = "0.0.0+pointact-standin"
_backend = "pyav"


def set_video_backend(backend: str) -> None:
    """Only the ``"pyav"`` backend (LeRobot's fallback when torchcodec is absent) exists here."""
    global _backend
    if backend != "pyav":
        raise ValueError(f"the torchvision stand-in decodes with PyAV only, not {backend!r}")
    _backend = backend


def get_video_backend() -> str:
    return _backend


__all__ = ["get_video_backend", "io", "set_video_backend", "transforms"]
