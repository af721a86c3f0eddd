"""User-facing errors.

Every error a user can cause (a bad file, a bad option, a bad request) is a
``FlairError`` with a one-line, actionable message that names the file, the
field and the value. The CLI prints ``error: <message>`` and exits with
``exit_code`` (2 for usage errors, 1 for runtime errors); ``--debug`` shows the
traceback. ``assert`` is kept for internal invariants only.
"""

from __future__ import annotations


class FlairError(Exception):
    """Base class of errors caused by user input or the user's environment."""

    exit_code: int = 1


class UsageError(FlairError):
    """A bad option, setting or argument (exit code 2)."""

    exit_code = 2


class ConfigError(UsageError):
    """A bad configuration value, preset or ``--set key=value``."""


class CatalogError(FlairError):
    """A catalog file or index that cannot be used (names file, column, row)."""


class LogError(FlairError):
    """A decision / episode log that cannot be read or written."""


class BundleError(FlairError):
    """A model bundle that is missing, incomplete or mismatched."""


class CheckpointError(FlairError):
    """A run folder or checkpoint that cannot be resumed or exported."""
