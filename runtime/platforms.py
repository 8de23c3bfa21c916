"""What carries the sensor: each platform a documented set of motion-guard limits and ground-alignment behaviour.

The motion guard replaces a step no such platform can make; its limits are per frame at 10 Hz and scaled to the
data's frame rate (MotionLimits.at_frame_rate). Ground alignment assumes a ground plane under the sensor at a
fixed mounting: true of a car and a wheeled or legged robot, not of a handheld sensor (docs/paper-silent.md).
"""

from __future__ import annotations

from dataclasses import dataclass

from .errors import UsageError
from .motion_guard import MotionLimits


@dataclass(frozen=True)
class Platform:
    name: str
    limits: MotionLimits  # per frame at 10 Hz
    ground_alignment: bool  # z, roll and pitch from the two scans' ground planes (ground.py)
    what: str


PLATFORMS = {
    "car": Platform("car", MotionLimits(), True, "a road vehicle: up to 50 m/s and 200 deg/s, changes of 10 g and 30 deg/s per frame"),
    "robot": Platform(
        "robot",
        MotionLimits(max_translation_m=0.5, max_rotation_deg=25.0, max_translation_change_m=0.25, max_rotation_change_deg=12.0),
        True,
        "a wheeled or legged robot: up to 5 m/s, turning on the spot at 250 deg/s, pitching over steps",
    ),
    "handheld": Platform(
        "handheld",
        MotionLimits(max_translation_m=0.6, max_rotation_deg=60.0, max_translation_change_m=0.3, max_rotation_change_deg=30.0),
        False,
        "a sensor carried by a walking or running person: up to 6 m/s, 600 deg/s, no fixed ground plane",
    ),
}


def platform(name: str) -> Platform:
    if name not in PLATFORMS:
        raise UsageError(f"--platform {name!r}: choose one of {', '.join(PLATFORMS)}")
    return PLATFORMS[name]


__all__ = ["PLATFORMS", "Platform", "platform"]
