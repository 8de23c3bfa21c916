"""This process: graceful stop requests (SIGINT / SIGTERM) and its memory (resident now, peak so far)."""

from __future__ import annotations

import os
import resource
import signal
import sys
import threading
from contextlib import contextmanager
from pathlib import Path


class _StopRequest:
    requested = False


@contextmanager
def stop_requests():
    """While inside: the first SIGINT / SIGTERM only sets ``.requested`` (the caller finishes the frame in
    hand and stops); a second one raises KeyboardInterrupt. Outside the main thread: never requested;
    signals the process ignores (nohup) stay ignored."""
    stop = _StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def handler(signum, _frame):
        if stop.requested:
            raise KeyboardInterrupt
        stop.requested = True

    # a signal the process was started ignoring (nohup, a background job) stays ignored
    watched = [sig for sig in (signal.SIGINT, signal.SIGTERM) if signal.getsignal(sig) is not signal.SIG_IGN]
    previous = {sig: signal.signal(sig, handler) for sig in watched}
    try:
        yield stop
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def resident_mb() -> float | None:
    """The process's resident memory now (MB), from /proc (Linux); None where there is none."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return None


def peak_rss_mb() -> float:
    """The process's peak resident memory so far (MB)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 1024  # bytes on macOS, kB on Linux


def active_allocator() -> str:
    """Which malloc this process runs on: the snowlo command's launcher preloads jemalloc where it is installed."""
    try:
        maps = Path("/proc/self/maps").read_text()
    except OSError:
        return "unknown"
    return "jemalloc (decay off)" if "libjemalloc" in maps else "system (glibc)"


__all__ = ["active_allocator", "peak_rss_mb", "resident_mb", "stop_requests"]
