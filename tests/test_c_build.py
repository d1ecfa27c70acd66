"""Less C for the same numbers: copies in the generated C (issue 9, C build at 56 DOF).

In split C a linear block forms its Newton matrix by forward tangents over
its tears (``_Emitter._loop_tangents``).  Two rules shrink that code without
changing an operation on a value that is read:

* a copy ``a = c*b`` of an inner variable with c = +-2^k (1, -1, 2, 0.5, ...)
  reads b's tangents, with c folded into the factors of its readers, instead
  of writing c times them (exact: scaling by a power of two commutes with
  rounding);
* a copy ``v = w`` of a named value (a program step, or an inner variable of
  a flat block in either pass) takes w's C name instead of a statement.

The checks: no copied tangent and no ``const double v1 = v0;`` are left (both
fail on the code before: assistant.bg had 47 k and 14.6 k such lines of
108 k); the numbers are the unsplit C's bit for bit (the unsplit C forms the
matrix by :func:`bondgraph.codegen.python.emit_tangents`) and the NumPy
backend's to 1e-12 relative; and with every double of ``work`` set to NaN
before the first call (so that a value read from a double nobody wrote, e.g.
a shared tangent freed too early, would show) the results are still finite
and the same.
"""
from __future__ import annotations

import math
import re
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent / "benchmarks"))
from test_c_backend import random_points  # noqa: E402

from bondgraph.codegen.c import compile_c_model, generate_c  # noqa: E402

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")

_TANGENT = re.compile(r"^\s*(?:for \(int q_ = \d+; q_ < \d+; \+\+q_\) )?G\[(\d+) \+ (q_|\d+)\] = (.*);$")
_COPY = re.compile(r"^\s*(?:for \(int q_ = \d+; q_ < \d+; \+\+q_\) )?G\[\d+ \+ (?:q_|\d+)\] = "
                   r"(-?\d+\.\d*)\*G\[(\d+) \+ (?:q_|\d+)\];$")


def _copy_of(line: str):
    """The slot a tangent statement copies with a factor +-2^k (1.0, -2.0, 0.5, ...), else None."""
    m = _COPY.match(line)
    return m.group(2) if m and math.frexp(abs(float(m.group(1))))[0] == 0.5 else None


@pytest.fixture(autouse=True)
def _private_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("BONDGRAPH_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "bg-cache"))


_SYSTEMS: dict = {}


def system_of(name: str):
    """``chain``: 4 identical 3D links (one block of 4 tears, no strides);
    ``upper_body``: robots/upper_body.bg (16 DOF, a tree)."""
    if name not in _SYSTEMS:
        from bench_scale import build_chain, build_file

        from bondgraph.equations import compile_model

        root = Path(__file__).resolve().parents[1]
        model = build_chain(4) if name == "chain" else build_file(str(root / "robots" / f"{name}.bg"))
        _SYSTEMS[name] = compile_model(model)
    return _SYSTEMS[name]


def _tangent_statements(source: str) -> list[tuple[str, str]]:
    """(slot, terms with the position written as q_) of every tangent statement, in order."""
    out = []
    for line in source.splitlines():
        m = _TANGENT.match(line)
        if m:
            q = m.group(2)
            terms = m.group(3) if q == "q_" else m.group(3).replace(f" + {q}]", " + q_]")
            out.append((m.group(1), terms))
        else:
            out.append(None)
    return out


@pytest.mark.parametrize("name", ["chain", "upper_body"])
def test_no_copied_tangents_and_no_copied_values(name, monkeypatch):
    monkeypatch.setenv("BONDGRAPH_C_CHUNK", "50")
    source = generate_c(system_of(name), jacobian=False)
    lines = source.splitlines()
    assert sum(1 for s in _tangent_statements(source) if s) > 20  # the flat path with tangent loops is taken
    st = _tangent_statements(source)
    # one variable's tangent: successive tangent statements of one slot (a
    # chunk boundary may fall between them); a copy is such a run whose every
    # statement is +-2^k times one and the same slot
    runs: list = []
    for i, s in enumerate(st):
        if s is None:
            continue
        if runs and st[runs[-1][0]][0] == s[0]:
            runs[-1].append(i)
        else:
            runs.append([i])
    copies = []
    for run in runs:
        sources = [_copy_of(lines[i]) for i in run]
        if None not in sources and len(set(sources)) == 1:
            copies.append(lines[run[0]])
    assert copies == []
    assert [x for x in lines if re.fullmatch(r"\s*const double v\d+ = v\d+;", x)] == []


@pytest.mark.parametrize("name", ["chain", pytest.param("upper_body", marks=pytest.mark.slow)])
def test_same_bits_as_unsplit_and_numpy_and_nothing_unwritten_is_read(name, monkeypatch):
    """upper_body: two builds of 15 k lines, about 15 s CPU."""
    from bondgraph.codegen.python import generate_python

    system = system_of(name)

    monkeypatch.setenv("BONDGRAPH_C_CHUNK", "0")
    plain = compile_c_model(system)
    monkeypatch.setenv("BONDGRAPH_C_CHUNK", "50")
    split = compile_c_model(system)
    monkeypatch.delenv("BONDGRAPH_C_CHUNK")
    assert "G[" in split.source and "G[" not in plain.source
    if name == "chain":
        assert "*((" in split.source  # copies by a factor nested into their one reader (c._loop_tangents)
    split._wb[:] = np.nan  # noqa: SLF001: no value may come from a double nobody wrote
    py = generate_python(system)
    for t, x, u, p in random_points(system, n=4, seed=7):
        d = split.derivatives(t, x, u, p)
        assert np.all(np.isfinite(d))
        np.testing.assert_array_equal(d, plain.derivatives(t, x, u, p))
        np.testing.assert_array_equal(split.outputs(t, x, u, p), plain.outputs(t, x, u, p))
        ref = py.derivatives(t, x, u, p)
        assert np.max(np.abs(d - ref)) <= 1e-12 * max(1.0, np.max(np.abs(ref)))


def test_tangent_order_walks_the_tree_of_the_pattern():
    """``c._tangent_order`` on the pattern of a tree (a row: the joint's ancestors and its
    subtree) is a depth-first order, each serial run of joints together; on a dense
    pattern it is the order by count.  Reference: the tree itself."""
    from bondgraph.codegen.c import _tangent_order

    # root run 0-1, then two branches 2-3 and 4-5, and a leaf 6 under 3
    parent = {0: None, 1: 0, 2: 1, 3: 2, 4: 1, 5: 4, 6: 3}
    anc = {k: set() for k in parent}
    for k in parent:
        j = parent[k]
        while j is not None:
            anc[k].add(j)
            j = parent[j]
    sub = {k: {j for j in parent if k in anc[j]} for k in parent}
    # tears numbered so that the branches interleave (as the robot's arms did)
    name = {0: 5, 1: 6, 2: 0, 3: 2, 4: 1, 5: 3, 6: 4}
    masks = [0] * 7
    for k in parent:
        for j in anc[k] | sub[k]:
            masks[name[k]] |= 1 << name[j]
    count = [10, 10, 8, 8, 6, 20, 20]  # equal counts within a branch pair: ties by index
    order = _tangent_order(masks, count)
    assert sorted(order) == list(range(7))
    pos = {t: q for q, t in enumerate(order)}
    for k in parent:  # every subtree is a run of positions just after its root joint
        got = sorted(pos[name[j]] for j in sub[k] | {k})
        assert got == list(range(got[0], got[0] + len(got))), (k, order)
        if parent[k] is not None:
            assert pos[name[parent[k]]] < pos[name[k]]
    dense = [(2 ** 7 - 1) & ~(1 << k) for k in range(7)]
    assert _tangent_order(dense, count) == sorted(range(7), key=lambda k: (-count[k], k))
