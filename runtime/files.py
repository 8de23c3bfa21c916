"""Atomic, non-clobbering output files: write to a temporary file beside the target, then rename."""

from __future__ import annotations

import ctypes
import errno
import json
import math
import os
import shutil
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from .errors import SnowloError


class OutputExistsError(SnowloError, FileExistsError):
    """An output that exists and is not replaced without --force."""


def publish_mode(path: str | os.PathLike, directory: bool = False) -> None:
    """mkstemp / mkdtemp create 0600 files and 0700 folders; give finished outputs the usual umask-based permissions."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, (0o777 if directory else 0o666) & ~umask)


@contextmanager
def atomic_output(path: str | os.PathLike, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is renamed onto ``path``, else removed.

    Refuses to replace an existing file unless ``overwrite``.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise OutputExistsError(f"{path}: already exists; not overwriting it (pass --force to replace it)")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        publish_mode(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


@contextmanager
def atomic_directory(path: str | os.PathLike, overwrite: bool = False) -> Iterator[Path]:
    """Yield an empty hidden staging folder beside ``path``; on success it becomes ``path`` in one
    rename (with ``overwrite``, an existing ``path`` is swapped out only then), else it is removed.

    Refuses an existing non-empty ``path`` unless ``overwrite``: earlier results are never lost silently.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputExistsError(f"{path}: is a file, not a folder; choose a new folder")
    if path.exists() and any(path.iterdir()) and not overwrite:
        raise OutputExistsError(f"{path}: already exists and is not empty; choose a new folder or pass --force to replace it")
    writable_folder(path.parent, "folder")  # a file on the way, or no right to write: said before any work
    path.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent))
    try:
        yield staging
        publish_mode(staging, directory=True)
        if path.exists() and overwrite:
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".old", dir=path.parent))
            os.replace(path, old / path.name)
            os.replace(staging, path)
            shutil.rmtree(old, ignore_errors=True)
        else:  # never onto a folder another writer finished meanwhile
            if path.is_dir() and not any(path.iterdir()):
                path.rmdir()  # an empty folder the user made for it
            rename_no_replace(staging, path)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


_RENAME_NOREPLACE = 1  # linux/fs.h
_AT_FDCWD = -100


def rename_no_replace(source: Path, target: Path) -> None:
    """Rename ``source`` to ``target`` in one step that fails (OutputExistsError) if ``target`` exists, even when
    another process creates it at the same moment: Linux's renameat2(RENAME_NOREPLACE); elsewhere (or on a file
    system without it) a check and a rename, which a writer in between can still win."""
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = getattr(libc, "renameat2", None)
        if renameat2 is not None:
            if renameat2(_AT_FDCWD, os.fsencode(source), _AT_FDCWD, os.fsencode(target), _RENAME_NOREPLACE) == 0:
                return
            code = ctypes.get_errno()
            if code == errno.EEXIST:
                raise OutputExistsError(f"{target}: already exists (another writer finished it first); not replacing it")
            if code not in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP):
                raise OSError(code, os.strerror(code), str(target))
    if os.path.lexists(target):
        raise OutputExistsError(f"{target}: already exists (another writer finished it first); not replacing it")
    os.rename(source, target)


def writable_folder(path: str | os.PathLike, what: str = "--out") -> Path:
    """Check, before any work, that files can be created in the folder ``path`` (or in the nearest existing folder
    above it, where it is to be made): it is not a file, and a temporary file can be made there."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputExistsError(f"{path}: is a file, not a folder; choose another {what}")
    existing = path
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise OutputExistsError(f"{existing}: is a file, so {path} cannot be made; choose another {what}")
    try:
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as exc:
        raise OutputExistsError(f"{path}: cannot write into {existing} ({exc.strerror}); choose another {what}") from None
    return path


def finite_or_none(value):
    """``value`` with every NaN or infinity (at any depth of dicts, lists and tuples) replaced by None."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: finite_or_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_or_none(v) for v in value]
    return value


def json_text(value) -> str:
    """Strict JSON (what every parser accepts): a figure that could not be computed (NaN, inf) is null."""
    return json.dumps(finite_or_none(value), indent=2, allow_nan=False) + "\n"


def atomic_write_text(path: str | os.PathLike, text: str, overwrite: bool = False) -> Path:
    """Write ``text`` to ``path`` atomically; refuse to replace an existing file unless ``overwrite``."""
    with atomic_output(path, overwrite) as tmp:
        tmp.write_text(text)
    return Path(path)
