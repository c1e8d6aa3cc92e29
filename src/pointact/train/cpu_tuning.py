"""The trainer's CPU tuning behind one object: compute threads, the allocator, the frame-cache handoff.

On a CPU a training step's speed depends on more than the model: how many torch compute threads
share the cores with the data workers (:mod:`pointact.train.threads`), which allocator serves the
thousands of tensors a step allocates and frees (:mod:`pointact.train.malloc`), and which process
builds the batches once the one data worker's frame cache holds every frame. :class:`CpuTuning`
makes these choices, so the trainer itself reads as setup -> run -> step -> log -> checkpoint and
calls it at three named points:

- construction (first thing in the trainer's setup): the thread policy, glibc's keep-freed-memory
  settings, the log line naming the allocator;
- :meth:`CpuTuning.plan` (once the dataset is known, before its worker starts): the warm step from
  which the worker's core goes to computing, and where the worker exports its full cache;
- :meth:`CpuTuning.start_at` (the resume step) and :meth:`CpuTuning.before_step` (every step): take
  the worker's core at the warm step, and adopt the exported cache into this process, after which
  the trainer builds its batches here and stops the worker.

None of it changes what is computed: the thread count and the handoff are functions of the step
(a resumed run computes as the uninterrupted one), the batches built here are the worker's bit for
bit (the data order and every sample's randomness are functions of the step), and the allocator
changes addresses only. The mimalloc preload itself happens before this process's Python starts
(:func:`pointact.train.malloc.relaunch_with_mimalloc`, called by the ``pointact`` command's entry).
"""

from __future__ import annotations

import logging
import math
import shutil
import tempfile
import weakref
from pathlib import Path
from typing import Any

import torch

from pointact.train.config import TrainConfig
from pointact.train.malloc import describe_allocator, keep_freed_memory
from pointact.train.threads import apply_thread_policy, warm_cache_threads

log = logging.getLogger(__name__)

__all__ = ["CpuTuning"]


class CpuTuning:
    """The CPU choices of one training process (see the module docstring for when each applies).

    Attributes:
        initial_threads: torch's compute threads before the policy lowered them (the ceiling).
        threads: the compute threads in effect now.
        warm_step: the first step whose samples all come from the worker's frame cache (one pass
            over the data), or None when the switch does not apply.
        warm_threads: the compute threads from ``warm_step`` on (``threads`` when it never comes).
        cache_handoff: the file the worker writes its full frame cache to, until it is adopted; None
            when there is no handoff (or after it).
    """

    def __init__(self, cfg: TrainConfig, *, world: int, is_main: bool) -> None:
        self.cfg, self.world, self.is_main = cfg, world, is_main
        self.initial_threads = torch.get_num_threads()
        self.threads = apply_thread_policy(cfg.num_workers, cfg.num_threads)  # cores left after the data workers
        keep_freed_memory()  # glibc: no page faults for the buffers every step frees and allocates again
        log.info(describe_allocator())  # mimalloc when the `pointact` command preloaded it
        self.warm_step: int | None = None
        self.warm_threads = self.threads
        self.cache_handoff: Path | None = None
        self._dataset: Any = None

    # ------------------------------------------------------------------------------ named points
    def plan(self, dataset: Any) -> None:
        """The warm step and the cache handoff for ``dataset``; call before its data worker starts
        (the worker inherits the export setting)."""
        self._dataset = dataset
        self.warm_step, self.warm_threads = self._cache_warm_point(dataset)
        self.cache_handoff = self._prepare_cache_handoff(dataset)

    def start_at(self, step: int) -> None:
        """A run that starts (resumes) at ``step`` past the warm step computes on the warm threads at once."""
        if self.warm_step is not None and step >= self.warm_step:
            self._take_worker_cores()

    def before_step(self, step: int) -> bool:
        """Before optimiser step ``step``: take the worker's core at the warm step; returns True when
        the worker's exported frame cache was adopted now, i.e. the caller builds its batches in this
        process from ``step`` on and stops the worker."""
        if step == self.warm_step:
            self._take_worker_cores()
        if self.cache_handoff is not None and step >= self.warm_step and self.cache_handoff.exists():
            return self._adopt_worker_cache(step)
        return False

    # ------------------------------------------------------------------------------ their parts
    def _cache_warm_point(self, dataset: Any) -> tuple[int | None, int]:
        """``(step, threads)``: from ``step`` on, the one data worker serves every sample from its frame
        cache and the trainer computes on ``threads`` instead; ``(None, threads now)`` when that never holds.

        Only for one process with one worker and no ``num_threads`` (with more workers each sees a
        random part of an epoch's frames, so their caches fill over many epochs) and a dataset whose
        cache is estimated to hold all its frames; the step is the first after one pass over the data.
        """
        cfg = self.cfg
        holds_all = getattr(dataset, "frame_cache_holds_all", None)
        if cfg.num_threads is not None or cfg.num_workers != 1 or self.world != 1 or holds_all is None:
            return None, self.threads
        threads = warm_cache_threads(self.initial_threads)
        if threads <= self.threads or not holds_all():
            return None, self.threads
        return math.ceil(len(dataset) / cfg.global_batch_size), threads

    def _take_worker_cores(self) -> None:
        torch.set_num_threads(self.warm_threads)
        if self.is_main:
            log.info("the data worker's frame cache holds every frame: %d -> %d torch compute threads",
                     self.threads, self.warm_threads)
        self.threads = self.warm_threads

    def _prepare_cache_handoff(self, dataset: Any) -> Path | None:
        """Where the data worker writes its frame cache once it holds every frame, when the warm point
        applies and the dataset can export it (``export_frame_cache_to``); else None.

        Why: even reading every sample from its cache, a worker process beside two compute threads on
        two cores slows the step more than building the batch in the training process does (its
        wake-ups stall the compute threads' parallel regions; see ``docs/performance.md``).
        """
        if self.warm_step is None or not hasattr(dataset, "export_frame_cache_to"):
            return None
        tmp = Path(tempfile.mkdtemp(prefix="pointact-frame-cache-"))
        self._handoff_cleanup = weakref.finalize(self, shutil.rmtree, tmp, True)
        path = tmp / "frames.pkl"
        dataset.export_frame_cache_to(path)  # before the worker starts: it inherits the setting
        return path

    def _adopt_worker_cache(self, step: int) -> bool:
        """Serve every frame in this process from the worker's exported cache; remove the file.
        False (a warning; the worker keeps building the batches) when the file is damaged."""
        path, self.cache_handoff = self.cache_handoff, None
        self._dataset.export_frame_cache_to(None)
        try:
            self._dataset.adopt_frame_cache(path)
        except ValueError as err:  # a damaged file costs the speed-up, not the run
            log.warning("step %d: %s; the data worker keeps building the batches", step, err)
            return False
        finally:
            self._handoff_cleanup()
        return True
