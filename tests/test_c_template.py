"""Repeated runs written as loops (``bondgraph.codegen.template``) against the unrolled C: the same numbers.

The rewrite changes only where operands come from (a C local, a ``work``
slot, an indexed array element, a literal or the same literal in a static
table), never an operation or its order, so the derivatives and outputs are
compared bitwise (``assert_array_equal``) with the library built without it,
at random states and inputs.  Each test also checks that the rewrite took
place (loops in the source; the index-table and constant-table forms where
the model needs them), so that it cannot pass vacuously.
"""
from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent / "benchmarks"))
from test_block_solve import chain_model  # noqa: E402

from bondgraph.causality import assign_causality  # noqa: E402
from bondgraph.codegen import blocksolve, template  # noqa: E402
from bondgraph.codegen.c import compile_c_model, generate_c  # noqa: E402
from bondgraph.equations import derive_equations  # noqa: E402

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _private_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("BONDGRAPH_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "bg-cache"))
    monkeypatch.delenv("BONDGRAPH_C_TEMPLATE", raising=False)


def identical_chain(n: int):
    from bench_scale import build_chain

    return derive_equations(assign_causality(build_chain(n)))


def both(system, monkeypatch, chunk: str | None = None):
    """(unrolled library, looped library, looped source)."""
    if chunk is not None:
        monkeypatch.setenv("BONDGRAPH_C_CHUNK", chunk)
    monkeypatch.setenv("BONDGRAPH_C_TEMPLATE", "0")
    plain = compile_c_model(system)
    monkeypatch.setenv("BONDGRAPH_C_TEMPLATE", "1")
    looped = compile_c_model(system)
    source = generate_c(system, jacobian=False)
    monkeypatch.delenv("BONDGRAPH_C_TEMPLATE")
    if chunk is not None:
        monkeypatch.delenv("BONDGRAPH_C_CHUNK")
    return plain, looped, source


def assert_bitwise(system, a, b, seed: int, n: int = 20) -> None:
    rng = np.random.default_rng(seed)
    p = np.array([v for _, _, v, _ in system.parameters], dtype=float)
    for _ in range(n):
        x = system.initial_state() + rng.uniform(-1.5, 1.5, len(system.states))
        u = rng.uniform(-2, 2, len(system.inputs))
        da, db = a.derivatives(0.3, x, u, p), b.derivatives(0.3, x, u, p)
        assert np.all(np.isfinite(da))
        np.testing.assert_array_equal(da, db)
        np.testing.assert_array_equal(a.outputs(0.3, x, u, p), b.outputs(0.3, x, u, p))


def test_switch(monkeypatch):
    monkeypatch.setattr(template, "ENABLED", False)
    assert not template.enabled(10 ** 9)
    monkeypatch.setenv("BONDGRAPH_C_TEMPLATE", "1")
    assert template.enabled(1)
    monkeypatch.setattr(template, "ENABLED", True)
    monkeypatch.setenv("BONDGRAPH_C_TEMPLATE", "0")
    assert not template.enabled(10 ** 9)
    monkeypatch.delenv("BONDGRAPH_C_TEMPLATE")
    assert template.enabled(1)
    monkeypatch.setattr(template, "ENABLED", None)  # the default: by size
    assert template.enabled(template.MIN_PROGRAM)
    assert not template.enabled(template.MIN_PROGRAM - 1)
    assert not template.enabled()


def test_default_rule_by_size(monkeypatch):
    """The default (no variable, ``ENABLED`` None) rewrites a function of at least
    ``MIN_PROGRAM`` items and leaves a smaller one byte for byte as with
    ``BONDGRAPH_C_TEMPLATE=0``; the rewritten library is bitwise equal to the unrolled one."""
    from bench_template import capture_items

    assert template.ENABLED is None
    system = identical_chain(4)
    monkeypatch.setenv("BONDGRAPH_C_TEMPLATE", "0")
    plain_source = generate_c(system, jacobian=False)
    plain = compile_c_model(system)
    monkeypatch.delenv("BONDGRAPH_C_TEMPLATE")
    n = len(capture_items(system)["bg_derivatives"])
    monkeypatch.setattr(template, "MIN_PROGRAM", n + 1)  # a small program: below the limit
    assert generate_c(system, jacobian=False) == plain_source
    monkeypatch.setattr(template, "MIN_PROGRAM", n)  # a large program: at the limit
    source = generate_c(system, jacobian=False)
    assert "/* template:" in source and source != plain_source
    looped = compile_c_model(system)
    assert "/* template:" in looped.source
    assert_bitwise(system, plain, looped, seed=4)


def test_default_limit_leaves_chain_8_alone(monkeypatch):
    """With the shipped limit, chain N = 8 (about 5.5 k items, slower looped:
    docs/benchmarks.md "Per-kind code") keeps its unrolled code."""
    system = identical_chain(8)
    default = generate_c(system, jacobian=False)
    monkeypatch.setenv("BONDGRAPH_C_TEMPLATE", "0")
    assert default == generate_c(system, jacobian=False)
    monkeypatch.setenv("BONDGRAPH_C_TEMPLATE", "1")
    assert "/* template:" in generate_c(system, jacobian=False)


def test_rewrite_of_a_small_program():
    """Three copies of a two-statement run: one loop, affine operands, outputs in work slots."""
    items = ["    const double v0 = x[0];"]
    for j in range(3):
        items += [f"    const double v{1 + 2 * j} = 2.5*sin(v{2 * j} + x[{j + 1}]);",
                  f"    const double v{2 + 2 * j} = v{1 + 2 * j} - 0.5;"]
    items += ["    dx[0] = v6;"]
    new, nslots, runs = template.rewrite(items, template.find_runs(items, min_items=4))
    assert runs == [(1, 2, 3)]
    text = "\n".join(new)
    assert text.count("for (int i_ = 0; i_ < 3; ++i_)") == 1
    assert "x[1 + 1*i_]" in text and "2.5*sin(" in text
    # v0 (read by copy 0) and v2, v4, v6 (read by the next copy, or dx[0]) live in work
    assert nslots == 4
    assert f"dx[0] = work[{template.BASE} + " in text


def test_identical_chain_unsplit(monkeypatch):
    system = identical_chain(4)
    plain, looped, source = both(system, monkeypatch)
    assert "/* template:" in source
    assert_bitwise(system, plain, looped, seed=1)


def test_different_links_chunked_structured(monkeypatch):
    """Links with different parameters (constant tables), a chunked function, the structured solve."""
    system = derive_equations(assign_causality(chain_model(5, 3)))
    monkeypatch.setattr(blocksolve, "MODE", "structured")
    for b in system.blocks:
        b.__dict__.pop("_plan", None)
    assert any(blocksolve.plan_for(b) for b in system.blocks if b.linear)
    plain, looped, source = both(system, monkeypatch, chunk="300")
    assert "/* template:" in source and "static const double K_[" in source
    assert "BG__HIDDEN int bg__derivatives_1" in source  # chunked
    assert_bitwise(system, plain, looped, seed=2)


@pytest.mark.slow
def test_mobile_manipulator(monkeypatch):
    """The 18-DOF robot: two builds of about 4 s of gcc CPU each, 30-70 s wall under load."""
    import bondgraph

    system = derive_equations(assign_causality(bondgraph.load_model(ROOT / "robots" / "mobile_manipulator.bg")))
    plain, looped, source = both(system, monkeypatch)
    assert "/* template:" in source and "static const int I_[" in source
    assert_bitwise(system, plain, looped, seed=3, n=10)


def test_identical_chain_computes_each_angle_once(monkeypatch):
    """In the looped C of the identical chain each sin/cos text of bg_derivatives appears once (the
    loop over the links computes each angle once, not again in the next copy); numbers bitwise equal."""
    import re

    system = identical_chain(6)
    plain, looped, source = both(system, monkeypatch)
    body = source[source.index("int bg_derivatives("):]
    body = body[:body.index("\n}\n")]
    calls = re.findall(r"\b(?:sin|cos)\([^()]*\)", body)
    assert calls and len(calls) == len(set(calls)), calls
    assert "for (int i_ = 0;" in body
    assert_bitwise(system, plain, looped, seed=4)
