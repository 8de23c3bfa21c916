"""Who uses the two cores: onnxruntime's pool for the graphs, OpenMP (pykdtree) for the kd-trees, and
numpy's BLAS at one thread.

The host's BLAS calls are skinny products ((N, 3) @ (3,), (N, 3) @ (3, 100)) that gain nothing from a
second thread, but OpenBLAS's threads busy-wait after each call and take a core from the kd-tree
queries and the graphs that follow: ``prepare`` of a 112k-point scan took 120-130 ms with the default
two BLAS threads and 61 ms with one (``snowlo bench``, this 2-core machine). The limit holds only
while snowlo's own code runs (threadpoolctl; the caller's numpy is left as it was).

OpenBLAS's thread count is one global setting, but setting it from a thread other than the main
one is unreliable (after the main thread has set it, a worker's change can be ignored, and the
limit then never came back up). So only the main thread changes it, counted so that nested uses
(``snowlo run``'s loop around ``Odometry``'s steps) restore it once; in other threads the block is a
no-op, and runs under whatever the main thread holds: ``snowlo run`` holds the limit for the whole
loop, so the scan prepared in its worker thread gets it too.
"""

from __future__ import annotations

import threading

from threadpoolctl import ThreadpoolController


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

__all__ = ["SINGLE_THREADED_BLAS", "SingleThreadedBlas"]
