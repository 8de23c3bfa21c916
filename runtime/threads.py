"""Who uses the two cores: onnxruntime's pool for the graphs, OpenMP (pykdtree) for the kd-trees, numba's
threads for the refinement's kernel (as many as the graphs), and numpy's BLAS at one thread while snowlo's own
code runs (threadpoolctl; the caller's numpy is left as it was).

The host's BLAS calls are skinny products that gain nothing from a second thread, while OpenBLAS's threads
busy-wait after each call and take a core from the kd-trees and the graphs. The thread count is one global
setting that only the main thread changes reliably, so only the main thread changes it, counted so that nested
uses restore it once; elsewhere the block is a no-op under whatever the main thread holds.
"""

from __future__ import annotations

import os
import threading
import warnings
from collections.abc import Iterator
from contextlib import contextmanager

import numba
from threadpoolctl import ThreadpoolController

from .errors import UsageError


class SingleThreadedBlas:
    """``with SINGLE_THREADED_BLAS:`` numpy's BLAS runs on one thread while the main thread is inside."""

    def __init__(self):
        self._inside = 0  # nesting depth in the main thread (the only thread that changes it)
        self._limiter = None
        self._controller: ThreadpoolController | None = None

    def __enter__(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        if self._inside == 0:
            if self._controller is None:  # finds the loaded BLAS libraries once (~10 ms)
                self._controller = ThreadpoolController()
            self._limiter = self._controller.limit(limits=1, user_api="blas")
        self._inside += 1

    def __exit__(self, *exc) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        self._inside -= 1
        if self._inside == 0:
            self._limiter.restore_original_limits()
            self._limiter = None


SINGLE_THREADED_BLAS = SingleThreadedBlas()


def thread_count(threads: int | None) -> int:
    """The graphs' intra-op threads: ``threads`` (None: every core), refused below 1 and held to the cores,
    with a warning: more threads than cores only contend (and thousands starve the machine's other processes)."""
    cores = os.cpu_count() or 1
    if threads is None:
        return cores
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise UsageError(f"--threads {threads!r}: the number of threads for the graphs, 1..{cores} (this machine's cores)")
    if threads > cores:
        warnings.warn(f"--threads {threads}: this machine has {cores} cores; using {cores}", stacklevel=2)
        return cores
    return threads


if "NUMBA_THREADING_LAYER_PRIORITY" not in os.environ:  # OpenMP first: an older TBB on the machine only warns that it is too old
    numba.config.THREADING_LAYER_PRIORITY = ["omp", "tbb", "workqueue"]
_PARALLEL_KERNEL = threading.Lock()  # one parallel kernel at a time: numba's workqueue layer (no OpenMP, no TBB) aborts on two


@contextmanager
def kernel_threads(threads: int) -> Iterator[None]:
    """numba's parallel kernels on ``threads`` threads (at most its pool's) inside, the caller's count after
    (numba keeps it per calling thread); other threads wait to launch theirs until this block ends."""
    with _PARALLEL_KERNEL:
        before = numba.get_num_threads()
        numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))
        try:
            yield
        finally:
            numba.set_num_threads(before)


__all__ = ["SINGLE_THREADED_BLAS", "SingleThreadedBlas", "kernel_threads", "thread_count"]
