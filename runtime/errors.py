"""The one error type of snowlo's domain: ``SnowloError``.

A ``SnowloError`` is a problem with the user's input, files or set-up that the user can fix (a bad
scan, a tampered model directory, an option out of range); the message names the file and the
problem, and the CLI prints it as one line and exits 2. Any other exception is a bug and keeps its
traceback. The specific errors (ScanError, ModelDirError, ...) also derive from ValueError, as
before, so existing ``except ValueError`` code keeps working.
"""

from __future__ import annotations


class SnowloError(Exception):
    """A problem the user can fix; the message names the file (or option) and the problem."""


class UsageError(SnowloError, ValueError):
    """Bad input with no more specific type: an option out of range, mismatched configurations."""


class MissingFileError(SnowloError, FileNotFoundError):
    """A file the command needs is not there (the message says which, and what would create it)."""


__all__ = ["MissingFileError", "SnowloError", "UsageError"]
