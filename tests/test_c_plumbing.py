"""The plumbing between chunk functions (issue 9, C build): fewer ``V`` lines, shared trig, same bits.

A split function passes the locals that cross a cut through ``V`` in
``work`` (``bondgraph.codegen.c``, "splitting").  Three things cut that
plumbing, none of which may change a number:

* chunks end where the fewest locals are live across the cut
  (``c._split_items``, ``CUT_SLACK``);
* a crossing local that a chunk reads once is read as ``V[k]`` there, and one
  that its chunk only defines is defined as ``V[k] = ...`` (``c._plumb``);
* a one-line copy ``const double a = b;`` of a ``const`` local is dropped and
  its readers read b (``c._drop_copies``);
* a sin/cos of the call's inputs that a function writes more than once is
  computed once, into a local ahead of everything (``c._hoist_trig``); one
  that several chunks still compute, once into ``work`` (``c._shared_trig``).

The reference for the counts is the old scheme, rebuilt from the same code
with the greedy cut (``CUT_SLACK = 1``: a chunk ends only when the next item
would not fit) and ``_plumb`` as the identity; the reference for the numbers
is the unsplit library (no chunks, no ``V``, every trig call in place),
compared bitwise.
"""
from __future__ import annotations

import re
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_c_backend import random_points  # noqa: E402

from bondgraph.codegen import c as cmod  # noqa: E402
from bondgraph.codegen.c import compile_c_model, generate_c  # noqa: E402

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")

_LOAD = re.compile(r"^\s*const double \w+ = V\[\d+\];$", re.M)
_STORE = re.compile(r"^\s*V\[\d+\] = \w+;$", re.M)
_V_ANY = re.compile(r"\bV\[\d+\]")
_SYSTEM: list = []


def chain3():
    """Three identical 3D links (bench_scale's chain): trig of every angle, one linear block."""
    if not _SYSTEM:
        sys.path.insert(0, str(Path(__file__).resolve().parent / "benchmarks"))
        from bench_scale import build_chain

        from bondgraph.equations import compile_model

        _SYSTEM.append(compile_model(build_chain(3)))
    return _SYSTEM[0]


@pytest.fixture(autouse=True)
def _private_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("BONDGRAPH_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "bg-cache"))


def source(monkeypatch, chunk: int, old: bool = False) -> str:
    monkeypatch.setenv("BONDGRAPH_C_CHUNK", str(chunk))
    with monkeypatch.context() as m:
        if old:
            m.setattr(cmod, "CUT_SLACK", 1.0, raising=False)
            m.setattr(cmod, "_plumb", lambda items, loads, stores, slots: (items, set()), raising=False)
            m.setattr(cmod, "_shared_trig", lambda chunks, base: (chunks, []), raising=False)
            m.setattr(cmod, "_drop_copies", lambda items: items, raising=False)
            m.setattr(cmod, "_hoist_trig", lambda lines: lines, raising=False)
        return generate_c(chain3(), jacobian=False)


def test_fewer_v_lines_than_the_old_plumbing(monkeypatch):
    old = source(monkeypatch, 60, old=True)
    new = source(monkeypatch, 60)
    n_old = len(_LOAD.findall(old)) + len(_STORE.findall(old))
    n_new = len(_LOAD.findall(new)) + len(_STORE.findall(new))
    assert n_old > 20  # the model really crosses many cuts
    # most crossing locals are read once by the next chunk, or only defined in their own:
    # those need no load or store line any more
    assert n_new < 0.6 * n_old, (n_new, n_old)
    assert new.count("\n") < old.count("\n")
    # every V slot still written is read somewhere (no dead plumbing) and the other way round
    written = set(re.findall(r"\b(V\[\d+\]) = ", new))
    read = set(_V_ANY.findall(re.sub(r"\bV\[\d+\] = ", "", new)))
    assert written == read


def _functions(src: str) -> dict:
    """The text of each contract function of a generated source, its chunk functions included."""
    out: dict = {}
    for f in re.split(r"\n(?=(?:BG__HIDDEN )?int bg_)", src):
        m = re.match(r"(?:BG__HIDDEN )?int bg__?([a-z]+?)(?:_\d+)?\(", f)
        if m and "{" in f:
            out[m.group(1)] = out.get(m.group(1), "") + f
    return out


def test_each_trig_value_is_computed_once(monkeypatch):
    """A sin/cos of the inputs is called once per function: first the hoisted locals, then the chunks."""
    monkeypatch.setenv("BONDGRAPH_C_TEMPLATE", "0")  # loops over copies (forced on) keep the angles inside their loop
    old = _functions(source(monkeypatch, 25, old=True))
    new = _functions(source(monkeypatch, 25))
    assert cmod._TRIG.findall(old["derivatives"])
    for name in old:
        calls_old = cmod._TRIG.findall(old[name])
        calls_new = cmod._TRIG.findall(new[name])
        if not calls_old:
            continue
        assert len(calls_new) == len(set(calls_new)), name  # each call text once
        assert set(calls_new) == set(calls_old), name  # the same values, none lost
        assert len(calls_old) > len(set(calls_old)), name  # the old code repeats them
        for call in set(calls_new):
            assert re.search(r"const double b0_tr\d+ = " + re.escape(call) + ";", new[name]) \
                or new[name].count(call) == 1


def test_hoisted_trig_gives_the_same_bits(monkeypatch):
    system = chain3()
    monkeypatch.setenv("BONDGRAPH_C_TEMPLATE", "0")  # the chain's loops over copies already call each once
    monkeypatch.setattr(cmod, "_shared_trig", lambda chunks, base: (chunks, []))  # repeats stay in place
    monkeypatch.setenv("BONDGRAPH_C_CHUNK", "25")
    hoisted = compile_c_model(system)
    with monkeypatch.context() as m:
        m.setattr(cmod, "_hoist_trig", lambda lines: lines)
        plain = compile_c_model(system)
    trig = re.compile(r"\b(?:sin|cos)\(")
    assert len(trig.findall(hoisted.source)) < len(trig.findall(plain.source))
    for t, x, u, p in random_points(system, n=5, seed=4):
        np.testing.assert_array_equal(hoisted.derivatives(t, x, u, p), plain.derivatives(t, x, u, p))
        np.testing.assert_array_equal(hoisted.outputs(t, x, u, p), plain.outputs(t, x, u, p))


def test_dropped_copies_read_their_source():
    """Copies of a const local are dropped (also chains of them); copies of anything else stay."""
    items = ["    const double v1 = x[0]*2.0;",
             "    const double v2 = v1;",
             "    const double v3 = v2;",
             "    double v4;",
             "    { v4 = v3 + 1.0; }",
             "    const double v5 = v4;",
             "    /* v3 */ dx[0] = v3*v5;"]
    out = cmod._drop_copies(items)
    assert out == ["    const double v1 = x[0]*2.0;",
                   "    double v4;",
                   "    { v4 = v1 + 1.0; }",
                   "    const double v5 = v4;",  # v4 is not const: its copy stays
                   "    /* v3 */ dx[0] = v1*v5;"]


@pytest.mark.parametrize("chunk", [7, 25, 60])
def test_same_bits_as_unsplit(chunk, monkeypatch):
    system = chain3()
    monkeypatch.setenv("BONDGRAPH_C_CHUNK", "0")
    plain = compile_c_model(system)
    monkeypatch.setenv("BONDGRAPH_C_CHUNK", str(chunk))
    split = compile_c_model(system)
    assert "bg__derivatives_1(" in split.source and "bg__derivatives_1(" not in plain.source
    for t, x, u, p in random_points(system, n=5, seed=3):
        np.testing.assert_array_equal(split.derivatives(t, x, u, p), plain.derivatives(t, x, u, p))
        np.testing.assert_array_equal(split.outputs(t, x, u, p), plain.outputs(t, x, u, p))
