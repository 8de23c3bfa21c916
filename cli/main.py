"""``snowlo``: export, run, parity, eval, simulate, train, bench, demo, info.

Commands that need torch import it inside the command, so ``snowlo run`` works without torch.
Errors the user can fix print one line and exit 2; ``--debug`` shows the traceback.
"""

from __future__ import annotations

import sys

import typer
from rich.console import Console
from rich.table import Table

app = typer.Typer(
    name="snowlo",
    help="Snowy-weather LiDAR odometry: export a checkpoint to ONNX, run it on CPU, prove parity.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
console = Console()
err_console = Console(stderr=True)
state = {"debug": False}


@app.callback()
def _root(debug: bool = typer.Option(False, "--debug", help="Show full tracebacks on errors.")) -> None:
    state["debug"] = debug


@app.command()
def info() -> None:
    """Print versions of snowlo and its libraries, and the default model configuration."""
    import importlib.metadata as md

    import snowlo
    from snowlo.runtime.config import config_field_table

    versions = Table(title="snowlo " + snowlo.__version__, show_header=True)
    versions.add_column("package")
    versions.add_column("version")
    for name in ("numpy", "scipy", "numba", "onnxruntime", "open3d", "torch", "onnx", "onnxscript"):
        try:
            versions.add_row(name, md.version(name))
        except md.PackageNotFoundError:
            hint = " (pip install 'snowlo[export]')" if name in ("torch", "onnx", "onnxscript") else ""
            versions.add_row(name, "[dim]not installed" + hint + "[/dim]")
    console.print(versions)
    cfg = Table(title="default ModelConfig", show_header=True)
    cfg.add_column("field")
    cfg.add_column("default")
    for name, value in config_field_table():
        cfg.add_row(name, str(value))
    console.print(cfg)


def fail(message: str, code: int = 2) -> "typer.Exit":
    err_console.print(f"[bold red]error:[/bold red] {message}")
    return typer.Exit(code)


def main() -> None:
    """Console entry point: user errors become one red line and exit 2 (traceback with --debug)."""
    try:
        app()
    except (ValueError, FileNotFoundError, OSError) as exc:
        if "--debug" in sys.argv:
            raise
        err_console.print(f"[bold red]error:[/bold red] {exc}")
        sys.exit(2)


if __name__ == "__main__":
    main()
