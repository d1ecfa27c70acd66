"""library/wheel.bg (Wheel): a driven wheel rolling without slipping (thesis 3.2.5, Fig 3.37).

References and tolerances (all analytic; nothing is taken from our own output):

* constant torque tau, mass M on the axle, from rest: v = a t with
  a = tau r_v / (I_w + (m_w + M) r_v^2), 1e-9 relative; omega = v / r_v, 1e-12;
* a ramp velocity source on the drive: the drive torque is
  (I_w + (m_w + M) r_v^2) alpha, 1e-9 relative;
* a viscous drag R on the axle: v = v_inf (1 - exp(-t/T)), v_inf = tau / (R r_v),
  T = (I_w + (m_w + M) r_v^2) / (R r_v^2), 1e-8 relative to v_inf;
* driven by a DCMotor: the steady speed Km U / (Ra (Bm + R r_v^2 / kr^2) + Km^2) / kr * r_v
  (torque balance at the motor), 1e-6 relative after 20 slowest time constants of the
  linearisation (e^-20 = 2e-9); its real mechanical pole matches the hand-derived
  -b_eq / J_eq (damping and inertia referred to the rotor) to 10 %;
* `bondgraph check library/wheel.bg` exits 0; an FMU of the torque case (fmpy,
  Co-Simulation) agrees with simulate to 1e-6 relative.
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bondgraph import SolverOptions, compile_model
from bondgraph.lang import load_model_text
from bondgraph.simulate import simulate

ROOT = Path(__file__).resolve().parents[1]
LIBRARY = ROOT / "library"
TIGHT = SolverOptions("LSODA", 1e-11, 1e-13)

# the Wheel defaults: the platform table library/data/robot.json (chosen values, see its notes)
_PLATFORM = json.loads((LIBRARY / "data" / "robot.json").read_text())["platform"]
R_V, M_W, I_W = (float(_PLATFORM[k]) for k in ("r_v", "m_w", "I_w"))
# the DCMotor defaults (library/dc_motor.bg)
RA, KM, BM, KR = 1.2, 0.05, 1e-6, 100.0


def wheel_system(body: str, tmp_path: Path, name: str):
    src = f'import "wheel.bg"\nimport "dc_motor.bg"\nmodel {name} {{\n{body}\n}}\n'
    path = tmp_path / f"{name}.bg"
    path.write_text(src)
    return compile_model(load_model_text(src, filename=str(path)))


TORQUE = """
    param tau = 2 N*m "drive torque"
    param M = 20 kg "vehicle mass on the axle"
    Wheel wheel
    Se src = tau
    src -> wheel.drive
    I body = M
    wheel.axle -> body
    output v [m/s] = wheel.v
    output omega [rad/s] = wheel.omega
"""


def test_constant_torque_accelerates_uniformly(tmp_path):
    sys_ = wheel_system(TORQUE, tmp_path, "Torque")
    tau, M = 2.0, 20.0
    a = tau * R_V / (I_W + (M_W + M) * R_V ** 2)
    res = simulate(sys_, 2.0, step=0.01, options=TIGHT, backend="numpy")
    t = res.time
    v_exact = a * t
    assert res["v"][-1] > 1.0  # it really moves
    assert np.max(np.abs(res["v"] - v_exact)) <= 1e-9 * np.max(np.abs(v_exact))
    assert np.max(np.abs(res["omega"] - res["v"] / R_V)) <= 1e-12 * np.max(np.abs(res["omega"]))
    # the wheel angle is the integral of omega: a t^2 / (2 r_v)
    theta = res["wheel.theta"]
    assert np.max(np.abs(theta - a * t ** 2 / (2 * R_V))) <= 1e-9 * np.max(theta)


def test_velocity_source_drive_needs_the_effective_inertia_torque(tmp_path):
    body = """
    param alpha = 3 rad/s^2 "wheel angular acceleration"
    param M = 20 kg
    Wheel wheel
    Sf src = alpha * t
    src -> wheel.drive
    I body = M
    wheel.axle -> body
    output tau [N*m] = effort(src)
    output v [m/s] = wheel.v
    """
    sys_ = wheel_system(body, tmp_path, "Flow")
    alpha, M = 3.0, 20.0
    res = simulate(sys_, 1.0, step=0.05, options=TIGHT, backend="numpy")
    tau = (I_W + (M_W + M) * R_V ** 2) * alpha
    assert np.max(np.abs(res["tau"] - tau)) <= 1e-9 * tau
    assert np.max(np.abs(res["v"] - R_V * alpha * res.time)) <= 1e-12 * R_V * alpha


def test_viscous_drag_first_order_response(tmp_path):
    body = """
    param tau = 2 N*m
    param M = 20 kg
    param Rd = 5 N*s/m "viscous drag on the axle"
    Wheel wheel
    Se src = tau
    src -> wheel.drive
    I body = M
    R drag = Rd
    wheel.axle -> body
    wheel.axle -> drag
    output v [m/s] = wheel.v
    """
    sys_ = wheel_system(body, tmp_path, "Drag")
    tau, M, Rd = 2.0, 20.0, 5.0
    v_inf = tau / (Rd * R_V)
    T = (I_W + (M_W + M) * R_V ** 2) / (Rd * R_V ** 2)
    res = simulate(sys_, 5 * T, step=T / 50, options=TIGHT, backend="numpy")
    v_exact = v_inf * (1 - np.exp(-res.time / T))
    assert np.max(np.abs(res["v"] - v_exact)) <= 1e-8 * v_inf


def test_dc_motor_drive_reaches_the_motor_steady_speed(tmp_path):
    body = """
    input U [V] = 12 V
    param M = 20 kg
    param Rd = 5 N*s/m
    DCMotor motor(U = U)
    Wheel wheel
    motor.load -> wheel.drive
    I body = M
    R drag = Rd
    wheel.axle -> body
    wheel.axle -> drag
    output v [m/s] = wheel.v
    """
    sys_ = wheel_system(body, tmp_path, "Motor")
    U, M, Rd = 12.0, 20.0, 5.0
    b_load = Rd * R_V ** 2  # the drag seen at the wheel shaft [N*m*s/rad]
    w_m = KM * U / (RA * (BM + b_load / KR ** 2) + KM ** 2)
    v_ss = w_m / KR * R_V
    A = sys_.linearize(backend="numpy")[0]
    lam = np.linalg.eigvals(A)
    assert np.sum(np.abs(lam) < 1e-9 * np.max(np.abs(lam))) == 1  # the wheel angle: a pure integrator
    slow = np.min(np.abs(lam.real[np.abs(lam) >= 1e-9 * np.max(np.abs(lam))]))
    T = 1.0 / slow
    # hand estimate of the mechanical pole: inertia and damping referred to the rotor
    # (the slowest decay is the lightly damped shaft-spring pair, Re = -42 s^-1, not this pole)
    J_eq = 1.2e-5 + (I_W + (M_W + M) * R_V ** 2) / KR ** 2
    b_eq = BM + b_load / KR ** 2 + KM ** 2 / RA
    real = lam[np.abs(lam.imag) < 1e-9 * np.max(np.abs(lam))].real
    assert np.min(np.abs(real + b_eq / J_eq)) < 0.1 * b_eq / J_eq
    assert T >= J_eq / b_eq * 0.9
    res = simulate(sys_, 20 * T, inputs={"U": U}, options=SolverOptions("LSODA", 1e-10, 1e-13), backend="numpy")
    assert abs(res["v"][-1] - v_ss) <= 1e-6 * v_ss


def test_check_cli_loads_the_library_file():
    proc = subprocess.run([sys.executable, "-m", "bondgraph", "check", str(LIBRARY / "wheel.bg")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "Wheel" in proc.stdout


def test_fmu_of_the_torque_case_matches_simulate(tmp_path):
    fmpy = pytest.importorskip("fmpy")
    from bondgraph.export import export_fmu

    sys_ = wheel_system(TORQUE, tmp_path, "TorqueFMU")
    path = export_fmu(sys_, tmp_path / "wheel.fmu", fmi_type="CoSimulation")
    ref = simulate(sys_, 1.0, step=0.01, options=TIGHT, backend="numpy")
    res = fmpy.simulate_fmu(str(path), fmi_type="CoSimulation", stop_time=1.0, output_interval=0.01,
                            output=["v", "omega"], start_values={"_rtol": 1e-10, "_atol": 1e-12})
    for name in ("v", "omega"):
        got = np.interp(ref.time, res["time"], res[name])
        assert np.max(np.abs(got - ref[name])) <= 1e-6 * np.max(np.abs(ref[name]))


def test_defaults_come_from_the_platform_table_and_stay_tunable(tmp_path):
    # the wheel's parameters are read from robot.json (platform.*), and a parameter given per
    # instance or at compile time still overrides them
    sys_ = wheel_system(TORQUE, tmp_path, "Defaults")
    values = {name: v for name, _, v, _ in sys_.parameters}
    assert values["wheel.r_v"] == R_V and values["wheel.m_w"] == M_W and values["wheel.I_w"] == I_W
    assert (R_V, M_W) == (0.1, 2.0) and abs(I_W - M_W * R_V ** 2 / 2) <= 1e-15   # the table's notes
    body = TORQUE.replace("Wheel wheel", "Wheel wheel(r_v = 0.2, I_w = 0.04)")
    sys2 = wheel_system(body, tmp_path, "Override")
    res = simulate(sys2, 1.0, step=0.5, options=TIGHT, backend="numpy")
    a = 2.0 * 0.2 / (0.04 + (M_W + 20.0) * 0.2 ** 2)
    assert abs(res["v"][-1] - a) <= 1e-9 * a
