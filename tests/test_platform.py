"""library/platform.bg (DiffDrivePlatform) and robots/platform.bg: the differential-drive
platform alone (thesis 3.1.2.1, 3.1.3.1, 3.2.5, Fig 3.37, (3.1)-(3.2), (3.22), (3.26)-(3.28)).

References and tolerances (parameters read from library/data/robot.json, platform.*):

* the reduced model (3.22) derived here with sympy from the kinetic energy (3.26)
  (m = m_c + 2 m_w, I_phi = I_zz + m_w b_v^2 / 2, wheel inertias I_w) and the steering
  system (3.28): M_bar = Hessian of K in zeta = [th_r', th_l'], C_bar = S^T M S' (= 0),
  E_bar = S_v^T E_v with E_v of (3.27) (= I).  With M_bar constant, zeta(t) = M_bar^-1 of
  the integral of tau, the wheel angles and phi are closed forms, x_c and y_c are
  quadratures (scipy.integrate.quad, 1e-13) of (3.28).  Equal torques (straight line),
  opposite torques (turn in place) and a random sum of sines: 1e-9 relative to the
  largest value of each signal;
* bondgraph.reference.platform.Platform (h11ref's Lagrange/KKT reference) with the same
  parameters: the derivatives at random states and torques, 1e-9 relative, and a random
  drive integrated by solve_ivp (DOP853, rtol 1e-13), 1e-9 relative;
* the nonholonomic constraint: the lateral world velocity y' cos(phi) - x' sin(phi), and
  the chassis's v_y, v_z, w_x, w_y in frame B, stay below 1e-12 (absolute, the speeds are
  about 1 m/s) along a random drive;
* energy: E from the element laws (1/2 I_w th'^2 + 1/2 m_w v_wheel^2 per wheel,
  1/2 m_c |v_com|^2 + 1/2 w^T I_c w for the chassis, with the table's values; gravity
  does no work, v_z = 0) has dE/dt = tau_r th_r' + tau_l th_l' to 1e-9 relative at random
  states and along a random-torque run; with no input it stays constant to 1e-9 over 5 s;
* a rigid body (full inertia, off-centre COM) on a Mount on the platform's w/v ports: the
  same Platform reference with the combined mass, COM offset d and yaw inertia (its
  Property 3.2 case, C_bar != 0), 1e-9 relative at random states and torques;
* velocity sources on the wheels (ramps): the drive torques are M_bar zeta' of the closed
  form and phi = r_v/b_v (th_r - th_l), 1e-9 relative;
* both wheels through DCMotors (`motor.load ->| base.wheel_r fixed`) with one voltage: a
  straight line (phi < 1e-12, equal rates) at the motor's no-load speed
  Km U / (Ra Bm + Km^2) / kr after 25 mechanical time constants, 1e-6 relative;
* the CLI runs robots/platform.bg, and its printed final x_c (10 digits) matches the
  straight-line closed form to 1e-8 relative.
"""
from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import sympy as sp
from scipy.integrate import quad, solve_ivp

from bondgraph import SolverOptions, compile_model, load_model
from bondgraph.reference.platform import Platform, PlatformParams
from bondgraph.simulate import compile_backend, simulate

ROOT = Path(__file__).resolve().parents[1]
ROBOT = ROOT / "robots" / "platform.bg"
P = json.loads((ROOT / "library" / "data" / "robot.json").read_text())["platform"]
M_C, M_W, I_W, R_V, B_V = (float(P[k]) for k in ("m_c", "m_w", "I_w", "r_v", "b_v"))
I_C = np.array(P["I_c"], dtype=float)
TIGHT = SolverOptions("DOP853", 1e-13, 1e-15)
TOL = 1e-9


# ------------------------------------------------ the closed form, derived here
def _reduced_model():
    """(M_bar, C_bar, E_bar) of (3.22) for zeta = [th_r', th_l'], from (3.26)-(3.28)."""
    wr, wl, phi, r, b, m_c, m_w, I_zz, I_w = sp.symbols("w_r w_l phi r_v b_v m_c m_w I_zz I_w")
    m = m_c + 2 * m_w
    I_phi = I_zz + m_w * b ** 2 / 2
    S = sp.Matrix([[r / 2 * sp.cos(phi), r / 2 * sp.cos(phi)],
                   [r / 2 * sp.sin(phi), r / 2 * sp.sin(phi)],
                   [r / b, -r / b]])                                    # (3.28)
    zeta = sp.Matrix([wr, wl])
    xd, yd, phid = S * zeta
    K = (m * (xd ** 2 + yd ** 2) + I_phi * phid ** 2 + I_w * (wr ** 2 + wl ** 2)) / 2   # (3.26)
    Mbar = sp.simplify(sp.hessian(K, (wr, wl)))
    # C_bar = S^T M_v S' (M_v = diag(m, m, I_phi), C_v = 0 in these coordinates)
    Mv = sp.diag(m, m, I_phi)
    Sdot = S.diff(phi) * phid
    Cbar = sp.simplify(S.T * Mv * Sdot)
    Ev = sp.Matrix([[sp.cos(phi), sp.cos(phi)], [sp.sin(phi), sp.sin(phi)], [b / 2, -b / 2]]) / r  # (3.27)
    Ebar = sp.simplify(S.T * Ev)
    vals = {r: R_V, b: B_V, m_c: M_C, m_w: M_W, I_zz: I_C[2, 2], I_w: I_W}
    assert all(sp.simplify(e.diff(phi)) == 0 for e in Mbar)            # constant M_bar
    assert Cbar == sp.zeros(2, 2) and Ebar == sp.eye(2)
    return np.array(Mbar.subs(vals), dtype=float)


MBAR = _reduced_model()


class Sines:
    """tau(t) = c + sum a_k sin(w_k t + p_k) with its first and second integrals from 0."""

    def __init__(self, rng, scale):
        self.c = rng.uniform(-scale, scale)
        self.a = rng.uniform(-scale, scale, 3)
        self.w = rng.uniform(0.5, 4.0, 3)
        self.p = rng.uniform(-np.pi, np.pi, 3)

    def __call__(self, t):
        return self.c + np.sum(self.a * np.sin(self.w * t + self.p))

    def int1(self, t):
        return self.c * t + np.sum(self.a / self.w * (np.cos(self.p) - np.cos(self.w * t + self.p)))

    def int2(self, t):
        return self.c * t * t / 2 + np.sum(self.a / self.w * (
            np.cos(self.p) * t - (np.sin(self.w * t + self.p) - np.sin(self.p)) / self.w))


def closed_form(tau_r, tau_l, times):
    """Wheel rates, wheel angles, phi, x_c, y_c of M_bar zeta' = tau from rest at the origin."""
    Minv = np.linalg.inv(MBAR)
    zeta = lambda t: Minv @ np.array([tau_r.int1(t), tau_l.int1(t)])
    theta = lambda t: Minv @ np.array([tau_r.int2(t), tau_l.int2(t)])
    phi = lambda t: R_V / B_V * (theta(t)[0] - theta(t)[1])
    speed = lambda t: R_V / 2 * (zeta(t)[0] + zeta(t)[1])
    out = {k: [] for k in ("omega_r", "omega_l", "theta_r", "theta_l", "phi", "x_c", "y_c", "v_c", "omega_c")}
    for t in times:
        z, th = zeta(t), theta(t)
        out["omega_r"].append(z[0]); out["omega_l"].append(z[1])
        out["theta_r"].append(th[0]); out["theta_l"].append(th[1])
        out["phi"].append(phi(t))
        out["v_c"].append(R_V / 2 * (z[0] + z[1]))
        out["omega_c"].append(R_V / B_V * (z[0] - z[1]))
        kw = dict(epsabs=1e-14, epsrel=1e-13, limit=200)
        out["x_c"].append(quad(lambda s: speed(s) * np.cos(phi(s)), 0.0, t, **kw)[0] if t > 0 else 0.0)
        out["y_c"].append(quad(lambda s: speed(s) * np.sin(phi(s)), 0.0, t, **kw)[0] if t > 0 else 0.0)
    return {k: np.array(v) for k, v in out.items()}


class Const(Sines):
    def __init__(self, c):
        self.c, self.a, self.w, self.p = c, np.zeros(0), np.ones(0), np.zeros(0)


# ------------------------------------------------------------- the bond graph
@pytest.fixture(scope="module")
def platform():
    system = compile_model(load_model(ROBOT))
    return system, compile_backend(system, "numpy")


def _params(system):
    return np.array([v for _, _, v, _ in system.parameters], dtype=float)


def _state_of(system, model, name):
    """(k, c): output `name` = c * state k (found by perturbing each state)."""
    nx, nu = len(system.state_names), len(system.inputs)
    p, u = _params(system), np.zeros(nu)
    j = system.output_names.index(name)
    y0 = model.outputs(0.0, np.zeros(nx), u, p)[j]
    hits = []
    for k in range(nx):
        e = np.zeros(nx)
        e[k] = 1.0
        dy = model.outputs(0.0, e, u, p)[j] - y0
        if dy != 0.0:
            hits.append((k, dy))
    assert len(hits) == 1, (name, hits)
    return hits[0]


class Map:
    """The platform's coordinates q = [x_c, y_c, phi, th_r, th_l] and zeta in its state vector."""

    def __init__(self, system, model):
        self.system, self.model, self.p = system, model, _params(system)
        self.q = [_state_of(system, model, n) for n in ("x_c", "y_c", "phi", "theta_r", "theta_l")]
        self.z = [_state_of(system, model, n) for n in ("omega_r", "omega_l")]
        assert all(c == 1.0 for _, c in self.q)
        self.u_idx = [system.input_names.index(n) for n in ("tau_wheel_r", "tau_wheel_l")]

    def state(self, q, zeta):
        x = np.zeros(len(self.system.state_names))
        for (k, c), v in zip(self.q + self.z, list(q) + list(zeta)):
            x[k] = v / c
        return x

    def u(self, tau):
        u = np.zeros(len(self.system.inputs))
        u[self.u_idx] = tau
        return u

    def rates(self, q, zeta, tau):
        """(q', zeta') of the bond graph at a state."""
        xd = self.model.derivatives(0.0, self.state(q, zeta), self.u(tau), self.p)
        return (np.array([xd[k] * c for k, c in self.q]), np.array([xd[k] * c for k, c in self.z]))


def test_interface_and_state_count(platform):
    system, _ = platform
    assert system.input_names == ["tau_wheel_r", "tau_wheel_l"]
    for name in ("x_c", "y_c", "phi", "v_c", "omega_c", "theta_r", "theta_l", "omega_r", "omega_l"):
        assert name in system.output_names
    # two generalised velocities (the wheel rates) and five coordinates: nothing parasitic
    assert len(system.state_names) == 7


def _run(system, tau_r, tau_l, stop, n=41):
    times = np.linspace(0.0, stop, n)
    res = simulate(system, stop, times=times, inputs={"tau_wheel_r": tau_r, "tau_wheel_l": tau_l},
                   options=TIGHT, backend="numpy")
    return res


def _assert_close(res, ref, names, tol=TOL):
    for name in names:
        scale = max(np.max(np.abs(ref[name])), 1e-300)
        err = np.max(np.abs(res[name] - ref[name])) / scale
        assert err <= tol, (name, err)


ALL = ("omega_r", "omega_l", "theta_r", "theta_l", "phi", "x_c", "y_c", "v_c", "omega_c")


def test_equal_torques_drive_straight(platform):
    system, _ = platform
    res = _run(system, 0.8, 0.8, 2.0)
    ref = closed_form(Const(0.8), Const(0.8), res.time)
    assert np.max(ref["x_c"]) > 0.5
    _assert_close(res, ref, ("omega_r", "omega_l", "theta_r", "theta_l", "x_c", "v_c"))
    # the same line: a = tau / (I_w + m r^2 / 2) per wheel, no turn, no drift
    a = 0.8 / (I_W + (M_C + 2 * M_W) * R_V ** 2 / 2)
    assert np.max(np.abs(res["theta_r"] - a * res.time ** 2 / 2)) <= TOL * a * 2.0
    for name in ("phi", "y_c", "omega_c"):
        assert np.max(np.abs(res[name])) <= 1e-12, name


def test_opposite_torques_turn_in_place(platform):
    system, _ = platform
    res = _run(system, 1.2, -1.2, 2.0)
    ref = closed_form(Const(1.2), Const(-1.2), res.time)
    assert np.max(np.abs(ref["phi"])) > 0.2
    _assert_close(res, ref, ("omega_r", "omega_l", "theta_r", "theta_l", "phi", "omega_c"))
    a = 1.2 / (I_W + 2 * (I_C[2, 2] + M_W * B_V ** 2 / 2) * R_V ** 2 / B_V ** 2)
    assert np.max(np.abs(res["theta_r"] - a * res.time ** 2 / 2)) <= TOL * a * 2.0
    for name in ("x_c", "y_c", "v_c"):
        assert np.max(np.abs(res[name])) <= 1e-12, name


@pytest.mark.parametrize("seed", [1, 2])
def test_random_torque_profile_matches_the_closed_form(platform, seed):
    system, _ = platform
    rng = np.random.default_rng(seed)
    tr, tl = Sines(rng, 1.0), Sines(rng, 1.0)
    res = _run(system, tr, tl, 3.0)
    ref = closed_form(tr, tl, res.time)
    assert np.max(np.abs(ref["phi"])) > 0.05 and np.max(np.abs(ref["y_c"])) > 1e-3   # a real curve
    _assert_close(res, ref, ALL)


def _ref_platform():
    return Platform(PlatformParams(m_c=M_C, I_c=float(I_C[2, 2]), m_w=M_W, I_w=I_W, r_v=R_V, b_v=B_V))


def test_pointwise_against_the_platform_reference(platform):
    system, model = platform
    mp, ref = Map(system, model), _ref_platform()
    rng = np.random.default_rng(7)
    worst_a = worst_q = 0.0
    for _ in range(200):
        q = np.concatenate([rng.uniform(-2, 2, 2), rng.uniform(-np.pi, np.pi, 3)])
        zeta = rng.uniform(-10, 10, 2)
        tau = rng.uniform(-2, 2, 2)
        qd, zd = mp.rates(q, zeta, tau)
        zd_ref = ref.forward(q, zeta, tau)
        worst_a = max(worst_a, np.max(np.abs(zd - zd_ref)) / np.max(np.abs(zd_ref)))
        qd_ref = ref.S(q) @ zeta
        worst_q = max(worst_q, np.max(np.abs(qd - qd_ref)) / np.max(np.abs(qd_ref)))
        # and the closed form of this file
        assert np.max(np.abs(zd - np.linalg.solve(MBAR, tau))) <= TOL * np.max(np.abs(zd))
    assert worst_a <= TOL and worst_q <= TOL, (worst_a, worst_q)


def test_random_drive_against_the_platform_reference(platform):
    system, _ = platform
    ref = _ref_platform()
    rng = np.random.default_rng(11)
    tr, tl = Sines(rng, 1.5), Sines(rng, 1.5)
    res = _run(system, tr, tl, 3.0)
    sol = solve_ivp(ref.rhs, (0.0, 3.0), np.zeros(7), method="DOP853", rtol=1e-13, atol=1e-15,
                    t_eval=res.time, args=(lambda t, q, z: [tr(t), tl(t)],))
    names = ("x_c", "y_c", "phi", "theta_r", "theta_l", "omega_r", "omega_l")
    _assert_close(res, {n: sol.y[i] for i, n in enumerate(names)}, names)


def test_lateral_velocity_stays_zero(platform):
    system, model = platform
    mp = Map(system, model)
    rng = np.random.default_rng(3)
    tr, tl = Sines(rng, 3.0), Sines(rng, 3.0)
    res = _run(system, tr, tl, 4.0, n=201)
    assert np.max(np.abs(res["v_c"])) > 0.5 and np.max(np.abs(res["phi"])) > 0.5
    worst = 0.0
    for i, t in enumerate(res.time):
        q = [res[n][i] for n in ("x_c", "y_c", "phi", "theta_r", "theta_l")]
        zeta = [res["omega_r"][i], res["omega_l"][i]]
        qd, _ = mp.rates(q, zeta, [tr(t), tl(t)])
        worst = max(worst, abs(qd[1] * np.cos(q[2]) - qd[0] * np.sin(q[2])))
    assert worst <= 1e-12, worst
    # the chassis twist in frame B: v_y = v_z = w_x = w_y = 0 (the COM is the B origin here)
    for name in ("base.chassis.v_com[1]", "base.chassis.v_com[2]",
                 "base.chassis.omega[0]", "base.chassis.omega[1]"):
        assert np.max(np.abs(res[name])) <= 1e-12, name


def _energy(res_or_y):
    y = res_or_y
    w = np.array([y["base.chassis.omega[0]"], y["base.chassis.omega[1]"], y["base.chassis.omega[2]"]])
    v = np.array([y["base.chassis.v_com[0]"], y["base.chassis.v_com[1]"], y["base.chassis.v_com[2]"]])
    return (0.5 * I_W * (y["base.wr.omega"] ** 2 + y["base.wl.omega"] ** 2)
            + 0.5 * M_W * (y["base.wr.v"] ** 2 + y["base.wl.v"] ** 2)
            + 0.5 * M_C * np.sum(v * v, axis=0) + 0.5 * np.einsum("i...,ij,j...->...", w, I_C, w))


def _energy_rate(system, model, x, u, p):
    """dE/dt = grad E . x' with E(x) from the outputs (central differences)."""
    out = system.output_names
    E = lambda xx: _energy(dict(zip(out, model.outputs(0.0, xx, u, p))))
    xd = model.derivatives(0.0, x, u, p)
    g = np.zeros_like(x)
    for k in range(len(x)):
        h = 1e-2 * max(1.0, abs(x[k]))   # E is quadratic in the momenta: exact up to rounding
        e = np.zeros_like(x)
        e[k] = h
        g[k] = (E(x + e) - E(x - e)) / (2 * h)
    return g @ xd


def test_energy_balance_with_random_torques(platform):
    system, model = platform
    mp = Map(system, model)
    rng = np.random.default_rng(5)
    worst = 0.0
    for _ in range(50):    # random states
        q = np.concatenate([rng.uniform(-2, 2, 2), rng.uniform(-np.pi, np.pi, 3)])
        zeta, tau = rng.uniform(-10, 10, 2), rng.uniform(-2, 2, 2)
        power = tau @ zeta
        dE = _energy_rate(system, model, mp.state(q, zeta), mp.u(tau), mp.p)
        worst = max(worst, abs(dE - power) / abs(power))
    # along a random-torque run
    tr, tl = Sines(rng, 1.0), Sines(rng, 1.0)
    res = _run(system, tr, tl, 2.0, n=21)
    for i, t in enumerate(res.time[1:], start=1):
        q = [res[n][i] for n in ("x_c", "y_c", "phi", "theta_r", "theta_l")]
        zeta = np.array([res["omega_r"][i], res["omega_l"][i]])
        tau = np.array([tr(t), tl(t)])
        power = tau @ zeta
        dE = _energy_rate(system, model, mp.state(q, zeta), mp.u(tau), mp.p)
        worst = max(worst, abs(dE - power) / max(abs(power), 1e-3))
    assert worst <= TOL, worst


def test_energy_is_conserved_without_input(platform):
    system, model = platform
    mp = Map(system, model)
    initial = {system.state_names[k]: v / c for (k, c), v in zip(mp.z, (6.0, -2.5))}
    res = simulate(system, 5.0, step=0.05, initial=initial, options=TIGHT, backend="numpy")
    E = _energy(res)
    assert E[0] > 1.0 and np.max(np.abs(res["phi"])) > 1.0
    assert np.max(np.abs(E - E[0])) <= TOL * E[0]
    # and it is the reduced model's 1/2 zeta^T M_bar zeta
    z0 = np.array([6.0, -2.5])
    assert abs(E[0] - 0.5 * z0 @ MBAR @ z0) <= TOL * E[0]


def test_cli_simulates_the_platform():
    proc = subprocess.run([sys.executable, "-m", "bondgraph", "simulate", str(ROBOT), "--stop", "1",
                           "--input", "tau_wheel_r=0.8", "--input", "tau_wheel_l=0.8",
                           "--rtol", "1e-10", "--atol", "1e-12", "--backend", "numpy"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    got = float(re.search(r"^\s*x_c\s+(\S+) m$", proc.stdout, re.M).group(1))
    a = 0.8 / (I_W + (M_C + 2 * M_W) * R_V ** 2 / 2)
    x = R_V * a / 2
    assert abs(got - x) <= 1e-8 * x


# ---------------------------------------------- a body mounted on the platform
LOADED = """
import platform
import mount
import rigid_link
model Loaded {
    input tau_wheel_r = 0
    input tau_wheel_l = 0
    data L = "load.json"
    DiffDrivePlatform base
    Mount mnt(R = L.R, p = L.p)
    RigidLink body(m = L.m, J = L.J, com = L.com, R0 = base.R0 * L.R)
    Se free : trans3 = [0, 0, 0]
    body.next -> free
    Se dr = tau_wheel_r
    Se dl = tau_wheel_l
    dr -> base.wheel_r
    dl -> base.wheel_l
    base.w -> mnt.parent_w
    base.v -> mnt.parent_v
    mnt.w -> body.w
    mnt.v -> body.origin
    output x_c = base.x_c
    output y_c = base.y_c
    output phi = base.phi
    output theta_r = base.theta_r
    output theta_l = base.theta_l
    output omega_r = base.omega_r
    output omega_l = base.omega_l
}
"""


def test_a_body_mounted_off_centre_matches_the_reference_with_a_com_offset(tmp_path):
    # a rigid body (mass m_b, full inertia J_b) on a Mount at p with a rotation Rz(g) Rx(b):
    # the platform's w/v ports, the Mount and the coupling; the reference is h11ref's
    # Platform with the combined mass, COM offset d (on the x_B axis) and yaw inertia
    rng = np.random.default_rng(9)
    m_b = 7.0
    R = _rz(0.7) @ _rx(0.4)
    com_b = np.array([0.05, 0.02, 0.1])
    p = np.array([0.2, 0.0, 0.6])
    p[1] = -(R @ com_b)[1]                               # the body's COM on the x_B axis
    c_B = p + R @ com_b                                  # its COM in frame B
    assert abs(c_B[1]) < 1e-15 and c_B[0] > 0.1
    s = rng.uniform(0.01, 0.05, 3)
    J_b = m_b * np.diag([s[1] + s[2], s[0] + s[2], s[0] + s[1]])
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    J_b = q @ J_b @ q.T
    (tmp_path / "load.json").write_text(json.dumps(
        {"m": m_b, "J": J_b.tolist(), "com": com_b.tolist(), "R": R.tolist(), "p": p.tolist()}))
    (tmp_path / "loaded.bg").write_text(LOADED)
    system = compile_model(load_model(tmp_path / "loaded.bg"))
    assert len(system.state_names) == 7
    model = compile_backend(system, "numpy")
    mp = Map(system, model)
    # the combined rigid chassis: mass, COM offset d, yaw inertia about the combined COM
    m_tot = M_C + m_b
    d = m_b * c_B[0] / m_tot
    J_B = R @ J_b @ R.T                                  # the body's inertia, axes of B
    I_zz = I_C[2, 2] + J_B[2, 2] + M_C * d ** 2 + m_b * (c_B[0] - d) ** 2
    ref = Platform(PlatformParams(m_c=m_tot, I_c=float(I_zz), m_w=M_W, I_w=I_W, r_v=R_V, b_v=B_V, d=float(d)))
    worst = 0.0
    for _ in range(100):
        qq = np.concatenate([rng.uniform(-2, 2, 2), rng.uniform(-np.pi, np.pi, 3)])
        zeta, tau = rng.uniform(-10, 10, 2), rng.uniform(-2, 2, 2)
        qd, zd = mp.rates(qq, zeta, tau)
        zd_ref = ref.forward(qq, zeta, tau)
        worst = max(worst, np.max(np.abs(zd - zd_ref)) / np.max(np.abs(zd_ref)))
        assert np.max(np.abs(qd - ref.S(qq) @ zeta)) <= TOL * np.max(np.abs(zeta))
    assert worst <= TOL, worst


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0], [0, 0, 1]])


# ----------------------------------------------------- other drives of the wheels
def _platform_with(tmp_path, name, body):
    path = tmp_path / f"{name}.bg"
    path.write_text(f"import platform\nimport dc_motor\nmodel {name} {{\n    DiffDrivePlatform base\n{body}\n}}\n")
    return compile_model(load_model(path))


def test_velocity_sources_need_the_reduced_inertia_torques(tmp_path):
    # wheel rates imposed as ramps: the drive torques are the inverse dynamics M_bar zeta'
    alpha = np.array([3.0, -1.0])
    system = _platform_with(tmp_path, "Flow", f"""
    Sf sr = {alpha[0]} * t
    Sf sl = {alpha[1]} * t
    sr -> base.wheel_r
    sl -> base.wheel_l
    output tau_r = effort(sr)
    output tau_l = effort(sl)
    output phi = base.phi
""")
    res = simulate(system, 1.0, step=0.1, options=TIGHT, backend="numpy")
    tau = MBAR @ alpha
    for k, name in enumerate(("tau_r", "tau_l")):
        assert np.max(np.abs(res[name] - tau[k])) <= TOL * np.max(np.abs(tau)), name
    # and the heading is the closed form r/b (theta_r - theta_l)
    phi = R_V / B_V * (alpha[0] - alpha[1]) * res.time ** 2 / 2
    assert np.max(np.abs(res["phi"] - phi)) <= TOL * np.max(np.abs(phi))


def test_dc_motors_drive_the_platform_to_the_motor_steady_speed(tmp_path):
    # both wheels through DCMotors with the same voltage: a straight line at the no-load speed
    # Km U / (Ra Bm + Km^2) / kr (the platform has no friction; the motors' Bm is the only drag)
    system = _platform_with(tmp_path, "Motors", """
    input U = 6 V
    DCMotor mr(U = U)
    DCMotor ml(U = U)
    mr.load ->| base.wheel_r fixed
    ml.load ->| base.wheel_l fixed
    output omega_r = base.omega_r
    output omega_l = base.omega_l
    output phi = base.phi
""")
    RA, KM, BM, KR = 1.2, 0.05, 1e-6, 100.0        # the DCMotor defaults (library/dc_motor.bg)
    U = 6.0
    w_ss = KM * U / (RA * BM + KM ** 2) / KR
    # slowest mechanical time constant: inertia referred to the rotor over the back-EMF damping
    J_eq = 1.2e-5 + (MBAR[0, 0] + MBAR[0, 1]) / KR ** 2
    T = J_eq / (BM + KM ** 2 / RA)
    res = simulate(system, 25 * T, step=T, options=SolverOptions("LSODA", 1e-10, 1e-13), backend="numpy")
    assert abs(res["omega_r"][-1] - w_ss) <= 1e-6 * w_ss
    assert np.max(np.abs(res["omega_r"] - res["omega_l"])) <= 1e-12 * w_ss
    assert np.max(np.abs(res["phi"])) <= 1e-12
