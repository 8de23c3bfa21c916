"""A folder of scan files (.bin, .pcd, .ply, .npy) in natural order, with times.txt / poses.txt beside them, or
timestamps in the file names."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..io import Scan, check_bin_size, list_scans, read_scan
from .sequence import ScanSequence

KIND = "folder of scans"


@dataclass
class ScanFiles:
    paths: list[Path]

    def __len__(self) -> int:
        return len(self.paths)

    def read(self, index: int) -> Scan:
        return read_scan(self.paths[index], warn_no_intensity=False)


def accepts(path: Path) -> bool:
    return path.is_dir()


def open_source(path: Path, topic: str | None = None) -> ScanSequence:
    return scan_folder(path)


def scan_folder(path: Path, scan_dir: Path | None = None, kind: str = KIND, gt_candidates: tuple[Path, ...] = ()) -> ScanSequence:
    """The scans of ``scan_dir`` (default ``path``); side files from ``path``."""
    scans = list_scans(scan_dir or path)
    _check_bin_sizes(scans)
    sequence = ScanSequence(path.name, path, ScanFiles(scans), kind=kind).attach_side_files(path, gt_candidates)
    if sequence.times is None:  # no times.txt: the file names may be the stamps (nuScenes, MulRan, Boreas)
        named = stamps_from_names(scans)
        if named is not None:
            sequence.times, sequence.times_from = named
    return sequence


# a scan file named by its Unix time: seconds with a fraction, or the digits of ms, us or ns (the last run of digits)
_SECONDS = re.compile(r"(\d{9,10})\.(\d{1,9})")
_DIGITS_UNIT = {13: (1e-3, "ms"), 16: (1e-6, "us"), 19: (1e-9, "ns")}


def stamps_from_names(paths: list[Path]) -> tuple[np.ndarray, str] | None:
    """(seconds, where they came from) when every scan's name ends in a Unix time of one kind (nuScenes'
    ``..._1532402927647951.pcd.bin`` in us, MulRan's and Boreas' digits in ns / us, ``1532402927.647951.pcd``),
    strictly increasing in the folder's order, at 0.2-200 scans per second; else None (KITTI's ``000000.bin``)."""
    if len(paths) < 2:
        return None
    stems = [p.name[: -len(".pcd.bin")] if p.name.lower().endswith(".pcd.bin") else p.stem for p in paths]
    if all(_SECONDS.fullmatch(s) for s in stems):
        times, source = np.array([float(s) for s in stems]), "file names (seconds)"
    else:
        digits = [re.findall(r"\d+", s)[-1:] for s in stems]
        lengths = {len(d[0]) if d else 0 for d in digits}
        if len(lengths) != 1 or (length := lengths.pop()) not in _DIGITS_UNIT:
            return None
        unit, name = _DIGITS_UNIT[length]
        times, source = np.array([int(d[0]) for d in digits], dtype=np.float64) * unit, f"file names ({name})"
    interval = np.diff(times)
    if not (interval > 0).all() or not 0.005 <= float(np.median(interval)) <= 5.0:
        return None
    return times, source


def _check_bin_sizes(scans: list[Path]) -> None:
    """Catch truncated .bin files (KITTI, nuScenes) before a long run starts, not halfway through it."""
    for p in scans:
        if p.suffix.lower() == ".bin":
            check_bin_size(p)
