"""onnxruntime sessions of a model directory's graphs: options, a shared memory arena, and feeds checked
against each graph's spec (dtype, rank, fixed and symbolic dims) before a run."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import onnxruntime as ort

from .graphs import GraphSpec
from .manifest import ModelDirError
from .threads import thread_count

_NP_DTYPES = {"float32": np.float32, "int64": np.int64}


class InputError(ValueError):
    """An array fed to a graph has the wrong dtype or shape; the message names graph and input."""


class GraphSession:
    """One onnxruntime session, fed and checked by its GraphSpec."""

    def __init__(self, path: Path, model: bytes, spec: GraphSpec, options: ort.SessionOptions, config_hash: str | None = None):
        """``model``: the graph's bytes as verified against the manifest (``path`` names it in errors).
        From bytes, onnxruntime cannot follow external-data references, so none are ever read. The graph
        must be the one its spec declares (``verify``), stamped with ``config_hash`` where one is given."""
        self.spec = spec
        try:
            self.session = ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime's own error types (Fail, InvalidGraph, ...)
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ModelDirError(f"{path}: onnxruntime cannot load this graph ({first}); snowlo loads self-contained graphs only (no external data)") from None
        self.verify(path, config_hash)
        self.on_run: Callable[[dict[str, np.ndarray]], object] | None = None  # sees each run's feeds (bench replays them)

    def verify(self, path: Path, config_hash: str | None) -> None:
        """The stamps the exporter wrote (graph name, config hash) and every input and output (name, element
        type, rank, fixed dims) against the spec: a graph swapped for another, or for another config, is refused."""
        stamps = self.session.get_modelmeta().custom_metadata_map
        problem = None
        if stamps.get("snowlo_graph") != self.spec.name:
            problem = f"it is stamped as graph {stamps.get('snowlo_graph')!r}"
        elif config_hash is not None and stamps.get("snowlo_config_hash") != config_hash:
            problem = f"it was exported for config {str(stamps.get('snowlo_config_hash'))[:12]}..., the manifest's is {config_hash[:12]}..."
        else:
            for kind, actual, declared in (("input", self.session.get_inputs(), self.spec.inputs), ("output", self.session.get_outputs(), self.spec.outputs)):
                problem = problem or _tensor_mismatch(kind, actual, declared)
        if problem:
            raise ModelDirError(f"{path}: not the {self.spec.name!r} graph this model directory declares: {problem}; re-export the checkpoint")

    def run(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        symbols: dict[str, int] = {}
        for t in self.spec.inputs:
            if t.name not in feeds:
                raise InputError(f"{self.spec.name}: missing input {t.name!r}")
            a = feeds[t.name]
            if not isinstance(a, np.ndarray) or a.dtype != _NP_DTYPES[t.dtype]:
                got = a.dtype if isinstance(a, np.ndarray) else type(a).__name__
                raise InputError(f"{self.spec.name}: input {t.name!r} must be {t.dtype}, got {got}")
            if a.ndim != len(t.dims):
                raise InputError(f"{self.spec.name}: input {t.name!r} must have {len(t.dims)} dims {t.dims}, got shape {a.shape}")
            for axis, (dim, size) in enumerate(zip(t.dims, a.shape)):
                if isinstance(dim, int) and size != dim:
                    raise InputError(f"{self.spec.name}: input {t.name!r} axis {axis} must be {dim}, got shape {a.shape}")
                if isinstance(dim, str) and symbols.setdefault(dim, size) != size:
                    raise InputError(f"{self.spec.name}: input {t.name!r} axis {axis} ({dim}) is {size} but another input has {dim}={symbols[dim]}")
        if self.on_run is not None:
            self.on_run(feeds)
        out = self.session.run(self.spec.output_names, {t.name: feeds[t.name] for t in self.spec.inputs})
        return dict(zip(self.spec.output_names, out))


_ORT_TYPES = {"float32": "tensor(float)", "int64": "tensor(int64)"}


def _tensor_mismatch(kind: str, actual, declared) -> str | None:
    """How a session's inputs or outputs differ from the spec's tensors, or None."""
    if [a.name for a in actual] != [t.name for t in declared]:
        return f"its {kind}s are {[a.name for a in actual]}, the spec's {[t.name for t in declared]}"
    for a, t in zip(actual, declared):
        if a.type != _ORT_TYPES[t.dtype]:
            return f"{kind} {t.name!r} is {a.type}, the spec's {t.dtype}"
        if len(a.shape) != len(t.dims) or any(isinstance(d, int) and s != d for s, d in zip(a.shape, t.dims)):
            return f"{kind} {t.name!r} has shape {a.shape}, the spec's {list(t.dims)}"
    return None


def session_options(threads: int | None) -> ort.SessionOptions:
    """Explicit threading: ``threads`` intra-op threads (None: all cores), sequential execution, denormals
    as 0, one shared memory arena."""
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = thread_count(threads)
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.log_severity_level = 3
    # flush denormals to zero: they change no output at the parity tolerances, but a MatMul whose
    # operands hold them runs several times slower on x86 (trained attention weights decay to them)
    opts.add_session_config_entry("session.set_denormal_as_zero", "1")
    # no busy-waiting between runs: each graph has its own pool, and a pool that spins after its run
    # takes the cores from the next graph's pool and from the host kNN
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    opts.add_session_config_entry("session.inter_op.allow_spinning", "0")
    # one CPU arena for all graphs, grown by what is asked: each session's own arena kept its peak, so peak
    # RSS was their sum (docs/paper-silent.md)
    _register_shared_arena()
    opts.add_session_config_entry("session.use_env_allocators", "1")
    return opts


_SHARED_ARENA: list[bool] = []


def _register_shared_arena() -> None:
    if not _SHARED_ARENA:  # once per process: onnxruntime keeps it in its environment
        cpu = ort.OrtMemoryInfo("Cpu", ort.OrtAllocatorType.ORT_ARENA_ALLOCATOR, 0, ort.OrtMemType.DEFAULT)
        ort.create_and_register_allocator(cpu, ort.OrtArenaCfg(0, 1, -1, -1))  # 1: kSameAsRequested
        _SHARED_ARENA.append(True)


__all__ = ["GraphSession", "InputError", "session_options"]
