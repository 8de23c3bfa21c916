"""snowlo fleet on a real Ray: a local one with two CPUs and a two-node cluster on this machine, one node killed mid-run."""

from __future__ import annotations

import json
import shutil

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


@pytest.mark.slow  # a second export and two fleet runs of both models: ~50 s
def test_compare_runs_two_exports_side_by_side(exported_small, logs, tmp_path):
    import torch

    from snowlo.export import export_model
    from snowlo.model import load_checkpoint, save_checkpoint

    model = load_checkpoint(exported_small[0])
    with torch.no_grad():
        model.flow_heads[0].to_flow.weight.mul_(0.5)  # another checkpoint: other weights, the same architecture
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
