"""``snowlo run``: a sequence of scans in, poses, timings and (with ground truth) metrics out.

Results go to a new run folder under ``out_root`` that never replaces an earlier one. The folder is
written under a hidden temporary name and renamed when complete; ``latest`` then points at it.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import closing, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .errors import UsageError
from .files import writable_folder
from .io import Scan, ScanError
from .metrics import evaluate_trajectory
from .odometry import DEFAULT_INTERVAL_S, Odometry
from .options import DeploymentOptions
from .poses import poses_at, truth_at_instants
from .preprocess import PreprocessError, UnusableScan
from .process import resident_mb, stop_requests
from .realtime import ReplayClock
from .run_folder import TIMING_COLUMNS, PoseJournal, RunResult, RunWriteError, write_run
from .run_mcap import RunRecording, check_mcap_output
from .sources import open_sequence
from .sources.sequence import FRAME_RATE_RANGE_HZ
from .threads import SINGLE_THREADED_BLAS
from .world_map import WorldMap, check_map_output


@dataclass(frozen=True)
class RunOptions:
    """What a run reads and how, beside the deployment: threads, which scans, the topic, the frame rate."""

    threads: int | None = None  # onnxruntime intra-op threads (None: all cores)
    start: int = 0  # the first scan
    max_frames: int | None = None
    topic: str | None = None  # the PointCloud2 topic of a recording with several
    rate_hz: float | None = None  # the frame rate of data without timestamps (instead of 10 Hz)
    overlap: bool = True  # read and prepare scan t + 1 in a second thread while scan t's graphs run
    mcap: Path | None = None  # also write the run as this MCAP file (run_mcap.py): odometry, /tf, the scans as the network saw them
    map: Path | None = None  # also write the registered scans, voxelised, as this PLY or PCD file (world_map.py)
    map_voxel_m: float = 0.2  # the map's voxel size
    map_points: int = 2_000_000  # at most this many voxels (~150 MB): the map's memory stays bounded on a long drive
    realtime: bool = False  # replay the scans at their own rate and take the newest when the previous is done (realtime.py)
    realtime_speed: float = 1.0  # the replay's rate against the recording's own


def run_sequence(
    model_dir: str | Path,
    data: str | Path,
    out_root: str | Path = "runs",
    deployment: DeploymentOptions = DeploymentOptions(),
    options: RunOptions = RunOptions(),
    on_frame: Callable[[int, int], None] | None = None,
    odometry: Odometry | None = None,
) -> RunResult:
    """Odometry over ``data`` (DeploymentOptions ``deployment``) into a new run folder under ``out_root``.

    SIGINT or SIGTERM (Ctrl-C, a service stop) ends the run after the frame in hand: the frames done
    are written as a complete run folder marked ``"interrupted": true`` in metadata.json, and
    ``latest`` is left where it was; after the last frame the run is written as it is. A second signal
    stops at once, writing nothing.

    A scan that cannot be read after the first (a damaged file, a recording cut short mid-message)
    ends the run the same way, as does a malformed one (negative intensities): the frames before it are
    written, ``stopped_by`` says why. A scan that
    is read but has too little in it to register (preprocess.UnusableScan: a blocked sensor, a dropped
    packet) is coasted over at constant velocity (Odometry.coast) and listed in ``skipped_scans``;
    only the first scan must be usable (it defines the world frame). Scans missing by the timestamps (a
    recording that dropped messages: ScanSequence.missing_scans) are coasted over alike, without a pose of
    their own, so that the step after the gap starts from the motion of the whole gap and the motion guard
    judges it as one step (``missing_scans``).

    ``deployment``: what runs around the network (options.py); ``odometry``: one made already (its own
    deployment). The motion guard's limits are scaled to the frame rate of the sequence's timestamps."""
    writable_folder(out_root)  # before any work: a run's poses are never lost to an unwritable --out
    if options.mcap is not None:
        check_mcap_output(Path(options.mcap))
    if options.map is not None:
        check_map_output(Path(options.map), options.map_voxel_m, options.map_points)
    sequence = open_sequence(data, options.topic)
    rate_hz, start, max_frames, threads = options.rate_hz, options.start, options.max_frames, options.threads
    if rate_hz is not None:
        if sequence.times is not None:
            raise UsageError(f"--rate: {data} has timestamps ({sequence.timestamp_source}, {sequence.frame_rate_hz:.3g} Hz); --rate is for data without them")
        low, high = FRAME_RATE_RANGE_HZ
        if not low <= rate_hz <= high:  # NaN fails it too
            raise UsageError(f"--rate {rate_hz:g}: a sensor's frame rate in Hz, {low:g} to {high:g}")
        sequence.times, sequence.times_from = np.arange(len(sequence)) / rate_hz, f"frame index / {rate_hz:g} Hz (--rate)"
    count = len(sequence)
    if not 0 <= start < count:
        raise UsageError(f"--start {start} is outside the {count} scans of {data}")
    stop = count if max_frames is None else min(count, start + max_frames)
    frames = np.arange(start, stop)
    if odometry is None:
        odometry = deployment.odometry(model_dir, sequence.frame_rate_hz, threads)
    result = RunResult(
        Path(), sequence, frames, np.empty((0, 4, 4)), platform=odometry.platform.name, realtime=options.realtime
    )  # filled in frame by frame (_register)
    missing = sequence.missing_scans(frames)
    lidar_poses = []
    t_start = time.perf_counter()
    t0 = time.perf_counter()
    clock = ReplayClock(sequence.stamps(frames), options.realtime_speed) if options.realtime else None
    scans = prepared_frames(odometry, frames, sequence.read, options.overlap, sequence, clock)
    stopped_by = None
    journal = PoseJournal(Path(out_root), sequence.name)  # each pose on disk as its frame finishes
    recording = RunRecording(options.mcap) if options.mcap is not None else None
    world_map = WorldMap(options.map_voxel_m, options.map_points) if options.map is not None else None

    def publish(index: int, pose: np.ndarray, cloud=(None, None)) -> None:  # one scan's pose out: the journal, the MCAP file, the map
        lidar_poses.append(pose)
        stamp = float(result.pose_stamps([index])[0])
        journal.add(sequence.to_gt_frame(pose[None])[0], stamp)
        if recording is not None:  # the sensor's own frame: odom -> sensor
            recording.add(stamp, pose, *cloud)
        if world_map is not None and cloud[0] is not None:
            world_map.add(pose, *cloud)

    with stop_requests() as signals, _discarded_on_error(journal, recording):  # until the run folder is written: a signal then only ends the loop
        with closing(scans), SINGLE_THREADED_BLAS:  # for the preparing thread too (threads.py)
            try:
                for index, frame, prepared_ms in scans:
                    position = int(index) - start
                    passed = frames[len(lidar_poses) : position]  # --realtime: delivered while the frame before was in hand
                    pose = _register(odometry, frame, index, int(missing[len(lidar_poses) : position + 1].sum()), len(passed), prepared_ms, t0, result)
                    if clock is not None:
                        result.latency_ms.append((time.perf_counter() - clock.delivered_at(position)) * 1e3)
                    if len(passed):  # their poses between the two processed ones, by their stamps
                        result.passed_scans += [int(f) for f in passed]
                        around = result.pose_stamps([frames[len(lidar_poses) - 1], index])
                        for scan_index, between in zip(passed, poses_at(np.stack([lidar_poses[-1], pose]), around, result.pose_stamps(passed))):
                            publish(int(scan_index), between)
                    publish(int(index), pose, (None, None) if isinstance(frame, UnusableScan) else (frame.xyz, frame.intensity))  # as the network saw it
                    t0 = time.perf_counter()
                    if on_frame:
                        on_frame(len(lidar_poses), len(frames))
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
        if sequence.gt_poses is not None:  # held against the truth at each pose's own instant (deskewing's reference)
            truth = truth_at_instants(sequence.gt_poses, sequence.stamps(np.arange(len(sequence))), frames, result.stamp_offsets(frames))
            result.metrics = evaluate_trajectory(truth, poses).to_dict()
        result.run_dir = write_run(Path(out_root), result, model_dir, threads, odometry, journal)
        if recording is not None:
            result.mcap = recording.finish()
        if world_map is not None:
            result.map, result.map_points, result.map_full = world_map.write(Path(options.map)), len(world_map), world_map.full
    return result


@contextmanager
def _discarded_on_error(journal: PoseJournal, recording: RunRecording | None):
    """The journal and the MCAP file removed where the run ends with no run folder to write (the first scan unusable,
    a second signal); a failure of the final write keeps the journal (write_run says where)."""
    try:
        yield
    except BaseException as exc:
        if recording is not None:
            recording.discard()
        if not isinstance(exc, RunWriteError):
            journal.discard()
        raise


def _register(odometry: Odometry, frame, index: int, missing: int, passed: int, prepared_ms: dict, t0: float, result: RunResult) -> np.ndarray:
    """One frame of the run loop: its world pose; into ``result``: the scans ``missing`` before it and those ``passed``
    over (--realtime; both coasted over), its own coasting (``frame`` an UnusableScan, as prepared_frames gives it) or
    the guard's replacement, and its timings row."""
    odometry.timings_ms.clear()
    for _ in range(missing):  # dropped by the recording: coasted over, no pose of their own
        odometry.coast(f"{missing} scans missing before frame {index} by the timestamps")
    for _ in range(passed):  # the step after spans them; their poses are interpolated once it is known
        odometry.coast("passed over to keep up with the sensor (--realtime)")
    if missing:
        result.missing_scans[int(index)] = missing
    if isinstance(frame, UnusableScan):
        if not result.timings_ms:  # the first scan: no world frame to coast in
            raise frame
        pose = odometry.coast(str(frame))
        result.skipped_scans[int(index)] = odometry.last.skipped
    else:
        pose = odometry.register_frame(frame)
        result.deskewed_scans += frame.deskewed
        if frame.point_times is not None:  # its pose is for its reference instant
            result.point_times = result.point_times or frame.point_times.to_dict()
            if frame.point_times.offset_s:
                result.stamp_offsets_s[int(index)] = frame.point_times.offset_s
    if odometry.last.start_won:
        result.starts_won[odometry.last.start_won] = result.starts_won.get(odometry.last.start_won, 0) + 1
    if odometry.last.replaced:
        result.replaced_steps[int(index)] = odometry.last.replaced
    if odometry.last.overruled:
        result.overruled_steps[int(index)] = odometry.last.overruled
    result.ground_aligned_steps += odometry.last.ground_aligned
    if odometry.last.ground_skipped:
        result.ground_skipped[int(index)] = odometry.last.ground_skipped
    stages = {k: prepared_ms.get(k, 0.0) for k in TIMING_COLUMNS[:5]}  # a skipped scan was read, not prepared
    row = {"frame": int(index), **stages, **{k: odometry.timings_ms.get(k, 0.0) for k in ("encoder", "pose", "refine")}}
    row["total"] = (time.perf_counter() - t0) * 1e3  # wall time per frame (with overlap, less than the stages' sum)
    row["rss_mb"] = resident_mb()
    result.timings_ms.append(row)
    return pose


def prepared_frames(odometry: Odometry, items: Sequence, read: Callable[[object], Scan], overlap: bool = True, sequence=None, clock: ReplayClock | None = None):
    """(item, prepared frame, {read, deskew, preprocess, pyramid} ms) for each item in order, the scan being
    ``read(item)`` and deskewed by the latest step known (``sequence``: its stamps give each scan's interval); with
    ``overlap`` the next one is read, and prepared, in a worker thread while the caller registers the current one (a
    queue of one). A scan that deskewing moves (it has point times) is prepared only when it is next, by the motion
    that includes the step just registered: the overlapped loop gives the sequential loop's poses. A scan with too
    little in it to register gives its UnusableScan in place of the frame. With a ``clock`` (realtime.py) the item
    taken after each is the newest the clock has delivered when its read starts: the items between are passed over."""
    stamps = sequence.stamps(np.asarray(items)) if sequence is not None and len(items) else None
    rate = sequence.frame_rate_hz if sequence is not None else None
    typical = 1.0 / rate if rate else DEFAULT_INTERVAL_S
    following = clock.next_position if clock is not None else lambda position: position + 1

    def fetch(position):
        t0 = time.perf_counter()
        return read(items[position]), {"read": (time.perf_counter() - t0) * 1e3}

    def prepare(position, scan, timings, motion):
        interval = float(stamps[position] - stamps[position - 1]) if stamps is not None and position > 0 else typical
        stamp = float(stamps[position]) if stamps is not None else None
        try:
            frame, prepared = odometry.prepare_timed(scan, motion, interval if interval > 0 else typical, stamp)
        except UnusableScan as unusable:
            return items[position], unusable, timings
        return items[position], frame, {**timings, **prepared}

    def ahead(after):  # in the worker: which scan comes next, its read, and its preparation where no step can change it
        position = following(after)
        scan, timings = fetch(position)
        return position, ReadAhead(scan, timings) if odometry.deskew and scan.time is not None else prepare(position, scan, timings, None)

    position = -1
    if not overlap:
        while position + 1 < len(items):
            position = following(position)
            yield prepare(position, *fetch(position), odometry.deskew_motion())
        return
    with ThreadPoolExecutor(max_workers=1) as pool:
        pending = pool.submit(ahead, position) if len(items) else None
        while pending is not None:
            position, current = pending.result()
            pending = pool.submit(ahead, position) if position + 1 < len(items) else None
            if isinstance(current, ReadAhead):  # prepared now, by the motion of every step registered so far
                current = prepare(position, *current, odometry.deskew_motion())
            yield current


class ReadAhead(NamedTuple):
    """A scan read ahead whose preparation waits for the step before it (deskewing moves it by that step)."""

    scan: Scan
    timings: dict
