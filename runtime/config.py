"""The one typed configuration of the network and its host geometry.

It lives in the torch-free runtime because the deployed runtime needs the same numbers (points per
level, neighbour counts, patch size) to build a frame's host indices; ``snowlo.model`` re-exports it.
Defaults follow DESIGN section 4: the paper first, HPPLO-Net where the paper is silent, and our own
documented choices (docs/paper-silent.md) where both are.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from .errors import UsageError

NonLocalVariant = Literal["global", "superpoint", "none"]


@dataclass(frozen=True)
class ModelConfig:
    # --- pyramid (paper III-A, IV-A) ---
    points_per_level: tuple[int, int, int, int] = (8192, 2048, 512, 128)
    # --- feature pyramid (HPPLO-Net "down" preset) ---
    feature_widths: tuple[int, int, int, int] = (32, 64, 128, 256)
    normal_conv_widths: tuple[int, int] = (16, 16)  # l0 input conv on normals 3 -> 16 -> 16
    grouping_k: int = 12  # PointConv down-sampling neighbours (l-1 points around each l point)
    cost_volume_k: int = 16  # neighbours of warped P_l in Q_l
    flow_k: int = 9  # neighbours of P_l in P_l for the scene-flow PointConv
    weightnet_width: int = 8  # PointConv WeightNet output channels
    leaky_slope: float = 0.1
    # --- non-local block at l0 (paper: "non-local network"; variant is ours) ---
    nonlocal_variant: NonLocalVariant = "global"
    nonlocal_width: int = 16
    # --- outlier removal filter (paper III-B) ---
    patch_size: int = 128  # M: l0 points per superpoint patch (paper silent)
    psm_hidden: tuple[int, ...] = (16, 16)  # MLP(SA) -> [0, 1]
    attention_dk: int = 32  # d_k of MPWP self- and cross-attention
    prepool_widths: tuple[int, ...] = (32, 32)  # Conv2d over (patch, point)
    postpool_widths: tuple[int, ...] = (32,)  # Conv1d over points, then -> 1
    uncovered_weight: float = 0.0  # weight of l0 points that no patch covers (see docs)
    mask_ratio: float = 0.01  # intensity threshold tau = ratio * max(I) (paper eq. mask)
    range_scale: float = 30.0  # R fed to MPWP is r / range_scale (crop radius)
    # --- ablation switches (paper Tables ablation) ---
    use_psm: bool = True
    use_mpwp: bool = True
    use_mask: bool = True
    # --- pose estimator ---
    flow_widths: tuple[int, int, int, int] = (32, 32, 64, 64)  # scene-flow hidden width per level
    # LayerNorm before the projections of every attention (non-local block, MPWP self- and cross-
    # attention) and no key bias (softmax ignores a shift shared by all keys). Without it the features'
    # small scale gives near-zero logits, uniform attention and vanishing gradients: MPWP collapses
    # to a per-patch constant (docs/paper-silent.md). False: the architecture of checkpoints before it.
    attention_prenorm: bool = True

    def __post_init__(self) -> None:
        n = self.points_per_level
        if len(n) != 4 or any(b > a for a, b in zip(n, n[1:])):
            raise UsageError(f"points_per_level must be 4 non-increasing counts, got {n}")
        if len(self.feature_widths) != 4 or len(self.flow_widths) != 4:
            raise UsageError("feature_widths and flow_widths need one entry per level (4)")
        if self.patch_size > n[0]:
            raise UsageError(f"patch_size {self.patch_size} exceeds the l0 point count {n[0]}")
        if min(self.grouping_k, self.flow_k) > n[3] or self.cost_volume_k > n[3]:
            raise UsageError("neighbour counts must not exceed the coarsest level's point count")
        if self.nonlocal_variant not in ("global", "superpoint", "none"):
            raise UsageError(f"unknown nonlocal_variant {self.nonlocal_variant!r}")

    # ----- serialisation (checkpoints, manifests) -----
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        return config_from_dict(cls, data)

    @classmethod
    def from_saved(cls, data: dict[str, Any]) -> ModelConfig:
        """The config stored in a checkpoint or manifest: a field it lacks was added after it was
        written, so the model has that field's earlier behaviour (``BEFORE_FIELD``), not today's default."""
        return config_from_dict(cls, {**BEFORE_FIELD, **data} if isinstance(data, dict) else data)

    def config_hash(self) -> str:
        """sha256 of the canonical JSON form; stamped into every exported graph. A field added later is
        left out while it has its earlier behaviour, so configs written before it keep their hash."""
        fields = {k: v for k, v in self.to_dict().items() if not (k in BEFORE_FIELD and v == BEFORE_FIELD[k])}
        text = json.dumps(fields, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()

    @classmethod
    def small(cls, **overrides: Any) -> ModelConfig:
        """A tiny configuration for fast tests (same structure, fewer points and channels)."""
        base = dict(
            points_per_level=(512, 128, 64, 16),
            feature_widths=(16, 16, 32, 32),
            normal_conv_widths=(8, 8),
            nonlocal_width=8,
            patch_size=32,
            attention_dk=8,
            psm_hidden=(8,),
            prepool_widths=(8,),
            postpool_widths=(8,),
            flow_widths=(8, 8, 16, 16),
            grouping_k=8,
            cost_volume_k=8,
            flow_k=6,
            weightnet_width=4,
        )
        base.update(overrides)
        return cls(**base)


BEFORE_FIELD: dict[str, Any] = {"attention_prenorm": False}  # ModelConfig fields added later -> the behaviour before them


def config_from_dict(cls: type, data: dict[str, Any]):
    """A config dataclass from a dict (JSON / TOML: lists become tuples); unknown fields are an error."""
    if not isinstance(data, dict):
        raise UsageError(f"{cls.__name__}: expected a table of fields, got {type(data).__name__}")
    unknown = sorted(set(data) - {f.name for f in dataclasses.fields(cls)})
    if unknown:
        raise UsageError(f"unknown {cls.__name__} fields: {', '.join(unknown)}")
    try:
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})
    except TypeError as exc:  # a value of the wrong kind, e.g. a number where a list belongs
        raise UsageError(f"{cls.__name__}: {exc}") from None


def read_config_file(path: str | Path) -> dict[str, Any]:
    """The tables of a JSON or TOML config file (``--config``); errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"{path}: no such config file")
    try:
        tables = tomllib.loads(path.read_text()) if path.suffix == ".toml" else json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as exc:  # tomllib.TOMLDecodeError and json's errors are ValueErrors
        raise UsageError(f"{path}: cannot be parsed ({exc})") from None
    if not isinstance(tables, dict):
        raise UsageError(f"{path}: expected tables of settings, got {type(tables).__name__}")
    return tables


def config_field_table() -> list[tuple[str, Any]]:
    """(name, default) of every field, for ``snowlo info``."""
    return [(f.name, f.default) for f in dataclasses.fields(ModelConfig)]


__all__ = ["ModelConfig", "NonLocalVariant", "config_field_table", "config_from_dict", "read_config_file"]
