"""A sequence of scans, whatever holds them: what every source (folder, KITTI, recording) returns.

A source supplies the frames (``FrameSource``: how many, read one, name one) and what it knows
beside them: timestamps, ground truth, a LiDAR -> camera extrinsic. Everything downstream (run,
train, parity, bench) reads frames through ``ScanSequence.read`` and never asks where they came from.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from ..errors import SnowloError
from ..io import Scan
from ..poses import read_poses, rotation_problem

ASSUMED_FRAME_RATE_HZ = 10.0  # KITTI's, used when a sequence has no timestamps
# a time between two scans of more than this many frame intervals (from the median) means scans are missing
# (a recording that dropped messages); gaps of up to MAX_MISSING_SCANS are bridged (missing_scans)
GAP_INTERVALS = 1.5
MAX_MISSING_SCANS = 10
FRAME_RATE_RANGE_HZ = (0.01, 1000.0)  # a scan every 100 s to a thousand a second: what a LiDAR (or key-frames) can be


class DatasetError(SnowloError, ValueError):
    pass


class FrameSource(Protocol):
    def __len__(self) -> int: ...
    def read(self, index: int) -> Scan: ...  # raises ScanError naming the file (and message) on damage; no warning for a missing intensity


@dataclass
class ScanSequence:
    name: str
    folder: Path  # what was opened: the sequence folder, or the recording
    frames: FrameSource
    kind: str = "folder of scans"  # what the source is, for messages and metadata.json
    times: np.ndarray | None = None  # seconds, one per frame
    times_from: str = "times.txt"  # where ``times`` came from
    calib_tr: np.ndarray | None = None  # (4, 4) LiDAR -> camera-0
    gt_file: Path | None = None
    gt_poses: np.ndarray | None = None  # (N, 4, 4) in the ground-truth file's frame
    damage: str | None = None  # a recording cut short: where, and why (its intact frames are the sequence)
    warned_no_intensity: bool = False

    def __len__(self) -> int:
        return len(self.frames)

    def read(self, index: int) -> Scan:
        """Frame ``index``. A sequence without intensity says so once, not once per frame (the mask is off for it)."""
        scan = self.frames.read(index)
        if scan.intensity is None and not self.warned_no_intensity:
            self.warned_no_intensity = True
            warnings.warn(f"{self.folder}: scans without an intensity field (first: {scan.name}); the intensity mask is disabled for them", stacklevel=2)
        return scan

    def to_gt_frame(self, lidar_poses: np.ndarray) -> np.ndarray:
        """LiDAR-frame trajectory -> the frame of the ground-truth file (camera-0 with a calib)."""
        if self.calib_tr is None:
            return lidar_poses
        return self.calib_tr @ lidar_poses @ np.linalg.inv(self.calib_tr)

    @property
    def timestamp_source(self) -> str:
        return self.times_from if self.times is not None else f"frame index / {ASSUMED_FRAME_RATE_HZ:g} Hz (no timestamps)"

    @property
    def frame_rate_hz(self) -> float | None:
        """From the median time between frames; None without timestamps (or with fewer than two). A rate no
        sensor has (outside FRAME_RATE_RANGE_HZ: a stamp in the wrong unit) is refused, naming the stamps' source."""
        if self.times is None or len(self.times) < 2:
            return None
        dt = float(np.median(np.diff(self.times)))
        rate = 1.0 / dt if dt > 0 else float("inf")
        low, high = FRAME_RATE_RANGE_HZ
        if not low <= rate <= high:
            raise DatasetError(
                f"{self.folder}: its timestamps ({self.times_from}) are {dt:.3g} s apart, {rate:.3g} scans per second: "
                f"not a sensor's frame rate ({low:g}-{high:g} Hz); are they in another unit?"
            )
        return rate

    def missing_scans(self, indices: np.ndarray) -> np.ndarray:
        """For each of ``indices`` (the frames of a run, in order), how many scans are missing between it and
        the frame before it, by the timestamps: round(dt x frame rate) - 1 where dt exceeds GAP_INTERVALS
        frame intervals, 0 otherwise, without timestamps, and for gaps of more than MAX_MISSING_SCANS (a
        pause, not dropped scans: nothing to bridge it with)."""
        missing = np.zeros(len(indices), np.int64)
        rate = self.frame_rate_hz
        if rate is None or len(indices) < 2:
            return missing
        intervals = np.diff(self.times[np.asarray(indices)]) * rate
        gaps = np.rint(intervals).astype(np.int64) - 1
        missing[1:] = np.where((intervals > GAP_INTERVALS) & (gaps <= MAX_MISSING_SCANS), gaps, 0)
        return missing

    def stamps(self, indices: np.ndarray) -> np.ndarray:
        return self.times[indices] if self.times is not None else indices / ASSUMED_FRAME_RATE_HZ

    def attach_side_files(self, folder: Path, gt_candidates: tuple[Path, ...] = ()) -> ScanSequence:
        """times.txt, calib.txt and poses.txt (or one of ``gt_candidates``) of ``folder``, checked against the frame count."""
        calib = folder / "calib.txt"
        if calib.is_file():
            self.calib_tr = read_calib_tr(calib)
        times = folder / "times.txt"
        if times.is_file():
            self.times = read_times(times)
            if len(self.times) != len(self):
                raise DatasetError(f"{times}: {len(self.times)} timestamps for {len(self)} scans in {self.folder}")
        for gt in (folder / "poses.txt", *gt_candidates):
            if gt.is_file():
                poses = read_poses(gt)
                if len(poses) != len(self):
                    raise DatasetError(f"{gt}: {len(poses)} ground-truth poses for {len(self)} scans in {self.folder}")
                self.gt_file, self.gt_poses = gt, poses
                break
        return self


def read_calib_tr(path: Path) -> np.ndarray:
    """The LiDAR -> camera-0 extrinsic ``Tr`` of a KITTI calib.txt, checked to be a finite rigid transform."""
    for number, line in enumerate(_text_lines(path), 1):
        key, _, values = line.partition(":")
        if key.strip() in ("Tr", "Tr_velo_to_cam"):
            numbers = values.split()
            if len(numbers) != 12:
                raise DatasetError(f"{path}:{number}: 'Tr' has {len(numbers)} numbers, expected 12")
            try:
                tr = np.eye(4)
                tr[:3] = np.asarray([float(v) for v in numbers]).reshape(3, 4)
            except ValueError:
                raise DatasetError(f"{path}:{number}: 'Tr' is not 12 numbers") from None
            problem = "NaN or inf in the translation" if not np.isfinite(tr[:3, 3]).all() else rotation_problem(tr[:3, :3])
            if problem:
                raise DatasetError(f"{path}:{number}: 'Tr' is not a rigid transform ({problem})")
            return tr
    raise DatasetError(f"{path}: no 'Tr:' line (LiDAR -> camera extrinsic)")


def read_times(path: Path) -> np.ndarray:
    """times.txt: one finite time in seconds per line, strictly increasing (blank lines ignored)."""
    times, previous = [], None
    for number, line in enumerate(_text_lines(path), 1):
        if not line.strip():
            continue
        try:
            t = float(line.split()[0])
        except ValueError:
            raise DatasetError(f"{path}:{number}: not a time in seconds ({line.strip()[:40]!r})") from None
        if not math.isfinite(t):
            raise DatasetError(f"{path}:{number}: {line.strip()!r} is not a finite time")
        if previous is not None and t <= previous:
            raise DatasetError(f"{path}:{number}: time {t:g} s does not come after the line before ({previous:g} s); times must increase")
        times.append(t)
        previous = t
    return np.asarray(times, dtype=np.float64)


def _text_lines(path: Path) -> list[str]:
    try:
        return path.read_text().splitlines()
    except UnicodeDecodeError:
        raise DatasetError(f"{path}: not a text file") from None
