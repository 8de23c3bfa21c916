"""The runtime's BLAS limit (runtime/threads.py), on the real OpenBLAS that numpy loads."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from threadpoolctl import threadpool_info

from snowlo.runtime.threads import SINGLE_THREADED_BLAS


def blas_threads() -> list[int]:
    return [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]


def test_single_threaded_blas_is_scoped_and_counted_across_threads():
    np.ones((4, 4)) @ np.ones((4, 4))  # BLAS loaded
    before = blas_threads()  # the process's setting, which must come back
    if not before or max(before) < 2:
        pytest.skip("numpy's BLAS runs on one thread here already")
    entered, release = threading.Event(), threading.Event()

    def worker():  # snowlo run's preparing thread: enters first, leaves while the caller is inside
        with SINGLE_THREADED_BLAS:
            entered.set()
            release.wait(10)

    thread = threading.Thread(target=worker)
    thread.start()
    entered.wait(10)
    assert set(blas_threads()) == {1}
    with SINGLE_THREADED_BLAS:
        release.set()
        thread.join(10)
        assert set(blas_threads()) == {1}  # the worker's exit did not lift the limit under us
    assert blas_threads() == before


def test_odometry_leaves_the_callers_blas_threads_as_they_were(exported_small):
    from snowlo.runtime.odometry import Odometry

    from .conftest import pair_frames, se3

    _, model_dir = exported_small
    odo = Odometry(model_dir)
    source, target = pair_frames(odo.config, se3(0.0, 0.0, 0.02, (0.3, 0.0, 0.0)))
    before = blas_threads()
    odo.estimate_encoded(odo.encode(source), odo.encode(target))
    assert blas_threads() == before
