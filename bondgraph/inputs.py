"""Input signals for a simulation: tables, expressions of ``t``, and their breakpoints.

Stage: takes what a user gives for an input (a number, an expression string
or sympy expression in ``t``, a ``(times, values)`` table, a CSV file, or a
callable) and returns a callable ``u(t) -> float`` that also knows its
*breakpoints*: the times where it jumps or kinks.  :func:`bondgraph.simulate.simulate`
restarts the integrator at every breakpoint, so that no step, pulse or table
sample can be stepped over.

* :class:`InputTable` -- linear interpolation in a table, held at the ends;
  its breakpoints are the sample times where the slope changes.
* :class:`ExpressionInput` -- an expression of ``t`` evaluated with plain
  floats (comparisons give 1 or 0, ``step``/``Heaviside``/``pulse``/``ramp``/
  ``sat``/``sign`` are defined); its switching times are found by solving
  each switching condition (``Heaviside(g)``, ``g > 0``, ``sign(g)``, ``abs(g)``,
  ``min``/``max``) for ``g(t) = 0``: exactly when ``g`` is a polynomial in
  ``t``, otherwise by a sign scan and bisection.
* :func:`read_input_table` -- a CSV file with a ``time`` column, validated
  cell by cell (errors name the file, row and column).
"""
from __future__ import annotations

import csv
import io
import math
import re
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import sympy as sp

from .errors import SimulationError, SourceSpan

__all__ = ["InputTable", "ExpressionInput", "read_input_table", "input_breakpoints", "sampled_breakpoints",
           "parse_input_expression"]

#: at most this many breakpoints are found per expression over a run
MAX_EXPRESSION_BREAKPOINTS = 100_000
#: samples of a non-polynomial switching function per run, for the sign scan
SCAN_SAMPLES = 20_000
#: wall time [s] a plain callable input may take to be sampled for jumps
PROBE_BUDGET = 0.5


# ------------------------------------------------------------------- tables
class InputTable:
    """A sampled input: linear interpolation in a table (held at the ends).

    ``time`` must be non-decreasing (a repeated time is a jump) and every
    value finite.  ``source`` (optional) is the CSV file the table came from,
    for messages.
    """

    def __init__(self, time: Sequence[float], values: Sequence[float], *, name: str | None = None,
                 source: str | None = None):
        self.time = np.asarray(time, dtype=float)
        self.values = np.asarray(values, dtype=float)
        self.name = name
        self.source = source
        what = f"input '{name}'" if name else "an input table"
        if self.time.ndim != 1 or self.values.ndim != 1 or self.time.shape != self.values.shape:
            raise SimulationError(f"{what}: a table needs one value per time sample")
        if len(self.time) == 0:
            raise SimulationError(f"{what}: the table is empty")
        for arr, col in ((self.time, "time"), (self.values, "value")):
            bad = np.flatnonzero(~np.isfinite(arr))
            if len(bad):
                raise SimulationError(f"{what}: {col} sample {bad[0]} is {arr[bad[0]]!r} (must be finite)")
        if np.any(np.diff(self.time) < 0):
            k = int(np.flatnonzero(np.diff(self.time) < 0)[0])
            raise SimulationError(f"{what}: table times must be increasing "
                                  f"(sample {k + 1} is at t={self.time[k + 1]:g}, after t={self.time[k]:g})")

    def __call__(self, t: float) -> float:
        return float(np.interp(t, self.time, self.values))

    def __repr__(self) -> str:
        return (f"InputTable({len(self.time)} samples, t in [{self.time[0]:g}, {self.time[-1]:g}]"
                f"{', ' + self.name if self.name else ''})")

    def breakpoints(self, start: float, stop: float) -> np.ndarray:
        """Sample times in ``(start, stop)`` where the interpolant jumps or kinks."""
        tt, vv = self.time, self.values
        if len(tt) < 2:
            return np.zeros(0)
        dt = np.diff(tt)
        with np.errstate(divide="ignore", invalid="ignore"):
            slope = np.where(dt > 0, np.diff(vv) / np.where(dt > 0, dt, 1.0), np.inf)
        # slopes on both sides of each sample (0 outside the table: held at the ends)
        left = np.concatenate([[0.0], slope])
        right = np.concatenate([slope, [0.0]])
        scale = np.maximum(np.abs(left), np.abs(right))
        with np.errstate(invalid="ignore"):
            kink = ~(np.abs(left - right) <= 1e-12 * scale)
        kink |= ~np.isfinite(left) | ~np.isfinite(right)
        bp = np.unique(tt[kink])
        return bp[(bp > start) & (bp < stop)]

    def spacing(self, a: float, b: float) -> float:
        """Smallest positive sample spacing of the table inside ``[a, b]`` (inf if none)."""
        tt = self.time[(self.time >= a) & (self.time <= b)]
        d = np.diff(tt)
        d = d[d > 0]
        return float(d.min()) if len(d) else math.inf


def _cell_error(path: str, text: str, row: int, col: int, message: str) -> SimulationError:
    """An error at a CSV cell: ``file:line:col`` with the cell's own line and column."""
    lines = text.splitlines()
    column = 1
    if 1 <= row <= len(lines):
        line = lines[row - 1]
        # character column of field `col` (0-based) on this line
        pos, k = 0, 0
        in_quote = False
        for i, ch in enumerate(line):
            if k == col:
                pos = i
                break
            if ch == '"':
                in_quote = not in_quote
            elif ch == "," and not in_quote:
                k += 1
                pos = i + 1
        column = pos + 1
        if len(line) > 200:  # quote data, but not a whole long line
            lines = lines[:row - 1] + [line[:200] + "…"]
    short = "\n".join(lines[:row]) if row <= len(lines) else None
    return SimulationError(message, span=SourceSpan(path, row, column, text=short))


def read_input_table(path, input_names: Sequence[str] | None = None) -> dict[str, InputTable]:
    """Read a CSV of input samples: a ``time`` column, then one column per input.

    The first line holds the column names (an optional leading ``#`` and a
    UTF-8 byte-order mark are accepted).  Every cell must be a finite number;
    ``time`` must be non-decreasing (a repeated time is a jump).  A duplicate
    column, an unknown column (when ``input_names`` is given), an empty or
    non-numeric cell, NaN or inf raise :class:`SimulationError` located at
    the cell (``file:line:col``).

    Returns ``{input name: InputTable}``.
    """
    p = Path(path)
    name = str(path)
    try:
        if not p.is_file():
            raise SimulationError(f"{name}: no such file")
        raw = p.read_bytes()
    except OSError as e:
        raise SimulationError(f"{name}: cannot read ({e.strerror or e})") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = raw[:e.start].count(b"\n") + 1
        raise SimulationError(f"{name}:{line}: the table is not UTF-8 text") from None
    rows = list(csv.reader(io.StringIO(text)))
    # line numbers: csv rows map 1:1 to lines unless quoted newlines (not expected in numbers)
    numbered = [(i + 1, r) for i, r in enumerate(rows) if any(c.strip() for c in r)]
    if not numbered:
        raise SimulationError(f"{name}: the table is empty (needs a header with a 'time' column)")
    hline, header = numbered[0]
    cols = [c.strip().strip('"').strip() for c in header]
    if cols and cols[0].startswith("#"):
        cols[0] = cols[0][1:].strip()
    for k, c in enumerate(cols):  # `U [V]`, as `bondgraph simulate -o` writes them: the column U
        m = re.fullmatch(r"(.*?)\s*\[([^\[\]]*)\]", c)
        if m and m.group(1) and (m.group(1) == "time" or input_names is None or m.group(1) in input_names):
            from .lang.units import UnitError, parse_unit
            try:
                si = parse_unit(m.group(2)).factor == 1.0
            except UnitError as e:
                raise _cell_error(name, text, hline, k, f"column '{c}': {e}") from None
            if not si:
                raise _cell_error(name, text, hline, k, f"column '{c}': the numbers of a table are read "
                                  f"in SI units; convert the column to SI and name its unit so")
            cols[k] = m.group(1)
    seen: dict[str, int] = {}
    for k, c in enumerate(cols):
        if not c:
            raise _cell_error(name, text, hline, k, f"column {k + 1} has no name")
        if c in seen:
            raise _cell_error(name, text, hline, k,
                              f"duplicate column '{c}' (also column {seen[c] + 1})")
        seen[c] = k
    if "time" not in seen:
        # not quoted: a file that is not an input table (say /etc/passwd) must not be echoed
        raise SimulationError(f"the table needs a 'time' column in its first line "
                              f"({len(cols)} column{'s' if len(cols) != 1 else ''}, none named 'time')",
                              span=SourceSpan(name, hline, 1, text=""))
    if input_names is not None:
        for k, c in enumerate(cols):
            if c != "time" and c not in input_names:
                raise _cell_error(name, text, hline, k,
                                  f"column '{c}' is not an input of the model "
                                  f"(inputs: {', '.join(input_names) or 'none'})")
    body = numbered[1:]
    if not body:
        raise SimulationError(f"{name}: the table has a header but no rows")
    data = np.empty((len(body), len(cols)))
    for i, (line, r) in enumerate(body):
        if len(r) != len(cols):
            raise _cell_error(name, text, line, min(len(r), len(cols)) - 1 if r else 0,
                              f"row has {len(r)} cells but the header names {len(cols)} columns")
        for k, cell in enumerate(r):
            s = cell.strip()
            try:
                v = float(s)
            except ValueError:
                shown = s if len(s) <= 40 else s[:40] + "…"
                raise _cell_error(name, text, line, k,
                                  f"column '{cols[k]}': '{shown}' is not a number") from None
            if not math.isfinite(v):
                raise _cell_error(name, text, line, k,
                                  f"column '{cols[k]}': {s} is not a finite number")
            data[i, k] = v
    it = seen["time"]
    tcol = data[:, it]
    for i in range(1, len(tcol)):
        if tcol[i] < tcol[i - 1]:
            raise _cell_error(name, text, body[i][0], it,
                              f"time {tcol[i]:g} comes after {tcol[i - 1]:g}: the time column must be "
                              "increasing")
    return {c: InputTable(tcol, data[:, k], name=c, source=name) for k, c in enumerate(cols) if c != "time"}


# -------------------------------------------------------------- expressions
T = sp.Symbol("t", real=True)


def parse_input_expression(text: str, where: str) -> sp.Expr:
    """Parse user text (an input expression in ``t``) with the project's safe parser."""
    from .lang.values import parse_user_expression

    expr = parse_user_expression(text, where=where, names={"t"})
    return _as_t(expr)


def _as_t(expr) -> sp.Expr:
    """Replace any symbol named ``t`` by this module's ``t``."""
    expr = sp.sympify(expr) if isinstance(expr, (int, float)) else expr
    subs = {s: T for s in getattr(expr, "free_symbols", ()) if s.name == "t" and s != T}
    return expr.xreplace(subs) if subs else expr


def _normalize(expr):
    """Rewrite the input functions the user may write (``step``, ``pulse``, ...) into sympy terms,
    and comparisons used as numbers into 0/1 piecewise values."""
    from sympy.core.function import AppliedUndef

    def fn(name):
        return {
            "step": lambda x, h0=1: sp.Heaviside(x, h0),
            "heaviside": lambda x, h0=1: sp.Heaviside(x, h0),
            "ramp": lambda x: sp.Max(x, 0),
            "pulse": lambda t0, t1, x: sp.Piecewise((1, sp.And(x >= t0, x < t1)), (0, True)),
            "square": lambda x: sp.Piecewise((1, sp.sin(x) >= 0), (-1, True)),
            "sat": lambda x, lo=-1, hi=1: sp.Min(sp.Max(x, lo), hi),
            "clip": lambda x, lo=-1, hi=1: sp.Min(sp.Max(x, lo), hi),
        }.get(name)

    def walk(e):
        if isinstance(e, (sp.Symbol, sp.Number)) or not getattr(e, "args", ()):
            return e
        args = [walk(a) for a in e.args]
        if isinstance(e, AppliedUndef):
            f = fn(type(e).__name__)
            if f is None:
                raise SimulationError(f"unknown function '{type(e).__name__}'")
            return f(*args)
        if isinstance(e, (sp.Add, sp.Mul, sp.Pow, sp.Function)) and not isinstance(e, sp.Piecewise):
            args = [sp.Piecewise((1, a), (0, True)) if isinstance(a, (sp.core.relational.Relational,
                                                                       sp.logic.boolalg.BooleanFunction))
                    else a for a in args]
        return e.func(*args)

    return walk(expr)


def _switching_functions(expr) -> list:
    """Expressions g(t) whose sign change switches or kinks ``expr``."""
    out = []
    for e in sp.preorder_traversal(expr):
        if isinstance(e, sp.core.relational.Relational):
            out.append(e.lhs - e.rhs)
        elif isinstance(e, (sp.Heaviside, sp.sign, sp.Abs, sp.floor, sp.ceiling)):
            out.append(e.args[0])
        elif isinstance(e, (sp.Min, sp.Max)):
            a = e.args
            out.extend(a[i] - a[j] for i in range(len(a)) for j in range(i + 1, len(a)))
    return [g for g in out if T in getattr(g, "free_symbols", ())]


def _poly_roots(g, start: float, stop: float):
    """Real roots of a polynomial g(t) in (start, stop), or None if g is not a polynomial."""
    try:
        poly = sp.Poly(g, T)
    except (sp.PolynomialError, sp.GeneratorsNeeded, ValueError, TypeError):
        return None
    if not poly.is_univariate or poly.degree() > 8:
        return None
    try:
        c = [float(x) for x in poly.all_coeffs()]
    except (TypeError, ValueError):
        return None
    if poly.degree() == 1:
        r = [-c[1] / c[0]] if c[0] else []
    elif poly.degree() <= 0:
        return []
    else:
        r = []
        for z in np.roots(c):
            if abs(z.imag) <= 1e-9 * max(1.0, abs(z)):
                x = float(z.real)
                for _ in range(3):  # polish
                    d = np.polyval(np.polyder(c), x)
                    if d == 0:
                        break
                    x -= np.polyval(c, x) / d
                r.append(x)
    return [x for x in r if start < x < stop]


def _scan_roots(gf: Callable[[float], float], start: float, stop: float, n: int):
    """Sign changes of g on an n-point grid, refined by bisection to a few ulps."""
    ts = np.linspace(start, stop, n + 1)
    with np.errstate(all="ignore"):
        gs = np.array([_safe(gf, x) for x in ts])
    out = []
    s = np.sign(gs)
    for k in np.flatnonzero((s[:-1] * s[1:] < 0) | ((s[1:] == 0) & (s[:-1] != 0))):
        a, b = ts[k], ts[k + 1]
        sa = s[k]
        for _ in range(200):
            m = 0.5 * (a + b)
            if m <= a or m >= b:
                break
            sm = np.sign(_safe(gf, m))
            if sm == sa:
                a = m
            else:
                b = m
        out.append(b)
        if len(out) > MAX_EXPRESSION_BREAKPOINTS:
            break
    return [x for x in out if start < x < stop]


def _safe(gf, x) -> float:
    try:
        v = float(gf(x))
    except (ArithmeticError, ValueError, TypeError):
        return math.nan
    return v


class ExpressionInput:
    """An input given as an expression of ``t`` (a sympy expression).

    Evaluated with plain Python floats, so comparisons count as 1 or 0 and
    ``-(t > 0.5)`` is -1 after t = 0.5.
    """

    def __init__(self, expr, *, name: str | None = None, text: str | None = None):
        self.name = name
        self.text = text if text is not None else str(expr)
        what = f"input '{name}' = {self.text}" if name else f"input {self.text}"
        expr = _normalize(_as_t(sp.sympify(expr) if isinstance(expr, (int, float)) else expr))
        if not isinstance(expr, sp.Expr):
            expr = sp.Piecewise((1, expr), (0, True))
        extra = {s for s in expr.free_symbols if s != T}
        if extra:
            raise SimulationError(f"{what}: unknown name(s) {', '.join(sorted(map(str, extra)))} "
                                  "(an input expression may use only t)")
        self.expr = expr
        self._f = sp.lambdify(T, expr, modules="math")
        self._what = what

    def __call__(self, t: float) -> float:
        try:
            v = self._f(t)
            return float(v)
        except (ArithmeticError, ValueError, TypeError) as e:
            raise SimulationError(f"{self._what}: cannot evaluate at t={t:g} ({e})") from None

    def __repr__(self) -> str:
        return f"ExpressionInput({self.text!r})"

    def breakpoints(self, start: float, stop: float) -> np.ndarray:
        """Switching and kink times of the expression in ``(start, stop)``."""
        out: list[float] = []
        for g in _switching_functions(self.expr):
            r = _poly_roots(g, start, stop)
            if r is None:
                gf = sp.lambdify(T, g, modules="math")
                r = _scan_roots(gf, start, stop, SCAN_SAMPLES)
            out.extend(r)
            if len(out) > MAX_EXPRESSION_BREAKPOINTS:
                break
        return np.unique(np.array(out, dtype=float))


def sampled_breakpoints(fn: Callable[[float], float], start: float, stop: float,
                        n: int = SCAN_SAMPLES) -> np.ndarray:
    """Jumps of a plain callable, found by sampling it on ``n + 1`` points.

    An interval whose change is more than 10 times the median change (and not
    round-off) is taken as a jump and bisected to the resolution of ``t``.  A slow
    callable is sampled on fewer points (about :data:`PROBE_BUDGET` seconds, at least 1000).  A
    switching window shorter than the sample spacing, (stop - start) / n, can be
    missed: give the callable a ``breakpoints`` attribute to be exact.
    """
    import time

    try:
        t0 = time.perf_counter()
        for x in np.linspace(start, stop, 50).tolist():
            float(fn(x))
        per_call = (time.perf_counter() - t0) / 50
        n = int(min(n, max(1000, PROBE_BUDGET / max(per_call, 1e-9))))  # a slow callable gets fewer samples
        ts = np.linspace(start, stop, n + 1)
        vs = np.array([float(fn(x)) for x in ts.tolist()])
    except Exception:  # noqa: BLE001 - a callable we cannot probe simply gets no breakpoints
        return np.zeros(0)
    if not np.all(np.isfinite(vs)):
        return np.zeros(0)
    d = np.abs(np.diff(vs))
    floor = 1e-9 * max(1.0, float(np.max(np.abs(vs))))
    big = np.flatnonzero(d > max(10 * float(np.median(d)), floor))
    if len(big) > MAX_EXPRESSION_BREAKPOINTS:
        return np.zeros(0)
    out = []
    for k in big:
        a, b = ts[k], ts[k + 1]
        fa, fb = vs[k], vs[k + 1]
        for _ in range(200):
            m = float(0.5 * (a + b))
            if m <= a or m >= b:
                break
            try:
                fm = float(fn(m))
            except Exception:  # noqa: BLE001
                break
            if abs(fm - fa) < abs(fb - fm):
                a, fa = m, fm
            else:
                b, fb = m, fm
        out.append(b)
    arr = np.array(out, dtype=float)
    return arr[(arr > start) & (arr < stop)]


def input_breakpoints(fn: Any, start: float, stop: float, *, probe: bool = False) -> np.ndarray:
    """Breakpoints of an input callable: its ``breakpoints(start, stop)`` method if it has one,
    or a ``breakpoints`` sequence attribute; for a plain callable, the jumps that
    :func:`sampled_breakpoints` finds when ``probe`` is true, none otherwise."""
    bp = getattr(fn, "breakpoints", None)
    if bp is None:
        return sampled_breakpoints(fn, start, stop) if probe else np.zeros(0)
    vals = bp(start, stop) if callable(bp) else bp
    arr = np.asarray(vals, dtype=float).ravel()
    arr = arr[np.isfinite(arr)]
    return arr[(arr > start) & (arr < stop)]
