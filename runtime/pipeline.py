"""``snowlo run``: a sequence of scans in, poses, timings and (with ground truth) metrics out.

Results go to a new run folder under ``out_root`` that never replaces an earlier one. The folder is
written under a hidden temporary name and renamed when complete; ``latest`` then points at it.
"""

from __future__ import annotations

import csv
import dataclasses
import datetime
import json
import os
import resource
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import closing, contextmanager
from dataclasses import dataclass, field
from io import StringIO
from pathlib import Path

import numpy as np

import snowlo

from .errors import UsageError
from .files import atomic_directory
from .io import Scan, ScanError
from .metrics import evaluate_trajectory
from .odometry import MotionLimits, Odometry, Refinement
from .poses import format_kitti, format_tum
from .preprocess import PreprocessError, UnusableScan
from .sources import ScanSequence, open_sequence
from .threads import SINGLE_THREADED_BLAS

TIMING_COLUMNS = ("read", "preprocess", "pyramid", "refine_cloud", "encoder", "pose", "refine")


@dataclass
class RunResult:
    run_dir: Path
    sequence: ScanSequence
    frames: np.ndarray  # indices of the scans used
    poses: np.ndarray  # (N, 4, 4) in the ground-truth frame (LiDAR frame without calib)
    timings_ms: list[dict[str, float]] = field(default_factory=list)
    replaced_steps: dict[int, str] = field(default_factory=dict)  # frame -> why the motion guard replaced its step
    skipped_scans: dict[int, str] = field(default_factory=dict)  # frame -> why it had nothing to register (coasted over)
    missing_scans: dict[int, int] = field(default_factory=dict)  # frame -> scans missing before it by the timestamps (bridged)
    ground_aligned_steps: int = 0  # steps whose z, roll, pitch came from the two ground planes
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
            "replaced_steps": {str(k): v for k, v in self.replaced_steps.items()},
            "skipped_scans": {str(k): v for k, v in self.skipped_scans.items()},
            "missing_scans": {str(k): v for k, v in self.missing_scans.items()},
            "metrics": self.metrics,
        }


def resident_mb() -> float | None:
    """The process's resident memory now (MB), from /proc (Linux); None where there is none."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return None


def peak_rss_mb() -> float:
    """The process's peak resident memory so far (MB)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 1024  # bytes on macOS, kB on Linux


def new_run_dir(out_root: Path, name: str) -> Path:
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    candidate = out_root / f"{stamp}_{name}"
    n = 2
    while candidate.exists():
        candidate = out_root / f"{stamp}_{name}-{n}"
        n += 1
    return candidate


def run_sequence(
    model_dir: str | Path,
    data: str | Path,
    out_root: str | Path = "runs",
    threads: int | None = None,
    start: int = 0,
    max_frames: int | None = None,
    on_frame: Callable[[int, int], None] | None = None,
    odometry: Odometry | None = None,
    guard: bool = True,
    ground_alignment: bool = True,
    overlap: bool = True,
    topic: str | None = None,
    prior: bool = True,
    refine: bool = True,
    finest_level: int = 0,
    mask: bool = True,
    rate_hz: float | None = None,
) -> RunResult:
    """``overlap``: read and prepare scan t + 1 in a second thread while the graphs of scan t run (a
    queue of one; the same poses as without it, ~20 % less time per frame on 2 cores).

    SIGINT or SIGTERM (Ctrl-C, a service stop) ends the run after the frame in hand: the frames done
    are written as a complete run folder marked ``"interrupted": true`` in metadata.json, and
    ``latest`` is left where it was. A second signal stops at once, writing nothing.

    A scan that cannot be read after the first (a damaged file, a recording cut short mid-message)
    ends the run the same way, as does a malformed one (negative intensities): the frames before it are
    written, ``stopped_by`` says why. A scan that
    is read but has too little in it to register (preprocess.UnusableScan: a blocked sensor, a dropped
    packet) is coasted over at constant velocity (Odometry.coast) and listed in ``skipped_scans``;
    only the first scan must be usable (it defines the world frame). Scans missing by the timestamps (a
    recording that dropped messages: ScanSequence.missing_scans) are coasted over alike, without a pose of
    their own, so that the step after the gap starts from the motion of the whole gap and the motion guard
    judges it as one step (``missing_scans``).

    ``refine=False``: the network's steps without the point-to-plane refinement (refine.py).
    ``finest_level``: the finest level the network runs (Odometry; 0: all four, 1: a speed switch).
    ``mask=False``: the intensity mask off (Odometry's ``use_mask``), for an intensity field it misjudges.
    ``rate_hz``: the frame rate of data without timestamps (instead of 10 Hz); data with them refuses it.

    ``topic``: the PointCloud2 topic of a recording with several. The motion guard's limits are
    scaled to the frame rate of the sequence's timestamps (10 Hz when it has none)."""
    sequence = open_sequence(data, topic)
    if rate_hz is not None:
        if sequence.times is not None:
            raise UsageError(f"--rate: {data} has timestamps ({sequence.timestamp_source}, {sequence.frame_rate_hz:.3g} Hz); --rate is for data without them")
        if not 0 < rate_hz <= 1000:
            raise UsageError(f"--rate {rate_hz:g}: a frame rate in Hz, above 0 and at most 1000")
        sequence.times, sequence.times_from = np.arange(len(sequence)) / rate_hz, f"frame index / {rate_hz:g} Hz (--rate)"
    count = len(sequence)
    if not 0 <= start < count:
        raise UsageError(f"--start {start} is outside the {count} scans of {data}")
    stop = count if max_frames is None else min(count, start + max_frames)
    frames = np.arange(start, stop)
    if odometry is None:
        limits = MotionLimits.for_frame_rate(sequence.frame_rate_hz) if guard else None
        alignment = "auto" if ground_alignment else None  # the gate that suits the refinement setting (Odometry)
        refinement = Refinement() if refine else None
        odometry = Odometry(
            model_dir, threads=threads, motion_limits=limits, ground_alignment=alignment, constant_velocity_prior=prior, refinement=refinement,
            finest_level=finest_level, use_mask=None if mask else False,
        )  # fmt: skip
    result = RunResult(Path(), sequence, frames, np.empty((0, 4, 4)))  # filled in frame by frame (_register)
    missing = sequence.missing_scans(frames)
    lidar_poses = []
    t_start = time.perf_counter()
    t0 = time.perf_counter()
    scans = prepared_frames(odometry, frames, sequence.read, overlap)
    stopped_by = None
    with stop_requests() as signals, closing(scans), SINGLE_THREADED_BLAS:  # for the preparing thread too (threads.py)
        try:
            for i, (index, frame, prepared_ms) in enumerate(scans):
                lidar_poses.append(_register(odometry, frame, index, int(missing[i]), prepared_ms, t0, result))
                t0 = time.perf_counter()
                if on_frame:
                    on_frame(i + 1, len(frames))
                if signals.requested:
                    stopped_by = "signal"
                    break
        except (ScanError, PreprocessError) as damage:  # unreadable, or malformed (UnusableScan is coasted over)
            if not lidar_poses:
                raise
            stopped_by = str(damage)
    result.wall_s = time.perf_counter() - t_start
    result.interrupted, result.stopped_by = len(lidar_poses) < len(frames), stopped_by
    result.frames = frames = frames[: len(lidar_poses)]
    result.poses = poses = sequence.to_gt_frame(np.stack(lidar_poses))
    if sequence.gt_poses is not None:
        result.metrics = evaluate_trajectory(sequence.gt_poses[frames], poses).to_dict()
    result.run_dir = _write_run(Path(out_root), result, model_dir, threads, odometry)
    return result


def _register(odometry: Odometry, frame, index: int, missing: int, prepared_ms: dict, t0: float, result: RunResult) -> np.ndarray:
    """One frame of the run loop: its world pose; into ``result``: the scans ``missing`` before it (coasted
    over), its own coasting (``frame`` an UnusableScan, as prepared_frames gives it) or the guard's
    replacement, and its timings row."""
    odometry.timings_ms.clear()
    for _ in range(missing):  # dropped by the recording: coasted over, no pose of their own
        odometry.coast(f"{missing} scans missing before frame {index} by the timestamps")
    if missing:
        result.missing_scans[int(index)] = missing
    if isinstance(frame, UnusableScan):
        if not result.timings_ms:  # the first scan: no world frame to coast in
            raise frame
        pose = odometry.coast(str(frame))
        result.skipped_scans[int(index)] = odometry.last.skipped
    else:
        pose = odometry.register_frame(frame)
    if odometry.last.replaced:
        result.replaced_steps[int(index)] = odometry.last.replaced
    result.ground_aligned_steps += odometry.last.ground_aligned
    stages = {k: prepared_ms.get(k, 0.0) for k in TIMING_COLUMNS[:4]}  # a skipped scan was read, not prepared
    row = {"frame": int(index), **stages, **{k: odometry.timings_ms.get(k, 0.0) for k in ("encoder", "pose", "refine")}}
    row["total"] = (time.perf_counter() - t0) * 1e3  # wall time per frame (with overlap, less than the stages' sum)
    row["rss_mb"] = resident_mb()
    result.timings_ms.append(row)
    return pose


class _StopRequest:
    requested = False


@contextmanager
def stop_requests():
    """While inside: the first SIGINT / SIGTERM only sets ``.requested`` (the caller finishes the frame in
    hand and stops); a second one raises KeyboardInterrupt. Outside the main thread: never requested;
    signals the process ignores (nohup) stay ignored."""
    stop = _StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def handler(signum, _frame):
        if stop.requested:
            raise KeyboardInterrupt
        stop.requested = True

    # a signal the process was started ignoring (nohup, a background job) stays ignored
    watched = [sig for sig in (signal.SIGINT, signal.SIGTERM) if signal.getsignal(sig) is not signal.SIG_IGN]
    previous = {sig: signal.signal(sig, handler) for sig in watched}
    try:
        yield stop
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def prepared_frames(odometry: Odometry, items: Sequence, read: Callable[[object], Scan], overlap: bool = True):
    """(item, prepared frame, {read, preprocess, pyramid} ms) for each item in order, the scan being
    ``read(item)``; with ``overlap`` the next one is read and prepared in a worker thread while the
    caller registers the current one (a queue of one). A scan with too little in it to register gives
    its UnusableScan in place of the frame (the caller coasts over it)."""

    def prepare(item):
        t0 = time.perf_counter()
        scan = read(item)
        read_ms = (time.perf_counter() - t0) * 1e3
        try:
            frame, timings = odometry.prepare_timed(scan)
        except UnusableScan as unusable:
            return item, unusable, {"read": read_ms}
        return item, frame, {"read": read_ms, **timings}

    if not overlap:
        yield from map(prepare, items)
        return
    with ThreadPoolExecutor(max_workers=1) as pool:
        pending = pool.submit(prepare, items[0])
        for following in [*items[1:], None]:
            current = pending.result()
            if following is not None:
                pending = pool.submit(prepare, following)
            yield current


def _write_run(out_root: Path, r: RunResult, model_dir, threads, odometry: Odometry) -> Path:
    final = new_run_dir(out_root, r.sequence.name)
    with atomic_directory(final) as staging:  # a run folder is complete, or it does not exist
        stamps = r.sequence.stamps(r.frames)
        (staging / "poses_kitti.txt").write_text(format_kitti(r.poses))
        (staging / "poses_tum.txt").write_text(format_tum(r.poses, stamps))
        buf = StringIO()
        writer = csv.DictWriter(buf, fieldnames=["frame", *(f"{c}_ms" for c in TIMING_COLUMNS), "total_ms", "rss_mb"])
        writer.writeheader()
        for row in r.timings_ms:
            rss = f"{row['rss_mb']:.1f}" if row.get("rss_mb") is not None else ""
            writer.writerow({"frame": row["frame"], **{f"{c}_ms": f"{row[c]:.3f}" for c in (*TIMING_COLUMNS, "total")}, "rss_mb": rss})
        (staging / "timings.csv").write_text(buf.getvalue())
        (staging / "metadata.json").write_text(json.dumps(_metadata(r, model_dir, threads, odometry), indent=2) + "\n")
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
        "motion_guard": dataclasses.asdict(post.guard.limits) if post.guard else "off",
        "replaced_steps": {str(k): v for k, v in r.replaced_steps.items()},
        "skipped_scans": {str(k): v for k, v in r.skipped_scans.items()},
        "missing_scans": {str(k): v for k, v in r.missing_scans.items()},
        "metrics": r.metrics,
    }
