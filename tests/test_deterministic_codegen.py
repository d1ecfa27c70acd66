"""The generated programs do not depend on PYTHONHASHSEED.

The compiled-model cache is keyed by the C text, so the same model must give
byte-identical C (and NumPy source) in every Python process.  Sets of sympy
symbols iterate in an order that follows the string hash seed; this test
generates the programs of a few small models in subprocesses with different
seeds and requires identical text.  Before the fix (bondgraph/equations.py:
time derivatives, equation sorting and block tearing iterated sets) the C and
NumPy source of pendulum2, bridge and urdf_tree changed with the seed;
two_inertias did not (kept as a control).  bench_scale's 3-link chain split into
small chunks covers the chunk plumbing: the sin/cos values shared across chunks were
once numbered in set order (``c._shared_trig``).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SEEDS = ("0", "1", "2")

# Run in each subprocess: build the models, print {model: sha256 of C, C without Jacobian, NumPy source}.
SCRIPT = r'''
import hashlib, json, os, re, sys
import numpy as np
import sympy as sp
from bondgraph import load_model
from bondgraph.equations import Block, compile_model
from bondgraph.mechanics import add_serial_chain
from bondgraph.model import Model
from bondgraph.codegen.c import generate_c
from bondgraph.codegen.python import generate_python

ROOT = sys.argv[1]


def link(alpha, a, mass, l, inertia):
    return {"alpha": alpha, "a": a, "d": 0.0, "theta_offset": 0.0, "mass": mass, "com": [l, 0.0, 0.0],
            "inertia": [[inertia[0], 0, 0], [0, inertia[1], 0], [0, 0, inertia[2]]]}


def pendulum2():
    """Two rigid links in series (mechanics.add_serial_chain): a mass-matrix block."""
    chain = {"gravity": [0, 0, -9.81], "tip": {"alpha": 0.0, "a": 0.4, "d": 0.0},
             "joints": [link(np.pi / 2, 0.0, 1.0, 0.25, (0.01, 0.02, 0.03)),
                        link(0.0, 0.5, 0.7, 0.2, (0.005, 0.01, 0.012))]}
    m = Model("pendulum2")
    add_serial_chain(m, chain)
    return m


def bridge():
    """A Wheatstone bridge with a nonlinear diagonal resistor: a nonlinear algebraic loop."""
    m = Model("bridge")
    u = m.input("U", 10.0)
    rs = [m.parameter(f"r{k}", v) for k, v in enumerate([1.0, 2.0, 3.0, 4.0], start=1)]
    A, B, C = m.junction0("A"), m.junction0("B"), m.junction0("C")
    js = m.junction1("js")
    m.bond(m.Se("src", u), js)
    m.bond(js, m.I("Ls", 0.01))
    m.bond(js, A)

    def branch(name, x, y, R=None, law=None):
        j = m.junction1(f"j{name}")
        m.bond(x, j)
        m.bond(j, m.R(name, R) if law is None else m.R(name, law=law))
        m.bond(j, y)

    branch("R1", A, B, rs[0])
    branch("R2", A, C, rs[1])
    m.bond(B, m.R("R3", rs[2]))
    m.bond(C, m.R("R4", rs[3]))
    m.bond(B, m.C("Cb", 0.05))
    branch("R5", B, C, law=lambda f: f ** 3 + f)
    m.output("i5", m.flow(m.element("R5")))
    return m


def two_inertias():
    """I2 in derivative causality behind a TF."""
    m = Model("two_inertias")
    n, J1, J2 = m.parameter("n", 2.0), m.parameter("J1", 1.0), m.parameter("J2", 3.0)
    j1, j2 = m.junction1("j1"), m.junction1("j2")
    m.bond(m.Se("motor", m.input("tau", 1.0) + sp.sin(m.t)), j1)
    m.bond(j1, m.I("I1", J1))
    tf = m.TF("tf", n)
    m.bond(j1, tf)
    m.bond(tf, j2)
    m.bond(j2, m.I("I2", J2))
    m.bond(j2, m.R("Rb", 0.5))
    m.bond(j2, m.C("K", 0.2))
    m.output("w2", m.flow(j2))
    return m


def urdf_tree():
    """A two-joint MDH tree from the .bg library: derivative causality (time-differentiated equations)."""
    table = {"gravity": [0, 0, -9.81], "tip": {"alpha": 0.0, "a": 0.03, "d": 0.0, "theta_offset": 0.0, "parent": 1},
             "joints": [dict(link(0.0, 0.0, 0.02, 0.02, (1e-6, 2e-6, 2e-6)), parent=-1),
                        dict(link(np.pi / 2, 0.04, 0.015, 0.015, (1e-6, 1e-6, 1e-6)), parent=0)]}
    return load_model(ROOT + "/tests/bg/urdf_tree.bg", data={"A": table})


out = {}
for build in (pendulum2, bridge, two_inertias, urdf_tree):
    system = compile_model(build())
    kinds = ["block" if isinstance(st, Block) else "assign" for st in system.program]
    # the cache keys the library by the C text; compile_c_model builds it without the Jacobian
    texts = [generate_c(system), generate_c(system, jacobian=False), generate_python(system).source]
    out[build.__name__] = [hashlib.sha256(t.encode()).hexdigest() for t in texts] + [
        kinds.count("block"), any(str(e.owner).startswith("dot(") for e in system.equations)]

# bench_scale's 3-link chain split into chunks of 25 lines: the chunk plumbing and the sin/cos
# values shared across chunks (computed once into work by the contract function)
sys.path.insert(0, ROOT + "/tests/benchmarks")
from bench_scale import build_chain
os.environ["BONDGRAPH_C_CHUNK"] = "25"
text = generate_c(compile_model(build_chain(3)), jacobian=False)
del os.environ["BONDGRAPH_C_CHUNK"]
assert text.count("int bg__derivatives_") > 2, "chain3 is not split into chunks"
assert re.search(r"^    (?:work|G|V)\[\d+\] = (?:sin|cos)\(|^    const double b0_tr\d+ = ", text, re.M), \
    "chain3 has no shared sin/cos"  # hoisted (c._hoist_trig), maybe moved to memory, or in work (c._shared_trig)
out["chain3_chunked"] = [hashlib.sha256(text.encode()).hexdigest()]
print(json.dumps(out))
'''


def _programs(seed: str) -> dict:
    env = dict(os.environ, PYTHONHASHSEED=seed, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    res = subprocess.run([sys.executable, "-c", SCRIPT, str(ROOT)], env=env, cwd=str(ROOT),
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def programs() -> dict:
    return {seed: _programs(seed) for seed in SEEDS}


def test_models_cover_loops_and_derivative_causality(programs):
    first = programs[SEEDS[0]]
    assert first["bridge"][3] >= 1, "bridge should have an algebraic loop"
    assert first["pendulum2"][3] >= 1, "pendulum2 should have a mass-matrix block"
    assert first["urdf_tree"][4], "urdf_tree should have time-differentiated (dot) equations"


@pytest.mark.parametrize("model", ["pendulum2", "bridge", "two_inertias", "urdf_tree"])
@pytest.mark.parametrize("which", [0, 1, 2], ids=["c", "c-nojac", "numpy"])
def test_same_text_for_every_hash_seed(programs, model, which):
    texts = {seed: programs[seed][model][which] for seed in SEEDS}
    assert len(set(texts.values())) == 1, f"{model}: generated source differs across PYTHONHASHSEED {texts}"


def test_same_chunked_c_for_every_hash_seed(programs):
    texts = {seed: programs[seed]["chain3_chunked"][0] for seed in SEEDS}
    assert len(set(texts.values())) == 1, f"chunked chain: generated C differs across PYTHONHASHSEED {texts}"
