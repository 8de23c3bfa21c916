"""A KITTI odometry sequence (docs/design.md, "Poses and files").

    <seq>/velodyne/000000.bin ...   scans
    <seq>/poses.txt                 ground truth (or <root>/poses/<seq>.txt, the KITTI dataset layout)
    <seq>/times.txt                 timestamps in seconds, one per scan
    <seq>/calib.txt                 'Tr:' LiDAR -> camera-0 extrinsic (12 numbers)

KITTI ground truth is the camera-0 trajectory; with a calib.txt, poses are converted
T_lidar = Tr^-1 T_cam Tr for estimation, and written back in the ground truth's frame.
"""

from __future__ import annotations

from pathlib import Path

from . import folder
from .sequence import ScanSequence


def accepts(path: Path) -> bool:
    return path.is_dir() and (path.name == "velodyne" or (path / "velodyne").is_dir())


def open_source(path: Path, topic: str | None = None) -> ScanSequence:
    sequence_dir = path.parent if path.name == "velodyne" else path
    dataset_gt = sequence_dir.parent.parent / "poses" / f"{sequence_dir.name}.txt"
    return folder.scan_folder(sequence_dir, sequence_dir / "velodyne", kind="KITTI sequence", gt_candidates=(dataset_gt,))
