"""Sequences of scans: a plain folder of scans, or the KITTI odometry layout (DESIGN section 7).

    <seq>/velodyne/000000.bin ...   scans (or the scans directly in <seq>/)
    <seq>/poses.txt                 ground truth (or <root>/poses/<seq>.txt, the KITTI dataset layout)
    <seq>/times.txt                 timestamps in seconds, one per scan
    <seq>/calib.txt                 'Tr:' LiDAR -> camera-0 extrinsic (12 numbers)

KITTI ground truth is the camera-0 trajectory; with a calib.txt, poses are converted
T_lidar = Tr^-1 T_cam Tr for estimation, and written back in the ground truth's frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import SnowloError
from .io import ScanError, list_scans
from .poses import read_poses


class DatasetError(SnowloError, ValueError):
    pass


@dataclass
class ScanSequence:
    name: str
    folder: Path  # the sequence folder (holds poses.txt / times.txt / calib.txt when present)
    scans: list[Path]
    times: np.ndarray | None = None
    calib_tr: np.ndarray | None = None  # (4, 4) LiDAR -> camera-0
    gt_file: Path | None = None
    gt_poses: np.ndarray | None = None  # (N, 4, 4) in the ground-truth file's frame

    def to_gt_frame(self, lidar_poses: np.ndarray) -> np.ndarray:
        """LiDAR-frame trajectory -> the frame of the ground-truth file (camera-0 with a calib)."""
        if self.calib_tr is None:
            return lidar_poses
        return self.calib_tr @ lidar_poses @ np.linalg.inv(self.calib_tr)

    @property
    def timestamp_source(self) -> str:
        return "times.txt" if self.times is not None else "frame index / 10 Hz (no times.txt)"

    def stamps(self, indices: np.ndarray) -> np.ndarray:
        return self.times[indices] if self.times is not None else indices / 10.0


def open_sequence(path: str | Path) -> ScanSequence:
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: no such folder")
    if path.is_file():
        raise DatasetError(f"{path}: is a file; give the folder of scans (or a KITTI sequence folder)")
    scan_dir = path / "velodyne" if (path / "velodyne").is_dir() else path
    folder = path.parent if path.name == "velodyne" else path
    scans = list_scans(scan_dir)
    _check_bin_sizes(scans)
    seq = ScanSequence(folder.name, folder, scans)
    calib = folder / "calib.txt"
    if calib.is_file():
        seq.calib_tr = read_calib_tr(calib)
    times = folder / "times.txt"
    if times.is_file():
        try:
            seq.times = np.loadtxt(times, ndmin=1).astype(np.float64).reshape(-1)
        except ValueError as exc:
            raise DatasetError(f"{times}: not a column of numbers ({exc})") from None
        if len(seq.times) != len(scans):
            raise DatasetError(f"{times}: {len(seq.times)} timestamps for {len(scans)} scans in {scan_dir}")
    for gt in (folder / "poses.txt", folder.parent.parent / "poses" / f"{folder.name}.txt"):
        if gt.is_file():
            poses = read_poses(gt)
            if len(poses) != len(scans):
                raise DatasetError(f"{gt}: {len(poses)} ground-truth poses for {len(scans)} scans in {scan_dir}")
            seq.gt_file, seq.gt_poses = gt, poses
            break
    return seq


def read_calib_tr(path: Path) -> np.ndarray:
    for line in path.read_text().splitlines():
        key, _, values = line.partition(":")
        if key.strip() in ("Tr", "Tr_velo_to_cam"):
            numbers = values.split()
            if len(numbers) != 12:
                raise DatasetError(f"{path}: 'Tr' has {len(numbers)} numbers, expected 12")
            tr = np.eye(4)
            tr[:3] = np.asarray(numbers, dtype=np.float64).reshape(3, 4)
            return tr
    raise DatasetError(f"{path}: no 'Tr:' line (LiDAR -> camera extrinsic)")


def _check_bin_sizes(scans: list[Path]) -> None:
    """Catch truncated KITTI .bin files before a long run starts, not halfway through it."""
    for p in scans:
        if p.suffix.lower() == ".bin" and p.stat().st_size % 16:
            raise ScanError(f"{p}: size {p.stat().st_size} bytes is not a multiple of 16 (KITTI .bin is float32 x, y, z, intensity)")
