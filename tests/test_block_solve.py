"""The structured solve of large affine blocks (``bondgraph.codegen.blocksolve``, issue 9).

References and tolerances:

* the default dense solve of the same equation system (tears = joint
  accelerations, Newton matrix = joint-space inertia matrix, dense LU with
  partial pivoting): the structured solve (local tears per instance, static
  sparse LU) gives the same derivatives at random states of random trees and
  chains, 1e-12 relative to the largest derivative, in the NumPy and the C
  backend;
* the Lagrange reference (``bondgraph.reference``): accelerations, mass matrix
  and gravity torques of random trees through the structured solve, 1e-9
  relative (as in test_tree_plumbing.py);
* the dense fallback of the structured code (taken when a multiplier of the
  static order is not finite or too large): forced with ``MAX_MULTIPLIER = 0``,
  it must give the same derivatives as the dense solve, 1e-12;
* the cost of the static elimination grows linearly along a chain (no
  fill-in outside the groups): from N = 16 to 32 at most 2.5x its flops, where a
  dense LU grows 8x.
"""
from __future__ import annotations

import numpy as np
import pytest

from bondgraph import compile_model, crosscheck
from bondgraph.codegen import blocksolve
from bondgraph.codegen.python import generate_python
from bondgraph.mechanics import add_serial_chain
from bondgraph.model import Model
from bondgraph.reference import LagrangeModel, random_chain

TOL = 1e-12


def tree_model(table: dict) -> Model:
    """A model of the tree table: one 1-joint add_serial_chain per joint, on its parent's ports."""
    joints = table["joints"]
    m = Model(table["name"])
    ports: dict = {}
    for i, row in enumerate(joints):
        tau = m.input(f"tau{i + 1}", 0.0)
        leaf = not any(j["parent"] == i for j in joints)
        one = {"gravity": table["gravity"], "joints": [dict(row, parent=-1)],
               "tip": {"alpha": 0.0, "a": 0.0, "d": 0.0}}
        out = add_serial_chain(m, one, prefix=f"t{i + 1}_", torques=[tau], outputs=False,
                               base=ports.get(row["parent"]), free_end=leaf)
        link, q, qd = out[0]
        ports[i] = link
        m.output(f"q{i + 1}", q)
        m.output(f"w{i + 1}", qd)
    return m


def chain_model(n: int, seed: int) -> Model:
    m = Model(f"chain{n}")
    taus = [m.input(f"tau{i + 1}", 0.0) for i in range(n)]
    add_serial_chain(m, random_chain(n, seed), torques=taus)
    return m


def _numpy(system, mode: str, monkeypatch):
    monkeypatch.setattr(blocksolve, "MODE", mode)
    for b in system.blocks:
        b.__dict__.pop("_plan", None)
    model = generate_python(system)
    plans = [blocksolve.plan_for(b) for b in system.blocks if b.linear]
    return model, plans


def _compare(system, a, b, seed: int, n: int = 20) -> float:
    rng = np.random.default_rng(seed)
    p = np.array([v for _, _, v, _ in system.parameters], dtype=float)
    worst = 0.0
    for _ in range(n):
        x = rng.uniform(-1.5, 1.5, len(system.states))
        u = rng.uniform(-2, 2, len(system.inputs))
        da, db = a.derivatives(0.3, x, u, p), b.derivatives(0.3, x, u, p)
        worst = max(worst, float(np.abs(da - db).max() / np.abs(db).max()))
    return worst


@pytest.mark.parametrize("n, seed", [(5, 3), (6, 11), (7, 29)])
def test_structured_solve_matches_dense_on_random_trees(monkeypatch, n, seed):
    table = random_chain(n, seed, tree=True)
    parents = [j["parent"] for j in table["joints"]]
    assert len(set(parents)) < len(parents)   # really branched
    system = compile_model(tree_model(table))
    structured, plans = _numpy(system, "structured", monkeypatch)
    assert any(p is not None for p in plans)
    plan = next(p for p in plans if p is not None)
    assert plan.groups >= 2 and plan.block.size > max(b.size for b in system.blocks)
    dense, none = _numpy(system, "dense", monkeypatch)
    assert all(p is None for p in none)
    assert _compare(system, structured, dense, seed) < TOL


def test_structured_solve_matches_dense_on_a_chain(monkeypatch):
    system = compile_model(chain_model(8, 5))
    structured, plans = _numpy(system, "structured", monkeypatch)
    assert plans[0] is not None
    dense, _ = _numpy(system, "dense", monkeypatch)
    assert _compare(system, structured, dense, 1) < TOL


def test_structured_solve_against_the_lagrange_reference(monkeypatch):
    table = random_chain(6, 7, tree=True)
    monkeypatch.setattr(blocksolve, "MODE", "structured")
    system = compile_model(tree_model(table))
    fig = crosscheck.pointwise(system, LagrangeModel.from_dict(table), n_points=60, seed=4, backend="numpy")
    assert all(blocksolve.plan_for(b) is not None for b in system.blocks if b.linear and b.size >= 3)
    assert fig["qdd_rel"] < 1e-9, fig
    assert fig["mass_matrix_rel"] < 1e-9, fig
    assert fig["gravity_rel"] < 1e-9, fig


def test_dense_fallback_of_the_structured_code(monkeypatch):
    system = compile_model(tree_model(random_chain(5, 3, tree=True)))
    dense, _ = _numpy(system, "dense", monkeypatch)
    monkeypatch.setattr(blocksolve, "MAX_MULTIPLIER", 0.0)   # every multiplier check fails
    fallback, plans = _numpy(system, "structured", monkeypatch)
    assert any(p is not None for p in plans) and "np.linalg.solve" in fallback.source
    assert _compare(system, fallback, dense, 2) < TOL


def test_elimination_cost_is_linear_along_a_chain():
    flops = {}
    for n in (16, 32):
        system = compile_model(chain_model(n, 2))
        (b,) = [b for b in system.blocks if b.linear]
        blk, groups = blocksolve.local_block(b)
        assert groups == n
        # the groups' coupling graph is a path: leaves to root, no fill outside a parent
        assert blocksolve.group_order(blk.res_masks, blk.groups) is not None
        flops[n] = blocksolve.elimination(blk.res_masks, blk.groups)[1]
    assert flops[32] < 2.5 * flops[16], flops


def test_a_coupling_graph_with_a_cycle_is_not_ordered_as_a_tree():
    # rows 0-1-2-0 coupled in a ring: no forest, Markowitz over the whole matrix
    masks = [0b011 | 0b100, 0b011 | 0b100, 0b111]
    assert blocksolve.group_order(masks, ["a", "b", "c"]) is None
    steps, _ = blocksolve.elimination(masks, ["a", "b", "c"])
    assert sorted(k for _, k, _, _ in steps) == [0, 1, 2]


def test_structured_solve_in_c(monkeypatch, tmp_path):
    # two small gcc builds (about 5 s of CPU in all)
    from bondgraph.codegen.c import CompilerUnavailable, compile_c_model

    monkeypatch.setenv("BONDGRAPH_CACHE_DIR", str(tmp_path))
    system = compile_model(tree_model(random_chain(5, 3, tree=True)))
    dense_py, _ = _numpy(system, "dense", monkeypatch)
    try:
        monkeypatch.setattr(blocksolve, "MODE", "structured")
        for b in system.blocks:
            b.__dict__.pop("_plan", None)
        structured = compile_c_model(system)
        assert "static sparse LU" in structured.source
        monkeypatch.setattr(blocksolve, "MAX_MULTIPLIER", 0.0)
        for b in system.blocks:
            b.__dict__.pop("_plan", None)
        fallback = compile_c_model(system)
    except CompilerUnavailable:
        pytest.skip("no C compiler")
    assert _compare(system, structured, dense_py, 5) < TOL
    assert _compare(system, fallback, dense_py, 6) < TOL


def test_small_mechanisms_keep_the_dense_solve(monkeypatch):
    # the estimate chooses the dense solve where it is cheaper: a 4-link chain
    monkeypatch.setattr(blocksolve, "MODE", "auto")
    system = compile_model(chain_model(4, 9))
    assert [blocksolve.plan_for(b) for b in system.blocks if b.linear] == [None]
