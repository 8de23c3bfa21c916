"""Hardening, round three: checks before work, one-line errors for bad arguments, user values printed literally,
TUM stamps in order, and the API's small refusals. Each case has a sibling the defect list does not spell out."""

from __future__ import annotations

import numpy as np
import pytest

from snowlo.runtime.errors import UsageError

from .conftest import run_cli


def _one_line(out, code: int = 2) -> str:
    assert out.returncode == code, (out.stdout, out.stderr)
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and "Traceback" not in out.stderr, out.stderr
    assert not out.stderr.startswith("\n")  # no blank line before "error:"
    return lines[0]


@pytest.mark.parametrize(
    "args, says",
    [
        (["bench", "points", "0"], "points_l0 0: the finest level's point count must be a positive"),
        (["bench", "points", "4096,64"], "points_l0 64: too few points for this model"),  # the sibling: one of several
        (["simulate", "OUT", "--recording", "ros1", "--layout", "bogus"], "--layout 'bogus'"),
        (["simulate", "OUT", "--recording", "ros3"], "--recording 'ros3'"),
        (["simulate", "OUT", "--seed", "-1"], "seed must be a whole number"),
        (["simulate", "OUT", "--seed", str(2**64)], "seed must be a whole number"),
    ],
)
def test_bad_arguments_are_one_line_and_exit_2_before_any_work(args, says, tmp_path, exported_small):
    args = [str(tmp_path / "out") if a == "OUT" else a for a in args]
    if args[:2] == ["bench", "points"]:
        args += ["--model-dir", str(exported_small[1])]
    assert says in _one_line(run_cli(*args))
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("points", ["99999999999999999999", "1000"])  # the sibling: a plain count above the rows held
def test_an_ascii_pcd_whose_header_claims_more_points_than_rows_is_refused(tmp_path, points):
    from snowlo.runtime.io import ScanError, read_scan

    path = tmp_path / "big.pcd"
    header = f"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {points}\nHEIGHT 1\nPOINTS {points}\nDATA ascii\n"
    path.write_text(header + "1 2 3\n4 5 6\n")
    with pytest.raises(ScanError, match=f"header says {points} points, the file holds"):
        read_scan(path)


@pytest.mark.parametrize("name", ["drive:car:01", "log[bold]"])  # emoji codes and markup in a user's file name
def test_paths_and_user_values_are_printed_literally(tmp_path, name):
    path = tmp_path / f"{name}.bag"
    path.write_bytes(b"not a bag")
    line = _one_line(run_cli("run", str(tmp_path / "nowhere"), str(path)))
    assert f"{name}.bag" in line and "🚗" not in line
    line = _one_line(run_cli("train", str(tmp_path), "--device", f"cuda:{name}", "--out", str(tmp_path / "t")))
    assert f"cuda:{name}" in line and "🔤" not in line and "🚗" not in line


@pytest.mark.parametrize("stamps", [[0.0, 0.2, 0.1], [0.0, 0.1, 0.1]], ids=["decreasing", "repeated"])
def test_eval_refuses_a_tum_estimate_whose_stamps_do_not_increase(tmp_path, stamps):
    gt, est = tmp_path / "gt.txt", tmp_path / "est.txt"
    gt.write_text("".join(f"{0.1 * i:.1f} {i} 0 0 0 0 0 1\n" for i in range(3)))
    est.write_text("".join(f"{t} {i} 0 0 0 0 0 1\n" for i, t in enumerate(stamps)))
    line = _one_line(run_cli("eval", str(gt), str(est)))
    assert f"{est}:3:" in line and "TUM stamps must increase" in line


def test_a_single_pose_has_no_ate(tmp_path):
    from snowlo.runtime.metrics import absolute_trajectory_error, evaluate_trajectory

    assert np.isnan(absolute_trajectory_error(np.eye(4)[None], np.eye(4)[None]))
    assert np.isnan(evaluate_trajectory(np.eye(4)[None], np.eye(4)[None]).ate_m)
    two = np.stack([np.eye(4), np.eye(4)])
    two[1, 0, 3] = 1.0
    assert absolute_trajectory_error(two, two) == pytest.approx(0.0, abs=1e-12)  # the sibling: two poses have one


def test_the_accuracy_report_without_its_markers_is_refused_before_any_set_runs(tmp_path):
    report = tmp_path / "report.md"
    for text in ("# Accuracy\n\nno markers here\n", "<!-- accuracy-results:end -->\n<!-- accuracy-results:start -->\n"):  # sibling: out of order
        report.write_text(text)
        line = _one_line(run_cli("accuracy", "--report", str(report), "--data", str(tmp_path / "data")))
        assert str(report) in line and "block" in line
    assert not (tmp_path / "data").exists()


@pytest.mark.parametrize("scans", [1, 0])
def test_train_refuses_a_validation_sequence_without_a_pair_before_the_first_epoch(tmp_path, scans):
    from snowlo.sim.simulator import SimConfig, write_sequence

    train = write_sequence(tmp_path / "train", SimConfig(frames=3, snow="none", seed=1))
    val = tmp_path / "val"
    (val / "velodyne").mkdir(parents=True)
    for i in range(scans):
        (val / "velodyne" / f"{i:06d}.bin").write_bytes((train / "velodyne" / "000000.bin").read_bytes())
    out = run_cli("train", str(train), "--val", str(val), "--out", str(tmp_path / "run"), "--epochs", "1")
    line = _one_line(out)
    assert str(val) in line and not (tmp_path / "run" / "last.pt").exists()


def test_the_api_refuses_bad_arguments_as_usage_errors(exported_small, tmp_path):
    from snowlo.model.checkpoint import CheckpointError, read_checkpoint
    from snowlo.runtime import Odometry
    from snowlo.runtime.io import Scan, ScanError

    for level in (5, -1):
        with pytest.raises(UsageError, match="finest_level must be a pyramid level"):
            Odometry(exported_small[1], finest_level=level)
    for count in (-5, 3, 2.5):
        with pytest.raises(UsageError, match=f"points_l0 {count}"):
            Odometry(exported_small[1], points_l0=count)
    odometry = Odometry(exported_small[1], threads=1)
    from .conftest import scene_points

    rng = np.random.default_rng(0)
    cloud = scene_points(4000, rng)[0].astype(np.float32)  # a structured scene 50 m across
    arrays = odometry.estimate(np.c_[cloud, rng.uniform(0, 1, 4000)], np.c_[cloud, rng.uniform(0, 1, 4000)])
    assert arrays.shape == (4, 4) and np.isfinite(arrays).all()  # bare (N, 4) arrays, as a driver callback holds them
    assert odometry.estimate(cloud, cloud).shape == (4, 4)  # and (N, 3)
    with pytest.raises(ScanError, match=r"\(N, 3\) / \(N, 4\) array"):
        odometry.estimate(cloud[:, :2], Scan(cloud))
    garbage = tmp_path / "garbage.pt"
    for content in (b"\x80\x04 not a pickle", b"PK\x03\x04 a broken zip"):
        garbage.write_bytes(content)
        with pytest.raises(CheckpointError) as caught:
            read_checkpoint(garbage)
        assert str(garbage) in str(caught.value) and "weights_only" not in str(caught.value)
