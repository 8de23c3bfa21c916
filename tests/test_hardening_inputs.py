"""What a model directory claims is checked, options are bounded, files are validated where they are opened, and a
finished run is never lost: each reproduction of the adversarial pass, with a sibling case of its own."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from snowlo.runtime.config import ModelConfig
from snowlo.runtime.files import OutputExistsError, rename_no_replace
from snowlo.runtime.manifest import ModelDirError, open_model_dir, sha256_file
from snowlo.runtime.odometry import Odometry

from .conftest import edit_manifest, run_cli


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    from snowlo.sim.simulator import SimConfig, write_sequence

    return write_sequence(tmp_path_factory.mktemp("drive") / "seq", SimConfig(frames=6, snow="none", seed=3))


def _rehash(manifest) -> None:
    """What an attacker who knows the format does after editing the config: the hash made to match it."""
    manifest["config_hash"] = ModelConfig.from_saved(manifest["config"]).config_hash()


def _refused(model_dir, drive, tmp_path, *words) -> str:
    out = run_cli("run", str(model_dir), str(drive), "--out", str(tmp_path / "runs"))
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr, out.stderr
    assert all(w in out.stderr for w in words), out.stderr
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())
    return out.stderr


# ----- the model directory


@pytest.mark.parametrize(
    "edit, words",
    [
        (lambda m: m["config"].update(mask_ratio=0.5), ("config_hash", "is not the hash of its config")),
        (lambda m: m.update(config_hash="0" * 64), ("config_hash", "edited after export")),
        (lambda m: (m["config"].update(mask_ratio=0.5), _rehash(m)), ("encoder.onnx", "exported for config")),  # the hash fixed too
        (lambda m: (m["config"].update(cost_volume_k=4), _rehash(m)), ("inputs differ from what this snowlo expects",)),
    ],
    ids=["mask-ratio", "zero-hash", "mask-ratio-rehashed", "cost-volume-k-rehashed"],
)
def test_a_model_directory_whose_config_was_edited_is_refused(model_copy, drive, tmp_path, edit, words):
    edit_manifest(model_copy, edit)
    _refused(model_copy, drive, tmp_path, *words)


def _swap(model_copy, a: str, b: str) -> None:
    (model_copy / f"{a}.onnx").rename(model_copy / "tmp.onnx")
    (model_copy / f"{b}.onnx").rename(model_copy / f"{a}.onnx")
    (model_copy / "tmp.onnx").rename(model_copy / f"{b}.onnx")

    def fix(m):
        for name in (a, b):
            m["graphs"][name]["sha256"] = sha256_file(model_copy / m["graphs"][name]["file"])

    edit_manifest(model_copy, fix)


def test_graphs_that_do_not_match_the_spec_are_refused_when_the_directory_is_opened(model_copy, drive, tmp_path):
    _swap(model_copy, "flow_head1", "flow_head2")
    _refused(model_copy, drive, tmp_path, "flow_head", "stamped as graph")
    shutil.rmtree(model_copy)


def test_the_encoder_entry_pointed_at_a_flow_head_is_refused(model_copy, drive, tmp_path):
    edit_manifest(model_copy, lambda m: m["graphs"]["encoder"].update(file="flow_head0.onnx", sha256=m["graphs"]["flow_head0"]["sha256"]))
    _refused(model_copy, drive, tmp_path, "not the 'encoder' graph")


def test_a_graph_restamped_for_another_name_is_still_refused_by_its_tensors(model_copy, tmp_path):
    import onnx

    model = onnx.load(model_copy / "flow_head1.onnx")  # flow_head1 stamped as flow_head2, moved into its place
    for entry in model.metadata_props:
        if entry.key == "snowlo_graph":
            entry.value = "flow_head2"
    onnx.save(model, model_copy / "flow_head2.onnx")
    edit_manifest(model_copy, lambda m: m["graphs"]["flow_head2"].update(sha256=sha256_file(model_copy / "flow_head2.onnx")))
    with pytest.raises(ModelDirError, match="flow_head2.onnx: not the 'flow_head2' graph .* (input|output)"):
        Odometry(model_copy)


@pytest.mark.parametrize(
    "tolerances, message",
    [
        ("loose", "must be a table of numbers"),
        ({"graph_atol": -1}, "must be a finite number > 0"),
        ({"graph_atol": "big"}, "finite number"),
        ({"speed": 1}, "unknown"),
    ],
)
def test_parity_tolerances_are_numbers(model_copy, exported_small, tolerances, message):
    edit_manifest(model_copy, lambda m: m.update(parity_tolerances=tolerances))
    with pytest.raises(ModelDirError, match=message):
        open_model_dir(model_copy)
    out = run_cli("parity", str(exported_small[0]), str(model_copy))
    assert out.returncode == 2 and message.split()[0] in out.stderr and "Traceback" not in out.stderr


@pytest.mark.parametrize("text", ["[" * 100000 + "]" * 100000, '{"a": ' * 50000 + "1" + "}" * 50000], ids=["lists", "objects"])
def test_a_deeply_nested_manifest_is_a_one_line_error(model_copy, text):
    (model_copy / "manifest.json").write_text(text)
    with pytest.raises(ModelDirError, match="nested too deeply"):
        open_model_dir(model_copy)


def test_a_manifest_far_larger_than_any_is_refused_unread(model_copy):
    (model_copy / "manifest.json").write_bytes(b" " * (5 << 20) + b"{}")
    with pytest.raises(ModelDirError, match="too large for a manifest"):
        open_model_dir(model_copy)


def test_parity_against_another_checkpoints_directory_is_unusable_input(tmp_path, exported_small):
    import torch

    from snowlo.model import SnowLO, save_checkpoint

    torch.manual_seed(1)
    other = save_checkpoint(SnowLO(ModelConfig.small(cost_volume_k=6)), tmp_path / "other.pt")
    out = run_cli("parity", str(other), str(exported_small[1]))
    assert out.returncode == 2 and "cost_volume_k" in out.stderr and "not the checkpoint" in out.stderr


# ----- outputs: checked before the work, never replaced, never lost


def test_an_output_that_cannot_be_written_is_refused_before_the_first_frame(exported_small, drive, tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("mine")
    out = run_cli("run", str(exported_small[1]), str(drive), "--out", str(afile))
    assert out.returncode == 2 and "is a file, not a folder" in out.stderr and afile.read_text() == "mine"
    under = run_cli("run", str(exported_small[1]), str(drive), "--out", str(afile / "runs"))  # sibling: a folder under a file
    assert under.returncode == 2 and "is a file" in under.stderr
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps({"model": ModelConfig.small().to_dict(), "train": {"epochs": 1, "batch_size": 1, "workers": 0}}))
    trained = run_cli("train", str(drive), "--config", str(config), "--out", str(afile))
    assert trained.returncode == 2 and "is a file" in trained.stderr
    parity = run_cli("parity", str(exported_small[0]), str(exported_small[1]), "--json", str(afile / "p.json"))
    assert parity.returncode == 2 and "is a file" in parity.stderr
    into_and_under = [("simulate", str(afile), "--frames", "2"), ("simulate", str(afile / "seq"), "--frames", "2")]
    for command in (*into_and_under, ("export", str(exported_small[0]), str(afile / "m"))):
        out = run_cli(*command)
        assert out.returncode == 2 and "afile: is a file, not a folder" in out.stderr, (command, out.stderr)
    assert afile.read_text() == "mine"


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a read-only folder")
def test_a_read_only_out_folder_is_refused_before_the_first_frame(exported_small, drive, tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    out = run_cli("run", str(exported_small[1]), str(drive), "--out", str(locked))
    assert out.returncode == 2 and "cannot write into" in out.stderr


def test_a_signal_after_the_last_frame_still_writes_the_complete_run(exported_small, drive, tmp_path, monkeypatch):
    from snowlo.runtime import run_folder
    from snowlo.runtime.pipeline import RunOptions, run_sequence

    def last_frame_signal(done, total):
        if done == total:
            os.kill(os.getpid(), signal.SIGTERM)

    result = run_sequence(exported_small[1], drive, tmp_path / "a", on_frame=last_frame_signal)
    assert not result.interrupted and len(result.frames) == 6 and (result.run_dir / "metadata.json").is_file()
    write = run_folder._write_contents

    def signal_while_writing(*args):  # sibling: the signal arrives while the folder is being written
        os.kill(os.getpid(), signal.SIGINT)
        write(*args)

    monkeypatch.setattr(run_folder, "_write_contents", signal_while_writing)
    written = run_sequence(exported_small[1], drive, tmp_path / "b", options=RunOptions(max_frames=3))
    assert json.loads((written.run_dir / "metadata.json").read_text())["interrupted"] is False
    assert (written.run_dir / "poses_kitti.txt").read_text().count("\n") == 3


def test_a_finished_folder_is_never_replaced_by_a_second_writer(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "first").mkdir()
    (tmp_path / "first" / "data").write_text("first")
    with pytest.raises(OutputExistsError):
        rename_no_replace(tmp_path / "a", tmp_path / "first")
    assert (tmp_path / "first" / "data").read_text() == "first"
    # two processes pick the same run-folder name and write into staging folders at the same time
    script = textwrap.dedent(
        """
        import sys, time
        from pathlib import Path
        from snowlo.runtime.files import atomic_directory, OutputExistsError
        from snowlo.runtime.run_folder import new_run_dir
        final = new_run_dir(Path(sys.argv[1]), "seq")
        try:
            with atomic_directory(final) as staging:
                (staging / "who").write_text(sys.argv[2])
                time.sleep(1.0)
            print("wrote", final)
        except OutputExistsError:
            print("refused", final)
        """
    )
    runs = [subprocess.Popen([sys.executable, "-c", script, str(tmp_path / "race"), who], stdout=subprocess.PIPE, text=True) for who in ("one", "two")]
    said = sorted(p.communicate(timeout=60)[0].split()[0] for p in runs)
    folders = sorted((tmp_path / "race").glob("*_seq*"))
    written = {f.name: (f / "who").read_text() for f in folders}
    if said == ["refused", "wrote"]:  # the same name: the second writer is refused, the first's data kept
        assert len(written) == 1
    else:  # different seconds: two names
        assert said == ["wrote", "wrote"] and sorted(written.values()) == ["one", "two"]


def test_write_run_takes_the_next_name_when_another_writer_finished_its_name_first(exported_small, drive, tmp_path, monkeypatch):
    from snowlo.runtime import run_folder
    from snowlo.runtime.pipeline import RunOptions, run_sequence

    taken = tmp_path / "runs" / "20990101-000000_seq"
    names = iter([taken, taken.with_name(taken.name + "-2")])
    monkeypatch.setattr(run_folder, "new_run_dir", lambda root, name: next(names))
    write = run_folder._write_contents

    def finish_first(staging, *args):
        taken.mkdir(parents=True, exist_ok=True)
        (taken / "theirs").write_text("kept")
        write(staging, *args)

    monkeypatch.setattr(run_folder, "_write_contents", finish_first)
    result = run_sequence(exported_small[1], drive, tmp_path / "runs", options=RunOptions(max_frames=2))
    assert result.run_dir.name.endswith("-2") and (taken / "theirs").read_text() == "kept" and not (taken / "poses_kitti.txt").exists()


# ----- sequence files: validated where they are opened, with file and line


@pytest.mark.parametrize(
    "line, message",
    [
        ("Tr: " + " ".join(["0"] * 12), "not a rigid transform"),
        ("Tr: " + " ".join(["nan"] * 12), "NaN or inf"),
        ("Tr: one two three four five six seven eight nine ten eleven twelve", "not 12 numbers"),
        ("Tr: -1 0 0 0 0 1 0 0 0 0 1 0", "a reflection"),
    ],
    ids=["zeros", "nan", "letters", "reflection"],
)
def test_a_bad_calib_tr_is_refused_when_the_sequence_is_opened(exported_small, drive, tmp_path, line, message):
    seq = tmp_path / "seq"
    shutil.copytree(drive, seq)
    (seq / "calib.txt").write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\n" + line + "\n")
    out = _refused(exported_small[1], seq, tmp_path, "calib.txt:2:", message)
    assert "Traceback" not in out


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda t: t[:2] + ["nan"] + t[3:], "times.txt:3: 'nan' is not a finite time"),
        (lambda t: t[:3] + ["0.05"] + t[4:], "times.txt:4"),
        (lambda t: t[:1] + t[:1] + t[2:], "times.txt:2"),
    ],
    ids=["nan", "decreasing", "repeated"],
)
def test_bad_times_are_refused_with_file_and_line(exported_small, drive, tmp_path, edit, message):
    seq = tmp_path / "seq"
    shutil.copytree(drive, seq)
    times = (seq / "times.txt").read_text().split()
    (seq / "times.txt").write_text("\n".join(edit(times)) + "\n")
    _refused(exported_small[1], seq, tmp_path, message)


def test_frame_rates_no_sensor_has_are_refused(exported_small, drive, tmp_path):
    plain = tmp_path / "plain"
    shutil.copytree(drive / "velodyne", plain)
    for rate in ("1e-300", "nan", "1e9"):
        out = run_cli("run", str(exported_small[1]), str(plain), "--rate", rate, "--out", str(tmp_path / "runs"))
        assert out.returncode == 2 and "a sensor's frame rate" in out.stderr and "Traceback" not in out.stderr, (rate, out.stderr)
    spaced = tmp_path / "spaced"
    shutil.copytree(drive, spaced)
    (spaced / "times.txt").write_text("".join(f"{i * 1e160:.6e}\n" for i in range(6)))
    _refused(exported_small[1], spaced, tmp_path, "not a sensor's frame rate")


def test_threads_are_bounded_by_the_cores(exported_small, drive, tmp_path):
    for bad in ("0", "-1"):
        out = run_cli("run", str(exported_small[1]), str(drive), "--threads", bad, "--out", str(tmp_path / "runs"))
        assert out.returncode == 2 and "threads" in out.stderr.lower()
    with pytest.warns(UserWarning, match=f"this machine has {os.cpu_count()} cores; using {os.cpu_count()}"):
        odometry = Odometry(exported_small[1], threads=10000)
    assert all(s.session.get_session_options().intra_op_num_threads == os.cpu_count() for s in odometry.sessions.values())


# ----- empty scans: one rule for every reader


def _empty_pcd() -> bytes:
    return b"VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 0\nHEIGHT 1\nPOINTS 0\nDATA binary\n"


def _empty_ply() -> bytes:
    head = (
        "ply\nformat binary_little_endian 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nproperty float intensity\nend_header\n"
    )
    return head.encode()


@pytest.mark.parametrize("kind", ["pcd", "ply", "nan-bin", "nan-pcd"])
def test_a_well_formed_scan_with_no_usable_point_is_coasted_over_in_every_format(exported_small, drive, tmp_path, kind):
    from snowlo.runtime.io import read_scan

    seq = tmp_path / "seq"
    (seq / "velodyne").mkdir(parents=True)
    suffix = "bin" if kind == "nan-bin" else kind.split("-")[-1]
    for i in range(6):
        scan = read_scan(drive / "velodyne" / f"{i:06d}.bin")
        rows = np.c_[scan.xyz, scan.intensity].astype(np.float32)
        if i == 3:
            rows = np.full((50, 4), np.nan, np.float32)
        path = seq / "velodyne" / f"{i:06d}.{suffix}"
        if suffix == "bin":
            rows.tofile(path)
        elif i == 3 and kind in ("pcd", "ply"):
            path.write_bytes(_empty_pcd() if kind == "pcd" else _empty_ply())
        elif suffix == "ply":
            path.write_bytes(_empty_ply().replace(b"vertex 0", f"vertex {len(rows)}".encode()) + rows.tobytes())
        else:
            header = _empty_pcd().replace(b"WIDTH 0", f"WIDTH {len(rows)}".encode()).replace(b"POINTS 0", f"POINTS {len(rows)}".encode())
            path.write_bytes(header + rows.tobytes())
    shutil.copy(drive / "times.txt", seq / "times.txt")
    out = run_cli("run", str(exported_small[1]), str(seq), "--out", str(tmp_path / "runs"), "--json")
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert summary["frames"] == 6 and list(summary["skipped_scans"]) == ["3"]


def test_a_pointcloud2_with_no_points_is_coasted_over(exported_small, drive, tmp_path):
    pytest.importorskip("rosbags")
    from snowlo.runtime.io import Scan, read_scan
    from snowlo.sim.recordings import write_recording

    scans = [read_scan(drive / "velodyne" / f"{i:06d}.bin") for i in range(6)]
    scans[3] = Scan(np.empty((0, 3), np.float32), np.empty(0, np.float32), name="empty")
    bag = write_recording(tmp_path / "drive.mcap", scans, np.arange(6) / 10, kind="mcap")
    out = run_cli("run", str(exported_small[1]), str(bag), "--out", str(tmp_path / "runs"), "--json")
    assert out.returncode == 0, out.stderr
    assert list(json.loads(out.stdout)["skipped_scans"]) == ["3"]


def test_a_float32_scan_saved_as_float64_is_named_as_such(drive, tmp_path):
    from snowlo.runtime.io import ScanError, read_scan

    values = np.fromfile(drive / "velodyne" / "000000.bin", np.float32)
    values.astype(np.float64).tofile(tmp_path / "upcast.bin")
    with pytest.raises(ScanError, match="holds float64 values"):
        read_scan(tmp_path / "upcast.bin")
    rng = np.random.default_rng(0)  # sibling: float64 values that are no float32 ones
    np.c_[rng.normal(0, 20, (4000, 3)), rng.uniform(0, 1, 4000)].tofile(tmp_path / "computed.bin")
    with pytest.raises(ScanError, match="holds float64 values"):
        read_scan(tmp_path / "computed.bin")
    assert read_scan(drive / "velodyne" / "000001.bin").xyz.shape[0] > 10000  # a float32 scan is not flagged


# ----- recordings: salvaged from the file that holds the messages, metadata problems in one line


@pytest.fixture
def ros2_mcap_bag(drive, tmp_path):
    pytest.importorskip("rosbags")
    from snowlo.runtime.io import read_scan
    from snowlo.sim.recordings import write_recording

    scans = [read_scan(drive / "velodyne" / f"{i:06d}.bin") for i in range(6)]
    return write_recording(tmp_path / "bag", scans, np.arange(6) / 10, kind="mcap").parent  # the ROS 2 bag folder


def _mcap_of(folder):
    return next(folder.glob("*.mcap"))


def test_a_ros2_bag_folder_cut_short_is_salvaged_as_its_mcap_alone_is(exported_small, ros2_mcap_bag, tmp_path):
    mcap = _mcap_of(ros2_mcap_bag)
    data = mcap.read_bytes()
    mcap.write_bytes(data[: int(len(data) * 0.6)])
    shutil.copy(mcap, tmp_path / "alone.mcap")
    folder = run_cli("run", str(exported_small[1]), str(ros2_mcap_bag), "--out", str(tmp_path / "a"), "--json")
    alone = run_cli("run", str(exported_small[1]), str(tmp_path / "alone.mcap"), "--out", str(tmp_path / "b"), "--json")
    assert folder.returncode == 0 and alone.returncode == 0, folder.stderr
    assert json.loads(folder.stdout)["frames"] == json.loads(alone.stdout)["frames"] >= 2
    (ros2_mcap_bag / "metadata.yaml").unlink()  # sibling: a recorder killed before it wrote the metadata
    bare = run_cli("run", str(exported_small[1]), str(ros2_mcap_bag), "--out", str(tmp_path / "c"), "--json")
    assert bare.returncode == 0 and json.loads(bare.stdout)["frames"] == json.loads(alone.stdout)["frames"], bare.stderr


@pytest.mark.parametrize("metadata", [b"\xff\xfe not text", b"rosbag2_bagfile_information: [unclosed\n  - {"], ids=["not-text", "not-yaml"])
def test_a_bad_metadata_yaml_reads_the_mcap_with_a_one_line_warning(exported_small, ros2_mcap_bag, tmp_path, metadata):
    (ros2_mcap_bag / "metadata.yaml").write_bytes(metadata)
    out = run_cli("run", str(exported_small[1]), str(ros2_mcap_bag), "--out", str(tmp_path / "runs"), "--json")
    assert out.returncode == 0 and json.loads(out.stdout)["frames"] == 6, out.stderr
    assert "Traceback" not in out.stderr


def test_a_bad_metadata_yaml_of_an_sqlite_bag_is_one_line(exported_small, drive, tmp_path):
    pytest.importorskip("rosbags")
    from snowlo.runtime.io import read_scan
    from snowlo.sim.recordings import write_recording

    scans = [read_scan(drive / "velodyne" / f"{i:06d}.bin") for i in range(3)]
    bag = write_recording(tmp_path / "bag", scans, np.arange(3) / 10, kind="ros2")
    (bag / "metadata.yaml").write_bytes(b"\xff\xfe")
    _refused(exported_small[1], bag, tmp_path, "damaged ROS 2 bag")


# ----- training config and JSON


@pytest.mark.parametrize(
    "train, message",
    [
        ({"epochs": 0}, "epochs = 0: must be >= 1"),
        ({"batch_size": 0}, "batch_size"),
        ({"lr": "fast"}, "lr = 'fast': expected a finite number"),
        ({"frame_skips": [0]}, "frame_skips"),
    ],
)
def test_every_training_config_field_is_checked_by_type_and_range(drive, tmp_path, train, message):
    config = tmp_path / "cfg.json"
    config.write_text(json.dumps({"model": ModelConfig.small().to_dict(), "train": {"workers": 0, **train}}))
    out = run_cli("train", str(drive), "--config", str(config), "--out", str(tmp_path / "run"))
    assert out.returncode == 2 and message in out.stderr and len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert not (tmp_path / "run").exists()


def test_json_outputs_write_null_where_a_figure_cannot_be_computed(exported_small, drive, tmp_path):
    one = tmp_path / "one.txt"
    one.write_text((drive / "poses.txt").read_text().splitlines()[0] + "\n")
    out = run_cli("eval", str(one), str(one), "--json")
    assert out.returncode == 0 and "NaN" not in out.stdout and json.loads(out.stdout)["t_rel_percent"] is None
    text = run_cli("eval", str(one), str(one))
    assert "too short a trajectory" in text.stdout
    run = run_cli("run", str(exported_small[1]), str(drive), "--start", "5", "--out", str(tmp_path / "runs"), "--json")  # sibling: one frame
    assert run.returncode == 0 and "NaN" not in run.stdout and "Infinity" not in run.stdout, run.stderr
    metadata = (tmp_path / "runs" / "latest" / "metadata.json").read_text()
    assert "NaN" not in metadata and json.loads(metadata)["metrics"]["t_rel_percent"] is None


# ----- a late write failure keeps the poses done


@pytest.fixture(scope="module")
def clean_run(exported_small, drive, tmp_path_factory):
    from snowlo.runtime.pipeline import run_sequence

    return run_sequence(exported_small[1], drive, tmp_path_factory.mktemp("clean"))


def test_poses_are_on_disk_as_frames_finish_and_out_replaced_mid_run_loses_none(exported_small, drive, clean_run, tmp_path):
    import shutil

    from snowlo.runtime.pipeline import run_sequence
    from snowlo.runtime.run_folder import RunWriteError

    clean = clean_run
    out, seen = tmp_path / "runs", []

    def replace_out(done, total):
        if done > 3:
            return
        staging = next(out.glob(".*.partial"))
        seen.append(len((staging / "poses_tum.txt").read_text().splitlines()))  # flushed as each frame finishes
        if done == 3:
            shutil.rmtree(out)
            out.write_text("a file where the run folder was")

    with pytest.raises(RunWriteError) as caught:
        run_sequence(exported_small[1], drive, out, on_frame=replace_out)
    assert seen == [1, 2, 3]
    message = str(caught.value)
    kept = Path(message.rsplit(" are in ", 1)[1])
    assert "could not be finished" in message and str(out) in message and len(message.splitlines()) == 1
    assert (kept / "poses_tum.txt").read_text() == (clean.run_dir / "poses_tum.txt").read_text()  # every frame, none lost
    assert (kept / "poses_kitti.txt").read_text() == (clean.run_dir / "poses_kitti.txt").read_text()


def test_a_full_disk_at_the_end_keeps_the_journal_and_names_the_file(exported_small, drive, clean_run, tmp_path):
    import resource
    import signal

    from snowlo.runtime.pipeline import run_sequence
    from snowlo.runtime.run_folder import RunWriteError

    clean = clean_run
    limits, handler = resource.getrlimit(resource.RLIMIT_FSIZE), signal.signal(signal.SIGXFSZ, signal.SIG_IGN)

    def fill_disk(done, total):  # after the last pose is journaled: no file may now grow past 1 kB (metadata.json does)
        if done == total:
            resource.setrlimit(resource.RLIMIT_FSIZE, (1024, limits[1]))

    try:
        with pytest.raises(RunWriteError) as caught:
            run_sequence(exported_small[1], drive, tmp_path / "runs", on_frame=fill_disk)
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, limits)
        signal.signal(signal.SIGXFSZ, handler)
    message = str(caught.value)
    assert "could not be finished" in message and ("metadata.json" in message or "timings.csv" in message), message
    kept = Path(message.rsplit(" are in ", 1)[1])
    assert kept.parent == tmp_path / "runs" and (kept / "poses_tum.txt").read_text() == (clean.run_dir / "poses_tum.txt").read_text()
    assert not (tmp_path / "runs" / "latest").exists()
