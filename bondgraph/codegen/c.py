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
matrices of large blocks.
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
from . import blocksolve
from .python import emit_tangents
from .jacobian import BlockSensitivity, jacobian_program, ordered_jacobian
from .layout import Layout

__all__ = ["CC", "CompilerUnavailable", "CModel", "generate_c", "compile_c_model", "compiler_command"]

#: The C compiler used when ``$BONDGRAPH_CC`` is not set.
CC = "gcc"
#: Programs with more steps than this are compiled with ``-O1``: ``-O2`` time
#: grows faster than linearly on huge straight-line functions (1000-section
#: RC ladder, 9000 steps: about 4 s at -O1, 7 s at -O2; 3000 sections: 23 s
#: against 41-58 s).
BIG_PROGRAM = 5000
#: Blocks up to this size keep their matrices on the stack; bigger ones use ``work``.
STACK_BLOCK = 32
#: Functions with more program steps than this are split into chunk functions
#: of about CHUNK_LINES lines that keep the program variables in ``work``.
#: Off by default (None): measured on the RC ladder, the memory traffic makes
#: gcc slower (dead-store and alias passes), not faster, than one function
#: that stores each result as soon as it is known.
CHUNK_STEPS: int | None = None
CHUNK_LINES = 400

# reason codes written to work[1]
_SINGULAR, _NAN_MATRIX, _NO_CONVERGENCE, _NAN_DERIVATIVE, _NAN_JACOBIAN, _NL_FAILED = 1, 2, 3, 4, 5, 6
_WORK_HEADER = 2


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
    def __init__(self, names: dict):
        super().__init__({"strict": True})
        self.names = names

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

    def __init__(self, layout: Layout, chunked: bool = False):
        self.names: dict = {}
        self.chunked = chunked
        for s, (arr, k) in layout.sources().items():
            self.names[s] = "t" if k is None else f"{arr}[{k}]"
        self.count = 0
        self.printer = _CPrinter(self.names)

    def new(self, sym: sp.Symbol) -> str:
        if sym not in self.names:
            self.names[sym] = f"V[{self.count}]" if self.chunked else f"v{self.count}"
            self.count += 1
        return self.names[sym]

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

    def __init__(self, system: EquationSystem, nm: _Namer, lines: list):
        self.nm = nm
        self.lines = lines
        self.chunked = nm.chunked
        self.chunks: list = []  # finished chunks (chunked mode)
        self.block_id = {id(b): i + 1 for i, b in enumerate(system.blocks)}
        self.warm, self.base = _warm_slots(system)
        self.work = self.base  # doubles of work needed
        # statements to emit as soon as a symbol is known: results are stored
        # right away, so no value stays live to the end of a huge function
        self.sinks: dict = {}

    def sink(self, sym, statement: str) -> None:
        self.sinks.setdefault(sym, []).append(statement)

    def flush(self, syms, ind: str = "    ") -> None:
        for s in syms:
            for stmt in self.sinks.pop(s, ()):
                self.lines.append(ind + stmt.format(self.nm.names[s]))

    def define(self, lhs: str, rhs: str, ind: str) -> None:
        self.lines.append(f"{ind}{lhs} = {rhs};" if self.chunked else f"{ind}const double {lhs} = {rhs};")

    def declare(self, names: list, ind: str, zero: bool = False) -> None:
        if self.chunked:
            if zero:
                self.lines.extend(f"{ind}{n} = 0.0;" for n in names)
            return
        init = " = 0.0" if zero else ""
        for k in range(0, len(names), 16):
            self.lines.append(f"{ind}double {', '.join(n + init for n in names[k:k + 16])};")

    def split(self) -> None:
        """In chunked mode, start a new chunk once the current one is long enough."""
        if self.chunked and len(self.lines) >= CHUNK_LINES:
            self.chunks.append(self.lines)
            self.lines = []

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
            lhs = self.nm.new(st.symbol)
            self.define(lhs, self.nm.expr(st.expr), ind)
            self.flush([st.symbol], ind)
        elif isinstance(st, Block):
            self.block(st, ind)
            self.flush(st.tears + [a.symbol for a in st.inner], ind)
        else:
            raise SimulationError(f"internal error: unknown program step {st!r}")

    def block(self, b: Block, ind: str) -> None:
        plan = blocksolve.plan_for(b) if b.linear else None
        if plan is not None:  # a large affine block: local tears, static sparse LU (issue 9)
            blocksolve.emit_c(self, plan, b, ind, _SINGULAR, _NAN_MATRIX)
            return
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
static inline double bg__sign(double a) {{ return a > 0 ? 1.0 : (a < 0 ? -1.0 : 0.0); }}
static inline double bg__step(double a, double h0) {{ return a > 0 ? 1.0 : (a < 0 ? 0.0 : h0); }}
#define BG__FAIL(where, why) do {{ work[0] = (where); work[1] = (why); \\
    return (why) == {sing} ? BG_ERR_SINGULAR : BG_ERR_NAN; }} while (0)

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


def _function(system, layout, name: str, outs: tuple, steps: list, setup, voff: int) -> tuple[str, int]:
    """One contract function (split into chunks for big programs); returns (C text, work needed)."""
    chunked = CHUNK_STEPS is not None and len(steps) > CHUNK_STEPS
    nm = _Namer(layout, chunked)
    em = _Emitter(system, nm, [])
    head, tail = setup(em)
    for st in steps:
        if isinstance(st, BlockSensitivity):
            em.sensitivity(st, "    ")
        else:
            em.step(st)
        em.split()
    _check_flushed(em, name)
    sig = _SIG.format(extra="".join(f"double *BG__RESTRICT {o}, " for o in outs))
    prologue = "    (void)t; (void)x; (void)u; (void)p; (void)work;"
    if not chunked:
        body = [f"int {name}{sig}", "{", prologue] + head + em.lines + tail + ["    return BG_OK;", "}"]
        return "\n".join(body), em.work
    chunks = em.chunks + ([em.lines] if em.lines else [])
    csig = sig[:-1] + ", double *BG__RESTRICT V)"
    args = ", ".join(("t", "x", "u", "p") + outs + ("work", "V"))
    parts = []
    for i, lines in enumerate(chunks):
        parts.append("\n".join([f"static BG__NOINLINE int bg__{name[3:]}_{i}{csig}", "{", prologue + " (void)V;"]
                               + lines + ["    return BG_OK;", "}"]))
    main = [f"int {name}{sig}", "{", prologue] + head + [f"    double *V = work + {voff};", "    int rc_;"]
    main += [f"    if ((rc_ = bg__{name[3:]}_{i}({args}))) return rc_;" for i in range(len(chunks))]
    main += tail + ["    return BG_OK;", "}"]
    parts.append("\n".join(main))
    return "\n\n".join(parts), max(em.work, voff + nm.count)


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
    layout = Layout.of(system)
    nx, nu, ny = len(layout.states), len(layout.inputs), len(layout.outputs)
    big = [b.size for b in system.blocks if b.size > STACK_BLOCK]
    voff = _warm_slots(system)[1] + max([2 * n * n + 5 * n for n in big], default=0)
    fns = []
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
            text, need = _function(system, layout, name, outs, steps, setup, voff)
            fns.append(text)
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
        ) + "\n" + "\n\n".join(fns) + "\n" + _BATCH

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
        text, need = _function(system, layout, name, outs, steps, setup, voff)
        fns.append(text)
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
    return head + "\n" + "\n\n".join(fns) + "\n" + _BATCH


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


def compiler_command(n_statements: int = 0) -> list[str]:
    """The compiler and its flags (without file names)."""
    cc = os.environ.get("BONDGRAPH_CC") or CC
    opt = "-O1" if n_statements > BIG_PROGRAM else "-O2"
    return [cc, "-shared", "-fPIC", opt, "-std=c99", f"-I{codegen_dir()}"]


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

    cmd = compiler_command(n_statements)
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


def _build(source: str, cmd: list[str], so: Path) -> None:
    """Compile ``source`` into ``so`` and sign it (see :func:`_compile`); file-system errors raise OSError."""
    from .. import cache

    # build in a private subfolder under the final names (so the output does
    # not depend on a temporary name), then move the library into place
    build = Path(tempfile.mkdtemp(prefix=".build-", dir=so.parent))
    try:
        c_file, built = build / so.with_suffix(".c").name, build / so.name
        c_file.write_text(source, encoding="utf-8")
        try:
            proc = subprocess.run(cmd + ["-o", built.name, c_file.name, "-lm"], cwd=build,
                                  capture_output=True, text=True)
        except OSError as e:  # missing, not executable, ...
            raise CompilerUnavailable(f"cannot run C compiler '{cmd[0]}': {e}") from None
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
    Errors raise :class:`~bondgraph.errors.SimulationError`.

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

    # ------------------------------------------------------------- calls
    def _load(self, x, u, p) -> None:
        self._x[:] = x
        self._u[:] = u
        self._p[:] = p

    def derivatives(self, t, x, u, p) -> np.ndarray:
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
        rc = self._batch_fn(n, T.ctypes.data, X.ctypes.data, args[0].ctypes.data, args[1], args[2].ctypes.data, args[3],
               DX.ctypes.data if DX.size else self._dp, self._wp, ctypes.byref(failed))
        if rc:
            try:
                self._raise(rc, float(T[failed.value]))
            except SimulationError as e:
                raise SimulationError(f"state {failed.value} of the batch: {e}") from None
        return DX

    def outputs(self, t, x, u, p) -> np.ndarray:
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
        ptrs = [m.ctypes.data if m.size else None for m in mats]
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
