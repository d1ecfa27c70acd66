"""Elaborator: a parsed ``.bg`` module in, a flat :class:`bondgraph.model.Model` out.

Stage: ``ast.Module -> Model`` (the *FlatGraph*).  The elaborator

1. loads the imports (search path of :mod:`.search_path`, cycle detection) and
   the JSON data tables,
2. instantiates the top-level component, recursively: parameters (SI values,
   unit checks), inputs, elements, instances, ports, bonds, loops, integrators
   and outputs; instance paths such as ``arm.link[2].R`` name everything,
3. infers the dimension of junctions from their neighbours and checks every
   bond for domain and dimension compatibility,
4. builds the :class:`~bondgraph.model.Model`, passing a source span to every
   call so later stages can point at the line.

Every problem found is collected; at the end one
:class:`~bondgraph.errors.ElaborationError` holding all diagnostics is raised.
"""
from __future__ import annotations

import dataclasses
import difflib
import json
import math
import re
from collections import ChainMap
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import sympy as sp

from ..errors import BgSyntaxError, BondGraphError, Diagnostic, ElaborationError, SourceSpan
from ..equations import _neg, _negated, _product, _xreplace  # sympy-exact fast paths (issue 9, time to equations)
from ..model import Model, paused_gc, t as TIME
from . import ast
from .parser import parse
from .search_path import find_file, search_path
from .source import read_source
from .units import DIMENSIONLESS, Dimension, UnitError, parse_unit, si_unit_name

__all__ = ["elaborate", "load_module", "Elaborator", "DOMAINS", "ELEMENT_KEYWORDS", "FUNCTIONS"]

#: domain tags and their default dimension
DOMAINS: dict[str, int] = {
    "electrical": 1, "rotational": 1, "translational": 1, "hydraulic": 1, "thermal": 1,
    "magnetic": 1, "pneumatic": 1, "chemical": 1, "mechanical": 1, "generic": 1,
    "rot3": 3, "trans3": 3, "twist": 6, "wrench": 6,
}

ELEMENT_KEYWORDS = {
    "Se": "Se", "Sf": "Sf", "C": "C", "I": "I", "R": "R", "TF": "TF", "MTF": "TF",
    "GY": "GY", "MGY": "GY", "0": "0", "1": "1", "junction0": "0", "junction1": "1",
}

#: options an element accepts as arguments: name -> (element kinds, allowed words or () for a number)
ELEMENT_OPTIONS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "orthogonal": (("TF",), ()),                     # modulus M with M^-1 = M^T (rotations)
    "invertible": (("TF", "GY"), ()),                # may the square modulus be inverted?
    "causality": (("R",), ("resistance", "conductance")),  # fixed causality of an R
}

MAX_LOOP = 10000
MAX_ITERATIONS = 200000  # loop-body runs in one elaboration: nested loops multiply
MAX_INSTANCES = 20000
MAX_EXPONENT = 64
MAX_DEPTH = 50

_LIT = "lit"  # dimension marker of a plain number literal


class _Fail(Exception):
    """Abort the current statement; the diagnostic (if any) is already recorded."""


class _Abort(Exception):
    """Stop the whole elaboration (a global budget ran out); diagnostics are recorded."""


class _Poison:
    """A name whose declaration failed: using it reports nothing more."""


POISON = _Poison()


# ------------------------------------------------------------------ flat IR
@dataclass(eq=False)
class FElem:
    path: str
    kind: str                      # Se Sf C I R TF GY 0 1
    span: SourceSpan | None
    value: Any = None
    law: Callable | None = None
    inverse_law: Callable | None = None
    init: Any = None
    domain: str | None = None
    dim: int | None = None         # one-ports and junctions
    dims: tuple[int, int] | None = None  # TF/GY: (port1, port2)
    typed_dim: bool = False
    model_el: Any = None
    options: dict = field(default_factory=dict)
    bonds_in: int = 0
    bonds_out: int = 0


@dataclass(eq=False)
class PortInfo:
    name: str
    domain: str | None
    dim: int | None
    target: FElem
    span: SourceSpan | None
    owner: str


@dataclass(eq=False)
class FBond:
    tail: FElem
    head: FElem
    span: SourceSpan | None
    effort_from: FElem | None
    fixed: bool
    tail_info: tuple[str | None, int | None, str]  # (domain, dim, label) of the tail end
    head_info: tuple[str | None, int | None, str]
    tail_port: int = 0   # for two-ports: which port (0 or 1)
    head_port: int = 0


def _written_unit(st, dim) -> str | None:
    """The unit of a parameter or input as its declaration writes it (``[N*m/A]``, or
    the unit of a literal default ``0.05 N*m/A``) when that unit has factor 1 to
    SI, so that the SI value reads correctly in it; otherwise the SI name."""
    if not isinstance(dim, Dimension):
        return None
    lit = st.default
    while isinstance(lit, ast.UnaryOp):
        lit = lit.operand
    for text, factor, d in ((st.unit.text, st.unit.factor, st.unit.dim) if st.unit else (None,) * 3,
                            (lit.unit, lit.factor, lit.dim) if isinstance(lit, ast.Quantity)
                            else (None,) * 3):
        if text and factor == 1.0 and Dimension(d) == dim:
            return text
    return si_unit_name(dim)


#: unit symbols whose SI number is in radians (angles are dimensionless in SI)
_ANGLE_UNITS = {"rad", "deg", "\u00b0", "rev", "rpm"}


def _si_unit_text(decl: ast.UnitDecl) -> str:
    """The unit of the SI numbers of a quantity declared in ``decl``: the declared
    text when its factor to SI is 1 (``N*m/A``), else the SI name of its dimension
    (``[mm]`` -> ``m``, ``[kJ]`` -> ``J``; ``[deg]`` -> ``rad``, ``[rpm]`` -> ``rad/s``)."""
    if decl.factor == 1.0:
        return decl.text
    name = si_unit_name(Dimension(decl.dim))
    rad = 0
    for op, sym, power in re.findall(r"(^|[*/])([^*/^]+)(?:\^(-?\d+))?", decl.text):
        if sym in _ANGLE_UNITS or (sym.endswith("rad") and sym != "rad" and len(sym) <= 5):
            rad += (-1 if op == "/" else 1) * int(power or 1)
    if rad == 1:
        name = "rad" if name == "1" else ("rad" + name[1:] if name.startswith("1/") else f"rad*{name}")
    return name


def _names_in(e) -> list:
    """The :class:`ast.Name` nodes of a unit-like bracket (names, numbers, ``*``, ``/``, ``^``)."""
    if isinstance(e, ast.Name):
        return [e]
    if isinstance(e, ast.BinOp):
        return _names_in(e.left) + _names_in(e.right)
    return []


@dataclass(eq=False)
class FParam:
    path: str
    value: float
    unit: str | None
    doc: str | None
    span: SourceSpan | None


@dataclass(eq=False)
class Sensor:
    what: str       # flow | effort | state
    elem: FElem
    span: SourceSpan | None
    symbol: Any


@dataclass(eq=False)
class DataNode:
    """A node of a JSON data table."""

    obj: Any
    label: str


@dataclass(eq=False)
class FileCtx:
    path: Path | None
    module: ast.Module
    components: dict[str, tuple[ast.Component, "FileCtx"]] = field(default_factory=dict)
    values: dict[str, tuple[Any, Any]] = field(default_factory=dict)
    dirs: list[Path] = field(default_factory=list)
    failed_imports: int = 0  # imports that failed: unknown components are then not reported again


@dataclass(eq=False)
class Scope:
    """One component instance during elaboration."""

    prefix: str
    comp: ast.Component
    file: FileCtx
    values: ChainMap
    members: dict[str, Any] = field(default_factory=dict)
    ports: dict[str, PortInfo] = field(default_factory=dict)
    outputs: dict[str, tuple[Any, Any]] = field(default_factory=dict)
    decl_spans: dict[str, SourceSpan | None] = field(default_factory=dict)
    decl_kinds: dict[str, str] = field(default_factory=dict)  # "parameter", "element", ...: for messages
    loop_depth: int = 0
    inputs: dict[str, SourceSpan | None] = field(default_factory=dict)       # every input declared
    free_inputs: dict[str, SourceSpan | None] = field(default_factory=dict)  # those no argument bound
    span: SourceSpan | None = None  # the statement that made this instance
    incomplete: bool = False  # errors were reported inside: a missing member is not reported again

    @property
    def label(self) -> str:
        return self.prefix[:-1] if self.prefix else self.comp.name


# --------------------------------------------------------------- functions
def _m(v) -> sp.Matrix:
    return v if isinstance(v, sp.MatrixBase) else sp.Matrix([[v]])


def _vec3(v, name: str) -> sp.Matrix:
    if not isinstance(v, sp.MatrixBase) or len(v) != 3 or 1 not in v.shape:
        raise ValueError(f"{name}() needs a 3-vector")
    return sp.Matrix(list(v))


def _skew(v):
    a = _vec3(v, "skew")
    return sp.Matrix([[0, _neg(a[2]), a[1]], [a[2], 0, _neg(a[0])], [_neg(a[1]), a[0], 0]])


def _rotx(q):
    c, s = sp.cos(q), sp.sin(q)
    return sp.Matrix([[1, 0, 0], [0, c, -s], [0, s, c]])


def _roty(q):
    c, s = sp.cos(q), sp.sin(q)
    return sp.Matrix([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rotz(q):
    c, s = sp.cos(q), sp.sin(q)
    return sp.Matrix([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _mdh(alpha, a, d, theta):
    """Craig's modified DH: Rot(x, alpha) Trans(x, a) Rot(z, theta) Trans(z, d)."""
    R = _rotx(alpha) * _rotz(theta)
    p = _mdh_p(alpha, a, d)
    T = sp.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


def _mdh_R(alpha, theta):
    return _rotx(alpha) * _rotz(theta)


def _mdh_p(alpha, a, d):
    return sp.Matrix([a, -sp.sin(alpha) * d, sp.cos(alpha) * d])


def _scalar_fn(f):
    def g(x):
        if isinstance(x, sp.MatrixBase):
            return x.applyfunc(f)
        return f(x)
    return g


def _diag(*args):
    if len(args) == 1 and isinstance(args[0], sp.MatrixBase):
        return sp.diag(*list(args[0]))
    return sp.diag(*[a for a in args])


def _size(n):
    k = int(n)
    if k < 0 or k > 1000:
        raise ValueError("size out of range")
    return k


def _norm(v):
    m = _m(v)
    return sp.sqrt(sum(x ** 2 for x in m))


def _cross(a, b):
    return _vec3(a, "cross").cross(_vec3(b, "cross"))


def _dot(a, b):
    return (_m(a).T * _m(b))[0, 0] if _m(a).shape == _m(b).shape else _fail_shape("dot")


def _fail_shape(name):
    raise ValueError(f"{name}(): shapes differ")


def _inv(m):
    m = _m(m)
    if m.shape[0] != m.shape[1]:
        raise ValueError("inv() needs a square matrix")
    if m.shape == (1, 1):
        return sp.Matrix([[1 / m[0, 0]]])
    if m.shape[0] > 6:
        raise ValueError("inv() is limited to 6x6 matrices")
    if m.det() == 0:
        raise ValueError("matrix is singular")
    return m.inv()


def _det(m):
    m = _m(m)
    if m.shape[0] != m.shape[1] or m.shape[0] > 6:
        raise ValueError("det() needs a square matrix (at most 6x6)")
    return m.det()


def _transpose(m):
    return _m(m).T


def _minmax(f):
    def g(*args):
        if len(args) == 1 and isinstance(args[0], sp.MatrixBase):
            args = tuple(args[0])
        if not args:
            raise ValueError("needs at least one argument")
        return f(*args)
    return g


#: name -> (callable, min args, max args, keeps dimension of first argument)
FUNCTIONS: dict[str, tuple[Callable, int, int, bool]] = {
    "sin": (_scalar_fn(sp.sin), 1, 1, False), "cos": (_scalar_fn(sp.cos), 1, 1, False),
    "tan": (_scalar_fn(sp.tan), 1, 1, False), "asin": (_scalar_fn(sp.asin), 1, 1, False),
    "acos": (_scalar_fn(sp.acos), 1, 1, False), "atan": (_scalar_fn(sp.atan), 1, 1, False),
    "atan2": (lambda y, x: sp.atan2(y, x), 2, 2, False),
    "sinh": (_scalar_fn(sp.sinh), 1, 1, False), "cosh": (_scalar_fn(sp.cosh), 1, 1, False),
    "tanh": (_scalar_fn(sp.tanh), 1, 1, False), "exp": (_scalar_fn(sp.exp), 1, 1, False),
    "log": (_scalar_fn(sp.log), 1, 1, False), "sqrt": (_scalar_fn(sp.sqrt), 1, 1, False),
    "abs": (_scalar_fn(sp.Abs), 1, 1, True), "sign": (_scalar_fn(sp.sign), 1, 1, False),
    "min": (_minmax(sp.Min), 1, 99, True), "max": (_minmax(sp.Max), 1, 99, True),
    "skew": (_skew, 1, 1, False), "rotx": (_rotx, 1, 1, False), "roty": (_roty, 1, 1, False),
    "rotz": (_rotz, 1, 1, False), "mdh": (_mdh, 4, 4, False), "mdh_R": (_mdh_R, 2, 2, False),
    "mdh_p": (_mdh_p, 3, 3, False), "transpose": (_transpose, 1, 1, True),
    "inv": (_inv, 1, 1, False), "det": (_det, 1, 1, False), "diag": (_diag, 1, 99, True),
    "eye": (lambda n: sp.eye(_size(n)), 1, 1, False),
    "zeros": (lambda n, m=None: sp.zeros(_size(n), _size(n if m is None else m)), 1, 2, False),
    "ones": (lambda n, m=None: sp.ones(_size(n), _size(n if m is None else m)), 1, 2, False),
    "norm": (_norm, 1, 1, True), "cross": (_cross, 2, 2, False), "dot": (_dot, 2, 2, False),
}

#: functions evaluated by the elaborator itself
SPECIAL = {"flow", "effort", "state", "len", "serial_len", "tree_len"}

CONSTANTS = {"pi": sp.pi}


# ---------------------------------------------------------------- elaborator
def _span_join(a: SourceSpan | None, b: SourceSpan | None) -> SourceSpan | None:
    if a is None or b is None:
        return a or b
    return SourceSpan(a.file, a.line, a.column, b.end_line, b.end_column, a.text)


def _is_number(v) -> bool:
    return isinstance(v, sp.Basic) and not isinstance(v, sp.MatrixBase) and v.is_number


def _fmt_dim(d) -> str:
    return si_unit_name(d) if isinstance(d, Dimension) else "?"


#: expression nodes that can read an instance's member (``mm``, ``mm.x``, ``mm.q[1]``, ``flow(mm.j)``)
_REF_NODES = (ast.Name, ast.Attr, ast.Index, ast.Call)


class Elaborator:
    """Turns a root :class:`FileCtx` into a :class:`Model`; see the module docstring."""

    def __init__(self, params: dict | None = None, initial: dict | None = None,
                 data: dict | None = None):
        self.diags: list[Diagnostic] = []
        self.params_override = dict(params or {})
        self.initial_override = dict(initial or {})
        self.data_override = dict(data or {})
        self.used_data: set[str] = set()
        self.used_params: set[str] = set()
        self.used_initial: set[str] = set()
        self.files: dict[str, FileCtx] = {}
        self.loading: list[str] = []
        self.syntax: list[Diagnostic] = []
        # flat IR
        self.elems: dict[str, FElem] = {}
        self.bonds: list[FBond] = []
        self.params: dict[str, FParam] = {}
        self.param_values: dict[sp.Symbol, float] = {}
        self.inputs: dict[str, tuple] = {}
        self.integrators: dict[str, tuple] = {}
        self.signal_defs: dict[str, tuple] = {}
        self.outputs: dict[str, tuple] = {}
        self.sensors: list[Sensor] = []
        self.placeholders: dict[sp.Symbol, Any] = {}
        #: the instance whose arguments are being evaluated: (scope, name, refs); refs maps the
        #: text of each reference to the instance's own signals (``mm.ub.q[1]``) to (symbol, expr)
        self.pending_self: tuple | None = None
        self.ports: list[PortInfo] = []
        self.inst_stack: list[str] = []
        self.n_instances = 0
        self._counter = 0
        self.current_span: SourceSpan | None = None
        self.current_stmt: ast.Stmt | None = None
        self.undeclared_units: set[str] = set()  # outputs written without a unit
        self.declared_units: dict[str, tuple] = {}  # path -> (value, UnitDecl, span)
        self.iterations = 0

    # ---------------------------------------------------------------- errors
    def _inferred_units(self, model: Model) -> Callable[[Any], str | None]:
        """The unit of an output written without one, when its value is exactly a
        sensor (``output omega = flow(jm)``, or an instance's such output read as
        ``motor.omega``) of an element whose domain is known, or an integrator with
        a unit: the SI unit of the domain's flow, effort, or C/I state."""
        from ..equations import STATE_UNITS, infer_domains

        try:
            domains = infer_domains(model)
        except Exception:  # noqa: BLE001 - a display unit only; the model's own errors come later
            domains = {}
        units: dict = {}
        for s in self.sensors:
            el = s.elem.model_el
            dom = domains.get(el) if el is not None else None
            if dom is None:
                continue
            key = ("velocity" if s.what == "flow" else "effort", dom) if s.what != "state" else (el.kind, dom)
            unit = STATE_UNITS.get(key)
            if unit is not None:
                for ph in (s.symbol if isinstance(s.symbol, sp.MatrixBase) else [s.symbol]):
                    units[ph] = unit
        for _path, (_v, _init, unit, _sp, ph) in self.integrators.items():
            if unit:
                for p in (ph if isinstance(ph, sp.MatrixBase) else [ph]):
                    units[p] = unit

        def unit_of(expr) -> str | None:
            entries = list(expr) if isinstance(expr, sp.MatrixBase) else [expr]
            found = {units.get(e) if isinstance(e, sp.Symbol) else None for e in entries}
            return found.pop() if len(found) == 1 else None
        return unit_of

    def _check_bond_name(self, model: Model, bond) -> None:
        """A bond between two junctions or two-ports is named ``b<index>`` and its
        variables ``b<index>.e``/``.f``; an element of that name would share them."""
        el = model.elements.get(bond.name)
        if el is None or el is bond.tail.element or el is bond.head.element:
            return
        self.error(f"element '{bond.name}' (defined at {el.span}) has the name of the bond "
                   f"'{bond.name}' made here ({bond.tail.element.name} -> {bond.head.element.name}): a bond "
                   f"between junctions or two-ports is named b<number>, and its effort and flow "
                   f"'{bond.name}.e', '{bond.name}.f' would be the element's; rename the element",
                   bond.span)

    def error(self, message: str, span: SourceSpan | None, path: str | None = None) -> None:
        self.diags.append(Diagnostic(message, span, "error", path))

    def fail(self, message: str, span: SourceSpan | None, path: str | None = None):
        self.error(message, span, path)
        raise _Fail()

    def _n_errors(self) -> int:
        return sum(1 for d in self.diags if d.severity == "error")

    # ----------------------------------------------------------------- files
    def load_file(self, path: Path, span: SourceSpan | None = None) -> FileCtx | None:
        key = str(path.resolve())
        if key in self.loading:
            cycle = " -> ".join(Path(p).name for p in self.loading[self.loading.index(key):])
            self.error(f"cyclic import: {cycle} -> {path.name}", span)
            return None
        if key in self.files:
            return self.files[key]
        try:
            text = read_source(path, "imported file", span)
        except ElaborationError as e:
            self.diags.extend(e.diagnostics)
            return None
        return self.load_text(text, str(path), path)

    def load_text(self, text: str, filename: str, path: Path | None = None) -> FileCtx | None:
        key = str(path.resolve()) if path is not None else f"<text>{filename}"
        try:
            module = parse(text, filename)
        except BgSyntaxError as e:
            self.syntax.extend(e.diagnostics)
            return None
        dirs = search_path(path.parent if path is not None else Path.cwd())
        ctx = FileCtx(path, module, dirs=dirs)
        self.files[key] = ctx
        self.loading.append(key)
        try:
            for item in module.items:
                self.current_span = item.span
                if isinstance(item, ast.Import):
                    self._import(ctx, item)
                elif isinstance(item, ast.Component):
                    if item.name in ctx.components and ctx.components[item.name][1] is ctx:
                        prev = ctx.components[item.name][0].span
                        self.error(f"duplicate component '{item.name}' (first defined at {prev})", item.span)
                    elif item.name in ELEMENT_KEYWORDS:
                        self.error(f"'{item.name}' is an element kind and cannot name a component", item.span)
                    else:
                        ctx.components[item.name] = (item, ctx)
                elif isinstance(item, ast.Data):
                    self._declare_value(ctx.values, item.name, self._load_data(ctx, item), item.span, None)
                elif isinstance(item, ast.Let):
                    try:
                        scope = Scope("", ast.Component("<file>", False, ()), ctx, ChainMap(ctx.values))
                        self._declare_value(ctx.values, item.name, self.eval(item.expr, scope), item.span, None)
                    except _Fail:
                        ctx.values[item.name] = (POISON, None)
        finally:
            self.loading.pop()
        return ctx

    def _import(self, ctx: FileCtx, item: ast.Import) -> None:
        n_errors = self._n_errors()
        try:
            self._import_file(ctx, item)
        finally:
            if self._n_errors() > n_errors:
                ctx.failed_imports += 1

    def _import_file(self, ctx: FileCtx, item: ast.Import) -> None:
        rel = item.name if item.is_file else item.name.replace(".", "/") + ".bg"
        if not rel.endswith(".bg"):
            # never open (and so never quote) a file that is not a model: import "/etc/passwd"
            hint = ""
            if "." not in Path(rel).name and find_file(rel + ".bg", ctx.dirs) is not None:
                hint = f"; did you mean import \"{rel}.bg\"" + (
                    f" (or import {rel.replace('/', '.')})" if re.fullmatch(r"[A-Za-z_]\w*(/[A-Za-z_]\w*)*", rel)
                    else "") + "?"
            self.error(f"cannot import '{rel}': only .bg files can be imported{hint}", item.span)
            return
        found = find_file(rel, ctx.dirs)
        if found is None:
            other = find_file(rel, ctx.dirs, regular=False)
            if other is not None:  # a FIFO, a device, a folder: say so (read_source refuses it)
                found = other
        if found is None:
            where = ", ".join(str(d) for d in ctx.dirs) or "(empty search path)"
            self.error(f"cannot find '{rel}' to import (searched {where})", item.span)
            return
        sub = self.load_file(found, item.span)
        if sub is None:
            return
        for name, entry in sub.components.items():
            if entry[1] is not sub:
                continue  # only the components defined in that file
            if name in ctx.components and ctx.components[name][0] is not entry[0]:
                self.error(f"import of '{name}' clashes with another component of that name", item.span)
                continue
            ctx.components[name] = entry

    def _load_data(self, ctx: FileCtx, item: ast.Data):
        if item.name in self.data_override:
            self.used_data.add(item.name)
            return self._override_data(item)
        found = find_file(item.path, ctx.dirs) or find_file(item.path, ctx.dirs, regular=False)
        if found is None:
            self.error(f"cannot find data file '{item.path}'", item.span)
            return (POISON, None)
        obj = self._read_json(found, item.path, item.span)
        if obj is POISON:
            return (POISON, None)
        return (DataNode(obj, item.name), None)

    def _read_json(self, path: Path, label: str, span: SourceSpan | None):
        """A JSON data file, checked: regular file, UTF-8, finite numbers (else POISON)."""
        try:
            text = read_source(path, "data file", span)
        except ElaborationError as e:
            self.diags.extend(e.diagnostics)
            return POISON
        try:
            obj = json.loads(text)
        except ValueError as e:  # JSONDecodeError: position in the data file
            self.error(f"cannot read data file '{label}': {e}", span)
            return POISON
        except RecursionError:
            self.error(f"cannot read data file '{label}': nested too deeply", span)
            return POISON
        where = _non_finite(obj)
        if where is not None:
            self.error(f"data file '{label}' holds a number that is not finite ({where[1]}) at "
                       f"{where[0] or 'the top'}; NaN and infinities are not data", span)
            return POISON
        return obj

    def _override_data(self, item: ast.Data):
        """The table given by ``data={name: dict_or_path}`` instead of the file."""
        v = self.data_override[item.name]
        if isinstance(v, (str, Path)):
            v = self._read_json(Path(v), f"{v}' given for '{item.name}", item.span)
            if v is POISON:
                return (POISON, None)
        elif _non_finite(v) is not None:
            where = _non_finite(v)
            self.error(f"the data given for '{item.name}' holds a number that is not finite "
                       f"({where[1]}) at {where[0] or 'the top'}", item.span)
            return (POISON, None)
        if not isinstance(v, (dict, list)):
            self.error(f"the data given for '{item.name}' must be a table (dict or list) or a JSON "
                       f"file path, not {type(v).__name__}", item.span)
            return (POISON, None)
        return (DataNode(v, item.name), None)

    # ---------------------------------------------------------- instantiate
    def instantiate(self, comp: ast.Component, file: FileCtx, prefix: str,
                    args: dict[str, tuple[ast.Arg, Any, Any]] | None = None,
                    span: SourceSpan | None = None) -> Scope:
        self.n_instances += 1
        if self.n_instances > MAX_INSTANCES:
            self.fail(f"more than {MAX_INSTANCES} component instances", span)
        if comp.name in self.inst_stack:
            self.fail(f"component '{comp.name}' instantiates itself (recursion: "
                      f"{' -> '.join(self.inst_stack + [comp.name])})", span)
        if len(self.inst_stack) >= MAX_DEPTH:
            self.fail(f"components nested more than {MAX_DEPTH} deep "
                      f"({' -> '.join(self.inst_stack[:3] + ['...'] + self.inst_stack[-2:] + [comp.name])})",
                      span)
        self.inst_stack.append(comp.name)
        scope = Scope(prefix, comp, file, ChainMap({}, file.values), span=span)
        args = dict(args or {})
        n_errors = self._n_errors()
        try:
            self.exec_block(comp.body, scope, args)
        finally:
            self.inst_stack.pop()
            scope.incomplete = scope.incomplete or self._n_errors() > n_errors
        self._check_unbound_inputs(scope)
        for name, (arg, _, _) in args.items():
            known = [s.name for s in comp.body if isinstance(s, (ast.Param, ast.Input))]
            hint = _did_you_mean(name, known)
            self.error(f"component '{comp.name}' has no parameter or input '{name}'{hint}", arg.span)
        return scope

    def _check_unbound_inputs(self, scope: Scope) -> None:
        """An instance input left unbound beside an input of the same name here.

        ``DCMotor motor()`` in a model with ``input U`` would make a second input
        ``motor.U``: ``--input U=12`` then drives nothing the motor sees.  Refuse it.
        """
        for member, child in scope.members.items():
            if not isinstance(child, Scope):
                continue
            for name in child.free_inputs:
                if name not in scope.inputs:
                    continue
                outer = scope.inputs[name]
                at = f" (line {outer.line})" if outer is not None else ""
                self.error(f"input '{name}' of '{member}' ({child.comp.name}) is left unbound, so it "
                           f"becomes a second input '{child.prefix}{name}' beside this model's input "
                           f"'{name}'{at}; bind it with {child.comp.name} {member}({name} = {name}), or "
                           f"give the outer input another name", child.span)

    def exec_block(self, stmts, scope: Scope, args: dict) -> None:
        for st in stmts:
            try:
                self.exec_stmt(st, scope, args)
            except _Fail:
                scope.incomplete = True
            except RecursionError:
                self.error("expression nested too deeply", st.span)

    def exec_stmt(self, st: ast.Stmt, scope: Scope, args: dict) -> None:
        self.current_span = st.span  # where a RecursionError, if any, is reported
        self.current_stmt = st  # for hints
        meth = getattr(self, "st_" + type(st).__name__)
        meth(st, scope, args)

    # -- names
    def _duplicate(self, scope: Scope | None, name: str, kind: str, span) -> None:
        """A located "duplicate name" error that names both definitions."""
        prev = scope.decl_spans.get(name) if scope is not None else None
        first = scope.decl_kinds.get(name) if scope is not None else None
        where = f" (first defined at {prev})" if prev else ""
        what = ""
        if first:
            what = f": {_a(kind)} here and {_a(first)} there; rename one of them"
        self.error(f"duplicate name '{name}'{where}{what}", span)

    def _remember(self, scope: Scope | None, name: str, kind: str, span) -> None:
        if scope is not None and name not in scope.decl_kinds:
            scope.decl_spans.setdefault(name, span)
            scope.decl_kinds[name] = kind

    def _declare_value(self, values, name: str, val, span, scope: Scope | None,
                       kind: str = "value") -> None:
        layer = values.maps[0] if isinstance(values, ChainMap) else values
        if name in layer or (scope is not None and (name in scope.members or name in scope.ports)):
            self._duplicate(scope, name, kind, span)
            return
        if name in CONSTANTS or name == "t":
            self.error(f"'{name}' is a built-in name and cannot be redefined", span)
            return
        layer[name] = val
        if scope is not None and layer is scope.values.maps[-2 if len(scope.values.maps) > 1 else 0]:
            self._remember(scope, name, kind, span)

    def _declare_member(self, scope: Scope, name: str, obj, span, kind: str = "element") -> bool:
        if name in scope.members or name in scope.ports or any(name in m for m in scope.values.maps[:-1]):
            self._duplicate(scope, name, kind, span)
            return False
        scope.members[name] = obj
        scope.decl_spans[name] = span
        scope.decl_kinds[name] = kind
        return True

    def inst_name(self, n: ast.InstName, scope: Scope) -> str:
        s = n.base
        for ix in n.indices:
            s += f"[{self.const_int(ix, scope)}]"
        return s

    # -- statements
    def st_Let(self, st: ast.Let, scope: Scope, args) -> None:
        try:
            val = self.eval(st.expr, scope)
        except _Fail:
            scope.values.maps[0][st.name] = (POISON, None)
            raise
        self._declare_value(scope.values, st.name, val, st.span, scope, "'let' value")

    def st_Data(self, st: ast.Data, scope: Scope, args) -> None:
        bound = args.pop(st.name, None)
        if bound is not None:
            arg, val, _ = bound
            if not isinstance(val, DataNode):
                self.fail(f"'{st.name}' of '{scope.comp.name}' is a data table; pass a table "
                          f"(a 'data' name or one of its fields), not a value", arg.span)
            self._declare_value(scope.values, st.name, (val, None), st.span, scope, "data table")
            return
        self._declare_value(scope.values, st.name, self._load_data(scope.file, st), st.span, scope,
                            "data table")

    def _declared_dim(self, unit: ast.UnitDecl | None):
        return Dimension(unit.dim) if unit is not None else None

    def _check_unit(self, what: str, name: str, unit: ast.UnitDecl | None, val, dim, span):
        """Apply a declared unit: scale plain numbers, check known dimensions."""
        if unit is None:
            return val, (dim if isinstance(dim, Dimension) else None)
        ddim = Dimension(unit.dim)
        if isinstance(dim, Dimension):
            if dim != ddim:
                si = "" if _fmt_dim(ddim) == unit.text else f" ({_fmt_dim(ddim)})"
                self.fail(f"unit mismatch: {what} '{name}' is declared [{unit.text}]{si} "
                          f"but its value is in {_fmt_dim(dim)}", span)
            return val, ddim
        if unit.factor != 1.0:
            val = val * sp.Float(unit.factor) if not isinstance(val, DataNode) else val
        return val, ddim

    def _override(self, path: str, span) -> Any:
        if path not in self.params_override:
            return None
        self.used_params.add(path)
        v = self.params_override[path]
        if isinstance(v, str):
            try:
                return _parse_quantity(v)
            except ValueError as e:
                self.fail(f"bad value for parameter '{path}': {e}", span)
        if isinstance(v, (list, tuple)):
            # only real numbers: sp.Matrix would sympify (eval) strings
            from numbers import Real

            rows = [r if isinstance(r, (list, tuple)) else [r] for r in v]
            if not rows or any(not r or isinstance(x, bool) or not isinstance(x, Real)
                               or not math.isfinite(x) for r in rows for x in r):
                self.fail(f"bad value for parameter '{path}': a vector or matrix of real numbers "
                          f"is expected", span)
            try:
                return (sp.Matrix(v), None)
            except Exception:
                self.fail(f"bad value for parameter '{path}': {v!r}", span)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            self.fail(f"bad value for parameter '{path}': {v!r}", span)
        if not math.isfinite(float(v)):
            self.fail(f"bad value for parameter '{path}': {v!r}", span)
        return (sp.Float(float(v)), None)

    def st_Param(self, st: ast.Param, scope: Scope, args) -> None:
        path = scope.prefix + st.name
        try:
            if scope.loop_depth:
                self.fail("declare parameters outside 'for' loops", st.span)
            bound = args.pop(st.name, None)
            ov = self._override(path, st.span)
            if ov is not None:
                val, dim = ov  # overrides are SI: never scaled
                span = st.span
                if st.unit is not None:
                    if isinstance(dim, Dimension) and dim != Dimension(st.unit.dim):
                        self.fail(f"unit mismatch: parameter '{path}' is declared [{st.unit.text}] but "
                                  f"the override is in {_fmt_dim(dim)}", st.span)
                    dim = Dimension(st.unit.dim)
                elif isinstance(dim, Dimension):
                    try:
                        _, ddim = self.eval(st.default, scope)
                    except _Fail:
                        ddim = None
                    if isinstance(ddim, Dimension) and ddim != dim:
                        self.fail(f"unit mismatch: parameter '{path}' is in {_fmt_dim(ddim)} but "
                                  f"the override is in {_fmt_dim(dim)}", st.span)
            else:
                if bound is not None:
                    arg, val, dim = bound
                    span = arg.span
                else:
                    val, dim = self.eval(st.default, scope)
                    span = st.default.span
                val = self._to_sympy(val, span)
                if st.unit is None and bound is not None and isinstance(dim, Dimension):
                    try:
                        _, ddim = self.eval(st.default, scope)
                    except _Fail:
                        ddim = None
                    if isinstance(ddim, Dimension) and ddim != dim:
                        self.fail(f"unit mismatch: parameter '{st.name}' of '{scope.comp.name}' is in "
                                  f"{_fmt_dim(ddim)} but the argument is in {_fmt_dim(dim)}", span)
                val, dim = self._check_unit("parameter", st.name, st.unit, val, dim, span)
            self._declare_value(scope.values, st.name,
                                self._make_param(path, val, st, dim, span,
                                                 bound=ov is None and bound is not None),
                                st.span, scope, "parameter")
        except _Fail:
            scope.values.maps[0].setdefault(st.name, (POISON, None))
            raise

    def _make_param(self, path: str, val, st: ast.Param, dim, span, bound: bool = False):
        if bound and isinstance(val, sp.Basic) and not isinstance(val, sp.MatrixBase) and val.free_symbols:
            # an argument written with the parent's parameters (``EJS_F e(m = m)``) stays
            # an expression of them, so overriding the parent's parameter reaches it too
            return (val, dim)
        if isinstance(val, sp.MatrixBase):
            if val.free_symbols - set(self.param_values):
                return (val, dim)
            return (val.xreplace(self.param_values), dim)
        if not isinstance(val, sp.Basic):
            self.fail(f"parameter '{st.name}' needs a numeric value", span)
        free = val.free_symbols
        if free - set(self.param_values):
            return (val, dim)  # bound to a signal expression: not a tunable parameter
        num = val.xreplace(self.param_values)
        try:
            f = float(num)
        except (TypeError, ValueError):
            self.fail(f"parameter '{st.name}' must be a real number, got {num}", span)
        if not math.isfinite(f):
            self.fail(f"parameter '{st.name}' is not finite ({f})", span)
        unit = _written_unit(st, dim)
        sym = sp.Symbol(path, real=True)
        self.params[path] = FParam(path, f, unit, st.doc, st.span)
        self.param_values[sym] = sp.Float(f)
        return (sym, dim)

    def st_Input(self, st: ast.Input, scope: Scope, args) -> None:
        path = scope.prefix + st.name
        try:
            if scope.loop_depth:
                self.fail("declare inputs outside 'for' loops", st.span)
            bound = args.pop(st.name, None)
            scope.inputs.setdefault(st.name, st.span)
            if bound is None:
                scope.free_inputs.setdefault(st.name, st.span)
            if bound is not None:
                arg, val, dim = bound
                if st.unit is not None and isinstance(dim, Dimension) and dim != Dimension(st.unit.dim):
                    self.fail(f"unit mismatch: input '{st.name}' is declared [{st.unit.text}] "
                              f"but the value is in {_fmt_dim(dim)}", arg.span)
                self._declare_value(scope.values, st.name, (val, dim), st.span, scope, "input")
                return
            default = None  # no default: Model.input records it, the simulator warns when unset
            dim = self._declared_dim(st.unit)
            if st.default is not None:
                v, d = self.eval(st.default, scope)
                v, dim = self._check_unit("input", st.name, st.unit, v, d, st.default.span)
                default = self.const_float(v, st.default.span, "the default of an input")
            if path in self.inputs:
                self.fail(f"duplicate input '{path}'", st.span)
            unit = _written_unit(st, dim)
            sym = sp.Symbol(path, real=True)
            self.inputs[path] = (default, unit, st.doc, st.span)
            self._declare_value(scope.values, st.name, (sym, dim), st.span, scope, "input")
        except _Fail:
            scope.values.maps[0].setdefault(st.name, (POISON, None))
            raise

    def st_Port(self, st: ast.Port, scope: Scope, args) -> None:
        if scope.loop_depth:
            self.fail("declare ports outside 'for' loops", st.span)
        domain, dim = self.port_type(st.type, scope)
        target = self.resolve_ref(st.target, scope, for_bond=False)
        if isinstance(target, PortInfo):
            target = target.target
        if not isinstance(target, FElem):
            self.fail(f"port '{st.name}' must be bound to an element of '{scope.comp.name}'", st.target.span)
        if target.kind in ("TF", "GY"):
            self.fail(f"port '{st.name}' is bound to a two-port; bind it to a junction or a one-port",
                      st.target.span)
        if domain is not None:
            if target.domain is not None and target.domain != domain:
                self.fail(f"domain mismatch: port '{st.name}' is {domain} but '{target.path}' is "
                          f"{target.domain}", st.span)
            target.domain = domain
        info = PortInfo(st.name, domain, dim, target, st.span, scope.label)
        if (st.name in scope.ports or st.name in scope.members
                or any(st.name in m for m in scope.values.maps[:-1])):
            self._duplicate(scope, st.name, "port", st.span)
            raise _Fail()
        scope.ports[st.name] = info
        self._remember(scope, st.name, "port", st.span)
        self.ports.append(info)

    def port_type(self, pt: ast.PortType | None, scope: Scope) -> tuple[str | None, int | None]:
        if pt is None:
            return None, None
        dim = None
        if pt.domain is not None and pt.domain not in DOMAINS:
            hint = _did_you_mean(pt.domain, list(DOMAINS))
            self.fail(f"unknown domain '{pt.domain}'{hint} (known: {', '.join(DOMAINS)})", pt.span)
        if pt.dim is not None:
            dim = self.const_int(pt.dim, scope)
            if dim < 1 or dim > 1000:
                self.fail(f"dimension must be between 1 and 1000, got {dim}", pt.dim.span)
        elif pt.domain is not None:
            dim = DOMAINS[pt.domain]
        return pt.domain, dim

    def st_Decl(self, st: ast.Decl, scope: Scope, args) -> None:
        if st.kind in ELEMENT_KEYWORDS:
            self._element(st, scope)
        elif st.kind in scope.file.components:
            self._instance(st, scope)
        else:
            name = st.kind
            cands = list(ELEMENT_KEYWORDS) + list(scope.file.components) + sorted(
                {"param", "input", "port", "let", "output", "integrate", "data", "for"})
            hint = _did_you_mean(name, cands)
            if not hint:
                for d in scope.file.dirs:
                    try:
                        known = (d / f"{name}.bg").is_file()
                    except (OSError, ValueError):  # e.g. a name too long for the file system
                        known = False
                    if known:
                        hint = f" (did you forget 'import {name}'?)"
                        break
            try:
                nm = self.inst_name(st.name, scope)
                scope.members.setdefault(nm, POISON)
            except _Fail:
                pass
            if scope.file.failed_imports:
                raise _Fail()  # most likely defined in the file that failed to import: said already
            self.fail(f"unknown element or component '{name}'{hint}", st.kind_span)

    def _element(self, st: ast.Decl, scope: Scope) -> None:
        kind = ELEMENT_KEYWORDS[st.kind]
        name = self.inst_name(st.name, scope)
        path = scope.prefix + name
        try:
            el = self._make_element(st, kind, name, path, scope)
        except _Fail:
            scope.members.setdefault(name, POISON)
            raise
        if self._declare_member(scope, name, el, st.name.span):
            self.elems[path] = el

    def _make_element(self, st: ast.Decl, kind: str, name: str, path: str, scope: Scope) -> FElem:
        domain, tdim = self.port_type(st.type, scope)
        el = FElem(path, kind, st.span, domain=domain)
        if st.args is not None:
            el.options = self._element_options(st, kind, name, scope)
        if st.doc:
            el.options = {**el.options, "doc": st.doc}
        if kind in ("0", "1"):
            if st.value is not None or st.law is not None:
                self.fail(f"a {kind}-junction takes no value", st.value.span if st.value else st.span)
            if st.init is not None:
                self.fail("only C and I elements have an initial state", st.init.span)
            el.dim = tdim
            el.typed_dim = tdim is not None
            return el
        if st.init is not None and kind not in ("C", "I"):
            self.fail("only C and I elements have an initial state", st.init.span)
        value = None
        if st.value is not None:
            v, _ = self.eval(st.value, scope)
            value = self._to_sympy(v, st.value.span)
        if st.law is not None:
            if value is not None:
                self.fail(f"give '{name}' either a value or a law, not both", st.law[0].span)
            if kind not in ("C", "I", "R"):
                self.fail(f"only C, I and R elements take a law, not {st.kind}", st.law[0].span)
        elif value is None:
            if kind in ("Se", "Sf"):
                value = sp.Integer(0)
            else:
                what = {"C": "capacitance", "I": "inertance", "R": "resistance"}.get(kind, "modulus")
                self.fail(f"{st.kind} '{name}' needs a value ({what})"
                          + (" or a law" if kind in ("C", "I", "R") else ""), st.span)
        # dimensions
        if kind in ("TF", "GY"):
            m = value if isinstance(value, sp.MatrixBase) else sp.Matrix([[value]])
            if m.shape == (1, 1):
                n = tdim or 1
                el.dims = (n, n)
            else:
                if tdim is not None and tdim != m.shape[1]:
                    self.fail(f"dimension mismatch: '{name}' is declared with dimension {tdim} "
                              f"but its modulus is {m.shape[0]}x{m.shape[1]}", st.value.span)
                el.dims = (m.shape[1], m.shape[0])
            el.dim = el.dims[0]
            el.value = m
        else:
            vdim = None
            if isinstance(value, sp.MatrixBase):
                r, c = value.shape
                if kind in ("Se", "Sf"):
                    if c != 1 and r != 1:
                        self.fail(f"the value of a source must be a scalar or a vector, got {r}x{c}",
                                  st.value.span)
                    vdim = max(r, c)
                    value = sp.Matrix(list(value))
                else:
                    if r != c and 1 not in (r, c):
                        self.fail(f"the parameter of {st.kind} '{name}' must be square, got {r}x{c}",
                                  st.value.span)
                    vdim = max(r, c)
                if vdim == 1:
                    value = value[0, 0]
                    vdim = None
            if vdim is not None and tdim is not None and vdim != tdim:
                self.fail(f"dimension mismatch: '{name}' is declared with dimension {tdim} "
                          f"but its value has dimension {vdim}", st.value.span)
            el.dim = vdim or tdim or 1
            el.typed_dim = True
            el.value = value
            if kind in ("C", "I") and value is not None:
                self._check_storage_value(st, kind, name, value)
            if st.law is not None:
                self._law(el, st, scope)
            if st.init is not None:
                iv, _ = self.eval(st.init, scope)
                iv = self._to_sympy(iv, st.init.span)
                if isinstance(iv, sp.MatrixBase):
                    if len(iv) != el.dim or 1 not in iv.shape:
                        self.fail(f"dimension mismatch: initial state of '{name}' has {len(iv)} entries, "
                                  f"the element has dimension {el.dim}", st.init.span)
                    iv = list(iv) if el.dim > 1 else iv[0]
                el.init = iv
            if path in self.initial_override:
                self.used_initial.add(path)
                el.init = self.initial_override[path]
        return el

    def _check_storage_value(self, st: ast.Decl, kind: str, name: str, value) -> None:
        """Refuse a constant C or I of zero (or a singular matrix): its law divides by it."""
        what = "capacitance" if kind == "C" else "inertance"
        v = value.xreplace(self.param_values) if isinstance(value, (sp.Basic, sp.MatrixBase)) else value
        if not getattr(v, "is_number", False) and not (isinstance(v, sp.MatrixBase) and not v.free_symbols):
            return  # depends on signals: not known until run time
        try:
            if isinstance(v, sp.MatrixBase):  # sympy: Float(0.0) == 0 is False; is_zero is right
                if 1 in v.shape:
                    zero = bool(any(x.is_zero for x in v))
                elif v.shape[0] <= 6:  # an exact determinant stays cheap up to 6x6
                    zero = bool(v.det().is_zero)
                else:
                    zero = bool(v.is_zero_matrix)
            else:
                zero = bool(v.is_zero)
        except (TypeError, ValueError, ArithmeticError):
            return
        if zero:
            law = "e = q/C" if kind == "C" else "f = p/I"
            shape = "" if not isinstance(v, sp.MatrixBase) else (
                " has a zero entry" if 1 in v.shape else " is singular")
            self.fail(f"{st.kind} '{name}': the {what}{shape or ' is 0'}; its law {law} divides by it "
                      f"(remove the element, or give a non-zero value)", st.value.span)

    def _element_options(self, st: ast.Decl, kind: str, name: str, scope: Scope) -> dict:
        """Options of an element, written as arguments: ``MTF r(orthogonal = 1) = R``."""
        opts: dict = {}
        for a in st.args:
            allowed = ELEMENT_OPTIONS.get(a.name)
            if allowed is None or kind not in allowed[0]:
                known = [k for k, (kinds, _) in ELEMENT_OPTIONS.items() if kind in kinds]
                what = f" (options of {st.kind}: {', '.join(known)})" if known else \
                    f" ({st.kind} takes no options)"
                self.fail(f"unknown option '{a.name}' of {st.kind} '{name}'{_did_you_mean(a.name, known)}"
                          f"{what}", a.span)
            if a.name in opts:
                self.fail(f"option '{a.name}' given twice", a.span)
            words = allowed[1]
            if words:
                if not isinstance(a.expr, ast.Name) or a.expr.name not in words:
                    self.fail(f"option '{a.name}' is one of {', '.join(words)}", a.expr.span)
                opts[a.name] = a.expr.name
            else:
                v = self.const(a.expr, scope)
                opts[a.name] = bool(v != 0)
        return opts

    def _law(self, el: FElem, st: ast.Decl, scope: Scope) -> None:
        forms = {"C": {"e": "q"}, "I": {"f": "p"}, "R": {"e": "f", "f": "e"}}[el.kind]
        seen = set()
        for eq in st.law:
            if eq.var not in forms:
                want = " or ".join(f"{k} = <expression of {v}>" for k, v in forms.items())
                self.fail(f"{'an' if el.kind in 'IR' else 'a'} {el.kind} law is written {{ {want} }}", eq.span)
            if eq.var in seen:
                self.fail(f"'{eq.var}' is given twice in the law", eq.span)
            seen.add(eq.var)
            arg = forms[eq.var]
            fn = self._make_law(eq.expr, arg, scope, el)
            # try it once now, so errors point at the line during elaboration
            probe = sp.Symbol(f"{el.path}.{arg}", real=True)
            fn(probe if el.dim == 1 else sp.Matrix([sp.Symbol(f"{el.path}.{arg}[{k}]", real=True)
                                                     for k in range(el.dim)]))
            if el.kind == "R" and eq.var == "f":
                el.inverse_law = fn
            else:
                el.law = fn

    def _make_law(self, expr: ast.Expr, var: str, scope: Scope, el: FElem) -> Callable:
        values = scope.values.new_child({})
        frozen = Scope(scope.prefix, scope.comp, scope.file, values, scope.members, scope.ports,
                       scope.outputs, scope.decl_spans)
        elab = self

        def law(x):
            values.maps[0][var] = (x, None)
            v, _ = elab.eval(expr, frozen)
            v = elab._to_sympy(v, expr.span)
            if isinstance(v, sp.MatrixBase) and v.shape == (1, 1):
                v = v[0, 0]
            if elab.placeholders and isinstance(v, sp.Basic):
                v = v.xreplace(elab.placeholders)
            return v

        def checked(x):
            try:
                return law(x)
            except _Fail:
                if elab.diags:
                    raise ElaborationError(diagnostics=[elab.diags[-1]]) from None
                raise ElaborationError("cannot evaluate law", span=expr.span) from None
        # during elaboration, let _Fail propagate so the statement is skipped
        checked.raw = law  # type: ignore[attr-defined]
        return _LawFn(law, checked, self)

    def _instance(self, st: ast.Decl, scope: Scope) -> None:
        comp, file = scope.file.components[st.kind]
        name = self.inst_name(st.name, scope)
        if st.value is not None or st.law is not None or st.init is not None:
            scope.members.setdefault(name, POISON)
            self.fail(f"a component instance takes arguments ('{st.kind} {name}(p = ...)'), "
                      f"not a value", (st.value or st.init or st.law[0]).span)
        if st.type is not None:
            self.fail("a component instance has no type annotation", st.type.span)
        args = {}
        failed = set()  # written, but their value is an error already reported
        refs: dict = {}  # arguments that read the instance's own signals (feedback written inline)
        outer, self.pending_self = self.pending_self, (scope, name, refs)
        try:
            for a in st.args or ():
                if a.name in args:
                    self.error(f"argument '{a.name}' given twice", a.span)
                    continue
                try:
                    v, d = self.eval(a.expr, scope)
                except _Fail:
                    failed.add(a.name)
                    continue
                args[a.name] = (a, v, d)
        finally:
            self.pending_self = outer
        if name in scope.members or name in scope.ports or any(name in m for m in scope.values.maps[:-1]):
            self._declare_member(scope, name, None, st.name.span, "instance")
            raise _Fail()
        scope.members[name] = POISON
        scope.decl_spans[name] = st.name.span
        scope.decl_kinds[name] = "instance"
        child = self.instantiate(comp, file, scope.prefix + name + ".", args, st.span)
        for a in failed:  # bound in the text: not "left unbound" (no cascade of errors)
            child.free_inputs.pop(a, None)
        scope.members[name] = child
        if refs:
            self._resolve_self_refs(scope, name, refs)

    def st_Connect(self, st: ast.Connect, scope: Scope, args) -> None:
        ends = []
        ok = True
        for r in st.refs:
            try:
                ends.append(self.endpoint(r, scope))
            except _Fail:
                ok = False
                ends.append(None)
        if not ok:
            raise _Fail()
        for k, arrow in enumerate(st.arrows):
            (a, ainfo), (b, binfo) = ends[k], ends[k + 1]
            span = _span_join(st.refs[k].span, st.refs[k + 1].span)
            if a is b:
                self.error(f"cannot bond '{a.path}' to itself", span)
                continue
            effort_from = None
            if arrow.stroke == "head":
                effort_from = a
            elif arrow.stroke == "tail":
                effort_from = b
            if st.fixed and effort_from is None:
                self.error("'fixed' needs a causal stroke: write '->|' or '|->'", span)
                continue
            if ainfo[0] and binfo[0] and ainfo[0] != binfo[0]:
                self.error(f"domain mismatch: '{ainfo[2]}' is {ainfo[0]} but '{binfo[2]}' is {binfo[0]}", span)
                continue
            bond = FBond(a, b, span, effort_from, st.fixed, ainfo, binfo)
            self.bonds.append(bond)

    def endpoint(self, r: ast.Ref, scope: Scope) -> tuple[FElem, tuple]:
        obj = self.resolve_ref(r, scope, for_bond=True)
        label = self.ref_label(r, scope)
        if isinstance(obj, PortInfo):
            return obj.target, (obj.domain or obj.target.domain, obj.dim, label)
        if isinstance(obj, FElem):
            return obj, (obj.domain, None, label)
        if isinstance(obj, Scope):
            ports = ", ".join(obj.ports) or "none"
            self.fail(f"'{label}' is a component instance; bond one of its ports (ports: {ports})", r.span)
        self.fail(f"'{label}' is not an element or port", r.span)

    def ref_label(self, r: ast.Ref, scope: Scope) -> str:
        s = r.head
        for p in r.parts:
            if isinstance(p, str):
                s += "." + p
            else:
                try:
                    s += f"[{self.const_int(p, scope)}]"
                except _Fail:
                    s += "[?]"
        return s

    def resolve_ref(self, r: ast.Ref, scope: Scope, for_bond: bool):
        """Resolve a reference to an element, port or instance."""
        parts = list(r.parts)
        name = r.head
        cur = scope
        while True:
            while parts and not isinstance(parts[0], str) and name not in cur.members \
                    and name not in cur.ports:
                name += f"[{self.const_int(parts.pop(0), scope)}]"
            if name in cur.members:
                obj = cur.members[name]
            elif name in cur.ports:
                obj = cur.ports[name]
            else:
                cands = list(cur.members) + list(cur.ports)
                if cur is not scope and cur.incomplete:
                    raise _Fail()  # the instance had errors of its own, reported already
                if cur is scope:
                    if name in scope.values:
                        self.fail(f"'{name}' is a value, not an element", r.span)
                    self.fail(f"undefined name '{name}'{_did_you_mean(name, cands)}", r.span)
                if for_bond:
                    self.fail(f"'{cur.label}' has no port '{name}' (ports: "
                              f"{', '.join(cur.ports) or 'none'})", r.span)
                self.fail(f"'{cur.label}' has no element or port '{name}'{_did_you_mean(name, cands)}",
                          r.span)
            if obj is POISON:
                raise _Fail()
            if not parts:
                if for_bond and cur is not scope and not isinstance(obj, PortInfo):
                    self.fail(f"'{name}' is inside '{cur.label}'; bond one of its ports "
                              f"(ports: {', '.join(cur.ports) or 'none'})", r.span)
                return obj
            nxt = parts.pop(0)
            if isinstance(obj, Scope) and isinstance(nxt, str):
                cur, name = obj, nxt
                continue
            what = nxt if isinstance(nxt, str) else "[...]"
            self.fail(f"'{name}' has no member '{what}'", r.span)

    def _unit_from_index(self, st, scope: Scope):
        """``output w1 [rad/s] = ...``: the grammar reads ``[rad/s]`` as an index of the name.

        The last bracket is the declared unit when it reads as a unit (names
        joined by ``*``, ``/`` and ``^`` with integer exponents), even if one of
        its names is also a value in scope (``[m/s]`` beside a parameter ``m``).
        It stays an index when it is an integer: a number (``q[1]``) or a single
        name whose value is an integer constant (a loop variable ``q[m]``, an
        integer parameter ``q[N]``).  Returns the statement, rewritten if so.
        """
        name, unit = st.name, st.unit
        if unit is not None or not name.indices:
            return st
        last = name.indices[-1]
        if self._integer_index(last, scope):
            return st

        text = _unit_text(last)
        if text is None:
            return st
        try:
            u = parse_unit(text)
        except UnitError as err:
            undefined = [n.name for n in _names_in(last) if n.name not in scope.values and n.name != "t"
                         and n.name not in CONSTANTS and n.name not in scope.members]
            if undefined:  # neither a unit nor an index: say both (`[degC]`, `[m/ss]`)
                self.fail(f"[{text}] is neither a unit ({err.message}) nor an index "
                          f"(undefined name '{undefined[0]}')", last.span)
            return st
        decl = ast.UnitDecl(text, u.factor, u.dim.exps, span=last.span)
        return dataclasses.replace(st, name=ast.InstName(name.base, name.indices[:-1], span=name.span), unit=decl)

    def _check_bracketed_unit(self, e: ast.Index, scope: Scope) -> None:
        """``input U = 0 [V]``: a unit in brackets after a value reads as an index of it."""
        if len(e.indices) != 1 or isinstance(e.obj, ast.Name) and e.obj.name not in scope.values:
            return  # (an element or instance name such as link[i] is resolved by the caller)
        text = _unit_text(e.indices[0])
        if text is None or not _names_in(e.indices[0]) or any(n.name in scope.values or n.name in scope.members or n.name in CONSTANTS
                               or n.name == "t" for n in _names_in(e.indices[0])):
            return
        try:
            parse_unit(text)
        except UnitError:
            return
        hints = []
        st = self.current_stmt
        kw = {ast.Param: "param", ast.Input: "input", ast.Output: "output", ast.Integrate: "integrate",
              ast.Signal: "signal"}.get(type(st))
        if kw is not None and getattr(st, "unit", None) is None:
            name = st.name if isinstance(st.name, str) else st.name.base
            value = _shown(e.obj) if isinstance(st, (ast.Param, ast.Input)) else "..."
            hints.append(f"declare the unit after the name, '{kw} {name} [{text}] = {value}'")
        if isinstance(e.obj, ast.Number):
            hints.append(f"write it after the number without brackets, '{e.obj.text} {text}'")
        elif not hints:
            hints.append(f"multiply by a quantity, '{_shown(e.obj)} * 1 {text}'")
        first = _names_in(e.indices[0])[0].name
        self.fail(f"[{text}] after a value is read as an index, not a unit (undefined name '{first}'); "
                  + ", or ".join(hints),
                  e.indices[0].span)

    def _integer_index(self, e, scope: Scope) -> bool:
        """Whether the bracket ``e`` after a name is an integer: a number, or one name
        bound to an integer constant.  Evaluates nothing that could report an error."""
        while isinstance(e, ast.UnaryOp) and e.op == "-":
            e = e.operand
        if isinstance(e, ast.Number):
            return True
        if not isinstance(e, ast.Name) or e.name not in scope.values:
            return False
        v = scope.values[e.name][0]
        if v is POISON or not isinstance(v, (sp.Basic, int, float)) or isinstance(v, sp.MatrixBase):
            return False
        v = sp.sympify(v).xreplace(self.param_values)
        if not getattr(v, "is_number", False):
            return False
        try:
            f = complex(v)
        except (TypeError, ValueError):
            return False
        return f.imag == 0 and math.isfinite(f.real) and f.real == round(f.real)

    def st_Integrate(self, st: ast.Integrate, scope: Scope, args) -> None:
        st = self._unit_from_index(st, scope)
        name = self.inst_name(st.name, scope)
        path = scope.prefix + name
        try:
            v, d = self.eval(st.expr, scope)
            v = self._to_sympy(v, st.expr.span)
            init = sp.Integer(0)
            if st.init is not None:
                iv, idim = self.eval(st.init, scope)
                iv = self._to_sympy(iv, st.init.span)
                # like a parameter: a bare number is read in the declared unit
                init, _ = self._check_unit("integrator", name, st.unit, iv, idim, st.init.span)
            if path in self.initial_override:
                self.used_initial.add(path)
                init = self.initial_override[path]
            if isinstance(v, sp.MatrixBase) and v.shape == (1, 1):
                v = v[0, 0]
            if isinstance(v, sp.MatrixBase):
                if 1 not in v.shape:
                    self.fail("an integrator integrates a scalar or a vector, not a matrix", st.expr.span)
                v = sp.Matrix(list(v))
                ph = sp.Matrix([self._placeholder(f"int {path}[{k}]") for k in range(len(v))])
                if isinstance(init, sp.MatrixBase):
                    if len(init) != len(v):
                        self.fail(f"dimension mismatch: initial value has {len(init)} entries, "
                                  f"the integrand {len(v)}", st.init.span)
                    init = list(init)
            else:
                ph = self._placeholder(f"int {path}")
                if isinstance(init, sp.MatrixBase):
                    self.fail("the initial value of a scalar integrator must be a scalar", st.init.span)
            if path in self.integrators or path in self.elems:
                self._duplicate(scope, name, "integrator", st.name.span)
                raise _Fail()
            # the state is SI (its name is used in expressions): a unit with a factor
            # (``[mm]``, ``[deg]``) is reported as the SI unit of the numbers
            unit = _si_unit_text(st.unit) if st.unit is not None else None
            self.integrators[path] = (v, init, unit, st.span, ph)
            self._declare_value(scope.values.maps[-2] if len(scope.values.maps) > 1 else scope.values,
                                name, (ph, self._declared_dim(st.unit)), st.name.span, scope, "integrator")
        except _Fail:
            scope.values.maps[0].setdefault(name, (POISON, None))
            raise

    def st_Signal(self, st: ast.Signal, scope: Scope, args) -> None:
        st = self._unit_from_index(st, scope)
        name = self.inst_name(st.name, scope)
        path = scope.prefix + name
        # declared in the component's own layer, so it outlives the loop that made it
        layer = scope.values.maps[-2] if len(scope.values.maps) > 1 else scope.values
        try:
            v, d = self.eval(st.expr, scope)
            v = self._to_sympy(v, st.expr.span)
            if st.unit is not None and isinstance(d, Dimension) and d != Dimension(st.unit.dim):
                self.fail(f"unit mismatch: signal '{name}' is declared [{st.unit.text}] but the value "
                          f"is in {_fmt_dim(d)}", st.expr.span)
            if isinstance(v, sp.MatrixBase) and v.shape == (1, 1):
                v = v[0, 0]
            if isinstance(v, sp.MatrixBase):
                r, c = v.shape
                ph = sp.Matrix(r, c, [self._placeholder(f"sig {path}[{i},{j}]")
                                      for i in range(r) for j in range(c)])
            else:
                ph = self._placeholder(f"sig {path}")
            if path in self.signal_defs or path in self.integrators or path in self.elems:
                self._duplicate(scope, name, "signal", st.name.span)
                raise _Fail()
            unit = st.unit.text if st.unit is not None else None
            self.signal_defs[path] = (v, ph, unit, st.doc, st.span)
            dim = self._declared_dim(st.unit) if st.unit is not None else (d if isinstance(d, Dimension) else None)
            self._declare_value(layer, name, (ph, dim), st.name.span, scope, "signal")
        except _Fail:
            layer.setdefault(name, (POISON, None))
            raise

    def st_Output(self, st: ast.Output, scope: Scope, args) -> None:
        st = self._unit_from_index(st, scope)
        name = self.inst_name(st.name, scope)
        path = scope.prefix + name
        v, d = self.eval(st.expr, scope)
        v = self._to_sympy(v, st.expr.span)
        if path in self.outputs:
            self.fail(f"duplicate output '{name}'", st.name.span)
        unit = st.unit.text if st.unit is not None else (si_unit_name(d) if isinstance(d, Dimension) else None)
        if st.unit is not None and isinstance(d, Dimension) and d != Dimension(st.unit.dim):
            self.fail(f"unit mismatch: output '{name}' is declared [{st.unit.text}] but the value "
                      f"is in {_fmt_dim(d)}", st.expr.span)
        # the output's number is in its declared unit: [mm/s] divides the SI value by 1e-3
        shown = v / sp.Float(st.unit.factor) if st.unit is not None and st.unit.factor != 1.0 else v
        self.outputs[path] = (shown, unit, st.doc, st.span)
        if st.unit is None:
            self.undeclared_units.add(path)  # the unit (if any) comes from the value: see build()
        else:
            self.declared_units[path] = (v, st.unit, st.span)  # checked against the domain in build()
        scope.outputs[name] = (v, d)  # read as ``inst.name`` in an expression: SI, like every value

    def st_For(self, st: ast.For, scope: Scope, args) -> None:
        a = self.const_int(st.start, scope)
        b = self.const_int(st.stop, scope)
        if b - a + 1 > MAX_LOOP:
            self.fail(f"loop of {b - a + 1} iterations (at most {MAX_LOOP})", st.span)
        if st.var in scope.values or st.var in scope.members:
            self.fail(f"loop variable '{st.var}' hides another name", st.span)
        self.iterations += max(0, b - a + 1)
        if self.iterations > MAX_ITERATIONS:
            self.error(f"more than {MAX_ITERATIONS} loop iterations in all (nested loops multiply)",
                       st.span)
            raise _Abort()  # not just this statement: the enclosing loops would go on
        for i in range(a, b + 1):
            saved = scope.values
            scope.values = saved.new_child({st.var: (sp.Integer(i), _LIT)})
            scope.loop_depth += 1
            try:
                self.exec_block(st.body, scope, args)
            finally:
                scope.values = saved
                scope.loop_depth -= 1

    def st_Component(self, st, scope, args) -> None:
        self.fail("components cannot be nested; define them at the top of the file", st.span)

    def st_Import(self, st, scope, args) -> None:  # pragma: no cover - grammar forbids
        self.fail("'import' belongs at the top of the file", st.span)

    # ----------------------------------------------------------- evaluation
    def _placeholder(self, label: str) -> sp.Symbol:
        self._counter += 1
        return sp.Symbol(f"\u27ea{label}#{self._counter}\u27eb", real=True)

    def _to_sympy(self, v, span):
        if isinstance(v, DataNode):
            return self._data_value(v, span)
        if isinstance(v, _Poison):
            raise _Fail()
        if isinstance(v, (FElem, Scope, PortInfo)):
            label = v.path if isinstance(v, FElem) else (v.label if isinstance(v, Scope) else v.name)
            self.fail(f"'{label}' is an element, instance or port, not a value; "
                      f"read its signals with effort(...), flow(...) or state(...)", span)
        if isinstance(v, sp.MatrixBase):
            return sp.Matrix(v)
        if isinstance(v, sp.Basic):
            return v
        self.fail("not a numeric value", span)

    def _data_value(self, node: DataNode, span):
        obj = node.obj
        try:
            if isinstance(obj, bool):
                return sp.Integer(int(obj))
            if isinstance(obj, (int, float)):
                if isinstance(obj, float) and not math.isfinite(obj):
                    raise ValueError
                return sp.Float(obj) if isinstance(obj, float) else sp.Integer(obj)
            if isinstance(obj, list) and obj and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                      for x in obj):
                return sp.Matrix([sp.Float(x) for x in obj])
            if isinstance(obj, list) and obj and all(isinstance(r, list) and r for r in obj):
                rows = [[sp.Float(x) for x in r] for r in obj]
                if any(len(r) != len(rows[0]) for r in rows) or any(
                        not isinstance(x, (int, float)) or isinstance(x, bool) for r in obj for x in r):
                    raise ValueError
                return sp.Matrix(rows)
        except (ValueError, TypeError):
            pass
        kind = "a table" if isinstance(obj, dict) else ("a list" if isinstance(obj, list) else type(obj).__name__)
        self.fail(f"'{node.label}' is {kind}, not a number, vector or matrix", span)

    def const(self, e: ast.Expr, scope: Scope):
        v, _ = self.eval(e, scope)
        v = self._to_sympy(v, e.span)
        if isinstance(v, sp.MatrixBase):
            self.fail("expected a number, got a matrix", e.span)
        v = v.xreplace(self.param_values)
        if not v.is_number:
            self.fail("expected a value known at compile time (it depends on signals)", e.span)
        return v

    def const_int(self, e: ast.Expr, scope: Scope) -> int:
        v = self.const(e, scope)
        return self._as_int(v, e.span)

    def _as_int(self, v, span) -> int:
        try:
            f = complex(v)
        except (TypeError, ValueError):
            self.fail("expected an integer", span)
        if f.imag != 0 or not math.isfinite(f.real) or f.real != round(f.real):
            self.fail(f"expected an integer, got {v}", span)
        return int(round(f.real))

    def const_float(self, v, span, what: str) -> float:
        v = self._to_sympy(v, span)
        if isinstance(v, sp.MatrixBase):
            self.fail(f"{what} must be a number", span)
        v = v.xreplace(self.param_values)
        try:
            f = float(v)
        except (TypeError, ValueError):
            self.fail(f"{what} must be a number known at compile time", span)
        if not math.isfinite(f):
            self.fail(f"{what} is not finite", span)
        return f

    def eval(self, e: ast.Expr, scope: Scope):
        """Evaluate an expression to ``(value, dimension)``."""
        pending = self.pending_self
        if pending is not None and pending[0] is scope and isinstance(e, _REF_NODES):
            text = self._self_ref_text(e, scope, pending[1])
            if text == pending[1]:
                self.fail(f"'{text}' is the instance being declared, not a value; an argument can read "
                          f"one of its signals ({text}.<output>)", e.span)
            if text is not None:
                return self._self_ref(e, text, pending)
        meth = getattr(self, "ev_" + type(e).__name__)
        return meth(e, scope)

    # -- an instance's arguments reading its own signals: feedback written inline
    def _self_ref_text(self, e: ast.Expr, scope: Scope, inst: str) -> str | None:
        """``mm.ub.q[1]`` (indices evaluated) when ``e`` reads a member of the instance
        ``inst`` whose arguments are being evaluated, else None."""
        if isinstance(e, ast.Name):
            return inst if e.name == inst and e.name not in scope.values else None
        if isinstance(e, ast.Attr):
            base = self._self_ref_text(e.obj, scope, inst)
            return None if base is None else f"{base}.{e.attr}"
        if isinstance(e, ast.Index):
            if isinstance(e.obj, ast.Name) and e.obj.name not in scope.values and len(e.indices) == 1 \
                    and f"{e.obj.name}[{self.const_int(e.indices[0], scope)}]" == inst:
                return inst  # an instance of an array of them: c[2]
            base = self._self_ref_text(e.obj, scope, inst)
            if base is None or base == inst:
                return None
            return f"{base}[{', '.join(str(self.const_int(i, scope)) for i in e.indices)}]"
        if isinstance(e, ast.Call) and e.func in ("flow", "effort", "state") and len(e.args) == 1:
            base = self._self_ref_text(e.args[0], scope, inst)
            return None if base is None else f"{e.func}({base})"
        return None

    def _self_ref(self, e: ast.Expr, text: str, pending: tuple):
        """A named signal for ``text`` (the instance's own output or sensor, read in one of
        its arguments), defined once the instance exists (see :meth:`_resolve_self_refs`)."""
        scope, inst, refs = pending
        if text not in refs:
            path = f"{scope.prefix}{inst}.arg_ref{len(refs) + 1}"
            refs[text] = (sp.Symbol(path, real=True), e)
        return refs[text][0], None

    def _resolve_self_refs(self, scope: Scope, inst: str, refs: dict) -> None:
        """Define each signal an instance's arguments read from the instance itself.

        The signal is defined after every signal of the instance (``signal_defs`` keeps
        declaration order), so its expression can use them; the instance's own
        expressions hold its symbol, which needs no placeholder.  A loop that goes
        through a state is an ODE; one that does not is an algebraic loop, which the
        equations stage solves (and ``bondgraph check`` lists) like any other.
        """
        for text, (sym, e) in refs.items():
            try:
                v, d = self.eval(e, scope)
                v = self._to_sympy(v, e.span)
                if isinstance(v, sp.MatrixBase):
                    if v.shape != (1, 1):
                        shape = "vector" if 1 in v.shape else "matrix"
                        self.fail(f"'{text}' is a {v.shape[0]}x{v.shape[1]} {shape}; an argument of "
                                  f"'{inst}' can read one entry of its own signals at a time "
                                  f"(index it: {text}[1])", e.span)
                    v = v[0, 0]
            except _Fail:
                scope.incomplete = True
                continue
            unit = si_unit_name(d) if isinstance(d, Dimension) and d != DIMENSIONLESS else None
            self.signal_defs[sym.name] = (v, sym, unit, f"{text}, read by an argument of {inst}", e.span)

    def ev_Number(self, e: ast.Number, scope):
        if re.fullmatch(r"\d+", e.text):
            return sp.Integer(int(e.text)), _LIT
        if not math.isfinite(e.value):
            self.fail("number out of range", e.span)
        return sp.Float(e.value), _LIT

    def ev_Quantity(self, e: ast.Quantity, scope):
        if not math.isfinite(e.value):
            self.fail("number out of range", e.span)
        return sp.Float(e.value), Dimension(e.dim)

    def ev_Name(self, e: ast.Name, scope: Scope):
        n = e.name
        if n in scope.values:
            v = scope.values[n]
            if v[0] is POISON:
                raise _Fail()
            return v
        if n == "t":
            return TIME, None  # untracked: sin(t), exp(-t/tau) are common
        if n in CONSTANTS:
            return CONSTANTS[n], _LIT
        if n in scope.members:
            m = scope.members[n]
            if m is POISON:
                raise _Fail()
            return m, None
        if n in scope.ports:
            return scope.ports[n], None
        if n in FUNCTIONS or n in SPECIAL:
            self.fail(f"'{n}' is a function; call it as {n}(...)", e.span)
        cands = list(scope.values) + list(scope.members) + list(CONSTANTS) + ["t"]
        self.fail(f"undefined name '{n}'{_did_you_mean(n, cands)}", e.span)

    def ev_Attr(self, e: ast.Attr, scope: Scope):
        obj, d = self.eval(e.obj, scope)
        if isinstance(obj, DataNode):
            if isinstance(obj.obj, dict):
                if e.attr not in obj.obj:
                    keys = ", ".join(map(str, obj.obj)) or "none"
                    self.fail(f"data '{obj.label}' has no field '{e.attr}' (fields: {keys})", e.span)
                return DataNode(obj.obj[e.attr], f"{obj.label}.{e.attr}"), None
            self.fail(f"'{obj.label}' is a list; index it with [i]", e.span)
        if isinstance(obj, Scope):
            if e.attr in obj.outputs:
                return obj.outputs[e.attr]
            if e.attr in obj.values.maps[0]:
                v = obj.values.maps[0][e.attr]
                if v[0] is POISON:
                    raise _Fail()
                return v
            if e.attr in obj.members:
                m = obj.members[e.attr]
                if m is POISON:
                    raise _Fail()
                return m, None
            if e.attr in obj.ports:
                return obj.ports[e.attr], None
            if obj.incomplete:
                raise _Fail()  # the instance had errors of its own, reported already
            cands = list(obj.outputs) + list(obj.values.maps[0]) + list(obj.members) + list(obj.ports)
            self.fail(f"'{obj.label}' has no member '{e.attr}'{_did_you_mean(e.attr, cands)}", e.span)
        if isinstance(obj, sp.MatrixBase) and e.attr == "T":
            return obj.T, d
        if isinstance(obj, _Poison):
            raise _Fail()
        self.fail(f"'.{e.attr}' cannot be applied here", e.span)

    def ev_Index(self, e: ast.Index, scope: Scope):
        self._check_bracketed_unit(e, scope)
        # name interpolation: link[i] names an element or instance
        if isinstance(e.obj, ast.Name) and e.obj.name not in scope.values and len(e.indices) == 1:
            name = f"{e.obj.name}[{self.const_int(e.indices[0], scope)}]"
            for table in (scope.values, scope.members, scope.ports):
                if name in table:
                    v = table[name]
                    if isinstance(table, dict) and table is not scope.values:
                        if v is POISON:
                            raise _Fail()
                        return v, None
                    if v[0] is POISON:
                        raise _Fail()
                    return v
        if isinstance(e.obj, ast.Attr) and len(e.indices) == 1:
            inner, _ = self.eval(e.obj.obj, scope)
            if isinstance(inner, Scope):
                name = f"{e.obj.attr}[{self.const_int(e.indices[0], scope)}]"
                own = inner.values.maps[0]      # its params, lets and signals: read-only
                for table in (inner.outputs, own, inner.members, inner.ports):
                    if name in table:
                        v = table[name]
                        if table is own and v[0] is POISON:
                            raise _Fail()
                        return v if table is inner.outputs or table is own else (v, None)
        obj, d = self.eval(e.obj, scope)
        idx = [self.const_int(i, scope) for i in e.indices]
        if isinstance(obj, DataNode):
            o = obj.obj
            if isinstance(o, list) and len(idx) == 1:
                k = idx[0]
                if not 1 <= k <= len(o):
                    self.fail(f"index {k} out of range: '{obj.label}' has {len(o)} entries "
                              f"(indices start at 1)", e.indices[0].span)
                return DataNode(o[k - 1], f"{obj.label}[{k}]"), None
            if not isinstance(o, list):
                self.fail(f"'{obj.label}' is not a list", e.span)
        v = self._to_sympy(obj, e.obj.span)
        if not isinstance(v, sp.MatrixBase):
            if isinstance(e.obj, ast.Name):
                self.fail(f"undefined name '{e.obj.name}[{idx[0]}]'", e.span)
            self.fail("only vectors and matrices can be indexed", e.span)
        r, c = v.shape
        if len(idx) == 1:
            k = idx[0]
            if c == 1 or r == 1:
                n = len(v)
                if not 1 <= k <= n:
                    self.fail(f"index {k} out of range 1..{n}", e.indices[0].span)
                return list(v)[k - 1], d
            if not 1 <= k <= r:
                self.fail(f"row {k} out of range 1..{r}", e.indices[0].span)
            return v[k - 1, :].T, d
        i, j = idx
        if not (1 <= i <= r and 1 <= j <= c):
            self.fail(f"index [{i}, {j}] out of range for a {r}x{c} matrix", e.span)
        return v[i - 1, j - 1], d

    def ev_Array(self, e: ast.Array, scope: Scope):
        if not e.items:
            self.fail("empty vector", e.span)
        vals = []
        dims = []
        for it in e.items:
            v, d = self.eval(it, scope)
            vals.append(self._to_sympy(v, it.span))
            dims.append(d)
        d = dims[0] if all(x == dims[0] for x in dims) else None
        if all(isinstance(v, sp.MatrixBase) for v in vals):
            rows = []
            for v, it in zip(vals, e.items):
                if 1 not in v.shape:
                    self.fail("matrix rows must be vectors", it.span)
                rows.append(list(v))
            if any(len(r) != len(rows[0]) for r in rows):
                self.fail("matrix rows have different lengths", e.span)
            return sp.Matrix(rows), d
        if any(isinstance(v, sp.MatrixBase) for v in vals):
            self.fail("mixing numbers and vectors in one vector", e.span)
        return sp.Matrix(vals), d

    def ev_UnaryOp(self, e: ast.UnaryOp, scope: Scope):
        v, d = self.eval(e.operand, scope)
        v = self._to_sympy(v, e.operand.span)
        return _negated(v), d

    def ev_BinOp(self, e: ast.BinOp, scope: Scope):
        a, da = self.eval(e.left, scope)
        b, db = self.eval(e.right, scope)
        a = self._to_sympy(a, e.left.span)
        b = self._to_sympy(b, e.right.span)
        op = e.op
        try:
            if op in "+-":
                if isinstance(da, Dimension) and isinstance(db, Dimension) and da != db:
                    self.fail(f"unit mismatch: cannot {'add' if op == '+' else 'subtract'} "
                              f"{_fmt_dim(da)} and {_fmt_dim(db)}", e.span)
                ma, mb = isinstance(a, sp.MatrixBase), isinstance(b, sp.MatrixBase)
                if ma != mb:
                    if ma and a.shape == (1, 1):
                        a = a[0, 0]
                    elif mb and b.shape == (1, 1):
                        b = b[0, 0]
                    else:
                        self.fail(f"cannot {'add' if op == '+' else 'subtract'} a matrix and a number",
                                  e.span)
                elif ma and a.shape != b.shape:
                    self.fail(f"shape mismatch: {a.shape[0]}x{a.shape[1]} {op} {b.shape[0]}x{b.shape[1]}",
                              e.span)
                d = da if isinstance(da, Dimension) else (db if isinstance(db, Dimension) else
                                                           (_LIT if da == _LIT and db == _LIT else None))
                return (a + b if op == "+" else a - b), d
            if op in "*@":
                ma, mb = isinstance(a, sp.MatrixBase), isinstance(b, sp.MatrixBase)
                if ma and mb:
                    if a.shape[1] != b.shape[0]:
                        if a.shape == (1, 1) or b.shape == (1, 1):
                            pass
                        else:
                            self.fail(f"shape mismatch: cannot multiply {a.shape[0]}x{a.shape[1]} by "
                                      f"{b.shape[0]}x{b.shape[1]}", e.span)
                    if a.shape == (1, 1) and a.shape[1] != b.shape[0]:
                        a = a[0, 0]
                    elif b.shape == (1, 1) and a.shape[1] != b.shape[0]:
                        b = b[0, 0]
                return _product(a, b), _mul_dim(da, db, 1)
            if op == "/":
                if isinstance(b, sp.MatrixBase):
                    if b.shape != (1, 1):
                        self.fail("cannot divide by a matrix; use inv(M)", e.right.span)
                    b = b[0, 0]
                if b == 0:
                    self.fail("division by zero", e.span)
                return a / b, _mul_dim(da, db, -1)
            if op == "^":
                if isinstance(b, sp.MatrixBase):
                    self.fail("the exponent must be a number", e.right.span)
                bn = b.xreplace(self.param_values) if b.free_symbols else b
                if bn.is_number:
                    try:
                        big = abs(complex(bn)) > MAX_EXPONENT
                    except (TypeError, ValueError):
                        big = True
                    if big:
                        self.fail(f"exponent too large (at most {MAX_EXPONENT})", e.right.span)
                if isinstance(a, sp.MatrixBase):
                    if a.shape[0] != a.shape[1]:
                        self.fail("only square matrices can be raised to a power", e.left.span)
                    k = self._as_int(b, e.right.span)
                    if k < 0:
                        a = _inv(a)
                        k = -k
                    return a ** k, None
                if a == 0 and bn.is_number and complex(bn).real < 0:
                    self.fail("division by zero", e.span)
                d = None
                if isinstance(da, Dimension):
                    if bn.is_number and complex(bn).imag == 0 and float(complex(bn).real).is_integer():
                        d = da ** int(complex(bn).real)
                    elif not da.is_dimensionless:
                        d = None
                elif da == _LIT:
                    d = _LIT
                return a ** b, d
        except _Fail:
            raise
        except (sp.ShapeError, sp.NonSquareMatrixError, TypeError, ValueError, ZeroDivisionError,
                ArithmeticError, AttributeError, IndexError) as exc:
            self.fail(f"cannot evaluate '{op}': {exc}", e.span)
        self.fail(f"unknown operator '{op}'", e.span)

    def ev_Call(self, e: ast.Call, scope: Scope):
        f = e.func
        if f in ("flow", "effort", "state"):
            if len(e.args) != 1:
                self.fail(f"{f}() takes one element, junction or port", e.span)
            el = self._sensor_target(e.args[0], scope, f)
            if f == "state" and el.kind not in ("C", "I"):
                self.fail(f"state() needs a C or I element; '{el.path}' is {el.kind}", e.args[0].span)
            for s in self.sensors:
                if s.what == f and s.elem is el:
                    return s.symbol, None
            n = el.dim or 1
            label = f"{f} {el.path}"
            sym = self._placeholder(label) if n == 1 else sp.Matrix(
                [self._placeholder(f"{label}[{k}]") for k in range(n)])
            # the dimension of a junction may still be unknown: fixed up in build()
            self.sensors.append(Sensor(f, el, e.span, sym))
            return sym, None
        if f == "len":
            if len(e.args) != 1:
                self.fail("len() takes one argument", e.span)
            v, _ = self.eval(e.args[0], scope)
            if isinstance(v, DataNode):
                if isinstance(v.obj, (list, dict)):
                    return sp.Integer(len(v.obj)), _LIT
                self.fail(f"'{v.label}' has no length", e.span)
            v = self._to_sympy(v, e.args[0].span)
            if isinstance(v, sp.MatrixBase):
                return sp.Integer(v.shape[0] if v.shape[1] != 1 or True else len(v)), _LIT
            self.fail("len() needs a list, a vector or a matrix", e.span)
        if f in ("serial_len", "tree_len"):
            return self._table_len(e, scope, serial=f == "serial_len")
        if f not in FUNCTIONS:
            self.fail(f"unknown function '{f}'{_did_you_mean(f, list(FUNCTIONS) + list(SPECIAL))}", e.span)
        fn, lo, hi, keep = FUNCTIONS[f]
        if not lo <= len(e.args) <= hi:
            want = str(lo) if lo == hi else f"{lo} to {hi}"
            self.fail(f"{f}() takes {want} argument{'s' if hi != 1 else ''}, got {len(e.args)}", e.span)
        vals, dims = [], []
        for a in e.args:
            v, d = self.eval(a, scope)
            vals.append(self._to_sympy(v, a.span))
            dims.append(d)
        if f in ("sin", "cos", "tan", "exp", "log", "sinh", "cosh", "tanh", "rotx", "roty", "rotz"):
            d = dims[0]
            if isinstance(d, Dimension) and not d.is_dimensionless:
                self.fail(f"unit mismatch: {f}() needs a dimensionless argument, got {_fmt_dim(d)}",
                          e.args[0].span)
        if f in ("eye", "zeros", "ones"):
            vals = [self._as_int(v.xreplace(self.param_values), a.span) for v, a in zip(vals, e.args)]
        try:
            out = fn(*vals)
        except _Fail:
            raise
        except (sp.ShapeError, sp.NonSquareMatrixError, TypeError, ValueError, ZeroDivisionError,
                ArithmeticError, AttributeError, IndexError) as exc:
            self.fail(f"{f}(): {exc}", e.span)
        return out, (dims[0] if keep and dims else None)

    def _table_len(self, e: ast.Call, scope: Scope, serial: bool):
        """``serial_len(F.joints)`` / ``tree_len(F.joints)``: the number of rows of an MDH table.

        serial_len: a row's ``parent`` (0-based, -1 = the base), when given, must
        be the previous row, so that a tree table is refused rather than read as a
        chain.  tree_len: every row needs an integer ``parent`` in -1 .. k-1.
        """
        f = "serial_len" if serial else "tree_len"
        if len(e.args) != 1:
            self.fail(f"{f}() takes one argument", e.span)
        v, _ = self.eval(e.args[0], scope)
        if not (isinstance(v, DataNode) and isinstance(v.obj, list)):
            self.fail(f"{f}() needs a list of table rows (e.g. F.joints)", e.span)
        for k, row in enumerate(v.obj):
            if not isinstance(row, dict):
                continue
            p = row.get("parent", k - 1 if serial else None)
            if serial and p != k - 1:
                self.error(f"'{v.label}[{k + 1}].parent' is {p!r}, not the previous row "
                           f"({k - 1}, 0-based, -1 = the base): this component builds serial chains "
                           f"only; use MDHTree for a tree table (docs/library.md)", e.span)
            elif not serial and (isinstance(p, bool) or not isinstance(p, int) or not -1 <= p < k):
                self.error(f"'{v.label}[{k + 1}].parent' is {p!r}: a tree table needs an integer "
                           f"parent in -1 .. {k - 1} (0-based, -1 = the base, parents first)", e.span)
                raise _Abort()  # the tree's wiring cannot be built: no cascade of errors
        return sp.Integer(len(v.obj)), _LIT

    def _sensor_target(self, a: ast.Expr, scope: Scope, f: str) -> FElem:
        v, _ = self.eval(a, scope)
        if isinstance(v, PortInfo):
            return v.target
        if isinstance(v, FElem):
            return v
        if isinstance(v, Scope):
            self.fail(f"{f}() needs an element or a port; '{v.label}' is a component instance", a.span)
        self.fail(f"{f}() needs an element, a junction or a port", a.span)

    # -------------------------------------------------------------- finish
    def infer_dims(self) -> None:
        # assign two-port ports like Model does: a bond arriving uses port 1, leaving port 2
        used: dict[int, set[int]] = {}
        for b in self.bonds:
            for el, role in ((b.tail, "tail"), (b.head, "head")):
                if el.kind not in ("TF", "GY"):
                    continue
                u = used.setdefault(id(el), set())
                want = 1 if role == "tail" else 0
                port = want if want not in u else (1 - want)
                if port in u:
                    self.error(f"all ports of {el.kind} '{el.path}' are already connected", b.span)
                    port = want
                u.add(port)
                if role == "tail":
                    b.tail_port = port
                else:
                    b.head_port = port
        for p in self.ports:
            if p.target.kind in ("0", "1") and p.dim is not None and p.target.dim is None:
                p.target.dim = p.dim

        def end_dim(el: FElem, port: int) -> int | None:
            if el.kind in ("TF", "GY"):
                return el.dims[port]
            return el.dim

        changed = True
        while changed:
            changed = False
            for b in self.bonds:
                dt, dh = end_dim(b.tail, b.tail_port), end_dim(b.head, b.head_port)
                if dt is None and dh is not None:
                    b.tail.dim = dh
                    changed = True
                elif dh is None and dt is not None:
                    b.head.dim = dt
                    changed = True
        for el in self.elems.values():
            if el.dim is None:
                el.dim = 1
        for b in self.bonds:
            dt, dh = end_dim(b.tail, b.tail_port), end_dim(b.head, b.head_port)
            for info, d, el in ((b.tail_info, dt, b.tail), (b.head_info, dh, b.head)):
                if info[1] is not None and info[1] != d:
                    self.error(f"dimension mismatch: port '{info[2]}' has dimension {info[1]} "
                               f"but '{el.path}' has dimension {d}", b.span)
            if dt != dh:
                self.error(f"dimension mismatch: '{b.tail_info[2]}' has dimension {dt}, "
                           f"'{b.head_info[2]}' has dimension {dh}", b.span)
        for p in self.ports:
            if p.dim is not None and p.target.kind not in ("TF", "GY") and p.target.dim != p.dim:
                self.error(f"dimension mismatch: port '{p.name}' is declared with dimension {p.dim} "
                           f"but '{p.target.path}' has dimension {p.target.dim}", p.span)

    def build(self, name: str, span: SourceSpan | None) -> Model:
        model = Model(name, span=span)
        for p in self.params.values():
            model.parameter(p.path, p.value, p.unit, p.doc, span=p.span)
        for path, (default, unit, doc, sp_) in self.inputs.items():
            model.input(path, default, unit, doc, span=sp_)
        kinds = {"Se": model.Se, "Sf": model.Sf}
        for el in self.elems.values():
            try:
                kw = {"span": el.span, **el.options}
                if el.domain is not None:
                    kw["domain"] = el.domain
                if el.kind in ("0", "1"):
                    el.model_el = model.add(el.kind, el.path, el.dim, **kw)
                elif el.kind in ("Se", "Sf"):
                    el.model_el = kinds[el.kind](el.path, el.value, el.dim, **kw)
                elif el.kind == "C":
                    el.model_el = model.C(el.path, el.value, el.dim, law=el.law, initial=el.init, **kw)
                elif el.kind == "I":
                    el.model_el = model.I(el.path, el.value, el.dim, law=el.law, initial=el.init, **kw)
                elif el.kind == "R":
                    el.model_el = model.R(el.path, el.value, el.dim, law=el.law,
                                          inverse_law=el.inverse_law, **kw)
                else:
                    el.model_el = model.add(el.kind, el.path, el.dims[0], el.value, **kw)
            except BondGraphError as e:
                self.diags.extend(_respan(e, el.span))
        for b in self.bonds:
            if b.tail.model_el is None or b.head.model_el is None:
                continue
            try:
                tail = b.tail.model_el
                head = b.head.model_el
                if tail.kind in ("TF", "GY"):
                    tail = tail.ports[b.tail_port]
                if head.kind in ("TF", "GY"):
                    head = head.ports[b.head_port]
                ef = b.effort_from.model_el if b.effort_from is not None else None
                mb = model.bond(tail, head, span=b.span, effort_from=ef, fixed=b.fixed)
            except BondGraphError as e:
                self.diags.extend(_respan(e, b.span))
                continue
            self._check_bond_name(model, mb)
        # sensors
        for s in self.sensors:
            el = s.elem.model_el
            if el is None:
                continue
            try:
                if s.what == "state":
                    val = model.state(el)
                else:
                    val = model.flow(el) if s.what == "flow" else model.effort(el)
            except BondGraphError as e:
                self.diags.extend(_respan(e, s.span))
                continue
            if isinstance(s.symbol, sp.MatrixBase):
                vm = val if isinstance(val, sp.MatrixBase) else sp.Matrix([val])
                if vm.shape != s.symbol.shape:
                    self.error(f"{s.what}({s.elem.path}): dimension changed during elaboration", s.span)
                    continue
                for ph, v in zip(s.symbol, vm):
                    self.placeholders[ph] = v
            else:
                if isinstance(val, sp.MatrixBase):
                    self.error(f"{s.what}({s.elem.path}) is a vector of dimension {len(val)}; "
                               f"write a type on the junction or index the signal", s.span)
                    continue
                self.placeholders[s.symbol] = val
        # integrators (states first, their expressions once all placeholders are known)
        for path, (expr, init, unit, sp_, ph) in self.integrators.items():
            try:
                syms = model.integrator(path, expr, initial=init, unit=unit, span=sp_)
            except BondGraphError as e:
                self.diags.extend(_respan(e, sp_))
                continue
            if isinstance(ph, sp.MatrixBase):
                for a, b in zip(ph, syms):
                    self.placeholders[a] = b
            else:
                self.placeholders[ph] = syms
        sub = self.placeholders

        def fix(x):
            if isinstance(x, (sp.Basic, sp.MatrixBase)):
                return _xreplace(x, sub)
            if isinstance(x, list):
                return [fix(v) for v in x]
            return x
        # named signals, in declaration order (each may use the earlier ones)
        for path, (expr, ph, unit, doc, sp_) in self.signal_defs.items():
            try:
                syms = model.define(path, fix(expr), span=sp_)
            except BondGraphError as e:
                self.diags.extend(_respan(e, sp_))
                continue
            if isinstance(ph, sp.MatrixBase):
                for a, b in zip(ph, syms):
                    self.placeholders[a] = b
            else:
                self.placeholders[ph] = syms
        for it in model.integrators.values():
            it.expr = fix(it.expr)
        for el in model.elements.values():
            if el.value is not None:
                el.value = fix(el.value)
            el.initial = fix(el.initial)
        inferred = self._inferred_units(model)
        for path, (raw, decl, sp_) in self.declared_units.items():
            known = inferred(raw)  # `output w [rpm] = flow(je)` on an electrical junction: A, not 1/s
            if known is None:
                continue
            try:
                same = parse_unit(known).dim == Dimension(decl.dim)
            except UnitError:
                continue
            if not same:
                self.error(f"unit mismatch: output '{path}' is declared [{decl.text}] but its value is "
                           f"in {known} (from the domain of what it reads)", sp_)
        for path, (expr, unit, doc, sp_) in self.outputs.items():
            if path in self.undeclared_units:
                unit = inferred(expr) or unit  # 'rad/s' of a rotational flow; 'rad', not '1', of [rad]
            if path in model.integrators:
                # the state and the output would be two columns of one name in the results
                self.error(f"output '{path}' has the name of the integrator '{path}' (defined at "
                           f"{model.integrators[path].span}), whose state is a result of that name too; "
                           f"rename the output", sp_)
                continue
            try:
                model.output(path, fix(expr), unit=unit, doc=doc, span=sp_)
            except BondGraphError as e:
                self.diags.extend(_respan(e, sp_))
        leftover = set()
        for obj in [el.value for el in model.elements.values() if el.value is not None] + \
                   [it.expr for it in model.integrators.values()] + [o.expr for o in model.outputs.values()] + \
                   [d[1] for d in model.definitions.values()]:
            if isinstance(obj, (sp.Basic, sp.MatrixBase)):
                leftover |= {s for s in obj.free_symbols if s.name.startswith("\u27ea")}
        if leftover and not self.diags:
            self.error("internal error: unresolved signals " + ", ".join(sorted(s.name for s in leftover)), span)
        return model


class _LawFn:
    """A constitutive law built from a ``.bg`` expression; callable with q, p, f or e."""

    def __init__(self, raw, checked, elab):
        self.raw = raw
        self.checked = checked
        self.elab = elab
        self.live = True  # during elaboration: let _Fail through

    def __call__(self, x):
        if self.live:
            return self.raw(x)
        return self.checked(x)


def _non_finite(obj) -> tuple[str, str] | None:
    """Where a JSON-like table holds NaN or an infinity: (path such as ``.a[2][1]``, value)."""
    stack = [(obj, "")]
    while stack:
        o, where = stack.pop()
        if isinstance(o, float) and not math.isfinite(o):
            return where, repr(o)
        if isinstance(o, dict):
            stack.extend((v, f"{where}.{k}") for k, v in reversed(list(o.items())))
        elif isinstance(o, (list, tuple)):
            stack.extend((v, f"{where}[{k}]") for k, v in reversed(list(enumerate(o, start=1))))
    return None


def _mul_dim(da, db, sign: int):
    if isinstance(da, Dimension) and isinstance(db, Dimension):
        return da * db if sign > 0 else da / db
    if isinstance(da, Dimension) and db == _LIT:
        return da
    if da == _LIT and isinstance(db, Dimension):
        return db if sign > 0 else db ** -1
    if da == _LIT and db == _LIT:
        return _LIT
    return None


def _respan(e: BondGraphError, span: SourceSpan | None) -> list[Diagnostic]:
    out = []
    for d in e.diagnostics:
        out.append(Diagnostic(d.message, d.span or span, d.severity, d.path))
    return out


def _unit_text(e) -> str | None:
    """The text of an expression that may be a unit written in brackets (``[rad/s]``)."""
    if isinstance(e, ast.Name):
        return e.name
    if isinstance(e, ast.Number) and float(e.value).is_integer():
        return e.text
    if isinstance(e, ast.UnaryOp) and e.op == "-" and isinstance(e.operand, ast.Number):
        inner = _unit_text(e.operand)
        return None if inner is None else "-" + inner
    if isinstance(e, ast.BinOp) and e.op in ("*", "/", "^"):
        a, b = _unit_text(e.left), _unit_text(e.right)
        if a is None or b is None or (e.op != "^" and not isinstance(e.right, (ast.Name, ast.BinOp))):
            return None
        return f"{a}{e.op}{b}"
    return None


def _shown(e) -> str:
    """Short source-like text of a value for a hint (a number as written, else '...')."""
    if isinstance(e, ast.Number):
        return e.text
    if isinstance(e, ast.Name):
        return e.name
    return "..."


def _a(kind: str) -> str:
    """``"an element"``, ``"a parameter"``."""
    return ("an " if kind[:1] in "aeiou" else "a ") + kind


def _did_you_mean(name: str, candidates) -> str:
    cands = [c for c in candidates if isinstance(c, str)]
    m = difflib.get_close_matches(name, cands, n=1, cutoff=0.6)
    if not m:
        # short names: another letter case (u / U, r1 / R1), or one character changed (R2 / R1)
        m = [c for c in cands if c.lower() == name.lower()] or [
            c for c in cands if len(c) == len(name) >= 2 and sum(a != b for a, b in zip(c, name)) == 1]
    return f" (did you mean '{m[0]}'?)" if m else ""


_QTY = re.compile(r"\s*([-+]?(\d+(\.\d*)?|\.\d+)([eE][-+]?\d+)?)\s*(\S*)\s*$")


def _parse_quantity(text: str):
    m = _QTY.match(text)
    if not m:
        raise ValueError(f"cannot read '{text}' as a number with an optional unit")
    value = float(m.group(1))
    unit = m.group(5)
    if not unit:
        return sp.Float(value), None
    try:
        u = parse_unit(unit)
    except UnitError as err:
        raise ValueError(err.message) from None
    return sp.Float(value * u.factor), u.dim


# ------------------------------------------------------------------ drivers
def _choose_top(ctx: FileCtx, top: str | None, elab: Elaborator) -> ast.Component | None:
    own = [c for c in ctx.module.items if isinstance(c, ast.Component)]
    if top is not None:
        if top in ctx.components:
            return ctx.components[top][0]
        names = ", ".join(ctx.components) or "none"
        elab.error(f"no component or model named '{top}' (available: {names})", None)
        return None
    models = [c for c in own if c.is_model]
    if len(models) == 1:
        return models[0]
    if len(models) > 1:
        elab.error("the file has several models (" + ", ".join(m.name for m in models)
                   + "); choose one with top=...", models[1].span)
        return None
    if own:
        return own[-1]
    elab.error("the file defines no model or component", ctx.module.span)
    return None


@paused_gc()  # see bondgraph.model.paused_gc: the collector's traversals make elaboration superlinear
def elaborate(text: str, filename: str, path: Path | None = None, *, params: dict | None = None,
              initial: dict | None = None, top: str | None = None, data: dict | None = None) -> Model:
    """Elaborate source text (of the file at ``path``, if any) into a :class:`Model`.

    ``data`` maps the name of a ``data`` statement to a table (dict) or a JSON file
    path used instead of the file the statement names.
    """
    elab = Elaborator(params, initial, data)
    ctx = None
    try:
        ctx = elab.load_text(text, filename, path)
        if elab.syntax:
            raise BgSyntaxError(diagnostics=_dedupe(elab.syntax))
        assert ctx is not None
        comp = _choose_top(ctx, top, elab)
        model = None
        if comp is not None:
            try:
                elab.instantiate(comp, ctx, "", {}, comp.span)
            except _Fail:
                pass
            for k in elab.params_override:
                if k not in elab.used_params:
                    elab.error(f"unknown parameter '{k}'{_did_you_mean(k, list(elab.params))}", None)
            for k in elab.data_override:
                if k not in elab.used_data:
                    elab.error(f"unknown data table '{k}' (no 'data {k} = ...' statement was elaborated)", None)
            for k in elab.initial_override:
                if k not in elab.used_initial:
                    states = [n for n, e in elab.elems.items() if e.kind in ('C', 'I')] + list(elab.integrators)
                    elab.error(f"unknown state '{k}'{_did_you_mean(k, states)}", None)
            if not elab.diags:
                elab.infer_dims()
            if not elab.diags:
                model = elab.build(comp.name, comp.span)
                model.doc = comp.doc
    except _Abort:
        pass
    except RecursionError:
        where = elab.current_span or (ctx.module.span if ctx is not None else
                                      SourceSpan(filename, 1, 1, text=""))
        raise ElaborationError("model nested too deeply (Python's recursion limit was reached "
                               "here; split deep expressions or component nesting)",
                               span=where) from None
    if elab.diags:
        raise ElaborationError(diagnostics=_dedupe(elab.diags))
    for el in elab.elems.values():
        for fn in (el.law, el.inverse_law):
            if isinstance(fn, _LawFn):
                fn.live = False
    return model


def load_module(path: Path | str) -> ast.Module:
    """Parse a ``.bg`` file (no elaboration)."""
    p = Path(path)
    return parse(read_source(p, "model file"), str(p))


def _dedupe(diags: list[Diagnostic]) -> list[Diagnostic]:
    seen = set()
    out = []
    for d in diags:
        key = (d.message, d.span.file if d.span else None, d.span.line if d.span else None,
               d.span.column if d.span else None)
        if key not in seen:
            seen.add(key)
            out.append(d)
    return out
