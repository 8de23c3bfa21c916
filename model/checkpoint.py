"""Checkpoints: {format, config, state_dict, meta}, read back with ``torch.load(weights_only=True)``."""

from __future__ import annotations

import datetime
import json
import os
import pickle
from pathlib import Path

import torch

import snowlo

from ..runtime.config import ModelConfig
from ..runtime.errors import SnowloError
from ..runtime.files import atomic_output
from .network import SnowLO

CHECKPOINT_FORMAT = "snowlo-checkpoint/1"


class CheckpointError(SnowloError, ValueError):
    """A checkpoint file that cannot be used; the message names the file and the problem."""


def save_checkpoint(model: SnowLO, path: str | os.PathLike, extra_meta: dict | None = None) -> Path:
    """Write atomically (temporary file + rename), so a crash never leaves half a checkpoint."""
    path = Path(path)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "config": _plain(model.config.to_dict()),
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "meta": {
            "snowlo_version": snowlo.__version__,
            "torch_version": str(torch.__version__),
            "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            **(extra_meta or {}),
        },
    }
    with atomic_output(path, overwrite=True) as tmp:  # checkpoints are replaced on purpose (last.pt)
        torch.save(payload, tmp)
    return path


def _load_failure(exc: Exception) -> str:
    """Why torch.load refused a file, in our words: torch's own message advises weights_only=False, which would run
    whatever code the file carries and is no fix for a file that is not a checkpoint."""
    first = (str(exc).strip().splitlines() or [""])[0]
    if "weights_only" in str(exc) or isinstance(exc, pickle.UnpicklingError):
        return "it holds Python objects that no checkpoint has; refused unread, since unpickling them could run code"
    return f"torch.load: {exc.__class__.__name__}: {first[:160]}" if first else f"torch.load: {exc.__class__.__name__}"


def read_checkpoint(path: str | os.PathLike) -> dict:
    """The raw checkpoint dict, validated for format; raises CheckpointError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # pickle, zip or weights_only refusals all mean "not ours"
        raise CheckpointError(f"{path}: not a snowlo checkpoint ({_load_failure(exc)})") from None
    if not isinstance(payload, dict) or "format" not in payload:
        raise CheckpointError(f"{path}: not a snowlo checkpoint (no 'format' entry)")
    fmt = payload["format"]
    if fmt != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: unknown checkpoint format {fmt!r}; this snowlo reads {CHECKPOINT_FORMAT!r}")
    for key in ("config", "state_dict", "meta"):
        if key not in payload:
            raise CheckpointError(f"{path}: checkpoint has no {key!r} entry")
    return payload


def load_checkpoint(path: str | os.PathLike) -> SnowLO:
    """Rebuild the model from its stored config and load the weights strictly."""
    payload = read_checkpoint(path)
    try:
        config = ModelConfig.from_saved(payload["config"])
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: invalid model config: {exc}") from None
    model = SnowLO(config)
    expected = model.state_dict()
    state = payload["state_dict"]
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: 'state_dict' is a {type(state).__name__}, not a table of tensors")
    for key, value in state.items():
        if not isinstance(value, torch.Tensor):
            raise CheckpointError(f"{path}: state_dict entry {key!r} is a {type(value).__name__}, not a tensor")
        if value.is_floating_point() and not torch.isfinite(value).all():
            raise CheckpointError(f"{path}: state_dict entry {key!r} holds NaN or inf values (a diverged training run?)")
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    mismatched = [
        f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(expected[k].shape)}"
        for k in sorted(set(state) & set(expected))
        if tuple(state[k].shape) != tuple(expected[k].shape)
    ]
    if missing or unexpected or mismatched:
        lines = [f"{path}: state_dict does not match the model built from its config:"]
        lines += [f"  missing key: {k}" for k in missing]
        lines += [f"  unexpected key: {k}" for k in unexpected]
        lines += [f"  shape mismatch: {m}" for m in mismatched]
        raise CheckpointError("\n".join(lines))
    model.load_state_dict(state)
    model.eval()
    return model


def _plain(value):
    """Tuples -> lists, so the config survives torch.load(weights_only=True) everywhere."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def ship_checkpoint(source: Path, out: Path, recipe: str, selected_by: str, overwrite: bool = False) -> dict:
    """The checkpoint that ships from one epoch of a training run: its weights bit for bit, the run's per-epoch
    history, data, ``--init`` and placement, its training time, how it was trained (``recipe``) and why this
    epoch (``selected_by``); no optimiser or scheduler state (what ``--resume`` needs, not a user). Returns the meta."""
    source, out = Path(source), Path(out)
    training = read_checkpoint(source)["meta"].get("training")
    if not isinstance(training, dict) or "history" not in training:
        raise CheckpointError(f"{source}: not a training checkpoint (no meta.training.history; is it shipped already?)")
    if out.exists() and not overwrite:
        raise CheckpointError(f"{out}: already exists; pass --overwrite to replace it")
    history = json.loads(training["history"])
    meta = {
        "recipe": recipe,
        "selected_by": selected_by,
        "epochs": len(history),  # of this run; what its --init had before is in the recipe
        "train_wall_s": round(sum(row["seconds"] for row in history), 1),
        "source": f"{source.parent.name}/{source.name}",
        **{key: training[key] for key in ("history", "train_config", "data", "init", "placement")},
    }
    save_checkpoint(load_checkpoint(source), out, extra_meta=meta)
    return meta
