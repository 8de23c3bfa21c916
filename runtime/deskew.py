"""Per-point time and motion compensation (deskewing) of a spinning LiDAR's scan (paper silent: KITTI is compensated).

A scan is taken over a turn of the sensor (0.1 s at 10 Hz); while the vehicle moves, each point is measured in the
sensor frame of its own instant. Each point is moved to the scan's reference instant before anything else sees it:
time field -> seconds (unit from its span against the frame interval) -> relative to the reference instant
(``stamp``: start, end or middle of the sweep) -> p_ref = S^(t / dt) p, with S the recent steps' mean motion.
Points whose time is not finite or lies beyond the frame interval are dropped with a warning; a scan with no
usable time is used as is.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ._kernels import deskew_kernel
from .io import Scan

UNITS = (("s", 1.0), ("ms", 1e-3), ("us", 1e-6), ("ns", 1e-9))
STAMPS = ("auto", "start", "end", "middle")
MIN_SWEEP_S = 1e-4  # a span of times shorter than this is no sweep (one packet, or a constant field)
EPOCH_S = 1e6  # times in seconds beyond this are clock times (since 1970), not offsets within a scan
BINS = 256  # the sweep's times are binned: one transform per bin


@dataclass(frozen=True)
class PointTimes:
    """What a scan's time field was read as (metadata.json's ``point_times``)."""

    field: str
    unit: str  # s | ms | us | ns | fraction of the sweep
    clock: str  # "offsets" (relative to the stamp) or "absolute" (a clock time)
    reference: str  # the instant the points are moved to: "the stamp (time 0)" | "start" | "end" | "middle"
    sweep_s: float  # the span of the times, in seconds
    offset_s: float = 0.0  # the reference instant's time after the scan's stamp (its pose's TUM stamp is stamp + offset)

    def to_dict(self) -> dict:
        return {"field": self.field, "unit": self.unit, "clock": self.clock, "reference": self.reference, "sweep_s": self.sweep_s}


def point_times(scan: Scan, interval_s: float, stamp: str = "auto", stamp_s: float | None = None) -> tuple[np.ndarray | None, PointTimes | None]:
    """(seconds of each point relative to the reference instant, NaN where unusable; how they were read), or
    (None, None) where the scan has no time field or no usable time (said in a warning)."""
    if scan.time is None:
        return None, None
    if stamp not in STAMPS:
        raise ValueError(f"--stamp {stamp!r}: choose one of {', '.join(STAMPS)}")
    raw = scan.time
    finite = np.isfinite(raw)
    if finite.sum() < 2 or float(np.ptp(raw[finite])) == 0.0:
        warnings.warn(f"{scan.name}: its point times ({scan.time_field}) are all bad or all equal; used without deskewing", stacklevel=2)
        return None, None
    low_raw, high_raw = np.percentile(raw[finite], [0.5, 99.5])  # the sweep's span without the odd outlier's
    span = float(high_raw - low_raw) or float(np.ptp(raw[finite]))
    unit, scale = _unit(raw[finite][(raw[finite] >= low_raw) & (raw[finite] <= high_raw)], span, interval_s)
    if unit is None:
        what = f"its point times ({scan.time_field}) span {span:g}, no sweep of a {interval_s:g} s frame in any unit"
        warnings.warn(f"{scan.name}: {what}; used without deskewing", stacklevel=2)
        return None, None
    seconds = raw * scale
    clock = "absolute" if np.nanmin(seconds) > EPOCH_S else "offsets"
    zero_after_stamp = 0.0  # where time 0 lies after the stamp: offsets are from the stamp, as drivers write them
    if clock == "absolute":  # a clock time: relative to the message's stamp where it lies within the sweep, else the start
        near = stamp_s is not None and abs(stamp_s - np.nanmin(seconds)) < 1.5 * interval_s
        zero = stamp_s if near else np.nanmin(seconds)
        seconds = seconds - zero
        zero_after_stamp = zero - stamp_s if near else 0.0
    low, high = np.nanmin(seconds), np.nanmax(seconds)
    reference, shift = _reference(stamp, low, high)
    seconds = seconds - shift
    bad = ~np.isfinite(seconds) | (np.abs(seconds) > 1.5 * interval_s)
    if bad.all():
        warnings.warn(f"{scan.name}: no point time within the frame interval ({interval_s:g} s); used without deskewing", stacklevel=2)
        return None, None
    if bad.any():
        warnings.warn(f"{scan.name}: {int(bad.sum())} points with a time that is not finite or beyond the frame interval; dropped", stacklevel=2)
        seconds[bad] = np.nan
    return seconds, PointTimes(scan.time_field or "time", unit, clock, reference, float(high - low), float(zero_after_stamp + shift))


def _unit(values: np.ndarray, span: float, interval_s: float) -> tuple[str | None, float]:
    """The unit in which ``span`` is a sweep: the largest of s, ms, us, ns making it at most 1.5 frame intervals and
    at least MIN_SWEEP_S; values in 0..1 spanning more than half that range and too long in seconds are a fraction."""
    if values.min() >= 0.0 and values.max() <= 1.0 and span >= 0.5 and span > 1.5 * interval_s:
        return "fraction of the sweep", interval_s
    for name, scale in UNITS:
        if MIN_SWEEP_S <= span * scale <= 1.5 * interval_s:
            return name, scale
    return None, 1.0


def _reference(stamp: str, low: float, high: float) -> tuple[str, float]:
    """(what the reference instant is, its time in the relative times): ``auto`` keeps time 0 (the stamp's instant)
    where it lies within the sweep (or within 5 % of it: a stamp at the last point's end), else the sweep's start."""
    if stamp == "auto":
        slack = 0.05 * (high - low)
        return ("the stamp (time 0)", 0.0) if low - slack <= 0.0 <= high + slack else ("start", low)
    return stamp, {"start": low, "end": high, "middle": (low + high) / 2}[stamp]


def sweep_motion(steps: list[np.ndarray]) -> np.ndarray:
    """The motion to deskew by: the mean of the last steps' rotation vectors and translations. Deskewing by the
    latest step alone feeds each estimate's error into the next scan's points and the next estimate (at highway
    speed the errors grew step by step); the mean damps that loop and lags an acceleration by a step or two."""
    rotvecs = np.mean([Rotation.from_matrix(s[:3, :3]).as_rotvec() for s in steps], axis=0)
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(rotvecs).as_matrix()
    out[:3, 3] = np.mean([s[:3, 3] for s in steps], axis=0)
    return out


def deskew(xyz: np.ndarray, seconds: np.ndarray, step: np.ndarray, interval_s: float) -> np.ndarray:
    """Each point moved from the sensor frame of its own time to the reference instant's: p_ref = S^(t / dt) p with S
    the motion over ``interval_s`` (the previous step, source into target). Points with a NaN time are left out."""
    keep = np.isfinite(seconds)
    xyz, seconds = xyz[keep], seconds[keep]
    if not len(xyz):
        return xyz
    rotvec, translation = Rotation.from_matrix(step[:3, :3]).as_rotvec(), step[:3, 3]
    low, high = float(seconds.min()), float(seconds.max())
    edges = np.linspace(low, high, BINS + 1)
    which = np.clip(np.searchsorted(edges, seconds, side="right") - 1, 0, BINS - 1)
    fraction = ((edges[:-1] + edges[1:]) / 2) / interval_s  # each bin at its middle: within half a bin's time
    rotations = Rotation.from_rotvec(fraction[:, None] * rotvec).as_matrix().astype(np.float32)
    shifts = (fraction[:, None] * translation).astype(np.float32)
    return deskew_kernel(np.ascontiguousarray(xyz, dtype=np.float32), which.astype(np.int64), rotations, shifts)


def deskewed(scan: Scan, seconds: np.ndarray, step: np.ndarray, interval_s: float) -> Scan:
    """The scan moved to its reference instant (``deskew``; ``seconds`` from ``point_times``), points without a time left out."""
    keep = np.isfinite(seconds)
    intensity = scan.intensity[keep] if scan.intensity is not None else None
    return Scan(deskew(scan.xyz, seconds, step, interval_s), intensity, name=scan.name, time=seconds[keep], time_field=scan.time_field)


__all__ = ["STAMPS", "PointTimes", "deskew", "deskewed", "point_times", "sweep_motion"]
