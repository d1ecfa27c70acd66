"""User-facing defects found by trying the tool as a new user (helper "polish").

Each test pins one defect: it failed on the code before the fix.  Everything
runs in-process through ``bondgraph.cli.main`` or the language API (no gcc;
the NumPy backend where a simulation is needed).
"""
from __future__ import annotations

import math
from pathlib import Path

import pytest

from bondgraph.cli import main
from bondgraph.errors import BondGraphError, ElaborationError
from bondgraph.lang import load_model_text

REPO = Path(__file__).resolve().parents[1]
LIBRARY = REPO / "library"


def cli(capsys, *args):
    """Run the CLI in-process: (exit code, stdout, stderr)."""
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err
    return code, out, err


def write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


# ------------------------------------------------------------- 1. name clashes
CHAIN = """model M {
    Se src = 1
    1 j
    0 k
    R b2 = 3
    C cap = 1
    src -> j
    j -> b2
    j -> k
    k -> cap
}
"""


def test_element_named_like_a_junction_bond_is_a_located_error(tmp_path, capsys):
    # bond 2 (j -> k) joins two junctions, so it is named 'b2': its effort 'b2.e' was
    # the resistor's too, and the equation stage failed with an internal error
    f = write(tmp_path, "clash.bg", CHAIN)
    code, out, err = cli(capsys, "check", f)
    assert code == 1
    assert f"{f}:9:5: error: element 'b2' (defined at {f}:5:5) has the name of the bond 'b2'" in err
    assert "internal error" not in err
    assert "rename the element" in err


BASE = """    Se src = 1
    1 j
    C c1 = 1
    R r1 = 1
    src -> j
    j -> r1
    j -> c1
"""

CLASHES = [
    # (first statement, statement after BASE, line:col of the second, kinds)
    ("param c1 = 2", "", "5:7", "an element here and a parameter there"),
    ("input c1 = 2", "", "5:7", "an element here and an input there"),
    ("let c1 = 2", "", "5:7", "an element here and a 'let' value there"),
    ("", "port c1 : electrical = j", "10:5", "a port here and an element there"),
    ("", "integrate c1 = 1", "10:15", "an integrator here and an element there"),
    ("", "signal c1 = 1", "10:12", "a signal here and an element there"),
    ("param a = 1", "A a()", "10:7", "an instance here and a parameter there"),
    ("", "port p : electrical = j\n    R p = 1", "11:7", "an element here and a port there"),
]


@pytest.mark.parametrize("first, after, where, kinds", CLASHES)
def test_name_clash_names_both_definitions(first, after, where, kinds):
    text = ("component A {\n    1 ja\n    port p : electrical = ja\n}\n" if "A a" in after else "")
    head = len(text.splitlines())
    text += "model M {\n    " + (first or "# nothing") + "\n" + BASE + "    " + after + "\n}\n"
    with pytest.raises(ElaborationError) as info:
        load_model_text(text, "m.bg")
    d = info.value.diagnostics[0]
    line, col = (int(x) for x in where.split(":"))
    assert (d.span.line, d.span.column) == (line + head, col), str(info.value)
    assert "duplicate name" in d.message
    assert "(first defined at m.bg:" in d.message  # the other definition, located
    assert kinds in d.message


def test_instance_named_like_a_parameter_was_accepted():
    # 'a' read in an expression was the parameter, 'a.k' the instance: now an error
    text = """component A {
    param k = 1
    1 ja
    R r = k
    ja -> r
    port p : electrical = ja
}
model M {
    param a = 1
    A a()
}
"""
    with pytest.raises(ElaborationError, match=r"duplicate name 'a' \(first defined at m.bg:9:5\)"):
        load_model_text(text, "m.bg")


def test_output_named_like_an_integrator_is_an_error():
    # both were result columns 'x': the CSV and the final values kept only one of them
    text = "model M {\n" + BASE + "    integrate x = 1\n    output x = 2*x + 1\n}\n"
    with pytest.raises(ElaborationError) as info:
        load_model_text(text, "m.bg")
    d = info.value.diagnostics[0]
    assert (d.span.line, d.span.column) == (10, 5)
    assert "output 'x' has the name of the integrator 'x' (defined at m.bg:9:5)" in d.message


# ------------------------------------------------------ 2. a failed import
def test_import_without_suffix_is_one_error_with_a_hint(tmp_path, capsys):
    upper = (REPO / "robots" / "upper_body.bg").read_text()
    assert 'import "../library/mdh_chain.bg"' in upper
    f = write(tmp_path, "ub.bg", upper.replace('import "../library/mdh_chain.bg"', 'import "mdh_chain"'))
    code, out, err = cli(capsys, "check", f)
    assert code == 1
    errors = [ln for ln in err.splitlines() if ": error: " in ln]
    assert len(errors) == 1, err  # was 38: every component of the file and every use of them
    assert "cannot import 'mdh_chain': only .bg files can be imported" in errors[0]
    assert 'did you mean import "mdh_chain.bg" (or import mdh_chain)?' in errors[0]


def test_missing_import_suppresses_unknown_components(tmp_path):
    text = 'import "nowhere.bg"\nmodel M {\n    Thing a()\n    Other b()\n    a.p -> b.p\n    output y = a.y\n}\n'
    with pytest.raises(ElaborationError) as info:
        load_model_text(text, str(tmp_path / "m.bg"))
    msgs = [d.message for d in info.value.diagnostics]
    assert len(msgs) == 1 and msgs[0].startswith("cannot find 'nowhere.bg' to import"), msgs


def test_unknown_component_is_still_reported_without_a_failed_import():
    with pytest.raises(ElaborationError, match="unknown element or component 'Thing'"):
        load_model_text("model M {\n    Thing a()\n}\n", "m.bg")


def test_errors_inside_an_instance_do_not_cascade_to_its_uses():
    text = """component A {
    1 ja
    let k = undefined_k
    R r = k
    ja -> r
    port p : electrical = ja
    output y = k
}
model M {
    Se s = 1
    A a()
    s -> a.p
    output y = a.y
}
"""
    with pytest.raises(ElaborationError) as info:
        load_model_text(text, "m.bg")
    msgs = [d.message for d in info.value.diagnostics]
    assert msgs == ["undefined name 'undefined_k'"], msgs


# ------------------------------------------------- 3. der(u) is not an input
DER_U = """model D {
    input U [V] = 1 V
    Se src = U
    0 n
    C c = 1e-3
    R r = 10
    src -> n
    n -> c
    n -> r
    output i_c = flow(c)
}
"""


def test_check_does_not_count_input_derivatives_as_inputs(tmp_path, capsys):
    # C c sits on the effort of the source: derivative causality, so the equations need der(U)
    f = write(tmp_path, "deru.bg", DER_U)
    code, out, err = cli(capsys, "check", f)
    assert code == 0, err
    lines = out.splitlines()
    assert "  inputs (1): U" in lines  # was "inputs (2): U, der(U)"
    (der,) = [ln for ln in lines if "der(U)" in ln]
    assert der.startswith("  input derivatives (1")
    assert "  derivative causality: c" in lines


def test_summary_separates_input_derivatives():
    from bondgraph import compile_model
    from bondgraph.report import summary

    s = summary(compile_model(load_model_text(DER_U, "d.bg")))
    assert (s["inputs"], s["input_names"], s["derived_inputs"]) == (1, ["U"], ["der(U)"])


# ------------------------------------------- 4. check of a library file
@pytest.mark.parametrize("name", sorted(p.name for p in LIBRARY.glob("*.bg")))
def test_check_of_every_library_file_passes(name, capsys):
    # mount.bg, revolute_joint.bg, dc_motor.bg, ejs.bg, finger.bg failed: their last
    # component, with open ports, was checked as a model ("structurally singular")
    code, out, err = cli(capsys, "-q", "check", LIBRARY / name)
    assert code == 0, err
    first = out.splitlines()[0]
    n = sum(1 for ln in (LIBRARY / name).read_text().splitlines() if ln.startswith("component "))
    assert first.startswith(f"{LIBRARY / name}: ok: no top-level model; {n} component")
    assert len(out.splitlines()) == n + 1


def test_check_of_a_library_reports_a_broken_component(tmp_path, capsys):
    f = write(tmp_path, "lib.bg", """component Good {
    1 j
    R r = 1
    j -> r
    port p : electrical = j
}
component Bad {
    1 j
    R r = k_undefined
    j -> r
    port p : electrical = j
}
""")
    code, out, err = cli(capsys, "check", f)
    assert code == 1
    assert f"{f}:9:11: error: undefined name 'k_undefined'" in err
    assert "1 of 2 with errors: no top-level model; 2 components checked" in out
    assert "  Good: ok: 2 elements, 1 bond, 0 states, equations derived" in out


def test_check_top_still_checks_one_component_as_a_model(capsys):
    code, out, err = cli(capsys, "check", LIBRARY / "wheel.bg", "--top", "Wheel")
    assert code == 0, err
    assert out.startswith(f"{LIBRARY / 'wheel.bg'}: ok: model 'Wheel'")


# ------------------------------------- 5. a unit written in the wrong place
UNIT_AFTER_VALUE = [
    # (statement, column of the bracket's content, fragment of the hint)
    ("input U = 0 [V]", 18, "declare the unit after the name, 'input U [V] = 0', or write it after "
                            "the number without brackets, '0 V'"),
    ("param R = 10 [kOhm]", 19, "'param R [kOhm] = 10'"),
    ("output y = flow(j) [A]", 25, "'output y [A] = ...'"),
    ("integrate x = 1 init 0 [m]", 29, "'integrate x [m] = ...', or write it after the number"),
    ("R r2 = 10 [kOhm]", 16, "write it after the number without brackets, '10 kOhm'"),
]


@pytest.mark.parametrize("stmt, col, hint", UNIT_AFTER_VALUE)
def test_unit_in_brackets_after_a_value_gets_a_hint(stmt, col, hint):
    # was "undefined name 'V'": [V] after a value is an index of it, V a name
    text = f"model M {{\n    {stmt}\n    Se s = 1\n    1 j\n    R r = 1\n    s -> j\n    j -> r\n}}\n"
    with pytest.raises(ElaborationError) as info:
        load_model_text(text, "m.bg")
    d = info.value.diagnostics[0]
    assert (d.span.line, d.span.column) == (2, col)
    assert "after a value is read as an index, not a unit" in d.message
    assert hint in d.message, d.message


def test_an_index_by_a_value_is_still_an_index():
    text = ("model M {\n    let v = [1, 2, 3]\n    let m = 2\n    Se s = v[m]\n    1 j\n    R r = 1\n"
            "    s -> j\n    j -> r\n}\n")
    model = load_model_text(text, "m.bg")
    assert float(model.elements["s"].value[0]) == 2.0


@pytest.mark.parametrize("stmt, fragment", [
    ("input U : V = 1", "the unit of an input is declared in brackets after the name: 'input U [V] = ...'"),
    ("param J(kg*m^2) = 1", "the unit of a parameter is declared in brackets after the name: "
                            "'param J [kg*m^2] = ...'"),
])
def test_unit_after_a_colon_or_in_parentheses_gets_a_hint(stmt, fragment):
    from bondgraph.errors import BgSyntaxError

    with pytest.raises(BgSyntaxError) as info:
        load_model_text(f"model M {{\n    {stmt}\n}}\n", "m.bg")
    assert fragment in info.value.diagnostics[0].message


# --------------------------- 6. outputs without a bracket: the unit of what they read
def test_library_outputs_get_the_unit_of_their_domain():
    from bondgraph.lang import load_model

    model = load_model(str(REPO / "robots" / "dc_motor.bg"))
    units = {n: o.unit for n, o in model.outputs.items()}
    # library/dc_motor.bg: `output i = flow(je)` on `1 je : electrical`, and so on (was None)
    assert units["motor.i"] == "A"
    assert units["motor.omega_m"] == units["motor.omega_load"] == "rad/s"
    # the model's own declared units are unchanged
    assert units["i"] == "A" and units["omega_load"] == "rad/s"


def test_output_of_an_integrator_declared_in_rad_is_in_rad_not_1():
    from bondgraph.lang import load_model

    model = load_model(str(REPO / "robots" / "finger.bg"))
    # mdh_chain.bg: `output q[i] = joint[i].q`, revolute_joint.bg: `integrate q [rad] = ...`
    assert model.outputs["finger.chain.q[1]"].unit == "rad"  # was "1"
    assert model.outputs["finger.chain.w[1]"].unit == "rad/s"  # was None
    assert model.outputs["finger.chain.link[1].v_com"].unit == "m/s"  # a 3-vector


@pytest.mark.parametrize("domain, what, unit", [
    ("electrical", "effort", "V"), ("rotational", "effort", "N*m"), ("translational", "flow", "m/s"),
    ("hydraulic", "effort", "Pa"), ("", "flow", None),
])
def test_sensor_output_unit_follows_the_domain(domain, what, unit):
    typ = f" : {domain}" if domain else ""
    text = (f"model M {{\n    Sf s = 1\n    0 n{typ}\n    R r = 2\n    s -> n\n    n -> r\n"
            f"    output y = {what}(r)\n    output z = 2*{what}(r)\n}}\n")
    model = load_model_text(text, "m.bg")
    assert model.outputs["y"].unit == unit
    assert model.outputs["z"].unit is None  # only a value that is exactly the sensor


def test_simulate_shows_the_inferred_units(capsys):
    code, out, err = cli(capsys, "-q", "simulate", REPO / "robots" / "dc_motor.bg", "--stop", "0.01",
                         "--backend", "numpy", "--input", "U=12")
    assert code == 0, err
    lines = {ln.split()[0]: ln.split()[1:] for ln in out.splitlines()[2:]}
    assert lines["motor.omega_m"][1] == "rad/s" and lines["motor.i"][1] == "A"


# ------------------------------- 7. export-fmu: DefaultExperiment and CS options
RC = REPO / "tests" / "cli_models" / "rc.bg"


@pytest.fixture
def captured_export(monkeypatch):
    """Replace the FMU build by a recorder of its arguments (no gcc)."""
    import bondgraph.export as export

    calls = []

    def fake_export_fmu(system, out, **kw):
        calls.append(kw)
        Path(out).write_bytes(b"not an fmu")
        return Path(out)

    monkeypatch.setattr(export, "export_fmu", fake_export_fmu)
    return calls


def test_export_fmu_passes_the_default_experiment_and_max_step(tmp_path, capsys, captured_export):
    code, out, err = cli(capsys, "-q", "export-fmu", RC, "-o", tmp_path / "rc.fmu", "--tolerance", "1e-7",
                         "--stop-time", "2s", "--step-size", "10ms", "--max-step", "0.1")
    assert code == 0, err
    (kw,) = captured_export
    assert kw["tolerance"] == 1e-7 and kw["stop_time"] == 2.0 and kw["max_step"] == 0.1
    assert abs(kw["step_size"] - 0.01) <= 1e-15


def test_export_fmu_tolerance_none_leaves_it_out(tmp_path, capsys, captured_export):
    code, out, err = cli(capsys, "-q", "export-fmu", RC, "-o", tmp_path / "rc.fmu", "--tolerance", "none")
    assert code == 0, err
    assert captured_export[0]["tolerance"] is None


def test_export_fmu_defaults_are_those_of_export_fmu(tmp_path, capsys, captured_export):
    code, out, err = cli(capsys, "export-fmu", RC, "-o", tmp_path / "rc.fmu", "--rtol", "1e-7")
    assert code == 0, err
    kw = captured_export[0]
    assert not {"tolerance", "stop_time", "step_size", "max_step"} & set(kw)
    # --rtol alone: an importer's default CS run would use the DefaultExperiment tolerance instead
    assert "pass --tolerance 1e-07" in err


@pytest.mark.parametrize("args, fragment", [
    (["--tolerance", "1"], "argument --tolerance: must be a finite number > 0 and < 1, got 1"),
    (["--tolerance", "nan"], "argument --tolerance: must be a finite number"),
    (["--stop-time", "0"], "argument --stop-time: must be a finite number > 0, got 0"),
    (["--stop-time", "2kg"], "argument --stop-time: must be a finite number > 0, got '2kg'"),
    (["--step-size", "-1"], "argument --step-size: must be a finite number > 0, got -1"),
    (["--stop-time", "1", "--step-size", "2"], "--step-size: must not be longer than --stop-time (1 s), got 2"),
    (["--max-step", "inf"], "argument --max-step: must be a finite number >= 0"),
])
def test_export_fmu_bad_experiment_values_are_usage_errors(tmp_path, capsys, captured_export, args, fragment):
    code, out, err = cli(capsys, "export-fmu", RC, "-o", tmp_path / "rc.fmu", *args)
    assert code == 2
    assert fragment in err
    assert not captured_export and not (tmp_path / "rc.fmu").exists()


@pytest.mark.slow
def test_export_fmu_writes_the_default_experiment(tmp_path, capsys):
    """A real build (gcc): the values reach modelDescription.xml and the _max_step start value."""
    import shutil
    import xml.etree.ElementTree as ET
    import zipfile

    if shutil.which("gcc") is None:
        pytest.skip("gcc is needed to build FMUs")
    pytest.importorskip("fmpy")
    fmu = tmp_path / "rc.fmu"
    code, out, err = cli(capsys, "-q", "export-fmu", RC, "-o", fmu, "--fmi-type", "cs", "--tolerance", "1e-7",
                         "--stop-time", "2", "--step-size", "0.01", "--max-step", "0.1")
    assert code == 0, err
    root = ET.fromstring(zipfile.ZipFile(fmu).read("modelDescription.xml"))
    exp = root.find("DefaultExperiment").attrib
    assert float(exp["tolerance"]) == 1e-7 and float(exp["stopTime"]) == 2.0
    assert float(exp["stepSize"]) == 0.01
    var = {v.get("name"): v for v in root.iter("ScalarVariable")}
    assert float(var["_max_step"].find("Real").get("start")) == 0.1


# ------------------------------------------------ 8. a new user's session
RLC = """model RLC {
    param R1 = 10 Ohm
    param L1 = 1 mH
    param C1 = 10 uF
    input u [V] = 5 V
    Se src = u
    1 loop
    R r = R1
    I l = L1
    C c = C1 init 0
    src -> loop
    loop -> r
    loop -> l
    loop -> c
    output i = flow(loop)
    output vc = effort(c)
}
"""


def test_unknown_parameter_on_the_command_line_is_a_usage_error(tmp_path, capsys):
    f = write(tmp_path, "rlc.bg", RLC)
    code, out, err = cli(capsys, "simulate", f, "--stop", "1ms", "--backend", "numpy",
                         "--param", "R2=1", "--param", "l1=2")
    # was exit 1 with an unlocated "error: unknown parameter 'R2'", not naming the option
    assert code == 2
    assert "bondgraph: error: --param R2: unknown parameter 'R2' (did you mean 'R1'?)" in err
    assert "bondgraph: error: --param l1: unknown parameter 'l1' (did you mean 'L1'?)" in err


def test_unknown_top_is_a_usage_error(tmp_path, capsys):
    f = write(tmp_path, "rlc.bg", RLC)
    code, out, err = cli(capsys, "check", f, "--top", "Nope")
    assert code == 2
    assert "bondgraph: error: --top Nope: no component or model named 'Nope' (available: RLC)" in err


def test_standalone_without_latex_is_a_usage_error(tmp_path, capsys):
    # was silently ignored
    f = write(tmp_path, "rlc.bg", RLC)
    code, out, err = cli(capsys, "equations", f, "--standalone")
    assert code == 2 and "--standalone" in err and "--format latex" in err
    assert out == ""


def test_missing_inputs_table_is_said_like_a_missing_model(tmp_path, capsys):
    f = write(tmp_path, "rlc.bg", RLC)
    code, out, err = cli(capsys, "simulate", f, "--stop", "1ms", "--backend", "numpy",
                         "--inputs", tmp_path / "nope.csv")
    assert code == 1
    assert f"bondgraph: error: --inputs {tmp_path / 'nope.csv'}: no such file" in err


@pytest.mark.parametrize("value, ok", [("1V", False), ("2 N", False), ("1e-5", True), ("3 uC", True)])
def test_initial_charge_given_as_a_voltage_is_refused(tmp_path, capsys, value, ok):
    # the loop has no domain, so c.q has no unit: '1V' was taken as a charge of 1 C
    f = write(tmp_path, "rlc.bg", RLC)
    code, out, err = cli(capsys, "-q", "simulate", f, "--stop", "1ms", "--backend", "numpy",
                         "--initial", f"c={value}")
    if ok:
        assert code == 0, err
    else:
        assert code == 2
        assert f"--initial c: 'c.q' is the C.q of C 'c', a charge, displacement or angle" in err
        assert "give q = C*e" in err


def test_initial_charge_value_reaches_the_state(tmp_path, capsys):
    # q(0) = 3 uC, no source (u = 0), no current at t = 0: vc(0) = q/C = 0.3 V exactly
    f = write(tmp_path, "rlc.bg", RLC)
    out_csv = tmp_path / "o.csv"
    code, out, err = cli(capsys, "-q", "simulate", f, "--stop", "1ms", "--backend", "numpy",
                         "--initial", "c=3 uC", "--input", "u=0", "-o", out_csv)
    assert code == 0, err
    header, first = out_csv.read_text().splitlines()[:2]
    row = dict(zip(header.split(","), map(float, first.split(","))))
    assert math.isclose(row["vc"], 3e-6 / 10e-6, rel_tol=1e-12)


def test_undefined_name_suggests_a_name_one_character_away():
    text = RLC.replace("R r = R1", "R r = R2")
    with pytest.raises(ElaborationError, match=r"undefined name 'R2' \(did you mean 'R1'\?\)"):
        load_model_text(text, "m.bg")


def test_simulating_a_library_file_says_its_last_component_was_used(capsys):
    lib = LIBRARY / "mount.bg"
    code, out, err = cli(capsys, "-q", "simulate", lib, "--stop", "1", "--backend", "numpy")
    assert code == 1
    assert "structurally singular" in err
    assert (f"{lib}: note: the file has no 'model' block, so its last component 'Mount' was used "
            f"as the model") in err


def test_no_library_note_for_a_model_file(tmp_path, capsys):
    f = write(tmp_path, "bad.bg", "model M {\n    1 j\n}\n")
    code, out, err = cli(capsys, "-q", "simulate", f, "--stop", "1", "--backend", "numpy")
    assert code == 1 and "note: the file has no 'model' block" not in err


def test_declared_output_unit_must_match_the_domain_of_the_sensor():
    # `output w [rpm] = flow(je)` on the electrical junction: was accepted (a current in rpm)
    text = """model M {
    Se src = 12
    1 je : electrical
    R r = 1
    src -> je
    je -> r
    output w [rpm] = flow(je)
    output i [mA] = flow(je)
}
"""
    with pytest.raises(ElaborationError) as info:
        load_model_text(text, "m.bg")
    (d,) = info.value.diagnostics  # [mA] is fine
    assert (d.span.line, d.span.column) == (7, 5)
    assert "unit mismatch: output 'w' is declared [rpm] but its value is in A" in d.message


def test_undefined_one_letter_name_suggests_the_other_case():
    text = RLC.replace("Se src = u", "Se src = U")
    with pytest.raises(ElaborationError, match=r"undefined name 'U' \(did you mean 'u'\?\)"):
        load_model_text(text, "m.bg")


def test_record_of_an_output_is_a_note_not_an_error(tmp_path, capsys):
    # was "--record vc: no such variable", exit 2, though vc is a column of the results
    f = write(tmp_path, "rlc.bg", RLC)
    out_csv = tmp_path / "o.csv"
    code, out, err = cli(capsys, "simulate", f, "--stop", "1ms", "--backend", "numpy",
                         "--record", "vc", "--record", "r.e", "-o", out_csv)
    assert code == 0, err
    assert "note: --record vc: 'vc' is a state or an output" in err
    assert out_csv.read_text().splitlines()[0].split(",") == ["time [s]", "l.p", "c.q", "i", "vc", "r.e"]
