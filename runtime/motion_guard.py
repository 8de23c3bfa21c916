"""Plausibility check of each frame-to-frame step in streaming odometry (paper silent).

A learned estimator can fail badly on a rare frame, and one such step ruins the rest of the trajectory. A vehicle
cannot jump: a step outside the motion limits, or too far from the previous accepted step, is replaced by the previous
accepted step (constant velocity) and flagged. After ``max_consecutive`` replacements the absolute limits alone
decide, so a real change of motion cannot lock the guard. The change limits apply once a step has agreed with the one
before it (``confirmed_reference``); the scans can overrule the translation change limit (``overrule_fit_ratio``), so
a wrong speed accepted earlier cannot hold out the steps that find the true one. The limits are per frame at 10 Hz,
scaled to the data's frame rate (``MotionLimits.for_frame_rate``); docs/paper-silent.md.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from .solver import rotation_angle

PoseFit = Callable[[np.ndarray], tuple[float, float]]  # pose -> (robust cost, fraction of points matched): refine.fit_at


@dataclass(frozen=True)
class MotionLimits:
    max_translation_m: float = 5.0  # 50 m/s at 10 Hz
    max_rotation_deg: float = 20.0  # 200 deg/s yaw rate
    max_translation_change_m: float = 1.0  # vs the previous step: 100 m/s^2, 10 g, at 10 Hz
    max_rotation_change_deg: float = 3.0  # a car's yaw rate changes by well under 1 deg per frame
    max_consecutive: int = 5  # replacements in a row before the absolute limits alone decide
    # against which accepted steps the change limits apply: "first" (the default): none until the stream's first
    # confirmed step (one that agreed with the step before it), then any; "never": any; "always": only a confirmed
    # step, so also none after a streak of max_consecutive replacements ends (failed the held-out gate, module docstring)
    confirmed_reference: Literal["first", "never", "always"] = "first"
    # a step over the translation change limit alone (not the rotation change, not an absolute limit) is kept where
    # its replacement fits the scans this many times worse (the refinement's robust cost) and matches no more of their
    # points (refine.fit_at; Odometry measures): on development rural roads the refinement found the true speed after
    # a run of wrong steps, 2-5x better and matching more, while every wrong refined step the guard rightly replaced
    # matched fewer points than its replacement, some 2-3x better in cost (the zero-motion basin); no rotation change
    # it replaced was a right step (docs/history.md, 2026-12-21). None: the limits alone decide
    overrule_fit_ratio: float | None = 1.5

    def __post_init__(self):
        if self.confirmed_reference not in ("first", "never", "always"):
            raise ValueError(f"MotionLimits: confirmed_reference must be 'first', 'never' or 'always', got {self.confirmed_reference!r}")
        if self.overrule_fit_ratio is not None and not self.overrule_fit_ratio >= 1.0:
            raise ValueError(f"MotionLimits: overrule_fit_ratio must be at least 1 (or None), got {self.overrule_fit_ratio}")

    @classmethod
    def for_frame_rate(cls, hz: float | None, reference_hz: float = 10.0) -> MotionLimits:
        """The defaults (a car's, set for ``reference_hz``) at ``hz`` frames per second (None: the reference)."""
        return cls().at_frame_rate(hz, reference_hz)

    def at_frame_rate(self, hz: float | None, reference_hz: float = 10.0) -> MotionLimits:
        """These limits (set for ``reference_hz``) at ``hz`` frames per second (None: as they are). A step is
        velocity x dt, so the absolute limits scale with dt; a change between consecutive steps is acceleration
        x dt^2, so the change limits scale with dt^2 (2 Hz: 5x and 25x); rotations stay within 180 deg."""
        if hz is None:
            return self
        if not 0.01 <= hz <= 1000.0:  # NaN fails it too; beyond, the scaled limits are no one's (and overflow)
            raise ValueError(f"frame rate {hz} Hz: a sensor's frame rate is 0.01 to 1000 Hz")
        scale = reference_hz / hz
        return replace(  # the limits scaled, every other field as it is
            self,
            max_translation_m=self.max_translation_m * scale,
            max_rotation_deg=min(self.max_rotation_deg * scale, 180.0),
            max_translation_change_m=self.max_translation_change_m * scale**2,
            max_rotation_change_deg=min(self.max_rotation_change_deg * scale**2, 180.0),
        )


class MotionGuard:
    """``guard.check(step)`` -> (the step to use, why it was replaced or None); ``guard.overruled``: the translation
    change limit that the last checked step broke and was kept by its fit, or None."""

    def __init__(self, limits: MotionLimits = MotionLimits()):
        self.limits = limits
        self.reset()

    def reset(self) -> None:
        self._previous: np.ndarray | None = None
        self._confirmed = False  # whether the previous accepted step agreed with the one before it
        self._any_confirmed = False  # whether any accepted step of this stream did
        self._replaced_in_a_row = 0
        self.overruled: str | None = None

    def violation(self, step: np.ndarray, gap: int = 1) -> str | None:
        """Why ``step`` is implausible against the previous accepted step, confirmed or not, or None
        (Odometry drops such a network step as a refinement start: a start is only one of two). ``gap``: as ``check``."""
        absolute, change = self._reasons(step, gap)
        return absolute or (change if self._replaced_in_a_row < self.limits.max_consecutive else None)

    def _reasons(self, step: np.ndarray, gap: int = 1) -> tuple[str | None, str | None]:
        """(why ``step`` breaks an absolute limit, why it is too far from the previous accepted step); None where it does not."""
        absolute = self._absolute(step)
        return absolute, (self._change(step, gap) if absolute is None and self._previous is not None else None)

    def _absolute(self, step: np.ndarray) -> str | None:
        lim = self.limits
        translation, rotation = np.linalg.norm(step[:3, 3]), np.degrees(rotation_angle(step[:3, :3]))
        if not np.all(np.isfinite(step)):
            return "non-finite pose"
        if translation > lim.max_translation_m:
            return f"translation {translation:.3g} m > {lim.max_translation_m:g} m"
        if rotation > lim.max_rotation_deg:
            return f"rotation {rotation:.3g} deg > {lim.max_rotation_deg:g} deg"
        return None

    def _change(self, step: np.ndarray, gap: int = 1) -> str | None:
        """Why ``step`` is too far from the previous accepted step, or None."""
        translation, rotation = self._changes(step, gap)
        return translation or rotation

    def _changes(self, step: np.ndarray, gap: int = 1) -> tuple[str | None, str | None]:
        """(why ``step``'s translation, why its rotation is too far from the previous accepted step's); None where not.
        A step judged after ``gap - 1`` scans coasted over is the mean of the gap's intervals (steps.per_interval): a
        steady change of c per interval puts it c (gap + 1) / 2 from the previous step, and the limits widen alike."""
        lim, widened = self.limits, (gap + 1) / 2
        max_translation, max_rotation = lim.max_translation_change_m * widened, min(lim.max_rotation_change_deg * widened, 180.0)
        change = np.linalg.inv(self._previous) @ step
        dt, dr = np.linalg.norm(step[:3, 3] - self._previous[:3, 3]), np.degrees(rotation_angle(change[:3, :3]))
        translation = f"translation change {dt:.3g} m > {max_translation:g} m" if dt > max_translation else None
        rotation = f"rotation change {dr:.3g} deg > {max_rotation:g} deg" if dr > max_rotation else None
        return translation, rotation

    def check(self, step: np.ndarray, fit: PoseFit | None = None, gap: int = 1) -> tuple[np.ndarray, str | None]:
        """``fit(pose)``: how a step fits the scans, (robust cost, fraction of points matched) (refine.fit_at; None:
        unknown, the limits alone decide); asked only for a step that breaks the translation change limit alone.
        ``gap``: the intervals since the previous judged step (1 + the scans coasted over between, _changes)."""
        lim = self.limits
        absolute, change = self._reasons(step, gap)
        # the change counts against a previous step that is judged: not after max_consecutive replacements, and
        # one that never agreed with its own predecessor only as confirmed_reference says
        judge_unconfirmed = {"first": self._any_confirmed, "never": True, "always": False}[lim.confirmed_reference]
        judged = self._replaced_in_a_row < lim.max_consecutive and (self._confirmed or judge_unconfirmed)
        reason = absolute or (change if judged else None)
        fallback = np.eye(4) if self._previous is None else self._previous  # constant velocity
        self.overruled = None
        speed_alone = reason is not None and absolute is None and self._changes(step, gap)[1] is None  # the speed changed, not the turn
        if speed_alone and fit is not None and lim.overrule_fit_ratio is not None:
            (cost, matched), (fallback_cost, fallback_matched) = fit(step), fit(fallback)
            if fallback_cost >= lim.overrule_fit_ratio * cost and matched >= fallback_matched:  # the scans say the step
                self.overruled, reason = reason, None
        if reason is None:
            self._confirmed = self._previous is not None and change is None
            self._any_confirmed |= self._confirmed
            self._previous, self._replaced_in_a_row = step, 0
            return step, None
        self._replaced_in_a_row += 1
        return fallback.copy(), reason


__all__ = ["MotionGuard", "MotionLimits", "PoseFit"]
