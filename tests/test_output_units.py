"""Declared units on outputs and integrators (docs/language.md, "Units").

``output v [mm/s] = flow(j)`` must give the number in mm/s, everywhere the value is
shown: the result, the CSV, the CLI's final values and the FMU (whose unit
definition then carries the factor 0.001).  An integrator's state stays SI (its
name is used in expressions), a bare ``init`` is read in the declared unit, and the
state carries the SI unit of its numbers.  A bracket that reads as a unit is the
unit even when one of its names is a value in scope (``[m/s]`` beside a parameter
``m``); it stays an index when it is an integer (``q[1]``, a loop variable).

The reference is analytic: an ``Sf`` of 2 m/s drives a 1-junction with an R, so
the junction's flow is exactly 2 m/s = 2000 mm/s = 7.2 km/h at every instant, and
``integrate x = flow(j) init x0`` is x0 + 2 t.
"""
from __future__ import annotations

import csv
import math
import shutil

import numpy as np
import pytest

from bondgraph.equations import compile_model
from bondgraph.errors import BondGraphError
from bondgraph.lang import load_model_text
from bondgraph.simulate import simulate

SPEED = 2.0  # m/s, the Sf's flow
KMH = 1000.0 / 3600.0  # 1 km/h in m/s, written out independently of the unit table

MOVING = """model Moving {
    1 j : translational
    Sf s = 2
    R r = 1
    s -> j
    j -> r
    output v [mm/s] = flow(j)
    output vk [km/h] = flow(j)
    output w [m/s] = flow(j)
    integrate x [mm] = flow(j) init 5
    output xmm [mm] = x
}"""


def _system(text: str = MOVING, name: str = "moving.bg"):
    return compile_model(load_model_text(text, name))


@pytest.fixture(scope="module")
def moving():
    system = _system()
    return system, simulate(system, 1.0, step=0.25, backend="numpy")


def test_an_output_with_a_scaled_unit_is_the_number_in_that_unit(moving):
    # fails on the original code: v and vk were the SI number 2, labelled mm/s and km/h
    system, result = moving
    units = {n: u for n, _e, u in system.outputs}
    assert units["v"] == "mm/s" and units["vk"] == "km/h" and units["w"] == "m/s"
    np.testing.assert_allclose(result["v"], SPEED / 1e-3, rtol=1e-12)
    np.testing.assert_allclose(result["vk"], SPEED / KMH, rtol=1e-12)
    np.testing.assert_allclose(result["w"], SPEED, rtol=1e-12)


def test_a_unit_bracket_beside_a_value_of_the_same_name_is_a_unit():
    # fails on the original code: "[m/s]" beside the parameter 'm' was read as an
    # index m/s, and loading failed on 's' ("'s' is an element ..."; "undefined name
    # 's'" when nothing is called s)
    text = MOVING.replace("    R r = 1\n", '    param m = 3 "named like the metre"\n    R r = m\n'
                          "    output force = effort(r)\n")
    system = _system(text)
    units = {n: u for n, _e, u in system.outputs}
    assert units["w"] == "m/s" and units["v"] == "mm/s"
    result = simulate(system, 0.5, step=0.25, backend="numpy")
    np.testing.assert_allclose(result["w"], SPEED, rtol=1e-12)
    np.testing.assert_allclose(result["force"], 3.0 * SPEED, rtol=1e-12)  # e = R f, R = m = 3


def test_an_integer_bracket_stays_an_index():
    # fails on the original code: "[h]" beside the parameter h = 0.5 was an index
    # ("expected an integer"), and `output q[1]` became output 'q' in the unit "1"
    text = """model Idx {
        param N = 2
        param h = 0.5
        1 j : translational
        Sf s = 2
        R r = 1
        s -> j
        j -> r
        output q[1] = flow(j)
        for m in 1..2 {
            output p[m] = m * flow(j)
            output z[m] [mm/s] = flow(j)
        }
        output tail[N] = flow(j)
        output hours [h] = t
    }"""
    system = _system(text, "idx.bg")
    units = {n: u for n, _e, u in system.outputs}
    # an integer (a number, a loop variable, an integer parameter) is an index ...
    assert set(units) == {"q[1]", "p[1]", "p[2]", "z[1]", "z[2]", "tail[2]", "hours"}
    # (their unit is that of the translational flow they read, not a unit "1" or "N")
    assert units["q[1]"] == units["tail[2]"] == "m/s"
    # ... a name of another value ('h' = 0.5) is the unit it spells (hours)
    assert units["z[1]"] == units["z[2]"] == "mm/s" and units["hours"] == "h"
    result = simulate(system, 0.5, step=0.25, backend="numpy")
    np.testing.assert_allclose(result["p[2]"], 2 * SPEED, rtol=1e-12)
    np.testing.assert_allclose(result["z[2]"], SPEED / 1e-3, rtol=1e-12)
    np.testing.assert_allclose(result["hours"], result.time / 3600.0, rtol=1e-12, atol=1e-15)


def test_an_integrator_with_a_scaled_unit_is_si_and_reads_a_bare_init_in_its_unit(moving):
    # fails on the original code: `init 5` was 5 m, shown as "5 mm", and x(1) = 7 "mm"
    system, result = moving
    state = next(s for s in system.states if s.name == "x")
    assert state.unit == "m"
    assert float(state.initial) == pytest.approx(5e-3, rel=1e-15)
    t = result.time
    np.testing.assert_allclose(result["x"], 5e-3 + SPEED * t, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(result["xmm"], (5e-3 + SPEED * t) / 1e-3, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("init, expected", [("5 mm", 5e-3), ("0.5 cm", 5e-3), ("2", 2e-3)])
def test_an_integrator_init_with_a_unit_is_converted(init, expected):
    # "5 mm" and "0.5 cm" pass on the original code; the bare "2" fails there (2 m)
    text = MOVING.replace("init 5", f"init {init}")
    state = next(s for s in _system(text).states if s.name == "x")
    assert float(state.initial) == pytest.approx(expected, rel=1e-12)


def test_an_integrator_init_of_the_wrong_dimension_is_a_located_error():
    # fails on the original code: the initial value's dimension was not checked
    text = MOVING.replace("init 5", "init 5 s")
    with pytest.raises(BondGraphError) as err:
        _system(text)
    message = str(err.value)
    line = next(i for i, s in enumerate(MOVING.splitlines(), 1) if "integrate x" in s)
    assert f"moving.bg:{line}:" in message and "unit mismatch" in message


def test_an_instance_output_read_in_an_expression_is_si_and_a_bare_number_is_si():
    # fails on the original code: outer.v was 2 (unscaled) and d was 5, both labelled mm
    text = """component Slider {
        1 j : translational
        Sf s = 2
        R r = 1
        s -> j
        j -> r
        output v [mm/s] = flow(j)
    }
    model Outer {
        Slider sl()
        output v [mm/s] = sl.v
        output w [m/s] = sl.v
        output d [mm] = 5
        output d2 [mm] = 5 mm
    }"""
    system = compile_model(load_model_text(text, "outer.bg", top="Outer"))
    result = simulate(system, 0.5, step=0.25, backend="numpy")
    np.testing.assert_allclose(result["sl.v"], SPEED / 1e-3, rtol=1e-12)
    np.testing.assert_allclose(result["v"], SPEED / 1e-3, rtol=1e-12)  # not scaled twice
    np.testing.assert_allclose(result["w"], SPEED, rtol=1e-12)         # sl.v is 2 m/s here
    np.testing.assert_allclose(result["d"], 5.0 / 1e-3, rtol=1e-12)    # 5 is SI: 5 m
    np.testing.assert_allclose(result["d2"], 5.0, rtol=1e-12)


def test_a_bracket_that_is_neither_a_unit_nor_a_name_is_a_located_error():
    # fails on the original code: the message was only "undefined name 'degC'"
    text = MOVING.replace("output w [m/s]", "output w [degC]")
    with pytest.raises(BondGraphError) as err:
        _system(text)
    line = next(i for i, s in enumerate(text.splitlines(), 1) if "[degC]" in s)
    col = text.splitlines()[line - 1].index("degC") + 1
    assert f"moving.bg:{line}:{col}:" in str(err.value)
    assert "unknown unit 'degC'" in str(err.value)


def test_the_cli_csv_and_final_values_are_in_the_declared_unit(tmp_path, capsys):
    # fails on the original code: the CSV column v was 2 and the final values said
    # "v  2 mm/s" (and "x  7 mm" for 2.005 m)
    from bondgraph.cli import main

    model = tmp_path / "moving.bg"
    model.write_text(MOVING)
    out = tmp_path / "out.csv"
    assert main(["simulate", str(model), "--stop", "1", "--step", "0.5", "--backend", "numpy",
                 "-o", str(out)]) == 0
    with open(out, newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 3
    for row in rows:  # the header names the unit of each column: `v [mm/s]`, the state x in SI
        t = float(row["time [s]"])
        assert float(row["v [mm/s]"]) == pytest.approx(SPEED / 1e-3, rel=1e-11)
        assert float(row["w [m/s]"]) == pytest.approx(SPEED, rel=1e-11)
        assert float(row["x [m]"]) == pytest.approx(5e-3 + SPEED * t, rel=1e-8, abs=1e-12)
    capsys.readouterr()
    assert main(["simulate", str(model), "--stop", "1", "--backend", "numpy"]) == 0
    final = {line.split()[0]: line.split()[1:] for line in capsys.readouterr().out.splitlines()
             if line.startswith("  ")}
    assert float(final["v"][0]) == pytest.approx(SPEED / 1e-3, rel=1e-9) and final["v"][1] == "mm/s"
    assert float(final["x"][0]) == pytest.approx(5e-3 + SPEED, rel=1e-8) and final["x"][1] == "m"


def test_the_equations_show_the_declared_unit_and_the_scaling(moving):
    # fails on the original code: v's line was "v [m/s] = s.f", the declared unit
    # replaced by the SI one (report.value_unit) and the value unscaled
    from bondgraph.report import equations_text

    system, _ = moving
    line = next(s.strip() for s in equations_text(system).splitlines() if s.strip().startswith("v ["))
    assert line.startswith("v [mm/s] = 1000")


def test_the_unit_tables_of_the_language_and_the_fmu_agree():
    """Every unit symbol, with every prefix it takes, has the same factor and
    dimension in the language (bondgraph.lang.units) and in the FMU's unit
    definitions (bondgraph.export.description), which are separate tables.
    (Passes on the original code too: it guards the factor now written for outputs.)"""
    from bondgraph.export import description
    from bondgraph.lang import units

    base = ("m", "kg", "s", "A", "K", "mol", "cd")
    checked = 0
    for sym in list(units._SI) + list(units._OTHER):
        names = [sym] + ([p + sym for p in units._PREFIXES] if sym in units._SI else [])
        for name in names:
            lang = units.parse_unit(name)
            fmu = description.parse_unit(name)
            assert fmu is not None, name
            exps, factor = fmu
            assert math.isclose(factor, lang.factor, rel_tol=1e-15), name
            assert tuple(exps.get(b, 0) for b in base) == lang.dim.exps, name
            checked += 1
    assert checked > 400


@pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc is needed to build FMUs")
def test_the_fmu_output_is_in_the_declared_unit_with_its_factor(tmp_path):
    # fails on the original code: the FMU's v was 2 in a unit "m/s" (report.value_unit
    # replaced the declared one)
    fmpy = pytest.importorskip("fmpy")
    from fmpy.validation import validate_fmu

    from bondgraph.export import export_fmu

    system = _system()
    path = export_fmu(system, tmp_path / "moving.fmu", fmi_type="cs")
    assert validate_fmu(str(path)) == []
    md = fmpy.read_model_description(str(path))
    var = {v.name: v for v in md.modelVariables}
    units = {u.name: u for u in md.unitDefinitions}
    assert var["v"].unit == "mm/s" and var["vk"].unit == "km/h" and var["w"].unit == "m/s"
    assert var["x"].unit == "m"
    mm_s = units["mm/s"].baseUnit
    assert (mm_s.m, mm_s.s, mm_s.kg) == (1, -1, 0)
    assert float(mm_s.factor) == pytest.approx(1e-3, rel=1e-15)
    assert float(units["km/h"].baseUnit.factor) == pytest.approx(KMH, rel=1e-15)
    res = fmpy.simulate_fmu(str(path), stop_time=1.0, output_interval=0.25, output=["v", "vk", "w", "x"])
    np.testing.assert_allclose(res["v"], SPEED / 1e-3, rtol=1e-12)
    np.testing.assert_allclose(res["vk"], SPEED / KMH, rtol=1e-12)
    np.testing.assert_allclose(res["w"], SPEED, rtol=1e-12)
    np.testing.assert_allclose(res["x"], 5e-3 + SPEED * res["time"], rtol=1e-8, atol=1e-12)
