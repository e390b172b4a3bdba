"""Exceptions raised by fgnss. Every input error names the file, the record and the problem."""

from __future__ import annotations

from pathlib import Path


class FgnssError(Exception):
    """Base class of all fgnss errors."""


class InputError(FgnssError):
    """Malformed or unusable input: names the file, the line (when known) and the problem."""

    def __init__(self, path: str | Path | None, message: str, line: int | None = None) -> None:
        self.path = None if path is None else Path(path)
        self.line = line
        self.message = message
        where = "" if path is None else f"{path}"
        if line is not None:
            where += f":{line}"
        super().__init__(f"{where}: {message}" if where else message)


class RinexError(InputError):
    """A RINEX file that cannot be read."""


class TruthError(InputError):
    """A ground-truth file that cannot be read."""


class OutputError(InputError):
    """An output that cannot be written: names the file and the reason (fatal)."""


class ConfigError(FgnssError):
    """An invalid configuration key or value."""


class NavigationError(FgnssError):
    """No usable navigation data (ephemerides) for what was asked."""
