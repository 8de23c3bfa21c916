"""Fuzzing the scan readers and manifest.json (hypothesis): truncations, header edits and byte flips
end in a domain error (ScanError / ModelDirError) or a valid scan, never another exception.

Bounded for CI (``FUZZ_EXAMPLES``, default 150 per test); set it higher for a long run."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from snowlo.runtime.io import Scan, ScanError, read_scan
from snowlo.runtime.manifest import ModelDirError, open_model_dir

EXAMPLES = int(os.environ.get("FUZZ_EXAMPLES", "150"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture], database=None)


def _seeds(tmp_path_factory) -> dict[str, bytes]:
    """One honest file of each format (20 points with intensity), as bytes."""
    root = tmp_path_factory.mktemp("seeds")
    rng = np.random.default_rng(0)
    cloud = np.c_[rng.normal(0, 10, (20, 3)), rng.uniform(0, 255, 20)].astype(np.float32)
    cloud.tofile(root / "a.bin")
    np.save(root / "a.npy", cloud)
    header = "VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 20\nHEIGHT 1\nPOINTS 20\nDATA binary\n"
    (root / "a.pcd").write_bytes(header.encode() + cloud.tobytes())
    ascii_pcd = header.replace("DATA binary", "DATA ascii").encode() + "\n".join(" ".join(f"{v:.4f}" for v in row) for row in cloud).encode() + b"\n"
    (root / "b.pcd").write_bytes(ascii_pcd)
    ply = (
        "ply\nformat binary_little_endian 1.0\nelement vertex 20\nproperty float x\nproperty float y\nproperty float z\nproperty float intensity\nend_header\n"
    )
    (root / "a.ply").write_bytes(ply.encode() + cloud.tobytes())
    ascii_ply = ply.replace("binary_little_endian", "ascii").encode() + "\n".join(" ".join(f"{v:.4f}" for v in row) for row in cloud).encode() + b"\n"
    (root / "b.ply").write_bytes(ascii_ply)
    return {name: (root / name).read_bytes() for name in ("a.bin", "a.npy", "a.pcd", "b.pcd", "a.ply", "b.ply")}


@pytest.fixture(scope="module")
def seeds(tmp_path_factory):
    return _seeds(tmp_path_factory)


def _mutate(data: bytes, draw) -> bytes:
    """A truncation, a few byte flips, or a header line edited (numbers replaced by others)."""
    kind = draw(st.sampled_from(["truncate", "flip", "header", "insert"]))
    if kind == "truncate":
        return data[: draw(st.integers(0, len(data)))]
    if kind == "flip":
        out = bytearray(data)
        for _ in range(draw(st.integers(1, 8))):
            i = draw(st.integers(0, len(out) - 1))
            out[i] = draw(st.integers(0, 255))
        return bytes(out)
    if kind == "insert":
        i = draw(st.integers(0, len(data)))
        return data[:i] + draw(st.binary(min_size=1, max_size=16)) + data[i:]
    number = draw(st.sampled_from([b"-1", b"0", b"3", b"20", b"99999999999", b"1e400", b"nan", b"x"]))
    head, sep, body = data.partition(b"20")  # the point count, wherever a header states it
    return head + number + body if sep else data


@pytest.mark.filterwarnings("ignore:.*no intensity field")  # a mutated header may drop the field: a valid scan
@FUZZ
@given(data=st.data())
def test_scan_readers_end_in_a_scan_or_a_scan_error(seeds, tmp_path, data):
    name = data.draw(st.sampled_from(sorted(seeds)))
    mutated = _mutate(seeds[name], data.draw)
    path = tmp_path / name
    path.write_bytes(mutated)
    try:
        scan = read_scan(path)
    except ScanError as exc:
        assert name in str(exc)  # the message names the file
        return
    assert isinstance(scan, Scan) and scan.xyz.ndim == 2 and scan.xyz.shape[1] == 3
    assert scan.xyz.nbytes <= 2 * max(len(mutated), 64) * 4  # no allocation beyond the file's honest size (float32 copies)


@pytest.fixture(scope="module")
def manifest_seed(exported_small):
    _, model_dir = exported_small
    return model_dir


@FUZZ
@given(data=st.data())
def test_manifest_edits_end_in_a_model_or_a_model_dir_error(manifest_seed, tmp_path, data):
    model_dir = tmp_path / "model"
    if model_dir.exists():
        shutil.rmtree(model_dir)
    shutil.copytree(manifest_seed, model_dir, copy_function=os.link)  # hard links: the graphs stay untouched
    manifest = (manifest_seed / "manifest.json").read_bytes()
    (model_dir / "manifest.json").unlink()
    if data.draw(st.booleans()):
        mutated = _mutate(manifest, data.draw)
    else:  # a structural edit: one key of one graph entry replaced by another value
        tables = json.loads(manifest)
        graph = data.draw(st.sampled_from(sorted(tables["graphs"])))
        key = data.draw(st.sampled_from(["file", "sha256", "inputs", "outputs"]))
        tables["graphs"][graph][key] = data.draw(st.one_of(st.none(), st.integers(), st.text(max_size=20), st.lists(st.integers(), max_size=3)))
        mutated = json.dumps(tables).encode()
    (model_dir / "manifest.json").write_bytes(mutated)
    try:
        model = open_model_dir(model_dir)
    except ModelDirError:
        return
    assert set(model.graph_bytes) == set(model.specs)


STREAM_EXAMPLES = int(os.environ.get("FUZZ_STREAM_EXAMPLES", "60"))


@pytest.fixture(scope="module")
def stream_reference(exported_small, tmp_path_factory):
    """Three scans of the analytic scene and the unedited directory's poses on them."""
    from snowlo.runtime.odometry import Odometry
    from snowlo.sim.synthetic import scene_points

    rng = np.random.default_rng(5)
    scans = []
    for i in range(3):
        xyz, _ = scene_points(4000, rng)
        scans.append(Scan(xyz + np.array([0.3 * i, 0.0, 0.0]), rng.uniform(0.1, 1.0, len(xyz)), name=f"s{i}"))
    odometry = Odometry(exported_small[1])
    return scans, np.stack([odometry.register(s) for s in scans])


_VALUES = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**40), 2**40), st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=False), st.text(max_size=8),
    st.lists(st.integers(-5, 10**6), max_size=5), st.dictionaries(st.text(max_size=4), st.integers(), max_size=2),
)  # fmt: skip


@settings(max_examples=STREAM_EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture], database=None)
@given(data=st.data())
def test_manifest_value_edits_are_refused_or_change_no_pose(manifest_seed, stream_reference, tmp_path, data):
    """An edited value (a config field, a tolerance, a graph entry, a nesting, a huge number) ends in a one-line
    error of the model directory, or a stream whose poses are those of the unedited directory: never another
    exception, never other poses."""
    from snowlo.runtime.errors import SnowloError
    from snowlo.runtime.odometry import Odometry

    model_dir = tmp_path / "model"
    if model_dir.exists():
        shutil.rmtree(model_dir)
    shutil.copytree(manifest_seed, model_dir, copy_function=os.link)
    tables = json.loads((manifest_seed / "manifest.json").read_text())
    where = data.draw(st.sampled_from(["config", "parity_tolerances", "graph", "top", "nest"]))
    if where == "config":
        tables["config"][data.draw(st.sampled_from(sorted(tables["config"])))] = data.draw(_VALUES)
    elif where == "parity_tolerances":
        tables["parity_tolerances"][data.draw(st.sampled_from(sorted(tables["parity_tolerances"])))] = data.draw(_VALUES)
    elif where == "graph":
        graph = data.draw(st.sampled_from(sorted(tables["graphs"])))
        tables["graphs"][graph][data.draw(st.sampled_from(sorted(tables["graphs"][graph])))] = data.draw(_VALUES)
    elif where == "top":
        tables[data.draw(st.sampled_from(sorted(tables)))] = data.draw(_VALUES)
    else:
        tables = {"config": tables} if data.draw(st.booleans()) else [tables]
    (model_dir / "manifest.json").unlink()
    (model_dir / "manifest.json").write_text(json.dumps(tables))
    scans, reference = stream_reference
    try:
        odometry = Odometry(model_dir)
        poses = np.stack([odometry.register(s) for s in scans])
    except SnowloError as exc:
        assert len(str(exc).splitlines()) == 1 and str(model_dir) in str(exc)
        return
    np.testing.assert_array_equal(poses, reference)
