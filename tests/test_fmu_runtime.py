"""FMU export round trips with hand-written model C (tests/fmu_models/*.c).

Export -> build -> fmpy.validate_fmu -> simulate as Model Exchange (CVode)
and Co-Simulation (embedded Dormand-Prince / RODAS4) -> compare with the
analytic solutions, plus a second importer (libcosimpy) and a rebuild from
the FMU's own sources/.

Reference models
----------------
oscillator.c  damped oscillator  I p' = ..., m x'' + c x' + k x = F,
              m = mass.I = 1, k = 1/spring.C = 10, c = damper.R = 0.5,
              x(0) = 1, v(0) = 0.  Stiff variant: m = 1e-4, k = 1, c = 1
              (eigenvalues -1.0001 and -9999).
two_body.c    two masses in relative coordinates with the mass matrix
              [[m1+m2, m2], [m2, m2]] (singular for m1 = 0); reference by
              the matrix exponential of the equivalent absolute-coordinate
              system.
"""
from __future__ import annotations

import ctypes
import json
import math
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
    fmi2LastSuccessfulTime,
)
from fmpy.validation import validate_fmu, validate_model_description  # noqa: E402

from bondgraph.errors import ExportError  # noqa: E402
from bondgraph.export import (  # noqa: E402
    FmuDependency,
    FmuDescription,
    FmuInput,
    FmuOutput,
    FmuParameter,
    FmuState,
    build_fmu,
    render_model_description,
    value_reference_layout,
)
from bondgraph.export.description import parse_unit  # noqa: E402
from bondgraph.export.fmu import fmi_headers_dir  # noqa: E402

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc is needed to build FMUs")

MODELS = Path(__file__).parent / "fmu_models"

# oscillator parameters (defaults of oscillator.c)
M, K, C = 1.0, 10.0, 0.5
TIGHT_CS = {"_rtol": 1e-10, "_atol": 1e-12}


# ---------------------------------------------------------------------------
# descriptions of the hand-written models
# ---------------------------------------------------------------------------

def oscillator_description(**kw) -> FmuDescription:
    base = dict(
        model_name="oscillator",
        description="damped harmonic oscillator Se-1-I,C,R",
        states=[FmuState("mass.p", "N.s", 0.0, "momentum of the mass"),
                FmuState("spring.q", "m", 1.0, "spring displacement")],
        inputs=[FmuInput("F", "N", 0.0, "applied force")],
        outputs=[FmuOutput("position", "m", "displacement of the mass")],
        parameters=[FmuParameter("mass.I", "kg", 1.0, "mass"),
                    FmuParameter("spring.C", "m/N", 0.1, "compliance 1/k"),
                    FmuParameter("damper.R", "N.s/m", 0.5, "damping")],
        derivative_dependencies=[FmuDependency(states=[0, 1], inputs=[0]),
                                 FmuDependency(states=[0])],
        output_dependencies=[FmuDependency(states=[1])],
    )
    base.update(kw)
    return FmuDescription(**base)


def two_body_description(**kw) -> FmuDescription:
    base = dict(
        model_name="two_body",
        states=[FmuState("link1.q[0]", "m", 0.1), FmuState("link1.q[1]", "m", 0.2),
                FmuState("link1.v[0]", "m/s", 0.0), FmuState("link1.v[1]", "m/s", 0.0)],
        outputs=[FmuOutput("x2", "m", "absolute position of body 2")],
        parameters=[FmuParameter("m1", "kg", 1.0), FmuParameter("m2", "kg", 0.5),
                    FmuParameter("k1", "N/m", 4.0), FmuParameter("k2", "N/m", 2.0)],
        derivative_dependencies=[FmuDependency([2]), FmuDependency([3]),
                                 FmuDependency([0, 1]), FmuDependency([0, 1])],
        output_dependencies=[FmuDependency([0, 1])],
        has_mass_matrix=True,
    )
    base.update(kw)
    return FmuDescription(**base)


def source(name: str) -> str:
    return (MODELS / name).read_text(encoding="utf-8")


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fmu")


@pytest.fixture(scope="module")
def osc_fmu(workdir) -> Path:
    return build_fmu(source("oscillator.c"), oscillator_description(), workdir / "oscillator.fmu")


@pytest.fixture(scope="module")
def two_body_fmu(workdir) -> Path:
    return build_fmu(source("two_body.c"), two_body_description(), workdir / "two_body.fmu")


# ---------------------------------------------------------------------------
# analytic references
# ---------------------------------------------------------------------------

def oscillator_exact(t, m=M, c=C, k=K, q0=1.0, v0=0.0, force=0.0):
    """Position and velocity of m x'' + c x' + k x = force (constant)."""
    t = np.asarray(t, dtype=float)
    disc = complex(c * c - 4.0 * m * k)
    s = np.sqrt(disc)
    r2 = (-c - s) / (2.0 * m)
    r1 = (-c + s) / (2.0 * m) if disc.real < 0 else -2.0 * k / (c + s)  # no cancellation
    y0 = q0 - force / k
    b = (v0 - r1 * y0) / (r2 - r1)
    a = y0 - b
    q = force / k + np.real(a * np.exp(r1 * t) + b * np.exp(r2 * t))
    v = np.real(a * r1 * np.exp(r1 * t) + b * r2 * np.exp(r2 * t))
    return q, v


def oscillator_step_input(t, t_step=1.0, force=2.0):
    """Position for F = 0 before t_step and F = force after it."""
    t = np.asarray(t, dtype=float)
    q1, v1 = oscillator_exact(t_step)
    before, _ = oscillator_exact(t)
    after, _ = oscillator_exact(t - t_step, q0=float(q1), v0=float(v1), force=force)
    return np.where(t < t_step, before, after)


def two_body_exact(t, m1=1.0, m2=0.5, k1=4.0, k2=2.0, q=(0.1, 0.2)):
    from scipy.linalg import expm

    mass = np.diag([m1, m2])
    stiff = np.array([[k1 + k2, -k2], [-k2, k2]])
    a = np.block([[np.zeros((2, 2)), np.eye(2)],
                  [-np.linalg.solve(mass, stiff), np.zeros((2, 2))]])
    z0 = np.array([q[0], q[0] + q[1], 0.0, 0.0])
    return np.array([(expm(a * ti) @ z0)[1] for ti in np.atleast_1d(t)])


# ---------------------------------------------------------------------------
# low-level access with a capturing logger
# ---------------------------------------------------------------------------

def capturing_callbacks():
    messages: list[tuple[int, str, str]] = []

    def logger(env, name, status, category, message):
        messages.append((status, (category or b"").decode(), (message or b"").decode()))

    cb = fmi2CallbackFunctions()
    cb.logger = fmi2CallbackLoggerTYPE(logger)
    cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(fmpy.calloc)
    cb.freeMemory = fmi2CallbackFreeMemoryTYPE(fmpy.free)
    return cb, messages


def open_fmu(path: Path, tmp: Path, kind: str = "cs", guid: str | None = None):
    md = read_model_description(str(path))
    unzip = extract(str(path), unzipdir=str(tmp / f"unzip-{kind}-{len(os.listdir(tmp))}"))
    if kind == "cs":
        fmu = FMU2Slave(guid=guid or md.guid, unzipDirectory=unzip,
                        modelIdentifier=md.coSimulation.modelIdentifier, instanceName="inst")
    else:
        fmu = FMU2Model(guid=guid or md.guid, unzipDirectory=unzip,
                        modelIdentifier=md.modelExchange.modelIdentifier, instanceName="inst")
    cb, messages = capturing_callbacks()
    fmu._test_callbacks = cb  # keep the callbacks alive
    fmu.instantiate(callbacks=cb)
    return fmu, messages, md


def vr_of(md, name: str) -> int:
    return next(v.valueReference for v in md.modelVariables if v.name == name)


def initialized(fmu, start: float = 0.0, stop: float | None = None):
    fmu.setupExperiment(startTime=start, stopTime=stop)
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()
    return fmu


# ---------------------------------------------------------------------------
# model description
# ---------------------------------------------------------------------------

def test_validate_fmu_reports_no_problems(osc_fmu, two_body_fmu):
    for path in (osc_fmu, two_body_fmu):
        assert validate_fmu(str(path)) == []
        md = read_model_description(str(path))
        assert validate_model_description(md, validate_variable_names=True,
                                          validate_model_structure=True) == []


def test_me_only_and_cs_only_fmus_validate(workdir):
    for kind, fmi_type in (("me", "ModelExchange"), ("cs", "CoSimulation")):
        path = build_fmu(source("oscillator.c"), oscillator_description(),
                         workdir / f"osc_{kind}.fmu", fmi_type=fmi_type)
        assert validate_fmu(str(path)) == []
        md = read_model_description(str(path))
        assert (md.modelExchange is not None) == (kind == "me")
        assert (md.coSimulation is not None) == (kind == "cs")
        names = {v.name for v in md.modelVariables}
        assert ("_solver" in names) == (kind == "cs")


def test_every_derivative_points_at_a_continuous_state(osc_fmu, two_body_fmu):
    for path, desc in ((osc_fmu, oscillator_description()), (two_body_fmu, two_body_description())):
        root = ET.fromstring(zipfile.ZipFile(path).read("modelDescription.xml"))
        variables = root.find("ModelVariables").findall("ScalarVariable")
        pointed = []
        for sv in variables:
            real = sv.find("Real")
            if real is not None and "derivative" in real.attrib:
                state = variables[int(real.attrib["derivative"]) - 1]
                assert state.attrib["variability"] == "continuous"
                assert state.attrib["causality"] == "local"
                assert sv.attrib["name"] == f"der({state.attrib['name']})"
                pointed.append(state.attrib["name"])
        assert pointed == [s.name for s in desc.states]
        # ModelStructure/Derivatives lists exactly these derivatives
        ders = [variables[int(u.attrib["index"]) - 1].attrib["name"]
                for u in root.find("ModelStructure/Derivatives")]
        assert ders == [f"der({s.name})" for s in desc.states]


def test_names_units_and_value_references(osc_fmu):
    md = read_model_description(str(osc_fmu))
    lay = value_reference_layout(oscillator_description())
    by_name = {v.name: v for v in md.modelVariables}
    assert by_name["mass.p"].valueReference == lay.state(0) == 0
    assert by_name["der(spring.q)"].valueReference == lay.derivative(1)
    assert by_name["F"].causality == "input"
    assert by_name["position"].causality == "output"
    for name in ("mass.I", "spring.C", "damper.R", "_rtol", "_atol", "_max_step", "_solver"):
        assert by_name[name].causality == "parameter"
        assert by_name[name].variability == "tunable"
    assert by_name["_solver"].type == "Integer"
    units = {u.name: u.baseUnit for u in md.unitDefinitions}
    assert units["N"].kg == 1 and units["N"].m == 1 and units["N"].s == -2
    assert units["m/N"].kg == -1 and units["m/N"].s == 2
    assert by_name["der(mass.p)"].unit == "N"
    assert by_name["der(spring.q)"].unit == "m/s"
    # dependencies of der(mass.p): mass.p, spring.q, F (1-based indices)
    der_p = md.derivatives[0]
    assert sorted(v.name for v in der_p.dependencies) == ["F", "mass.p", "spring.q"]
    assert [v.name for v in md.outputs[0].dependencies] == ["spring.q"]


def test_guid_in_xml_equals_the_compiled_guid(osc_fmu, tmp_path):
    md = read_model_description(str(osc_fmu))
    with zipfile.ZipFile(osc_fmu) as zf:
        binary = zf.read("binaries/linux64/oscillator.so")
        (tmp_path / "oscillator.so").write_bytes(binary)
    assert md.guid.encode() in binary
    lib = ctypes.CDLL(str(tmp_path / "oscillator.so"))
    compiled = ctypes.string_at(ctypes.addressof(ctypes.c_char.in_dll(lib, "bg_fmu_guid")))
    assert compiled.decode() == md.guid
    # every function of FMI 2.0 (common, Model Exchange, Co-Simulation) is exported
    for name in FMI2_FUNCTIONS.split():
        assert hasattr(lib, "fmi2" + name), name


FMI2_FUNCTIONS = '''GetTypesPlatform GetVersion SetDebugLogging Instantiate FreeInstance
    SetupExperiment EnterInitializationMode ExitInitializationMode Terminate Reset
    GetReal GetInteger GetBoolean GetString SetReal SetInteger SetBoolean SetString
    GetFMUstate SetFMUstate FreeFMUstate SerializedFMUstateSize SerializeFMUstate
    DeSerializeFMUstate GetDirectionalDerivative EnterEventMode NewDiscreteStates
    EnterContinuousTimeMode CompletedIntegratorStep SetTime SetContinuousStates GetDerivatives
    GetEventIndicators GetContinuousStates GetNominalsOfContinuousStates
    SetRealInputDerivatives GetRealOutputDerivatives DoStep CancelStep GetStatus GetRealStatus
    GetIntegerStatus GetBooleanStatus GetStringStatus'''


def test_sources_are_complete_without_fmi_headers(osc_fmu):
    names = set(zipfile.ZipFile(osc_fmu).namelist())
    for f in ("model.c", "bg_fmu.c", "bg_solvers.c", "bg_solvers.h", "bg_model.h",
              "bg_linalg.h", "bg_fmu_config.h"):
        assert f"sources/{f}" in names
    assert not any(n.startswith("sources/fmi2") for n in names)


# ---------------------------------------------------------------------------
# simulation against analytic solutions
# ---------------------------------------------------------------------------

def test_model_exchange_cvode_matches_analytic(osc_fmu):
    r = simulate_fmu(str(osc_fmu), fmi_type="ModelExchange", solver="CVode", stop_time=5.0,
                     relative_tolerance=1e-10, output_interval=0.01, output=["position"])
    q, _ = oscillator_exact(r["time"])
    assert np.max(np.abs(r["position"] - q)) < 1e-6


@pytest.mark.parametrize("interval", [0.01, 0.0137])
def test_co_simulation_matches_analytic(osc_fmu, interval):
    r = simulate_fmu(str(osc_fmu), fmi_type="CoSimulation", stop_time=5.0,
                     output_interval=interval, start_values=TIGHT_CS, output=["position"])
    q, _ = oscillator_exact(r["time"])
    assert np.max(np.abs(r["position"] - q)) < 1e-8
    assert r["time"][-1] == 5.0


def test_co_simulation_default_tolerances(osc_fmu):
    r = simulate_fmu(str(osc_fmu), fmi_type="CoSimulation", stop_time=5.0,
                     output_interval=0.0137, output=["position"])
    q, _ = oscillator_exact(r["time"])
    assert np.max(np.abs(r["position"] - q)) < 1e-5  # rtol 1e-6, atol 1e-9


def step_input():
    dtype = [("time", np.double), ("F", np.double)]
    return np.array([(0.0, 0.0), (1.0, 0.0), (1.0, 2.0), (5.0, 2.0)], dtype=dtype)


def constant_input(value=2.0):
    dtype = [("time", np.double), ("F", np.double)]
    return np.array([(0.0, value), (5.0, value)], dtype=dtype)


@pytest.mark.parametrize("fmi_type", ["ModelExchange", "CoSimulation"])
def test_with_input(osc_fmu, fmi_type):
    kw = (dict(relative_tolerance=1e-10, output_interval=0.01) if fmi_type == "ModelExchange"
          else dict(output_interval=0.0137, start_values=TIGHT_CS))
    r = simulate_fmu(str(osc_fmu), fmi_type=fmi_type, stop_time=5.0, input=constant_input(),
                     output=["position"], **kw)
    q, _ = oscillator_exact(r["time"], force=2.0)
    assert np.max(np.abs(r["position"] - q)) < 1e-6
    r = simulate_fmu(str(osc_fmu), fmi_type=fmi_type, stop_time=5.0, input=step_input(),
                     output=["position"], **kw)
    assert np.max(np.abs(r["position"] - oscillator_step_input(r["time"]))) < 1e-6
    assert abs(r["position"][-1] - oscillator_step_input(5.0)) < 1e-6


@pytest.mark.parametrize("fmi_type", ["ModelExchange", "CoSimulation"])
def test_mass_matrix_model_matches_matrix_exponential(two_body_fmu, fmi_type):
    kw = (dict(relative_tolerance=1e-10, output_interval=0.01) if fmi_type == "ModelExchange"
          else dict(output_interval=0.0137, start_values=TIGHT_CS))
    r = simulate_fmu(str(two_body_fmu), fmi_type=fmi_type, stop_time=4.0, output=["x2"], **kw)
    assert np.max(np.abs(r["x2"] - two_body_exact(r["time"]))) < 1e-6


def test_co_simulation_lands_exactly_on_odd_communication_points(osc_fmu, tmp_path):
    slave, messages, md = open_fmu(osc_fmu, tmp_path, "cs")
    try:
        slave.setReal([vr_of(md, "_rtol"), vr_of(md, "_atol")], [1e-10, 1e-12])
        initialized(slave)
        t, h = 0.0, 0.0137
        vr_q = vr_of(md, "spring.q")
        for _ in range(150):
            slave.doStep(currentCommunicationPoint=t, communicationStepSize=h)
            target = t + h
            assert slave.getRealStatus(fmi2LastSuccessfulTime) == target
            t = target
        q, _ = oscillator_exact(t)
        assert abs(slave.getReal([vr_q])[0] - q) < 1e-8
        # a small _max_step forces many internal steps; still exact
        slave.setReal([vr_of(md, "_max_step")], [1e-3])
        n0 = slave.getInteger([vr_of(md, "_n_steps")])[0]
        slave.doStep(currentCommunicationPoint=t, communicationStepSize=0.0371)
        assert slave.getRealStatus(fmi2LastSuccessfulTime) == t + 0.0371
        assert slave.getInteger([vr_of(md, "_n_steps")])[0] - n0 >= 37
        q, _ = oscillator_exact(t + 0.0371)
        assert abs(slave.getReal([vr_q])[0] - q) < 1e-8
        assert not [m for m in messages if m[0] >= fmi2Error]
    finally:
        slave.terminate()
        slave.freeInstance()


STIFF = {"mass.I": 1e-4, "spring.C": 1.0, "damper.R": 1.0}


def test_stiff_solver_option(osc_fmu):
    results = {}
    for solver in (0, 1):
        r = simulate_fmu(str(osc_fmu), fmi_type="CoSimulation", stop_time=5.0,
                         output_interval=0.05, output=["position", "_n_steps"],
                         start_values={**STIFF, "_solver": solver, "_rtol": 1e-8, "_atol": 1e-10})
        q, _ = oscillator_exact(r["time"], m=1e-4, c=1.0, k=1.0)
        assert np.max(np.abs(r["position"] - q)) < 1e-6, f"solver {solver}"
        results[solver] = int(r["_n_steps"][-1])
    # Dormand-Prince is limited by stability (|h lambda| < 3.3 with lambda = -9999)
    assert results[0] > 10000
    assert results[1] * 20 < results[0], results


def test_rosenbrock_on_non_stiff_and_mass_matrix_models(osc_fmu, two_body_fmu):
    r = simulate_fmu(str(osc_fmu), fmi_type="CoSimulation", stop_time=5.0, output_interval=0.0137,
                     output=["position"], start_values={**TIGHT_CS, "_solver": 1})
    q, _ = oscillator_exact(r["time"])
    assert np.max(np.abs(r["position"] - q)) < 1e-7
    r = simulate_fmu(str(two_body_fmu), fmi_type="CoSimulation", stop_time=4.0,
                     output_interval=0.1, output=["x2"], start_values={**TIGHT_CS, "_solver": 1})
    assert np.max(np.abs(r["x2"] - two_body_exact(r["time"]))) < 1e-7


def test_rosenbrock_is_fourth_order(osc_fmu, tmp_path):
    """With the internal step fixed by _max_step and loose tolerances, the error
    of RODAS4 falls by about 2^4 when the step is halved."""
    errors = []
    for h in (0.04, 0.02, 0.01):
        slave, _, md = open_fmu(osc_fmu, tmp_path, "cs")
        try:
            slave.setReal([vr_of(md, n) for n in ("_rtol", "_atol", "_max_step")], [1.0, 1.0, h])
            slave.setInteger([vr_of(md, "_solver")], [1])
            initialized(slave)
            t = 0.0
            for _ in range(25):
                slave.doStep(currentCommunicationPoint=t, communicationStepSize=0.08)
                t += 0.08
            q, _ = oscillator_exact(t)
            errors.append(abs(slave.getReal([vr_of(md, "spring.q")])[0] - q))
        finally:
            slave.terminate()
            slave.freeInstance()
    orders = [math.log2(errors[i] / errors[i + 1]) for i in range(2)]
    assert all(3.5 < p < 4.7 for p in orders), (errors, orders)


# ---------------------------------------------------------------------------
# errors
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["cs", "me"])
def test_wrong_guid_fails_to_instantiate(osc_fmu, tmp_path, kind):
    with pytest.raises(Exception, match="instantiate"):
        fmu, messages, _ = open_fmu(osc_fmu, tmp_path, kind, guid="{00000000-0000-0000-0000-000000000000}")


def test_wrong_guid_is_logged(osc_fmu, tmp_path):
    md = read_model_description(str(osc_fmu))
    unzip = extract(str(osc_fmu), unzipdir=str(tmp_path / "u"))
    slave = FMU2Slave(guid="{bad}", unzipDirectory=unzip,
                      modelIdentifier=md.coSimulation.modelIdentifier, instanceName="inst")
    cb, messages = capturing_callbacks()
    with pytest.raises(Exception):
        slave.instantiate(callbacks=cb)
    assert any(status == fmi2Error and "GUID mismatch" in text and md.guid in text
               for status, _, text in messages), messages
    slave.freeLibrary()


def test_invalid_value_reference_is_an_error(osc_fmu, tmp_path):
    slave, messages, md = open_fmu(osc_fmu, tmp_path, "cs")
    try:
        initialized(slave)
        for call in (lambda: slave.getReal([9999]), lambda: slave.setReal([9999], [1.0]),
                     lambda: slave.getInteger([vr_of(md, "spring.q")]),
                     lambda: slave.getBoolean([0]), lambda: slave.getString([0]),
                     lambda: slave.setReal([vr_of(md, "position")], [1.0]),
                     lambda: slave.setReal([vr_of(md, "der(mass.p)")], [1.0]),
                     lambda: slave.setInteger([vr_of(md, "_solver")], [7]),
                     lambda: slave.setReal([vr_of(md, "_rtol")], [-1.0])):
            with pytest.raises(FMICallException) as info:
                call()
            assert info.value.status == fmi2Error
        assert any("9999" in text for _, _, text in messages)
        assert all(status == fmi2Error for status, _, _ in messages)
        # argument errors leave the instance usable
        slave.doStep(currentCommunicationPoint=0.0, communicationStepSize=0.1)
        q, _ = oscillator_exact(0.1)
        assert abs(slave.getReal([vr_of(md, "position")])[0] - q) < 1e-6
    finally:
        slave.terminate()
        slave.freeInstance()


def test_unsupported_cs_functions_are_honest_errors(osc_fmu, tmp_path):
    slave, messages, md = open_fmu(osc_fmu, tmp_path, "cs")
    try:
        initialized(slave)
        vr = (ctypes.c_uint * 1)(vr_of(md, "F"))
        order = (ctypes.c_int * 1)(1)
        value = (ctypes.c_double * 1)(0.0)
        lib = slave.dll
        assert lib.fmi2SetRealInputDerivatives(slave.component, vr, 1, order, value) == fmi2Error
        assert lib.fmi2GetRealOutputDerivatives(slave.component, vr, 1, order, value) == fmi2Error
        assert lib.fmi2CancelStep(slave.component) == fmi2Error
        assert any("not supported" in text for _, _, text in messages)
    finally:
        slave.terminate()
        slave.freeInstance()


SINGULAR_SCRIPT = textwrap.dedent(r"""
    import json, sys
    import fmpy
    from fmpy import extract, read_model_description
    from fmpy.fmi1 import FMICallException
    from fmpy.fmi2 import (FMU2Model, FMU2Slave, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE,
                           fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE)
    path, unzip_root, param, value = sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4])
    md = read_model_description(path)
    vr = {v.name: v.valueReference for v in md.modelVariables}
    messages = []
    def logger(env, name, status, category, message):
        messages.append(message.decode())
    cb = fmi2CallbackFunctions()
    cb.logger = fmi2CallbackLoggerTYPE(logger)
    cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(fmpy.calloc)
    cb.freeMemory = fmi2CallbackFreeMemoryTYPE(fmpy.free)
    out = {}
    def status_of(call):
        try:
            call()
            return 0
        except FMICallException as e:
            return e.status

    # Model Exchange: change the parameter in Event Mode, then ask for derivatives
    me = FMU2Model(guid=md.guid, unzipDirectory=extract(path, unzipdir=unzip_root + "/me"),
                   modelIdentifier=md.modelExchange.modelIdentifier, instanceName="me")
    me.instantiate(callbacks=cb)
    me.setupExperiment(startTime=0.0)
    me.enterInitializationMode(); me.exitInitializationMode()
    me.setReal([vr[param]], [value])
    out["me_derivatives"] = status_of(lambda: me.getReal([vr["der(" + md.modelVariables[0].name + ")"]]))
    import ctypes
    dx = (ctypes.c_double * 8)()
    nx = len([v for v in md.modelVariables if v.derivative is not None])
    out["me_getDerivatives"] = status_of(lambda: me.fmi2GetDerivatives(me.component, dx, nx))
    me.freeInstance()

    # Co-Simulation: one good step, change the parameter, step again, recover via FMU state
    cs = FMU2Slave(guid=md.guid, unzipDirectory=extract(path, unzipdir=unzip_root + "/cs"),
                   modelIdentifier=md.coSimulation.modelIdentifier, instanceName="cs")
    cs.instantiate(callbacks=cb)
    cs.setupExperiment(startTime=0.0)
    cs.enterInitializationMode(); cs.exitInitializationMode()
    out["cs_first"] = status_of(lambda: cs.doStep(0.0, 0.1))
    good = cs.getFMUstate()
    default = cs.getReal([vr[param]])[0]
    cs.setReal([vr[param]], [value])
    out["cs_bad"] = status_of(lambda: cs.doStep(0.1, 0.1))
    cs.setFMUstate(good)
    out["cs_restored_value"] = cs.getReal([vr[param]])[0] == default
    out["cs_after_restore"] = status_of(lambda: cs.doStep(0.1, 0.1))
    cs.freeFMUstate(good)
    cs.terminate(); cs.freeInstance()
    out["messages"] = messages
    print(json.dumps(out))
""")


@pytest.mark.parametrize("model,param,value,text", [
    ("two_body", "m1", 0.0, "singular"),
    ("oscillator", "spring.C", 0.0, "non-finite"),
])
def test_singular_mass_matrix_or_nan_is_fmi2error_not_a_crash(osc_fmu, two_body_fmu, tmp_path,
                                                              model, param, value, text):
    path = two_body_fmu if model == "two_body" else osc_fmu
    proc = subprocess.run([sys.executable, "-c", SINGULAR_SCRIPT, str(path), str(tmp_path),
                           param, str(value)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["me_derivatives"] == fmi2Error
    assert out["me_getDerivatives"] == fmi2Error
    assert out["cs_first"] == 0
    assert out["cs_bad"] == fmi2Error
    assert out["cs_restored_value"] is True
    assert out["cs_after_restore"] == 0
    assert any(text in m for m in out["messages"]), out["messages"]


# ---------------------------------------------------------------------------
# FMU state, directional derivatives
# ---------------------------------------------------------------------------

def test_fmu_state_round_trips(osc_fmu, tmp_path):
    slave, messages, md = open_fmu(osc_fmu, tmp_path, "cs")
    vr_y, vr_x = vr_of(md, "position"), [vr_of(md, "mass.p"), vr_of(md, "spring.q")]
    try:
        initialized(slave)
        t = 0.0
        for _ in range(10):
            slave.doStep(t, 0.0137)
            t += 0.0137
        state = slave.getFMUstate()
        blob = slave.serializeFMUstate(state)
        t_saved = t

        def run(t):
            ys = []
            for _ in range(20):
                slave.doStep(t, 0.0137)
                t += 0.0137
                ys.append(slave.getReal([vr_y] + vr_x))
            return np.array(ys)

        first = run(t)
        slave.setFMUstate(state)
        assert slave.getRealStatus(fmi2LastSuccessfulTime) == t_saved
        second = run(t_saved)
        assert np.array_equal(first, second)
        restored = slave.deSerializeFMUstate(blob)
        slave.setFMUstate(restored)
        third = run(t_saved)
        assert np.array_equal(first, third)
        # getFMUstate into an existing state object overwrites it
        slave.fmi2GetFMUstate(slave.component, ctypes.byref(restored))
        slave.freeFMUstate(restored)
        slave.freeFMUstate(state)
        with pytest.raises(FMICallException):
            slave.deSerializeFMUstate(b"\x00" * len(blob))
        with pytest.raises(FMICallException):
            slave.deSerializeFMUstate(blob[:-8])
    finally:
        slave.terminate()
        slave.freeInstance()


def test_model_exchange_state_and_continuous_states(osc_fmu, tmp_path):
    model, messages, md = open_fmu(osc_fmu, tmp_path, "me")
    try:
        initialized(model)
        model.enterContinuousTimeMode()
        x = (ctypes.c_double * 2)()
        model.getContinuousStates(x, 2)
        assert list(x) == [0.0, 1.0]
        state = model.getFMUstate()
        model.setContinuousStates((ctypes.c_double * 2)(3.0, 4.0), 2)
        model.setTime(0.5)
        dx = (ctypes.c_double * 2)()
        model.getDerivatives(dx, 2)
        assert list(dx) == pytest.approx([-4.0 / 0.1 - 0.5 * 3.0, 3.0])
        model.setFMUstate(state)
        model.getContinuousStates(x, 2)
        assert list(x) == [0.0, 1.0]
        nominal = (ctypes.c_double * 2)()
        model.getNominalsOfContinuousStates(nominal, 2)
        assert list(nominal) == [1.0, 1.0]
        model.freeFMUstate(state)
        enter, terminate = model.completedIntegratorStep()
        assert not enter and not terminate
        model.enterEventMode()
        info = model.newDiscreteStates()
        assert not any(info[:5])
    finally:
        model.terminate()
        model.freeInstance()


def test_directional_derivatives_come_from_bg_jacobian(two_body_fmu, osc_fmu, tmp_path):
    model, _, md = open_fmu(osc_fmu, tmp_path, "me")
    try:
        initialized(model)
        ders = [vr_of(md, "der(mass.p)"), vr_of(md, "der(spring.q)")]
        states = [vr_of(md, "mass.p"), vr_of(md, "spring.q")]
        assert model.getDirectionalDerivative(ders, states[:1], [1.0]) == pytest.approx([-0.5, 1.0])
        assert model.getDirectionalDerivative(ders, states[1:], [1.0]) == pytest.approx([-10.0, 0.0])
        assert model.getDirectionalDerivative(ders, [vr_of(md, "F")], [2.0]) == pytest.approx([2.0, 0.0])
        assert model.getDirectionalDerivative([vr_of(md, "position")], states, [1.0, 1.0]) == pytest.approx([1.0])
        with pytest.raises(FMICallException):
            model.getDirectionalDerivative(ders, [vr_of(md, "mass.I")], [1.0])
    finally:
        model.terminate()
        model.freeInstance()
    # mass-matrix model: compare with finite differences of fmi2GetDerivatives
    model, _, md = open_fmu(two_body_fmu, tmp_path, "me")
    try:
        initialized(model)
        model.enterContinuousTimeMode()
        names = [v.name for v in md.modelVariables if v.derivative is not None]
        ders = [vr_of(md, n) for n in names]
        states = [vr_of(md, n[4:-1]) for n in names]
        x0 = np.array([0.1, 0.2, 0.3, -0.1])
        model.setContinuousStates((ctypes.c_double * 4)(*x0), 4)
        jac = np.array([model.getDirectionalDerivative(ders, [s], [1.0]) for s in states]).T
        fd = np.zeros((4, 4))
        for j in range(4):
            xp, xm = x0.copy(), x0.copy()
            xp[j] += 1e-6
            xm[j] -= 1e-6
            dp, dm = (ctypes.c_double * 4)(), (ctypes.c_double * 4)()
            model.setContinuousStates((ctypes.c_double * 4)(*xp), 4)
            model.getDerivatives(dp, 4)
            model.setContinuousStates((ctypes.c_double * 4)(*xm), 4)
            model.getDerivatives(dm, 4)
            fd[:, j] = (np.array(dp) - np.array(dm)) / 2e-6
        assert np.allclose(jac, fd, atol=1e-7)
    finally:
        model.terminate()
        model.freeInstance()


# ---------------------------------------------------------------------------
# rebuilding from sources/ and a second importer
# ---------------------------------------------------------------------------

def _rebuild_with_gcc(unzip: Path) -> None:
    md = read_model_description(str(unzip))
    files = md.buildConfigurations[0].sourceFileSets[0].sourceFiles
    ident = md.coSimulation.modelIdentifier
    target = unzip / "binaries" / "linux64" / f"{ident}.so"
    target.unlink()
    subprocess.run(["gcc", "-shared", "-fPIC", "-O2", "-I", str(unzip / "sources"),
                    "-I", str(fmi_headers_dir()), *[str(unzip / "sources" / f) for f in files],
                    "-o", str(target), "-lm"], check=True, capture_output=True, text=True)
    assert target.is_file()


def _reference_runs(fmu):
    me = simulate_fmu(str(fmu), fmi_type="ModelExchange", stop_time=3.0, relative_tolerance=1e-10,
                      output_interval=0.01, output=["position"], input=step_input())
    cs = simulate_fmu(str(fmu), fmi_type="CoSimulation", stop_time=3.0, output_interval=0.0137,
                      output=["position"], input=step_input(), start_values=TIGHT_CS)
    return me["position"], cs["position"]


def test_rebuild_from_sources_gives_identical_results(osc_fmu, tmp_path):
    reference = _reference_runs(osc_fmu)
    unzip = Path(extract(str(osc_fmu), unzipdir=str(tmp_path / "gcc")))
    _rebuild_with_gcc(unzip)
    rebuilt = _reference_runs(unzip)
    for a, b in zip(reference, rebuilt):
        assert np.array_equal(a, b)


def test_rebuild_with_fmpy_cmake_build(osc_fmu, tmp_path):
    if shutil.which("cmake") is None:
        pytest.skip("cmake is not installed (fmpy.build.build_platform_binary needs it)")
    from fmpy.build import build_platform_binary

    reference = _reference_runs(osc_fmu)
    unzip = Path(extract(str(osc_fmu), unzipdir=str(tmp_path / "cmake")))
    shutil.rmtree(unzip / "binaries")
    (tmp_path / "build").mkdir()
    build_platform_binary(unzip, build_dir=tmp_path / "build")
    assert (unzip / "binaries" / "linux64" / "oscillator.so").is_file()
    rebuilt = _reference_runs(unzip)
    for a, b in zip(reference, rebuilt):  # cmake's Release flags may differ from -O2
        assert np.max(np.abs(a - b)) < 1e-9


COSIM_SCRIPT = textwrap.dedent(r"""
    import json, sys
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimSlave import CosimLocalSlave
    from libcosimpy.CosimObserver import CosimObserver
    from libcosimpy.CosimEnums import CosimVariableType
    fmu, step_ns, steps, out_path = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
    settings = json.loads(sys.argv[5])
    ex = CosimExecution.from_step_size(step_size=step_ns)
    idx = ex.add_local_slave(local_slave=CosimLocalSlave(fmu_path=fmu, instance_name="osc"))
    refs = {v.name.decode(): v.reference for v in ex.slave_variables(idx)}
    for name, value in settings["real"].items():
        ex.real_initial_value(idx, refs[name], value)
    for name, value in settings["integer"].items():
        ex.integer_initial_value(idx, refs[name], value)
    obs = CosimObserver.create_time_series()
    ex.add_observer(observer=obs)
    obs.start_time_series(idx, value_reference=refs["position"], variable_type=CosimVariableType.REAL)
    ok = ex.step(step_count=steps)
    t, _, y = obs.time_series_real_samples(idx, refs["position"], from_step=0, sample_count=steps + 1)
    with open(out_path, "w") as f:
        json.dump({"ok": ok, "t": [ti * 1e-9 for ti in t], "y": list(y)}, f)
""")


@pytest.mark.parametrize("solver", [0, 1])
def test_libcosimpy_agrees_with_fmpy_co_simulation(osc_fmu, tmp_path, solver):
    pytest.importorskip("libcosimpy", reason="libcosimpy (pip install libcosimpy) is not installed")
    steps, h = 120, 0.0137
    settings = {"real": TIGHT_CS, "integer": {"_solver": solver}}
    out = tmp_path / "cosim.json"
    proc = subprocess.run([sys.executable, "-c", COSIM_SCRIPT, str(osc_fmu), str(13_700_000),
                           str(steps), str(out), json.dumps(settings)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(out.read_text())
    assert res["ok"]
    t, y = np.array(res["t"]), np.array(res["y"])
    assert len(t) >= steps and np.allclose(np.diff(t), h, atol=1e-12)
    r = simulate_fmu(str(osc_fmu), fmi_type="CoSimulation", stop_time=steps * h,
                     output_interval=h, output=["position"],
                     start_values={**TIGHT_CS, "_solver": solver})
    n = min(len(t), len(r))
    assert np.allclose(r["time"][:n], t[:n], atol=1e-12)
    assert np.max(np.abs(r["position"][:n] - y[:n])) < 1e-8
    q, _ = oscillator_exact(t)
    assert np.max(np.abs(y - q)) < 1e-7


# ---------------------------------------------------------------------------
# build_fmu behaviour
# ---------------------------------------------------------------------------

def test_build_refuses_to_overwrite_and_prints_nothing(tmp_path, capsys):
    out = tmp_path / "existing.fmu"
    out.write_text("not an FMU")
    with pytest.raises(ExportError, match="already exists"):
        build_fmu(source("oscillator.c"), oscillator_description(), out)
    assert out.read_text() == "not an FMU"
    messages = []
    build_fmu(source("oscillator.c"), oscillator_description(), out, overwrite=True,
              progress=messages.append)
    assert zipfile.is_zipfile(out)
    assert any("compiling" in m for m in messages)
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err == ""


def test_build_reports_gcc_errors(tmp_path):
    with pytest.raises(ExportError) as info:
        build_fmu("#include \"bg_model.h\"\nint bg_derivatives(void) { return syntax error; }\n",
                  oscillator_description(), tmp_path / "bad.fmu")
    text = str(info.value)
    assert "compiling the FMU failed" in text and "error" in text
    assert not (tmp_path / "bad.fmu").exists()


def test_build_reports_missing_compiler(tmp_path):
    with pytest.raises(ExportError, match="not found"):
        build_fmu(source("oscillator.c"), oscillator_description(), tmp_path / "x.fmu",
                  compiler="no-such-compiler-bondgraph")


def test_build_detects_description_mismatch(tmp_path):
    desc = oscillator_description(states=[FmuState("mass.p"), FmuState("spring.x", start=1.0)])
    with pytest.raises(ExportError) as info:
        build_fmu(source("oscillator.c"), desc, tmp_path / "x.fmu")
    assert "spring.x" in str(info.value) and "spring.q" in str(info.value)
    desc = oscillator_description(parameters=[FmuParameter("mass.I", start=1.0)])
    with pytest.raises(ExportError, match="bg_np = 3"):
        build_fmu(source("oscillator.c"), desc, tmp_path / "x.fmu")


def test_description_errors_are_collected():
    desc = oscillator_description(
        states=[FmuState("a"), FmuState("a", start=float("nan"))],
        inputs=[FmuInput("_solver")],
        derivative_dependencies=[FmuDependency([5])],
    )
    with pytest.raises(ExportError) as info:
        render_model_description(dataclasses_replace(desc, guid="{x}"))
    assert len(info.value.diagnostics) >= 4
    with pytest.raises(ExportError, match="FMI type"):
        build_fmu(source("oscillator.c"), oscillator_description(), "/tmp/never.fmu",
                  fmi_type="Scheduled")


def dataclasses_replace(obj, **kw):
    import dataclasses

    return dataclasses.replace(obj, **kw)


def test_start_values_from_the_description_are_compiled_in(tmp_path):
    desc = oscillator_description(
        states=[FmuState("mass.p", "N.s", 0.0), FmuState("spring.q", "m", 0.5)],
        parameters=[FmuParameter("mass.I", "kg", 2.0), FmuParameter("spring.C", "m/N", 0.1),
                    FmuParameter("damper.R", "N.s/m", 0.5)])
    path = build_fmu(source("oscillator.c"), desc, tmp_path / "osc2.fmu")
    r = simulate_fmu(str(path), fmi_type="CoSimulation", stop_time=2.0, output_interval=0.01,
                     output=["position"], start_values=TIGHT_CS, apply_default_start_values=False)
    q, _ = oscillator_exact(r["time"], m=2.0, q0=0.5)
    assert np.max(np.abs(r["position"] - q)) < 1e-7


def test_units_parse():
    assert parse_unit("N.m.s") == ({"kg": 1, "m": 2, "s": -1}, 1.0)
    assert parse_unit("m/s2") == ({"m": 1, "s": -2}, 1.0)
    assert parse_unit("mm") == ({"m": 1}, pytest.approx(1e-3))
    assert parse_unit("rad/s") == ({"s": -1, "rad": 1}, 1.0)
    assert parse_unit("furlong") is None


hypothesis = pytest.importorskip("hypothesis")
from hypothesis import given, settings, strategies as st  # noqa: E402


@settings(max_examples=150, deadline=None)
@given(names=st.lists(st.text(min_size=0, max_size=12), min_size=1, max_size=4),
       units=st.lists(st.text(max_size=8), min_size=1, max_size=4),
       start=st.floats(allow_nan=True, allow_infinity=True))
def test_random_descriptions_raise_only_export_errors(names, units, start):
    states = [FmuState(n, u, start) for n, u in zip(names, units * 4)]
    desc = FmuDescription(model_name=names[0] or "m", states=states, guid="{g}",
                          outputs=[FmuOutput("y", units[0])])
    try:
        xml = render_model_description(desc)
    except ExportError:
        return
    ET.fromstring(xml)  # well-formed
    for u in units:
        parse_unit(u)


def test_reset_debug_logging_and_interface_checks(osc_fmu, workdir, tmp_path):
    slave, messages, md = open_fmu(osc_fmu, tmp_path, "cs")
    try:
        slave.setDebugLogging(True, ["logCalls"])
        initialized(slave)
        slave.doStep(0.0, 0.5)
        assert any(cat == "logCalls" for _, cat, _ in messages)
        with pytest.raises(FMICallException):
            slave.setDebugLogging(True, ["noSuchCategory"])
        slave.reset()
        vr_q = vr_of(md, "spring.q")
        assert slave.getReal([vr_q]) == [1.0]
        initialized(slave)
        slave.doStep(0.0, 0.5)
        q, _ = oscillator_exact(0.5)
        assert abs(slave.getReal([vr_q])[0] - q) < 1e-6
        # doStep past the stop time of fmi2SetupExperiment is refused
        slave.reset()
        initialized(slave, stop=1.0)
        with pytest.raises(FMICallException):
            slave.doStep(0.0, 1.5)
    finally:
        slave.terminate()
        slave.freeInstance()
    me_only = build_fmu(source("oscillator.c"), oscillator_description(),
                        workdir / "osc_me_only.fmu", fmi_type="me")
    md = read_model_description(str(me_only))
    unzip = extract(str(me_only), unzipdir=str(tmp_path / "me_only"))
    slave = FMU2Slave(guid=md.guid, unzipDirectory=unzip,
                      modelIdentifier=md.modelExchange.modelIdentifier, instanceName="x")
    cb, messages = capturing_callbacks()
    with pytest.raises(Exception):
        slave.instantiate(callbacks=cb)
    assert any("does not support Co-Simulation" in text for _, _, text in messages)
    slave.freeLibrary()


# ---------------------------------------------------------------------------
# per-step cost: communication points computed as k*dt (issue 9)
# ---------------------------------------------------------------------------

def _stepped(fmu, md, times, dt, *, start_values):
    """Position after each fmi2DoStep(t0, dt), t0 in times, and the internal steps taken."""
    initialized(fmu)
    fmu.setInteger([vr_of(md, "_solver")], [start_values.pop("_solver")])
    fmu.setReal([vr_of(md, n) for n in start_values], list(start_values.values()))
    pos, out = vr_of(md, "position"), []
    for t0 in times:
        fmu.doStep(float(t0), dt)  # raises on an error
        out.append(fmu.getReal([pos])[0])
    return np.array(out), fmu.getInteger([vr_of(md, "_n_steps")])[0]


@pytest.mark.parametrize("solver", [0, 2])
def test_rounded_communication_points_keep_stepping_past(osc_fmu, tmp_path, solver):
    """An importer loop ``doStep(k*dt, dt)``: k*dt differs from the FMU time (k-1)*dt + dt by a rounding
    error at many k.  That is the same communication point: the FMU goes on stepping past the points
    (as with points that add up exactly) instead of restarting its step at each one.  Before the fix
    the k*dt loop took one or more internal steps per point.  Reference: the analytic oscillator."""
    dt, n = 1e-3, 3000
    naive = dt * np.arange(n)                                         # t0 = k*dt
    summed = np.concatenate([[0.0], np.cumsum(np.full(n - 1, dt))])   # t0 = t0' + dt, as the FMU adds
    assert np.count_nonzero(naive != summed) > n // 10   # the loop does round differently
    sv = {"_solver": solver, "_rtol": 1e-9, "_atol": 1e-12}
    runs = []
    for times in (naive, summed):
        fmu, _, md = open_fmu(osc_fmu, tmp_path)
        runs.append(_stepped(fmu, md, times, dt, start_values=dict(sv)))
        fmu.terminate()
        fmu.freeInstance()
    (x_naive, steps_naive), (x_summed, steps_summed) = runs
    exact, _ = oscillator_exact(naive + dt)
    assert steps_summed < n // 3
    assert steps_naive <= steps_summed + 2                  # seen: equal; before the fix >= n
    assert np.max(np.abs(x_naive - exact)) < 100 * 1e-9     # seen: as for the summed points
    assert np.max(np.abs(x_naive - x_summed)) < 1e-12       # the same integration, up to rounding of t


def test_sampled_controller_costs_no_wasted_evaluation(osc_fmu, tmp_path):
    """A controller in the importer: F = -kc * position, read after each fmi2DoStep and set before the
    next (1 ms), so the input changes at every point and every step ends on it.  DOP853's evaluation
    of f at the step's end (FSAL) would be for the old input: it is left to the next call, which
    evaluates f with the new one.  Evaluations = 12 per accepted step + 11 per rejected one + 1 (the
    first step's estimate) + 4 (the very first call steps past its point: 3 stages of dense output and
    its FSAL evaluation); before the change one more per communication step.  Reference: the exact
    solution with the force held over each step (oscillator_exact per interval), to 1e-8."""
    import re

    kc, dt, n = 5.0, 1e-3, 500
    fmu, messages, md = open_fmu(osc_fmu, tmp_path)
    initialized(fmu)
    fmu.setInteger([vr_of(md, "_solver")], [2])
    fmu.setReal([vr_of(md, "_rtol"), vr_of(md, "_atol")], [1e-10, 1e-12])
    pos, force = vr_of(md, "position"), vr_of(md, "F")
    q, v, err = 1.0, 0.0, 0.0
    for k in range(n):
        f = -kc * fmu.getReal([pos])[0]
        fmu.setReal([force], [f])
        fmu.doStep(k * dt, dt)
        qe, ve = oscillator_exact(dt, q0=q, v0=v, force=-kc * q)
        q, v = float(qe), float(ve)
        err = max(err, abs(fmu.getReal([pos])[0] - q))
    fmu.setDebugLogging(True, ["logCalls"])
    fmu.terminate()
    fmu.freeInstance()
    stats = next(m for _, _, m in reversed(messages) if "accepted steps" in m)
    acc, rej, evals = (int(x) for x in re.search(r"(\d+) accepted steps, (\d+) rejected, (\d+) evaluations",
                                                  stats).groups())
    assert acc >= n
    assert evals == 12 * acc + 11 * rej + 1 + 4, stats   # before: n - 1 more
    assert err < 1e-8                                 # seen: below 1e-12
