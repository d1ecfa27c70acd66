"""Instance arguments that read the instance's own signals (feedback written inline).

``Motor m(U = kp * (theta_ref - m.angle) - kd * m.omega)`` closes a PD loop
around the motor: each reference becomes a named signal defined once the
instance exists, and the loop goes through the motor's states, so the model
stays an explicit ODE.  Checked against the exact solution of the linear
closed loop, x(t) = A^-1 (e^{At} - I) b for x = [i, omega, theta]
(scipy.linalg.expm), to 1e-7 absolute (solver rtol 1e-10, atol 1e-12).
A loop with no state in between (``U = 1 - m.y`` with ``y = 3 U``) is an
algebraic loop, solved by the equations stage: U = 1/4 exactly.  Errors (a
vector read whole, the instance itself as a value, a name it does not have) are
located at the reference.
"""
from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from bondgraph import compile_model
from bondgraph.errors import ElaborationError
from bondgraph.lang import load_model_text
from bondgraph.simulate import SolverOptions, simulate

R, L, KM, J, B = 2.0, 0.5, 0.1, 0.01, 0.001
KP, KD, REF = 2.0, 1.0, 1.0

MOTOR = """component Motor "armature R, L; torque constant Km; rotor J, B; angle theta" {
    param R = 2 Ohm
    param L = 0.5 H
    param Km = 0.1 N*m/A
    param J = 0.01 kg*m^2
    param B = 0.001 N*m*s
    input U [V] = 0 V
    Se src = U
    1 je : electrical
    R Rr = R
    I Li = L
    GY gy = Km
    1 jm : rotational
    I Jr = J
    R Br = B
    src -> je
    je -> Rr
    je -> Li
    je -> gy -> jm
    jm -> Jr
    jm -> Br
    integrate theta [rad] = flow(jm) init 0
    output omega [rad/s] = flow(jm)
    output angle [rad] = theta
    output w2 = [flow(jm), 2 * flow(jm)]
    output y = 3 * U
}
"""

PD = MOTOR + """
model PDMotor {
    param kp = 2 "V/rad"
    param kd = 1 "V*s/rad"
    param theta_ref = 1 "rad"
    Motor m(U = kp * (theta_ref - m.angle) - kd * m.omega)
    output theta [rad] = m.angle
    output i [A] = flow(m.je)
}
"""


def _exact(t):
    """[i, omega, theta](t) of L i' = U - R i - Km w, J w' = Km i - B w, theta' = w,
    U = kp (ref - theta) - kd w, from rest."""
    A = np.array([[-R / L, -(KM + KD) / L, -KP / L], [KM / J, -B / J, 0.0], [0.0, 1.0, 0.0]])
    b = np.array([KP * REF / L, 0.0, 0.0])
    Ainv_b = np.linalg.solve(A, b)
    return np.array([scipy.linalg.expm(A * tk) @ Ainv_b - Ainv_b for tk in t])


def test_pd_motor_reading_its_own_outputs_matches_the_exact_solution():
    system = compile_model(load_model_text(PD, "pd.bg"))
    assert system.is_explicit
    res = simulate(system, 6.0, step=0.05, options=SolverOptions("DOP853", 1e-10, 1e-12), backend="numpy")
    x = _exact(res.time)
    assert np.max(np.abs(res["i"] - x[:, 0])) < 1e-7
    assert np.max(np.abs(res["m.omega"] - x[:, 1])) < 1e-7
    assert np.max(np.abs(res["theta"] - x[:, 2])) < 1e-7
    assert abs(x[-1, 2] - REF) < 0.05  # it really settles towards the reference (a meaningful loop)


def test_references_in_a_loop_of_instances():
    text = MOTOR + """
model Two {
    for k in 1..2 {
        Motor m[k](U = 2 * (k - m[k].angle) - m[k].omega)
    }
    output th2 = m[2].angle
}
"""
    system = compile_model(load_model_text(text, "two.bg"))
    res = simulate(system, 2.0, step=0.5, options=SolverOptions("DOP853", 1e-10, 1e-12), backend="numpy")
    x = _exact(res.time)  # m[2]: reference 2, a linear loop, so twice the unit-reference response
    assert np.max(np.abs(res["th2"] - 2 * x[:, 2])) < 1e-7
    assert np.max(np.abs(res["m[1].angle"] - x[:, 2])) < 1e-7


def test_nested_members_and_sensors_of_the_instance():
    text = MOTOR + """
component Wrap {
    input V [V] = 0 V
    Motor inner(U = V)
    output a = inner.angle
}
model Nest {
    Wrap w(V = 2 * (1 - w.inner.angle) - flow(w.inner.jm))
    output th = w.a
}
"""
    system = compile_model(load_model_text(text, "nest.bg"))
    res = simulate(system, 2.0, step=0.5, options=SolverOptions("DOP853", 1e-10, 1e-12), backend="numpy")
    assert np.max(np.abs(res["th"] - _exact(res.time)[:, 2])) < 1e-7


def test_an_algebraic_self_reference_is_solved_by_the_equations_stage():
    text = MOTOR + "\nmodel Alg {\n    Motor m(U = 1 - m.y)\n    output u = m.y / 3\n}\n"
    system = compile_model(load_model_text(text, "alg.bg"))
    assert system.blocks, "U = 1 - 3 U is an algebraic loop"
    res = simulate(system, 0.1, step=0.05, backend="numpy")
    assert np.max(np.abs(res["u"] - 0.25)) < 1e-12   # U = 1 / (1 + 3)


@pytest.mark.parametrize("arg, where, message", [
    ("m.w2", "m.w2", "'m.w2' is a 2x1 vector; an argument of 'm' can read one entry of its own signals"),
    ("m", "m)", "'m' is the instance being declared, not a value"),
    ("m.omegaa", "m.omegaa", "'m' has no member 'omegaa' (did you mean 'omega'?)"),
])
def test_self_reference_errors_are_located(arg, where, message):
    text = MOTOR + f"\nmodel Bad {{\n    Motor m(U = {arg})\n}}\n"
    with pytest.raises(ElaborationError) as e:
        load_model_text(text, "bad.bg")
    line = len(MOTOR.splitlines()) + 3
    col = text.splitlines()[line - 1].index(where) + 1
    assert str(e.value).startswith(f"bad.bg:{line}:{col}: error: {message}"), str(e.value)


def test_cli_on_a_file_outside_the_clone(tmp_path, capsys, monkeypatch):
    from bondgraph.cli import main

    monkeypatch.chdir(tmp_path)
    (tmp_path / "pd.bg").write_text(PD)
    assert main(["-q", "check", "pd.bg"]) == 0
    out = capsys.readouterr().out
    assert "form: explicit ODE" in out and "algebraic loops: none" in out
    (tmp_path / "bad.bg").write_text(PD.replace("kd * m.omega", "kd * m.w2"))
    assert main(["-q", "check", "bad.bg"]) == 1
    err = capsys.readouterr().err
    line = len(MOTOR.splitlines()) + 6
    col = PD.splitlines()[line - 1].index("m.omega") + 1
    assert err.startswith(f"bad.bg:{line}:{col}: error: 'm.w2' is a 2x1 vector") and "Traceback" not in err
