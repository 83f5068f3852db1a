"""Executors: map a picklable function over work units, results streamed back to the one writer (the driver).

Work units carry paths and parameters, not large arrays. ``workers == 1`` runs in-process.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait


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


_SINGLE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _init_worker() -> None:
    import cv2

    cv2.setNumThreads(1)


def _measured(fn: Callable, item):
    return fn(item), peak_rss_mb()


class LocalExecutor:
    """A process pool; results come back in completion order with the peak memory of the workers."""

    def __init__(self, workers: int = 0):
        self.workers = default_workers(workers)
        self.worker_peak_mb = 0.0

    def map_unordered(self, fn: Callable, items: Iterable) -> Iterator[tuple[object, object]]:
        """Yields (item, fn(item)) as units finish; at most 2 × workers units are in flight."""
        items = list(items)
        if self.workers == 1 or len(items) <= 1:
            for item in items:
                result, peak = _measured(fn, item)
                self.worker_peak_mb = max(self.worker_peak_mb, peak)
                yield item, result
            return
        context = mp.get_context("spawn")
        # one thread per worker process: the pool provides the parallelism. Workers start on demand,
        # so the variables stay set (for children only: this process's BLAS is already loaded) until the end.
        saved = {k: os.environ.get(k) for k in _SINGLE_THREAD_ENV}
        os.environ.update(_SINGLE_THREAD_ENV)
        try:
            with ProcessPoolExecutor(self.workers, mp_context=context, initializer=_init_worker) as pool:
                yield from self._stream(pool, fn, items)
        finally:
            for key, value in saved.items():
                if value is None:
                    os.environ.pop(key, None)
                else:
                    os.environ[key] = value

    def _stream(self, pool, fn, items):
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
