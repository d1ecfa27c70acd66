"""The ``bondgraph`` command line.

Stage: the outermost layer.  Takes a ``.bg`` file and runs the pipeline
(parse → elaborate → causality → equations → simulate / draw / export),
printing diagnostics exactly as the stages render them
(``file:line:col: error: ...`` with the source line and a caret).

Heavy modules (the language, sympy-based stages, scipy, matplotlib) are
imported inside the subcommands so that ``bondgraph --help`` starts fast.

Exit codes: see :data:`EXIT_CODES`.
"""
from __future__ import annotations

import argparse
import difflib
import math
import os
import sys
import threading
import time
from pathlib import Path
from typing import Callable, Sequence

__all__ = ["main", "build_parser", "EXIT_CODES", "parse_quantity", "input_function", "input_expression"]

EXIT_OK = 0
EXIT_ERROR = 1  # a problem in the model or a file: diagnostics on stderr
EXIT_USAGE = 2  # bad command line (argparse) or a feature not available
EXIT_INTERNAL = 70  # a bug in bondgraph (EX_SOFTWARE)
EXIT_INTERRUPTED = 130

EXIT_CODES = {
    EXIT_OK: "success (for `check`: the model is clean)",
    EXIT_ERROR: "error in the model or a file (diagnostics on stderr)",
    EXIT_USAGE: "usage error (bad options, arguments or values; an output that is an input), "
                "or a feature not available",
    EXIT_INTERNAL: "internal error (a bug in bondgraph; please report it)",
    EXIT_INTERRUPTED: "interrupted (Ctrl-C)",
}

EPILOG = "exit codes:\n" + "\n".join(f"  {k:<4} {v}" for k, v in EXIT_CODES.items()) + \
    "\n\nSet BONDGRAPH_DEBUG=1 to get a Python traceback on internal errors."

PROGRESS_DELAY = 0.8  # seconds before a running step is announced


class CliError(Exception):
    """A user-facing error that is not a BondGraphError (files, options)."""

    def __init__(self, message: str, code: int = EXIT_ERROR):
        super().__init__(message)
        self.code = code


# ----------------------------------------------------------------- progress
class Progress:
    """Progress messages on stderr for steps that take longer than about a second.

    ``with progress.step("compiling equations")`` prints the message only if
    the step is still running after :data:`PROGRESS_DELAY` seconds, and then
    its duration.  ``note`` prints at once.  ``quiet`` silences everything.
    """

    def __init__(self, quiet: bool = False, stream=None):
        self.quiet = quiet
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._lock = threading.Lock()
        self._open_line = False

    def _write(self, text: str, newline: bool = True) -> None:
        with self._lock:
            if self._open_line:
                self.stream.write("\r\033[K" if self.tty else "\n")
                self._open_line = False
            self.stream.write(text + ("\n" if newline else ""))
            self._open_line = not newline
            self.stream.flush()

    def note(self, message: str) -> None:
        if not self.quiet:
            self._write(f"bondgraph: {message}")

    def step(self, message: str) -> "_Step":
        return _Step(self, message)

    def transient(self, message: str) -> None:
        """A message that the next one replaces (on a terminal)."""
        if self.quiet:
            return
        if self.tty:
            self._write(f"bondgraph: {message}", newline=False)
        else:
            self._write(f"bondgraph: {message}")

    def finish(self) -> None:
        with self._lock:
            if self._open_line:
                self.stream.write("\n")
                self.stream.flush()
                self._open_line = False


class _Step:
    def __init__(self, progress: Progress, message: str):
        self.progress = progress
        self.message = message
        self.shown = False
        self._timer: threading.Timer | None = None

    def _show(self) -> None:
        self.shown = True
        self.progress.transient(f"{self.message}…")

    def __enter__(self) -> "_Step":
        self.start = time.perf_counter()
        if not self.progress.quiet:
            self._timer = threading.Timer(PROGRESS_DELAY, self._show)
            self._timer.daemon = True
            self._timer.start()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self._timer is not None:
            self._timer.cancel()
        if self.shown:
            dt = time.perf_counter() - self.start
            status = "done" if exc_type is None else "failed"
            self.progress._write(f"bondgraph: {self.message}… {status} ({dt:.1f} s)")


# ------------------------------------------------------------ value parsing
# Every value typed on the command line goes through bondgraph.lang.values: the
# .bg expression grammar and a closed evaluator.  Nothing reaches eval/sympify.
def _user_value_error(err) -> CliError:
    return CliError(str(err), EXIT_USAGE)


def input_expression(text: str, name: str = "input", unit: str | None = None, at: float = 0.0):
    """An ``--input`` value: a float when it is constant, else a sympy expression of ``t``.

    The syntax is that of :mod:`bondgraph.lang.values`: comparisons are 1 or 0
    (``t>0.1`` is a step at 0.1 s), ``step(x)``, ``ramp(x)``, ``pulse(t0, t1, t)``,
    ``sat(x, lo, hi)``, ``sin``, ``exp``, ... and units (``12 V``), which must
    match the input's declared ``unit``.  The expression is evaluated once at
    ``at`` (the start time) so that ``log(t)`` is reported here, not by the solver.
    """
    import sympy as sp

    from .lang.values import UserValueError, parse_user_expression
    from .model import t as TIME

    where = f"--input {name}"
    try:
        expr = parse_user_expression(text, where=where, names=frozenset({"t"}), unit=unit)
    except UserValueError as e:
        raise _user_value_error(e) from None
    if not expr.free_symbols:
        return float(expr)
    # the expression holds only whitelisted sympy functions, floats and t
    fn = sp.lambdify(TIME, expr, "math")
    try:
        v = float(fn(at))
    except (ArithmeticError, ValueError, TypeError) as e:
        raise CliError(f"{where}={text}: cannot evaluate at t={at:g} ({e})", EXIT_USAGE) from None
    if not math.isfinite(v):
        raise CliError(f"{where}={text}: not a finite number at t={at:g} ({v})", EXIT_USAGE)
    return expr


def input_function(text: str, name: str = "input", unit: str | None = None) -> Callable[[float], float]:
    """A function of ``t`` from an ``--input`` expression (see :func:`input_expression`)."""
    import sympy as sp

    from .model import t as TIME

    value = input_expression(text, name, unit)
    if isinstance(value, float):
        return lambda t, c=value: c
    fn = sp.lambdify(TIME, value, "math")
    return lambda t: float(fn(t))


def parse_quantity(text: str, what: str, declared_unit: str | None = None) -> float:
    """A number, possibly with a unit (``1.5Ohm``, ``0.3 mH``, ``10 rpm``) or a constant
    expression (``2*pi``), in SI; with ``declared_unit``, a unit must be of its dimension."""
    from .lang.values import UserValueError, parse_user_number

    try:
        return parse_user_number(text, where=what, unit=declared_unit)
    except UserValueError as e:
        raise _user_value_error(e) from None


def _assignments(items: Sequence[str] | None, option: str) -> list[tuple[str, str]]:
    out = []
    seen: dict[str, str] = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or not name or not value.strip():
            raise CliError(f"{option} expects NAME=VALUE, got '{item}'", EXIT_USAGE)
        if name in seen:
            raise CliError(f"{option} {name} is given twice ('{seen[name]}' and '{value.strip()}')", EXIT_USAGE)
        seen[name] = value.strip()
        out.append((name, value.strip()))
    return out


def _param_overrides(items: Sequence[tuple[str, str]]) -> dict:
    """``--param`` values for :func:`bondgraph.lang.load_model`.

    Each value is parsed by :func:`bondgraph.lang.values.parse_user_value`: a
    number (SI), a number with a unit (``1.5Ohm``, ``0.3 mH``), a constant
    expression (``2*pi``), a vector ``[1, 2]`` or a matrix ``[[1, 2], [3, 4]]``.
    Scalars with a unit are handed to the language as ``"<SI value> <SI unit>"``,
    which it checks against the parameter's declared unit; everything else as
    floats or lists of floats.  No text the user typed reaches the language.
    """
    from .lang.units import si_unit_name
    from .lang.values import UserValueError, parse_user_value

    out: dict = {}
    for name, value in items:
        try:
            v = parse_user_value(value, where=f"--param {name}")
        except UserValueError as e:
            raise _user_value_error(e) from None
        if not v.shape and v.dim is not None:
            out[name] = f"{v.value!r} {si_unit_name(v.dim)}"
        else:
            out[name] = v.value
    return out


def _check_param_units(model, params: dict) -> None:
    """A ``--param`` given with a unit must match the dimension of the parameter's value."""
    import re

    try:
        from .lang.units import UnitError, parse_unit
    except ImportError:  # pragma: no cover
        return
    for name, value in params.items():
        if not isinstance(value, str) or name not in model.parameters:
            continue
        declared = model.parameters[name].unit
        m = re.fullmatch(r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?\s*(\S+)", value.strip())
        if not declared or not m:
            continue
        try:
            given, want = parse_unit(m.group(1)), parse_unit(declared)
        except UnitError:
            continue
        if given.dim != want.dim:
            raise CliError(f"--param {name}={value}: '{m.group(1)}' is in {given.dim}, but '{name}' "
                           f"is in {want.dim}", EXIT_USAGE)


def _precheck_values(items: Sequence[tuple[str, str]], option: str, names: frozenset) -> None:
    """Syntax, names and cost of ``--input``/``--initial`` values, before the model is loaded."""
    from .lang.values import UserValueError, parse_user_expression

    for name, value in items:
        try:
            parse_user_expression(value, where=f"{option} {name}", names=names)
        except UserValueError as e:
            raise _user_value_error(e) from None


def _initial_overrides(items: Sequence[tuple[str, str]], system) -> dict:
    """``--initial`` values by state name; an element name (``Cc``) stands for its one state (``Cc.q``)."""
    out: dict = {}
    names = system.initial_names  # states, and those of derivative-causal storage (carried over)
    for name, value in items:
        target = name
        if name not in names:
            owned = system.states_of(name)
            if len(owned) == 1:
                target = owned[0]
            elif owned:
                raise CliError(f"--initial {name}: '{name}' has {len(owned)} states; "
                               f"set them one by one ({', '.join(owned)})", EXIT_USAGE)
            else:
                raise CliError(f"--initial {name}: unknown state (states: {', '.join(names) or 'none'})",
                               EXIT_USAGE)
        if target in out:
            raise CliError(f"--initial {name}: state '{target}' is set twice", EXIT_USAGE)
        unit = _state_unit(system, target)
        if unit is None:
            _check_storage_value(system, target, name, value)
        out[target] = parse_quantity(value, f"--initial {name}", unit)
    return out


def _check_storage_value(system, target: str, name: str, value: str) -> None:
    """``--initial c=1V`` on a C whose domain (so the unit of q) is unknown: a value
    with a unit must still be a C's or an I's state in some domain, not an effort."""
    from .equations import STATE_UNITS
    from .lang.values import UserValueError, parse_user_number

    kind = next((s.kind for s in system.states if s.name == target), "")
    if kind not in ("C.q", "I.p"):
        return
    units = sorted({u for (k, _d), u in STATE_UNITS.items() if k == kind[0]})
    for unit in ["1"] + units:
        try:
            parse_user_number(value, where=f"--initial {name}", unit=unit)
            return
        except UserValueError:
            continue
    what = "a charge, displacement or angle" if kind == "C.q" else "a momentum or flux linkage"
    raise CliError(f"--initial {name}: '{target}' is the {kind} of {kind[0]} '{target.rsplit('.', 1)[0]}', "
                   f"{what} ({', '.join(units)}), so '{value}' cannot be its value"
                   + ("; for a voltage or force e across a C, give q = C*e" if kind == "C.q" else ""),
                   EXIT_USAGE)


def _state_unit(system, name: str) -> str | None:
    """The declared unit of state ``name`` (None when unknown: no check)."""
    return next((getattr(s, "unit", None) for s in system.states if s.name == name), None)


# ------------------------------------------------------------ option values
SOLVERS = ("LSODA", "RK45", "DOP853", "Radau", "BDF", "RK23")
MAX_OUTPUT_POINTS = 1_000_000   # rows of a simulation result
MAX_SOLVER_STEPS = 10_000_000   # (stop - start) / max_step
RTOL_MIN = 100 * 2.220446049250313e-16  # scipy raises smaller rtol to this, with a warning
MIN_SPAN = 1e-15                # s: shorter spans drive the solver's step into subnormal numbers


def _number_option(option: str, *, low: float | None = None, low_open: bool = True,
                   high: float | None = None, high_open: bool = True, unit: str | None = None,
                   integer: bool = False):
    """An argparse ``type=`` that accepts only a finite number in the given range.

    ``unit`` (``"s"``) also accepts a number with a unit of that dimension
    (``--stop 500ms``).  The message names the option and the rule.
    """
    parts = []
    if low is not None:
        parts.append(f"{'>' if low_open else '>='} {low:g}")
    if high is not None:
        parts.append(f"{'<' if high_open else '<='} {high:g}")
    kind = "an integer" if integer else "a finite number"
    rule = f"must be {kind}" + (f" {' and '.join(parts)}" if parts else "")

    def convert(text: str):
        s = text.strip()
        try:
            x = int(s) if integer else float(s)
        except ValueError:
            if integer or unit is None:
                raise argparse.ArgumentTypeError(f"{rule}, got '{text}'") from None
            from .lang.values import UserValueError, parse_user_number

            try:
                x = parse_user_number(s, where=option, unit=unit)
            except UserValueError as e:
                raise argparse.ArgumentTypeError(f"{rule}, got '{text}' ({e.reason})") from None
        bad = not math.isfinite(x)
        if low is not None and not bad:
            bad = x <= low if low_open else x < low
        if high is not None and not bad:
            bad = x >= high if high_open else x > high
        if bad:
            raise argparse.ArgumentTypeError(f"{rule}, got {text.strip()}")
        return x

    convert.__name__ = option  # argparse names the type in some messages
    return convert


_NO_TOLERANCE = "none"


def _tolerance_option(text: str):
    """``--tolerance``: a number in (0, 1), or ``none`` (no DefaultExperiment tolerance)."""
    if text.strip().lower() == _NO_TOLERANCE:
        return _NO_TOLERANCE
    return _number_option("--tolerance", low=0.0, high=1.0)(text)


_tolerance_option.__name__ = "--tolerance"


def _solver_name(text: str) -> str:
    for name in SOLVERS:
        if text.strip().lower() == name.lower():
            return name
    close = difflib.get_close_matches(text.strip().upper(), [s.upper() for s in SOLVERS], n=1)
    hint = f" (did you mean {SOLVERS[[s.upper() for s in SOLVERS].index(close[0])]}?)" if close else ""
    raise argparse.ArgumentTypeError(f"unknown solver '{text}'{hint}; choose from {', '.join(SOLVERS)}")


_solver_name.__name__ = "--solver"


def _check_time_grid(args) -> None:
    """--start/--stop/--step/--max-step together: a span and a sane number of points and steps."""
    start = args.start
    span = args.stop - start
    if not span > 0:
        raise CliError(f"--stop: must be after --start ({args.start:g} s), got {args.stop:g}", EXIT_USAGE)
    if not math.isfinite(span):
        raise CliError("--stop - --start is not a finite number", EXIT_USAGE)
    if span < MIN_SPAN:
        raise CliError(f"--stop: the simulated span {span:g} s is shorter than {MIN_SPAN:g} s; "
                       "express the model in a larger time unit", EXIT_USAGE)
    scale = max(abs(start), abs(args.stop))
    if span < 1e-9 * scale:
        raise CliError(f"--stop: the span {span:g} s is too small to resolve at t = {scale:g} s", EXIT_USAGE)
    if args.step is not None:
        points = span / args.step
        if points > MAX_OUTPUT_POINTS:
            raise CliError(f"--step {args.step:g}: gives {points:.3g} output points over {span:g} s "
                           f"(at most {MAX_OUTPUT_POINTS:,}); use a larger --step", EXIT_USAGE)
        if args.step < 1e-12 * scale:
            raise CliError(f"--step {args.step:g}: too small to resolve at t = {scale:g} s", EXIT_USAGE)
    if args.max_step is not None and span / args.max_step > MAX_SOLVER_STEPS:
        raise CliError(f"--max-step {args.max_step:g}: needs at least {span / args.max_step:.3g} solver steps "
                       f"over {span:g} s (at most {MAX_SOLVER_STEPS:,}); use a larger --max-step", EXIT_USAGE)


# ----------------------------------------------------------------- pipeline
def _model_path(path: str) -> Path:
    p = Path(path)
    if not p.exists():
        raise CliError(f"{path}: no such file")
    if p.is_dir():
        raise CliError(f"{path}: is a directory, expected a .bg file")
    if not os.access(p, os.R_OK):
        raise CliError(f"{path}: permission denied")
    return p


def _load(path: str, progress: Progress, params: dict | None = None, initial: dict | None = None,
          top: str | None = None):
    """Parse and elaborate ``path`` into a Model (parameter overrides applied by the language)."""
    p = _model_path(path)
    with progress.step(f"loading {p.name}"):
        try:
            from .lang import load_model
        except ImportError as e:
            raise CliError(f"the .bg language is not available in this installation ({e})") from None
        kwargs = {}
        if params:
            kwargs["params"] = params
        if initial:
            kwargs["initial"] = initial
        if top:
            kwargs["top"] = top
        from .errors import ElaborationError

        try:
            return load_model(str(p), **kwargs)
        except ElaborationError as err:
            _unknown_override_names(err)
            raise


def _unknown_override_names(err) -> None:
    """``--param kk=2``: the language reports an unknown override name without a
    place in the file; on the command line it is a usage error naming the option."""
    import re

    options = {"parameter": "--param", "state": "--initial", "component or model": "--top"}
    lines = []
    for d in err.diagnostics:
        m = re.match(r"(?:unknown|no) (parameter|state|component or model)(?: named)? '([^']*)'", d.message)
        if d.span is not None or m is None:
            return
        lines.append(f"{options[m.group(1)]} {m.group(2)}: {d.message}")
    if lines:
        raise CliError("\nbondgraph: error: ".join(lines), EXIT_USAGE)


def _compile(model, progress: Progress):
    from .causality import assign_causality
    from .equations import derive_equations

    with progress.step("assigning causality"):
        cg = assign_causality(model)
    with progress.step("deriving equations"):
        return derive_equations(cg)


def _output_path(path: str, model_file: str | Sequence[str], option: str,
                 suffixes: Sequence[str] | None = None) -> Path:
    """Check an output file name before any work is done.

    Refused (exit 2): an empty name, an unsupported suffix, and a file that is
    one of the inputs: the same name, a symbolic link or a hard link to it
    (compared with :func:`os.path.samefile`).  The file itself is written
    later, atomically (:mod:`bondgraph.fileio`).
    """
    from .fileio import OutputError, check_not_input

    if not path or not path.strip():
        raise CliError(f"{option}: the file name is empty", EXIT_USAGE)
    inputs = [model_file] if isinstance(model_file, (str, os.PathLike)) else list(model_file)
    out = Path(path)
    try:
        check_not_input(out, inputs, option=option)
    except OutputError as e:
        if any(Path(i).resolve() == out.resolve() for i in inputs[:1]):
            raise CliError(f"{option} {path}: refusing to overwrite the model file", EXIT_USAGE) from None
        raise CliError(e.message, EXIT_USAGE) from None
    if suffixes is not None and out.suffix.lower() not in suffixes:
        raise CliError(f"{option} {path}: unsupported file type '{out.suffix or '(none)'}' "
                       f"(use {', '.join(suffixes)})", EXIT_USAGE)
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise CliError(f"{option} {path}: directory '{parent}' does not exist")
    if out.is_dir():
        raise CliError(f"{option} {path}: is a directory")
    return out


def _model_files(model, model_file: str) -> list[str]:
    """The model file and every file its elements, parameters and bonds came from (imports)."""
    files = [model_file]
    seen = set()
    for table in ("elements", "parameters", "inputs", "outputs", "integrators"):
        for obj in (getattr(model, table, None) or {}).values():
            span = getattr(obj, "span", None)
            f = getattr(span, "file", None)
            if f and f not in seen:
                seen.add(f)
                files.append(f)
    for b in getattr(model, "bonds", None) or []:
        f = getattr(getattr(b, "span", None), "file", None)
        if f and f not in seen:
            seen.add(f)
            files.append(f)
    files = [f for f in files if os.path.exists(f)]
    return files + _data_files(files)


def _data_files(bg_files: Sequence[str]) -> list[str]:
    """The JSON files named by ``data`` statements of the given ``.bg`` files (best effort)."""
    try:
        from .lang import ast, parse
        from .lang.search_path import find_file, search_path
    except ImportError:  # pragma: no cover
        return []
    out: list[str] = []
    for f in dict.fromkeys(bg_files):
        try:
            module = parse(Path(f).read_text(encoding="utf-8"), f)
        except Exception:  # noqa: BLE001 - it was loaded once already; nothing to add
            continue
        dirs = search_path(Path(f).parent)
        stack = list(module.items)
        while stack:
            item = stack.pop()
            if isinstance(item, ast.Data):
                found = find_file(item.path, dirs)
                if found is not None:
                    out.append(str(found))
            stack.extend(x for x in getattr(item, "body", ()) or () if isinstance(x, ast.Node))
    return out


def _check_outputs(outputs: Sequence[tuple[str, Path | None]], inputs: Sequence[str]) -> None:
    """Outputs must differ from every input (imports included) and from each other."""
    from .fileio import OutputError, check_not_input

    done: list[tuple[str, Path]] = []
    for option, out in outputs:
        if out is None:
            continue
        try:
            check_not_input(out, inputs, option=option)
        except OutputError as e:
            raise CliError(e.message, EXIT_USAGE) from None
        for other_option, other in done:
            if out.resolve() == other.resolve() or (out.exists() and other.exists() and os.path.samefile(out, other)):
                raise CliError(f"{option} {out}: the same file as {other_option}", EXIT_USAGE)
        done.append((option, out))


# ----------------------------------------------------------------- commands
def _short(names: Sequence[str], limit: int = 12) -> str:
    if not names:
        return "none"
    more = f" ... (+{len(names) - limit} more)" if len(names) > limit else ""
    return ", ".join(names[:limit]) + more


def _library_components(path: str) -> list | None:
    """The components of a file without a ``model`` block (a library), or None."""
    from .lang import ast
    from .lang.elaborate import load_module

    module = load_module(_model_path(path))
    own = [c for c in module.items if isinstance(c, ast.Component)]
    if not own or any(c.is_model for c in own):
        return None
    return own


def _check_library(args, progress: Progress, components: list) -> int:
    """``bondgraph check LIBRARY.bg``: elaborate every component of a file that has
    no ``model`` block; derive the equations of those that stand alone."""
    from .errors import BondGraphError, CausalityError, EquationError
    from .lang import ast

    lines, errors = [], []
    for comp in components:
        ports = [st.name for st in comp.body if isinstance(st, ast.Port)]
        try:
            model = _load(args.file, progress, top=comp.name)
        except BondGraphError as err:
            errors.append(err)
            continue
        nb = len(model.bonds)
        size = f"{len(model.elements)} elements, {nb} bond{'s' if nb != 1 else ''}"
        try:
            system = _compile(model, progress)
        except (CausalityError, EquationError) as err:
            if not ports:
                errors.append(err)
                continue
            # a component is made to be bonded: with open ports, what sets its flows and
            # efforts is outside it
            lines.append(f"  {comp.name}: ok: {size}; ports {', '.join(ports)} (causality and "
                         f"equations are checked in a model that bonds them)")
            continue
        n = len(system.states)
        lines.append(f"  {comp.name}: ok: {size}, {n} state{'s' if n != 1 else ''}, equations derived")
    for err in errors:
        print(str(err), file=sys.stderr)
    n = len(components)
    status = "ok" if not errors else f"{len(errors)} of {n} with errors"
    print(f"{args.file}: {status}: no top-level model; {n} component{'s' if n != 1 else ''} checked "
          f"(check one as a model with --top NAME)", file=sys.stdout)
    for line in lines:
        print(line, file=sys.stdout)
    return EXIT_ERROR if errors else EXIT_OK


def cmd_check(args, progress: Progress) -> int:
    from .report import summary

    if args.top is None:
        components = _library_components(args.file)
        if components is not None:
            return _check_library(args, progress, components)
    model = _load(args.file, progress, top=args.top)
    system = _compile(model, progress)
    s = summary(system)
    out = sys.stdout
    print(f"{args.file}: ok: model '{s['name']}': {s['elements']} elements, {s['bonds']} bonds", file=out)
    states = system.state_names
    print(f"  states ({len(states)}): {_short(states)}", file=out)
    print(f"  inputs ({s['inputs']}): {_short(s['input_names'])}", file=out)
    if s["derived_inputs"]:
        print(f"  input derivatives ({len(s['derived_inputs'])}, computed from the inputs for "
              f"derivative causality): {_short(s['derived_inputs'])}", file=out)
    print(f"  parameters: {s['parameters']}", file=out)
    print(f"  outputs ({s['outputs']}): {_short(system.output_names)}", file=out)
    dc = s["derivative_causality"]
    print(f"  derivative causality: {_short(dc)}", file=out)
    if s["virtual"]:
        print(f"  generalised velocities/efforts: {_short(s['virtual'])}", file=out)
    loops = s["algebraic_loops"]
    if loops:
        print(f"  algebraic loops ({len(loops)}):", file=out)
        for size, linear, implicit, origins in loops:
            kind = "linear" if linear else "nonlinear"
            extra = ", implicit form M(x)·der(x) = f" if implicit else ""
            where = ", ".join(origins[:6]) + (" ..." if len(origins) > 6 else "")
            print(f"    size {size}, {kind}{extra}: {where}", file=out)
    else:
        print("  algebraic loops: none", file=out)
    print(f"  form: {'explicit ODE' if s['explicit'] else 'implicit M(x)·der(x) = f'}", file=out)
    for note in system.notes:
        print(f"{args.file}: note: {note}", file=sys.stderr)
    return EXIT_OK


def cmd_equations(args, progress: Progress) -> int:
    if args.standalone and args.format != "latex":
        raise CliError(f"--standalone makes a complete LaTeX document: use it with --format latex "
                       f"(not {args.format})", EXIT_USAGE)
    out_path = _output_path(args.output, args.file, "-o") if args.output is not None else None
    model = _load(args.file, progress, top=args.top)
    inputs = _model_files(model, args.file)
    _check_outputs([("-o", out_path)], inputs)
    system = _compile(model, progress)
    from . import report

    if args.format == "latex":
        text = report.equations_latex(system, standalone=args.standalone)
    elif args.format == "json":
        import json

        text = json.dumps(report.equations_json(system), indent=2) + "\n"
    else:
        text = report.equations_text(system)
    if out_path is not None:
        from .fileio import write_text

        write_text(out_path, text, inputs=inputs, option="-o")
        progress.note(f"wrote {out_path}")
    else:
        sys.stdout.write(text)
    return EXIT_OK


def _read_inputs_csv(path: str, input_names: Sequence[str]) -> dict:
    """The ``--inputs`` table: every cell is read with ``float()`` (never evaluated).

    Uses :func:`bondgraph.inputs.read_input_table` (cell-located errors) when
    the installation has it.
    """
    try:
        from .inputs import read_input_table
    except ImportError:
        read_input_table = None
    if read_input_table is not None:
        if not Path(path).exists():  # said like a missing model file, with the option
            raise CliError(f"--inputs {path}: no such file")
        if Path(path).is_dir():
            raise CliError(f"--inputs {path}: is a directory, expected a .csv file")
        return read_input_table(path, input_names)
    import numpy as np

    p = Path(path)
    if not p.is_file():
        raise CliError(f"--inputs {path}: no such file")
    try:
        with open(p, encoding="utf-8") as fh:
            header = fh.readline()
        cols = [c.strip().strip('"') for c in header.lstrip("#").strip().split(",")]
        data = np.loadtxt(p, delimiter=",", skiprows=1, ndmin=2)
    except (OSError, ValueError, UnicodeDecodeError) as e:
        raise CliError(f"--inputs {path}: cannot read the table ({e})") from None
    if "time" not in cols:
        raise CliError(f"--inputs {path}: needs a 'time' column (columns: {', '.join(cols)})")
    if data.shape[1] != len(cols):
        raise CliError(f"--inputs {path}: {len(cols)} column names but {data.shape[1]} columns of data")
    time_col = data[:, cols.index("time")]
    if len(time_col) < 1 or np.any(np.diff(time_col) < 0):
        raise CliError(f"--inputs {path}: the time column must be non-empty and increasing")
    tables = {}
    for k, c in enumerate(cols):
        if c == "time":
            continue
        if c not in input_names:
            raise CliError(f"--inputs {path}: column '{c}' is not an input of the model "
                           f"(inputs: {', '.join(input_names) or 'none'})")
        tables[c] = (time_col, data[:, k])
    return tables


def _backend_name(requested: str) -> str:
    if requested != "auto":
        return requested
    import importlib.util

    try:
        have_c = importlib.util.find_spec("bondgraph.codegen.c") is not None
    except (ImportError, ValueError):
        have_c = False
    return "auto" if have_c else "numpy"


def cmd_simulate(args, progress: Progress) -> int:
    _check_time_grid(args)
    sources = [args.file] + ([args.inputs] if args.inputs else [])
    out_csv = _output_path(args.output, sources, "--output") if args.output is not None else None
    out_plot = (_output_path(args.plot, sources, "--plot", (".png", ".svg", ".pdf"))
                if args.plot is not None else None)
    _check_outputs([("--output", out_csv), ("--plot", out_plot)], sources)
    params_raw = _assignments(args.param, "--param")
    inputs_raw = _assignments(args.input, "--input")
    initial_raw = _assignments(args.initial, "--initial")

    params = _param_overrides(params_raw)
    _precheck_values(inputs_raw, "--input", frozenset({"t"}))  # before the (slow) model load
    _precheck_values(initial_raw, "--initial", frozenset())
    model = _load(args.file, progress, params=params, top=args.top)
    _check_param_units(model, params)
    sources = _model_files(model, args.file) + sources[1:]
    _check_outputs([("--output", out_csv), ("--plot", out_plot)], sources)
    system = _compile(model, progress)
    initial = _initial_overrides(initial_raw, system)
    inputs: dict = {}
    if args.inputs:
        inputs.update(_read_inputs_csv(args.inputs, system.input_names))
    for name, value in inputs_raw:
        if name not in system.input_names:
            raise CliError(f"--input {name}: unknown input (inputs: {', '.join(system.input_names) or 'none'})",
                           EXIT_USAGE)
        unit = next((u for n, _s, _d, u in system.inputs if n == name), None)
        inputs[name] = input_expression(value, name, unit=unit, at=args.start)

    from .simulate import SolverOptions, compile_backend, format_progress, simulate

    backend = _backend_name(args.backend)
    with progress.step("generating code" if backend == "numpy" else "compiling the model"):
        compile_backend(system, backend, progress=progress.note if not progress.quiet else None)
    opts = SolverOptions()
    if args.solver:
        opts.method = args.solver
    if args.rtol is not None:
        opts.rtol = args.rtol
    if args.atol is not None:
        opts.atol = args.atol
    if args.max_step is not None:
        opts.max_step = args.max_step

    started = time.perf_counter()
    last = [0.0]

    def on_time(t: float, fraction: float, eta: float | None) -> None:
        now = time.perf_counter()
        if now - started > PROGRESS_DELAY and now - last[0] > (0.2 if progress.tty else 1.0):
            last[0] = now
            progress.transient(format_progress(t, args.stop, fraction, eta))

    record = list(args.record or [])
    known = {str(v) for v in system.variables()}
    columns = set(system.state_names) | set(system.output_names)
    for r in [r for r in record if r not in known and r in columns]:
        progress.note(f"note: --record {r}: '{r}' is a state or an output, a column of the results "
                      f"already (--record adds bond efforts and flows)")
        record.remove(r)
    for r in record:
        if r not in known:
            close = difflib.get_close_matches(r, sorted(known), n=3)
            hint = f" (did you mean {', '.join(close)}?)" if close else " (`bondgraph equations` lists the names)"
            raise CliError(f"--record {r}: no such variable{hint}", EXIT_USAGE)
    try:
        result = simulate(system, args.stop, start=args.start, step=args.step, inputs=inputs, initial=initial,
                          record=record, options=opts, backend=backend,
                          progress=None if progress.quiet else on_time)
    except (ValueError, TypeError) as e:
        from .errors import BondGraphError

        if isinstance(e, BondGraphError):
            raise
        raise CliError(f"simulation failed: {e}") from None
    finally:
        progress.finish()
    result.info["units"] = {**{n: u for n, _e, u in system.outputs if u},
                            **{s.name: s.unit for s in system.states if s.unit}}
    columns = list(system.state_names) + [n for n in system.output_names if n not in system.state_names]
    columns += [r for r in record if r not in columns]
    if out_csv is not None:
        result.to_csv(out_csv, columns=columns, inputs=sources, units=args.csv_header == "units")
        progress.note(f"wrote {out_csv} ({len(result.time)} rows, {len(columns) + 1} columns)")
    if out_plot is not None:
        with progress.step("plotting"):
            result.plot(path=out_plot, title=f"{system.name} ({Path(args.file).name})")
        progress.note(f"wrote {out_plot}")
    if out_csv is None:
        info = result.info
        print(f"simulated '{system.name}' to t={result.time[-1]:g} s: {len(result.time)} samples, "
              f"{info.get('method')} rtol={info.get('rtol'):g} atol={info.get('atol'):g}, "
              f"{info.get('nfev')} evaluations, {info.get('backend')} backend, {info.get('wall_time', 0):.3f} s")
        if columns:
            w = max(len(c) for c in columns)
            print("final values:")
            units = result.info["units"]
            for c in columns:
                u = f" {units[c]}" if c in units else ""
                print(f"  {c.ljust(w)}  {result[c][-1]:.10g}{u}")
    return EXIT_OK


def cmd_draw(args, progress: Progress) -> int:
    from .draw import DRAW_FORMATS

    out = _output_path(args.output, args.file, "-o", DRAW_FORMATS)
    model = _load(args.file, progress, top=args.top)
    _check_outputs([("-o", out)], _model_files(model, args.file))
    with progress.step("drawing"):
        from .draw import draw

        draw(model, out, seed=args.seed)
    progress.note(f"wrote {out}")
    return EXIT_OK


def cmd_export_fmu(args, progress: Progress) -> int:
    if args.step_size is not None and args.stop_time is not None and args.step_size > args.stop_time:
        raise CliError(f"argument --step-size: must not be longer than --stop-time ({args.stop_time:g} s), "
                       f"got {args.step_size:g}", EXIT_USAGE)
    out = _output_path(args.output, args.file, "-o", (".fmu",))
    if out.exists() and not args.force:
        raise CliError(f"-o {args.output}: the file exists already (pass --force to replace it)")
    from .export import export_fmu

    params = _param_overrides(_assignments(args.param, "--param"))
    model = _load(args.file, progress, params=params, top=args.top)
    _check_param_units(model, params)
    _check_outputs([("-o", out)], _model_files(model, args.file))
    system = _compile(model, progress)
    solver = {k: v for k, v in (("solver", args.cs_solver), ("rtol", args.rtol), ("atol", args.atol),
                                ("max_step", args.max_step), ("stop_time", args.stop_time),
                                ("step_size", args.step_size))
              if v is not None}
    if args.tolerance is not None:
        solver["tolerance"] = None if args.tolerance == _NO_TOLERANCE else args.tolerance
    elif args.rtol is not None and args.fmi_type != "me":
        progress.note(f"note: an importer's default Co-Simulation run uses the DefaultExperiment tolerance "
                      f"(1e-8) instead of --rtol {args.rtol:g}; pass --tolerance {args.rtol:g} to make them "
                      f"agree, or --tolerance none")
    with progress.step("building the FMU"):
        export_fmu(system, str(out), fmi_type=args.fmi_type, overwrite=args.force, outputs=args.outputs,
                   progress=None if progress.quiet else progress.note, **solver)
    progress.note(f"wrote {out}")
    return EXIT_OK


def cmd_export_urdf(args, progress: Progress) -> int:
    out = _output_path(args.output, args.file, "-o", (".urdf", ".xml"))
    model = _load(args.file, progress, top=args.top)
    inputs = _model_files(model, args.file)
    _check_outputs([("-o", out)], inputs)
    with progress.step("recovering the kinematic tree"):
        from .export.urdf import write_urdf

        warnings = write_urdf(model, out, inputs=inputs, source=Path(args.file).name)
    for text in warnings:
        print(f"{args.file}: warning: {text}", file=sys.stderr)
    progress.note(f"wrote {out}")
    return EXIT_OK


def cmd_crosscheck(args, progress: Progress) -> int:
    from .resources import robots_dir

    if args.robot != "finger":
        from .robot_crosscheck import cli_crosscheck

        return cli_crosscheck(args, progress, load=_load, compile_=_compile, output_path=_output_path,
                              backend=_backend_name(args.backend), error=CliError)
    path = args.file or str(robots_dir() / "finger.bg")
    if not Path(path).exists():
        raise CliError(f"{path}: no such file (give the chain model as FILE)")
    sources = [path] + [f for f in (args.reference, args.flow) if f]
    out = (_output_path(args.plot, sources, "--plot", (".png", ".svg", ".pdf"))
           if args.plot is not None else None)
    model = _load(path, progress, top=args.top)
    from .crosscheck import crosscheck_chain
    from .reference import finger_model
    from .robot_crosscheck import chain_contract, check_contract

    with progress.step("loading the Lagrange reference"):
        ref = finger_model(args.reference)
    want_in, want_out = chain_contract(ref.n)  # before the (long) compile
    check_contract(model, inputs=want_in, outputs=want_out, command="crosscheck",
                   contract=f"a serial chain of {ref.n} joints (the reference's), with torques as inputs "
                            f"and joint angles [rad] and rates [rad/s] as outputs")
    system = _compile(model, progress)
    flow_system = None
    efforts = [e.strip() for e in (args.efforts or "").split(",") if e.strip()]
    if args.flow is not None:
        flow_path = args.flow or str(robots_dir() / "finger_flow.bg")
        flow_system = _compile(_load(flow_path, progress), progress)
        efforts = efforts or [f"tau{i + 1}" for i in range(ref.n)]
    rep = crosscheck_chain(system, ref, system_flow=flow_system, effort_names=efforts, n_points=args.points,
                           backend=_backend_name(args.backend), closed=not args.no_closed_loop,
                           progress=None if progress.quiet else progress.note)
    print(f"crosscheck of '{system.name}' ({Path(path).name}) against the Lagrange reference:")
    for line in rep.lines():
        print(f"  {line}")
    if out is not None:
        from .plotting import plot_tracking

        key = "closed_loop" if "closed_loop" in rep.results else "open_loop"
        res, taus, torque_time = rep.results[key]
        plot_tracking(res, taus, ref.n, path=out, torque_time=torque_time,
                      title=f"{system.name}: {key.replace('_', ' ')} (cf. thesis Figs 3.25, 3.40)")
        progress.note(f"wrote {out}")
    return EXIT_OK


# ------------------------------------------------------------------- parser
#: ``crosscheck --robot`` names (bondgraph.robot_crosscheck.ROBOTS, plus the finger)
CROSSCHECK_ROBOTS = ("finger", "upper_body", "mobile_manipulator", "mobile_manipulator_hands", "assistant")

class _Formatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the layout of examples and epilogs; descriptions are pre-wrapped by :func:`_wrap`."""


def _wrap(text: str) -> str:
    """Wrap each prose paragraph of ``text``; paragraphs starting with 'examples:' stay as written."""
    import shutil
    import textwrap

    width = min(shutil.get_terminal_size((80, 24)).columns, 100) - 2
    paras = text.split("\n\n")
    return "\n\n".join(p if p.startswith("examples:") else textwrap.fill(p, width) for p in paras)


def build_parser() -> argparse.ArgumentParser:
    """The argparse parser of ``bondgraph`` (all subcommands)."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS,
                        help="no progress messages on stderr")
    parser = argparse.ArgumentParser(
        prog="bondgraph",
        description=_wrap("Bond-graph modelling toolkit: check .bg models, print their equations, "
                          "simulate, draw and export them as FMUs. Run 'bondgraph COMMAND --help' "
                          "for the options of a command."),
        epilog=EPILOG, formatter_class=_Formatter)
    parser.add_argument("-q", "--quiet", action="store_true", default=False, help="no progress messages on stderr")
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    def add(name, help_, description):
        p = sub.add_parser(name, help=help_, description=_wrap(description), epilog=EPILOG,
                           formatter_class=_Formatter, parents=[common])
        p.add_argument("file", metavar="FILE", help="the .bg model file")
        p.add_argument("--top", metavar="NAME",
                       help="the model or component to use when FILE defines several models")
        return p

    p = add("check", "parse a model, assign causality and derive its equations; report problems",
            "Parse and elaborate FILE, assign causality and derive the equations. Prints every "
            "diagnostic (file:line:col: error: ...) or a summary: states, derivative-causality "
            "elements, generalised velocities and algebraic loops. A file without a model block (a "
            "library) is checked component by component. Exit 0 when the model is clean.")
    p.set_defaults(func=cmd_check)

    p = add("equations", "print the causal equations (text, LaTeX or JSON)",
            "Print the equations of FILE in causal order: states with initial values, inputs, "
            "parameters, assignments and algebraic blocks, outputs and notes.")
    p.add_argument("-f", "--format", choices=("text", "latex", "json"), default="text",
                   help="output format (default: text)")
    p.add_argument("--standalone", action="store_true", help="with --format latex: a complete LaTeX document")
    p.add_argument("-o", "--output", metavar="OUT", help="write to OUT instead of stdout (overwritten)")
    p.set_defaults(func=cmd_equations)

    p = add("simulate", "simulate a model; write CSV and/or a plot",
            "Simulate FILE from t=0 to --stop. Without --output, prints the final values of the "
            "states and outputs. The CSV has a 'time' column, one column per state (named by "
            "instance path, e.g. motor.L.p) and one per declared output (named by the output), "
            "each with its unit in brackets ('time [s]', 'motor.L.p [V*s]', 'v_C [V]'). "
            "Existing output files are overwritten; the model file never is.\n\n"
            "examples:\n"
            "  bondgraph simulate rc.bg --stop 1 --input U='12*(t>0.1)' --output rc.csv\n"
            "  bondgraph simulate motor.bg --stop 2 --param Ra=1.5Ohm --plot motor.png\n"
            "  bondgraph simulate arm.bg --stop 5 --inputs torque.csv --solver Radau")
    p.add_argument("--stop", type=_number_option("--stop", unit="s"), required=True, metavar="T",
                   help="stop time [s] (a unit is allowed: 500ms)")
    p.add_argument("--start", type=_number_option("--start", unit="s"), default=0.0, metavar="T0",
                   help="start time [s] (default 0)")
    p.add_argument("--step", type=_number_option("--step", low=0.0, unit="s"), metavar="DT",
                   help=f"output interval [s] (default: (stop-start)/500; at most {MAX_OUTPUT_POINTS:,} points)")
    p.add_argument("--param", action="append", metavar="NAME=VALUE",
                   help="override a parameter by name (Ra, motor.Ra); plain numbers are SI, or give a unit "
                        "(Ra=1.5Ohm, L=0.3mH), checked against the declared one; repeatable")
    p.add_argument("--input", action="append", metavar="NAME=EXPR",
                   help="an input as an expression in t: U='12*(t>0.1)', U='5*sin(2*pi*t)'; "
                        "comparisons are steps (1 or 0); repeatable")
    p.add_argument("--inputs", metavar="FILE.csv",
                   help="input table: a 'time' column and one column per input (linear interpolation)")
    p.add_argument("--initial", action="append", metavar="NAME=VALUE",
                   help="override the initial value of a state, by state name (Cc.q=1e-6) or by "
                        "element (Cc=1e-6); repeatable")
    p.add_argument("-o", "--output", metavar="OUT.csv", help="write the results as CSV (overwritten)")
    p.add_argument("--csv-header", choices=("units", "names"), default="units",
                   help="CSV column names: 'units' (default) adds the unit, as in 'time [s]' and "
                        "'v_C [V]'; 'names' writes the signal names alone")
    p.add_argument("--plot", metavar="OUT.png", help="plot the outputs (or states) to a .png, .svg or .pdf file")
    p.add_argument("--record", action="append", metavar="VAR",
                   help="also record a bond effort or flow by name (e.g. motor.Lar.f, b12.e); repeatable; "
                        "`bondgraph equations` lists the names")
    p.add_argument("--solver", metavar="NAME", type=_solver_name,
                   help="scipy solve_ivp method: LSODA (default), RK45, DOP853, Radau, BDF, RK23")
    p.add_argument("--rtol", type=_number_option("--rtol", low=RTOL_MIN, low_open=False, high=1.0),
                   metavar="R", help="relative tolerance, 2.2e-14 <= R < 1 (default 1e-6)")
    p.add_argument("--atol", type=_number_option("--atol", low=0.0), metavar="A",
                   help="absolute tolerance, A > 0 (default 1e-9)")
    p.add_argument("--max-step", type=_number_option("--max-step", low=0.0, unit="s"), metavar="H",
                   help="largest solver step [s]")
    p.add_argument("--backend", choices=("auto", "numpy", "c"), default="auto",
                   help="generated code: C (compiled with gcc), NumPy, or auto (C when available)")
    p.set_defaults(func=cmd_simulate)

    p = add("draw", "draw the bond graph (SVG, PNG or PDF)",
            "Draw FILE's bond graph: power half-arrows, causal strokes (the bar marks the end that "
            "receives the effort), vector bonds double-lined with their dimension, derivative "
            "causality in red, generalised velocities dashed.")
    p.add_argument("-o", "--output", required=True, metavar="OUT.svg", help="output file (.svg, .png or .pdf)")
    p.add_argument("--seed", type=int, default=1, help="layout seed (default 1)")
    p.set_defaults(func=cmd_draw)

    p = add("export-fmu", "export an FMI 2.0 FMU (Model Exchange and/or Co-Simulation)",
            "Generate C code for FILE, compile it and package an FMI 2.0 FMU.")
    p.add_argument("-o", "--output", required=True, metavar="OUT.fmu", help="the .fmu file to write")
    p.add_argument("--fmi-type", choices=("me", "cs", "both"), default="both",
                   help="Model Exchange, Co-Simulation or both (default: both)")
    p.add_argument("--param", action="append", metavar="NAME=VALUE",
                   help="parameter start value in the FMU (units allowed); repeatable")
    p.add_argument("--force", action="store_true", help="replace OUT.fmu if it exists already")
    p.add_argument("--cs-solver", choices=("dopri5", "rodas4", "dop853", "bdf", "auto"),
                   help="default embedded Co-Simulation solver: Dormand-Prince 5(4), stiff RODAS4, DOP853 "
                        "(order 8), stiff BDF, or auto (DOP853, switching to BDF while a run-time test "
                        "finds the model stiff; the default below tolerance 1e-7, so at the default 1e-8; "
                        "above it dopri5)")
    p.add_argument("--rtol", type=_number_option("--rtol", low=RTOL_MIN, low_open=False, high=1.0),
                   metavar="R", help="default relative tolerance of the CS solver, 2.2e-14 <= R < 1")
    p.add_argument("--atol", type=_number_option("--atol", low=0.0), metavar="A",
                   help="default absolute tolerance of the CS solver, A > 0")
    p.add_argument("--max-step", type=_number_option("--max-step", low=0.0, low_open=False, unit="s"),
                   metavar="H", help="default largest step of the CS solver in s (default 0: no limit)")
    p.add_argument("--tolerance", type=_tolerance_option, metavar="TOL",
                   help="DefaultExperiment tolerance, the relative tolerance an importer uses when its "
                        "user gives none (default 1e-8; 0 < TOL < 1; 'none' leaves it out)")
    p.add_argument("--stop-time", type=_number_option("--stop-time", low=0.0, unit="s"), metavar="T",
                   help="DefaultExperiment stop time in s, T > 0 (default: none)")
    p.add_argument("--step-size", type=_number_option("--step-size", low=0.0, unit="s"), metavar="DT",
                   help="DefaultExperiment step size in s, 0 < DT <= T (default: T/500 with --stop-time)")
    p.add_argument("--outputs", choices=("model", "all"), default="model",
                   help="causality=\"output\" for the model's own outputs only, the components' being locals "
                        "(default: model), or for every output (all)")
    p.set_defaults(func=cmd_export_fmu)

    p = add("export-urdf", "write the kinematic and inertial tree of a mechanical model as URDF",
            "Recover the tree of rigid bodies and revolute joints of FILE (RevoluteJoint/RigidLink "
            "trees: MDHChain, MDHTree, Finger, Hand, mounts) on its fixed base or DiffDrivePlatform "
            "and write it as URDF: links with mass, COM and inertia about the COM, continuous joints "
            "with origin and axis, mimic joints for coupled ones, a planar root for the platform. "
            "See docs/cli.md.")
    p.add_argument("-o", "--output", required=True, metavar="OUT.urdf", help="the .urdf file to write")
    p.set_defaults(func=cmd_export_urdf)

    p = sub.add_parser(
        "crosscheck", help="compare a chain model (default: the finger) with the Lagrange reference",
        description=_wrap("Run the cross-checks of thesis 3.1.5.2(b) on a serial-chain model whose inputs "
                          "are tau1..n and outputs q1..n, w1..n: pointwise forward dynamics, mass matrix "
                          "and gravity at random states, open-loop tracking under inverse-dynamics "
                          "torques and closed-loop computed-torque control, against the independent "
                          "Lagrange (MDH) model of finger.json. Prints the worst differences."),
        epilog=EPILOG, formatter_class=_Formatter, parents=[common])
    p.add_argument("file", metavar="FILE", nargs="?", help="the chain model (default: the bundled finger.bg)")
    p.add_argument("--top", metavar="NAME", help="the model to use when FILE defines several")
    p.add_argument("--robot", choices=CROSSCHECK_ROBOTS, default="finger",
                   help="the robot to check (default finger); the others run the Fig 3.41 experiment "
                        "against the mobile-manipulator reference (docs/cli.md)")
    p.add_argument("--reference", metavar="JSON", help="parameter file of the reference (default: finger.json)")
    p.add_argument("--flow", metavar="FILE", nargs="?", const="",
                   help="also check a flow-driven variant of the chain (default: the bundled finger_flow.bg)")
    p.add_argument("--efforts", metavar="NAMES",
                   help="comma-separated joint effort signals of the --flow model (default: tau1..n)")
    p.add_argument("--plot", metavar="OUT.png", help="plot joint trajectories and torques")
    p.add_argument("--points", type=_number_option("--points", low=1, low_open=False, high=1_000_000,
                                                   high_open=False, integer=True), default=1000,
                   help="random states for the pointwise check (default 1000)")
    p.add_argument("--no-closed-loop", action="store_true", help="skip the closed-loop experiment")
    p.add_argument("--backend", choices=("auto", "numpy", "c"), default="auto", help="generated-code backend")
    p.set_defaults(func=cmd_crosscheck)
    return parser


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("bondgraph-toolkit")
    except Exception:
        return "0.1.0"


# --------------------------------------------------------------------- main
def _dispatch(argv: Sequence[str] | None, holder: list) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help, --version, usage errors (already printed)
        return e.code if isinstance(e.code, int) else (EXIT_OK if e.code is None else EXIT_USAGE)
    if not getattr(args, "command", None):
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    progress = Progress(quiet=bool(getattr(args, "quiet", False)))
    holder.append(progress)
    holder.append(args)
    return args.func(args, progress)


def _library_hint(args) -> str | None:
    """After an error: a note when FILE has no ``model`` block, so that its last
    component (usually one with open ports) was taken as the model."""
    path = getattr(args, "file", None)
    if not path or getattr(args, "top", None) or getattr(args, "command", "") in ("check", "crosscheck"):
        return None
    try:
        components = _library_components(path)
    except Exception:  # noqa: BLE001 - only a hint
        return None
    if not components:
        return None
    names = ", ".join(c.name for c in components)
    return (f"{path}: note: the file has no 'model' block, so its last component '{components[-1].name}' "
            f"was used as the model; a component is usually made to be bonded into a model "
            f"(components: {names}; `bondgraph check {path}` checks them all)")


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit code (see :data:`EXIT_CODES`).

    Every :class:`~bondgraph.errors.BondGraphError` is printed as rendered
    (``file:line:col: error: ...``) with exit 1; unexpected exceptions print
    "internal error" and exit 70, unless ``BONDGRAPH_DEBUG=1`` (re-raised).
    """
    debug = os.environ.get("BONDGRAPH_DEBUG", "") not in ("", "0")
    holder: list = []

    def finish():
        if holder:
            holder[0].finish()

    from .errors import BondGraphError

    try:
        return _dispatch(argv, holder)
    except BondGraphError as err:
        if err.stage in ("value", "output"):  # a value or an output file the user gave
            finish()
            text = str(err) if err.stage == "value" else err.message
            print(f"bondgraph: error: {text}", file=sys.stderr)
            return EXIT_USAGE if err.stage == "value" or "refusing" in err.message else EXIT_ERROR
        finish()
        print(str(err), file=sys.stderr)
        hint = _library_hint(holder[1]) if len(holder) > 1 else None
        if hint:
            print(hint, file=sys.stderr)
        if debug:
            raise
        return EXIT_ERROR
    except CliError as err:
        finish()
        print(f"bondgraph: error: {err}", file=sys.stderr)
        return err.code
    except OSError as err:  # files we were asked to read or write
        if isinstance(err, BrokenPipeError):  # e.g. `bondgraph equations m.bg | head`
            try:
                sys.stdout = open(os.devnull, "w")
            except OSError:
                pass
            return EXIT_OK
        finish()
        if debug:
            raise
        where = f"{err.filename}: " if getattr(err, "filename", None) else ""
        print(f"bondgraph: error: {where}{err.strerror or err}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        finish()
        print("bondgraph: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as err:  # noqa: BLE001 - last line of defence: never a traceback
        finish()
        if debug:
            raise
        print(f"bondgraph: internal error: {type(err).__name__}: {err}\n"
              "This is a bug in bondgraph; please report it with the model file and the command line "
              "(rerun with BONDGRAPH_DEBUG=1 for a traceback).", file=sys.stderr)
        return EXIT_INTERNAL


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
