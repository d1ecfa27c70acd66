"""The robots of issue 10 (robots/*.bg): the 16-DOF upper body, the 18-DOF mobile
manipulator (and its DC-motor variant), the 50-DOF one with hands, the 56-DOF
assistant.

References and tolerances:

* upper body (fixed base): q'' at random states and torques, and the mass matrix
  of the implicit form M(x) der(x) = f, against the Lagrange reference
  ``LagrangeModel.from_dict(robot.json["upper_body"])``, 1e-9 relative;
* energy, every robot, gravity on: E is computed here, independently of the
  bond graph, by a forward-kinematics energy function written in this file
  (world pose and twist of every body from the joint angles and rates of the
  model's outputs, the mounts of robot.json, hand.json and finger.json; the
  platform twist from the wheel rates by the rolling constraint (3.28); wheels:
  translation m_w and axle inertia I_w).  It is checked against the Lagrange
  reference's energies on the fixed-base upper body (1e-12 relative).  Then
  - dE/dt (complex-step derivative of E along der(x) of the model, exact to
    rounding) equals the input power sum(tau * qdot) (wheels and joints; for the
    motor variant sum(U i) - Ra i^2 - Bm w_m^2 with the motors' stored energy
    added to E) along a random-torque run, 1e-9 relative to max |sum tau*qdot|;
  - with all inputs zero and no dissipation, from a moving start, E stays
    constant to 1e-9 relative to the run's largest kinetic energy;
* scale: every robot compiles and simulates 1 s.
"""
from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np
import pytest

from bondgraph import compile_model, load_model, simulate
from bondgraph.simulate import SolverOptions, compile_backend, mass_matrix
from bondgraph.reference import LagrangeModel

ROOT = Path(__file__).resolve().parents[1]
ROBOTS = ROOT / "robots"
ROBOT = json.loads((ROOT / "library" / "data" / "robot.json").read_text())
HAND = json.loads((ROOT / "library" / "data" / "hand.json").read_text())
FINGER = json.loads((ROOT / "library" / "data" / "finger.json").read_text())
G0 = np.array([0.0, 0.0, -9.81])

UB = ["w1", "w2"] + [f"r{i}" for i in range(1, 8)] + [f"l{i}" for i in range(1, 8)]
HEAD = ["n1", "n2", "er1", "er2", "el1", "el2"]
FINGERS = "timrl"                                       # thumb index middle ring little
HAND_JOINTS = [f"{f}{j}" for f in FINGERS for j in range(1, 5)]
HAND_INPUTS = [f"{f}{j}" for f in FINGERS[:4] for j in range(1, 5)]   # little: no input
RTOL = 1e-9


# ------------------------------------------------------------------ compiled models
@functools.lru_cache(maxsize=None)
def _system(name: str):
    return compile_model(load_model(ROBOTS / f"{name}.bg"))


class Outputs:
    """The outputs as linear maps of the state, y = y0 + C x, found by probing and
    checked at a random state (the joint angles and rates of these models are
    linear in x: in the implicit form they are states themselves)."""

    def __init__(self, system, backend: str = "numpy"):
        self.system = system
        self.model = compile_backend(system, backend)
        self.p = np.array([v for _, _, v, _ in system.parameters], dtype=float)
        self.nx, self.nu = len(system.state_names), len(system.inputs)
        self.names = list(system.output_names)
        u0 = np.zeros(self.nu)
        self.y0 = self.model.outputs(0.0, np.zeros(self.nx), u0, self.p)
        eye = np.eye(self.nx)
        self.C = np.column_stack([self.model.outputs(0.0, eye[k], u0, self.p) - self.y0
                                  for k in range(self.nx)])
        self._rng = np.random.default_rng(0)

    def rows(self, names):
        idx = [self.names.index(n) for n in names]
        x = self._rng.uniform(-1, 1, self.nx)
        y = self.model.outputs(0.0, x, np.zeros(self.nu), self.p)[idx]
        lin = self.y0[idx] + self.C[idx] @ x
        assert np.abs(y - lin).max() < 1e-12 * (1 + np.abs(y).max()), "outputs not linear in x"
        return self.y0[idx], self.C[idx]

    def state_index(self, name: str) -> tuple[int, float]:
        """The state an output is proportional to (one nonzero in its row): (k, c), y = c x_k."""
        y0, c = self.rows([name])
        k = int(np.argmax(np.abs(c[0])))
        assert y0[0] == 0 and np.count_nonzero(c[0]) == 1, name
        return k, float(c[0, k])

    def derivatives(self, x, u):
        return self.model.derivatives(0.0, x, u, self.p)


# ----------------------------------------------- the independent energy function
def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _body(parent, **kw):
    return dict(parent=parent, mass=0.0, **kw)


class Tree:
    """Bodies (parents first): MDH revolute joints (Craig: Rx(alpha) Dx(a)
    Rz(q + offset) Dz(d), the joint's angle and rate named by ``coord``) and
    fixed mounts {R, p} (child axes as columns of R, child origin p)."""

    def __init__(self):
        self.bodies: list[dict] = []

    def add(self, body) -> int:
        self.bodies.append(body)
        return len(self.bodies) - 1

    def mount(self, parent: int, m) -> int:
        return self.add(_body(parent, kind="mount", R=np.array(m["R"], float), p=np.array(m["p"], float)))

    def table(self, table, coords, base: int) -> list[int]:
        idx: list[int] = []
        for row, coord in zip(table["joints"], coords):
            parent = base if row.get("parent", len(idx) - 1) == -1 else idx[row.get("parent", len(idx) - 1)]
            idx.append(self.add(dict(parent=parent, kind="joint", coord=coord, alpha=row["alpha"],
                                     a=row["a"], d=row["d"], offset=row["theta_offset"],
                                     mass=row["mass"], com=np.array(row["com"], float),
                                     J=np.array(row["inertia"], float))))
        return idx

    def energy(self, coords, root):
        """(T, V) with coords = {name: (q, qdot)} and the root frame's world pose
        and twist root = (R, o, w, v) (all world frame); V = -sum m g0 . c.
        Only analytic operations (complex-step safe)."""
        poses = []
        T = V = 0.0
        for b in self.bodies:
            Rp, op, wp, vp = root if b["parent"] < 0 else poses[b["parent"]]
            if b["kind"] == "mount":
                R, r = Rp @ b["R"], Rp @ b["p"]
                w = wp
            else:
                q, qd = coords[b["coord"]]
                R = Rp @ _rx(b["alpha"]) @ _rz(q + b["offset"])
                r = Rp @ (_rx(b["alpha"]) @ np.array([b["a"], 0.0, b["d"]]))
                w = wp + R[:, 2] * qd
            o, v = op + r, vp + np.cross(wp, r)
            poses.append((R, o, w, v))
            if b["mass"]:
                rc = R @ b["com"]
                vc = v + np.cross(w, rc)
                T = T + 0.5 * b["mass"] * (vc @ vc) + 0.5 * (w @ (R @ b["J"] @ R.T @ w))
                V = V - b["mass"] * (G0 @ (o + rc))
        return T, V


def robot_tree(hands: bool = False, head: bool = False) -> Tree:
    tree = Tree()
    ub = tree.table(ROBOT["upper_body"], [f"q_{j}" for j in UB], -1)
    rows = [r["name"] for r in ROBOT["upper_body"]["joints"]]
    if hands:
        for side, prefix in (("right", "rh_"), ("left", "lh_")):
            m = ROBOT["hand_mounts"][side]
            palm = tree.mount(ub[rows.index(m["body"])], m)
            for f, finger in zip(FINGERS, HAND["fingers"]):
                base = tree.mount(palm, finger)
                tree.table(FINGER, [f"q_{prefix}{f}{j}" for j in range(1, 5)], base)
    if head:
        m = ROBOT["neck_mount"]
        base = tree.mount(ub[rows.index(m["body"])], m)
        tree.table(ROBOT["head"], [f"q_{j}" for j in HEAD], base)
    return tree


def tree_coords(tree: Tree):
    return [b["coord"] for b in tree.bodies if b["kind"] == "joint"]


FIXED_ROOT = (np.eye(3), np.zeros(3), np.zeros(3), np.zeros(3))


def platform_energy(x_c, y_c, phi, om_r, om_l, tree: Tree, coords):
    """Chassis + wheels + the tree on the waist mount.  Twist of frame B from the
    wheel rates, (3.28): v = r_v (om_r + om_l) / 2 along x_B, yaw rate
    r_v (om_r - om_l) / b_v; the wheels at y_B = -+b_v/2 on the axle."""
    P = ROBOT["platform"]
    r, b = P["r_v"], P["b_v"]
    v_f = r * (om_r + om_l) / 2
    yaw = r * (om_r - om_l) / b
    RB = _rz(phi)
    oB = np.array([x_c, y_c, 0.0 * x_c])
    wB = np.array([0.0 * yaw, 0.0 * yaw, yaw])
    vB = RB @ np.array([v_f, 0.0 * v_f, 0.0 * v_f])
    T = 0.0
    com = RB @ np.array(P["com"], float)
    vc = vB + np.cross(wB, com)
    Ic = RB @ np.array(P["I_c"], float) @ RB.T
    T = 0.5 * P["m_c"] * (vc @ vc) + 0.5 * (wB @ (Ic @ wB))
    V = -P["m_c"] * (G0 @ (oB + com))
    for om, side in ((om_r, -1.0), (om_l, 1.0)):
        pw = RB @ np.array([0.0, side * b / 2, 0.0])
        vw = vB + np.cross(wB, pw)
        T = T + 0.5 * P["m_w"] * (vw @ vw) + 0.5 * P["I_w"] * om * om
        V = V - P["m_w"] * (G0 @ (oB + pw))
    m = P["waist_mount"]
    R0, p0 = RB @ np.array(m["R"], float), RB @ np.array(m["p"], float)
    Tt, Vt = tree.energy(coords, (R0, oB + p0, wB, vB + np.cross(wB, p0)))
    return T + Tt, V + Vt


# ------------------------------------------------------------------ robot specs
class Spec:
    def __init__(self, name, platform, hands=False, head=False, motors=False):
        self.name, self.platform, self.hands, self.head, self.motors = name, platform, hands, head, motors
        self.tree = robot_tree(hands, head)
        self.coords = tree_coords(self.tree)
        joints = list(UB) + ([f"{s}{j}" for s in ("rh_", "lh_") for j in HAND_INPUTS] if hands else []) \
            + (list(HEAD) if head else [])
        # (input, rate output) pairs of the joint torques
        self.power = [(f"tau_{j}", f"w_{j}") for j in joints]
        if platform and not motors:
            self.power += [("tau_wheel_r", "omega_r"), ("tau_wheel_l", "omega_l")]


SPECS = {
    "upper_body": Spec("upper_body", platform=False),
    "mobile_manipulator": Spec("mobile_manipulator", platform=True),
    "mobile_manipulator_motors": Spec("mobile_manipulator_motors", platform=True, motors=True),
    "mobile_manipulator_hands": Spec("mobile_manipulator_hands", platform=True, hands=True),
    "assistant": Spec("assistant", platform=True, hands=True, head=True),
    "mobile_manipulator_hands_motors": Spec("mobile_manipulator_hands_motors", platform=True, hands=True,
                                            motors=True),
    "assistant_motors": Spec("assistant_motors", platform=True, hands=True, head=True, motors=True),
}


class Energy:
    """E(x) of a compiled robot, complex-step safe, and the input power P(x, u)."""

    def __init__(self, spec: Spec, backend="numpy"):
        self.spec = spec
        self.out = Outputs(_system(spec.name), backend)
        names = [c for c in spec.coords] + ["w_" + c[2:] for c in spec.coords]
        if spec.platform:
            names += ["x_c", "y_c", "phi", "omega_r", "omega_l"]
        self.y0, self.C = self.out.rows(names)
        self.n = len(spec.coords)
        sys_ = self.out.system
        self.inputs = list(sys_.input_names)
        self.tau_idx = [self.inputs.index(i) for i, _ in spec.power]
        _, self.Crate = self.out.rows([w for _, w in spec.power])
        self.motors = []
        if spec.motors:
            for side in ("r", "l"):
                self.motors.append(self._motor(sys_, side))

    def _motor(self, sys_, side):
        """The state indices and parameters of the DC motor of wheel `side`."""
        states = sys_.state_names
        prefix = [s for s in states if s.endswith(".Lar.p") and f"_{side}." in s]
        assert len(prefix) == 1, (side, [s for s in states if s.endswith(".Lar.p")])
        base = prefix[0][: -len("Lar.p")]
        params = {n: v for n, _, v, _ in sys_.parameters}
        get = lambda k: params[base + k]       # noqa: E731
        return dict(L=states.index(base + "Lar.p"), rotor=states.index(base + "rotor.p"),
                    spring=states.index(base + "spring.q"), La=get("La"), Ia=get("Ia"), K=get("K"),
                    U=self.inputs.index(f"U_{side}"), i_out=self.out.names.index(base + "i"),
                    base=base)

    def parts(self, x):
        z = self.y0 + self.C @ x
        n = self.n
        coords = {c: (z[k], z[n + k]) for k, c in enumerate(self.spec.coords)}
        if self.spec.platform:
            T, V = platform_energy(*z[2 * n:2 * n + 5], self.spec.tree, coords)
        else:
            T, V = self.spec.tree.energy(coords, FIXED_ROOT)
        for m in self.motors:
            lam, p_r, q_s = x[m["L"]], x[m["rotor"]], x[m["spring"]]
            T = T + lam * lam / (2 * m["La"]) + p_r * p_r / (2 * m["Ia"]) + m["K"] * q_s * q_s / 2
        return T, V

    def __call__(self, x):
        T, V = self.parts(x)
        return T + V

    def rate(self, x, u, h=1e-30):
        """dE/dt along the model's der(x): Im E(x + i h der(x)) / h."""
        xdot = self.out.derivatives(x, u)
        return float(np.imag(self(x + 1j * h * xdot)) / h)

    def power(self, x, u, params=None):
        """Input power: sum tau * qdot (and the motors' U i - Ra i^2 - Bm w_m^2); also
        the sum of the magnitudes of its terms, the scale of the check."""
        rates = self.Crate @ x
        terms = list(np.asarray(u)[self.tau_idx] * rates)
        p = {n: v for n, _, v, _ in self.out.system.parameters}
        if params:
            p.update(params)
        for m in self.motors:
            i = x[m["L"]] / m["La"]
            w_m = x[m["rotor"]] / m["Ia"]
            terms += [u[m["U"]] * i, -p[m["base"] + "Ra"] * i * i, -p[m["base"] + "Bm"] * w_m * w_m]
        return float(sum(terms)), float(sum(abs(t) for t in terms))


@functools.lru_cache(maxsize=None)
def _energy(name: str, backend: str) -> Energy:
    return Energy(SPECS[name], backend)


# ------------------------------------------------- 1. upper body vs the Lagrange reference
def test_energy_function_matches_the_lagrange_reference():
    """The test's own energy function against LagrangeModel.total_energy (fixed base)."""
    ref = LagrangeModel.from_dict(ROBOT["upper_body"])
    tree = robot_tree()
    rng = np.random.default_rng(1)
    for _ in range(20):
        q, qd = rng.uniform(-np.pi, np.pi, 16), rng.uniform(-2, 2, 16)
        T, V = tree.energy({f"q_{j}": (q[k], qd[k]) for k, j in enumerate(UB)}, FIXED_ROOT)
        assert abs(T - ref.kinetic_energy(q, qd)) < 1e-12 * ref.kinetic_energy(q, qd)
        assert abs(V - ref.potential_energy(q)) < 1e-12 * max(1.0, abs(ref.potential_energy(q)))


def test_upper_body_matches_the_lagrange_reference():
    ref = LagrangeModel.from_dict(ROBOT["upper_body"])
    assert ref.n == 16 and ref.joint_names == [f"q_{j}" for j in UB]
    system = _system("upper_body")
    assert len(system.state_names) == 32                  # q and one rate per joint, no spurious momenta
    out = Outputs(system)
    qi = [out.state_index(f"q_{j}")[0] for j in UB]
    wi = [out.state_index(f"w_{j}")[0] for j in UB]
    assert all(out.state_index(f"{v}_{j}")[1] == 1.0 for v in "qw" for j in UB)
    ti = [system.input_names.index(f"tau_{j}") for j in UB]
    rng = np.random.default_rng(10)
    tau_scale = float(np.abs(ref.gravity(np.full(16, 0.5))).max())
    worst_a = worst_m = worst_g = 0.0
    for k in range(20):
        q, qd = rng.uniform(-np.pi, np.pi, 16), rng.uniform(-2, 2, 16)
        tau = rng.uniform(-tau_scale, tau_scale, 16)
        x = np.zeros(out.nx)
        x[qi], x[wi] = q, qd
        u = np.zeros(out.nu)
        u[ti] = tau
        a = out.derivatives(x, u)[wi]
        a_ref = ref.forward_dynamics(q, qd, tau)
        worst_a = max(worst_a, np.abs(a - a_ref).max() / np.abs(a_ref).max())
        if k < 10:
            x[wi] = 0.0
            M, f = mass_matrix(system, x, np.zeros(out.nu))
            M_ref = ref.mass_matrix(q)
            worst_m = max(worst_m, np.abs(M[np.ix_(wi, wi)] - M_ref).max() / np.abs(M_ref).max())
            G_ref = ref.gravity(q)
            worst_g = max(worst_g, np.abs(-f[wi] - G_ref).max() / np.abs(G_ref).max())
    print(f"upper body vs Lagrange: qdd {worst_a:.2e}, M {worst_m:.2e}, G {worst_g:.2e}")
    assert worst_a < RTOL, worst_a
    assert worst_m < RTOL, worst_m
    assert worst_g < RTOL, worst_g


# ---------------------------------------------------------------- 2. energy
def _amplitude(name: str) -> float:
    """Input amplitudes that keep the motion moderate over the short runs."""
    if name.startswith("U_"):
        return 6.0                       # V
    if name.startswith("tau_wheel"):
        return 5.0                       # N*m
    if name.startswith(("tau_rh_", "tau_lh_", "tau_er", "tau_el")):
        return 0.002                     # fingers and eyes: grams and millimetres
    return 0.5


def _random_inputs(energy: Energy, seed: int):
    """Smooth random inputs: a sum of two sines per input (callables of t)."""
    rng = np.random.default_rng(seed)
    fun = {}
    for name in energy.inputs:
        amp = _amplitude(name)
        a, w, ph = rng.uniform(-amp, amp, 2), rng.uniform(2, 15, 2), rng.uniform(0, 2 * np.pi, 2)
        fun[name] = lambda t, a=a, w=w, ph=ph: float(a @ np.sin(w * t + ph))
    return fun


def energy_rate_figure(name: str, stop: float = 0.3, backend: str = "numpy", seed: int = 3):
    """max |dE/dt - P| / max |P| along a random-input run (P: input power)."""
    energy = _energy(name, backend)
    inputs = _random_inputs(energy, seed)
    res = simulate(energy.out.system, stop, step=stop / 30, inputs=inputs, backend=backend)
    worst, scale = 0.0, 0.0
    for t, x in zip(res.time, res.states):
        u = np.array([inputs[n](t) for n in energy.inputs])
        p, mag = energy.power(x, u)
        worst = max(worst, abs(energy.rate(x, u) - p))
        scale = max(scale, mag)
    return worst / scale, scale


def moving_start(energy: Energy, seed: int = 4):
    """initial= overrides: joint angles in [-0.5, 0.5] rad, rates in [-1, 1] rad/s,
    wheel rates in [-2, 2] rad/s."""
    rng = np.random.default_rng(seed)
    names = energy.out.system.state_names
    init = {}

    def put(output, value):
        k, c = energy.out.state_index(output)
        init[names[k]] = value / c

    for c in energy.spec.coords:
        if "h_l" in c:                   # the little finger follows the ring finger
            continue
        put(c, rng.uniform(-0.5, 0.5))
        put("w_" + c[2:], rng.uniform(-1, 1))
    if energy.spec.platform:
        put("omega_r", rng.uniform(-2, 2))
        put("omega_l", rng.uniform(-2, 2))
    return init


def energy_drift_figure(name: str, stop: float = 5.0, backend: str = "numpy", params=None):
    """max |E(t) - E(0)| / max T over a run with zero inputs from a moving start."""
    energy = _energy(name, backend)
    opts = SolverOptions("DOP853", rtol=1e-12, atol=1e-12)
    res = simulate(energy.out.system, stop, step=stop / 50, initial=moving_start(energy),
                   params=params, options=opts, backend=backend)
    parts = np.array([energy.parts(x) for x in res.states])
    E = parts.sum(axis=1)
    return float(np.abs(E - E[0]).max() / parts[:, 0].max()), res


def test_upper_body_energy_rate_is_the_input_power():
    rel, scale = energy_rate_figure("upper_body", backend="c")
    print(f"upper_body: dE/dt vs input power {rel:.2e} (scale {scale:.3g} W)")
    assert rel < RTOL


def test_upper_body_energy_is_conserved_without_inputs():
    rel, res = energy_drift_figure("upper_body", backend="c")
    print(f"upper_body: energy drift over 5 s {rel:.2e}")
    assert rel < RTOL
    assert np.ptp(res["q_w2"]) > 0.1            # it really moved


def test_mobile_manipulator_energy_rate_is_the_input_power():
    rel, scale = energy_rate_figure("mobile_manipulator", backend="c")
    print(f"mobile_manipulator: dE/dt vs input power {rel:.2e} (scale {scale:.3g} W)")
    assert rel < RTOL


def test_motor_variant_energy_rate_is_the_input_power():
    # E includes the motors' La i^2/2, Ia w_m^2/2 and K d^2/2; P = sum U i - Ra i^2 - Bm w_m^2
    # + sum tau qdot.  The run is short: the motors' electrical and shaft modes are stiff.
    rel, scale = energy_rate_figure("mobile_manipulator_motors", stop=0.05, backend="c")
    print(f"mobile_manipulator_motors: dE/dt vs input power {rel:.2e} (scale {scale:.3g} W)")
    assert rel < RTOL


def test_mobile_manipulator_energy_is_conserved_without_inputs():
    rel, res = energy_drift_figure("mobile_manipulator", backend="c")
    print(f"mobile_manipulator: energy drift over 5 s {rel:.2e}")
    assert rel < RTOL
    assert np.ptp(res["phi"]) > 0.1 and np.ptp(res["q_w2"]) > 0.1     # it really moved


NO_DISSIPATION = {f"motor_{s}.{k}": 0.0 for s in "rl" for k in ("Ra", "Bm")}


@pytest.mark.slow     # the motors' undamped electrical and shaft modes (up to ~2000 rad/s) over 5 s
def test_motor_variant_energy_is_conserved_without_inputs_and_dissipation():
    rel, res = energy_drift_figure("mobile_manipulator_motors", backend="c", params=NO_DISSIPATION)
    print(f"mobile_manipulator_motors: energy drift over 5 s {rel:.2e}")
    assert rel < RTOL
    # with Ra = 0 the shorted armatures hold the wheels (a stiff electrical spring, Km^2/La
    # at the rotor, times kr^2 at the wheel); the arms swing and power flows through the motors
    assert np.ptp(res["q_w2"]) > 0.1
    assert np.abs(res["i_r"]).max() > 1e-2 and np.abs(res["i_l"]).max() > 1e-2


@pytest.mark.slow     # the C build of 111 and 123 states (minutes of gcc today, issue 9)
@pytest.mark.parametrize("name", ["mobile_manipulator_hands", "assistant",
                                  "mobile_manipulator_hands_motors", "assistant_motors"])
def test_big_robots_energy_rate_is_the_input_power(name):
    # the motor variants' electrical and shaft modes are stiff: a shorter run, as for 18 DOF
    rel, scale = energy_rate_figure(name, stop=0.05 if SPECS[name].motors else 0.1, backend="c")
    print(f"{name}: dE/dt vs input power {rel:.2e} (scale {scale:.3g} W)")
    assert rel < RTOL


@pytest.mark.slow     # the C build of 111 and 123 states (minutes of gcc today, issue 9)
@pytest.mark.parametrize("name", ["mobile_manipulator_hands", "assistant"])
def test_big_robots_energy_is_conserved_without_inputs(name):
    rel, res = energy_drift_figure(name, backend="c")
    print(f"{name}: energy drift over 5 s {rel:.2e}")
    assert rel < RTOL
    assert np.ptp(res["phi"]) > 0.1 and np.ptp(res["q_rh_i2"]) > 0.1


# ---------------------------------------------------------- 3. names and scale
def _contract(name: str):
    """The input and output names of ROBOT_CONTRACT.md for a robot."""
    spec = SPECS[name]
    joints = list(UB) + ([f"{s}{j}" for s in ("rh_", "lh_") for j in HAND_JOINTS] if spec.hands else []) \
        + (list(HEAD) if spec.head else [])
    actuated = list(UB) + ([f"{s}{j}" for s in ("rh_", "lh_") for j in HAND_INPUTS] if spec.hands else []) \
        + (list(HEAD) if spec.head else [])
    inputs = {f"tau_{j}" for j in actuated}
    outputs = {f"{v}_{j}" for v in "qw" for j in joints}
    if spec.platform:
        inputs |= {"U_r", "U_l"} if spec.motors else {"tau_wheel_r", "tau_wheel_l"}
        outputs |= {"x_c", "y_c", "phi", "v_c", "omega_c", "theta_r", "theta_l", "omega_r", "omega_l"}
    return inputs, outputs


def _run_from_rest(name: str, backend: str):
    system = _system(name)
    inputs, outputs = _contract(name)
    assert set(system.input_names) == inputs
    assert outputs <= set(system.output_names), sorted(outputs - set(system.output_names))
    res = simulate(system, 1.0, step=0.05, backend=backend)
    assert res.time[-1] == 1.0
    for y in outputs:                                       # starts at rest at q = 0
        assert res[y][0] == 0.0, y
    assert all(np.isfinite(res[y]).all() for y in outputs)
    return system, res


@pytest.mark.parametrize("name,dof", [("upper_body", 16), ("mobile_manipulator", 18),
                                      ("mobile_manipulator_motors", 18)])
def test_robot_compiles_and_simulates_one_second(name, dof):
    system, res = _run_from_rest(name, "c")
    n_angles = dof + (3 if SPECS[name].platform else 0)     # joint and wheel angles, pose
    n_motor = 6 if SPECS[name].motors else 0
    assert len(system.state_names) == dof + n_angles + n_motor


@pytest.mark.slow     # the C build of 111 to 129 states
@pytest.mark.parametrize("name,dof", [("mobile_manipulator_hands", 50), ("assistant", 56),
                                      ("mobile_manipulator_hands_motors", 50), ("assistant_motors", 56)])
def test_big_robot_compiles_and_simulates_one_second(name, dof):
    system, res = _run_from_rest(name, "c")
    # joint rates and angles, + the little fingers' 2 x 4 angles, wheel angles, pose
    # (+ each motor's current, rotor momentum and shaft twist)
    n_motor = 6 if SPECS[name].motors else 0
    assert len(system.state_names) == 2 * dof + 8 + 3 + n_motor
