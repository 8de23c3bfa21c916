"""Where scans come from: one module per source, chosen by what the path is (KISS-ICP's datasets/
is the model). Each module has ``accepts(path) -> bool`` and ``open_source(path, topic=None) ->
ScanSequence``; adding a source is a module and a line in ``SOURCES`` (asked in order)."""

from __future__ import annotations

from pathlib import Path

from ..errors import UsageError
from . import folder, kitti, recording
from .sequence import DatasetError, ScanSequence

SOURCES = (recording, kitti, folder)  # a ROS 2 bag is a folder too: recordings are asked first


def open_sequence(path: str | Path, topic: str | None = None) -> ScanSequence:
    """The scans at ``path``: a folder of scan files, a KITTI sequence, or a recording (.bag, .mcap,
    .db3, a ROS 2 bag folder) whose PointCloud2 ``topic`` is used (needed only when it has several)."""
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: no such file or folder")
    source = next((s for s in SOURCES if s.accepts(path)), None)
    if source is None:
        raise DatasetError(
            f"{path}: is a file; give a folder of scans, a KITTI sequence folder, or a recording ({', '.join(recording.SUFFIXES)}, a ROS 2 bag folder)"
        )
    if topic is not None and source is not recording:
        raise UsageError(f"{path}: --topic is for recordings (.bag, .mcap, .db3, ROS 2 bag folders); this is a {folder.KIND}")
    return source.open_source(path, topic=topic)


def open_sequences(paths, topic: str | None = None) -> list[ScanSequence]:
    """Several sources (training data); ``topic`` is used for the recordings among them."""
    return [open_sequence(p, topic if recording.accepts(Path(p)) else None) for p in paths]


__all__ = ["DatasetError", "ScanSequence", "open_sequence", "open_sequences"]
