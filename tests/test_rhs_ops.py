"""Operation count of the right-hand side: numeric constants forwarded into their users.

``bondgraph.equations.forward_constants`` substitutes every numeric constant
``v = c`` of the equations into the expressions that use ``v`` (so that sympy
folds ``0 * x`` and ``x + 0``; docs/benchmarks.md, "Operation count of the
RHS (issue 9)").  The oracles here are independent of that pass:

* sympy evaluation of the same equations with the pass switched off (the
  unsimplified equations), step by step at random points;
* the Lagrange reference (``bondgraph.reference``) for a random chain.
"""
from __future__ import annotations

import random
import re

import numpy as np
import pytest
import sympy as sp

import bondgraph.equations as eqmod
from bondgraph.causality import assign_causality
from bondgraph.codegen.c import generate_c
from bondgraph.equations import Assign, Block, Equation, derive_equations, forward_constants
from bondgraph.mechanics import add_serial_chain
from bondgraph.model import Model
from bondgraph.reference import LagrangeModel, random_chain


def _chain(n: int, seed: int) -> tuple[Model, dict]:
    data = random_chain(n, seed)
    m = Model(f"chain{n}")
    taus = [m.input(f"tau{i + 1}", 0.0) for i in range(n)]
    add_serial_chain(m, data, torques=taus)
    return m, data


def _unforwarded(monkeypatch, model: Model):
    with monkeypatch.context() as mp:
        mp.setattr(eqmod, "forward_constants", lambda eqs: 0)
        return derive_equations(assign_causality(model))


def _exprs(system):
    """Every expression the generated code evaluates (steps, block inner steps, residuals, partials)."""
    for st in system.program:
        if isinstance(st, Assign):
            yield st.expr
        else:
            for a in st.inner:
                yield a.expr
            yield from st.residuals
            for parts in list(st.partials) + list(st.res_partials):
                for _, d in parts:
                    yield d


def _constants(system) -> set:
    out = set()
    for st in system.program:
        steps = [st] if isinstance(st, Assign) else st.inner
        for a in steps:
            if a.expr.is_Number:
                out.add(a.symbol)
    return out


# ------------------------------------------------------------ the pass itself
def test_forward_constants_matches_sympy_substitution():
    """Hand-made equations: the forwarded expressions equal the originals at random points (sympy)."""
    x, y, z = sp.symbols("x y z", real=True)
    a, b, c, d, e, r = sp.symbols("a b c d e r", real=True)
    original = [
        Equation(a, sp.Float(0.0)),
        Equation(b, a * x + sp.Float(1.5)),         # becomes the constant 1.5, forwarded in turn
        Equation(c, b * y + a * z + sp.sin(a + x)),
        Equation(d, sp.nan),                         # never forwarded
        Equation(e, d * x + c),
        Equation(r, x - a * y - b, "residual"),      # a residual: its owner is never forwarded
    ]
    eqs = [Equation(q.owner, q.expr, q.kind) for q in original]
    assert forward_constants(eqs) == 2  # a and b
    got = {q.owner: q for q in eqs}
    assert got[b].expr == sp.Float(1.5)
    assert a not in got[c].expr.free_symbols and b not in got[c].expr.free_symbols
    assert d in got[e].expr.free_symbols
    assert got[r].kind == "residual" and got[r].expr.free_symbols == {x}
    rng = random.Random(5)
    for _ in range(20):
        pt = {x: rng.uniform(-2, 2), y: rng.uniform(-2, 2), z: rng.uniform(-2, 2)}
        vals = dict(pt)
        for q in original[:3]:  # sympy evaluation of the unforwarded equations, in order
            vals[q.owner] = float(q.expr.subs(vals))
        for q in (got[b], got[c]):
            assert abs(float(q.expr.subs(pt)) - vals[q.owner]) <= 1e-14 * (1 + abs(vals[q.owner]))
        want = float((x - a * y - b).subs({**pt, a: vals[a], b: vals[b]}))
        assert abs(float(got[r].expr.subs(pt)) - want) <= 1e-14 * (1 + abs(want))


def test_no_expression_reads_a_constant_variable():
    """After derivation, no evaluated expression uses a variable whose value is a number.

    On the code before forward_constants the base's zero velocity sources and the
    zero entries of the MDH rotations were read as variables (products by 0).
    """
    m, _ = _chain(2, 3)
    system = derive_equations(assign_causality(m))
    consts = _constants(system)
    assert consts  # the chain has them (the fixed base)
    used = set().union(*(e.free_symbols for e in _exprs(system)))
    assert not (used & consts), sorted(s.name for s in used & consts)[:10]


def test_generated_c_reads_no_zero_constant():
    """Op-count bound in the C of a 2-link chain: no statement reads a variable defined as 0.0.

    The bound is exact: every such read is a product by 0 or a sum with 0
    (what the pass removes), so the count of reads of zero constants is 0.
    """
    m, _ = _chain(2, 4)
    src = generate_c(derive_equations(assign_causality(m)), jacobian=False)
    body = src[src.index("int bg_derivatives("):src.index("int bg_outputs(")]
    zeros = set(re.findall(r"const double (v\d+) = (?:-?0\.0|0);", body))
    assert zeros is not None
    reads = [ln for ln in body.splitlines() if "=" in ln
             and any(re.search(rf"\b{z}\b", ln.split("=", 1)[1]) for z in zeros)]
    assert not reads, reads[:5]


# ------------------------------------------------------- the same physics
@pytest.mark.parametrize("seed", [2, 7])
def test_forwarded_derivatives_equal_unforwarded(monkeypatch, seed):
    """Random 3-link chain: derivatives with and without the pass agree to 1e-12 (NumPy backend)."""
    from bondgraph.simulate import compile_backend

    m, _ = _chain(3, seed)
    new = derive_equations(assign_causality(m))
    old = _unforwarded(monkeypatch, m)
    assert [b.size for b in new.blocks] == [b.size for b in old.blocks]
    assert new.state_names == old.state_names
    f_new, f_old = compile_backend(new, "numpy"), compile_backend(old, "numpy")
    rng = np.random.default_rng(seed)
    p = np.array([v for _, _, v, _ in new.parameters], dtype=float)
    worst = 0.0
    for _ in range(20):
        x = rng.uniform(-2, 2, len(new.states))
        u = rng.uniform(-1, 1, len(new.inputs))
        a, b = f_new.derivatives(0.0, x, u, p), f_old.derivatives(0.0, x, u, p)
        worst = max(worst, float(np.max(np.abs(a - b)) / max(1.0, float(np.max(np.abs(b))))))
        ya, yb = f_new.outputs(0.0, x, u, p), f_old.outputs(0.0, x, u, p)
        assert np.allclose(ya, yb, rtol=1e-12, atol=1e-12)
    assert worst < 1e-12, worst


def test_forwarded_chain_matches_lagrange_reference():
    """Random 4-link chain with the pass: qdd against the Lagrange reference to 1e-9."""
    from bondgraph.crosscheck import pointwise

    m, data = _chain(4, 11)
    system = derive_equations(assign_causality(m))
    res = pointwise(system, LagrangeModel.from_dict(data), n_points=30, seed=3, backend="numpy")
    assert res["qdd_rel"] < 1e-9, res
    assert res["mass_matrix_rel"] < 1e-9, res


def test_tears_do_not_grow_on_the_upper_body(monkeypatch):
    """Forwarding only removes edges: the robot's loops keep (at most) their tears."""
    from pathlib import Path

    import bondgraph

    path = Path(__file__).resolve().parents[1] / "robots" / "upper_body.bg"
    new = derive_equations(assign_causality(bondgraph.load_model(path)))
    old = _unforwarded(monkeypatch, bondgraph.load_model(path))
    assert len(new.blocks) == len(old.blocks)
    assert all(isinstance(b, Block) for b in new.blocks)
    assert [b.size for b in new.blocks] <= [b.size for b in old.blocks]
    assert sum(b.size for b in new.blocks) <= sum(b.size for b in old.blocks)
