"""The one typed configuration of the network and its host geometry.

It lives in the torch-free runtime because the deployed runtime needs the same numbers (points per
level, neighbour counts, patch size) to build a frame's host indices; ``snowlo.model`` re-exports it.
Defaults follow docs/design.md, "Default configuration": the paper first, HPPLO-Net where the paper is silent, and our own
documented choices (docs/paper-silent.md) where both are.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
import types
import typing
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
    # --- host geometry the network is trained on ---
    # the normals the encoder sees: "raw", PCA of the 50 nearest raw points within 4 m (paper IV-A), or "voxels", of
    # the 16 nearest of the frame's 0.2 m voxels: the same surfaces at a tenth of the cost on a 200k-point scan
    # (docs/paper-silent.md, "normals"). A trained network needs the normals it was trained on.
    normal_source: Literal["raw", "voxels"] = "raw"

    def at_points(self, points_l0: int) -> ModelConfig:
        """This configuration with ``points_l0`` points at the finest level, the other levels scaled alike (the graphs'
        point counts are dynamic); a count the network cannot run at is a UsageError that says why."""
        if not isinstance(points_l0, int) or points_l0 < 1:
            raise UsageError(f"points_l0 {points_l0!r}: the finest level's point count must be a positive whole number")
        n = self.points_per_level
        try:
            return dataclasses.replace(self, points_per_level=tuple(max(1, points_l0 * p // n[0]) for p in n))
        except UsageError as exc:
            raise UsageError(f"points_l0 {points_l0}: too few points for this model ({exc})") from None

    def deployed(self, points_l0: int | None = None, max_points_l0: int | None = None) -> ModelConfig:
        """This configuration at ``points_l0`` (at_points), or where that is None at no more than ``max_points_l0``."""
        if points_l0 is None and max_points_l0 is not None and max_points_l0 < self.points_per_level[0]:
            points_l0 = max_points_l0
        return self if points_l0 is None else self.at_points(points_l0)

    def __post_init__(self) -> None:
        check_types(self)
        check_ranges(self, {name: (1, None) for name in ("points_per_level", "feature_widths", "normal_conv_widths", "grouping_k", "cost_volume_k",
                                                          "flow_k", "weightnet_width", "nonlocal_width", "patch_size", "psm_hidden", "attention_dk",
                                                          "prepool_widths", "postpool_widths", "flow_widths")})  # fmt: skip
        check_ranges(self, {"mask_ratio": (0.0, 1.0), "uncovered_weight": (0.0, 1.0), "range_scale": (1e-3, None), "leaky_slope": (0.0, 1.0)})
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


BEFORE_FIELD: dict[str, Any] = {"attention_prenorm": False, "normal_source": "raw"}  # ModelConfig fields added later -> the behaviour before them


def check_types(instance) -> None:
    """Every field of a config dataclass has a value of its annotated type (int, float, bool, str, a Literal,
    tuples of them, None where allowed): a config file's ``lr = "fast"`` is an error that names the field."""
    hints = typing.get_type_hints(type(instance))
    for f in dataclasses.fields(instance):
        value = getattr(instance, f.name)
        if not _is_a(value, hints[f.name]):
            raise UsageError(f"{type(instance).__name__}.{f.name} = {value!r}: expected {_describe(hints[f.name])}")


def _is_a(value, hint) -> bool:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is type(None):
        return value is None
    if origin in (typing.Union, types.UnionType):
        return any(_is_a(value, a) for a in args)
    if origin is typing.Literal:
        return value in args
    if origin is tuple:
        if not isinstance(value, tuple):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_is_a(v, args[0]) for v in value)
        return len(value) == len(args) and all(_is_a(v, a) for v, a in zip(value, args))
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        return isinstance(value, hint)
    return isinstance(value, hint) if isinstance(hint, type) else True


def _describe(hint) -> str:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in args)
    if origin is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if origin is tuple:
        return (
            f"a list of {_describe(args[0])}"
            if len(args) == 2 and args[1] is Ellipsis
            else f"a list of {len(args)} values ({', '.join(_describe(a) for a in args)})"
        )
    return {type(None): "nothing (null)", float: "a finite number", int: "a whole number", bool: "true or false", str: "a text"}.get(
        hint, getattr(hint, "__name__", str(hint))
    )


def check_ranges(instance, bounds: dict[str, tuple[float | None, float | None]]) -> None:
    """Each named field within (low, high), either bound None for open; a None value is left alone."""
    for name, (low, high) in bounds.items():
        value = getattr(instance, name)
        values = value if isinstance(value, tuple) else (value,)
        for v in values:
            if v is not None and ((low is not None and v < low) or (high is not None and v > high)):
                span = f">= {low:g}" if high is None else f"<= {high:g}" if low is None else f"in {low:g}..{high:g}"
                raise UsageError(f"{type(instance).__name__}.{name} = {value!r}: must be {span}")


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
