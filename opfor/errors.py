"""One error type for everything a user wrote or passed: diagnostics that name file, line and column.

The CLI prints ``str(error)`` and exits 1; library callers catch :class:`OpforError`.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Literal

Severity = Literal["error", "warning"]


@dataclass(frozen=True)
class Location:
    """A place in a user's file: 1-based line and column."""

    path: str
    line: int = 0
    col: int = 0

    def shifted(self, columns: int) -> Location:
        """The same line, ``columns`` further right (for positions inside a one-line scalar)."""
        return Location(self.path, self.line, self.col + columns)

    def __str__(self) -> str:
        if self.line <= 0:
            return self.path
        return f"{self.path}:{self.line}:{self.col}"


@dataclass(frozen=True)
class Diagnostic:
    """One message about one place, printed as ``FILE:LINE:COL: error: message``."""

    location: Location | None
    message: str
    severity: Severity = "error"

    def __str__(self) -> str:
        where = f"{self.location}: " if self.location is not None else ""
        return f"{where}{self.severity}: {self.message}"


class OpforError(Exception):
    """A problem with user input; carries every diagnostic found, errors and warnings."""

    def __init__(self, diagnostics: Diagnostic | str | Sequence[Diagnostic], hint: str | None = None):
        if isinstance(diagnostics, str):
            diagnostics = [Diagnostic(None, diagnostics)]
        elif isinstance(diagnostics, Diagnostic):
            diagnostics = [diagnostics]
        self.diagnostics: list[Diagnostic] = list(diagnostics)
        self.hint = hint
        super().__init__(str(self))

    def __str__(self) -> str:
        lines = [str(d) for d in self.diagnostics]
        if self.hint:
            lines.append(f"hint: {self.hint}")
        return "\n".join(lines)


class Diagnostics:
    """Collects the problems of one file so that all of them are reported at once."""

    def __init__(self) -> None:
        self.items: list[Diagnostic] = []

    def error(self, location: Location | None, message: str) -> None:
        """Record an error."""
        self.items.append(Diagnostic(location, message, "error"))

    def warning(self, location: Location | None, message: str) -> None:
        """Record a warning (reported, but the file is still usable)."""
        self.items.append(Diagnostic(location, message, "warning"))

    def extend(self, other: Iterable[Diagnostic]) -> None:
        """Take over diagnostics found elsewhere (e.g. in an included file)."""
        self.items.extend(other)

    @property
    def errors(self) -> list[Diagnostic]:
        """Only the errors."""
        return [d for d in self.items if d.severity == "error"]

    @property
    def warnings(self) -> list[Diagnostic]:
        """Only the warnings."""
        return [d for d in self.items if d.severity == "warning"]

    def raise_if_errors(self) -> None:
        """Raise one OpforError with every diagnostic, if any of them is an error."""
        if self.errors:
            raise OpforError(sorted(self.items, key=_order))


def _order(d: Diagnostic) -> tuple[str, int, int]:
    loc = d.location
    return (loc.path, loc.line, loc.col) if loc else ("", 0, 0)


def did_you_mean(word: str, choices: Iterable[str]) -> str:
    """`` (did you mean 'x'?)`` for the closest choice, or ``""`` when nothing is close."""
    close = difflib.get_close_matches(word, list(choices), n=1, cutoff=0.6)
    return f" (did you mean '{close[0]}'?)" if close else ""
