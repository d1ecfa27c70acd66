"""The 18-DOF robot under joint control (``robots/mobile_manipulator_pd.bg``, issue 9).

Every joint runs ``tau = Kp (q_goal s(t) - q) - Kd w + s(t) G(q_goal)`` (s: a
quintic blend 0 -> 1 over ``T_move`` = 1.5 s), the wheels are held at 0.  With
the feedforward equal to the gravity torques of the goal pose, the control
law's rest point is ``q = q_goal, w = 0``: there the PD terms vanish and the
torque is exactly what holds the pose.  Expected values are therefore the
goal pose itself; G comes from the Lagrange reference
(``bondgraph.reference.mobile``, an independent derivation), not from the
bond graph.

* The file's gains and feedforward are what its comments say: J = diag(S^T M S)
  at q_goal to 3 digits, tau_ff = G(q_goal) to 6 digits (both from the
  reference).
* ``simulate()`` (C backend, DOP853, rtol 1e-10) for 4 s: the final pose is
  q_goal to 1e-4 rad, every rate below 1e-3 rad/s, the wheels stay put.
  Tolerance: the slowest closed-loop mode at q_goal decays like exp(-7.1 t)
  (linearisation of the reference), so 2.5 s after the move the transient is
  below 1e-7 of its size; the 6-digit rounding of tau_ff leaves at most
  |dG| / Kp <= 5e-6 * 6.2 N m / 0.47 N m/rad = 6.6e-5 rad.  Seen: 3.7e-7 rad.
* Its FMU in Co-Simulation (FMPy, default settings: DOP853 at the
  DefaultExperiment tolerance 1e-8) agrees with that run to 1e-6 rad over the
  4 s (about 100 rtol times the largest angle, 0.8 rad).  Seen: 4.4e-10 rad
  (outputs every 10 ms).

The FMU build and the C build cost some 30 s of CPU: slow.

``robots/assistant_pd.bg`` (56 DOF, the same law on every joint through a
second torque source on each drive port): its gains and feedforward are
checked against the reference (cheap); its runs are in docs/benchmarks.md.
"""
from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from bondgraph.equations import compile_model
from bondgraph.lang import load_model
from bondgraph.simulate import SolverOptions, simulate

REPO = Path(__file__).resolve().parents[1]
ROBOT = REPO / "robots" / "mobile_manipulator_pd.bg"
JOINTS = "w1 w2 r1 r2 r3 r4 r5 r6 r7 l1 l2 l3 l4 l5 l6 l7".split()
STOP = 4.0
POSE_TOL = 1e-4      # rad, see the module docstring
RATE_TOL = 1e-3      # rad/s
FMU_AGREEMENT = 1e-6  # rad


def _vector(name: str) -> np.ndarray:
    """The literal vector of ``param <name> = [...]`` in the robot file."""
    text = ROBOT.read_text(encoding="utf-8")
    m = re.search(rf"param {name} = \[([^\]]*)\]", text)
    assert m, name
    return np.array([float(v) for v in m.group(1).split(",")])


def _reference():
    from bondgraph.reference.mobile import MobileManipulator

    ref = MobileManipulator.from_robot()
    assert ref.body_names == JOINTS
    goal = _vector("q_goal")
    q = np.zeros(ref.n_coordinates)
    q[5:] = goal
    return ref, goal, q


def test_gains_and_feedforward_are_those_of_the_reference():
    ref, goal, q = _reference()
    j = np.diag(ref.reduced_mass_matrix(q))
    np.testing.assert_allclose(_vector("J"), j[2:], rtol=5e-3)
    g = ref.gravity(q)[5:]
    np.testing.assert_allclose(_vector("tau_ff"), g, rtol=1e-5, atol=1e-6)


@pytest.fixture(scope="module")
def reference_run():
    system = compile_model(load_model(ROBOT))
    return system, simulate(system, STOP, step=0.01, backend="c",
                            options=SolverOptions(method="DOP853", rtol=1e-10, atol=1e-12))


@pytest.mark.slow
def test_joints_reach_and_hold_the_goal_pose(reference_run):
    _, res = reference_run
    _, goal, _ = _reference()
    final = np.array([res[f"q_{j}"][-1] for j in JOINTS])
    print(f"mobile_manipulator_pd: final |q - q_goal| {np.max(np.abs(final - goal)):.2e} rad")
    assert np.max(np.abs(final - goal)) < POSE_TOL
    assert max(abs(res[f"w_{j}"][-1]) for j in JOINTS) < RATE_TOL
    # it moved: half way through the blend every joint is between its start and its goal
    k = int(np.argmin(np.abs(res.time - 0.5 * 1.5)))
    mid = np.array([res[f"q_{j}"][k] for j in JOINTS])
    assert np.all(np.abs(mid) < np.abs(goal)) and np.all(mid * goal > 0)
    # the wheels are held (their PD law has q_ref = 0): the base moves by reaction only, and comes back
    assert abs(res["theta_r"][-1]) < 1e-6 and abs(res["theta_l"][-1]) < 1e-6
    # at rest the controller's torque is the gravity torque of the goal pose (the law's steady state)
    ref, _, q = _reference()
    tau = np.array([res[f"tau_{j}"][-1] for j in JOINTS])
    np.testing.assert_allclose(tau, ref.gravity(q)[5:], atol=1e-4)


@pytest.mark.slow
def test_fmu_co_simulation_agrees_with_simulate(reference_run, tmp_path):
    pytest.importorskip("fmpy")
    if shutil.which("gcc") is None:
        pytest.skip("gcc is needed to build FMUs")
    from fmpy import simulate_fmu

    from bondgraph.export import export_fmu

    system, ref = reference_run
    path = export_fmu(system, tmp_path / "pd.fmu")
    outs = [f"q_{j}" for j in JOINTS]
    res = simulate_fmu(str(path), fmi_type="CoSimulation", stop_time=STOP, output_interval=0.01,
                       output=outs)
    assert len(res["time"]) == len(ref.time)
    np.testing.assert_allclose(res["time"], ref.time, atol=1e-12)
    err = max(float(np.max(np.abs(res[n] - ref[n]))) for n in outs)
    print(f"mobile_manipulator_pd: FMU (CS, DOP853, rtol 1e-8) vs simulate(): {err:.2e} rad")
    assert err < FMU_AGREEMENT


def test_assistant_pd_gains_are_those_its_comment_states():
    """robots/assistant_pd.bg (56 DOF): Kp = J wn^2 + 2 max(0, -dG_j/dq_j), Kd = 2 J wn (wn = 20 rad/s),
    tau_ff = G(q_goal), J = diag(S^T M S) at q_goal, from the Lagrange reference, to the file's 6 digits."""
    from bondgraph.reference.mobile import MobileManipulator

    path = REPO / "robots" / "assistant_pd.bg"
    text = path.read_text(encoding="utf-8")

    def vec(name):
        m = re.search(rf"param {name} = \[([^\]]*)\]", text)
        assert m, name
        return np.array([float(v) for v in m.group(1).split(",")])

    ref = MobileManipulator.from_robot(hands=True, head=True)
    goal = vec("q_goal")
    assert len(goal) == len(ref.body_names) == 54
    off = ref.n_coordinates - len(goal)
    q = np.zeros(ref.n_coordinates)
    q[off:] = goal
    j = np.diag(ref.reduced_mass_matrix(q))[2:]
    kg = np.array([(ref.gravity(q + 1e-6 * e)[off + k] - ref.gravity(q - 1e-6 * e)[off + k]) / 2e-6
                   for k, e in enumerate(np.eye(ref.n_coordinates)[off:])])
    wn = 20.0
    np.testing.assert_allclose(vec("Kp"), j * wn ** 2 + 2.0 * np.maximum(0.0, -kg), rtol=1e-5)
    np.testing.assert_allclose(vec("Kd"), 2.0 * j * wn, rtol=1e-5)
    np.testing.assert_allclose(vec("tau_ff"), ref.gravity(q)[off:], rtol=1e-5, atol=1e-9)
