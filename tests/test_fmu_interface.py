"""The FMU's interface: only the model's own outputs are ``causality="output"``.

``export_fmu`` (default ``outputs="model"``) declares the top-level ``output``
lines of a ``.bg`` model as the FMU's outputs and the outputs of its component
instances (names with a dot before any index: ``motor.i``) as
``causality="local"``, ``variability="continuous"``: not for connections and
not recorded by FMPy by default, but readable with ``fmi2GetReal`` and
recordable by name.  ``outputs="all"`` (``export-fmu --outputs all``) gives the
old interface; a model with no output of its own keeps every output.

Model: ``robots/dc_motor.bg`` (4 states; outputs ``i``, ``omega_m``,
``omega_load`` of its own and the same three of the ``motor`` instance).

Oracles and tolerances
----------------------
* The locals' values: at every recorded point of an FMPy run (Model Exchange
  with CVode, Co-Simulation with the embedded solver) the FMU's recorded
  states are fed to the NumPy backend's ``outputs(t, x, u, p)`` of the same
  system (independent code: NumPy, not the FMU's C); the FMU's recorded
  outputs and locals must equal it to 1e-12 of each signal's peak (the same
  formulas in another arithmetic; seen below 1e-15).
* The locals' trajectories against the C backend's ``simulate`` (DOP853,
  rtol 1e-11) of the same system at the same times: 1e-8 of each signal's
  peak with the embedded solver at ``_rtol`` 1e-10 (the tolerance of
  tests/test_fmu_export.py for the same run).
* Structure: FMI 2.0 (section 2.2.8, ``ModelStructure``) asks that
  ``Outputs`` list every ``causality="output"`` variable and nothing else,
  and that ``InitialUnknowns`` (ascending indices) hold outputs, derivatives
  and calculated parameters but no local; checked on the XML and by
  ``fmpy.validation``.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import numpy as np
import pytest

fmpy = pytest.importorskip("fmpy")
from fmpy import read_model_description, simulate_fmu  # noqa: E402
from fmpy.validation import validate_fmu, validate_model_description  # noqa: E402

from bondgraph.equations import compile_model  # noqa: E402
from bondgraph.errors import ExportError  # noqa: E402
from bondgraph.export import export_fmu  # noqa: E402
from bondgraph.export.description import (  # noqa: E402
    FmuDependency,
    FmuDescription,
    FmuOutput,
    FmuState,
    render_model_description,
)
from bondgraph.export.system import fmu_description, output_causalities  # noqa: E402
from bondgraph.lang import load_model  # noqa: E402
from bondgraph.simulate import SolverOptions, compile_backend, simulate  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
PACKAGE_PARENT = Path(__import__("bondgraph").__file__).resolve().parents[1]
MOTOR = REPO / "robots" / "dc_motor.bg"
OWN = ["i", "omega_m", "omega_load"]
COMPONENT = ["motor.i", "motor.omega_m", "motor.omega_load"]
U_STEP, STOP, STEP = 12.0, 0.05, 1e-4
SAME_FORMULA_TOL = 1e-12  # FMU outputs vs the NumPy backend at the FMU's own states
TRAJECTORY_TOL = 1e-8  # CS at _rtol 1e-10 vs simulate(DOP853, rtol 1e-11)

needs_gcc = pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc is needed to build FMUs")


@pytest.fixture(scope="module")
def motor_system():
    return compile_model(load_model(MOTOR))


@pytest.fixture(scope="module")
def motor_fmu(motor_system, tmp_path_factory):
    if shutil.which("gcc") is None:
        pytest.skip("gcc is needed to build FMUs")
    return export_fmu(motor_system, tmp_path_factory.mktemp("interface") / "motor.fmu")


def _root(path) -> ET.Element:
    return ET.fromstring(zipfile.ZipFile(path).read("modelDescription.xml"))


def _structure(root: ET.Element):
    """(variables in order, Outputs indices, InitialUnknowns indices) of a modelDescription."""
    variables = list(root.iter("ScalarVariable"))
    outs = [int(u.get("index")) for u in root.findall("ModelStructure/Outputs/Unknown")]
    init = [int(u.get("index")) for u in root.findall("ModelStructure/InitialUnknowns/Unknown")]
    return variables, outs, init


def _check_structure(root: ET.Element, expected_outputs: list[str]) -> None:
    variables, outs, init = _structure(root)
    declared = [k + 1 for k, v in enumerate(variables) if v.get("causality") == "output"]
    assert [variables[k - 1].get("name") for k in declared] == expected_outputs
    assert outs == declared  # every output, nothing else, in index order
    assert init == sorted(init)
    locals_ = {k + 1 for k, v in enumerate(variables) if v.get("causality") == "local"
               and v.find("Real") is not None and v.find("Real").get("derivative") is None}
    assert not locals_ & set(init)
    assert set(declared) <= set(init)


# ---------------------------------------------------------------------------
# the description (no compiler)
# ---------------------------------------------------------------------------

def test_output_causalities_of_a_model_with_components(motor_system):
    assert motor_system.output_names == COMPONENT + OWN
    assert output_causalities(motor_system) == ["local"] * 3 + ["output"] * 3
    assert output_causalities(motor_system, "all") == ["output"] * 6
    with pytest.raises(ExportError, match="unknown outputs choice 'some'"):
        output_causalities(motor_system, "some")


def test_description_keeps_units_and_descriptions_of_the_locals(motor_system):
    model = fmu_description(motor_system)
    every = fmu_description(motor_system, outputs="all")
    assert [(v.name, v.causality) for v in model.outputs] == \
        [(n, "local") for n in COMPONENT] + [(n, "output") for n in OWN]
    assert [(v.name, v.unit, v.description) for v in model.outputs] == \
        [(v.name, v.unit, v.description) for v in every.outputs]
    assert {v.name: v.unit for v in model.outputs}["motor.omega_m"] == "rad/s"


def test_model_structure_lists_only_the_outputs_with_interleaved_locals(tmp_path):
    """Locals between outputs in the value references: Outputs and InitialUnknowns skip them,
    FMPy's validation (model structure included) finds nothing."""
    desc = FmuDescription(
        model_name="mix", guid="{00000000-0000-0000-0000-000000000001}",
        states=[FmuState("x", "m", 1.0), FmuState("v", "m/s")],
        outputs=[FmuOutput("c.a", "m", "a local", causality="local"), FmuOutput("y", "m", "own"),
                 FmuOutput("c.b", causality="local"), FmuOutput("z", "m/s")],
        derivative_dependencies=[FmuDependency(states=[1]), FmuDependency(states=[0])],
        output_dependencies=[FmuDependency(states=[0]), FmuDependency(states=[0]),
                             FmuDependency(states=[1]), FmuDependency(states=[1])])
    xml = render_model_description(desc)
    root = ET.fromstring(xml)
    _check_structure(root, ["y", "z"])
    var = {v.get("name"): v for v in root.iter("ScalarVariable")}
    assert var["c.a"].get("causality") == "local" and var["c.a"].get("variability") == "continuous"
    assert var["c.a"].get("description") == "a local" and var["c.a"].find("Real").get("unit") == "m"
    file = tmp_path / "modelDescription.xml"
    file.write_text(xml, encoding="utf-8")
    md = read_model_description(str(file), validate=False)
    assert validate_model_description(md, validate_model_structure=True) == []
    assert [u.variable.name for u in md.outputs] == ["y", "z"]
    # every output a local: no Outputs element at all, still valid
    desc.outputs = [FmuOutput(v.name, v.unit, causality="local") for v in desc.outputs]
    root = ET.fromstring(render_model_description(desc))
    assert root.find("ModelStructure/Outputs") is None
    _check_structure(root, [])


def test_a_bad_causality_is_refused():
    desc = FmuDescription(model_name="bad", guid="{x}", outputs=[FmuOutput("y", causality="input")])
    with pytest.raises(ExportError) as info:
        render_model_description(desc)
    assert "output 'y' has causality 'input'" in "\n".join(map(str, info.value.diagnostics))


# ---------------------------------------------------------------------------
# the FMU
# ---------------------------------------------------------------------------

@needs_gcc
def test_fmu_outputs_are_the_models_own(motor_fmu):
    """Fails on the original code, which declared all six as outputs."""
    assert validate_fmu(str(motor_fmu)) == []
    root = _root(motor_fmu)
    _check_structure(root, OWN)
    md = read_model_description(str(motor_fmu))
    var = {v.name: v for v in md.modelVariables}
    for name in COMPONENT:
        assert var[name].causality == "local" and var[name].variability == "continuous"
    assert var["motor.i"].unit == "A" and var["motor.omega_load"].unit == "rad/s"
    assert var["i"].description == "armature current"
    # FMPy records the model's own outputs by default
    res = simulate_fmu(str(motor_fmu), fmi_type="CoSimulation", stop_time=0.01, output_interval=1e-3)
    assert list(res.dtype.names) == ["time"] + OWN


def _fmu_runs(system, path):
    names = system.state_names + system.output_names
    me = simulate_fmu(str(path), fmi_type="ModelExchange", stop_time=STOP, output_interval=STEP,
                      relative_tolerance=1e-8, start_values={"U": U_STEP}, output=names)
    cs = simulate_fmu(str(path), fmi_type="CoSimulation", stop_time=STOP, output_interval=STEP,
                      start_values={"U": U_STEP, "_rtol": 1e-10, "_atol": 1e-12}, output=names)
    return me, cs


@needs_gcc
def test_locals_read_through_fmpy_equal_the_backends_outputs(motor_system, motor_fmu):
    system = motor_system
    me, cs = _fmu_runs(system, motor_fmu)
    numpy_model = compile_backend(system, "numpy")
    p = np.array([v for _n, _s, v, _u in system.parameters], dtype=float)
    u = np.array([U_STEP])
    for res in (me, cs):
        assert set(COMPONENT) <= set(res.dtype.names)
        x = np.column_stack([res[n] for n in system.state_names])
        y = np.column_stack([res[n] for n in system.output_names])
        want = np.array([numpy_model.outputs(t, xk, u, p) for t, xk in zip(res["time"], x)])
        scale = np.maximum(np.max(np.abs(want), axis=0), 1e-300)
        assert np.max(np.abs(y - want) / scale) < SAME_FORMULA_TOL
        assert np.max(np.abs(want[:, 0])) > 1.0  # motor.i moves: the check is not vacuous
    ref = simulate(system, STOP, step=STEP, inputs={"U": U_STEP},
                   options=SolverOptions(method="DOP853", rtol=1e-11, atol=1e-13), backend="c")
    n = len(ref.time)
    assert len(cs) >= n and np.allclose(cs["time"][:n], ref.time, rtol=0, atol=1e-12)
    for name in COMPONENT + OWN:
        peak = np.max(np.abs(ref[name]))
        assert np.max(np.abs(cs[name][:n] - ref[name])) < TRAJECTORY_TOL * peak, name


@needs_gcc
def test_outputs_all_restores_every_output(motor_system, tmp_path):
    path = export_fmu(motor_system, tmp_path / "all.fmu", fmi_type="cs", outputs="all")
    assert validate_fmu(str(path)) == []
    _check_structure(_root(path), motor_system.output_names)


@needs_gcc
def test_a_model_without_outputs_of_its_own_keeps_every_output(tmp_path):
    """The decision for this case (docs/fmu.md, "Outputs and locals"): with no top-level
    output the FMU would have nothing to connect, so the components' outputs stay outputs."""
    library = (REPO / "library" / "dc_motor.bg").as_posix()
    bg = tmp_path / "bare.bg"
    bg.write_text(f'import "{library}"\n\n'
                  'model Bare "a DC motor and its load, no output of its own" {\n'
                  '    input U [V] = 0 V "armature voltage"\n'
                  '    param J = 0.01 kg*m^2 "load inertia"\n'
                  '    DCMotor motor(U = U)\n'
                  '    I Jl = J\n'
                  '    motor.load -> Jl\n'
                  '}\n', encoding="utf-8")
    system = compile_model(load_model(bg))
    assert system.output_names == COMPONENT
    path = export_fmu(system, tmp_path / "bare.fmu", fmi_type="cs")
    assert validate_fmu(str(path)) == []
    _check_structure(_root(path), COMPONENT)


def _run_cli(*args):
    env = dict(os.environ)
    env["PYTHONPATH"] = str(PACKAGE_PARENT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.pop("BONDGRAPH_DEBUG", None)
    return subprocess.run([sys.executable, "-m", "bondgraph", *map(str, args)], capture_output=True,
                          text=True, env=env, timeout=300)


@needs_gcc
def test_cli_outputs_option(motor_system, tmp_path):
    """``--outputs all`` gives the old list (fails on the original code: no such option); a bad
    choice is a usage error before anything is built.  (The default is the API's, tested above.)"""
    out = tmp_path / "motor_all.fmu"
    p = _run_cli("export-fmu", MOTOR, "-o", out, "--fmi-type", "cs", "--outputs", "all")
    assert p.returncode == 0, p.stderr
    assert validate_fmu(str(out)) == []
    _check_structure(_root(out), motor_system.output_names)
    p = _run_cli("export-fmu", MOTOR, "-o", tmp_path / "bad.fmu", "--outputs", "some")
    assert p.returncode == 2 and "Traceback" not in p.stderr and "--outputs" in p.stderr
    assert not (tmp_path / "bad.fmu").exists()
