"""Bond-graph models built in code: elements, ports, bonds and signals.

Stage: this is the *FlatGraph* of the pipeline.  The ``.bg`` elaborator and
Python users both build a :class:`Model`; :func:`bondgraph.causality.assign_causality`
takes it in and returns a :class:`~bondgraph.causality.CausalGraph`.

Conventions
-----------
* A bond points from ``tail`` to ``head``: the half-arrow is the direction of
  positive power ``effort . flow``.
* Every variable is a sympy expression.  A bond of dimension ``n`` has the
  efforts ``e[0..n-1]`` and the flows ``f[0..n-1]``; scalar bonds have ``n = 1``.
* Passive one-ports (C, I, R) use power *into* the element.  When a bond points
  away from such an element the flow is negated in its law.
* ``TF(M)`` with port 1 (in) and port 2 (out): ``f2 = M f1`` and ``e1 = M^T e2``.
  A scalar ratio ``n`` gives the textbook ``e1 = n e2``, ``f2 = n f1``.
* ``GY(G)``: ``e2 = G f1`` and ``e1 = G^T f2``; scalar ``e1 = r f2``, ``e2 = r f1``.
* 0-junction: equal efforts, signed flows sum to zero; 1-junction: dual.
"""
from __future__ import annotations

import contextlib
import gc
import re
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

import sympy as sp

from .errors import ElaborationError, SourceSpan

__all__ = [
    "Model",
    "Element",
    "Port",
    "Bond",
    "Parameter",
    "Input",
    "Integrator",
    "Output",
    "ELEMENT_KINDS",
    "t",
    "paused_gc",
]

@contextlib.contextmanager
def paused_gc():
    """Pause Python's cyclic garbage collector for a model build or a derivation.

    Building a model and deriving its equations allocate hundreds of thousands
    of small sympy objects that stay alive until the stage ends; the
    collector's repeated traversals of them cost 10-25 % of the time and grow
    faster than the model, and they reclaim nothing (reference counting still
    frees everything).  Collection resumes, if it was on, when the block ends,
    also when it raises.  Also a decorator (``@paused_gc()``); nesting is free::

        with paused_gc():
            m = build_my_big_model()
    """
    was_on = gc.isenabled()
    if was_on:
        gc.disable()
    try:
        yield
    finally:
        if was_on:
            gc.enable()


#: The time symbol shared by every model.
t = sp.Symbol("t", real=True)

ONE_PORTS = {"Se", "Sf", "C", "I", "R"}
TWO_PORTS = {"TF", "GY"}
JUNCTIONS = {"0", "1"}
ELEMENT_KINDS = ONE_PORTS | TWO_PORTS | JUNCTIONS


#: A name: dotted identifiers, each optionally indexed (``arm.link[2].J``, ``R[1,2]``).
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\[[0-9]+(,[0-9]+)*\])*(\.[A-Za-z_][A-Za-z0-9_]*(\[[0-9]+(,[0-9]+)*\])*)*")


def check_name(name: Any, what: str, span: SourceSpan | None = None) -> str:
    """``name`` if it is a valid name, else an :class:`ElaborationError`.

    Names reach generated C, XML and CSV headers; the ``.bg`` grammar only
    makes such names, and models built in Python are held to the same rule.
    """
    if not isinstance(name, str) or len(name) > 1000 or not _NAME.fullmatch(name):
        raise ElaborationError(
            f"invalid {what} name {name!r}: use letters, digits and '_', dotted paths "
            "(arm.joint2) and indices (link[1])", span=span)
    return name


def _expression(value: Any, what: str = "value") -> Any:
    """``value`` as sympy: a string is read by the ``.bg`` expression grammar in ``t``
    (:func:`bondgraph.lang.values.parse_user_expression`), never by ``sympify``, which
    evaluates Python; numbers and sympy objects pass through ``sympify`` unchanged."""
    if isinstance(value, str):
        from .lang.values import parse_user_expression

        return parse_user_expression(value, where=what)
    if isinstance(value, (list, tuple)):
        return [_expression(v, what) for v in value]
    return sp.sympify(value, strict=True) if not isinstance(value, sp.Basic) else value


def _as_matrix(value: Any) -> sp.Matrix:
    if isinstance(value, sp.MatrixBase):
        return sp.Matrix(value)
    if isinstance(value, (list, tuple)):
        m = sp.Matrix(_expression(value))
        return m
    return sp.Matrix(1, 1, [_expression(value)])  # a third cheaper than Matrix([[v]])


@dataclass(eq=False)
class Port:
    """One port of an element.  ``dim`` is the bond dimension it accepts."""

    element: "Element"
    index: int
    dim: int
    domain: str | None = None
    bond: "Bond | None" = None

    @property
    def name(self) -> str:
        return f"{self.element.name}.{self.index + 1}"

    def __repr__(self) -> str:
        return f"Port({self.name}, dim={self.dim})"


@dataclass(eq=False)
class Element:
    """A bond-graph element.

    Attributes
    ----------
    name : str
        Instance path, e.g. ``robot.arm.joint2.R``.  Unique within a model.
    kind : str
        One of ``Se Sf C I R TF GY 0 1``.  Modulated transformers and gyrators
        (MTF, MGY) are TF/GY whose modulus contains signals.
    dim : int
        Dimension of the element's bonds (for TF/GY: of port 1).
    value : sympy.Matrix or None
        Source value, parameter (C: capacitance, I: inertance, R: resistance),
        or modulus (TF/GY).  Always a Matrix (1x1 for scalars).
    law : callable or None
        Nonlinear constitutive law; see :meth:`Model.C`, :meth:`Model.I`, :meth:`Model.R`.
    """

    name: str
    kind: str
    dim: int = 1
    value: sp.Matrix | None = None
    law: Callable | None = None
    inverse_law: Callable | None = None
    ports: list[Port] = field(default_factory=list)
    span: SourceSpan | None = None
    domain: str | None = None
    options: dict = field(default_factory=dict)
    initial: Any = None  # initial state (C: q, I: p) for storage elements

    @property
    def is_junction(self) -> bool:
        return self.kind in JUNCTIONS

    @property
    def bonds(self) -> list["Bond"]:
        return [p.bond for p in self.ports if p.bond is not None]

    def __repr__(self) -> str:
        return f"{self.kind}:{self.name}"


@dataclass(eq=False)
class Bond:
    """A power bond from ``tail`` to ``head`` (the half-arrow points at head)."""

    index: int
    tail: Port
    head: Port
    dim: int
    name: str
    span: SourceSpan | None = None
    #: optional causality request: the element that must (fixed) or should
    #: (preferred) set the effort on this bond.
    effort_from: Element | None = None
    fixed: bool = False
    #: the effort and flow symbols, one per component (``name.e`` / ``name.e[k]``).
    #: The equation builder works on these; :attr:`effort` and :attr:`flow` are the
    #: same symbols as column matrices, built on first use (a sympy Matrix costs
    #: about 25 us to create, more than the rest of a scalar bond).
    efforts: tuple = field(init=False, repr=False)
    flows: tuple = field(init=False, repr=False)

    def __post_init__(self) -> None:
        n = self.dim
        if n == 1:
            self.efforts = (sp.Symbol(f"{self.name}.e", real=True),)
            self.flows = (sp.Symbol(f"{self.name}.f", real=True),)
        else:
            self.efforts = tuple(sp.Symbol(f"{self.name}.e[{k}]", real=True) for k in range(n))
            self.flows = tuple(sp.Symbol(f"{self.name}.f[{k}]", real=True) for k in range(n))
        self._effort = self._flow = None

    @property
    def effort(self) -> sp.Matrix:
        """The efforts as an ``(n, 1)`` Matrix (always the same object)."""
        if self._effort is None:
            self._effort = sp.Matrix(self.efforts)
        return self._effort

    @property
    def flow(self) -> sp.Matrix:
        """The flows as an ``(n, 1)`` Matrix (always the same object)."""
        if self._flow is None:
            self._flow = sp.Matrix(self.flows)
        return self._flow

    def other(self, element: Element) -> Element:
        return self.head.element if self.tail.element is element else self.tail.element

    def port_of(self, element: Element) -> Port:
        return self.tail if self.tail.element is element else self.head

    def points_into(self, element: Element) -> bool:
        return self.head.element is element

    def __repr__(self) -> str:
        return f"Bond({self.tail.element.name} -> {self.head.element.name})"


@dataclass(eq=False)
class Parameter:
    name: str
    symbol: sp.Symbol
    value: float
    unit: str | None = None
    doc: str | None = None
    span: SourceSpan | None = None


@dataclass(eq=False)
class Input:
    name: str
    symbol: sp.Symbol
    default: float = 0.0
    unit: str | None = None
    doc: str | None = None
    span: SourceSpan | None = None
    has_default: bool = True  # False: declared without a default (the simulator warns when unset)


@dataclass(eq=False)
class Integrator:
    """A signal integrator: ``d(state)/dt = expr``; its output is the state."""

    name: str
    symbol: sp.Symbol
    expr: sp.Expr
    initial: Any = 0.0
    unit: str | None = None
    span: SourceSpan | None = None


@dataclass(eq=False)
class Output:
    name: str
    expr: sp.Matrix
    unit: str | None = None
    doc: str | None = None
    span: SourceSpan | None = None


class Model:
    """A flat bond graph under construction.

    Examples
    --------
    >>> m = Model("rc")
    >>> src = m.Se("U", 1.0)
    >>> j = m.junction1("j")
    >>> m.bond(src, j); m.bond(j, m.R("R", 1.0)); m.bond(j, m.C("C", 1.0))  # doctest: +ELLIPSIS
    Bond(...)
    """

    def __init__(self, name: str = "model", span: SourceSpan | None = None):
        self.name = check_name(name, "model", span)
        self.span = span
        self.elements: dict[str, Element] = {}
        self.bonds: list[Bond] = []
        self.parameters: dict[str, Parameter] = {}
        self.inputs: dict[str, Input] = {}
        self.integrators: dict[str, Integrator] = {}
        self.outputs: dict[str, Output] = {}
        self.signals: dict[str, sp.Matrix] = {}  # named signal expressions (sensors etc.)
        self.definitions: dict[str, tuple] = {}  # name -> (symbols, exprs, span)
        self.t = t

    # ------------------------------------------------------------------ naming
    def _check_new_name(self, name: str, span: SourceSpan | None) -> None:
        check_name(name, "element", span)
        if name in self.elements:
            prev = self.elements[name].span
            where = f" (first defined at {prev})" if prev else ""
            raise ElaborationError(f"duplicate name '{name}'{where}", span=span)

    # ------------------------------------------------------------------ params
    def parameter(self, name: str, value: float, unit: str | None = None,
                  doc: str | None = None, span: SourceSpan | None = None) -> sp.Symbol:
        """Declare a tunable numeric parameter; returns its symbol."""
        if check_name(name, "parameter", span) in self.parameters:
            raise ElaborationError(f"duplicate parameter '{name}'", span=span)
        sym = sp.Symbol(name, real=True)
        self.parameters[name] = Parameter(name, sym, float(value), unit, doc, span)
        return sym

    def input(self, name: str, default: float | None = 0.0, unit: str | None = None,
              doc: str | None = None, span: SourceSpan | None = None) -> sp.Symbol:
        """Declare an external input signal; returns its symbol."""
        if check_name(name, "input", span) in self.inputs:
            raise ElaborationError(f"duplicate input '{name}'", span=span)
        sym = sp.Symbol(name, real=True)
        self.inputs[name] = Input(name, sym, 0.0 if default is None else float(default), unit, doc, span,
                                  has_default=default is not None)
        return sym

    # ---------------------------------------------------------------- elements
    def add(self, kind: str, name: str, dim: int = 1, value: Any = None, *,
            law: Callable | None = None, inverse_law: Callable | None = None,
            span: SourceSpan | None = None, domain: str | None = None,
            initial: Any = None, **options: Any) -> Element:
        """Add an element of any kind (the generic form of the helpers below)."""
        if kind not in ELEMENT_KINDS:
            raise ElaborationError(
                f"unknown element kind '{kind}' (expected one of {', '.join(sorted(ELEMENT_KINDS))})",
                span=span)
        self._check_new_name(name, span)
        mat = None if value is None else _as_matrix(value)
        el = Element(name, kind, int(dim), mat, law, inverse_law, [], span, domain, dict(options), initial)
        if kind in ONE_PORTS:
            el.ports = [Port(el, 0, el.dim, domain)]
        elif kind in TWO_PORTS:
            if mat is None:
                raise ElaborationError(f"{kind} '{name}' needs a modulus", span=span)
            if kind == "TF":
                n2, n1 = mat.shape
            else:
                n2, n1 = mat.shape
            if mat.shape == (1, 1) and dim > 1:
                # scalar ratio on a vector bond: ratio * identity
                el.value = mat[0, 0] * sp.eye(dim)
                n2 = n1 = dim
            el.dim = n1
            el.ports = [Port(el, 0, n1, domain), Port(el, 1, n2, options.get("domain2", domain))]
        self.elements[name] = el
        return el

    def Se(self, name: str, value: Any = 0, dim: int = 1, **kw) -> Element:
        """Effort source.  ``value`` is an expression of t, inputs, signals, states."""
        return self.add("Se", name, dim, value if dim == 1 else _vec(value, dim), **kw)

    def Sf(self, name: str, value: Any = 0, dim: int = 1, **kw) -> Element:
        """Flow source."""
        return self.add("Sf", name, dim, value if dim == 1 else _vec(value, dim), **kw)

    def C(self, name: str, capacitance: Any = None, dim: int = 1, *, law: Callable | None = None,
          initial: Any = None, **kw) -> Element:
        """Capacitor (compliance).  Linear: ``e = C^-1 q``; nonlinear: ``law(q) -> e``."""
        if capacitance is None and law is None:
            raise ElaborationError(f"C '{name}' needs a capacitance or a law", span=kw.get("span"))
        return self.add("C", name, dim, _field(capacitance, dim), law=law, initial=initial, **kw)

    def I(self, name: str, inertance: Any = None, dim: int = 1, *, law: Callable | None = None,
          initial: Any = None, **kw) -> Element:
        """Inertia.  Linear: ``f = I^-1 p``; nonlinear: ``law(p) -> f``."""
        if inertance is None and law is None:
            raise ElaborationError(f"I '{name}' needs an inertance or a law", span=kw.get("span"))
        return self.add("I", name, dim, _field(inertance, dim), law=law, initial=initial, **kw)

    def R(self, name: str, resistance: Any = None, dim: int = 1, *, law: Callable | None = None,
          inverse_law: Callable | None = None, **kw) -> Element:
        """Resistor.  Linear: ``e = R f``; nonlinear ``law(f) -> e`` and optionally
        ``inverse_law(e) -> f`` for conductance causality."""
        if resistance is None and law is None and inverse_law is None:
            raise ElaborationError(f"R '{name}' needs a resistance or a law", span=kw.get("span"))
        return self.add("R", name, dim, _field(resistance, dim), law=law, inverse_law=inverse_law, **kw)

    def TF(self, name: str, modulus: Any, **kw) -> Element:
        """Transformer (MTF when the modulus contains signals): ``f2 = M f1``, ``e1 = M^T e2``."""
        return self.add("TF", name, kw.pop("dim", 1), modulus, **kw)

    MTF = TF

    def GY(self, name: str, modulus: Any, **kw) -> Element:
        """Gyrator (MGY when modulated): ``e2 = G f1``, ``e1 = G^T f2``."""
        return self.add("GY", name, kw.pop("dim", 1), modulus, **kw)

    MGY = GY

    def junction0(self, name: str, dim: int = 1, **kw) -> Element:
        """0-junction: common effort, flows sum to zero."""
        return self.add("0", name, dim, **kw)

    def junction1(self, name: str, dim: int = 1, **kw) -> Element:
        """1-junction: common flow, efforts sum to zero."""
        return self.add("1", name, dim, **kw)

    # ------------------------------------------------------------------- bonds
    def _free_port(self, x: Element | Port, role: str, span: SourceSpan | None) -> Port:
        if isinstance(x, Port):
            if x.bond is not None:
                raise ElaborationError(f"port {x.name} is already connected", span=span)
            return x
        if not isinstance(x, Element):
            raise ElaborationError(f"cannot bond {x!r}: not an element or port", span=span)
        if x.is_junction:
            p = Port(x, len(x.ports), x.dim, x.domain)
            x.ports.append(p)
            return p
        free = [p for p in x.ports if p.bond is None]
        if not free:
            raise ElaborationError(f"all ports of {x.kind} '{x.name}' are already connected", span=span)
        if x.kind in TWO_PORTS:
            # a bond leaving a two-port uses port 2, one arriving uses port 1
            want = 1 if role == "tail" else 0
            for p in free:
                if p.index == want:
                    return p
            return free[0]
        return free[0]

    def bond(self, tail: Element | Port, head: Element | Port, *, name: str | None = None,
             span: SourceSpan | None = None, effort_from: Element | None = None,
             fixed: bool = False) -> Bond:
        """Connect ``tail -> head`` (power positive from tail to head).

        ``effort_from`` requests that this end sets the effort (a causality
        preference, or a hard constraint with ``fixed=True``).
        """
        tp = self._free_port(tail, "tail", span)
        hp = self._free_port(head, "head", span)
        if tp.dim != hp.dim:
            if tp.element.is_junction and not tp.element.ports[:-1]:
                pass
            raise ElaborationError(
                f"bond dimension mismatch: {tp.element.kind} '{tp.element.name}' has dimension {tp.dim}, "
                f"{hp.element.kind} '{hp.element.name}' has dimension {hp.dim}", span=span)
        if tp.domain and hp.domain and tp.domain != hp.domain:
            raise ElaborationError(
                f"domain mismatch: '{tp.element.name}' is {tp.domain}, '{hp.element.name}' is {hp.domain}",
                span=span)
        idx = len(self.bonds)
        bname = check_name(name, "bond", span) if name else _bond_name(tp.element, hp.element, idx)
        b = Bond(idx, tp, hp, tp.dim, bname, span, effort_from, fixed)
        tp.bond = b
        hp.bond = b
        self.bonds.append(b)
        return b

    # ----------------------------------------------------------------- signals
    def effort(self, x: Element | Bond) -> sp.Matrix | sp.Expr:
        """Effort sensor: the effort of a bond, of a one-port, or a 0-junction's common effort."""
        return self._sensed(x, "effort")

    def flow(self, x: Element | Bond) -> sp.Matrix | sp.Expr:
        """Flow sensor: the flow of a bond, of a one-port, or a 1-junction's common flow."""
        return self._sensed(x, "flow")

    def _sensed(self, x: Element | Bond, what: str) -> sp.Matrix | sp.Expr:
        """The sensed symbol of a scalar bond, or the column Matrix of a vector bond."""
        if isinstance(x, Bond):
            return _sensed_of(x, what)
        if not isinstance(x, Element):
            raise ElaborationError(f"cannot sense the {what} of {x!r}")
        bonds = x.bonds
        if not bonds:
            raise ElaborationError(f"cannot sense the {what} of '{x.name}': it has no bonds", span=x.span)
        if x.kind == "0" and what == "flow" or x.kind == "1" and what == "effort":
            raise ElaborationError(
                f"a {x.kind}-junction has no common {what}; sense it on one of its bonds", span=x.span)
        if x.kind in TWO_PORTS:
            raise ElaborationError(f"sense a two-port's {what} on one of its bonds", span=x.span)
        return _sensed_of(bonds[0], what)

    def state(self, element: Element) -> sp.Matrix | sp.Expr:
        """The state (q of a C, p of an I) of a storage element, as a signal."""
        if element.kind not in ("C", "I"):
            raise ElaborationError(f"'{element.name}' is not a storage element", span=element.span)
        var = "q" if element.kind == "C" else "p"
        if element.dim == 1:
            return sp.Symbol(f"{element.name}.{var}", real=True)
        return sp.Matrix([sp.Symbol(f"{element.name}.{var}[{k}]", real=True) for k in range(element.dim)])

    def signal(self, name: str, expr: Any, span: SourceSpan | None = None) -> Any:
        """Name a signal expression (for documentation and outputs)."""
        self.signals[check_name(name, "signal", span)] = expr
        return expr

    def define(self, name: str, expr: Any, span: SourceSpan | None = None) -> sp.Matrix | sp.Expr:
        """A named algebraic signal ``name = expr``, computed once in the program.

        Returns its symbol (or a Matrix of symbols ``name[i]`` / ``name[i,j]``),
        which other expressions can use; this keeps products such as chained
        rotation matrices from being expanded into one large expression.
        """
        if check_name(name, "signal", span) in self.definitions or name in self.integrators:
            raise ElaborationError(f"duplicate signal '{name}'", span=span)
        e = expr if isinstance(expr, sp.MatrixBase) else _expression(expr, f"signal '{name}'")
        if isinstance(e, list):
            e = sp.Matrix(e)
        if isinstance(e, sp.MatrixBase) and e.shape != (1, 1):
            r, c = e.shape
            if c == 1:
                syms = sp.Matrix([sp.Symbol(f"{name}[{i}]", real=True) for i in range(r)])
            else:
                syms = sp.Matrix(r, c, [sp.Symbol(f"{name}[{i},{j}]", real=True)
                                         for i in range(r) for j in range(c)])
            self.definitions[name] = (syms, sp.Matrix(e), span)
            return syms
        if isinstance(e, sp.MatrixBase):
            e = e[0, 0]
        sym = sp.Symbol(name, real=True)
        self.definitions[name] = (sp.Matrix([sym]), sp.Matrix([e]), span)
        return sym

    def integrator(self, name: str, expr: Any, initial: Any = 0.0, unit: str | None = None,
                   span: SourceSpan | None = None) -> sp.Matrix | sp.Expr:
        """Signal integrator: returns the state symbol(s) with ``d/dt state = expr``."""
        if check_name(name, "integrator", span) in self.integrators or name in self.elements:
            raise ElaborationError(f"duplicate name '{name}'", span=span)
        e = expr if isinstance(expr, sp.MatrixBase) else _expression(expr, f"integrator '{name}'")
        if isinstance(e, list):
            e = sp.Matrix(e)
        if isinstance(e, sp.MatrixBase) and e.shape != (1, 1):
            syms = sp.Matrix([sp.Symbol(f"{name}[{k}]", real=True) for k in range(len(e))])
        else:
            if isinstance(e, sp.MatrixBase):
                e = e[0, 0]
            syms = sp.Symbol(name, real=True)
        self.integrators[name] = Integrator(name, syms, e, initial, unit, span)
        return syms

    def output(self, name: str, expr: Any, unit: str | None = None, doc: str | None = None,
               span: SourceSpan | None = None) -> None:
        """Declare a named output signal."""
        if check_name(name, "output", span) in self.outputs:
            raise ElaborationError(f"duplicate output '{name}'", span=span)
        self.outputs[name] = Output(name, _as_matrix(expr), unit, doc, span)

    # ------------------------------------------------------------------ helpers
    def element(self, name: str) -> Element:
        try:
            return self.elements[name]
        except KeyError:
            raise ElaborationError(f"no element named '{name}'") from None

    def chain(self, *items: Element) -> list[Bond]:
        """Bond ``a -> b -> c ...`` in order."""
        return [self.bond(a, b) for a, b in zip(items, items[1:])]

    def __repr__(self) -> str:
        return f"Model({self.name!r}, {len(self.elements)} elements, {len(self.bonds)} bonds)"


def _bond_name(a: Element, b: Element, idx: int) -> str:
    if a.kind in ONE_PORTS and not b.kind in ONE_PORTS:
        return a.name
    if b.kind in ONE_PORTS and not a.kind in ONE_PORTS:
        return b.name
    return f"b{idx}"


def _vec(value: Any, dim: int) -> sp.Matrix:
    m = _as_matrix(value)
    if m.shape == (1, 1):
        return sp.Matrix([m[0, 0]] * dim)
    if m.shape == (1, dim):
        return m.T
    return m


def _field(value: Any, dim: int) -> sp.Matrix | None:
    if value is None:
        return None
    m = _as_matrix(value)
    if m.shape == (1, 1) and dim > 1:
        return m[0, 0] * sp.eye(dim)
    if m.shape in ((dim, 1), (1, dim)) and dim > 1:
        return sp.diag(*list(m))
    return m


def _sensed_of(b: Bond, what: str) -> sp.Matrix | sp.Expr:
    syms = b.efforts if what == "effort" else b.flows
    return syms[0] if len(syms) == 1 else getattr(b, what)


