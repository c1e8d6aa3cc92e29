"""The trainer's malloc policy: memory a step frees stays in the process for the next step.

A training step allocates and frees the same large buffers every step: activations saved for the
backward, gradients (``zero_grad(set_to_none=True)`` frees them), the sparse convolution's gathered
pair rows. With its defaults glibc serves allocations above its mmap threshold (128 KiB, adapting
up to 32 MiB) with fresh ``mmap`` pages and returns the free top of the heap to the OS beyond its
trim threshold, so each step page-faults (and the kernel zeroes) much of the same memory again.
On PTv3 Large (4096 points, one thread, fp32) that was ~1 s of system time per four
forward+backward steps, and a step took 2310 ms against 1857 ms with :func:`keep_freed_memory`
(one measurement; ``benchmarks/ptv3_encoder.py --compare`` gave 1.13x in another run).

:func:`keep_freed_memory` sets, through ``mallopt``: the mmap threshold to glibc's largest (32 MiB),
the trim threshold to 2 GiB - 1 and a 256 MiB pad for each heap extension. Freed memory is then
reused by the process: its resident size stays near its peak instead of shrinking between steps.
glibc (Linux) only; elsewhere, with ``POINTACT_MALLOC=default``, or where the user has set one of
glibc's own ``MALLOC_*_`` variables for these settings, malloc is left as it is.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os

log = logging.getLogger(__name__)

# mallopt parameter numbers of glibc's <malloc.h>
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3

#: The settings, ``mallopt`` parameter -> bytes (32 MiB is glibc's ``DEFAULT_MMAP_THRESHOLD_MAX`` on 64 bits).
KEEP_FREED_SETTINGS: dict[int, int] = {
    _M_MMAP_THRESHOLD: 32 * 1024 * 1024,
    _M_TRIM_THRESHOLD: 2**31 - 1,
    _M_TOP_PAD: 256 * 1024 * 1024,
}

#: glibc's environment variables for the same settings: a user who sets one keeps their own.
GLIBC_ENV = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_TOP_PAD_")

_applied = False


def keep_freed_memory() -> bool:
    """Apply :data:`KEEP_FREED_SETTINGS` to this process's glibc malloc (once).

    Returns whether they are in effect: False off glibc, with ``POINTACT_MALLOC=default``, or when
    one of :data:`GLIBC_ENV` is set. The setting is process-wide and lasts until the process exits.
    """
    global _applied
    if _applied:
        return True
    if os.environ.get("POINTACT_MALLOC", "").lower() == "default":
        return False
    user_set = [name for name in GLIBC_ENV if name in os.environ]
    if user_set:
        log.info("malloc: keeping the user's %s", ", ".join(user_set))
        return False
    libc = _glibc()
    if libc is None:
        return False
    for param, value in KEEP_FREED_SETTINGS.items():
        if libc.mallopt(param, value) != 1:  # argtypes set in _glibc()
            log.warning("malloc: mallopt(%d, %d) failed; keeping glibc's defaults", param, value)
            return False
    _applied = True
    log.debug("malloc: freed memory stays in the process (mmap threshold 32 MiB, no trimming)")
    return True


def _glibc() -> ctypes.CDLL | None:
    """This process's C library when it is glibc (``gnu_get_libc_version`` exists), else None."""
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        libc = ctypes.CDLL(name)
    except OSError:
        return None
    if not hasattr(libc, "gnu_get_libc_version") or not hasattr(libc, "mallopt"):
        return None  # musl, macOS, ...: their mallocs have no such knobs
    libc.mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    libc.mallopt.restype = ctypes.c_int
    return libc
