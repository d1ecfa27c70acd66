"""The static pivot order of the structured solve must not rest on an entry that vanishes at the start.

Its order is chosen from the structure alone.  An unmodified pivot that is a
state-dependent entry (a rotation entry ``sin(alpha) sin(q)``) is zero at rest,
and a joint that stays at rest (the 56-DOF robot's eyes) sent every evaluation
to the dense fallback over 882 local tears: 12 ms per right-hand side instead
of 0.17 ms for the dense solve over the 56 default tears.  ``plan_for`` now
refuses such a plan (``blocksolve._unsafe_pivots``).
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import sympy as sp

from bondgraph import assign_causality, derive_equations, load_model
from bondgraph.codegen import blocksolve
from bondgraph.codegen.python import generate_python
from bondgraph.resources import robots_dir


def _big_block(system):
    blocksolve.know_parameters(system)
    blocks = [b for b in system.blocks if b.linear and b.size >= blocksolve.MIN_TEARS]
    assert blocks
    return max(blocks, key=lambda b: b.size)


def test_a_pivot_that_is_zero_at_rest_refuses_the_plan():
    system = derive_equations(assign_causality(load_model(robots_dir() / "assistant.bg")))
    b = _big_block(system)
    assert b.size == 56
    assert blocksolve.plan_for(b) is None


def test_a_chain_keeps_its_plan_and_matches_the_dense_solve():
    """Random MDH offsets: the state-dependent pivot is not zero at rest, so the plan stays; same numbers."""
    sys.path.insert(0, str(Path(__file__).resolve().parent / "benchmarks"))
    from bench_scale import build_chain

    from bondgraph.equations import compile_model

    system = compile_model(build_chain(16))
    b = _big_block(system)
    plan = blocksolve.plan_for(b)
    assert plan is not None
    structured = generate_python(system)
    old = blocksolve.MODE
    try:
        blocksolve.MODE = "dense"
        b._plan = False  # recompute
        dense = generate_python(system)
    finally:
        blocksolve.MODE = old
        b._plan = False
    assert "static order" in structured.source and "static order" not in dense.source
    pv = system.parameter_values(None)
    p = np.array([pv[n] for n in system.parameter_names])
    u = np.zeros(len(system.inputs))
    rng = np.random.default_rng(3)
    x0 = system.initial_state()
    for _ in range(5):
        x = x0 + rng.normal(size=len(x0))
        f1, f2 = structured.derivatives(0.0, x, u, p), dense.derivatives(0.0, x, u, p)
        assert np.max(np.abs(f1 - f2)) <= 1e-12 * max(1.0, np.max(np.abs(f2)))


def test_unknown_or_state_dependent_zero_pivots_are_flagged():
    """_unsafe_pivots on a hand-made 2x2 block: a pivot sin(q) at q = 0 is unsafe, a constant 2 is not."""
    q, a, z1, z2 = sp.symbols("q a z1 z2")

    class B:  # the attributes _unsafe_pivots reads
        tears = [z1, z2]
        inner = []
        partials = []

    values = {q: 0.0}

    def point(e):
        return float(e.xreplace(values))

    blk = B()
    blk._point = point
    # residual 0: sin(q) z1 + z2, residual 1: 2 z2
    blk.res_partials = [[(z1, sp.sin(q)), (z2, sp.Integer(1))], [(z2, sp.Integer(2))]]
    steps = [(0, 0, [], [1]), (1, 1, [], [])]
    assert blocksolve._unsafe_pivots(blk, steps) == [(0, 0)]
    values[q] = 0.5
    assert blocksolve._unsafe_pivots(blk, steps) == []
    blk._point = None  # nothing known: only numbers count
    assert blocksolve._unsafe_pivots(blk, steps) == [(0, 0)]
