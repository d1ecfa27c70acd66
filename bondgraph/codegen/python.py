"""The NumPy backend: the equation program printed as plain Python.

Takes an :class:`~bondgraph.equations.EquationSystem`; returns a
:class:`PythonModel` with ``derivatives``, ``outputs`` and ``variables``
functions of ``(t, x, u, p)``.  No compiler is needed; linear algebraic loops
and mass-matrix systems are solved with :func:`numpy.linalg.solve`, nonlinear
loops with the robust Newton :class:`_NL` (the method of ``bg_nl_*`` in
``bg_linalg.h``), warm-started from the block's last solution.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import sympy as sp
from sympy.printing.precedence import PRECEDENCE
from sympy.printing.pycode import PythonCodePrinter

from ..equations import Assign, Block, EquationSystem
from ..errors import SimulationError
from . import blocksolve
from .layout import Layout

__all__ = ["PythonModel", "generate_python"]


class _Printer(PythonCodePrinter):
    def __init__(self, names: dict):
        super().__init__({"fully_qualified_modules": False, "standard": "python3"})
        self.names = names

    def _print_Symbol(self, expr):  # noqa: N802 (sympy API)
        try:
            return self.names[expr]
        except KeyError:
            raise SimulationError(f"internal error: no value for '{expr}' in generated code") from None

    # Every power is printed inside its own brackets: the fast forms ``b*b``
    # and ``1.0/b`` are products and quotients, not powers, so ``a/b**2``
    # must become ``a/(b*b)`` and never ``a/b*b`` (which means ``(a/b)*b``).
    def _print_Pow(self, expr, rational=False):  # noqa: N802 (sympy API)
        b, e = expr.as_base_exp()
        if e == 2:  # x*x is faster than x**2
            s = self.parenthesize(b, PRECEDENCE["Pow"])
            return f"({s}*{s})"
        if e == -1:
            return f"(1.0/{self.parenthesize(b, PRECEDENCE['Pow'])})"
        return f"({super()._print_Pow(expr, rational)})"

    def _print_Float(self, expr):  # noqa: N802: every bit of a double, not 15 digits
        if expr._prec <= 53:
            return repr(float(expr))
        return super()._print_Float(expr)

    def _print_DiracDelta(self, expr):  # noqa: N802
        # the derivative of sign, Heaviside, abs, min, max: 0 away from the kink
        return "0.0"

    # sign and Heaviside call helpers (see NAMESPACE), so their argument is
    # written and evaluated once; sympy prints Heaviside and ITE by rewriting
    # them as Piecewise, which simplifies the conditions: seconds per expression.
    def _print_sign(self, expr):  # noqa: N802
        return f"_sign({self._print(expr.args[0])})"

    def _print_Heaviside(self, expr):  # noqa: N802
        h0 = expr.args[1] if len(expr.args) > 1 else sp.S.Half
        return f"_step({self._print(expr.args[0])}, {self._print(h0)})"

    def _print_ITE(self, expr):  # noqa: N802
        c, a, b = (self._print(x) for x in expr.args)
        return f"(({a}) if ({c}) else ({b}))"


def _sign(a):
    return 1.0 if a > 0 else (-1.0 if a < 0 else 0.0)


def _step(a, h0):
    return 1.0 if a > 0 else (0.0 if a < 0 else float(h0))


def namespace() -> dict:
    """The globals of generated Python: math functions and the helpers the printer uses."""
    ns: dict = {"np": np, "math": math, "_Singular": _Singular, "_NoConvergence": _NoConvergence,
                "_sign": _sign, "_step": _step, "Abs": abs, "_block_solve": blocksolve.block_solve}
    for name in ("sin", "cos", "tan", "exp", "log", "sqrt", "atan2", "asin", "acos", "atan",
                 "sinh", "cosh", "tanh", "floor", "ceil", "copysign", "pi", "e", "fabs"):
        ns[name] = getattr(math, name)
    ns.update(_NL=_NL, _warm={})  # the Newton solver of nonlinear blocks and this model's warm starts
    return ns


class _Namer:
    def __init__(self, layout: Layout):
        self.names: dict = {}
        src = layout.sources()
        for s, (arr, k) in src.items():
            self.names[s] = "t" if k is None else f"{arr}_{k}"
        self.count = 0
        self.printer = _Printer(self.names)

    def new(self, sym: sp.Symbol) -> str:
        if sym not in self.names:
            self.names[sym] = f"v{self.count}"
            self.count += 1
        return self.names[sym]

    def expr(self, e: sp.Expr) -> str:
        return self.printer.doprint(e)


def _emit_program(program: list, nm: _Namer, lines: list[str], indent: str = "    ") -> None:
    for st in program:
        if isinstance(st, Assign):
            lhs = nm.new(st.symbol)
            lines.append(f"{indent}{lhs} = {nm.expr(st.expr)}")
        else:
            _emit_block(st, nm, lines, indent)


def _bits(mask: int):
    k = 0
    while mask:
        if mask & 1:
            yield k
        mask >>= 1
        k += 1


def emit_tangents(b: Block, expr, emit) -> list[list[tuple[int, str]]]:
    """Forward-mode tangent code of a block, shared by the Python and C printers.

    ``expr(e)`` prints an expression and ``emit(lhs, rhs)`` writes one
    assignment to a new local.  Tangent k of the i-th inner variable is the
    local ``_g<i>_<k>``; a tear's tangent is the unit vector.  Returns, per
    residual, the (column, expression) entries of the Newton matrix.
    """
    index = {tv: k for k, tv in enumerate(b.tears)}
    local = {a.symbol: i for i, a in enumerate(b.inner)}
    counter = [0]

    def term(a, d_name: str, k: int):
        j = index.get(a)
        if j is not None:
            return d_name if j == k else None
        if (b.masks.get(a, 0) >> k) & 1:
            return f"{d_name}*_g{local[a]}_{k}"
        return None

    def partial_names(parts):
        out = []
        for a, d in parts:
            if d.is_Number:
                out.append((a, expr(d)))
            else:
                counter[0] += 1
                pn = f"_pd{counter[0]}"
                emit(pn, expr(d))
                out.append((a, pn))
        return out

    for i, (a, parts) in enumerate(zip(b.inner, b.partials)):
        pn = partial_names(parts)
        for k in _bits(b.masks[a.symbol]):
            terms = [t for t in (term(x, d, k) for x, d in pn) if t is not None]
            emit(f"_g{i}_{k}", " + ".join(terms) if terms else "0.0")
    rows = []
    for parts, mask in zip(b.res_partials, b.res_masks):
        pn = partial_names(parts)
        row = []
        for k in _bits(mask):
            terms = [t for t in (term(x, d, k) for x, d in pn) if t is not None]
            if terms:
                row.append((k, " + ".join(terms)))
        rows.append(row)
    return rows


def _emit_block(b: Block, nm: _Namer, lines: list[str], indent: str) -> None:
    plan = blocksolve.plan_for(b) if b.linear else None
    if plan is not None:  # a large affine block: local tears, static sparse LU (issue 9)
        blocksolve.emit_python(plan, b, nm, lines, indent)
        return
    n = b.size
    tnames = [nm.new(tv) for tv in b.tears]
    for a in b.inner:
        nm.new(a.symbol)
    body = [f"{nm.names[a.symbol]} = {nm.expr(a.expr)}" for a in b.inner]
    res = [nm.expr(r) for r in b.residuals]
    ii = indent + "    "
    tangent_lines: list[str] = []
    rows = emit_tangents(b, nm.expr, lambda lhs, rhs: tangent_lines.append(f"{lhs} = {rhs}"))

    def newton_matrix(at: str) -> None:
        lines.extend(at + t for t in tangent_lines)
        lines.append(f"{at}_J = np.zeros(({n}, {n}))")
        for i, row in enumerate(rows):
            for k, c in row:
                lines.append(f"{at}_J[{i}, {k}] = {c}")

    if b.linear:
        # affine in the tears: one Newton step from zero is the exact solution
        for tn in tnames:
            lines.append(f"{indent}{tn} = 0.0")
        lines.extend(indent + st for st in body)
        lines.append(f"{indent}_r = np.array([{', '.join(res)}])")
        newton_matrix(indent)
        lines.append(f"{indent}try:")
        lines.append(f"{indent}    _d = np.linalg.solve(_J, _r)")
        lines.append(f"{indent}except np.linalg.LinAlgError:")
        lines.append(f"{indent}    raise _Singular({b.origins[:4]!r})")
        for k, tn in enumerate(tnames):
            lines.append(f"{indent}{tn} = {tn} - _d[{k}]")
    else:
        # robust Newton (_NL), warm-started from the last solution of this block
        key = repr(tuple(str(tv) for tv in b.tears))
        lines.append(f"{indent}_s = _NL({n}, _warm.get({key}))")
        lines.append(f"{indent}while True:")
        for k, tn in enumerate(tnames):
            lines.append(f"{ii}{tn} = _s.T[{k}]")
        lines.extend(ii + st for st in body)
        lines.append(f"{ii}_a = _s.residual([{', '.join(res)}])")
        lines.append(f"{ii}if _a == 1:")
        newton_matrix(ii + "    ")
        lines.append(f"{ii}    _a = _s.jacobian(_J)")
        lines.append(f"{ii}if _a == 2:")
        lines.append(f"{ii}    break")
        lines.append(f"{ii}if _a < 0:")
        lines.append(f"{ii}    raise _NoConvergence({b.origins[:4]!r}, _a)")
        for k, tn in enumerate(tnames):
            lines.append(f"{indent}{tn} = _s.T[{k}]")
        lines.append(f"{indent}_warm[{key}] = list(_s.T)")
    lines.extend(indent + st for st in body)


def _emit_implicit(program: list, nm: _Namer, lines: list[str], ders: set) -> list[tuple]:
    """Emit the program with the der(x) tears of blocks taken from ``Z``.

    Returns [(tear symbol, residual expression name)] for those blocks, whose
    residuals are left unsolved and stored in ``_res``.
    """
    out = []
    for st in program:
        if isinstance(st, Assign):
            lines.append(f"    {nm.new(st.symbol)} = {nm.expr(st.expr)}")
            continue
        dt = [tv for tv in st.tears if tv in ders]
        if not dt:
            _emit_block(st, nm, lines, "    ")
            continue
        if len(dt) != len(st.tears):
            raise SimulationError("the implicit form is not available for an algebraic loop that mixes "
                                  "state derivatives with other unknowns")
        for tv in st.tears:
            lines.append(f"    {nm.new(tv)} = Z[{tv.name!r}]")
        for a in st.inner:
            lines.append(f"    {nm.new(a.symbol)} = {nm.expr(a.expr)}")
        for tv, r in zip(st.tears, st.residuals):
            lines.append(f"    _res[{tv.name!r}] = {nm.expr(r)}")
            out.append(tv)
    return out


def _prologue(layout: Layout, nm: _Namer) -> list[str]:
    lines = []
    for k in range(len(layout.states)):
        lines.append(f"    x_{k} = x[{k}]")
    for k in range(len(layout.inputs)):
        lines.append(f"    u_{k} = u[{k}]")
    for k in range(len(layout.params)):
        lines.append(f"    p_{k} = p[{k}]")
    return lines


class _Singular(Exception):
    pass


class _NoConvergence(Exception):
    """A nonlinear loop failed: args = (origins, code) with code _NL.SINGULAR, NOCONV or NAN."""


class _NL:
    """Robust Newton for a nonlinear algebraic loop, driven by the generated code.

    The same method as ``bg_nl_*`` in ``bg_linalg.h`` (see there): Newton with
    backtracking on |r|^2, a Levenberg-Marquardt step where the Newton matrix
    is singular, and a growing perturbation of the start where even the
    gradient vanishes (a zero slope, e = k f|f| at f = 0).  ``residual(r)``
    and ``jacobian(J)`` return EVAL (0), JAC (1), DONE (2) or a negative
    failure code; the point to evaluate is ``T``.
    """

    EVAL, JAC, DONE, SINGULAR, NOCONV, NAN = 0, 1, 2, -1, -2, -3
    MAXIT, MAXPERTURB, TOL = 200, 12, 1e-12
    __slots__ = ("n", "it", "have", "perturbs", "lm", "phi", "lam", "T", "Tp", "d", "r")

    def __init__(self, n: int, warm=None):
        self.n = n
        self.it = self.perturbs = 0
        self.have = self.lm = False
        self.phi = 0.0
        self.lam = 1.0
        ok = warm is not None and all(math.isfinite(v) for v in warm)
        self.T = np.array(warm, dtype=float) if ok else np.zeros(n)
        self.Tp = self.T.copy()
        self.d = np.zeros(n)
        self.r = np.zeros(n)

    def _perturb(self) -> int:
        if self.perturbs >= self.MAXPERTURB:
            return self.SINGULAR
        k = self.perturbs
        self.perturbs += 1
        h = 1e-3 * 10.0 ** (k // 2) * (-1.0 if k & 1 else 1.0)
        base = self.Tp if self.have else self.T
        self.T = base + h * (1.0 + np.abs(base))
        self.have = False
        self.lam = 1.0
        return self.EVAL

    def residual(self, r) -> int:
        self.it += 1
        if self.it > self.MAXIT:
            return self.NOCONV
        r = np.asarray(r, dtype=float)
        with np.errstate(over="ignore", invalid="ignore"):
            phi = float(np.dot(r, r))
        if not math.isfinite(phi):
            phi = math.inf
        if self.have and not phi <= (1.0 - 2e-4 * self.lam) * self.phi:
            tmax = float(np.max(np.abs(self.Tp)))
            if self.lam * float(np.max(np.abs(self.d))) <= self.TOL * (1.0 + tmax):
                # no better point this close: converged along a Newton step; along a
                # Levenberg-Marquardt step, a minimum of |r| that is no root
                if self.lm:
                    return self._perturb()
                self.T = self.Tp.copy()
                return self.DONE
            self.lam *= 0.5 if math.isfinite(phi) else 0.1
            if self.lam < 1e-10:
                return self._perturb()
            self.T = self.Tp - self.lam * self.d
            return self.EVAL
        if not math.isfinite(phi):
            return self._perturb() if self.perturbs else self.NAN
        self.Tp = self.T.copy()
        self.r = r
        self.phi = phi
        self.have = True
        return self.DONE if phi == 0.0 else self.JAC

    def jacobian(self, J) -> int:
        r = self.r
        d = None
        if not np.all(np.isfinite(J)):
            return self.NAN
        try:  # singular as in bg_lu_solve: a pivot below 1e-14 of the largest entry, roughly
            if np.linalg.cond(J) < 1e14:
                d = np.linalg.solve(J, r)
        except np.linalg.LinAlgError:
            d = None
        if d is not None and not np.all(np.isfinite(d)):
            d = None
        newton = d is not None
        if d is None:  # Levenberg-Marquardt: (J'J + mu I) d = J'r
            g = J.T @ r
            A = J.T @ J
            dmax = float(np.max(np.diag(A)))
            if not float(np.max(np.abs(g))) > 0.0 or not dmax > 0.0:
                return self._perturb()  # zero slope: move the start
            try:
                d = np.linalg.solve(A + 1e-6 * dmax * np.eye(self.n), g)
            except np.linalg.LinAlgError:
                return self._perturb()
            if not np.all(np.isfinite(d)):
                return self._perturb()
        tmax = float(np.max(np.abs(self.Tp)))
        if float(np.max(np.abs(d))) <= self.TOL * (1.0 + tmax):
            # converged; a Levenberg-Marquardt step this small with r != 0 is a
            # minimum of |r| that is no root: restart
            if not newton:
                return self._perturb()
            self.T = self.Tp - d
            return self.DONE
        self.d = d
        self.T = self.Tp - d
        self.lam = 1.0
        self.lm = not newton
        return self.EVAL


def loop_error(system: EquationSystem, origins, t: float, code: int | None = None) -> SimulationError:
    """A located error for an algebraic loop that could not be solved at time ``t``.

    ``code`` is None for a singular linear loop (or mass matrix), else the
    failure code of :class:`_NL`.  The error points at the first element of
    the loop that has a source location; for a law that has to be inverted
    numerically (an R in conductance causality given only ``e = law(f)``) it
    points at that element and suggests giving the inverse law.
    """
    names = [str(o) for o in origins]
    near = ", ".join(f"'{n}'" for n in names[:4]) + (" ..." if len(names) > 4 else "")
    span = next((sp_ for sp_ in map(system.span_of, names) if sp_ is not None), None)
    path = names[0] if names else None
    if code is None:
        msg = f"singular mass matrix or algebraic loop at t={t:g} (near {near})"
        return SimulationError(msg, span=span, path=path)
    why = {_NL.SINGULAR: "the slope of the loop stays zero around every start tried",
           _NL.NOCONV: f"Newton's method did not converge in {_NL.MAXIT} steps",
           _NL.NAN: "its equations give a non-finite value"}.get(code, "the solver failed")
    inverted = [el for el in map(system.element_of, names)
                if el is not None and el.options.get("needs_inversion")]
    if inverted:
        el = inverted[0]
        msg = (f"nonlinear algebraic loop did not converge at t={t:g}: cannot solve the law of "
               f"{el.kind} '{el.name}' for its flow ({why}); give it an inverse law, a second line "
               f"`f = <expression of e>`, so that it is computed explicitly")
        return SimulationError(msg, span=el.span or span, path=el.name)
    msg = f"nonlinear algebraic loop did not converge at t={t:g} (near {near}): {why}"
    return SimulationError(msg, span=span, path=path)


@dataclass
class PythonModel:
    """Compiled (to Python) model functions.

    ``derivatives(t, x, u, p) -> dx``; ``outputs(t, x, u, p) -> y``;
    ``variables(t, x, u, p) -> dict`` of every program variable by name.
    """

    system: EquationSystem
    layout: Layout
    _der: Callable
    _out: Callable
    _var: Callable
    source: str
    backend: str = "numpy"

    def _run(self, fn, t, x, u, p):
        """``fn(t, x, u, p)``, with a failed loop solve reported at its element."""
        try:
            return fn(t, x, u, p)
        except _Singular as e:
            raise loop_error(self.system, e.args[0], t) from None
        except _NoConvergence as e:
            raise loop_error(self.system, e.args[0], t, e.args[1]) from None

    def derivatives(self, t, x, u, p):
        try:
            return self._run(self._der, t, x, u, p)
        except (ZeroDivisionError, OverflowError, ValueError) as e:
            raise SimulationError(f"numerical failure at t={t:g}: {e}") from None

    def derivatives_batch(self, t, X, U, p):
        """Rows of ``derivatives`` over the rows of ``X`` (see ``CModel.derivatives_batch``; a loop here)."""
        X = np.asarray(X, dtype=float)
        n = X.shape[0]
        T = np.broadcast_to(np.asarray(t, dtype=float), (n,))
        U, p = np.asarray(U, dtype=float), np.asarray(p, dtype=float)
        rows = [self.derivatives(T[i], X[i], U[i] if U.ndim == 2 else U, p[i] if p.ndim == 2 else p)
                for i in range(n)]
        return np.array(rows, dtype=float).reshape(n, len(self.layout.states))

    def outputs(self, t, x, u, p):
        return self._run(self._out, t, x, u, p)

    def variables(self, t, x, u, p) -> dict:
        return self._run(self._var, t, x, u, p)

    def implicit_form(self, t, x, u, p):
        """(M, f) with ``M der(x) = f``; exact because the residuals are affine in der(x)."""
        ders = self.layout.derivatives
        names = [d.name for d in ders]
        zero = {n: 0.0 for n in names}
        base, res0 = self._implicit(t, x, u, p, zero)
        tears = list(res0)
        n = len(ders)
        M = np.eye(n)
        f = np.array(base, dtype=float)
        col = {nm_: names.index(nm_) for nm_ in tears}
        for tn in tears:
            f[col[tn]] = -res0[tn]
        for tj in tears:
            Z = dict(zero)
            Z[tj] = 1.0
            vals, res = self._implicit(t, x, u, p, Z)
            j = col[tj]
            for i in range(n):
                if names[i] in col:
                    M[i, j] = res[names[i]] - res0[names[i]]
                else:
                    M[i, j] = -(vals[i] - base[i])
        return M, f


def generate_python(system: EquationSystem) -> PythonModel:
    """Print the program as Python and ``exec`` it."""
    blocksolve.know_parameters(system)
    layout = Layout.of(system)
    chunks = []

    nm = _Namer(layout)
    lines = ["def derivatives(t, x, u, p):"] + _prologue(layout, nm)
    _emit_program(system.derivative_program(), nm, lines)
    lines.append(f"    return np.array([{', '.join(nm.names[d] for d in layout.derivatives)}], dtype=float)")
    chunks.append("\n".join(lines))

    nm = _Namer(layout)
    lines = ["def outputs(t, x, u, p):"] + _prologue(layout, nm)
    _emit_program(system.output_program(), nm, lines)
    lines.append(f"    return np.array([{', '.join(nm.names[o] for o in layout.outputs)}], dtype=float)")
    chunks.append("\n".join(lines))

    nm = _Namer(layout)
    lines = ["def variables(t, x, u, p):"] + _prologue(layout, nm)
    _emit_program(system.program, nm, lines)
    items = [f"{str(s)!r}: {nm.names[s]}" for s in system.variables() if s in nm.names]
    lines.append("    return {" + ", ".join(items) + "}")
    chunks.append("\n".join(lines))

    nm = _Namer(layout)
    lines = ["def implicit(t, x, u, p, Z):", "    _res = {}"] + _prologue(layout, nm)
    _emit_implicit(system.derivative_program(), nm, lines, set(layout.derivatives))
    lines.append(f"    return [{', '.join(nm.names[d] for d in layout.derivatives)}], _res")
    chunks.append("\n".join(lines))

    src = "\n\n".join(chunks) + "\n"
    ns = namespace()
    exec(compile(src, f"<bondgraph:{system.name}>", "exec"), ns)
    model = PythonModel(system, layout, ns["derivatives"], ns["outputs"], ns["variables"], src)
    model._implicit = ns["implicit"]
    return model
