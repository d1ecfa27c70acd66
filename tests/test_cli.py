"""The ``bondgraph`` command line, run as a subprocess (``python -m bondgraph``).

Simulated values are checked against analytic solutions (RC charging,
v_C(t) = U (1 - exp(-t / RC))), never against stored numbers.
"""
from __future__ import annotations

import csv
import json
import math
import os
import re
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE_PARENT = Path(__import__("bondgraph").__file__).resolve().parents[1]  # the bondgraph under test
MODELS = Path(__file__).resolve().parent / "cli_models"
BG = Path(__file__).resolve().parent / "bg"
ROBOTS = REPO / "robots"
RC = MODELS / "rc.bg"
R_OHM, C_F = 1000.0, 1e-3  # the values in rc.bg
TAU = R_OHM * C_F


def run(*args, cwd=None, env_extra=None, timeout=180):
    env = dict(os.environ)
    env["PYTHONPATH"] = str(PACKAGE_PARENT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.pop("BONDGRAPH_DEBUG", None)
    env["MPLBACKEND"] = "Agg"
    env.update(env_extra or {})
    return subprocess.run([sys.executable, "-m", "bondgraph", *map(str, args)], capture_output=True,
                          text=True, cwd=cwd, env=env, timeout=timeout)


def read_csv(path):
    """(header, columns) with the signal names: the units of `name [unit]` headers dropped."""
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    header = [re.sub(r" \[[^\[\]]*\]$", "", h) for h in rows[0]]
    data = np.array([[float(x) for x in r] for r in rows[1:]])
    return header, {h: data[:, k] for k, h in enumerate(header)}


def no_traceback(proc):
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout


# ------------------------------------------------------------------- help
def test_help_lists_commands_and_exit_codes():
    p = run("--help")
    assert p.returncode == 0
    for cmd in ("check", "equations", "simulate", "draw", "export-fmu"):
        assert cmd in p.stdout
    assert "exit codes" in p.stdout and "70" in p.stdout


@pytest.mark.parametrize("cmd", ["check", "equations", "simulate", "draw", "export-fmu", "crosscheck"])
def test_every_command_has_help(cmd):
    p = run(cmd, "--help")
    assert p.returncode == 0
    assert "usage: bondgraph " + cmd in p.stdout
    assert "exit codes" in p.stdout


def test_no_command_is_a_usage_error():
    p = run()
    assert p.returncode == 2
    no_traceback(p)


def test_usage_error_exit_2():
    p = run("simulate", RC)  # --stop missing
    assert p.returncode == 2
    assert "--stop" in p.stderr
    no_traceback(p)


def test_missing_file_exit_1(tmp_path):
    p = run("check", tmp_path / "nope.bg")
    assert p.returncode == 1
    assert "nope.bg: no such file" in p.stderr
    no_traceback(p)


# ------------------------------------------------------------------ check
def test_check_clean_model():
    p = run("check", RC)
    assert p.returncode == 0, p.stderr
    assert "ok" in p.stdout
    assert "Cc.q" in p.stdout
    assert "derivative causality: none" in p.stdout
    assert "algebraic loops: none" in p.stdout


def test_check_reports_derivative_causality_and_loops():
    p = run("check", BG / "dcmotor.bg")
    assert p.returncode == 0, p.stderr
    assert "derivative causality: Jl" in p.stdout
    assert "algebraic loops (1)" in p.stdout
    assert "implicit" in p.stdout


def test_syntax_error_is_positioned():
    bad = MODELS / "syntax_error.bg"
    p = run("check", bad)
    assert p.returncode == 1
    assert f"{bad}:5:9: error:" in p.stderr
    assert "^" in p.stderr  # the caret line
    no_traceback(p)


def test_causality_conflict_is_positioned():
    bad = MODELS / "conflict.bg"
    p = run("check", bad)
    assert p.returncode == 1
    assert f"{bad}:5:5: error: causality conflict" in p.stderr
    assert "note:" in p.stderr
    no_traceback(p)


@pytest.mark.parametrize("cmd", [["equations"], ["simulate", "--stop", "1"], ["draw", "-o", "x.svg"]])
def test_every_command_reports_model_errors(cmd, tmp_path):
    bad = MODELS / "syntax_error.bg"
    args = [a if a != "x.svg" else tmp_path / "x.svg" for a in cmd]
    p = run(args[0], bad, *args[1:])
    assert p.returncode == 1
    assert f"{bad}:5:9: error:" in p.stderr
    no_traceback(p)


# -------------------------------------------------------------- equations
def test_equations_text():
    p = run("equations", RC)
    assert p.returncode == 0, p.stderr
    assert "der(Cc.q) = Cc.f" in p.stdout
    assert "states (1):" in p.stdout


def test_equations_json_and_latex(tmp_path):
    p = run("equations", RC, "--format", "json")
    assert p.returncode == 0, p.stderr
    data = json.loads(p.stdout)
    assert [s["name"] for s in data["states"]] == ["Cc.q"]
    assert {o["name"] for o in data["outputs"]} == {"v_C", "i"}
    assert any(e.get("target") == "der(Cc.q)" for e in data["equations"])
    out = tmp_path / "rc.tex"
    p = run("equations", RC, "-f", "latex", "-o", out)
    assert p.returncode == 0, p.stderr
    assert r"\begin{align*}" in out.read_text()


# --------------------------------------------------------------- simulate
def test_simulate_rc_step_matches_analytic(tmp_path):
    out = tmp_path / "rc.csv"
    p = run("simulate", RC, "--stop", 3, "--step", 0.01, "--input", "U=12", "--output", out,
            "--rtol", 1e-9, "--atol", 1e-12)
    assert p.returncode == 0, p.stderr
    header, cols = read_csv(out)
    assert header == ["time", "Cc.q", "v_C", "i"]
    t = cols["time"]
    assert t[0] == 0 and t[-1] == pytest.approx(3.0)
    expected = 12.0 * (1 - np.exp(-t / TAU))
    assert np.max(np.abs(cols["v_C"] - expected)) < 1e-4
    assert np.max(np.abs(cols["i"] - 12.0 / R_OHM * np.exp(-t / TAU))) < 1e-7
    assert np.max(np.abs(cols["Cc.q"] - C_F * expected)) < 1e-7


def test_simulate_input_expression_with_comparison(tmp_path):
    out = tmp_path / "rc.csv"
    t0 = 0.1
    p = run("simulate", RC, "--stop", 2, "--input", f"U=12*(t>{t0})", "-o", out, "--rtol", 1e-9,
            "--atol", 1e-12, "--max-step", 0.01)
    assert p.returncode == 0, p.stderr
    _, cols = read_csv(out)
    t = cols["time"]
    expected = np.where(t > t0, 12.0 * (1 - np.exp(-(t - t0) / TAU)), 0.0)
    assert np.max(np.abs(cols["v_C"] - expected)) < 1e-4


def test_simulate_param_with_unit_and_initial(tmp_path):
    out = tmp_path / "rc.csv"
    r2 = 2000.0
    v0 = 3.0
    p = run("simulate", RC, "--stop", 2, "--input", "U=5", "--param", "R=2kOhm",
            "--initial", f"Cc={C_F * v0}", "-o", out, "--rtol", 1e-9, "--atol", 1e-12)
    assert p.returncode == 0, p.stderr
    _, cols = read_csv(out)
    t = cols["time"]
    expected = 5.0 + (v0 - 5.0) * np.exp(-t / (r2 * C_F))
    assert np.max(np.abs(cols["v_C"] - expected)) < 1e-4


def test_simulate_inputs_csv_interpolated(tmp_path):
    table = tmp_path / "u.csv"
    table.write_text("time,U\n0,0\n10,10\n")  # a ramp U = t
    out = tmp_path / "rc.csv"
    p = run("simulate", RC, "--stop", 3, "--inputs", table, "-o", out, "--rtol", 1e-9, "--atol", 1e-12)
    assert p.returncode == 0, p.stderr
    _, cols = read_csv(out)
    t = cols["time"]
    expected = t - TAU * (1 - np.exp(-t / TAU))  # RC response to a unit ramp
    assert np.max(np.abs(cols["v_C"] - expected)) < 1e-4


def test_simulate_summary_without_output():
    p = run("simulate", RC, "--stop", 1, "--input", "U=1", "--backend", "numpy")
    assert p.returncode == 0, p.stderr
    assert "final values" in p.stdout
    line = next(ln for ln in p.stdout.splitlines() if ln.strip().startswith("v_C"))
    assert float(line.split()[1]) == pytest.approx(1 - math.exp(-1 / TAU), abs=1e-4)


def test_simulate_plot(tmp_path):
    png = tmp_path / "rc.png"
    p = run("simulate", RC, "--stop", 1, "--input", "U=1", "--plot", png)
    assert p.returncode == 0, p.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_simulate_quiet_has_no_progress(tmp_path):
    p = run("-q", "simulate", RC, "--stop", 1, "-o", tmp_path / "x.csv")
    assert p.returncode == 0 and p.stderr == ""
    p = run("simulate", RC, "--stop", 1, "-q", "-o", tmp_path / "x.csv")
    assert p.returncode == 0 and p.stderr == ""


@pytest.mark.parametrize("args, message", [
    (["--param", "R=2kg"], "R"),
    (["--param", "Nope=1"], "unknown parameter"),
    (["--input", "Nope=1"], "unknown input"),
    (["--input", "U=__import__('os')"], "quotes are not allowed"),
    (["--input", "U=__import__(os)"], "unknown function"),
    (["--input", "U=12*("], "invalid expression"),
    (["--initial", "Nope=1"], "unknown state"),
    (["--param", "R"], "NAME=VALUE"),
])
def test_simulate_bad_options(args, message):
    p = run("simulate", RC, "--stop", 1, *args)
    assert p.returncode in (1, 2)
    assert message in p.stderr
    no_traceback(p)


def test_simulate_refuses_to_overwrite_the_model(tmp_path):
    model = tmp_path / "rc.bg"
    model.write_text(RC.read_text())
    p = run("simulate", model, "--stop", 1, "--output", model)
    assert p.returncode == 2
    assert "refusing to overwrite the model file" in p.stderr
    assert model.read_text() == RC.read_text()


def test_simulate_overwrites_previous_output(tmp_path):
    out = tmp_path / "rc.csv"
    out.write_text("old\n")
    p = run("simulate", RC, "--stop", 1, "-o", out)
    assert p.returncode == 0, p.stderr
    assert out.read_text().startswith("time [s],")


def test_simulate_unwritable_directory(tmp_path):
    p = run("simulate", RC, "--stop", 1, "-o", tmp_path / "no" / "such" / "dir.csv")
    assert p.returncode == 1
    assert "does not exist" in p.stderr
    no_traceback(p)


def test_structural_parameter_override(tmp_path):
    # n fixes how many cells the loop builds: the override goes through the language
    out = tmp_path / "chain.csv"
    p = run("simulate", BG / "chain.bg", "--stop", 0.1, "--param", "n=2", "-o", out)
    assert p.returncode == 0, p.stderr
    header, _ = read_csv(out)
    assert [h for h in header if h.endswith(".mass.p")] == ["cell[1].mass.p", "cell[2].mass.p"]


def test_crosscheck_missing_model(tmp_path):
    p = run("crosscheck", tmp_path / "finger.bg")
    assert p.returncode == 1
    assert "no such file" in p.stderr
    no_traceback(p)


# ------------------------------------------------------------------- draw
def test_draw_svg(tmp_path):
    out = tmp_path / "rc.svg"
    p = run("draw", RC, "-o", out)
    assert p.returncode == 0, p.stderr
    root = ET.parse(out).getroot()
    assert root.tag.endswith("svg")


def test_draw_png(tmp_path):
    out = tmp_path / "motor.png"
    p = run("draw", BG / "dcmotor.bg", "-o", out)
    assert p.returncode == 0, p.stderr
    assert out.read_bytes()[:4] == b"\x89PNG" and out.stat().st_size > 1000


def test_draw_bad_suffix(tmp_path):
    p = run("draw", RC, "-o", tmp_path / "x.jpg")
    assert p.returncode == 2
    assert "unsupported file type" in p.stderr


# ------------------------------------------------------- bundled examples
def _examples():
    files = sorted(ROBOTS.glob("*.bg")) + sorted(BG.glob("*.bg"))
    return [f for f in files if "model " in f.read_text(encoding="utf-8")]


@pytest.mark.parametrize("path", _examples(), ids=lambda p: f"{p.parent.name}/{p.name}")
def test_check_bundled_examples(path):
    p = run("check", path)
    no_traceback(p)
    assert p.returncode in (0, 1)
    if p.returncode == 1:  # a file with several models needs --top; anything else is a failure
        assert "several models" in p.stderr, p.stderr
    else:
        assert "ok" in p.stdout


#: the other 50/56-DOF robots cost minutes each here (C build, draw of ~2000 elements);
#: tests/test_robots.py simulates them, this test runs the CLI on assistant.bg for all of them
_BIG_TWINS = {"mobile_manipulator_hands.bg", "mobile_manipulator_hands_motors.bg", "assistant_motors.bg",
              "assistant_pd.bg"}


def _robots():
    return [p for p in sorted(ROBOTS.glob("*.bg")) if p.name not in _BIG_TWINS]


@pytest.mark.slow
@pytest.mark.parametrize("path", _robots(), ids=lambda p: p.name)
def test_simulate_and_draw_robots(path, tmp_path):
    out = tmp_path / "r.csv"
    p = run("-q", "simulate", path, "--stop", 0.05, "-o", out, timeout=600)
    no_traceback(p)
    assert p.returncode == 0, p.stderr
    header, cols = read_csv(out)
    js = json.loads(run("equations", path, "-f", "json").stdout)
    # time, then every state by instance path, then every declared output by its name
    assert header == ["time"] + [s["name"] for s in js["states"]] + \
        [o["name"] for o in js["outputs"] if o["name"] not in {s["name"] for s in js["states"]}]
    assert all(np.all(np.isfinite(v)) for v in cols.values())
    svg = tmp_path / "r.svg"
    p = run("draw", path, "-o", svg, timeout=600)
    assert p.returncode == 0, p.stderr
    assert ET.parse(svg).getroot().tag.endswith("svg")


@pytest.mark.slow
@pytest.mark.skipif(not (ROBOTS / "finger.bg").exists(), reason="robots/finger.bg not bundled")
def test_crosscheck_finger(tmp_path):
    png = tmp_path / "tracking.png"
    p = run("crosscheck", "--points", 20, "--no-closed-loop", "--flow", "--plot", png, timeout=900)
    no_traceback(p)
    assert p.returncode == 0, p.stderr
    figures = dict(line.strip().rsplit(": ", 1) for line in p.stdout.splitlines()[1:])
    assert float(figures["pointwise qdd_rel"]) < 1e-8
    assert float(figures["pointwise mass_matrix_rel"]) < 1e-8
    assert float(figures["open-loop max |q - q_d| [rad]"]) < 1e-4
    assert float(figures["flow-driven max rel |tau - tau_ref|"]) < 1e-9
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# ------------------------------------------------------------- export-fmu
def test_export_fmu_refuses_wrong_suffix(tmp_path):
    p = run("export-fmu", RC, "-o", tmp_path / "x.zip")
    assert p.returncode == 2
    no_traceback(p)


@pytest.mark.skipif(__import__("shutil").which("gcc") is None, reason="needs gcc")
def test_export_fmu_validates_and_matches_analytic(tmp_path):
    fmpy = pytest.importorskip("fmpy")
    from fmpy.validation import validate_fmu

    out = tmp_path / "rc.fmu"
    p = run("export-fmu", RC, "-o", out, "--fmi-type", "cs", "--param", "R=2kOhm")
    no_traceback(p)
    assert p.returncode == 0, p.stderr
    assert validate_fmu(str(out)) == []
    res = fmpy.simulate_fmu(str(out), stop_time=3.0, start_values={"U": 12.0}, output=["v_C"],
                            fmi_type="CoSimulation", output_interval=0.01)
    expected = 12.0 * (1 - np.exp(-res["time"] / (2000.0 * C_F)))
    assert np.max(np.abs(res["v_C"] - expected)) < 1e-4


# ------------------------------------------------------------- internals
def test_internal_errors_have_no_traceback(tmp_path):
    # a plug-in loader that crashes: the top level turns it into exit 70
    stub = tmp_path / "sitecustomize.py"
    stub.write_text("import bondgraph.lang as L\n"
                    "def boom(*a, **k):\n    raise ZeroDivisionError('boom')\n"
                    "L.load_model = boom\n")
    env = {"PYTHONPATH": f"{tmp_path}{os.pathsep}{PACKAGE_PARENT}"}
    p = run("check", RC, env_extra=env)
    assert p.returncode == 70
    assert "internal error" in p.stderr and "report" in p.stderr
    no_traceback(p)
    p = run("check", RC, env_extra={**env, "BONDGRAPH_DEBUG": "1"})
    assert p.returncode != 0 and "Traceback" in p.stderr


def test_simulate_records_bond_variables(tmp_path):
    out = tmp_path / "rc.csv"
    p = run("simulate", RC, "--stop", "2", "--step", "0.5", "--input", "U=1", "--record", "Rr.e", "-o", out)
    assert p.returncode == 0, p.stderr
    rows = out.read_text().splitlines()
    header = rows[0].split(",")
    assert header[-1] == "Rr.e"
    data = np.array([[float(v) for v in r.split(",")] for r in rows[1:]])
    t = data[:, 0]
    # RC = 1 s: the resistor voltage of the charging circuit is U exp(-t/RC)
    assert np.allclose(data[:, -1], np.exp(-t), atol=1e-4)
    bad = run("simulate", RC, "--stop", "1", "--record", "R.e")
    assert bad.returncode == 2 and "did you mean Rr.e" in bad.stderr
    no_traceback(bad)
