"""The static pivot order of the structured solve must not rest on an entry that vanishes at the start.

Its order is chosen from the structure alone.  An unmodified pivot that is a
state-dependent entry (a rotation entry ``sin(alpha) sin(q)``) is zero at rest,
and a joint that stays at rest (the 56-DOF robot's eyes) sent every evaluation
to the dense fallback over 882 local tears: 12 ms per right-hand side instead
of 0.17 ms for the dense solve over the 56 default tears.  ``plan_for`` finds
such pivots (``blocksolve._unsafe_pivots``: unmodified ones that vanish or are
unknown at the initial point, modified ones that cancel exactly there) and
refuses the order.  With ``PIVOT_ROUNDS`` > 0 it orders again with them, and
every entry vanishing at the initial point, forbidden as pivots
(``elimination(forbidden=...)``, ``_safe_order``); that is off by default
(the 56-DOF robot's retried order was not accurate enough, see
``blocksolve.PIVOT_ROUNDS``), and tested here with it on.
"""
from __future__ import annotations

import sys
import types
from pathlib import Path

import numpy as np
import pytest
import sympy as sp
from hypothesis import HealthCheck, given, settings, strategies as st

from bondgraph import assign_causality, derive_equations, load_model
from bondgraph.codegen import blocksolve
from bondgraph.codegen.python import generate_python
from bondgraph.resources import robots_dir


def _big_block(system):
    blocksolve.know_parameters(system)
    blocks = [b for b in system.blocks if b.linear and b.size >= blocksolve.MIN_TEARS]
    assert blocks
    return max(blocks, key=lambda b: b.size)


def _replay(a: np.ndarray, r: np.ndarray, steps: list) -> tuple[np.ndarray, np.ndarray]:
    """Solve a x = r by Gaussian elimination in the static order ``steps``; also its pivots."""
    a, r = a.astype(float).copy(), r.astype(float).copy()
    pivots = []
    for p, k, below, _right in steps:
        pivots.append(a[p, k])
        for i in below:
            m = a[i, k] / a[p, k]
            a[i, :] -= m * a[p, :]
            r[i] -= m * r[p]
    x = np.zeros(len(r))
    for p, k, _below, right in reversed(steps):
        x[k] = (r[p] - sum(a[p, j] * x[j] for j in right)) / a[p, k]
    return x, np.array(pivots)


@pytest.fixture(autouse=True)
def static_pivots(monkeypatch):
    """This file tests the scalar static order (the default; the block pivoting is tested
    in tests/test_block_solve_blocks.py)."""
    monkeypatch.setattr(blocksolve, "PIVOTING", "static")


@pytest.fixture
def retry(monkeypatch):
    """Ordering again on (the default refuses the first order with an unsafe pivot)."""
    monkeypatch.setattr(blocksolve, "PIVOT_ROUNDS", 6)


def test_a_pivot_that_is_zero_at_rest_refuses_the_plan_by_default():
    """The 56-DOF robot keeps the dense solve; fails on the code of 2be8ab9^ (a plan with a
    pivot sin(alpha) sin(q) = 0 at rest, every call in the 882-tear fallback)."""
    system = derive_equations(assign_causality(load_model(robots_dir() / "assistant.bg")))
    b = _big_block(system)
    assert b.size == 56
    b._plan = False
    assert blocksolve.plan_for(b) is None


def test_a_pivot_that_is_zero_at_rest_is_avoided_by_ordering_again(retry):
    """The 56-DOF robot with ordering again on: the first order has unsafe pivots; the plan found has none.

    The order is replayed on the Newton matrix at the initial point (dense
    NumPy): no pivot is near 0 there, so the run-time
    check does not fall back at rest (the slow test below checks it on the
    generated code).
    """
    system = derive_equations(assign_causality(load_model(robots_dir() / "assistant.bg")))
    b = _big_block(system)
    assert b.size == 56
    seen = []
    real = blocksolve._unsafe_pivots

    def spy(blk, steps, rows=None):
        seen.append(real(blk, steps, rows))
        return seen[-1]

    blocksolve._unsafe_pivots = spy
    try:
        b._plan = False
        plan = blocksolve.plan_for(b)
    finally:
        blocksolve._unsafe_pivots = real
    assert plan is not None
    assert len(seen) >= 2 and seen[0] and not seen[-1]  # unsafe at first, then none
    rows = blocksolve._point_rows(plan.block)
    n = len(rows)
    assert all(v is not None for row in rows for v in row.values())
    a = np.zeros((n, n))
    for i, row in enumerate(rows):
        for k, v in row.items():
            a[i, k] = v
    rng = np.random.default_rng(0)
    rhs = rng.normal(size=n)
    x, pivots = _replay(a, rhs, plan.steps)
    # the smallest pivot is an articulated inertia of a finger link (about 7e-7 here); an exact
    # cancellation would leave 1e-16 or 0
    assert np.all(np.isfinite(pivots)) and np.min(np.abs(pivots)) > 1e-8
    ref = np.linalg.solve(a, rhs)
    assert np.max(np.abs(x - ref)) <= 1e-12 * max(1.0, np.max(np.abs(ref)))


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


def _hand_block(entries: dict, values: dict):
    """A block with ``len(entries)`` tears whose residual i is sum_k entries[i][k] * z_k (no inner values)."""
    n = len(entries)
    z = sp.symbols(f"z0:{n}")

    class B:  # the attributes _unsafe_pivots / _safe_order read
        tears = list(z)
        inner = []
        partials = []

    blk = B()
    blk.res_partials = [[(z[k], sp.sympify(d)) for k, d in sorted(entries[i].items())] for i in range(n)]
    blk.res_masks = [sum(1 << k for k in entries[i]) for i in range(n)]
    blk.groups = None
    blk._point = lambda e: float(sp.sympify(e).xreplace(values))
    return blk


def test_the_order_again_avoids_a_pivot_zero_at_rest_and_solves_as_the_dense_solve(retry):
    """3x3: the first order pivots on sin(q) (zero at q = 0); the new one does not, and solves exactly.

    Fails on the original code (no ``_safe_order``: the plan was refused).  The
    reference is NumPy's dense solve of the matrix at q = 0 (tolerance 1e-12).
    """
    q = sp.Symbol("q")
    entries = {0: {0: sp.sin(q), 1: 1}, 1: {0: 1, 1: 2, 2: 1}, 2: {1: 1, 2: 3}}
    blk = _hand_block(entries, {q: 0.0})
    steps, flops = blocksolve.elimination(blk.res_masks)
    assert blocksolve._unsafe_pivots(blk, steps) == [(0, 0)]  # the structure alone pivots on sin(q) first
    el = blocksolve._safe_order(blk, steps, flops)
    assert el is not None
    new_steps, _ = el
    assert blocksolve._unsafe_pivots(blk, new_steps) == []
    assert (0, 0) not in [(p, k) for p, k, *_ in new_steps]
    a = np.array([[0.0, 1, 0], [1, 2, 1], [0, 1, 3]])
    rhs = np.array([1.0, -2.0, 0.5])
    x, pivots = _replay(a, rhs, new_steps)
    ref = np.linalg.solve(a, rhs)
    assert np.min(np.abs(pivots)) > 0.1
    assert np.max(np.abs(x - ref)) <= 1e-12 * np.max(np.abs(ref))
    # an order without unsafe pivots is returned as it is (the same object: nothing recomputed)
    safe = _hand_block(entries, {q: 0.5})
    assert blocksolve._safe_order(safe, steps, flops)[0] is steps


def test_no_order_avoids_a_pivot_that_is_the_only_entry_of_its_column(retry):
    """Column 0 holds only sin(q): the matrix is singular at q = 0, so no safe order exists (None)."""
    q = sp.Symbol("q")
    entries = {0: {0: sp.sin(q), 1: 1}, 1: {1: 2, 2: 1}, 2: {1: 1, 2: 3}}
    blk = _hand_block(entries, {q: 0.0})
    steps, flops = blocksolve.elimination(blk.res_masks)
    assert blocksolve._unsafe_pivots(blk, steps) == [(0, 0)]
    assert blocksolve._safe_order(blk, steps, flops) is None


def test_an_exact_cancellation_of_a_modified_pivot_is_unsafe():
    """[[1, 1], [1, 1 + 0 sin(q)]]-like: the second pivot 1 - 1*1 = 0 after the first step.

    A modified pivot was not judged on the original code (the plan kept a pivot
    that is 0 at every state: 56-DOF robot, every call to the dense fallback).
    """
    q = sp.Symbol("q")
    entries = {0: {0: 1, 1: 1}, 1: {0: 1, 1: sp.cos(q) ** 2 + sp.sin(q) ** 2}}
    blk = _hand_block(entries, {q: 0.3})
    steps, _ = blocksolve.elimination(blk.res_masks)
    assert blocksolve._unsafe_pivots(blk, steps) == [steps[1][:2]]
    # a small but genuine Schur complement (an inertia of 1e-7) is safe
    entries[1][1] = 1 + sp.Rational(1, 10 ** 7)
    assert blocksolve._unsafe_pivots(_hand_block(entries, {q: 0.3}), steps) == []


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_forbidden_positions_are_never_unmodified_pivots(data):
    """elimination(forbidden=...): on random patterns no step pivots on a forbidden entry that no earlier
    step modified; nothing forbidden gives the order without the argument."""
    n = data.draw(st.integers(2, 9))
    masks = [data.draw(st.integers(1, (1 << n) - 1)) | (1 << i) for i in range(n)]
    group = data.draw(st.one_of(st.none(), st.lists(st.sampled_from("abc"), min_size=n, max_size=n)))
    entries = [(i, k) for i in range(n) for k in range(n) if masks[i] >> k & 1]
    forbidden = set(data.draw(st.lists(st.sampled_from(entries), max_size=len(entries))))
    assert blocksolve.elimination(masks, group, forbidden=frozenset()) == blocksolve.elimination(masks, group)
    got = blocksolve.elimination(masks, group, forbidden=forbidden)
    if got is None:
        return
    steps, _ = got
    assert sorted(k for _p, k, *_ in steps) == list(range(n))
    assert sorted(p for p, *_ in steps) == list(range(n))
    modified: set = set()
    for p, k, below, right in steps:
        assert masks[p] >> k & 1  # an entry of the pattern
        assert (p, k) not in forbidden or (p, k) in modified
        modified.update((i, j) for i in below for j in right)


@pytest.mark.slow
def test_the_robot_generated_code_agrees_with_the_dense_solve_without_falling_back(retry):
    """NumPy backend of the 56-DOF robot (about 25 s CPU): the structured solve vs the dense one.

    At the initial state and at random states (tolerance 1e-11 relative to the
    largest derivative: this order is off by default because it is
    ill-conditioned along the motion, and since constants are forwarded into
    their readers (``equations.forward_constants``) its worst state here
    differs from the dense solve by 3.8e-12); the dense fallback over the 882 local tears (an
    ``np.linalg.solve`` of that size) is never taken.  On the original code
    there was no structured solve for this block at all (and with the first
    order every call fell back).
    """
    system = derive_equations(assign_causality(load_model(robots_dir() / "assistant.bg")))
    b = _big_block(system)
    plan = blocksolve.plan_for(b)
    assert plan is not None
    structured = generate_python(system)
    old = blocksolve.MODE
    try:
        blocksolve.MODE = "dense"
        b._plan = False
        dense = generate_python(system)
    finally:
        blocksolve.MODE = old
        b._plan = plan
    assert "static order" in structured.source and "static order" not in dense.source
    big = plan.block.size
    calls = []
    real = np.linalg.solve

    def counting(a, y):
        if a.shape[0] == big:
            calls.append(a.shape)
        return real(a, y)

    fake = types.SimpleNamespace(**{k: getattr(np, k) for k in dir(np) if not k.startswith("__")})
    fake.linalg = types.SimpleNamespace(solve=counting, LinAlgError=np.linalg.LinAlgError)
    structured._der.__globals__["np"] = fake
    pv = system.parameter_values(None)
    p = np.array([pv[n] for n in system.parameter_names])
    u = np.zeros(len(system.inputs))
    x0 = system.initial_state()
    rng = np.random.default_rng(1)
    for k in range(6):
        x = x0 if k == 0 else x0 + rng.normal(size=len(x0)) * (0.3 if k < 3 else 1.0)
        f1, f2 = structured.derivatives(0.0, x, u, p), dense.derivatives(0.0, x, u, p)
        assert np.max(np.abs(f1 - f2)) <= 1e-11 * max(1.0, np.max(np.abs(f2)))
    assert calls == []
