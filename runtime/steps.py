"""A step after the network: ground alignment (ground.py), then, streaming, the motion guard (motion_guard.py),
and the record of what was done with it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .ground import GroundAlignment, align_to_ground
from .motion_guard import MotionGuard, MotionLimits, PoseFit
from .poses import step_power


@dataclass
class StepRecord:
    """What ``register`` did with the last scan's step (None fields for the first scan)."""

    raw: np.ndarray | None = None  # the network's step (estimate_encoded)
    step: np.ndarray | None = None  # the step used
    planes: tuple = (None, None)  # (source, target) ground planes
    ground_aligned: bool = False
    ground_skipped: str | None = None  # why the ground alignment (on) left this step as it was, or None
    replaced: str | None = None  # why the motion guard replaced the step, or None
    overruled: str | None = None  # the translation change limit the step broke, kept by its fit (MotionLimits.overrule_fit_ratio), or None
    refined: np.ndarray | None = None  # after refine.py (None: refinement off), before the ground alignment
    refine_iterations: int = 0
    start_won: str | None = None  # which refinement start the refined step came from: network | prior (", coarse pass")
    fit: tuple[float, float] | None = None  # the refined step's (robust cost, fraction of voxels matched) on the local map (RefinedStep)
    skipped: str | None = None  # why the scan had no frame (Odometry.coast): its step is the previous step used
    # the steps coasted over between this pair's target and source (their product; None: adjacent scans). raw,
    # refined and planes are the pair's, across them; step is from the last coasted scan's pose
    coasted: np.ndarray | None = None
    # the motion per frame interval that the next pair starts from and the guard holds the next step against: the
    # step itself, or across coasted scans the pair's mean per interval (per_interval). None for the first scan
    motion: np.ndarray | None = None

    def __post_init__(self):
        if self.motion is None:
            self.motion = self.step


class StepPostprocess:
    """The deployment's steps after the network: ground alignment (ground.py), then, streaming, the
    motion guard (motion_guard.py). Either can be None (off); both None leaves the network's step."""

    def __init__(self, ground_alignment: GroundAlignment | None = GroundAlignment(), motion_limits: MotionLimits | None = MotionLimits()):
        self.ground_alignment = ground_alignment
        self.guard = MotionGuard(motion_limits) if motion_limits is not None else None

    def reset(self) -> None:
        if self.guard is not None:
            self.guard.reset()

    def align(self, raw: np.ndarray, source_plane, target_plane) -> tuple[np.ndarray, bool]:
        if self.ground_alignment is None:
            return raw, False
        return align_to_ground(raw, source_plane, target_plane, self.ground_alignment)

    def ground_skipped(self, aligned: bool, source_plane, target_plane) -> str | None:
        """Why the ground alignment, switched on, did not align a step: a scan without a ground plane, or two planes
        that are not the same ground (beyond its gate), or None."""
        if self.ground_alignment is None or aligned:
            return None
        return "no ground plane in a scan" if source_plane is None or target_plane is None else "the two ground planes disagree"

    def plausible(self, raw: np.ndarray, source_plane, target_plane, gap: int = 1) -> bool:
        """Would the guard accept ``raw`` now (after the ground alignment)? Changes no state."""
        return self.guard is None or self.guard.violation(per_interval(self.align(raw, source_plane, target_plane)[0], gap), gap) is None

    def __call__(
        self, raw: np.ndarray, source_plane, target_plane, coasted: np.ndarray | None = None, pair_fit: PoseFit | None = None, gap: int = 1
    ) -> StepRecord:
        """``gap``: the intervals the pair spans, 1 + the scans coasted over since its target (``coasted``, their steps'
        product; StepRecord.coasted): the guard judges (MotionGuard.check), and the record keeps, the pair's step per
        interval (its ``gap``-th root: the mean motion of the gap) as ``motion``, and as ``step`` what it leaves from the
        last coasted scan's pose. ``pair_fit(pose)``: how a pose of the pair
        fits its scans (refine.fit_at; None: unknown): the guard may keep a step that fits far better than its
        replacement (MotionLimits.overrule_fit_ratio)."""
        step, aligned = self.align(raw, source_plane, target_plane)
        step = per_interval(step, gap)  # the guard judges the motion per interval
        replaced = overruled = None
        if self.guard is not None:  # an implausible step becomes the previous one, unless the scans say otherwise
            fit = None if pair_fit is None else lambda one_step: pair_fit(np.linalg.matrix_power(one_step, gap))  # noqa: E731
            step, replaced = self.guard.check(step, fit, gap)
            overruled = self.guard.overruled
        skipped = self.ground_skipped(aligned, source_plane, target_plane)
        from_coasted = step if coasted is None else np.linalg.inv(coasted) @ np.linalg.matrix_power(step, gap)
        return StepRecord(raw, from_coasted, (source_plane, target_plane), aligned, skipped, replaced, overruled, coasted=coasted, motion=step)


def per_interval(pair_step: np.ndarray, gap: int) -> np.ndarray:
    """The step per interval of a pair that spans ``gap`` intervals, at constant velocity across them."""
    return step_power(pair_step, 1.0 / gap)


__all__ = ["StepPostprocess", "StepRecord", "per_interval"]
