"""FMU export of real models: EquationSystem -> export_fmu -> .fmu -> importers.

Round trips (STYLE 12): export, ``fmpy.validate_fmu`` gives no problems,
simulate as Model Exchange (fmpy's CVode) and Co-Simulation (the embedded
Dormand-Prince 5(4) and RODAS4), compare with ``bondgraph.simulate`` of the
same system; a second importer (libcosimpy) for Co-Simulation; a rebuild from
the FMU's ``sources/``; errors (wrong GUID, bad value reference, a singular
mass matrix) come back as fmi2Error without a crash.

Reference models
----------------
dc_motor   input U, outputs i, omega_m, omega_load, 4 states, explicit
           (``tests/test_engine.py::dc_motor_model``; ``robots/dc_motor.bg``
           too once it exists).
finger     4-joint MDH chain from ``library/data/finger.json``, inputs
           tau1..4, outputs q1..4 and w1..4, 8 states, mass matrix
           (``bondgraph.mechanics.add_serial_chain``; ``robots/finger.bg`` too
           once it exists).
two_inertia  I1 -1- TF(r) -1- I2,R: I2 in derivative causality, so
           (1 + r^2 J2/J1) der(I1.p) = tau - ...; singular for J2 = -J1/r^2.
           Its initial momentum J1*w0 depends on parameters.

Tolerances
----------
The references are solved with scipy's DOP853 at rtol 1e-11, atol 1e-13.
Errors are measured relative to the largest magnitude of each signal:
ME with fmpy's CVode (BDF) at rtol 1e-8 (issue 8.7; FMPy sets CVode's atol to
rtol times the FMU's state nominals): 1e-5 (seen 1.6e-6 on the motor, 2.9e-6
on the finger; with every nominal 1.0 the motor was off by 2.0e-4); CS with
the embedded solvers at rtol 1e-10: 1e-8 (seen <= 7e-9); CS at the default
rtol 1e-6: 1e-4 (seen 8e-7).
"""
from __future__ import annotations

import ctypes
import json
import os
import shutil
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import numpy as np
import pytest

fmpy = pytest.importorskip("fmpy")
from fmpy import extract, read_model_description, simulate_fmu  # noqa: E402
from fmpy.fmi1 import FMICallException  # noqa: E402
from fmpy.fmi2 import (  # noqa: E402
    FMU2Model,
    FMU2Slave,
    fmi2CallbackAllocateMemoryTYPE,
    fmi2CallbackFreeMemoryTYPE,
    fmi2CallbackFunctions,
    fmi2CallbackLoggerTYPE,
    fmi2Error,
)
from fmpy.validation import validate_fmu  # noqa: E402

from bondgraph.equations import compile_model  # noqa: E402
from bondgraph.errors import ExportError  # noqa: E402
from bondgraph.export import export_file, export_fmu, fmu_description, structural_dependencies  # noqa: E402
from bondgraph.export.fmu import fmi_headers_dir  # noqa: E402
from bondgraph.mechanics import add_serial_chain  # noqa: E402
from bondgraph.model import Model  # noqa: E402
from bondgraph.simulate import SolverOptions, simulate  # noqa: E402

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc is needed to build FMUs")

REPO = Path(__file__).resolve().parents[1]
PACKAGE_PARENT = Path(__import__("bondgraph").__file__).resolve().parents[1]  # the bondgraph under test
ROBOTS = REPO / "robots"
sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_engine import dc_motor_model  # noqa: E402

ME_TOL, CS_TIGHT_TOL, CS_DEFAULT_TOL = 1e-5, 1e-8, 1e-4
TIGHT_CS = {"_rtol": 1e-10, "_atol": 1e-12}
REFERENCE = SolverOptions(method="DOP853", rtol=1e-11, atol=1e-13)
U_STEP, T_MOTOR, H_MOTOR = 12.0, 0.05, 1e-4
T_FINGER, H_FINGER = 0.2, 1e-3
FINGER_TORQUES = (2e-3, 1e-3, 5e-4, 2e-4)  # N m, same order as the gravity torques
FINGER_TILT = (0.3, 0.5, -0.4, 0.2)  # rad, initial joint angles of the falling case


# ---------------------------------------------------------------------------
# models
# ---------------------------------------------------------------------------

def _bg_sources(name: str) -> list[str]:
    return ["python"] + (["bg"] if (ROBOTS / name).is_file() else [])


def dc_motor_system(source: str = "python"):
    if source == "bg":
        from bondgraph.lang import load_model

        return compile_model(load_model(ROBOTS / "dc_motor.bg"))
    return compile_model(dc_motor_model())


def finger_system(source: str = "python"):
    if source == "bg":
        from bondgraph.lang import load_model

        return compile_model(load_model(ROBOTS / "finger.bg"))
    m = Model("finger")
    chain = json.loads((REPO / "library" / "data" / "finger.json").read_text(encoding="utf-8"))
    add_serial_chain(m, chain, torques=[m.input(f"tau{i + 1}") for i in range(4)])
    return compile_model(m)


def two_inertia_system():
    m = Model("two_inertia")
    J1, J2 = m.parameter("J1", 1.0, "kg*m^2"), m.parameter("J2", 0.5, "kg*m^2")
    r, b, w0 = m.parameter("r", 2.0), m.parameter("b", 0.1, "N*m*s"), m.parameter("w0", 3.0, "rad/s")
    tau = m.input("tau", 0.0, "N*m")
    j1, j2 = m.junction1("j1"), m.junction1("j2")
    m.bond(m.Se("src", tau), j1)
    m.bond(j1, m.I("I1", J1, initial=J1 * w0))
    gear = m.TF("gear", r)
    m.bond(j1, gear)
    m.bond(gear, j2)
    m.bond(j2, m.I("I2", J2))
    m.bond(j2, m.R("damp", b))
    m.output("w2", m.flow(j2), "rad/s")
    return compile_model(m)


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fmu_export")


_BUILT: dict = {}  # (model, source) -> (system, fmu): pytest re-creates parametrized fixtures


def _built(workdir: Path, model: str, source: str):
    key = (model, source)
    if key not in _BUILT:
        system = (dc_motor_system if model == "dc_motor" else finger_system)(source)
        _BUILT[key] = system, export_fmu(system, workdir / f"{model}_{source}.fmu")
    return _BUILT[key]


@pytest.fixture(scope="module", params=_bg_sources("dc_motor.bg"))
def motor(request, workdir):
    return _built(workdir, "dc_motor", request.param)


@pytest.fixture(scope="module", params=_bg_sources("finger.bg"))
def finger(request, workdir):
    return _built(workdir, "finger", request.param)


@pytest.fixture(scope="module")
def two_inertia(workdir):
    system = two_inertia_system()
    return system, export_fmu(system, workdir / "two_inertia.fmu")


# ---------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------

def input_array(names, rows):
    return np.array([tuple(r) for r in rows], dtype=[("time", float)] + [(n, float) for n in names])


def max_rel_error(result, reference, names):
    """max over names of max|fmu - ref| / max|ref| (signals sampled at the same times)."""
    n = min(len(result), len(reference.time))
    assert n == len(reference.time), "the FMU result is shorter than the reference"
    assert np.allclose(result["time"][:n], reference.time[:n], rtol=0, atol=1e-12)
    worst = 0.0
    for name in names:
        ref = reference[name][:n]
        scale = max(np.max(np.abs(ref)), 1e-300)
        worst = max(worst, np.max(np.abs(result[name][:n] - ref)) / scale)
    return worst


def capturing_callbacks():
    messages: list[tuple[int, str]] = []

    def logger(env, name, status, category, message):
        messages.append((status, (message or b"").decode()))

    cb = fmi2CallbackFunctions()
    cb.logger = fmi2CallbackLoggerTYPE(logger)
    cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(fmpy.calloc)
    cb.freeMemory = fmi2CallbackFreeMemoryTYPE(fmpy.free)
    return cb, messages


def open_fmu(path: Path, unzipdir: Path, kind: str = "me", guid: str | None = None):
    md = read_model_description(str(path))
    unzip = extract(str(path), unzipdir=str(unzipdir))
    cls, info = (FMU2Model, md.modelExchange) if kind == "me" else (FMU2Slave, md.coSimulation)
    fmu = cls(guid=guid or md.guid, unzipDirectory=unzip, modelIdentifier=info.modelIdentifier,
              instanceName="inst")
    cb, messages = capturing_callbacks()
    fmu._test_callbacks = cb  # keep the callbacks alive
    fmu.instantiate(callbacks=cb)
    return fmu, messages, md


def own_outputs(system) -> list[str]:
    """The outputs the FMU declares as ``causality="output"`` (``export_fmu(outputs="model")``):
    the model's own (no dot before an index), the component instances' being locals; every
    output when the model has none of its own (docs/fmu.md, "Outputs and locals")."""
    own = [n for n in system.output_names if "." not in n.split("[", 1)[0]]
    return own or list(system.output_names)


def vr_of(md, name: str) -> int:
    return next(v.valueReference for v in md.modelVariables if v.name == name)


def motor_reference(system, step=H_MOTOR, **kw):
    return simulate(system, T_MOTOR, step=step, inputs={"U": U_STEP}, options=REFERENCE, backend="c", **kw)


def motor_input():
    return input_array(["U"], [(0.0, U_STEP), (T_MOTOR, U_STEP)])


# ---------------------------------------------------------------------------
# model description
# ---------------------------------------------------------------------------

def test_motor_and_finger_validate(motor, finger, two_inertia):
    for _, path in (motor, finger, two_inertia):
        assert validate_fmu(str(path)) == []


@pytest.mark.parametrize("fmi_type", ["me", "cs"])
def test_me_only_and_cs_only_exports_validate(workdir, fmi_type):
    system = dc_motor_system()
    path = export_fmu(system, workdir / f"motor_{fmi_type}.fmu", fmi_type=fmi_type)
    assert validate_fmu(str(path)) == []
    md = read_model_description(str(path))
    assert (md.modelExchange is not None) == (fmi_type == "me")
    assert (md.coSimulation is not None) == (fmi_type == "cs")


def test_every_derivative_points_at_a_continuous_state(motor, finger):
    for system, path in (motor, finger):
        md = read_model_description(str(path))
        derivs = [v for v in md.modelVariables if v.derivative is not None]
        assert len(derivs) == len(system.states)
        for v in derivs:
            state = v.derivative
            assert state.variability == "continuous" and state.type == "Real"
            assert v.name == f"der({state.name})"
        assert [v.derivative.name for v in derivs] == system.state_names


def test_names_follow_the_simulate_columns(motor, finger):
    for system, path in (motor, finger):
        md = read_model_description(str(path))
        by = {}
        for v in md.modelVariables:
            by.setdefault(v.causality, []).append(v.name)
        # the model's own outputs are the FMU's outputs; those of component instances are locals
        # in the same block (all names of the simulate columns, in their order)
        own = own_outputs(system)
        assert by["output"] == own
        assert [v.name for v in md.modelVariables if v.name in system.output_names] == system.output_names
        assert by.get("input", []) == system.input_names
        assert [n for n in by.get("parameter", []) if not n.startswith("_")] == system.parameter_names
        assert [v.name for v in md.modelVariables if v.derivative is None and v.causality == "local"
                and not v.name.startswith("_")] == system.state_names + [n for n in system.output_names
                                                                          if n not in own]
    system, path = motor
    assert {"i", "omega_m", "omega_load"} <= set(system.output_names)
    assert system.input_names == ["U"]
    finger_sys, _ = finger
    assert finger_sys.input_names == [f"tau{i}" for i in range(1, 5)]
    assert {f"{v}{i}" for v in "qw" for i in range(1, 5)} <= set(finger_sys.output_names)


def test_units_start_values_and_mass_matrix_flag(two_inertia, finger, tmp_path):
    system, path = two_inertia
    md = read_model_description(str(path))
    var = {v.name: v for v in md.modelVariables}
    assert var["tau"].unit == "N*m" and var["w2"].unit == "rad/s" and var["J1"].unit == "kg*m^2"
    assert float(var["J1"].start) == 1.0 and float(var["I1.p"].start) == 3.0  # J1 * w0
    root = ET.fromstring(zipfile.ZipFile(path).read("modelDescription.xml"))
    assert root.find("VendorAnnotations/Tool/Model").get("hasMassMatrix") == "true"
    root = ET.fromstring(zipfile.ZipFile(finger[1]).read("modelDescription.xml"))
    assert root.find("VendorAnnotations/Tool/Model").get("hasMassMatrix") == "true"
    assert finger[0].has_mass_matrix
    # overrides are the parameters' start values, and the initial states follow them
    path = export_fmu(system, tmp_path / "two_inertia_override.fmu", params={"J1": 2.0, "w0": -1.5})
    var = {v.name: v for v in read_model_description(str(path)).modelVariables}
    assert float(var["J1"].start) == 2.0 and float(var["w0"].start) == -1.5
    assert float(var["I1.p"].start) == -3.0


def test_doc_strings_and_declared_units_reach_the_xml(motor):
    """robots/dc_motor.bg: descriptions are the .bg doc strings; units as declared
    (0.05 N*m/A, not Wb; 50 N*m, not J), with the SI exponents of each."""
    system, path = motor
    if "motor.Km" not in system.parameter_names:
        pytest.skip("the .bg motor only")
    root = ET.fromstring(zipfile.ZipFile(path).read("modelDescription.xml"))
    assert root.get("description") == ("DC motor, shaft and gear driving an inertial load "
                                       "with viscous friction")
    var = {v.get("name"): v for v in root.iter("ScalarVariable")}
    desc = {n: v.get("description") for n, v in var.items()}
    assert desc["motor.Ra"] == "armature resistance"
    assert desc["J"] == "load inertia"
    assert desc["U"] == "armature voltage"
    assert desc["motor.Lar.p"].endswith("armature inductance")
    assert desc["Jl.p"].endswith("load inertia")
    unit = {n: v.find("Real").get("unit") for n, v in var.items() if v.find("Real") is not None}
    assert unit["motor.Km"] == "N*m/A" and unit["motor.K"] == "N*m" and unit["B"] == "N*m*s"
    assert unit["motor.La"] == "H"  # declared 0.3 mH: the value is in SI (3e-4), so is the unit
    base = {u.get("name"): dict(u.find("BaseUnit").attrib) for u in root.iter("Unit")}
    assert base["N*m/A"] == {"kg": "1", "m": "2", "s": "-2", "A": "-1"}
    assert base["N*m"] == {"kg": "1", "m": "2", "s": "-2"}
    assert base["N*m*s"] == {"kg": "1", "m": "2", "s": "-1"}
    assert base["H"] == {"kg": "1", "m": "2", "s": "-2", "A": "-2"}
    assert validate_fmu(str(path)) == []


def test_rotational_state_units_from_the_domain():
    m = Model("spin")
    j = m.junction1("j", domain="rotational")
    m.bond(m.Se("src", m.input("tau", 0.0, "N*m"), domain="rotational"), j)
    m.bond(j, m.I("J", 0.1, domain="rotational"))
    m.bond(j, m.R("B", 0.2, domain="rotational"))
    desc = fmu_description(compile_model(m))
    assert [(s.name, s.unit) for s in desc.states] == [("J.p", "N.m.s")]


def test_model_structure_equals_the_program_dependencies(motor, finger):
    for system, path in (motor, finger):
        md = read_model_description(str(path))
        index = {k + 1: v.name for k, v in enumerate(md.modelVariables)}
        ders, outs = structural_dependencies(system)
        xs, us = system.state_names, system.input_names

        def names(dep):
            return sorted([xs[i] for i in dep.states] + [us[j] for j in dep.inputs])

        got = {u.variable.name: sorted(d.name for d in u.dependencies) for u in md.derivatives}
        assert got == {f"der({x})": names(d) for x, d in zip(xs, ders)}
        got = {u.variable.name: sorted(d.name for d in u.dependencies) for u in md.outputs}
        own = own_outputs(system)
        assert got == {y: names(d) for y, d in zip(system.output_names, outs) if y in own}
        assert index  # 1-based indices resolved by fmpy
    # the DC motor is linear: the structure is exactly its A, B, C, D pattern
    system, _ = motor
    ders, outs = structural_dependencies(system)
    A, B, C, D = system.linearize(u0=[1.0])
    for rows, (M1, M2) in ((ders, (A, B)), (outs, (C, D))):
        for i, dep in enumerate(rows):
            assert sorted(dep.states) == list(np.flatnonzero(M1[i]))
            assert sorted(dep.inputs) == list(np.flatnonzero(M2[i]))


def test_structure_covers_the_numeric_jacobian(finger, tmp_path):
    system, path = finger
    ders, outs = structural_dependencies(system)
    model, _, md = open_fmu(path, tmp_path / "u")
    try:
        model.setupExperiment(startTime=0.0)
        model.enterInitializationMode()
        model.exitInitializationMode()
        model.enterContinuousTimeMode()
        nx = len(system.states)
        rng = np.random.default_rng(3)
        model.setContinuousStates((ctypes.c_double * nx)(*rng.uniform(-1, 1, nx)), nx)
        model.setReal([vr_of(md, n) for n in system.input_names], list(rng.uniform(-1e-3, 1e-3, 4)))
        unknowns = [vr_of(md, f"der({x})") for x in system.state_names] + \
                   [vr_of(md, y) for y in system.output_names]
        knowns = system.state_names + system.input_names
        for j, name in enumerate(knowns):
            col = np.array(model.getDirectionalDerivative(unknowns, [vr_of(md, name)], [1.0]))
            for i in np.flatnonzero(col):
                dep = (ders + outs)[i]
                allowed = set(dep.states) | {nx + k for k in dep.inputs}
                assert j in allowed, f"unknown {i} depends on {name} but the structure omits it"
    finally:
        model.terminate()
        model.freeInstance()


def test_guid_in_the_xml_equals_the_compiled_guid(motor, finger, tmp_path):
    for k, (_, path) in enumerate((motor, finger)):
        md = read_model_description(str(path))
        unzip = Path(extract(str(path), unzipdir=str(tmp_path / f"g{k}")))
        lib = ctypes.CDLL(str(unzip / "binaries" / "linux64" / f"{md.coSimulation.modelIdentifier}.so"))
        compiled = ctypes.string_at(ctypes.addressof(ctypes.c_char.in_dll(lib, "bg_fmu_guid"))).decode()
        assert compiled == md.guid
    # the GUID changes with the start values
    assert read_model_description(str(motor[1])).guid != read_model_description(str(finger[1])).guid


# ---------------------------------------------------------------------------
# simulation against bondgraph.simulate
# ---------------------------------------------------------------------------

def test_motor_model_exchange_cvode_matches_simulate(motor):
    """FMPy's own defaults (CVode, atol = rtol * nominal) at rtol 1e-8 (issue 8.7)."""
    system, path = motor
    ref = motor_reference(system)
    res = simulate_fmu(str(path), fmi_type="ModelExchange", stop_time=T_MOTOR, output_interval=H_MOTOR,
                       relative_tolerance=1e-8, input=motor_input(), output=system.output_names)
    assert max_rel_error(res, ref, system.output_names) < ME_TOL
    assert abs(ref["omega_m"][-1]) > 100.0  # the motor really spun up


def test_state_nominals_are_the_scale_of_the_states(motor, tmp_path):
    """Nominals no larger than the states get (a too-large nominal loosens atol) and
    not absurdly smaller; the same numbers from the XML and the runtime."""
    system, path = motor
    md = read_model_description(str(path))
    nominal = {v.name: float(v.nominal) for v in md.modelVariables if v.name in system.state_names}
    ref = motor_reference(system)
    for name in system.state_names:
        peak = np.max(np.abs(ref[name]))
        assert 1e-4 * peak < nominal[name] <= 1.0, (name, nominal[name], peak)
        assert nominal[name] <= peak, (name, nominal[name], peak)
    fmu, _messages, md = open_fmu(path, tmp_path, "me")
    try:
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        out = (ctypes.c_double * len(system.states))()
        fmu.getNominalsOfContinuousStates(out, len(system.states))
        assert list(out) == [nominal[n] for n in system.state_names]
    finally:
        fmu.terminate()
        fmu.freeInstance()


def test_user_nominals_replace_the_estimate(tmp_path):
    system = dc_motor_system()
    name = system.state_names[0]
    element = system.states[1].element
    desc = fmu_description(system, nominals={name: 0.125, element: 4.0})
    assert desc.states[0].nominal == 0.125 and desc.states[1].nominal == 4.0
    with pytest.raises(ExportError) as exc:
        fmu_description(system, nominals={"nope": 1.0, name: 0.0, element: float("nan")})
    problems = [d.message for d in exc.value.diagnostics if d.message.startswith("nominal for")]
    assert len(problems) == 3 and "nope" in problems[0]


@pytest.mark.parametrize("solver", [0, 1])
def test_motor_co_simulation_matches_simulate(motor, solver):
    system, path = motor
    ref = motor_reference(system)
    res = simulate_fmu(str(path), fmi_type="CoSimulation", stop_time=T_MOTOR, output_interval=H_MOTOR,
                       input=motor_input(), output=system.output_names,
                       start_values={**TIGHT_CS, "_solver": solver})
    assert max_rel_error(res, ref, system.output_names) < CS_TIGHT_TOL
    # the embedded solver at export_fmu's default rtol (1e-6); without relative_tolerance fmpy
    # would pass the DefaultExperiment tolerance (1e-8) to fmi2SetupExperiment instead
    res = simulate_fmu(str(path), fmi_type="CoSimulation", stop_time=T_MOTOR, output_interval=H_MOTOR,
                       input=motor_input(), output=system.output_names, start_values={"_solver": solver},
                       relative_tolerance=1e-6)
    assert max_rel_error(res, ref, system.output_names) < CS_DEFAULT_TOL


def test_parameter_override_in_the_fmu_matches_simulate(workdir):
    system = dc_motor_system()
    path = export_fmu(system, workdir / "motor_ra.fmu", params={"Ra": 2.4, "kr": 50.0})
    ref = motor_reference(system, params={"Ra": 2.4, "kr": 50.0})
    res = simulate_fmu(str(path), fmi_type="CoSimulation", stop_time=T_MOTOR, output_interval=H_MOTOR,
                       input=motor_input(), output=system.output_names, start_values=TIGHT_CS)
    assert max_rel_error(res, ref, system.output_names) < CS_TIGHT_TOL
    default = motor_reference(system)
    assert abs(default["omega_load"][-1] - ref["omega_load"][-1]) > 1e-3  # the override mattered


def finger_case(system, case: str):
    if case == "falling":  # from rest, tilted, no torque: gravity drives it
        angles = [st.name for st in system.states if st.kind == "integrator"]  # joint angles q1..q4
        assert len(angles) == 4
        return dict(zip(angles, FINGER_TILT)), {}, None
    inputs = {f"tau{i + 1}": v for i, v in enumerate(FINGER_TORQUES)}
    table = input_array(list(inputs), [(0.0, *FINGER_TORQUES), (T_FINGER, *FINGER_TORQUES)])
    return {}, inputs, table


@pytest.mark.parametrize("case", ["falling", "torques"])
def test_finger_me_and_cs_match_simulate(finger, case):
    system, path = finger
    initial, inputs, table = finger_case(system, case)
    ref = simulate(system, T_FINGER, step=H_FINGER, inputs=inputs, initial=initial,
                   options=SolverOptions(method="DOP853", rtol=1e-11, atol=1e-13), backend="c")
    names = system.output_names
    assert max(np.max(np.abs(ref[n])) for n in names if n.startswith("w")) > 1.0  # it moves
    common = dict(stop_time=T_FINGER, output_interval=H_FINGER, input=table, output=names)
    # FMPy's defaults at rtol 1e-8 (issue 8.7)
    res = simulate_fmu(str(path), fmi_type="ModelExchange", relative_tolerance=1e-8,
                       start_values=initial, **common)
    assert max_rel_error(res, ref, names) < ME_TOL
    for solver in (0, 1):
        res = simulate_fmu(str(path), fmi_type="CoSimulation",
                           start_values={**initial, **TIGHT_CS, "_solver": solver}, **common)
        assert max_rel_error(res, ref, names) < CS_TIGHT_TOL


# ---------------------------------------------------------------------------
# a second importer, and rebuilding from sources/
# ---------------------------------------------------------------------------

COSIM_SCRIPT = textwrap.dedent(r"""
    import json, sys
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimSlave import CosimLocalSlave
    from libcosimpy.CosimObserver import CosimObserver
    from libcosimpy.CosimEnums import CosimVariableType
    fmu, step_ns, steps, out_path = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
    settings = json.loads(sys.argv[5])
    ex = CosimExecution.from_step_size(step_size=step_ns)
    idx = ex.add_local_slave(local_slave=CosimLocalSlave(fmu_path=fmu, instance_name="m"))
    refs = {v.name.decode(): v.reference for v in ex.slave_variables(idx)}
    for name, value in settings["real"].items():
        ex.real_initial_value(idx, refs[name], value)
    obs = CosimObserver.create_time_series()
    ex.add_observer(observer=obs)
    for name in settings["outputs"]:
        obs.start_time_series(idx, value_reference=refs[name], variable_type=CosimVariableType.REAL)
    ok = ex.step(step_count=steps)
    out = {"ok": ok}
    for name in settings["outputs"]:
        t, _, y = obs.time_series_real_samples(idx, refs[name], from_step=0, sample_count=steps + 1)
        out["t"], out[name] = [ti * 1e-9 for ti in t], list(y)
    with open(out_path, "w") as f:
        json.dump(out, f)
""")


def test_libcosimpy_agrees_with_fmpy_and_simulate(motor, tmp_path):
    pytest.importorskip("libcosimpy", reason="libcosimpy (pip install libcosimpy) is not installed")
    system, path = motor
    steps, h = 500, H_MOTOR
    settings = {"real": {**TIGHT_CS, "U": U_STEP}, "outputs": system.output_names}
    out = tmp_path / "cosim.json"
    proc = subprocess.run([sys.executable, "-c", COSIM_SCRIPT, str(path), str(round(h * 1e9)), str(steps),
                           str(out), json.dumps(settings)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(out.read_text())
    assert res["ok"]
    t = np.array(res["t"])
    assert len(t) >= steps and np.allclose(np.diff(t), h, atol=1e-12)
    ref = simulate(system, T_MOTOR, times=t, inputs={"U": U_STEP}, options=REFERENCE, backend="c")
    fm = simulate_fmu(str(path), fmi_type="CoSimulation", stop_time=T_MOTOR, output_interval=h,
                      output=system.output_names, start_values={**TIGHT_CS, "U": U_STEP})
    n = min(len(t), len(fm))
    for name in system.output_names:
        y = np.array(res[name])
        scale = np.max(np.abs(ref[name]))
        assert np.max(np.abs(y - ref[name])) / scale < CS_TIGHT_TOL
        assert np.max(np.abs(y[:n] - fm[name][:n])) / scale < 1e-12  # same FMU, same steps


def _runs(path, system):
    me = simulate_fmu(str(path), fmi_type="ModelExchange", stop_time=T_MOTOR, output_interval=H_MOTOR,
                      relative_tolerance=1e-8, input=motor_input(), output=system.output_names)
    cs = simulate_fmu(str(path), fmi_type="CoSimulation", stop_time=T_MOTOR, output_interval=H_MOTOR,
                      input=motor_input(), output=system.output_names, start_values={"_solver": 1})
    return [me[n] for n in system.output_names] + [cs[n] for n in system.output_names]


def test_rebuild_from_sources_gives_identical_results(motor, tmp_path):
    system, path = motor
    reference = _runs(path, system)
    unzip = Path(extract(str(path), unzipdir=str(tmp_path / "gcc")))
    md = read_model_description(str(unzip))
    files = md.buildConfigurations[0].sourceFileSets[0].sourceFiles
    target = unzip / "binaries" / "linux64" / f"{md.coSimulation.modelIdentifier}.so"
    target.unlink()
    subprocess.run(["gcc", "-shared", "-fPIC", "-O2", "-I", str(unzip / "sources"), "-I", str(fmi_headers_dir()),
                    *[str(unzip / "sources" / f) for f in files], "-o", str(target), "-lm"],
                   check=True, capture_output=True, text=True)
    for a, b in zip(reference, _runs(unzip, system)):
        assert np.array_equal(a, b)


def test_rebuild_with_fmpy_build_platform_binary(finger, tmp_path):
    if shutil.which("cmake") is None:
        pytest.skip("cmake is not installed (fmpy.build.build_platform_binary needs it)")
    from fmpy.build import build_platform_binary

    system, path = finger
    initial, _, _ = finger_case(system, "falling")

    def run(p):
        r = simulate_fmu(str(p), fmi_type="CoSimulation", stop_time=T_FINGER, output_interval=H_FINGER,
                         output=system.output_names, start_values={**initial, **TIGHT_CS})
        return np.column_stack([r[n] for n in system.output_names])

    reference = run(path)
    unzip = Path(extract(str(path), unzipdir=str(tmp_path / "cmake")))
    shutil.rmtree(unzip / "binaries")
    (tmp_path / "build").mkdir()
    build_platform_binary(unzip, build_dir=tmp_path / "build")
    rebuilt = run(unzip)
    # cmake's Release flags (-O3) may reorder floating point: equal to rounding, far inside CS_TIGHT_TOL
    assert np.max(np.abs(rebuilt - reference)) <= 1e-9 * np.max(np.abs(reference))


# ---------------------------------------------------------------------------
# errors
# ---------------------------------------------------------------------------

def test_wrong_guid_in_the_xml_is_refused(motor, tmp_path):
    _, path = motor
    bad = tmp_path / "bad_guid.fmu"
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(bad, "w", zipfile.ZIP_DEFLATED) as dst:
        for item in src.infolist():
            data = src.read(item.filename)
            if item.filename == "modelDescription.xml":
                guid = read_model_description(str(path)).guid
                data = data.replace(guid.encode(), b"{00000000-0000-0000-0000-000000000000}")
            dst.writestr(item, data)
    for kind in ("ModelExchange", "CoSimulation"):
        with pytest.raises(Exception, match="instantiate"):
            simulate_fmu(str(bad), fmi_type=kind, stop_time=0.01)
    md = read_model_description(str(bad))
    unzip = extract(str(bad), unzipdir=str(tmp_path / "u"))
    slave = FMU2Slave(guid=md.guid, unzipDirectory=unzip, modelIdentifier=md.coSimulation.modelIdentifier,
                      instanceName="inst")
    cb, messages = capturing_callbacks()
    with pytest.raises(Exception):
        slave.instantiate(callbacks=cb)
    assert any(status == fmi2Error and "GUID" in text for status, text in messages), messages
    slave.freeLibrary()


def test_bad_value_reference_is_fmi2error(motor, tmp_path):
    system, path = motor
    slave, messages, md = open_fmu(path, tmp_path / "u", "cs")
    try:
        slave.setupExperiment(startTime=0.0)
        slave.enterInitializationMode()
        slave.exitInitializationMode()
        for call in (lambda: slave.getReal([99999]), lambda: slave.setReal([99999], [1.0]),
                     lambda: slave.setReal([vr_of(md, "omega_m")], [1.0])):
            with pytest.raises(FMICallException) as info:
                call()
            assert info.value.status == fmi2Error
        assert any("99999" in text for _, text in messages)
        slave.setReal([vr_of(md, "U")], [U_STEP])
        slave.doStep(currentCommunicationPoint=0.0, communicationStepSize=0.01)  # still usable
        assert slave.getReal([vr_of(md, "omega_m")])[0] > 0.0
    finally:
        slave.terminate()
        slave.freeInstance()


SINGULAR_SCRIPT = textwrap.dedent(r"""
    import ctypes, json, sys
    import fmpy
    from fmpy import extract, read_model_description
    from fmpy.fmi1 import FMICallException
    from fmpy.fmi2 import (FMU2Model, FMU2Slave, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE,
                           fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE)
    path, unzip_root, settings = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
    md = read_model_description(path)
    vr = {v.name: v.valueReference for v in md.modelVariables}
    nx = len([v for v in md.modelVariables if v.derivative is not None])
    messages = []
    def logger(env, name, status, category, message):
        messages.append(message.decode())
    cb = fmi2CallbackFunctions()
    cb.logger = fmi2CallbackLoggerTYPE(logger)
    cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(fmpy.calloc)
    cb.freeMemory = fmi2CallbackFreeMemoryTYPE(fmpy.free)
    def status_of(call):
        try:
            call()
            return 0
        except FMICallException as e:
            return e.status
    out = {}
    me = FMU2Model(guid=md.guid, unzipDirectory=extract(path, unzipdir=unzip_root + "/me"),
                   modelIdentifier=md.modelExchange.modelIdentifier, instanceName="me")
    me.instantiate(callbacks=cb)
    me.setupExperiment(startTime=0.0)
    me.enterInitializationMode(); me.exitInitializationMode()
    for name, value in settings.items():
        me.setReal([vr[name]], [value])
    me.enterContinuousTimeMode()
    dx = (ctypes.c_double * max(nx, 1))()
    out["me_getDerivatives"] = status_of(lambda: me.getDerivatives(dx, nx))
    me.freeInstance()
    cs = FMU2Slave(guid=md.guid, unzipDirectory=extract(path, unzipdir=unzip_root + "/cs"),
                   modelIdentifier=md.coSimulation.modelIdentifier, instanceName="cs")
    cs.instantiate(callbacks=cb)
    cs.setupExperiment(startTime=0.0)
    cs.enterInitializationMode(); cs.exitInitializationMode()
    out["cs_first"] = status_of(lambda: cs.doStep(0.0, 0.01))
    good = cs.getFMUstate()
    for name, value in settings.items():
        cs.setReal([vr[name]], [value])
    out["cs_bad"] = status_of(lambda: cs.doStep(0.01, 0.01))
    cs.setFMUstate(good)
    out["cs_after_restore"] = status_of(lambda: cs.doStep(0.01, 0.01))
    cs.freeFMUstate(good)
    cs.terminate(); cs.freeInstance()
    out["messages"] = messages
    print(json.dumps(out))
""")


def test_singular_mass_matrix_is_fmi2error_not_a_crash(two_inertia, tmp_path):
    system, path = two_inertia
    # 1 + r^2 J2 / J1 = 0 exactly: the mass matrix of der(I1.p) vanishes
    proc = subprocess.run([sys.executable, "-c", SINGULAR_SCRIPT, str(path), str(tmp_path),
                           json.dumps({"J2": -0.25})], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["me_getDerivatives"] == fmi2Error
    assert out["cs_first"] == 0 and out["cs_bad"] == fmi2Error and out["cs_after_restore"] == 0
    assert any("singular" in m for m in out["messages"]), out["messages"]


def test_fmu_exported_singular_fails_at_initialization_not_a_crash(two_inertia, tmp_path):
    system, _ = two_inertia
    path = export_fmu(system, tmp_path / "singular.fmu", params={"J2": -0.25})
    assert validate_fmu(str(path)) == []
    script = textwrap.dedent("""
        import sys
        from fmpy import simulate_fmu
        for kind in ("ModelExchange", "CoSimulation"):
            try:
                simulate_fmu(sys.argv[1], fmi_type=kind, stop_time=0.1)
            except Exception as e:
                print(kind, "error", type(e).__name__, e)
            else:
                print(kind, "ok")
    """)
    proc = subprocess.run([sys.executable, "-c", script, str(path)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith(("ModelExchange", "CoSimulation"))]
    assert len(lines) == 2 and all(" error " in ln for ln in lines), proc.stdout
    assert "fmi2ExitInitializationMode" in proc.stdout and "singular" in proc.stdout


def test_export_errors_are_export_errors(tmp_path, capsys):
    system = dc_motor_system()
    with pytest.raises(ExportError) as info:
        export_fmu(system, tmp_path / "x.fmu", params={"nope": 1.0, "Ra": "abc", "La": float("nan")})
    text = str(info.value)
    assert "nope" in text and "'Ra'" in text and "'La'" in text  # every problem at once
    with pytest.raises(ExportError, match="solver"):
        export_fmu(system, tmp_path / "x.fmu", solver="euler")
    path = export_fmu(system, tmp_path / "x.fmu", solver="rodas4", rtol=1e-8)
    assert isinstance(path, Path) and path.is_file()
    var = {v.name: v for v in read_model_description(str(path)).modelVariables}
    assert int(var["_solver"].start) == 1 and float(var["_rtol"].start) == 1e-8
    before = path.read_bytes()
    with pytest.raises(ExportError, match="already exists"):
        export_fmu(system, path)
    assert path.read_bytes() == before
    export_fmu(system, path, overwrite=True, model_name="motor2")
    assert read_model_description(str(path)).modelName == "motor2"
    assert capsys.readouterr() == ("", "")  # the library prints nothing


# ---------------------------------------------------------------------------
# directional derivatives
# ---------------------------------------------------------------------------

def test_motor_directional_derivatives_match_finite_differences(motor, tmp_path):
    system, path = motor
    model, _, md = open_fmu(path, tmp_path / "u", "me")
    nx = len(system.states)
    try:
        model.setupExperiment(startTime=0.0)
        model.enterInitializationMode()
        model.exitInitializationMode()
        model.enterContinuousTimeMode()
        ders = [vr_of(md, f"der({x})") for x in system.state_names]
        outs = [vr_of(md, y) for y in system.output_names]
        knowns = [vr_of(md, x) for x in system.state_names] + [vr_of(md, "U")]
        x0 = np.array([1e-3, 2e-5, 1e-3, 0.5])[:nx]
        u0 = 6.0

        def evaluate(x, u):
            model.setContinuousStates((ctypes.c_double * nx)(*x), nx)
            model.setReal([vr_of(md, "U")], [u])
            dx = (ctypes.c_double * nx)()
            model.getDerivatives(dx, nx)
            return np.concatenate([np.array(dx), model.getReal(outs)])

        base = np.concatenate([x0, [u0]])
        fd = np.zeros((nx + len(outs), nx + 1))
        for j in range(nx + 1):
            step = 1e-6 * max(1.0, abs(base[j]))
            plus, minus = base.copy(), base.copy()
            plus[j] += step
            minus[j] -= step
            fd[:, j] = (evaluate(plus[:nx], plus[nx]) - evaluate(minus[:nx], minus[nx])) / (2 * step)
        evaluate(x0, u0)
        jac = np.column_stack([model.getDirectionalDerivative(ders + outs, [k], [1.0]) for k in knowns])
        scale = np.maximum(np.abs(fd), 1.0)
        assert np.max(np.abs(jac - fd) / scale) < 1e-5  # central differences of a linear model
        # a combined seed is the linear combination of the columns
        seed = [0.3, -1.0, 2.0, 0.5, 1.5][: nx + 1]
        combined = np.array(model.getDirectionalDerivative(ders + outs, knowns, seed))
        assert np.allclose(combined, jac @ np.array(seed), rtol=1e-12, atol=1e-9)
        A, B, C, D = system.linearize(x0=x0, u0=[u0])
        assert np.allclose(jac, np.block([[A, B[:, None] if B.ndim == 1 else B],
                                          [C, D[:, None] if D.ndim == 1 else D]]),
                           rtol=1e-6, atol=1e-6 * np.max(np.abs(A)))
    finally:
        model.terminate()
        model.freeInstance()


# ---------------------------------------------------------------------------
# the command line and export_file
# ---------------------------------------------------------------------------

def _cli_model() -> Path:
    robot = ROBOTS / "dc_motor.bg"
    return robot if robot.is_file() else REPO / "tests" / "bg" / "dcmotor.bg"


def _run_cli(*args):
    env = dict(os.environ)
    env["PYTHONPATH"] = str(PACKAGE_PARENT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.pop("BONDGRAPH_DEBUG", None)
    return subprocess.run([sys.executable, "-m", "bondgraph", *map(str, args)], capture_output=True,
                          text=True, env=env, timeout=300)


def test_cli_export_fmu_refuses_to_overwrite_without_force(tmp_path):
    out = tmp_path / "motor.fmu"
    p = _run_cli("export-fmu", _cli_model(), "-o", out, "--fmi-type", "both")
    assert p.returncode == 0, p.stderr
    assert out.is_file() and validate_fmu(str(out)) == []
    assert "Traceback" not in p.stderr and p.stdout == ""
    before, mtime = out.read_bytes(), out.stat().st_mtime_ns
    p = _run_cli("export-fmu", _cli_model(), "-o", out)
    assert p.returncode == 1
    assert "--force" in p.stderr and "Traceback" not in p.stderr
    assert out.read_bytes() == before and out.stat().st_mtime_ns == mtime
    p = _run_cli("export-fmu", _cli_model(), "-o", out, "--force", "--fmi-type", "cs")
    assert p.returncode == 0, p.stderr
    md = read_model_description(str(out))
    assert md.modelExchange is None and md.coSimulation is not None


def test_cli_export_fmu_param_errors_are_positioned(tmp_path):
    out = tmp_path / "motor.fmu"
    p = _run_cli("export-fmu", _cli_model(), "-o", out, "--param", "no_such_param=1")
    assert p.returncode in (1, 2) and "Traceback" not in p.stderr
    assert "no_such_param" in p.stderr
    assert not out.exists()


def test_export_file_matches_export_fmu(tmp_path):
    path = _cli_model()
    out = export_file(path, tmp_path / "from_file.fmu", fmi_type="cs")
    assert validate_fmu(str(out)) == []
    md = read_model_description(str(out))
    from bondgraph.lang import load_model

    system = compile_model(load_model(path))
    # the FMU's outputs are the model's own (robots/dc_motor.bg: i, omega_m, omega_load), not the
    # motor instance's: those are locals since export_fmu(outputs="model") became the default
    # (tests/test_fmu_interface.py); every output name is still a variable, in simulate's order
    assert [v.name for v in md.modelVariables if v.causality == "output"] == own_outputs(system)
    assert [v.name for v in md.modelVariables if v.name in system.output_names] == system.output_names
