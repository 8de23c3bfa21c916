"""Checkpoint -> model directory: the encoder graph, one flow-head graph per level, manifest.json.

Every graph is declared once in ``snowlo.runtime.graphs`` (names, dtypes, symbolic shapes); here each
is traced with torch.export (dynamo) at opset 18 with its point counts dynamic, renamed to the
spec's symbols, stripped of the tracer's per-node stack traces (so exports are reproducible),
stamped with the config hash, checked (onnx.checker full check, strict shape inference) and
validated against torch on the example inputs before the directory is published.
The directory appears atomically: it is written under a temporary name and renamed at the end.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import logging
import os
import warnings
from pathlib import Path

import onnx
import onnxruntime as ort
import onnxscript
import torch
from torch.export import Dim

import snowlo

from ..model import FrameInputs, SnowLO, load_checkpoint
from ..model.checkpoint import CheckpointError
from ..model.layers import fused_attention_export
from ..runtime.errors import SnowloError
from ..runtime.files import atomic_directory
from ..runtime.graphs import ENCODER_INPUTS, GraphSpec, graph_specs
from ..runtime.manifest import DEFAULT_TOLERANCES, MANIFEST_FORMAT, MANIFEST_NAME, sha256_file
from ..runtime.sessions import session_options
from ..sim.synthetic import synthetic_frames
from .validate import compare_outputs, failures

OPSET = 18
# Weights smaller than this are exported as 0. A trained network can leave whole tensors decayed to
# float32 denormals (~1e-37), which change no output at any tolerance but make every MatMul that
# touches them several times slower on CPUs that trap to microcode for denormal arithmetic.
FLUSH_BELOW = 1e-30

# How each softmax attention is written (model.layers.attention). "fused": one onnxruntime
# MultiHeadAttention node (com.microsoft), whose CPU kernel is a flash attention: it never holds the
# N0 x N0 score matrix (2 x 268 MB at N0 = 8192) and runs the l0 non-local block in ~3/4 of the time.
# "portable": MatMul, Softmax, MatMul in the default ONNX domain, for runtimes other than onnxruntime.
ATTENTION_KERNELS = ("fused", "portable")


class ExportError(SnowloError, ValueError):
    """Export cannot proceed or produced graphs that do not match torch; names the file."""


def example_inputs(model: SnowLO, seed: int = 0) -> dict[str, tuple[torch.Tensor, ...]]:
    """Inputs of every graph on one synthetic pair, captured from a torch forward pass."""
    frames, _ = synthetic_frames(model.config, 2, seed)
    source, target = FrameInputs.from_frames([frames[1]]), FrameInputs.from_frames([frames[0]])
    captured: dict[str, tuple[torch.Tensor, ...]] = {"encoder": source.select(ENCODER_INPUTS)}
    hooks = [
        head.register_forward_pre_hook(lambda _m, args, name=f"flow_head{l}": captured.setdefault(name, tuple(a.detach().clone() for a in args)))
        for l, head in enumerate(model.flow_heads)
    ]
    try:
        with torch.no_grad():
            model(source, target)
    finally:
        for h in hooks:
            h.remove()
    return captured


def graph_module(model: SnowLO, spec: GraphSpec) -> torch.nn.Module:
    return model.encoder if spec.name == "encoder" else model.flow_heads[int(spec.name.removeprefix("flow_head"))]


def _multihead_attention_op() -> onnxscript.values.Op:
    """onnxruntime's com.microsoft MultiHeadAttention as onnxscript can call it. onnx ships no schemas
    for onnxruntime's contrib ops, so the part of its schema used here (query, key, value; num_heads,
    scale) is registered with onnx once; onnxruntime checks the node against its own full schema."""
    domain, name = "com.microsoft", "MultiHeadAttention"
    if not onnx.defs.has(name, domain):
        param = onnx.defs.OpSchema.FormalParameter
        attr = onnx.defs.OpSchema.Attribute
        schema = onnx.defs.OpSchema(
            name,
            domain,
            1,
            inputs=[param("query", "T"), param("key", "T"), param("value", "T")],
            outputs=[param("output", "T")],
            type_constraints=[("T", ["tensor(float)"], "")],
            attributes=[attr("num_heads", onnx.defs.OpSchema.AttrType.INT, ""), attr("scale", onnx.defs.OpSchema.AttrType.FLOAT, "")],
        )
        onnx.defs.register_schema(schema)
    return onnxscript.values.Opset(domain, 1)[name]


def _attention_as_multihead(q, k, v, scale: float):
    """snowlo::attention (B, L, d), (B, S, d), (B, S, d_v) -> onnxruntime's MultiHeadAttention, one head."""
    return _multihead_attention_op()(q, k, v, num_heads=1, scale=scale)


def export_graph(module: torch.nn.Module, args: tuple[torch.Tensor, ...], spec: GraphSpec, path: Path, config_hash: str, attention: str = "fused") -> None:
    dynamic = {t.name: {axis: Dim.DYNAMIC for axis, d in enumerate(t.dims) if isinstance(d, str)} for t in spec.inputs}
    fused = attention == "fused"
    with warnings.catch_warnings(), _quiet_exporter(), fused_attention_export() if fused else contextlib.nullcontext():
        warnings.simplefilter("ignore")
        program = torch.onnx.export(
            module.eval(),
            args,
            input_names=spec.input_names,
            output_names=spec.output_names,
            dynamic_shapes=dynamic,
            opset_version=OPSET,
            dynamo=True,
            verbose=False,
            custom_translation_table={torch.ops.snowlo.attention.default: _attention_as_multihead} if fused else None,
        )
    model = program.model_proto
    _drop_trace_metadata(model)
    _rename_symbolic_dims(model, spec)
    meta = {"snowlo_config_hash": config_hash, "snowlo_graph": spec.name, "snowlo_version": snowlo.__version__}
    for key, value in meta.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(model, full_check=True)
    model = onnx.shape_inference.infer_shapes(model, check_type=True, strict_mode=True)
    onnx.save_model(model, str(path))
    names_in = [i.name for i in model.graph.input]
    names_out = [o.name for o in model.graph.output]
    if names_in != spec.input_names or names_out != spec.output_names:
        raise ExportError(f"{path}: exported names {names_in} -> {names_out} differ from the spec of {spec.name!r}")


def export_model(checkpoint_path: str | os.PathLike, out_dir: str | os.PathLike, *, overwrite: bool = False, seed: int = 0, attention: str = "fused") -> Path:
    """Export a checkpoint to a model directory (docs/design.md, "Model directory"). Returns the directory.
    ``attention``: one of ATTENTION_KERNELS (how the softmax attentions are written)."""
    checkpoint_path, out_dir = Path(checkpoint_path), Path(out_dir)
    if attention not in ATTENTION_KERNELS:
        raise ExportError(f"attention kernel {attention!r}: choose one of {', '.join(ATTENTION_KERNELS)}")
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())) and not overwrite:  # before the slow part
        raise ExportError(f"{out_dir}: already exists and is not empty; choose a new folder or pass --force to replace it")
    model = load_checkpoint(checkpoint_path)
    flushed = flush_tiny_weights(model, FLUSH_BELOW)
    cfg = model.config
    config_hash = cfg.config_hash()
    examples = example_inputs(model, seed)
    with atomic_directory(out_dir, overwrite) as staging:
        graphs = {}
        for spec in graph_specs(cfg):
            path = staging / spec.file
            export_graph(graph_module(model, spec), examples[spec.name], spec, path, config_hash, attention)
            _self_check(path, spec, graph_module(model, spec), examples[spec.name])
            graphs[spec.name] = {
                "file": spec.file,
                "sha256": sha256_file(path),
                "inputs": [t.to_dict() for t in spec.inputs],
                "outputs": [t.to_dict() for t in spec.outputs],
            }
        manifest = {
            "format": MANIFEST_FORMAT,
            "snowlo_version": snowlo.__version__,
            "torch_version": str(torch.__version__),
            "onnx_version": onnx.__version__,
            "opset": OPSET,
            "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "checkpoint": {"file": checkpoint_path.name, "sha256": sha256_file(checkpoint_path)},
            "config": cfg.to_dict(),
            "config_hash": config_hash,
            "graphs": graphs,
            "parity_tolerances": dict(DEFAULT_TOLERANCES),
            "attention_kernel": attention,
            "flushed_weights": {"below": FLUSH_BELOW, "count": sum(flushed.values()), "tensors": flushed},
        }
        (staging / MANIFEST_NAME).write_text(json.dumps(manifest, indent=2) + "\n")
    return out_dir


def flush_tiny_weights(model: torch.nn.Module, below: float) -> dict[str, int]:
    """Set every parameter and buffer entry with 0 < |w| < ``below`` to 0; returns the count per tensor."""
    counts = {}
    with torch.no_grad():
        for name, tensor in list(model.named_parameters()) + list(model.named_buffers()):
            if not tensor.is_floating_point():
                continue
            tiny = (tensor.abs() < below) & (tensor != 0)
            if tiny.any():
                counts[name] = int(tiny.sum())
                tensor[tiny] = 0.0
    return counts


def _self_check(path: Path, spec: GraphSpec, module: torch.nn.Module, args: tuple[torch.Tensor, ...]) -> None:
    """onnxruntime vs torch on the example inputs, with the default tolerances."""
    session = ort.InferenceSession(str(path), session_options(None), providers=["CPUExecutionProvider"])
    got = dict(zip(spec.output_names, session.run(None, {n: a.numpy() for n, a in zip(spec.input_names, args)})))
    with torch.no_grad():
        want = {n: t.numpy() for n, t in zip(spec.output_names, module(*args))}
    diffs = compare_outputs(want, got, DEFAULT_TOLERANCES["graph_atol"], DEFAULT_TOLERANCES["graph_rtol"], prefix=spec.name + ".")
    bad = failures(diffs)
    if bad:
        raise ExportError(f"{path}: onnxruntime disagrees with torch: " + "; ".join(d.describe() for d in bad))


def _drop_trace_metadata(model: onnx.ModelProto) -> None:
    """Drop what the dynamo exporter records per node and value (Python stack traces with this
    install's absolute paths, FX node text): it changes nothing the graph computes, and without it
    two exports of one checkpoint are the same bytes wherever snowlo is installed."""
    for item in list(model.graph.node) + list(model.graph.value_info) + list(model.graph.input) + list(model.graph.output):
        del item.metadata_props[:]


def _rename_symbolic_dims(model: onnx.ModelProto, spec: GraphSpec) -> None:
    """Give the graph's dynamic dims the spec's names (n0, m2, ...) everywhere they occur."""
    mapping: dict[str, str] = {}
    for value, t in zip(list(model.graph.input) + list(model.graph.output), spec.inputs + spec.outputs):
        for dim, want in zip(value.type.tensor_type.shape.dim, t.dims):
            if isinstance(want, str) and dim.dim_param:
                mapping.setdefault(dim.dim_param, want)
    for value in list(model.graph.input) + list(model.graph.output) + list(model.graph.value_info):
        for dim in value.type.tensor_type.shape.dim:
            if dim.dim_param in mapping:
                dim.dim_param = mapping[dim.dim_param]


class _quiet_exporter:
    """The dynamo exporter logs progress lines and torchvision notices at WARNING; keep the CLI clean."""

    def __enter__(self):
        self.loggers = [logging.getLogger(n) for n in ("torch.onnx", "torch.export", "torch._dynamo", "onnxscript")]
        self.levels = [lg.level for lg in self.loggers]
        for lg in self.loggers:
            lg.setLevel(logging.ERROR)
        return self

    def __exit__(self, *exc):
        for lg, level in zip(self.loggers, self.levels):
            lg.setLevel(level)
        return False


__all__ = ["CheckpointError", "ExportError", "FLUSH_BELOW", "OPSET", "example_inputs", "export_model", "flush_tiny_weights"]
