"""The one process pool of the project: evaluation and collection spread their jobs over it.

A **worker** is a picklable object with ``setup()`` (run once in the process that runs the jobs:
load a checkpoint, set one torch thread, open simulators), ``__call__(job) -> result`` and
``close()``. :class:`WorkerPool` runs it in spawned processes (fresh processes: no inherited
OpenGL context or torch thread state), or with ``processes == 1`` in this process, so the two
cases run the same worker code. Results come back in job order (:meth:`WorkerPool.imap`, lazily,
a bounded number in flight) or as they finish (:meth:`WorkerPool.as_completed`).
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Iterable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures import as_completed as futures_as_completed
from typing import Any, Protocol

__all__ = ["Worker", "WorkerPool"]


class Worker(Protocol):
    """What a :class:`WorkerPool` runs (see the module docstring)."""

    def setup(self) -> None: ...

    def __call__(self, job: Any) -> Any: ...

    def close(self) -> None: ...


#: The worker of this process once the pool's initializer ran (a spawned process runs one worker).
_PROCESS_WORKER: list[Worker] = []


def _setup_process(worker: Worker) -> None:
    worker.setup()
    _PROCESS_WORKER[:] = [worker]


def _run_job(job: Any) -> Any:
    return _PROCESS_WORKER[0](job)


class WorkerPool:
    """``processes`` spawned processes running ``worker`` (``processes == 1``: this process).

    Use as a context manager: entering sets the worker up (in every process), leaving closes it
    in this process or shuts the processes down (jobs not started are cancelled).
    """

    def __init__(self, worker: Worker, processes: int) -> None:
        if processes < 1:
            raise ValueError(f"workers must be >= 1, got {processes}")
        self.worker = worker
        self.processes = int(processes)
        self._executor: ProcessPoolExecutor | None = None

    def __enter__(self) -> WorkerPool:
        if self.processes == 1:
            self.worker.setup()
        else:
            self._executor = ProcessPoolExecutor(self.processes, mp_context=mp.get_context("spawn"),
                                                 initializer=_setup_process, initargs=(self.worker,))
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._executor is None:
            self.worker.close()
        else:
            self._executor.shutdown(wait=True, cancel_futures=True)
            self._executor = None

    def imap(self, jobs: Iterable[Any]) -> Iterator[Any]:
        """Results in job order, computed lazily: at most ``2 * processes`` jobs in flight (in this
        process: one job per result asked for). Closing the iterator early cancels the others."""
        jobs = iter(jobs)
        if self._executor is None:
            for job in jobs:
                yield self.worker(job)
            return
        pending: list[Future] = []
        try:
            for job in jobs:
                pending.append(self._executor.submit(_run_job, job))
                if len(pending) >= 2 * self.processes:
                    break
            while pending:
                fut = pending.pop(0)
                nxt = next(jobs, None)
                if nxt is not None:
                    pending.append(self._executor.submit(_run_job, nxt))
                yield fut.result()
        finally:
            for fut in pending:
                fut.cancel()

    def as_completed(self, jobs: Iterable[Any]) -> Iterator[tuple[Any, Any]]:
        """``(job, result)`` pairs as the jobs finish (in this process: in job order)."""
        if self._executor is None:
            for job in jobs:
                yield job, self.worker(job)
            return
        futures = {self._executor.submit(_run_job, job): job for job in jobs}
        for fut in futures_as_completed(futures):
            yield futures[fut], fut.result()
