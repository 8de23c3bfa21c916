"""snowlo fleet on a real Ray: a local one with two CPUs and a two-node cluster on this machine, one node killed mid-run."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from snowlo.runtime.options import DeploymentOptions

from .conftest import run_cli

ray = pytest.importorskip("ray")


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    from snowlo.sim.simulator import SimConfig, write_sequence

    root = tmp_path_factory.mktemp("fleet")
    for seed in (61, 62, 63):
        write_sequence(root / "vehicle-a" / f"drive{seed}", SimConfig(frames=5, snow="none", seed=seed))
    write_sequence(root / "vehicle-b" / "drive64", SimConfig(frames=5, snow="light", seed=64))
    (root / "list.txt").write_text("vehicle-a/drive61\nvehicle-a/drive62  # a comment\nvehicle-a/drive63\nvehicle-b/drive64\n")
    return root


def _summary(out) -> dict:
    assert out.stdout, out.stderr
    return json.loads(out.stdout)


@pytest.mark.slow  # two fleet runs on a local Ray, each starting it: ~90 s
def test_a_fleet_runs_every_log_keeps_a_bad_one_apart_and_resumes(exported_small, logs, tmp_path):
    checkpoint, model = exported_small
    bad = tmp_path / "damaged"
    shutil.copytree(logs / "vehicle-a" / "drive61", bad)
    (bad / "velodyne" / "000002.bin").write_bytes(b"\x00" * 7)  # not a whole point
    command = ["fleet", str(model), str(logs / "list.txt"), str(bad), "--out", str(tmp_path / "out"), "--cpus", "2", "--json"]
    first = run_cli(*command, "--parity", str(checkpoint), "--parity-frames", "2")
    summary = _summary(first)
    assert first.returncode == 2 and summary["logs"] == 5  # the damaged log is unusable input: exit 2, the others ran
    done = {r["key"]: r for r in summary["results"] if r["status"] == "done"}
    assert set(done) == {"drive61", "drive62", "drive63", "drive64"} and all(r["frames"] == 5 and r["parity"] for r in done.values())
    failed = [r for r in summary["results"] if r["status"] == "failed"]
    assert len(failed) == 1 and "damaged" in failed[0]["key"] and "000002.bin" in failed[0]["error"]
    assert summary["rollup"]["vehicle-a (new)"]["logs"] == 3 and summary["rollup"]["vehicle-b (new)"]["frames"] == 5
    assert (tmp_path / "out" / "fleet_t_rel.png").is_file()
    runs = sorted((tmp_path / "out").glob("drive6*/new/*_drive*"))
    again = _summary(run_cli(*command))  # resumed: the finished logs are not run again
    assert sorted((tmp_path / "out").glob("drive6*/new/*_drive*")) == runs
    assert {r["key"]: r["t_rel"] for r in again["results"] if r["status"] == "done"} == {k: r["t_rel"] for k, r in done.items()}
    assert all(r["reused"] for r in again["results"] if r["status"] == "done") and again["reused"] == 4
    assert again["frames"] == 20 and again["frames_run"] == 0 and again["frames_per_second"] is None  # no "20 frames in 0 s"
    text = run_cli(*command[:-1])
    assert "4 results reused" in text.stdout and "frames/s)" not in text.stdout


@pytest.mark.slow  # a second export and two fleet runs of both models: ~50 s
def test_compare_runs_two_exports_side_by_side(exported_small, logs, tmp_path):
    import torch

    from snowlo.export import export_model
    from snowlo.model import load_checkpoint, save_checkpoint

    model = load_checkpoint(exported_small[0])
    with torch.no_grad():
        model.flow_heads[1].to_flow.weight.mul_(0.5)  # another checkpoint: other weights in a level deployed at 10 Hz (level 1)
    other = export_model(save_checkpoint(model, tmp_path / "other.pt"), tmp_path / "other")
    out = run_cli("fleet", str(exported_small[1]), str(logs / "vehicle-a"), "--compare", str(other), "--out", str(tmp_path / "out"), "--cpus", "2", "--json")
    summary = _summary(out)
    rows = {(r["key"], r["model"]): r for r in summary["results"]}
    assert {m for _, m in rows} == {"new", "old"} and len(rows) == 6
    assert any(rows[k, "new"]["t_rel"] != rows[k, "old"]["t_rel"] for k in ("drive61", "drive62", "drive63"))
    worse = [k for k in ("drive61", "drive62", "drive63") if rows[k, "new"]["t_rel"] - rows[k, "old"]["t_rel"] > 0.25]
    assert out.returncode == (1 if worse else 0) and len(summary["reasons"]) == len(worse)
    text = run_cli("fleet", str(exported_small[1]), str(logs / "vehicle-a"), "--compare", str(other), "--out", str(tmp_path / "out"))
    assert "old t_rel %" in text.stdout and "difference" in text.stdout


def test_unusable_fleet_input_is_a_one_line_error(exported_small, tmp_path):
    out = run_cli("fleet", str(exported_small[1]), str(tmp_path / "nothing-*"), "--out", str(tmp_path / "out"))
    assert out.returncode == 2 and "matches nothing" in out.stderr


@pytest.mark.slow
def test_a_node_killed_mid_run_has_its_logs_retried_on_the_other(exported_small, logs, tmp_path):
    from ray.cluster_utils import Cluster

    from snowlo.evaluation.fleet import FleetOptions, discover_logs, run_fleet

    found = discover_logs([str(logs / "list.txt")])
    options = FleetOptions(threads=1, retries=3, deployment=DeploymentOptions())
    calm = run_fleet(exported_small[1], found, tmp_path / "calm", FleetOptions(threads=1, cpus=2))
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0})
    doomed = cluster.add_node(num_cpus=1)
    cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    killed = []

    def kill_once(result):
        if not killed:
            cluster.remove_node(doomed, allow_graceful=False)
            killed.append(True)

    try:
        ray.init(address=cluster.address, include_dashboard=False, log_to_driver=False)
        stormy = run_fleet(exported_small[1], found, tmp_path / "stormy", options, on_result=kill_once)
    finally:
        ray.shutdown()
        cluster.shutdown()
    assert killed and all(r.status == "done" for r in stormy.results)
    table = lambda run: sorted((r.key, r.frames, r.t_rel, r.r_rel, r.ate, r.replaced) for r in run.results)  # noqa: E731
    assert table(stormy) == table(calm)  # the summary is complete and the same as the undisturbed run's


@pytest.mark.slow  # two drives run three ways (two of them in child processes): ~40 s
def test_the_fleet_bench_times_the_same_drives_three_ways(exported_small):
    _, model = exported_small
    out = run_cli("bench", "fleet", "--model-dir", str(model), "--drives", "2", "--frames", "5", "--workers", "2", "--json")
    figures = _summary(out)
    assert out.returncode == 0 and figures["frames"] == 10
    for how in ("snowlo run per drive, one after another", "one process, drives one after another", "snowlo fleet"):
        assert figures[f"{how}: s"] > 0 and figures[f"{how}: fps"] == pytest.approx(10 / figures[f"{how}: s"])
    assert figures["fleet / one process"] == pytest.approx(figures["snowlo fleet: fps"] / figures["one process, drives one after another: fps"])


# --- the reuse rule, checks before work, list files (no fleet run: each check is before Ray starts) ---


@pytest.fixture
def lookalike_logs(tmp_path):
    """Folders that look like logs, as discover_logs and the reuse rule take them (nothing here runs them): the
    layout of ``logs``, one small scan file each."""
    root = tmp_path / "lookalike"
    for vehicle, drive in (("vehicle-a", "drive61"), ("vehicle-a", "drive62"), ("vehicle-a", "drive63"), ("vehicle-b", "drive64")):
        (root / vehicle / drive / "velodyne").mkdir(parents=True)
        (root / vehicle / drive / "velodyne" / "000000.bin").write_bytes(np.arange(8, dtype=np.float32).tobytes() + drive.encode())
    (root / "list.txt").write_text("vehicle-a/drive61\nvehicle-a/drive62  # a comment\nvehicle-a/drive63\nvehicle-b/drive64\n")
    return root


def _stored(out, log, model_dir, options, key="drive", role="new"):
    """A result file as a finished fleet task writes it, made by ``model_dir`` on ``log``."""
    from snowlo.evaluation.fleet import LogResult, packed_model, result_fingerprint
    from snowlo.runtime.files import atomic_write_text, json_text

    fingerprint = result_fingerprint(packed_model(model_dir), log, options, None, role)
    record = {"fingerprint": fingerprint, "result": LogResult(str(log), key, role, "done", frames=5, t_rel=1.5).__dict__}
    return atomic_write_text(out / key / f"{role}.json", json_text(record), overwrite=True)


def _reweighted_copy(model_dir, copy):
    """A valid model directory with other weights: one initializer of a flow head halved, its sha256 updated."""
    import onnx

    from snowlo.runtime.manifest import open_model_dir, sha256_file

    shutil.copytree(model_dir, copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    graph = copy / manifest["graphs"]["flow_head0"]["file"]
    proto = onnx.load(graph)
    weights = next(init for init in proto.graph.initializer if init.data_type == onnx.TensorProto.FLOAT and len(init.dims) == 2)
    weights.CopyFrom(onnx.numpy_helper.from_array(onnx.numpy_helper.to_array(weights) * 0.5, weights.name))
    onnx.save(proto, graph)
    manifest["graphs"]["flow_head0"]["sha256"] = sha256_file(graph)
    (copy / "manifest.json").write_text(json.dumps(manifest))
    open_model_dir(copy)  # a model directory that verifies
    return copy


def test_a_stored_result_is_reused_only_for_the_same_model_options_and_recording(exported_small, lookalike_logs, tmp_path):
    from snowlo.evaluation.fleet import FleetOptions, packed_model, result_fingerprint, stored_result

    model_dir, options, out = exported_small[1], FleetOptions(), tmp_path / "out"
    drive = tmp_path / "a" / "drive"
    shutil.copytree(lookalike_logs / "vehicle-a" / "drive61", drive)
    path = _stored(out, drive, model_dir, options)
    same = lambda log=drive, m=model_dir, o=options: stored_result(path, result_fingerprint(packed_model(m), log, o, None, "new"))  # noqa: E731
    reused, why = same()
    assert why is None and reused.reused and reused.frames == 5 and reused.t_rel == 1.5
    other = _reweighted_copy(model_dir, tmp_path / "other")  # another model: the same architecture, other weights
    assert same(m=other)[0] is None and "another model" in same(m=other)[1]
    # another recording in a folder of the same name (the same key under OUT)
    elsewhere = tmp_path / "b" / "drive"
    shutil.copytree(lookalike_logs / "vehicle-a" / "drive62", elsewhere)
    assert same(log=elsewhere)[0] is None and "another recording" in same(log=elsewhere)[1]
    # the sibling: the same path, one of its scans rewritten since
    scan = sorted((drive / "velodyne").iterdir())[0]
    scan.write_bytes(scan.read_bytes())
    assert same()[0] is None and "this one changed" in same()[1]
    path = _stored(out, drive, model_dir, options)
    # other options
    robot = FleetOptions(deployment=DeploymentOptions(platform="robot"))
    assert same(o=robot)[0] is None and "other options" in same(o=robot)[1]
    assert same(o=FleetOptions(threads=2))[0] is not None  # two threads overlap the preparation: the same poses
    asks_parity = stored_result(path, result_fingerprint(packed_model(model_dir), drive, options, "ab" * 32, "new"))
    assert asks_parity[0] is None and "--parity" in asks_parity[1]  # made without parity: run again where it is asked for
    # damaged: truncated, a list, a result without its fields
    for damage in (path.read_text()[:40], "[1, 2]", json.dumps({"fingerprint": {}, "result": {"log": "x"}})):
        path.write_text(damage)
        assert same()[0] is None and "damaged result" in same()[1] and str(path) in same()[1]
    path.write_bytes(b"\xff\xfe not text")
    assert "damaged result" in same()[1]


def test_a_wrong_parity_checkpoint_is_refused_before_any_log_runs(exported_small, lookalike_logs, tmp_path, small_cfg):
    from dataclasses import replace

    from snowlo.model import SnowLO, save_checkpoint

    wrong = save_checkpoint(SnowLO(replace(small_cfg, cost_volume_k=small_cfg.cost_volume_k + 1)), tmp_path / "wrong.pt")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"PK\x03\x04 not a checkpoint")
    for checkpoint, says in ((wrong, "model config differs"), (garbage, "not a snowlo checkpoint")):
        out = run_cli("fleet", str(exported_small[1]), str(lookalike_logs / "vehicle-a"), "--out", str(tmp_path / "out"), "--parity", str(checkpoint))
        assert out.returncode == 2 and str(checkpoint) in out.stderr and says in out.stderr
        assert len(out.stderr.strip().splitlines()) == 1 and "weights_only" not in out.stderr and "Traceback" not in out.stderr
    assert not list((tmp_path / "out").glob("*/new"))  # nothing ran


def test_a_task_larger_than_any_machine_or_an_address_with_no_one_there_is_refused_at_once(exported_small, lookalike_logs, tmp_path):
    import os
    import socket
    import time

    def free_port() -> int:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]

    base = [str(exported_small[1]), str(lookalike_logs / "vehicle-a"), "--out", str(tmp_path / "out")]
    cases = [
        (["--threads", "3", "--cpus", "2"], "local Ray has 2"),
        (["--threads", str((os.cpu_count() or 1) + 1)], f"local Ray has {os.cpu_count()}"),  # the machine's CPUs, --cpus not given
        (["--address", f"127.0.0.1:{free_port()}"], "nothing answers"),
        (["--address", f"ray://127.0.0.1:{free_port()}"], "nothing answers"),  # the form docs/cli.md shows
    ]
    for extra, says in cases:
        t0 = time.perf_counter()
        out = run_cli("fleet", *base, *extra)
        assert out.returncode == 2 and says in out.stderr and len(out.stderr.strip().splitlines()) == 1, (extra, out.stderr)
        assert time.perf_counter() - t0 < 30


def test_list_files_that_loop_are_not_text_or_sit_in_a_globbed_folder(lookalike_logs, tmp_path):
    from snowlo.evaluation.fleet import discover_logs
    from snowlo.runtime.errors import UsageError

    selfish = tmp_path / "self.txt"
    selfish.write_text(f"{lookalike_logs / 'vehicle-a' / 'drive61'}\nself.txt\n")
    (tmp_path / "ping.txt").write_text("pong.txt\n")
    (tmp_path / "pong.txt").write_text(f"{lookalike_logs / 'vehicle-b'}\nping.txt\n")
    for looped in (selfish, tmp_path / "ping.txt"):
        with pytest.raises(UsageError, match="a loop of lists"):
            discover_logs([str(looped)])
    (tmp_path / "latin1.txt").write_bytes("Spur-Öl/drive61\n".encode("latin-1"))
    (tmp_path / "binary.txt").write_bytes(b"drive61\x00\x00\x00")
    for bad, says in (("latin1.txt", "not a UTF-8 text list"), ("binary.txt", "NUL bytes")):
        with pytest.raises(UsageError, match=says):
            discover_logs([str(tmp_path / bad)])
    # a glob over a folder of logs passes over the notes and READMEs beside them; a glob for .txt takes lists
    folder = tmp_path / "logs"
    shutil.copytree(lookalike_logs / "vehicle-a", folder)
    (folder / "notes.txt").write_text("drove in snow, sensor cleaned at noon\n")
    (folder / "README.md").write_text("# logs\n")
    assert [p.name for p in discover_logs([str(folder / "*")])] == ["drive61", "drive62", "drive63"]
    assert [p.name for p in discover_logs([str(lookalike_logs / "*.txt")])] == ["drive61", "drive62", "drive63", "drive64"]
    with pytest.raises(UsageError, match="notes.txt:1: .*no such recording"):  # named as a list, it is read as one, by line
        discover_logs([str(folder / "notes.txt")])
