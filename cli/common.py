"""What every command shares: the consoles, one-line errors, and checks for the optional extras."""

from __future__ import annotations

import importlib.util
import os

import typer
from rich.console import Console

console = Console()
if not console.is_terminal and "COLUMNS" not in os.environ:
    console = Console(width=120)  # piped into a log or a CI job: wide tables rather than wrapped cells
err_console = Console(stderr=True, soft_wrap=True)
TOPIC_HELP = "The sensor_msgs/PointCloud2 topic of a recording (needed only when it has several)."
THREADS_HELP = "onnxruntime intra-op threads (default: all cores)."


def print_error(message: str) -> None:
    """One red 'error:' and the message verbatim (no markup: paths may contain brackets; no wrapping)."""
    err_console.print("[bold red]error:[/bold red] ", end="")
    err_console.print(message, markup=False, highlight=False)


def fail(message: str, code: int = 2) -> typer.Exit:
    print_error(message)
    return typer.Exit(code)


def installed(*modules: str) -> bool:
    return all(importlib.util.find_spec(name) is not None for name in modules)


def need(command: str, extra: str, *modules: str) -> None:
    """A one-line error naming the extra to install when a command's optional modules are missing."""
    missing = [name for name in modules if not installed(name)]
    if missing:
        raise fail(f"'snowlo {command}' needs {' and '.join(missing)}: pip install 'snowlo[{extra}]'")


def need_export_extra(command: str) -> None:
    need(command, "export", "torch", "onnx")


def refuse_existing(path, force: bool, option: str = "--json") -> None:
    """An output file that exists is kept unless --force, and its folder must be writable (checked before any work)."""
    from snowlo.runtime.files import writable_folder

    if path is None:
        return
    if path.exists() and not force:
        raise fail(f"{path}: already exists; not overwriting it (pass --force)")
    writable_folder(path.parent, option)
