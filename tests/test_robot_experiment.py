"""The thesis experiment of Fig 3.41 (3.2.7.2): the bond-graph robots against the Lagrange reference.

Desired path: v_d = 0.1 t, omega_d = 0.05 t (platform); q_w1d = 0.1 t^2, q_w2d = 0.2 t^2,
q_r1d..q_r7d = 0.3..0.9 t^2, q_l1d..q_l7d = -0.3..-0.9 t^2 (robot_crosscheck.Fig341Trajectory).
Reference: bondgraph.reference.mobile.MobileManipulator (numpy/scipy only).  Tolerances:

* the desired path: wheel rates = the reference's inverse of (3.28) (1e-14 relative), the pose
  integrates q' = S(q) zeta_d (solve_ivp, 1e-9), the joints are the thesis's c t^2 (exact);
* the torque path (Chebyshev interpolant) = direct inverse dynamics at other times, 1e-11 relative;
* the linearisation along the path: eigenvalues of the bond-graph robot's Jacobian = those of the
  reference's (central differences), 1e-6 relative to the largest;
* open loop over the horizon where ||Phi|| (growth of the state-transition matrix) passes 1e8
  (2.0 s for both robots): max |q - q_d| <= 1e-6;
* closed loop, computed torque (3.106), kp = 400, kv = 40: max |q - q_d| <= 1e-8 (2 s for the
  16-DOF upper body in the default suite; 0-10 s for 16 and 18 DOF marked slow).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bondgraph import compile_model, load_model
from bondgraph import robot_crosscheck as rc

ROBOTS = Path(__file__).resolve().parents[1] / "robots"
mobile = pytest.importorskip("bondgraph.reference.mobile")

#: the thesis's coefficients (3.2.7.2), written out as printed there
THESIS_C = {"q_w1": 0.1, "q_w2": 0.2, "q_r1": 0.3, "q_r2": 0.4, "q_r3": 0.5, "q_r4": 0.6, "q_r5": 0.7,
            "q_r6": 0.8, "q_r7": 0.9, "q_l1": -0.3, "q_l2": -0.4, "q_l3": -0.5, "q_l4": -0.6,
            "q_l5": -0.7, "q_l6": -0.8, "q_l7": -0.9}


@pytest.fixture(scope="module")
def ref_platform():
    return mobile.MobileManipulator.from_robot(platform=True)


@pytest.fixture(scope="module")
def upper():
    ref = mobile.MobileManipulator.from_robot(platform=False)
    system = compile_model(load_model(ROBOTS / "upper_body.bg"))
    rmap = rc.RobotMap(system, ref)
    return rmap, rc.Fig341Trajectory(ref)


def _robot(name: str):
    spec = rc.ROBOTS[name]
    path = ROBOTS / spec.file
    if not path.exists():
        pytest.skip(f"{path.name} is not there yet")
    ref = rc.load_reference(spec)
    rmap = rc.RobotMap(compile_model(load_model(path)), ref)
    return rmap, rc.Fig341Trajectory(ref)


def test_desired_path_is_the_thesis_experiment(ref_platform):
    from scipy.integrate import solve_ivp

    ref = ref_platform
    traj = rc.Fig341Trajectory(ref)
    names = list(ref.coordinate_names)
    for t in (0.0, 0.7, 3.0, 10.0):
        q, zeta = traj.q(t), traj.zeta(t)
        for n, c in THESIS_C.items():
            assert q[names.index(n)] == pytest.approx(c * t * t, rel=1e-15, abs=0)
        w_r, w_l = ref.wheel_rates(0.1 * t, 0.05 * t)  # the reference's inverse of (3.28)
        assert zeta[:2] == pytest.approx([w_r, w_l], rel=1e-14, abs=1e-300)
        # (3.28) forward: v = r/2 (w_r + w_l) along the heading, omega = phi'
        qd = ref.qdot(q, zeta)
        phi = q[names.index("phi")]
        v = qd[names.index("x_c")] * np.cos(phi) + qd[names.index("y_c")] * np.sin(phi)
        assert v == pytest.approx(0.1 * t, abs=1e-14)
        assert qd[names.index("phi")] == pytest.approx(0.05 * t, abs=1e-15)
    # the pose is the integral of q' = S(q) zeta_d
    sol = solve_ivp(lambda t, q: ref.qdot(q, traj.zeta(t)), (0.0, 10.0), np.zeros(len(names)),
                    t_eval=np.linspace(0, 10, 21), method="DOP853", rtol=1e-12, atol=1e-12)
    exact = np.array([traj.q(t) for t in sol.t])
    assert np.max(np.abs(sol.y.T - exact)) < 1e-9


def test_torque_path_is_the_inverse_dynamics(ref_platform):
    traj = rc.Fig341Trajectory(ref_platform)
    path = rc.TorquePath(traj, 2.0)
    assert path.max_rel_error < 1e-12
    rng = np.random.default_rng(1)
    for t in rng.uniform(0.0, 2.0, 5):
        direct = ref_platform.inverse_dynamics(traj.q(t), traj.zeta(t), traj.zeta_dot(t))
        assert np.max(np.abs(path(t) - direct)) <= 1e-11 * np.max(np.abs(direct))


def test_fig341_torques_agree_between_the_two_fixed_base_references():
    """The upper body's path torques from MobileManipulator(platform=False) and from the tree
    LagrangeModel of bondgraph.reference.lagrange (FixedBaseReference), 1e-10 relative."""
    a = mobile.MobileManipulator.from_robot(platform=False)
    b = rc.FixedBaseReference.upper_body()
    assert b.coordinate_names == list(a.coordinate_names) and b.input_names == list(a.input_names)
    assert b.velocity_names == list(a.velocity_names)
    ta, tb = rc.Fig341Trajectory(a), rc.Fig341Trajectory(b)
    for t in (0.0, 1.1, 2.0):
        assert np.array_equal(ta.q(t), tb.q(t))
        tau_a, tau_b = ta.torque(t), tb.torque(t)
        assert np.max(np.abs(tau_a - tau_b)) <= 1e-10 * np.max(np.abs(tau_a)), t


def _reference_jacobian(ref, traj, t, h=1e-6):
    """d/dx [q' ; zeta'] of the reference at the path point, central differences; x = (q, zeta)."""
    q0, z0, tau = traj.q(t), traj.zeta(t), traj.torque(t)
    nq, nz = len(q0), len(z0)

    def f(x):
        q, z = x[:nq], x[nq:]
        return np.concatenate((ref.qdot(q, z), ref.forward_dynamics(q, z, tau)))

    x0 = np.concatenate((q0, z0))
    J = np.zeros((nq + nz, nq + nz))
    for k in range(nq + nz):
        e = np.zeros(nq + nz)
        e[k] = h * max(1.0, abs(x0[k]))
        J[:, k] = (f(x0 + e) - f(x0 - e)) / (2 * e[k])
    return J


def _state_transform(rmap):
    """T with x_model = T [q; zeta] (the map is a scaled permutation: angles, rates, wheel momenta)."""
    assert not rmap.free
    nq = len(rmap.coordinate_names)
    T = np.zeros((rmap.nx, rmap.nx))
    for i, (k, s) in enumerate(zip(rmap.q_idx, rmap.q_scale)):
        T[k, i] = 1.0 / s
    for j, (k, s) in enumerate(zip(rmap.v_idx, rmap.v_scale)):
        T[k, nq + j] = 1.0 / s
    return T


def _check_stability(rmap, traj, horizon_expected):
    stab = rc.path_stability(rmap, traj, 4.0, n_times=41)
    # the bond graph's linearisation is the reference's (in the model's state coordinates), and so
    # is its largest real eigenvalue (a simple one; the pose gives defective zero eigenvalues, whose
    # computed values are too sensitive to compare)
    T = _state_transform(rmap)
    for t in (0.0, 1.3):
        x = rmap.state(traj.q(t), traj.zeta(t))
        ours = rc._linearisation(rmap, x, rmap.inputs(traj.torque(t)))
        theirs = T @ _reference_jacobian(rmap.ref, traj, t) @ np.linalg.inv(T)
        assert np.max(np.abs(ours - theirs)) < 1e-6 * np.max(np.abs(theirs)), t
        lam, lam_ref = np.max(np.linalg.eigvals(ours).real), np.max(np.linalg.eigvals(theirs).real)
        assert lam == pytest.approx(lam_ref, rel=1e-6)
        if t == 0.0:
            assert lam == pytest.approx(stab["eigenvalue"][0], rel=1e-9)
    assert stab["eigenvalue"][0] > 5.0  # unstable from the start (the upright waist)
    horizon = rc.open_loop_horizon(stab)
    assert horizon == pytest.approx(horizon_expected, abs=0.15)
    return stab, horizon


def test_upper_body_path_stability_and_open_loop(upper):
    """16 DOF: the path is unstable (lambda_max about 7.4 1/s at t = 0, ||Phi(2 s)|| about 6e7);
    open loop over the 2 s horizon, max |q - q_d| <= 1e-6."""
    rmap, traj = upper
    stab, horizon = _check_stability(rmap, traj, 2.0)
    ol = rc.open_loop(rmap, traj, horizon)
    assert ol["result"].time[-1] == pytest.approx(horizon)
    assert ol["torque_fit_rel"] < 1e-12
    assert ol["error"] <= 1e-6, ol["error"]


def test_upper_body_closed_loop_2s(upper):
    rmap, traj = upper
    cl = rc.closed_loop(rmap, traj, 2.0)
    assert cl["result"].time[-1] == pytest.approx(2.0)
    assert cl["error"] <= 1e-8, cl["error"]
    # the torques of the closed loop are the inverse-dynamics torques along the path
    tau_d = np.array([traj.torque(t) for t in cl["result"].time[::25]])
    assert np.max(np.abs(cl["tau"][::25] - tau_d)) <= 1e-5 * np.max(np.abs(tau_d))


@pytest.mark.slow  # about 30 s of CPU (10 s of closed loop, ~1500 controller calls)
def test_upper_body_closed_loop_10s(upper):
    rmap, traj = upper
    cl = rc.closed_loop(rmap, traj, 10.0)
    assert cl["error"] <= 1e-8, cl["error"]


@pytest.fixture(scope="module")
def mm():
    return _robot("mobile_manipulator")


@pytest.mark.slow  # about 60 s of CPU: building the 18-DOF model, the stability figures, the open loop
def test_mobile_manipulator_path_stability_and_open_loop(mm):
    """18 DOF: lambda_max about 7.9 1/s at t = 0 (11 1/s at 2 s); ||Phi(2 s)|| about 8e7; open loop
    over the 2 s horizon, max |q - q_d| <= 1e-6 (the pose x_c, y_c, phi included)."""
    rmap, traj = mm
    stab, horizon = _check_stability(rmap, traj, 2.0)
    ol = rc.open_loop(rmap, traj, horizon)
    assert ol["error"] <= 1e-6, ol["error"]


@pytest.mark.slow  # about 50 s of CPU (10 s of closed loop, ~1500 controller calls)
def test_mobile_manipulator_closed_loop_10s(mm):
    rmap, traj = mm
    cl = rc.closed_loop(rmap, traj, 10.0)
    assert cl["result"].time[-1] == pytest.approx(10.0)
    assert cl["error"] <= 1e-8, cl["error"]
    names = rmap.coordinate_names
    q_end = np.array([cl["result"][n][-1] for n in names])
    # at 10 s the platform has turned 2.5 rad on a circle of radius 2 m
    assert q_end[names.index("phi")] == pytest.approx(2.5, abs=1e-8)
    assert q_end[names.index("x_c")] == pytest.approx(2 * np.sin(2.5), abs=1e-8)


@pytest.mark.slow  # minutes: the 50-DOF C model's cold build, and the loop (the 10 s run: 451 s CPU)
def test_mobile_manipulator_hands_closed_loop():
    """50 DOF: the fingers follow [0.25, 0.2, 0.15, 0.1] t^2 (3.1.5.2(b)) while platform and arms move;
    0-2 s here (the 0-10 s run gave max |q - q_d| = 8.2e-10, docs/benchmarks.md)."""
    rmap, traj = _robot("mobile_manipulator_hands")
    names = rmap.coordinate_names
    assert traj.q(2.0)[names.index("q_rh_i3")] == pytest.approx(0.15 * 4.0)
    cl = rc.closed_loop(rmap, traj, 2.0)
    assert cl["error"] <= 1e-8, cl["error"]


# ---------------------------------------------------------------- the CLI
def _cli(*args, timeout=900):
    import os
    import subprocess
    import sys

    env = dict(os.environ, PYTHONPATH=str(ROBOTS.parent) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-m", "bondgraph", "crosscheck", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout, env=env)


def test_cli_robot_names_are_the_registry():
    from bondgraph.cli import CROSSCHECK_ROBOTS

    assert CROSSCHECK_ROBOTS == ("finger", *rc.ROBOTS)


def test_cli_robot_usage_errors():
    p = _cli("--robot", "upper_body", "--flow", timeout=120)
    assert p.returncode == 2, p.stderr
    assert "--flow applies to the finger only" in p.stderr and "Traceback" not in p.stderr
    p = _cli("--robot", "no_such_robot", timeout=120)
    assert p.returncode == 2 and "invalid choice" in p.stderr


@pytest.mark.slow  # about 40 s of CPU: the whole experiment on the 16-DOF upper body, closed loop 10 s
def test_cli_robot_upper_body(tmp_path):
    png = tmp_path / "xcheck.png"
    p = _cli("--robot", "upper_body", "--points", 20, "--plot", png)
    assert p.returncode == 0, p.stderr
    figures = dict(line.strip().rsplit(": ", 1) for line in p.stdout.splitlines()[1:])
    assert float(figures["pointwise zeta_dot_rel"]) < 1e-9
    assert float(figures["pointwise mass_matrix_rel"]) < 1e-9
    assert float(figures["open-loop horizon [s]"]) == pytest.approx(2.0, abs=0.15)
    assert float(figures["open-loop max |q - q_d|"]) <= 1e-6
    assert float(figures["closed-loop max |q - q_d|"]) <= 1e-8
    assert png.stat().st_size > 10_000
