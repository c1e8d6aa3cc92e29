"""The trainer's CPU thread policy: one compute thread per core the data workers leave free.

On a small CPU, torch's default (one thread per core) makes the compute threads compete with the
data-loader workers for the same cores; OpenMP threads then spin-wait and a step runs several
times slower. :func:`apply_thread_policy` gives each training process its share of the cores
minus its data workers (or ``num_threads`` when the user names a count).

A worker that serves every sample from its per-frame cache (``data.frame_cache_mb``) hardly needs
its core any more: from the first step after one pass over such a dataset the trainer computes on
:func:`warm_cache_threads` instead (when, and the cache handoff that follows, are decided by
:class:`pointact.train.cpu_tuning.CpuTuning`). The measurements behind these choices are in
``docs/performance.md``.
"""

from __future__ import annotations

import logging
import os

log = logging.getLogger(__name__)


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity where the OS reports it)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def processes_per_node() -> int:
    """Training processes on this machine (``LOCAL_WORLD_SIZE`` of torchrun / accelerate launch, else 1)."""
    try:
        return max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1")))
    except ValueError:
        return 1


def compute_threads(num_workers: int, num_threads: int | None = None, processes: int | None = None) -> int:
    """Torch compute threads for one training process.

    ``num_threads`` when given; else the process's share of the cores (``cores // processes``,
    default :func:`processes_per_node`) minus its ``num_workers`` data workers, at least 1.
    """
    if num_threads is not None:
        return num_threads
    share = available_cores() // (processes or processes_per_node())
    return max(1, share - num_workers)


def apply_thread_policy(num_workers: int, num_threads: int | None = None, processes: int | None = None) -> int:
    """Set torch's intra-op threads for training and return the count in effect.

    An explicit ``num_threads`` is applied as given; the automatic value only ever lowers the
    current count (an ``OMP_NUM_THREADS`` / ``torch.set_num_threads`` chosen by the user stays).
    The setting stays for the rest of the process.
    """
    import torch

    current = torch.get_num_threads()
    threads = compute_threads(num_workers, num_threads, processes)
    if num_threads is None:
        threads = min(threads, current)
    if threads != current:
        torch.set_num_threads(threads)
    log.info("using %d torch compute thread(s) next to %d data worker(s)%s", threads, num_workers,
             "" if num_threads is None else " (num_threads)")
    return threads


def warm_cache_threads(initial_threads: int, processes: int | None = None) -> int:
    """Compute threads once the data worker reads every sample from its frame cache: the process's
    whole share of the cores, at most ``initial_threads`` (torch's count before the policy lowered it,
    so an ``OMP_NUM_THREADS`` chosen by the user stays the ceiling)."""
    return min(compute_threads(num_workers=0, processes=processes), initial_threads)
