"""The .bg component library (library/*.bg) and the robots built from it.

References and tolerances:

* robots/dc_motor.bg: analytic steady-state speed (1e-6 relative) and the matrix
  exponential of the hand-derived 4-state linear model of tests/test_engine.py
  (1e-6 relative to each state's range);
* a random 5-joint chain (full inertia tensors, off-axis COMs) built from the same
  components as the finger: pointwise forward dynamics, mass matrix and gravity vs
  the Lagrange reference, 1e-9 relative;
* the 16-DOF hand: every finger's accelerations vs the single-finger reference with
  that finger's palm transform, and the coupled ring + little pair vs
  M_pair = M_ring + M_little (and the same sums of C qd and G), 1e-9 relative;
* robots/finger_motors.bg: at rest with zero voltage (|q| < 1e-9 over 0.1 s), and
  a positive voltage turns its joint the positive way.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sla

from bondgraph import SolverOptions, compile_model, crosscheck, load_model, simulate
from bondgraph.reference import FINGER_JSON, LagrangeModel, random_chain
from bondgraph.simulate import compile_backend
from test_engine import MOTOR, motor_linear_model

ROOT = Path(__file__).resolve().parents[1]
ROBOTS = ROOT / "robots"
LIBRARY = ROOT / "library"


# ------------------------------------------------------------------ DC motor
@pytest.fixture(scope="module")
def motor():
    return compile_model(load_model(ROBOTS / "dc_motor.bg"))


def test_dc_motor_interface(motor):
    assert len(motor.state_names) == 4
    assert motor.input_names == ["U"]
    for name in ("i", "omega_m", "omega_load"):
        assert name in motor.output_names
    x0 = motor.initial_state()
    assert np.all(np.asarray(x0) == 0.0)
    values = {n: v for n, _, v, _ in motor.parameters}
    for k in ("Ra", "La", "Km", "Ia", "Bm", "K", "kr"):
        assert values[f"motor.{k}"] == pytest.approx(MOTOR[k], rel=1e-12)
    assert values["J"] == MOTOR["J"] and values["B"] == MOTOR["B"]


def test_dc_motor_steady_state_speed(motor):
    U = 6.0
    Ra, Km, Bm, kr, B = (MOTOR[k] for k in ("Ra", "Km", "Bm", "kr", "B"))
    w_m = Km * U / (Ra * (Bm + B / kr ** 2) + Km ** 2)  # torque balance at rest
    res = simulate(motor, 30.0, inputs={"U": U}, options=SolverOptions("LSODA", 1e-9, 1e-12), backend="numpy")
    assert abs(res["omega_m"][-1] - w_m) / w_m < 1e-6
    assert abs(res["omega_load"][-1] - w_m / kr) / (w_m / kr) < 1e-6
    i_ss = (U - Km * w_m) / Ra
    assert abs(res["i"][-1] - i_ss) / i_ss < 1e-6


def test_dc_motor_equals_matrix_exponential(motor):
    # states in the order of the hand-derived model: La flux, rotor momentum, shaft twist, load momentum
    assert motor.state_names == ["motor.Lar.p", "motor.rotor.p", "motor.spring.q", "Jl.p"]
    A, Bv = motor_linear_model()
    U = 12.0
    res = simulate(motor, 0.05, step=1e-4, inputs={"U": U}, options=SolverOptions("Radau", 1e-10, 1e-14),
                   backend="numpy")
    x = np.array([np.linalg.solve(A, (sla.expm(A * t) - np.eye(4)) @ (Bv * U)) for t in res.time])
    scale = np.max(np.abs(x), axis=0)
    assert np.max(np.abs(res.states - x) / scale) < 1e-6
    Al, Bl, _, _ = motor.linearize(backend="numpy")
    assert np.allclose(Al, A, rtol=1e-9, atol=1e-9 * np.abs(A).max())


# ------------------------------------------------------- random chain, same components
@pytest.mark.parametrize("seed", [1, 7])
def test_random_chain_from_the_same_components(seed):
    table = random_chain(5, seed)
    system = compile_model(load_model(ROBOTS / "chain5.bg", data={"F": table}))
    fig = crosscheck.pointwise(system, LagrangeModel.from_dict(table), n_points=300, seed=seed)
    assert fig["qdd_rel"] < 1e-9, fig
    assert fig["mass_matrix_rel"] < 1e-9, fig
    assert fig["gravity_rel"] < 1e-9, fig


def test_chain_component_takes_its_table_per_instance(tmp_path):
    table = random_chain(3, 3)
    (tmp_path / "arm.json").write_text(json.dumps(table))
    (tmp_path / "arm.bg").write_text("""
import mdh_chain
model Arm {
    data G = "arm.json"
    FixedBase base
    MDHChain arm(F = G)
    FreeEnd tip
    base.w -> arm.base_w; base.v -> arm.base_v
    arm.tip_w -> tip.w; arm.tip_v -> tip.v
    input tau1 = 0; input tau2 = 0; input tau3 = 0
    let taus = [tau1, tau2, tau3]
    for i in 1..3 { Se act[i] = taus[i]; act[i] -> arm.joint[i].drive }
    output q1 = arm.q[1]; output q2 = arm.q[2]; output q3 = arm.q[3]
    output w1 = arm.w[1]; output w2 = arm.w[2]; output w3 = arm.w[3]
}
""")
    system = compile_model(load_model(tmp_path / "arm.bg"))
    fig = crosscheck.pointwise(system, LagrangeModel.from_dict(table), n_points=100)
    assert fig["qdd_rel"] < 1e-9 and fig["mass_matrix_rel"] < 1e-9, fig


# ----------------------------------------------------------------------- hand
FINGERS = ("t", "i", "m", "r", "l")


@pytest.fixture(scope="module")
def hand():
    t0 = time.perf_counter()
    system = compile_model(load_model(ROBOTS / "hand.bg"))
    print(f"hand: elaborated and compiled in {time.perf_counter() - t0:.1f} s")
    return system


def _state_of_output(system, model, name):
    """Index of the state an output equals (found by perturbation, as ChainMap does)."""
    nx = len(system.state_names)
    p = np.array([v for _, _, v, _ in system.parameters], dtype=float)
    u = np.zeros(len(system.inputs))
    k_out = system.output_names.index(name)
    y0 = model.outputs(0.0, np.zeros(nx), u, p)[k_out]
    for k in range(nx):
        e = np.zeros(nx)
        e[k] = 1.0
        if abs(model.outputs(0.0, e, u, p)[k_out] - y0 - 1.0) < 1e-12:
            return k
    raise AssertionError(f"output {name} is not a state")


def _finger_reference(k: int) -> LagrangeModel:
    """Single-finger reference with finger k's palm transform (palm frame = world)."""
    finger = json.loads(FINGER_JSON.read_text())
    mount = json.loads((LIBRARY / "data" / "hand.json").read_text())["fingers"][k]
    T = np.eye(4)
    T[:3, :3] = mount["R"]
    T[:3, 3] = mount["p"]
    finger["base_transform"] = T.tolist()
    return LagrangeModel.from_dict(finger)


def test_hand_has_16_dof_and_matches_the_finger_references(hand):
    assert len(hand.input_names) == 16
    model = compile_backend(hand, "auto")
    p = np.array([v for _, _, v, _ in hand.parameters], dtype=float)
    qi = {(f, j): _state_of_output(hand, model, f"q_{f}{j}") for f in FINGERS for j in range(1, 5)}
    wi = {(f, j): _state_of_output(hand, model, f"w_{f}{j}") for f in FINGERS for j in range(1, 5)}
    # ring and little share their joint rates: one set of generalised velocities
    assert all(wi[("r", j)] == wi[("l", j)] for j in range(1, 5))
    assert len({v for v in wi.values()}) == 16
    refs = [_finger_reference(k) for k in range(5)]
    rng = np.random.default_rng(5)
    worst = 0.0
    for _ in range(40):
        q = {f: rng.uniform(-np.pi, np.pi, 4) for f in FINGERS}
        q["l"] = q["r"]
        qd = {f: rng.uniform(-2, 2, 4) for f in FINGERS}
        qd["l"] = qd["r"]
        tau = {f: rng.uniform(-0.02, 0.02, 4) for f in FINGERS[:4]}
        x = np.zeros(len(hand.state_names))
        for f in FINGERS:
            for j in range(4):
                x[qi[(f, j + 1)]] = q[f][j]
                x[wi[(f, j + 1)]] = qd[f][j]
        u = np.array([tau[name[4]][int(name[5]) - 1] for name in hand.input_names])
        xdot = model.derivatives(0.0, x, u, p)
        for k, f in enumerate(FINGERS[:3]):
            a = np.array([xdot[wi[(f, j)]] for j in range(1, 5)])
            a_ref = refs[k].forward_dynamics(q[f], qd[f], tau[f])
            worst = max(worst, np.max(np.abs(a - a_ref)) / np.max(np.abs(a_ref)))
        # the coupled pair: (M_r + M_l) qdd + (C_r + C_l) qd + G_r + G_l = tau_r
        ring, little = refs[3], refs[4]
        M = ring.mass_matrix(q["r"]) + little.mass_matrix(q["l"])
        h = ring.inverse_dynamics(q["r"], qd["r"], np.zeros(4)) + little.inverse_dynamics(q["l"], qd["l"], np.zeros(4))
        a_ref = np.linalg.solve(M, tau["r"] - h)
        a = np.array([xdot[wi[("r", j)]] for j in range(1, 5)])
        worst = max(worst, np.max(np.abs(a - a_ref)) / np.max(np.abs(a_ref)))
        # the little finger's angles integrate the ring finger's rates
        assert np.allclose([xdot[qi[("l", j)]] for j in range(1, 5)], qd["r"], rtol=1e-14, atol=0)
    assert worst < 1e-9, worst


def test_hand_ring_and_little_move_together(hand):
    res = simulate(hand, 0.05, inputs={"tau_r2": 1e-3, "tau_i3": -1e-3}, options=SolverOptions("LSODA", 1e-10, 1e-12))
    for j in range(1, 5):
        assert np.max(np.abs(res[f"q_r{j}"] - res[f"q_l{j}"])) < 1e-12
    assert np.max(np.abs(res["q_r2"])) > 1e-3 and np.max(np.abs(res["q_i3"])) > 1e-3
    assert np.max(np.abs(res["q_m2"])) < 1e-12  # untouched fingers parallel to gravity stay


# --------------------------------------------------------------- finger + motors
@pytest.fixture(scope="module")
def finger_motors():
    return compile_model(load_model(ROBOTS / "finger_motors.bg"))


def test_finger_motors_stays_at_rest_without_voltage(finger_motors):
    assert len(finger_motors.state_names) == 4 * 3 + 8
    res = simulate(finger_motors, 0.1, step=1e-3, options=SolverOptions("LSODA", 1e-10, 1e-12))
    assert res.time[-1] == pytest.approx(0.1)
    for k in range(1, 5):
        assert np.max(np.abs(res[f"q{k}"])) < 1e-9
        assert np.max(np.abs(res[f"i{k}"])) < 1e-9


def test_finger_motors_voltage_turns_the_joint(finger_motors):
    res = simulate(finger_motors, 0.1, step=1e-3, inputs={"U2": 1.0}, options=SolverOptions("LSODA", 1e-9, 1e-12))
    assert np.all(np.isfinite(res.states))
    assert res["q2"][-1] > 1e-3             # positive voltage, positive joint motion
    assert res["i2"][1] > 0                 # armature current builds up positive
    assert np.max(np.abs(res["q1"])) < 1e-6  # joint 1 (abduction) is hardly disturbed
