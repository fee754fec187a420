"""Diagnostics: what the loader and the lint tell a tree author, positioned like a compiler's.

``str(diagnostic)`` is one line, ``file:line:col: error: message [key]``, which editors and CI
logs turn into links; :func:`format_diagnostics` adds the source line with a caret under the
column, and a count.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Literal

Severity = Literal["error", "warning"]


@dataclass(frozen=True)
class Diagnostic:
    """One finding in a tree file.

    Attributes:
        file: the file as the author named it (relative paths stay relative).
        line: 1-based line.
        column: 1-based column.
        key: the YAML path of the offending value, e.g. ``root.sequence.children[2].params.speed``
            (empty for the file as a whole).
        message: what is wrong and, where possible, what would be right.
        severity: ``"error"`` stops the load; ``"warning"`` is a lint finding.
        code: a stable name for lint rules (``"energy-outside-guard"``…), empty for errors of
            the language itself.
        source_line: the text of the offending line, for display only.
    """

    file: str
    line: int
    column: int
    key: str
    message: str
    severity: Severity = "error"
    code: str = ""
    source_line: str = field(default="", compare=False, repr=False)

    def __str__(self) -> str:
        where = f"{self.file}:{self.line}:{self.column}: {self.severity}: {self.message}"
        return f"{where} [{self.key}]" if self.key else where


class TreeLoadError(Exception):
    """A tree file (or one of its includes) has errors; nothing of it may run."""

    def __init__(self, diagnostics: Sequence[Diagnostic]) -> None:
        self.diagnostics = list(diagnostics)
        super().__init__(format_diagnostics(self.diagnostics, source=False))


def format_diagnostics(diagnostics: Iterable[Diagnostic], *, source: bool = True) -> str:
    """Diagnostics one per line, each optionally followed by its source line and a caret.

    Ends with a count, e.g. ``2 errors, 1 warning``, or is empty when there is nothing to say.
    """
    items = list(diagnostics)
    if not items:
        return ""
    lines: list[str] = []
    for item in items:
        lines.append(str(item))
        if source and item.source_line:
            shown = item.source_line.expandtabs(1)  # keep the caret under the right column
            lines.append(f"    {shown}")
            lines.append(f"    {' ' * (item.column - 1)}^")
    errors = sum(1 for item in items if item.severity == "error")
    warnings = len(items) - errors
    counts = [
        f"{n} {word}{'' if n == 1 else 's'}"
        for n, word in ((errors, "error"), (warnings, "warning"))
        if n
    ]
    lines.append(", ".join(counts))
    return "\n".join(lines)
