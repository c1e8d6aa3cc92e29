"""The one process pool of the project: evaluation and collection spread their jobs over it.

A **worker** is a picklable object with ``setup()`` (run once in the process that runs the jobs:
load a checkpoint, set one torch thread, open simulators), ``__call__(job) -> result`` and
``close()``. :class:`WorkerPool` runs it in spawned processes (fresh processes: no inherited
OpenGL context or torch thread state), or with ``processes == 1`` in this process, so the two
cases run the same worker code. Results come back in job order (:meth:`WorkerPool.imap`, lazily,
a bounded number in flight) or as they finish (:meth:`WorkerPool.as_completed`).

Expert collection (Meta-World, LIBERO) keeps the first successful episodes of a seed stream per
task (:func:`first_successes`), with seeds ``seed + task_index * SEED_STRIDE_PER_TASK + k``.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
from collections.abc import Iterable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures import as_completed as futures_as_completed
from typing import Any, Protocol

__all__ = ["SEED_STRIDE_PER_TASK", "Worker", "WorkerPool", "check_collection_counts", "first_successes"]

logger = logging.getLogger(__name__)

#: Seeds reserved per task in a collection: task ``i`` draws from ``seed + i * SEED_STRIDE_PER_TASK``.
SEED_STRIDE_PER_TASK = 10_000


class Worker(Protocol):
    """What a :class:`WorkerPool` runs (see the module docstring)."""

    def setup(self) -> None: ...

    def __call__(self, job: Any) -> Any: ...

    def close(self) -> None: ...


#: The worker of this process once the pool's initializer ran (a spawned process runs one worker).
_PROCESS_WORKER: list[Worker] = []


def _exit_with_parent(parent_pid: int, poll_s: float = 2.0) -> None:
    """End this worker process once ``parent_pid`` is gone (its parent was killed, not shut down:
    the pool's workers would otherwise go on with their queued jobs, holding cores for nothing)."""
    import threading
    import time

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(poll_s)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _setup_process(worker: Worker, parent_pid: int | None = None) -> None:
    if parent_pid is not None:
        _exit_with_parent(parent_pid)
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
                                                 initializer=_setup_process, initargs=(self.worker, os.getpid()))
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


def check_collection_counts(episodes_field: str, episodes: int, workers: int, max_attempts_factor: float) -> None:
    """The checks every expert collection config makes in ``__post_init__``: at least one episode
    (its field named ``episodes_field``), one worker, and at least one seed tried per kept episode."""
    if episodes < 1:
        raise ValueError(f"{episodes_field} must be >= 1, got {episodes}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if max_attempts_factor < 1.0:
        raise ValueError(f"max_attempts_factor must be >= 1, got {max_attempts_factor}")


def first_successes(task: Any, seeds: Iterator[int], n: int, pool: WorkerPool, bar: Any,
                    attempts: dict[Any, dict[str, int]] | None = None) -> Iterator[Any]:
    """The first ``n`` successful episodes of ``task`` over ``seeds``, in seed order.

    The pool's worker is called with ``(task, seed)`` jobs and returns an episode with ``success``,
    ``seed`` and ``length``; failed ones are dropped and logged. ``bar`` (a tqdm bar) counts the kept
    episodes; ``attempts[task]`` is kept at ``{"tried": rolled out, "failed": dropped}``. Raises
    ``RuntimeError`` when the seeds run out first.
    """
    kept, tried = 0, 0
    attempts = {} if attempts is None else attempts
    results = pool.imap((task, s) for s in seeds)
    for ep in results:
        tried += 1
        attempts[task] = {"tried": tried, "failed": tried - kept - int(ep.success)}
        if not ep.success:
            logger.info("expert failed on %s seed %d (%d steps); dropped", task, ep.seed, ep.length)
            bar.set_postfix(expert_failed=sum(a["failed"] for a in attempts.values()))
            continue
        kept += 1
        bar.update(1)
        yield ep
        if kept == n:
            results.close()
            return
    raise RuntimeError(
        f"the scripted expert succeeded on only {kept} of {tried} seeds of {task!r}; "
        f"lower episodes_per_task (asked {n}) or raise max_attempts_factor"
    )
