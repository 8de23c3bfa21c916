"""A run folder: poses (KITTI, TUM), timings.csv and metadata.json, written complete or not at all, under a
name no earlier run has; ``latest`` points at the newest complete run."""

from __future__ import annotations

import csv
import dataclasses
import datetime
import os
from dataclasses import dataclass, field
from io import StringIO
from pathlib import Path

import numpy as np

import snowlo

from .files import OutputExistsError, atomic_directory, json_text
from .odometry import Odometry
from .poses import format_kitti, format_tum
from .process import peak_rss_mb
from .sources import ScanSequence

TIMING_COLUMNS = ("read", "deskew", "preprocess", "pyramid", "refine_cloud", "encoder", "pose", "refine")


@dataclass
class RunResult:
    run_dir: Path
    sequence: ScanSequence
    frames: np.ndarray  # indices of the scans used
    poses: np.ndarray  # (N, 4, 4) in the ground-truth frame (LiDAR frame without calib)
    timings_ms: list[dict[str, float]] = field(default_factory=list)
    replaced_steps: dict[int, str] = field(default_factory=dict)  # frame -> why the motion guard replaced its step
    overruled_steps: dict[int, str] = field(default_factory=dict)  # frame -> the translation change limit its step broke, kept by its fit
    skipped_scans: dict[int, str] = field(default_factory=dict)  # frame -> why it had nothing to register (coasted over)
    missing_scans: dict[int, int] = field(default_factory=dict)  # frame -> scans missing before it by the timestamps (bridged)
    ground_aligned_steps: int = 0  # steps whose z, roll, pitch came from the two ground planes
    ground_skipped: dict[int, str] = field(default_factory=dict)  # frame -> why the ground alignment (on) left its step
    point_times: dict | None = None  # how the first deskewed scan's times were read (deskew.PointTimes), None: no scan was
    deskewed_scans: int = 0
    stamp_offsets_s: dict[int, float] = field(default_factory=dict)  # frame -> its pose's instant after its stamp
    metrics: dict | None = None  # TrajectoryMetrics.to_dict()
    wall_s: float = 0.0
    interrupted: bool = False  # stopped before the last scan: by SIGINT / SIGTERM, or a scan that cannot be read
    stopped_by: str | None = None  # "signal", or the read error

    @property
    def frames_per_second(self) -> float:
        return len(self.frames) / self.wall_s if self.wall_s else float("nan")

    def summary(self) -> dict:
        """What ``snowlo run`` prints (``--json``): the run folder, median stage times, post-processing, metrics."""
        return {
            "run_dir": str(self.run_dir),
            "frames": len(self.frames),
            "interrupted": self.interrupted,
            "stopped_by": self.stopped_by,
            "frames_per_second": self.frames_per_second,
            "median_ms": {c: float(np.median([row[c] for row in self.timings_ms])) for c in (*TIMING_COLUMNS, "total")},
            "peak_rss_mb": peak_rss_mb(),
            "ground_aligned_steps": self.ground_aligned_steps,
            "ground_skipped_steps": {str(k): v for k, v in self.ground_skipped.items()},
            "deskewed_scans": self.deskewed_scans,
            "replaced_steps": {str(k): v for k, v in self.replaced_steps.items()},
            "overruled_steps": {str(k): v for k, v in self.overruled_steps.items()},
            "skipped_scans": {str(k): v for k, v in self.skipped_scans.items()},
            "missing_scans": {str(k): v for k, v in self.missing_scans.items()},
            "metrics": self.metrics,
        }


def new_run_dir(out_root: Path, name: str) -> Path:
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    candidate = out_root / f"{stamp}_{name}"
    n = 2
    while candidate.exists():
        candidate = out_root / f"{stamp}_{name}-{n}"
        n += 1
    return candidate


def write_run(out_root: Path, r: RunResult, model_dir, threads, odometry: Odometry) -> Path:
    """The run folder under a new name (a name another writer takes meanwhile is not replaced: the next one
    is used), and ``latest`` moved to it when the run is complete."""
    for attempt in range(100):
        final = new_run_dir(out_root, r.sequence.name)
        try:
            with atomic_directory(final) as staging:  # a run folder is complete, or it does not exist
                _write_contents(staging, r, model_dir, threads, odometry)
            break
        except OutputExistsError:
            if attempt == 99:
                raise
    latest = out_root / "latest"
    if r.interrupted:  # complete for the frames it has, but not the run that was asked for
        return final
    if latest.is_symlink() or not latest.exists():  # a real folder named latest is the user's: left alone
        tmp = out_root / f".latest.{os.getpid()}"
        if tmp.is_symlink():
            tmp.unlink()
        tmp.symlink_to(final.name)
        os.replace(tmp, latest)
    return final


def _write_contents(staging: Path, r: RunResult, model_dir, threads, odometry: Odometry) -> None:
    stamps = r.sequence.stamps(r.frames) + np.array([r.stamp_offsets_s.get(int(f), 0.0) for f in r.frames])
    (staging / "poses_kitti.txt").write_text(format_kitti(r.poses))
    (staging / "poses_tum.txt").write_text(format_tum(r.poses, stamps))
    buf = StringIO()
    writer = csv.DictWriter(buf, fieldnames=["frame", *(f"{c}_ms" for c in TIMING_COLUMNS), "total_ms", "rss_mb"])
    writer.writeheader()
    for row in r.timings_ms:
        rss = f"{row['rss_mb']:.1f}" if row.get("rss_mb") is not None else ""
        writer.writerow({"frame": row["frame"], **{f"{c}_ms": f"{row[c]:.3f}" for c in (*TIMING_COLUMNS, "total")}, "rss_mb": rss})
    (staging / "timings.csv").write_text(buf.getvalue())
    (staging / "metadata.json").write_text(json_text(_metadata(r, model_dir, threads, odometry)))


def _metadata(r: RunResult, model_dir, threads, odometry: Odometry) -> dict:
    post = odometry.postprocess
    return {
        "snowlo_version": snowlo.__version__,
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "model_dir": str(Path(model_dir).resolve()),
        "data": str(r.sequence.folder.resolve()),
        "source": r.sequence.kind,
        "source_damage": r.sequence.damage,
        "frames": [int(r.frames[0]), int(r.frames[-1])],
        "threads": threads,
        "timestamps": r.sequence.timestamp_source,
        "frame_rate_hz": r.sequence.frame_rate_hz,
        "pose_frame": "camera-0 (KITTI calib.txt Tr)" if r.sequence.calib_tr is not None else "LiDAR (first scan's sensor frame)",
        "ground_truth": str(r.sequence.gt_file) if r.sequence.gt_file else None,
        "frames_per_second": r.frames_per_second,
        "peak_rss_mb": peak_rss_mb(),
        "interrupted": r.interrupted,
        "stopped_by": r.stopped_by,
        "intensity_mask": f"I >= {odometry.config.mask_ratio:g} max(I)" if odometry.config.use_mask else "off",
        "motion_prior": "constant velocity" if odometry.constant_velocity_prior else "identity",
        "refinement": dataclasses.asdict(odometry.refinement) if odometry.refinement else "off",
        "network_finest_level": odometry.finest_level,
        "ground_alignment": dataclasses.asdict(post.ground_alignment) if post.ground_alignment else "off",
        "ground_aligned_steps": r.ground_aligned_steps,
        "ground_skipped_steps": {str(k): v for k, v in r.ground_skipped.items()},
        "platform": odometry.platform.name,
        "deskewing": "off" if not odometry.deskew else {"stamp": odometry.stamp, "scans": r.deskewed_scans, "point_times": r.point_times},
        "tum_stamps": "each pose's instant: the scan's stamp plus its reference instant's offset (deskewing)" if r.stamp_offsets_s else "the scans' stamps",
        "motion_guard": dataclasses.asdict(post.guard.limits) if post.guard else "off",
        "replaced_steps": {str(k): v for k, v in r.replaced_steps.items()},
        "overruled_steps": {str(k): v for k, v in r.overruled_steps.items()},
        "skipped_scans": {str(k): v for k, v in r.skipped_scans.items()},
        "missing_scans": {str(k): v for k, v in r.missing_scans.items()},
        "metrics": r.metrics,
    }


__all__ = ["TIMING_COLUMNS", "RunResult", "new_run_dir", "write_run"]
