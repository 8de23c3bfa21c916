"""How the network is deployed: the switches of ``snowlo run`` as one typed object, and the Odometry they make.

The run loop (pipeline.py), the accuracy report and the development tools all build their Odometry here, so a
switch means the same everywhere.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

from .errors import UsageError
from .ground import GroundAlignment
from .motion_guard import MotionLimits
from .odometry import DEFAULT_INTERVAL_S, Odometry
from .platforms import platform
from .refine import Refinement

# the network within a 10 Hz sensor's frame budget (snowlo bench stages): to level 1, at most 4096 points at level 0.
# At 2-3.3 Hz the larger steps need level 0 (docs/accuracy.md, "The frame budget"), and the interval has the time
FAST_NETWORK = (1, 4096)


@dataclass(frozen=True)
class DeploymentOptions:
    refinement: Refinement | None = Refinement()  # point-to-plane iterations after the network (refine.py); None: off
    ground_alignment: bool = True  # z, roll, pitch from the two scans' ground planes (ground.py)
    guard: bool = True  # the motion guard (motion_guard.py)
    guard_settings: tuple[tuple[str, object], ...] = ()  # MotionLimits fields set instead of the defaults
    mask: bool = True  # the intensity mask (paper eq. mask)
    prior: bool = True  # each pair starts from the previous step (constant velocity); False: the identity
    # how much of the network runs (docs/paper-silent.md, "how far the network runs in deployment"): the finest level of
    # its coarse-to-fine estimate (0: all four, as parity compares) and its N0 (the levels below scaled alike). None: by
    # the frame rate (network_at): at fast_from_hz or more and with the refinement, FAST_NETWORK, the frame budget's;
    # below, or without the refinement, the whole network
    finest_level: int | None = None
    points_l0: int | None = None
    fast_from_hz: float | None = 5.0
    platform: str = "car"  # what carries the sensor (platforms.py): the guard's limits, whether the ground aligns
    deskew: bool = True  # scans with per-point time moved to their reference instant by the previous step (deskew.py)
    stamp: str = "middle"  # which instant of the sweep that is: middle | start | end | auto (time 0, else the start)
    deskew_again: bool = False  # each refined step deskews its scan once more, refined again (measured: docs/accuracy.md)

    def __post_init__(self) -> None:
        if self.finest_level not in (None, 0, 1, 2, 3):
            raise UsageError(f"finest_level must be a pyramid level 0..3, got {self.finest_level!r}")
        platform(self.platform)  # a name it knows

    def network_at(self, frame_rate_hz: float | None) -> tuple[int, int | None, int | None]:
        """(finest level, N0 or None for the model's, at most this N0 or None) at the data's frame rate (None: 10 Hz).
        The fast network only before the refinement, which absorbs what it gives up: alone, the network runs whole."""
        rate = frame_rate_hz or 1.0 / DEFAULT_INTERVAL_S
        fast = self.refinement is not None and self.fast_from_hz is not None and rate >= self.fast_from_hz
        finest, most = FAST_NETWORK if fast else (0, None)
        return (finest if self.finest_level is None else self.finest_level), self.points_l0, most

    def motion_limits(self, frame_rate_hz: float | None) -> MotionLimits | None:
        """The platform's guard limits at the data's frame rate (None: the guard is off)."""
        if not self.guard:
            return None
        return replace(platform(self.platform).limits.at_frame_rate(frame_rate_hz), **dict(self.guard_settings))

    def ground(self) -> GroundAlignment | None:
        """The ground alignment's gate, or None where it is off (switched off, or a platform with no fixed ground)."""
        if not (self.ground_alignment and platform(self.platform).ground_alignment):
            return None
        return GroundAlignment.for_refinement(self.refinement is not None)

    def odometry(self, model_dir: str | Path, frame_rate_hz: float | None = None, threads: int | None = None) -> Odometry:
        finest_level, points_l0, max_points_l0 = self.network_at(frame_rate_hz)
        return Odometry(
            model_dir, threads=threads, use_mask=None if self.mask else False, motion_limits=self.motion_limits(frame_rate_hz),
            ground_alignment=self.ground(), constant_velocity_prior=self.prior, refinement=self.refinement, finest_level=finest_level,
            points_l0=points_l0, max_points_l0=max_points_l0, platform=self.platform, deskew=self.deskew, stamp=self.stamp,
            deskew_again=self.deskew_again,
        )  # fmt: skip

    @property
    def streamed(self) -> bool:
        """With the prior the network's input depends on the previous step used, and the refinement needs the
        frames: such a deployment is a streaming run of its own. Otherwise the steps after the network only
        post-process its step, and deployments that share the mask and level replay one network run."""
        return self.prior or self.refinement is not None


NETWORK_ONLY = DeploymentOptions(refinement=None, ground_alignment=False, guard=False, prior=False)


__all__ = ["FAST_NETWORK", "NETWORK_ONLY", "DeploymentOptions"]
