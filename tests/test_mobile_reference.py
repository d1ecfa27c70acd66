"""Checks of the mobile-manipulator reference (bondgraph/reference/mobile.py).

Expected values come from independent routes, each with its tolerance:

* the fixed-base robot (platform=False) against ``LagrangeModel`` of the
  upper-body table (per-body Jacobians + Christoffel symbols): M, C q' + F, F
  and q'' at 50 random states, 1e-12 relative;
* M(q) and F(q) of the 18- and 56-DOF robots against this file's own
  kinematics: world poses composed here from the raw tables (Trans Rz(phi), the
  mounts, eq. (3.4)), numerically differentiated (central differences,
  h = 1e-6): 1e-7 relative;
* the finger and head blocks of M against ``LagrangeModel`` of finger.json /
  the head table placed at the mount pose composed here: 1e-12 relative;
* Property 3.1 (M_bar symmetric to 1e-14, positive definite) and Property 3.2
  (M_bar' - 2 C_bar skew-symmetric, M_bar' by central differences along
  q' = S zeta: 1e-6 of |M_bar'|), and that dropping S^T M S' breaks it;
* lambda and q'' of the unreduced KKT system against the reduction: 1e-9;
* massless upper body: the platform block equals ``reference.platform``
  (1e-12); arms at 1e-9 of their masses: wheel accelerations equal it to 1e-6;
* energy: the power balance dE/dt = zeta . tau pointwise (central differences,
  1e-6) and conservation over a 0.3 s zero-torque run (1e-8 relative);
* inverse o forward = identity (1e-10), computed torque (3.106) = inverse
  dynamics of the commanded acceleration (1e-12).
"""
from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from bondgraph.errors import ElaborationError
from bondgraph.reference import LagrangeModel, MDHJoint, joint_frames
from bondgraph.reference.mdh import mdh_transform, mount_transform
from bondgraph.reference.mobile import FINGER_LETTERS, MobileManipulator
from bondgraph.reference.platform import ROBOT_JSON, Platform, PlatformParams

DATA = ROBOT_JSON.parent
ROBOT = json.loads(ROBOT_JSON.read_text())
HAND = json.loads((DATA / "hand.json").read_text())
FINGER = json.loads((DATA / "finger.json").read_text())


@pytest.fixture(scope="module")
def mobile():
    return MobileManipulator.from_robot()


@pytest.fixture(scope="module")
def full():
    return MobileManipulator.from_robot(hands=True, head=True)


def random_state(model, rng, *, speed=2.0, torque=20.0):
    p, m = model.n_coordinates, model.n_velocities
    q = rng.uniform(-np.pi, np.pi, p)
    if model.platform is not None:
        q[:2] = rng.uniform(-2.0, 2.0, 2)
    return q, rng.uniform(-speed, speed, m), rng.uniform(-torque, torque, m)


def rel(a, b):
    return np.max(np.abs(np.asarray(a) - np.asarray(b))) / max(np.max(np.abs(b)), 1e-300)


# --------------------------------------------------------------- the interface
def test_names_and_sizes(mobile, full):
    arm = [f"{s}{k}" for s in "rl" for k in range(1, 8)]
    body = ["w1", "w2"] + arm
    assert mobile.coordinate_names == ["x_c", "y_c", "phi", "theta_r", "theta_l"] + [f"q_{j}" for j in body]
    assert mobile.velocity_names == ["omega_r", "omega_l"] + [f"w_{j}" for j in body]
    assert mobile.input_names == ["tau_wheel_r", "tau_wheel_l"] + [f"tau_{j}" for j in body]
    assert (mobile.n_coordinates, mobile.n_velocities) == (21, 18)
    fixed = MobileManipulator.from_robot(platform=False)
    assert (fixed.n_coordinates, fixed.n_velocities) == (16, 16)
    assert fixed.input_names == [f"tau_{j}" for j in body]
    hands = MobileManipulator.from_robot(hands=True)
    assert hands.n_velocities == 50
    assert (full.n_coordinates, full.n_velocities) == (59, 56)
    fingers = [f"{h}h_{f}{k}" for h in "rl" for f in FINGER_LETTERS[:4] for k in range(1, 5)]
    head = ["n1", "n2", "er1", "er2", "el1", "el2"]
    assert full.input_names[18:] == [f"tau_{j}" for j in fingers + head]
    assert "tau_rh_l1" not in full.input_names  # the little finger has no input


def test_platform_params_come_from_the_table():
    table = ROBOT["platform"]
    p = PlatformParams.from_robot()
    assert (p.m_c, p.m_w, p.I_w, p.r_v, p.b_v, p.d) == (table["m_c"], table["m_w"], table["I_w"],
                                                         table["r_v"], table["b_v"], table["com"][0])
    assert p.I_c == table["I_c"][2][2]
    assert PlatformParams() == p
    assert PlatformParams.from_robot(d=0.15).d == 0.15


# -------------------------------------------------------- independent kinematics
def _rz(phi):
    c, s = np.cos(phi), np.sin(phi)
    g = np.eye(4)
    g[:2, :2] = [[c, -s], [s, c]]
    return g


def _ry(a):
    c, s = np.cos(a), np.sin(a)
    g = np.eye(4)
    g[0, 0], g[0, 2], g[2, 0], g[2, 2] = c, s, -s, c
    return g


def _trans(p):
    g = np.eye(4)
    g[:3, 3] = p
    return g


def _mdh(row, q):
    """Eq. (3.4) written out: Rx(alpha) Tx(a) Rz(q + offset) Tz(d)."""
    al, a, d, th = row["alpha"], row["a"], row["d"], q + row["theta_offset"]
    rx = np.eye(4)
    rx[1:3, 1:3] = [[np.cos(al), -np.sin(al)], [np.sin(al), np.cos(al)]]
    return rx @ _trans([a, 0, 0]) @ _rz(th) @ _trans([0, 0, d])


def _mount(m):
    g = np.eye(4)
    g[:3, :3] = m["R"]
    g[:3, 3] = m["p"]
    return g


def _bodies(q, *, hands, head):
    """[(pose, mass, com, inertia)] of every body, composed from the raw tables."""
    names = ["w1", "w2"] + [f"{s}{k}" for s in "rl" for k in range(1, 8)]
    plat = ROBOT["platform"]
    base = _trans([q[0], q[1], 0.0]) @ _rz(q[2])
    out = [(base, plat["m_c"], np.array(plat["com"]), np.diag([0, 0, plat["I_c"][2][2]]))]
    for side, th in ((-1, q[3]), (1, q[4])):  # wheels: spin about y_B, point mass on the axle
        out.append((base @ _trans([0, side * plat["b_v"] / 2, 0]) @ _ry(th), plat["m_w"], np.zeros(3),
                    np.diag([0.0, plat["I_w"], 0.0])))
    qb = dict(zip(names, q[5:21]))
    frames = {}
    for row in ROBOT["upper_body"]["joints"]:
        parent = base @ _mount(plat["waist_mount"]) if row["parent"] < 0 else \
            frames[ROBOT["upper_body"]["joints"][row["parent"]]["name"]]
        frames[row["name"]] = parent @ _mdh(row, qb[row["name"][2:]])
        out.append((frames[row["name"]], row["mass"], np.array(row["com"]), np.array(row["inertia"])))
    k = 21
    if hands:
        for side in ("right", "left"):
            hm = ROBOT["hand_mounts"][side]
            palm = frames[hm["body"]] @ _mount(hm)
            ring = None
            for fdef, letter in zip(HAND["fingers"], FINGER_LETTERS):
                if letter == "l":
                    angles = ring
                else:
                    angles = q[k:k + 4]
                    k += 4
                if letter == "r":
                    ring = angles
                g = palm @ _mount(fdef)
                for row, a in zip(FINGER["joints"], angles):
                    g = g @ _mdh(row, a)
                    out.append((g, row["mass"], np.array(row["com"]), np.array(row["inertia"])))
    if head:
        nm = ROBOT["neck_mount"]
        hf = {}
        for i, row in enumerate(ROBOT["head"]["joints"]):
            parent = frames[nm["body"]] @ _mount(nm) if row["parent"] < 0 else hf[row["parent"]]
            hf[i] = parent @ _mdh(row, q[k])
            k += 1
            out.append((hf[i], row["mass"], np.array(row["com"]), np.array(row["inertia"])))
    return out


def _numeric_m_and_f(q, *, hands=False, head=False, h=1e-6):
    """M = sum m Jv^T Jv + Jw^T I Jw and F = dV/dq from central differences of the poses."""
    p = len(q)
    ref = _bodies(q, hands=hands, head=head)
    g0 = np.array(ROBOT["gravity"])
    jv = np.zeros((len(ref), 3, p))
    jw = np.zeros((len(ref), 3, p))
    f = np.zeros(p)
    for k in range(p):
        e = np.zeros(p)
        e[k] = h
        plus, minus = _bodies(q + e, hands=hands, head=head), _bodies(q - e, hands=hands, head=head)
        for b, ((gp, m, c, _), (gm, *_), (g, *_)) in enumerate(zip(plus, minus, ref)):
            cp, cm = (gp @ np.append(c, 1))[:3], (gm @ np.append(c, 1))[:3]
            jv[b, :, k] = (cp - cm) / (2 * h)
            wx = (gp[:3, :3] - gm[:3, :3]) / (2 * h) @ g[:3, :3].T
            jw[b, :, k] = wx[2, 1], wx[0, 2], wx[1, 0]
            f[k] -= m * g0 @ (cp - cm) / (2 * h)
    m_num = np.zeros((p, p))
    for b, (g, m, _, inertia) in enumerate(ref):
        iw = g[:3, :3] @ inertia @ g[:3, :3].T
        m_num += m * jv[b].T @ jv[b] + jw[b].T @ iw @ jw[b]
    return m_num, f


@pytest.mark.parametrize("hands_head", [False, True], ids=["18 DOF", "56 DOF"])
def test_mass_matrix_and_gravity_against_composed_poses(mobile, full, hands_head):
    model = full if hands_head else mobile
    rng = np.random.default_rng(3)
    for _ in range(2 if hands_head else 4):
        q, _, _ = random_state(model, rng)
        m_num, f_num = _numeric_m_and_f(q, hands=hands_head, head=hands_head)
        assert rel(model.mass_matrix(q), m_num) < 1e-7
        assert rel(model.gravity(q), f_num) < 1e-7


def test_fixed_base_equals_lagrange_model_of_the_upper_body():
    fixed = MobileManipulator.from_robot(platform=False)
    ref = LagrangeModel.from_dict(ROBOT["upper_body"])
    rng = np.random.default_rng(4)
    for _ in range(10):
        q, qd, tau = random_state(fixed, rng)
        assert rel(fixed.mass_matrix(q), ref.mass_matrix(q)) < 1e-12
        assert rel(fixed.reduced_mass_matrix(q), ref.mass_matrix(q)) < 1e-12
        assert rel(fixed.gravity(q), ref.gravity(q)) < 1e-12
        assert rel(fixed.bias(q, qd), ref.coriolis(q, qd) + ref.gravity(q)) < 1e-12
        assert rel(fixed.forward_dynamics(q, qd, tau), ref.forward_dynamics(q, qd, tau)) < 1e-12
        assert rel(fixed.coriolis_matrix(q, qd), ref.coriolis_matrix(q, qd)) < 1e-12


def test_finger_and_head_blocks_equal_lagrange_models_at_their_mounts(full):
    """With all other rates zero, a finger's (or the head's) block of M is that chain's own M
    at its base pose; the ring block also carries the little finger (coupled joint by joint)."""
    rng = np.random.default_rng(5)
    q, _, _ = random_state(full, rng)
    m_full = full.mass_matrix(q)
    bodies = _bodies(q, hands=False, head=False)
    wrist = {"q_r7": bodies[3 + 8][0], "q_l7": bodies[3 + 15][0], "q_w2": bodies[3 + 1][0]}
    k = 21
    for side in ("right", "left"):
        hm = ROBOT["hand_mounts"][side]
        palm = wrist[hm["body"]] @ _mount(hm)
        blocks = {}
        for fdef, letter in zip(HAND["fingers"], FINGER_LETTERS):
            chain = LagrangeModel.from_dict(dict(FINGER, base_transform=(palm @ _mount(fdef)).tolist()))
            angles = q[k:k + 4] if letter != "l" else blocks["r"][0]
            blocks[letter] = (angles, chain.mass_matrix(angles))
            if letter != "l":
                k += 4
        k -= 16
        for letter in FINGER_LETTERS[:4]:
            expect = blocks[letter][1] + (blocks["l"][1] if letter == "r" else 0.0)
            assert rel(m_full[k:k + 4, k:k + 4], expect) < 1e-12, (side, letter)
            k += 4
    nm = ROBOT["neck_mount"]
    head = LagrangeModel.from_dict(dict(ROBOT["head"], base_transform=(wrist["q_w2"] @ _mount(nm)).tolist()))
    assert rel(m_full[k:, k:], head.mass_matrix(q[k:])) < 1e-12


# --------------------------------------------------------------- Properties 3.1, 3.2
@pytest.mark.parametrize("which", ["18 DOF", "56 DOF"])
def test_property_3_1_reduced_mass_matrix_is_spd(mobile, full, which):
    model = mobile if which == "18 DOF" else full
    rng = np.random.default_rng(6)
    for _ in range(30 if which == "18 DOF" else 5):
        q, _, _ = random_state(model, rng)
        mb = model.reduced_mass_matrix(q)
        assert np.max(np.abs(mb - mb.T)) <= 1e-14 * np.max(np.abs(mb))
        assert np.linalg.eigvalsh(0.5 * (mb + mb.T)).min() > 0
        np.linalg.cholesky(mb)


def test_property_3_2_skew_symmetry(mobile):
    rng = np.random.default_rng(7)
    h = 1e-6
    for _ in range(10):
        q, zeta, _ = random_state(mobile, rng)
        qd = mobile.qdot(q, zeta)
        mb_dot = (mobile.reduced_mass_matrix(q + h * qd) - mobile.reduced_mass_matrix(q - h * qd)) / (2 * h)
        cb = mobile.reduced_coriolis_matrix(q, zeta)
        n = mb_dot - 2 * cb
        scale = np.max(np.abs(mb_dot))
        assert np.max(np.abs(n + n.T)) <= 1e-6 * scale
        # C_bar zeta is the reduced bias without gravity
        assert rel(cb @ zeta + mobile.reduced_gravity(q), mobile.reduced_bias(q, zeta)) < 1e-10
        # the check has teeth: without S^T M S' the matrix is not skew
        s = mobile.S(q)
        bad = mb_dot - 2 * s.T @ mobile.coriolis_matrix(q, qd) @ s
        assert np.max(np.abs(bad + bad.T)) > 1e-3 * scale


# ------------------------------------------------------------- KKT vs reduction
def test_kkt_system_equals_the_reduction(mobile):
    rng = np.random.default_rng(8)
    for _ in range(100):
        q, zeta, tau = random_state(mobile, rng)
        qd = mobile.qdot(q, zeta)
        assert np.max(np.abs(mobile.A(q) @ qd)) < 1e-14 * max(1.0, np.max(np.abs(qd)))
        qdd, lam = mobile.kkt_forward(q, qd, tau)
        zd = mobile.forward_dynamics(q, zeta, tau)
        qdd_red = mobile.S(q) @ zd + mobile.S_dot(q, zeta) @ zeta
        assert rel(qdd, qdd_red) < 1e-9
        assert rel(lam, mobile.constraint_force(q, zeta, tau)) < 1e-9
        # the constraint holds at the acceleration level
        assert np.max(np.abs(mobile.A(q) @ qdd + mobile.A_dot(q, qd) @ qd)) < 1e-9 * np.max(np.abs(qdd))


# -------------------------------------------------- the platform alone (arm masses -> 0)
def _scaled_robot(scale, *, com=None):
    robot = copy.deepcopy(ROBOT)
    for row in robot["upper_body"]["joints"]:
        row["mass"] *= scale
        row["inertia"] = (np.asarray(row["inertia"]) * scale).tolist()
    if com is not None:
        robot["platform"]["com"] = com
    return robot


@pytest.mark.parametrize("d", [0.0, 0.15], ids=["com on the axle", "com 0.15 m ahead"])
def test_massless_upper_body_gives_the_platform_reference(d):
    model = MobileManipulator.from_dict(_scaled_robot(0.0, com=[d, 0.0, 0.0]))
    plat = Platform(PlatformParams.from_robot(d=d))
    rng = np.random.default_rng(9)
    for _ in range(20):
        q, zeta, tau = random_state(model, rng)
        mb_p, cb_p, _ = plat.reduced(q[:5], zeta[:2])
        mb = model.reduced_mass_matrix(q)
        assert rel(mb[:2, :2], mb_p) < 1e-12
        assert np.max(np.abs(mb[:2, 2:])) == 0.0 and np.max(np.abs(mb[2:, 2:])) == 0.0
        bias = model.reduced_bias(q, zeta)
        assert np.max(np.abs(bias[:2] - cb_p @ zeta[:2])) < 1e-12 * max(1.0, np.max(np.abs(mb_p)))


def test_light_upper_body_tends_to_the_platform_reference():
    """Arms at 1e-9 of their masses, zero joint torques: the wheels accelerate as the bare platform."""
    model = MobileManipulator.from_dict(_scaled_robot(1e-9))
    plat = Platform(PlatformParams.from_robot())
    rng = np.random.default_rng(10)
    for _ in range(20):
        q, zeta, tau = random_state(model, rng)
        tau[2:] = 0.0
        zd = model.forward_dynamics(q, zeta, tau)
        expect = plat.forward(q[:5], zeta[:2], tau[:2])
        assert rel(zd[:2], expect) < 1e-6
        assert rel(model.constraint_force(q, zeta, tau), plat.constraint_force(q[:5], zeta[:2], tau[:2])) < 1e-6


# --------------------------------------------------------------------- energy
def test_power_balance_pointwise(mobile):
    """dE/dt = zeta . tau (E_bar = I, no friction): central differences along the flow, 1e-6."""
    rng = np.random.default_rng(11)
    h = 1e-6
    for _ in range(10):
        q, zeta, tau = random_state(mobile, rng)
        qd, zd = mobile.qdot(q, zeta), mobile.forward_dynamics(q, zeta, tau)
        e_dot = (mobile.total_energy(q + h * qd, zeta + h * zd)
                 - mobile.total_energy(q - h * qd, zeta - h * zd)) / (2 * h)
        power = zeta @ tau
        assert abs(e_dot - power) < 1e-6 * (abs(power) + np.abs(zeta * tau).max())


def test_energy_is_conserved_with_zero_torques(mobile):
    rng = np.random.default_rng(12)
    q0, zeta0, _ = random_state(mobile, rng, speed=0.5)
    res = mobile.simulate((0.0, 0.3), q0, zeta0, rtol=1e-11, atol=1e-12, t_eval=np.linspace(0, 0.3, 7))
    energies = np.array([mobile.total_energy(q, z) for q, z in zip(res.q, res.zeta)])
    kinetic = max(mobile.kinetic_energy(q, z) for q, z in zip(res.q, res.zeta))
    assert np.max(np.abs(energies - energies[0])) < 1e-8 * kinetic
    # the integrable rolling relation phi - phi0 = r/b (d theta_r - d theta_l)
    p = mobile.platform
    dphi = res.q[:, 2] - q0[2]
    assert np.max(np.abs(dphi - p.r_v / p.b_v * ((res.q[:, 3] - q0[3]) - (res.q[:, 4] - q0[4])))) < 1e-9
    sig = res.signals()
    assert np.allclose(sig["v_c"], 0.5 * p.r_v * (sig["omega_r"] + sig["omega_l"]))
    assert np.array_equal(sig["q_w1"], res.q[:, 5])


# ------------------------------------------------------------ inverse o forward
@pytest.mark.parametrize("which", ["18 DOF", "56 DOF"])
def test_inverse_of_forward_is_identity(mobile, full, which):
    model = mobile if which == "18 DOF" else full
    rng = np.random.default_rng(13)
    for _ in range(20 if which == "18 DOF" else 3):
        q, zeta, tau = random_state(model, rng)
        zd = model.forward_dynamics(q, zeta, tau)
        assert rel(model.inverse_dynamics(q, zeta, zd), tau) < 1e-10
        assert rel(model.forward_dynamics(q, zeta, model.inverse_dynamics(q, zeta, zd)), zd) < 1e-10


def test_computed_torque_is_inverse_dynamics_of_the_commanded_acceleration(mobile):
    rng = np.random.default_rng(14)
    q, zeta, _ = random_state(mobile, rng)
    m = mobile.n_velocities
    q_d, qd_d, qdd_d = rng.normal(size=(3, m))
    kp, kd = 400.0, 40.0
    tau = mobile.computed_torque(q, zeta, q_d, qd_d, qdd_d, kp, kd)
    v = qdd_d + kd * (qd_d - zeta) + kp * (q_d - q[3:])
    expect = mobile.reduced_mass_matrix(q) @ v + mobile.reduced_bias(q, zeta)
    assert rel(tau, expect) < 1e-12
    wr, wl = mobile.wheel_rates(0.1, 0.05)
    p = mobile.platform
    assert 0.5 * p.r_v * (wr + wl) == pytest.approx(0.1) and p.r_v / p.b_v * (wr - wl) == pytest.approx(0.05)


# ------------------------------------------------------------- mounts and errors
def test_mdh_joint_pre_is_applied_before_the_mdh_transform():
    rng = np.random.default_rng(15)
    r, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    r *= np.sign(np.linalg.det(r))
    pre = mount_transform(r, [0.1, -0.2, 0.3])
    joints = [MDHJoint(0.3, 0.1, 0.05, 0.2), MDHJoint(-0.7, 0.2, 0.0, 0.0, parent=0, pre=pre)]
    q = np.array([0.4, -1.1])
    frames = joint_frames(joints, q)
    first = mdh_transform(0.3, 0.1, 0.4 + 0.2, 0.05)
    assert np.allclose(frames[1], first @ pre @ mdh_transform(-0.7, 0.2, -1.1, 0.0), atol=1e-15)
    assert joints[1] == MDHJoint(-0.7, 0.2, 0.0, 0.0, parent=0, pre=pre.tolist())
    with pytest.raises(ElaborationError, match="pre is not a rigid transform"):
        MobileManipulator([MDHJoint(0, 0, 0, pre=np.diag([2.0, 1, 1, 1]))],
                          [_body()], [0], ["a"])


def _body(mass=1.0):
    from bondgraph.reference import RigidBody

    return RigidBody(mass, np.zeros(3), np.eye(3) * 0.01)


def test_bad_tables_are_reported_at_once():
    with pytest.raises(ElaborationError) as err:
        MobileManipulator([MDHJoint(0, 0, 0), MDHJoint(0, 0, 0, parent=0)],
                          [_body(-1.0), _body()], [0, 3], ["a", "b"])
    text = str(err.value)
    assert "mass must be >= 0" in text and "coordinate index 3" in text
    robot = copy.deepcopy(ROBOT)
    del robot["upper_body"]["joints"][3]["inertia"]
    with pytest.raises(ElaborationError, match="row 3: bad or missing field"):
        MobileManipulator.from_dict(robot)
    robot = copy.deepcopy(ROBOT)
    robot["neck_mount"]["body"] = "q_w9"
    with pytest.raises(ElaborationError, match="hand/head entry.*q_w9"):
        MobileManipulator.from_dict(robot, head=True)
