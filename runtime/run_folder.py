"""A run folder: poses (KITTI, TUM), timings.csv and metadata.json, under a name no earlier run has; ``latest``
points at the newest complete run. The poses are journaled frame by frame into a hidden staging folder, which becomes
the run folder in one rename when the rest is written: a folder is complete or not there, and a failure at the end
keeps the poses done."""

from __future__ import annotations

import csv
import dataclasses
import datetime
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from io import StringIO
from pathlib import Path

import numpy as np

import snowlo

from .errors import SnowloError
from .files import OutputExistsError, json_text, publish_mode, rename_no_replace
from .odometry import Odometry
from .poses import format_kitti, format_tum
from .process import peak_rss_mb
from .realtime import latency_summary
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
    starts_won: dict[str, int] = field(default_factory=dict)  # refinement start -> how many refined steps came from it
    realtime: bool = False  # replayed at the recording's rate, the newest scan taken each time (realtime.py)
    passed_scans: list[int] = field(default_factory=list)  # --realtime: scans passed over to keep up, their poses interpolated
    latency_ms: list[float] = field(default_factory=list)  # --realtime: each processed scan's delivery to its pose
    ground_aligned_steps: int = 0  # steps whose z, roll, pitch came from the two ground planes
    ground_skipped: dict[int, str] = field(default_factory=dict)  # frame -> why the ground alignment (on) left its step
    point_times: dict | None = None  # how the first deskewed scan's times were read (deskew.PointTimes), None: no scan was
    deskewed_scans: int = 0
    stamp_offsets_s: dict[int, float] = field(default_factory=dict)  # frame -> its pose's instant after its stamp
    metrics: dict | None = None  # TrajectoryMetrics.to_dict()
    wall_s: float = 0.0
    interrupted: bool = False  # stopped before the last scan: by SIGINT / SIGTERM, or a scan that cannot be read
    stopped_by: str | None = None  # "signal", or the read error
    platform: str = "car"  # what carried the sensor, as the run was told (--platform)
    mcap: Path | None = None  # the run's MCAP file (--mcap), once written
    map: Path | None = None  # the run's map (--map), once written
    map_points: int = 0
    map_full: bool = False  # the map reached its point limit and passed over new voxels

    @property
    def mostly_replaced(self) -> str | None:
        """Why the trajectory is suspect where the motion guard replaced most steps (a car's drive run with the
        handheld platform's limits, or the other way round), else None."""
        return mostly_replaced(len(self.replaced_steps), len(self.frames) - 1, self.platform)

    def stamp_offsets(self, frames) -> np.ndarray:
        """Each frame's pose instant after its scan's stamp (deskewing's reference instant; 0 without point times)."""
        return np.array([self.stamp_offsets_s.get(int(f), 0.0) for f in frames])

    def pose_stamps(self, frames) -> np.ndarray:
        """Each frame's TUM stamp: its scan's stamp plus its pose instant's offset."""
        return self.sequence.stamps(np.asarray(frames)) + self.stamp_offsets(frames)

    @property
    def frames_per_second(self) -> float:
        return len(self.frames) / self.wall_s if self.wall_s else float("nan")

    def realtime_summary(self) -> dict | None:
        """--realtime: frames processed against delivered, the latency percentiles, the scans passed over (None: not)."""
        if not self.realtime:
            return None
        return {**latency_summary(self.latency_ms, len(self.frames) - len(self.passed_scans), len(self.frames)), "passed_scans": self.passed_scans}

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
            "refinement_starts_won": self.starts_won,
            "realtime": self.realtime_summary(),
            "mostly_replaced": self.mostly_replaced,
            "mcap": str(self.mcap) if self.mcap else None,
            "map": {"file": str(self.map), "points": self.map_points, "full": self.map_full} if self.map else None,
            "metrics": self.metrics,
        }


MOSTLY_REPLACED = 0.5  # of a run's steps: a guard that replaces this many judges the motion by the wrong limits
MIN_STEPS_JUDGED = 4  # fewer steps than this say nothing about the platform


def mostly_replaced(replaced: int, steps: int, platform: str) -> str | None:
    """Why a run whose guard replaced ``replaced`` of ``steps`` steps is suspect, or None where it is not."""
    if steps < MIN_STEPS_JUDGED or replaced < MOSTLY_REPLACED * steps:
        return None
    return (f"the motion guard replaced {replaced} of {steps} steps: the trajectory is mostly the guard's, not the scans'; "
            f"is --platform {platform} what carried the sensor? (car | robot | handheld)")  # fmt: skip


def new_run_dir(out_root: Path, name: str) -> Path:
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    candidate = out_root / f"{stamp}_{name}"
    n = 2
    while candidate.exists():
        candidate = out_root / f"{stamp}_{name}-{n}"
        n += 1
    return candidate


class RunWriteError(SnowloError, OSError):
    """A run folder that could not be finished; the message names the path and where the poses done are kept."""


class PoseJournal:
    """A run's poses as its frames finish, appended and flushed to poses_kitti.txt and poses_tum.txt in the run's
    hidden staging folder under --out: a failure at the end (a full disk, --out replaced) keeps what was done.
    ``write_run`` adds the rest and renames the folder; ``discard`` removes it (a run that produced nothing)."""

    def __init__(self, out_root: Path, name: str) -> None:
        out_root.mkdir(parents=True, exist_ok=True)
        self.folder = Path(tempfile.mkdtemp(prefix=f".{name}.", suffix=".partial", dir=out_root))
        self.count, self.failed = 0, None  # poses written; the OSError that stopped the journal, if any
        self._files = [open(self.folder / name, "a", encoding="utf-8") for name in POSE_FILES]

    def add(self, pose: np.ndarray, stamp: float) -> None:
        """One frame's pose (in the poses' output frame) and its TUM stamp, on disk before the next frame starts."""
        if self.failed is not None:
            return
        try:
            for file, text in zip(self._files, (format_kitti(pose[None]), format_tum(pose[None], np.array([stamp])))):
                file.write(text)
                file.flush()
            self.count += 1
        except OSError as exc:  # the run goes on; its poses are in memory, and the end says where they went
            self.failed = exc

    def close(self) -> None:
        for file in self._files:
            try:
                file.close()
            except OSError as exc:
                self.failed = self.failed or exc

    def discard(self) -> None:
        self.close()
        shutil.rmtree(self.folder, ignore_errors=True)


POSE_FILES = ("poses_kitti.txt", "poses_tum.txt")


def write_run(out_root: Path, r: RunResult, model_dir, threads, odometry: Odometry, journal: PoseJournal) -> Path:
    """The journal's folder completed (timings, metadata) and renamed to a name no earlier run has (a name another
    writer takes meanwhile is not replaced: the next one is used), and ``latest`` moved to it when the run is
    complete. A failure keeps what was done: the journal's folder, or a copy of the poses in the system's
    temporary folder where that folder is gone; the RunWriteError names both."""
    journal.close()
    final = None
    try:
        if journal.failed is not None or journal.count != len(r.poses):  # the journal stopped: the poses from memory
            _write_poses(journal.folder, r)
        _write_contents(journal.folder, r, model_dir, threads, odometry)
        publish_mode(journal.folder, directory=True)
        for attempt in range(100):
            final = new_run_dir(out_root, r.sequence.name)
            try:
                rename_no_replace(journal.folder, final)
                break
            except OutputExistsError:
                if attempt == 99:
                    raise
    except OSError as exc:
        raise RunWriteError(
            f"{exc.filename or final or journal.folder}: the run folder could not be finished ({exc.strerror or exc}); {_kept(journal, r)}"
        ) from None
    if not r.interrupted:  # complete for the frames it has, but not the run that was asked for: latest stays
        _point_latest(out_root, final)
    return final


def _kept(journal: PoseJournal, r: RunResult) -> str:
    """Where the poses of a run whose folder could not be finished are: the journal, or a copy made now."""
    if journal.failed is None and (journal.folder / POSE_FILES[1]).is_file():
        return f"the {journal.count} poses done are in {journal.folder}"
    try:
        salvage = Path(tempfile.mkdtemp(prefix=f"snowlo-{r.sequence.name}-", suffix=".poses"))
        _write_poses(salvage, r)
        return f"the {len(r.poses)} poses done are in {salvage}"
    except OSError as exc:
        return f"and its {len(r.poses)} poses could not be written anywhere ({exc.strerror or exc})"


def _point_latest(out_root: Path, final: Path) -> None:
    latest = out_root / "latest"
    if latest.is_symlink() or not latest.exists():  # a real folder named latest is the user's: left alone
        tmp = out_root / f".latest.{os.getpid()}"
        if tmp.is_symlink():
            tmp.unlink()
        tmp.symlink_to(final.name)
        os.replace(tmp, latest)


def _write_poses(folder: Path, r: RunResult) -> None:
    _write(folder / POSE_FILES[0], format_kitti(r.poses))
    _write(folder / POSE_FILES[1], format_tum(r.poses, r.pose_stamps(r.frames)))


def _write(path: Path, text: str) -> None:
    """``path.write_text``, whose failure names the file (an error in the write itself, a full disk, names none)."""
    try:
        path.write_text(text)
    except OSError as exc:
        raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from None


def _write_contents(staging: Path, r: RunResult, model_dir, threads, odometry: Odometry) -> None:
    buf = StringIO()
    writer = csv.DictWriter(buf, fieldnames=["frame", *(f"{c}_ms" for c in TIMING_COLUMNS), "total_ms", "rss_mb"])
    writer.writeheader()
    for row in r.timings_ms:
        rss = f"{row['rss_mb']:.1f}" if row.get("rss_mb") is not None else ""
        writer.writerow({"frame": row["frame"], **{f"{c}_ms": f"{row[c]:.3f}" for c in (*TIMING_COLUMNS, "total")}, "rss_mb": rss})
    _write(staging / "timings.csv", buf.getvalue())
    _write(staging / "metadata.json", json_text(_metadata(r, model_dir, threads, odometry)))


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
        "network_points_l0": odometry.config.points_per_level[0],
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
        "refinement_starts_won": r.starts_won,
        "realtime": r.realtime_summary(),
        "mostly_replaced": r.mostly_replaced,
        "metrics": r.metrics,
    }


__all__ = ["TIMING_COLUMNS", "PoseJournal", "RunResult", "RunWriteError", "mostly_replaced", "new_run_dir", "write_run"]
