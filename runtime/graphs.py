"""Each deployed graph declared once: names, dtypes and (symbolic) shapes of its inputs and outputs.

The exporter builds the ONNX graphs from these specs and writes them into manifest.json; the runtime
feeds sessions by these names and checks its arrays against them; parity compares outputs by name.
Point counts are symbolic (``batch``, ``n0``..``n3``); neighbour counts and channel widths are fixed
by the configuration. Torch-free.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from .config import ModelConfig

Dim = int | str


@dataclass(frozen=True)
class TensorSpec:
    name: str
    dtype: str  # "float32" | "int64"
    dims: tuple[Dim, ...]

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class GraphSpec:
    name: str  # "encoder", "flow_head3", ...
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]

    @property
    def file(self) -> str:
        return f"{self.name}.onnx"

    @property
    def input_names(self) -> list[str]:
        return [t.name for t in self.inputs]

    @property
    def output_names(self) -> list[str]:
        return [t.name for t in self.outputs]


def _f(name: str, *dims: Dim) -> TensorSpec:
    return TensorSpec(name, "float32", dims)


def _i(name: str, *dims: Dim) -> TensorSpec:
    return TensorSpec(name, "int64", dims)


def points_dim(level: int) -> str:
    return f"n{level}"


def encoder_spec(cfg: ModelConfig) -> GraphSpec:
    """Feature/weight network of one frame: features F_l and final weights W_l at every level."""
    b, kg = "batch", cfg.grouping_k
    inputs = (
        _f("xyz", b, points_dim(0), 3),
        _f("normals", b, points_dim(0), 3),
        _f("intensity", b, points_dim(0)),
        _f("mask", b, points_dim(0)),
        _f("morans_i", b, points_dim(3)),
        _i("fps_idx1", b, points_dim(1)),
        _i("fps_idx2", b, points_dim(2)),
        _i("fps_idx3", b, points_dim(3)),
        _i("group_idx1", b, points_dim(1), kg),
        _i("group_idx2", b, points_dim(2), kg),
        _i("group_idx3", b, points_dim(3), kg),
        _i("patch_idx", b, points_dim(3), cfg.patch_size),
    )
    features = tuple(_f(f"features{l}", b, points_dim(l), cfg.feature_widths[l]) for l in range(4))
    outputs = features + tuple(_f(f"weights{l}", b, points_dim(l)) for l in range(4))
    return GraphSpec("encoder", inputs, outputs)


def flow_head_spec(cfg: ModelConfig, level: int) -> GraphSpec:
    """Cost volume + scene flow at one level; levels 0..2 also take the up-sampled coarser state."""
    b, c = "batch", cfg.feature_widths[level]
    inputs = [
        _f("source_xyz", b, points_dim(level), 3),  # warped P_l
        _f("source_features", b, points_dim(level), c),
        _f("target_xyz", b, "m" + str(level), 3),  # Q_l (its own point count)
        _f("target_features", b, "m" + str(level), c),
        _i("knn_idx", b, points_dim(level), cfg.cost_volume_k),  # warped P_l -> Q_l, host kNN
        _i("flow_idx", b, points_dim(level), cfg.flow_k),  # P_l -> P_l, frame-constant
    ]
    if level < 3:
        inputs += [
            _i("up_idx", b, points_dim(level), 3),
            _f("coarse_xyz", b, points_dim(level + 1), 3),
            _f("coarse_flow", b, points_dim(level + 1), 3),
            _f("coarse_features", b, points_dim(level + 1), cfg.flow_widths[level + 1]),
        ]
    outputs = (_f("scene_flow", b, points_dim(level), 3), _f("flow_features", b, points_dim(level), cfg.flow_widths[level]))
    return GraphSpec(f"flow_head{level}", tuple(inputs), outputs)


def graph_specs(cfg: ModelConfig) -> list[GraphSpec]:
    return [encoder_spec(cfg)] + [flow_head_spec(cfg, l) for l in (3, 2, 1, 0)]


ENCODER_INPUTS: tuple[str, ...] = tuple(encoder_spec(ModelConfig()).input_names)

__all__ = ["ENCODER_INPUTS", "GraphSpec", "TensorSpec", "encoder_spec", "flow_head_spec", "graph_specs"]
