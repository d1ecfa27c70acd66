"""Elaboration of .bg files into bondgraph.model.Model."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import sympy as sp

from bondgraph.errors import ElaborationError, SourceSpan
from bondgraph.lang import load_model, load_model_text
from bondgraph.lang.units import parse_unit

BG = Path(__file__).parent / "bg"


def test_rlc_elements_bonds_parameters_in_si():
    m = load_model(BG / "rlc.bg")
    assert m.name == "RLC"
    assert {n: e.kind for n, e in m.elements.items()} == {
        "U": "Se", "j": "1", "Rr": "R", "L": "I", "Cc": "C"}
    assert [(b.tail.element.name, b.head.element.name) for b in m.bonds] == [
        ("U", "j"), ("j", "Rr"), ("j", "L"), ("j", "Cc")]
    assert m.parameters["R1"].value == pytest.approx(10.0)
    assert m.parameters["L1"].value == pytest.approx(3e-4)
    assert m.parameters["C1"].value == pytest.approx(4.7e-6)
    assert m.parameters["L1"].unit == "H"
    assert m.parameters["R1"].doc == "resistance"
    assert m.inputs["u"].default == 1.0 and m.inputs["u"].unit == "V"
    # the element values refer to the parameter symbols (tunable later)
    assert m.elements["L"].value[0, 0] == m.parameters["L1"].symbol
    # causal stroke: the source sets the effort (preferred, not fixed)
    assert m.bonds[0].effort_from is m.elements["U"] and not m.bonds[0].fixed
    assert set(m.outputs) == {"i", "u_C"}
    # every element and bond carries a span pointing into the file
    assert all(isinstance(e.span, SourceSpan) for e in m.elements.values())
    assert m.elements["L"].span.line == 11
    assert m.bonds[2].span.line == 16


@pytest.mark.parametrize("text, factor", [
    ("kg*mm^2", 1e-6), ("mm", 1e-3), ("deg", math.pi / 180), ("rpm", 2 * math.pi / 60),
    ("mH", 1e-3), ("uF", 1e-6), ("N*m/A", 1.0), ("kOhm", 1e3), ("ms", 1e-3), ("min", 60.0),
    ("h", 3600.0), ("g", 1e-3), ("m/s^2", 1.0), ("µF", 1e-6), ("°", math.pi / 180)])
def test_unit_factors(text, factor):
    assert parse_unit(text).factor == pytest.approx(factor)


def test_units_in_parameters():
    src = """model U {
        param J = 0.127 kg*mm^2
        param q = 90 deg
        param w = 3000 rpm
        param L [mH] = 0.3
        param d [m] = 21.0 mm
        param k = 0.05 N*m/A
        1 j
        I i = J
        Sf s = 1
        s -> j -> i
    }"""
    m = load_model_text(src)
    p = {k: v.value for k, v in m.parameters.items()}
    assert p["J"] == pytest.approx(1.27e-7)
    assert p["q"] == pytest.approx(math.pi / 2)
    assert p["w"] == pytest.approx(3000 * 2 * math.pi / 60)
    assert p["L"] == pytest.approx(3e-4)   # a bare number is in the declared unit
    assert p["d"] == pytest.approx(0.021)
    assert p["k"] == pytest.approx(0.05)
    assert m.parameters["J"].unit == "kg*m^2"


def test_component_with_ports_and_instance_paths():
    m = load_model(BG / "dcmotor.bg")
    assert m.name == "Drive"
    assert "motor.Ra" in m.parameters and m.parameters["motor.Ra"].value == 2.0
    assert m.parameters["motor.Jm"].value == pytest.approx(1.27e-7)
    assert m.elements["motor.k"].kind == "GY"
    assert m.elements["motor.jm"].domain == "rotational"
    # the port bonds connect to the junctions inside the instance
    ends = {(b.tail.element.name, b.head.element.name) for b in m.bonds}
    assert ("src", "motor.je") in ends and ("motor.jm", "gear") in ends
    assert "omega_load" in m.outputs and "motor.omega" in m.outputs
    assert m.outputs["omega_motor"].expr == m.outputs["motor.omega"].expr


def test_loop_builds_n_instances():
    m = load_model(BG / "chain.bg")
    masses = [n for n in m.elements if n.endswith(".mass")]
    assert masses == [f"cell[{i}].mass" for i in range(1, 5)]
    assert [m.parameters[f"cell[{i}].m"].value for i in range(1, 5)] == [0.5, 1.0, 1.5, 2.0]
    ends = {(b.tail.element.name, b.head.element.name) for b in m.bonds}
    for i in range(1, 4):
        assert (f"cell[{i}].v", f"cell[{i + 1}].a") in ends
    # overriding the loop count changes the structure
    m6 = load_model(BG / "chain.bg", params={"n": 6})
    assert len([n for n in m6.elements if n.endswith(".mass")]) == 6


def test_json_data_access():
    m = load_model(BG / "finger_data.bg")
    import json
    data = json.loads((Path(__file__).parents[1] / "library" / "data" / "finger.json").read_text())
    n = len(data["joints"])
    assert len([e for e in m.elements if e.startswith("link[")]) == n
    for i, j in enumerate(data["joints"], start=1):
        assert float(m.elements[f"link[{i}]"].value[0, 0]) == pytest.approx(j["inertia"][2][2])


def test_json_matrix_and_vector():
    src = """data F = "data/finger.json"
    model D {
        let J = F.joints[1].inertia
        let c = F.joints[1].com
        I body = J
        1 w : rot3
        Sf s = [0, 0, 1]
        s -> w -> body
        output com_x = c[1]
        output n = len(F.joints)
    }"""
    m = load_model_text(src, str(Path(__file__).parents[1] / "library" / "x.bg"))
    assert m.elements["body"].value.shape == (3, 3)
    assert m.elements["w"].dim == 3  # junction dimension inferred / typed
    assert float(m.outputs["n"].expr[0, 0]) >= 1


def test_overrides_params_and_initial():
    m = load_model(BG / "rlc.bg", params={"R1": 22.0, "L1": "1 mH"}, initial={"Cc": 1e-6})
    assert m.parameters["R1"].value == 22.0
    assert m.parameters["L1"].value == pytest.approx(1e-3)
    assert m.elements["Cc"].initial == 1e-6
    with pytest.raises(ElaborationError, match="unknown parameter 'R2'"):
        load_model(BG / "rlc.bg", params={"R2": 1.0})
    with pytest.raises(ElaborationError, match="unit mismatch"):
        load_model(BG / "rlc.bg", params={"L1": "3 m"})


def test_laws_modulated_elements_integrators():
    src = """model N {
        param k = 2 N/m
        param b = 0.1
        Sf v = sin(t)
        0 n
        C spring { e = k*q^3 }
        R damp { e = b*f*abs(f) }
        v -> n -> spring
        1 j
        n -> j -> damp
        integrate theta = flow(j) init 90 deg
        MTF rot = cos(theta)
        I mass = 1 kg
        1 j2
        Se g = 0
        g -> j2 -> mass
        output th = theta
    }"""
    m = load_model_text(src)
    q = sp.Symbol("q", real=True)
    e = m.elements["spring"].law(q)
    assert sp.simplify(e - m.parameters["k"].symbol * q ** 3) == 0
    assert "theta" in m.integrators
    assert m.integrators["theta"].initial == pytest.approx(math.pi / 2)
    # the modulus depends on the integrator state
    assert m.integrators["theta"].symbol in m.elements["rot"].value.free_symbols
    # the integrand is the flow of the 1-junction (a bond flow symbol)
    assert all(str(s).endswith(".f") for s in m.integrators["theta"].expr.free_symbols)


def test_vector_expressions_and_rotations():
    src = """model V {
        let r = [1, 2, 3]
        let S = skew(r)
        let R = rotz(90 deg) * rotx(0)
        let T = mdh(0, 1 m, 0, 0)
        output a = S * [0, 0, 1]
        output b = R[1, 2]
        output c = T[1, 4]
        output d = (R.T * R)[2, 2]
        output e = transpose(r) * r
    }"""
    m = load_model_text(src)
    assert list(m.outputs["a"].expr) == [2, -1, 0]  # r x z
    assert float(m.outputs["b"].expr[0, 0]) == pytest.approx(-1.0)
    assert float(m.outputs["c"].expr[0, 0]) == pytest.approx(1.0)
    assert float(m.outputs["d"].expr[0, 0]) == pytest.approx(1.0)
    assert float(m.outputs["e"].expr[0, 0]) == pytest.approx(14.0)


def test_junction_dimension_inferred_from_port():
    src = """component Body {
        param m = 2 kg
        1 v
        I mass = m * eye(3)
        v -> mass
        port p : trans3 = v
    }
    model M {
        Body b
        0 n
        Se g = [0, 0, -9.81]
        g -> n -> b.p
    }"""
    m = load_model_text(src)
    assert m.elements["n"].dim == 3 and m.elements["b.v"].dim == 3


def test_top_selection_and_search_path(tmp_path, monkeypatch):
    lib = tmp_path / "lib"
    lib.mkdir()
    (lib / "Spring.bg").write_text("component Spring {\n  param k = 1\n  0 a\n  C c = 1/k\n  a -> c\n"
                                   "  port p : translational = a\n}\n")
    model = tmp_path / "m" / "use.bg"
    model.parent.mkdir()
    model.write_text("import Spring\ncomponent A {\n  Sf s = 1\n  Spring sp\n  s -> sp.p\n}\n"
                     "component B {\n  Se s = 1\n  Spring sp\n  s -> sp.p\n}\n")
    with pytest.raises(ElaborationError, match="cannot find 'Spring.bg'"):
        load_model(model)
    monkeypatch.setenv("BONDGRAPH_PATH", str(lib))
    assert load_model(model).name == "B"          # no model block: the last component
    assert load_model(model, top="A").name == "A"
    assert "sp.k" in load_model(model, top="A").parameters


def test_cyclic_import_points_at_import_line(tmp_path):
    (tmp_path / "a.bg").write_text("import b\ncomponent A {\n}\n")
    (tmp_path / "b.bg").write_text("# b imports a\nimport a\ncomponent B {\n}\n")
    with pytest.raises(ElaborationError) as info:
        load_model(tmp_path / "a.bg")
    d = info.value.diagnostics[0]
    assert "cyclic import" in d.message
    assert d.span.file.endswith("b.bg") and (d.span.line, d.span.column) == (2, 1)


def test_causality_fixed_and_preferred():
    src = """model F {
        Se U = 1
        1 j
        R r = 1
        I L = 1
        U ->| j fixed
        j |-> L
        j -> r
    }"""
    m = load_model_text(src)
    assert m.bonds[0].effort_from is m.elements["U"] and m.bonds[0].fixed
    assert m.bonds[1].effort_from is m.elements["L"] and not m.bonds[1].fixed


def test_rlc_compiles_and_simulates():
    pytest.importorskip("bondgraph.simulate")
    from bondgraph.causality import assign_causality
    from bondgraph.equations import derive_equations
    from bondgraph.simulate import simulate

    m = load_model(BG / "rlc.bg")
    system = derive_equations(assign_causality(m))
    R, L, C = 10.0, 3e-4, 4.7e-6
    res = simulate(system, 2e-3, step=1e-5)
    t = np.asarray(res.time)
    uc = np.asarray(res["u_C"]).ravel()
    # underdamped series RLC, step of 1 V from rest
    a = R / (2 * L)
    w0 = 1 / math.sqrt(L * C)
    wd = math.sqrt(w0 ** 2 - a ** 2)
    exact = 1 - np.exp(-a * t) * (np.cos(wd * t) + a / wd * np.sin(wd * t))
    assert np.max(np.abs(uc - exact)) < 1e-3


def test_dc_motor_simulates():
    from bondgraph.causality import assign_causality
    from bondgraph.equations import derive_equations
    from bondgraph.simulate import simulate

    m = load_model(BG / "dcmotor.bg")
    res = simulate(derive_equations(assign_causality(m)), 0.5)
    w = np.asarray(res["omega_load"]).ravel()
    assert np.all(np.isfinite(w)) and w[-1] > 0


# ------------------------------------------------- signal statement, options, data overrides
SIGNAL_MODEL = """
model Sig {
    1 j
    Se src = 1
    I m = 2
    src -> j
    j -> m
    integrate theta = flow(j)
    signal R = rotz(theta) "a rotation computed once"
    signal R2 = R * R
    for i in 1..3 {
        signal a[i] = i * theta
    }
    signal total = a[1] + a[2] + a[3]
    output c = R2[1, 1]
    output s = total
}
"""


def test_signal_statement_maps_to_model_define():
    m = load_model_text(SIGNAL_MODEL)
    assert list(m.definitions) == ["R", "R2", "a[1]", "a[2]", "a[3]", "total"]
    syms, exprs, span = m.definitions["R"]
    assert syms.shape == (3, 3) and syms[0, 0].name == "R[0,0]"
    theta = m.integrators["theta"].symbol
    assert sp.simplify(exprs[0, 0] - sp.cos(theta)) == 0
    assert span.line == 9
    # R2 is written with the symbols of R, not with R's expanded expression
    assert exprs_free(m.definitions["R2"][1]) <= {s for s in m.definitions["R"][0]}
    assert m.definitions["total"][1][0, 0] == sum(m.definitions[f"a[{i}]"][0][0, 0] for i in (1, 2, 3))
    assert m.outputs["c"].expr[0, 0] == m.definitions["R2"][0][0, 0]


def exprs_free(mat):
    return set().union(*(e.free_symbols for e in mat))


def test_signal_values_simulate():
    from bondgraph import compile_model, simulate

    res = simulate(compile_model(load_model_text(SIGNAL_MODEL)), 1.0, step=0.25, backend="numpy")
    theta = res.time ** 2 / 4  # d2theta/dt2 = 1/2
    assert np.allclose(res["c"], np.cos(2 * theta), atol=1e-6)
    assert np.allclose(res["s"], 6 * theta, atol=1e-6)


def test_signal_in_instances_and_errors():
    text = """
    component Rot { integrate q = 1
                    signal R = rotx(q) }
    model M { Rot r
              signal R0 = r.R * r.R
              output x = R0[2, 2] }
    """
    m = load_model_text(text)
    assert "r.R" in m.definitions and "R0" in m.definitions
    with pytest.raises(ElaborationError, match="duplicate name 'x'"):
        load_model_text("model M { let x = 1\n signal x = 2\n Se s = x; 1 j; s -> j }")
    with pytest.raises(ElaborationError, match="undefined name 'y'"):
        load_model_text("model M { signal x = y\n Se s = x; 1 j; s -> j }")
    with pytest.raises(Exception, match="reserved word"):
        load_model_text("model M { let signal = 1 }")


def test_element_options_reach_the_model():
    m = load_model_text("""
    model M {
        integrate q = 1
        1 a : rot3
        0 b : rot3
        MTF r(orthogonal = 1) = rotz(q)
        R e(causality = resistance) = skew([1, 2, 3])
        Sf s : rot3 = [0, 0, 1]
        s -> a; a -> r -> b; b -> e
    }""")
    assert m.elements["r"].options["orthogonal"] is True
    assert m.elements["e"].options["causality"] == "resistance"
    with pytest.raises(ElaborationError, match="unknown option 'orthogonl'.*did you mean 'orthogonal'"):
        load_model_text("model M { Se s = 1; 1 j; TF t(orthogonl = 1) = 2; 1 k; R r = 1\n s -> j -> t -> k -> r }")
    with pytest.raises(ElaborationError, match="option 'causality' is one of resistance, conductance"):
        load_model_text("model M { Se s = 1; 1 j; R r(causality = fast) = 1\n s -> j -> r }")
    with pytest.raises(ElaborationError, match="Se takes no options"):
        load_model_text("model M { Se s(x = 1) = 1; 1 j; R r = 1\n s -> j -> r }")


def test_data_override_at_load_time_and_per_instance(tmp_path):
    (tmp_path / "t.json").write_text('{"k": [1, 2, 3]}')
    (tmp_path / "u.json").write_text('{"k": [7, 8]}')
    text = """
    component Cell { data D = "t.json"
                  param n = len(D.k)
                  Se s = D.k[n]; 1 j; R r = 1; s -> j -> r }
    model M { data D = "t.json"
              data E = "u.json"
              Cell c1
              Cell c2(D = E)
              output m1 = c1.n
              output m2 = c2.n }
    """
    f = tmp_path / "m.bg"
    f.write_text(text)
    m = load_model(f)
    assert m.parameters["c1.n"].value == 3 and m.parameters["c2.n"].value == 2
    m = load_model(f, data={"D": {"k": [5]}})
    assert m.parameters["c1.n"].value == 1 and m.elements["c1.s"].value[0, 0] == 5
    m = load_model(f, data={"D": str(tmp_path / "u.json")})
    assert m.parameters["c1.n"].value == 2
    with pytest.raises(ElaborationError, match="unknown data table 'Z'"):
        load_model(f, data={"Z": {}})
    with pytest.raises(ElaborationError, match="must be a table"):
        load_model(f, data={"D": 3})
    with pytest.raises(ElaborationError, match="is a data table"):
        load_model_text("component Cell { data D = \"x.json\" }\nmodel M { Cell c(D = 1) }")


def test_bound_parameter_expressions_follow_the_parent():
    m = load_model_text("""
    component Inner { param k = 1
                      Se s = k; 1 j; R r = 1; s -> j -> r }
    model M { param a = 2
              Inner x(k = 3 * a)
              Inner y(k = 4) }
    """)
    assert "x.k" not in m.parameters and "y.k" in m.parameters
    a = m.parameters["a"].symbol
    assert m.elements["x.s"].value[0, 0] == 3 * a


def test_output_and_integrator_units_in_brackets():
    from bondgraph.lang import load_model_text

    text = """model M {
    input U [V] = 1 V
    Se s = U
    1 j
    R r = 2 Ohm
    s -> j; j -> r
    output i [A] = flow(r)
    integrate energy [J] = effort(r) * flow(r)
    for k in 1..2 {
        output z[k] [A] = flow(r) * k
    }
}
"""
    m = load_model_text(text, "units.bg")
    assert m.outputs["i"].unit == "A" and m.outputs["z[2]"].unit == "A"
    assert m.integrators["energy"].unit == "J"
    # compound units, even where an element has the name of a unit (s)
    m = load_model_text("""model N {
    Se s = 1 V
    1 j
    R r = 2 Ohm
    s -> j; j -> r
    output w [rad/s] = flow(r)
    output a [m/s^2] = flow(r)
}""", "units2.bg")
    assert m.outputs["w"].unit == "rad/s" and m.outputs["a"].unit == "m/s^2"
