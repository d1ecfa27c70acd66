"""Pointwise cross-check of the bond-graph robots (robots/*.bg) against the Lagrange reference.

Issue 11: at random states and torques, the bond-graph model's accelerations
(the platform's zeta' = [theta_r'', theta_l''] and the joints' q'') equal those
of ``bondgraph.reference.mobile.MobileManipulator`` (an independent numpy
model that shares only the data tables), and the mass matrix of the implicit
form ``M(x) der(x) = f`` equals M_bar = S^T M S.  Tolerances, relative to the
largest entry of the reference's vector or matrix at each point:

* zeta' and q'': 1e-9;
* the velocity rows of der(x) reproduce q' = S(q) zeta (the rolling
  constraint (3.28) and the joint rates): 1e-12;
* M_bar from the implicit form: 1e-9; at zeta = 0 and tau = 0 its right-hand
  side is -F_bar (gravity): 1e-9.

States are set from the reference's (q, zeta) through the models' outputs
(x_c, y_c, phi, theta_r, theta_l, q_<j>, omega_r, omega_l, w_<j>; for the
hands also the little finger's q = the ring finger's): the outputs are linear
in the state and determine it (checked).  Torques: tau_j uniform in
+-(20 M_bar_jj + |F_bar_j|), so that every joint, finger or wheel, gets
accelerations of the same order.

Point counts: 50 for the 16- and 18-DOF robots in the default run; the issue's
1000 under ``@pytest.mark.slow``, for all four robots, with M_bar and F_bar at
200 of the 1000 for the 50- and 56-DOF robots (the implicit form costs about
0.07 s per point there, the accelerations about 0.02 s).
"""
from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest

from bondgraph import compile_model, load_model
from bondgraph.reference.mobile import MobileManipulator
from bondgraph.simulate import compile_backend

ROBOTS = Path(__file__).resolve().parents[1] / "robots"
TOL = 1e-9

# robot file: reference options
CASES = {
    "upper_body": dict(platform=False),
    "mobile_manipulator": dict(),
    "mobile_manipulator_hands": dict(hands=True),
    "assistant": dict(hands=True, head=True),
}


@functools.lru_cache(maxsize=None)
def _reference(name):
    return MobileManipulator.from_robot(**CASES[name])


@functools.lru_cache(maxsize=None)
def _robot(name):
    path = ROBOTS / f"{name}.bg"
    if not path.is_file():
        pytest.skip(f"{path.name} is not in this tree (written by the robots issue)")
    return BondGraphRobot(compile_model(load_model(path)), _reference(name))


class BondGraphRobot:
    """A compiled robot seen through the reference's coordinates.

    The outputs named after the reference's coordinates and velocities are
    linear maps of the state, ``y = y0 + C x`` (probed with unit states, checked
    at a random state); together they determine x.
    """

    def __init__(self, system, ref: MobileManipulator):
        self.system, self.ref = system, ref
        self.model = compile_backend(system, "numpy")
        self.p = np.array([v for _, _, v, _ in system.parameters], dtype=float)
        nx, nu = len(system.state_names), len(system.inputs)
        self.nx, self.nu = nx, nu
        outs = list(system.output_names)
        missing = [n for n in ref.coordinate_names + ref.velocity_names if n not in outs]
        assert not missing, f"outputs missing from the robot: {missing}"
        assert system.input_names == ref.input_names, (system.input_names, ref.input_names)
        # the coupled little fingers: their angles follow the ring fingers'
        self.coupled = [(f"q_{h}h_l{k}", f"q_{h}h_r{k}") for h in "rl" for k in range(1, 5)
                        if f"q_{h}h_l{k}" in outs]
        self.names = ref.coordinate_names + ref.velocity_names + [a for a, _ in self.coupled]
        idx = [outs.index(n) for n in self.names]
        u0 = np.zeros(nu)
        y0 = self.model.outputs(0.0, np.zeros(nx), u0, self.p)
        eye = np.eye(nx)
        C = np.column_stack([self.model.outputs(0.0, eye[k], u0, self.p) - y0 for k in range(nx)])
        self.y0, self.C = y0[idx], C[idx]
        x = np.random.default_rng(0).uniform(-1, 1, nx)
        y = self.model.outputs(0.0, x, u0, self.p)[idx]
        assert np.max(np.abs(y - self.y0 - self.C @ x)) < 1e-12 * (1 + np.max(np.abs(y))), "outputs not linear"
        assert np.linalg.matrix_rank(self.C) == nx, "the outputs do not determine the state"
        self.C_pinv = np.linalg.pinv(self.C)
        p, m = ref.n_coordinates, ref.n_velocities
        self.rows_q = np.arange(p)
        self.rows_zeta = np.arange(p, p + m)
        # the state behind each velocity output (a rate, or a momentum such as a wheel's I_w omega):
        # zeta = D x_s with D diagonal, for the implicit form
        self.zeta_state, scale = [], []
        for r in self.rows_zeta:
            row = self.C[r]
            k = int(np.argmax(np.abs(row)))
            assert self.y0[r] == 0 and np.count_nonzero(row) == 1, self.names[r]
            self.zeta_state.append(k)
            scale.append(row[k])
        self.zeta_scale = np.array(scale)

    def state(self, q, zeta) -> np.ndarray:
        target = np.concatenate([q, zeta, [q[self.ref.coordinate_names.index(b)] for _, b in self.coupled]])
        x = self.C_pinv @ (target - self.y0)
        assert np.max(np.abs(self.C @ x + self.y0 - target)) < 1e-12 * (1 + np.max(np.abs(target)))
        return x

    def rates(self, q, zeta, tau) -> tuple[np.ndarray, np.ndarray]:
        """(q', zeta') of the bond-graph model."""
        xdot = self.model.derivatives(0.0, self.state(q, zeta), np.asarray(tau, float), self.p)
        ydot = self.C @ xdot
        return ydot[self.rows_q], ydot[self.rows_zeta]

    def implicit_mass_matrix(self, q) -> tuple[np.ndarray, np.ndarray]:
        """(M, f) of the implicit form at (q, zeta = 0, tau = 0): its rows of the velocity states
        (the torn equations: generalised forces), its columns scaled to zeta' (der(x_s) = zeta' / D)."""
        m_x, f = self.model.implicit_form(0.0, self.state(q, np.zeros(self.ref.n_velocities)),
                                          np.zeros(self.nu), self.p)
        s = self.zeta_state
        return m_x[np.ix_(s, s)] / self.zeta_scale[None, :], f[s]


def _random_point(ref, rng):
    p, m = ref.n_coordinates, ref.n_velocities
    q = rng.uniform(-np.pi, np.pi, p)
    if ref.platform is not None:
        q[:2] = rng.uniform(-2.0, 2.0, 2)
    zeta = rng.uniform(-2.0, 2.0, m)
    mb = ref.reduced_mass_matrix(q)
    scale = 20.0 * np.diag(mb) + np.abs(ref.reduced_gravity(q))
    return q, zeta, rng.uniform(-1.0, 1.0, m) * scale, mb


def _rel(a, b):
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


def crosscheck(name: str, n_points: int, n_mass: int | None = None, seed: int = 0) -> dict:
    """The worst relative errors over ``n_points`` random states (M_bar at the first ``n_mass``)."""
    robot, ref = _robot(name), _reference(name)
    rng = np.random.default_rng(seed)
    n_mass = n_points if n_mass is None else n_mass
    worst = {"zeta_dot": 0.0, "qdot": 0.0, "mass_matrix": 0.0, "gravity": 0.0}
    for k in range(n_points):
        q, zeta, tau, mb = _random_point(ref, rng)
        qdot, zeta_dot = robot.rates(q, zeta, tau)
        worst["zeta_dot"] = max(worst["zeta_dot"], _rel(zeta_dot, ref.forward_dynamics(q, zeta, tau)))
        worst["qdot"] = max(worst["qdot"], _rel(qdot, ref.qdot(q, zeta)))
        if k < n_mass:
            m_bg, f_bg = robot.implicit_mass_matrix(q)
            worst["mass_matrix"] = max(worst["mass_matrix"], _rel(m_bg, mb))
            worst["gravity"] = max(worst["gravity"], _rel(-f_bg, ref.reduced_gravity(q)))
    return worst


def _check(fig):
    assert fig["zeta_dot"] < TOL, fig
    assert fig["qdot"] < 1e-12, fig
    assert fig["mass_matrix"] < TOL, fig
    assert fig["gravity"] < TOL, fig


@pytest.mark.parametrize("name", ["upper_body", "mobile_manipulator"])
def test_pointwise_small_robots(name):
    """50 points: about 7 s of CPU each (compiling the robot included)."""
    _check(crosscheck(name, 50))


@pytest.mark.slow  # the 1000 points: about 15-20 s of CPU each
@pytest.mark.parametrize("name", ["upper_body", "mobile_manipulator"])
def test_pointwise_small_robots_1000(name):
    _check(crosscheck(name, 1000, seed=1))


@pytest.mark.slow  # compiling (about 15 s) and 1000 points, M_bar at 200 of them: 50-60 s of CPU each
@pytest.mark.parametrize("name", ["mobile_manipulator_hands", "assistant"])
def test_pointwise_large_robots(name):
    _check(crosscheck(name, 1000, n_mass=200, seed=1))
