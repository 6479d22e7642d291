"""The farnav exception tree.

Every error farnav raises derives from :class:`FarnavError`. Errors about user input name the
file, and where it applies the row and the field, so a message alone says what to fix. A frame in
which nothing can be found is not an error: it is a result with a status.
"""

from __future__ import annotations

from pathlib import Path


class FarnavError(Exception):
    """Root of every error raised by farnav."""


class InputError(FarnavError):
    """Bad user input: a file, a row of it, or one field of that row.

    Attributes:
        path: the offending file, or None.
        row: 1-based data row (header excluded), or None.
        field: column or key name, or None.
    """

    def __init__(self, message: str, *, path: str | Path | None = None,
                 row: int | None = None, field: str | None = None):
        self.path = None if path is None else Path(path)
        self.row = row
        self.field = field
        where = []
        if self.path is not None:
            where.append(str(self.path))
        if row is not None:
            where.append(f"row {row}")
        if field is not None:
            where.append(f"field '{field}'")
        prefix = ", ".join(where)
        super().__init__(f"{prefix}: {message}" if prefix else message)


class ConfigError(InputError):
    """A pipeline, camera or scenario configuration that cannot be read or is invalid."""


class SequenceError(InputError):
    """A sequence directory that breaks the sequence format (missing file, bad row, ...)."""


class FrameError(InputError):
    """A frame image that cannot be read or has the wrong size or type."""


class OutputError(InputError):
    """An output that cannot be written, or that would overwrite an input of the same run."""


class CoreError(FarnavError):
    """An error reported by the Rust core (farnav._core)."""


class CapacityError(CoreError):
    """A configured capacity of the core is too small for the request (never raised per frame)."""
