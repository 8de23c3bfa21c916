"""A LiDAR simulator with snow and exact ground truth, on Open3D's RaycastingScene.

    scene   one of SCENES (scenes.py): a street grid, a rural road over rolling terrain, a parking lot
    drive   the sensor's poses along the scene (drives.py), with oncoming traffic
    sensor  a beam pattern, its mounting height and tilt, noise, dropouts and snow (sensor.py)

Writes the KITTI layout (velodyne/*.bin, poses.txt, times.txt, calib.txt) and per-point labels in
SemanticKITTI .label format. The same seed gives identical bytes.
"""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict
from pathlib import Path

import numpy as np

from ..runtime.files import atomic_directory
from ..runtime.poses import format_kitti
from .config import SCENES, SimConfig
from .drives import city_path, follow_path, handheld_walk, oncoming_traffic, parking_path
from .indoor import build_indoor, indoor_path
from .meshes import LABELS
from .scenes import build_city, build_parking, build_rural
from .sensor import ACCUMULATED_SNOW, FALLING_SNOW, SENSORS, Lidar


class Simulator:
    """A drive through a scene: ``poses`` (one per kept scan, at the scan's start) and ``scan(frame)``."""

    def __init__(self, cfg: SimConfig):
        self.cfg = cfg
        rng = np.random.default_rng(cfg.seed)
        if cfg.scene == "indoor":
            self.scene, doors = build_indoor(cfg, rng)
            path = indoor_path(self.scene, doors, rng, cfg.frames * cfg.frame_step * 0.1 * cfg.speeds[1] + 10.0)
        else:
            build, route = {"rural": (build_rural, None), "parking": (build_parking, parking_path), "city": (build_city, city_path)}[cfg.scene]
            self.scene = build(cfg, rng)
            path = self.scene.road if route is None else route(cfg, rng)
        if cfg.motion == "handheld":
            self.trajectory = handheld_walk(cfg, rng, path)
        else:
            self.trajectory = follow_path(cfg, rng, path, self.scene.terrain)  # 10 Hz; every frame_step-th is scanned
        self.poses = self.trajectory[:: cfg.frame_step]
        self.sensor = SENSORS[cfg.sensor]
        self.lidar = Lidar(self.sensor, self.scene.static, cfg.snow, cfg.seed, cfg.intensity_scale)
        self.movers = oncoming_traffic(cfg, self.scene, self.poses, rng) if cfg.scene != "indoor" else []

    def scan(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """(N, 4) float32 x, y, z, intensity in the sensor frame and (N,) uint32 labels (skewed with ``skew``)."""
        return self.timed_scan(frame)[:2]

    def timed_scan(self, frame: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """``scan`` and, with ``skew``, each point's time since the scan's start (s; None without): the sensor sweeps
        from the scan's pose to the next 10 Hz one."""
        cars = [(*place(frame), reflectivity) for place, reflectivity in self.movers]
        start = frame * self.cfg.frame_step
        if not self.cfg.skew:
            return (*self.lidar.scan(frame, self.poses[frame], cars), None)
        end = self.trajectory[start + 1] if start + 1 < len(self.trajectory) else _extrapolated(self.trajectory, start)
        return self.lidar.scan(frame, self.poses[frame], cars, sweep_end=end)


def _extrapolated(trajectory: np.ndarray, index: int) -> np.ndarray:
    """The pose one 10 Hz step after the last one, at the last step's motion."""
    if len(trajectory) < 2:
        return trajectory[index]
    return trajectory[index] @ (np.linalg.inv(trajectory[index - 1]) @ trajectory[index])


def _write_frame(folder: Path, index: int, points: np.ndarray, labels: np.ndarray, times: np.ndarray | None) -> None:
    """KITTI's .bin; a skewed scan as a binary PCD whose field ``t`` is each point's time since the scan's start (s)."""
    if times is None:
        points.tofile(folder / "velodyne" / f"{index:06d}.bin")
    else:
        header = f"VERSION 0.7\nFIELDS x y z intensity t\nSIZE 4 4 4 4 4\nTYPE F F F F F\nCOUNT 1 1 1 1 1\nWIDTH {len(points)}\nHEIGHT 1\n"
        header += f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(points)}\nDATA binary\n"
        body = np.c_[points, times].astype(np.float32)
        (folder / "velodyne" / f"{index:06d}.pcd").write_bytes(header.encode() + body.tobytes())
    labels.tofile(folder / "labels" / f"{index:06d}.label")


def write_sequence(out: str | Path, cfg: SimConfig, overwrite: bool = False, on_frame=None, recording: str | None = None, layout: str = "ouster") -> Path:
    """Simulate and write a KITTI-layout sequence atomically (temporary folder, then rename); with ``skew`` the scans
    are PCD files with per-point time, and poses.txt and times.txt name each scan's start. ``recording`` (ros1, ros2,
    mcap) also writes the scans as PointCloud2 messages in ``layout`` (sim/recordings.py) into the folder: recording.bag
    or the ROS 2 bag folder bag/."""
    out = Path(out)
    if recording is not None:
        from .recordings import check_recording

        check_recording(recording, layout)
    with atomic_directory(out, overwrite) as staging:
        sim = Simulator(cfg)
        (staging / "velodyne").mkdir()
        (staging / "labels").mkdir()
        # two frames in flight: numpy and Open3D release the GIL for most of a scan's work, and
        # every frame draws from its own generator seeded by (seed, frame), so the bytes do not change
        with ThreadPoolExecutor(max_workers=2) as pool:
            scans = pool.map(sim.timed_scan, range(cfg.frames))
            for i, (points, labels, times) in enumerate(scans):
                _write_frame(staging, i, points, labels, times)
                if on_frame:
                    on_frame(i + 1, cfg.frames)
        rel = np.linalg.inv(sim.poses[0]) @ sim.poses  # the first scan's sensor frame is the world
        (staging / "poses.txt").write_text(format_kitti(rel))
        (staging / "times.txt").write_text("".join(f"{cfg.scan_interval * i:.6e}\n" for i in range(cfg.frames)))
        (staging / "calib.txt").write_text("Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n")  # poses are in the LiDAR frame
        (staging / "simulation.json").write_text(json.dumps(asdict(cfg), indent=2) + "\n")
        if recording is not None:
            _write_recording(staging, cfg, recording, layout)
    return out


def _write_recording(folder: Path, cfg: SimConfig, kind: str, layout: str) -> None:
    from ..runtime.io import read_scan
    from .recordings import write_recording

    scans = [read_scan(path) for path in sorted((folder / "velodyne").iterdir())]
    target = folder / ("recording.bag" if kind == "ros1" else "bag")
    write_recording(target, scans, np.arange(cfg.frames) * cfg.scan_interval, kind=kind, layout=layout)


__all__ = ["ACCUMULATED_SNOW", "FALLING_SNOW", "LABELS", "SCENES", "SENSORS", "SimConfig", "Simulator", "write_sequence"]
