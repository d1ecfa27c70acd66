"""The .bg finger (robots/finger.bg, robots/finger_flow.bg) against the Lagrange reference.

Thesis experiment 3.1.5.2(b) with the independent reference of
``bondgraph.reference`` (numpy/scipy only).  Tolerances:

* pointwise forward dynamics at 1000 random states: 1e-9 relative;
  mass matrix and gravity torques from the implicit form: 1e-9 relative;
* open loop 0-0.2 s, reference inverse-dynamics torques sampled every 0.1 ms:
  max |q - q_d| <= 1e-4 rad;
* closed loop 0-2 s, computed torque kp = 400, kv = 40: max |q - q_d| <= 1e-8 rad;
* velocity-driven joints: joint efforts = reference inverse dynamics, 1e-9 relative;
* q = 0 is an unstable equilibrium: residual < 1e-12, eigenvalues of the linearisation
  = the reference's to 1e-6 relative (largest +57.9 1/s), growth exp(lambda t) to 1e-5.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bondgraph import compile_model, crosscheck, load_model
from bondgraph.reference import finger_model

ROBOTS = Path(__file__).resolve().parents[1] / "robots"


@pytest.fixture(scope="module")
def finger():
    return compile_model(load_model(ROBOTS / "finger.bg"))


@pytest.fixture(scope="module")
def ref():
    return finger_model()


def test_finger_interface(finger):
    assert finger.input_names == ["tau1", "tau2", "tau3", "tau4"]
    for k in range(1, 5):
        assert f"q{k}" in finger.output_names and f"w{k}" in finger.output_names
    assert len(finger.state_names) == 8  # four joint angles, four generalised velocities


def test_pointwise_forward_dynamics_mass_matrix_gravity(finger, ref):
    fig = crosscheck.pointwise(finger, ref, n_points=1000, seed=0)
    assert fig["qdd_rel"] < 1e-9, fig
    assert fig["mass_matrix_rel"] < 1e-9, fig
    assert fig["gravity_rel"] < 1e-9, fig


def _reference_linearisation(ref) -> np.ndarray:
    """A of x = (q, qd) at q = qd = 0, tau = 0, by central differences of the Lagrange reference."""
    n = ref.n
    A = np.zeros((2 * n, 2 * n))
    A[:n, n:] = np.eye(n)
    zero = np.zeros(n)
    h = 1e-6
    for j in range(n):
        e = np.zeros(n)
        e[j] = h
        A[n:, j] = (ref.forward_dynamics(e, zero, zero) - ref.forward_dynamics(-e, zero, zero)) / (2 * h)
        A[n:, n + j] = (ref.forward_dynamics(zero, e, zero) - ref.forward_dynamics(zero, -e, zero)) / (2 * h)
    return A


def test_q_zero_is_an_unstable_equilibrium(finger, ref):
    """q = 0 (the straight finger pointing up, against gravity) is an equilibrium, and an unstable one.

    * residual: der(x) at q = 0, zero velocity, zero torque is at round-off (< 1e-12 in
      rad/s and rad/s^2; gravity alone gives accelerations of order 1e3 rad/s^2 per rad);
    * linearisation: the real parts of the eigenvalues of bondgraph.simulate.linearize agree
      with those of the Lagrange reference's linearisation to 1e-6 relative, and the largest
      is positive, 57.9 s^-1 (pinocchio gives the same, to 0.05 s^-1);
    * growth: started 1e-9 rad along the unstable eigenvector, |q| grows by exp(lambda T)
      over T = 0.1 s, to 1e-5 relative.
    """
    from bondgraph import SolverOptions, simulate
    from bondgraph.simulate import compile_backend, linearize

    nx, nu = len(finger.state_names), len(finger.input_names)
    p = np.array(list(finger.parameter_values().values()))
    model = compile_backend(finger, "numpy")
    residual = model.derivatives(0.0, np.zeros(nx), np.zeros(nu), p)
    assert np.max(np.abs(residual)) < 1e-12, residual

    A, _B, _C, _D = linearize(finger, x0=np.zeros(nx), u0=np.zeros(nu), backend="numpy")
    ours = np.sort(np.linalg.eigvals(A).real)
    theirs = np.sort(np.linalg.eigvals(_reference_linearisation(ref)).real)
    assert np.max(np.abs(ours - theirs)) < 1e-6 * np.max(np.abs(theirs)), (ours, theirs)
    w, V = np.linalg.eig(A)
    k = int(np.argmax(w.real))
    lam = float(w[k].real)
    assert abs(w[k].imag) == 0.0 and lam > 0
    assert lam == pytest.approx(57.9, abs=0.05)  # pinocchio's figure for the same finger

    v = V[:, k].real
    q_idx = [finger.state_names.index(f"finger.chain.joint[{j}].q") for j in range(1, 5)]
    x0 = 1e-9 * v / np.max(np.abs(v[q_idx]))
    T = 0.1
    res = simulate(finger, T, times=[0.0, T], initial=dict(zip(finger.state_names, x0)),
                   options=SolverOptions(method="DOP853", rtol=1e-10, atol=1e-16))
    q = np.array([[res[f"q{j}"][i] for j in range(1, 5)] for i in range(2)])
    growth = np.linalg.norm(q[1]) / np.linalg.norm(q[0])
    assert growth == pytest.approx(np.exp(lam * T), rel=1e-5)


def test_open_loop_torque_table(finger, ref):
    err, res, taus = crosscheck.open_loop(finger, ref, stop=0.2, table_dt=1e-4)
    assert res.time[-1] == pytest.approx(0.2)
    assert err <= 1e-4, err


@pytest.mark.slow  # about 22 s of CPU (2 s of closed loop at kp=400); CI runs it
def test_closed_loop_computed_torque(finger, ref):
    err, res, taus = crosscheck.closed_loop(finger, ref, stop=2.0, kp=400.0, kv=40.0)
    assert res.time[-1] == pytest.approx(2.0)
    assert err <= 1e-8, err


def test_flow_driven_joint_efforts_are_the_inverse_dynamics(ref):
    system = compile_model(load_model(ROBOTS / "finger_flow.bg"))
    names = [f"act[{k}].e" for k in range(1, 5)]
    err, res = crosscheck.flow_driven(system, ref, names, stop=1.0)
    assert err < 1e-9, err
    for k in range(1, 5):  # the outputs tau1..tau4 are those efforts
        # (to rounding: outputs and recorded variables are printed by different
        # programs, whose sums may add the same terms in another order)
        a, b = res[f"tau{k}"], res[f"act[{k}].e"]
        assert np.max(np.abs(a - b)) <= 1e-13 * np.max(np.abs(b)), (k, np.max(np.abs(a - b)))
    # and the joints follow qd_d = [0.5, 0.4, 0.3, 0.2] t exactly
    for k, c in enumerate((0.25, 0.2, 0.15, 0.1), start=1):
        assert np.max(np.abs(res[f"q{k}"] - c * res.time ** 2)) < 1e-9
