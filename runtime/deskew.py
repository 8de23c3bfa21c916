"""Per-point time and motion compensation (deskewing) of a spinning LiDAR's scan (paper silent: KITTI is compensated).

A scan is taken over a turn of the sensor (0.1 s at 10 Hz); while the vehicle moves, each point is measured in the
sensor frame of its own instant. Each point is moved to the scan's reference instant before anything else sees it:
time field -> seconds (unit from its span against the frame interval) -> relative to the reference instant
(``stamp``: start, end or middle of the sweep) -> p_ref = S^(t / dt) p, with S the recent steps' mean motion.
Points whose time is not finite or an outlier are dropped with a warning; a scan with no usable time is used as is.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ._kernels import deskew_kernel
from .errors import UsageError
from .io import Scan

UNITS = (("s", 1.0), ("ms", 1e-3), ("us", 1e-6), ("ns", 1e-9))
STAMPS = ("auto", "start", "end", "middle")
MIN_SWEEP_S = 1e-4  # a span of times shorter than this is no sweep (one packet, or a constant field)
EPOCH_S = 1e6  # times in seconds beyond this are clock times (since 1970), not offsets within a scan
CORE_PERCENTILES = (2.0, 98.0)  # the bulk of a sweep's times, without the few outliers a driver writes
OUTLIER_MARGIN = 0.1  # of a frame interval: a time this far outside the bulk is an outlier, not the sweep's edge
FAR_INTERVALS = 1.5  # a sweep farther than this many frame intervals from its stamp is not timed from the stamp
WRAP_TRIES = 6  # gaps tried as the place a 32-bit counter wrapped
RESCALED_MIN = 0.15  # of a frame interval: the shortest sweep a float field is rescaled to (ms, us, ns)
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
    (None, None) where the scan has no time field or no usable time (said in a warning).

    Non-finite times and outliers (beyond the sweep the bulk of the times spans) are dropped. The reference instant
    lies within 1.5 frame intervals of the stamp: times whose zero is farther from it (time since power-on, a wrapped
    or overflowed clock) are taken as a sweep starting at the stamp, with a warning."""
    if scan.time is None:
        return None, None
    if stamp not in STAMPS:
        raise UsageError(f"--stamp {stamp!r}: choose one of {', '.join(STAMPS)}")
    what = f"{scan.name}: its point times ({scan.time_field})"
    raw = np.asarray(scan.time, dtype=np.float64)
    finite = np.isfinite(raw)
    if finite.sum() < 2 or float(np.ptp(raw[finite])) == 0.0:
        warnings.warn(f"{what} are all bad or all equal; used without deskewing", stacklevel=2)
        return None, None
    unit, scale, raw = _unit_of(raw, finite, interval_s)
    if unit is None:
        warnings.warn(f"{what} span {_core_span(raw[finite]):g}: no sweep of a {interval_s:g} s frame in any unit; used without deskewing", stacklevel=2)
        return None, None
    seconds = raw * scale
    low_core, high_core = np.percentile(seconds[finite], CORE_PERCENTILES)
    margin = OUTLIER_MARGIN * interval_s  # a sweep's own first and last points lie within this of its bulk
    bad = ~finite | (seconds < low_core - margin) | (seconds > high_core + margin)
    seconds[bad] = np.nan
    low, high = float(np.nanmin(seconds)), float(np.nanmax(seconds))
    clock = "absolute" if low > EPOCH_S else "offsets"
    zero = stamp_s if clock == "absolute" else 0.0  # offsets count from the stamp, as drivers write them
    if zero is None or not (low - zero >= -FAR_INTERVALS * interval_s and high - zero <= FAR_INTERVALS * interval_s):
        if zero is not None:  # never a pose far from its scan's stamp
            warnings.warn(f"{what} put the sweep {low - zero:+.3g} s from the scan's stamp (a clock since power-on, or one that wrapped?); "
                          "taken as a sweep that starts at the stamp", stacklevel=2)  # fmt: skip
        zero = low
    seconds -= zero
    reference, shift = _reference(stamp, low - zero, high - zero)
    seconds -= shift
    if bad.any():  # never all: the bulk of the finite times is the sweep
        warnings.warn(f"{scan.name}: {int(bad.sum())} points with a time that is not finite or outside the sweep; dropped", stacklevel=2)
    return seconds, PointTimes(scan.time_field or "time", unit, clock, reference, high - low, float(shift))


def _core_span(values: np.ndarray) -> float:
    """The span of the bulk of the times (without the odd outlier's), or the whole span where that is nothing."""
    low, high = np.percentile(values, CORE_PERCENTILES)
    return float(high - low) or float(np.ptp(values))


def _unit_of(raw: np.ndarray, finite: np.ndarray, interval_s: float) -> tuple[str | None, float, np.ndarray]:
    """(unit, seconds per unit, the times) in which the bulk of the times is a sweep; an integer clock that wrapped
    within the sweep (a uint32 ns counter, an int32 that overflowed) is unwrapped first where only that makes one."""
    values = raw[finite]
    integral = bool(np.all(values == np.round(values)))
    unit, scale = _unit(values, _core_span(values), interval_s, integral)
    if unit is None and integral and values.min() >= -(2.0**31) and values.max() < 2.0**32:
        ordered = np.sort(values)
        for gap in np.argsort(np.diff(ordered))[::-1][:WRAP_TRIES]:  # the wrap is one of the widest gaps (outliers make others)
            unwrapped = np.where(raw <= ordered[gap], raw + 2.0**32, raw)
            unit, scale = _unit(unwrapped[finite], _core_span(unwrapped[finite]), interval_s, integral)
            if unit is not None:
                return unit, scale, unwrapped
    return unit, scale, raw


def _unit(values: np.ndarray, span: float, interval_s: float, integral: bool) -> tuple[str | None, float]:
    """The unit in which ``span`` is a sweep: the largest of s, ms, us, ns making it at most 1.5 frame intervals and
    at least MIN_SWEEP_S. A field with fractions (floats) is read in ms, us or ns only where that gives at least
    RESCALED_MIN of a frame interval: a float-seconds field too long for a sweep is no millisecond one. Values in 0..1
    spanning most of that range, too long in seconds, are a fraction of the sweep."""
    if values.min() >= 0.0 and values.max() <= 1.0 and span >= 0.75 and span > 1.5 * interval_s:
        return "fraction of the sweep", interval_s
    for name, scale in UNITS:
        shortest = MIN_SWEEP_S if integral or name == "s" else RESCALED_MIN * interval_s
        if shortest <= span * scale <= 1.5 * interval_s:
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
