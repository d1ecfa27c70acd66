"""The structured solve of large affine blocks in chunked C functions (issue 9).

Big programs are split into chunk functions (``bondgraph.codegen.c``); the
structured solve (``bondgraph.codegen.blocksolve.emit_c``: local tears,
static sparse LU, dense fallback) is written as single statements so that a
chunk boundary may fall anywhere inside it.  ``$BONDGRAPH_C_CHUNK`` forces a
tiny chunk size so that these small trees take the split path with many
boundaries inside the block.

References and tolerances:

* the default dense solve of the same equation system (NumPy backend,
  ``MODE = "dense"``: joint accelerations as tears, dense LU with partial
  pivoting): 1e-12 relative to the largest derivative, at random states;
* the Lagrange reference (``bondgraph.reference``): accelerations, mass matrix
  and gravity torques of a random tree through the chunked structured C,
  1e-9 relative (as in test_block_solve.py);
* the same structured solve in one unsplit function: bitwise equal (the same
  IEEE operations in the same order; only their place in the program moves);
* the dense fallback, forced with ``MAX_MULTIPLIER = 0`` (every multiplier
  check fails): the same derivatives as the dense solve, 1e-12; that the
  fallback is really taken at run time is shown by the same build without a
  fallback (``MAX_FALLBACK = 0``), which must report the block as singular.
"""
from __future__ import annotations

import re
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from bondgraph import compile_model, crosscheck
from bondgraph.codegen import blocksolve
from bondgraph.codegen.c import CompilerUnavailable, compile_c_model, split_units
from bondgraph.codegen.python import generate_python
from bondgraph.errors import SimulationError
from bondgraph.reference import LagrangeModel, random_chain

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_block_solve import chain_model, tree_model  # noqa: E402

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")

TOL = 1e-12
_SYSTEMS: dict = {}


@pytest.fixture(autouse=True)
def _private_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("BONDGRAPH_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "bg-cache"))


def tree_system(n: int, seed: int):
    if (n, seed) not in _SYSTEMS:
        table = random_chain(n, seed, tree=True)
        _SYSTEMS[(n, seed)] = (table, compile_model(tree_model(table)))
    return _SYSTEMS[(n, seed)]


def _replan(system, monkeypatch, mode: str) -> None:
    monkeypatch.setattr(blocksolve, "MODE", mode)
    for b in system.blocks:
        b.__dict__.pop("_plan", None)


def dense_reference(system, monkeypatch):
    _replan(system, monkeypatch, "dense")
    return generate_python(system)


def structured_c(system, monkeypatch, chunk: int):
    _replan(system, monkeypatch, "structured")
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


def cut_inside_the_block(source: str) -> int:
    """How many chunk functions hold statements of a structured solve (its ``b<id>_`` locals)."""
    bodies = re.split(r"BG__HIDDEN int bg__derivatives_\d+\(", source)[1:]
    return sum(1 for body in bodies if re.search(r"\bb\d+_[a-z]+\d+", body.split("\n}\n")[0]))


def test_chunked_structured_solve_matches_dense_and_unsplit(monkeypatch):
    _table, system = tree_system(5, 3)
    dense = dense_reference(system, monkeypatch)
    split = structured_c(system, monkeypatch, 40)
    assert "static sparse LU" in split.source and "bg_scatter_lu_solve" in split.source
    assert len(split_units(split.source)) > 1
    assert cut_inside_the_block(split.source) >= 3   # the block is cut into several chunks
    assert worst(system, split, dense, 5) < TOL
    plain = structured_c(system, monkeypatch, 0)
    assert len(split_units(plain.source)) == 1 and "static sparse LU" in plain.source
    for t, x, u, p in states(system, 8, n=6):
        np.testing.assert_array_equal(split.derivatives(t, x, u, p), plain.derivatives(t, x, u, p))
        np.testing.assert_array_equal(split.outputs(t, x, u, p), plain.outputs(t, x, u, p))


def test_dense_fallback_in_a_chunked_function(monkeypatch):
    _table, system = tree_system(5, 3)
    dense = dense_reference(system, monkeypatch)
    monkeypatch.setattr(blocksolve, "MAX_MULTIPLIER", 0.0)   # every multiplier check fails
    fallback = structured_c(system, monkeypatch, 40)
    assert worst(system, fallback, dense, 6) < TOL
    monkeypatch.setattr(blocksolve, "MAX_FALLBACK", 0)       # the same checks, no fallback: an error
    refused = structured_c(system, monkeypatch, 40)
    t, x, u, p = next(states(system, 6))
    with pytest.raises(SimulationError):
        refused.derivatives(t, x, u, p)


@pytest.mark.slow
def test_chunked_structured_solve_against_the_lagrange_reference(monkeypatch):
    table, system = tree_system(6, 7)
    _replan(system, monkeypatch, "structured")
    monkeypatch.setenv("BONDGRAPH_C_CHUNK", "60")
    try:
        fig = crosscheck.pointwise(system, LagrangeModel.from_dict(table), n_points=60, seed=4, backend="c")
    except CompilerUnavailable:
        pytest.skip("no C compiler")
    assert fig["qdd_rel"] < 1e-9, fig
    assert fig["mass_matrix_rel"] < 1e-9, fig
    assert fig["gravity_rel"] < 1e-9, fig


@pytest.mark.slow
@pytest.mark.parametrize("kind, n, seed", [("tree", 7, 29), ("tree", 6, 11), ("chain", 8, 5)])
def test_chunked_structured_solve_on_more_trees(monkeypatch, kind, n, seed):
    system = tree_system(n, seed)[1] if kind == "tree" else compile_model(chain_model(n, seed))
    dense = dense_reference(system, monkeypatch)
    for chunk in (7, 150):
        split = structured_c(system, monkeypatch, chunk)
        assert "static sparse LU" in split.source
        assert worst(system, split, dense, seed) < TOL
