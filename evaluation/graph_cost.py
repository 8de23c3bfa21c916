"""Where the graphs spend their time, and how close they come to the machine's arithmetic limit.

``profile_graph`` runs one graph with onnxruntime's profiler on the inputs it saw in a real pair and
returns the time per op type and per node, and the multiply-accumulates (MACs) of every matrix
product in it, counted from the shapes the profiler recorded (the graphs are dynamic in N, so only a
run knows them). ``gemm_peak_gflops`` measures what this machine's single-precision GEMM reaches.
Their ratio is the fraction of the compute limit that the graphs attain: a graph far below it is
bound by memory traffic (gathers, element-wise passes), not by arithmetic.
"""

from __future__ import annotations

import json
import math
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class GraphProfile:
    name: str
    ms_per_run: float
    op_ms: Counter = field(default_factory=Counter)  # op type -> ms per run
    node_ms: Counter = field(default_factory=Counter)  # (op type, node, output shape) -> ms per run
    macs: int = 0  # multiply-accumulates of the matrix products per run

    def top_ops(self, count: int = 5) -> list[tuple[str, float, float]]:
        """(op type, ms per run, share of the graph's kernel time) of the most expensive op types."""
        total = sum(self.op_ms.values()) or 1.0
        return [(op, ms, ms / total) for op, ms in self.op_ms.most_common(count)]


def product_macs(op: str, inputs: list[list[int]], output: list[int]) -> int:
    """MACs of one matrix-product node from its input and output shapes (0 for other ops).

    MatMul / FusedMatMul / Gemm / FusedGemm: every output element is a dot product over the shared
    (inner) axis, the last of A (snowlo's graphs never transpose A); Conv / FusedConv: over
    C_in / groups x kernel; MultiHeadAttention (one head): Q K^T and (softmax) V, i.e.
    L x S x (d + d_v) per batch entry.
    """
    if not output:
        return 0
    if op in ("MatMul", "FusedMatMul", "Gemm", "FusedGemm"):
        return math.prod(output) * inputs[0][-1]
    if op in ("Conv", "FusedConv"):
        weight = inputs[1]  # (C_out, C_in / groups, k...)
        return math.prod(output) * math.prod(weight[1:])
    if op == "MultiHeadAttention":
        q, k, v = inputs[:3]
        return q[0] * q[1] * k[1] * (q[2] + v[2])
    return 0


def profile_graph(name: str, model: bytes, feeds: dict[str, np.ndarray], options, runs: int = 5) -> GraphProfile:
    """Run the graph ``runs`` times (after one untimed run) with profiling; times are per run."""
    import onnxruntime as ort

    with tempfile.TemporaryDirectory() as tmp:
        options.enable_profiling = True
        options.profile_file_prefix = str(Path(tmp) / name)
        session = ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])
        feeds = {i.name: feeds[i.name] for i in session.get_inputs()}
        for _ in range(runs + 1):
            session.run(None, feeds)
        events = json.loads(Path(session.end_profiling()).read_text())
    model_runs = [e["dur"] for e in events if e.get("name") == "model_run"][1:]  # the first run warms up
    profile = GraphProfile(name, float(np.median(model_runs)) / 1e3 if model_runs else 0.0)
    kernels = [e for e in events if e.get("cat") == "Node" and e["name"].endswith("_kernel_time")]
    per_run = len(kernels) // (runs + 1)
    for i, event in enumerate(kernels):
        args = event["args"]
        op, outputs = args.get("op_name", "?"), _shapes(args.get("output_type_shape"))
        if i < per_run:  # the warm-up run: its shapes give the MACs (the same every run), not its times
            profile.macs += product_macs(op, _shapes(args.get("input_type_shape")), outputs[0] if outputs else [])
            continue
        profile.op_ms[op] += event["dur"] / 1e3 / runs
        profile.node_ms[(op, event["name"].removesuffix("_kernel_time"), str(outputs[0] if outputs else ""))] += event["dur"] / 1e3 / runs
    return profile


def _shapes(recorded) -> list[list[int]]:
    """onnxruntime records shapes as [{"float": [1, 8192, 16]}, ...]."""
    return [next(iter(entry.values())) for entry in (recorded or []) if entry]


def gflops(macs: int, ms: float) -> float:
    """The rate of ``macs`` multiply-accumulates (2 flops each) done in ``ms``, GFLOP/s."""
    return 2 * macs / (ms * 1e-3) / 1e9 if ms else 0.0


def gemm_peak_gflops(size: int = 2048, repeat: int = 5) -> float:
    """Best single-precision GEMM rate of this machine (numpy's BLAS, all its threads), GFLOP/s."""
    a = np.random.default_rng(0).standard_normal((size, size), dtype=np.float32)
    b = a.T.copy()
    a @ b  # warm-up: threads started, pages touched
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t0)
    return 2 * size**3 / best / 1e9


__all__ = ["GraphProfile", "gemm_peak_gflops", "gflops", "product_macs", "profile_graph"]
