"""FMUs that importers run accurately with their own defaults (issue 8, item 7).

* ``DefaultExperiment``: ``robots/dc_motor.bg`` is exported once with
  ``stop_time=0.05``; its ``modelDescription.xml`` carries ``startTime`` 0,
  that ``stopTime``, ``stepSize`` = stop / 500 and ``tolerance`` 1e-8.  FMPy's
  ``simulate_fmu`` is then called with neither ``relative_tolerance`` nor
  ``stop_time`` (FMPy takes both from ``DefaultExperiment``:
  ``fmpy/simulation.py`` sets ``relative_tolerance = experiment.tolerance``
  when none is given, and falls back to 1e-5 in ``simulateME`` only without
  one), in Model Exchange (CVode) with U = 12 V.  Reference: ``bondgraph``'s
  own simulator (DOP853, rtol 1e-10, atol 1e-14).  Every output must agree to
  1e-5 of its largest magnitude (seen 1.6e-6; 3.4e-4 without a tolerance in
  the FMU, i.e. at FMPy's 1e-5).  Bad experiment values are one
  ``ExportError`` listing each.
* ``bondgraph equations`` marks the derived input ``der(u)`` (a C in parallel
  with an Se driven by an input u) as the time derivative of u supplied by
  the simulator, in text, LaTeX and JSON.
"""
from __future__ import annotations

import json
import shutil
import sys
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import numpy as np
import pytest

from bondgraph.cli import main as cli_main
from bondgraph.equations import compile_model
from bondgraph.errors import ExportError
from bondgraph.lang import load_model, load_model_text
from bondgraph.simulate import SolverOptions, simulate

REPO = Path(__file__).resolve().parents[1]
MOTOR = REPO / "robots" / "dc_motor.bg"
STOP, STEP, U = 0.05, 1e-4, 12.0
AGREEMENT = 1e-5  # relative to each output's largest magnitude (issue 8.7)

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_engine_robust import CAP_INPUT  # noqa: E402  C in parallel with Se src = u


@pytest.fixture(scope="module")
def motor_fmu(tmp_path_factory):
    pytest.importorskip("fmpy")
    if shutil.which("gcc") is None:
        pytest.skip("gcc is needed to build FMUs")
    from bondgraph.export import export_fmu

    system = compile_model(load_model(MOTOR))
    path = export_fmu(system, tmp_path_factory.mktemp("fmu_defaults") / "motor.fmu", stop_time=STOP)
    return system, path


def test_default_experiment_in_the_model_description(motor_fmu):
    _system, path = motor_fmu
    with zipfile.ZipFile(path) as zf:
        root = ET.fromstring(zf.read("modelDescription.xml"))
    (exp,) = root.findall("DefaultExperiment")
    assert float(exp.get("tolerance")) == 1e-8
    assert float(exp.get("startTime")) == 0.0
    assert float(exp.get("stopTime")) == STOP
    assert float(exp.get("stepSize")) == pytest.approx(STOP / 500, rel=1e-15)
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(path)) == []


def test_fmpy_model_exchange_with_its_own_defaults_matches_simulate(motor_fmu):
    from fmpy import simulate_fmu

    system, path = motor_fmu
    names = system.output_names
    inputs = np.array([(0.0, U), (STOP, U)], dtype=[("time", float), ("U", float)])
    # no relative_tolerance, no stop_time: both come from DefaultExperiment
    res = simulate_fmu(str(path), fmi_type="ModelExchange", output_interval=STEP,
                       input=inputs, output=names)
    ref = simulate(system, STOP, step=STEP, inputs={"U": U},
                   options=SolverOptions(method="DOP853", rtol=1e-10, atol=1e-14))
    assert len(res) == len(ref.time)
    assert np.allclose(res["time"], ref.time, rtol=0, atol=1e-12)
    errors = {n: np.max(np.abs(res[n] - ref[n])) / np.max(np.abs(ref[n])) for n in names}
    assert max(errors.values()) < AGREEMENT, errors


def test_invalid_default_experiment_is_one_error_listing_each():
    from bondgraph.export.system import default_experiment

    assert default_experiment().tolerance == 1e-8 and default_experiment().stop_time is None
    assert default_experiment(tolerance=None).tolerance is None
    assert default_experiment(stop_time=2.0).step_size == pytest.approx(2.0 / 500)
    with pytest.raises(ExportError) as exc:
        default_experiment(tolerance=2.0, stop_time=1.0, step_size=5.0)
    messages = [d.message for d in exc.value.diagnostics if d.message.startswith("default experiment:")]
    assert len(messages) == 2
    assert "tolerance" in messages[0] and "step size" in messages[1]
    with pytest.raises(ExportError) as exc:
        default_experiment(stop_time=-1.0, tolerance=float("nan"))
    messages = [d.message for d in exc.value.diagnostics if d.message.startswith("default experiment:")]
    assert len(messages) == 2 and "tolerance" in messages[0] and "stop time" in messages[1]


# ---------------------------------------------------------------- der(u)

DERIVED = "time derivative of input u, supplied by the simulator"


def test_equations_text_names_der_u_as_derived(tmp_path, capsys):
    model = tmp_path / "cap_input.bg"
    model.write_text(CAP_INPUT, encoding="utf-8")
    assert cli_main(["equations", str(model)]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    start = lines.index("inputs (1):")
    assert lines[start + 1].split() == ["u", "[V]", "default", "0"]
    (der_line,) = [ln for ln in lines if ln.lstrip().startswith("der(u)")]
    assert DERIVED in der_line and "default" not in der_line
    assert "derived inputs (1):" in lines


def test_equations_latex_and_json_mark_der_u():
    from bondgraph import report

    system = compile_model(load_model_text(CAP_INPUT))
    tex = report.equations_latex(system)
    assert r"\paragraph{Derived inputs}" in tex and DERIVED in tex
    data = json.loads(json.dumps(report.equations_json(system)))
    by_name = {i["name"]: i for i in data["inputs"]}
    assert by_name["u"]["derived"] is False
    assert by_name["der(u)"]["derived"] is True
    assert by_name["der(u)"]["derivative_of"] == "u"
    assert DERIVED in by_name["der(u)"]["description"]


# ---------------------------------------------------------------- solver choice at export

@pytest.mark.parametrize("name, code", [("dopri5", 0), ("rodas4", 1), ("dop853", 2), ("bdf", 3), ("auto", 4)])
def test_export_solver_name_is_the_start_value_of_solver(name, code):
    """export_fmu(solver=...) -> the start value of ``_solver`` in modelDescription.xml
    (codes of fmu/runtime/bg_solvers.h: BG_ODE_DOPRI5 0 ... BG_ODE_AUTO 4)."""
    from bondgraph.export.description import render_model_description
    from bondgraph.export.system import fmu_description

    system = compile_model(load_model(MOTOR))
    from dataclasses import replace

    desc = replace(fmu_description(system, solver=name), guid="{00000000-0000-0000-0000-000000000000}")
    root = ET.fromstring(render_model_description(desc))
    (var,) = [v for v in root.iter("ScalarVariable") if v.get("name") == "_solver"]
    assert int(var.find("Integer").get("start")) == code


@pytest.mark.parametrize("bad", ["lsoda", "BDF", 3, True])
def test_export_unknown_solver_is_a_clear_error(bad):
    from bondgraph.export.system import fmu_description

    system = compile_model(load_model(MOTOR))
    with pytest.raises(ExportError) as exc:
        fmu_description(system, solver=bad)
    text = str(exc.value)
    assert "unknown solver" in text and "'bdf'" in text and "'auto'" in text


def test_check_description_rejects_solver_codes_out_of_range():
    from dataclasses import replace

    from bondgraph.export.description import check_description
    from bondgraph.export.system import fmu_description

    desc = fmu_description(compile_model(load_model(MOTOR)), solver="auto")
    check_description(desc)  # 4 is valid
    for bad in (5, -1, True):
        with pytest.raises(ExportError, match=r"solver must be 0 .* 4 \(auto\)"):
            check_description(replace(desc, solver=replace(desc.solver, solver=bad)))


def test_cli_cs_solver_bad_value_is_an_error_without_traceback(tmp_path, capsys):
    try:
        code = cli_main(["export-fmu", str(MOTOR), "-o", str(tmp_path / "m.fmu"), "--cs-solver", "lsoda"])
    except SystemExit as exc:  # argparse's exit
        code = exc.code
    assert code not in (0, None)
    assert not (tmp_path / "m.fmu").exists()
    err = capsys.readouterr().err
    assert "--cs-solver" in err and "'auto'" in err and "Traceback" not in err


def test_cli_cs_solver_auto_round_trips(tmp_path):
    if shutil.which("gcc") is None:
        pytest.skip("gcc is needed to build FMUs")
    out = tmp_path / "m.fmu"
    assert cli_main(["export-fmu", str(MOTOR), "-o", str(out), "--fmi-type", "cs", "--cs-solver", "auto"]) == 0
    with zipfile.ZipFile(out) as zf:
        root = ET.fromstring(zf.read("modelDescription.xml"))
    (var,) = [v for v in root.iter("ScalarVariable") if v.get("name") == "_solver"]
    assert var.find("Integer").get("start") == "4"


def test_export_default_solver_is_auto_at_tight_tolerance_else_dopri5():
    """The export default (docs/benchmarks.md, "FMU solver default (third session)"):
    "auto" (4) below DOP853_BELOW = 1e-7, where it takes DOP853's steps on non-stiff models
    and BDF's on stiff ones; Dormand-Prince 5(4) (0) at looser tolerances."""
    from bondgraph.export.system import fmu_description

    system = compile_model(load_model(MOTOR))
    assert fmu_description(system).solver.solver == 4  # DefaultExperiment tolerance 1e-8
    assert fmu_description(system, tolerance=1e-6).solver.solver == 0
    assert fmu_description(system, tolerance=None, rtol=1e-9).solver.solver == 4
