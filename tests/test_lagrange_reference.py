"""Tests of the independent Lagrange/MDH reference model (bondgraph.reference).

Every expected value is independent of the code under test: analytic
formulas, a textbook closed form, or a recursive Newton–Euler algorithm
written below from scratch (its own MDH transform as a product of elementary
matrices, body-frame recursion after Craig, "Introduction to Robotics", ch. 6).
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from bondgraph.errors import ElaborationError
from bondgraph.reference import FINGER_JSON, LagrangeModel, finger_model, random_chain

G0 = 9.81


# --------------------------------------------------------------------------
# independent recursive Newton–Euler (trees, base transform, full inertia)
# --------------------------------------------------------------------------
def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _tx(x: float) -> np.ndarray:
    t = np.eye(4)
    t[0, 3] = x
    return t


def _tz(z: float) -> np.ndarray:
    t = np.eye(4)
    t[2, 3] = z
    return t


def rnea(data: dict, q, qd, qdd) -> np.ndarray:
    """Joint torques by recursive Newton–Euler, straight from the model dict."""
    joints = data["joints"]
    n = len(joints)
    parents = [j.get("parent", i - 1) for i, j in enumerate(joints)]
    base = np.asarray(data.get("base_transform", np.eye(4)), dtype=float)
    g_world = np.asarray(data.get("gravity", [0, 0, -G0]), dtype=float)
    z = np.array([0.0, 0.0, 1.0])
    # base frame 0: at rest, accelerating upwards by -g (gravity trick)
    w0, wd0, vd0 = np.zeros(3), np.zeros(3), -base[:3, :3].T @ g_world
    R, P = [], []
    w, wd, vd = [None] * n, [None] * n, [None] * n
    F, N = [None] * n, [None] * n
    for i, j in enumerate(joints):
        T = (_rx(j["alpha"]) @ _tx(j["a"]) @ _rz(q[i] + j.get("theta_offset", 0.0))
             @ _tz(j.get("d", 0.0)))
        Rpi, Ppi = T[:3, :3], T[:3, 3]  # frame i in its parent frame
        R.append(Rpi)
        P.append(Ppi)
        p = parents[i]
        wp, wdp, vdp = (w0, wd0, vd0) if p < 0 else (w[p], wd[p], vd[p])
        w[i] = Rpi.T @ wp + qd[i] * z
        wd[i] = Rpi.T @ wdp + np.cross(Rpi.T @ wp, qd[i] * z) + qdd[i] * z
        vd[i] = Rpi.T @ (np.cross(wdp, Ppi) + np.cross(wp, np.cross(wp, Ppi)) + vdp)
        c = np.asarray(j["com"], dtype=float)
        inertia = np.asarray(j["inertia"], dtype=float)
        vdc = np.cross(wd[i], c) + np.cross(w[i], np.cross(w[i], c)) + vd[i]
        F[i] = j["mass"] * vdc
        N[i] = inertia @ wd[i] + np.cross(w[i], inertia @ w[i])
    f = [F[i].copy() for i in range(n)]
    nn = [N[i] + np.cross(np.asarray(joints[i]["com"], float), F[i]) for i in range(n)]
    tau = np.zeros(n)
    for i in reversed(range(n)):
        tau[i] = nn[i] @ z
        p = parents[i]
        if p >= 0:  # push the force/moment of child i onto its parent
            f[p] = f[p] + R[i] @ f[i]
            nn[p] = nn[p] + R[i] @ nn[i] + np.cross(P[i], R[i] @ f[i])
    return tau


# --------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------
def pendulum_dict(m: float, l: float, izz: float) -> dict:
    """One revolute joint about z_0, gravity along -y_0; q = 0 hangs down."""
    return {
        "name": "pendulum",
        "gravity": [0.0, -G0, 0.0],
        "joints": [{"alpha": 0.0, "a": 0.0, "d": 0.0, "theta_offset": -math.pi / 2,
                    "mass": m, "com": [l, 0.0, 0.0],
                    "inertia": [[0.3 * izz, 0, 0], [0, 0.7 * izz, 0], [0, 0, izz]]}],
    }


def double_pendulum_dict(m1, m2, l1, lc1, lc2, i1, i2) -> dict:
    """Planar double pendulum: parallel z axes, gravity along -y_0."""
    return {
        "name": "double_pendulum",
        "gravity": [0.0, -G0, 0.0],
        "joints": [
            {"alpha": 0.0, "a": 0.0, "d": 0.0, "mass": m1, "com": [lc1, 0, 0],
             "inertia": [[0.2 * i1, 0, 0], [0, 0.9 * i1, 0], [0, 0, i1]]},
            {"alpha": 0.0, "a": l1, "d": 0.0, "mass": m2, "com": [lc2, 0, 0],
             "inertia": [[0.2 * i2, 0, 0], [0, 0.9 * i2, 0], [0, 0, i2]]},
        ],
    }


def rand_state(n: int, seed: int):
    rng = np.random.default_rng(1000 + seed)
    return rng.uniform(-np.pi, np.pi, n), rng.uniform(-2, 2, n), rng.uniform(-5, 5, n)


# --------------------------------------------------------------------------
# single pendulum
# --------------------------------------------------------------------------
def test_single_pendulum_mass_and_gravity():
    # Expected: M = m l^2 + Izz, G = m g l sin(q) (q measured from hanging down).
    # Tolerance: 1e-12 relative (pure rounding).
    m, l, izz = 1.3, 0.4, 0.02
    model = LagrangeModel.from_dict(pendulum_dict(m, l, izz))
    for q in np.linspace(-3, 3, 13):
        assert model.mass_matrix([q])[0, 0] == pytest.approx(m * l**2 + izz, rel=1e-12)
        assert model.gravity([q])[0] == pytest.approx(m * G0 * l * math.sin(q),
                                                      rel=1e-12, abs=1e-12)
        assert model.coriolis([q], [1.7])[0] == pytest.approx(0.0, abs=1e-12)


def test_single_pendulum_small_oscillation_period():
    # Expected: T = 2 pi sqrt(I_pivot / (m g l)), I_pivot = Izz + m l^2.
    # With amplitude 1e-3 rad the finite-amplitude correction is
    # theta0^2/16 ~ 6e-8, so a 1e-6 relative tolerance is meaningful.
    m, l, izz = 0.8, 0.25, 0.01
    model = LagrangeModel.from_dict(pendulum_dict(m, l, izz))
    period = 2 * math.pi * math.sqrt((izz + m * l**2) / (m * G0 * l))

    def crossing(t, y):  # upward zero crossings of q
        return y[0]
    crossing.direction = 1.0

    res = model.simulate((0.0, 3.2 * period), [1e-3], [0.0], rtol=1e-12, atol=1e-15,
                         solver_options={"events": crossing})
    times = res.solution.t_events[0]
    assert len(times) >= 3
    measured = np.diff(times).mean()
    assert measured == pytest.approx(period, rel=1e-6)


# --------------------------------------------------------------------------
# double pendulum vs textbook closed form (Spong, Hutchinson & Vidyasagar 7.4)
# --------------------------------------------------------------------------
def test_double_pendulum_closed_form():
    # Tolerance: 1e-12 relative on M, C qd and G.
    m1, m2, l1, lc1, lc2, i1, i2 = 1.1, 0.7, 0.5, 0.22, 0.31, 0.03, 0.015
    model = LagrangeModel.from_dict(double_pendulum_dict(m1, m2, l1, lc1, lc2, i1, i2))
    rng = np.random.default_rng(3)
    for _ in range(10):
        q = rng.uniform(-np.pi, np.pi, 2)
        qd = rng.uniform(-3, 3, 2)
        c2 = math.cos(q[1])
        m11 = m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * c2) + i1 + i2
        m12 = m2 * (lc2**2 + l1 * lc2 * c2) + i2
        m22 = m2 * lc2**2 + i2
        expected_m = np.array([[m11, m12], [m12, m22]])
        h = -m2 * l1 * lc2 * math.sin(q[1])
        expected_cqd = np.array([h * qd[1] ** 2 + 2 * h * qd[0] * qd[1], -h * qd[0] ** 2])
        # angles from +x_0, gravity along -y_0
        expected_g = np.array([
            (m1 * lc1 + m2 * l1) * G0 * math.cos(q[0]) + m2 * lc2 * G0 * math.cos(q.sum()),
            m2 * lc2 * G0 * math.cos(q.sum()),
        ])
        np.testing.assert_allclose(model.mass_matrix(q), expected_m, rtol=1e-12)
        np.testing.assert_allclose(model.coriolis(q, qd), expected_cqd, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(model.gravity(q), expected_g, rtol=1e-12, atol=1e-12)


# --------------------------------------------------------------------------
# inverse dynamics vs recursive Newton–Euler
# --------------------------------------------------------------------------
CASES = [(n, seed, tree, base) for n, seed, tree, base in [
    (1, 0, False, False), (2, 1, False, True), (3, 2, False, False), (5, 3, False, True),
    (6, 4, False, False), (4, 5, True, False), (6, 6, True, True), (7, 7, True, True),
]]


@pytest.mark.parametrize("n, seed, tree, base", CASES)
def test_inverse_dynamics_matches_rnea(n, seed, tree, base):
    # Tolerance: 1e-10 relative to the largest torque magnitude.
    data = random_chain(n, seed, tree=tree, base_transform=base)
    model = LagrangeModel.from_dict(data)
    for k in range(3):
        q, qd, qdd = rand_state(n, 10 * seed + k)
        tau = model.inverse_dynamics(q, qd, qdd)
        expected = rnea(data, q, qd, qdd)
        scale = np.abs(expected).max()
        np.testing.assert_allclose(tau, expected, rtol=0, atol=1e-10 * scale)


def test_trees_really_branch():
    # The tree cases above must include real branches (a parent with two children).
    for n, seed, tree, base in CASES:
        if tree:
            parents = [j["parent"] for j in random_chain(n, seed, tree=True)["joints"]]
            assert len(set(parents)) < len(parents)


@pytest.mark.parametrize("seed", [11, 12])
def test_forward_dynamics_inverts_inverse_dynamics(seed):
    # Tolerance: 1e-9 relative; M is well conditioned for these random chains.
    data = random_chain(4, seed, tree=True, base_transform=True)
    model = LagrangeModel.from_dict(data)
    q, qd, qdd = rand_state(4, seed)
    tau = rnea(data, q, qd, qdd)
    np.testing.assert_allclose(model.forward_dynamics(q, qd, tau), qdd, rtol=1e-9, atol=1e-9)


def test_random_chain_properties():
    # The random models must exercise what the cross-check needs.
    data = random_chain(5, 42)
    assert data == random_chain(5, 42)  # reproducible
    for j in data["joints"]:
        inertia = np.array(j["inertia"])
        assert -np.pi <= j["alpha"] <= np.pi
        assert 0.02 <= j["a"] <= 0.3 and -0.1 <= j["d"] <= 0.1
        assert np.abs(inertia - np.diag(np.diag(inertia))).max() > 1e-6  # full tensor
        assert np.all(np.linalg.eigvalsh(inertia) > 0)
        assert abs(j["com"][1]) >= 0.01 and abs(j["com"][2]) >= 0.01  # off the x axis
    json.dumps(data)  # plain JSON data


# --------------------------------------------------------------------------
# structural properties
# --------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [20, 21, 22])
def test_mass_matrix_spd_and_skew_symmetry(seed):
    # M = M^T to 1e-14 relative, eigenvalues > 0; N = dM/dt - 2C satisfies
    # N + N^T = 0 to 1e-10 relative.  dM/dt is checked independently against
    # a central finite difference of M along the path q + t qd (1e-6 relative).
    data = random_chain(5, seed, tree=(seed % 2 == 1), base_transform=True)
    model = LagrangeModel.from_dict(data)
    q, qd, _ = rand_state(5, seed)
    m = model.mass_matrix(q)
    np.testing.assert_allclose(m, m.T, rtol=0, atol=1e-14 * np.abs(m).max())
    assert np.linalg.eigvalsh(m).min() > 0
    mdot = model.mass_matrix_rate(q, qd)
    h = 1e-6
    mdot_fd = (model.mass_matrix(q + h * qd) - model.mass_matrix(q - h * qd)) / (2 * h)
    np.testing.assert_allclose(mdot, mdot_fd, rtol=0, atol=1e-6 * np.abs(mdot).max())
    skew = mdot - 2 * model.coriolis_matrix(q, qd)
    np.testing.assert_allclose(skew + skew.T, 0.0, atol=1e-10 * np.abs(skew).max())


def test_gravity_is_gradient_of_potential():
    # G = dV/dq; compared with a central difference of V (1e-7 relative).
    data = random_chain(4, 30, base_transform=True)
    model = LagrangeModel.from_dict(data)
    q, _, _ = rand_state(4, 30)
    h = 1e-6
    fd = np.array([(model.potential_energy(q + h * e) - model.potential_energy(q - h * e)) / (2 * h)
                   for e in np.eye(4)])
    g = model.gravity(q)
    np.testing.assert_allclose(g, fd, rtol=0, atol=1e-7 * np.abs(g).max())


def test_energy_conservation_free_chain():
    # Free (tau = 0) random 3-link chain under gravity, 2 s, DOP853 with
    # rtol = atol = 1e-13.  Relative drift = max |E(t) - E(0)| divided by the
    # energy scale max(|E(0)|, max kinetic energy); must stay below 1e-8.
    data = random_chain(3, 40)
    model = LagrangeModel.from_dict(data)
    q0, qd0, _ = rand_state(3, 40)
    res = model.simulate((0.0, 2.0), q0, qd0, rtol=1e-13, atol=1e-13,
                         t_eval=np.linspace(0.0, 2.0, 201))
    kinetic = np.array([model.kinetic_energy(q, qd) for q, qd in zip(res.q, res.qd)])
    energy = kinetic + np.array([model.potential_energy(q) for q in res.q])
    scale = max(abs(energy[0]), kinetic.max())
    assert kinetic.max() > 0.1 * scale  # the chain really moves
    assert np.abs(energy - energy[0]).max() / scale < 1e-8
    assert set(res.signals()) == {"time", "q_q1", "q_q2", "q_q3", "qd_q1", "qd_q2", "qd_q3"}


def test_computed_torque_law():
    # (3.106): with the true model, tau makes qdd = qdd_des + kv e_dot + kp e
    # exactly (1e-9); checked through the independent RNEA forward map.
    data = random_chain(3, 50)
    model = LagrangeModel.from_dict(data)
    q, qd, _ = rand_state(3, 50)
    q_des, qd_des, qdd_des = rand_state(3, 51)
    kp, kv = np.array([100.0, 80.0, 60.0]), 20.0
    tau = model.computed_torque(q, qd, q_des, qd_des, qdd_des, kp, kv)
    expected_qdd = qdd_des + kv * (qd_des - qd) + kp * (q_des - q)
    np.testing.assert_allclose(tau, rnea(data, q, qd, expected_qdd), rtol=1e-9,
                               atol=1e-9 * np.abs(tau).max())


def test_bad_model_reports_every_problem():
    data = random_chain(3, 60)
    data["joints"][0]["mass"] = -1.0
    data["joints"][1]["inertia"] = [[1, 2, 0], [0, 1, 0], [0, 0, 1]]
    data["joints"][2]["parent"] = 5
    with pytest.raises(ElaborationError) as info:
        LagrangeModel.from_dict(data)
    assert len(info.value.diagnostics) >= 1
    data["joints"][2]["parent"] = 1
    with pytest.raises(ElaborationError) as info:
        LagrangeModel.from_dict(data)
    assert len(info.value.diagnostics) == 2  # mass and inertia, reported together


# --------------------------------------------------------------------------
# the finger parameter source
# --------------------------------------------------------------------------
def test_finger_json_is_si_and_complete():
    data = json.loads(Path(FINGER_JSON).read_text(encoding="utf-8"))
    assert len(data["joints"]) == 4
    # Table 2.7 masses 0.0024 + 0.005 + 0.005 + 0.01339 kg = 25.79 g; a finger
    # of ~95 mm is plausibly 10-50 g, so the SI total must be in [0.01, 0.05] kg.
    total = sum(j["mass"] for j in data["joints"])
    assert 0.01 < total < 0.05
    assert total == pytest.approx(0.02579, rel=1e-12)
    # Table 2.7 inertias are 0.1-0.7 kg*mm^2 = 1e-7 - 1e-6 kg*m^2.
    for j in data["joints"]:
        eig = np.linalg.eigvalsh(np.array(j["inertia"]))
        assert np.all((eig > 1e-8) & (eig < 1e-5))
        assert 0 < j["com"][0] < 0.03  # COMs 5-20 mm on x_i
    # Table 3.2 lengths in metres
    assert [j["a"] for j in data["joints"][1:]] == pytest.approx([0.021, 0.02853, 0.02716])
    assert data["tip"]["a"] == pytest.approx(0.0185)
    assert np.linalg.norm(data["gravity"]) == pytest.approx(9.81)


def test_finger_kinematics_and_statics():
    # Straight finger (q = 0) points along +z_0: the tip is at the sum of the
    # Table 3.2 lengths, 21.00 + 28.53 + 27.16 + 18.50 mm = 95.19 mm (1e-12 m),
    # and with gravity along -z_0 it is an equilibrium (G = 0 to 1e-15 N m).
    model = finger_model()
    tip = model.tip_pose(np.zeros(4))[:3, 3]
    np.testing.assert_allclose(tip, [0.0, 0.0, 0.09519], atol=1e-12)
    np.testing.assert_allclose(model.gravity(np.zeros(4)), 0.0, atol=1e-15)
    # Flexing joint 2 by 90 deg lays links 2-4 horizontal: the holding torque at
    # joint 2 is g * sum m_k * (lever arm of COM k from joint 2) (1e-12 relative).
    q = np.array([0.0, math.pi / 2, 0.0, 0.0])
    arms = np.array([0.020, 0.02853 + 0.020, 0.02853 + 0.02716 + 0.0075])
    masses = np.array([0.005, 0.005, 0.01339])
    expected = G0 * masses @ arms
    assert abs(model.gravity(q)[1]) == pytest.approx(expected, rel=1e-12)
    # and the Lagrange torques agree with the independent RNEA on the finger
    data = json.loads(Path(FINGER_JSON).read_text(encoding="utf-8"))
    qs, qds, qdds = rand_state(4, 70)
    tau = model.inverse_dynamics(qs, qds, qdds)
    ref = rnea(data, qs, qds, qdds)
    np.testing.assert_allclose(tau, ref, rtol=0, atol=1e-10 * np.abs(ref).max())
