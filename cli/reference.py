"""docs/cli.md from the app itself: every command, its arguments and options, as ``--help`` has them.

python -m snowlo.cli.reference > docs/cli.md      (tests/test_cli.py holds the file to this output)
"""

from __future__ import annotations

import click
import typer.main

from .main import app

HEADER = """# Command reference

Every `snowlo` command with its arguments and options, as `snowlo COMMAND --help` prints them (this page is
generated: `python -m snowlo.cli.reference > docs/cli.md`; a test keeps it in step). Exit codes: 0 done, 1 a
numeric failure (parity outside tolerance, a fleet regression), 2 unusable input (one line naming the file and
the problem; `snowlo --debug` shows the traceback), 130 interrupted (the frames done are kept).
"""


def _commands(group: click.Group, prefix: str):
    for name in group.list_commands(click.Context(group)):
        command = group.get_command(click.Context(group), name)
        if hasattr(command, "list_commands"):
            yield from _commands(command, f"{prefix} {name}")
        else:
            yield f"{prefix} {name}", command


def _row(param: click.Parameter) -> str:
    text = (getattr(param, "help", "") or "").replace("|", "/")
    if param.param_type_name == "argument":
        return f"| `{param.name.upper()}` | {'required' if param.required else 'optional'} | {text} |"
    name = " / ".join(param.opts + param.secondary_opts)
    if param.is_flag and param.secondary_opts:
        default = param.opts[0] if param.default else param.secondary_opts[0]
    else:
        default = "" if param.default is None or param.is_flag else str(param.default)
    return f"| `{name}` | {default} | {text} |"


def reference() -> str:
    root = typer.main.get_command(app)
    parts = [HEADER]
    for name, command in _commands(root, "snowlo"):
        summary = (command.help or "").strip().replace("\n", " ")
        params = [p for p in command.params if p.name != "help"]
        parts += [f"## {name}", "", summary, ""]
        if params:
            parts += ["| argument / option | default | meaning |", "|---|---|---|", *(_row(p) for p in params), ""]
    return "\n".join(parts)


if __name__ == "__main__":
    print(reference(), end="")
