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
* the 56-DOF robot (slow): the structured plan exists with block pivoting (on the
  original code, without ordering again, it was refused: a pivot of the static
  order vanishes at rest), and its NumPy code agrees with the dense solve at rest
  and at random states without taking the dense fallback: to 1e-10 (measured
  3e-13 to 6e-12; the mass matrix's condition, finger inertias 1e-7 of the
  torso's, makes the two eliminations' rounding differ by more than 1e-12).
"""
from __future__ import annotations

import types

import numpy as np
import pytest

from bondgraph import assign_causality, compile_model, derive_equations, load_model
from bondgraph.codegen import blocksolve
from bondgraph.codegen.python import generate_python
from bondgraph.reference import random_chain
from bondgraph.resources import robots_dir

from test_block_solve import TOL, _compare, _numpy, chain_model, tree_model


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
        assert f(m, nc, dd.ctypes.data_as(P), cc.ctypes.data_as(P)) == 0.0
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


@pytest.mark.slow
def test_the_56_dof_robot_block_pivoting_agrees_with_the_dense_solve_without_falling_back(monkeypatch):
    """NumPy backend of the 56-DOF robot: a structured plan (forced, MODE = "structured")
    that the original code refused, against the dense solve at rest and at random states."""
    monkeypatch.setattr(blocksolve, "MODE", "structured")
    system = derive_equations(assign_causality(load_model(robots_dir() / "assistant.bg")))
    blocksolve.know_parameters(system)
    b = max((b for b in system.blocks if b.linear), key=lambda b: b.size)
    plan = blocksolve.plan_for(b)
    assert plan is not None and _has_blocks(plan)
    structured = generate_python(system)
    monkeypatch.setattr(blocksolve, "MODE", "dense")
    b._plan = False
    dense = generate_python(system)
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
    errs = []
    for k in range(6):
        x = x0 if k == 0 else x0 + rng.normal(size=len(x0)) * (0.3 if k < 3 else 1.0)
        f1, f2 = structured.derivatives(0.0, x, u, p), dense.derivatives(0.0, x, u, p)
        errs.append(np.max(np.abs(f1 - f2)) / max(1.0, np.max(np.abs(f2))))
    print("56-DOF robot, block pivoting vs dense, worst relative difference per state:", errs)
    # measured 3e-13 .. 6e-12: the rounding of two different eliminations of a mass matrix
    # whose finger inertias are 1e-7 of the torso's (not within the 1e-12 of the small trees)
    assert max(errs) <= 1e-10
    assert calls == []
