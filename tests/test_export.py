"""Export, the torch-free runtime and export parity, on real files and real onnxruntime sessions."""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import onnx
import pytest
import torch

from snowlo.evaluation.bench import simulated_scans
from snowlo.export import check_parity, export_model
from snowlo.export.exporter import ExportError
from snowlo.model import FrameInputs, ModelConfig, SnowLO, load_checkpoint, save_checkpoint
from snowlo.runtime.geometry import prepare_frame
from snowlo.runtime.manifest import MANIFEST_FORMAT, ModelDirError, open_model_dir, sha256_file
from snowlo.runtime.odometry import Odometry
from snowlo.runtime.refine import Refinement
from snowlo.runtime.sessions import InputError
from snowlo.sim.synthetic import scene_points, se3, synthetic_frames

from .conftest import pair_frames


@pytest.fixture
def small(exported_small):
    return exported_small


def lively(model: SnowLO) -> SnowLO:
    with torch.no_grad():
        for head in model.flow_heads:
            head.to_flow.weight.mul_(30.0)
    return model


def test_model_directory_contents(small):
    ckpt, model_dir = small
    manifest = json.loads((model_dir / "manifest.json").read_text())
    cfg = ModelConfig.small()
    assert manifest["format"] == MANIFEST_FORMAT and manifest["opset"] >= 18
    assert manifest["config"] == json.loads(json.dumps(cfg.to_dict())) and manifest["config_hash"] == cfg.config_hash()
    assert set(manifest["graphs"]) == {"encoder", "flow_head0", "flow_head1", "flow_head2", "flow_head3"}
    assert {"torch_version", "onnx_version", "snowlo_version", "parity_tolerances"} <= set(manifest)
    assert manifest["checkpoint"]["sha256"] == sha256_file(ckpt)
    for name, entry in manifest["graphs"].items():
        path = model_dir / entry["file"]
        assert entry["sha256"] == sha256_file(path)
        graph = onnx.load(path)
        onnx.checker.check_model(graph, full_check=True)
        assert {p.key: p.value for p in graph.metadata_props}["snowlo_config_hash"] == cfg.config_hash()
        assert max(o.version for o in graph.opset_import if o.domain in ("", "ai.onnx")) >= 18
        # point counts are symbolic, named as in the manifest
        for value, spec in zip(graph.graph.input, entry["inputs"]):
            dims = [d.dim_param or d.dim_value for d in value.type.tensor_type.shape.dim]
            assert dims == spec["dims"], (name, value.name)
    assert "n0" in manifest["graphs"]["encoder"]["inputs"][0]["dims"]


def test_graphs_gather_rows_and_tiny_weights_export_as_zero(small):
    # rows are gathered with Gather (no GatherElements over an index expanded to every channel), and
    # weights that decayed to denormals (conftest puts some in) are written as 0 and counted in the
    # manifest; test_parity_small_config_at_two_point_counts compares the unflushed checkpoint with them
    ckpt, model_dir = small
    model = load_checkpoint(ckpt)
    assert 0 < model.encoder.ppwp.mpwp.w_q2.weight.abs().max() < 1e-30
    manifest = json.loads((model_dir / "manifest.json").read_text())
    flushed = manifest["flushed_weights"]
    expected = {"encoder.ppwp.mpwp.w_q2.weight": model.encoder.ppwp.mpwp.w_q2.weight.numel(), "flow_heads.0.to_flow.weight": 1}
    assert flushed["tensors"] == expected and flushed["count"] == sum(expected.values()) and flushed["below"] == 1e-30
    for name in manifest["graphs"]:
        graph = onnx.load(model_dir / f"{name}.onnx")
        ops = {node.op_type for node in graph.graph.node}
        assert "GatherElements" not in ops and "Gather" in ops, name
        for init in graph.graph.initializer:
            values = np.abs(onnx.numpy_helper.to_array(init))
            assert not ((values > 0) & (values < 1e-30)).any(), (name, init.name)


@pytest.mark.slow
def test_the_l0_attention_exports_as_one_fused_node_and_portable_graphs_compute_the_same(small, tmp_path):
    # default: the non-local block's N0 x N0 attention is one onnxruntime MultiHeadAttention (flash
    # on CPU), the patch attentions stay plain; "portable" writes default-domain ops only. The plain
    # graph is the reference: both must give the same encoder outputs on the same inputs.
    import onnxruntime as ort

    from snowlo.runtime.sessions import session_options

    ckpt, fused_dir = small
    portable_dir = export_model(ckpt, tmp_path / "portable", attention="portable")
    graphs = {kind: onnx.load(d / "encoder.onnx") for kind, d in (("fused", fused_dir), ("portable", portable_dir))}
    fused_nodes = [(n.op_type, n.domain) for n in graphs["fused"].graph.node if n.domain not in ("", "ai.onnx")]
    assert fused_nodes == [("MultiHeadAttention", "com.microsoft")]
    assert all(n.domain in ("", "ai.onnx") for n in graphs["portable"].graph.node)
    assert {"Softmax", "MatMul"} <= {n.op_type for n in graphs["portable"].graph.node}
    assert json.loads((fused_dir / "manifest.json").read_text())["attention_kernel"] == "fused"
    assert json.loads((portable_dir / "manifest.json").read_text())["attention_kernel"] == "portable"
    frame = pair_frames(ModelConfig.small(), se3(0.0, 0.0, 0.05, (0.3, 0.1, 0.0)))[0]
    arrays = frame.arrays()
    outputs = {}
    for kind, d in (("fused", fused_dir), ("portable", portable_dir)):
        session = ort.InferenceSession(str(d / "encoder.onnx"), session_options(None), providers=["CPUExecutionProvider"])
        outputs[kind] = session.run(None, {i.name: arrays[i.name][None] for i in session.get_inputs()})
    for got, want in zip(outputs["fused"], outputs["portable"]):
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
    with pytest.raises(ExportError, match="attention kernel 'flash'"):
        export_model(ckpt, tmp_path / "bad", attention="flash")


def test_export_refuses_to_overwrite_and_names_the_folder(small, tmp_path):
    ckpt, model_dir = small
    with pytest.raises(ExportError, match=str(model_dir) + ".*already exists"):
        export_model(ckpt, model_dir)


def test_export_is_reproducible(small, tmp_path):
    # the same checkpoint gives the same graph bytes (the tracer's stack traces, which hold the
    # install's paths, are dropped): one graph traced again matches the one in the exported directory
    from snowlo.export.exporter import FLUSH_BELOW, example_inputs, export_graph, flush_tiny_weights, graph_module
    from snowlo.runtime.graphs import flow_head_spec

    ckpt, model_dir = small
    model = load_checkpoint(ckpt)
    flush_tiny_weights(model, FLUSH_BELOW)  # as export_model does
    spec = flow_head_spec(model.config, 3)
    again = tmp_path / spec.file
    export_graph(graph_module(model, spec), example_inputs(model)[spec.name], spec, again, model.config.config_hash())
    manifest = json.loads((model_dir / "manifest.json").read_text())
    assert sha256_file(again) == manifest["graphs"][spec.name]["sha256"]
    assert not any(node.metadata_props for node in onnx.load(model_dir / "encoder.onnx").graph.node)


def test_parity_small_config_at_two_point_counts(small):
    ckpt, model_dir = small
    report = check_parity(ckpt, model_dir, frames=3)
    assert report.ok, report.to_dict()
    assert report.pairs == 2 and {d.name for d in report.outputs} >= {"encoder.weights0", "flow_head0.scene_flow"}
    assert all(n.queries > 0 for n in report.neighbours)
    # the motion is real, so the comparison is not between two identities
    frames, _ = synthetic_frames(ModelConfig.small(), 2, seed=1)
    est = Odometry(model_dir).estimate_encoded(*(Odometry(model_dir).encode(f) for f in (frames[1], frames[0])))
    assert np.linalg.norm(est.pose[:3, 3]) > 1e-3
    # a point count other than the export example's (512 -> 1024 points at l0)
    other = dataclasses.replace(ModelConfig.small(), points_per_level=(1024, 256, 64, 16))
    frames, _ = synthetic_frames(other, 3, seed=7)
    report = check_parity(ckpt, model_dir, test_frames=frames)
    assert report.ok, report.to_dict()
    assert report.outputs[0].shape[1] in (16, 64, 256, 1024)
    assert any(d.shape == (1, 1024, 3) for d in report.outputs)


@pytest.mark.slow
def test_the_superpoint_variant_exports_its_fused_attention_with_parity(tmp_path):
    # the cheaper non-local block (keys and values at the l3 superpoints) goes through the same
    # fused attention node, with N0 queries and N3 keys
    torch.manual_seed(3)
    model = lively(SnowLO(ModelConfig.small(nonlocal_variant="superpoint")))
    ckpt = save_checkpoint(model, tmp_path / "superpoint.pt")
    model_dir = export_model(ckpt, tmp_path / "model")
    nodes = [n.op_type for n in onnx.load(model_dir / "encoder.onnx").graph.node if n.domain == "com.microsoft"]
    assert nodes == ["MultiHeadAttention"]
    report = check_parity(ckpt, model_dir, frames=3)
    assert report.ok, report.to_dict()


def test_parity_against_another_checkpoint_fails(small, tmp_path):
    _, model_dir = small
    torch.manual_seed(99)
    other = save_checkpoint(lively(SnowLO(ModelConfig.small())), tmp_path / "other.pt")
    report = check_parity(other, model_dir, frames=2)
    assert not report.ok
    assert any(not d.ok for d in report.outputs)
    assert any("different checkpoint" in n for n in report.notes)


def test_tampered_missing_and_unknown_format_model_dirs(small, tmp_path):
    _, model_dir = small
    bad = tmp_path / "bad"
    shutil.copytree(model_dir, bad)
    data = bytearray((bad / "flow_head1.onnx").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (bad / "flow_head1.onnx").write_bytes(bytes(data))
    with pytest.raises(ModelDirError, match=r"flow_head1\.onnx: sha256 .* does not match the manifest"):
        Odometry(bad)
    (bad / "flow_head1.onnx").unlink()
    with pytest.raises(ModelDirError, match=r"flow_head1\.onnx: graph 'flow_head1' is missing"):
        open_model_dir(bad)
    manifest = json.loads((model_dir / "manifest.json").read_text())
    shutil.rmtree(bad)
    shutil.copytree(model_dir, bad)
    (bad / "manifest.json").write_text(json.dumps(dict(manifest, format="snowlo-model/7")))
    with pytest.raises(ModelDirError, match=r"manifest\.json: unknown model-directory format 'snowlo-model/7'.*Re-export"):
        open_model_dir(bad)
    with pytest.raises(ModelDirError, match="not a directory"):
        open_model_dir(tmp_path / "nowhere")


def test_wrong_input_shape_or_dtype_is_a_clear_error(small):
    _, model_dir = small
    odo = Odometry(model_dir)
    frames, _ = synthetic_frames(ModelConfig.small(), 1)
    feeds = {k: v[None] for k, v in frames[0].arrays().items() if k in odo.sessions["encoder"].spec.input_names}
    with pytest.raises(InputError, match="encoder: input 'xyz' must be float32, got float64"):
        odo.sessions["encoder"].run(dict(feeds, xyz=feeds["xyz"].astype(np.float64)))
    with pytest.raises(InputError, match="encoder: input 'patch_idx' axis 2 must be 32"):
        odo.sessions["encoder"].run(dict(feeds, patch_idx=feeds["patch_idx"][:, :, :5]))
    with pytest.raises(InputError, match=r"encoder: input 'normals' axis 1 \(n0\) is 100 but another input has n0=512"):
        odo.sessions["encoder"].run(dict(feeds, normals=feeds["normals"][:, :100]))


def test_runtime_exported_graphs_follow_torch_at_another_point_count(small):
    """Same weights, 2048 points at l0 instead of 512: torch and the runtime still agree."""
    ckpt, model_dir = small
    cfg = dataclasses.replace(ModelConfig.small(), points_per_level=(2048, 512, 128, 32))
    model = SnowLO(cfg).eval()
    model.load_state_dict(load_checkpoint(ckpt).state_dict())
    src, tgt = prepare_pair(cfg)
    odo = Odometry(model_dir)
    runtime = odo.estimate_encoded(odo.encode(src), odo.encode(tgt))
    with torch.no_grad():
        torch_pose = model(FrameInputs.from_frames([src]), FrameInputs.from_frames([tgt])).pose[0].numpy()
    np.testing.assert_allclose(runtime.pose, torch_pose, atol=1e-5)
    assert runtime.graph_outputs["flow_head0.scene_flow"].shape == (1, 2048, 3)


def prepare_pair(cfg):
    rng = np.random.default_rng(5)
    out = []
    for motion in (se3(rz=0.01, t=(0.5, 0, 0)), np.eye(4)):
        xyz, n = scene_points(cfg.points_per_level[0], rng)
        inv = np.linalg.inv(motion)
        out.append(prepare_frame(xyz @ inv[:3, :3].T + inv[:3, 3], n @ inv[:3, :3].T, rng.uniform(0.1, 1, len(xyz)), cfg))
    return out


def test_runtime_runs_where_torch_open3d_and_matplotlib_cannot_be_imported(small, tmp_path):
    # the vehicle install: no torch, no Open3D, no matplotlib; scans from .bin and .pcd files
    _, model_dir = small
    script = textwrap.dedent(
        f"""
        import sys, importlib.abc
        BLOCKED = ("torch", "open3d", "matplotlib")
        class Blocked(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in BLOCKED:
                    raise ImportError(name + " is blocked in this test")
        sys.meta_path.insert(0, Blocked())
        for name in BLOCKED:
            try:
                __import__(name)
            except ImportError:
                pass
            else:
                raise SystemExit(name + " import was not blocked")
        from pathlib import Path
        import numpy as np
        from snowlo.runtime import Odometry, Scan, read_scan
        from snowlo.sim.synthetic import scene_points, se3
        rng = np.random.default_rng(0)
        folder = Path({str(tmp_path)!r})
        paths = []
        for i in range(3):
            xyz, _ = scene_points(20000, rng)
            inv = np.linalg.inv(se3(rz=0.01 * i, t=(0.5 * i, 0, 0)))
            cloud = np.c_[xyz @ inv[:3, :3].T + inv[:3, 3], rng.uniform(1, 255, len(xyz))].astype(np.float32)
            if i == 2:  # a binary PCD, as PCL writes it
                header = "VERSION 0.7\\nFIELDS x y z intensity\\nSIZE 4 4 4 4\\nTYPE F F F F\\nCOUNT 1 1 1 1\\n"
                header += f"WIDTH {{len(cloud)}}\\nHEIGHT 1\\nPOINTS {{len(cloud)}}\\nDATA binary\\n"
                paths.append(folder / "2.pcd")
                paths[-1].write_bytes(header.encode() + cloud.tobytes())
            else:
                paths.append(folder / f"{{i}}.bin")
                cloud.tofile(paths[-1])
        scans = [read_scan(p) for p in paths]
        from snowlo.runtime.sources import open_sequence  # every source module, the recording reader included
        assert len(open_sequence(folder)) == 3
        odo = Odometry({str(model_dir)!r}, threads=1)
        pose = odo.estimate(scans[1], scans[0])
        assert pose.shape == (4, 4) and np.isfinite(pose).all()
        worlds = [odo.register(s) for s in scans]
        assert np.array_equal(worlds[0], np.eye(4)) and np.isfinite(worlds[2]).all()
        assert not any(m.split(".")[0] in BLOCKED for m in sys.modules)
        print("OK", [m for m in sys.modules if m.startswith("snowlo")])
        """
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.startswith("OK")


def test_streaming_register_runs_the_encoder_once_per_frame(small):
    _, model_dir = small
    # the guard needs history that estimate() has not; estimate() starts from the identity, so no prior here;
    # and estimate() refines against the one target scan, so no local map either (map_scans=1)
    one_scan = Refinement(map_scans=1)
    odo = Odometry(model_dir, threads=1, motion_limits=None, constant_velocity_prior=False, refinement=one_scan)
    rng = np.random.default_rng(3)
    from snowlo.runtime import Scan

    scans = []
    for i in range(4):
        xyz, _ = scene_points(20000, rng)
        inv = np.linalg.inv(se3(rz=0.01 * i, t=(0.6 * i, 0, 0)))
        scans.append(Scan(xyz @ inv[:3, :3].T + inv[:3, 3], rng.uniform(1, 255, len(xyz))))
    calls = []
    encode = odo.encode
    odo.encode = lambda frame: calls.append(1) or encode(frame)
    worlds = [odo.register(s) for s in scans]
    assert len(calls) == 4  # once per frame: frame t is reused as the target of pair (t+1, t)
    # the streamed world poses are the running product of the pairwise estimates
    pairwise = [odo.estimate(scans[i + 1], scans[i]) for i in range(3)]
    want = np.eye(4)
    for i, rel in enumerate(pairwise):
        want = want @ rel
        np.testing.assert_allclose(worlds[i + 1], want, atol=1e-9)
    # and a second run over the same scans gives the same poses, bit for bit
    again = Odometry(model_dir, threads=1, motion_limits=None, constant_velocity_prior=False, refinement=one_scan)
    np.testing.assert_array_equal(np.array([again.register(s) for s in scans]), np.array(worlds))
    # with the local map (the default) the streamed poses are as deterministic, and differ from the pairwise ones
    mapped = [Odometry(model_dir, threads=1, motion_limits=None, constant_velocity_prior=False) for _ in range(2)]
    runs = [np.array([o.register(s) for s in scans]) for o in mapped]
    np.testing.assert_array_equal(runs[0], runs[1])
    assert not np.allclose(runs[0][-1], worlds[-1], atol=1e-9)


def test_the_constant_velocity_prior_starts_each_step_from_the_previous_one_as_torch_does(small):
    ckpt, model_dir = small
    model = load_checkpoint(ckpt).eval()
    cfg = model.config
    rng = np.random.default_rng(8)
    frames = []
    for i in range(3):  # 0.8 m and 0.02 rad per frame
        xyz, n = scene_points(cfg.points_per_level[0], rng)
        inv = np.linalg.inv(se3(rz=0.02 * i, t=(0.8 * i, 0, 0)))
        frames.append(prepare_frame(xyz @ inv[:3, :3].T + inv[:3, 3], n @ inv[:3, :3].T, rng.uniform(0.1, 1, len(xyz)), cfg))
    # the prior is on by default; the refinement off, so that the streamed steps are the network's own
    odo = Odometry(model_dir, threads=1, motion_limits=None, ground_alignment=None, refinement=None)
    worlds = [odo.register_frame(f) for f in frames]
    first = np.linalg.inv(worlds[0]) @ worlds[1]
    second = np.linalg.inv(worlds[1]) @ worlds[2]
    encoded = [odo.encode(f) for f in frames]
    np.testing.assert_allclose(first, odo.estimate_encoded(encoded[1], encoded[0]).pose, atol=1e-12)  # no prior yet
    from_prior = odo.estimate_encoded(encoded[2], encoded[1], initial=first).pose
    np.testing.assert_allclose(second, from_prior, atol=1e-12)
    assert not np.allclose(from_prior, odo.estimate_encoded(encoded[2], encoded[1]).pose, atol=1e-9)  # the start matters
    with torch.no_grad():  # the torch model, started from the same prior, gives the same step
        inputs = [FrameInputs.from_frames([f]) for f in frames]
        torch_pose = model(inputs[2], inputs[1], initial=torch.from_numpy(first)[None]).pose[0].numpy()
    np.testing.assert_allclose(from_prior, torch_pose, atol=1e-5)


def graphs_run(odometry: Odometry) -> list[str]:
    """The names of the graphs ``odometry`` runs from now on, in order."""
    ran = []
    for name, session in odometry.sessions.items():
        session.on_run = lambda feeds, name=name: ran.append(name)
    return ran


def test_finest_level_stops_the_coarse_to_fine_estimate_at_that_level_without_running_the_finer_heads(small):
    _, model_dir = small
    cfg = load_checkpoint(small[0]).config
    rng = np.random.default_rng(9)
    xyz, n = scene_points(cfg.points_per_level[0], rng)
    inv = np.linalg.inv(se3(rz=0.03, t=(0.6, 0.1, 0)))
    frames = [prepare_frame(p, m, rng.uniform(0.1, 1, len(xyz)), cfg) for p, m in ((xyz, n), (xyz @ inv[:3, :3].T + inv[:3, 3], n @ inv[:3, :3].T))]
    odo = Odometry(model_dir, threads=1)
    source, target = odo.encode(frames[1]), odo.encode(frames[0])
    ran = graphs_run(odo)
    full = odo.estimate_encoded(source, target)  # the whole network by default, as parity compares it
    assert ran == ["flow_head3", "flow_head2", "flow_head1", "flow_head0"]
    for finest in (1, 2):
        ran.clear()
        short = odo.estimate_encoded(source, target, finest_level=finest)
        assert ran == [f"flow_head{l}" for l in range(3, finest - 1, -1)]
        # the levels it runs are the full estimate's, to the bit; the finer ones leave the pose as it is
        np.testing.assert_array_equal(short.pose, full.level_poses[finest])
        assert all(np.array_equal(short.level_poses[l], full.level_poses[finest]) for l in range(finest))
        assert not np.allclose(short.pose, full.pose, atol=1e-9)  # level 0 still moved the full estimate
    with pytest.raises(ValueError, match="finest_level must be a pyramid level 0..3"):
        odo.estimate_encoded(source, target, finest_level=4)
    with pytest.raises(ValueError, match="finest_level must be a pyramid level 0..3"):
        Odometry(model_dir, finest_level=-1)


def test_streaming_runs_every_head_by_default_and_stops_at_the_finest_level_it_is_given(small):
    _, model_dir = small
    scans = simulated_scans(2)
    for options, heads in (({}, [3, 2, 1, 0]), ({"finest_level": 1}, [3, 2, 1]), ({"finest_level": 2, "refinement": None}, [3, 2])):
        odo = Odometry(model_dir, threads=1, **options)
        ran = graphs_run(odo)
        odo.register(scans[0])
        odo.register(scans[1])
        assert ran == ["encoder", "encoder", *(f"flow_head{l}" for l in heads)], options


@pytest.mark.slow
def test_parity_default_configuration_at_two_point_counts(tmp_path):
    torch.manual_seed(0)
    ckpt = save_checkpoint(SnowLO(ModelConfig()), tmp_path / "default.pt")
    model_dir = export_model(ckpt, tmp_path / "model")
    report = check_parity(ckpt, model_dir, frames=2)
    assert report.ok, report.to_dict()
    other = dataclasses.replace(ModelConfig(), points_per_level=(4096, 1024, 256, 128))
    frames, _ = synthetic_frames(other, 2, seed=3)
    report = check_parity(ckpt, model_dir, test_frames=frames)
    assert report.ok, report.to_dict()
    assert any(d.shape == (1, 4096, 3) for d in report.outputs)


def test_neighbour_sets_that_differ_only_where_candidates_tie_are_the_same_search():
    from snowlo.export.parity import compare_neighbour_sets

    # one query at the origin; reference points at 1, 2, 3 m and two at exactly 4 m, one at 5 m
    ref = np.array([[1, 0, 0], [0, 2, 0], [0, 0, 3], [4, 0, 0], [0, -4, 0], [5, 0, 0]], dtype=np.float32)
    query = np.zeros((1, 3), np.float32)
    nearest = np.array([[0, 1, 2, 3]])
    assert compare_neighbour_sets(ref, query, nearest, np.array([[2, 1, 0, 3]])) == (0, 0)  # same set, other order
    assert compare_neighbour_sets(ref, query, nearest, np.array([[0, 1, 2, 4]])) == (0, 1)  # the other 4 m point: a tie
    assert compare_neighbour_sets(ref, query, nearest, np.array([[0, 1, 2, 5]])) == (1, 0)  # the 5 m point: a different search
    assert compare_neighbour_sets(ref, query, nearest, np.array([[0, 1, 2, 5]]), tie_m=1.5) == (0, 1)
