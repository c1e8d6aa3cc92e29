"""A dataset's per-frame cache, and how a data worker hands a full one to the training process.

A sample's leading transforms that draw no randomness (reading the frame, the voxelized cloud, the
VLM views) give the same result for a store frame every epoch. :class:`FrameCache` keeps that
result per frame up to a byte budget, so later epochs skip the store read and the back-projection;
samples are the same with and without it. Each DataLoader worker process has its own (a pickled
cache arrives empty).

Once one worker's cache holds every frame the samples read, it can write the whole cache to a file
(:meth:`FrameCache.export_to`, armed before the worker starts) for the training process to adopt
(:meth:`FrameCache.adopt`), which then builds the batches itself and stops the worker: the
trainer's CPU tuning (:mod:`pointact.train.cpu_tuning`) decides when.
"""

from __future__ import annotations

import logging
import os
import pickle
from pathlib import Path
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

__all__ = ["FrameCache", "copy_arrays", "load_frame_cache", "nbytes"]


def copy_arrays(x: Any) -> Any:
    """``x`` with every numpy array copied (dicts, lists and tuples walked): a cached sample is never
    handed out to transforms that might write into it."""
    if isinstance(x, np.ndarray):
        return x.copy()
    if isinstance(x, dict):
        return {k: copy_arrays(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return type(x)(copy_arrays(v) for v in x)
    return x


def nbytes(x: Any) -> int:
    """Approximate size of a sample in bytes: its arrays' bytes, 64 for anything else."""
    if isinstance(x, np.ndarray):
        return x.nbytes
    if isinstance(x, dict):
        return sum(nbytes(v) for v in x.values())
    if isinstance(x, list | tuple):
        return sum(nbytes(v) for v in x)
    return 64


class FrameCache:
    """Store frame index -> the cached sample prefix, up to ``limit_mb`` MB.

    Attributes:
        entries: ``{global frame index: sample dict}`` (never handed out: :meth:`get` copies).
        nbytes: the entries' size (:func:`nbytes`), at most ``limit_mb * 2**20``.
        export_path: where to write the cache once it holds every frame (None: never).
    """

    def __init__(self, limit_mb: float) -> None:
        self.limit_mb = float(limit_mb)
        self.entries: dict[int, dict] = {}
        self.nbytes = 0
        self.export_path: Path | None = None
        self._exported = False

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)  # workers start with an empty cache (not a pickled copy)
        state["entries"], state["nbytes"] = {}, 0
        return state

    def get(self, g: int) -> dict | None:
        """A copy of frame ``g``'s cached sample, or None."""
        hit = self.entries.get(g)
        return None if hit is None else copy_arrays(hit)

    def add(self, g: int, sample: dict) -> bool:
        """Keep ``sample`` for frame ``g`` when it fits in the budget; returns whether it was kept."""
        size = nbytes(sample)
        if self.nbytes + size > self.limit_mb * 2**20:
            return False
        self.entries[g] = sample
        self.nbytes += size
        return True

    def fits(self, total_bytes: float) -> bool:
        """Whether ``total_bytes`` of samples fit in the budget."""
        return total_bytes <= self.limit_mb * 2**20

    def export_to(self, path: str | os.PathLike | None) -> None:
        """Write the cache to ``path`` once it holds every frame (:meth:`export_if_full`); ``None`` turns it off.

        One pickle, written under a temporary name and renamed, so the file is whole once it exists.
        Set it before the workers start (they inherit it).
        """
        self.export_path = None if path is None else Path(path)
        self._exported = False

    @property
    def export_pending(self) -> bool:
        """Whether an export is armed and not yet done."""
        return self.export_path is not None and not self._exported

    def export_if_full(self, frames: np.ndarray) -> None:
        """Write the cache (once, written or not) when an export is armed and it holds every one of ``frames``."""
        if not self.export_pending:
            return
        if len(self.entries) < len(frames) or not all(int(g) in self.entries for g in frames):
            return
        path = self.export_path
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        self._exported = True
        try:
            with open(tmp, "wb") as f:
                pickle.dump({"frames": frames, "cache": self.entries, "bytes": self.nbytes}, f, protocol=5)
            os.replace(tmp, path)
        except OSError as exc:  # a full or missing temp dir: the samples keep coming from this process
            tmp.unlink(missing_ok=True)
            logger.warning("could not export the frame cache to %s (%s); this process keeps serving the samples",
                           path, exc)

    def adopt(self, path: str | os.PathLike, frames: np.ndarray) -> None:
        """Replace the entries by those another process exported for the same ``frames``; refuses
        (``ValueError``, the entries unchanged) other frames and a file that is not a whole export."""
        self.entries, self.nbytes = load_frame_cache(path, frames)


def load_frame_cache(path: str | os.PathLike, frames: np.ndarray) -> tuple[dict, int]:
    """``(entries, bytes)`` of a frame cache exported for the store frames ``frames``.

    Raises ``ValueError`` naming ``path`` when the file cannot be read or unpickled, is not an
    export (``{"frames", "cache", "bytes"}``), or was written for other frames.
    """
    try:
        with open(path, "rb") as f:
            exported = pickle.load(f)
        saved, entries, nbytes = exported["frames"], exported["cache"], int(exported["bytes"])
    except (OSError, EOFError, pickle.UnpicklingError, KeyError, TypeError, ValueError, AttributeError) as err:
        raise ValueError(f"{path} is not a whole frame cache ({type(err).__name__}: {err})") from err
    if not isinstance(entries, dict):
        raise ValueError(f"{path} is not a whole frame cache (its 'cache' is a {type(entries).__name__}, not a dict)")
    if not np.array_equal(saved, frames):
        raise ValueError(f"{path} holds the frame cache of another dataset (other frames); export it from this one")
    return entries, nbytes
