"""Round trip: every model of the core-engine tests, written as ``.bg``, gives the same equations.

Each model of ``tests/test_engine.py`` is built twice: with the Python API
(``bondgraph.model.Model``, the builders of ``test_engine`` where they exist)
and from its ``.bg`` twin in ``tests/bg/roundtrip/``.  Both are compiled and
compared as equations, never as generated text:

* the same states (by name; the pendulum's library names are mapped explicitly),
  the same initial state, inputs, outputs and parameter values;
* the same causality: the same storage elements in derivative causality and the
  same algebraic-loop blocks (count and sizes);
* the same ``der(x)`` and outputs at 20 random ``(t, x, u)`` points, to 1e-12
  relative to the size of the vector;
* for the conflicts, the same :class:`~bondgraph.errors.CausalityError` naming the
  same elements, the ``.bg`` one starting with ``file:line:col:``.
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import sympy as sp

import test_engine as eng  # the Python-API builders of the core-engine tests
from bondgraph import compile_model, load_model
from bondgraph.causality import assign_causality
from bondgraph.codegen.python import generate_python
from bondgraph.errors import CausalityError
from bondgraph.mechanics import add_serial_chain
from bondgraph.model import Model

BG = Path(__file__).resolve().parent / "bg" / "roundtrip"
N_POINTS = 20
RTOL = 1e-12


# ----------------------------------------------- Python-API twins not in test_engine as functions
# (test_engine builds these inside its test functions; same elements, names and values here)
def two_inertias_model():
    m = Model("two")
    j1, j2 = m.junction1("j1"), m.junction1("j2")
    m.bond(m.Se("F", sp.sin(m.t)), j1)
    m.bond(j1, m.I("I1", 2.0))
    tf = m.TF("tf", 3.0)
    m.bond(j1, tf)
    m.bond(tf, j2)
    m.bond(j2, m.I("I2", 0.5))
    m.output("v2", m.flow(j2))
    return m


def three_inertias_model():
    m = Model("three")
    js = [m.junction1(f"j{k}") for k in range(3)]
    m.bond(m.Se("F", 1.0), js[0])
    for k, (inertance, jn) in enumerate(zip((1.0, 0.3, 0.2), js)):
        m.bond(jn, m.I(f"I{k + 1}", inertance))
    for k, n in enumerate((2.0, 0.5)):
        tf = m.TF(f"tf{k}", n)
        m.bond(js[k], tf)
        m.bond(tf, js[k + 1])
    return m


def nonlinear_spring_model():
    k, mass = 4.0, 0.5
    m = Model("duffing")
    j = m.junction1("j")
    m.bond(j, m.I("mass", mass, initial=0.3))
    m.bond(j, m.C("spring", law=lambda q: k * q ** 3, initial=0.2))
    return m


def two_sf_conflict_model():
    m = Model("bad")
    j = m.junction1("j")
    m.bond(m.Sf("pump_a", 1.0), j)
    m.bond(m.Sf("pump_b", 2.0), j)
    m.bond(j, m.R("r", 1.0))
    return m


def two_se_conflict_model():
    m = Model("bad")
    j = m.junction0("node")
    m.bond(m.Se("batt1", 1.0), j)
    m.bond(m.Se("batt2", 2.0), j)
    m.bond(j, m.C("c", 1.0))
    return m


def rigid_body_model():
    m = Model("body")
    w = m.junction1("w", 3)
    Jm = sp.diag(1.0, 2.0, 3.0)
    body = m.I("J", Jm, dim=3, initial=list(Jm * sp.Matrix([0.3, 1.0, -0.5])))
    m.bond(w, body)
    eng.add_ejs_t(m, "ejs", w, m.state(body))
    m.output("omega", m.flow(w))
    return m


def pendulum_chain(n_links: int) -> dict:
    """The chain of ``test_pendulums_from_rigid_links_match_lagrange``."""
    links = [eng._link(np.pi / 2, 0.0, 1.0, 0.25, (0.01, 0.02, 0.03))]
    if n_links == 2:
        links.append(eng._link(0.0, 0.5, 0.7, 0.2, (0.005, 0.01, 0.012)))
    return eng._chain_dict(links)


def pendulum_model(n_links: int) -> Model:
    m = Model(f"pendulum{n_links}")
    add_serial_chain(m, pendulum_chain(n_links))
    return m


def pendulum_names(n_links: int) -> dict[str, str]:
    """Python-API name -> name in ``pendulum.bg`` (library/mdh_chain.bg instance paths)."""
    names = {}
    for i in range(1, n_links + 1):
        names[f"link{i}.joint.v"] = f"arm.joint[{i}].joint.v"  # generalised joint velocity
        names[f"link{i}.q"] = f"arm.joint[{i}].q"                # joint angle
        names[f"link{i}.J"] = f"arm.link[{i}].inertia"           # rotational inertia
        names[f"link{i}.m"] = f"arm.link[{i}].mass"              # translational inertia
        names[f"q{i}"] = f"q[{i}]"
        names[f"w{i}"] = f"w[{i}]"
    return names


# ------------------------------------------------------------------ cases
# id -> (Python-API model builder, .bg file, load_model keywords, Python name -> .bg name)
CASES = {
    "rlc": (eng.rlc_model, "rlc.bg", {}, {}),
    "dc_motor": (eng.dc_motor_model, "dc_motor.bg", {}, {}),
    "two_inertias": (two_inertias_model, "two_inertias.bg", {}, {}),
    "three_inertias": (three_inertias_model, "three_inertias.bg", {}, {}),
    "wheatstone": (lambda: eng.wheatstone([1.0, 2.0, 3.0, 4.0, 5.0], 10.0), "wheatstone.bg", {}, {}),
    "wheatstone_nonlinear": (lambda: eng.wheatstone([1.0, 2.0, 3.0, 4.0, None], 10.0, law5=lambda f: f + f ** 3),
                             "wheatstone_nonlinear.bg", {}, {}),
    "rigid_body": (rigid_body_model, "rigid_body.bg", {}, {}),
    "pendulum1": (lambda: pendulum_model(1), "pendulum.bg", {"data": {"P": pendulum_chain(1)}}, pendulum_names(1)),
    "pendulum2": (lambda: pendulum_model(2), "pendulum.bg", {"data": {"P": pendulum_chain(2)}}, pendulum_names(2)),
    "nonlinear_spring": (nonlinear_spring_model, "nonlinear_spring.bg", {}, {}),
}

CONFLICTS = {
    "two_sf_on_junction1": (two_sf_conflict_model, "conflict_two_sf.bg", {"pump_a", "pump_b", "j"}),
    "two_se_on_junction0": (two_se_conflict_model, "conflict_two_se.bg", {"batt1", "batt2", "node"}),
}

_compiled: dict = {}


def compiled(case: str):
    """(Python-API system, .bg system, name map), compiled once per case."""
    if case not in _compiled:
        build, bg, kw, names = CASES[case]
        _compiled[case] = (compile_model(build()), compile_model(load_model(BG / bg, **kw)), names)
    return _compiled[case]


def _map(names: dict, name: str) -> str:
    return names.get(name, name)


def _param_vector(system) -> np.ndarray:
    return np.array([float(v) for _n, _s, v, _u in system.parameters], dtype=float)


def _close(a, b, what: str):
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    assert a.shape == b.shape, what
    scale = max(np.max(np.abs(a), initial=0.0), np.max(np.abs(b), initial=0.0), 1e-300)
    err = np.max(np.abs(a - b), initial=0.0)
    assert err <= RTOL * scale, f"{what}: max difference {err:.3e} (scale {scale:.3e})"


# ------------------------------------------------------------------ tests
@pytest.mark.parametrize("case", list(CASES))
def test_same_states_inputs_outputs_and_parameters(case):
    py, bg, names = compiled(case)
    assert [_map(names, n) for n in py.state_names] == bg.state_names
    assert [_map(names, n) for n in py.input_names] == bg.input_names
    # every Python output exists in the .bg; the .bg may add the outputs that library
    # components declare, under their instance paths (``arm.q[1]``)
    outs = [_map(names, n) for n in py.output_names]
    assert set(outs) <= set(bg.output_names)
    assert all("." in n for n in set(bg.output_names) - set(outs))
    # every parameter of the Python model exists in the .bg with the same value (the
    # .bg may hold more: plain numbers passed to library instances become tunable)
    bg_params = bg.parameter_values()
    for n, v in py.parameter_values().items():
        assert bg_params[_map(names, n)] == pytest.approx(v, rel=1e-15, abs=0)
    _close(py.initial_state(), bg.initial_state(), "initial state")
    assert py.has_mass_matrix == bg.has_mass_matrix


@pytest.mark.parametrize("case", list(CASES))
def test_same_causality(case):
    py, bg, names = compiled(case)
    der_py = {_map(names, e.name) for e in py.causal_graph.derivative}
    der_bg = {e.name for e in bg.causal_graph.derivative}
    assert der_py == der_bg
    assert sorted(b.size for b in py.blocks) == sorted(b.size for b in bg.blocks)
    assert sorted(b.linear for b in py.blocks) == sorted(b.linear for b in bg.blocks)


@pytest.mark.parametrize("case", list(CASES))
def test_same_derivatives_and_outputs_at_random_points(case):
    py, bg, names = compiled(case)
    f_py, f_bg = generate_python(py), generate_python(bg)
    p_py, p_bg = _param_vector(py), _param_vector(bg)
    # Python output k is .bg output sel[k]
    sel = [bg.output_names.index(_map(names, n)) for n in py.output_names]
    angles = np.array([s.kind == "integrator" for s in py.states])  # joint angles: a full turn
    rng = np.random.default_rng(20240611)
    for _ in range(N_POINTS):
        t = rng.uniform(0.0, 10.0)
        x = np.where(angles, rng.uniform(-np.pi, np.pi, len(py.states)), rng.uniform(-2.0, 2.0, len(py.states)))
        u = rng.uniform(-5.0, 5.0, len(py.inputs))
        _close(f_py.derivatives(t, x, u, p_py), f_bg.derivatives(t, x, u, p_bg), f"der(x) at t={t:.3f}")
        y_py, y_bg = f_py.outputs(t, x, u, p_py), f_bg.outputs(t, x, u, p_bg)
        _close(y_py, np.asarray(y_bg)[sel], f"outputs at t={t:.3f}")


def test_pendulum_default_table_is_the_double_pendulum():
    """pendulum.bg without a data override reads pendulum2.json, the double pendulum."""
    table = json.loads((BG / "pendulum2.json").read_text())
    assert table == pendulum_chain(2)
    default = compile_model(load_model(BG / "pendulum.bg"))
    assert default.state_names == compiled("pendulum2")[1].state_names


def _involved(err: CausalityError) -> set[str]:
    return set(re.findall(r"'([^']+)'", err.diagnostics[0].message))


@pytest.mark.parametrize("case", list(CONFLICTS))
def test_conflicts_raise_the_same_causality_error(case):
    build, bg, expected = CONFLICTS[case]
    with pytest.raises(CausalityError) as e_py:
        assign_causality(build())
    path = BG / bg
    with pytest.raises(CausalityError) as e_bg:
        compile_model(load_model(path))
    assert _involved(e_py.value) == _involved(e_bg.value) == expected
    assert e_py.value.diagnostics[0].message == e_bg.value.diagnostics[0].message
    # the .bg error points at the junction's declaration: file:line:col:
    msg = str(e_bg.value)
    assert msg.startswith(f"{path}:")
    m = re.match(re.escape(str(path)) + r":(\d+):(\d+): ", msg)
    assert m, msg
    junction = e_bg.value.diagnostics[0].path
    line = path.read_text().splitlines()[int(m.group(1)) - 1]
    assert re.match(rf"\s*[01]\s+{junction}\b", line), line
    # every element it names has a note pointing at its own line
    notes = {d.path for d in e_bg.value.diagnostics[1:] if d.span is not None}
    assert notes == expected - {junction}
