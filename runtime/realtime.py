"""``snowlo run --realtime``: a recording replayed at its own rate, so that the odometry never falls behind it.

A live sensor does not wait for the odometry. Each scan is delivered at its stamp on the wall clock (after the first,
divided by ``speed``); whenever the loop is free it takes the newest scan delivered, and the scans that passed
meanwhile are skipped. The odometry coasts over a skipped scan (its step then spans the gap, as over scans missing
by the timestamps), and the skipped scan's pose is interpolated between the two processed poses around it
(poses.poses_at) once the later one is known.
"""

from __future__ import annotations

import time

import numpy as np

from .errors import UsageError


class ReplayClock:
    """When each scan of a recording is delivered, replayed at ``speed`` times its own rate from ``start()``."""

    def __init__(self, stamps: np.ndarray, speed: float = 1.0):
        if not 0.01 <= speed <= 100.0:  # NaN fails it too
            raise UsageError(f"--realtime-speed {speed:g}: the replay's rate against the recording's own, 0.01 to 100")
        stamps = np.asarray(stamps, dtype=np.float64)
        if len(stamps) and np.any(np.diff(stamps) < 0):
            raise UsageError("--realtime: the scans' stamps go backwards; a replay needs stamps in order")
        self.after_start_s = (stamps - stamps[0]) / speed if len(stamps) else stamps
        self._t0: float | None = None

    def start(self) -> None:
        """The first scan is delivered now."""
        self._t0 = time.perf_counter()

    def delivered_at(self, position: int) -> float:
        """The ``time.perf_counter()`` instant scan ``position`` is delivered."""
        if self._t0 is None:
            self.start()
        return self._t0 + float(self.after_start_s[position])

    def newest(self) -> int:
        """The newest scan delivered by now (-1: none yet)."""
        elapsed = time.perf_counter() - self.delivered_at(0)
        return int(np.searchsorted(self.after_start_s, elapsed, side="right")) - 1

    def next_position(self, after: int) -> int:
        """The scan to process after scan ``after``: the newest delivered, waiting for the next one where none is."""
        wait = self.delivered_at(after + 1) - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        return max(after + 1, self.newest())


def latency_summary(latency_ms: list[float], processed: int, delivered: int) -> dict:
    """What a real-time run reports: frames processed against frames delivered, and each frame's latency (its scan's
    delivery to its pose) at p50, p95 and the largest."""
    values = np.asarray(latency_ms, dtype=np.float64)
    percentiles = {"p50": float(np.percentile(values, 50)), "p95": float(np.percentile(values, 95)), "max": float(values.max())} if len(values) else {}
    return {"realtime_factor": processed / delivered if delivered else float("nan"), "processed": processed, "delivered": delivered,
            "latency_ms": percentiles}  # fmt: skip


__all__ = ["ReplayClock", "latency_summary"]
