"""What to simulate: one typed configuration of a drive (scene, sensor, weather, speeds, frame rate)."""

from __future__ import annotations

from dataclasses import dataclass

from ..runtime.errors import UsageError
from .sensor import SENSORS, SNOW_LEVELS

SCENES = ("city", "rural", "parking", "indoor")
MOTIONS = ("vehicle", "handheld")  # a car (or a robot indoors) on the ground; a sensor carried by a walking person
# m/s, the speed range of each scene's drive where SimConfig.speed_range is not given
SCENE_SPEEDS = {"city": (4.0, 11.0), "rural": (12.0, 25.0), "parking": (2.0, 5.0), "indoor": (0.6, 1.4)}
WALKING_SPEEDS = (1.0, 2.0)  # m/s, a handheld sensor outdoors
HANDHELD_HEIGHT = 1.4  # m above the ground, held in front of the chest


@dataclass(frozen=True)
class SimConfig:
    frames: int = 100
    snow: str = "heavy"
    seed: int = 0
    sensor: str = "hdl64"
    scene: str = "city"  # one of SCENES
    block: float = 60.0  # m between street centre lines (city)
    street_width: float = 14.0
    speed_range: tuple[float, float] | None = None  # m/s; None: the scene's (SCENE_SPEEDS)
    moving_cars: int = 4
    sensor_height: float | None = None  # m above the ground; None: the sensor's usual mounting
    sensor_tilt_deg: float = 0.0  # mounting pitch, positive nose down (the scans are in the tilted sensor frame)
    intensity_scale: float = 255.0  # full scale of the intensity field: 255 (Velodyne, WADS) or 1 (KITTI .bin)
    frame_step: int = 1  # keep every k-th scan of the 10 Hz drive: k x the motion between scans, at 10 / k Hz
    motion: str = "vehicle"  # one of MOTIONS: how the sensor moves (drives.py)
    # each azimuth column taken at its own time as the sensor spins (0.1 s a turn) and moves: the scan is skewed, each
    # point carries its time since the scan started, and the pose written is the one at the scan's start
    skew: bool = False
    # m/s^2: the driver slows for each corner so that v^2 * curvature stays under this (a careful driver: ~3-4;
    # None: the speed ignores the corners, as the drives before this field did, which at rural speeds on the
    # street grid's tight corners means turns no car can make)
    max_lateral_accel: float | None = None

    def __post_init__(self):
        if self.snow not in SNOW_LEVELS:
            raise UsageError(f"snow must be one of {', '.join(SNOW_LEVELS)}, got {self.snow!r}")
        if self.sensor not in SENSORS:
            raise UsageError(f"sensor must be one of {', '.join(SENSORS)}, got {self.sensor!r}")
        if self.scene not in SCENES:
            raise UsageError(f"scene must be one of {', '.join(SCENES)}, got {self.scene!r}")
        if self.motion not in MOTIONS:
            raise UsageError(f"motion must be one of {', '.join(MOTIONS)}, got {self.motion!r}")
        if self.scene == "indoor" and self.snow != "none":
            raise UsageError(f"an indoor scene has no weather: snow must be 'none', got {self.snow!r}")
        if not 0 <= self.seed < 2**63:  # numpy's generators take non-negative seeds
            raise UsageError(f"seed must be a whole number from 0 to 2^63 - 1, got {self.seed!r}")
        if self.frames < 1 or self.frame_step < 1:
            raise UsageError("frames and frame_step must be >= 1")
        if self.intensity_scale <= 0 or (self.sensor_height is not None and not 0.3 <= self.sensor_height <= 5.0):
            raise UsageError("intensity_scale must be > 0 and sensor_height within 0.3..5 m")
        if self.max_lateral_accel is not None and not self.max_lateral_accel > 0:
            raise UsageError(f"max_lateral_accel must be > 0 m/s^2 (or None), got {self.max_lateral_accel!r}")

    @property
    def speeds(self) -> tuple[float, float]:
        if self.speed_range is not None:
            return self.speed_range
        return WALKING_SPEEDS if self.motion == "handheld" and self.scene != "indoor" else SCENE_SPEEDS[self.scene]

    @property
    def height(self) -> float:
        if self.sensor_height is not None:
            return self.sensor_height
        return HANDHELD_HEIGHT if self.motion == "handheld" else SENSORS[self.sensor].height

    @property
    def scan_interval(self) -> float:
        return 0.1 * self.frame_step  # s between kept scans
