"""int8 and fp16 graphs (issue 12, item 7): a model directory's graphs quantized or halved, timed and
compared with the float32 graphs on the same inputs, in one process.

    .venv/bin/python scripts/low_precision_graphs.py MODEL_DIR [--scans 4] [--repeat 10] [--json]

int8: each graph's MatMul / Gemm weights quantized to int8 by onnxruntime's ``quantize_dynamic``
(activations quantized per run). fp16: every float tensor in float16 (onnxruntime.transformers'
``convert_float_to_float16``, inputs and outputs kept float32). Printed per graph and kind: the
median ms on the inputs the graph saw in a pair beside float32, and the outputs' largest difference
from float32 relative to the output's largest magnitude; then, over consecutive simulated pairs, the
network's pose (no refinement, no ground alignment) with all graphs of the kind against float32,
beside the manifest's parity tolerances. An experiment, not a deployment: the graphs are written to a
temporary folder, never into a model directory.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnxruntime.quantization import QuantType, quantize_dynamic
from onnxruntime.transformers.float16 import convert_float_to_float16

from snowlo.evaluation.bench import median_ms, simulated_scans
from snowlo.runtime.odometry import Odometry, session_options
from snowlo.runtime.solver import rotation_angle


def int8_graph(source: Path, out: Path) -> None:
    quantize_dynamic(source, out, weight_type=QuantType.QInt8, op_types_to_quantize=["MatMul", "Gemm"])


def fp16_graph(source: Path, out: Path) -> None:
    onnx.save(convert_float_to_float16(onnx.load(source), keep_io_types=True), out)


KINDS = {"int8": int8_graph, "fp16": fp16_graph}


def captured_inputs(odo: Odometry, frames) -> dict[str, dict[str, np.ndarray]]:
    """Every graph's feeds in one pair (frames[1] onto frames[0])."""
    feeds = {"encoder": {k: v[None] for k, v in frames[0].arrays().items()}}
    encoded = [odo.encode(f) for f in frames[:2]]
    for name, session in odo.sessions.items():
        session.on_run = lambda f, name=name: feeds.setdefault(name, f)
    odo.estimate_encoded(encoded[1], encoded[0])
    for session in odo.sessions.values():
        session.on_run = None
    return feeds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("model_dir", type=Path)
    parser.add_argument("--scans", type=int, default=4, help="consecutive simulated scans (pairs: scans - 1)")
    parser.add_argument("--repeat", type=int, default=10)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    odo = Odometry(args.model_dir, refinement=None, ground_alignment=None, motion_limits=None)
    frames = [odo.prepare(s) for s in simulated_scans(args.scans)]
    feeds = captured_inputs(odo, frames)
    options = session_options(None)
    graphs, poses = [], {}
    pairs = list(zip(frames, frames[1:]))
    network_poses = lambda: [odo.estimate_encoded(odo.encode(s), odo.encode(t)).pose for t, s in pairs]  # noqa: E731
    float32 = {name: session.session for name, session in odo.sessions.items()}
    poses["fp32"] = network_poses()
    with tempfile.TemporaryDirectory() as tmp:
        for kind, convert in KINDS.items():
            for name, session in odo.sessions.items():
                path = Path(tmp) / f"{name}.{kind}.onnx"
                convert(odo.model_dir.graph_path(name), path)
                low = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
                inputs = {t.name: feeds[name][t.name] for t in session.spec.inputs}
                outputs = zip(float32[name].run(None, inputs), low.run(None, inputs))
                diff = max(float(np.abs(a - b).max() / max(float(np.abs(a).max()), 1e-12)) for a, b in outputs)
                fp32_ms = median_ms(lambda: float32[name].run(None, inputs), args.repeat)  # noqa: B023 (called at once)
                low_ms = median_ms(lambda: low.run(None, inputs), args.repeat)  # noqa: B023
                graphs.append({"kind": kind, "graph": name, "fp32_ms": fp32_ms, "ms": low_ms, "max_rel_diff": diff})
                session.session = low  # the pipeline with this kind's graphs in place of float32
            poses[kind] = network_poses()
            for name, session in odo.sessions.items():
                session.session = float32[name]
    tol = odo.model_dir.tolerances
    difference = lambda a, b: {"rotation_rad": rotation_angle(a[:3, :3].T @ b[:3, :3]), "translation_m": float(np.linalg.norm(a[:3, 3] - b[:3, 3]))}  # noqa: E731
    pose_diffs = {kind: [difference(a, b) for a, b in zip(poses["fp32"], p)] for kind, p in poses.items() if kind != "fp32"}
    report = {"graphs": graphs, "pairs": pose_diffs, "tolerances": {k: tol[k] for k in ("rotation_rad", "translation_m")}}
    if args.json:
        print(json.dumps(report, indent=2))
        return
    print(f"{'kind':5s} {'graph':12s} {'fp32 ms':>9s} {'ms':>9s} {'ratio':>7s} {'max rel diff':>13s}")
    for kind in KINDS:
        rows = [g for g in graphs if g["kind"] == kind]
        for g in rows:
            print(f"{kind:5s} {g['graph']:12s} {g['fp32_ms']:9.1f} {g['ms']:9.1f} {g['ms'] / g['fp32_ms']:7.2f} {g['max_rel_diff']:13.3g}")
        total = [sum(g[k] for g in rows) for k in ("fp32_ms", "ms")]
        print(f"{kind:5s} {'all graphs':12s} {total[0]:9.1f} {total[1]:9.1f} {total[1] / total[0]:7.2f}")
    for kind, diffs in pose_diffs.items():
        rot, trans = max(p["rotation_rad"] for p in diffs), max(p["translation_m"] for p in diffs)
        print(f"network pose, {kind} vs fp32 over {len(diffs)} pairs: largest {rot:.3g} rad / {trans:.3g} m "
              f"(parity tolerance {tol['rotation_rad']:g} rad / {tol['translation_m']:g} m)")  # fmt: skip


if __name__ == "__main__":
    main()
