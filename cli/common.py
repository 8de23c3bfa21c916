"""What every command shares: the consoles, one-line errors, and checks for the optional extras."""

from __future__ import annotations

import contextlib
import importlib.util
import os

import typer
from rich.console import Console
from rich.progress import Progress
from rich.text import Text

# emoji off: ":car:" in a file name or a --device value is text, never a picture
console = Console(emoji=False)
if not console.is_terminal and "COLUMNS" not in os.environ:
    console = Console(width=120, emoji=False)  # piped into a log or a CI job: wide tables rather than wrapped cells
err_console = Console(stderr=True, soft_wrap=True, emoji=False)
TOPIC_HELP = "The sensor_msgs/PointCloud2 topic of a recording (needed only when it has several)."
THREADS_HELP = "onnxruntime intra-op threads (default: all cores)."


def say(label: str, style: str, message: str, to: Console | None = None) -> None:
    """A styled label and the message verbatim (paths and user values are never markup: brackets and colons stay)."""
    (to or err_console).print(Text.assemble((label, style), " ", str(message)), highlight=False)


def print_error(message: str) -> None:
    """One red 'error:' and the message verbatim, on one line (no markup, no emoji, no wrapping)."""
    say("error:", "bold red", message)


def fail(message: str, code: int = 2) -> typer.Exit:
    print_error(message)
    return typer.Exit(code)


def progress(*columns, disable: bool = False) -> Progress:
    """A transient progress bar on stderr, shown only on a terminal: elsewhere a live display leaves a blank line
    (before an error, in a log) and draws nothing anyone sees."""
    return Progress(*columns, console=err_console, transient=True, disable=disable or not err_console.is_terminal)


def status(text: str):
    """A spinner with ``text`` on a terminal; nothing elsewhere (as ``progress``)."""
    return console.status(text) if console.is_terminal else contextlib.nullcontext()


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
