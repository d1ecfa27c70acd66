"""One error hierarchy for every stage of bondgraph.

Every error carries zero or more :class:`Diagnostic` objects.  A diagnostic has
an optional :class:`SourceSpan`; ``str()`` renders ``file:line:col: error: msg``
followed by the source line and a caret, so the CLI can print errors as-is.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

__all__ = [
    "SourceSpan",
    "Diagnostic",
    "BondGraphError",
    "BgSyntaxError",
    "ElaborationError",
    "CausalityError",
    "EquationError",
    "SimulationError",
    "ExportError",
]


@dataclass(frozen=True)
class SourceSpan:
    """A position in a source file (1-based line and column)."""

    file: str
    line: int
    column: int
    end_line: int | None = None
    end_column: int | None = None
    text: str | None = None  # the whole source text, when available

    def source_line(self) -> str | None:
        text = self.text
        if text is None:
            try:
                text = Path(self.file).read_text(encoding="utf-8")
            except OSError:
                return None
        lines = text.splitlines()
        if 1 <= self.line <= len(lines):
            return lines[self.line - 1]
        return None

    def __str__(self) -> str:
        return f"{self.file}:{self.line}:{self.column}"


@dataclass(frozen=True)
class Diagnostic:
    """One problem found by a stage."""

    message: str
    span: SourceSpan | None = None
    severity: str = "error"  # "error" | "warning" | "note"
    path: str | None = None  # instance path such as robot.arm.joint2.R

    def render(self) -> str:
        where = f"{self.span}: " if self.span else ""
        head = f"{where}{self.severity}: {self.message}"
        if self.span is None:
            return head
        line = self.span.source_line()
        if line is None:
            return head
        caret = " " * (max(self.span.column, 1) - 1) + "^"
        if self.span.end_line == self.span.line and self.span.end_column:
            width = max(1, self.span.end_column - self.span.column)
            caret = " " * (max(self.span.column, 1) - 1) + "^" * width
        return f"{head}\n    {line}\n    {caret}"

    def __str__(self) -> str:
        return self.render()


class BondGraphError(Exception):
    """Base class of every error bondgraph raises on purpose."""

    stage = "bondgraph"

    def __init__(self, message: str | None = None, *, span: SourceSpan | None = None,
                 diagnostics: list[Diagnostic] | None = None, path: str | None = None):
        diags = list(diagnostics or [])
        if message is not None:
            diags.insert(0, Diagnostic(message, span, "error", path))
        self.diagnostics: list[Diagnostic] = diags
        super().__init__(self.render())

    @property
    def message(self) -> str:
        return self.diagnostics[0].message if self.diagnostics else ""

    @property
    def span(self) -> SourceSpan | None:
        return self.diagnostics[0].span if self.diagnostics else None

    def render(self) -> str:
        return "\n".join(d.render() for d in self.diagnostics)

    def __str__(self) -> str:
        return self.render()


class BgSyntaxError(BondGraphError, SyntaxError):
    stage = "syntax"

    def __init__(self, *args, **kwargs):
        BondGraphError.__init__(self, *args, **kwargs)

    def __str__(self) -> str:  # SyntaxError overrides __str__
        return self.render()


class ElaborationError(BondGraphError, ValueError):
    stage = "elaboration"


class CausalityError(BondGraphError, ValueError):
    stage = "causality"


class EquationError(BondGraphError, ValueError):
    stage = "equations"


class SimulationError(BondGraphError, RuntimeError):
    stage = "simulation"


class ExportError(BondGraphError, RuntimeError):
    stage = "export"
