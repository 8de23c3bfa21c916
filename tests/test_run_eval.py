"""``snowlo run`` / ``eval`` / ``snow`` as a user runs them on a simulated folder of scans."""

from __future__ import annotations

import json
import os
import shutil
import signal

import numpy as np
import pytest

from snowlo.runtime.config import ModelConfig
from snowlo.runtime.options import DeploymentOptions
from snowlo.runtime.poses import format_kitti, read_poses
from snowlo.sim.simulator import SimConfig, write_sequence

from .conftest import run_cli as run


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    return write_sequence(tmp_path_factory.mktemp("seq") / "snowy", SimConfig(frames=6, snow="heavy", seed=21))


def test_run_writes_a_new_run_folder_each_time(sequence, exported_small, tmp_path):
    _, model_dir = exported_small
    out = tmp_path / "runs"
    first = run("run", str(model_dir), str(sequence), "--out", str(out), "--threads", "1", "--json")
    assert first.returncode == 0, first.stderr
    summary = json.loads(first.stdout)
    run_dir = out / summary["run_dir"].split("/")[-1]
    assert summary["frames"] == 6 and set(summary["metrics"]) == {"t_rel_percent", "r_rel_deg_per_100m", "ate_m", "segments"}
    # a 6-frame path is far under 100 m: run and eval use the same short segments, and give the same numbers
    assert "under 100 m" in summary["metrics"]["segments"] and np.isfinite(summary["metrics"]["t_rel_percent"])
    evaluated = run("eval", str(sequence / "poses.txt"), str(run_dir / "poses_kitti.txt"), "--json")
    assert evaluated.returncode == 0, evaluated.stderr
    evaluated = json.loads(evaluated.stdout)  # from the poses as written (9 significant digits)
    assert evaluated.pop("frames") == 6 and evaluated.pop("segments") == summary["metrics"].pop("segments")
    # 10 digits per pose; r_rel uses the KITTI devkit's arccos, whose slope near a zero rotation error
    # turns the rounding into ~1e-3 deg / 100 m on a path of a few metres
    r_rel = evaluated.pop("r_rel_deg_per_100m"), summary["metrics"].pop("r_rel_deg_per_100m")
    assert evaluated == pytest.approx(summary["metrics"], rel=1e-4) and r_rel[0] == pytest.approx(r_rel[1], abs=1e-2)
    kitti = (run_dir / "poses_kitti.txt").read_text().splitlines()
    assert len(kitti) == 6 and all(len(line.split()) == 12 for line in kitti)
    np.testing.assert_allclose(read_poses(run_dir / "poses_kitti.txt")[0], np.eye(4), atol=1e-9)
    tum = [line.split() for line in (run_dir / "poses_tum.txt").read_text().splitlines()]
    assert all(len(r) == 8 for r in tum) and [float(r[0]) for r in tum] == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4, 0.5])
    header = (run_dir / "timings.csv").read_text().splitlines()[0]
    assert header == "frame,read_ms,deskew_ms,preprocess_ms,pyramid_ms,refine_cloud_ms,encoder_ms,pose_ms,refine_ms,total_ms,rss_mb"
    rss = [float(line.split(",")[-1]) for line in (run_dir / "timings.csv").read_text().splitlines()[1:]]
    meta = json.loads((run_dir / "metadata.json").read_text())
    assert len(rss) == 6 and all(50 < r <= meta["peak_rss_mb"] + 1 for r in rss)  # resident memory after each frame, MB
    assert meta["timestamps"] == "times.txt" and meta["ground_truth"].endswith("poses.txt")
    # with the refinement on, the ground alignment's gate is the tight one (ground.py: after_refinement)
    assert meta["ground_alignment"]["max_rotation_deg"] == 0.1 and meta["motion_guard"]["max_translation_m"] == 5.0
    assert meta["refinement"]["kernel_m"] == 0.3 and meta["refinement"]["range_m"] == 60.0 and meta["refinement"]["starts"] == "both"
    assert 0 <= meta["ground_aligned_steps"] <= 5 and summary["ground_aligned_steps"] == meta["ground_aligned_steps"]
    assert set(meta["replaced_steps"]) <= {str(i) for i in range(1, 6)}
    assert (out / "latest").resolve() == run_dir.resolve()
    second = run("run", str(model_dir), str(sequence), "--out", str(out), "--max-frames", "3", "--start", "2")
    assert second.returncode == 0, second.stderr
    runs = sorted(p for p in out.iterdir() if not p.name.startswith(".") and p.name != "latest")
    assert len(runs) == 2 and (run_dir / "poses_kitti.txt").read_text().splitlines() == kitti  # the first run is untouched
    assert "frames/s" in second.stdout and "t_rel" in second.stdout
    assert not list(out.glob(".*partial"))


def test_run_switches_off_the_deployment_steps(sequence, exported_small, tmp_path):
    _, model_dir = exported_small
    out = tmp_path / "runs"
    options = ("--max-frames", "3", "--no-guard", "--no-ground-alignment", "--no-refine", "--json")
    plain = run("run", str(model_dir), str(sequence), "--out", str(out), *options)
    assert plain.returncode == 0, plain.stderr
    meta = json.loads((out / "latest" / "metadata.json").read_text())
    assert meta["ground_alignment"] == "off" and meta["motion_guard"] == "off" and meta["refinement"] == "off"
    rows = [line.split(",") for line in (out / "latest" / "timings.csv").read_text().splitlines()[1:]]
    assert [float(r[8]) for r in rows] == [0.0, 0.0, 0.0]  # no refinement: no time in it
    assert all(float(r[5]) < 1.0 for r in rows)  # and no refinement cloud built
    assert meta["ground_aligned_steps"] == 0 and meta["replaced_steps"] == {}


def test_run_without_times_txt_uses_10_hz_and_says_so(sequence, exported_small, tmp_path):
    _, model_dir = exported_small
    data = tmp_path / "plain"
    shutil.copytree(sequence / "velodyne", data)
    result = run("run", str(model_dir), str(data), "--out", str(tmp_path / "runs"), "--max-frames", "3", "--json")
    assert result.returncode == 0, result.stderr
    run_dir = tmp_path / "runs" / "latest"
    meta = json.loads((run_dir / "metadata.json").read_text())
    assert meta["timestamps"].startswith("frame index / 10 Hz") and meta["frame_rate_hz"] is None
    assert meta["motion_guard"]["max_translation_m"] == 5.0  # the 10 Hz limits, as the notice says
    assert "no timestamps" in result.stderr and "motion guard's limits assume 10 Hz" in result.stderr
    assert json.loads(result.stdout)["metrics"] is None
    # --rate says what the data does not: key-frames at 2 Hz move five times as far per scan
    result = run("run", str(model_dir), str(data), "--out", str(tmp_path / "runs2"), "--max-frames", "3", "--rate", "2", "--json")
    assert result.returncode == 0, result.stderr
    meta = json.loads((tmp_path / "runs2" / "latest" / "metadata.json").read_text())
    assert meta["timestamps"] == "frame index / 2 Hz (--rate)" and meta["frame_rate_hz"] == pytest.approx(2.0)
    assert meta["motion_guard"]["max_translation_m"] == pytest.approx(25.0) and "no timestamps" not in result.stderr
    refused = run("run", str(model_dir), str(sequence), "--out", str(tmp_path / "runs3"), "--rate", "2")
    assert refused.returncode == 2 and "--rate is for data without them" in refused.stderr and "Traceback" not in refused.stderr


def test_run_bad_inputs_exit_2(exported_small, tmp_path, sequence):
    _, model_dir = exported_small
    empty = tmp_path / "empty"
    empty.mkdir()
    out = run("run", str(model_dir), str(empty), "--out", str(tmp_path / "runs"))
    assert out.returncode == 2 and "no scans found" in out.stderr and "Traceback" not in out.stderr
    mixed = tmp_path / "mixed"
    shutil.copytree(sequence / "velodyne", mixed)
    (mixed / "000003.bin").write_bytes(b"\0" * 20)
    out = run("run", str(model_dir), str(mixed), "--out", str(tmp_path / "runs"))
    assert out.returncode == 2 and "000003.bin: size 20 bytes is not a multiple of 16" in out.stderr
    short_gt = tmp_path / "shortgt"
    shutil.copytree(sequence, short_gt)
    (short_gt / "poses.txt").write_text("\n".join((short_gt / "poses.txt").read_text().splitlines()[:4]) + "\n")
    out = run("run", str(model_dir), str(short_gt), "--out", str(tmp_path / "runs"))
    assert out.returncode == 2 and "poses.txt: 4 ground-truth poses for 6 scans" in out.stderr
    assert not (tmp_path / "runs").exists() or not any(p for p in (tmp_path / "runs").iterdir() if p.name != "latest")


def test_eval_metrics_plot_and_mismatched_counts(tmp_path, sequence):
    gt = read_poses(sequence / "poses.txt")
    est = gt.copy()
    est[:, 0, 3] *= 1.05
    (tmp_path / "est.txt").write_text(format_kitti(est))
    plot = tmp_path / "traj.png"
    out = run("eval", str(sequence / "poses.txt"), str(tmp_path / "est.txt"), "--plot", str(plot), "--json")
    assert out.returncode == 0, out.stderr
    metrics = json.loads(out.stdout)
    assert metrics["ate_m"] > 0 and metrics["frames"] == 6
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and plot.stat().st_size > 10000
    again = run("eval", str(sequence / "poses.txt"), str(tmp_path / "est.txt"), "--plot", str(plot))
    assert again.returncode == 2 and "already exists" in again.stderr
    (tmp_path / "short.txt").write_text(format_kitti(est[:4]))
    out = run("eval", str(sequence / "poses.txt"), str(tmp_path / "short.txt"))
    assert out.returncode == 2 and "short.txt: 4 poses, but the ground truth" in out.stderr


def test_snow_command_reports_the_filters(sequence):
    out = run("snow", str(sequence), "--frames", "2", "--json")
    assert out.returncode == 0, out.stderr
    results = json.loads(out.stdout)
    assert set(results) >= {"mask 0.01 (paper)", "DROR", "DSOR"}
    mask = results["mask 0.01 (paper)"]
    assert mask["precision"] > 0.9 and mask["recall"] > 0.9  # snow is 0..2 of 255, the threshold 2.55
    assert mask["ms_per_frame"] < results["DROR"]["ms_per_frame"]


def test_parity_on_scans_of_a_folder(sequence, exported_small):
    ckpt, model_dir = exported_small
    out = run("parity", str(ckpt), str(model_dir), "--data", str(sequence), "--frames", "3")
    assert out.returncode == 0, out.stdout + out.stderr
    assert "over 2 pairs" in out.stdout and "PARITY OK" in out.stdout


def test_overlapped_preparation_gives_the_sequential_poses(sequence, exported_small, tmp_path):
    # the next scan is read and prepared in a second thread while the graphs run: the same poses
    from snowlo.runtime.pipeline import RunOptions, run_sequence

    _, model_dir = exported_small
    results = [run_sequence(model_dir, sequence, tmp_path / name, options=RunOptions(overlap=overlap)) for name, overlap in (("seq", False), ("overlap", True))]
    assert np.array_equal(results[0].poses, results[1].poses)
    assert results[0].replaced_steps == results[1].replaced_steps
    assert [row["frame"] for row in results[1].timings_ms] == list(range(6))


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_ends_the_run_with_a_complete_folder_of_the_frames_done(sequence, exported_small, tmp_path, signum):
    from snowlo.runtime.pipeline import RunOptions, run_sequence

    _, model_dir = exported_small
    out = tmp_path / "runs"
    run_sequence(model_dir, sequence, out, options=RunOptions(max_frames=2))  # an earlier, complete run: latest points at it
    before = (out / "latest").resolve()
    stop_after_three = lambda done, total: os.kill(os.getpid(), signum) if done == 3 else None  # noqa: E731
    outer = signal.signal(signum, signal.default_int_handler if signum == signal.SIGINT else signal.SIG_DFL)  # as in a terminal
    try:
        result = run_sequence(model_dir, sequence, out, on_frame=stop_after_three)
        restored = signal.getsignal(signum)
    finally:
        signal.signal(signum, outer)
    assert result.interrupted and len(result.frames) == 3
    meta = json.loads((result.run_dir / "metadata.json").read_text())
    assert meta["interrupted"] is True and meta["frames"] == [0, 2]
    assert len((result.run_dir / "poses_kitti.txt").read_text().splitlines()) == 3
    assert (out / "latest").resolve() == before  # latest never points at the interrupted run
    assert not list(out.glob(".*partial"))
    assert restored in (signal.default_int_handler, signal.SIG_DFL)  # the handler the run found is back


def test_an_ignored_sigint_stays_ignored(sequence, exported_small, tmp_path):
    # started under nohup or as a background job: SIGINT is ignored, and the run does not take it up
    from snowlo.runtime.pipeline import RunOptions, run_sequence

    _, model_dir = exported_small
    outer = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        signal_each_frame = lambda done, total: os.kill(os.getpid(), signal.SIGINT)  # noqa: E731
        result = run_sequence(model_dir, sequence, tmp_path / "runs", options=RunOptions(max_frames=3), on_frame=signal_each_frame)
        assert not result.interrupted and len(result.frames) == 3 and signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, outer)


def test_the_bench_times_each_method_in_turn_with_the_others():
    from snowlo.evaluation.bench import interleaved_medians

    calls = []
    passes = {name: (lambda name=name: calls.append(name) or [float(len(calls)), 0.0]) for name in "abc"}
    medians = interleaved_medians(passes, repeat=8, rounds=3)
    assert "".join(calls) == "abcbcacababc"  # 4 rounds (8 frames each), the order rotated every round
    assert medians == {name: float(np.median([v for i, c in enumerate(calls) for v in (i + 1.0, 0.0) if c == name])) for name in "abc"}


def test_bench_times_the_same_graphs_at_other_point_counts_and_the_scan_sources(sequence, exported_small):
    _, model_dir = exported_small
    scaled = run("bench", "points", "256,1024", "--model-dir", str(model_dir), "--data", str(sequence), "--scans", "3", "--repeat", "1", "--json")
    assert scaled.returncode == 0, scaled.stderr
    rows = json.loads(scaled.stdout)
    assert set(rows) == {"256", "1024"} and all(r["overlapped_ms"] > 0 and r["peak_rss_mb"] > 50 for r in rows.values())
    bad = run("bench", "points", "many", "--model-dir", str(model_dir))
    assert bad.returncode == 2 and "expected point counts" in bad.stderr
    pytest.importorskip("rosbags")
    read = run("bench", "sources", "--data", str(sequence), "--scans", "3", "--repeat", "1", "--json")
    assert read.returncode == 0, read.stderr
    rates = json.loads(read.stdout)
    assert set(rates) == {"KITTI folder (.bin)", "ROS 1 bag", "ROS 2 bag (sqlite3)", "MCAP file"} and all(r["scans_per_s"] > 0 for r in rates.values())


def test_bench_profile_counts_the_graphs_macs_and_names_their_top_ops(sequence, exported_small):
    _, model_dir = exported_small
    cfg = ModelConfig.small()
    out = run("bench", "stages", "--model-dir", str(model_dir), "--data", str(sequence), "--scans", "3", "--repeat", "1", "--no-torch", "--profile", "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    graphs = {g["graph"]: g for g in report["graphs"]}
    assert set(graphs) == {"encoder", "flow_head0", "flow_head1", "flow_head2", "flow_head3"}
    assert report["gemm_peak_gflops"] > 1
    n0, width = cfg.points_per_level[0], cfg.nonlocal_width
    assert graphs["encoder"]["macs"] > n0 * n0 * 2 * width  # at least the l0 attention's Q K^T and A V
    assert all(g["ms"] > 0 and g["macs"] > 0 and g["top_ops"] for g in graphs.values())
    assert all(0 < sum(o["share"] for o in g["top_ops"]) <= 1 + 1e-9 for g in graphs.values())
    local_map = [ms for name, ms in report["median_ms"].items() if name.startswith("local map: 3 scans")]  # the streaming run's map
    assert len(local_map) == 1 and local_map[0] > 0


def test_graph_profile_counts_the_macs_of_a_known_product():
    # an independent reference: one MatMul and one Gemm of shapes chosen here
    import onnxruntime as ort
    from onnx import TensorProto, helper

    from snowlo.evaluation.graph_cost import profile_graph

    a = helper.make_tensor_value_info("a", TensorProto.FLOAT, [3, 40, 16])
    b = helper.make_tensor_value_info("b", TensorProto.FLOAT, [3, 16, 24])
    c = helper.make_tensor_value_info("c", TensorProto.FLOAT, [50, 24])
    w = helper.make_tensor("w", TensorProto.FLOAT, [24, 8], np.ones(24 * 8, np.float32))
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, None)
    z = helper.make_tensor_value_info("z", TensorProto.FLOAT, None)
    nodes = [helper.make_node("MatMul", ["a", "b"], ["y"]), helper.make_node("Gemm", ["c", "w"], ["z"])]
    model = helper.make_model(helper.make_graph(nodes, "g", [a, b, c], [y, z], [w]), opset_imports=[helper.make_opsetid("", 18)])
    feeds = {"a": np.ones((3, 40, 16), np.float32), "b": np.ones((3, 16, 24), np.float32), "c": np.ones((50, 24), np.float32)}
    profile = profile_graph("known", model.SerializeToString(), feeds, ort.SessionOptions(), runs=2)
    assert profile.macs == 3 * 40 * 16 * 24 + 50 * 24 * 8
    assert {op for op, _, _ in profile.top_ops()} <= {"MatMul", "Gemm"} and profile.ms_per_run > 0


def test_every_row_of_the_accuracy_report_runs_and_the_replayed_rows_match_their_streamed_twins(sequence, exported_small):
    """compare_methods runs each report row (streamed or replayed) on real scans; a replayed row equals
    streaming the same settings (the replay takes the gate that an unrefined step gets)."""
    from snowlo.evaluation.methods import REPORT_METHODS, compare_methods
    from snowlo.runtime.motion_guard import MotionLimits
    from snowlo.runtime.odometry import Odometry
    from snowlo.runtime.sources import open_sequence

    _, model_dir = exported_small
    methods = tuple(m for m in REPORT_METHODS if m != "KISS-ICP")  # an optional peer
    _, results, _ = compare_methods(model_dir, sequence, threads=1, methods=methods)
    assert set(results) == set(methods) and all(np.isfinite(r.poses).all() for r in results.values())
    deployed_level = DeploymentOptions(refinement=None).network_at(10.0)[0]  # the simulated drive's 10 Hz, no refinement: the whole network
    streamed = Odometry(model_dir, threads=1, motion_limits=None, constant_velocity_prior=False, refinement=None, finest_level=deployed_level)
    seq = open_sequence(sequence)
    poses = np.stack([streamed.register(seq.read(i)) for i in range(len(seq))])
    np.testing.assert_allclose(results["network + ground alignment"].poses, poses, atol=1e-9)
    assert MotionLimits.for_frame_rate(seq.frame_rate_hz) == MotionLimits()  # 10 Hz: the replay's guard is the default


def _with_scan_cut(sequence, folder, index: int, points: int):
    """A copy of the sequence whose scan ``index`` keeps only its first ``points`` points (a dropped packet)."""
    shutil.copytree(sequence, folder)
    scan = folder / "velodyne" / f"{index:06d}.bin"
    scan.write_bytes(np.fromfile(scan, np.float32).reshape(-1, 4)[:points].tobytes())
    return folder


def test_a_scan_with_too_little_to_register_is_coasted_over(sequence, exported_small, tmp_path):
    # a blocked sensor or a dropped packet mid-drive: its pose is the previous step again, the next scan
    # pairs with the last usable one, and the rest of the drive is as accurate as without the gap
    from snowlo.runtime.motion_guard import MotionLimits
    from snowlo.runtime.odometry import Odometry
    from snowlo.runtime.pipeline import run_sequence
    from snowlo.runtime.sources import open_sequence

    _, model_dir = exported_small
    cut = _with_scan_cut(sequence, tmp_path / "cut", 3, 50)
    whole = run_sequence(model_dir, sequence, tmp_path / "whole")
    result = run_sequence(model_dir, cut, tmp_path / "runs")
    assert len(result.poses) == 6 and not result.interrupted
    assert list(result.skipped_scans) == [3] and "000003.bin: only" in result.skipped_scans[3] and "need >= 256" in result.skipped_scans[3]
    assert result.replaced_steps == whole.replaced_steps == {}
    # the step after the gap is judged as one step from the coasted pose, not as the two it spans
    tight = Odometry(model_dir, motion_limits=MotionLimits(max_translation_change_m=0.3))
    assert run_sequence(model_dir, cut, tmp_path / "tight", odometry=tight).replaced_steps == {}
    p = result.poses
    np.testing.assert_allclose(p[3], p[2] @ np.linalg.inv(p[1]) @ p[2], atol=1e-9)  # constant velocity
    np.testing.assert_array_equal(p[:3], whole.poses[:3])
    gt = open_sequence(sequence).gt_poses
    gt = np.linalg.inv(gt[0]) @ gt
    for poses in (whole.poses, p):  # after the gap, scan 4 against scan 2, then on as before
        across = np.linalg.inv(poses[2]) @ poses[4]
        assert np.linalg.norm(across[:3, 3] - (np.linalg.inv(gt[2]) @ gt[4])[:3, 3]) < 0.05
    assert np.abs(p[4:, :3, 3] - gt[4:, :3, 3]).max() < np.abs(whole.poses[4:, :3, 3] - gt[4:, :3, 3]).max() + 0.05
    meta = json.loads((result.run_dir / "metadata.json").read_text())
    assert meta["skipped_scans"] == {"3": result.skipped_scans[3]}
    row = next(r for r in result.timings_ms if r["frame"] == 3)
    assert row["encoder"] == row["preprocess"] == 0.0  # read, not prepared
    shown = run("run", str(model_dir), str(cut), "--out", str(tmp_path / "cli"))
    assert shown.returncode == 0 and "unusable scans: 1 had too little to register" in shown.stdout
    # the accuracy report's replayed rows coast as their own stream would
    from snowlo.evaluation.methods import compare_methods

    _, replayed, _ = compare_methods(model_dir, cut, threads=1, methods=("network + ground alignment",))
    deployed_level = DeploymentOptions(refinement=None).network_at(10.0)[0]  # the simulated drive's 10 Hz, no refinement: the whole network
    streamed = Odometry(model_dir, threads=1, motion_limits=None, constant_velocity_prior=False, refinement=None, finest_level=deployed_level)
    seq = open_sequence(cut)
    np.testing.assert_allclose(replayed["network + ground alignment"].poses, np.stack([streamed.register(seq.read(i)) for i in range(6)]), atol=1e-9)


def test_scans_missing_by_the_timestamps_are_coasted_over(exported_small, tmp_path):
    # a recording that dropped two scans: the step across the gap starts from the motion of the whole gap, and
    # the guard judges the one step after it (a tight change limit would replace a triple step), with the poses
    # of the scans there as accurate as those of the drive without the gap
    from snowlo.runtime.motion_guard import MotionLimits
    from snowlo.runtime.odometry import Odometry
    from snowlo.runtime.pipeline import run_sequence
    from snowlo.runtime.sources import open_sequence

    _, model_dir = exported_small
    whole = write_sequence(tmp_path / "whole", SimConfig(frames=9, snow="none", seed=22))
    kept = [0, 1, 2, 3, 6, 7, 8]
    dropped = tmp_path / "dropped"
    (dropped / "velodyne").mkdir(parents=True)
    for new, old in enumerate(kept):
        shutil.copy(whole / "velodyne" / f"{old:06d}.bin", dropped / "velodyne" / f"{new:06d}.bin")
    for name in ("times.txt", "poses.txt"):
        lines = (whole / name).read_text().splitlines()
        (dropped / name).write_text("\n".join(lines[i] for i in kept) + "\n")
    seq = open_sequence(dropped)
    assert seq.frame_rate_hz == pytest.approx(10.0) and list(seq.missing_scans(np.arange(7))) == [0, 0, 0, 0, 2, 0, 0]
    assert list(seq.missing_scans(np.arange(4, 7))) == [0, 0, 0]  # a run that starts after the gap has none
    tight = MotionLimits(max_translation_change_m=0.3)
    result = run_sequence(model_dir, dropped, tmp_path / "runs", odometry=Odometry(model_dir, motion_limits=tight))
    assert result.missing_scans == {4: 2} and result.replaced_steps == {} and result.skipped_scans == {}
    assert len(result.poses) == 7
    gt = np.linalg.inv(seq.gt_poses[0]) @ seq.gt_poses
    assert np.abs(result.poses[:, :3, 3] - gt[:, :3, 3]).max() < 0.05
    meta = json.loads((result.run_dir / "metadata.json").read_text())
    assert meta["missing_scans"] == {"4": 2}
    shown = run("run", str(model_dir), str(dropped), "--out", str(tmp_path / "cli"))
    assert shown.returncode == 0 and "2 scans missing before 1 frames" in shown.stdout


def test_an_intensity_outlier_that_empties_the_mask_is_named_and_no_mask_runs(sequence, exported_small, tmp_path):
    # one return a million times brighter than the rest: 1 % of it is above every other point, the first scan is
    # unusable, and the error says why and what to do; --no-mask then runs the drive
    _, model_dir = exported_small
    bright = tmp_path / "bright"
    shutil.copytree(sequence, bright)
    scan = bright / "velodyne" / "000000.bin"
    points = np.fromfile(scan, np.float32).reshape(-1, 4)
    points[np.argmin(np.linalg.norm(points[:, :3] - [5, 0, 0], axis=1)), 3] = 1e6
    scan.write_bytes(points.tobytes())
    out = run("run", str(model_dir), str(bright), "--out", str(tmp_path / "runs"))
    assert out.returncode == 2 and "000000.bin: only" in out.stderr
    assert "the intensity mask dropped 100% of the points within 30 m" in " ".join(out.stderr.split()) and "--no-mask" in out.stderr
    off = run("run", str(model_dir), str(bright), "--out", str(tmp_path / "runs"), "--no-mask", "--json")
    assert off.returncode == 0, off.stderr
    meta = json.loads((tmp_path / "runs" / json.loads(off.stdout)["run_dir"].split("/")[-1] / "metadata.json").read_text())
    assert meta["intensity_mask"] == "off" and meta["skipped_scans"] == {}


def test_scans_named_by_their_unix_time_give_the_timestamps(sequence, exported_small, tmp_path):
    # nuScenes-style names (..._<microseconds>.pcd.bin, five columns) and no times.txt: the stamps, the frame rate
    # and the poses are those of the same scans as a KITTI folder with times.txt
    from snowlo.runtime.pipeline import run_sequence
    from snowlo.runtime.sources import open_sequence

    _, model_dir = exported_small
    reference = open_sequence(sequence)
    stamps_us = np.rint((1_532_402_927.0 + reference.times) * 1e6).astype(np.int64)
    named = tmp_path / "LIDAR_TOP"
    named.mkdir()
    for i, us in enumerate(stamps_us):
        scan = reference.read(i)
        rows = np.c_[scan.xyz, scan.intensity, np.zeros(len(scan.xyz))].astype(np.float32)
        rows.tofile(named / f"n015-2018-07-24-11-22-45+0800__LIDAR_TOP__{us}.pcd.bin")
    seq = open_sequence(named)
    assert seq.timestamp_source == "file names (us)" and seq.frame_rate_hz == pytest.approx(reference.frame_rate_hz, rel=1e-6)
    np.testing.assert_allclose(seq.times - seq.times[0], reference.times - reference.times[0], atol=2e-6)
    ours, theirs = run_sequence(model_dir, named, tmp_path / "runs"), run_sequence(model_dir, sequence, tmp_path / "ref")
    np.testing.assert_allclose(ours.poses, theirs.poses, atol=1e-9)
    assert json.loads((ours.run_dir / "metadata.json").read_text())["timestamps"] == "file names (us)"
    (named / next(iter(sorted(p.name for p in named.iterdir())))).rename(named / "000000.pcd.bin")  # one name of another kind
    assert open_sequence(named).times is None


def test_an_unusable_first_scan_or_a_malformed_one_ends_the_run_by_name(sequence, exported_small, tmp_path):
    # the first scan defines the world frame (no pose to coast from), and a scan with negative intensities
    # is the data's format, not a gap: both end the run with the file named; frames done before are kept
    from snowlo.runtime.odometry import Odometry, UnusableScan
    from snowlo.runtime.pipeline import run_sequence
    from snowlo.runtime.sources import open_sequence

    _, model_dir = exported_small
    first = _with_scan_cut(sequence, tmp_path / "first", 0, 50)
    out = run("run", str(model_dir), str(first), "--out", str(tmp_path / "runs"))
    assert out.returncode == 2 and "000000.bin: only" in out.stderr and "Traceback" not in out.stderr
    with pytest.raises(UnusableScan, match="000000.bin: only"):
        Odometry(model_dir, threads=1).register(open_sequence(first).read(0))
    negative = tmp_path / "negative"
    shutil.copytree(sequence, negative)
    scan = negative / "velodyne" / "000004.bin"
    points = np.fromfile(scan, np.float32).reshape(-1, 4)
    points[:, 3] -= 1.0
    scan.write_bytes(points.tobytes())
    result = run_sequence(model_dir, negative, tmp_path / "runs")
    assert result.interrupted and len(result.poses) == 4 and "000004.bin: intensity has negative values" in result.stopped_by
    assert json.loads((result.run_dir / "metadata.json").read_text())["frames"] == [0, 3]
