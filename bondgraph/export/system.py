"""From an equation system to an FMI 2.0 FMU.

Stage: takes an :class:`~bondgraph.equations.EquationSystem` and returns the
path of an ``.fmu`` archive (:func:`export_fmu`), or, one step earlier, the
:class:`~bondgraph.export.description.FmuDescription` of the system
(:func:`fmu_description`).  :func:`export_file` runs the whole pipeline from a
``.bg`` file.

The description follows ``bondgraph simulate``: states by
``system.state_names``, inputs by ``system.input_names``, outputs by
``system.output_names`` (its CSV columns) and parameters by
``system.parameter_names``, in the order of the generated model C.  Only the
model's own outputs are ``causality="output"``; those of its component
instances are ``causality="local"`` (:func:`output_causalities`).  Start
values are the parameter values (with overrides applied) and the initial
states computed at those values.  The ``ModelStructure`` dependencies come
from the equation program (:func:`structural_dependencies`).
"""
from __future__ import annotations

import math
import os
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Mapping

from ..errors import BondGraphError, Diagnostic, ExportError
from .description import (
    SOLVER_AUTO,
    SOLVER_BDF,
    SOLVER_DOP853,
    SOLVER_DORMAND_PRINCE,
    SOLVER_ROSENBROCK,
    FmuDependency,
    FmuDescription,
    FmuExperiment,
    FmuInput,
    FmuOutput,
    FmuParameter,
    FmuSolverSettings,
    FmuState,
    _check_experiment,
    model_identifier_from_name,
)
from .fmu import build_fmu

if TYPE_CHECKING:  # the equations stage (sympy, networkx) is imported when used
    from ..equations import EquationSystem

__all__ = [
    "export_fmu",
    "export_file",
    "fmu_description",
    "default_experiment",
    "structural_dependencies",
    "output_causalities",
    "is_model_output",
    "OUTPUT_CHOICES",
    "state_unit",
    "state_nominals",
    "SOLVERS",
    "DEFAULT_TOLERANCE",
    "OUTPUT_POINTS",
]

#: Co-Simulation solver names accepted by :func:`export_fmu`.
SOLVERS = {"dopri5": SOLVER_DORMAND_PRINCE, "rodas4": SOLVER_ROSENBROCK, "dop853": SOLVER_DOP853,
           "bdf": SOLVER_BDF, "auto": SOLVER_AUTO}

#: Default Co-Simulation solver: ``"auto"`` (DOP853, switched to BDF while a
#: run-time test finds the model stiff) when the tolerance an importer will use
#: (the ``DefaultExperiment`` tolerance, else ``rtol``) is below this, else dopri5.
DOP853_BELOW = 1e-7

#: ``DefaultExperiment`` tolerance written by :func:`export_fmu`: the relative
#: tolerance an importer uses when its user gives none.  FMPy's CVode (atol =
#: rtol times each state's nominal) ends up some 10 to 100 times less accurate
#: than the rtol it is given: on ``robots/dc_motor.bg`` 3.4e-4 of the peak at
#: FMPy's own default 1e-5, 1.6e-6 at 1e-8.  1e-8 keeps such a run within the
#: 1e-5 that issue 8.7 asks of an importer with a margin of about 6.
DEFAULT_TOLERANCE = 1e-8

#: Largest number of states for which the FMU's ``bg_jacobian`` is the symbolic
#: Jacobian (also: algebraic blocks of at most 16 unknowns); larger models get
#: central differences.  The 16-DOF upper body (32 states) took 51 s of gcc CPU
#: with it and 8 s without (issue 9); under load its FMU build hit the 600 s limit.
FMU_SYMBOLIC_JACOBIAN_STATES = 16

#: Values of ``export_fmu(outputs=...)``: ``"model"`` makes only the model's own outputs
#: ``causality="output"`` (the default), ``"all"`` every output (as before issue 9).
OUTPUT_CHOICES = ("model", "all")

#: Output points of the default ``DefaultExperiment`` step (``(stop - start) /
#: 500``, the default output interval of ``bondgraph simulate``).
OUTPUT_POINTS = 500

def state_unit(system: EquationSystem, index: int) -> str:
    """The unit of state ``index`` in FMI's notation (``N.m.s``), or ``""`` when unknown.

    The engine gives integrators their declared unit and storage elements and
    generalised velocities the unit of their domain
    (:data:`bondgraph.equations.STATE_UNITS`).
    """
    from ..report import value_unit

    unit = value_unit(system.states[index].unit)
    return str(unit).replace("*", ".") if unit else ""


# ---------------------------------------------------------------------------
# dependencies
# ---------------------------------------------------------------------------

def _bits(mask: int):
    while mask:
        low = mask & -mask
        yield low.bit_length() - 1
        mask ^= low


def structural_dependencies(system: EquationSystem) -> tuple[list[FmuDependency], list[FmuDependency]]:
    """The states and inputs each ``der(x)`` and each output depends on.

    The bitsets of :meth:`EquationSystem.dependencies` (one walk over the
    program; every variable of an algebraic loop or mass-matrix block depends
    on the union of the block's inputs), as :class:`FmuDependency` lists.

    Returns
    -------
    (derivative_dependencies, output_dependencies)
        One :class:`FmuDependency` per state and per output, in system order.
    """
    nx = len(system.states)
    per_state, per_output = system.dependencies()
    state_mask = (1 << nx) - 1

    def dep(m: int) -> FmuDependency:
        return FmuDependency(states=list(_bits(m & state_mask)),
                             inputs=[b - nx for b in _bits(m >> nx << nx)])

    return [dep(m) for m in per_state], [dep(m) for m in per_output]


# ---------------------------------------------------------------------------
# description
# ---------------------------------------------------------------------------

def is_model_output(name: str) -> bool:
    """Whether the output ``name`` (a ``system.output_names`` entry) is the model's own.

    The model's own outputs are the top-level ``output`` lines of the ``.bg``
    file (``q_w1``, ``q[3]``); a component instance's outputs are named by
    the instance path (``base.chassis.omega[0]``), so the name before any index has a
    dot.  A model built in Python follows the same rule on the names it gives.
    """
    return "." not in name.split("[", 1)[0]


def output_causalities(system: EquationSystem, outputs: str = "model") -> list[str]:
    """The FMI causality of each output of ``system``, in system order.

    ``outputs="model"`` (default): ``"output"`` for the model's own outputs
    (:func:`is_model_output`), ``"local"`` for those of component instances,
    so that importers connect and record by default what the model declares
    as its interface (FMPy records every ``causality="output"`` at every
    point).  A model with no output of its own (one that only instantiates
    components, say a ``DCMotor motor`` and its load) keeps every output as
    ``"output"``: otherwise its FMU would have nothing to connect.  (A
    component exported on its own, ``--top DCMotor``, is the top level: its
    outputs have no dot and are its own.)
    ``outputs="all"``: every output is ``"output"`` (the interface before issue 9).

    Raises
    ------
    ExportError
        ``outputs`` is neither ``"model"`` nor ``"all"``.
    """
    if outputs not in OUTPUT_CHOICES:
        raise ExportError(f"unknown outputs choice {outputs!r} (use "
                          f"{' or '.join(map(repr, OUTPUT_CHOICES))})")
    names = system.output_names
    own = [is_model_output(n) for n in names]
    if outputs == "all" or not any(own):
        return ["output"] * len(names)
    return ["output" if o else "local" for o in own]


def _unit(u) -> str:
    """A unit as the model declares it (``N*m/A``, ``kg*m^2``), or its SI name when
    the declared unit has a factor other than 1 (the FMU's numbers are SI)."""
    from ..report import value_unit

    return "" if u is None else str(value_unit(str(u).strip()))


# ---------------------------------------------------------------------------
# nominal values of the states
# ---------------------------------------------------------------------------

NOMINAL_FLOOR = 1e-12  # smallest nominal derived from a parameter


def _element_value(system: EquationSystem, st, values: Mapping[str, float]) -> float | None:
    """|I| or |C| of the storage element owning state ``st`` (its diagonal entry for a
    vector element) at the parameter ``values``, or ``None`` when it is not a number."""
    import sympy as sp

    el = system.model.elements.get(st.element)
    if el is None or el.value is None or el.law is not None or st.kind not in ("I.p", "C.q"):
        return None
    k = 0
    if st.name.endswith("]") and "[" in st.name:
        try:
            k = int(st.name[st.name.rindex("[") + 1:-1])
        except ValueError:
            return None
    val = el.value
    entry = val[0, 0] if val.shape == (1, 1) else (val[k, k] if val.rows > k and val.cols > k else None)
    if entry is None:
        return None
    subs = {sym: values[name] for name, sym, _v, _u in system.parameters}
    try:
        number = float(sp.sympify(entry).xreplace(subs))
    except (TypeError, ValueError):
        return None
    return abs(number) if math.isfinite(number) and number != 0.0 else None


def _linear_response(system: EquationSystem, x0, values: Mapping[str, float],
                     model=None) -> list[float] | None:
    """max |x(t)| of the model linearised at ``x0`` and driven by its default inputs
    (an input whose default is 0 by one unit), at times spread logarithmically
    from a tenth of its fastest time constant to ten of its slowest (but no
    longer than five e-foldings of an unstable mode); ``None`` when the model
    cannot be evaluated there.  ``model`` evaluates the derivatives (an object
    with ``derivatives(t, x, u, p)``, such as a :class:`~bondgraph.codegen.c.CModel`,
    or a callable returning one, called only when there are states); default:
    the NumPy backend."""
    import numpy as np

    nx = len(system.states)
    if nx == 0:
        return []
    if callable(model) and not hasattr(model, "derivatives"):
        model = model()
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore")
        return _peak_response(system, x0, values, nx, model)


RESPONSE_POINTS = 60  # times at which the linear response is evaluated


def _peak_response(system: EquationSystem, x0, values: Mapping[str, float], nx: int, model=None):
    import numpy as np
    from scipy.linalg import expm

    from ..simulate import compile_backend, linearize

    try:
        u = np.array([float(d) if float(d) != 0.0 else 1.0 for _n, _s, d, _u in system.inputs])
        x = np.asarray(x0, dtype=float)
        if model is None:
            model = compile_backend(system, "numpy")
        A = linearize(system, x0=x, u0=u, params=dict(values), model=model)[0]
        p = np.array([values[n] for n in system.parameter_names], dtype=float)
        f0 = np.asarray(model.derivatives(0.0, x, u, p), dtype=float)
        if not (np.all(np.isfinite(A)) and np.all(np.isfinite(f0))):
            return None
        lam = np.linalg.eigvals(A)
        mags = np.abs(lam)
        fastest = float(np.max(mags))
        if fastest > 0.0:
            slowest = float(np.min(mags[mags > 1e-9 * fastest]))
            t_first, t_last = 0.1 / fastest, 10.0 / slowest
            growth = float(np.max(lam.real))
            if growth > 1e-9 * fastest:
                t_last = min(t_last, 5.0 / growth)
            t_last = max(t_last, t_first)
        else:
            t_first, t_last = 1e-3, 1.0  # A = 0: x grows linearly; one second of it
        M = np.zeros((nx + 1, nx + 1))
        M[:nx, :nx], M[:nx, nx] = A, f0
        peak = np.abs(x).copy()
        for t in np.geomspace(t_first, t_last, RESPONSE_POINTS):
            delta = expm(M * t)[:nx, nx]  # x(t) - x0 of dx/dt = f0 + A (x - x0)
            if not np.all(np.isfinite(delta)):
                break
            peak = np.maximum(peak, np.abs(x + delta))
        return [float(v) for v in peak]
    except Exception:  # noqa: BLE001 - an estimate only: any failure falls back to the parameters
        return None


def _fmu_c_model(system: EquationSystem, source: str, n_statements: int,
                 say: Callable[[str], None] = lambda _msg: None, compiler: str = "gcc"):
    """The model C of an FMU (``source``, as :func:`build_fmu` gets it) as a loaded
    :class:`~bondgraph.codegen.c.CModel`, or ``None`` without a compiler or when
    the library cannot be loaded (the caller falls back to the NumPy backend).

    Its units are compiled exactly as :func:`build_fmu` compiles them (same
    files, headers and flags, through the object cache), so that the FMU
    build that follows reuses the objects; they are linked into a shared
    library of their own in a temporary folder.

    Raises
    ------
    ExportError
        The model C does not compile (the same error the FMU build would give).
    """
    import shutil
    import tempfile

    from ..codegen.c import CModel, _jobs
    from .fmu import (CODEGEN_HEADERS, RUNTIME_HEADERS, _compile, _model_flags, codegen_header,
                      fmi_headers_dir, model_source_files, runtime_dir)
    from .objcache import compile_objects

    cc = shutil.which(compiler)
    if cc is None:
        return None
    say("estimating state nominals: compiling the model C")
    files = model_source_files(source)
    flags = _model_flags(source, len(files), n_statements)
    try:
        tmp = Path(tempfile.mkdtemp(prefix="bondgraph-nominals-"))
    except OSError:
        return None
    try:
        src = tmp / "sources"
        src.mkdir()
        for name, text in files:
            (src / name).write_text(text, encoding="utf-8")
        for name in RUNTIME_HEADERS:  # the headers build_fmu's sources/ holds (the object keys)
            shutil.copyfile(runtime_dir() / name, src / name)
        for name in CODEGEN_HEADERS:
            (src / name).write_text(codegen_header(name), encoding="utf-8")
        objects = compile_objects(cc, ["-fPIC", "-Werror=implicit-function-declaration", "-I.", "-I",
                                       str(fmi_headers_dir())],
                                  src, [n for n, _ in files], tmp, jobs=_jobs(), say=say,
                                  file_flags={n: flags for n, _ in files})
        library = tmp / "bg_nominals.so"
        _compile([cc, "-shared", *[str(o) for o in objects], "-o", str(library), "-lm"], tmp)
        model = CModel(system, library, source)  # loaded: the folder may go
    except OSError:  # a full or read-only temporary folder, a library that does not load
        return None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    say("estimating state nominals: linearising")
    return model


def state_nominals(system: EquationSystem, x0, values: Mapping[str, float],
                   nominals: Mapping[str, float] | None = None, *, model=None) -> list[float]:
    """The nominal (typical magnitude) of every state, in system order.

    Importers scale their absolute tolerances with it (FMPy: ``atol = rtol *
    nominal``), so it must not be much larger than the values the state takes.
    The estimate is the largest ``|x(t)|`` of the model linearised at the
    initial state and driven by its default inputs (an input whose default is
    0 by one unit of it), at times from a tenth of its fastest time constant
    to ten of its slowest (at most five e-foldings of an unstable mode).  It is
    capped at 1 (the FMI default) and floored at 1e-6 of the parameter
    scale: ``|I|`` times one unit of flow for the momentum of an ``I``,
    ``|C|`` times one unit of effort for the displacement of a ``C``, 1 for
    any other state; where the model cannot be linearised, or the response
    leaves a state at exactly 0, the parameter scale itself (at least
    :data:`NOMINAL_FLOOR`, at most 1) is used.  A
    larger ``|x0|`` always wins.  ``nominals`` (by state name, or by element
    name for an element with one state) replaces the estimate.

    ``model`` evaluates the derivatives for the linearisation: a compiled
    model with ``derivatives(t, x, u, p)`` (the C one of the FMU, see
    :func:`export_fmu`), or a callable that returns one (or ``None``), called
    once when the model has states.  Default: the NumPy backend, whose
    generation costs seconds for big models (7.5 s CPU at 56 DOF).

    Raises
    ------
    ExportError
        A name in ``nominals`` that is not a state, or a value that is not a
        finite number > 0 (all problems at once).
    """
    out = []
    response = _linear_response(system, x0, values, model)
    for k, st in enumerate(system.states):
        scale = _element_value(system, st, values)
        scale = 1.0 if scale is None else min(1.0, max(NOMINAL_FLOOR, scale))
        # a state the response leaves at exactly 0 (an equilibrium it is not driven
        # out of) tells nothing about its scale: use the parameter scale then
        est = scale if response is None or response[k] == 0.0 else max(response[k], 1e-6 * scale)
        out.append(max(min(1.0, est), abs(float(x0[k]))))
    if nominals:
        index = {st.name: [k] for k, st in enumerate(system.states)}
        for k, st in enumerate(system.states):
            if st.element and st.element not in index:
                index.setdefault("@" + st.element, []).append(k)
        diags: list[Diagnostic] = []
        for name, value in nominals.items():
            ks = index.get(name) or index.get("@" + str(name))
            if not ks or len(ks) != 1:
                diags.append(Diagnostic(f"nominal for '{name}': not a state (states: "
                                        f"{', '.join(system.state_names) or 'none'})", path=str(name)))
                continue
            try:
                v = float(value)
            except (TypeError, ValueError):
                v = float("nan")
            if not (math.isfinite(v) and v > 0.0):
                diags.append(Diagnostic(f"nominal for '{name}': {value!r} is not a finite number > 0",
                                        path=str(name)))
                continue
            out[ks[0]] = v
        if diags:
            raise ExportError(f"invalid nominal values for model '{system.name}'", diagnostics=diags)
    return out


# ---------------------------------------------------------------------------
# descriptions (the doc strings of the model)
# ---------------------------------------------------------------------------

_STATE_KINDS = {"I.p": "momentum p", "C.q": "displacement q", "integrator": "integrator state",
                "velocity": "generalised velocity", "effort": "generalised effort"}


def _doc(obj) -> str:
    doc = getattr(obj, "doc", None) if obj is not None else None
    return doc.strip() if isinstance(doc, str) else ""


def _state_description(system: EquationSystem, st) -> str:
    what = _STATE_KINDS.get(st.kind, st.kind or "state")
    text = f"{what} of {st.element}" if st.element and st.element != st.name else what
    el = system.model.elements.get(st.element)
    doc = ""
    if el is not None:
        doc = str(el.options.get("doc") or "").strip()
        if not doc and el.value is not None and el.value.shape == (1, 1):
            sym = el.value[0, 0]
            named = [p for p in system.model.parameters.values() if p.symbol == sym]
            doc = _doc(named[0]) if named else ""
    return f"{text}: {doc}" if doc else text


def _output_doc(system: EquationSystem, name: str) -> str:
    outputs = system.model.outputs
    if name in outputs:
        return _doc(outputs[name])
    base = name.split("[", 1)[0]
    return _doc(outputs.get(base))


def _parameter_values(system: EquationSystem, params: Mapping[str, float] | None) -> dict[str, float]:
    values = {name: float(v) for name, _s, v, _u in system.parameters}
    diags: list[Diagnostic] = []
    for name, value in (params or {}).items():
        if name not in values:
            known = ", ".join(sorted(values)) or "none"
            diags.append(Diagnostic(f"unknown parameter '{name}' (known: {known})", path=name))
            continue
        try:
            v = float(value)
        except (TypeError, ValueError):
            diags.append(Diagnostic(f"parameter '{name}': {value!r} is not a number", path=name))
            continue
        if not math.isfinite(v):
            diags.append(Diagnostic(f"parameter '{name}': {value!r} is not finite", path=name))
            continue
        values[name] = v
    if diags:
        raise ExportError(f"invalid parameter overrides for model '{system.name}'", diagnostics=diags)
    return values


def fmu_description(system: EquationSystem, *, params: Mapping[str, float] | None = None,
                    model_name: str | None = None, solver: str | None = None, rtol: float = 1e-6,
                    atol: float = 1e-9, max_step: float = 0.0,
                    nominals: Mapping[str, float] | None = None,
                    tolerance: float | None = DEFAULT_TOLERANCE, stop_time: float | None = None,
                    step_size: float | None = None, nominal_model=None,
                    outputs: str = "model") -> FmuDescription:
    """The :class:`FmuDescription` of ``system``.

    Parameters
    ----------
    system : EquationSystem
    params : mapping, optional
        Parameter values (SI numbers) replacing the model's; they become the
        parameters' start values and the initial states are computed with them.
    model_name : str, optional
        ``modelName`` of the FMU (default ``system.name``); the model
        identifier is made from it.
    solver, rtol, atol, max_step
        Defaults of the Co-Simulation solver (``"dopri5"``, ``"rodas4"``, ``"dop853"``,
        ``"bdf"`` or ``"auto"``; default: ``"auto"`` when ``tolerance`` (else ``rtol``) is
        below :data:`DOP853_BELOW`, else ``"dopri5"``),
        all tunable in the FMU.
    nominals : mapping, optional
        Nominal values by state name (or element name) replacing the
        estimates of :func:`state_nominals`.
    tolerance, stop_time, step_size
        The ``DefaultExperiment`` (see :func:`default_experiment`).
    nominal_model : optional
        The ``model`` of :func:`state_nominals` (default: the NumPy backend).
    outputs : ``"model"`` or ``"all"``
        Which outputs are ``causality="output"`` (:func:`output_causalities`);
        the others are ``causality="local"``.

    Descriptions are the model's doc strings (parameters, inputs, outputs,
    the model; a state gets its element's doc string, or that of the
    parameter that is the element's value); units are those the model
    declares.

    Raises
    ------
    ExportError
        Unknown or non-numeric parameter overrides (all at once), an unknown
        solver or ``outputs`` choice, initial states that are not finite numbers, invalid
        nominals, or an invalid default experiment.
    """
    experiment = default_experiment(tolerance=tolerance, stop_time=stop_time, step_size=step_size)
    if solver is None:
        # DOP853 pays off at tight tolerances, and "auto" is DOP853 (the same steps)
        # until it finds the model stiff (docs/fmu.md, "Co-Simulation solvers";
        # docs/benchmarks.md, "FMU solver default (third session)")
        tight = (tolerance if tolerance is not None else rtol) < DOP853_BELOW
        solver = "auto" if tight else "dopri5"
    if not isinstance(solver, str) or solver not in SOLVERS:
        raise ExportError(f"unknown solver {solver!r} (use {', '.join(map(repr, SOLVERS))})")
    causality = output_causalities(system, outputs)
    values = _parameter_values(system, params)
    try:
        x0 = system.initial_state(values)
    except (BondGraphError, TypeError, ValueError) as exc:
        raise ExportError(f"the initial states of model '{system.name}' cannot be computed: {exc}") from None
    diags = [Diagnostic(f"initial value of state '{name}' is {x0[k]!r}", path=name)
             for k, name in enumerate(system.state_names) if not math.isfinite(float(x0[k]))]
    if diags:
        raise ExportError(f"non-finite initial states in model '{system.name}'", diagnostics=diags)

    der_deps, out_deps = structural_dependencies(system)
    nominal = state_nominals(system, x0, values, nominals, model=nominal_model)
    m = system.model
    states = [FmuState(st.name, state_unit(system, k), float(x0[k]), _state_description(system, st),
                       nominal=nominal[k])
              for k, st in enumerate(system.states)]
    inputs = [FmuInput(name, _unit(unit), float(default), _doc(m.inputs.get(name)))
              for name, _s, default, unit in system.inputs]
    fmu_outputs = [FmuOutput(name, _unit(unit), _output_doc(system, name), causality=causality[k])
                   for k, (name, _e, unit) in enumerate(system.outputs)]
    parameters = [FmuParameter(name, _unit(unit), values[name], _doc(m.parameters.get(name)))
                  for name, _s, _v, unit in system.parameters]
    return FmuDescription(
        model_name=model_name or system.name,
        description=_doc(m) or f"bond-graph model {system.name}",
        states=states,
        inputs=inputs,
        outputs=fmu_outputs,
        parameters=parameters,
        derivative_dependencies=der_deps,
        output_dependencies=out_deps,
        has_mass_matrix=bool(system.has_mass_matrix),
        solver=FmuSolverSettings(solver=SOLVERS[solver], rtol=float(rtol), atol=float(atol),
                                 max_step=float(max_step)),
        experiment=experiment,
    )


def default_experiment(*, tolerance: float | None = DEFAULT_TOLERANCE,
                       stop_time: float | None = None,
                       step_size: float | None = None) -> FmuExperiment:
    """The ``DefaultExperiment`` of an exported FMU.

    ``startTime`` is 0 (the time at which the initial states are computed,
    and ``bondgraph simulate``'s default ``--start``).  ``tolerance``
    defaults to :data:`DEFAULT_TOLERANCE`; ``None`` leaves it out.
    ``stop_time`` is written only when given: a model has no natural end.
    ``step_size`` defaults, when ``stop_time`` is given, to ``stop_time /
    500`` (the default output interval of ``bondgraph simulate``), and is
    left out otherwise.

    Raises
    ------
    ExportError
        A value that is not a finite number, a stop time not after 0, a
        tolerance outside (0, 1), a step size not > 0 or longer than the
        span (all at once).
    """
    diags: list[Diagnostic] = []

    def number(label: str, value):
        if value is None:
            return None
        try:
            if isinstance(value, bool):
                raise TypeError
            return float(value)
        except (TypeError, ValueError):
            diags.append(Diagnostic(f"{label}: {value!r} is not a number"))
            return None

    tol, stop, step = (number(k, v) for k, v in (("tolerance", tolerance),
                                                  ("stop_time", stop_time),
                                                  ("step_size", step_size)))
    if diags:
        raise ExportError("invalid default experiment", diagnostics=diags)
    if step is None and stop is not None and math.isfinite(stop) and stop > 0.0:
        step = stop / OUTPUT_POINTS
    experiment = FmuExperiment(start_time=0.0, stop_time=stop, tolerance=tol, step_size=step)
    _check_experiment(experiment, lambda msg, path=None: diags.append(Diagnostic(msg, path=path)))
    if diags:
        raise ExportError("invalid default experiment", diagnostics=diags)
    return experiment


# ---------------------------------------------------------------------------
# export
# ---------------------------------------------------------------------------

def export_fmu(system: EquationSystem, out_path: str | os.PathLike, *, fmi_type: str = "both",
               params: Mapping[str, float] | None = None, overwrite: bool = False,
               progress: Callable[[str], None] | None = None, solver: str | None = None,
               rtol: float = 1e-6, atol: float = 1e-9, max_step: float = 0.0,
               model_name: str | None = None, sources: bool = True,
               nominals: Mapping[str, float] | None = None,
               tolerance: float | None = DEFAULT_TOLERANCE, stop_time: float | None = None,
               step_size: float | None = None, outputs: str = "model") -> Path:
    """Export ``system`` as an FMI 2.0 FMU (Model Exchange and/or Co-Simulation).

    Parameters
    ----------
    system : EquationSystem
    out_path : path
        The ``.fmu`` file to write.
    fmi_type : str
        ``"both"`` (default), ``"me"``/``"ModelExchange"`` or ``"cs"``/``"CoSimulation"``.
    params : mapping, optional
        Parameter overrides (SI numbers); they are the FMU's start values.
    overwrite : bool
        Replace an existing ``out_path`` (otherwise that is an error).
    progress : callable, optional
        Called with a short message before each slow step.
    solver, rtol, atol, max_step
        Defaults of the embedded Co-Simulation solver: ``"dopri5"``
        (Dormand-Prince 5(4)), ``"rodas4"`` (stiff Rosenbrock), ``"dop853"``
        (Dormand-Prince 8(5,3)), ``"bdf"`` (variable-order BDF, stiff) or
        ``"auto"`` (DOP853, switching to BDF while a run-time stiffness test
        finds the model stiff, back when it is not); default ``"auto"`` when
        ``tolerance`` (else ``rtol``) is below :data:`DOP853_BELOW` (1e-7), else
        ``"dopri5"``.
    model_name : str, optional
        ``modelName`` (default ``system.name``).
    sources : bool
        Ship ``sources/`` so that an importer can rebuild the binary.
    nominals : mapping, optional
        Nominal values of states by name (see :func:`state_nominals`).
    tolerance : float or None
        ``DefaultExperiment`` tolerance, the relative tolerance an importer
        uses when its user gives none (default :data:`DEFAULT_TOLERANCE`,
        1e-8; ``None`` leaves it out).  FMPy passes it to CVode in Model
        Exchange and to ``fmi2SetupExperiment`` in Co-Simulation, where it
        replaces ``rtol`` unless ``_rtol`` is set as a start value.
    stop_time, step_size : float, optional
        ``DefaultExperiment`` stop time and step [s] (default: none, and
        ``stop_time / 500`` when ``stop_time`` is given); see
        :func:`default_experiment`.
    outputs : ``"model"`` or ``"all"``
        ``"model"`` (default): only the model's own outputs (the top-level
        ``output`` lines) are ``causality="output"``; the outputs of component
        instances (``base.chassis.omega[0]``) are ``causality="local"``, still
        readable with ``fmi2GetReal`` and recordable by name.  A model with
        no output of its own keeps them all as outputs.  ``"all"``: every
        output is ``causality="output"``.  See :func:`output_causalities`.

    Returns
    -------
    Path
        ``out_path``.

    Raises
    ------
    ExportError
        Invalid overrides or settings, an existing output without
        ``overwrite``, C that cannot be generated, missing gcc or FMPy, a
        compile error.
    """
    from ..codegen.c import _count_statements, _want_symbolic_jacobian, generate_c

    say = progress or (lambda _msg: None)
    out = Path(out_path)
    if out.exists() and not overwrite:  # fail before the slow steps
        raise ExportError(f"{out} already exists (pass overwrite=True to replace it)")
    system.require_known_inputs("an FMU", ExportError)  # no der(u) for derivative causality
    output_causalities(system, outputs)  # a bad choice fails before the slow steps
    generated: list[str] = []

    def model_c() -> str:
        if not generated:
            say("generating the model C")
            try:
                # the symbolic Jacobian only for small models: above that it multiplies gcc's
                # time by 6 to 10 (issue 9); bg_jacobian is then central differences
                generated.append(generate_c(
                    system, model_id=model_identifier_from_name(model_name or system.name),
                    jacobian=len(system.states) <= FMU_SYMBOLIC_JACOBIAN_STATES
                    and _want_symbolic_jacobian(system)))
            except ExportError:
                raise
            except BondGraphError as exc:
                raise ExportError(f"cannot generate C for model '{system.name}'",
                                  diagnostics=exc.diagnostics) from None
        return generated[0]

    def nominal_model():
        # the nominals linearise the FMU's own model C: its objects go to the object
        # cache, so that build_fmu compiles only the runtime (issue 9)
        return _fmu_c_model(system, model_c(), _count_statements(system), say)

    say("describing the FMU variables and dependencies")
    desc = fmu_description(system, params=params, model_name=model_name, solver=solver,
                           rtol=rtol, atol=atol, max_step=max_step, nominals=nominals,
                           tolerance=tolerance, stop_time=stop_time, step_size=step_size,
                           nominal_model=nominal_model, outputs=outputs)
    source = model_c()
    return build_fmu(source, desc, out, fmi_type=fmi_type, sources=sources,
                     overwrite=overwrite, progress=progress, n_statements=_count_statements(system))


def export_file(path: str | os.PathLike, out_path: str | os.PathLike, *,
                params: Mapping[str, object] | None = None, top: str | None = None,
                **kw) -> Path:
    """Load a ``.bg`` file, compile it and export it (see :func:`export_fmu`).

    ``params`` go to :func:`bondgraph.lang.load_model`, so values may carry
    units (``"2 Ohm"``); the other keyword arguments go to :func:`export_fmu`.
    """
    from ..equations import compile_model
    from ..lang import load_model

    model = load_model(path, params=dict(params) if params else None, top=top)
    system = compile_model(model)
    return export_fmu(system, out_path, **kw)
