"""The ``snowlo`` command line (typer). Torch-side modules are imported lazily inside commands."""
