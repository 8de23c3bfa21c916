"""The runtime's BLAS limit (runtime/threads.py), on the real OpenBLAS that numpy loads."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from threadpoolctl import threadpool_info

from snowlo.runtime.threads import SINGLE_THREADED_BLAS


def blas_threads() -> list[int]:
    return [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]


def test_single_threaded_blas_is_scoped_counted_and_set_by_the_main_thread_only():
    np.ones((4, 4)) @ np.ones((4, 4))  # BLAS loaded
    before = blas_threads()  # the process's setting, which must come back
    if not before or max(before) < 2:
        pytest.skip("numpy's BLAS runs on one thread here already")
    seen = {}

    def worker(key):  # snowlo run's preparing thread: its own block changes nothing
        with SINGLE_THREADED_BLAS:
            seen[key] = blas_threads()

    def in_worker(key):
        thread = threading.Thread(target=worker, args=(key,))
        thread.start()
        thread.join(10)

    in_worker("alone")
    assert seen["alone"] == before and blas_threads() == before
    with SINGLE_THREADED_BLAS:
        with SINGLE_THREADED_BLAS:  # nested, as run_sequence's loop around Odometry's steps
            assert set(blas_threads()) == {1}
        assert set(blas_threads()) == {1}  # the inner exit did not lift it
        in_worker("under the main thread")
        assert set(seen["under the main thread"]) == {1}  # the setting is the process's
    assert blas_threads() == before


def test_an_overlapped_run_gives_the_blas_threads_back(exported_small, tmp_path):
    # the regression: with the worker thread changing OpenBLAS too, its thread count stayed at 1
    from snowlo.runtime.pipeline import RunOptions, run_sequence
    from snowlo.sim.simulator import SimConfig, write_sequence

    np.ones((4, 4)) @ np.ones((4, 4))
    before = blas_threads()
    sequence = write_sequence(tmp_path / "seq", SimConfig(frames=6, snow="heavy", seed=21))
    run_sequence(exported_small[1], sequence, tmp_path / "runs", options=RunOptions(overlap=True))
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


def test_the_parallel_refinement_kernel_runs_on_openmp_without_a_warning_beside_open3d():
    # Open3D loads a TBB older than numba accepts; tried first, numba warned on every run that printed a table
    import subprocess
    import sys

    pytest.importorskip("open3d")
    probe = (
        "import warnings; warnings.simplefilter('always'); import open3d, numba, numpy as np\n"
        "from snowlo.runtime.refine import refinement_cloud, refine_clouds\n"
        "from snowlo.runtime.threads import kernel_threads\n"
        "cloud = refinement_cloud(np.random.default_rng(0).normal(size=(400, 3)) * 3, None)\n"
        "with kernel_threads(2):\n    refine_clouds(cloud, cloud, np.eye(4))\n"
        "print(numba.threading_layer())\n"
    )
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True)
    assert done.returncode == 0 and done.stdout.strip() == "omp" and "TBB" not in done.stderr, done.stderr
