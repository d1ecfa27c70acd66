"""The C backend: the equation program printed as C, compiled, loaded with ctypes.

Stage: takes an :class:`~bondgraph.equations.EquationSystem` and returns
either C source (:func:`generate_c`, one self-contained file implementing the
contract ``bg_model.h``, shared with the FMU export) or a loaded
:class:`CModel` (:func:`compile_c_model`) with the same ``derivatives``,
``outputs`` and ``variables`` functions as the NumPy backend.

The C mirrors :mod:`bondgraph.codegen.python` step by step: one ``double``
per program variable, algebraic loops and mass-matrix systems solved with
``bg_lu_solve`` (one Newton step from zero for a linear block; for a
nonlinear one the robust Newton ``bg_nl_*`` of ``bg_linalg.h``, warm-started
from the block's last solution).  ``bg_jacobian`` comes from
:func:`bondgraph.codegen.jacobian.jacobian_program` when ``jacobian=True``
(FMUs); :func:`compile_c_model` builds without it, and :meth:`CModel.jacobian`
builds it on first use for small models.  ``bg_derivatives_batch`` evaluates
many states in one call (:meth:`CModel.derivatives_batch`).

Compiled libraries are cached in the private folder of :mod:`bondgraph.cache`
(``$BONDGRAPH_CACHE_DIR``, else ``$XDG_CACHE_HOME/bondgraph``, else
``~/.cache/bondgraph``; empty: no cache) under a hash of the source, the
compiler and its flags, and loaded only after their HMAC checks.  The compiler
is ``$BONDGRAPH_CC`` or :data:`CC` (``gcc``).

``work`` layout (``bg_work_size`` doubles, one array per model instance, zeroed
at allocation): ``work[0]`` and ``work[1]`` receive a diagnostic when a
function fails (the 1-based block number in ``system.blocks`` or the state
index, and a reason code); then the warm starts of the nonlinear blocks
(their last solution, one double per tear, kept between calls); then the
matrices of large blocks (and, in split functions, of every linear block);
then, in split functions, ``V`` (the values that cross from one chunk
function to a later one), ``G`` (the tangents of flat linear blocks and the
locals read far from their definition) and the shared sin/cos values.

Splitting (:data:`CHUNK_STEPS`, ``$BONDGRAPH_C_CHUNK``): a function whose
program is big is written as chunk functions of bounded size called in turn
by the contract function, and the chunks go into several translation units
(:func:`split_units`; one file with ``/* @bg-unit */`` marks, valid C as a
whole, which is what the FMU export compiles) built in parallel
(``$BONDGRAPH_C_JOBS``) and linked into one library.  The numbers are the
unsplit ones, bit for bit (``tests/test_c_split.py``).  The plumbing between
chunks is kept small (``tests/test_c_plumbing.py``): a chunk ends at the cut,
within its last half, where the fewest locals are live (:data:`CUT_SLACK`); a
crossing local that a chunk reads once is read as ``V[k]`` in place, and one
that its chunk only defines is defined as ``V[k] = ...`` (:func:`_plumb`); a
sin/cos of the call's inputs that several chunks need is computed once into
``work`` by the contract function before its first chunk
(:func:`_shared_trig`); before that, every function computes each sin/cos of
the inputs that it writes more than once into one local ahead of its code
(:func:`_hoist_trig`, also unsplit).  Before splitting, a one-line copy ``const double a = b;`` of a
``const`` local is dropped and its readers read b (:func:`_drop_copies`).
On the chain N = 64 these took the file from 72.7 k to 54.8 k lines (19.1 k
to 3.5 k ``V`` load and store lines; docs/benchmarks.md, "Chunk plumbing").

Copies write no C (``tests/test_c_build.py``): a program step or a flat
block's inner variable that only copies a named value takes that value's C
name, and in a flat block's tangent code a copy ``a = c*b`` with c = +-2^k
reads b's tangents, c folded into its readers' factors, instead of writing
them (b's doubles stay live until the last reader of a; exact, since scaling
by a power of two commutes with rounding); a copy by any other factor that
one term reads is nested into that term, ``d*((c)*G_b)``, the same products
in the same order.  On ``robots/assistant.bg`` (dense
56-tear block) the file went from 108.5 k to 41.6 k lines.  Tangent positions
follow the tree of the block's pattern depth first (:func:`_tangent_order`),
so that a variable's dependence on the tears is a few runs of positions
(the assistant: 35.4 k -> 17.1 k lines, with the nesting and the hoisted
sin/cos; docs/benchmarks.md, "56 DOF RHS, third session").
"""
from __future__ import annotations

import ctypes
import hashlib
import importlib.resources
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np
import sympy as sp
from sympy.printing.c import C99CodePrinter, get_math_macros
from sympy.printing.precedence import PRECEDENCE

from ..equations import Assign, Block, EquationSystem
from ..errors import SimulationError
from ..model import t as TIME
from . import blocksolve, template
from .python import emit_tangents
from .jacobian import BlockSensitivity, jacobian_program, ordered_jacobian
from .layout import Layout

__all__ = ["CC", "CompilerUnavailable", "CModel", "generate_c", "compile_c_model", "compiler_command",
           "optimisation_flags"]

#: The C compiler used when ``$BONDGRAPH_CC`` is not set.
CC = "gcc"
#: Programs with more steps than this are compiled with ``-O1`` and
#: :data:`FAST_BUILD_FLAGS` (see :func:`optimisation_flags`): ``-O2`` time
#: grows faster than linearly on huge straight-line functions (1000-section
#: RC ladder, 9000 steps: about 4 s at -O1, 7 s at -O2; 3000 sections: 23 s
#: against 41-58 s).
BIG_PROGRAM = 5000
#: Blocks up to this size keep their matrices on the stack; bigger ones use ``work``.
STACK_BLOCK = 32

#: flat linear blocks (chunked functions) whose Newton matrix's static sparse LU
#: with diagonal pivots costs below SPARSE_LU_GAIN of the dense LU's flops are
#: solved by it (:meth:`_Emitter._sparse_lu`, issue 9); ``BONDGRAPH_SPARSE_LU=0``: never
SPARSE_LU = os.environ.get("BONDGRAPH_SPARSE_LU", "1") != "0"
#: (the 56-DOF robot: 0.12, bare RHS call 57-72 -> 38-46 us under load; the 18-DOF mobile_manipulator, 0.47, stays dense)
SPARSE_LU_GAIN = 0.3
SPARSE_LU_MIN = 4
SPARSE_LU_MAX = 600
#: a pivot below this times the largest diagonal magnitude takes the dense fallback
SPARSE_LU_PIVOT = 1e-10
#: a multiplier above this in magnitude takes the dense fallback too (element growth:
#: diagonal pivots are not chosen by size; the 56-DOF robot's largest is about 60 at
#: random states in [-1.5, 1.5], its smallest pivot 3e-9 of the largest diagonal entry)
SPARSE_LU_MULTIPLIER = 1e8
#: tests: every pivot check fails at run time (the dense fallback is always taken)
SPARSE_LU_FORCE_FALLBACK = False
#: Functions whose program is estimated above CHUNK_STEPS statements are split
#: into chunk functions of at most about CHUNK_LINES lines each (see
#: :func:`_split_function`): each chunk keeps its temporaries in C locals, and
#: only the values a later chunk reads go through ``work``.  The chunk
#: functions are grouped into translation units of about UNIT_LINES lines,
#: compiled in parallel (``$BONDGRAPH_C_JOBS`` processes, default: the number
#: of CPUs) and linked into one library.  ``$BONDGRAPH_C_CHUNK=L`` sets both
#: CHUNK_STEPS and CHUNK_LINES to L (tests use a tiny L so that small models
#: take the split path); ``$BONDGRAPH_C_CHUNK=0`` turns splitting off.
#: 12000: models that gcc builds quickly in one piece stay unsplit (under load:
#: chain N = 8, 5.6 k statements, 1.5 s gcc CPU unsplit at -O1 against 2.8 s
#: split at -O2; robots/hand.bg, 10.8 k, 2.3 s against 8.1 s), bigger ones
#: split (chain N = 16, 19.4 k: 9.1 s unsplit, 7.3 s split at -O2).
CHUNK_STEPS: int | None = 12000
#: Measured again (bench_gcc.py, robots/mobile_manipulator.bg, gcc CPU over
#: all units): chunks of 100, 200, 400, 800, 1600 lines at -O1 -fno-tree-ccp
#: -fno-tree-dominator-opts -fstrict-aliasing: 3.2, 3.1, 3.5, 3.8, 4.0 s at
#: the same RHS (differences near the run-to-run spread); units of 1000 to
#: 16000 lines with the flags of :func:`optimisation_flags`: no effect beyond
#: the spread (4.0-6.5 s either way round), so the unit size only sets the
#: parallelism.
CHUNK_LINES = 400
UNIT_LINES = 8000

# reason codes written to work[1]
_SINGULAR, _NAN_MATRIX, _NO_CONVERGENCE, _NAN_DERIVATIVE, _NAN_JACOBIAN, _NL_FAILED = 1, 2, 3, 4, 5, 6
_WORK_HEADER = 2


def _power_of_two(d) -> bool:
    """Whether the sympy number ``d`` is +-2^k (a factor that scales a double exactly, far from over/underflow)."""
    if not getattr(d, "is_Number", False) or d == 0:
        return False
    v = abs(float(d))
    return math.frexp(v)[0] == 0.5 and 2.0 ** -600 < v < 2.0 ** 600


def _warm_slots(system: EquationSystem) -> tuple[dict, int]:
    """Offsets in ``work`` of the warm starts of the nonlinear blocks, and the first free offset."""
    slots, off = {}, _WORK_HEADER
    for b in system.blocks:
        if not b.linear:
            slots[id(b)] = off
            off += b.size
    return slots, off


class CompilerUnavailable(SimulationError):
    """No working C compiler: the caller may fall back to the NumPy backend."""


# ================================================================== printing
class _CPrinter(C99CodePrinter):
    """sympy's C99 printer with our names, powers, integers and helpers.

    ``order="none"``: the terms of a sum and the factors of a product are
    printed in the order sympy stores them (its canonical, process-independent
    order) instead of being sorted again for every expression, which took
    about a quarter of ``generate_c`` (see :func:`_Namer.expr`).
    """

    def __init__(self, names: dict):
        super().__init__({"strict": True, "order": "none"})
        self.names = names

    # sympy rebuilds every expression to drop ``re()`` around UnevaluatedExpr
    # (``expr.replace``: an eighth of the printing time); our expressions
    # hold no ``re()`` unless the model writes one
    def _handle_UnevaluatedExpr(self, expr):  # noqa: N802 (sympy API)
        return super()._handle_UnevaluatedExpr(expr) if expr.has(sp.re) else expr

    def _print_Symbol(self, expr):  # noqa: N802 (sympy API)
        try:
            return self.names[expr]
        except KeyError:
            raise SimulationError(f"internal error: no value for '{expr}' in generated C") from None

    # Every power is printed inside its own brackets: the fast forms ``b*b``
    # and ``1.0/b`` are products and quotients, not powers, so ``a/b**2``
    # must become ``a/(b*b)`` and never ``a/b*b`` (which means ``(a/b)*b``).
    def _print_Pow(self, expr, rational=False):  # noqa: N802
        b, e = expr.as_base_exp()
        if e == 2:
            s = self.parenthesize(b, PRECEDENCE["Pow"])
            return f"({s}*{s})"
        if e == -1:
            return f"(1.0/{self.parenthesize(b, PRECEDENCE['Pow'])})"
        return f"({super()._print_Pow(expr)})"

    # the double nearest to the Float, in the fewest digits that give it back
    # (sympy writes 17 digits through evalf: a tenth of the printing time)
    def _print_Float(self, expr):  # noqa: N802
        return _c_double(float(expr))

    def _print_Integer(self, expr):  # noqa: N802
        # as a double: int/int would truncate, and a long literal would overflow
        v = int(expr)
        if abs(v) < 2 ** 53:
            return f"{v}.0"
        try:
            return _c_double(float(v))
        except OverflowError:
            return "INFINITY" if v > 0 else "-INFINITY"

    # sign and Heaviside are helpers of the generated file (bg__sign, bg__step),
    # so their argument is written and evaluated once and the value is a double
    # (sympy's sign is an int expression: sign(x)/sign(y) would divide ints).
    def _print_sign(self, expr):  # noqa: N802
        return f"bg__sign({self._print(expr.args[0])})"

    # every value is a double: sympy prints abs() (int abs, implicitly declared:
    # garbage from a double argument) when its argument `is_integer`, e.g.
    # Piecewise((3, c), (-3, True)) or sign(x).
    def _print_Abs(self, expr):  # noqa: N802
        return f"fabs({self._print(expr.args[0])})"

    def _print_DiracDelta(self, expr):  # noqa: N802
        # the derivative of sign, Heaviside, abs, min, max: 0 away from the kink
        return "0.0"

    # sympy prints Heaviside and ITE by rewriting them as Piecewise, which
    # simplifies the conditions: seconds per expression.
    def _print_Heaviside(self, expr):  # noqa: N802
        h0 = expr.args[1] if len(expr.args) > 1 else sp.S.Half
        return f"bg__step({self._print(expr.args[0])}, {self._print(h0)})"

    def _print_ITE(self, expr):  # noqa: N802
        c, a, b = (self._print(x) for x in expr.args)
        return f"(({c}) ? ({a}) : ({b}))"

    def _print_BooleanTrue(self, expr):  # noqa: N802: C99 has no `true` without <stdbool.h>
        return "1"

    def _print_BooleanFalse(self, expr):  # noqa: N802
        return "0"


class _Namer:
    """Symbols -> C names: t, x[k], u[k], p[k] and locals v0, v1, ..."""

    def __init__(self, layout: Layout):
        self.names: dict = {}
        for s, (arr, k) in layout.sources().items():
            self.names[s] = "t" if k is None else f"{arr}[{k}]"
        self.count = 0
        self.printer = _CPrinter(self.names)

    def new(self, sym: sp.Symbol) -> str:
        if sym not in self.names:
            self.names[sym] = f"v{self.count}"
            self.count += 1
        return self.names[sym]

    def fresh(self, sym: sp.Symbol) -> str:
        """A new local for ``sym`` even if it has one (a block's second pass)."""
        self.names[sym] = name = f"v{self.count}"
        self.count += 1
        return name

    def expr(self, e) -> str:
        try:
            return self.printer.doprint(sp.sympify(e))
        except NotImplementedError as err:  # PrintMethodNotImplementedError
            first = str(err).splitlines()[0]
            raise SimulationError(f"cannot write '{e}' as C: {first}") from None


def _c_string(s: str) -> str:
    """A C string literal that holds exactly ``s`` (UTF-8), whatever ``s`` is.

    Backslash, quote and ``?`` are escaped (``\\?`` keeps ``??/`` and the other
    trigraphs of ``-std=c99`` from forming); everything outside printable
    ASCII is written as three-digit octal escapes, which cannot run on into
    the next character as hex escapes do.
    """
    out = []
    for ch in s:
        if ch in '\\"?':
            out.append("\\" + ch)
        elif 32 <= ord(ch) < 127:
            out.append(ch)
        else:
            out.extend(f"\\{b:03o}" for b in ch.encode("utf-8", "surrogatepass"))
    return '"' + "".join(out) + '"'


def _c_double(v: float) -> str:
    v = float(v)
    if math.isnan(v):
        return "NAN"
    if math.isinf(v):
        return "INFINITY" if v > 0 else "-INFINITY"
    return repr(v)


def _comment(text: str, limit: int = 200) -> str:
    """Text safe inside a C ``/* */`` comment: only characters that cannot end it,
    splice a line or form a trigraph (``*/``, ``??/``, a newline) are kept."""
    text = re.sub(r"[^A-Za-z0-9_.,:;()\[\] +=<>-]", "_", text)
    return text if len(text) <= limit else text[:limit] + "..."


class _Emitter:
    """Writes program steps as C statements."""

    def __init__(self, system: EquationSystem, nm: _Namer, lines: list, chunked: bool = False):
        self.nm = nm
        # chunked: every entry of `lines` is one item that a chunk boundary
        # may follow (a statement, or a whole braced block); linear blocks are
        # written flat, as single assignments at function scope (the dense
        # form, flat_linear_block, or the structured one, blocksolve.emit_c)
        self.lines = lines
        self.chunked = chunked
        self.block_id = {id(b): i + 1 for i, b in enumerate(system.blocks)}
        self.warm, self.base = _warm_slots(system)
        self.work = self.base  # doubles of work needed
        # statements to emit as soon as a symbol is known: results are stored
        # right away, so no value stays live to the end of a huge function
        self.sinks: dict = {}
        self.tangents = 0  # doubles of G (flat linear blocks' tangents), after V in work
        # symbols read after each step (by id of the step), for the structured solve's second pass
        self.later: dict = {}
        self.block_stats: dict = {}  # lines per part of the structured solves (benchmarks)

    def sink(self, sym, statement: str) -> None:
        self.sinks.setdefault(sym, []).append(statement)

    def flush(self, syms, ind: str = "    ") -> None:
        for s in syms:
            for stmt in self.sinks.pop(s, ()):
                self.lines.append(ind + stmt.format(self.nm.names[s]))

    def define(self, lhs: str, rhs: str, ind: str) -> None:
        self.lines.append(f"{ind}const double {lhs} = {rhs};")

    def declare(self, names: list, ind: str, zero: bool = False) -> None:
        init = " = 0.0" if zero else ""
        for k in range(0, len(names), 16):
            self.lines.append(f"{ind}double {', '.join(n + init for n in names[k:k + 16])};")

    def atomic(self, emit, *args) -> None:
        """Run ``emit(*args)``; in chunked mode its lines become one item (a braced block)."""
        if not self.chunked:
            emit(*args)
            return
        outer, self.lines = self.lines, []
        try:
            emit(*args)
        finally:
            item, self.lines = self.lines, outer
        if item:
            outer.append("\n".join(item))

    def matrices(self, n: int, per: int, ind: str, nl: bool = False) -> list[str]:
        """Declarations of `per` n*n matrices J<k>_ and vectors r_, piv_ (and the Newton memory nlm_)."""
        out = []
        extra = 4 * n + n * n if nl else 0
        if n <= STACK_BLOCK:
            for k in range(per):
                out.append(f"{ind}double J{k}_[{n * n}];")
            out.append(f"{ind}double r_[{n}];")
            if nl:
                out.append(f"{ind}double nlm_[{extra}];")
        else:
            base = self.base
            self.work = max(self.work, base + per * n * n + n + extra)
            for k in range(per):
                out.append(f"{ind}double *J{k}_ = work + {base + k * n * n};")
            out.append(f"{ind}double *r_ = work + {base + per * n * n};")
            if nl:
                out.append(f"{ind}double *nlm_ = work + {base + per * n * n + n};")
        out.append(f"{ind}int piv_[{n}];")
        return out

    def fill(self, b: Block, target: str, ind: str) -> None:
        n = b.size
        nm, L = self.nm, self.lines
        L.append(f"{ind}for (int i_ = 0; i_ < {n * n}; ++i_) {target}[i_] = 0.0;")
        for i, row in enumerate(b.jac_entries):
            for k in sorted(row):
                L.append(f"{ind}{target}[{i * n + k}] = {nm.expr(row[k])};")

    def solve(self, b: Block, mat: str, ind: str) -> None:
        bid = self.block_id[id(b)]
        self.lines.append(f"{ind}{{ int rc_ = bg_lu_solve({b.size}, {mat}, r_, piv_); "
                          f"if (rc_) BG__FAIL({bid}, rc_ == 2 ? {_NAN_MATRIX} : {_SINGULAR}); }}")

    def step(self, st, ind: str = "    ") -> None:
        if isinstance(st, Assign):
            if isinstance(st.expr, sp.Symbol) and st.expr in self.nm.names and st.symbol not in self.nm.names:
                # a copy: the symbol takes the value's name, no statement (the
                # assistant: 14.6 k of its 108 k lines)
                self.nm.names[st.symbol] = self.nm.names[st.expr]
            else:
                self.define(self.nm.new(st.symbol), self.nm.expr(st.expr), ind)
            self.flush([st.symbol], ind)
        elif isinstance(st, Block):
            plan = None
            if st.linear:
                plan = blocksolve.chunked_plan(st) if self.chunked else blocksolve.plan_for(st)
            if plan is not None:  # a large affine block: local tears, static sparse LU (issue 9)
                later = self.later.get(id(st))
                live = None if later is None else later | set(self.sinks)
                blocksolve.emit_c(self, plan, st, ind, _SINGULAR, _NAN_MATRIX, live)
            elif self.chunked and st.linear:
                self.flat_linear_block(st, ind)
            else:
                self.atomic(self.block, st, ind)
            self.flush(st.tears + [a.symbol for a in st.inner], ind)
        else:
            raise SimulationError(f"internal error: unknown program step {st!r}")

    def block(self, b: Block, ind: str) -> None:
        nm, L = self.nm, self.lines
        n = b.size
        bid = self.block_id[id(b)]
        kind = "linear" if b.linear else "nonlinear"
        L.append(f"{ind}/* block {bid}: {kind}, {n} tear(s); {_comment(', '.join(b.origins[:6]))} */")
        tn = [nm.new(tv) for tv in b.tears]
        self.declare(tn, ind, zero=True)
        self.declare([nm.new(a.symbol) for a in b.inner], ind)
        L.append(f"{ind}{{")
        ii = ind + "    "
        L.extend(self.matrices(n, 1, ii, nl=not b.linear))
        body = [f"{nm.names[a.symbol]} = {nm.expr(a.expr)};" for a in b.inner]
        res = [nm.expr(r) for r in b.residuals]
        if b.linear:
            # affine in the tears: one Newton step from zero is the exact solution
            for s in body:
                L.append(ii + s)
            for i, r in enumerate(res):
                L.append(f"{ii}r_[{i}] = {r};")
            self._newton_matrix(b, ii)
            self.solve(b, "J0_", ii)
            for k, x in enumerate(tn):
                L.append(f"{ii}{x} -= r_[{k}];")
        else:
            # robust Newton (bg_nl_* in bg_linalg.h), warm-started from the last solution
            warm = self.warm[id(b)]
            li = ii + "    "
            L.append(f"{ii}bg_nl s_;")
            L.append(f"{ii}bg_nl_init(&s_, {n}, nlm_, piv_, work + {warm});")
            L.append(f"{ii}for (;;) {{")
            for k, x in enumerate(tn):
                L.append(f"{li}{x} = s_.T[{k}];")
            for s in body:
                L.append(li + s)
            for i, r in enumerate(res):
                L.append(f"{li}r_[{i}] = {r};")
            L.append(f"{li}int a_ = bg_nl_residual(&s_, r_);")
            L.append(f"{li}if (a_ == BG_NL_JAC) {{")
            self._newton_matrix(b, li + "    ")
            L.append(f"{li}    a_ = bg_nl_jacobian(&s_, J0_, r_);")
            L.append(f"{li}}}")
            L.append(f"{li}if (a_ == BG_NL_DONE) break;")
            L.append(f"{li}if (a_ < 0) BG__FAIL({bid}, a_ == BG_NL_NOCONV ? {_NO_CONVERGENCE} : "
                     f"a_ == BG_NL_NAN ? {_NAN_MATRIX} : {_NL_FAILED});")
            L.append(f"{ii}}}")
            for k, x in enumerate(tn):
                L.append(f"{ii}{x} = s_.T[{k}]; work[{warm + k}] = {x};")
        for s in body:
            L.append(ii + s)
        L.append(f"{ind}}}")

    def flat_linear_block(self, b: Block, ind: str) -> None:
        """A linear block as single assignments at function scope, for chunked functions.

        The same operations in the same order as :meth:`block`: the inner
        variables at tears = 0 (a literal zero where the tear variable held
        0.0), the residuals and the Newton matrix in ``work``, the LU solve,
        tears ``0.0 - r``, and the inner variables again under new names.
        A block whose pattern is sparse enough (:meth:`_sparse_lu`: the
        56-DOF robot's) is solved by a static sparse LU instead, with the
        dense LU as its run-time fallback.
        Tangent locals get the block number as prefix (``b<id>g<i>_<k>``,
        ``b<id>pd<k>``) so that blocks do not clash without braces.
        """
        nm, L = self.nm, self.lines
        n = b.size
        bid = self.block_id[id(b)]
        jo = self.base
        ro = jo + n * n
        self.work = max(self.work, ro + n)
        L.append(f"{ind}/* block {bid}: linear, {n} tear(s); {_comment(', '.join(b.origins[:6]))} */")
        # each inner expression is printed once, with the tears as marks,
        # and written twice: at tears = 0 and, renamed, after the solve
        for k, tv in enumerate(b.tears):
            nm.names[tv] = f"@T{k}@"
        # an inner copy of a named value (not of a tear) takes that value's
        # name in both passes instead of a statement (first: None)
        first, texts = [], []
        for a in b.inner:
            if isinstance(a.expr, sp.Symbol) and a.expr in nm.names \
                    and not _TEAR_MARK.fullmatch(nm.names[a.expr]):
                first.append(None)
                texts.append(nm.names[a.expr])
                nm.names[a.symbol] = texts[-1]
            else:
                first.append(nm.fresh(a.symbol))
                texts.append(nm.expr(a.expr))
        for lhs, text in zip(first, texts):
            if lhs is not None:
                self.define(lhs, _TEAR_MARK.sub("0.0", text), ind)
        for tv in b.tears:
            nm.names[tv] = "0.0"
        for i, r in enumerate(b.residuals):
            L.append(f"{ind}work[{ro + i}] = {nm.expr(r)};")
        plan = self._sparse_plan(b)
        # the sparse LU reads the pattern's entries only: the others are zeroed
        # in its dense fallback, not on every call (the 56-DOF robot: 3,136
        # doubles, 6.3 k instructions a call)
        self._loop_tangents(b, ind, f"b{bid}", jo, zero=plan is None)
        sparse = None if plan is None else self._sparse_lu(b, ind, bid, jo, ro, plan)
        if sparse is None:
            L.append(f"{ind}{{ int piv_[{n}]; int rc_ = bg_lu_solve({n}, work + {jo}, work + {ro}, piv_); "
                     f"if (rc_) BG__FAIL({bid}, rc_ == 2 ? {_NAN_MATRIX} : {_SINGULAR}); }}")
        tears = []
        for k, tv in enumerate(b.tears):
            tears.append(nm.fresh(tv))
            if sparse is None:
                self.define(tears[-1], f"0.0 - work[{ro + k}]", ind)
            else:
                xs, ok = sparse
                self.define(tears[-1], f"{ok} != 0.0 ? 0.0 - {xs[k]} : 0.0 - work[{ro + k}]", ind)
        second: dict = {}

        def again(m):
            return tears[int(m.group(1))] if m.group(1) is not None else second.get(m.group(0), m.group(0))

        for old, text, a in zip(first, texts, b.inner):
            if old is None:
                nm.names[a.symbol] = _AGAIN.sub(again, text)
            else:
                second[old] = nm.fresh(a.symbol)
                self.define(second[old], _AGAIN.sub(again, text), ind)

    def _sparse_plan(self, b: Block) -> tuple | None:
        """The static elimination of :meth:`_sparse_lu` for block ``b``: (steps, flops, dense flops), or None."""
        n = b.size
        masks = list(b.res_masks)
        if not SPARSE_LU or n < SPARSE_LU_MIN or n > SPARSE_LU_MAX:
            return None
        if not all((masks[i] >> i) & 1 for i in range(n)):
            return None
        got = blocksolve.elimination(masks)
        if got is None:
            return None
        steps, flops = got
        dense = sum(m * (2 * m + 3) + 2 * m + 1 for m in range(n))
        if flops >= SPARSE_LU_GAIN * dense or any(p != k for p, k, _b, _r in steps):
            return None
        return steps, flops, dense

    def _sparse_lu(self, b: Block, ind: str, bid: int, jo: int, ro: int, plan: tuple) -> tuple[list[str], str]:
        """The LU of a flat linear block's Newton matrix over its static nonzeros (issue 9).

        Used when :data:`SPARSE_LU` is on, the block has at least
        :data:`SPARSE_LU_MIN` tears, every row holds its own column, and the
        static order of :func:`blocksolve.elimination` (least fill, diagonal
        pivots) costs below :data:`SPARSE_LU_GAIN` of the dense LU's flops.  A
        mechanism's block over the joint accelerations is the joint-space
        inertia matrix up to sign, symmetric positive definite with the tree's
        pattern: leaves first there is no fill-in and no diagonal pivot
        vanishes (the 56-DOF robot: 14.8 k flops against 122 k).  The matrix
        ``work[jo..]`` (row-major) and the residuals ``work[ro..]`` are read,
        not changed; the elimination is written as ``const double`` locals
        ``b<id>_s<kind><n>`` (a chunk boundary may fall anywhere in it).  Each
        pivot must be finite and at least :data:`SPARSE_LU_PIVOT` times the
        largest diagonal magnitude, each multiplier at most
        :data:`SPARSE_LU_MULTIPLIER` in magnitude, and each solution entry finite, or the
        same matrix is solved by the dense ``bg_lu_solve`` (partial pivoting)
        instead, so that no block the dense solve accepts is refused.  Returns
        the solution's names by tear (the tears are minus those) and the name
        of the flag (nonzero: the sparse solution holds; zero: take
        ``work[ro..]``).
        """
        n = b.size
        masks = list(b.res_masks)
        steps, flops, dense = plan
        L = self.lines
        pre = f"b{bid}_s"
        count = [0]

        def new(kind: str, rhs: str) -> str:
            count[0] += 1
            name = f"{pre}{kind}{count[0]}"
            self.define(name, rhs, ind)
            return name

        L.append(f"{ind}/* block {bid}: static sparse LU, diagonal pivots ({flops} flops, dense {dense}); "
                 f"dense LU when a pivot is tiny, a multiplier large or a value not finite */")
        cur = {(i, k): f"work[{jo + i * n + k}]" for i in range(n) for k in range(n) if (masks[i] >> k) & 1}
        rhs = {i: f"work[{ro + i}]" for i in range(n)}
        diag = [cur[(i, i)] for i in range(n)]
        scale = None
        for j in range(0, n, 8):
            part = [f"fabs({d})" for d in diag[j:j + 8]]
            if scale is not None:
                part.insert(0, scale)
            text = part[0]
            for q in part[1:]:
                text = f"fmax({text}, {q})"
            scale = new("sc", text)
        small = "HUGE_VAL" if SPARSE_LU_FORCE_FALLBACK else new("th", f"{SPARSE_LU_PIVOT!r}*{scale}")
        flag = [None]
        pending: list[str] = []

        def fold(last: bool = False) -> None:
            while pending and (last or len(pending) >= 16):
                part, pending[:] = pending[:16], pending[16:]
                conds = " && ".join(part)
                flag[0] = new("ok", f"{flag[0]} != 0.0 && {conds}" if flag[0] else conds)

        inv = {}
        for p, k, below, right in steps:
            piv = cur[(p, k)]
            pending.append(f"fabs({piv}) >= {small} && fabs({piv}) < HUGE_VAL")
            inv[k] = new("ip", f"1.0/{piv}")
            for i in below:
                a_ik = cur.get((i, k))
                if a_ik is None:
                    continue
                lik = new("l", f"{a_ik}*{inv[k]}")
                pending.append(f"fabs({lik}) <= {SPARSE_LU_MULTIPLIER!r}")
                for j in right:
                    a_kj = cur.get((p, j))
                    if a_kj is None:
                        continue
                    old = cur.get((i, j))
                    cur[(i, j)] = new("u", f"{old} - {lik}*{a_kj}" if old is not None else f"-({lik}*{a_kj})")
                rhs[i] = new("b", f"{rhs[i]} - {lik}*{rhs[p]}")
            fold()
        x: dict = {}
        for p, k, below, right in reversed(steps):
            terms = "".join(f" - {cur[(p, j)]}*{x[j]}" for j in right if (p, j) in cur)
            x[k] = new("x", f"({rhs[p]}{terms})*{inv[k]}")
            pending.append(f"fabs({x[k]}) < HUGE_VAL")
            fold()
        fold(last=True)
        # the entries outside the pattern were never written (zero=False in _loop_tangents)
        words = -(-n // 64)
        rows = ", ".join(f"{(masks[i] >> (64 * w)) & (2 ** 64 - 1)}ULL" for i in range(n) for w in range(words))
        L.append(f"{ind}if ({flag[0]} == 0.0) {{ static const unsigned long long S_[{n * words}] = {{{rows}}}; "
                 f"for (int i_ = 0; i_ < {n}; ++i_) for (int k_ = 0; k_ < {n}; ++k_) "
                 f"if (!((S_[i_*{words} + k_/64] >> (k_ % 64)) & 1ULL)) work[{jo} + i_*{n} + k_] = 0.0; "
                 f"int piv_[{n}]; int rc_ = bg_lu_solve({n}, work + {jo}, "
                 f"work + {ro}, piv_); if (rc_) BG__FAIL({bid}, rc_ == 2 ? {_NAN_MATRIX} : {_SINGULAR}); }}")
        return [x[k] for k in range(n)], flag[0]

    def _loop_tangents(self, b: Block, ind: str, prefix: str, jo: int, zero: bool = True) -> None:
        """The Newton matrix of a linear block into ``work[jo..]``: :func:`emit_tangents` with loops.

        The same sums of the same terms in the same order, so the same
        numbers: tangent k of inner variable i, ``_g<i>_<k>`` there, is
        ``G[base_i + q]`` here, where q is the position of tear k in an order
        that makes each variable's dependence on the tears a few runs of
        positions (:func:`_tangent_order`: the tree of the Newton matrix's
        pattern in depth-first order, tears sorted by how many inner variables
        depend on them within a node).  Positions
        with the same terms are written by one loop.  ``G`` (``$bg-tangents``)
        follows ``V`` in ``work``.  ``zero``: the whole matrix is zeroed first;
        otherwise only the entries of its pattern (``res_masks``) are written,
        those without terms as 0.0, and the rest is left as it was.
        """
        nm, L, n = self.nm, self.lines, b.size
        masks = b.masks
        local = {a.symbol: i for i, a in enumerate(b.inner)}
        tear_k = {tv: k for k, tv in enumerate(b.tears)}
        count = [0] * n
        for a in b.inner:
            m = masks[a.symbol]
            for k in range(n):
                if (m >> k) & 1:
                    count[k] += 1
        order = _tangent_order(list(b.res_masks), count)  # position -> tear
        pos = [0] * n
        for q, k in enumerate(order):
            pos[k] = q
        base: dict = {}  # inner index -> offset of its tangent at position 0 (G index = base + q)
        pd = [0]
        # G storage is reused: a tangent's doubles are free once the last inner
        # variable that reads it is written (those the residuals read are kept)
        last: dict = {}
        for j, parts in enumerate(b.partials):
            for x, _ in parts:
                if x in local:
                    last[local[x]] = j
        for parts in b.res_partials:
            for x, _ in parts:
                if x in local:
                    last[local[x]] = len(b.inner)
        # a copy ``a = c*b`` of an inner variable b, c = +-2^k, has c times b's
        # tangents: its readers read b's doubles with c folded into their
        # factor (exact: scaling by a power of two commutes with rounding),
        # and b's doubles stay live until the last reader of any of its copies
        same: dict = {}  # inner index -> inner index whose tangents it shares
        scale: dict = {}  # inner index -> c of its tangents = c * the shared ones
        for i, (a, parts) in enumerate(zip(b.inner, b.partials)):
            if len(parts) == 1 and parts[0][0] in local and _power_of_two(parts[0][1]) \
                    and masks[a.symbol] == masks[parts[0][0]]:
                j = local[parts[0][0]]
                same[i] = same.get(j, j)
                scale[i] = scale.get(j, 1.0) * float(parts[0][1])
        for i in sorted(same):
            r = same[i]
            last[r] = max(last.get(r, r), last.get(i, i))
        # a copy ``a = c*b`` by any other factor c (a number or a value) that
        # one term ``d*a`` reads is not stored either: that term reads
        # ``d*(c*G_b)``, the same products in the same order as ``d*G_a`` with
        # ``G_a = c*G_b``, so the same bits (the 56-DOF robot: 683 copies by
        # link inertias and 196 by values, 11.3 k of its 34 k tangent
        # doubles); chains of them nest
        readers: dict = {}
        for parts in list(b.partials) + list(b.res_partials):
            for x, _ in parts:
                if x in local:
                    readers[local[x]] = readers.get(local[x], 0) + 1
        roots = set(same.values())
        nest: dict = {}  # inner index -> (index whose doubles its reader reads, factor texts innermost first)
        for i, (a, parts) in enumerate(zip(b.inner, b.partials)):
            if i in same or i in roots or readers.get(i) != 1 or len(parts) != 1:
                continue
            x, c = parts[0]
            if x not in local or c == 0 or masks[a.symbol] != masks[x] or not masks[x]:
                continue
            j = local[x]
            if c.is_Number:
                text = nm.expr(c)
            else:  # a factor computed at run time, once, as for a stored copy
                pd[0] += 1
                text = f"{prefix}pd{pd[0]}"
                self.define(text, nm.expr(c), ind)
            if j in nest:
                src, fs = nest[j][0], nest[j][1] + [text]
            elif j in same:  # G_j = s*G_r, s = +-2^k: c*(s*g) is (c*s)*g exactly
                src = same[j]
                fs = [_c_double(float(c) * scale[j]) if c.is_Number else f"{_c_double(scale[j])}*{text}"]
            else:
                src, fs = j, [text]
            nest[i] = (src, fs)
            last[src] = max(last.get(src, src), last.get(i, i))
        free: dict = {}  # size -> offsets
        expiring: dict = {}  # inner index j -> (offset, size) of tangents last read by j
        top = 0

        def positions(m: int) -> list[int]:
            return sorted(pos[k] for k in range(n) if (m >> k) & 1)

        def partials(parts) -> list:
            out = []
            for a, d in parts:
                c = scale.get(local.get(a), 1.0)
                if d.is_Number:
                    out.append((a, nm.expr(d) if c == 1.0 else _c_double(float(d) * c)))
                else:
                    pd[0] += 1
                    name = f"{prefix}pd{pd[0]}"
                    self.define(name, nm.expr(d), ind)
                    out.append((a, name if c == 1.0 else f"({_c_double(c)}*{name})"))
            return out

        def active(pn, q: int) -> tuple:
            k = order[q]
            sig = []
            for j, (x, _) in enumerate(pn):
                t = tear_k.get(x)
                if t is not None:
                    if t == k:
                        sig.append(j)
                elif (masks.get(x, 0) >> k) & 1:
                    sig.append(j)
            return tuple(sig)

        def segments(pn, qs: list[int]):
            """Runs of consecutive positions with the same active terms: (start, end, terms)."""
            out = []
            for q in qs:
                sig = active(pn, q)
                if out and out[-1][1] == q and out[-1][2] == sig:
                    out[-1][1] = q + 1
                else:
                    out.append([q, q + 1, sig])
            return out

        def terms(pn, sig, q: str) -> str:
            parts = []
            for j in sig:
                x, d = pn[j]
                if x in tear_k:
                    parts.append(d)
                elif local[x] in nest:
                    src, fs = nest[local[x]]
                    text = f"G[{base[src]} + {q}]"
                    for f in fs:
                        text = f"(({f})*{text})"
                    parts.append(f"{d}*{text}")
                else:
                    parts.append(f"{d}*G[{base[local[x]]} + {q}]")
            return " + ".join(parts) if parts else "0.0"

        def write(lhs, pn, segs) -> None:
            for s0, s1, sig in segs:
                if s1 - s0 == 1:
                    L.append(f"{ind}{lhs(str(s0))} = {terms(pn, sig, str(s0))};")
                else:
                    L.append(f"{ind}for (int q_ = {s0}; q_ < {s1}; ++q_) {lhs('q_')} = {terms(pn, sig, 'q_')};")

        for i, (a, parts) in enumerate(zip(b.inner, b.partials)):
            for off, size in expiring.pop(i - 1, ()):
                free.setdefault(size, []).append(off)
            if i in same:
                if same[i] in base:
                    base[i] = base[same[i]]
                continue
            if i in nest:
                continue
            pn = partials(parts)
            qs = positions(masks[a.symbol])
            if not qs:
                continue
            size = qs[-1] - qs[0] + 1
            if free.get(size):
                off = free[size].pop()
            else:
                off, top = top, top + size
            base[i] = off - qs[0]
            write(lambda q, o=base[i]: f"G[{o} + {q}]", pn, segments(pn, qs))
            expiring.setdefault(last.get(i, i), []).append((off, size))
        self.tangents = max(self.tangents, top)
        if zero:
            L.append(f"{ind}for (int i_ = 0; i_ < {n * n}; ++i_) work[{jo} + i_] = 0.0;")
        table = "{" + ", ".join(str(k) for k in order) + "}"
        for r, (parts, mask) in enumerate(zip(b.res_partials, b.res_masks)):
            pn = partials(parts)
            # zero=False: every entry of the pattern is written, those without terms as 0.0
            segs = [sg for sg in segments(pn, positions(mask)) if sg[2] or not zero]
            for s0, s1, sig in segs:
                if s1 - s0 == 1:
                    L.append(f"{ind}work[{jo + r * n + order[s0]}] = {terms(pn, sig, str(s0))};")
                else:
                    L.append(f"{ind}{{ static const int P_[{n}] = {table}; for (int q_ = {s0}; q_ < {s1}; ++q_) "
                             f"work[{jo + r * n} + P_[q_]] = {terms(pn, sig, 'q_')}; }}")

    def _newton_matrix(self, b: Block, ind: str) -> None:
        """J0_ = d residuals / d tears, by forward-mode tangents (code size ~ structural nonzeros)."""
        L, n = self.lines, b.size
        rows = emit_tangents(b, self.nm.expr, lambda lhs, rhs: L.append(f"{ind}const double {lhs} = {rhs};"))
        L.append(f"{ind}for (int i_ = 0; i_ < {n * n}; ++i_) J0_[i_] = 0.0;")
        for i, row in enumerate(rows):
            for k, c in row:
                L.append(f"{ind}J0_[{i * n + k}] = {c};")

    def sensitivity(self, s: BlockSensitivity, ind: str) -> None:
        """Tear sensitivities: J dT/dz_c = -dr/dz_c for every column c."""
        if not s.columns:
            return
        nm, L = self.nm, self.lines
        b = s.block
        n = b.size
        self.declare([nm.new(s.tear_sens[k][c]) for c in s.columns for k in range(n)], ind)
        L.append(f"{ind}{{ /* sensitivities of block {self.block_id[id(b)]} */")
        ii = ind + "    "
        for a in ordered_jacobian(b):  # J at the solved point
            self.define(nm.new(a.symbol), nm.expr(a.expr), ii)
        for a in s.explicit:
            self.define(nm.new(a.symbol), nm.expr(a.expr), ii)
        L.extend(self.matrices(n, 2, ii))
        self.fill(b, "J0_", ii)
        for c in s.columns:
            L.append(f"{ii}for (int i_ = 0; i_ < {n * n}; ++i_) J1_[i_] = J0_[i_];")
            for i, row in enumerate(s.rhs):
                val = f"-({nm.expr(row[c])})" if c in row else "0.0"
                L.append(f"{ii}r_[{i}] = {val};")
            self.solve(b, "J1_", ii)
            for k in range(n):
                L.append(f"{ii}{nm.names[s.tear_sens[k][c]]} = r_[{k}];")
        L.append(f"{ind}}}")
        self.flush([s.tear_sens[k][c] for c in s.columns for k in range(n)], ind)


_HEAD = """\
/* Generated by bondgraph from model '{name}': do not edit.
 * Implements the contract of bg_model.h. */
#include <math.h>
#include "bg_model.h"
#include "bg_linalg.h"

{macros}
#if defined(__STDC_VERSION__) && __STDC_VERSION__ >= 199901L
#define BG__RESTRICT restrict
#else
#define BG__RESTRICT
#endif
#if defined(__GNUC__)
#define BG__NOINLINE __attribute__((noinline))
#else
#define BG__NOINLINE
#endif
#if defined(__GNUC__) && !defined(_WIN32)
#define BG__HIDDEN __attribute__((visibility("hidden")))
#else
#define BG__HIDDEN
#endif
static inline double bg__sign(double a) {{ return a > 0 ? 1.0 : (a < 0 ? -1.0 : 0.0); }}
static inline double bg__step(double a, double h0) {{ return a > 0 ? 1.0 : (a < 0 ? 0.0 : h0); }}
#define BG__FAIL(where, why) do {{ work[0] = (where); work[1] = (why); \\
    return (why) == {sing} ? BG_ERR_SINGULAR : BG_ERR_NAN; }} while (0)
""" + "/* " + "@bg-prelude-end */" + """

const int bg_nx = {nx}, bg_nu = {nu}, bg_ny = {ny}, bg_np = {np};
const int bg_work_size = {work};
const char *const bg_state_names[] = {{{states}}};
const char *const bg_input_names[] = {{{inputs}}};
const char *const bg_output_names[] = {{{outputs}}};
const char *const bg_param_names[] = {{{params}}};
const double bg_param_defaults[] = {{{pdef}}};
const double bg_input_defaults[] = {{{udef}}};
const double bg_state_initial[] = {{{x0}}};
"""

_SIG = ("(double t, const double *BG__RESTRICT x, const double *BG__RESTRICT u, const double *BG__RESTRICT p, "
        "{extra}double *BG__RESTRICT work)")


def _tangent_order(res_masks: list, count: list) -> list:
    """Positions of a linear block's tears in its tangent arrays (position -> tear), for few runs.

    Tears whose rows of the Newton matrix's pattern (with the diagonal) are
    the same form one node; a node's parent is the node with the smallest row
    that strictly contains its row.  On a mechanism the pattern is the tree's
    (a row: the joint's ancestors and its subtree), the nodes are the serial
    runs of joints, and this is the tree, which is walked depth first
    (children by their first tear); within a node tears go by decreasing
    ``count`` (how many inner variables depend on them), then by index.
    Then a variable's dependence (a path to the root and a subtree) is a few
    runs of positions, which :meth:`_Emitter._loop_tangents` writes as loops;
    sorting all tears by ``count`` alone interleaves equal branches (the
    56-DOF robot's two arms and eight fingers: 4.3 times as many runs).
    Positions only place values: each tangent is the same sum of the same
    terms in any order.  A dense pattern is one node: ``count`` order.
    """
    n = len(res_masks)
    nodes: dict = {}
    for k in range(n):
        nodes.setdefault(res_masks[k] | (1 << k), []).append(k)
    rows = list(nodes)
    size = {r: bin(r).count("1") for r in rows}
    kids: dict = {}
    for r in rows:
        up = None
        for o in rows:
            if o != r and o & r == r and (up is None or (size[o], min(nodes[o])) < (size[up], min(nodes[up]))):
                up = o
        kids.setdefault(up, []).append(r)
    order: list = []
    stack = sorted(kids.get(None, []), key=lambda r: min(nodes[r]), reverse=True)
    while stack:
        r = stack.pop()
        order.extend(sorted(nodes[r], key=lambda k: (-count[k], k)))
        stack.extend(sorted(kids.get(r, []), key=lambda o: min(nodes[o]), reverse=True))
    return order


def _macro_defines() -> str:
    """Fallback definitions of the math.h macros sympy's printer uses (not C99)."""
    seen = {}
    for value, name in get_math_macros().items():
        try:
            seen.setdefault(name, repr(float(value)))
        except TypeError:
            continue
    return "\n".join(f"#ifndef {n}\n#define {n} {v}\n#endif" for n, v in sorted(seen.items()))


def _names(items: list[str]) -> str:
    return ", ".join([_c_string(s) for s in items] + ["0"])


def _doubles(vals) -> str:
    vals = [_c_double(v) for v in vals]
    return ", ".join(vals) if vals else "0.0"


def _estimate(steps: list) -> int:
    """About how many C statements ``steps`` print (the size that decides splitting)."""
    n = 0
    for st in steps:
        if isinstance(st, Assign):
            n += 1
        elif isinstance(st, Block):
            n += 2 * len(st.inner) + sum(bin(m).count("1") for m in st.masks.values()) + st.size
        else:  # BlockSensitivity
            n += len(st.explicit) + st.block.size * (len(st.columns) + st.block.size)
    return n


def _chunk_setting() -> tuple[int | None, int]:
    """(threshold, lines per chunk): :data:`CHUNK_STEPS`/:data:`CHUNK_LINES`, or ``$BONDGRAPH_C_CHUNK``."""
    env = os.environ.get("BONDGRAPH_C_CHUNK", "").strip()
    if env:
        try:
            v = int(env)
        except ValueError:
            raise SimulationError(f"BONDGRAPH_C_CHUNK must be a whole number of lines, not {env!r}") from None
        return (None, CHUNK_LINES) if v <= 0 else (v, v)
    return CHUNK_STEPS, CHUNK_LINES


#: function-scope locals of chunked functions: program variables and the partials of flat blocks
#: (``b<block>_<kind><n>[_<k>]``: the locals of the structured solve, blocksolve.emit_c)
_LOCAL = re.compile(r"\b(?:v\d+|b\d+pd\d+|b\d+_[a-z]+\d+(?:_\d+)?)\b")
_TEAR_MARK = re.compile(r"@T\d+@")
_AGAIN = re.compile(r"@T(\d+)@|\bv\d+\b")
_C_COMMENT = re.compile(r"/\*.*?\*/", re.S)


def _function(system, layout, name: str, outs: tuple, steps: list, setup, voff: int) -> tuple[list[str], int]:
    """One contract function, split into chunk functions for big programs.

    Returns (C texts, work needed): the first text is the contract function
    itself (after the prototypes of its chunks), the others its chunk
    functions, one text each.
    """
    threshold, chunk_lines = _chunk_setting()
    chunked = threshold is not None and _estimate(steps) > threshold
    nm = _Namer(layout)
    em = _Emitter(system, nm, [], chunked)
    em.later = _later_reads(steps)
    head, tail = setup(em)
    for st in steps:
        if isinstance(st, BlockSensitivity):
            em.atomic(em.sensitivity, st, "    ")
        else:
            em.step(st)
    _check_flushed(em, name)
    looped = template.enabled(len(em.lines))  # by the program's own items
    em.lines = _hoist_trig(em.lines)
    em.lines, n_tw, _ = template.rewrite(em.lines) if looped else (em.lines, 0, None)
    sig = _SIG.format(extra="".join(f"double *BG__RESTRICT {o}, " for o in outs))
    prologue = "    (void)t; (void)x; (void)u; (void)p; (void)work;"
    if not chunked:
        body = [f"int {name}{sig}", "{", prologue] + head + em.lines + tail + ["    return BG_OK;", "}"]
        return ["\n".join(body).replace(template.BASE, str(em.work))], em.work + n_tw
    items, far = _far_to_memory(_drop_copies(em.lines), em.tangents, chunk_lines)
    em.tangents += far
    chunks, used = _split_items(items, chunk_lines)
    slots, loads, stores = _crossing(chunks, used)
    end = max(em.work, voff + len(slots) + em.tangents)
    chunks, trig = _shared_trig(chunks, end)
    end += len(trig)
    csig = sig
    args = ", ".join(("t", "x", "u", "p") + outs + ("work",))
    protos, parts = [], []
    for i, items in enumerate(chunks):
        fn = f"bg__{name[3:]}_{i}"
        protos.append(f"BG__HIDDEN int {fn}{csig};")
        text = [f"BG__HIDDEN int {fn}{csig}", "{",
                prologue + f" double *V = work + {voff}; (void)V; double *G = V + {len(slots)}; (void)G;"]
        items, direct = _plumb(items, loads[i], stores[i], slots)
        text += [f"    const double {v} = V[{slots[v]}];" for v in loads[i] if v not in direct]
        text += items
        text += [f"    V[{slots[v]}] = {v};" for v in stores[i] if v not in direct]
        text += ["    return BG_OK;", "}"]
        parts.append("\n".join(text))
    main = protos + [f"int {name}{sig}", "{", prologue] + head + trig + ["    int rc_;"]
    main += [f"    if ((rc_ = bg__{name[3:]}_{i}({args}))) return rc_;" for i in range(len(chunks))]
    main += tail + ["    return BG_OK;", "}"]
    return [t.replace(template.BASE, str(end)) for t in ["\n".join(main)] + parts], end + n_tw


_COPY = re.compile(r"(\s*)const double (\w+) = (\w+);")


def _drop_copies(items: list[str]) -> list[str]:
    """``items`` without the one-line copies ``const double a = b;`` of a ``const`` local b: a reads b.

    Such copies (the structured solve writes a few thousand on the chain
    N = 64) would otherwise be statements, and often a ``V`` store and load
    when a and b fall in different chunks.  Only copies whose source is
    defined by a one-statement ``const double`` item at function scope are
    dropped (it is written once, before, and visible to every later item).
    """
    const: set = set()
    for item in items:
        m = _CONST_DEF.match(item) if "\n" not in item else None
        if m and item.count(";") == 1 and _LOCAL.fullmatch(m.group(1)):
            const.add(m.group(1))
    alias: dict = {}

    def sub(m):
        return alias.get(m.group(0), m.group(0))

    out = []
    for item in items:
        m = _COPY.fullmatch(item) if "\n" not in item else None
        if m and _LOCAL.fullmatch(m.group(2)) and _LOCAL.fullmatch(m.group(3)):
            src = alias.get(m.group(3), m.group(3))
            if src in const:
                alias[m.group(2)] = src
                continue
        if alias and _LOCAL.search(item):
            if "/*" in item:  # names in comments stay
                parts = re.split(r"(/\*.*?\*/)", item, flags=re.S)
                item = "".join(q if q.startswith("/*") else _LOCAL.sub(sub, q) for q in parts)
            else:
                item = _LOCAL.sub(sub, item)
        out.append(item)
    return out


#: a sine or cosine of the inputs of a call (x, u, p, t and numbers, no brackets inside)
_TRIG = re.compile(r"\b(?:sin|cos)\((?:[xup]\[\d+\]|\bt\b|[0-9.eE]+|[ +\-*/])+\)")


def _hoist_trig(lines: list[str]) -> list[str]:
    """Each sin/cos of the call's inputs that the function writes more than once, as one local first.

    The same call on the same double gives the same bits, so the values do
    not change; the calls do (the 56-DOF robot's RHS: 370 sincos a call,
    each angle and each link's alpha in three or four products, before this).
    The locals ``b0_tr<k>`` (no block is number 0) go first, ahead of the
    template rewrite and the chunk split, which treat them as any local.
    """
    count: dict = {}
    for it in lines:
        if "sin(" in it or "cos(" in it:
            for call in _TRIG.findall(it):
                count[call] = count.get(call, 0) + 1
    shared = [c for c, k in count.items() if k > 1]  # first appearance: no hash order
    if not shared:
        return lines
    name = {c: f"b0_tr{k + 1}" for k, c in enumerate(shared)}

    def sub(m):
        return name.get(m.group(0), m.group(0))

    return [f"    const double {name[c]} = {c};" for c in shared] + \
        [_TRIG.sub(sub, it) if ("sin(" in it or "cos(" in it) else it for it in lines]


def _shared_trig(chunks: list, base: int) -> tuple[list, list[str]]:
    """Each sin/cos of the call's inputs that several chunks compute, computed once in ``work[base..]``.

    Returns the chunks reading ``work[base + k]`` instead, and the statements
    that fill those slots (for the contract function, before its first
    chunk).  The same call on the same double gives the same bits.
    """
    seen: dict = {}
    for i, items in enumerate(chunks):
        for call in dict.fromkeys(_TRIG.findall("\n".join(items))):  # first appearance: no hash order
            seen.setdefault(call, set()).add(i)
    shared = sorted((c for c, where in seen.items() if len(where) > 1), key=lambda c: min(seen[c]))
    if not shared:
        return chunks, []
    slot = {c: f"work[{base + k}]" for k, c in enumerate(shared)}

    def sub(m):
        return slot.get(m.group(0), m.group(0))

    out = [[_TRIG.sub(sub, it) if ("sin(" in it or "cos(" in it) else it for it in items] for items in chunks]
    return out, [f"    {slot[c]} = {c};" for c in shared]


def _plumb(items: list[str], loads: list, stores: list, slots: dict) -> tuple[list[str], set]:
    """One chunk's items with the crossing locals it mentions once written or read in ``V`` directly.

    A local that the chunk loads and reads once (not in a loop) is read as
    ``V[slot]`` there instead of being loaded into a local first; one that it
    stores and mentions only where it defines it (a one-statement item
    ``const double v = ...;``) is defined as ``V[slot] = ...;`` instead of
    being stored at the end.  The same double reaches the same reader, so the
    numbers keep their bits (``tests/test_c_plumbing.py``).  Returns the items
    and the locals so handled (they need no load or store line).
    """
    if not loads and not stores:
        return items, set()
    count: dict = {}
    where: dict = {}
    for j, item in enumerate(items):
        for v in _LOCAL.findall(_C_COMMENT.sub("", item) if "/*" in item else item):
            count[v] = count.get(v, 0) + 1
            where[v] = j
    sub = {}
    for v in loads:
        if count.get(v) == 1 and not re.search(r"\b(?:for|while|do)\b", items[where[v]]):
            sub[v] = f"V[{slots[v]}]"
    define = {}
    for v in stores:
        if count.get(v) == 1:
            item = items[where[v]]
            m = _CONST_DEF.match(item) if "\n" not in item else None
            if m and m.group(1) == v and item.count(";") == 1 and "/*" not in item:
                define[where[v]] = v
    if not sub and not define:
        return items, set()
    touched = {where[v] for v in sub} | set(define)

    def rename(m):
        return sub.get(m.group(0), m.group(0))

    out = list(items)
    for j in touched:
        item = items[j]
        if j in define:
            m = _CONST_DEF.match(item)
            ind = item[:len(item) - len(item.lstrip())]
            out[j] = f"{ind}V[{slots[define[j]]}] = {_LOCAL.sub(rename, item[m.end():])}"
        elif "/*" in item:  # names in comments stay
            parts = re.split(r"(/\*.*?\*/)", item, flags=re.S)
            out[j] = "".join(q if q.startswith("/*") else _LOCAL.sub(rename, q) for q in parts)
        else:
            out[j] = _LOCAL.sub(rename, item)
    return out, set(sub) | set(define.values())


def _reads(st) -> set:
    """Symbols that program step ``st`` reads (a superset is safe)."""
    if isinstance(st, Assign):
        return set(st.expr.free_symbols)
    if isinstance(st, Block):
        return blocksolve._reads(st)
    out = set(st.block.tears) | {a.symbol for a in st.block.inner}  # BlockSensitivity
    for a in st.explicit:
        out |= a.expr.free_symbols
    for row in st.rhs:
        for v in row.values():
            out |= sp.sympify(v).free_symbols
    return out


def _later_reads(steps: list) -> dict:
    """For each step solved by a structured plan (by id): the symbols that the steps after it read."""
    out: dict = {}
    acc: set = set()
    for st in reversed(steps):
        if isinstance(st, Block) and st.linear and blocksolve.plan_for(st) is not None:
            out[id(st)] = set(acc)
        acc |= _reads(st)
    return out


#: in a chunked function, a local read more than FAR_CHUNKS chunk lengths after its definition
#: lives in ``G`` (work) instead: it would cross chunk boundaries (a store to V and loads from it).
#: Chain N = 64 (structured solve): 0.2 chunk: 59.7 k lines, RHS 86-89 us (half the statements
#: in G); 0.6: 71.8 k, 67 us; 1: 76.0 k, 60-65 us; 3: 86.6 k, 78 us (under load, noisy)
FAR_CHUNKS = 1.0
_CONST_DEF = re.compile(r"\s*const double (\w+) = ")


def _far_to_memory(items: list[str], base: int, chunk_lines: int) -> tuple[list[str], int]:
    """``items`` with the function-scope locals read far from their definition moved to ``G[base..]``.

    Only ``const double`` locals defined by a one-line item qualify (each is
    written once, there); every mention elsewhere is a read.  Returns the
    items and the number of ``G`` slots used.
    """
    first: dict = {}
    last: dict = {}
    for i, item in enumerate(items):
        m = _CONST_DEF.match(item) if "\n" not in item else None
        rest = item
        if m:
            first.setdefault(m.group(1), i)
            rest = item[m.end():]
        for v in _LOCAL.findall(_C_COMMENT.sub("", rest) if "/*" in rest else rest):
            last[v] = i
    far: dict = {}
    for v, i in first.items():
        if last.get(v, i) - i > FAR_CHUNKS * chunk_lines:
            far[v] = f"G[{base + len(far)}]"
    if not far:
        return items, 0

    def sub(m):
        return far.get(m.group(0), m.group(0))

    out = []
    for item in items:
        m = _CONST_DEF.match(item) if "\n" not in item else None
        if m and m.group(1) in far:
            ind = item[:len(item) - len(item.lstrip())]
            out.append(f"{ind}{far[m.group(1)]} = {_LOCAL.sub(sub, item[m.end():])}")
        elif "/*" in item:  # names in comments stay
            parts = re.split(r"(/\*.*?\*/)", item, flags=re.S)
            out.append("".join(p if p.startswith("/*") else _LOCAL.sub(sub, p) for p in parts))
        else:
            out.append(_LOCAL.sub(sub, item))
    return out, len(far)


#: a chunk ends at the item boundary, among those that leave it between CUT_SLACK * chunk_lines
#: and chunk_lines lines, where the fewest locals are live (mentioned on both sides): each of
#: them costs a store to ``V`` and a load per later chunk that reads it (see :func:`_crossing`).
CUT_SLACK = 0.5


def _live_across(items: list[str]) -> tuple[list[int], list[set]]:
    """For each item boundary (after item i), how many locals are mentioned both before and after it;
    and the set of locals each item mentions."""
    mentions = [set(_LOCAL.findall(_C_COMMENT.sub("", it) if "/*" in it else it)) for it in items]
    first: dict = {}
    last: dict = {}
    for i, names in enumerate(mentions):
        for v in names:
            first.setdefault(v, i)
            last[v] = i
    delta = [0] * (len(items) + 1)
    for v, i in first.items():
        if last[v] > i:
            delta[i] += 1
            delta[last[v]] -= 1
    live, acc = [], 0
    for d in delta[:len(items)]:
        acc += d
        live.append(acc)
    return live, mentions


def _split_items(items: list[str], chunk_lines: int) -> tuple[list[list[str]], list[set]]:
    """Consecutive items grouped into chunks of at most ``chunk_lines`` lines (an item is never cut),
    each cut where the fewest locals cross (see :data:`CUT_SLACK`), and the set of locals each chunk
    mentions."""
    live, mentions = _live_across(items)
    sizes = [item.count("\n") + 1 for item in items]
    lo = max(1, int(CUT_SLACK * chunk_lines))
    bounds: list[int] = []  # chunk i is items[bounds[i-1]:bounds[i]]
    start, n = 0, len(items)
    while start < n:
        count, best, end = 0, None, start
        while end < n and (end == start or count + sizes[end] <= chunk_lines):
            count += sizes[end]
            end += 1
            if count >= lo and (best is None or live[end - 1] <= live[best - 1]):
                best = end
        if end >= n:
            best = n
        elif best is None:
            best = end
        bounds.append(best)
        start = best
    chunks, used, start = [], [], 0
    for b in bounds:
        chunks.append(items[start:b])
        used.append(set().union(*mentions[start:b]))
        start = b
    if not chunks:
        chunks, used = [[]], [set()]
    return chunks, used


def _crossing(chunks: list, used: list[set]) -> tuple[dict, list, list]:
    """Locals that cross chunks: their slot in ``V``, and per chunk the ones to load and to store.

    A local belongs to the first chunk that mentions it (its declaration; every
    write to it is in the item that declares it); a later chunk that mentions
    it loads it from its slot, which the owning chunk fills at its end.
    """
    def key(v):
        return (len(v), v)

    owner: dict = {}
    for i, names in enumerate(used):
        for v in names:
            owner.setdefault(v, i)
    slots: dict = {}
    loads: list = []
    for i, names in enumerate(used):
        mine = sorted((v for v in names if owner[v] < i), key=key)
        for v in mine:
            if v not in slots:
                slots[v] = len(slots)
        loads.append(mine)
    stores = [[] for _ in chunks]
    for v in sorted(slots, key=key):
        stores[owner[v]].append(v)
    return slots, loads, stores


def _check_flushed(em: _Emitter, where: str) -> None:
    if em.sinks:
        missing = ", ".join(sorted(str(s) for s in em.sinks)[:5])
        raise SimulationError(f"internal error: {where} never computes {missing}")


_FD_JACOBIAN = """int bg_jacobian(double t, const double *x, const double *u, const double *p,
                double *dfdx, double *dfdu, double *dydx, double *dydu, double *work)
{{
    /* central differences: this file was generated without the symbolic Jacobian */
    const int nx = {nx}, nu = {nu}, ny = {ny};
    double *xx = work + {w}, *uu = xx + nx + 1, *f1 = uu + nu + 1, *f2 = f1 + nx + 1;
    double *y1 = f2 + nx + 1, *y2 = y1 + ny + 1;
    int rc;
    for (int i = 0; i < nx; ++i) xx[i] = x[i];
    for (int i = 0; i < nu; ++i) uu[i] = u[i];
    for (int j = 0; j < nx + nu; ++j) {{
        double *z = j < nx ? &xx[j] : &uu[j - nx];
        const double z0 = *z, h = 1e-6 * (1.0 + fabs(z0));
        *z = z0 + h;
        if ((rc = bg_derivatives(t, xx, uu, p, f1, work))) {{ *z = z0; return rc; }}
        if ((rc = bg_outputs(t, xx, uu, p, y1, work))) {{ *z = z0; return rc; }}
        *z = z0 - h;
        if ((rc = bg_derivatives(t, xx, uu, p, f2, work))) {{ *z = z0; return rc; }}
        if ((rc = bg_outputs(t, xx, uu, p, y2, work))) {{ *z = z0; return rc; }}
        *z = z0;
        for (int i = 0; i < nx; ++i) {{
            double d = (f1[i] - f2[i]) / (2.0 * h);
            if (!isfinite(d)) return BG_ERR_NAN;
            if (j < nx) {{ if (dfdx) dfdx[i * nx + j] = d; }} else if (dfdu) dfdu[i * nu + j - nx] = d;
        }}
        for (int i = 0; i < ny; ++i) {{
            double d = (y1[i] - y2[i]) / (2.0 * h);
            if (!isfinite(d)) return BG_ERR_NAN;
            if (j < nx) {{ if (dydx) dydx[i * nx + j] = d; }} else if (dydu) dydu[i * nu + j - nx] = d;
        }}
    }}
    return BG_OK;
}}"""


_BATCH = """
/* n evaluations of bg_derivatives: t[i], x + i*nx, u + i*su, p + i*sp -> dx + i*nx
 * (su = 0 or sp = 0: one u or p shared by all).  Stops at the first failure:
 * returns its code and sets *failed to its index (-1 if none). */
int bg_derivatives_batch(int n, const double *t, const double *x, const double *u, int su,
                         const double *p, int sp, double *dx, double *work, int *failed)
{
    *failed = -1;
    for (int i_ = 0; i_ < n; ++i_) {
        int rc = bg_derivatives(t[i_], x + (long)i_ * bg_nx, u + (long)i_ * su,
                                p + (long)i_ * sp, dx + (long)i_ * bg_nx, work);
        if (rc) { *failed = i_; return rc; }
    }
    return BG_OK;
}
"""


_UNIT_MARK = "/* " + "@bg-unit */"
_PRELUDE_END = "/* " + "@bg-prelude-end */"


def _units(chunks: list[str]) -> str:
    """The chunk functions, grouped into units of about :data:`UNIT_LINES` lines, each after a unit mark.

    As one file the whole source is valid C (the marks are comments);
    :func:`split_units` cuts it into translation units to compile apart.
    """
    if not chunks:
        return ""
    total = sum(c.count("\n") + 1 for c in chunks)
    n_units = max(2, -(-total // UNIT_LINES))
    per = -(-total // n_units)
    out, count = [], per  # start a unit at the first chunk
    for c in chunks:
        if count >= per:
            out.append("\n" + _UNIT_MARK + "\n")
            count = 0
        out.append(c + "\n\n")
        count += c.count("\n") + 1
    return "".join(out)


def split_units(source: str) -> list[str]:
    """``source`` as translation units: the main one, then one per unit mark (each with the prelude).

    A source without unit marks is one unit, itself.
    """
    parts = source.split("\n" + _UNIT_MARK + "\n")
    if len(parts) == 1:
        return parts
    cut = parts[0].index(_PRELUDE_END) + len(_PRELUDE_END)
    prelude = parts[0][:cut] + "\n"
    return [parts[0]] + [prelude + p for p in parts[1:]]


def generate_c(system: EquationSystem, *, model_id: str = "model", jacobian: bool = True) -> str:
    """One self-contained C file defining every symbol of ``bg_model.h``.

    Parameters
    ----------
    system : EquationSystem
    model_id : str
        Written into the header comment (the symbols themselves are fixed by
        the contract, so one file per shared library or FMU binary).

    Returns
    -------
    str
        C99 source; include path must contain ``bondgraph/codegen``.
    """
    blocksolve.know_parameters(system)
    layout = Layout.of(system)
    nx, nu, ny = len(layout.states), len(layout.inputs), len(layout.outputs)
    # V, the crossing locals of chunked functions, follows the block matrices
    # (chunked functions keep every linear block's matrix in work)
    need = [2 * b.size * b.size + 5 * b.size for b in system.blocks]
    need += [blocksolve.work_need(pl) for pl in (blocksolve.plan_for(b) for b in system.blocks if b.linear) if pl]
    voff = _warm_slots(system)[1] + max(need, default=0)
    fns, chunks = [], []
    work = _WORK_HEADER

    # --- derivatives: every dx[k] is stored as soon as it is known
    def der_setup(em):
        for k, d in enumerate(layout.derivatives):
            em.sink(d, f"dx[{k}] = {{0}};")
        tail = [f"    for (int i_ = 0; i_ < {nx}; ++i_) if (!isfinite(dx[i_])) "
                f"BG__FAIL(i_, {_NAN_DERIVATIVE});"] if nx else []
        return [], tail

    # --- outputs
    def out_setup(em):
        for k, o in enumerate(layout.outputs):
            em.sink(o, f"y[{k}] = {{0}};")
        return [], []

    if not jacobian:
        for name, outs, steps, setup in (
                ("bg_derivatives", ("dx",), system.derivative_program(), der_setup),
                ("bg_outputs", ("y",), system.output_program(), out_setup)):
            texts, need = _function(system, layout, name, outs, steps, setup, voff)
            fns.append(texts[0])
            chunks.extend(texts[1:])
            work = max(work, need)
        fns.append(_FD_JACOBIAN.format(nx=nx, nu=nu, ny=ny, w=work))
        work += 3 * nx + nu + 2 * ny + 8
        return _HEAD.format(
            name=_comment(f"{system.name} ({model_id})"), macros=_macro_defines(), sing=_SINGULAR,
            nx=nx, nu=nu, ny=ny, np=len(layout.params), work=work,
            states=_names(system.state_names), inputs=_names(system.input_names),
            outputs=_names(system.output_names), params=_names(system.parameter_names),
            pdef=_doubles(v for _, _, v, _ in system.parameters),
            udef=_doubles(i[2] for i in system.inputs),
            x0=_doubles(system.initial_state()),
        ) + "\n" + "\n\n".join(fns) + "\n" + _BATCH + _units(chunks)

    # --- jacobian: zero the requested matrices, store every entry once it is known
    jp = jacobian_program(system)
    arrays = ("dfdx", "dfdu", "dydx", "dydu")
    sizes = {"dfdx": (nx, nx), "dfdu": (nx, nu), "dydx": (ny, nx), "dydu": (ny, nu)}
    computed = {a.symbol for a in jp.steps if isinstance(a, Assign)}
    for st in jp.steps:
        if isinstance(st, Block):
            computed |= set(st.tears) | {a.symbol for a in st.inner}
        elif isinstance(st, BlockSensitivity):
            computed |= {v for d in st.tear_sens for v in d.values()}

    def jac_setup(em):
        head, tail = [], []
        for arr in arrays:
            n = sizes[arr][0] * sizes[arr][1]
            if n:
                head.append(f"    if ({arr}) for (int i_ = 0; i_ < {n}; ++i_) {arr}[i_] = 0.0;")
                tail.append(f"    if ({arr}) for (int i_ = 0; i_ < {n}; ++i_) if (!isfinite({arr}[i_])) "
                            f"BG__FAIL(i_, {_NAN_JACOBIAN});")
        for rows, (ax, au) in ((jp.state_rows, arrays[:2]), (jp.output_rows, arrays[2:])):
            for i, row in enumerate(rows):
                for c in sorted(row):
                    arr, col = (ax, c) if c < nx else (au, c - nx)
                    stmt = f"if ({arr}) {arr}[{i * sizes[arr][1] + col}] = {{0}};"
                    v = row[c]
                    if v in computed:
                        em.sink(v, stmt)
                    else:  # a number, parameter, state or input
                        head.append("    " + stmt.format(em.nm.expr(v)))
        return head, tail

    for name, outs, steps, setup in (
            ("bg_derivatives", ("dx",), system.derivative_program(), der_setup),
            ("bg_outputs", ("y",), system.output_program(), out_setup),
            ("bg_jacobian", arrays, jp.steps, jac_setup)):
        texts, need = _function(system, layout, name, outs, steps, setup, voff)
        fns.append(texts[0])
        chunks.extend(texts[1:])
        work = max(work, need)

    head = _HEAD.format(
        name=_comment(f"{system.name} ({model_id})"), macros=_macro_defines(), sing=_SINGULAR,
        nx=nx, nu=nu, ny=ny, np=len(layout.params), work=work,
        states=_names(system.state_names), inputs=_names(system.input_names),
        outputs=_names(system.output_names), params=_names(system.parameter_names),
        pdef=_doubles(v for _, _, v, _ in system.parameters),
        udef=_doubles(i[2] for i in system.inputs),
        x0=_doubles(system.initial_state()),
    )
    return head + "\n" + "\n\n".join(fns) + "\n" + _BATCH + _units(chunks)


# ================================================================ compiling
# Compiled libraries live in the private cache folder of bondgraph.cache (or,
# when it is off or not private, in a mkdtemp folder of this process) under
# bg_<hash>.so, where the hash covers the source, the compiler command, the
# headers and the platform.  Each is loaded only after its HMAC checks
# (bondgraph.cache.verify_file): a planted, truncated or damaged library is
# rebuilt, never handed to dlopen.
def codegen_dir() -> Path:
    """The directory holding ``bg_model.h`` and ``bg_linalg.h``."""
    return Path(str(importlib.resources.files("bondgraph") / "codegen")).absolute()


_CACHE_NOTES: set[str] = set()


def _cache_dir() -> Path:
    """Where to build and look up libraries: the private cache folder or a private temporary one.

    When the configured folder cannot be used, one line on stderr (once per
    process and reason) says why.
    """
    from .. import cache

    folder, why = cache.cache_folder()
    if folder is not None:
        return folder
    if why is not None and why not in _CACHE_NOTES:
        _CACHE_NOTES.add(why)
        print(f"bondgraph: {why}; compiled models are not cached", file=sys.stderr)
    return cache.private_temp_dir()


#: Added to ``-O1`` for big programs (see :func:`optimisation_flags`).  On the
#: generated code, conditional constant propagation and the dominator
#: optimisations cost a quarter of gcc's -O1 time and gain nothing measurable
#: (their folds are made again by FRE and forward propagation); strict
#: aliasing (part of -O2; the generated code has no type punning) makes the
#: alias queries cheaper; loop vectorisation (part of -O2) turns the
#: element-wise loops of the tangent code, ``G[a + q_] = c*G[b + q_] + ...``,
#: into vector operations: the right-hand side of the chain N = 64 is then as
#: fast as at -O2.  None of them changes a result (no reassociation, no
#: contraction: the libraries give the same bits as -O2).
FAST_BUILD_FLAGS = ("-fno-tree-ccp", "-fno-tree-dominator-opts", "-fstrict-aliasing", "-ftree-loop-vectorize")


_GNU: dict[str, bool] = {}


def _is_gcc(cc: str) -> bool:
    """Whether ``cc`` is gcc itself (not clang or another compiler that defines ``__GNUC__``); cached."""
    if cc not in _GNU:
        try:
            out = subprocess.run([cc, "-dM", "-E", "-x", "c", os.devnull], capture_output=True, text=True,
                                 timeout=60).stdout
        except (OSError, subprocess.SubprocessError):
            out = ""
        _GNU[cc] = "__GNUC__" in out and not any(m in out for m in ("__clang__", "__INTEL_COMPILER", "__TINYC__"))
    return _GNU[cc]


def optimisation_flags(n_statements: int = 0, split_lines: int | None = None, cc: str | None = None) -> list[str]:
    """The optimisation flags for a program of ``n_statements`` (split: ``split_lines`` lines in all).

    * Small unsplit programs (up to :data:`BIG_PROGRAM` statements): ``-O2``.
    * Everything bigger, split or not: ``-O1`` and :data:`FAST_BUILD_FLAGS`
      (the latter only when the compiler ``cc``, by default ``$BONDGRAPH_CC``
      or :data:`CC`, is gcc: they are gcc's pass names).

    Measured with ``tests/benchmarks/bench_gcc.py`` (gcc 12.2, 2-core
    machine under load, the units compiled one after another, RHS: bare call
    of ``bg_derivatives``; docs/benchmarks.md, "gcc time (issue 9)"):

    ================================  ==========  =========  ==============
    model, flags                      gcc CPU     RHS        before
    ================================  ==========  =========  ==============
    mobile_manipulator.bg 23.6 k l.   3.7 s       10.6 us    -O2: 6.7 s, 11.1 us
    chain N = 64, 46.7 k lines        9.9 s       243 us     -O1: 10.2 s, 420 us
    ================================  ==========  =========  ==============

    (-O2 on the chain: 18.8 s, 231 us.)  Other builds of the generated C
    (the FMU export) can call this function to use the same flags.
    """
    if split_lines is None and n_statements <= BIG_PROGRAM:
        return ["-O2"]
    cc = cc or os.environ.get("BONDGRAPH_CC") or CC
    return ["-O1", *FAST_BUILD_FLAGS] if _is_gcc(cc) else ["-O1"]


def compiler_command(n_statements: int = 0, split_lines: int | None = None) -> list[str]:
    """The compiler and its flags (without file names).

    ``split_lines``: the source is split into translation units of bounded
    functions (this many lines in all), whose compile time is linear in the
    size.  The optimisation flags are those of :func:`optimisation_flags`.
    """
    cc = os.environ.get("BONDGRAPH_CC") or CC
    # an undeclared function (the integer abs() sympy once printed for a
    # double) is an error, never a silent implicit declaration
    return [cc, "-shared", "-fPIC", *optimisation_flags(n_statements, split_lines, cc), "-std=c99",
            "-Werror=implicit-function-declaration", f"-I{codegen_dir()}"]


#: A program that uses what generated code uses (the two headers and libm):
#: if it does not compile either, the toolchain is broken, not our C.
_PROBE = """#include <math.h>
#include "bg_model.h"
#include "bg_linalg.h"
double bg_probe(double x) { return sqrt(fabs(x)) + (double)BG_OK; }
"""
_PROBES: dict[tuple[str, ...], str | None] = {}


def _tail(text: str, lines: int = 12, chars: int = 2000) -> str:
    text = "\n".join(text.strip().splitlines()[-lines:])
    return text[-chars:]


def _toolchain_problem(cmd: list[str]) -> str | None:
    """The compiler's message if it fails on :data:`_PROBE` too (None: it works); cached per process."""
    key = tuple(cmd)
    if key in _PROBES:
        return _PROBES[key]
    from .. import cache

    folder = Path(tempfile.mkdtemp(prefix="probe-", dir=cache.private_temp_dir()))
    src = folder / "probe.c"
    src.write_text(_PROBE, encoding="utf-8")
    try:
        proc = subprocess.run(cmd + ["-o", str(folder / "probe.so"), str(src), "-lm"],
                              capture_output=True, text=True, timeout=120)
        problem = None if proc.returncode == 0 else (
            _tail(proc.stderr or proc.stdout) or f"exit status {proc.returncode}")
    except (OSError, subprocess.TimeoutExpired) as e:
        problem = str(e)
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    _PROBES[key] = problem
    return problem


def _library_path(source: str, cmd: list[str]) -> Path:
    headers = "".join((codegen_dir() / h).read_text(encoding="utf-8") for h in ("bg_model.h", "bg_linalg.h"))
    key = hashlib.sha256("\0".join([source, " ".join(cmd), headers, sys.platform]).encode()).hexdigest()[:20]
    return _cache_dir() / f"bg_{key}.so"


def _compile(source: str, n_statements: int, progress: Callable[[str], None] | None) -> Path:
    """The path of a verified library built from ``source``: from the cache, or compiled now.

    Raises
    ------
    CompilerUnavailable
        The compiler is missing, cannot be run, or fails on a trivial program
        as well (a broken toolchain: its message is included).
    SimulationError
        The compiler works but rejects the generated C (an internal error).
    """
    from .. import cache

    split = len(split_units(source)) > 1
    cmd = compiler_command(n_statements, source.count("\n") if split else None)
    so = _library_path(source, cmd)
    if cache.verify_file(so):
        return so
    if shutil.which(cmd[0]) is None:
        raise CompilerUnavailable(f"C compiler '{cmd[0]}' not found (set BONDGRAPH_CC to another one)")
    if progress is not None:
        progress(f"compiling C model ({source.count(chr(10))} lines) with {cmd[0]}")
    t0 = time.perf_counter()
    try:
        _build(source, cmd, so)
    except OSError as e:  # the cache folder is full, or changed under us: build privately
        first, so = so, cache.private_temp_dir() / so.name
        if so.parent == first.parent:
            raise SimulationError(f"cannot build the C model in {so.parent}: {e}") from None
        try:
            _build(source, cmd, so)
        except OSError as e2:
            raise SimulationError(f"cannot build the C model in {so.parent}: {e2}") from None
    if progress is not None:
        progress(f"compiled in {time.perf_counter() - t0:.2f} s")
    return so


def _jobs() -> int:
    """Compiler processes to run at once: ``$BONDGRAPH_C_JOBS``, else the CPUs this process may use."""
    env = os.environ.get("BONDGRAPH_C_JOBS", "").strip()
    if env.isdigit() and int(env) > 0:
        return int(env)
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def _run_all(commands: list[list[str]], cwd: Path) -> list[subprocess.CompletedProcess]:
    """Run the compiler commands in ``cwd``, at most :func:`_jobs` at a time; their results in order.

    Each one's messages go to a file (no pipe to fill); after the first
    failure no new command starts, the running ones still finish.
    """
    results: list = [None] * len(commands)
    running: dict = {}
    todo = list(enumerate(commands))
    failed = False
    try:
        while running or (todo and not failed):
            while todo and not failed and len(running) < _jobs():
                i, c = todo.pop(0)
                log = open(cwd / f".cc{i}.log", "w+", encoding="utf-8")
                running[i] = (subprocess.Popen(c, cwd=cwd, stdout=log, stderr=subprocess.STDOUT), log)
            finished = [i for i, (proc, _) in running.items() if proc.poll() is not None]
            if not finished:
                time.sleep(0.005)
                continue
            for i in finished:
                proc, log = running.pop(i)
                log.seek(0)
                text = log.read()
                log.close()
                results[i] = subprocess.CompletedProcess(proc.args, proc.returncode, "", text)
                failed = failed or proc.returncode != 0
    finally:
        for proc, log in running.values():
            proc.kill()
            proc.wait()
            log.close()
    return [r for r in results if r is not None]


def _build(source: str, cmd: list[str], so: Path) -> None:
    """Compile ``source`` into ``so`` and sign it (see :func:`_compile`); file-system errors raise OSError.

    A source with unit marks (:func:`split_units`) is compiled unit by unit
    (``-c``, in parallel) and linked; otherwise in one compiler call.
    """
    from .. import cache

    # build in a private subfolder under the final names (so the output does
    # not depend on a temporary name), then move the library into place
    build = Path(tempfile.mkdtemp(prefix=".build-", dir=so.parent))
    try:
        c_file, built = build / so.with_suffix(".c").name, build / so.name
        units = split_units(source)
        if len(units) == 1:
            c_file.write_text(source, encoding="utf-8")
            commands = [cmd + ["-o", built.name, c_file.name, "-lm"]]
        else:
            c_file.write_text(source, encoding="utf-8")  # kept if the build fails
            objects, commands = [], []
            for k, text in enumerate(units):
                unit = build / f"{so.stem}_{k}.c"
                unit.write_text(text, encoding="utf-8")
                objects.append(unit.with_suffix(".o").name)
                commands.append(cmd + ["-c", "-o", objects[-1], unit.name])
        try:
            results = _run_all(commands, build)
            if len(units) > 1 and all(r.returncode == 0 for r in results):
                results.append(subprocess.run(cmd + ["-o", built.name] + objects + ["-lm"], cwd=build,
                                              capture_output=True, text=True))
        except OSError as e:  # missing, not executable, ...
            raise CompilerUnavailable(f"cannot run C compiler '{cmd[0]}': {e}") from None
        proc = next((r for r in results if r.returncode != 0), results[-1])
        if proc.returncode != 0 or not built.is_file():
            message = _tail(proc.stderr or proc.stdout) or f"exit status {proc.returncode}"
            if _toolchain_problem(cmd) is not None:
                raise CompilerUnavailable(
                    f"C compiler '{cmd[0]}' fails even on a trivial program:\n{message}")
            kept = so.with_suffix(".c")
            os.replace(c_file, kept)
            raise SimulationError(
                f"internal error: the generated C does not compile ({' '.join(cmd)}; source kept in {kept}):\n"
                + proc.stderr[-4000:])
        cache.sign_file(built, so)
    finally:
        shutil.rmtree(build, ignore_errors=True)


_dbl_p = ctypes.c_void_p


class CModel:
    """A model compiled to a shared library.

    ``derivatives(t, x, u, p) -> dx`` and ``outputs(t, x, u, p) -> y`` call the
    generated C; ``derivatives_batch(t, X, U, p)`` evaluates many states in
    one call of ``bg_derivatives_batch``; ``jacobian(t, x, u, p) -> (A, B, C, D)`` calls
    ``bg_jacobian``; ``variables(t, x, u, p) -> dict`` uses the NumPy backend.
    Errors raise :class:`~bondgraph.errors.SimulationError`; a wrong number of
    values in ``x``, ``u`` or ``p`` raises ValueError.

    ``derivatives`` and ``outputs`` go through the extension of
    :mod:`bondgraph.codegen.pycall` when it is built (the same C call on the
    same buffers, without ctypes' overhead: 0.2 us instead of 1.7 us per call
    on a small model), else through ctypes.

    With ``symbolic_jacobian_on_demand`` the library's own ``bg_jacobian``
    (central differences) is not used: the first :meth:`jacobian` call builds
    a second library with the symbolic Jacobian and calls that one.
    """

    backend = "c"

    def __init__(self, system: EquationSystem, library: Path, source: str, *,
                 symbolic_jacobian_on_demand: bool = False):
        self._jacobian_on_demand = symbolic_jacobian_on_demand
        self._jacobian_model: CModel | None = None
        self.system = system
        self.layout = Layout.of(system)
        self.library = library
        self.source = source
        self._lib = lib = ctypes.CDLL(str(library))
        sig = [ctypes.c_double] + [_dbl_p] * 5
        for name in ("bg_derivatives", "bg_outputs"):
            f = getattr(lib, name)
            f.argtypes = sig
            f.restype = ctypes.c_int
        lib.bg_jacobian.argtypes = [ctypes.c_double] + [_dbl_p] * 8
        lib.bg_jacobian.restype = ctypes.c_int
        self._der_fn = lib.bg_derivatives
        self._batch_fn = getattr(lib, "bg_derivatives_batch", None)  # absent from older generated C
        if self._batch_fn is not None:
            self._batch_fn.argtypes = [ctypes.c_int, _dbl_p, _dbl_p, _dbl_p, ctypes.c_int, _dbl_p,
                                       ctypes.c_int, _dbl_p, _dbl_p, ctypes.POINTER(ctypes.c_int)]
            self._batch_fn.restype = ctypes.c_int
        self._out_fn = lib.bg_outputs
        self.nx = ctypes.c_int.in_dll(lib, "bg_nx").value
        self.nu = ctypes.c_int.in_dll(lib, "bg_nu").value
        self.ny = ctypes.c_int.in_dll(lib, "bg_ny").value
        self.np = ctypes.c_int.in_dll(lib, "bg_np").value
        nwork = ctypes.c_int.in_dll(lib, "bg_work_size").value

        def buf(n):
            a = np.zeros(max(n, 1))
            return a, a[:n], a.ctypes.data

        self._xb, self._x, self._xp = buf(self.nx)
        self._ub, self._u, self._up = buf(self.nu)
        self._pb, self._p, self._pp = buf(self.np)
        self._db, self._dx, self._dp = buf(self.nx)
        self._yb, self._y, self._yp = buf(self.ny)
        self._wb, _, self._wp = buf(nwork)
        self._python = None
        # the extension of bondgraph.codegen.pycall, when built: the same C call on the same buffers,
        # without ctypes; None: ctypes only (``_fast_wanted``: build it after enough ctypes calls)
        from . import pycall

        self._fast = pycall.caller_for(self) if pycall.enabled() else None
        self._fast_wanted = self._fast is None and pycall.enabled()
        self._addr = pycall.addr_function() if self._fast is not None else pycall._ctypes_addr

    # ------------------------------------------------------------- calls
    def _load(self, x, u, p) -> None:
        try:
            ok = len(x) == self.nx and len(u) == self.nu and len(p) == self.np
        except TypeError:  # a number
            ok = False
        if not ok:
            self._check_sizes(x, u, p)
        self._x[:] = x
        self._u[:] = u
        self._p[:] = p

    def _check_sizes(self, x, u, p) -> None:
        """A clear ValueError for a wrong number of values (a bare number or a length-1 vector included)."""
        for v, n, name, what in ((x, self.nx, "x", "state"), (u, self.nu, "u", "input"),
                                 (p, self.np, "p", "parameter")):
            k = np.size(v)
            if k != n:
                raise ValueError(f"{name} must have {n} values (one per {what}), not {k}")

    def _want_fast(self) -> None:
        """Count a ctypes call; after :data:`pycall.BUILD_AFTER` of them, switch to the extension."""
        from . import pycall

        if pycall.count_call():
            self._fast_wanted = False
            self._fast = pycall.caller_for(self, build=True)
            if self._fast is not None:
                self._addr = pycall.addr_function()

    def derivatives(self, t, x, u, p) -> np.ndarray:
        fast = self._fast
        if fast is not None:
            r = fast.derivatives(t, x, u, p)  # None: not plain float64 vectors, ctypes below
            if r is not None:
                if r.__class__ is int:
                    self._raise(r, t)
                return r
        elif self._fast_wanted:
            self._want_fast()
        self._load(x, u, p)
        rc = self._der_fn(t, self._xp, self._up, self._pp, self._dp, self._wp)
        if rc:
            self._raise(rc, t)
        return self._dx.copy()

    def derivatives_batch(self, t, X, U, p) -> np.ndarray:
        """``dx[i] = derivatives(t[i], X[i], U[i], p[i])`` in one C call.

        ``X`` is (n, nx); ``t`` a number or (n,); ``U`` and ``p`` one vector
        shared by all states or one row per state.  Returns (n, nx).  The first
        failing state raises :class:`~bondgraph.errors.SimulationError` naming it.
        """
        X = np.ascontiguousarray(X, dtype=float)
        if X.ndim != 2 or X.shape[1] != self.nx:
            raise ValueError(f"X must have shape (n, {self.nx}), not {X.shape}")
        n = X.shape[0]
        if t.__class__ is float:
            T = np.full(n, t)
        else:
            T = np.ascontiguousarray(np.broadcast_to(np.asarray(t, dtype=float), (n,)))
        args = []
        for name, a, k in (("U", U, self.nu), ("p", p, self.np)):
            a = np.ascontiguousarray(a, dtype=float)
            if a.ndim == 1 and a.shape == (k,):
                stride = 0
            elif a.ndim == 2 and a.shape == (n, k):
                stride = k
            else:
                raise ValueError(f"{name} must have shape ({k},) or ({n}, {k}), not {a.shape}")
            a = a if a.size else np.zeros(1)
            args += [a, stride]
        DX = np.empty((n, self.nx))
        failed = ctypes.c_int(-1)
        if self._batch_fn is None:
            raise SimulationError(f"{self.library.name} has no bg_derivatives_batch (generated by an older version)")
        addr = self._addr  # a.ctypes.data
        rc = self._batch_fn(n, addr(T), addr(X), addr(args[0]), args[1], addr(args[2]), args[3],
                            addr(DX) if DX.size else self._dp, self._wp, ctypes.byref(failed))
        if rc:
            try:
                self._raise(rc, float(T[failed.value]))
            except SimulationError as e:
                raise SimulationError(f"state {failed.value} of the batch: {e}") from None
        return DX

    def outputs(self, t, x, u, p) -> np.ndarray:
        fast = self._fast
        if fast is not None:
            r = fast.outputs(t, x, u, p)
            if r is not None:
                if r.__class__ is int:
                    self._raise(r, t)
                return r
        elif self._fast_wanted:
            self._want_fast()
        self._load(x, u, p)
        rc = self._out_fn(t, self._xp, self._up, self._pp, self._yp, self._wp)
        if rc:
            self._raise(rc, t)
        return self._y.copy()

    def jacobian(self, t, x, u, p) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(A, B, C, D) = (d dx/dx, d dx/du, dy/dx, dy/du) from ``bg_jacobian``."""
        if self._jacobian_on_demand:
            if self._jacobian_model is None:
                self._jacobian_model = compile_c_model(self.system, jacobian=True)
            return self._jacobian_model.jacobian(t, x, u, p)
        self._load(x, u, p)
        nx, nu, ny = self.nx, self.nu, self.ny
        mats = [np.zeros((nx, nx)), np.zeros((nx, nu)), np.zeros((ny, nx)), np.zeros((ny, nu))]
        addr = self._addr  # a.ctypes.data
        ptrs = [addr(m) if m.size else None for m in mats]
        rc = self._lib.bg_jacobian(t, self._xp, self._up, self._pp, *ptrs, self._wp)
        if rc:
            self._raise(rc, t)
        return tuple(mats)

    def variables(self, t, x, u, p) -> dict:
        if self._python is None:
            from .python import generate_python

            self._python = generate_python(self.system)
        return self._python.variables(t, x, u, p)

    def _raise(self, rc: int, t: float):
        from .python import _NL, loop_error

        where, why = int(self._wb[0]), int(self._wb[1])
        blocks = self.system.blocks
        near = ""
        block = blocks[where - 1] if why in (_SINGULAR, _NAN_MATRIX, _NO_CONVERGENCE, _NL_FAILED) \
            and 1 <= where <= len(blocks) else None
        if block is not None:
            near = f" (near {block.origins[:4]!r})"
        if block is not None and not block.linear and why in (_NO_CONVERGENCE, _NL_FAILED, _NAN_MATRIX):
            code = {_NO_CONVERGENCE: _NL.NOCONV, _NL_FAILED: _NL.SINGULAR, _NAN_MATRIX: _NL.NAN}[why]
            raise loop_error(self.system, block.origins, t, code)
        if why == _SINGULAR or rc == 1:
            if block is not None:
                raise loop_error(self.system, block.origins, t)
            msg = f"singular mass matrix or algebraic loop at t={t:g}{near}"
        elif why == _NO_CONVERGENCE:
            msg = f"nonlinear algebraic loop did not converge at t={t:g}{near}"
        elif why == _NAN_MATRIX:
            msg = f"non-finite value in the matrix of an algebraic loop at t={t:g}{near}"
        elif why == _NAN_DERIVATIVE:
            names = self.system.state_names
            which = f" of '{names[where]}'" if 0 <= where < len(names) else ""
            msg = f"non-finite derivative{which} at t={t:g} (division by zero or overflow?)"
            if which:
                owner = self.system.states[where].element
                raise SimulationError(msg, span=self.system.span_of(owner), path=owner or None)
        elif why == _NAN_JACOBIAN:
            msg = f"non-finite Jacobian entry at t={t:g}"
        else:
            msg = f"model evaluation failed with code {rc} at t={t:g}"
        raise SimulationError(msg)

    def __repr__(self) -> str:
        return f"CModel({self.system.name!r}, {self.library.name})"


def _count_statements(system: EquationSystem) -> int:
    n = 0
    for st in system.program:
        if isinstance(st, Assign):
            n += 1
        else:
            n += len(st.inner) * 2 + sum(bin(m).count("1") for m in st.masks.values())
    return n


def _want_symbolic_jacobian(system: EquationSystem) -> bool:
    """The symbolic Jacobian costs O(states x program) to derive; use it for small models."""
    return len(system.states) <= 32 and all(b.size <= 16 for b in system.blocks)


def compile_c_model(system: EquationSystem, *, progress: Callable[[str], None] | None = None,
                    jacobian: bool | None = None) -> CModel:
    """Generate, compile (or reuse a verified library from the cache) and load the C model.

    Parameters
    ----------
    jacobian : bool or None
        True: ``bg_jacobian`` is the symbolic Jacobian; False: central
        differences in C.  None (the default): the library is built without
        the symbolic Jacobian, which simulation never calls and which
        multiplies the build time of ``robots/finger.bg`` by 4 to 6; for
        models small enough (:func:`_want_symbolic_jacobian`) the first
        :meth:`CModel.jacobian` call builds it then.

    Raises
    ------
    CompilerUnavailable
        The compiler is missing, cannot be run, or fails on a trivial program
        too (the caller may fall back to the NumPy backend).
    SimulationError
        The generated code does not compile with a working compiler (a bug:
        the compiler's messages are included).
    """
    from .. import cache

    on_demand = jacobian is None and _want_symbolic_jacobian(system)
    source = generate_c(system, jacobian=bool(jacobian))
    so = _compile(source, _count_statements(system), progress)
    try:
        return CModel(system, so, source, symbolic_jacobian_on_demand=on_demand)
    except OSError:
        cache.discard(so)  # verified but not loadable (another platform?): build it again
        so = _compile(source, _count_statements(system), progress)
        try:
            return CModel(system, so, source, symbolic_jacobian_on_demand=on_demand)
        except OSError as e:
            raise SimulationError(f"cannot load the compiled model {so}: {e}") from None
