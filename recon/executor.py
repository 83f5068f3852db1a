"""Executors: map a picklable function over work units, results streamed back to the one writer (the driver).

Work units carry paths and parameters, not large arrays. ``LocalExecutor`` (a process pool; with
``workers == 1`` in-process) and ``DaskExecutor`` (Dask distributed) have the same interface.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Protocol


class Executor(Protocol):
    """What a stage may use to run work units: ``LocalExecutor`` and ``DaskExecutor`` implement it."""

    workers: int  # units that run at once
    worker_peak_mb: float  # the largest peak memory of a worker since it was last set to 0

    def start(self) -> None:
        """Start the workers ahead of the first unit (where that saves time)."""

    def map_unordered(self, fn: Callable, items: Iterable, chunk: int = 1) -> Iterator[tuple[object, object]]:
        """Yields (item, fn(item)) as units finish, in any order."""

    def close(self, abort: bool = False) -> None:
        """End the workers; ``abort``: at once, without waiting for running units."""


def default_workers(requested: int) -> int:
    return requested if requested and requested > 0 else (os.cpu_count() or 1)


def peak_rss_mb() -> float:
    """Peak resident memory of this process in MiB (since start or the last reset)."""
    try:
        with open("/proc/self/status") as handle:
            for line in handle:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def reset_peak_rss() -> None:
    """Restart the peak-memory count of this process (Linux); a no-op where unsupported."""
    try:
        with open("/proc/self/clear_refs", "w") as handle:
            handle.write("5")
    except OSError:
        pass


# Dask's nannies set MALLOC_TRIM_THRESHOLD_=65536 in their workers, which also freezes glibc's mmap
# threshold at 128 KiB: every large temporary array is then mapped and unmapped, and the plane sweep runs
# twice as slowly. These keep such arrays on the heap (LocalCluster here; docker/dask.yaml for compose).
DASK_WORKER_ENV = {"MALLOC_TRIM_THRESHOLD_": 1 << 28, "MALLOC_MMAP_THRESHOLD_": 1 << 24}

_SINGLE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _init_worker() -> None:
    import signal

    import cv2

    cv2.setNumThreads(1)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group: the driver handles it
    die_with_parent()


def die_with_parent() -> None:
    """Linux: this process is killed when its parent dies (even by SIGKILL), instead of running on
    orphaned (a worker, or a benchmark's child)."""
    import ctypes
    import signal

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux
        pass


def _warm_up() -> None:
    """Import what the first stages' work units need (run in each worker as it starts)."""
    import recon.stages.features  # noqa: F401
    import recon.stages.ingest  # noqa: F401


def _measured(fn: Callable, item):
    """fn(item) and the peak memory of this worker while it ran."""
    reset_peak_rss()
    return fn(item), peak_rss_mb()


def chunk_size(n_items: int, workers: int, most: int = 16) -> int:
    """Items per work unit for many short items: about 8 units per worker, at most ``most`` items each."""
    return max(1, min(most, n_items // (8 * max(workers, 1))))


def _each(job: tuple[Callable, list]) -> list:
    """fn over a chunk of items: one work unit."""
    fn, items = job
    return [fn(item) for item in items]


def _chunked(map_units, fn: Callable, items: list, chunk: int) -> Iterator[tuple[object, object]]:
    """``map_units`` over chunks of ``chunk`` items, yielding (item, result) per item."""
    if chunk <= 1:
        yield from map_units(fn, items)
        return
    jobs = [(fn, items[k : k + chunk]) for k in range(0, len(items), chunk)]
    for (_, group), results in map_units(_each, jobs):
        yield from zip(group, results)


class LocalExecutor:
    """A process pool, started on first use and kept for the whole run (``close`` ends it); results come
    back in completion order, with the peak memory of the workers."""

    def __init__(self, workers: int = 0):
        self.workers = default_workers(workers)
        self.worker_peak_mb = 0.0
        self._pool: ProcessPoolExecutor | None = None
        self._saved_env: dict | None = None

    def _get_pool(self) -> ProcessPoolExecutor:
        if self._pool is None:
            # one thread per worker process: the pool provides the parallelism. Workers start on demand,
            # so the variables stay set (for children only: this process's BLAS is loaded) until close().
            self._saved_env = {k: os.environ.get(k) for k in _SINGLE_THREAD_ENV}
            os.environ.update(_SINGLE_THREAD_ENV)
            self._pool = ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"),
                                             initializer=_init_worker)
        return self._pool

    def start(self) -> None:
        """Start the worker processes now, so that they start up while the driver prepares the run (about
        0.3 s of interpreter start and imports each); in-process (one worker), or once started, nothing."""
        if self.workers > 1 and self._pool is None:
            pool = self._get_pool()
            for _ in range(self.workers):
                pool.submit(_warm_up)

    def close(self, abort: bool = False) -> None:
        """End the pool: after its running units finish, or (``abort``) at once, killing the workers."""
        if self._pool is not None:
            if abort:
                for process in list(getattr(self._pool, "_processes", {}).values()):  # no public API for it
                    process.terminate()
            # waits for the pool's manager thread even after killing the workers: left running, it
            # closes its wakeup pipe while Python 3.11's exit handler writes to it (an "Exception
            # ignored ... Bad file descriptor" traceback after the run's one-line error)
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
            for key, value in (self._saved_env or {}).items():
                if value is None:
                    os.environ.pop(key, None)
                else:
                    os.environ[key] = value

    def map_unordered(self, fn: Callable, items: Iterable, chunk: int = 1) -> Iterator[tuple[object, object]]:
        """Yields (item, fn(item)) as units finish; at most 2 × workers units are in flight, each of
        ``chunk`` items (short items: fewer round trips, so the workers do not wait on the driver)."""
        return _chunked(self._map_units, fn, list(items), chunk)

    def _map_units(self, fn: Callable, items: list) -> Iterator[tuple[object, object]]:
        if self.workers == 1 or len(items) <= 1:
            for item in items:
                result, peak = _measured(fn, item)
                self.worker_peak_mb = max(self.worker_peak_mb, peak)
                yield item, result
            return
        pool = self._get_pool()
        pending = {}
        queue = iter(items)
        for item in queue:
            pending[pool.submit(_measured, fn, item)] = item
            if len(pending) >= 2 * self.workers:
                break
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                item = pending.pop(future)
                result, peak = future.result()
                self.worker_peak_mb = max(self.worker_peak_mb, peak)
                yield item, result
                nxt = next(queue, None)
                if nxt is not None:
                    pending[pool.submit(_measured, fn, nxt)] = nxt


class DaskExecutor:
    """The same interface on Dask distributed: an existing scheduler (``tcp://HOST:PORT``) or, without
    one, a ``LocalCluster`` of ``workers`` single-threaded worker processes. Work units and results
    travel by pickle; the driver stays the one writer. A worker that dies mid-task has its task rerun
    elsewhere by the scheduler, so every unit's result arrives exactly once."""

    def __init__(self, workers: int = 0, scheduler: str = ""):
        from distributed import Client, LocalCluster

        self._cluster = None
        self._saved_env = {k: os.environ.get(k) for k in _SINGLE_THREAD_ENV}
        if scheduler:
            self.client = Client(scheduler)
        else:
            import dask

            os.environ.update(_SINGLE_THREAD_ENV)  # inherited by the worker processes
            with dask.config.set({f"distributed.nanny.pre-spawn-environ.{k}": v for k, v in DASK_WORKER_ENV.items()}
                                 | {"distributed.worker.profile.enabled": False}):
                self._cluster = LocalCluster(n_workers=default_workers(workers), threads_per_worker=1,
                                             processes=True, dashboard_address=None)
            self.client = Client(self._cluster)
        self.client.register_plugin(_single_thread_plugin())
        self.workers = max(1, len(self.client.scheduler_info()["workers"]))
        self.worker_peak_mb = 0.0

    def map_unordered(self, fn: Callable, items: Iterable, chunk: int = 1) -> Iterator[tuple[object, object]]:
        """As ``LocalExecutor.map_unordered``."""
        return _chunked(self._map_units, fn, list(items), chunk)

    def _map_units(self, fn: Callable, items: list) -> Iterator[tuple[object, object]]:
        from distributed import as_completed

        if not items:
            return
        futures = {}
        queue = iter(items)
        pending = as_completed()
        for item in queue:
            future = self.client.submit(_measured, fn, item, pure=False)
            futures[future.key] = item
            pending.add(future)
            if len(futures) >= 2 * self.workers:
                break
        for future in pending:
            item = futures.pop(future.key)
            result, peak = future.result()
            self.worker_peak_mb = max(self.worker_peak_mb, peak)
            yield item, result
            nxt = next(queue, None)
            if nxt is not None:
                new = self.client.submit(_measured, fn, nxt, pure=False)
                futures[new.key] = nxt
                pending.add(new)

    def start(self) -> None:
        """The cluster is up once the client is (``__init__``)."""

    def close(self, abort: bool = False) -> None:
        """End the client (and the LocalCluster it started); running tasks are cancelled either way."""
        if self.client is None:
            return
        self.client.close()
        self.client = None
        if self._cluster is not None:
            self._cluster.close()
        for key, value in self._saved_env.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def _single_thread_plugin():
    """A Dask worker plugin that makes OpenCV single-threaded in every (re)started worker (defined here
    so that importing this module does not import distributed; cloudpickle ships it by value)."""
    from distributed import WorkerPlugin

    class SingleThread(WorkerPlugin):
        name = "recon-single-thread"

        def setup(self, worker) -> None:
            _init_worker()

    return SingleThread()


def make_executor(kind: str, workers: int = 0, scheduler: str = "") -> Executor:
    """``local`` (process pool, the default) or ``dask``."""
    if kind == "local":
        if scheduler:
            from recon import ReconError

            raise ReconError("--scheduler needs --executor dask")
        return LocalExecutor(workers)
    if kind == "dask":
        try:
            return DaskExecutor(workers, scheduler)
        except OSError as exc:
            from recon import ReconError

            raise ReconError(f"cannot reach the Dask scheduler {scheduler!r}: {exc}") from None
    from recon import ReconError

    raise ReconError(f"unknown executor {kind!r}: choose local or dask")
