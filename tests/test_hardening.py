"""Model directories and scan files as an attacker or a careless user would make them (hardening).

Each test builds its own bad input from a real exported model directory or real files."""

from __future__ import annotations

import json
import shutil

import numpy as np
import onnx
import pytest

from snowlo.runtime.io import ScanError, read_scan
from snowlo.runtime.manifest import ModelDirError, open_model_dir, sha256_file
from snowlo.runtime.odometry import Odometry
from snowlo.sim.synthetic import scene_points

from .conftest import edit_manifest, run_cli


@pytest.fixture
def scans(tmp_path):
    folder = tmp_path / "scans"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(2):
        xyz, _ = scene_points(5000, rng)
        np.c_[xyz, rng.uniform(0, 1, len(xyz))].astype(np.float32).tofile(folder / f"{i}.bin")
    return folder


def test_the_bytes_that_were_hashed_are_the_bytes_that_are_loaded(model_copy):
    # the manifest points the encoder at an intact copy; the file the spec names is then tampered with
    shutil.copy(model_copy / "encoder.onnx", model_copy / "encoder_copy.onnx")
    edit_manifest(model_copy, lambda m: m["graphs"]["encoder"].update(file="encoder_copy.onnx"))
    with open(model_copy / "encoder.onnx", "r+b") as f:
        f.seek(200)
        f.write(b"\xff" * 16)
    model = open_model_dir(model_copy)
    assert model.graph_path("encoder").name == "encoder_copy.onnx"
    assert model.graph_bytes["encoder"] == (model_copy / "encoder_copy.onnx").read_bytes()
    Odometry(model_copy)  # sessions come from the verified bytes, so the tampered file is never run


@pytest.mark.parametrize("file", ["/etc/hostname", "../model/encoder.onnx", "sub/encoder.onnx", ".."])
def test_graph_files_outside_the_folder_are_refused_before_reading(model_copy, scans, file):
    edit_manifest(model_copy, lambda m: m["graphs"]["encoder"].update(file=file))
    with pytest.raises(ModelDirError, match="must be a plain file name inside"):
        open_model_dir(model_copy)
    out = run_cli("run", str(model_copy), str(scans), "--out", str(scans.parent / "runs"))
    assert out.returncode == 2 and "plain file name" in out.stderr


@pytest.mark.parametrize(("key", "value", "says"), [("file", "\x1e", "plain file name"), ("sha256", "\x1e" + "0" * 63, "64 lowercase hex")])
def test_a_control_character_in_a_manifest_value_is_refused_on_one_line(model_copy, key, value, says):
    # a record separator is a line break to str.splitlines: the error would spill onto a second line (hypothesis found it)
    edit_manifest(model_copy, lambda m: m["graphs"]["encoder"].update({key: value}))
    with pytest.raises(ModelDirError, match=says) as refused:
        open_model_dir(model_copy)
    assert len(str(refused.value).splitlines()) == 1 and "\\x1e" in str(refused.value)


def test_a_link_out_of_the_folder_is_refused(model_copy, tmp_path):
    outside = tmp_path / "outside.onnx"
    shutil.copy(model_copy / "encoder.onnx", outside)
    (model_copy / "encoder.onnx").unlink()
    (model_copy / "encoder.onnx").symlink_to(outside)
    with pytest.raises(ModelDirError, match="resolves outside"):
        open_model_dir(model_copy)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda m: m["graphs"]["encoder"].pop("sha256"), "graph 'encoder' has no 'sha256'"),
        (lambda m: m["graphs"]["flow_head0"].pop("file"), "graph 'flow_head0' has no 'file'"),
        (lambda m: m["graphs"]["encoder"].update(file=None), "graph 'encoder' has no 'file'"),
        (lambda m: m.update(graphs=list(m["graphs"].values())), "'graphs' must be a table"),
        (lambda m: m["graphs"].update(encoder="encoder.onnx"), "graph 'encoder' must be a table"),
        (lambda m: m["graphs"].pop("flow_head2"), "no entry for graph 'flow_head2'"),
    ],
)
def test_malformed_manifest_entries_are_one_line_errors(model_copy, scans, edit, message):
    edit_manifest(model_copy, edit)
    with pytest.raises(ModelDirError, match=message):
        open_model_dir(model_copy)
    out = run_cli("run", str(model_copy), str(scans), "--out", str(scans.parent / "runs"))
    assert out.returncode == 2 and message in out.stderr and "Traceback" not in out.stderr


@pytest.mark.parametrize("where", ["inside", "outside"])
def test_graphs_with_external_data_are_refused(model_copy, tmp_path, where):
    # a graph re-saved with its weights in a separate file (and its sha256 updated to match)
    graph = onnx.load(model_copy / "flow_head3.onnx")
    onnx.save_model(graph, model_copy / "flow_head3.onnx", save_as_external_data=True, all_tensors_to_one_file=True, location="weights.bin", size_threshold=0)
    if where == "outside":  # the references point out of the folder, where the data now lies
        shutil.move(model_copy / "weights.bin", tmp_path / "outside-weights.bin")
        graph = onnx.load(model_copy / "flow_head3.onnx", load_external_data=False)
        for tensor in graph.graph.initializer:
            for entry in tensor.external_data:
                if entry.key == "location":
                    entry.value = "../outside-weights.bin"
        onnx.save_model(graph, model_copy / "flow_head3.onnx")
    digest = sha256_file(model_copy / "flow_head3.onnx")
    edit_manifest(model_copy, lambda m: m["graphs"]["flow_head3"].update(sha256=digest))
    with pytest.raises(ModelDirError, match=r"flow_head3\.onnx: onnxruntime cannot load this graph .*no external data"):
        Odometry(model_copy)


def test_npy_header_is_checked_against_the_file_size(tmp_path):
    path = tmp_path / "huge.npy"
    np.save(path, np.zeros((4, 4), np.float32))
    path.write_bytes(_npy_with_shape(path.read_bytes(), "(10000000000, 4)"))
    with pytest.raises(ScanError, match=r"huge\.npy: header says shape \(10000000000, 4\) float32 \(160000000000 bytes\), the file holds 64"):
        read_scan(path)


def _npy_with_shape(raw: bytes, shape: str) -> bytes:
    """An .npy v1 file whose header claims ``shape``, with the original data after it."""
    length = int.from_bytes(raw[8:10], "little")
    header = raw[10 : 10 + length].decode("latin1")
    start = header.index("'shape': ") + len("'shape': ")
    header = header[:start] + shape + header[header.index(")", start) + 1 :]
    header = header.rstrip("\n").rstrip() + " "
    header = header + " " * ((64 - (10 + len(header) + 1) % 64) % 64) + "\n"
    return raw[:8] + len(header).to_bytes(2, "little") + header.encode("latin1") + raw[10 + length :]


def test_float64_bin_is_named_as_such(tmp_path, rng):
    xyz, _ = scene_points(4000, rng)
    np.c_[xyz, rng.uniform(0, 1, len(xyz))].astype(np.float64).tofile(tmp_path / "double.bin")
    with pytest.raises(ScanError, match=r"double\.bin: .*float64"):
        read_scan(tmp_path / "double.bin")


@pytest.mark.parametrize(
    ("row", "message"),
    [
        ("2 0 0 0 0 2 0 0 0 0 2 0", "not a rigid pose"),  # scaled rotation
        ("1 0 0 0 0 1 0 0 0 0 0 0", "not a rigid pose"),  # singular
        ("1 0 0 nan 0 1 0 0 0 0 1 0", "NaN or inf"),
        ("-1 0 0 0 0 1 0 0 0 0 1 0", "not a rigid pose (a reflection"),
    ],
)
def test_eval_refuses_non_rigid_poses_naming_file_and_line(tmp_path, row, message):
    good = "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 1 0 1 0 0 0 0 1 0\n"
    (tmp_path / "est.txt").write_text(good + "1 0 0 2 0 1 0 0 0 0 1 0\n")
    (tmp_path / "gt.txt").write_text(good + row + "\n")
    out = run_cli("eval", str(tmp_path / "gt.txt"), str(tmp_path / "est.txt"))
    assert out.returncode == 2 and f"gt.txt:3: {message}" in out.stderr and "Traceback" not in out.stderr


def _small_sequence(tmp_path, name="seq"):
    from snowlo.sim.simulator import SimConfig, write_sequence

    return write_sequence(tmp_path / name, SimConfig(frames=4, snow="none", seed=41))


def test_train_with_an_empty_scan_names_it_and_leaves_no_folder(tmp_path):
    seq = _small_sequence(tmp_path)
    (seq / "velodyne" / "000002.bin").write_bytes(b"")
    from snowlo.runtime.config import ModelConfig

    config = tmp_path / "cfg.json"
    train_table = {"epochs": 1, "batch_size": 1, "workers": 1, "frame_skips": [1]}  # one worker: the error crosses a process
    config.write_text(json.dumps({"model": ModelConfig.small().to_dict(), "train": train_table}))
    out = run_cli("train", str(seq), "--config", str(config), "--out", str(tmp_path / "run"))
    assert out.returncode == 2 and "000002.bin" in out.stderr and "no finite points" in out.stderr
    assert "Traceback" not in out.stderr and "DataLoader worker" not in out.stderr and out.stderr.count("error:") == 1
    assert not (tmp_path / "run").exists()


def test_resume_of_a_checkpoint_without_training_state(tmp_path, exported_small):
    ckpt, _ = exported_small
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(ckpt, run / "last.pt")
    out = run_cli("train", str(_small_sequence(tmp_path)), "--out", str(run), "--resume")
    assert out.returncode == 2 and "last.pt: not a resumable training checkpoint" in out.stderr


@pytest.mark.parametrize(("bad", "message"), [(7, "is a int, not a tensor"), (float("nan"), "holds NaN or inf values")])
def test_checkpoints_with_a_non_tensor_or_nan_weights(tmp_path, exported_small, bad, message):
    import torch

    ckpt, _ = exported_small
    payload = torch.load(ckpt, weights_only=True)
    key = "encoder.pyramid.lift.0.weight"
    payload["state_dict"][key] = bad if isinstance(bad, int) else torch.full_like(payload["state_dict"][key], bad)
    torch.save(payload, tmp_path / "bad.pt")
    out = run_cli("export", str(tmp_path / "bad.pt"), str(tmp_path / "model"))
    assert out.returncode == 2 and f"'{key}' {message}" in out.stderr and not (tmp_path / "model").exists()


def test_model_folders_get_the_users_umask(exported_small):
    import os
    import stat

    umask = os.umask(0)
    os.umask(umask)
    _, model_dir = exported_small
    assert stat.S_IMODE(model_dir.stat().st_mode) == 0o777 & ~umask  # mkdtemp alone gives 0700
    assert all(stat.S_IMODE(f.stat().st_mode) == 0o666 & ~umask for f in model_dir.iterdir())


def test_negative_intensities_are_a_clear_error(tmp_path, exported_small):
    rng = np.random.default_rng(2)
    xyz, _ = scene_points(20000, rng)
    np.c_[xyz, -rng.uniform(1, 5, len(xyz))].astype(np.float32).tofile(tmp_path / "neg.bin")
    from snowlo.runtime.preprocess import PreprocessError, preprocess

    with pytest.raises(PreprocessError, match=r"neg\.bin: intensity has negative values \(min -"):
        preprocess(read_scan(tmp_path / "neg.bin"), 512)


def test_only_domain_errors_become_one_line_messages(tmp_path, monkeypatch):
    # a SnowloError (the user's to fix) is one line and exit 2; any other exception is a bug and keeps
    # its traceback (in-process it propagates; the console script prints it)
    from snowlo.model.checkpoint import CheckpointError
    from snowlo.runtime import metrics
    from snowlo.runtime.errors import SnowloError
    from snowlo.runtime.files import OutputExistsError
    from snowlo.runtime.poses import PoseFileError
    from snowlo.runtime.preprocess import PreprocessError
    from snowlo.runtime.sources import DatasetError

    for error in (ScanError, ModelDirError, CheckpointError, DatasetError, PoseFileError, PreprocessError, OutputExistsError):
        assert issubclass(error, SnowloError), error
    poses = "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 1 0 1 0 0 0 0 1 0\n"
    for name in ("gt.txt", "est.txt"):
        (tmp_path / name).write_text(poses)
    bad = run_cli("eval", str(tmp_path / "gt.txt"), str(tmp_path / "missing.txt"))
    assert bad.returncode == 2 and "missing.txt: no such pose file" in bad.stderr

    def bug(*_args):
        raise ValueError("an internal invariant broke")

    monkeypatch.setattr(metrics, "evaluate_trajectory", bug)
    with pytest.raises(ValueError, match="an internal invariant broke"):
        run_cli("eval", str(tmp_path / "gt.txt"), str(tmp_path / "est.txt"))
