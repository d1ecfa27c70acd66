"""The data model of an exported FMU and its ``modelDescription.xml``.

Stage: takes a :class:`FmuDescription` (plain data the code generator fills
in from its equation system) and returns the FMI 2.0 ``modelDescription.xml``
text for Model Exchange and/or Co-Simulation (:func:`render_model_description`).
The same description also fixes the value-reference layout shared with the C
runtime in ``fmu/runtime`` (:func:`value_reference_layout`).

Variable order and value references (one numbering for all types)::

    states             0 .. nx-1          Real, local, continuous, initial="exact"
    der(states)        nx .. 2nx-1        Real, local, derivative=<index of state>
    inputs             2nx .. +nu         Real, input, continuous
    outputs            .. +ny             Real, output or local (FmuOutput.causality), continuous
    parameters         .. +np             Real, parameter, tunable
    _rtol, _atol, _max_step               Real, parameter, tunable   (Co-Simulation)
    _solver                               Integer, parameter, tunable (Co-Simulation)
    _n_steps                              Integer, local, discrete    (Co-Simulation)

Every variable's ``valueReference`` equals its position in ``ModelVariables``
minus one.
"""
from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Sequence

from ..errors import Diagnostic, ExportError

__all__ = [
    "FmuState",
    "FmuInput",
    "FmuOutput",
    "OUTPUT_CAUSALITIES",
    "FmuParameter",
    "FmuDependency",
    "FmuSolverSettings",
    "FmuExperiment",
    "FmuDescription",
    "ValueReferenceLayout",
    "value_reference_layout",
    "model_identifier_from_name",
    "check_description",
    "render_model_description",
    "parse_unit",
    "derivative_unit",
    "xml_text",
    "FMI_TYPES",
    "SOLVER_DORMAND_PRINCE",
    "SOLVER_ROSENBROCK",
    "SOLVER_DOP853",
    "SOLVER_BDF",
    "SOLVER_AUTO",
]

FMI_TYPES = ("ModelExchange", "CoSimulation")
SOLVER_DORMAND_PRINCE = 0  # explicit adaptive Dormand-Prince 5(4)
SOLVER_ROSENBROCK = 1  # stiff RODAS4 (Rosenbrock, L-stable, uses df/dx)
SOLVER_DOP853 = 2  # Dormand-Prince 8(5,3), explicit, for tight tolerances
SOLVER_BDF = 3  # variable-order BDF (NDF form), implicit, stiff models
SOLVER_AUTO = 4  # DOP853 / BDF, switched by a stiffness test at run time
SOLVER_CODES = (SOLVER_DORMAND_PRINCE, SOLVER_ROSENBROCK, SOLVER_DOP853, SOLVER_BDF, SOLVER_AUTO)


# ---------------------------------------------------------------------------
# data model
# ---------------------------------------------------------------------------

@dataclass
class FmuState:
    """A continuous state, named as ``bondgraph simulate`` names it (``J1.p``,
    ``link1.J.p[0]``).  ``derivative_unit`` defaults to ``unit`` per second.

    ``nominal`` (> 0) is the state's typical magnitude: it is the ``nominal``
    attribute in the XML and what ``fmi2GetNominalsOfContinuousStates``
    returns, so importers scale their absolute tolerance with it (FMPy's
    CVode uses ``atol = rtol * nominal``)."""

    name: str
    unit: str = ""
    start: float = 0.0
    description: str = ""
    derivative_unit: str | None = None
    nominal: float = 1.0


@dataclass
class FmuInput:
    """A real input (held constant over each Co-Simulation step)."""

    name: str
    unit: str = ""
    start: float = 0.0
    description: str = ""


#: The causalities an :class:`FmuOutput` may have.
OUTPUT_CAUSALITIES = ("output", "local")


@dataclass
class FmuOutput:
    """A real output of the model C (``bg_outputs``), by its declared name.

    ``causality`` is ``"output"`` (an interface variable: listed in
    ``ModelStructure/Outputs`` and ``InitialUnknowns``, recorded by default by
    importers such as FMPy) or ``"local"`` (a computed variable, readable with
    ``fmi2GetReal`` and recordable by name, but not for connections; the
    outputs of component instances, see ``export_fmu(outputs=...)``).  Either
    way it keeps its place in the value references: the outputs are one block."""

    name: str
    unit: str = ""
    description: str = ""
    causality: str = "output"


@dataclass
class FmuParameter:
    """A tunable real parameter."""

    name: str
    unit: str = ""
    start: float = 0.0
    description: str = ""


@dataclass
class FmuDependency:
    """Structural dependency of one derivative or output: indices (0-based,
    in description order) of the states and inputs it depends on."""

    states: Sequence[int] = ()
    inputs: Sequence[int] = ()


@dataclass
class FmuSolverSettings:
    """Defaults of the Co-Simulation solver parameters (all tunable)."""

    solver: int = SOLVER_DORMAND_PRINCE
    rtol: float = 1e-6
    atol: float = 1e-9
    max_step: float = 0.0  # 0 = no limit beyond the communication step


@dataclass
class FmuExperiment:
    """``DefaultExperiment`` of the model description (``None`` = omitted).

    FMI 2.0 (``fmi2ModelDescription.xsd``) makes every attribute optional:
    ``startTime`` and ``stopTime`` are the default start and stop time of a
    simulation, ``tolerance`` the default relative integration tolerance,
    ``stepSize`` the default step of a fixed-step integrator (Model Exchange)
    or the preferred communication step (Co-Simulation).  Importers use them
    when their user gives nothing: FMPy takes ``tolerance`` as its
    ``relative_tolerance`` (CVode in Model Exchange; passed to
    ``fmi2SetupExperiment`` in Co-Simulation, where it sets ``_rtol``),
    ``startTime``/``stopTime`` as its time span and, in Co-Simulation,
    ``stepSize`` as its output interval.
    """

    start_time: float | None = 0.0
    stop_time: float | None = None
    tolerance: float | None = None
    step_size: float | None = None


@dataclass
class FmuDescription:
    """Everything the FMU export needs to know about a model.

    ``states``, ``inputs``, ``outputs`` and ``parameters`` must be in the order
    of ``bg_state_names``, ``bg_input_names``, ``bg_output_names`` and
    ``bg_param_names`` of the model C.  ``derivative_dependencies`` and
    ``output_dependencies`` have one :class:`FmuDependency` per state / output;
    ``None`` means "depends on every state and input".  Only the outputs
    whose ``causality`` is ``"output"`` appear in ``ModelStructure``; the
    dependencies of the others are kept but not written.
    """

    model_name: str
    states: list[FmuState] = field(default_factory=list)
    inputs: list[FmuInput] = field(default_factory=list)
    outputs: list[FmuOutput] = field(default_factory=list)
    parameters: list[FmuParameter] = field(default_factory=list)
    derivative_dependencies: list[FmuDependency] | None = None
    output_dependencies: list[FmuDependency] | None = None
    has_mass_matrix: bool = False
    model_identifier: str | None = None  # default: from model_name
    guid: str = ""  # default: derived by build_fmu from the model C and this description
    description: str = ""
    generation_tool: str = "bondgraph"
    generation_date_and_time: str | None = None  # default: now (UTC)
    solver: FmuSolverSettings = field(default_factory=FmuSolverSettings)
    experiment: FmuExperiment | None = field(default_factory=FmuExperiment)

    @property
    def derivative_names(self) -> list[str]:
        """``der(<state>)`` for every state."""
        return [f"der({s.name})" for s in self.states]

    @property
    def identifier(self) -> str:
        """The model identifier (the shared library's file name)."""
        return self.model_identifier or model_identifier_from_name(self.model_name)


@dataclass(frozen=True)
class ValueReferenceLayout:
    """First value reference of each group (see the module docstring)."""

    nx: int
    nu: int
    ny: int
    np: int
    state0: int
    der0: int
    input0: int
    output0: int
    param0: int
    rtol: int
    atol: int
    max_step: int
    solver: int
    n_steps: int
    end: int

    def state(self, i: int) -> int:
        return self.state0 + i

    def derivative(self, i: int) -> int:
        return self.der0 + i

    def input(self, i: int) -> int:
        return self.input0 + i

    def output(self, i: int) -> int:
        return self.output0 + i

    def parameter(self, i: int) -> int:
        return self.param0 + i


def value_reference_layout(description: FmuDescription) -> ValueReferenceLayout:
    """The value references of ``description`` (shared with the C runtime)."""
    nx, nu = len(description.states), len(description.inputs)
    ny, np_ = len(description.outputs), len(description.parameters)
    param0 = 2 * nx + nu + ny
    solver0 = param0 + np_
    return ValueReferenceLayout(
        nx=nx, nu=nu, ny=ny, np=np_,
        state0=0, der0=nx, input0=2 * nx, output0=2 * nx + nu, param0=param0,
        rtol=solver0, atol=solver0 + 1, max_step=solver0 + 2, solver=solver0 + 3,
        n_steps=solver0 + 4, end=solver0 + 5,
    )


def model_identifier_from_name(name: str) -> str:
    """A C identifier made from a model name (``my-robot.arm`` -> ``my_robot_arm``)."""
    ident = re.sub(r"\W", "_", name.strip(), flags=re.ASCII) or "model"
    if ident[0].isdigit():
        ident = "_" + ident
    return ident


# ---------------------------------------------------------------------------
# units
# ---------------------------------------------------------------------------

_BASE = ("kg", "m", "s", "A", "K", "mol", "cd", "rad")


def _u(kg=0, m=0, s=0, A=0, K=0, mol=0, cd=0, rad=0, factor=1.0):
    return (kg, m, s, A, K, mol, cd, rad), factor


_UNITS: dict[str, tuple[tuple[int, ...], float]] = {
    "kg": _u(kg=1), "g": _u(kg=1, factor=1e-3), "m": _u(m=1), "s": _u(s=1),
    "A": _u(A=1), "K": _u(K=1), "mol": _u(mol=1), "cd": _u(cd=1), "rad": _u(rad=1),
    "sr": _u(), "deg": _u(rad=1, factor=math.pi / 180.0),
    "min": _u(s=1, factor=60.0), "h": _u(s=1, factor=3600.0), "Hz": _u(s=-1),
    "N": _u(kg=1, m=1, s=-2), "J": _u(kg=1, m=2, s=-2), "W": _u(kg=1, m=2, s=-3),
    "Pa": _u(kg=1, m=-1, s=-2), "bar": _u(kg=1, m=-1, s=-2, factor=1e5),
    "C": _u(s=1, A=1), "V": _u(kg=1, m=2, s=-3, A=-1), "Ohm": _u(kg=1, m=2, s=-3, A=-2),
    "S": _u(kg=-1, m=-2, s=3, A=2), "F": _u(kg=-1, m=-2, s=4, A=2),
    "H": _u(kg=1, m=2, s=-2, A=-2), "Wb": _u(kg=1, m=2, s=-2, A=-1),
    "T": _u(kg=1, s=-2, A=-1), "L": _u(m=3, factor=1e-3), "l": _u(m=3, factor=1e-3),
    "rpm": _u(rad=1, s=-1, factor=2.0 * math.pi / 60.0),
}
_UNITS.update({"ohm": _UNITS["Ohm"], "\u03a9": _UNITS["Ohm"], "\u00b0": _UNITS["deg"],
               "rev": _u(rad=1, factor=2.0 * math.pi), "percent": _u(factor=0.01)})
_NO_PREFIX = {"kg", "deg", "\u00b0", "rev", "rpm", "min", "h", "bar", "percent"}
_PREFIXES = {"Y": 1e24, "Z": 1e21, "E": 1e18, "P": 1e15, "T": 1e12, "G": 1e9, "M": 1e6,
             "k": 1e3, "h": 1e2, "da": 1e1, "d": 1e-1, "c": 1e-2, "m": 1e-3, "u": 1e-6,
             "\u00b5": 1e-6, "\u03bc": 1e-6, "n": 1e-9, "p": 1e-12, "f": 1e-15, "a": 1e-18}
_TOKEN = re.compile(r"\s*((?:[^\W\d_]|\u00b0)+|1)\s*(?:\^?\s*([-+]?\d+))?\s*")


def _symbol(sym: str) -> tuple[tuple[int, ...], float] | None:
    """Exponents and factor of one unit symbol (the ``.bg`` language's names:
    SI symbols with prefixes, ``kg``, ``deg``, ``rpm``, ``bar`` ...)."""
    if sym == "1":
        return _u()
    if sym in _UNITS:
        return _UNITS[sym]
    for plen in (2, 1):
        base = sym[plen:]
        if (len(sym) > plen and sym[:plen] in _PREFIXES and base in _UNITS
                and base not in _NO_PREFIX):
            exps, factor = _UNITS[base]
            return exps, factor * _PREFIXES[sym[:plen]]
    return None


def parse_unit(unit: str) -> tuple[dict[str, int], float] | None:
    """SI base-unit exponents and factor of a unit string, or ``None``.

    Accepts products and quotients of SI symbols with optional integer
    exponents, e.g. ``N.m.s``, ``kg*m^2``, ``m/s2``, ``rad/s``, ``1/s``.
    """
    text = unit.strip()
    if not text:
        return None
    exps = [0] * len(_BASE)
    factor = 1.0
    pos, sign = 0, 1
    while True:
        m = _TOKEN.match(text, pos)
        if not m or m.end() == pos:
            return None
        found = _symbol(m.group(1))
        if found is None:
            return None
        power = int(m.group(2)) if m.group(2) else 1
        if abs(power) > 64:
            return None
        for k, e in enumerate(found[0]):
            exps[k] += sign * power * e
        try:
            factor *= found[1] ** (sign * power)
        except OverflowError:
            return None
        pos = m.end()
        if pos == len(text):
            break
        op = text[pos]
        if op in ".*":
            sign = 1
        elif op == "/":
            sign = -1  # strictly left to right: kg/m/s = kg m-1 s-1, m/s.kg = m s-1 kg
        else:
            return None
        pos += 1
    return {b: e for b, e in zip(_BASE, exps) if e}, factor


def derivative_unit(unit: str) -> str:
    """The unit of d(x)/dt for a state of unit ``unit`` (``N.s`` -> ``N``,
    ``m`` -> ``m/s``, ``m/s`` -> ``m/s2``)."""
    u = unit.strip()
    if not u or u == "1":
        return "1/s"
    if u == "s":
        return "1"
    for sep in (".", "*"):
        if u.endswith(sep + "s"):
            return u[: -2]
    m = re.fullmatch(r"(.*)/s(\d*)", u)
    if m and "/" not in m.group(1):
        power = int(m.group(2) or 1) + 1
        return f"{m.group(1)}/s{power}"
    return f"{u}/s"


# ---------------------------------------------------------------------------
# checks
# ---------------------------------------------------------------------------

_XML_BAD = re.compile("[\x00-\x08\x0b\x0c\x0e-\x1f\x7f-\x9f\ud800-\udfff\ufffe\uffff]")
_SPACES = re.compile(r"\s+")
MAX_DESCRIPTION = 1000  # characters of a description attribute


def xml_text(text: object, limit: int = MAX_DESCRIPTION) -> str:
    """``text`` made safe for an XML attribute (FMI ``description``).

    Control characters (and anything XML 1.0 forbids) are removed, runs of
    white space become one blank, and the result is capped at ``limit``
    characters.  ``&``, ``<``, ``>`` and quotes are escaped by the XML
    writer, so they stay as written.
    """
    clean = _SPACES.sub(" ", _XML_BAD.sub("", "" if text is None else str(text))).strip()
    if len(clean) > limit:
        clean = clean[: limit - 3].rstrip() + "..."
    return clean


def _finite(x: float) -> bool:
    try:
        return math.isfinite(float(x))
    except (TypeError, ValueError):
        return False


def check_description(description: FmuDescription) -> None:
    """Raise one :class:`ExportError` listing every problem of ``description``."""
    diags: list[Diagnostic] = []

    def err(msg: str, path: str | None = None) -> None:
        diags.append(Diagnostic(msg, path=path))

    d = description
    if not d.model_name or not d.model_name.strip():
        err("the model name is empty")
    elif not d.model_name.isprintable():
        err(f"the model name {d.model_name!r} contains non-printable characters")
    for label, text in (("GUID", d.guid), ("generation tool", d.generation_tool)):
        if not isinstance(text, str) or not text.isprintable():
            err(f"the {label} {text!r} contains non-printable characters")
    ident = d.identifier
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", ident, flags=re.ASCII):
        err(f"model identifier '{ident}' is not a C identifier")
    seen: dict[str, str] = {}
    reserved = {"_rtol", "_atol", "_max_step", "_solver", "_n_steps"}
    groups = [("state", d.states), ("input", d.inputs), ("output", d.outputs),
              ("parameter", d.parameters)]
    all_names = [(kind, v.name) for kind, vs in groups for v in vs]
    all_names += [("derivative", n) for n in d.derivative_names]
    for kind, name in all_names:
        if not isinstance(name, str) or not name.strip() or name != name.strip():
            err(f"{kind} name {name!r} is empty or has surrounding blanks")
            continue
        if not name.isprintable() or any(ch in name for ch in "\"<>&"):
            err(f"{kind} name {name!r} contains a character not allowed in a variable name", name)
        if name in reserved:
            err(f"{kind} name '{name}' is reserved for the solver settings", name)
        if name in seen:
            err(f"{kind} name '{name}' is also used by a {seen[name]}", name)
        else:
            seen[name] = kind
    for kind, vs in groups:
        for v in vs:
            texts = [("unit", v.unit)]
            if kind == "state":
                texts.append(("derivative unit", v.derivative_unit or ""))
            for label, text in texts:
                if not isinstance(text, str) or not text.isprintable():
                    err(f"{kind} '{v.name}': {label} {text!r} contains non-printable "
                        "characters", v.name)
            start = getattr(v, "start", 0.0)
            if not _finite(start):
                err(f"{kind} '{v.name}' has a non-finite start value {start!r}", v.name)
            if kind == "output" and getattr(v, "causality", None) not in OUTPUT_CAUSALITIES:
                err(f"output '{v.name}' has causality {getattr(v, 'causality', None)!r} (use "
                    f"{' or '.join(map(repr, OUTPUT_CAUSALITIES))})", v.name)
            if kind == "state" and not (_finite(v.nominal) and float(v.nominal) > 0.0):
                err(f"state '{v.name}' has a nominal value {v.nominal!r}: it must be a "
                    "finite number > 0", v.name)
    for what, deps, count in (("derivative", d.derivative_dependencies, len(d.states)),
                              ("output", d.output_dependencies, len(d.outputs))):
        if deps is None:
            continue
        if len(deps) != count:
            err(f"{len(deps)} {what} dependencies given for {count} {what}s")
            continue
        for i, dep in enumerate(deps):
            for j in dep.states:
                if not (isinstance(j, int) and 0 <= j < len(d.states)):
                    err(f"{what} {i}: state index {j!r} out of range")
            for j in dep.inputs:
                if not (isinstance(j, int) and 0 <= j < len(d.inputs)):
                    err(f"{what} {i}: input index {j!r} out of range")
    s = d.solver
    if isinstance(s.solver, bool) or s.solver not in SOLVER_CODES:
        err(f"solver must be 0 (Dormand-Prince), 1 (Rosenbrock), 2 (DOP853), 3 (BDF) or 4 (auto), "
            f"not {s.solver!r}")
    if not (_finite(s.rtol) and s.rtol > 0):
        err(f"rtol must be > 0, not {s.rtol!r}")
    if not (_finite(s.atol) and s.atol > 0):
        err(f"atol must be > 0, not {s.atol!r}")
    if not (_finite(s.max_step) and s.max_step >= 0):
        err(f"max_step must be >= 0, not {s.max_step!r}")
    if d.experiment is not None:
        _check_experiment(d.experiment, err)
    if diags:
        raise ExportError(f"invalid FMU description for model '{d.model_name}'",
                          diagnostics=diags)


def _check_experiment(e: FmuExperiment, err) -> None:
    """Problems of a ``DefaultExperiment``, reported through ``err``."""
    def number(label: str, value) -> float | None:
        if value is None:
            return None
        if isinstance(value, bool) or not _finite(value):
            err(f"default experiment: {label} must be a finite number, not {value!r}")
            return None
        return float(value)

    start = number("start time", e.start_time)
    stop = number("stop time", e.stop_time)
    tol = number("tolerance", e.tolerance)
    step = number("step size", e.step_size)
    if start is not None and stop is not None and not stop > start:
        err(f"default experiment: stop time {stop:g} s must be after the start time {start:g} s")
    if tol is not None and not 0.0 < tol < 1.0:
        err(f"default experiment: tolerance must be > 0 and < 1, not {tol:g}")
    if step is not None:
        if not step > 0.0:
            err(f"default experiment: step size must be > 0, not {step:g}")
        elif start is not None and stop is not None and stop > start and step > stop - start:
            err(f"default experiment: step size {step:g} s is longer than the span "
                f"{stop - start:g} s")


# ---------------------------------------------------------------------------
# modelDescription.xml
# ---------------------------------------------------------------------------

def _num(x: float) -> str:
    return repr(float(x))


def _fmi_types(fmi_types: Sequence[str] | str) -> tuple[str, ...]:
    if isinstance(fmi_types, str):
        fmi_types = {"both": FMI_TYPES, "me": ("ModelExchange",),
                     "cs": ("CoSimulation",)}.get(fmi_types.lower(), (fmi_types,))
    out = tuple(t for t in FMI_TYPES if t in fmi_types)
    unknown = [t for t in fmi_types if t not in FMI_TYPES]
    if unknown or not out:
        raise ExportError(f"unknown FMI type(s) {', '.join(map(repr, unknown)) or '(none)'}: "
                          "use 'ModelExchange', 'CoSimulation' or 'both'")
    return out


def _dep_lists(deps: list[FmuDependency] | None, count: int, nx: int, nu: int):
    if deps is None:
        return [(list(range(nx)), list(range(nu))) for _ in range(count)]
    return [(sorted(set(dp.states)), sorted(set(dp.inputs))) for dp in deps]


def render_model_description(description: FmuDescription,
                             fmi_types: Sequence[str] | str = FMI_TYPES,
                             source_files: Sequence[str] = ()) -> str:
    """FMI 2.0 ``modelDescription.xml`` for ``description``.

    Parameters
    ----------
    description
        The model; its ``guid`` must be set.
    fmi_types
        ``"ModelExchange"``, ``"CoSimulation"``, both (a sequence or ``"both"``).
    source_files
        C files under ``sources/`` to list in ``<SourceFiles>`` (empty: none).
    """
    check_description(description)
    d = description
    types = _fmi_types(fmi_types)
    has_cs = "CoSimulation" in types
    if not d.guid:
        raise ExportError("the FMU description has no GUID (build_fmu derives one)")
    lay = value_reference_layout(d)
    nx, nu = lay.nx, lay.nu

    when = d.generation_date_and_time or datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    root = ET.Element("fmiModelDescription", {
        "fmiVersion": "2.0",
        "modelName": d.model_name,
        "guid": d.guid,
        "description": xml_text(d.description) or f"bondgraph model {d.model_name}",
        "generationTool": d.generation_tool,
        "generationDateAndTime": when,
        "variableNamingConvention": "structured",
        "numberOfEventIndicators": "0",
    })
    common = {"modelIdentifier": d.identifier, "canGetAndSetFMUstate": "true",
              "canSerializeFMUstate": "true", "providesDirectionalDerivative": "true"}
    for t in types:
        if t == "ModelExchange":
            el = ET.SubElement(root, "ModelExchange", {
                **common, "completedIntegratorStepNotNeeded": "true"})
        else:
            el = ET.SubElement(root, "CoSimulation", {
                **common, "canHandleVariableCommunicationStepSize": "true",
                "canInterpolateInputs": "false", "maxOutputDerivativeOrder": "0",
                "canRunAsynchronuously": "false"})
        if source_files:
            sf = ET.SubElement(el, "SourceFiles")
            for name in source_files:
                ET.SubElement(sf, "File", {"name": name})

    # units
    state_units = [s.unit for s in d.states]
    der_units = [s.derivative_unit if s.derivative_unit is not None else
                 (derivative_unit(s.unit) if s.unit else "") for s in d.states]
    used = [u for u in state_units + der_units + [v.unit for v in d.inputs]
            + [v.unit for v in d.outputs] + [v.unit for v in d.parameters] if u]
    if has_cs:
        used.append("s")
    units = list(dict.fromkeys(used))
    if units:
        ud = ET.SubElement(root, "UnitDefinitions")
        for name in units:
            u = ET.SubElement(ud, "Unit", {"name": name})
            parsed = parse_unit(name)
            if parsed is not None:
                exps, factor = parsed
                attrs = {k: str(v) for k, v in exps.items()}
                if factor != 1.0:
                    attrs["factor"] = _num(factor)
                ET.SubElement(u, "BaseUnit", attrs)

    cats = ET.SubElement(root, "LogCategories")
    for name, text in (("logStatusError", "errors (always reported)"),
                       ("logStatusWarning", "warnings (always reported)"),
                       ("logCalls", "function calls and solver statistics")):
        ET.SubElement(cats, "Category", {"name": name, "description": text})

    if d.experiment is not None:
        e = d.experiment
        attrs = {k: _num(v) for k, v in (("startTime", e.start_time), ("stopTime", e.stop_time),
                                         ("tolerance", e.tolerance), ("stepSize", e.step_size))
                 if v is not None}
        ET.SubElement(root, "DefaultExperiment", attrs)

    va = ET.SubElement(root, "VendorAnnotations")
    tool = ET.SubElement(va, "Tool", {"name": "bondgraph"})
    ET.SubElement(tool, "Model", {"hasMassMatrix": "true" if d.has_mass_matrix else "false",
                                  "valueReferenceLayout":
                                  "states,derivatives,inputs,outputs,parameters,solver"})

    mv = ET.SubElement(root, "ModelVariables")
    index = 0

    def var(name: str, vr: int, attrs: dict[str, str], desc: str, type_: str,
            type_attrs: dict[str, str]) -> int:
        nonlocal index
        a = {"name": name, "valueReference": str(vr)}
        desc = xml_text(desc)
        if desc:
            a["description"] = desc
        a.update(attrs)
        sv = ET.SubElement(mv, "ScalarVariable", a)
        ET.SubElement(sv, type_, type_attrs)
        index += 1
        assert index == vr + 1
        return index

    def real(unit: str, **kw: str) -> dict[str, str]:
        out = {"unit": unit} if unit else {}
        out.update(kw)
        return out

    for i, s in enumerate(d.states):
        var(s.name, lay.state(i), {"causality": "local", "variability": "continuous",
                                   "initial": "exact"},
            s.description or "continuous state", "Real",
            real(s.unit, start=_num(s.start), nominal=_num(s.nominal)))
    for i, s in enumerate(d.states):
        var(f"der({s.name})", lay.derivative(i), {"causality": "local",
                                                  "variability": "continuous"},
            f"time derivative of {s.name}", "Real", real(der_units[i], derivative=str(i + 1)))
    for i, v in enumerate(d.inputs):
        var(v.name, lay.input(i), {"causality": "input", "variability": "continuous"},
            v.description, "Real", real(v.unit, start=_num(v.start)))
    for i, v in enumerate(d.outputs):
        var(v.name, lay.output(i), {"causality": v.causality, "variability": "continuous"},
            v.description, "Real", real(v.unit))
    for i, v in enumerate(d.parameters):
        var(v.name, lay.parameter(i), {"causality": "parameter", "variability": "tunable"},
            v.description, "Real", real(v.unit, start=_num(v.start)))
    if has_cs:
        s = d.solver
        tun = {"causality": "parameter", "variability": "tunable"}
        var("_rtol", lay.rtol, tun, "Co-Simulation solver: relative tolerance", "Real",
            {"start": _num(s.rtol), "min": "0"})
        var("_atol", lay.atol, tun, "Co-Simulation solver: absolute tolerance", "Real",
            {"start": _num(s.atol), "min": "0"})
        var("_max_step", lay.max_step, tun,
            "Co-Simulation solver: largest internal step (0 = no limit)", "Real",
            {"unit": "s", "start": _num(s.max_step), "min": "0"})
        var("_solver", lay.solver, tun,
            "Co-Simulation solver: 0 = Dormand-Prince 5(4) adaptive, 1 = RODAS4 stiff Rosenbrock, "
            "2 = DOP853 Dormand-Prince 8(5,3), 3 = BDF variable order, stiff, "
            "4 = auto: DOP853, BDF while a stiffness test finds the model stiff, DOP853 after an "
            "input change",
            "Integer", {"start": str(int(s.solver)), "min": "0", "max": "4"})
        var("_n_steps", lay.n_steps, {"causality": "local", "variability": "discrete"},
            "Co-Simulation solver: accepted internal steps so far", "Integer", {})

    # model structure (indices are 1-based positions in ModelVariables)
    ms = ET.SubElement(root, "ModelStructure")
    state_idx = [lay.state(i) + 1 for i in range(nx)]
    input_idx = [lay.input(j) + 1 for j in range(nu)]
    param_idx = [lay.parameter(k) + 1 for k in range(lay.np)]
    # only causality="output" variables are listed (FMI 2.0: ModelStructure/Outputs has exactly
    # one entry per output, and InitialUnknowns no local), in value-reference order
    out_deps = [(i, dep) for i, dep in enumerate(_dep_lists(d.output_dependencies, lay.ny, nx, nu))
                if d.outputs[i].causality == "output"]
    der_deps = _dep_lists(d.derivative_dependencies, nx, nx, nu)

    def dep_text(states: list[int], inputs: list[int], extra: list[int] = ()) -> str:
        idx = sorted([state_idx[i] for i in states] + [input_idx[j] for j in inputs] + list(extra))
        return " ".join(map(str, idx))

    if out_deps:
        outs = ET.SubElement(ms, "Outputs")
        for i, (sd, ind) in out_deps:
            ET.SubElement(outs, "Unknown", {"index": str(lay.output(i) + 1),
                                            "dependencies": dep_text(sd, ind)})
    if nx:
        ders = ET.SubElement(ms, "Derivatives")
        for i, (sd, ind) in enumerate(der_deps):
            ET.SubElement(ders, "Unknown", {"index": str(lay.derivative(i) + 1),
                                            "dependencies": dep_text(sd, ind)})
    if nx or out_deps:
        # at initialization the start values of states and parameters are known too
        init = ET.SubElement(ms, "InitialUnknowns")
        for i, (sd, ind) in enumerate(der_deps):
            ET.SubElement(init, "Unknown", {"index": str(lay.derivative(i) + 1),
                                            "dependencies": dep_text(sd, ind, param_idx)})
        for i, (sd, ind) in out_deps:
            ET.SubElement(init, "Unknown", {"index": str(lay.output(i) + 1),
                                            "dependencies": dep_text(sd, ind, param_idx)})

    ET.indent(root, space="  ")
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"
