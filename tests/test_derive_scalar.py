"""The equation builder's scalar path (issue 9, "keep the scalar path cheap").

Scalar bonds are built from plain sympy expressions instead of 1x1 matrices.
These tests check the derived equations against references that do not use
the builder:

* every constitutive and junction law of the bond graph, written here again
  with sympy Matrix arithmetic from the conventions of docs/engine.md, holds
  for the values the NumPy backend computes at random states, inputs and
  parameters (to 1e-13 relative to the size of the terms; 1e-10 inside a
  nonlinear algebraic loop, which Newton solves to about 1e-12; the
  residual of a Karnopp generalised velocity, a row of ``M der(v) = f``
  solved by LU, to 1e-13 of the largest variable);
* the ``dot(v)`` variables of derivative causality are the time derivatives
  of ``v`` along the motion (central differences, 1e-6 relative);
* an RC ladder with random R and C agrees with its hand-derived state
  equations to 1e-13.

When every law holds and the solution is unique, the derived right-hand side
is the model's; the same check passes on the engine before the change (which
built these laws with 1x1 matrices), so the two derive the same model.
"""
from __future__ import annotations

import gc
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
import sympy as sp

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

import bondgraph  # noqa: E402
from bondgraph.codegen.python import generate_python  # noqa: E402
from bondgraph.equations import compile_model, derive_equations  # noqa: E402
from bondgraph.causality import assign_causality  # noqa: E402
from bondgraph.errors import BondGraphError  # noqa: E402
from bondgraph.model import Model, paused_gc, t as TIME  # noqa: E402

from test_engine import dc_motor_model, rlc_model, wheatstone  # noqa: E402

TOL = 1e-13
TOL_NONLINEAR_LOOP = 1e-10


# ------------------------------------------------------------------ models
def ladder(n: int, rng) -> tuple[Model, list, list]:
    """Se U - 1[R0] - 0[C0] - 1[R1] - 0[C1] ...; R and C random, R1 a parameter."""
    m = Model(f"ladder{n}")
    u = m.input("U", 1.0)
    Rs = rng.uniform(0.5, 2.0, n)
    Cs = rng.uniform(0.5, 2.0, n)
    rp = m.parameter("Rp", float(Rs[1]))
    prev = m.junction1("j0")
    m.bond(m.Se("src", u), prev)
    node = None
    for k in range(n):
        m.bond(prev, m.R(f"R{k}", rp if k == 1 else float(Rs[k])))
        node = m.junction0(f"n{k}")
        m.bond(prev, node)
        m.bond(node, m.C(f"C{k}", float(Cs[k])))
        if k < n - 1:
            nxt = m.junction1(f"j{k + 1}")
            m.bond(node, nxt)
            prev = nxt
    m.output("v_end", m.effort(node))
    return m, Rs, Cs


def simple_motor() -> Model:
    m = Model("simple_motor")
    u = m.input("V", 1.0)
    je = m.junction1("e")
    m.bond(m.Se("V_src", u), je)
    m.bond(je, m.R("Ra", 1.0))
    m.bond(je, m.I("La", 0.5))
    gy = m.GY("K", 0.01)
    m.bond(je, gy)
    jm = m.junction1("m")
    m.bond(gy, jm)
    m.bond(jm, m.I("J", 0.01))
    m.bond(jm, m.R("b", 0.1))
    m.output("omega", m.flow(jm))
    return m


def flywheels_on_a_driven_shaft() -> Model:
    """Two inertias on one 1-junction, one in derivative causality, driven by an input (der(u))."""
    m = Model("flywheels")
    u = m.input("tau", 0.5)
    j = m.junction1("shaft")
    m.bond(m.Se("drive", u), j)
    m.bond(j, m.I("fly1", 0.2))
    m.bond(j, m.I("fly2", 0.05))
    m.bond(j, m.R("bearing", 0.3))
    c = m.junction0("c")
    m.bond(m.Sf("feed", 2.0 * u), c)  # a flow source driving a C
    m.bond(c, m.C("Cs", 0.7))
    m.bond(c, m.R("Rs", 1.5))
    return m


def gear_pair() -> Model:
    """TF between two inertias (one in derivative causality) and a nonlinear spring."""
    m = Model("gears")
    j1 = m.junction1("w1")
    m.bond(m.Se("T", m.input("T", 1.0)), j1)
    m.bond(j1, m.I("J1", 0.1))
    tf = m.TF("gear", 3.0)
    m.bond(j1, tf)
    j2 = m.junction1("w2")
    m.bond(tf, j2)
    m.bond(j2, m.I("J2", 0.4))
    m.bond(j2, m.R("damp2", 0.2))
    z = m.junction0("z")
    m.bond(j1, z)
    m.bond(z, m.C("k", law=lambda q: 2.0 * q + q ** 3))
    m.bond(z, m.R("bz", 0.5))
    return m


def bg(path: str):
    return lambda: bondgraph.load_model(ROOT / path)


MODELS = {
    "rc ladder": lambda: ladder(12, np.random.default_rng(3))[0],
    "rlc": rlc_model,
    "thesis dc motor": dc_motor_model,
    "simple dc motor": simple_motor,
    "wheatstone (linear loop)": lambda: wheatstone([1.0, 2.0, 3.0, 4.0, 5.0]),
    "wheatstone (nonlinear loop)": lambda: wheatstone([1.0, 2.0, 3.0, 4.0, 5.0], law5=lambda f: 2 * f + f ** 3),
    "flywheels (derivative causality, derived input)": flywheels_on_a_driven_shaft,
    "gears (derivative causality through a TF)": gear_pair,
    "tests/bg/rlc.bg": bg("tests/bg/rlc.bg"),
    "tests/bg/dcmotor.bg": bg("tests/bg/dcmotor.bg"),
    "tests/bg/roundtrip/two_inertias.bg": bg("tests/bg/roundtrip/two_inertias.bg"),
    "tests/bg/roundtrip/three_inertias.bg": bg("tests/bg/roundtrip/three_inertias.bg"),
    "tests/bg/roundtrip/wheatstone_nonlinear.bg": bg("tests/bg/roundtrip/wheatstone_nonlinear.bg"),
    "tests/bg/roundtrip/nonlinear_spring.bg": bg("tests/bg/roundtrip/nonlinear_spring.bg"),
    "tests/bg/roundtrip/pendulum.bg": bg("tests/bg/roundtrip/pendulum.bg"),
    "tests/bg/roundtrip/rigid_body.bg": bg("tests/bg/roundtrip/rigid_body.bg"),
    "robots/dc_motor.bg": bg("robots/dc_motor.bg"),
    "robots/finger.bg": bg("robots/finger.bg"),
    "robots/finger_motors.bg": bg("robots/finger_motors.bg"),
}
SLOW_MODELS = {"robots/hand.bg": bg("robots/hand.bg")}


# --------------------------------------------------------------- reference
class Point:
    """All program variables at one random (t, x, u, p), and numeric evaluation of expressions there."""

    def __init__(self, system, rng, model=None):
        self.system = system
        self.model = model or generate_python(system)
        self.t = float(rng.uniform(0.1, 1.0))
        # moderate random values: the laws are checked, not the physics
        self.x = rng.uniform(-0.8, 0.8, len(system.states))
        self.u = rng.uniform(-1.0, 1.0, len(system.inputs))
        self.p = np.array([v * rng.uniform(0.8, 1.25) for _n, _s, v, _u in system.parameters], dtype=float)
        vals = self.model.variables(self.t, self.x, self.u, self.p)
        env = {TIME: self.t}
        env.update({s.symbol: x for s, x in zip(system.states, self.x)})
        env.update({sym: u for (_n, sym, _d, _un), u in zip(system.inputs, self.u)})
        env.update({sym: p for (_n, sym, _v, _un), p in zip(system.parameters, self.p)})
        by_name = {str(s): s for s in system.variables()}
        for name, v in vals.items():
            if name in by_name:
                env[by_name[name]] = float(v)
        self.env = {k: sp.Float(v, 17) for k, v in env.items()}
        self.largest = max(abs(float(v)) for v in env.values())
        self.raw = {k: float(v) for k, v in env.items()}

    def num(self, expr) -> np.ndarray:
        """Float array of a sympy expression or Matrix, with every symbol replaced by its value."""
        if isinstance(expr, sp.MatrixBase):
            return np.array([[self.num(e)[()] for e in row] for row in expr.tolist()], dtype=float)
        e = sp.sympify(expr).xreplace(self.env)
        missing = e.free_symbols
        assert not missing, f"no value for {missing} in {expr}"
        return np.array(float(sp.N(e, 17)))

    def vec(self, syms) -> np.ndarray:
        return np.array([self.raw[s] for s in syms], dtype=float)


def _check(what: str, lhs, rhs, terms, tol: float) -> float:
    lhs, rhs = np.atleast_1d(np.asarray(lhs, float)), np.atleast_1d(np.asarray(rhs, float))
    scale = 1e-300 + sum(float(np.max(np.abs(np.atleast_1d(t)))) for t in terms)
    err = float(np.max(np.abs(lhs - rhs))) / scale
    assert err <= tol, f"{what}: {lhs} != {rhs} (relative {err:.3g} > {tol:g})"
    return err


def _neighbours(pt: Point, b, el, what: str) -> list:
    """The ``what`` (efforts or flows) of the bonds of the junction at the other end of ``b``."""
    other = b.other(el)
    if other.kind not in ("0", "1"):
        return []
    return [pt.vec(getattr(jb, what)) for jb in other.bonds]


def check_laws(system, pt: Point) -> int:
    """Check every element, junction, definition, integrator and output law; returns the count."""
    cg = system.causal_graph
    m = system.model
    nonlinear = set()
    for blk in system.blocks:
        if not blk.linear:
            nonlinear |= set(blk.origins)
    state_of = {}
    for s in system.states:
        state_of.setdefault(s.element, []).append(s)
    n = 0
    for el in list(m.elements.values()) + [v.element for v in cg.virtual]:
        tol = TOL_NONLINEAR_LOOP if el.name in nonlinear else TOL
        k = el.kind
        if k in ("0", "1"):
            bonds = el.bonds
            common = "efforts" if k == "0" else "flows"
            summed = "flows" if k == "0" else "efforts"
            first = pt.vec(getattr(bonds[0], common))
            for b in bonds[1:]:
                _check(f"{el.name}: equal {common}", pt.vec(getattr(b, common)), first, [first], tol)
            parts = [(1 if b.points_into(el) else -1) * pt.vec(getattr(b, summed)) for b in bonds]
            _check(f"{el.name}: {summed} sum to zero", sum(parts), 0.0 * parts[0], parts, tol)
            n += 1
            continue
        if k in ("TF", "GY"):
            b1, b2 = el.ports[0].bond, el.ports[1].bond
            s1 = 1 if b1.points_into(el) else -1
            s2 = 1 if not b2.points_into(el) else -1
            M = pt.num(el.value)
            e1, f1, e2, f2 = (pt.vec(x) for x in (b1.efforts, b1.flows, b2.efforts, b2.flows))
            if k == "TF":  # f2 = M f1, e1 = M^T e2 (flows signed into port 1, out of port 2)
                _check(f"{el.name}: f2 = M f1", s2 * f2, M @ (s1 * f1), [f2, np.abs(M) @ np.abs(f1)], tol)
                _check(f"{el.name}: e1 = M^T e2", e1, M.T @ e2, [e1, np.abs(M.T) @ np.abs(e2)], tol)
            else:  # e2 = G f1, e1 = G^T f2
                _check(f"{el.name}: e2 = G f1", e2, M @ (s1 * f1), [e2, np.abs(M) @ np.abs(f1)], tol)
                _check(f"{el.name}: e1 = G^T f2", e1, M.T @ (s2 * f2), [e1, np.abs(M.T) @ np.abs(f2)], tol)
            n += 1
            continue
        b = el.bonds[0]
        e, f = pt.vec(b.efforts), pt.vec(b.flows)
        sig = 1 if b.points_into(el) else -1
        if el.options.get("virtual"):  # Karnopp: the free variable is a state, the other one vanishes
            x = pt.vec([s.symbol for s in state_of[el.name]])
            own, zero = (f, e) if k == "Sf" else (e, f)
            _check(f"{el.name}: virtual source value", own, x, [x], tol)
            # the residual is a row of Lagrange's equations M der(v) = f, solved with the whole
            # block by LU: relative to the largest variable of the point (backward error)
            _check(f"{el.name}: virtual source residual", zero, 0.0 * zero, [pt.largest], tol)
        elif k in ("Se", "Sf"):
            val = pt.num(el.value).reshape(-1)
            own = e if k == "Se" else f
            _check(f"{el.name}: source", own, np.broadcast_to(val, own.shape), [val], tol)
        elif k == "R":
            flow_in = sig * f
            if el.value is not None:
                R = pt.num(el.value)
                _check(f"{el.name}: e = R f", e, R @ flow_in, [e, np.abs(R) @ np.abs(f)], tol)
            else:
                arg = sp.Matrix(list(flow_in)) if el.dim > 1 else sp.Float(flow_in[0], 17)
                law = np.atleast_1d(pt.num(el.law(arg))).reshape(-1)
                _check(f"{el.name}: e = law(f)", e, law, [e, law], tol)
        elif k in ("C", "I"):
            # the stored quantity: C: q (state or C e), I: p (state or I (sig f))
            across = e if k == "C" else sig * f  # the co-energy variable: C e = q, I f_in = p
            drive = sig * f if k == "C" else sig * e  # dq/dt, dp/dt
            states = state_of.get(el.name)
            if states:  # integral causality
                q = pt.vec([s.symbol for s in states])
                dq = pt.vec([s.derivative for s in states])
                # dx/dt is the junction's sum of efforts (flows): relative to its terms
                _check(f"{el.name}: dx/dt", dq, drive, [dq, drive] + _neighbours(pt, b, el, "efforts" if k == "I" else "flows"), tol)
                if el.value is not None:
                    V = pt.num(el.value)
                    _check(f"{el.name}: value x co-energy = state", V @ across, q, [np.abs(V) @ np.abs(across), q], tol)
                else:
                    arg = sp.Matrix(list(q)) if el.dim > 1 else sp.Float(q[0], 17)
                    law = np.atleast_1d(pt.num(el.law(arg))).reshape(-1)
                    _check(f"{el.name}: co-energy = law(state)", across, law, [across, law], tol)
            else:  # derivative causality: dq/dt = C de/dt, dp/dt = I d(f_in)/dt
                var = b.efforts if k == "C" else b.flows
                dvar = pt.vec([sp.Symbol(f"dot({s.name})", real=True) for s in var])
                d_across = dvar if k == "C" else sig * dvar
                V = pt.num(el.value)
                _check(f"{el.name}: derivative causality", drive, V @ d_across,
                       [drive, np.abs(V) @ np.abs(dvar)] + _neighbours(pt, b, el, "efforts" if k == "I" else "flows"), tol)
        n += 1
    for name, (syms, exprs, _span) in m.definitions.items():
        for sym, ex in zip(syms, exprs):
            v = pt.num(ex)
            _check(f"signal {name}", pt.raw[sym], v, [v, pt.raw[sym]], TOL)
            n += 1
    for it in m.integrators.values():
        syms = list(it.symbol) if isinstance(it.symbol, sp.MatrixBase) else [it.symbol]
        exprs = list(it.expr) if isinstance(it.expr, sp.MatrixBase) else [it.expr]
        for s, ex in zip(syms, exprs):
            v = pt.num(ex)
            d = pt.raw[sp.Symbol(f"der({s.name})", real=True)]
            _check(f"integrator {it.name}", d, v, [v, d], TOL)
            n += 1
    outs = pt.model.outputs(pt.t, pt.x, pt.u, pt.p)
    for (name, ex, _unit), y in zip(system.outputs, outs):
        v = pt.num(ex)
        _check(f"output {name}", y, v, [v, y], TOL)
        n += 1
    return n


def check_dots(system, pt: Point, h: float = 1e-5, tol: float = 1e-6) -> int:
    """Every dot(v) equals dv/dt along (dx/dt, du/dt = the derived inputs) by central differences."""
    dots = [s for s in system.variables() if s.name.startswith("dot(")]
    if not dots:
        return 0
    xdot = pt.model.derivatives(pt.t, pt.x, pt.u, pt.p)
    udot = np.zeros(len(pt.u))
    names = system.input_names
    for dname, base in system.derived_inputs.items():
        udot[names.index(base)] = pt.u[names.index(dname)]
    plus = pt.model.variables(pt.t + h, pt.x + h * xdot, pt.u + h * udot, pt.p)
    minus = pt.model.variables(pt.t - h, pt.x - h * xdot, pt.u - h * udot, pt.p)
    for d in dots:
        v = d.name[4:-1]
        fd = (plus[v] - minus[v]) / (2 * h)
        got = pt.raw[d]
        assert abs(got - fd) <= tol * (1.0 + abs(fd)), f"{d}: {got} != d/dt {v} = {fd} (central difference)"
    return len(dots)


def _run(name: str, build) -> None:
    system = compile_model(build())
    rng = np.random.default_rng(zlib.crc32(name.encode()))  # the same points in every run
    model = generate_python(system)
    count = 0
    for _ in range(2):
        pt = Point(system, rng, model)
        count += check_laws(system, pt)
        check_dots(system, pt)
    assert count > 0


@pytest.mark.parametrize("name", list(MODELS))
def test_derived_equations_satisfy_every_law(name):
    _run(name, MODELS[name])


@pytest.mark.slow
@pytest.mark.parametrize("name", list(SLOW_MODELS))
def test_derived_equations_satisfy_every_law_large(name):
    _run(name, SLOW_MODELS[name])


def test_the_law_check_catches_a_wrong_equation():
    """The reference is not vacuous: a sign error in one element's equation is found."""
    system = compile_model(simple_motor())
    for eq in system.equations:
        if eq.origin == "b" and eq.kind == "assign":
            eq.expr = -eq.expr
    for st in system.program:  # the program shares the expressions; rebuild the changed step
        if getattr(st, "origin", None) == "b":
            st.expr = system.equations[[q.owner for q in system.equations].index(st.symbol)].expr
    pt = Point(system, np.random.default_rng(0))
    with pytest.raises(AssertionError, match="b: e = R f"):
        check_laws(system, pt)


def test_rc_ladder_matches_hand_derived_state_equations():
    """C_k dv_k/dt = i_k - i_{k+1}, i_k = (v_{k-1} - v_k) / R_k, v_-1 = U, v_k = q_k / C_k."""
    n = 40
    rng = np.random.default_rng(11)
    m, Rs, Cs = ladder(n, rng)
    system = compile_model(m)
    model = generate_python(system)
    assert [s.name for s in system.states] == [f"C{k}.q" for k in range(n)]
    for _ in range(3):
        q = rng.uniform(-1, 1, n)
        U = float(rng.uniform(-2, 2))
        got = model.derivatives(0.0, q, np.array([U]), np.array([Rs[1]]))
        v = q / Cs
        i = (np.concatenate([[U], v[:-1]]) - v) / Rs
        want = i - np.concatenate([i[1:], [0.0]])
        assert np.max(np.abs(got - want)) <= TOL * np.max(np.abs(i))


def test_sensors_of_scalar_bonds_are_plain_symbols_and_bond_matrices_are_kept():
    m = Model("s")
    j = m.junction1("j")
    b = m.bond(m.Se("U", 1.0), j)
    r = m.R("R", 2.0)
    m.bond(j, r)
    v = m.junction0("v", dim=3)
    m.bond(m.Se("F", [1, 2, 3], dim=3), v)
    assert m.flow(j) == sp.Symbol("U.f", real=True) and not isinstance(m.flow(j), sp.MatrixBase)
    assert m.effort(r) == sp.Symbol("R.e", real=True)
    assert b.effort == sp.Matrix([sp.Symbol("U.e", real=True)]) and b.effort is b.effort
    assert b.efforts == (sp.Symbol("U.e", real=True),)
    assert isinstance(m.effort(v), sp.MatrixBase) and m.effort(v).shape == (3, 1)


def test_gc_is_paused_while_building_and_restored_after_errors():
    assert gc.isenabled()
    seen = []

    @paused_gc()
    def build():
        seen.append(gc.isenabled())
        raise ValueError("boom")

    with pytest.raises(ValueError):
        build()
    assert seen == [False] and gc.isenabled()
    with pytest.raises(BondGraphError):
        bondgraph.lang.load_model_text("model m\n  junk\n", "bad.bg")
    assert gc.isenabled()
    m = Model("singular")  # a lone Se on a 1-junction: nothing sets the flow
    j = m.junction1("j")
    m.bond(m.Se("U", 1.0), j)
    with pytest.raises(BondGraphError):
        derive_equations(assign_causality(m))
    assert gc.isenabled()
    gc.disable()
    try:
        with paused_gc():
            pass
        assert not gc.isenabled()  # a paused collector stays paused
    finally:
        gc.enable()
