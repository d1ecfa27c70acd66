"""The Co-Simulation integrators of fmu/runtime/bg_solvers.c, called directly (ctypes).

The BDF solver (``bg_ode_bdf``, ``_solver`` = 3) against independent references:
stiff linear systems against ``scipy.linalg.expm``, Van der Pol (mu = 1000)
against scipy's Radau at rtol 1e-12, and the same runs split into many calls
(the continuation kept in the workspace) against one call.
"""
from __future__ import annotations

import ctypes
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

RUNTIME = Path(__file__).resolve().parents[1] / "fmu" / "runtime"

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc is needed")

RHS = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_double,
                       ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_double))
JAC = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_double,
                       ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_double))


class Ode(ctypes.Structure):
    """bg_ode of bg_solvers.h, field by field."""
    _fields_ = [("n", ctypes.c_int), ("rtol", ctypes.c_double), ("atol", ctypes.c_double),
                ("max_step", ctypes.c_double), ("h", ctypes.c_double), ("max_steps", ctypes.c_long),
                ("n_accepted", ctypes.c_long), ("n_rejected", ctypes.c_long), ("n_rhs", ctypes.c_long),
                ("n_jac", ctypes.c_long), ("model_status", ctypes.c_int), ("t_fail", ctypes.c_double),
                ("f0", ctypes.POINTER(ctypes.c_double)), ("f0_valid", ctypes.c_int),
                ("work", ctypes.POINTER(ctypes.c_double)), ("iwork", ctypes.POINTER(ctypes.c_int)),
                ("overshoot", ctypes.c_int), ("t_end", ctypes.c_double), ("cont_valid", ctypes.c_int),
                ("dense_valid", ctypes.c_int), ("t_a", ctypes.c_double), ("t_prev", ctypes.c_double),
                ("h_a", ctypes.c_double), ("stiff_detect", ctypes.c_int), ("stiff", ctypes.c_int),
                ("stiff_hits", ctypes.c_int), ("calm_hits", ctypes.c_int), ("warm_hits", ctypes.c_int),
                ("cool_hits", ctypes.c_int), ("trial", ctypes.c_int), ("trial_wait", ctypes.c_long),
                ("win_rhs", ctypes.c_long), ("win_t", ctypes.c_double), ("cost_dop", ctypes.c_double),
                ("n_switches", ctypes.c_long),
                ("auto_method", ctypes.c_int), ("t_switch", ctypes.c_double)]


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    out = tmp_path_factory.mktemp("solvers") / "bg_solvers.so"
    subprocess.run(["gcc", "-shared", "-fPIC", "-O2", "-std=c99", "-o", str(out),
                    str(RUNTIME / "bg_solvers.c"), "-lm"], check=True)
    so = ctypes.CDLL(str(out))
    so.bg_ode_work_doubles.restype = ctypes.c_size_t
    so.bg_ode_work_doubles.argtypes = [ctypes.c_int]
    so.bg_ode_bdf.argtypes = [ctypes.POINTER(Ode), RHS, ctypes.c_void_p, ctypes.c_void_p,
                              ctypes.c_double, ctypes.c_double, ctypes.POINTER(ctypes.c_double)]
    so.bg_ode_bdf.restype = ctypes.c_int
    so.bg_ode_rodas4.argtypes = so.bg_ode_bdf.argtypes[:2] + [JAC] + so.bg_ode_bdf.argtypes[3:]
    so.bg_ode_rodas4.restype = ctypes.c_int
    for name in ("bg_ode_auto", "bg_ode_dop853"):
        fn = getattr(so, name)
        fn.argtypes = [ctypes.POINTER(Ode), RHS, ctypes.c_void_p, ctypes.c_double, ctypes.c_double,
                       ctypes.POINTER(ctypes.c_double)]
        fn.restype = ctypes.c_int
    return so


class Solver:
    """One bg_ode with its workspace; run(t0, t1, x) calls bg_ode_bdf (ODE dx/dt = fun(t, x))."""

    def __init__(self, lib, n, fun, rtol=1e-8, atol=1e-10, overshoot=False):
        self.lib, self.fun = lib, fun
        self.work = (ctypes.c_double * lib.bg_ode_work_doubles(n))()
        self.iwork = (ctypes.c_int * n)()
        self.f0 = (ctypes.c_double * n)()
        self.s = Ode(n=n, rtol=rtol, atol=atol, f0=self.f0, work=self.work, iwork=self.iwork,
                     overshoot=int(overshoot), t_end=float("inf"))
        self.n = n

        def rhs(_ctx, t, x, dx):
            v = fun(t, np.ctypeslib.as_array(x, (n,)).copy())
            for i in range(n):
                dx[i] = v[i]
            return 0
        self.cb = RHS(rhs)

    def run(self, t0, t1, x):
        xb = (ctypes.c_double * self.n)(*x)
        rc = self.lib.bg_ode_bdf(ctypes.byref(self.s), self.cb, None, None, t0, t1, xb)
        assert rc == 0, f"bg_ode_bdf returned {rc}"
        return np.array(xb[:])

    def run_explicit(self, name, t0, t1, x):
        """bg_ode_auto or bg_ode_dop853 (no Jacobian argument)."""
        xb = (ctypes.c_double * self.n)(*x)
        rc = getattr(self.lib, name)(ctypes.byref(self.s), self.cb, None, t0, t1, xb)
        assert rc == 0, f"{name} returned {rc}"
        return np.array(xb[:])

    def run_rodas4(self, t0, t1, x, jac):
        """bg_ode_rodas4 with the Jacobian jac(t, x) (an n x n array)."""
        n = self.n

        def jcb(_ctx, t, xp, out):
            J = np.asarray(jac(t, np.ctypeslib.as_array(xp, (n,)).copy()), dtype=float).ravel()
            for i in range(n * n):
                out[i] = J[i]
            return 0
        self.jcb = JAC(jcb)
        xb = (ctypes.c_double * n)(*x)
        rc = self.lib.bg_ode_rodas4(ctypes.byref(self.s), self.cb, self.jcb, None, t0, t1, xb)
        assert rc == 0, f"bg_ode_rodas4 returned {rc}"
        return np.array(xb[:])


def stiff_linear(n=12, seed=3):
    """A = V diag(lam) V^-1: eigenvalues from -1 to -1e5 (real) and -1 +- 30i."""
    rng = np.random.default_rng(seed)
    lam = -np.logspace(0, 5, n - 2)
    blocks = np.zeros((n, n))
    blocks[:n - 2, :n - 2] = np.diag(lam)
    blocks[n - 2:, n - 2:] = [[-1.0, 30.0], [-30.0, -1.0]]
    V = np.eye(n) + 0.3 * rng.standard_normal((n, n))
    return V @ blocks @ np.linalg.inv(V)


@pytest.mark.parametrize("rtol", [1e-6, 1e-9])
def test_bdf_stiff_linear_matches_expm(lib, rtol):
    A = stiff_linear()
    x0 = np.linspace(1.0, 2.0, A.shape[0])
    s = Solver(lib, A.shape[0], lambda t, x: A @ x, rtol=rtol, atol=rtol * 1e-2)
    x = s.run(0.0, 2.0, x0)
    exact = expm(2.0 * A) @ x0
    # global error: a small multiple of the tolerance (stated: 100 rtol relative to max|x|)
    assert np.max(np.abs(x - exact)) < 100 * rtol * np.max(np.abs(x0))
    # stiff: far fewer steps than an explicit method's stability limit, 2.0 * 1e5 / 3.3 = 60600 (DOPRI5)
    assert s.s.n_accepted < 6000
    # a linear system: one Jacobian (forward differences) serves the whole run
    assert s.s.n_jac <= 2


def test_bdf_forced_linear_split_calls(lib):
    """x' = A x + b sin(t), many calls with overshoot against the exact solution and one call.

    Exact: x = e^{At} (x0 - beta) + alpha sin t + beta cos t, beta = -(I + A^2)^-1 b, alpha = A beta.
    """
    A = stiff_linear(8, seed=5)
    b = np.linspace(-1, 1, 8)
    fun = lambda t, x: A @ x + b * np.sin(t)  # noqa: E731
    x0 = np.ones(8)
    # I + A^2 = (A + iI)(A - iI): two solves (A^2 itself would square the condition number, 1e10)
    beta = -np.linalg.solve(A + 1j * np.eye(8), np.linalg.solve(A - 1j * np.eye(8), b)).real
    alpha = A @ beta
    ref = expm(3.0 * A) @ (x0 - beta) + alpha * np.sin(3.0) + beta * np.cos(3.0)
    one = Solver(lib, 8, fun, rtol=1e-9, atol=1e-11, overshoot=True)
    xa = one.run(0.0, 3.0, x0)
    split = Solver(lib, 8, fun, rtol=1e-9, atol=1e-11, overshoot=True)
    x = x0.copy()
    ts = np.linspace(0.0, 3.0, 301)
    for a, bb in zip(ts[:-1], ts[1:]):
        x = split.run(a, bb, x)
    assert np.max(np.abs(xa - ref)) < 1e-7
    assert np.max(np.abs(x - ref)) < 1e-7
    # the continuation is used: about as many steps as one call, not 300 restarts
    assert split.s.n_accepted < 2 * one.s.n_accepted + 20


def test_bdf_van_der_pol_matches_radau(lib):
    mu = 1000.0

    def vdp(t, x):
        return np.array([x[1], mu * ((1 - x[0] ** 2) * x[1]) - x[0]])
    x0 = np.array([2.0, 0.0])
    T = 1500.0
    ref = solve_ivp(vdp, (0, T), x0, method="Radau", rtol=1e-12, atol=1e-12,
                    jac=lambda t, x: np.array([[0, 1], [-2 * mu * x[0] * x[1] - 1, mu * (1 - x[0] ** 2)]]))
    s = Solver(lib, 2, vdp, rtol=1e-8, atol=1e-8)
    x = s.run(0.0, T, x0)
    # x1 is O(1), smooth at T = 1500 (a slow phase); stated tolerance 1e-4 at rtol 1e-8
    assert abs(x[0] - ref.y[0, -1]) < 1e-4
    assert s.s.n_accepted < 20000


def test_rodas4_stiff_linear_needs_row_interchanges(lib):
    """RODAS4 on the non-normal stiff system: its W = I/(h gamma) - A needs row
    interchanges in the LU, which the solve used to apply in the wrong order
    (wrong stages: a wrong result or a collapsing step)."""
    A = stiff_linear()
    x0 = np.linspace(1.0, 2.0, A.shape[0])
    s = Solver(lib, A.shape[0], lambda t, x: A @ x, rtol=1e-8, atol=1e-10)
    x = s.run_rodas4(0.0, 2.0, x0, lambda t, x: A)
    exact = expm(2.0 * A) @ x0
    assert np.max(np.abs(x - exact)) < 100 * 1e-8 * np.max(np.abs(x0))
    assert s.s.n_accepted < 6000


# ---------------------------------------------------------------------------
# through an FMU (fmpy, Co-Simulation, _solver = 3)
# ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def osc_fmu(tmp_path_factory):
    pytest.importorskip("fmpy")
    from test_fmu_runtime import build_fmu, oscillator_description, source
    return build_fmu(source("oscillator.c"), oscillator_description(),
                     tmp_path_factory.mktemp("fmu") / "oscillator.fmu")


def _cs(fmu, solver, interval, **start):
    from fmpy import simulate_fmu
    r = simulate_fmu(str(fmu), fmi_type="CoSimulation", stop_time=2.0, output_interval=interval,
                     start_values={"_solver": solver, "_rtol": 1e-9, "_atol": 1e-11, **start},
                     output=["position", "_n_steps"])
    return r


@pytest.mark.parametrize("interval", [0.01, 0.0137])
def test_fmu_bdf_oscillator_matches_analytic(osc_fmu, interval):
    from test_fmu_runtime import oscillator_exact
    r = _cs(osc_fmu, 3, interval)
    q, _ = oscillator_exact(r["time"])
    assert np.max(np.abs(r["position"] - q)) < 1e-6  # |q| <= 1; stated: 1e-6 at rtol 1e-9


@pytest.mark.parametrize("solver", [3, 4])
def test_fmu_bdf_stiff_damper_few_steps(osc_fmu, solver):
    """R = 1e4 N s/m on m = 1 kg: eigenvalues -1e4 and -1e-3 s^-1.  BDF takes far fewer
    steps than Dormand-Prince 5(4), whose step is bounded by stability (3.3 / 1e4 s)."""
    from test_fmu_runtime import oscillator_exact
    rb = _cs(osc_fmu, solver, 0.01, **{"damper.R": 1e4})  # 4: held inputs, BDF throughout
    rd = _cs(osc_fmu, 0, 0.01, **{"damper.R": 1e4})
    q, _ = oscillator_exact(rb["time"], c=1e4)
    assert np.max(np.abs(rb["position"] - q)) < 1e-7
    assert np.max(np.abs(rd["position"] - q)) < 1e-7
    assert rd["_n_steps"][-1] > 2.0 * 1e4 / 3.5  # explicit: stability-bound
    assert rb["_n_steps"][-1] < rd["_n_steps"][-1] / 10


@pytest.mark.parametrize("solver, damping", [(3, 0.5), (3, 1e4), (4, 0.5), (4, 1e4)])
def test_fmu_bdf_sampled_input_matches_exact(osc_fmu, solver, damping):
    """A sampled force F_k = sin(3 t_k), held over each 10 ms step (it changes at every
    communication point, so each step starts from the kept history re-anchored at t_k),
    against the exact discretisation x_{k+1} = e^{AT} x_k + A^-1 (e^{AT} - I) B F_k
    (states p, q; A = [[-R/m, -k], [1/m, 0]], B = [1, 0]; m = 1, k = 10)."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    md = read_model_description(str(osc_fmu))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(str(osc_fmu)),
                    modelIdentifier=md.coSimulation.modelIdentifier, instanceName="sampled")
    fmu.instantiate()
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    fmu.setInteger([vr["_solver"]], [solver])
    fmu.setReal([vr["_rtol"], vr["_atol"], vr["damper.R"]], [1e-9, 1e-11, damping])
    fmu.exitInitializationMode()
    T, n = 0.01, 200
    A = np.array([[-damping, -10.0], [1.0, 0.0]])
    E = expm(A * T)
    G = np.linalg.solve(A, E - np.eye(2)) @ np.array([1.0, 0.0])
    x = np.array([0.0, 1.0])
    err = 0.0
    for k in range(n):
        F = np.sin(3.0 * k * T)
        fmu.setReal([vr["F"]], [F])
        fmu.doStep(k * T, T)
        x = E @ x + G * F
        err = max(err, abs(fmu.getReal([vr["position"]])[0] - x[1]))
    steps = fmu.getInteger([vr["_n_steps"]])[0]
    fmu.terminate()
    fmu.freeInstance()
    # |q| <= 1; stated: 3e-7 at rtol 1e-9 (a global error over 200 jumps of dx/dt)
    assert err < 3e-7
    if solver == 4:  # DOP853 in every call after a change: a few steps per communication step,
        # (R = 1e4: its stability bound, 0.01 s / (6.4 / 1e4 s^-1) = 16 steps; BDF alone: ~70)
        assert steps < (5 * n if damping < 1.0 else 30 * n)
    elif damping < 1.0:  # (R = 1e4: each jump starts a boundary layer of 1e-4 s to resolve)
        assert steps < 20 * n


def test_bdf_mechanical_form_matches_expm(lib):
    """x = (v, q, r): v' = -M^-1 (K q + C v), q' = S v (S = diag(1, 30, 1, 0.05, 1, 3): rows
    with one nonzero, which the Newton solve eliminates), r' = q_0 (a row whose only
    entry is a kinematic row's: kept).  Stiff damping (eigenvalues to about -1e4)."""
    rng = np.random.default_rng(7)
    m = 6
    L = rng.standard_normal((m, m))
    Minv = np.linalg.inv(np.eye(m) + 0.1 * L @ L.T)
    S = np.diag([1.0, 30.0, 1.0, 0.05, 1.0, 3.0])
    c = np.logspace(0, 4.5, m)
    C = np.diag(c)
    K = np.diag(0.1 * c ** 2 / np.diag(S))  # stiff springs too: the eliminated rows matter
    n = 2 * m + 1
    A = np.zeros((n, n))
    A[:m, :m] = -Minv @ C
    A[:m, m:2 * m] = -Minv @ K
    A[m:2 * m, :m] = S
    A[2 * m, m] = 1.0
    assert np.min(np.linalg.eigvals(A).real) < -1e3
    x0 = np.concatenate([np.zeros(m), np.linspace(0.5, 1.0, m), [0.0]])
    s = Solver(lib, n, lambda t, x: A @ x, rtol=1e-9, atol=1e-11)
    x = s.run(0.0, 2.0, x0)
    exact = expm(2.0 * A) @ x0
    assert np.max(np.abs(x - exact)) < 100 * 1e-9  # |x| <= 1; stated: 100 rtol
    # the eliminated Newton solve is exact for a linear system: one Jacobian, one or two
    # iterations per step (1950 steps, 2118 evaluations; a solve that drops the c^2 term
    # or S in the back-substitution: 4000-12400 steps)
    assert s.s.n_jac <= 2
    assert s.s.n_accepted < 3000 and s.s.n_rhs < 4000


# ---------------------------------------------------------------------------
# bg_ode_auto (_solver = 4): the stiffness switch
# ---------------------------------------------------------------------------

def test_auto_switches_to_bdf_on_stiff_linear(lib):
    """The stiff linear system (eigenvalues to -1e5): auto finds it stiff (Hairer's test on
    DOP853's steps) and finishes with BDF, matching expm, with far fewer evaluations than
    DOP853 (stability-bound: 2.0 * 1e5 / 6.1 = 33,000 steps of 12 evaluations)."""
    A = stiff_linear()
    x0 = np.linspace(1.0, 2.0, A.shape[0])
    exact = expm(2.0 * A) @ x0
    auto = Solver(lib, A.shape[0], lambda t, x: A @ x, rtol=1e-6, atol=1e-8)
    xa = auto.run_explicit("bg_ode_auto", 0.0, 2.0, x0)
    assert np.max(np.abs(xa - exact)) < 100 * 1e-6 * np.max(np.abs(x0))  # stated: 100 rtol
    assert auto.s.n_switches >= 1 and auto.s.stiff == 1
    dop = Solver(lib, A.shape[0], lambda t, x: A @ x, rtol=1e-6, atol=1e-8)
    dop.run_explicit("bg_ode_dop853", 0.0, 2.0, x0)
    assert dop.s.n_rhs > 2.0 * 1e5 / 6.5 * 12 * 0.9  # the explicit stability bound
    assert auto.s.n_rhs < dop.s.n_rhs / 20


@pytest.mark.parametrize("split", [1, 200])
def test_auto_stays_dop853_on_nonstiff_oscillator(lib, split):
    """x'' = -x - 0.1 x' (eigenvalues -0.05 +- 1i): never stiff; auto takes exactly
    DOP853's steps and evaluations (the test costs no evaluations), against the analytic
    solution."""
    A = np.array([[0.0, 1.0], [-1.0, -0.1]])
    x0 = np.array([1.0, 0.0])
    T = 20.0
    runs = {}
    for name in ("bg_ode_auto", "bg_ode_dop853"):
        s = Solver(lib, 2, lambda t, x: A @ x, rtol=1e-8, atol=1e-10, overshoot=True)
        x = x0.copy()
        ts = np.linspace(0.0, T, split + 1)
        for a, b in zip(ts[:-1], ts[1:]):
            x = s.run_explicit(name, a, b, x)
        runs[name] = (s, x)
    sa, xa = runs["bg_ode_auto"]
    sd, xd = runs["bg_ode_dop853"]
    assert sa.s.n_switches == 0 and sa.s.stiff == 0
    assert sa.s.n_rhs == sd.s.n_rhs and sa.s.n_accepted == sd.s.n_accepted  # margin: none
    assert np.max(np.abs(xa - expm(T * A) @ x0)) < 1e-6  # |x| <= 1; stated: 100 rtol


def test_auto_returns_to_dop853_when_stiffness_ends(lib):
    """x' = -a(t) (x - cos t), a = 1e4 for t < 1, then 1: stiff, then not.  Auto goes to
    BDF, then back to DOP853 (two switches), against scipy's Radau at rtol 1e-12."""
    def fun(t, x):
        a = 1e4 if t < 1.0 else 1.0
        return np.array([-a * (x[0] - np.cos(t)), -0.5 * x[1]])
    x0 = np.array([0.0, 1.0])
    s = Solver(lib, 2, fun, rtol=1e-8, atol=1e-10, overshoot=True)
    x = x0.copy()
    for a, b in zip(np.arange(0.0, 6.0, 0.5), np.arange(0.5, 6.5, 0.5)):
        x = s.run_explicit("bg_ode_auto", a, b, x)
    ref = solve_ivp(fun, (0, 6.0), x0, method="Radau", rtol=1e-12, atol=1e-14)
    assert np.max(np.abs(x - ref.y[:, -1])) < 1e-6  # stated: 1e-6 at rtol 1e-8
    assert s.s.n_switches >= 2 and s.s.stiff == 0 and s.s.auto_method == 2


def test_auto_after_input_change_runs_dop853_then_bdf(lib):
    """A call after a change (cont_valid, f0_valid cleared by the caller: new inputs) runs
    DOP853 even when the model was found stiff; the next call with held inputs is BDF
    again.  The stiff damper x' = -1e4 (x - u), u held per call, against the exact
    solution x(t1) = u + (x(t0) - u) e^{-1e4 (t1 - t0)}."""
    lam = 1e4
    u = [0.0]
    s = Solver(lib, 1, lambda t, x: np.array([-lam * (x[0] - u[0])]), rtol=1e-8, atol=1e-10,
               overshoot=True)
    x = s.run_explicit("bg_ode_auto", 0.0, 1.0, np.array([1.0]))
    assert s.s.stiff == 1 and s.s.auto_method == 3
    u[0] = 0.5
    s.s.cont_valid = s.s.f0_valid = 0  # what bg_fmu.c does when an input changes
    x = s.run_explicit("bg_ode_auto", 1.0, 1.001, x)
    assert s.s.auto_method == 2  # DOP853 for the call after the change
    assert abs(x[0] - (0.5 + (0.0 - 0.5) * np.exp(-lam * 0.001))) < 1e-7
    x = s.run_explicit("bg_ode_auto", 1.001, 2.0, x)
    assert s.s.auto_method == 3 and s.s.stiff == 1  # held: BDF again
    assert abs(x[0] - 0.5) < 1e-7


def test_auto_no_ping_pong_on_fast_oscillator(lib):
    """x'' + 2 zeta w x' + w^2 x = sin(3 t), w = 7000 rad/s, zeta = 0.01: fast but not
    stiff while the free oscillation lasts (eigenvalues near the imaginary axis).  Auto
    tries BDF, which cannot keep a large step there, and returns; each return makes the
    next switch 4x rarer (without that: 41 switches).  At most 10 switches, evaluations
    within 5 % of DOP853's, against the exact solution
    x = e^{At} (x0 - c) + a sin 3t + c cos 3t, c = -3 (A^2 + 9 I)^-1 b, a = A c / 3."""
    w, z = 7000.0, 0.01
    A = np.array([[0.0, 1.0], [-w * w, -2 * z * w]])
    b = np.array([0.0, 1.0])
    x0 = np.array([1.0, 0.0])
    runs = {}
    for name in ("bg_ode_auto", "bg_ode_dop853"):
        s = Solver(lib, 2, lambda t, x: A @ x + b * np.sin(3.0 * t), rtol=1e-6, atol=1e-9,
                   overshoot=True)
        x = x0.copy()
        ts = np.linspace(0.0, 1.0, 101)
        for k, (t0, t1) in enumerate(zip(ts[:-1], ts[1:])):
            x = s.run_explicit(name, t0, t1, x)
            if k == 4:
                x5 = x.copy()  # t = 0.05: the free oscillation still e^-3.5 of its start
        runs[name] = (s, x5)
    sa, xa = runs["bg_ode_auto"]
    sd, _ = runs["bg_ode_dop853"]
    I2 = np.eye(2)
    c = -3.0 * np.linalg.solve(A + 3j * I2, np.linalg.solve(A - 3j * I2, b)).real
    a = A @ c / 3.0
    T = 0.05
    exact = expm(T * A) @ (x0 - c) + a * np.sin(3.0 * T) + c * np.cos(3.0 * T)
    # |q| <= 1; stated: 1e-4 after 56 periods at rtol 1e-6 (phase error accumulated)
    assert abs(xa[0] - exact[0]) < 1e-4
    assert sa.s.n_switches <= 10
    assert abs(sa.s.n_rhs - sd.s.n_rhs) <= 0.05 * sd.s.n_rhs
