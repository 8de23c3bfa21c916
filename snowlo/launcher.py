"""The ``snowlo`` command: the process restarts itself once with jemalloc preloaded, where it is installed.

Training and streaming free and reallocate buffers of tens of MB at every step; glibc hands them back to the system
and faults them in again (12.8 M page faults and half the CPU in the kernel in a six-step training profile), and
its tunables cannot keep blocks above 32 MB. jemalloc with decay off keeps them. ``SNOWLO_ALLOCATOR=system`` keeps
glibc's; children (Ray, benchmarks' subprocesses) get the environment the user gave.
"""

from __future__ import annotations

import ctypes.util
import json
import os
import sys
from pathlib import Path

JEMALLOC_PATHS = ("/usr/lib/x86_64-linux-gnu/libjemalloc.so.2", "/usr/lib/aarch64-linux-gnu/libjemalloc.so.2", "/usr/lib64/libjemalloc.so.2")
KEEP_MEMORY = "dirty_decay_ms:-1,muzzy_decay_ms:-1"  # freed pages stay with the process for the next step
_RESTARTED = "_SNOWLO_ALLOCATOR_RESTART"  # set only for the one restart: never a loop
_SAVED = ("LD_PRELOAD", "MALLOC_CONF")


def jemalloc_path() -> str | None:
    """The installed jemalloc shared library, or None."""
    found = next((p for p in JEMALLOC_PATHS if Path(p).is_file()), None)
    return found or ctypes.util.find_library("jemalloc")


def main() -> None:
    """The CLI, on jemalloc where it is installed (and not switched off): the process execs itself once with it
    preloaded, before anything is imported, and the restarted process puts the user's environment back."""
    restarted = os.environ.pop(_RESTARTED, None)
    if restarted is not None:
        _restore(json.loads(restarted))
    elif _wants_jemalloc() and (library := jemalloc_path()) is not None:
        os.execve(sys.executable, [sys.executable, "-m", "snowlo", *sys.argv[1:]], restart_environment(dict(os.environ), library))
    from snowlo.cli.main import main as cli

    cli()


def restart_environment(environ: dict[str, str], library: str) -> dict[str, str]:
    """The environment of the restart: ``library`` preloaded, decay off unless MALLOC_CONF is the user's, and what the
    user had set for both carried along for ``_restore``."""
    given = {name: environ.get(name) for name in _SAVED}
    env = {**environ, _RESTARTED: json.dumps(given), "LD_PRELOAD": " ".join(filter(None, (library, given["LD_PRELOAD"])))}
    env.setdefault("MALLOC_CONF", KEEP_MEMORY)
    return env


def _wants_jemalloc() -> bool:
    chosen = os.environ.get("SNOWLO_ALLOCATOR", "jemalloc")
    return sys.platform.startswith("linux") and chosen == "jemalloc" and "jemalloc" not in os.environ.get("LD_PRELOAD", "")


def _restore(given: dict[str, str | None], environ=os.environ) -> None:
    """The user's own LD_PRELOAD and MALLOC_CONF back (this process keeps jemalloc; its children get what was given)."""
    environ.pop(_RESTARTED, None)
    for name, value in given.items():
        if value is None:
            environ.pop(name, None)
        else:
            environ[name] = value
