"""Abstract syntax tree of the ``.bg`` language.

Stage: produced by :func:`bondgraph.lang.parser.parse` (``SourceFile -> ast.Module``)
and consumed by :mod:`bondgraph.lang.elaborate`.  Every node is a frozen
dataclass carrying a :class:`~bondgraph.errors.SourceSpan`; nothing here
depends on the parser library.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from ..errors import SourceSpan

__all__ = [
    "Node", "Expr", "Number", "Quantity", "Name", "Call", "Array", "BinOp", "UnaryOp",
    "Attr", "Index", "UnitDecl", "Stmt", "Import", "Data", "Let", "Param", "Input",
    "PortType", "Port", "LawEq", "Decl", "Arg", "Ref", "Arrow", "Connect", "Integrate",
    "Output", "Signal", "For", "Component", "Module", "InstName",
]


def _span() -> object:
    return field(default=None, compare=False, kw_only=True)


@dataclass(frozen=True)
class Node:
    span: SourceSpan | None = _span()


# ----------------------------------------------------------------- expressions
@dataclass(frozen=True)
class Expr(Node):
    pass


@dataclass(frozen=True)
class Number(Expr):
    value: float
    text: str


@dataclass(frozen=True)
class Quantity(Expr):
    """A number with a unit; ``value`` is already in SI."""

    value: float
    text: str
    unit: str
    factor: float
    dim: tuple[int, ...]


@dataclass(frozen=True)
class Name(Expr):
    name: str


@dataclass(frozen=True)
class Call(Expr):
    func: str
    args: tuple[Expr, ...]


@dataclass(frozen=True)
class Array(Expr):
    """``[a, b, c]`` (a column vector) or ``[[..], [..]]`` (a matrix, by rows)."""

    items: tuple[Expr, ...]


@dataclass(frozen=True)
class BinOp(Expr):
    op: str  # + - * / @ ^
    left: Expr
    right: Expr


@dataclass(frozen=True)
class UnaryOp(Expr):
    op: str  # - +
    operand: Expr


@dataclass(frozen=True)
class Attr(Expr):
    obj: Expr
    attr: str


@dataclass(frozen=True)
class Index(Expr):
    """``x[i]`` or ``x[i, j]`` (1-based)."""

    obj: Expr
    indices: tuple[Expr, ...]


# ------------------------------------------------------------------ statements
@dataclass(frozen=True)
class UnitDecl(Node):
    text: str
    factor: float
    dim: tuple[int, ...]


@dataclass(frozen=True)
class InstName(Node):
    """A declared name, possibly interpolated: ``link[i]``."""

    base: str
    indices: tuple[Expr, ...] = ()


@dataclass(frozen=True)
class Stmt(Node):
    pass


@dataclass(frozen=True)
class Import(Stmt):
    name: str  # dotted name or a file path
    is_file: bool = False


@dataclass(frozen=True)
class Data(Stmt):
    name: str
    path: str


@dataclass(frozen=True)
class Let(Stmt):
    name: str
    expr: Expr


@dataclass(frozen=True)
class Param(Stmt):
    name: str
    unit: UnitDecl | None
    default: Expr
    doc: str | None = None


@dataclass(frozen=True)
class Input(Stmt):
    name: str
    unit: UnitDecl | None
    default: Expr | None
    doc: str | None = None


@dataclass(frozen=True)
class PortType(Node):
    domain: str | None
    dim: Expr | None


@dataclass(frozen=True)
class Ref(Node):
    """A reference to an element, instance or port: ``motor.shaft``, ``link[i].next``.

    ``parts`` holds ``str`` (an attribute) or :class:`Expr` (an index).
    """

    head: str
    parts: tuple[str | Expr, ...] = ()


@dataclass(frozen=True)
class Port(Stmt):
    name: str
    type: PortType
    target: Ref
    doc: str | None = None


@dataclass(frozen=True)
class LawEq(Node):
    var: str
    expr: Expr


@dataclass(frozen=True)
class Arg(Node):
    name: str
    expr: Expr


@dataclass(frozen=True)
class Decl(Stmt):
    """An element or component instance."""

    kind: str
    name: InstName
    type: PortType | None = None
    args: tuple[Arg, ...] | None = None
    value: Expr | None = None
    law: tuple[LawEq, ...] | None = None
    init: Expr | None = None
    doc: str | None = None
    kind_span: SourceSpan | None = field(default=None, compare=False)


@dataclass(frozen=True)
class Arrow(Node):
    """``->`` (no stroke), ``->|`` (stroke at head) or ``|->`` (stroke at tail)."""

    stroke: str | None  # None | "head" | "tail"


@dataclass(frozen=True)
class Connect(Stmt):
    refs: tuple[Ref, ...]
    arrows: tuple[Arrow, ...]
    fixed: bool = False


@dataclass(frozen=True)
class Integrate(Stmt):
    name: InstName
    unit: UnitDecl | None
    expr: Expr
    init: Expr | None = None


@dataclass(frozen=True)
class Signal(Stmt):
    """``signal name = expr``: a named algebraic signal, computed once (``Model.define``)."""

    name: InstName
    unit: UnitDecl | None
    expr: Expr
    doc: str | None = None


@dataclass(frozen=True)
class Output(Stmt):
    name: InstName
    unit: UnitDecl | None
    expr: Expr
    doc: str | None = None


@dataclass(frozen=True)
class For(Stmt):
    var: str
    start: Expr
    stop: Expr
    body: tuple[Stmt, ...]


@dataclass(frozen=True)
class Component(Stmt):
    name: str
    is_model: bool
    body: tuple[Stmt, ...]
    doc: str | None = None


@dataclass(frozen=True)
class Module(Node):
    filename: str
    items: tuple[Stmt, ...]
    text: str = field(default="", compare=False, repr=False)

    @property
    def components(self) -> dict[str, Component]:
        return {c.name: c for c in self.items if isinstance(c, Component)}
