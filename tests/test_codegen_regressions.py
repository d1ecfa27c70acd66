"""Regressions of the code generators found by the property tests.

``abs`` of an integer-valued expression (issue: a "flaky" failure of
``test_c_backend_matches_sympy`` / ``test_fmu_matches_sympy``).  sympy's C
printer writes ``Abs(a)`` as the C ``abs`` (int) when ``a.is_integer`` is
True, e.g. for ``Piecewise((3, c), (-3, True))`` or ``sign(x)``.  In our C
every value is a double and ``<stdlib.h>`` is not included, so ``abs`` was
implicitly declared and read an int register while the double went in a
floating-point one: ``sinh(2*P/(Abs(P) + 1))`` gave -5.7e-7 instead of
sinh(-3/2) = -2.129 (C and FMU; NumPy's ``abs`` was right).  The property
test's batch holds such an expression only sometimes: its hypothesis draw is
not the same in every process (two driver scripts calling the same
``collect_expressions`` got 214 and 216 expressions, each reproducibly; not
tied to PYTHONHASHSEED), so the failure looked flaky.

Reference: ``sympy.N`` at 30 digits; tolerance ``1e-12 |ref|`` (the
expressions are well conditioned at the points used: every condition is more
than 0.5 away from its threshold).
"""
from __future__ import annotations

import shutil

import numpy as np
import pytest
import sympy as sp

from bondgraph.codegen.python import generate_python
from bondgraph.equations import compile_model
from bondgraph.model import Model

X, Y = sp.symbols("x y", real=True)
P = sp.Piecewise((3, sp.atan(sp.Float(1e6) * sp.atan2(sp.Float(1e-3), Y)) < 1), (-3, True))
EXPRESSIONS = [
    sp.sinh(2 * P / (sp.Abs(P) + 1)),  # the drawn expression
    sp.Abs(sp.Piecewise((3, X < 0), (-3, True))),
    sp.Abs(sp.sign(X)) * X,
    sp.Abs(-sp.Integer(2) * sp.sign(Y) + 1),
]
POINTS = [(-1.7, 1.53), (0.8, -2.2), (2.5, 0.51)]
needs_gcc = pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc is needed")


def _system():
    m = Model("abs_of_integer")
    m.input("x", 0.5)
    m.input("y", 0.5)
    m.integrator("s", X)
    for i, e in enumerate(EXPRESSIONS):
        m.output(f"y{i}", e)
    return compile_model(m)


def _reference():
    return np.array([[float(sp.N(e.subs({X: sp.Float(a, 30), Y: sp.Float(b, 30)}), 30)) for e in EXPRESSIONS]
                     for a, b in POINTS])


def _check(values, what):
    ref = _reference()
    assert np.all(np.abs(values - ref) <= 1e-12 * np.abs(ref)), f"{what}:\n{values}\nsympy.N:\n{ref}"


def _args(a, b):
    return 0.0, np.zeros(1), np.array([a, b]), np.zeros(0)


def test_c_printer_writes_abs_as_fabs_for_integer_arguments():
    """Independent of what sympy can prove: no int ``abs`` ever reaches the C."""
    import re

    from bondgraph.codegen.c import _CPrinter, generate_c

    n = sp.Symbol("n", integer=True)
    names = {X: "x", Y: "y", n: "n"}
    for e in EXPRESSIONS + [sp.Abs(n), sp.Abs(sp.Integer(-3) * sp.sign(X))]:
        for a in sp.preorder_traversal(e):
            if isinstance(a, sp.Abs):
                assert _CPrinter(names).doprint(a).startswith("fabs("), a
    src = generate_c(_system(), jacobian=True)
    assert not re.search(r"(?<![A-Za-z_])abs\(", src)


def test_numpy_abs_of_integer_valued_expressions():
    model = generate_python(_system())
    _check(np.array([model.outputs(*_args(a, b)) for a, b in POINTS]), "NumPy")


@needs_gcc
def test_c_abs_of_integer_valued_expressions():
    from bondgraph.codegen.c import compile_c_model

    cm = compile_c_model(_system())
    _check(np.array([cm.outputs(*_args(a, b)) for a, b in POINTS]), "C")


@needs_gcc
def test_fmu_abs_of_integer_valued_expressions(tmp_path):
    pytest.importorskip("fmpy")
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Model

    from bondgraph.export import export_fmu

    path = export_fmu(_system(), tmp_path / "abs.fmu", fmi_type="me")
    md = read_model_description(str(path))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    fmu = FMU2Model(guid=md.guid, unzipDirectory=extract(str(path), unzipdir=str(tmp_path / "x")),
                    modelIdentifier=md.modelExchange.modelIdentifier, instanceName="abs")
    fmu.instantiate()
    vals = []
    try:
        for a, b in POINTS:
            fmu.reset()
            fmu.setupExperiment(startTime=0.0)
            fmu.enterInitializationMode()
            fmu.exitInitializationMode()
            fmu.enterContinuousTimeMode()
            fmu.setReal([vr["x"], vr["y"]], [a, b])
            vals.append(fmu.getReal([vr[f"y{i}"] for i in range(len(EXPRESSIONS))]))
    finally:
        fmu.terminate()
        fmu.freeInstance()
    _check(np.array(vals), "FMU")
