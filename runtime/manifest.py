"""The model directory (DESIGN section 5): manifest.json plus one ONNX file per graph.

``open_model_dir`` is the runtime's only way in: it refuses unknown format versions, missing
graphs and any file whose sha256 differs from the manifest, before a session is created.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

from .config import ModelConfig
from .errors import SnowloError
from .graphs import GraphSpec, graph_specs

MANIFEST_FORMAT = "snowlo-model/1"
MANIFEST_NAME = "manifest.json"

# Default parity tolerances (issue: export parity); written into every manifest.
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
        return {**DEFAULT_TOLERANCES, **self.manifest.get("parity_tolerances", {})}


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
    try:
        manifest = json.loads(manifest_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ModelDirError(f"{manifest_path}: not valid JSON ({exc})") from None
    fmt = manifest.get("format") if isinstance(manifest, dict) else None
    if fmt != MANIFEST_FORMAT:
        raise ModelDirError(
            f"{manifest_path}: unknown model-directory format {fmt!r}; this snowlo reads {MANIFEST_FORMAT!r}. "
            "Re-export the checkpoint with this snowlo version ('snowlo export CKPT OUT_DIR')."
        )
    try:
        config = ModelConfig.from_saved(manifest["config"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ModelDirError(f"{manifest_path}: invalid model config ({exc})") from None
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
        file = _graph_file(path, manifest_path, name, entry["file"])
        blob = file.read_bytes()  # hashed and loaded from these very bytes: no swap in between
        digest = hashlib.sha256(blob).hexdigest()
        if digest != entry["sha256"]:
            raise ModelDirError(
                f"{file}: sha256 {digest[:12]}... does not match the manifest ({entry['sha256'][:12]}...); "
                "the file was modified or corrupted. Re-export the model."
            )
        inputs = entry.get("inputs")
        if inputs is not None and not isinstance(inputs, list):
            raise ModelDirError(f"{manifest_path}: graph {name!r} 'inputs' must be a list, got {type(inputs).__name__}")
        if inputs and [t.get("name") if isinstance(t, dict) else None for t in inputs] != spec.input_names:
            raise ModelDirError(f"{file}: graph inputs differ from what this snowlo expects for {name!r}")
        files[name], blobs[name] = file, blob
    return ModelDir(path, manifest, config, specs, files, blobs)


def _graph_file(folder: Path, manifest_path: Path, name: str, file: str) -> Path:
    """A graph's file: a plain file name inside the model directory, refused before anything is read
    if it is absolute, climbs out with '..', names a subfolder or is a link out of the folder."""
    if "\x00" in file or Path(file).name != file or file in (".", ".."):
        raise ModelDirError(f"{manifest_path}: graph {name!r} file {file!r} must be a plain file name inside {folder}")
    resolved = (folder / file).resolve()
    if resolved.parent != folder.resolve():
        raise ModelDirError(f"{manifest_path}: graph {name!r} file {file!r} resolves outside {folder} (a link?)")
    if not resolved.is_file():
        raise ModelDirError(f"{folder / file}: graph {name!r} is missing from the model directory")
    return folder / file
