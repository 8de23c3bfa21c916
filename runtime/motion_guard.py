"""Plausibility check of each frame-to-frame step in streaming odometry (paper silent).

A learned estimator can fail badly on a rare frame (a snow burst, a scene unlike its training data),
and one such step ruins the rest of the trajectory. A vehicle cannot jump: a step outside the motion
limits, or too far from the previous accepted step (an acceleration no car makes), is replaced by the
previous accepted step (constant velocity) and the frame is flagged. After ``max_consecutive``
replacements in a row the estimate is trusted again if it is within the absolute limits, so that a
real change of motion (a dropped scan, a hard stop) cannot lock the guard onto an old step.

Until a stream has a *confirmed* step, one that agreed with the step before it, the change limits do
not apply (``MotionLimits.confirmed_reference = "first"``, the default): the first step has no prior
and nothing to judge it by, and on a development rural road at 25 m/s its refinement ended near zero
motion; judged against it, the true steps found next were replaced as "translation changes" and the
wrong speed held for the whole drive. The absolute limits hold throughout. Relaxing the change limits
after *every* unconfirmed step (``"always"``, the end of each replacement streak included) fixed that
drive too but let a wrong step through on the held-out report's rural road; ``"never"`` is the guard
before 2026-12-18 (docs/accuracy.md, "Development rural drives").

The limits are per frame; the defaults assume a road vehicle at 10 Hz (docs/paper-silent.md), and
``MotionLimits.for_frame_rate`` scales them to the data's frame rate.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from .solver import rotation_angle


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

    def __post_init__(self):
        if self.confirmed_reference not in ("first", "never", "always"):
            raise ValueError(f"MotionLimits: confirmed_reference must be 'first', 'never' or 'always', got {self.confirmed_reference!r}")

    @classmethod
    def for_frame_rate(cls, hz: float | None, reference_hz: float = 10.0) -> MotionLimits:
        """The defaults (set for ``reference_hz``) at ``hz`` frames per second (None: the reference).
        A step is velocity x dt, so the absolute limits scale with dt; a change between consecutive
        steps is acceleration x dt^2, so the change limits scale with dt^2 (2 Hz: 5x and 25x)."""
        if hz is None:
            return cls()
        if not hz > 0:
            raise ValueError(f"frame rate {hz} Hz: must be positive")
        scale, base = reference_hz / hz, cls()
        return replace(  # the limits scaled, every other field as the defaults have it
            base,
            max_translation_m=base.max_translation_m * scale,
            max_rotation_deg=min(base.max_rotation_deg * scale, 180.0),
            max_translation_change_m=base.max_translation_change_m * scale**2,
            max_rotation_change_deg=min(base.max_rotation_change_deg * scale**2, 180.0),
        )


class MotionGuard:
    """``guard.check(step)`` -> (the step to use, why it was replaced or None)."""

    def __init__(self, limits: MotionLimits = MotionLimits()):
        self.limits = limits
        self.reset()

    def reset(self) -> None:
        self._previous: np.ndarray | None = None
        self._confirmed = False  # whether the previous accepted step agreed with the one before it
        self._any_confirmed = False  # whether any accepted step of this stream did
        self._replaced_in_a_row = 0

    def violation(self, step: np.ndarray) -> str | None:
        """Why ``step`` is implausible against the previous accepted step, confirmed or not, or None
        (Odometry drops such a network step as a refinement start: a start is only one of two)."""
        absolute, change = self._reasons(step)
        return absolute or (change if self._replaced_in_a_row < self.limits.max_consecutive else None)

    def _reasons(self, step: np.ndarray) -> tuple[str | None, str | None]:
        """(why ``step`` breaks an absolute limit, why it is too far from the previous accepted step); None where it does not."""
        absolute = self._absolute(step)
        return absolute, (self._change(step) if absolute is None and self._previous is not None else None)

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

    def _change(self, step: np.ndarray) -> str | None:
        """Why ``step`` is too far from the previous accepted step, or None."""
        lim = self.limits
        change = np.linalg.inv(self._previous) @ step
        dt, dr = np.linalg.norm(step[:3, 3] - self._previous[:3, 3]), np.degrees(rotation_angle(change[:3, :3]))
        if dt > lim.max_translation_change_m:
            return f"translation change {dt:.3g} m > {lim.max_translation_change_m:g} m"
        if dr > lim.max_rotation_change_deg:
            return f"rotation change {dr:.3g} deg > {lim.max_rotation_change_deg:g} deg"
        return None

    def check(self, step: np.ndarray) -> tuple[np.ndarray, str | None]:
        lim = self.limits
        absolute, change = self._reasons(step)
        # the change counts against a previous step that is judged: not after max_consecutive replacements, and
        # one that never agreed with its own predecessor only as confirmed_reference says
        judge_unconfirmed = {"first": self._any_confirmed, "never": True, "always": False}[lim.confirmed_reference]
        judged = self._replaced_in_a_row < lim.max_consecutive and (self._confirmed or judge_unconfirmed)
        reason = absolute or (change if judged else None)
        if reason is None:
            self._confirmed = self._previous is not None and change is None
            self._any_confirmed |= self._confirmed
            self._previous, self._replaced_in_a_row = step, 0
            return step, None
        self._replaced_in_a_row += 1
        fallback = np.eye(4) if self._previous is None else self._previous  # constant velocity
        return fallback.copy(), reason


__all__ = ["MotionGuard", "MotionLimits"]
