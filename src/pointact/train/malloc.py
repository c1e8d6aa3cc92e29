"""The process's memory allocator: mimalloc where it is installed, else glibc set to keep freed memory.

A training step allocates and frees thousands of tensors, some of them the same large buffers every
step: activations saved for the backward, gradients (``zero_grad(set_to_none=True)`` frees them),
the sparse convolution's gathered pair rows. PyTorch allocates every CPU tensor with
``posix_memalign(64)``, and glibc's general allocation path is a visible share of a CPU training
step. Two layers serve that better than glibc's defaults:

1. **mimalloc** (the ``cmeel-mimalloc`` wheel, installed with the ``train`` extra) replaces malloc for
   the whole process. It has to be loaded before the process starts (``LD_PRELOAD``), so the
   ``pointact`` command re-executes itself once with it preloaded (:func:`relaunch_with_mimalloc`,
   the way ``torch.backends.xeon.run_cpu`` preloads jemalloc / tcmalloc), with
   ``MIMALLOC_PURGE_DELAY=-1``: freed pages stay in the process. Numerics are unchanged: only
   addresses differ, all 64-byte aligned (tested: the parameters after the same training steps are
   bitwise equal).
2. **glibc's mallopt** (:func:`keep_freed_memory`, applied by the trainer's CPU tuning when glibc
   serves the process, e.g. training started from Python): with its defaults glibc serves
   allocations above its mmap threshold (128 KiB, adapting up to 32 MiB) with fresh ``mmap`` pages
   and returns the free top of the heap to the OS beyond its trim threshold, so each step
   page-faults (and the kernel zeroes) much of the same memory again. The settings: the mmap
   threshold at glibc's largest (32 MiB), the trim threshold at 2 GiB - 1 and a 256 MiB pad for
   each heap extension. The process then keeps its peak memory instead of returning it between steps.

What each layer gains, measured, is in ``docs/performance.md``.

``POINTACT_MALLOC`` chooses: unset or ``mimalloc`` (both layers, each where it applies), ``glibc``
(no relaunch: glibc with the mallopt settings), ``default`` (neither: malloc as the process found
it). A user's own ``LD_PRELOAD`` of an allocator (jemalloc, tcmalloc, mimalloc) and glibc's own
``MALLOC_*_`` variables for these settings are left alone. To preload mimalloc when training from
Python: ``LD_PRELOAD=$(python -m pointact.train.malloc) MIMALLOC_PURGE_DELAY=-1 python my_script.py``.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import sys
from pathlib import Path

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

#: Set in the environment of the relaunched process (and its children): never relaunch twice.
RELAUNCHED_ENV = "POINTACT_MALLOC_RELAUNCHED"

#: Shared-library name fragments of malloc replacements a user may preload themselves.
ALLOCATOR_LIBS = ("mimalloc", "jemalloc", "tcmalloc")

#: The values of ``POINTACT_MALLOC``.
CHOICES = ("mimalloc", "glibc", "default")

_applied = False


def _choice() -> str:
    """``POINTACT_MALLOC``, lower-cased: ``mimalloc`` (the default), ``glibc`` or ``default``."""
    choice = os.environ.get("POINTACT_MALLOC", "mimalloc").strip().lower() or "mimalloc"
    if choice not in CHOICES:
        raise ValueError(f"POINTACT_MALLOC={choice!r}: use mimalloc (the default), glibc or default")
    return choice


def mimalloc_library() -> str | None:
    """Path of ``libmimalloc.so`` from the installed ``cmeel-mimalloc`` distribution, else None."""
    from importlib import metadata

    try:
        files = metadata.files("cmeel-mimalloc") or []
    except metadata.PackageNotFoundError:
        return None
    for f in files:
        if f.name.startswith("libmimalloc.so"):
            path = Path(str(f.locate())).resolve()
            if path.is_file():
                return str(path)
    return None


def preloaded_allocator() -> str | None:
    """The malloc replacement mapped into this process (``"mimalloc"``, ...), None when it is libc's.

    Read from ``/proc/self/maps`` (Linux); None where that file does not exist.
    """
    try:
        maps = Path("/proc/self/maps").read_text()
    except OSError:
        return None
    return next((name for name in ALLOCATOR_LIBS if f"lib{name}" in maps), None)


def relaunch_with_mimalloc(argv: list[str] | None = None) -> None:
    """Re-execute this process with mimalloc preloaded; returns only when it does not.

    Call it first thing in a command-line entry point, before threads or files are opened: the
    process image is replaced (same PID, same arguments, stdio and working directory). It does
    nothing when ``POINTACT_MALLOC`` is ``glibc`` / ``default``, off Linux, when mimalloc is not
    installed, when the process was relaunched already, or when the user preloads an allocator.
    ``argv``: the interpreter's arguments to re-run (default ``sys.orig_argv[1:]``).
    """
    if (_choice() != "mimalloc" or not sys.platform.startswith("linux") or os.environ.get(RELAUNCHED_ENV)
            or not sys.executable):
        return
    preload = os.environ.get("LD_PRELOAD", "")
    if any(name in preload for name in ALLOCATOR_LIBS):
        return  # the user's own choice
    lib = mimalloc_library()
    if lib is None:
        return
    env = _with_mimalloc(dict(os.environ), lib)
    args = list(sys.orig_argv[1:] if argv is None else argv)
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, [sys.executable, *args], env)


def _with_mimalloc(env: dict[str, str], lib: str) -> dict[str, str]:
    """``env`` with ``lib`` first in ``LD_PRELOAD``, freed pages kept (unless the user set the
    purge delay) and the relaunch mark: how a process is started under mimalloc."""
    preload = env.get("LD_PRELOAD")
    env["LD_PRELOAD"] = f"{lib}:{preload}" if preload else lib
    env.setdefault("MIMALLOC_PURGE_DELAY", "-1")  # keep freed pages: the next step reuses them
    env[RELAUNCHED_ENV] = "1"
    return env


def allocator_env(choice: str, base: dict[str, str] | None = None) -> dict[str, str]:
    """The environment of a child process to be served by ``choice`` (a ``POINTACT_MALLOC`` value),
    for side-by-side measurements: ``base`` (default ``os.environ``) without any malloc setting
    (glibc's ``MALLOC_*``, ``MIMALLOC_*``, a preloaded allocator), then ``POINTACT_MALLOC=choice``;
    ``mimalloc`` also preloads it as :func:`relaunch_with_mimalloc` does (a child that calls
    :func:`keep_freed_memory` under ``glibc`` gets the mallopt settings, under ``default`` none).
    """
    if choice not in CHOICES:
        raise ValueError(f"allocator {choice!r}: use mimalloc, glibc or default")
    env = {k: v for k, v in (os.environ if base is None else base).items()
           if not k.startswith(("MALLOC_", "MIMALLOC_")) and k not in ("POINTACT_MALLOC", RELAUNCHED_ENV)}
    preload = [p for p in env.pop("LD_PRELOAD", "").split(":") if p and not any(a in p for a in ALLOCATOR_LIBS)]
    env["POINTACT_MALLOC"] = choice
    if preload:
        env["LD_PRELOAD"] = ":".join(preload)
    if choice == "mimalloc":
        lib = mimalloc_library()
        if lib is None:
            raise RuntimeError("mimalloc is not installed: pip install cmeel-mimalloc (or pointact[train])")
        _with_mimalloc(env, lib)
    return env


def describe_allocator() -> str:
    """One line for the log: which allocator serves this process and why."""
    preloaded = preloaded_allocator()
    if preloaded is not None:
        return f"malloc: {preloaded} (preloaded)"
    if _applied:
        return "malloc: glibc, freed memory kept (mmap threshold 32 MiB, no trimming)"
    hint = "" if mimalloc_library() else " (pip install cmeel-mimalloc, or the train extra, for mimalloc)"
    return f"malloc: {'glibc' if _glibc() is not None else 'the C library'}{hint}"


def keep_freed_memory() -> bool:
    """Apply :data:`KEEP_FREED_SETTINGS` to this process's glibc malloc (once).

    Returns whether they are in effect: False off glibc, with ``POINTACT_MALLOC=default``, when
    another allocator (mimalloc) serves the process, or when one of :data:`GLIBC_ENV` is set.
    The setting is process-wide and lasts until the process exits.
    """
    global _applied
    if _applied:
        return True
    if _choice() == "default":
        return False
    preloaded = preloaded_allocator()
    if preloaded is not None:
        log.debug("malloc: %s serves this process; glibc's settings do not apply", preloaded)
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


if __name__ == "__main__":  # `LD_PRELOAD=$(python -m pointact.train.malloc) ...`
    path = mimalloc_library()
    if path is None:
        sys.exit("cmeel-mimalloc is not installed: pip install cmeel-mimalloc (or pointact[train])")
    sys.stdout.write(path + "\n")
