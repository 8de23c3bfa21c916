"""A folder of scan files (.bin, .pcd, .ply, .npy) in natural order, with times.txt / poses.txt beside them."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..io import Scan, ScanError, list_scans, read_scan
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
    return ScanSequence(path.name, path, ScanFiles(scans), kind=kind).attach_side_files(path, gt_candidates)


def _check_bin_sizes(scans: list[Path]) -> None:
    """Catch truncated KITTI .bin files before a long run starts, not halfway through it."""
    for p in scans:
        if p.suffix.lower() == ".bin" and p.stat().st_size % 16:
            raise ScanError(f"{p}: size {p.stat().st_size} bytes is not a multiple of 16 (KITTI .bin is float32 x, y, z, intensity)")
