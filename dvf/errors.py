"""The one base of errors a user can cause and fix: the CLI prints each as one line and exits with 2."""

from __future__ import annotations

EXIT_USAGE = 2


class DvfError(Exception):
    """An error the user can fix (bad grid, bad flag, unreachable peer, corrupt checkpoint); one line, no traceback."""


class UsageError(DvfError, ValueError):
    """A command-line flag or argument that cannot be used; the message names the flag and the fix."""


class RunError(DvfError):
    """A run that cannot go on (a peer gone for good, a mismatched process); the message names the cause and fix."""
