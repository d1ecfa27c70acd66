"""The static sparse LU of flat linear blocks in chunked C functions (issue 9).

A mechanism's linear block over the default tears (the joint accelerations)
has the joint-space inertia matrix as Newton matrix, up to sign: symmetric
positive definite, with the tree's pattern.  In a chunked C function
(``bondgraph.codegen.c._Emitter.flat_linear_block``) it is solved by a
straight-line LU over its static nonzeros with diagonal pivots, leaves first
(``_Emitter._sparse_lu``), with a run-time pivot check that falls back to
the dense ``bg_lu_solve``.  ``$BONDGRAPH_C_CHUNK`` forces the chunked path on
these small trees; ``blocksolve.MODE = "dense"`` keeps the default tears.

References and tolerances:

* the dense solve of the same equation system in NumPy (LU with partial
  pivoting, ``generate_python``): 1e-12 relative to the largest derivative,
  at random states (only rounding differs);
* the same C without the sparse LU (``c.SPARSE_LU = False``): 1e-12;
* the fallback, forced by ``c.SPARSE_LU_FORCE_FALLBACK`` (every pivot check
  fails at run time) or by ``c.SPARSE_LU_MULTIPLIER = 0`` (every multiplier
  check): 1e-12 against the dense NumPy solve, and bitwise equal to the dense
  C (the same ``bg_lu_solve`` on the same matrix);
* the Lagrange reference (``bondgraph.reference``): accelerations through the
  sparse-LU C, 1e-9 relative (as in test_block_solve.py).
"""
from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from bondgraph import compile_model, crosscheck
from bondgraph.codegen import blocksolve
from bondgraph.codegen import c as cgen
from bondgraph.codegen.c import CompilerUnavailable, compile_c_model
from bondgraph.codegen.python import generate_python
from bondgraph.reference import LagrangeModel, random_chain

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_block_solve import chain_model, tree_model  # noqa: E402

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")

TOL = 1e-12
MARK = "static sparse LU, diagonal pivots"
_SYSTEMS: dict = {}


@pytest.fixture(autouse=True)
def _private_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("BONDGRAPH_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "bg-cache"))
    monkeypatch.setattr(blocksolve, "MODE", "dense")


def tree_system(n: int, seed: int):
    if (n, seed) not in _SYSTEMS:
        table = random_chain(n, seed, tree=True)
        system = compile_model(tree_model(table))
        for b in system.blocks:
            b.__dict__.pop("_plan", None)
        _SYSTEMS[(n, seed)] = (table, system)
    return _SYSTEMS[(n, seed)]


def chunked_c(system, monkeypatch, chunk: int = 40):
    monkeypatch.setenv("BONDGRAPH_C_CHUNK", str(chunk))
    try:
        return compile_c_model(system)
    except CompilerUnavailable:
        pytest.skip("no C compiler")
    finally:
        monkeypatch.delenv("BONDGRAPH_C_CHUNK")


def states(system, seed: int, n: int = 20):
    rng = np.random.default_rng(seed)
    p = np.array([v for _, _, v, _ in system.parameters], dtype=float)
    for _ in range(n):
        yield (0.3, rng.uniform(-1.5, 1.5, len(system.states)), rng.uniform(-2, 2, len(system.inputs)), p)


def worst(system, a, b, seed: int) -> float:
    out = 0.0
    for t, x, u, p in states(system, seed):
        da, db = a.derivatives(t, x, u, p), b.derivatives(t, x, u, p)
        out = max(out, float(np.abs(da - db).max() / np.abs(db).max()))
    return out


@pytest.mark.parametrize("n, seed", [(7, 3), (10, 7)])
def test_sparse_lu_matches_the_dense_solve_on_random_trees(monkeypatch, n, seed):
    _table, system = tree_system(n, seed)
    ref = generate_python(system)
    sparse = chunked_c(system, monkeypatch)
    assert MARK in sparse.source
    sparse._wb[:] = np.nan  # noqa: SLF001: the entries outside the pattern are never written, nor read
    monkeypatch.setattr(cgen, "SPARSE_LU", False)
    dense = chunked_c(system, monkeypatch)
    assert MARK not in dense.source
    assert worst(system, sparse, ref, seed) < TOL
    assert worst(system, sparse, dense, seed + 1) < TOL


def test_forced_fallback_gives_the_dense_answer(monkeypatch):
    _table, system = tree_system(7, 3)
    ref = generate_python(system)
    monkeypatch.setattr(cgen, "SPARSE_LU_FORCE_FALLBACK", True)
    fallback = chunked_c(system, monkeypatch)
    assert MARK in fallback.source
    fallback._wb[:] = np.nan  # noqa: SLF001: the fallback zeroes the entries outside the pattern itself
    monkeypatch.setattr(cgen, "SPARSE_LU_FORCE_FALLBACK", False)
    monkeypatch.setattr(cgen, "SPARSE_LU", False)
    dense = chunked_c(system, monkeypatch)
    assert worst(system, fallback, ref, 4) < TOL
    for t, x, u, p in states(system, 9, n=6):   # the same bg_lu_solve on the same matrix
        np.testing.assert_array_equal(fallback.derivatives(t, x, u, p), dense.derivatives(t, x, u, p))


def test_a_large_multiplier_takes_the_dense_fallback(monkeypatch):
    """With the bound at 0, every nonzero multiplier fails its check: the same answer as the dense C."""
    _table, system = tree_system(7, 3)
    monkeypatch.setattr(cgen, "SPARSE_LU_MULTIPLIER", 0.0)
    guarded = chunked_c(system, monkeypatch)
    assert MARK in guarded.source and ") <= 0.0" in guarded.source
    guarded._wb[:] = np.nan  # noqa: SLF001
    monkeypatch.setattr(cgen, "SPARSE_LU", False)
    dense = chunked_c(system, monkeypatch)
    for t, x, u, p in states(system, 11, n=6):   # the same bg_lu_solve on the same matrix
        np.testing.assert_array_equal(guarded.derivatives(t, x, u, p), dense.derivatives(t, x, u, p))


def test_a_dense_chain_keeps_the_dense_solve(monkeypatch):
    system = compile_model(chain_model(6, 5))
    src = chunked_c(system, monkeypatch).source
    assert MARK not in src and "bg_lu_solve(" in src


@pytest.mark.slow
def test_sparse_lu_against_the_lagrange_reference(monkeypatch):
    table, system = tree_system(10, 7)
    monkeypatch.setenv("BONDGRAPH_C_CHUNK", "60")
    try:
        fig = crosscheck.pointwise(system, LagrangeModel.from_dict(table), n_points=40, seed=4, backend="c")
    except CompilerUnavailable:
        pytest.skip("no C compiler")
    assert fig["qdd_rel"] < 1e-9, fig
