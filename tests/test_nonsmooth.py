"""Non-smooth laws (sign, abs) on every backend (issue 8, item 4).

One ``.bg`` model holds four independent systems, so that one C build and one
FMU build cover them all:

1. **Coulomb + viscous friction** on a mass, ``R fr { e = 0.5*sign(f) + 0.2*f }``.
   While v > 0, ``m v' = -(Fc + b v)``, so
   ``v(t) = (v0 + Fc/b) exp(-b t/m) - Fc/b`` until it stops at
   ``(m/b) ln(1 + b v0/Fc)`` = 3.36 s; the run ends at 2 s.
2. **Two tanks through a turbulent orifice**, ``f = sign(e)*sqrt(abs(e)/k)``.
   The level difference obeys ``D' = -a sqrt(D/k)`` with ``a = 1/C1 + 1/C2``, so
   ``D(t) = (sqrt(D0) - a t / (2 sqrt(k)))^2`` until it vanishes at 3.27 s.
3. **The orifice in series with a linear resistance R**: the junction flow is
   an algebraic loop through ``sign`` and ``abs``, solved by Newton.  The
   reference integrates ``D' = -a f(D)`` with the closed-form loop solution
   ``f = sign(D) (sqrt(R^2 + 4 k |D|) - R) / (2k)`` (scipy DOP853, rtol 1e-12).
4. **Coulomb friction in parallel with a quadratic damper** ``e = 0.3 f|f| + f``
   on a mass: the force splitting is a Newton loop through ``sign``.  The
   reference solves the split with ``brentq`` inside a hand-written RHS.

Before the fix, the C backend refused the model (``cannot write
'...DiracDelta(...)' as C``: the Jacobian differentiated ``sign``) and the
NumPy backend stopped with an internal error (exit 70) in the Newton loops.

Tolerances: the backends integrate with DOP853 at rtol 1e-11, atol 1e-13,
and must agree with the references to 1e-9 of each signal's largest
magnitude; the FMU runs as Co-Simulation with its embedded solver at rtol
1e-10 and must agree to 1e-8.  Seen: <= 6e-12 (NumPy, C), <= 1e-12 (FMU).
"""
from __future__ import annotations

import functools
import math
import shutil

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from bondgraph.codegen.jacobian import jacobian_functions
from bondgraph.equations import compile_model
from bondgraph.lang import load_model
from bondgraph.simulate import SolverOptions, simulate

MODEL = """\
model nonsmooth {
    param k = 2.0
    # 1. Coulomb + viscous friction
    I mass = 2.0 init 2.0
    R fr { e = 0.5*sign(f) + 0.2*f }
    1 jm
    jm -> mass; jm -> fr
    output v = flow(mass)

    # 2. two tanks through a turbulent orifice
    C t1 = 1.0 init 3.0
    C t2 = 2.0 init 0.0
    R ori { f = sign(e)*sqrt(abs(e)/k) }
    1 jo
    t1 -> jo; jo -> t2; jo -> ori
    output dp = effort(t1) - effort(t2)

    # 3. the orifice in series with a linear resistance: a Newton loop
    C s1 = 1.0 init 3.0
    C s2 = 2.0 init 0.0
    R ori2 { f = sign(e)*sqrt(abs(e)/k) }
    R lin = 0.5
    1 js
    s1 -> js; js -> s2; js -> ori2; js -> lin
    output dp2 = effort(s1) - effort(s2)

    # 4. Coulomb friction parallel to a quadratic damper: a Newton loop through sign
    I m2 = 1.0 init 4.0
    R cf { e = 0.5*sign(f) + 0.2*f }
    R qd { e = 0.3*f*abs(f) + f }
    0 a
    1 jq
    jq -> m2; jq -> a; a -> cf; a -> qd
    output v2 = flow(m2)
}
"""
STOP, STEP = 2.0, 0.01
M1, FC, B, V0 = 2.0, 0.5, 0.2, 1.0
K, C1, C2, D0, R_LIN = 2.0, 1.0, 2.0, 3.0, 0.5
A = 1 / C1 + 1 / C2
M2, P2 = 1.0, 4.0
TIGHT = SolverOptions(method="DOP853", rtol=1e-11, atol=1e-13)
TOL, FMU_TOL = 1e-9, 1e-8
SIGNALS = ("v", "dp", "dp2", "v2")


# ---------------------------------------------------------------- references
def coulomb_velocity(t):
    return (V0 + FC / B) * np.exp(-B * t / M1) - FC / B


def orifice_difference(t):
    return (math.sqrt(D0) - A * t / (2 * math.sqrt(K))) ** 2


def _loop_flow(d):
    return math.copysign((math.sqrt(R_LIN ** 2 + 4 * K * abs(d)) - R_LIN) / (2 * K), d)


def _friction_force(v):
    """Force of Coulomb friction parallel to the quadratic damper at speed v > 0."""
    def h(f):
        return 0.3 * f * abs(f) + f

    fa = brentq(lambda fa: FC * np.sign(fa) + B * fa - h(v - fa), 1e-300, v, xtol=1e-15, rtol=1e-15)
    return FC + B * fa


def _ivp(rhs, y0):
    sol = solve_ivp(rhs, (0.0, STOP), [y0], method="DOP853", rtol=1e-12, atol=1e-14, dense_output=True)
    assert sol.success
    return lambda t: sol.sol(t)[0]


@functools.lru_cache(maxsize=None)
def reference(name):
    return {
        "v": lambda: coulomb_velocity,
        "dp": lambda: np.vectorize(orifice_difference),
        "dp2": lambda: _ivp(lambda t, y: [-A * _loop_flow(y[0])], D0),
        "v2": lambda: _ivp(lambda t, y: [-_friction_force(y[0]) / M2], P2 / M2),
    }[name]()


def _error(times, values, name):
    ref = reference(name)(np.asarray(times))
    return np.max(np.abs(np.asarray(values) - ref)) / np.max(np.abs(ref))


# ------------------------------------------------------------------- models
@pytest.fixture(scope="module")
def system(tmp_path_factory):
    src = tmp_path_factory.mktemp("nonsmooth") / "nonsmooth.bg"
    src.write_text(MODEL, encoding="utf-8")
    return compile_model(load_model(src))


BACKENDS = ["numpy", pytest.param("c", marks=pytest.mark.skipif(shutil.which("gcc") is None,
                                                                 reason="gcc is needed"))]
_RUNS: dict = {}


def _run(system, backend):
    if backend not in _RUNS:
        _RUNS[backend] = simulate(system, STOP, step=STEP, options=TIGHT, backend=backend)
    return _RUNS[backend]


def test_the_model_has_newton_loops_through_sign_and_abs(system):
    loops = [b for b in system.blocks if not b.linear]
    assert len(loops) == 2
    assert any("sign" in str(r) or any("sign" in str(a.expr) for a in b.inner) for b in loops for r in b.residuals)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", SIGNALS)
def test_backend_matches_the_reference(system, backend, name):
    res = _run(system, backend)
    assert _error(res.time, res[name], name) <= TOL


@pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc is needed")
def test_symbolic_jacobian_is_the_derivative_away_from_the_kinks(system):
    """C ``bg_jacobian`` and the NumPy Jacobian against central differences of der(x)."""
    from bondgraph.codegen.c import compile_c_model
    from bondgraph.codegen.python import generate_python

    c = compile_c_model(system, jacobian=True)
    py = generate_python(system)
    jac = jacobian_functions(system)
    x = np.array(system.initial_state(), dtype=float)
    x = x + 0.1  # every flow away from 0
    u, p = np.zeros(0), np.array([v for _, _, v, _ in system.parameters], dtype=float)
    fd = np.zeros((len(x), len(x)))
    for j in range(len(x)):
        h = 1e-6 * (1 + abs(x[j]))
        xp, xm = x.copy(), x.copy()
        xp[j] += h
        xm[j] -= h
        fd[:, j] = (py.derivatives(0.0, xp, u, p) - py.derivatives(0.0, xm, u, p)) / (2 * h)
    a_c = c.jacobian(0.0, x, u, p)[0]
    a_py = jac(0.0, x, u, p)[0]
    assert np.max(np.abs(a_c - fd)) <= 1e-7 * (1 + np.max(np.abs(fd)))
    assert np.max(np.abs(a_py - a_c)) <= 1e-12 * (1 + np.max(np.abs(a_c)))


@pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc is needed")
def test_fmu_matches_the_references(system, tmp_path):
    pytest.importorskip("fmpy")
    from fmpy import simulate_fmu

    from bondgraph.export import export_fmu

    path = export_fmu(system, tmp_path / "nonsmooth.fmu", fmi_type="cs")
    res = simulate_fmu(str(path), fmi_type="CoSimulation", stop_time=STOP, output_interval=STEP,
                       start_values={"_rtol": 1e-10, "_atol": 1e-12}, output=list(SIGNALS))
    assert res["time"][-1] == pytest.approx(STOP)
    for name in SIGNALS:
        assert _error(res["time"], res[name], name) <= FMU_TOL, name


@pytest.mark.parametrize("backend", ["numpy", "auto"])
def test_cli_simulates_the_model(tmp_path, backend):
    """``bondgraph simulate`` exits 0 (it stopped with exit 70 on NumPy, and C refused the model)."""
    import csv
    import os
    import subprocess
    import sys

    import bondgraph

    src = tmp_path / "nonsmooth.bg"
    src.write_text(MODEL, encoding="utf-8")
    out = tmp_path / "out.csv"
    env = dict(os.environ, PYTHONPATH=os.path.dirname(os.path.dirname(bondgraph.__file__)))
    proc = subprocess.run([sys.executable, "-m", "bondgraph", "simulate", str(src), "--stop", str(STOP),
                           "--step", str(STEP), "--rtol", "1e-10", "--atol", "1e-12", "--backend", backend,
                           "-o", str(out)], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr
    with open(out, newline="") as fh:
        rows = list(csv.reader(fh))
    # the header names carry their units since the CSV gained them ("time [s]"): read the bare names
    cols = {h.split(" [")[0]: np.array([float(r[k]) for r in rows[1:]]) for k, h in enumerate(rows[0])}
    for name in SIGNALS:
        assert _error(cols["time"], cols[name], name) <= 1e-7, name
