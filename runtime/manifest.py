"""The model directory (docs/design.md, "Model directory"): manifest.json plus one ONNX file per graph.

``open_model_dir`` is the runtime's only way in. Before a session is created it refuses a manifest that is
not a bounded JSON object of a known format, a config that is not valid or whose hash is not the manifest's,
tolerances that are not positive numbers, a graph entry whose inputs or outputs differ from the spec, and any
file outside the folder or whose sha256 differs; sessions.py then checks each graph's own stamps and tensors.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

from .config import ModelConfig
from .errors import SnowloError
from .graphs import GraphSpec, graph_specs

MANIFEST_FORMAT = "snowlo-model/1"
MANIFEST_NAME = "manifest.json"

MAX_MANIFEST_BYTES = 1 << 22  # a manifest is a few kB: anything far larger is not one
# Default parity tolerances, written into every manifest.
DEFAULT_TOLERANCES = {
    "graph_atol": 1e-4,  # |runtime - torch| <= atol + rtol * |torch| for every graph output element
    "graph_rtol": 1e-3,
    "rotation_rad": 1e-5,  # per-level and final poses
    "translation_m": 1e-4,
}


class ModelDirError(SnowloError, ValueError):
    """A model directory the runtime cannot use; the message names the file and what to do."""


@dataclass
class ModelDir:
    path: Path
    manifest: dict
    config: ModelConfig
    specs: dict[str, GraphSpec]
    graph_files: dict[str, Path]  # the file each graph was read from
    graph_bytes: dict[str, bytes]  # exactly the bytes that were hashed: sessions are made from these

    def graph_path(self, name: str) -> Path:
        return self.graph_files[name]

    @property
    def tolerances(self) -> dict[str, float]:
        return {**DEFAULT_TOLERANCES, **self.manifest.get("parity_tolerances", {})}  # checked by open_model_dir

    @property
    def config_hash(self) -> str:
        return self.config.config_hash()


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def open_model_dir(path: str | Path) -> ModelDir:
    path = Path(path)
    manifest_path = path / MANIFEST_NAME
    if not path.is_dir():
        raise ModelDirError(f"{path}: not a directory (expected a model directory written by 'snowlo export')")
    if not manifest_path.is_file():
        raise ModelDirError(f"{manifest_path}: missing; is {path} a model directory written by 'snowlo export'?")
    manifest = _read_manifest(manifest_path)
    fmt = manifest.get("format")
    if fmt != MANIFEST_FORMAT:
        raise ModelDirError(
            f"{manifest_path}: unknown model-directory format {fmt!r}; this snowlo reads {MANIFEST_FORMAT!r}. "
            "Re-export the checkpoint with this snowlo version ('snowlo export CKPT OUT_DIR')."
        )
    try:
        config = ModelConfig.from_saved(manifest["config"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ModelDirError(f"{manifest_path}: invalid model config ({exc})") from None
    stated = manifest.get("config_hash")
    if stated != config.config_hash():
        raise ModelDirError(
            f"{manifest_path}: config_hash {str(stated)[:16]!r} is not the hash of its config ({config.config_hash()[:16]}...): "
            "the manifest was edited after export; re-export the checkpoint"
        )
    _check_tolerances(manifest_path, manifest.get("parity_tolerances", {}))
    specs = {spec.name: spec for spec in graph_specs(config)}
    graphs = manifest.get("graphs")
    if not isinstance(graphs, dict):
        raise ModelDirError(f"{manifest_path}: 'graphs' must be a table of graph entries, got {type(graphs).__name__}")
    files, blobs = {}, {}
    for name, spec in specs.items():
        entry = graphs.get(name)
        if not isinstance(entry, dict):
            raise ModelDirError(f"{manifest_path}: no entry for graph {name!r}" if entry is None else f"{manifest_path}: graph {name!r} must be a table")
        for key in ("file", "sha256"):
            if not isinstance(entry.get(key), str) or not entry[key]:
                raise ModelDirError(f"{manifest_path}: graph {name!r} has no {key!r} (a non-empty string)")
        if not re.fullmatch("[0-9a-f]{64}", entry["sha256"]):
            raise ModelDirError(f"{manifest_path}: graph {name!r} sha256 {entry['sha256'][:70]!r} is not 64 lowercase hex digits")
        file = _graph_file(path, manifest_path, name, entry["file"])
        blob = file.read_bytes()  # hashed and loaded from these very bytes: no swap in between
        digest = hashlib.sha256(blob).hexdigest()
        if digest != entry["sha256"]:
            raise ModelDirError(
                f"{file}: sha256 {digest[:12]}... does not match the manifest ({entry['sha256'][:12]}...); "
                "the file was modified or corrupted. Re-export the model."
            )
        for key, tensors in (("inputs", spec.inputs), ("outputs", spec.outputs)):
            if entry.get(key) is not None and entry[key] != [json.loads(json.dumps(t.to_dict())) for t in tensors]:
                raise ModelDirError(f"{manifest_path}: graph {name!r} {key} differ from what this snowlo expects for its config (names, dtypes, shapes)")
        files[name], blobs[name] = file, blob
    return ModelDir(path, manifest, config, specs, files, blobs)


def _read_manifest(path: Path) -> dict:
    """manifest.json as a JSON object, refused before parsing if it is too large to be one."""
    size = path.stat().st_size
    if size > MAX_MANIFEST_BYTES:
        raise ModelDirError(f"{path}: {size} bytes, too large for a manifest (at most {MAX_MANIFEST_BYTES}); is it one?")
    try:
        manifest = json.loads(path.read_bytes().decode("utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:  # json's errors are ValueErrors
        raise ModelDirError(f"{path}: not valid JSON ({exc})") from None
    except RecursionError:
        raise ModelDirError(f"{path}: nested too deeply to be a manifest") from None
    if not isinstance(manifest, dict):
        raise ModelDirError(f"{path}: expected a JSON object, got {type(manifest).__name__}")
    return manifest


def _check_tolerances(path: Path, tolerances) -> None:
    """Parity tolerances: a table of the known names, each a finite number > 0."""
    if not isinstance(tolerances, dict):
        raise ModelDirError(f"{path}: 'parity_tolerances' must be a table of numbers, got {type(tolerances).__name__}")
    for key, value in tolerances.items():
        if key not in DEFAULT_TOLERANCES:
            raise ModelDirError(f"{path}: unknown parity tolerance {key!r} (known: {', '.join(DEFAULT_TOLERANCES)})")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
            raise ModelDirError(f"{path}: parity tolerance {key} = {value!r}: must be a finite number > 0")


def _graph_file(folder: Path, manifest_path: Path, name: str, file: str) -> Path:
    """A graph's file: a plain file name inside the model directory, refused before anything is read
    if it is absolute, climbs out with '..', names a subfolder or is a link out of the folder."""
    if not file.isprintable() or Path(file).name != file or file in (".", ".."):
        raise ModelDirError(f"{manifest_path}: graph {name!r} file {file!r} must be a plain file name inside {folder}")
    resolved = (folder / file).resolve()
    if resolved.parent != folder.resolve():
        raise ModelDirError(f"{manifest_path}: graph {name!r} file {file!r} resolves outside {folder} (a link?)")
    if not resolved.is_file():
        raise ModelDirError(f"{folder / file}: graph {name!r} is missing from the model directory")
    return folder / file
