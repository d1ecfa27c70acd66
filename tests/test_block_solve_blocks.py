"""Block pivoting of the structured solve (``blocksolve.block_elimination``, issue 9).

The static scalar order of the structured solve pivots on entries chosen from
the structure alone; on the 56-DOF robot some vanish at rest, and the order
tried again around them was ill-conditioned along the motion.  With block
pivoting only the pivots that are unmodified constants of magnitude about 1 (a
substitution by an equation of coefficient +-1, as the tearing does) are static;
the other tears of each group are eliminated together as one small dense block
with partial pivoting at run time, and the Schur complement goes onto the
neighbouring groups' tears.

References and tolerances:

* ``block_solve`` (NumPy) and ``bg_block_solve`` (C) against ``numpy.linalg.solve``
  on random matrices whose diagonal is zero (no static order without row
  exchanges exists for them), 1e-12 relative;
* the structured solve with block pivoting against the dense solve over the
  default tears, at random states of random trees and of a chain, 1e-12
  relative to the largest derivative, in the NumPy backend and in C;
* a 3x3 whose static order pivots first on sin(q) (zero at q = 0; the original
  code refused such a plan): the code of the block steps against NumPy's dense
  solve at q = 0 and at random q, 1e-12.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import sympy as sp

from bondgraph import compile_model
from bondgraph.codegen import blocksolve
from bondgraph.reference import random_chain

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_block_solve import TOL, _compare, _numpy, chain_model, tree_model  # noqa: E402


@pytest.fixture(autouse=True)
def block_pivoting(monkeypatch):
    monkeypatch.setattr(blocksolve, "PIVOTING", "block")


def _zero_diagonal(rng, m: int, nc: int):
    d = rng.normal(size=(m, m))
    np.fill_diagonal(d, 0.0)
    return d, rng.normal(size=(m, nc))


def test_block_solve_pivots_at_run_time():
    rng = np.random.default_rng(3)
    for m in (1, 2, 3, 6, 13):
        for nc in (1, 4):
            d, c = _zero_diagonal(rng, m, nc) if m > 1 else (rng.normal(size=(1, 1)), rng.normal(size=(1, nc)))
            x = np.array(blocksolve.block_solve(d.tolist(), c.tolist()))
            ref = np.linalg.solve(d, c)
            assert np.abs(x - ref).max() <= TOL * max(1.0, np.abs(ref).max())
    with pytest.raises(ZeroDivisionError):
        blocksolve.block_solve([[1.0, 2.0], [2.0, 4.0]], [[1.0], [1.0]])
    with pytest.raises(ZeroDivisionError):
        blocksolve.block_solve([[np.nan, 0.0], [0.0, 1.0]], [[1.0], [1.0]])


def test_bg_block_solve_in_c(tmp_path):
    import ctypes
    import shutil
    import subprocess
    from pathlib import Path

    gcc = shutil.which("gcc") or shutil.which("cc")
    if gcc is None:
        pytest.skip("no C compiler")
    inc = Path(blocksolve.__file__).parent
    src = tmp_path / "t.c"
    src.write_text('#include "bg_linalg.h"\n'
                   "double solve(int m, int nc, double *D, double *C) { return bg_block_solve(m, nc, D, C); }\n")
    lib = tmp_path / "t.so"
    subprocess.run([gcc, "-O1", "-shared", "-fPIC", f"-I{inc}", str(src), "-o", str(lib), "-lm"], check=True)
    f = ctypes.CDLL(str(lib)).solve
    f.restype = ctypes.c_double
    P = ctypes.POINTER(ctypes.c_double)
    f.argtypes = [ctypes.c_int, ctypes.c_int, P, P]
    rng = np.random.default_rng(5)
    for m, nc in ((2, 1), (6, 7), (13, 3)):
        d, c = _zero_diagonal(rng, m, nc)
        dd, cc = np.ascontiguousarray(d.copy()), np.ascontiguousarray(c.copy())
        assert 1.0 <= f(m, nc, dd.ctypes.data_as(P), cc.ctypes.data_as(P)) < 1e12
        ref = np.linalg.solve(d, c)
        assert np.abs(cc - ref).max() <= TOL * max(1.0, np.abs(ref).max())
    d = np.array([[1.0, 2.0], [2.0, 4.0]])
    c = np.ones((2, 1))
    assert f(2, 1, d.ctypes.data_as(P), c.ctypes.data_as(P)) == float("inf")


def _has_blocks(plan) -> bool:
    return any(len(s) == 5 for s in plan.steps)


@pytest.mark.parametrize("n, seed", [(5, 3), (6, 11), (7, 29), (9, 2)])
def test_block_pivoting_matches_dense_on_random_trees(monkeypatch, n, seed):
    system = compile_model(tree_model(random_chain(n, seed, tree=True)))
    structured, plans = _numpy(system, "structured", monkeypatch)
    plan = next(p for p in plans if p is not None)
    assert _has_blocks(plan)
    dense, _ = _numpy(system, "dense", monkeypatch)
    assert _compare(system, structured, dense, seed) < TOL


def test_block_pivoting_matches_dense_on_a_chain(monkeypatch):
    system = compile_model(chain_model(8, 5))
    structured, plans = _numpy(system, "structured", monkeypatch)
    assert plans[0] is not None and _has_blocks(plans[0])
    dense, _ = _numpy(system, "dense", monkeypatch)
    assert _compare(system, structured, dense, 1) < TOL


def test_block_pivoting_in_c(monkeypatch, tmp_path):
    # two small gcc builds: block pivoting, and its dense fallback forced (a pivot check that fails)
    from bondgraph.codegen.c import CompilerUnavailable, compile_c_model

    monkeypatch.setenv("BONDGRAPH_CACHE_DIR", str(tmp_path))
    system = compile_model(tree_model(random_chain(6, 11, tree=True)))
    dense_py, _ = _numpy(system, "dense", monkeypatch)
    try:
        monkeypatch.setattr(blocksolve, "MODE", "structured")
        for b in system.blocks:
            b.__dict__.pop("_plan", None)
        structured = compile_c_model(system)
        assert "bg_block_solve(" in structured.source
        monkeypatch.setattr(blocksolve, "MAX_MULTIPLIER", 0.0)
        for b in system.blocks:
            b.__dict__.pop("_plan", None)
        fallback = compile_c_model(system)
    except CompilerUnavailable:
        pytest.skip("no C compiler")
    assert _compare(system, structured, dense_py, 5) < TOL
    assert _compare(system, fallback, dense_py, 6) < TOL


def _run_plan(steps, a: np.ndarray, r: np.ndarray) -> np.ndarray:
    """The NumPy code of emit_solve for ``steps`` run on the numbers ``a``, ``r`` (x of a x = r)."""
    n = len(r)
    rows = [[(k, repr(float(a[i, k]))) for k in range(n) if a[i, k] != 0.0 or (i, k) in pattern]
            for i in range(n)]
    lines: list = []
    nb = [0]

    def solve_block(dm, cm):
        nb[0] += 1
        lines.append(f"_X{nb[0]} = _block_solve([{', '.join('[' + ', '.join(x) + ']' for x in dm)}], "
                     f"[{', '.join('[' + ', '.join(x) + ']' for x in cm)}])")
        return [[f"_X{nb[0]}[{i}][{c}]" for c in range(len(cm[0]))] for i in range(len(cm))], None

    plan = blocksolve.Plan(None, steps, 2, 0, 0)
    xs, _checks, _orig = blocksolve.emit_solve(plan, rows, [repr(float(v)) for v in r],
                                               lambda lhs, rhs: lines.append(f"{lhs} = {rhs}"),
                                               solve_block=solve_block)
    ns = {"_block_solve": blocksolve.block_solve}
    exec("\n".join(lines), ns)
    return np.array([ns[x] for x in xs])


pattern: set = set()


def test_a_pivot_that_is_zero_at_rest_is_taken_care_of_by_block_pivoting():
    """3x3 in groups a = {0, 1}, b = {2}: the scalar static order pivots first on sin(q), zero
    at q = 0 (the original code refused the plan, without ordering again); block pivoting
    eliminates columns 0 and 1 as one 2x2 block with row exchanges.  The reference is NumPy's
    dense solve at q = 0 and at random q, 1e-12."""
    q = sp.Symbol("q")
    entries = {0: {0: sp.sin(q), 1: 1}, 1: {0: 1, 1: 3, 2: 1}, 2: {1: 1, 2: 3}}
    masks = [sum(1 << k for k in entries[i]) for i in range(3)]
    pattern.clear()
    pattern.update((i, k) for i in entries for k in entries[i])
    steps, _ = blocksolve.elimination(masks)
    assert (steps[0][0], steps[0][1]) == (0, 0)   # the static order pivots on sin(q) first
    constant = [{k: (float(d) if sp.sympify(d).is_Number else None) for k, d in entries[i].items()}
                for i in range(3)]
    bsteps, _ = blocksolve.block_elimination(masks, ["a", "a", "b"], constant)
    assert any(len(st_) == 5 and 0 in st_[2] and len(st_[2]) > 1 for st_ in bsteps), bsteps
    rng = np.random.default_rng(2)
    for qv in [0.0] + list(rng.uniform(-3, 3, 5)):
        a = np.array([[np.sin(qv), 1, 0], [1, 3, 1], [0, 1, 3]])
        rhs = rng.normal(size=3)
        x = _run_plan(bsteps, a, rhs)
        ref = np.linalg.solve(a, rhs)
        assert np.max(np.abs(x - ref)) <= TOL * np.max(np.abs(ref))
