"""Simulation of an equation system with scipy's ``solve_ivp``.

Stage: takes an :class:`~bondgraph.equations.EquationSystem` (plus options)
and returns a :class:`SimulationResult` holding every state and output by
name, and any effort or flow that was asked for.

Backends: ``"numpy"`` (generated Python, no compiler) and ``"c"`` (generated
C compiled with gcc and called through ctypes).  ``"auto"`` picks C when gcc
works and falls back to NumPy with a message otherwise.
"""
from __future__ import annotations

import ast
import inspect
import math
import re
import sys
import time as _time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import sympy as sp

from .equations import EquationSystem
from .errors import Diagnostic, SimulationError, SourceSpan
from .inputs import ExpressionInput, InputTable, input_breakpoints, parse_input_expression

__all__ = [
    "SimulationResult",
    "SolverOptions",
    "simulate",
    "compile_backend",
    "InputTable",
    "linearize",
    "mass_matrix",
    "ClosedLoop",
    "METHODS",
    "format_progress",
]

DEFAULT_METHOD = "LSODA"  # switches between stiff and non-stiff automatically


@dataclass
class SolverOptions:
    """Explicit solver options (passed to :func:`scipy.integrate.solve_ivp`)."""

    method: str = DEFAULT_METHOD
    rtol: float = 1e-6
    atol: float = 1e-9
    max_step: float = np.inf
    first_step: float | None = None


@dataclass(repr=False)
class SimulationResult:
    """Every signal of a simulation, by name.

    ``result["omega_load"]`` gives a numpy array over ``result.time``;
    ``result.names`` lists what is there.
    """

    time: np.ndarray
    signals: dict
    state_names: list
    output_names: list
    info: dict = field(default_factory=dict)

    def __repr__(self) -> str:
        n = len(self.time)
        span = f"t=[{self.time[0]:g}, {self.time[-1]:g}] s" if n else "no samples"
        names = self.names
        shown = ", ".join(names[:6]) + (f", ... ({len(names)} signals)" if len(names) > 6 else "")
        how = ", ".join(f"{k}={self.info[k]}" for k in ("backend", "method") if k in self.info)
        return f"<SimulationResult {n} points, {span}; {shown or 'no signals'}{'; ' + how if how else ''}>"

    def __getitem__(self, name: str) -> np.ndarray:
        try:
            return self.signals[name]
        except KeyError:
            raise KeyError(f"no signal '{name}' (have: {', '.join(self.names)})") from None

    def __contains__(self, name: str) -> bool:
        return name in self.signals

    @property
    def names(self) -> list[str]:
        return list(self.signals)

    @property
    def states(self) -> np.ndarray:
        """(len(time), n_states) array of the states in system order."""
        return np.column_stack([self.signals[n] for n in self.state_names]) if self.state_names else \
            np.zeros((len(self.time), 0))

    def columns(self) -> list[str]:
        """CSV columns: states, then outputs, then other recorded signals."""
        cols = list(self.state_names)
        for n in self.output_names:
            if n not in cols:
                cols.append(n)
        for n in self.signals:
            if n not in cols:
                cols.append(n)
        return cols

    def to_csv(self, path, columns: Sequence[str] | None = None, *, inputs: Sequence = (),
               units: bool | Mapping[str, str] = False) -> None:
        """Write ``time`` and the ``columns`` (default: all) as CSV.

        A file name is written atomically (a temporary file renamed into
        place, see :mod:`bondgraph.fileio`): an error or Ctrl-C while writing
        leaves the previous file intact.  ``inputs`` are files the output must
        not be (a hard link to the model is refused); a file object is written
        directly.

        ``units``: False (the default) names each column by its signal alone;
        True takes the units from ``info["units"]`` (``{name: unit}``, as
        ``bondgraph simulate`` sets it), a mapping gives them.  Then ``time``
        is ``time [s]``, a column with a unit is named ``name [unit]``
        (``v_C [V]``) and a column without one keeps its bare name.  The file stays one header
        line and numbers, so ``pandas.read_csv``, ``numpy.loadtxt(skiprows=1)``
        and spreadsheets read it as before.
        """
        import os

        from .fileio import atomic_write

        cols = list(columns) if columns else self.columns()
        data = np.column_stack([self.time] + [self.signals[c] for c in cols])
        names = ["time"] + cols
        if units is not False and units is not None:
            known = dict(self.info.get("units") or {}) if units is True else dict(units)
            known = {"time": "s", **known}
            names = [f"{n} [{known[n]}]" if known.get(n) else n for n in names]
        header = ",".join(_csv_cell(n) for n in names)
        if not isinstance(path, (str, os.PathLike)):
            np.savetxt(path, data, delimiter=",", header=header, comments="", fmt="%.12g")
            return
        with atomic_write(path, "w", newline="", inputs=inputs) as fh:
            np.savetxt(fh, data, delimiter=",", header=header, comments="", fmt="%.12g")

    def to_pandas(self):  # pragma: no cover - optional dependency
        import pandas as pd

        return pd.DataFrame({"time": self.time, **{c: self.signals[c] for c in self.columns()}})

    def plot(self, names: Sequence[str] | None = None, path=None, title: str | None = None):
        """Plot the signals (see :func:`bondgraph.plotting.plot_result`).

        A file ``path`` is written atomically (:func:`bondgraph.fileio.save_figure`).
        """
        from .plotting import plot_result

        return plot_result(self, names=names, path=path, title=title)


def _csv_cell(text: str) -> str:
    """A header cell, quoted (RFC 4180) when it holds a comma, a quote or a line break."""
    if any(ch in text for ch in ',"\r\n'):
        return '"' + text.replace('"', '""') + '"'
    return text


# ------------------------------------------------------------------ backends
_BACKEND_CACHE: dict = {}


def compile_backend(system: EquationSystem, backend: str = "auto", *, verbose: bool = False,
                    progress: Callable[[str], None] | None = None):
    """Generate and load model functions for ``system``.

    Returns an object with ``derivatives(t, x, u, p)``, ``outputs(t, x, u, p)``,
    ``variables(t, x, u, p)`` and ``backend`` ("numpy" or "c").
    """
    key = (id(system), backend)
    hit = _BACKEND_CACHE.get(key)
    if hit is not None and hit[0] is system:
        return hit[1]
    if backend not in ("auto", "numpy", "c"):
        raise SimulationError(f"unknown backend '{backend}' (use auto, numpy or c)")
    model = None
    if backend in ("auto", "c"):
        from .codegen.c import CompilerUnavailable, compile_c_model

        try:
            model = compile_c_model(system, progress=progress)
        except CompilerUnavailable as e:
            if backend == "c":
                raise SimulationError(f"C backend unavailable: {e}") from None
            print(f"bondgraph: C compiler unavailable ({e}); using the NumPy backend", file=sys.stderr)
    if model is None:
        from .codegen.python import generate_python

        model = generate_python(system)
    _BACKEND_CACHE[key] = (system, model)
    return model


def _input_functions(system: EquationSystem, inputs: Mapping[str, Any] | None,
                     warn: Callable[[Diagnostic], None] | None = None) -> list[Callable]:
    """One callable ``u(t)`` per input of ``system``, in system order.

    Numbers become constants; strings are parsed with the project's expression
    grammar (never ``sympify``) and, like sympy expressions, evaluated with
    floats (:class:`~bondgraph.inputs.ExpressionInput`); ``(times, values)``
    becomes an :class:`InputTable`; callables are used as they are.  Table
    and expression inputs also know their breakpoints
    (:func:`~bondgraph.inputs.input_breakpoints`).  A declared input with no
    default that is not given gets 0 and a warning.
    """
    fns = []
    given = dict(inputs or {})
    declared = getattr(getattr(system, "model", None), "inputs", {}) or {}
    for name, sym, default, _unit in system.inputs:
        if name not in given:
            decl = declared.get(name)
            if decl is not None and getattr(decl, "has_default", True) is False and warn is not None:
                warn(Diagnostic(f"input '{name}' has no default and is not given; using 0",
                                getattr(decl, "span", None), "warning"))
        v = given.pop(name, default)
        if isinstance(v, (InputTable, ExpressionInput)):
            fns.append(v)
        elif callable(v) and not isinstance(v, sp.Basic):
            fns.append(v)
        elif isinstance(v, (bool, np.bool_)):
            raise SimulationError(f"input '{name}': give a number, not {v!r}")
        elif isinstance(v, (int, float, np.floating, np.integer)):
            c = float(v)
            if not math.isfinite(c):
                raise SimulationError(f"input '{name}' = {v!r}: must be finite")
            fns.append(_Constant(c))
        elif isinstance(v, (str, sp.Basic)):
            expr = parse_input_expression(v, where=f"input '{name}'") if isinstance(v, str) else v
            fn = ExpressionInput(expr, name=name, text=v if isinstance(v, str) else None)
            if not fn.expr.free_symbols:  # a constant such as "12" or "2*pi"
                fn = _Constant(fn(0.0))
                if not math.isfinite(fn.value):
                    raise SimulationError(f"input '{name}' = {v}: must be finite")
            fns.append(fn)
        elif isinstance(v, tuple) and len(v) == 2:
            fns.append(InputTable(*v, name=name))
        else:
            raise SimulationError(f"input '{name}': cannot use {type(v).__name__} as an input")
    if given:
        raise SimulationError(f"unknown input(s) {', '.join(given)} (inputs: {', '.join(system.input_names) or 'none'})")
    from .input_derivatives import fill_derived_inputs  # der(u) for derivative-causal elements

    return fill_derived_inputs(system, fns, inputs)


class _Constant:
    """A constant input (evaluated once per run)."""

    def __init__(self, value: float):
        self.value = value

    def __call__(self, t: float) -> float:
        return self.value

    def __repr__(self) -> str:
        return f"{self.value:g}"


# ------------------------------------------------------------- validation
METHODS = ("RK45", "RK23", "DOP853", "Radau", "BDF", "LSODA")
_EXPLICIT = ("RK45", "RK23", "DOP853")
_EPS = float(np.finfo(float).eps)
#: most output points a run may ask for
MAX_OUTPUT_POINTS = 10_000_000
#: smallest relative tolerance scipy honours (it clamps below this)
MIN_RTOL = 100 * np.finfo(float).eps
#: a run shorter than this [s] is refused (scipy's LSODA loops forever near 1e-200)
MIN_SPAN = 1e-30


def _option_error(option: str, message: str) -> SimulationError:
    """A :class:`SimulationError` about one option; ``err.option`` names it (``"rtol"``, ``"step"``...)."""
    err = SimulationError(f"{option}: {message}")
    err.option = option
    return err


def _real(option: str, v) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise _option_error(option, f"{v!r} is not a number") from None
    if isinstance(v, (bool, np.bool_)):
        raise _option_error(option, f"{v!r} is not a number")
    return x


def _validate(start, stop, step, times, opts: SolverOptions):
    """Check the time span and solver options; returns (start, stop, method, times or None)."""
    start, stop = _real("start", start), _real("stop", stop)
    if not math.isfinite(start):
        raise _option_error("start", f"{start:g} must be a finite time in seconds")
    if not math.isfinite(stop):
        raise _option_error("stop", f"{stop:g} must be a finite time in seconds")
    if not stop > start:
        raise _option_error("stop", f"stop time {stop:g} must be after the start time {start:g}")
    span = stop - start
    if span < MIN_SPAN or span < 1e-12 * max(abs(start), abs(stop)):
        raise _option_error("stop", f"the run [{start:g}, {stop:g}] s is too short to integrate "
                                    f"(at least {max(MIN_SPAN, 1e-12 * max(abs(start), abs(stop))):.3g} s)")
    method = opts.method
    canon = {m.lower(): m for m in METHODS}
    if not isinstance(method, str) or method.lower() not in canon:
        raise _option_error("method", f"unknown solver '{method}' (valid: {', '.join(METHODS)})")
    method = canon[method.lower()]
    rtol = _real("rtol", opts.rtol)
    if not (math.isfinite(rtol) and MIN_RTOL <= rtol < 1):
        raise _option_error("rtol", f"{rtol:g} must be a finite number in [{MIN_RTOL:.3g}, 1)")
    atol = np.asarray(opts.atol, dtype=float) if not isinstance(opts.atol, (bool, np.bool_)) else None
    if atol is None or not (np.all(np.isfinite(atol)) and np.all(atol >= 0)):
        raise _option_error("atol", f"{opts.atol!r} must be finite and >= 0")
    ms = _real("max_step", opts.max_step)
    if not ms > 0:  # inf is allowed (no bound)
        raise _option_error("max_step", f"{ms:g} must be > 0")
    if opts.first_step is not None:
        fs = _real("first_step", opts.first_step)
        if not (math.isfinite(fs) and fs > 0):
            raise _option_error("first_step", f"{fs:g} must be a finite number > 0")
    if times is not None:
        try:
            tv = np.asarray(times, dtype=float).ravel()
        except (TypeError, ValueError):
            raise _option_error("times", "must be a sequence of numbers") from None
        if len(tv) == 0:
            raise _option_error("times", "needs at least one time")
        if len(tv) > MAX_OUTPUT_POINTS:
            raise _option_error("times", f"{len(tv)} output points (at most {MAX_OUTPUT_POINTS:.0e})")
        if not np.all(np.isfinite(tv)):
            raise _option_error("times", "every time must be finite")
        if np.any(np.diff(tv) < 0):
            raise _option_error("times", "the times must be increasing")
        if tv[0] < start or tv[-1] > stop:
            raise _option_error("times", f"the times must lie in [{start:g}, {stop:g}]")
        return start, stop, method, tv
    if step is not None:
        dt = _real("step", step)
        if not (math.isfinite(dt) and dt > 0):
            raise _option_error("step", f"{dt:g} must be a finite time > 0")
        n = span / dt
        if n + 1 > MAX_OUTPUT_POINTS:
            raise _option_error("step", f"{dt:g} would give {n:.3g} output points over {span:g} s "
                                        f"(at most {MAX_OUTPUT_POINTS:.0e}; use a larger step)")
    return start, stop, method, None


def _output_grid(start: float, stop: float, step: float | None) -> np.ndarray:
    span = stop - start
    dt = float(step) if step else span / 500.0
    n = int(math.floor(span / dt + 1e-9))
    t_eval = start + dt * np.arange(n + 1)
    t_eval = t_eval[t_eval <= stop + 1e-12 * span]
    if t_eval[-1] < stop - 1e-9 * span:
        t_eval = np.append(t_eval, stop)
    t_eval[-1] = min(t_eval[-1], stop)
    return t_eval


# ------------------------------------------------------------- breakpoints
#: table kinks beyond this count are not all restarts: the step is bounded by the spacing instead
#: (a restart costs a few evaluations; crossing a jump inside a step costs more)
MAX_TABLE_BREAKPOINTS = 20_000


def _segments(ufns: list, start: float, stop: float, max_step: float):
    """Split [start, stop] at the inputs' breakpoints.

    Returns ``(edges, bounds)``: segment edges ``start = e0 < e1 < ... = stop``
    and, per segment, the largest step allowed there (``max_step``, or the
    spacing of a table too dense to restart at every sample).
    """
    exact: list = []
    dense: list = []
    for fn in ufns:
        if isinstance(fn, _Constant):
            continue
        bp = input_breakpoints(fn, start, stop, probe=True)
        if isinstance(fn, InputTable) and len(bp) > MAX_TABLE_BREAKPOINTS:
            dense.append(fn)
            # still restart at a thinned subset, so each segment spans few samples
            bp = bp[:: -(-len(bp) // MAX_TABLE_BREAKPOINTS)]  # every ceil(n / max)-th kink
        exact.append(bp)
    pts = np.unique(np.concatenate(exact)) if exact else np.zeros(0)
    tol = 1e-12 * (stop - start) + 16 * np.spacing(max(abs(start), abs(stop)))
    edges = [start]
    for x in pts:
        if x - edges[-1] > tol and stop - x > tol:
            edges.append(float(x))
    edges.append(stop)
    bounds = []
    for a, b in zip(edges[:-1], edges[1:]):
        h = max_step
        for tab in dense:
            h = min(h, tab.spacing(a, b))
        bounds.append(h)
    return edges, bounds


# ------------------------------------------------------------- monitoring
def _progress_caller(progress: Callable | None):
    """Call ``progress`` as ``progress(t)``, or as ``progress(t, fraction, eta)`` if it takes 3 arguments."""
    if progress is None:
        return None
    try:
        params = list(inspect.signature(progress).parameters.values())
        positional = [q for q in params if q.kind in (q.POSITIONAL_ONLY, q.POSITIONAL_OR_KEYWORD)]
        three = len(positional) >= 3 or any(q.kind == q.VAR_POSITIONAL for q in params)
    except (TypeError, ValueError):
        three = False
    if three:
        return progress
    return lambda t, fraction, eta: progress(t)


def format_progress(t: float, stop: float, fraction: float, eta: float | None) -> str:
    """``"simulating t=0.52/10 s (5%, about 1 min 20 s left)"`` for a progress line."""
    left = ""
    if eta is not None and math.isfinite(eta):
        if eta < 60:
            left = f", about {eta:.0f} s left"
        elif eta < 3600:
            left = f", about {int(eta // 60)} min {int(eta % 60)} s left"
        elif eta < 86400 * 3:
            left = f", about {eta / 3600:.1f} h left"
        else:
            left = f", about {eta / 86400:.3g} days left"
    return f"simulating t={t:.4g}/{stop:g} s ({100 * fraction:.0f}%{left})"


class _Monitor:
    """Watches a run step by step: progress with an ETA, a stiffness hint for explicit
    methods, and a step-size collapse (singular mass matrix, stiff or broken model)."""

    PROGRESS_EVERY = 0.25   # s of wall time between progress calls
    COLLAPSE_STEPS = 100    # consecutive steps shorter than COLLAPSE_ULPS units in the last place of t
    COLLAPSE_ULPS = 1e4
    STIFF_CHECK = 20_000    # first evaluation count at which an explicit method is checked

    def __init__(self, start, stop, method, progress, warn, stiffness_probe):
        self.start, self.stop, self.span = start, stop, stop - start
        self.method = method
        self.progress = _progress_caller(progress)
        self.warn = warn
        self.probe = stiffness_probe
        self.wall0 = _time.perf_counter()
        self.last_report = self.wall0
        self.nfev = 0
        self.steps = 0
        self.tiny = 0
        self.next_stiff = self.STIFF_CHECK
        self.stiff_warned = False

    def report(self, t: float) -> None:
        now = _time.perf_counter()
        if self.progress is None or now - self.last_report < self.PROGRESS_EVERY:
            return
        self.last_report = now
        frac = min(max((t - self.start) / self.span, 0.0), 1.0)
        elapsed = now - self.wall0
        eta = elapsed * (1.0 - frac) / frac if frac > 0 else None
        self.progress(t, frac, eta)

    def after_step(self, solver, x_now) -> None:
        self.steps += 1
        t, h = solver.t, solver.step_size
        self.report(t)
        scale = max(abs(t), 1e-6 * self.span)
        if h is not None and h < self.COLLAPSE_ULPS * _EPS * scale and h < 0.5 * (self.stop - t):
            self.tiny += 1
            if self.tiny >= self.COLLAPSE_STEPS:
                raise _Collapse(t, h, x_now)
        else:
            self.tiny = 0
        if self.method in _EXPLICIT and not self.stiff_warned and self.nfev >= self.next_stiff:
            self.next_stiff *= 4
            frac = (t - self.start) / self.span
            projected = self.nfev / frac if frac > 0 else math.inf
            if projected > 50 * self.STIFF_CHECK:
                rho = self.probe(t, x_now)
                if rho is not None and h is not None and h * rho > 0.5:
                    self.stiff_warned = True
                    self.warn(Diagnostic(
                        f"the model looks stiff: {self.method} is held to steps of {h:.3g} s at t={t:.4g} "
                        f"by an eigenvalue of magnitude {rho:.3g} 1/s, so the run needs about "
                        f"{projected:.3g} evaluations; use a stiff solver: --solver LSODA or BDF "
                        "(method='LSODA' or 'BDF' in SolverOptions)", None, "warning"))


class _Collapse(Exception):
    """The step size collapsed (``message`` None) or the solver gave up (its message)."""

    def __init__(self, t, h, x, message: str | None = None):
        super().__init__(t, h)
        self.t, self.h, self.x, self.message = t, h, x, message


def _element_span(system: EquationSystem, names) -> tuple[SourceSpan | None, str | None]:
    """The source span of the first named element (or state owner) that has one."""
    elements = getattr(getattr(system, "model", None), "elements", {}) or {}
    for n in names:
        base = str(n)
        for cand in (base, base.rsplit(".", 1)[0]):
            el = elements.get(cand)
            if el is not None and getattr(el, "span", None) is not None:
                return el.span, cand
    return None, None


def _locate(err: SimulationError, system: EquationSystem) -> SimulationError:
    """Give a backend error ``... (near ['orifice'])`` the element's location when it has none."""
    if err.span is not None:
        return err
    m = re.search(r"near (\[[^\]]*\])", err.message)
    if not m:
        return err
    try:
        names = ast.literal_eval(m.group(1))
    except (ValueError, SyntaxError):
        return err
    span, _ = _element_span(system, names)
    if span is None:
        return err
    new = SimulationError(err.message, span=span, diagnostics=err.diagnostics[1:])
    return new


def _collapse_error(system: EquationSystem, c: _Collapse, u, p, method: str, reference=None) -> SimulationError:
    """Explain a step-size collapse: a (nearly) singular mass matrix if the model has one there.

    The mass matrix counts as singular when its smallest singular value is below 1e-8 of
    its largest, or of the largest at ``reference = (t, x, u)`` (the start of the run), so
    that a 1x1 mass matrix tending to zero is seen too.
    """
    where = f"at t={c.t:.6g}"
    try:
        M = _mass_matrix_at(system, c.x, u, p, c.t)
        M0 = _mass_matrix_at(system, reference[1], reference[2], p, reference[0]) if reference else None
    except Exception:  # noqa: BLE001 - diagnosis only; fall back to the generic message
        M, M0 = None, None
    if M is not None and M.size and np.all(np.isfinite(M)):
        s = np.linalg.svd(M, compute_uv=True)
        sv = s[1]
        scale = sv[0]
        if M0 is not None and M0.shape == M.shape and np.all(np.isfinite(M0)):
            scale = max(scale, float(np.linalg.svd(M0, compute_uv=False)[0]))
        cond = scale / sv[-1] if sv[-1] > 0 else math.inf
        if cond > 1e8:
            null = np.abs(s[2][-1])
            order = np.argsort(-null)
            names = [system.state_names[k] for k in order if null[k] > 1e-3]
            owners = [st.element or st.name for st in (system.states[k] for k in order if null[k] > 1e-3)]
            span, _ = _element_span(system, owners)
            return SimulationError(
                f"the mass matrix becomes singular {where} (conditioning {cond:.3g}; states "
                f"{', '.join(names[:4])}): the model has no unique motion there "
                f"(the step size fell to {c.h:.3g} s)", span=span)
    try:
        d = np.asarray(compile_backend(system, "numpy").derivatives(c.t, c.x, u, p), dtype=float)
        bad = np.flatnonzero(~np.isfinite(d))
    except Exception:  # noqa: BLE001 - diagnosis only
        bad = []
    if len(bad):
        span, _ = _element_span(system, [system.states[bad[0]].element or system.state_names[bad[0]]])
        return SimulationError(f"non-finite derivative of '{system.state_names[bad[0]]}' {where} "
                               "(division by zero or overflow?)", span=span)
    hint = "" if method not in _EXPLICIT else "; if the model is stiff, use --solver LSODA or BDF"
    if c.message is not None:
        return SimulationError(f"solver failed {where}: {c.message}{hint}")
    return SimulationError(
        f"the solver's step size collapsed to {c.h:.3g} s {where} ({_Monitor.COLLAPSE_STEPS} steps "
        f"at the resolution of t): the model is singular, discontinuous "
        f"or blows up there{hint}")


def _mass_matrix_at(system, x, u, p, t):
    model = compile_backend(system, "numpy")
    if not hasattr(model, "implicit_form"):
        return None
    M, _f = model.implicit_form(t, np.asarray(x, dtype=float), np.asarray(u, dtype=float), p)
    return np.asarray(M, dtype=float)


def _spectral_radius(der, u_at, p, n_max: int = 300):
    def probe(t, x):
        n = len(x)
        if n == 0 or n > n_max:
            return None
        try:
            with np.errstate(all="ignore"):
                u = np.array(u_at(t, x), dtype=float)
                f0 = np.asarray(der(t, x, u, p), dtype=float)
                J = np.empty((n, n))
                for k in range(n):
                    h = 1e-7 * max(1.0, abs(x[k]))
                    xp = np.array(x, dtype=float)
                    xp[k] += h
                    J[:, k] = (np.asarray(der(t, xp, u, p), dtype=float) - f0) / h
                if not np.all(np.isfinite(J)):
                    return None
                return float(np.max(np.abs(np.linalg.eigvals(J))))
        except (SimulationError, np.linalg.LinAlgError, ValueError, ArithmeticError):
            return None
    return probe


def _default_warn(diag: Diagnostic) -> None:
    print(diag.render() if diag.span else f"bondgraph: warning: {diag.message}", file=sys.stderr)


# ---------------------------------------------------------------- simulate
def simulate(system: EquationSystem, stop: float, *, start: float = 0.0, step: float | None = None,
             times: Sequence[float] | None = None, inputs: Mapping[str, Any] | None = None,
             params: Mapping[str, float] | None = None, initial: Mapping[str, float] | None = None,
             options: SolverOptions | None = None, backend: str = "auto",
             record: Sequence[str] = (), progress: Callable | None = None,
             controller: Callable | None = None,
             warn: Callable[[Diagnostic], None] | None = None) -> SimulationResult:
    """Simulate ``system`` from ``start`` to ``stop``.

    Parameters
    ----------
    stop, start : float
        Time span [s]; finite, ``stop > start``.
    step : float, optional
        Output interval; default ``(stop - start) / 500``.  It only sets the
        output grid: the integrator restarts at every input breakpoint
        whatever the step (at most :data:`MAX_OUTPUT_POINTS` points).
    times : sequence of float, optional
        Output times instead of a grid (increasing, inside the span).
    inputs : mapping
        Per input name: a number, a callable ``f(t)``, an expression string
        in ``t`` (parsed with the project's grammar), a sympy expression, a
        ``(times, values)`` table (interpolated linearly) or an
        :class:`InputTable`.  A callable may carry ``breakpoints`` (a sequence,
        or a method ``breakpoints(start, stop)``) to get the same restarts.
    params, initial : mapping
        Parameter overrides and initial state overrides, by name.
    options : SolverOptions
        Method (one of :data:`METHODS`; default LSODA, which handles stiff
        models), tolerances, ``max_step``, ``first_step``.
    record : sequence of str
        Extra program variables to record (e.g. ``"motor.La.f"``), by name.
    progress : callable, optional
        Called about every 0.25 s of wall time, as ``progress(t)`` or, if it
        takes three arguments, ``progress(t, fraction, eta_seconds)``
        (``eta`` is None before the first estimate); see :func:`format_progress`.
    controller : callable, optional
        ``controller(t, x, y) -> dict of input values``: closes a loop around
        the model (inputs are evaluated from the controller at every call).
    warn : callable, optional
        Receives each warning as a :class:`~bondgraph.errors.Diagnostic`
        (default: printed on stderr).  Warnings are also kept in
        ``result.info["warnings"]``.

    Raises
    ------
    SimulationError
        For an invalid option (``err.option`` names it), a model that cannot
        be evaluated, a singular mass matrix or a solver failure.
    """
    from scipy.integrate import BDF, DOP853, LSODA, RK23, RK45, Radau

    opts = options or SolverOptions()
    start, stop, method, t_out = _validate(start, stop, step, times, opts)
    warnings_seen: list = []

    def warn_(d: Diagnostic) -> None:
        warnings_seen.append(d.render())
        (warn or _default_warn)(d)

    model = compile_backend(system, backend)
    pv = system.parameter_values(params)
    p = np.array([pv[n] for n in system.parameter_names], dtype=float)
    x0 = np.asarray(system.initial_state(params, initial), dtype=float)
    if not np.all(np.isfinite(x0)):
        k = int(np.flatnonzero(~np.isfinite(x0))[0])
        raise SimulationError(f"initial value of '{system.state_names[k]}' is {x0[k]!r} (must be finite)")
    ufns = _input_functions(system, inputs, warn_)
    nu = len(ufns)
    ubuf = np.zeros(nu)
    in_names = system.input_names
    window = [start, stop]  # inputs are evaluated inside the current segment (one-sided at its ends)
    # constants are set once, unless a controller may overwrite them between calls
    varying = [(k, fn) for k, fn in enumerate(ufns) if controller is not None or not isinstance(fn, _Constant)]
    for k, fn in enumerate(ufns):
        if isinstance(fn, _Constant):
            ubuf[k] = fn.value

    def inputs_at(t):
        if not varying:
            return ubuf
        tt = float(min(max(t, window[0]), window[1]))  # a Python float: -(t > 0.5) works in plain callables
        for k, fn in varying:
            v = fn(tt)
            if not (-math.inf < v < math.inf):
                raise SimulationError(f"input '{in_names[k]}' is {v!r} at t={t:g} (inputs must be finite)")
            ubuf[k] = v
        return ubuf

    if controller is None:
        def u_at(t, x):
            return inputs_at(t)
    else:
        needs_dot = set(getattr(system, "derived_inputs", {}).values())  # their der(u) is unknown

        def u_at(t, x):
            inputs_at(t)
            y = model.outputs(t, x, ubuf, p)
            cmd = controller(t, x, dict(zip(system.output_names, y)))
            for name, val in cmd.items():
                if name in needs_dot:
                    system.require_known_inputs("a controller", SimulationError)
                ubuf[in_names.index(name)] = val
            return ubuf

    der = model.derivatives
    monitor = _Monitor(start, stop, method, progress, warn_, _spectral_radius(der, u_at, p))

    def f(t, x):
        monitor.nfev += 1
        if monitor.nfev & 63 == 0:
            monitor.report(t)
        try:
            return der(t, x, u_at(t, x), p)
        except SimulationError as e:
            raise _locate(e, system) from None

    if t_out is None:
        t_out = _output_grid(start, stop, step)
    edges, bounds = _segments(ufns, start, stop, opts.max_step)
    classes = {"RK45": RK45, "RK23": RK23, "DOP853": DOP853, "Radau": Radau, "BDF": BDF, "LSODA": LSODA}
    kw: dict = dict(rtol=opts.rtol, atol=opts.atol)
    if method in ("BDF", "Radau") and len(x0) > 16:
        kw["jac_sparsity"] = system.jacobian_sparsity()  # few evaluations per Jacobian
    wall = _time.perf_counter()
    xs = np.zeros((len(x0), len(t_out)))
    seg_of = np.zeros(len(t_out), dtype=int)
    x = x0.copy()
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        for s, (a, b) in enumerate(zip(edges[:-1], edges[1:])):
            last = s == len(edges) - 2
            lo = np.searchsorted(t_out, a, "left")
            hi = len(t_out) if last else np.searchsorted(t_out, b, "left")
            seg_of[lo:hi] = s
            delta = min(64 * np.spacing(max(abs(a), abs(b))), 0.25 * (b - a))
            window[0], window[1] = a + delta, b - delta
            if len(x0) == 0:
                continue
            seg_kw = dict(kw, max_step=min(bounds[s], b - a))
            if opts.first_step:
                seg_kw["first_step"] = min(float(opts.first_step), b - a)
            try:
                x = _integrate_segment(classes[method], f, a, b, x, t_out[lo:hi], xs[:, lo:hi], seg_kw,
                                       monitor)
            except _Collapse as c:
                try:
                    u_here = np.array(u_at(c.t, c.x))
                    window[0] = start
                    ref = (start, x0, np.array(u_at(start, x0)))
                except (SimulationError, ArithmeticError, ValueError):
                    u_here, ref = np.array(ubuf), None
                raise _collapse_error(system, c, u_here, p, method, ref) from None
            except SimulationError:
                raise
            except (ValueError, ZeroDivisionError, OverflowError, np.linalg.LinAlgError) as e:
                raise SimulationError(f"solver failed: {e}") from None
    wall = _time.perf_counter() - wall
    ts = t_out
    signals: dict = {}
    for k, n in enumerate(system.state_names):
        signals[n] = xs[k]
    want_inputs = [k for k, n in enumerate(in_names) if n not in system.state_names]
    if system.output_names or record or want_inputs:
        ys = np.empty((len(ts), len(system.output_names)))
        recs = {r: np.empty(len(ts)) for r in record}
        uis = np.empty((len(ts), nu))
        for i, tt in enumerate(ts):
            a, b = edges[seg_of[i]], edges[seg_of[i] + 1]
            delta = min(64 * np.spacing(max(abs(a), abs(b))), 0.25 * (b - a))
            window[0], window[1] = a + delta, b - delta
            xi = xs[:, i]
            ui = u_at(tt, xi)
            uis[i] = ui
            if system.output_names:
                ys[i] = model.outputs(tt, xi, ui, p)
            if record:
                vv = model.variables(tt, xi, ui, p)
                for r in record:
                    if r not in vv:
                        raise SimulationError(f"cannot record '{r}': no such variable")
                    recs[r][i] = vv[r]
        for k, n in enumerate(system.output_names):
            signals[n] = ys[:, k]
        signals.update(recs)
        for k in want_inputs:
            if in_names[k] not in signals:
                signals[in_names[k]] = uis[:, k].copy()
    info = {"method": method, "rtol": opts.rtol, "atol": opts.atol, "nfev": monitor.nfev,
            "steps": monitor.steps, "segments": len(edges) - 1, "backend": model.backend,
            "wall_time": wall, "warnings": warnings_seen}
    return SimulationResult(np.asarray(ts), signals, list(system.state_names), list(system.output_names), info)


def _integrate_segment(cls, f, a: float, b: float, x0, t_out, out, kw: dict, monitor: _Monitor):
    """Integrate from ``a`` to ``b``, writing the state at ``t_out`` into ``out``; returns x(b)."""
    solver = cls(f, a, x0, b, **kw)
    k, n = 0, len(t_out)
    while solver.status == "running":
        message = solver.step()
        if solver.status == "failed":
            raise _Collapse(solver.t, solver.step_size, np.array(solver.y, dtype=float), message)
        monitor.after_step(solver, solver.y)
        if k < n and t_out[k] <= solver.t:
            j = int(np.searchsorted(t_out, solver.t, "right"))
            if j > k:
                dense = solver.dense_output()
                out[:, k:j] = np.asarray(dense(t_out[k:j])).reshape(len(x0), j - k)
                k = j
    if k < n:  # points at b exactly
        out[:, k:] = solver.y[:, None]
    return np.array(solver.y, dtype=float)


def mass_matrix(system: EquationSystem, x, u=None, t: float = 0.0, params=None, backend: str = "numpy"):
    """(M, f) with ``M der(x) = f`` at a point, obtained from the compiled model.

    The residual is affine in ``der(x)``; M and f are extracted exactly from
    the linear solve inside the program (``M = I`` for an explicit model).
    """
    model = compile_backend(system, "numpy")
    pv = system.parameter_values(params)
    p = np.array([pv[n] for n in system.parameter_names], dtype=float)
    uu = np.array([i[2] for i in system.inputs], dtype=float) if u is None else np.asarray(u, dtype=float)
    return model.implicit_form(t, np.asarray(x, dtype=float), uu, p)


def linearize(system: EquationSystem, x0=None, u0=None, t0: float = 0.0, params=None, backend: str = "numpy",
              eps: float = 1e-6, model=None):
    """A, B, C, D of ``dx = f(x,u)``, ``y = g(x,u)`` at an operating point (central differences).

    ``model``: an already compiled model of ``system`` (``derivatives`` and
    ``outputs`` of ``(t, x, u, p)``) to evaluate instead of ``backend``'s.
    """
    if model is None:
        model = compile_backend(system, backend)
    pv = system.parameter_values(params)
    p = np.array([pv[n] for n in system.parameter_names], dtype=float)
    x0 = system.initial_state(params) if x0 is None else np.asarray(x0, dtype=float)
    u0 = np.array([i[2] for i in system.inputs], dtype=float) if u0 is None else np.asarray(u0, dtype=float)
    nx, nu, ny = len(x0), len(u0), len(system.output_names)

    def jac(fun, z0, n_out, which):
        J = np.zeros((n_out, len(z0)))
        for k in range(len(z0)):
            h = eps * max(1.0, abs(z0[k]))
            zp, zm = z0.copy(), z0.copy()
            zp[k] += h
            zm[k] -= h
            J[:, k] = (fun(zp) - fun(zm)) / (2 * h)
        return J

    A = jac(lambda x: model.derivatives(t0, x, u0, p), x0, nx, "x")
    B = jac(lambda u: model.derivatives(t0, x0, u, p), u0, nx, "u")
    C = jac(lambda x: model.outputs(t0, x, u0, p), x0, ny, "x")
    D = jac(lambda u: model.outputs(t0, x0, u, p), u0, ny, "u")
    return A, B, C, D


class ClosedLoop:
    """Close a feedback loop around a compiled model.

    ``controller(t, x, y) -> {input_name: value}`` is called at every
    right-hand-side evaluation, so the loop is continuous (no sample delay).
    ``run(stop, ...)`` forwards to :func:`simulate`.
    """

    def __init__(self, system: EquationSystem, controller: Callable, backend: str = "auto"):
        self.system = system
        self.controller = controller
        self.backend = backend

    def run(self, stop: float, **kw) -> SimulationResult:
        return simulate(self.system, stop, controller=self.controller, backend=self.backend, **kw)
