"""Per-point time through every reader, its unit and reference instant, deskewing against the simulator's exact
sweep, and skewed recordings that give the unskewed drive's poses."""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from snowlo.runtime.deskew import FAR_INTERVALS as FAR
from snowlo.runtime.deskew import deskew, deskewed, point_times, sweep_motion
from snowlo.runtime.io import Scan, read_scan
from snowlo.runtime.poses import poses_at, read_poses
from snowlo.sim.simulator import SimConfig, Simulator, write_sequence

from .conftest import run_cli


@pytest.fixture(scope="module")
def skewed(tmp_path_factory):
    """A fast drive (18-24 m/s) simulated as the sensor takes it, and the same drive without skew."""
    root = tmp_path_factory.mktemp("skew")
    cfg = SimConfig(frames=12, snow="none", seed=13, speed_range=(18.0, 24.0))
    return write_sequence(root / "skewed", SimConfig(**{**cfg.__dict__, "skew": True})), write_sequence(root / "plain", cfg)


def _times_scan(values, name="scan"):
    rng = np.random.default_rng(0)
    return Scan(rng.normal(0, 10, (len(values), 3)), rng.uniform(0, 1, len(values)), name=name, time=np.asarray(values, float), time_field="t")


@pytest.mark.parametrize(
    "values, unit, interval",
    [
        (np.linspace(0.0, 0.1, 1000), "s", 0.1),
        (np.linspace(0.0, 100.0, 1000), "ms", 0.1),
        (np.linspace(0.0, 1e5, 1000), "us", 0.1),
        (np.linspace(0, 99_990_000, 1000).astype(np.uint32), "ns", 0.1),  # Ouster's t
        (np.linspace(0.0, 1.0, 1000), "fraction of the sweep", 0.1),
        (np.linspace(0.0, 0.05, 1000), "s", 0.05),  # a 20 Hz sensor
        (np.linspace(0.0, 0.03, 1000), "s", 0.1),  # a partial scan: a third of a turn
        (np.linspace(0.0, 0.1, 1000), "s", 0.5),  # key-frames at 2 Hz of a 10 Hz sensor
    ],
    ids=["s", "ms", "us", "ns", "fraction", "20hz", "partial", "keyframes"],
)
def test_the_unit_of_a_time_field_is_found_from_its_span_against_the_frame_interval(values, unit, interval):
    seconds, how = point_times(_times_scan(values), interval)
    assert how.unit == unit and how.clock == "offsets"
    span = {"fraction of the sweep": interval}.get(unit, float(np.ptp(values)) * {"s": 1, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}.get(unit, 1))
    assert np.nanmax(seconds) - np.nanmin(seconds) == pytest.approx(span, rel=1e-6)


def test_clock_times_are_relative_to_the_stamp_where_it_lies_within_the_sweep():
    stamp = 1_700_000_000.25
    seconds, how = point_times(_times_scan(stamp + np.linspace(0.0, 0.1, 500)), 0.1, stamp_s=stamp)  # Hesai: epoch seconds
    assert how.clock == "absolute" and how.reference == "the stamp (time 0)" and np.nanmin(seconds) == pytest.approx(0.0, abs=1e-6)
    ns, how = point_times(_times_scan((stamp + np.linspace(0.0, 0.1, 500)) * 1e9), 0.1, stamp_s=stamp)  # Livox: epoch ns
    assert how.unit == "ns" and how.clock == "absolute" and np.nanmax(ns) == pytest.approx(0.1, abs=1e-5)


@pytest.mark.parametrize(
    "values, stamp, reference, offset",
    [
        (np.linspace(0.0, 0.1, 101), "auto", "the stamp (time 0)", 0.0),  # Ouster: stamp at the start, times after it
        (np.linspace(-0.1, 0.0, 101), "auto", "the stamp (time 0)", 0.0),  # Velodyne: stamp at the end, times before it
        (np.linspace(-0.1, 0.0, 101), "start", "start", -0.1),
        (np.linspace(0.0, 0.1, 101), "end", "end", 0.1),
        (np.linspace(0.0, 0.1, 101), "middle", "middle", 0.05),
        (np.linspace(0.02, 0.12, 101), "auto", "start", 0.02),  # time 0 outside the sweep: its start
    ],
)
def test_the_reference_instant_follows_the_header_stamp_convention(values, stamp, reference, offset):
    seconds, how = point_times(_times_scan(values), 0.1, stamp=stamp)
    assert how.reference == reference and how.offset_s == pytest.approx(offset, abs=1e-9)
    assert seconds[np.argmin(values)] == pytest.approx(values.min() - offset, abs=1e-9)  # relative to the reference


def test_bad_point_times_are_dropped_with_a_warning_and_an_all_bad_scan_is_used_as_it_is():
    values = np.linspace(0.0, 0.1, 1000)
    values[10], values[20] = np.nan, 5.0  # NaN, and far beyond the frame interval
    with pytest.warns(UserWarning, match="2 points with a time that is not finite or outside the sweep; dropped"):
        seconds, _ = point_times(_times_scan(values), 0.1)
    assert np.isnan(seconds[[10, 20]]).all() and np.isfinite(np.delete(seconds, [10, 20])).all()
    scan = _times_scan(np.full(100, np.nan))
    with pytest.warns(UserWarning, match="used without deskewing"):
        assert point_times(scan, 0.1) == (None, None)
    assert point_times(Scan(np.zeros((3, 3)), None), 0.1) == (None, None)  # no time field: as it is, no warning


def test_deskewing_with_the_true_motion_recovers_the_simulators_sweep():
    sim = Simulator(SimConfig(frames=4, snow="none", seed=21, speed_range=(20.0, 20.0), skew=True))
    points, _, times = sim.timed_scan(1)
    start, end = sim.trajectory[1], sim.trajectory[2]
    fraction = times / 0.1  # the simulator's own column poses
    relative = Rotation.from_matrix(start[:3, :3].T @ end[:3, :3]).as_rotvec()
    rotations = start[:3, :3] @ Rotation.from_rotvec(fraction[:, None] * relative).as_matrix()
    world = np.einsum("nij,nj->ni", rotations, points[:, :3].astype(np.float64)) + start[:3, 3] + fraction[:, None] * (end[:3, 3] - start[:3, 3])
    step = np.linalg.inv(start) @ end
    moved = deskew(points[:, :3], times.astype(np.float64), step, 0.1).astype(np.float64) @ start[:3, :3].T + start[:3, 3]
    raw = points[:, :3].astype(np.float64) @ start[:3, :3].T + start[:3, 3]
    assert np.linalg.norm(raw - world, axis=1).max() > 1.5  # 2 m of motion within the scan
    assert np.linalg.norm(moved - world, axis=1).max() < 0.01  # deskewed: within 1 cm of where the points are


def test_the_sweep_motion_is_the_mean_of_the_last_steps():
    a, b = np.eye(4), np.eye(4)
    a[:3, 3], b[:3, 3] = (1.0, 0.0, 0.0), (2.0, 0.0, 0.0)
    b[:3, :3] = Rotation.from_euler("z", 4, degrees=True).as_matrix()
    mean = sweep_motion([a, b])
    assert np.allclose(mean[:3, 3], (1.5, 0.0, 0.0)) and Rotation.from_matrix(mean[:3, :3]).magnitude() == pytest.approx(np.radians(2.0))


def test_every_reader_carries_the_time_field(tmp_path, skewed):
    scan = read_scan(skewed[0] / "velodyne" / "000003.pcd")  # the simulator's skewed PCD: t in seconds
    assert scan.time_field == "t" and 0.0 <= scan.time.min() and scan.time.max() < 0.1
    rows = np.c_[scan.xyz, scan.intensity, scan.time].astype(np.float32)
    np.save(tmp_path / "five.npy", rows)
    assert np.allclose(read_scan(tmp_path / "five.npy").time, scan.time, atol=1e-7)
    names = "".join(f"property float {n}\n" for n in ("x", "y", "z", "intensity", "time"))
    (tmp_path / "a.ply").write_bytes(f"ply\nformat binary_little_endian 1.0\nelement vertex {len(rows)}\n{names}end_header\n".encode() + rows.tobytes())
    ply = read_scan(tmp_path / "a.ply")
    assert ply.time_field == "time" and np.allclose(ply.time, scan.time, atol=1e-7)
    assert read_scan(skewed[1] / "velodyne" / "000003.bin").time is None  # no time field: None


@pytest.mark.parametrize("layout", ["ouster", "velodyne"], ids=["ouster-t-ns", "velodyne-time-s"])
def test_skewed_recordings_give_the_unskewed_drives_poses(exported_small, skewed, tmp_path, layout):
    pytest.importorskip("rosbags")
    from snowlo.sim.recordings import write_recording

    scans = [read_scan(p) for p in sorted((skewed[0] / "velodyne").iterdir())]
    bag = write_recording(tmp_path / "bag", scans, np.arange(len(scans)) / 10, kind="ros2", layout=layout)
    model = exported_small[1]
    plain = run_cli("run", str(model), str(skewed[1]), "--out", str(tmp_path / "plain"), "--json")
    ran = run_cli("run", str(model), str(bag), "--out", str(tmp_path / "bag-runs"), "--json")
    raw = run_cli("run", str(model), str(bag), "--out", str(tmp_path / "raw-runs"), "--json", "--no-deskew")
    assert plain.returncode == ran.returncode == raw.returncode == 0, ran.stderr
    reference = read_poses(tmp_path / "plain" / "latest" / "poses_kitti.txt")  # the unskewed drive, at the scans' starts
    metadata = json.loads((tmp_path / "bag-runs" / "latest" / "metadata.json").read_text())
    assert metadata["deskewing"]["point_times"]["unit"] == ("ns" if layout == "ouster" else "s")
    assert metadata["deskewing"]["scans"] >= len(scans) - 3
    tum = np.loadtxt(tmp_path / "bag-runs" / "latest" / "poses_tum.txt")[:, 0]
    # each deskewed pose is for the middle of its sweep (whichever instant the header stamp names)
    assert np.allclose(tum[1:], np.arange(1, len(scans)) / 10 + 0.05, atol=2e-3)
    error = {}
    for name in ("bag-runs", "raw-runs"):
        poses = read_poses(tmp_path / name / "latest" / "poses_kitti.txt")
        instants = np.loadtxt(tmp_path / name / "latest" / "poses_tum.txt")[:, 0]
        # the unskewed drive at the same instants: its poses are the simulator's sweep starts, 0.1 s apart
        there = poses_at(reference, np.arange(len(scans)) / 10, instants)
        there = np.linalg.inv(there[0]) @ there
        error[name] = np.linalg.norm(poses[:, :3, 3] - there[:, :3, 3], axis=1).max()
    assert error["bag-runs"] < min(0.06, error["raw-runs"]), error  # the stated tolerance: 6 cm over a 40 m drive at 20 m/s


def test_a_skewed_scan_with_a_dropped_time_field_is_used_as_it_is(exported_small, skewed, tmp_path):
    out = run_cli("run", str(exported_small[1]), str(skewed[1]), "--out", str(tmp_path / "runs"), "--json")
    assert out.returncode == 0 and json.loads(out.stdout)["deskewed_scans"] == 0
    assert json.loads((tmp_path / "runs" / "latest" / "metadata.json").read_text())["deskewing"]["point_times"] is None


def test_deskewed_scans_keep_their_other_fields():
    scan = _times_scan(np.linspace(0.0, 0.1, 300))
    seconds, _ = point_times(scan, 0.1)
    step = np.eye(4)
    step[:3, 3] = (2.0, 0.0, 0.0)
    out = deskewed(scan, seconds, step, 0.1)
    assert len(out.xyz) == 300 and np.array_equal(out.intensity, scan.intensity)
    assert np.allclose(out.xyz[-1], scan.xyz[-1] + (2.0 * seconds[-1] / 0.1, 0, 0), atol=0.02)  # the last point moved by nearly the whole step


def test_a_scan_deskewed_again_is_refined_and_ground_aligned_on_its_points_moved_by_the_step_given(exported_small, skewed):
    from snowlo.runtime import Odometry
    from snowlo.runtime.preprocess import ground_plane
    from snowlo.runtime.refine import RefinedStep, refinement_cloud

    odo = Odometry(exported_small[1], deskew_again=True)
    scans = [read_scan(p) for p in sorted((skewed[0] / "velodyne").iterdir())[:2]]
    odo.register(scans[0], 0.0)
    first_step = np.eye(4)
    first_step[0, 3] = 2.0  # 20 m/s forward: the motion the first deskewing used
    current = odo.encode(odo.prepare(scans[1], first_step, 0.1, 0.1))
    chosen = np.eye(4)
    chosen[:3, :3], chosen[0, 3] = Rotation.from_euler("z", 3.0, degrees=True).as_matrix(), 1.6
    odo._refine_deskewed_again(current, RefinedStep(chosen, 1, 1.0), None)
    raw, seconds, interval = current.frame.sweep
    expected = deskewed(raw, seconds, chosen, interval)
    assert not np.allclose(expected.xyz, deskewed(raw, seconds, first_step, interval).xyz, atol=0.05)
    np.testing.assert_allclose(current.frame.ground_plane, ground_plane(expected.xyz, odo.preprocess_config))
    cloud = refinement_cloud(expected.xyz, expected.intensity, odo.refinement, odo.config.mask_ratio if odo.config.use_mask else None)
    np.testing.assert_array_equal(current.frame.refinement_cloud.xyz, cloud.xyz)


@pytest.mark.parametrize(
    "times, what",
    [
        (np.r_[np.linspace(0.0, 0.1, 999), np.inf], "one inf"),
        (np.r_[np.linspace(0.0, 0.1, 997), -np.inf, np.nan, np.inf].astype(np.float32), "float32 -inf, NaN and inf"),
    ],
)
def test_non_finite_times_are_dropped_and_the_rest_deskewed(times, what):
    with pytest.warns(UserWarning, match="not finite or outside the sweep; dropped"):
        seconds, how = point_times(_times_scan(times), 0.1, "middle")
    assert how is not None and how.sweep_s == pytest.approx(0.1, abs=1e-6) and how.offset_s == pytest.approx(0.05, abs=1e-6), what
    assert np.isnan(seconds[~np.isfinite(times)]).all() and np.isfinite(seconds[np.isfinite(times)]).all()


@pytest.mark.parametrize("stamp, offset", [("middle", 0.05), ("end", 0.1), ("start", 0.0)])
@pytest.mark.parametrize("outliers", [[4.0, 4.0, 4.0], [-4.0, 0.5, 30.0]], ids=["4 s after", "before, 0.5 s, 30 s"])
def test_outlier_times_are_dropped_not_taken_as_the_sweep(stamp, offset, outliers):
    times = np.r_[np.linspace(0.0, 0.1, 2000), outliers]
    with pytest.warns(UserWarning, match=f"{len(outliers)} points with a time that is not finite or outside the sweep"):
        seconds, how = point_times(_times_scan(times), 0.1, stamp)
    assert how.sweep_s == pytest.approx(0.1, abs=1e-9) and how.offset_s == pytest.approx(offset, abs=1e-9)
    assert np.isfinite(seconds).sum() == 2000  # only the outliers dropped, not 99.95 % of the scan


@pytest.mark.parametrize(
    "times, what",
    [
        ((1_000_000_000 + np.linspace(0, 100_000, 1000)).astype(np.uint32), "uint32 us since power-on (1000 s)"),
        ((1_700_000_000_250_000_000 + np.linspace(0, 99_000_000, 1000).astype(np.int64)).astype(np.int32), "int32-overflowed absolute ns"),
        (((2**32 - 40_000_000) + np.linspace(0, 99_000_000, 1000).astype(np.int64)) % 2**32, "a uint32 ns clock wrapping mid-sweep"),
        (123_456_789_000 + np.linspace(0, 99_000_000, 1000).astype(np.int64), "int64 ns since power-on (123 s)"),
    ],
)
def test_times_whose_zero_is_far_from_the_stamp_never_move_the_pose_from_it(times, what):
    with pytest.warns(UserWarning, match="from the scan's stamp .* taken as a sweep that starts at the stamp"):
        seconds, how = point_times(_times_scan(times.astype(np.float64)), 0.1, "middle", stamp_s=1_700_000_000.25)
    assert how.sweep_s == pytest.approx(0.1, abs=0.002) and how.offset_s == pytest.approx(how.sweep_s / 2, abs=1e-9), what
    assert np.nanmax(np.abs(seconds)) <= 0.051


@pytest.mark.parametrize("span", [0.5, 10.0, 3.0])
def test_a_float_seconds_field_too_long_for_a_sweep_is_not_read_as_milliseconds(span):
    times = np.linspace(0.0, span, 1000) + 0.123  # fractions: float seconds
    with pytest.warns(UserWarning, match="no sweep of a 0.1 s frame in any unit; used without deskewing"):
        assert point_times(_times_scan(times), 0.1) == (None, None)


_QUANTUM = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}


@settings(max_examples=int(os.environ.get("FUZZ_N", 150)), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_point_times_of_any_dtype_unit_clock_outliers_and_bad_values_keep_the_pose_at_its_stamp(data):
    """Times as drivers write them, against the header stamp: the sweep and the pose's instant are the truth's, or,
    where the field's zero is far from the stamp, the pose sits within the sweep that starts at the stamp."""
    interval, stamp_s = data.draw(st.sampled_from([0.1, 0.05])), 1_700_000_000.25
    sweep = data.draw(st.floats(0.3, 1.0)) * interval
    n = 400
    u = np.sort(np.r_[0.0, sweep, np.random.default_rng(data.draw(st.integers(0, 99))).uniform(0, sweep, n - 2)])  # since the sweep's start
    clock = data.draw(st.sampled_from(["stamp at start", "stamp at end", "absolute", "since power-on", "wrapping uint32 ns", "overflowed int32 ns"]))
    unit = "ns" if "ns" in clock else data.draw(st.sampled_from(["s", "ms", "us", "ns"] if clock != "absolute" else ["s", "ns"]))
    scale = _QUANTUM[unit]
    start = {"stamp at start": 0.0, "stamp at end": -sweep, "absolute": stamp_s, "since power-on": data.draw(st.floats(10.0, 5000.0))}.get(clock)
    if start is None:  # a counter of ns: anywhere in its range, or straddling its wrap
        start = data.draw(st.sampled_from([data.draw(st.floats(0.5, 3.5)), 2**32 * 1e-9 - sweep / 2]))
    values = (start + u) / scale
    integral = unit != "s" and data.draw(st.booleans())
    if integral or "ns" in clock:
        values = np.round(values)
        if clock == "wrapping uint32 ns":
            values = values % 2**32
        elif clock == "overflowed int32 ns":
            values = (values + 2**31) % 2**32 - 2**31
        u = (np.round((start + u) / scale) * scale) - start  # the truth as the field holds it
    dtype = np.float64 if clock == "absolute" or integral or "ns" in clock or unit == "ns" else data.draw(st.sampled_from([np.float32, np.float64]))
    reach = 3.0 if "ns" in clock else 100.0  # a counter's outliers wrap too: within a turn of it they stay apart from the sweep
    outliers = data.draw(st.lists(st.floats(1.0, reach).map(lambda s: s / scale) | st.floats(-reach, -1.0).map(lambda s: s / scale), max_size=4))
    bad = data.draw(st.lists(st.sampled_from([np.nan, np.inf, -np.inf]), max_size=4)) if not integral else []
    outliers = values[0] + np.round(np.asarray(outliers, float))
    if clock == "wrapping uint32 ns":  # a counter's outliers wrap as its times do
        outliers %= 2**32
    elif clock == "overflowed int32 ns":
        outliers = (outliers + 2**31) % 2**32 - 2**31
    times = np.r_[values.astype(dtype).astype(np.float64), outliers, bad]
    stamp = data.draw(st.sampled_from(["start", "end", "middle", "auto"]))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        seconds, how = point_times(_times_scan(times), interval, stamp, stamp_s=stamp_s)
    far = clock in ("since power-on",) or "ns" in clock
    assert how is not None, [str(w.message) for w in caught]
    tol = max(1e-6, scale if integral or "ns" in clock else 0.0) + (1e-7 if dtype == np.float32 else 0.0) * max(1.0, abs(start) / scale)
    assert np.isnan(seconds[n:]).all() and np.isfinite(seconds[:n]).all()  # every injected time dropped, no true one
    assert how.sweep_s == pytest.approx(u[-1] - u[0], abs=2 * tol)
    assert abs(how.offset_s) <= FAR * interval + 1e-9  # the pose's instant stays near its stamp
    zero_at = 0.0 if far and any("taken as a sweep that starts at the stamp" in str(w.message) for w in caught) else None
    if clock in ("stamp at start", "stamp at end", "absolute") or zero_at is not None:
        sweep_start = {"stamp at start": 0.0, "stamp at end": -sweep, "absolute": 0.0}.get(clock, 0.0)
        span = u[-1] - u[0]
        auto = 0.0 if clock != "stamp at end" or zero_at is not None else span
        reference = {"start": 0.0, "end": span, "middle": span / 2, "auto": auto}[stamp]
        assert how.offset_s == pytest.approx(sweep_start + reference, abs=2 * tol)
        assert np.allclose(seconds[:n], (u - u[0]) - reference, atol=2 * tol)


def test_on_a_skewed_drive_the_overlapped_and_sequential_loops_and_the_fleet_give_the_same_poses(exported_small, skewed, tmp_path):
    """The overlapped loop prepares a scan with point times only once the step before it is known, so it deskews by
    the same motion as the sequential loop; the fleet's task (``run_one``, as a Ray worker runs it) gives them too."""
    from snowlo.evaluation.fleet import FleetOptions, packed_model, run_one
    from snowlo.runtime.pipeline import RunOptions, run_sequence

    model = exported_small[1]
    runs = {overlap: run_sequence(model, skewed[0], tmp_path / f"overlap-{overlap}", options=RunOptions(overlap=overlap)) for overlap in (True, False)}
    assert runs[True].deskewed_scans == runs[False].deskewed_scans == len(runs[True].frames) - 2  # every scan once a step is known
    assert np.array_equal(runs[True].poses, runs[False].poses)
    tum = (runs[False].run_dir / "poses_tum.txt").read_text()
    assert (runs[True].run_dir / "poses_tum.txt").read_text() == tum
    for threads in (1, 2):  # a task of one CPU runs sequentially, of two overlapped
        done = run_one(packed_model(model), str(skewed[0]), str(tmp_path / f"fleet-{threads}"), "new", "skewed", FleetOptions(threads=threads), None)
        assert done["status"] == "done" and (Path(done["run_dir"]) / "poses_tum.txt").read_text() == tum
