"""The checkpoint shipped inside the package, and a model directory exported from it."""

from __future__ import annotations

from pathlib import Path

BUNDLED = Path(__file__).resolve().parent / "snowlo-sim.pt"


def bundled_checkpoint() -> Path | None:
    """The checkpoint shipped inside the package (snowlo/data/snowlo-sim.pt), if this install has it."""
    return BUNDLED if BUNDLED.is_file() else None


def bundled_model_dir(folder: Path) -> Path:
    """The bundled checkpoint exported into ``folder``/model (needs the export extra)."""
    from ..export import export_model

    checkpoint = bundled_checkpoint()
    if checkpoint is None:
        raise FileNotFoundError("this install has no bundled checkpoint (snowlo/data/snowlo-sim.pt)")
    return export_model(checkpoint, Path(folder) / "model")
