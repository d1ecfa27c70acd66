"""Core engine against exact references (analytic solutions, matrix exponentials,
nodal analysis, an independent Lagrange model).  Tolerances are stated per test."""
import json
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sla
import sympy as sp

from bondgraph.causality import assign_causality
from bondgraph.equations import compile_model
from bondgraph.errors import BondGraphError, CausalityError
from bondgraph.mechanics import add_ejs_t, add_serial_chain, cross
from bondgraph.model import Model
from bondgraph.simulate import SolverOptions, simulate

TIGHT = SolverOptions(method="DOP853", rtol=1e-11, atol=1e-13)
ROOT = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------- RLC
def rlc_model(R=1.0, L=0.5, C=0.1, U=1.0):
    m = Model("rlc")
    pR, pL, pC = m.parameter("R", R), m.parameter("L", L), m.parameter("C", C)
    u = m.input("U", U)
    j = m.junction1("j")
    m.bond(m.Se("src", u), j)
    m.bond(j, m.R("Rr", pR))
    m.bond(j, m.I("Li", pL))
    m.bond(j, m.C("Cc", pC))
    m.output("i", m.flow(m.element("Li")))
    return m


def test_series_rlc_step_matches_analytic():
    R, L, C, U = 1.0, 0.5, 0.1, 2.0
    system = compile_model(rlc_model(R, L, C, U))
    assert system.state_names == ["Li.p", "Cc.q"]
    res = simulate(system, 5.0, step=0.01, options=TIGHT, backend="numpy")
    t = res.time
    a = R / (2 * L)
    wd = np.sqrt(1 / (L * C) - a * a)
    i_exact = U / (L * wd) * np.exp(-a * t) * np.sin(wd * t)
    q_exact = C * U * (1 - np.exp(-a * t) * (np.cos(wd * t) + a / wd * np.sin(wd * t)))
    assert np.max(np.abs(res["i"] - i_exact)) < 1e-8
    assert np.max(np.abs(res["Li.p"] - L * i_exact)) < 1e-8
    assert np.max(np.abs(res["Cc.q"] - q_exact)) < 1e-8


def test_rlc_parameters_and_inputs_override():
    system = compile_model(rlc_model())
    res = simulate(system, 2.0, params={"R": 3.0, "C": 0.05}, inputs={"U": "0.5"}, options=TIGHT, backend="numpy")
    # overdamped check against the matrix exponential of the linear model
    R, L, C, U = 3.0, 0.5, 0.05, 0.5
    A = np.array([[-R / L, -1 / C], [1 / L, 0.0]])
    B = np.array([U, 0.0])
    x = np.array([np.linalg.solve(A, (sla.expm(A * t) - np.eye(2)) @ B) for t in res.time])
    assert np.max(np.abs(res.states - x)) < 1e-9


# -------------------------------------------------------------- DC motor
MOTOR = dict(Ra=1.2, La=0.3e-3, Km=0.05, Ia=1.2e-5, Bm=1e-6, K=50.0, kr=100.0, J=0.01, B=0.01)


def dc_motor_model():
    m = Model("dc_motor")
    p = {k: m.parameter(k, v) for k, v in MOTOR.items()}
    u = m.input("U", 0.0)
    je = m.junction1("elec")
    m.bond(m.Se("U_src", u), je)
    m.bond(je, m.R("Ra_", p["Ra"]))
    m.bond(je, m.I("La_", p["La"]))
    gy = m.GY("Km_", p["Km"])
    m.bond(je, gy)
    jm = m.junction1("mech")
    m.bond(gy, jm)
    m.bond(jm, m.I("Ia_", p["Ia"]))
    m.bond(jm, m.R("Bm_", p["Bm"]))
    shaft = m.junction0("shaft")
    m.bond(jm, shaft)
    m.bond(shaft, m.C("K_", 1 / p["K"]))
    tf = m.TF("kr_", 1 / p["kr"])  # omega_load = omega_motor / kr
    m.bond(shaft, tf)
    jl = m.junction1("load")
    m.bond(tf, jl)
    m.bond(jl, m.I("J_", p["J"]))
    m.bond(jl, m.R("B_", p["B"]))
    m.output("i", m.flow(m.element("La_")))
    m.output("omega_m", m.flow(jm))
    m.output("omega_load", m.flow(jl))
    return m


def motor_linear_model():
    Ra, La, Km, Ia, Bm, K, kr, J, B = (MOTOR[k] for k in ("Ra", "La", "Km", "Ia", "Bm", "K", "kr", "J", "B"))
    # x = [pLa, pIa, q_shaft, pJ]
    A = np.array([
        [-Ra / La, -Km / Ia, 0.0, 0.0],
        [Km / La, -Bm / Ia, -K, 0.0],
        [0.0, 1 / Ia, 0.0, -kr / J],
        [0.0, 0.0, kr * K, -B / J],
    ])
    Bv = np.array([1.0, 0.0, 0.0, 0.0])
    return A, Bv


def test_dc_motor_against_matrix_exponential():
    system = compile_model(dc_motor_model())
    assert system.state_names == ["La_.p", "Ia_.p", "K_.q", "J_.p"]
    A, Bv = motor_linear_model()
    U = 12.0
    res = simulate(system, 0.05, step=1e-4, inputs={"U": U}, options=SolverOptions("Radau", 1e-10, 1e-14),
                   backend="numpy")
    x = np.array([np.linalg.solve(A, (sla.expm(A * t) - np.eye(4)) @ (Bv * U)) for t in res.time])
    scale = np.max(np.abs(x), axis=0)
    assert np.max(np.abs(res.states - x) / scale) < 1e-6


def test_dc_motor_steady_state_speed():
    system = compile_model(dc_motor_model())
    U = 6.0
    Ra, Km, Bm, kr, B = (MOTOR[k] for k in ("Ra", "Km", "Bm", "kr", "B"))
    w_m = Km * U / (Ra * (Bm + B / kr ** 2) + Km ** 2)  # torque balance at rest
    res = simulate(system, 30.0, inputs={"U": U}, options=SolverOptions("LSODA", 1e-9, 1e-12), backend="numpy")
    assert abs(res["omega_m"][-1] - w_m) / w_m < 1e-6
    assert abs(res["omega_load"][-1] - w_m / kr) / (w_m / kr) < 1e-6


def test_dc_motor_linearisation_equals_hand_derived_matrix():
    system = compile_model(dc_motor_model())
    A, B, C, D = system.linearize(backend="numpy")
    A_ref, B_ref = motor_linear_model()
    assert np.allclose(A, A_ref, rtol=1e-6, atol=1e-6 * np.abs(A_ref).max())
    assert np.allclose(B[:, 0], B_ref, rtol=1e-6, atol=1e-9)


# ---------------------------------------------------- derivative causality
def test_two_inertias_joined_by_tf_equal_one_equivalent_inertia():
    I1, I2, n = 2.0, 0.5, 3.0
    m = Model("two")
    j1, j2 = m.junction1("j1"), m.junction1("j2")
    m.bond(m.Se("F", sp.sin(m.t)), j1)
    m.bond(j1, m.I("I1", I1))
    tf = m.TF("tf", n)
    m.bond(j1, tf)
    m.bond(tf, j2)
    m.bond(j2, m.I("I2", I2))
    m.output("v2", m.flow(j2))
    cg = assign_causality(m)
    assert [e.name for e in cg.derivative] == ["I2"]
    system = compile_model(m)
    assert system.state_names == ["I1.p"] and system.has_mass_matrix
    res = simulate(system, 3.0, options=TIGHT, backend="numpy")
    Ieq = I1 + n * n * I2
    v1 = (1 - np.cos(res.time)) / Ieq  # Ieq dv/dt = sin t
    assert np.max(np.abs(res["I1.p"] / I1 - v1)) < 1e-9
    assert np.max(np.abs(res["v2"] - n * v1)) < 1e-9


def test_chain_of_three_inertias():
    I1, I2, I3, n1, n2 = 1.0, 0.3, 0.2, 2.0, 0.5
    m = Model("three")
    js = [m.junction1(f"j{k}") for k in range(3)]
    m.bond(m.Se("F", 1.0), js[0])
    for k, (I, jn) in enumerate(zip((I1, I2, I3), js)):
        m.bond(jn, m.I(f"I{k + 1}", I))
    for k, n in enumerate((n1, n2)):
        tf = m.TF(f"tf{k}", n)
        m.bond(js[k], tf)
        m.bond(tf, js[k + 1])
    system = compile_model(m)
    assert system.state_names == ["I1.p"]
    res = simulate(system, 2.0, options=TIGHT, backend="numpy")
    Ieq = I1 + n1 ** 2 * I2 + (n1 * n2) ** 2 * I3
    assert np.max(np.abs(res["I1.p"] / I1 - res.time / Ieq)) < 1e-10


# ------------------------------------------------------ algebraic loops
def wheatstone(Rs, U=10.0, law5=None):
    m = Model("bridge")
    A, Bn, Cn = m.junction0("A"), m.junction0("B"), m.junction0("C")
    m.bond(m.Se("U", U), A)

    def branch(name, x, y, R, law=None):
        j = m.junction1(f"j{name}")
        m.bond(x, j)
        m.bond(j, m.R(name, R, law=law) if law is None else m.R(name, law=law))
        m.bond(j, y)

    branch("R1", A, Bn, Rs[0])
    branch("R2", A, Cn, Rs[1])
    m.bond(Bn, m.R("R3", Rs[2]))
    m.bond(Cn, m.R("R4", Rs[3]))
    branch("R5", Bn, Cn, Rs[4], law5)
    for k in range(1, 6):
        m.output(f"i{k}", m.flow(m.element(f"R{k}")))
    return m


def test_wheatstone_bridge_linear_loop_solved_exactly():
    Rs = [1.0, 2.0, 3.0, 4.0, 5.0]
    U = 10.0
    system = compile_model(wheatstone(Rs, U))
    assert system.blocks and all(b.linear for b in system.blocks)
    # nodal analysis: unknown potentials of B and C (A = U, D = 0)
    g = [1 / r for r in Rs]
    G = np.array([[g[0] + g[2] + g[4], -g[4]], [-g[4], g[1] + g[3] + g[4]]])
    vb, vc = np.linalg.solve(G, [g[0] * U, g[1] * U])
    expect = [(U - vb) * g[0], (U - vc) * g[1], vb * g[2], vc * g[3], (vb - vc) * g[4]]
    from bondgraph.codegen.python import generate_python

    y = generate_python(system).outputs(0.0, np.zeros(0), np.zeros(0), np.zeros(0))
    assert np.allclose(y, expect, rtol=1e-13, atol=0)


def test_nonlinear_algebraic_loop_is_solved_and_reported():
    from scipy.optimize import fsolve

    Rs = [1.0, 2.0, 3.0, 4.0, None]
    U = 10.0
    system = compile_model(wheatstone(Rs, U, law5=lambda f: f + f ** 3))
    assert any(not b.linear for b in system.blocks)
    assert any("nonlinear algebraic loop" in n for n in system.notes)

    def kcl(v):
        vb, vc = v
        i5 = np.cbrt((vb - vc) / 2 + np.sqrt(((vb - vc) / 2) ** 2 + 1 / 27)) + \
            np.cbrt((vb - vc) / 2 - np.sqrt(((vb - vc) / 2) ** 2 + 1 / 27))  # f + f^3 = vb - vc
        return [(U - vb) / Rs[0] - vb / Rs[2] - i5, (U - vc) / Rs[1] - vc / Rs[3] + i5]

    vb, vc = fsolve(kcl, [5.0, 5.0], xtol=1e-14)
    from bondgraph.codegen.python import generate_python

    y = generate_python(system).outputs(0.0, np.zeros(0), np.zeros(0), np.zeros(0))
    assert abs(y[2] - vb / Rs[2]) < 1e-10 and abs(y[3] - vc / Rs[3]) < 1e-10


# ------------------------------------------------------------ rigid body
def rigid_body(J, w0):
    m = Model("body")
    w = m.junction1("w", 3)
    Jm = sp.diag(*J)
    body = m.I("J", Jm, dim=3, initial=list(Jm * sp.Matrix(w0)))
    m.bond(w, body)
    add_ejs_t(m, "ejs", w, m.state(body))
    m.output("omega", m.flow(w))
    return compile_model(m)


def test_torque_free_body_conserves_energy_and_momentum():
    J = (1.0, 2.0, 3.0)
    system = rigid_body(J, (0.3, 1.0, -0.5))
    res = simulate(system, 20.0, step=0.01, options=SolverOptions("DOP853", 1e-13, 1e-15), backend="numpy")
    p = res.states
    energy = 0.5 * np.sum(p * p / np.array(J), axis=1)
    h = np.linalg.norm(p, axis=1)
    assert np.max(np.abs(energy / energy[0] - 1)) < 1e-9
    assert np.max(np.abs(h / h[0] - 1)) < 1e-9


def test_intermediate_axis_flips_major_axis_stable():
    J = (1.0, 2.0, 3.0)
    inter = simulate(rigid_body(J, (1e-3, 1.0, 1e-3)), 60.0, step=0.01, options=TIGHT, backend="numpy")
    wy = inter["omega[1]"]
    assert wy[0] > 0.99 and wy.min() < -0.99  # tennis-racket flip
    major = simulate(rigid_body(J, (1e-3, 1e-3, 1.0)), 60.0, step=0.01, options=TIGHT, backend="numpy")
    assert major["omega[2]"].min() > 0.999  # spin about the major axis stays put


# --------------------------------------------- pendulums from rigid links
def _chain_dict(links, gravity=(0, 0, -9.81)):
    return {"gravity": list(gravity), "joints": links, "tip": {"alpha": 0.0, "a": 0.4, "d": 0.0}}


def _link(alpha, a, m, l, I):
    return {"alpha": alpha, "a": a, "d": 0.0, "theta_offset": 0.0, "mass": m,
            "com": [l, 0.0, 0.0], "inertia": [[I[0], 0, 0], [0, I[1], 0], [0, 0, I[2]]]}


@pytest.mark.parametrize("n_links", [1, 2])
def test_pendulums_from_rigid_links_match_lagrange(n_links):
    from bondgraph.reference import LagrangeModel

    # horizontal joint axes: the first joint's z axis is rotated onto the world y axis
    links = [_link(np.pi / 2, 0.0, 1.0, 0.25, (0.01, 0.02, 0.03))]
    if n_links == 2:
        links.append(_link(0.0, 0.5, 0.7, 0.2, (0.005, 0.01, 0.012)))
    chain = _chain_dict(links)
    m = Model(f"pendulum{n_links}")
    add_serial_chain(m, chain)
    system = compile_model(m)
    assert system.has_mass_matrix  # link inertias are in derivative causality
    q0 = [0.7, -0.4][:n_links]
    init = {f"link{i + 1}.q": q0[i] for i in range(n_links)}
    res = simulate(system, 2.0, step=0.01, initial=init, options=TIGHT, backend="numpy")
    ref = LagrangeModel.from_dict(chain).simulate((0.0, 2.0), q0, [0.0] * n_links, t_eval=res.time,
                                                  rtol=1e-12, atol=1e-13)
    for i in range(n_links):
        assert np.max(np.abs(res[f"q{i + 1}"] - ref.q[:, i])) < 1e-7


# ------------------------------------------------------------- conflicts
def test_two_flow_sources_on_a_one_junction_conflict_names_both():
    m = Model("bad")
    j = m.junction1("j")
    m.bond(m.Sf("pump_a", 1.0), j)
    m.bond(m.Sf("pump_b", 2.0), j)
    m.bond(j, m.R("r", 1.0))
    with pytest.raises(CausalityError) as e:
        assign_causality(m)
    msg = str(e.value)
    assert "pump_a" in msg and "pump_b" in msg and "'j'" in msg


def test_two_effort_sources_on_a_zero_junction_conflict():
    m = Model("bad")
    j = m.junction0("node")
    m.bond(m.Se("batt1", 1.0), j)
    m.bond(m.Se("batt2", 2.0), j)
    m.bond(j, m.C("c", 1.0))
    with pytest.raises(CausalityError) as e:
        assign_causality(m)
    assert "batt1" in str(e.value) and "batt2" in str(e.value)


def test_causality_can_be_inspected_and_preferred():
    m = rlc_model()
    cg = assign_causality(m)
    by_name = {b.name: b for b in m.bonds}
    assert cg.effort_setter[by_name["src"]].name == "src"  # Se sets effort
    assert cg.effort_setter[by_name["Li"]].name == "j"     # integral I receives effort
    assert cg.causal_stroke(by_name["Li"]).name == "Li"
    # a preference is honoured where it is possible
    m2 = wheatstone([1.0, 2.0, 3.0, 4.0, 5.0])
    b3 = [b for b in m2.bonds if b.name == "R3"][0]
    b3.effort_from = m2.element("B")
    assert assign_causality(m2).effort_setter[b3].name == "B"
    # a fixed request that contradicts a source is a conflict that names it
    m3 = rlc_model()
    bs = [b for b in m3.bonds if b.name == "src"][0]
    bs.effort_from, bs.fixed = m3.element("j"), True
    with pytest.raises(CausalityError) as e:
        assign_causality(m3)
    assert "src" in str(e.value)


def test_higher_index_model_is_refused_with_a_clear_error():
    # a capacitor forced into derivative causality on a 0-junction with a current source and a
    # resistor: its voltage would need its own second derivative
    m = Model("bad_index")
    node = m.junction0("node")
    m.bond(m.Sf("src", sp.sin(m.t)), node)
    m.bond(node, m.R("r", 2.0))
    m.bond(node, m.C("cap", 0.1))
    b = [b for b in m.bonds if b.name == "cap"][0]
    b.effort_from, b.fixed = m.element("node"), True
    with pytest.raises(BondGraphError) as e:
        compile_model(m)
    assert "derivative" in str(e.value) and "cap" in str(e.value)


def test_inductor_forced_into_derivative_causality_gets_a_generalised_velocity():
    # the same series RLC with the inductor's stroke fixed the other way: the junction's
    # current becomes a generalised velocity and the dynamics are unchanged
    m = rlc_model(R=1.0, L=0.5, C=0.1, U=2.0)
    b = [b for b in m.bonds if b.name == "Li"][0]
    b.effort_from, b.fixed = m.element("Li"), True
    system = compile_model(m)
    assert [e.name for e in system.causal_graph.derivative] == ["Li"]
    res = simulate(system, 5.0, step=0.01, options=TIGHT, backend="numpy")
    a, wd = 1.0, np.sqrt(1 / (0.5 * 0.1) - 1.0)
    i_exact = 2.0 / (0.5 * wd) * np.exp(-a * res.time) * np.sin(wd * res.time)
    assert np.max(np.abs(res["i"] - i_exact)) < 1e-8


# ------------------------------------------------- laws, inputs, results
def test_nonlinear_spring_law_matches_direct_ode():
    from scipy.integrate import solve_ivp

    k, mass = 4.0, 0.5
    m = Model("duffing")
    j = m.junction1("j")
    m.bond(j, m.I("mass", mass, initial=0.3))
    m.bond(j, m.C("spring", law=lambda q: k * q ** 3, initial=0.2))
    system = compile_model(m)
    res = simulate(system, 3.0, step=0.01, options=TIGHT, backend="numpy")
    # the same physics written by hand: dp = -k q^3, dq = p / m
    ref = solve_ivp(lambda t, y: [-k * y[1] ** 3, y[0] / mass], (0, 3), [0.3, 0.2], t_eval=res.time,
                    rtol=1e-12, atol=1e-13)
    assert np.max(np.abs(res["mass.p"] - ref.y[0])) < 1e-9
    assert np.max(np.abs(res["spring.q"] - ref.y[1])) < 1e-9


def test_sampled_input_table_is_interpolated_and_csv_has_named_columns(tmp_path):
    system = compile_model(rlc_model(R=2.0, L=1.0, C=1e9))  # a huge C: an RL circuit
    tt = np.linspace(0, 4, 9)
    res = simulate(system, 4.0, step=0.01, inputs={"U": (tt, tt)}, options=TIGHT, backend="numpy")
    # L di/dt + R i = t  ->  i = t/R - L/R^2 (1 - exp(-R t / L))
    t = res.time
    i_exact = t / 2.0 - 0.25 * (1 - np.exp(-2.0 * t))
    assert np.max(np.abs(res["i"] - i_exact)) < 1e-6
    path = tmp_path / "out.csv"
    res.to_csv(path)
    header = path.read_text().splitlines()[0].split(",")
    assert header[:3] == ["time", "Li.p", "Cc.q"] and "i" in header and "U" in header
    data = np.loadtxt(path, delimiter=",", skiprows=1)
    assert np.allclose(data[:, header.index("i")], res["i"], rtol=1e-10, atol=1e-12)


def test_jacobian_sparsity_covers_the_numeric_jacobian():
    import sys

    sys.path.insert(0, str(ROOT / "tests" / "benchmarks"))
    from bench_engine import ladder

    system = compile_model(ladder(6))
    A, *_ = system.linearize(backend="numpy")
    S = system.jacobian_sparsity()
    assert np.all(S[np.abs(A) > 1e-9])          # every nonzero is predicted
    assert S.sum() < S.size                      # and the pattern is really sparse


def test_state_units_follow_the_domain_along_bonds():
    m = Model("units")
    j = m.junction1("j", domain="electrical")  # only the junction is tagged
    m.bond(m.Se("src", 1.0), j)
    m.bond(j, m.I("L", 0.5))
    m.bond(j, m.C("Cap", 0.1))
    gy = m.GY("k", 0.1)
    m.bond(j, gy)
    w = m.junction1("w", domain="rotational")
    m.bond(gy, w)
    m.bond(w, m.I("J", 0.01))
    system = compile_model(m)
    assert {s.name: s.unit for s in system.states} == {"L.p": "Wb", "Cap.q": "C", "J.p": "N*m*s"}


def test_damped_massless_joints_get_generalised_velocities():
    """A damper on a massless joint between rigid links: the default SCAP choice (damper in
    conductance) is higher-index; compile_model retries with a generalised velocity."""
    from bondgraph.reference import LagrangeModel

    links = [_link(np.pi / 2, 0.0, 1.0, 0.25, (0.01, 0.02, 0.03)),
             _link(0.0, 0.5, 0.7, 0.2, (0.005, 0.01, 0.012))]
    chain = _chain_dict(links)
    b = (0.3, 0.1)
    m = Model("damped")
    add_serial_chain(m, chain)
    for i in range(2):
        m.bond(m.element(f"link{i + 1}.joint"), m.R(f"link{i + 1}.damper", b[i]))
    system = compile_model(m)
    assert system.has_mass_matrix
    q0 = [0.7, -0.4]
    res = simulate(system, 2.0, step=0.01, initial={"link1.q": q0[0], "link2.q": q0[1]},
                   options=TIGHT, backend="numpy")
    ref = LagrangeModel.from_dict(chain).simulate(
        (0.0, 2.0), q0, [0.0, 0.0], tau_fn=lambda t, q, qd: -np.array(b) * qd, t_eval=res.time,
        rtol=1e-12, atol=1e-13)
    for i in range(2):
        assert np.max(np.abs(res[f"q{i + 1}"] - ref.q[:, i])) < 1e-7
