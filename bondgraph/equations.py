"""From a causal bond graph to a causally sorted equation program.

Stage: takes a :class:`~bondgraph.causality.CausalGraph` and returns an
:class:`EquationSystem`.

Every bond variable, state derivative and signal is computed by exactly one
equation, chosen by the causality: either an assignment ``v = expr`` or, where
an element cannot be written explicitly (a reversed matrix transformer, a
nonlinear resistor without an inverse law, a Karnopp generalised velocity), a
residual ``expr = 0`` matched to ``v``.

Derivative causality is exact.  A storage element in derivative causality gets
the time derivative of its input (``e = I * df/dt``), obtained by forward
differentiation of the equations it depends on.  The derivatives of the
states, ``der(x)``, then appear on both sides: they form an algebraic loop
that is *linear* in ``der(x)``.  The same machinery solves resistive algebraic
loops: the equation graph is split into strongly connected components; each
component is torn (its tear variables are guessed, the rest computed
explicitly) and its residuals are solved by Newton's method with a Jacobian
obtained by forward propagation.  For a loop that is affine in its tear
variables (every linear loop and every mass-matrix system ``M(x) der(x) = f``)
one Newton step from zero is the exact solution.

The program grows linearly with the model: equations are never expanded into
one expression, only small local derivatives are taken.  Before sorting,
numeric constants (``v = 0.0`` of a fixed source, a zero rotation entry) are
substituted into the expressions that use them (:func:`forward_constants`),
so that no step multiplies by or adds a variable that holds a number.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Iterable

import networkx as nx
import sympy as sp
from mpmath import libmp as mlib
from sympy.core.basic import _args_sortkey

from .causality import CausalGraph, assign_causality
from .errors import BondGraphError, EquationError
from .model import Bond, Element, Model, paused_gc, t as TIME

__all__ = [
    "Equation",
    "Assign",
    "Block",
    "State",
    "EquationSystem",
    "derive_equations",
    "compile_model",
    "der",
    "dot",
]


def _partial(expr: sp.Expr, a: sp.Symbol) -> sp.Expr:
    """``sp.diff(expr, a)`` for an ``expr`` that contains ``a``, without sympy's dispatch overhead.

    Most equations are sums of products with ``a`` in one factor; for those
    this builds exactly what sympy's ``Add``/``Mul`` derivative rules build
    (``Add(*d terms)``, ``Mul(*other factors, d factor)``), so the result is
    the same expression.  Anything else (powers, functions, several factors in
    ``a``) goes to ``sp.diff``.
    """
    if expr == a:
        return sp.S.One
    if expr.is_Add:
        return sp.Add(*[_partial(term, a) for term in expr.args if _contains(term, a)])
    if expr.is_Mul:
        args = expr.args
        hit = -1
        for i, f in enumerate(args):
            if _contains(f, a):
                if hit >= 0:
                    return sp.diff(expr, a)
                hit = i
        if hit < 0:
            return sp.S.Zero
        return sp.Mul(*args[:hit], _partial(args[hit], a), *args[hit + 1:])
    return sp.diff(expr, a)


# mpmath values of the Floats that Mul.flatten treats specially (0, +-inf, nan)
_SPECIAL_MPF = (mlib.fzero, mlib.finf, mlib.fninf, mlib.fnan)


def _monomial(e) -> tuple | None:
    """``(coefficient or None, symbols)`` of a number, a commutative Symbol, or a Mul of
    commutative Symbols with or without a leading number; None for anything else."""
    if e.is_Symbol:
        return (None, (e,)) if e.is_commutative else None
    if e.is_Mul:
        args = e.args
        if args[0].is_Number:
            c, syms = args[0], args[1:]
        else:
            c, syms = None, args
        for x in syms:
            if not (x.is_Symbol and x.is_commutative):
                return None
        return c, syms
    if e.is_Number:
        return e, ()
    return None


def _mul(a: sp.Expr, b: sp.Expr) -> sp.Expr:
    """``a * b``, built directly for a product of monomials with a Float coefficient.

    For ``a`` and ``b`` each a number, a Symbol or a product of Symbols with
    a leading number (``2.5*x``, ``-x*y``), at least one of them with a Float
    coefficient, in distinct symbols, sympy's ``a * b`` is the Mul of the
    product of the coefficients (computed with the same sympy arithmetic)
    and the symbols in canonical order.  ``Mul.flatten`` gets there through
    a fresh copy of the Float whose first assumption query (``is_zero``)
    costs a full fact deduction (about 0.2 ms, a quarter of the derivation
    time of a 64-link chain).  Every other case is ``a * b``.
    """
    ma = _monomial(a)
    if ma is None:
        return a * b
    mb = _monomial(b)
    if mb is None:
        return a * b
    (ca, sa), (cb, sb) = ma, mb
    if not (sa or sb) or not ((ca is not None and ca.is_Float) or (cb is not None and cb.is_Float)):
        return a * b  # numbers only, or no Float (sympy does not copy a Float then)
    c = cb if ca is None else ca if cb is None else ca * cb
    if not c.is_Float or c._mpf_ in _SPECIAL_MPF:
        return a * b
    if sa and sb:
        syms = sa + sb
        if len(set(syms)) != len(syms):
            return a * b
        syms = tuple(sorted(syms, key=_args_sortkey))
    else:
        syms = sa or sb
    return sp.Mul._from_args((c,) + syms, True)


def _plain_number(c) -> bool:
    """A finite non-zero sympy Float or Rational other than 1 (a term's explicit coefficient)."""
    if c.is_Float:
        return c._mpf_ not in _SPECIAL_MPF
    return c.is_Rational and c.p != 0 and c is not sp.S.One


def _add(terms: list) -> sp.Expr:
    """``sp.Add(*terms)``, built directly when the terms are monomials in distinct symbols.

    A term may be a commutative Symbol, or a Mul of commutative Symbols with
    or without a leading finite non-zero number (``2.5*x``, ``-x``, ``x*y``).
    When no two terms share their symbols, ``Add.flatten`` combines nothing
    and returns the terms sorted canonically; but on its way it rebuilds every
    ``c*x`` through ``Mul`` (a fresh Float and its costly assumption
    deduction, see :func:`_mul`).  Anything else goes to ``sp.Add``.
    """
    n = len(terms)
    if n < 2:
        return sp.Add(*terms)
    seen = set()
    for t in terms:
        if t.is_Symbol:
            if not t.is_commutative:
                return sp.Add(*terms)
            key = (t,)
        elif t.is_Mul:
            args = t.args
            key = args[1:] if args[0].is_Number else args
            if (args[0].is_Number and not _plain_number(args[0])) or not key or \
                    not all(a.is_Symbol and a.is_commutative for a in key):
                return sp.Add(*terms)
        else:
            return sp.Add(*terms)
        seen.add(key)
    if len(seen) != n:
        return sp.Add(*terms)
    return sp.Add._from_args(sorted(terms, key=_args_sortkey), True)


# Matrix helpers for the model builders (bondgraph.mechanics, the .bg front end): the
# same expressions as sympy's Matrix arithmetic, with _mul/_add for monomial entries.
def _neg(e):
    """``-e``: for a sum of monomials, sympy distributes the sign over the terms."""
    if e.is_Add:
        terms = e.args
        if all(_monomial(t) is not None for t in terms):
            return _add([_mul(sp.S.NegativeOne, t) for t in terms])
    elif e.is_Mul and _monomial(e) is not None:
        return _mul(sp.S.NegativeOne, e)
    return -e


_NOT_FINITE = (mlib.finf, mlib.fninf, mlib.fnan)


def _plain(e) -> bool:
    """A monomial (see bondgraph.equations._monomial) whose number, if any, is finite."""
    m = _monomial(e)
    if m is None:
        return False
    c = m[0]
    return c is None or c.is_Rational or (c.is_Float and c._mpf_ not in _NOT_FINITE)


def _scale(c, M: sp.Matrix) -> sp.Matrix:
    """``c * M`` for a number ``c`` and a matrix of monomials (else ``c * M``)."""
    c = sp.sympify(c)
    if type(M) is not sp.MutableDenseMatrix or not (c.is_Number and _plain(c)):
        return c * M
    rows = M.tolist()
    if not all(_plain(e) for row in rows for e in row):
        return c * M
    return sp.Matrix([[_nonzero(_mul(c, e)) if e != 0 else sp.S.Zero for e in row] for row in rows])


def _matmul(A: sp.Matrix, B: sp.Matrix) -> sp.Matrix:
    """``A * B``: each entry the sum of the non-zero products ``A_ik B_kj`` (k ascending),
    as sympy's sparse product builds it, for matrices of monomials (else ``A * B``)."""
    if type(A) is not sp.MutableDenseMatrix or type(B) is not sp.MutableDenseMatrix or A.cols != B.rows:
        return A * B
    a, b = A.tolist(), B.tolist()
    if not all(_plain(e) for row in a + b for e in row):
        return A * B
    n = A.cols
    return sp.Matrix([[_nonzero(_add([_mul(a[i][k], b[k][j]) for k in range(n) if a[i][k] != 0 and b[k][j] != 0]))
                       for j in range(B.cols)] for i in range(A.rows)])


def _product(a, b):
    """``a * b`` for numbers, expressions and matrices (the ``*`` of the .bg front end), through
    the fast paths above where they apply: the same value as ``a * b``."""
    ma, mb = isinstance(a, sp.MatrixBase), isinstance(b, sp.MatrixBase)
    if ma and mb:
        return _matmul(a, b)
    if ma or mb:
        M, c = (a, b) if ma else (b, a)
        if isinstance(c, sp.Basic) and c.is_Number:
            return _scale(c, M)
        return a * b
    if isinstance(a, sp.Expr) and isinstance(b, sp.Expr):
        return _mul(a, b)
    return a * b


def _negated(v):
    """``-v`` for an expression or a matrix, through the fast paths above (the same value)."""
    if isinstance(v, sp.MatrixBase):
        return _scale(sp.S.NegativeOne, v)
    if isinstance(v, sp.Expr):
        return _neg(v)
    return -v


def _xreplace(x, rule: dict):
    """``x.xreplace(rule)`` for an expression or a Matrix, rebuilding the changed products and
    sums of monomials through :func:`_mul` / :func:`_add` (the same result).

    The .bg front end replaces the placeholders of signals in every element
    value this way; sympy rebuilds each changed ``c*x`` through ``Mul.flatten``.
    A product is folded factor by factor only when every new factor is a
    monomial (for those the binary products give the n-ary product); any other
    node is rebuilt with ``node.func(*args)`` as sympy does.
    """
    if isinstance(x, sp.MatrixBase):
        if type(x) is not sp.MutableDenseMatrix:
            return x.xreplace(rule)
        return sp.Matrix(x.rows, x.cols, [_xrep(v, rule)[0] for v in x])
    return _xrep(x, rule)[0] if rule else x


def _xrep(e, rule: dict) -> tuple:
    if e in rule:
        return rule[e], True
    args = e.args
    if not args:
        return e, False
    new = []
    changed = False
    for a in args:
        if isinstance(a, sp.Basic):
            a, c = _xrep(a, rule)
            changed |= c
        new.append(a)
    if not changed:
        return e, False
    if e.is_Mul and all(isinstance(a, sp.Expr) and _monomial(a) is not None for a in new):
        r = new[0]
        for a in new[1:]:
            r = _mul(r, a)
        return r, True
    if e.is_Add:
        return _add(new), True
    return e.func(*new), True


def _nonzero(e):
    """A product's entry as sympy's sparse matrices store it: a zero (also 0.0) is ``S.Zero``."""
    return sp.S.Zero if e.is_Number and e == 0 else e


def _contains(expr: sp.Expr, a: sp.Symbol) -> bool:
    if expr.is_Symbol:
        return expr == a
    if expr.is_Number:
        return False
    return a in expr.free_symbols


def der(sym: sp.Symbol) -> sp.Symbol:
    """The symbol for the time derivative of the state ``sym``."""
    return sp.Symbol(f"der({sym.name})", real=True)


def dot(sym: sp.Symbol) -> sp.Symbol:
    """The symbol for the time derivative of a non-state variable."""
    return sp.Symbol(f"dot({sym.name})", real=True)


@dataclass(eq=False)
class Equation:
    """``owner = expr`` (kind 'assign') or ``expr = 0`` matched to ``owner`` ('residual')."""

    owner: sp.Symbol
    expr: sp.Expr
    kind: str = "assign"
    origin: str = ""  # element path that produced it
    span: Any = None  # source location of that element, when known


@dataclass(eq=False)
class Assign:
    """One step of the program: ``symbol = expr``."""

    symbol: sp.Symbol
    expr: sp.Expr
    origin: str = ""


@dataclass(eq=False)
class Block:
    """A strongly connected set of equations solved together.

    ``tears`` are guessed; ``inner`` computes the other block variables from
    them; ``residuals`` must vanish.  ``partials[i]`` lists ``(a, d inner[i] /
    d a)`` for the block variables ``a`` that inner assignment ``i`` uses, and
    ``res_partials[j]`` the same for residual ``j``: generated code propagates
    tangents with them (forward mode) to get the Newton matrix, so no large
    symbolic Jacobian is ever built.  ``masks`` give the structural sparsity of
    each variable's tangent (bit k = depends on tear k).  ``linear`` means the
    residuals are affine in the tears (one Newton step from zero is exact).
    """

    tears: list
    inner: list  # list[Assign]
    residuals: list  # list[sp.Expr]
    partials: list  # list[list[(Symbol, Expr)]], aligned with inner
    res_partials: list  # list[list[(Symbol, Expr)]], aligned with residuals
    masks: dict  # Symbol -> int bitmask over tears
    res_masks: list  # int bitmask per residual
    linear: bool
    origins: list = field(default_factory=list)
    _symbolic: tuple | None = None
    #: owner -> Equation of every block variable (for the local re-tearing of bondgraph.codegen.blocksolve)
    members: dict | None = None

    @property
    def size(self) -> int:
        return len(self.tears)

    def _symbolic_jacobian(self) -> tuple:
        """Symbolic d(var)/d(tear) assignments and d(residual_i)/d(tear_k) entries (built on demand)."""
        if self._symbolic is None:
            index = {tv: k for k, tv in enumerate(self.tears)}
            coef: dict = {tv: {k: sp.Integer(1)} for tv, k in index.items()}
            jac: list = []

            def combine(parts):
                out: dict = {}
                for a, d in parts:
                    for k, c in coef.get(a, {}).items():
                        out[k] = out.get(k, 0) + d * c
                return out

            for a, parts in zip(self.inner, self.partials):
                dd = {}
                for k, c in combine(parts).items():
                    c = sp.sympify(c)
                    if c == 0:
                        continue
                    if c.is_Symbol or c.is_Number:
                        dd[k] = c
                    else:
                        sym = sp.Symbol(f"d({a.symbol.name})/d({self.tears[k].name})", real=True)
                        jac.append(Assign(sym, c, a.origin))
                        dd[k] = sym
                coef[a.symbol] = dd
            entries = []
            for parts in self.res_partials:
                row = {k: sp.sympify(c) for k, c in combine(parts).items()}
                entries.append({k: c for k, c in row.items() if c != 0})
            self._symbolic = (jac, entries)
        return self._symbolic

    @property
    def jacobian(self) -> list:
        return self._symbolic_jacobian()[0]

    @property
    def jac_entries(self) -> list:
        return self._symbolic_jacobian()[1]


@dataclass(eq=False)
class State:
    name: str
    symbol: sp.Symbol
    derivative: sp.Symbol
    initial: float | sp.Expr = 0.0
    kind: str = ""  # 'C.q', 'I.p', 'integrator', 'velocity', 'effort'
    element: str = ""
    unit: str | None = None


@dataclass(eq=False)
class EquationSystem:
    """The equations of a model, causally sorted.

    Attributes
    ----------
    name : str
    states : list[State]
    inputs : list[(name, symbol, default, unit)]
        The model's inputs, then the derived inputs ``der(u)`` (see
        ``derived_inputs``) that derivative causality needs.
    parameters : list[(name, symbol, value, unit)]
    outputs : list[(name, sp.Expr, unit)]   (scalarised: vector outputs get name[k])
    program : list[Assign | Block]
        Sorted steps computing every variable (bond efforts and flows,
        ``der(x)`` for every state, and the outputs ``out:NAME``).
    equations : list[Equation]
        The unsorted equations, one per variable.
    causal_graph : CausalGraph
    """

    name: str
    states: list
    inputs: list
    parameters: list
    outputs: list
    program: list
    equations: list
    causal_graph: CausalGraph
    model: Model
    notes: list = field(default_factory=list)
    #: derived inputs: name ``der(u)`` -> name of the input ``u`` it is the time derivative of.
    #: They are listed in ``inputs`` too (after the model's own); the simulator fills them.
    derived_inputs: dict = field(default_factory=dict)
    #: derived input name -> the derivative-causal element that needs it
    derived_input_origins: dict = field(default_factory=dict)

    # -------------------------------------------------------------- queries
    @property
    def state_names(self) -> list[str]:
        return [s.name for s in self.states]

    @property
    def output_names(self) -> list[str]:
        return [o[0] for o in self.outputs]

    @property
    def input_names(self) -> list[str]:
        return [i[0] for i in self.inputs]

    @property
    def parameter_names(self) -> list[str]:
        return [p[0] for p in self.parameters]

    @property
    def blocks(self) -> list[Block]:
        return [s for s in self.program if isinstance(s, Block)]

    @property
    def is_explicit(self) -> bool:
        """True when no algebraic loop involves a state derivative."""
        ders = {s.derivative for s in self.states}
        return not any(set(b.tears) & ders or any(a.symbol in ders for a in b.inner) for b in self.blocks)

    @property
    def has_mass_matrix(self) -> bool:
        return not self.is_explicit

    def variables(self) -> list[sp.Symbol]:
        out = []
        for st in self.program:
            if isinstance(st, Assign):
                out.append(st.symbol)
            else:
                out.extend(st.tears)
                out.extend(a.symbol for a in st.inner)
        return out

    def pruned(self, targets: Iterable[sp.Symbol]) -> list:
        """The steps of the program needed to compute ``targets``."""
        need = set(targets)
        keep = []
        for st in reversed(self.program):
            if isinstance(st, Assign):
                if st.symbol in need:
                    keep.append(st)
                    need |= st.expr.free_symbols
            else:
                defined = set(st.tears) | {a.symbol for a in st.inner}
                if defined & need:
                    keep.append(st)
                    for a in st.inner:
                        need |= a.expr.free_symbols
                    for r in st.residuals:
                        need |= r.free_symbols
        keep.reverse()
        return keep

    def dependencies(self) -> tuple[list[int], list[int]]:
        """Structural dependencies as bitmasks over ``states + inputs``.

        Returns ``(per_state, per_output)``: bit ``j < nx`` means the
        derivative (or output) depends on state ``j``; bit ``nx + k`` on input
        ``k``.  Every variable of an algebraic loop depends on everything the
        loop reads.
        """
        nx = len(self.states)
        mask: dict = {s.symbol: 1 << j for j, s in enumerate(self.states)}
        for k, (_n, sym, _d, _u) in enumerate(self.inputs):
            mask[sym] = 1 << (nx + k)

        def of(expr) -> int:
            m = 0
            for a in expr.free_symbols:
                m |= mask.get(a, 0)
            return m

        for st in self.program:
            if isinstance(st, Assign):
                mask[st.symbol] = of(st.expr)
            else:
                defined = list(st.tears) + [a.symbol for a in st.inner]
                for v in defined:
                    mask[v] = 0
                m = 0
                for a in st.inner:
                    m |= of(a.expr)
                for r in st.residuals:
                    m |= of(r)
                for v in defined:
                    mask[v] = m
        per_state = [mask.get(s.derivative, 0) for s in self.states]
        per_out = [mask.get(sp.Symbol(f"out:{n}", real=True), 0) for n in self.output_names]
        return per_state, per_out

    def jacobian_sparsity(self):
        """Boolean (nx, nx) structure of d der(x) / dx, for sparse stiff solvers."""
        import numpy as np

        nx = len(self.states)
        per_state, _ = self.dependencies()
        S = np.zeros((nx, nx), dtype=bool)
        for i, m in enumerate(per_state):
            for j in range(nx):
                if (m >> j) & 1:
                    S[i, j] = True
        return S

    def derivative_program(self) -> list:
        return self.pruned([s.derivative for s in self.states])

    def output_program(self) -> list:
        return self.pruned([sp.Symbol(f"out:{n}", real=True) for n in self.output_names])

    def parameter_values(self, overrides: dict | None = None) -> dict[str, float]:
        vals = {n: float(v) for n, _, v, _ in self.parameters}
        for k, v in (overrides or {}).items():
            if k not in vals:
                raise EquationError(f"unknown parameter '{k}' (known: {', '.join(sorted(vals)) or 'none'})")
            vals[k] = float(v)
        return vals

    def initial_state(self, params: dict | None = None, overrides: dict | None = None):
        """Initial state vector (numpy) at the given parameter values.

        ``overrides`` may also name the state a storage element in derivative
        causality would have (``fly2.p``, see :attr:`initial_names`).  Such a
        value, like an ``init`` on that element, is carried over to the
        independent states: those without an initial value of their own are
        solved so that the element's momentum (``p = I f``) or charge
        (``q = C e``) has the value given, at t = 0 with the inputs at their
        defaults.  For two inertias on one shaft this gives the shaft the
        speed the derivative-causal one was given.  It is an error if the
        value is not determined uniquely (no free state, or several, sets it)
        or contradicts the other initial values.
        """
        import numpy as np

        pv = self.parameter_values(params)
        subs = {sym: pv[n] for n, sym, _, _ in self.parameters}
        x0 = []
        for s in self.states:
            v = s.initial
            if isinstance(v, sp.Basic):
                v = float(_at(v, subs))
            x0.append(float(v))
        x0 = np.array(x0, dtype=float)
        carried = {}
        dependent = self._dependent_storage()
        for k, v in (overrides or {}).items():
            if k in dependent:
                carried[k] = float(v)
                continue
            if k not in self.state_names:
                raise EquationError(f"unknown state '{k}' (states: {', '.join(self.initial_names)})")
            x0[self.state_names.index(k)] = float(v)
        return self._carry_initial(x0, pv, subs, dict(overrides or {}), carried, dependent)

    @property
    def initial_names(self) -> list[str]:
        """Names ``initial_state`` accepts: the states, and the would-be states
        (``fly2.p``, ``C2.q``) of storage elements in derivative causality."""
        return list(self.state_names) + list(self._dependent_storage())

    def states_of(self, element: str) -> list[str]:
        """Names in :attr:`initial_names` that belong to the element ``element``."""
        out = [s.name for s in self.states if s.element == element]
        out += [n for n, (el, _k) in self._dependent_storage().items() if el.name == element]
        return out

    def _dependent_storage(self) -> dict:
        """name -> (element, component) for the storage elements in derivative causality."""
        out = {}
        for el in self.causal_graph.derivative:
            var = "q" if el.kind == "C" else "p"
            for k in range(el.dim):
                out[f"{el.name}.{var}" if el.dim == 1 else f"{el.name}.{var}[{k}]"] = (el, k)
        return out

    def _carry_initial(self, x0, pv: dict, subs: dict, overrides: dict, carried: dict, dependent: dict):
        """Solve the free states so that derivative-causal storage has its given initial value."""
        import numpy as np

        targets = []  # (name, element, component, value)
        for name, (el, k) in dependent.items():
            if name in carried:
                targets.append((name, el, k, carried[name]))
            elif el.initial is not None:
                init = el.initial
                m = sp.Matrix(init) if isinstance(init, (list, tuple, sp.MatrixBase)) else sp.Matrix([init] * el.dim)
                targets.append((name, el, k, float(_at(sp.sympify(m[k]), subs))))
        if not targets:
            return x0
        free = []
        for i, s in enumerate(self.states):
            if s.name in overrides or s.kind == "integrator":
                continue
            el = self.model.elements.get(s.element)
            if el is not None and el.initial is not None:
                continue
            free.append(i)
        from .codegen.python import generate_python

        if getattr(self, "_carry_model", None) is None:
            self._carry_model = generate_python(self)
        model = self._carry_model
        p = np.array([pv[n] for n in self.parameter_names], dtype=float)
        u = np.array([d for _n, _s, d, _u in self.inputs], dtype=float)

        def stored(x):
            vals = model.variables(0.0, x, u, p)
            out = []
            for _name, el, k, _v in targets:
                b = el.bonds[0]
                M = _at(sp.Matrix(el.value), subs)
                if el.kind == "I":
                    sig = 1 if b.points_into(el) else -1
                    f = np.array([vals[str(s)] for s in b.flow], dtype=float)
                    out.append(sig * float((np.array(M, dtype=float) @ f)[k]))
                else:
                    e = np.array([vals[str(s)] for s in b.effort], dtype=float)
                    out.append(float((np.array(M, dtype=float) @ e)[k]))
            return np.array(out)

        want = np.array([t[3] for t in targets])
        first = targets[0][1]
        x = x0.copy()
        scale = 1.0 + float(np.max(np.abs(want)))
        for _it in range(30):
            r = stored(x) - want
            if float(np.max(np.abs(r))) <= 1e-12 * scale:
                return x
            J = np.zeros((len(targets), len(free)))
            for c, i in enumerate(free):
                h = 1e-6 * max(1.0, abs(x[i]))
                xp, xm = x.copy(), x.copy()
                xp[i] += h
                xm[i] -= h
                J[:, c] = (stored(xp) - stored(xm)) / (2 * h)
            used = [c for c in range(len(free)) if np.any(J[:, c] != 0.0)]
            names = ", ".join(t[0] for t in targets)
            if not used:
                why = ("no state without an initial value of its own sets it"
                       + (" (the others have one)" if len(free) < len(self.states) else ""))
                raise EquationError(
                    f"{first.kind} '{first.name}' is in derivative causality, so its initial value ({names}) "
                    f"follows from the other states, and it is not met: {why}; remove one of the initial "
                    "values or put it on an element in integral causality", span=first.span, path=first.name)
            if len(used) != len(targets) or np.linalg.matrix_rank(J[:, used]) < len(targets):
                which = ", ".join(self.states[free[c]].name for c in used)
                raise EquationError(
                    f"{first.kind} '{first.name}' is in derivative causality: its initial value ({names}) does "
                    f"not determine the independent states ({which}) uniquely; give their initial values "
                    "instead", span=first.span, path=first.name)
            dx = np.linalg.solve(J[:, used], r)
            for c, d in zip(used, dx):
                x[free[c]] -= d
        raise EquationError(f"cannot carry the initial value of {first.kind} '{first.name}' over to the "
                            "independent states (no convergence)", span=first.span, path=first.name)

    # ------------------------------------------------------------ locations
    def element_of(self, origin: str) -> Element | None:
        """The model element (or Karnopp virtual source) an equation origin names, if any."""
        el = self.model.elements.get(origin)
        if el is not None:
            return el
        for v in self.causal_graph.virtual:
            if v.element.name == origin:
                return v.element
        return None

    def span_of(self, origin: str):
        """The source span of whatever an equation origin names (element, integrator, signal, output)."""
        return _span_of(self.model, self.causal_graph, origin)

    def require_known_inputs(self, context: str = "an FMU", error: type = EquationError) -> None:
        """Refuse a system with derived inputs where nobody can supply them.

        An FMU importer (or a controller closing a loop) gives an input's
        value, not its time derivative, so a derivative-causal element driven
        by that input cannot be exported (or driven so).

        Raises
        ------
        EquationError (or ``error``)
            One diagnostic per derived input, at the element that needs it.
        """
        if not self.derived_inputs:
            return
        from .errors import Diagnostic

        diags = []
        for dname, base in self.derived_inputs.items():
            where = self.derived_input_origins.get(dname, "")
            el = self.element_of(where)
            what = f"{el.kind} '{el.name}'" if el is not None else f"'{where}'"
            diags.append(Diagnostic(
                f"{what} is in derivative causality and needs the time derivative of input '{base}', "
                f"which {context} cannot supply (it gives only the value of '{base}'); drive the source with an "
                "expression of t inside the model, or add a resistance that gives the element integral "
                "causality", self.span_of(where), "error", where or None))
        raise error(diagnostics=diags)

    # ------------------------------------------------------------ reporting
    def to_text(self) -> str:
        from .report import equations_text

        return equations_text(self)

    def linearize(self, x0=None, u0=None, t0: float = 0.0, params: dict | None = None, backend: str = "numpy"):
        """A, B, C, D at an operating point (central differences on the compiled model)."""
        from .simulate import linearize

        return linearize(self, x0=x0, u0=u0, t0=t0, params=params, backend=backend)

    def mass_matrix(self, x, u=None, t: float = 0.0, params: dict | None = None):
        """(M, f) of the implicit form ``M(x) der(x) = f(x, u, t)`` at a point.

        For an explicit model M is the identity.  Rows and columns follow
        ``states``.
        """
        from .simulate import mass_matrix

        return mass_matrix(self, x, u, t, params)


# ====================================================================== build
#: units of the states of storage elements and generalised velocities, by domain
STATE_UNITS = {
    # (kind, domain): C.q is flow integrated over time, I.p effort integrated over time
    ("C", "electrical"): "C", ("I", "electrical"): "Wb",
    ("C", "rotational"): "rad", ("I", "rotational"): "N*m*s",
    ("C", "rot3"): "rad", ("I", "rot3"): "N*m*s",
    ("C", "translational"): "m", ("I", "translational"): "N*s",
    ("C", "trans3"): "m", ("I", "trans3"): "N*s",
    ("C", "hydraulic"): "m^3", ("I", "hydraulic"): "Pa*s",
    ("C", "magnetic"): "Wb", ("I", "magnetic"): "A*s",
    # generalised velocities (flows) and efforts
    ("velocity", "electrical"): "A", ("effort", "electrical"): "V",
    ("velocity", "rotational"): "rad/s", ("effort", "rotational"): "N*m",
    ("velocity", "rot3"): "rad/s", ("effort", "rot3"): "N*m",
    ("velocity", "translational"): "m/s", ("effort", "translational"): "N",
    ("velocity", "trans3"): "m/s", ("effort", "trans3"): "N",
    ("velocity", "hydraulic"): "m^3/s", ("effort", "hydraulic"): "Pa",
    ("velocity", "magnetic"): "V", ("effort", "magnetic"): "A",
}


def infer_domains(model: Model) -> dict:
    """Domain of every element that has one, declared or spread along bonds.

    A domain spreads across a bond between junctions and one-ports; it does
    not cross a transformer or gyrator (whose ports may be in different
    domains) unless a port of the two-port declares it.
    """
    dom: dict = {}
    stack = []
    for el in model.elements.values():
        d = el.domain or next((p.domain for p in el.ports if p.domain), None)
        if d is not None and el.kind not in ("TF", "GY"):
            dom[el] = d
            stack.append(el)
    while stack:
        el = stack.pop()
        for b in el.bonds:
            other = b.other(el)
            if other in dom:
                continue
            if other.kind in ("TF", "GY"):
                continue
            dom[other] = dom[el]
            stack.append(other)
    return dom


class _Builder:
    def __init__(self, cg: CausalGraph):
        self.cg = cg
        self.model = cg.model
        self.eqs: list[Equation] = []
        self.states: list[State] = []
        self.owner: dict[sp.Symbol, Equation] = {}
        self.need_dot: list[tuple[sp.Symbol, str]] = []
        self.domains = infer_domains(self.model)
        #: input symbol -> symbol of its time derivative, a derived input 'der(NAME)'
        self.derived: dict[sp.Symbol, sp.Symbol] = {}
        self.derived_origin: dict[sp.Symbol, str] = {}  # derived input -> element that needs it
        self.spans: dict = {}  # origin -> source span (memo)

    def add(self, owner: sp.Symbol, expr: Any, kind: str = "assign", origin: str = "") -> None:
        expr = sp.sympify(expr)
        if owner in self.owner:
            raise EquationError(f"internal error: '{owner}' is computed twice "
                                f"({self.owner[owner].origin} and {origin})")
        span = self.spans.get(origin, False)
        if span is False:
            span = self.spans[origin] = _span_of(self.model, self.cg, origin)
        eq = Equation(owner, expr, kind, origin, span)
        self.owner[owner] = eq
        self.eqs.append(eq)

    def add_vec(self, owners: list, exprs: Any, origin: str) -> None:
        """``owners[k] = exprs[k]``; a single expression (or a 1x1 value) serves every component."""
        for o, e in zip(owners, self.column(exprs, len(owners), origin)):
            self.add(o, e, "assign", origin)

    def add_res(self, owners: list, residuals: list, origin: str) -> None:
        for o, r in zip(owners, residuals):
            self.add(o, r, "residual", origin)

    def column(self, v: Any, n: int, origin: str) -> list:
        """``v`` (an expression, a list, or a Matrix value) as a list of ``n`` expressions.

        A scalar or 1x1 value is repeated for every component; any other shape
        than ``(n, 1)`` is an error at ``origin``.
        """
        if isinstance(v, list):
            if len(v) == n:
                return v
            v = sp.Matrix(v)
        elif isinstance(v, tuple):
            v = sp.Matrix(v)
        elif not isinstance(v, sp.MatrixBase):
            return [sp.sympify(v)] * n
        shape = v.shape
        if shape == (1, 1):
            return [v[0, 0]] * n
        if shape == (n, 1):
            return list(v)
        raise EquationError(f"{origin}: value has shape {shape}, expected {(n, 1)}",
                            span=_span_of(self.model, self.cg, origin), path=origin)

    def state_vec(self, el: Element, var: str | None) -> list:
        base = el.name if var is None else f"{el.name}.{var}"
        if el.dim == 1:
            syms = [sp.Symbol(base, real=True)]
        else:
            syms = [sp.Symbol(f"{base}[{k}]", real=True) for k in range(el.dim)]
        init = el.initial
        if init is None:
            inits = [0.0] * el.dim
        elif isinstance(init, (list, tuple, sp.MatrixBase)):
            inits = list(sp.Matrix(init))
        else:
            inits = [sp.sympify(init)] * el.dim
        domain = self.domains.get(el)
        if domain is None and el.bonds:
            domain = self.domains.get(el.bonds[0].other(el))
        kind = ({"Sf": "velocity", "Se": "effort"}[el.kind] if el.options.get("virtual") else el.kind)
        unit = STATE_UNITS.get((kind, domain))
        for s, i in zip(syms, inits):
            self.states.append(State(s.name, s, der(s), i, f"{el.kind}.{var}", el.name, unit))
        return syms

    def dots(self, v: list, origin: str) -> list:
        out = []
        for s in v:
            self.need_dot.append((s, origin))
            out.append(dot(s))
        return out

    # ----------------------------------------------------------- elements
    # Bond variables are lists of symbols (one per component) and the element
    # laws are written with plain sympy arithmetic on their entries: a scalar
    # bond never builds a Matrix.  Each expression is built in the order the
    # Matrix arithmetic it replaces used (``(sig*M) * v`` entry by entry,
    # ``x * (1/a)`` for a division by a scalar, ``Add`` of the non-zero
    # products for ``M v``), so the equations are the same expressions.
    def element(self, el: Element) -> None:
        cg = self.cg
        k = el.kind
        if k in ("0", "1"):
            return self.junction(el)
        if k in ("TF", "GY"):
            return self.two_port(el)
        b = el.bonds[0]
        e, f = list(b.efforts), list(b.flows)
        n = len(e)
        sig = 1 if b.points_into(el) else -1
        sets_e = cg.sets_effort(b, el)
        name = el.name
        if k == "Se":
            self.add_vec(e, el.value, name)
        elif k == "Sf":
            self.add_vec(f, el.value, name)
        elif k == "C":
            if sets_e:  # integral
                q = self.state_vec(el, "q")
                self.add_vec([der(s) for s in q], _times(sig, f), name)
                if el.law is not None and el.value is None:
                    self.add_vec(e, self.column(el.law(_unvec(q)), n, name), name)
                else:
                    self.add_linear_solve(e, el.value, q, name)
            else:  # derivative: f = sig * C de/dt
                self.add_vec(f, _matvec(_scaled(sig, el.value), self.dots(e, name)), name)
        elif k == "I":
            if not sets_e:  # integral
                p = self.state_vec(el, "p")
                self.add_vec([der(s) for s in p], _times(sig, e), name)
                if el.law is not None and el.value is None:
                    self.add_vec(f, _times(sig, self.column(el.law(_unvec(p)), n, name)), name)
                else:
                    self.add_linear_solve(f, el.value, _times(sig, p), name)
            else:  # derivative: e = I df/dt
                self.add_vec(e, _matvec(el.value, self.dots(f, name)), name)
        elif k == "R":
            if sets_e:  # resistance causality: e = R (sig f)
                if el.law is not None:
                    self.add_vec(e, self.column(el.law(_unvec(_times(sig, f))), n, name), name)
                else:
                    self.add_vec(e, _matvec(el.value, _times(sig, f)), name)
            else:  # conductance: f = sig R^-1 e
                if el.inverse_law is not None:
                    self.add_vec(f, _times(sig, self.column(el.inverse_law(_unvec(e)), n, name)), name)
                elif el.value is not None:
                    self.add_linear_solve(f, el.value, _times(sig, e), name, scale=sig)
                else:
                    law = self.column(el.law(_unvec(_times(sig, f))), n, name)
                    self.add_res(f, [a - x for a, x in zip(law, e)], name)

    def add_linear_solve(self, out: list, A: sp.Matrix, rhs: list, origin: str, scale: int = 1) -> None:
        """out = A^-1 rhs (times scale)."""
        if A.shape == (1, 1):
            inv = sp.S.One / A[0, 0]
            self.add_vec(out, [r * inv for r in _times(scale, rhs)], origin)
        elif A.is_diagonal():
            self.add_vec(out, [scale * r / A[i, i] for i, r in enumerate(rhs)], origin)
        else:
            # A (scale*out) - rhs = 0, solved as a small linear block at run time
            self.add_res(out, _minus(_matvec(A, _times(scale, out)), rhs), origin)

    def two_port(self, el: Element) -> None:
        cg = self.cg
        b1, b2 = el.ports[0].bond, el.ports[1].bond
        s1 = 1 if b1.points_into(el) else -1
        s2 = 1 if not b2.points_into(el) else -1
        M = el.value
        e1, f1, e2, f2 = list(b1.efforts), list(b1.flows), list(b2.efforts), list(b2.flows)
        name = el.name
        at1 = cg.sets_effort(b1, el)
        at2 = cg.sets_effort(b2, el)
        orth = el.options.get("orthogonal", False)
        scalar = M.shape == (1, 1)
        if el.kind == "TF":
            if at1:  # flow in at port 1, effort in at port 2
                self.add_vec(f2, _times(s2, _matvec(M, _times(s1, f1))), name)
                self.add_vec(e1, _matvec(M, e2, transpose=True), name)
            else:  # e2 = M^-T e1 ; f1 = s1 M^-1 (s2 f2)
                if scalar:
                    inv = sp.S.One / M[0, 0]
                    self.add_vec(e2, [x * inv for x in e1], name)
                    self.add_vec(f1, [x * inv for x in _times(s1, _times(s2, f2))], name)
                elif orth:
                    self.add_vec(e2, _matvec(M, e1), name)
                    self.add_vec(f1, _times(s1, _matvec(M, _times(s2, f2), transpose=True)), name)
                else:
                    self.add_res(e2, _minus(_matvec(M, e2, transpose=True), e1), name)
                    self.add_res(f1, _minus(_matvec(M, _times(s1, f1)), _times(s2, f2)), name)
        else:
            if at1 and at2:  # flow causality
                self.add_vec(e2, _matvec(M, _times(s1, f1)), name)
                self.add_vec(e1, _matvec(M, _times(s2, f2), transpose=True), name)
            else:  # effort causality: f1 = s1 G^-1 e2 ; f2 = s2 G^-T e1
                if scalar:
                    inv = sp.S.One / M[0, 0]
                    self.add_vec(f1, [x * inv for x in _times(s1, e2)], name)
                    self.add_vec(f2, [x * inv for x in _times(s2, e1)], name)
                else:
                    self.add_res(f1, _minus(_matvec(M, _times(s1, f1)), e2), name)
                    self.add_res(f2, _minus(_matvec(M, _times(s2, f2), transpose=True), e1), name)

    def junction(self, el: Element) -> None:
        cg = self.cg
        bonds = el.bonds
        zero = el.kind == "0"
        strong = None
        for b in bonds:
            s = cg.effort_setter[b]
            if zero and s is not el or (not zero and s is el):
                strong = b
                break
        if strong is None:
            raise EquationError(f"internal error: junction '{el.name}' has no strong bond")
        common = "efforts" if zero else "flows"
        summed = "flows" if zero else "efforts"
        shared = list(getattr(strong, common))
        # the strong bond's variable is -sign(strong) * sum_k sign_k x_k; the sign is taken into
        # each term, which gives the same Add as multiplying the sum (sympy distributes -1 over it)
        neg = -1 if strong.points_into(el) else 1
        terms: list = [[] for _ in range(el.dim)]
        for b in bonds:
            if b is not strong:
                self.add_vec(list(getattr(b, common)), shared, el.name)
                sign = neg if b.points_into(el) else -neg
                for acc, x in zip(terms, getattr(b, summed)):
                    acc.append(sign * x)
        self.add_vec(list(getattr(strong, summed)), [_add(acc) for acc in terms], el.name)

    def virtual(self) -> None:
        order = {el: k for k, el in enumerate(self.model.elements.values())}
        for v in sorted(self.cg.virtual, key=lambda v: order.get(v.junction, 0)):
            b = v.bond
            el = v.element
            x = self.state_vec(el, None)
            if v.kind == "Sf":
                self.add_vec(list(b.flows), x, el.name)
                self.add_res([der(s) for s in x], list(b.efforts), el.name)
            else:
                self.add_vec(list(b.efforts), x, el.name)
                self.add_res([der(s) for s in x], list(b.flows), el.name)
            for s in self.states[-el.dim:]:
                s.kind = "velocity" if v.kind == "Sf" else "effort"

    # ------------------------------------------------------- time derivative
    def time_derivatives(self) -> None:
        """Add dot(v) equations for every v whose derivative was requested."""
        if not self.need_dot:
            return
        state_der = {s.symbol: s.derivative for s in self.states}
        params = {p.symbol for p in self.model.parameters.values()}
        inputs = {i.symbol: i.name for i in self.model.inputs.values()}
        ders = set(state_der.values())
        done: set = set()
        stack = [s for s, _ in self.need_dot]
        origin_of = {s: o for s, o in self.need_dot}
        derived: dict = {}  # derived input -> the input it is the derivative of
        while stack:
            v = stack.pop()
            if v in done:
                continue
            done.add(v)
            eq = self.owner.get(v)
            if eq is None:
                raise EquationError(f"internal error: no equation for '{v}'")
            where = origin_of.get(v, eq.origin)
            expr = eq.expr
            # a full traversal of expr, computed once per equation; sorted, as a set's order
            # follows PYTHONHASHSEED and the stack order below fixes the order of the equations
            free = _by_name(expr.free_symbols)
            twice = [derived[a] for a in free if a in derived]
            if twice:
                raise EquationError(
                    f"derivative causality at '{where}' needs the second time derivative of input "
                    f"'{inputs[twice[0]]}'; give that source as an expression of t inside the model, or "
                    "add compliance or damping to decouple it", span=_span_of(self.model, self.cg, where),
                    path=where)
            if v in ders or v.name.startswith(("der(", "dot(")) or any(
                    a.name.startswith(("der(", "dot(")) for a in free):
                err = EquationError(
                    f"derivative causality at '{where}' needs a second derivative "
                    f"of a state (higher-index model); add compliance or damping to decouple it",
                    span=_span_of(self.model, self.cg, where), path=where)
                err.higher_index = True
                raise err
            # d/dt expr = the explicit time derivative + sum over symbols a of (d expr/d a) * da/dt,
            # added with one Add (the same expression as adding the terms one by one)
            terms = [sp.diff(expr, TIME)] if TIME in free else []
            for a in free:
                if a is TIME or a in params:
                    continue
                d = _partial(expr, a)
                if d == 0:
                    continue
                if a in state_der:
                    da = state_der[a]
                elif a in inputs:
                    # the input's time derivative becomes a derived input, filled by the simulator
                    da = self.derived.get(a)
                    if da is None:
                        da = self.derived[a] = sp.Symbol(f"der({inputs[a]})", real=True)
                        self.derived_origin[da] = where
                        derived[da] = a
                elif a in self.owner:
                    da = dot(a)
                    if a not in done:
                        origin_of.setdefault(a, origin_of.get(v, eq.origin))
                        stack.append(a)
                else:
                    raise EquationError(f"'{a}' in the equation of '{v}' is not defined", span=eq.span,
                                        path=eq.origin)
                terms.append(_mul(d, da))
            total = _add(terms) if terms else sp.Integer(0)
            if eq.kind == "assign":
                self.add(dot(v), total, "assign", eq.origin)
            else:
                # d/dt(residual) = 0, matched to dot(owner)
                self.add(dot(v), total, "residual", eq.origin)

    # -------------------------------------------------------------- build
    def build(self) -> EquationSystem:
        m = self.model
        for el in m.elements.values():
            self.element(el)
        self.virtual()
        for name, (syms, exprs, _span) in m.definitions.items():
            for sym, ex in zip(syms, exprs):
                self.add(sym, ex, "assign", name)
        for it in m.integrators.values():
            syms = sp.Matrix([it.symbol]) if not isinstance(it.symbol, sp.MatrixBase) else it.symbol
            exprs = it.expr if isinstance(it.expr, sp.MatrixBase) else sp.Matrix([it.expr])
            inits = it.initial if isinstance(it.initial, (list, tuple, sp.MatrixBase)) else [it.initial] * len(syms)
            for s, ex, i0 in zip(syms, exprs, inits):
                self.states.append(State(s.name, s, der(s), i0, "integrator", it.name, it.unit))
                self.add(der(s), ex, "assign", it.name)
        self.time_derivatives()
        outputs = []
        for o in m.outputs.values():
            if o.expr.shape == (1, 1):
                items = [(o.name, o.expr[0, 0])]
            else:
                items = [(f"{o.name}[{k}]", v) for k, v in enumerate(o.expr)]
            for n, ex in items:
                self.add(sp.Symbol(f"out:{n}", real=True), ex, "assign", f"output {o.name}")
                outputs.append((n, ex, o.unit))
        inputs_by_sym = {i.symbol: i.name for i in m.inputs.values()}
        forward_constants(self.eqs)
        try:
            program = sort_equations(self.eqs, self.known_symbols())
        except EquationError as err:
            if getattr(err, "origin", None) is None:
                raise
            raise self.singular_error(err.origin, err.variable) from None
        sysm = EquationSystem(
            name=m.name,
            states=self.states,
            inputs=[(i.name, i.symbol, i.default, i.unit) for i in m.inputs.values()] + self.derived_inputs(),
            parameters=[(p.name, p.symbol, p.value, p.unit) for p in m.parameters.values()],
            outputs=outputs,
            program=program,
            equations=self.eqs,
            causal_graph=self.cg,
            model=m,
            derived_inputs={d.name: inputs_by_sym[b] for b, d in self.derived.items()},
            derived_input_origins={d.name: self.derived_origin[d] for d in self.derived.values()},
        )
        check_structure(sysm)
        return sysm

    def singular_error(self, origin: str, variable) -> EquationError:
        """A located 'structurally singular' error for the equation of ``variable`` (from ``origin``)."""
        span = _span_of(self.model, self.cg, origin)
        virtual = next((v for v in self.cg.virtual if v.element.name == origin), None)
        if virtual is None:
            return EquationError(
                f"structurally singular equations at '{origin}': '{variable}' cannot be determined "
                "(e.g. a junction with no inertia or compliance to fix its flow or effort)", span=span, path=origin)
        j = virtual.junction
        what, storage = ("flow", "inertia") if virtual.kind == "Sf" else ("effort", "compliance")
        real = [b for b in j.bonds if b.index >= 0]
        if len(real) == 1:
            other = real[0].other(j)
            detail = f"it has only one bond (to {other.kind} '{other.name}'), so nothing sets its {what}"
        else:
            names = ", ".join(f"{b.other(j).kind} '{b.other(j).name}'" for b in real)
            detail = (f"every bond ({names}) imposes its {'effort' if what == 'flow' else 'flow'}, and no "
                      f"{storage} reaches it to fix its {what}")
        return EquationError(f"structurally singular equations at {j.kind}-junction '{j.name}': {detail}",
                             span=j.span or span, path=j.name)

    def derived_inputs(self) -> list:
        """(name, symbol, default, unit) of the derived inputs ``der(u)``, after the model's own inputs."""
        by_sym = {i.symbol: i for i in self.model.inputs.values()}
        out = []
        for base, d in self.derived.items():
            inp = by_sym[base]
            out.append((d.name, d, 0.0, f"{inp.unit}/s" if inp.unit else None))
        return out

    def known_symbols(self) -> set:
        known = {TIME}
        known |= {p.symbol for p in self.model.parameters.values()}
        known |= {i.symbol for i in self.model.inputs.values()}
        known |= set(self.derived.values())
        known |= {s.symbol for s in self.states}
        return known


def _at(expr, subs: dict):
    """``expr.subs(subs)`` with ``subs`` cut down to the symbols ``expr`` contains.

    The same result: ``subs`` applies the pairs one at a time in an order of
    their own (a total order on the keys, which the other keys do not
    change), and a pair whose symbol is absent changes nothing.  But it
    sympifies, sorts and tries every pair: a model has thousands of
    parameters (the 56-DOF robot's ``initial_state`` took 1.5 s in
    ``generate_c`` for 67 initial values).
    """
    return expr.subs({a: subs[a] for a in expr.free_symbols if a in subs})


def _span_of(model: Model, cg: CausalGraph | None, origin: str):
    el = model.elements.get(origin)
    if el is not None:
        return el.span
    if cg is not None:
        for v in cg.virtual:
            if v.element.name == origin:
                return v.element.span or v.junction.span
    if origin in model.integrators:
        return model.integrators[origin].span
    if origin in model.definitions:
        return model.definitions[origin][2]
    if origin.startswith("output ") and origin[7:] in model.outputs:
        return model.outputs[origin[7:]].span
    return None


def _times(c: int, v: list) -> list:
    """``c * v`` entry by entry, as a Matrix times a number builds it (``c * x``; 1 leaves ``v``)."""
    if c == 1:
        return list(v)
    return [c * x for x in v]


def _scaled(c: int, M: sp.Matrix) -> sp.Matrix:
    return M if c == 1 else c * M


def _minus(a: list, b: list) -> list:
    return [x - y for x, y in zip(a, b)]


def _matvec(M: sp.Matrix, v: list, transpose: bool = False) -> list:
    """``M v`` (or ``M^T v``) as a list, the sum of the non-zero products ``M_ij * v_j`` in each row.

    The same expressions as sympy's Matrix product, which adds the products of
    the non-zero entries with one ``Add``; a 1x1 ``M`` gives ``M_00 * v_0``.
    """
    if M.shape == (1, 1):
        m = M[0, 0]
        x = v[0]
        return [m * x] if m != 0 and x != 0 else [sp.S.Zero]
    rows = M.tolist()
    if transpose:
        rows = [list(c) for c in zip(*rows)]
    if len(rows[0]) != len(v):
        raise EquationError(f"internal error: a {len(rows)}x{len(rows[0])} matrix times a vector of {len(v)}")
    out = []
    for row in rows:
        out.append(_add([_mul(m, x) for m, x in zip(row, v) if m != 0 and x != 0]))
    return out


def _unvec(v: list) -> Any:
    """The argument of a constitutive law: the scalar of a one-dimensional bond, else a column Matrix."""
    return v[0] if len(v) == 1 else sp.Matrix(v)


# ================================================================ sorting
#: Numbers that :func:`forward_constants` never substitutes (sympy would fold them into other infinities)
_NOT_FORWARDED = (sp.nan, sp.oo, -sp.oo, sp.zoo)


def _constant(eq: Equation):
    """The value of a numeric constant ``v = 2.5`` (an assignment), else None."""
    e = eq.expr
    if eq.kind == "assign" and e.is_Number and e not in _NOT_FORWARDED:
        return e
    return None


def forward_constants(eqs: list[Equation]) -> int:
    """Replace every use of a numeric constant ``v = c`` by ``c``, in place; the count of constants.

    Fixed sources (``Se``/``Sf`` of zero, a base at rest), constant matrix
    entries (the zero of an MDH rotation, ``cos(alpha)``) and the bond
    variables they set are numeric constants.  Used as symbols they cost at
    every evaluation what the constant would not: a product by a variable
    that holds 0, which a C compiler may not fold (``0.0 * x`` is ``-0.0``
    or NaN for some ``x``), the sum with it, and their tangents in every
    direction of an algebraic loop.  Substituted, sympy folds ``0 * x`` and
    ``x + 0`` away (docs/benchmarks.md, "Operation count of the RHS").

    Each constant's equation stays (its variable is still computed, for
    outputs and ``variables()``); only the expressions that use it read the
    number instead.  A consumer that becomes a number is forwarded in turn.
    Removing a use only removes an edge into the equation graph, so the
    strongly connected parts and their tears can only shrink.  The values
    are the same (``0 * x = 0`` and ``x + 0 = x`` for every finite ``x``), so
    the derivatives agree with the unforwarded program within rounding.

    Copies ``v = w`` are not forwarded: that changes the in/out degrees the
    tearing heuristic ranks by, and the 18-DOF robot's loop went from 18 to
    51 tears with them.
    """
    users: dict = {}
    work = []
    for eq in eqs:
        for a in eq.expr.free_symbols:
            users.setdefault(a, []).append(eq)
        if _constant(eq) is not None:
            work.append(eq)
    done = set()
    while work:
        src = work.pop()
        if src.owner in done:
            continue
        done.add(src.owner)
        rule = {src.owner: src.expr}
        for eq in users.pop(src.owner, ()):
            if eq is src:
                continue
            eq.expr = eq.expr.xreplace(rule)
            if eq.owner not in done and _constant(eq) is not None:
                work.append(eq)
    return len(done)


def sort_equations(eqs: list[Equation], known: set) -> list:
    """Sort equations causally; strongly connected parts become torn :class:`Block` s."""
    owners = {eq.owner: eq for eq in eqs}
    g = nx.DiGraph()
    g.add_nodes_from(owners)
    for eq in eqs:
        for a in _by_name(eq.expr.free_symbols):  # edge order drives the topological order
            if a in owners:
                g.add_edge(a, eq.owner)
            elif a not in known:
                raise EquationError(f"'{a}' used in the equation of '{eq.owner}' ({eq.origin}) is never computed; "
                                    "is it a signal of another model?", span=eq.span, path=eq.origin or None)
    program: list = []
    cond = nx.condensation(g)
    members = nx.get_node_attributes(cond, "members")
    rank = {eq.owner: k for k, eq in enumerate(eqs)}
    for c in nx.topological_sort(cond):
        mem = sorted(members[c], key=rank.__getitem__)  # a set: put it back in equation order
        if len(mem) == 1:
            (v,) = mem
            eq = owners[v]
            if eq.kind == "assign" and not g.has_edge(v, v):
                program.append(Assign(v, eq.expr, eq.origin))
                continue
        program.append(make_block(_subgraph(g, mem), [owners[v] for v in mem], owners))
    return program


def _by_name(syms) -> list:
    """``syms`` (a set) as a list in a fixed order: a set's order changes with PYTHONHASHSEED."""
    return sorted(syms, key=_name_key)


def _name_key(s) -> str:
    """``str(s)`` (the sort key of :func:`_by_name`), without the printer for a plain Symbol."""
    return s.name if type(s) is sp.Symbol else str(s)


def _subgraph(g: nx.DiGraph, nodes: list) -> nx.DiGraph:
    """The subgraph of ``g`` on ``nodes``, its nodes and edges in a fixed order.

    ``g.subgraph`` iterates a set of the nodes, so its order (and the tears and
    inner order chosen from it) would follow PYTHONHASHSEED.
    """
    keep = set(nodes)
    sub = nx.DiGraph()
    sub.add_nodes_from(nodes)
    sub.add_edges_from((u, v) for u in nodes for v in g.successors(u) if v in keep)
    return sub


def _tear_priority(sym: sp.Symbol, eq: Equation, sub: nx.DiGraph) -> tuple:
    n = sym.name
    return (n.startswith("der("), n.startswith("dot("), sub.in_degree(sym) * sub.out_degree(sym))


def make_block(sub: nx.DiGraph, eqs: list[Equation], owners: dict) -> Block:
    mem = {eq.owner: eq for eq in eqs}
    tears = [eq.owner for eq in eqs if eq.kind == "residual"]
    rest = sub.copy()
    rest.remove_nodes_from(tears)
    while True:
        cyc = [c for c in nx.strongly_connected_components(rest)
               if len(c) > 1 or any(rest.has_edge(v, v) for v in c)]
        if not cyc:
            break
        for c in cyc:
            best = max(sorted(c, key=lambda s: s.name), key=lambda s: _tear_priority(s, mem[s], rest))
            tears.append(best)
            rest.remove_node(best)
    order = list(nx.topological_sort(rest))
    inner = [Assign(v, mem[v].expr, mem[v].origin) for v in order]
    in_block = set(mem)
    masks: dict = {tv: 1 << k for k, tv in enumerate(tears)}
    linear = True

    def local_partials(expr: sp.Expr) -> tuple[list, int]:
        nonlocal linear
        parts = []
        mask = 0
        for a in sorted(expr.free_symbols & in_block, key=lambda s: s.name):
            d = _partial(expr, a)
            if d == 0:
                continue
            if d.free_symbols & in_block:
                linear = False
            parts.append((a, d))
            mask |= masks.get(a, 0)
        return parts, mask

    partials = []
    for a in inner:
        parts, mask = local_partials(a.expr)
        partials.append(parts)
        masks[a.symbol] = mask
    residuals, res_partials, res_masks = [], [], []
    for tv in tears:
        eq = mem[tv]
        r = tv - eq.expr if eq.kind == "assign" else eq.expr
        parts, mask = local_partials(r)
        residuals.append(r)
        res_partials.append(parts)
        res_masks.append(mask)
        if mask == 0:
            err = EquationError(
                f"structurally singular equations at '{eq.origin}': '{tv}' cannot be determined "
                "(e.g. a junction with no inertia or compliance to fix its flow or effort)")
            err.origin, err.variable = eq.origin, tv
            raise err
    return Block(tears, inner, residuals, partials, res_partials, masks, res_masks, linear,
                 sorted({eq.origin for eq in eqs}), members=mem)


def check_structure(sysm: EquationSystem) -> None:
    for blk in sysm.blocks:
        if not blk.linear:
            sysm.notes.append(
                f"nonlinear algebraic loop of size {blk.size} through {', '.join(blk.origins[:6])}"
                f"{' ...' if len(blk.origins) > 6 else ''}: solved numerically (Newton) at every step")


def derive_equations(cg: CausalGraph) -> EquationSystem:
    """Equations of a causal bond graph (see the module docstring)."""
    # The derivation allocates hundreds of thousands of small, acyclic sympy
    # objects that live until it returns; the cyclic garbage collector's
    # repeated traversals of them cost ~25 % of the time on a 64-link chain
    # (docs/benchmarks.md) and reclaim nothing.  Reference counting still frees
    # everything; collection resumes (if it was on) when the derivation ends.
    with paused_gc():
        return _Builder(cg).build()


def compile_model(model: Model) -> EquationSystem:
    """Causality and equations in one call.

    If the default causality leads to a higher-index model (typically a
    massless joint with a damper between rigid bodies, where SCAP puts the
    damper in conductance causality), causality is assigned again preferring
    a generalised velocity at such junctions, which gives an ordinary
    ``M(x) der(x) = f`` system; the first error is raised if that fails too.
    The same retry is made when derivative causality needs the time
    derivative of an input (a derived input ``der(u)``, see
    :attr:`EquationSystem.derived_inputs`) and the retry does without it.
    """
    try:
        system = derive_equations(assign_causality(model))
    except EquationError as first:
        if not getattr(first, "higher_index", False):
            raise
        try:
            return derive_equations(assign_causality(model, prefer_generalised=True))
        except BondGraphError:
            raise first from None
    if not system.derived_inputs:
        return system
    # derivative causality needs an input's time derivative: generalised velocities may avoid it
    try:
        alt = derive_equations(assign_causality(model, prefer_generalised=True))
        if not alt.derived_inputs:
            return alt
    except BondGraphError:
        pass
    return derive_equations(assign_causality(model))  # causality again: the retry reset the junctions
