"""A step after the network: ground alignment (ground.py), then, streaming, the motion guard (motion_guard.py),
and the record of what was done with it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .ground import GroundAlignment, align_to_ground
from .motion_guard import MotionGuard, MotionLimits, PoseFit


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
    skipped: str | None = None  # why the scan had no frame (Odometry.coast): its step is the previous step used
    # the steps coasted over between this pair's target and source (their product; None: adjacent scans). raw,
    # refined and planes are the pair's, across them; step is from the last coasted scan's pose
    coasted: np.ndarray | None = None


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

    def plausible(self, raw: np.ndarray, source_plane, target_plane, coasted: np.ndarray | None = None) -> bool:
        """Would the guard accept ``raw`` now (after the ground alignment)? Changes no state."""
        return self.guard is None or self.guard.violation(self._one_step(self.align(raw, source_plane, target_plane)[0], coasted)) is None

    def __call__(self, raw: np.ndarray, source_plane, target_plane, coasted: np.ndarray | None = None, pair_fit: PoseFit | None = None) -> StepRecord:
        """``coasted``: the steps of scans coasted over since the target (StepRecord.coasted): the guard
        judges, and the record keeps, the one step from the last of them. ``pair_fit(pose)``: how a pose of the pair
        fits its scans (refine.fit_at; None: unknown): the guard may keep a step that fits far better than its
        replacement (MotionLimits.overrule_fit_ratio)."""
        step, aligned = self.align(raw, source_plane, target_plane)
        step = self._one_step(step, coasted)
        replaced = overruled = None
        if self.guard is not None:  # an implausible step becomes the previous one, unless the scans say otherwise
            fit = None if pair_fit is None else lambda one_step: pair_fit(self._pair_step(one_step, coasted))  # noqa: E731
            step, replaced = self.guard.check(step, fit)
            overruled = self.guard.overruled
        skipped = self.ground_skipped(aligned, source_plane, target_plane)
        return StepRecord(raw, step, (source_plane, target_plane), aligned, skipped, replaced, overruled, coasted=coasted)

    @staticmethod
    def _one_step(pair_step: np.ndarray, coasted: np.ndarray | None) -> np.ndarray:
        return pair_step if coasted is None else np.linalg.inv(coasted) @ pair_step

    @staticmethod
    def _pair_step(one_step: np.ndarray, coasted: np.ndarray | None) -> np.ndarray:
        return one_step if coasted is None else coasted @ one_step


__all__ = ["StepPostprocess", "StepRecord"]
